"""The benchmark's grid and plan: its rows, columns and test groups, the presets, what a
run is asked for (`Plan`), each model's training settings (`train_kw`), what DIR still
lacks (`models_to_train`, `stages_to_train`) and how a time budget is shared over it
(`share_seconds`)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from e2t.errors import BenchmarkError

GROUPS = {"user": "User", "stage": "Stage", "user_stage": "User, Stage"}
SETTINGS = {
    "emg2pose": "sEMG-to-Pose", "tendon2pose": "Tendon-to-Pose", "two_step": "Two-Step",
    "two_step_sim": "Two-Step Simulation (periodic reset)", "two_step_sim_run": "Two-Step Simulation (one reset per run)",
}  # fmt: skip
SIM_SETTINGS = ("two_step_sim", "two_step_sim_run")
CONTROL_METRICS = {"rmse": "RMSE", "mae": "MAE"}
FULL = ("sensingdynamics", "neuropose", "tds", "vemg2pose-regression")
QUICK = tuple(f"{n}-small" for n in FULL)
MEAN, FLOOR = "train-mean", "recorded-controls"
REFERENCES = (MEAN, FLOOR)
LABELS = {"sensingdynamics": "SensingDynamics", "neuropose": "NeuroPose", "tds": "TDS", "vemg2pose": "vemg2pose", "cldm": "CLDM"}
REF_LABELS = {MEAN: "Mean of the training split (reference)", FLOOR: "Recorded controls, simulated (floor)"}
NO_SIM = "n/a (needs e2t.tendon.simulate)"
NO_EARLY_STOP = 10**6  # a patience (epochs) no run reaches
PRESETS = {
    # 2 CPU cores: the small networks, windows of 1,000 + context (validation and test 2,000), batches of 16, and
    # Adam at 3e-3 (emg2pose's 1e-3 needs thousands of steps to move a decoder scaled by 0.01), early stopping on val_loss
    # (none under --budget: preset_settings)
    "cpu": {"window": 1000, "val_window": 2000, "batch_size": 16, "lr": 3e-3, "patience": 8, "epochs": 200, "max_steps": 1500, "eval_window": 2000,
            # the CLDM's stages: Adam at 1e-3, not the paper's 1e-4 (90 s of the controls' autoencoder reach reconstruction R^2 0.26
            # at 1e-3, 0.11 at 1e-4; docs/notes/cpu-preset.md), and the mean of 2 samples scored, not 4 (sampling is most of the evaluation)
            "cldm_lr": 1e-3, "cldm_samples": 2,
            # a network's own settings over the preset's: the stateful decoders (fed their previous output) train on windows as
            # long as they are validated and tested on; in one-core trials of 353 s, best val_loss on 2,000-sample windows against
            # 1,000: TDS sEMG -> pose 0.2840 / 0.2888, controls 0.01877 / 0.01901; vemg2pose 0.2989 / 0.3111 (docs/notes/cpu-preset.md)
            "per_network": {"tds-small": {"window": 2000}, "vemg2pose-regression-small": {"window": 2000}}},
}


@dataclasses.dataclass
class Plan:
    store: str
    out: Path
    networks: tuple[str, ...]
    quick: bool
    train_kw: dict  # for e2t.learn.fit.fit
    eval_window: int
    eval_batch: int
    device: str | None
    reset_s: float = 5.0  # the simulation's reset period for two_step_sim
    max_time_s: float | None = None  # training time per model (--budget)
    use_config: bool = True  # the experiment files' windows, clip and lr (full runs)
    loaded: dict = dataclasses.field(default_factory=dict)  # (task, network) -> a model kept across cells (the CLDM's, memoised)
    cldm_lr: float | None = None  # the CLDM stages' learning rate (None: the CLDM's own, the paper's 1e-4)
    per_network: dict = dataclasses.field(default_factory=dict)  # network -> the preset's settings for it alone (over train_kw)
    cldm_samples: int | None = None  # samples the CLDM averages per prediction (None: its own setting)
    threads: int = 1  # torch's intra-op threads while a model trains and while the cells are scored (the order of float32 sums: their bits)


def networks(quick: bool) -> tuple[str, ...]:
    """The grid's networks: the paper's baselines and vemg2pose, and the CLDM when
    `e2t.models.cldm` is importable."""
    from e2t.models import cldm_available

    base = QUICK if quick else FULL
    if cldm_available():
        base = base + (("cldm-small",) if quick else ("cldm",))
    return base


def label(network: str) -> str:
    """A row's name: the network, the emg2pose experiment it reproduces, and whether it
    is the small variant or a tracking one (given the true initial pose)."""
    from e2t.models import emg2pose_config, family, needs_initial_pose

    if network in REF_LABELS:
        return REF_LABELS[network]
    lab = LABELS.get(family(network), network)
    if network.removesuffix("-small") == "tds-linear":
        lab += " linear read-out"
    notes = [n for n in ("small" if network.endswith("-small") else None, emg2pose_config(network)) if n]
    if needs_initial_pose(network):
        notes.append("tracking: given the initial pose")
    return lab + (f" ({'; '.join(notes)})" if notes else "")


def first_step(network: str) -> str:
    """The emg2tendon network of a two-step chain: the network's own, or TDS's for
    pose-only networks (vemg2pose is TDS features with a pose decoder)."""
    from e2t.models import POSE_ONLY, family

    if family(network) in POSE_ONLY or network.removesuffix("-small") == "tds-tracking":
        return "tds-small" if network.endswith("-small") else "tds"
    return network


def write_atomic(path: Path, write) -> None:
    """Write `path` whole or not at all: `write(tmp)` to a temporary name beside it, then
    renamed over it (its folder made first)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    write(tmp)
    os.replace(tmp, path)


def train_kw(network: str, task_name: str, plan: Plan) -> dict:
    """The recipe's settings, the experiment file's for (task, network) (full runs), then
    the benchmark's own (quick settings, steps, devices)."""
    from e2t.models import family
    from e2t.learn.experiments import experiments
    from e2t.learn.fit import RECIPE_KEYS, Recipe

    kw = Recipe().to_dict()
    if plan.use_config:
        exp = experiments().get(f"{task_name}-{network}") or experiments().get(f"{task_name}-{family(network)}", {})
        kw.update({k: v for k, v in exp.items() if k in RECIPE_KEYS})
    kw.update(plan.train_kw)
    kw.update(plan.per_network.get(network, {}))
    return kw


def preset_settings(preset: str, *, budget: bool = False, steps: int | None = None) -> tuple[dict, dict]:
    """A preset's training settings (for `e2t.learn.fit.fit`, with its `eval_window`) and its
    settings of the plan: the CLDM's (`Plan.cldm_lr`, `Plan.cldm_samples`) and single
    networks' own (`Plan.per_network`). `steps` replaces its
    `max_steps`; under a time budget (`budget`) it has none, and no early stopping: the
    budget bounds the training, and the best checkpoint on `val_loss` picks the model.
    Time a model hands back goes to no other model, and a noisy validation loss stopped
    vemg2pose's decoder before it learnt (tendon -> pose: best val 0.326 at step 128,
    stopped at step 1,160; trained its whole 353 s, 0.287; docs/notes/cpu-preset.md)."""
    if preset not in PRESETS:
        raise BenchmarkError(f"unknown preset {preset!r}; presets: {', '.join(PRESETS)}")
    p = dict(PRESETS[preset])
    plan_kw = {k: p.pop(k) for k in ("cldm_lr", "cldm_samples", "per_network") if k in p}
    if steps is not None:
        p["max_steps"] = steps
    elif budget:
        p.pop("max_steps")
        p["patience"] = NO_EARLY_STOP
    return p, plan_kw


def models_to_train(out: Path, nets) -> list[tuple[str, str]]:
    """(task, network) pairs the grid needs that DIR has no finished model of."""
    from e2t.models import POSE_ONLY, family, needs_initial_pose

    need = set()
    for n in nets:
        if not (family(n) in POSE_ONLY or needs_initial_pose(n)):
            need.add(("emg2tendon", n))
        need.add(("emg2pose", n))
        need.add(("tendon2pose", n))
        need.add(("emg2tendon", first_step(n)))
    return sorted(p for p in need if not (out / "models" / p[0] / f"{p[1]}.pt").is_file())


def stages_to_train(out: Path, nets) -> int:
    """What `--budget` is split over: each regressor still to train, and each stage of
    the CLDMs still to train (a diffusion model per task, and each autoencoder its
    tasks share, once)."""
    from e2t.learn.tasks import task

    todo = models_to_train(out, nets)
    n = sum(1 for _, net in todo if not net.startswith("cldm"))
    for net in {net for _, net in todo if net.startswith("cldm")}:
        tasks = [t for t, m in todo if m == net]
        aes = {f for t in tasks for f in (task(t).input, task(t).target)}
        done = {f for f in aes if (out / "runs" / "cldm" / net / f"ae-{f}-{net}.pt").is_file()}
        n += len(tasks) + len(aes - done)
    return n


def share_seconds(out: Path, nets, budget_minutes: float, jobs: int = 1) -> float:
    """Each stage's training time: `budget_minutes` of wall time, `jobs` stages at a
    time, split evenly over the stages still to train; no longer than lets the CLDM's
    stages (run in turn in one process) finish within the budget."""
    stages = max(1, stages_to_train(out, nets))
    per = budget_minutes * 60.0 * min(jobs, stages) / stages
    regressors = sum(1 for _, n in models_to_train(out, nets) if not n.startswith("cldm"))
    cldm_stages = stages - regressors
    if jobs > 1 and cldm_stages > 0:
        per = min(per, budget_minutes * 60.0 / cldm_stages)
    return per


def timer(seconds: float):
    """Lightning's Timer: stop a model's training after `seconds`."""
    from lightning.pytorch.callbacks import Timer

    return Timer(duration={"seconds": float(seconds)}, interval="step")


__all__ = ["CONTROL_METRICS", "FLOOR", "FULL", "GROUPS", "LABELS", "MEAN", "NO_EARLY_STOP", "NO_SIM", "PRESETS", "QUICK", "REFERENCES", "REF_LABELS", "SETTINGS", "SIM_SETTINGS", "BenchmarkError", "Plan", "first_step", "label", "models_to_train", "networks", "preset_settings", "share_seconds", "stages_to_train", "timer", "train_kw", "write_atomic"]
