"""The paper's benchmark: the tasks and their metrics (`tasks`), the training windows
(`data`), the losses (`losses`), PyTorch Lightning's modules and trainer (`lightning`),
training (`fit`), scoring (`evaluate`), checkpoints (`checkpoint`), the packaged
experiments (`experiments`), the two-step simulation's scores (`sim_eval`), and Tables 1
and 2 (`benchmark`). Needs the `models` extra (PyTorch, Lightning); nothing heavy is
imported until asked for."""
