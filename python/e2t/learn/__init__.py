"""The paper's benchmark: the tasks and their metrics (`tasks`), the training windows
(`data`), the losses (`losses`), PyTorch Lightning's modules and the one trainer both
the regressors and the CLDM's stages train on (`lightning`), training (`fit`; the CLDM's
stages: `cldm_stages`), scoring (`evaluate`), checkpoints (`checkpoint`), the packaged
experiments (`experiments`), the two-step simulation's scores (`sim_eval`), and Tables 1
and 2 (`benchmark`). Needs the `models` extra (PyTorch, Lightning); nothing heavy is
imported until asked for."""
