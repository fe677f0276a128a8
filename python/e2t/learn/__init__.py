"""The paper's benchmark: the tasks and their metrics (`tasks`), training and evaluating
the networks of `e2t.models` with emg2pose's recipe (`train`), the two-step simulation's
scores (`sim_eval`), and Tables 1 and 2 (`benchmark`). Needs the `models` extra
(PyTorch, Lightning); nothing heavy is imported until asked for."""
