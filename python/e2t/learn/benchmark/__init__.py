"""The paper's benchmark in one command: `e2t benchmark STORE --out DIR [--quick | --preset cpu]`.

Trains what is missing (or reuses the finished checkpoints in DIR), evaluates every
network in every setting the paper reports on the three test groups, and writes
Table 1 (angular error, degrees: sEMG -> pose, tendon -> pose, two-step, two-step
simulation under two reset protocols) and Table 2 (sEMG -> tendon: controls RMSE and
MAE) in the paper's layout, as Markdown and CSV, with Wilcoxon signed-rank p-values
across users between each row and the best network of its column (scipy), a figure
and the learning curves.

The rows are emg2pose's experiments (`e2t.models.EMG2POSE_CONFIG`: TDS =
`regression_emg2pose`, NeuroPose = `regression_neuropose`, vemg2pose =
`regression_vemg2pose`; the tracking variants, given the true initial pose, only when
asked for with `--networks`, and labelled so), SensingDynamics, the CLDM when present,
and two reference rows: the training split's per-channel mean as a predictor (every
column), and, in the simulation columns, the recorded controls simulated under the
same protocol (the floor). results.csv gives each cell's share of the gap from the
mean row closed: (mean row - cell) / (mean row - floor), the floor being 0 outside the
simulation columns. A cell is bold when its network is the best of its column and
better than every other row but the floor (two-sided Wilcoxon p < 0.05 across users).

DIR holds `models/<task>/<network>.pt` (e2t checkpoints, written whole or not at all),
`runs/<task>/<network>/` (Lightning checkpoints and logs; an interrupted training
resumes from its `last.ckpt`), `scores/<setting>/<network>/<group>.parquet` (per-user
scores, each written whole), and the tables and figure. A killed benchmark, started
again, picks up where it stopped.

`--quick` runs the whole grid with the small networks, tiny windows and a few steps
each: a check of the pipeline, not of the networks. `--preset cpu` (with `--budget
MINUTES`) trains the small networks long enough to learn on 2 CPU cores
(docs/models.md has the recipe; docs/notes/cpu-preset.md its runs).

The package: the grid and what a run is asked for (`plan`), the trained models and
every cell's scores (`cells`), the tables and the rows' legend (`report`), the figures
(`figures`), and the run that ties them together (`runner`); its public names are
re-exported here.
"""

from e2t.errors import BenchmarkError
from e2t.learn.benchmark.cells import constant_predictor, model
from e2t.learn.benchmark.figures import figure, learning_curves
from e2t.learn.benchmark.plan import (
    CONTROL_METRICS, FLOOR, FULL, GROUPS, LABELS, MEAN, NO_EARLY_STOP, NO_SIM, PRESETS, QUICK, REF_LABELS, REFERENCES, SETTINGS,
    SIM_SETTINGS, Plan, label, networks, preset_settings,
)  # fmt: skip
from e2t.learn.benchmark.report import FIELD_LABELS, SCHEMA, TASK_LABELS, rows_legend, tables
from e2t.learn.benchmark.runner import run
from e2t.learn.data import training_mean  # the reference row's mean

__all__ = [
    "CONTROL_METRICS", "FIELD_LABELS", "FLOOR", "FULL", "GROUPS", "LABELS", "MEAN", "NO_EARLY_STOP", "NO_SIM", "PRESETS", "QUICK",
    "REFERENCES", "REF_LABELS", "SCHEMA", "SETTINGS", "SIM_SETTINGS", "TASK_LABELS", "BenchmarkError", "Plan", "constant_predictor",
    "figure", "label", "learning_curves", "model", "networks", "preset_settings", "rows_legend", "run", "tables", "training_mean",
]  # fmt: skip
