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
(docs/benchmarks.md has the recipe and a run).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import polars as pl

from e2t.errors import E2TError
from e2t.learn.data import training_mean  # re-exported: the reference row's mean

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
            # at 1e-3, 0.11 at 1e-4; docs/benchmarks.md), and the mean of 2 samples scored, not 4 (sampling is most of the evaluation)
            "cldm_lr": 1e-3, "cldm_samples": 2,
            # a network's own settings over the preset's: the stateful decoders (fed their previous output) train on windows as
            # long as they are validated and tested on; in one-core trials of 353 s, best val_loss on 2,000-sample windows against
            # 1,000: TDS sEMG -> pose 0.2840 / 0.2888, controls 0.01877 / 0.01901; vemg2pose 0.2989 / 0.3111 (docs/benchmarks.md)
            "per_network": {"tds-small": {"window": 2000}, "vemg2pose-regression-small": {"window": 2000}}},
}


class BenchmarkError(E2TError):
    """The benchmark cannot run as asked."""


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


def _first_step(network: str) -> str:
    """The emg2tendon network of a two-step chain: the network's own, or TDS's for
    pose-only networks (vemg2pose is TDS features with a pose decoder)."""
    from e2t.models import POSE_ONLY, family

    if family(network) in POSE_ONLY or network.removesuffix("-small") == "tds-tracking":
        return "tds-small" if network.endswith("-small") else "tds"
    return network


def _simulator():
    import importlib

    try:
        simulate = importlib.import_module("e2t.learn.sim_eval")
    except ImportError:
        return None
    return getattr(simulate, "evaluate_simulated", None)


def _write_atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    write(tmp)
    os.replace(tmp, path)


def _train_kw(network: str, task_name: str, plan: Plan) -> dict:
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


class _Memo:
    """A model's outputs kept by its input's bytes, for a model whose calls are costly
    and exactly repeated across cells: the CLDM's sampling (each call seeds its own
    noise, so a call's output is a function of its input alone). The simulation
    columns predict the same runs (periodic reset and one reset per run; a run of two
    test groups), so the second asks for what the first computed. Outputs are kept up
    to `limit` bytes; past that, computed afresh."""

    def __init__(self, forward, limit: int = 2 << 30):
        self.forward, self.limit, self.bytes, self.hits = forward, int(limit), 0, 0
        self.kept: dict = {}

    def __call__(self, x, *args, **kwargs):
        if args or kwargs or not hasattr(x, "numpy"):
            return self.forward(x, *args, **kwargs)
        import hashlib

        a = x.detach().cpu().contiguous().numpy()
        key = (a.shape, a.dtype.str, hashlib.sha256(a.tobytes()).hexdigest())
        got = self.kept.get(key)
        if got is not None:
            self.hits += 1
            return got.clone()
        y = self.forward(x)
        n = y.numel() * y.element_size()
        if self.bytes + n <= self.limit:
            self.kept[key] = y.detach().clone()
            self.bytes += n
        return y


def model(plan: Plan, task_name: str, network: str, bar=None):
    """The trained model for (task, network): loaded from DIR, or trained (resuming an
    interrupted run) and saved. A CLDM is loaded once per run of the grid and its
    outputs memoised (`_Memo`)."""
    from e2t.learn import checkpoint, fit, lightning

    path = plan.out / "models" / task_name / f"{network}.pt"
    if network.startswith("cldm"):
        kept = plan.loaded.get((task_name, network))
        if kept is None and path.is_file():
            kept = plan.loaded[(task_name, network)] = checkpoint.load(path)[0]
            if plan.cldm_samples is not None and hasattr(kept, "set_sampler"):
                kept.set_sampler(kept.sampler, kept.steps, kept.seed, plan.cldm_samples)
            kept.forward = _Memo(kept.forward)
        if kept is not None:
            return kept
    if path.is_file():
        return checkpoint.load(path)[0]
    if bar is not None:
        bar.set_postfix_str(f"training {task_name} {network}")
    kw = _train_kw(network, task_name, plan)
    run_dir = plan.out / "runs" / task_name / network
    if network.startswith("cldm"):
        # one folder for every task's CLDM: an autoencoder (EMG, controls, joint angles) is trained once and shared by
        # the tasks of its signal; each stage gets one model's share of the budget
        run_dir = plan.out / "runs" / "cldm" / network
        if plan.max_time_s:
            kw["stage_seconds"] = plan.max_time_s
        if plan.cldm_lr is not None:
            kw["cldm_lr"] = plan.cldm_lr
    elif plan.max_time_s:
        kw["callbacks"] = (_timer(plan.max_time_s),)
    with lightning.torch_threads(plan.threads):
        res = fit.train_network(plan.store, task_name, network, run_dir, progress=False, **kw)
        if res.is_global_zero:
            checkpoint.save(res, path, task_name, network=network)
            _note_loss(plan, task_name, network, res)  # torch's thread count as the training ended
    if network.startswith("cldm") and path.is_file():
        return model(plan, task_name, network, bar)  # as it will be read back: its sampler as the plan has it, memoised
    return res.model


def _note_loss(plan: Plan, task_name: str, network: str, res) -> None:
    """What each model was trained on (the loss, and whether the fingertip term ran), in
    DIR/losses.json. Read, changed and written under a lock: `--jobs` trains models in
    several processes at once."""
    import fcntl

    path = plan.out / "losses.json"
    rec = getattr(res, "recipe", {}) or {}
    import torch

    steps = getattr(res, "steps", None)  # in all, a resumed run's included; else this process's
    entry = {"loss": rec.get("loss"), "steps": steps if steps is not None else len(getattr(res, "losses", []) or []), "epochs": getattr(res, "epochs", None), "best_val_loss": getattr(res, "best_val_loss", None), "seconds": getattr(res, "seconds", None),
             "threads": torch.get_num_threads()}  # fmt: skip  # torch's intra-op threads when the training ended: float32 sums depend on them
    with open(plan.out / "losses.json.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        got = json.loads(path.read_text()) if path.is_file() else {}
        got[f"{task_name}/{network}"] = entry
        _write_atomic(path, lambda p: Path(p).write_text(json.dumps(got, indent=1)))


def _train_group(plan: Plan, pairs: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """One `--jobs` worker's share: train and save each (task, network) of `pairs` in
    turn (a CLDM's tasks share autoencoders, so they are one group), each on
    `plan.threads` torch threads (`model`)."""
    for task_name, network in pairs:
        try:
            model(plan, task_name, network)
        except E2TError:
            raise
        except Exception as e:  # noqa: BLE001 - named and passed to the parent, which stops the run
            raise BenchmarkError(f"training {task_name} {network} failed: {type(e).__name__}: {e}") from None
    return pairs


def _groups(todo: list[tuple[str, str]]) -> list[list[tuple[str, str]]]:
    """The models still to train as `--jobs` groups, longest first: one per regressor,
    one per CLDM (its tasks in one process: they share its autoencoders)."""
    cldm: dict[str, list] = {}
    groups = []
    for t, n in todo:
        if n.startswith("cldm"):
            cldm.setdefault(n, []).append((t, n))
        else:
            groups.append([(t, n)])
    return sorted(cldm.values(), key=len, reverse=True) + groups


def _train_parallel(plan: Plan, jobs: int, progress: bool) -> None:
    """Train every model the grid still needs, `jobs` processes at a time (each on
    `plan.threads` torch threads), before the evaluation. A failed model stops the
    run with its name; the models already saved are kept (a rerun resumes)."""
    import concurrent.futures as cf
    import multiprocessing as mp

    from tqdm import tqdm

    todo = _models_to_train(plan.out, plan.networks)
    if not todo:
        return
    bar = tqdm(total=len(todo), desc="training", unit="model", disable=not progress, file=sys.stderr, dynamic_ncols=True)
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_train_group, plan, g) for g in _groups(todo)]
        try:
            for f in cf.as_completed(futures):
                done = f.result()
                bar.update(len(done))
                bar.set_postfix_str(", ".join(f"{t} {n}" for t, n in done))
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        finally:
            bar.close()


def constant_predictor(values, in_channels: int):
    """A model that predicts `values` (one per output channel) at every sample: the
    training split's mean as a reference row. Scored by the same code as the networks."""
    import torch

    class Constant(torch.nn.Module):
        left_context = 0

        def __init__(self, v, cin):
            super().__init__()
            self.register_buffer("value", torch.as_tensor(np.asarray(v, dtype=np.float32)))
            self.in_channels, self.out_channels = int(cin), int(len(v))

        def forward(self, x):
            return self.value[None, :, None].expand(x.shape[0], -1, x.shape[-1]).to(x.dtype)

    return Constant(values, in_channels).eval()


def _reference_means(plan: Plan) -> dict:
    """The training split's mean pose and mean controls, cached in DIR/reference.json."""
    path = plan.out / "reference.json"
    if path.is_file():
        got = json.loads(path.read_text())
        return {k: np.asarray(v) for k, v in got.items()}
    got = {"joint_angles": training_mean(plan.store, "joint_angles"), "ctrl": training_mean(plan.store, "ctrl")}
    _write_atomic(path, lambda p: Path(p).write_text(json.dumps({k: v.tolist() for k, v in got.items()})))
    return got


def _scores(plan: Plan, setting: str, network: str, group: str, compute):
    """Per-user scores of one cell, cached in DIR/scores (None: no windows)."""
    path = plan.out / "scores" / setting / network / f"{group}.parquet"
    empty = path.with_suffix(".empty")
    if path.is_file():
        return pl.read_parquet(path)
    if empty.is_file():
        return None
    from e2t.errors import TrainError

    try:
        per_user, _ = compute()
    except TrainError as e:
        if "no windows" not in str(e):
            raise
        why = str(e)
        _write_atomic(empty, lambda p: Path(p).write_text(why))
        return None
    _write_atomic(path, lambda p: per_user.write_parquet(p))
    return per_user


def _sim_kw(plan: Plan, setting: str) -> dict:
    return {"protocol": "run", "reset_s": plan.reset_s if setting == "two_step_sim" else None}


def _unit_cells(network: str) -> list[str]:
    """The settings (columns) the tables have for row `network` (in each test group)."""
    from e2t.models import POSE_ONLY, family

    return [s for s in (*SETTINGS, "emg2tendon") if not (s == "emg2tendon" and (family(network) in POSE_ONLY or network == FLOOR))]


def _evaluate_unit(plan: Plan, network: str, group: str, bar=None, simulate: bool = True) -> dict:
    """{(setting, network, group): per-user frame or None or a note} for one row in one
    test group (the CLDM's outputs memoised across its cells). `simulate` False: the
    simulation columns say they need e2t.tendon.simulate (the parent had none)."""
    from e2t.learn import evaluate
    from e2t.models import POSE_ONLY, family

    sim = _simulator() if simulate else None
    n, g = network, group
    cells: dict = {}
    ev = dict(window=plan.eval_window, batch_size=plan.eval_batch)
    refs = _reference_means(plan) if n in REFERENCES else None

    def value(s: str):
        if n == FLOOR and s not in SIM_SETTINGS:
            return "—"
        if s in SIM_SETTINGS:
            if family(n) in POSE_ONLY or n.removesuffix("-small") == "tds-tracking":
                return "—"
            if sim is None:
                return NO_SIM

            def compute():
                if n == FLOOR:
                    m = None
                elif n == MEAN:
                    m = constant_predictor(refs["ctrl"], 16)
                else:
                    m = model(plan, "emg2tendon", n, bar)
                kw = {"progress": False} if "progress" in inspect.signature(sim).parameters else {}
                return sim(m, plan.store, split="test", generalization=g, **ev, **kw, **_sim_kw(plan, s))

            try:
                return _scores(plan, s, n, g, compute)
            except E2TError as e:  # e.g. a store without the simulation's start states: say so, retry next time
                return f"n/a (simulation: {e})"
        if n == MEAN:

            def compute():
                t = "emg2pose" if s == "two_step" else s
                const = constant_predictor(refs["ctrl"] if s == "emg2tendon" else refs["joint_angles"], 39 if s == "tendon2pose" else 16)
                return evaluate.evaluate(const, plan.store, t, split="test", generalization=g, device=plan.device, **ev)
        elif s == "two_step":

            def compute():
                chain = evaluate.two_step(model(plan, "emg2tendon", _first_step(n), bar), model(plan, "tendon2pose", n, bar))
                return evaluate.evaluate(chain, plan.store, "emg2pose", split="test", generalization=g, device=plan.device, **ev)
        else:

            def compute():
                return evaluate.evaluate(model(plan, s, n, bar), plan.store, s, split="test", generalization=g, device=plan.device, **ev)

        return _scores(plan, s, n, g, compute)

    for s in _unit_cells(n):
        if bar is not None:
            bar.set_postfix_str(f"{s} {n} {g}")
        cells[(s, n, g)] = value(s)
        if bar is not None:
            bar.update(1)
    return cells


class _QueueBar:
    """A worker's stand-in for the parent's progress bar: what it would show, sent on a queue."""

    def __init__(self, queue):
        self.queue = queue

    def update(self, n: int = 1) -> None:
        self.queue.put(("n", n))

    def set_postfix_str(self, text: str) -> None:
        self.queue.put(("s", text))


def _evaluate_worker(plan: Plan, network: str, group: str, simulate: bool, queue) -> dict:
    """One `--jobs` worker's unit of the evaluation, on `plan.threads` torch threads, its
    progress cell by cell on `queue`."""
    from e2t.learn.lightning import torch_threads

    try:
        with torch_threads(plan.threads):
            return _evaluate_unit(plan, network, group, _QueueBar(queue), simulate=simulate)
    except E2TError:
        raise
    except Exception as e:  # noqa: BLE001 - named and passed to the parent, which stops the run
        raise BenchmarkError(f"scoring {network} ({group}): {type(e).__name__}: {e}") from None


def _evaluate_all(plan: Plan, progress: bool, jobs: int = 1) -> dict:
    """{(setting, row, group): per-user frame or None or a note}; rows are the networks
    and the reference rows (`REFERENCES`). Every cell is scored on `plan.threads` torch
    threads (so its bits do not depend on the machine or on `jobs`), by row and test
    group: in this process, or with `jobs` > 1 in that many processes, the CLDM's rows
    (the slowest: sampling) first."""
    from tqdm import tqdm

    from e2t.learn.lightning import torch_threads

    units = [(n, g) for n in (*REFERENCES, *plan.networks) for g in GROUPS]
    total = sum(len(_unit_cells(n)) for n, _ in units)
    bar = tqdm(total=total, desc="benchmark", unit="cell", disable=not progress, file=sys.stderr, dynamic_ncols=True)
    cells: dict = {}
    _reference_means(plan)  # DIR/reference.json, written once before any worker reads it
    try:
        if jobs <= 1:
            with torch_threads(plan.threads):
                for n, g in units:
                    cells.update(_evaluate_unit(plan, n, g, bar))
        else:
            import concurrent.futures as cf
            import multiprocessing as mp

            order = sorted(units, key=lambda u: not u[0].startswith("cldm"))  # stable: the CLDM's first, the rest as the tables have them
            bare = dataclasses.replace(plan, loaded={})  # the models this process holds stay here
            ctx = mp.get_context("spawn")
            with ctx.Manager() as manager, cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
                queue = manager.Queue()
                simulate = _simulator() is not None  # as this process has it (a worker imports its own)
                pending = {pool.submit(_evaluate_worker, bare, n, g, simulate, queue) for n, g in order}

                def drain():
                    while not queue.empty():
                        kind, v = queue.get()
                        if kind == "n":
                            bar.update(v)
                        else:
                            bar.set_postfix_str(v)

                try:
                    while pending:
                        done, pending = cf.wait(pending, timeout=0.5, return_when=cf.FIRST_COMPLETED)
                        drain()
                        for f in done:
                            cells.update(f.result())
                    drain()
                except BaseException:
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
    finally:
        bar.close()
    return cells


# ---------------------------------------------------------------------------
# the tables


def _wilcoxon(a: pl.DataFrame, b: pl.DataFrame, metric: str) -> float:
    """Two-sided Wilcoxon signed-rank p-value between two rows' per-user scores,
    paired by user (NaN with fewer than two paired users or no difference)."""
    from scipy.stats import wilcoxon

    j = a.select("user", pl.col(metric).alias("a")).join(b.select("user", pl.col(metric).alias("b")), on="user").drop_nans().drop_nulls()
    if j.height < 2:
        return float("nan")
    d = j["a"].to_numpy() - j["b"].to_numpy()
    if np.all(d == 0):
        return float("nan")
    return float(wilcoxon(j["a"].to_numpy(), j["b"].to_numpy()).pvalue)


def _column(cells: dict, setting: str, group: str, nets, metric: str) -> list[dict]:
    """The rows of one column of a table: mean, std (across users, ddof 0), users,
    p-value against the best network, the share of the gap from the mean row closed,
    and whether the best is bold (better than every other row but the floor, p < 0.05)."""
    have = {n: cells.get((setting, n, group)) for n in nets}
    frames = {n: v for n, v in have.items() if isinstance(v, pl.DataFrame) and v.height}
    means = {n: float(np.nanmean(v[metric].to_numpy())) for n, v in frames.items()}
    contenders = {n: m for n, m in means.items() if n not in REFERENCES}
    best = min(contenders, key=contenders.get) if contenders else None
    ref = means.get(MEAN)
    floor = means.get(FLOOR, 0.0) if setting in SIM_SETTINGS else 0.0
    pvals = {n: (None if n == best or best is None else _wilcoxon(frames[n], frames[best], metric)) for n in frames}
    others = [n for n in frames if n not in (best, FLOOR)]
    bold = best is not None and bool(others) and all(pvals[n] is not None and not math.isnan(pvals[n]) and pvals[n] < 0.05 and means[n] > means[best] for n in others)
    rows = []
    for n in nets:
        v = have[n]
        row = {
            "group": group, "network": n, "setting": setting, "metric": metric, "mean": None, "std": None, "users": 0, "best": best,
            "p_vs_best": None, "gap_closed": None, "bold": False, "reference": n in REFERENCES, "note": "",
        }  # fmt: skip
        if isinstance(v, pl.DataFrame) and v.height:
            x = v[metric].to_numpy()
            row.update(mean=float(np.nanmean(x)), std=float(np.nanstd(x)), users=int(v.height))
            row["p_vs_best"] = pvals.get(n)
            if ref is not None and n != FLOOR and not math.isclose(ref, floor):
                row["gap_closed"] = (ref - row["mean"]) / (ref - floor)
            row["bold"] = bold and n == best
        elif isinstance(v, str):
            row["note"] = v
        elif (setting, n, group) in cells:
            row["note"] = "no test windows"
        else:
            row["note"] = "—"
        rows.append(row)
    return rows


def _cell(r: dict, digits: int) -> str:
    if r["mean"] is None:
        note = r["note"] or "—"
        return "n/a (simulation failed: see results.csv)" if note.startswith("n/a (simulation:") else note
    s = f"{r['mean']:.{digits}f} ± {r['std']:.{digits}f}"
    if r["bold"]:
        return f"**{s}**"
    if r["network"] == r["best"]:
        return s + " (best)"
    p = r["p_vs_best"]
    return s + (f" (p={p:.2g})" if p is not None and not math.isnan(p) else " (p n/a)")


SCHEMA = {
    "table": pl.Int64, "group": pl.String, "network": pl.String, "setting": pl.String, "metric": pl.String, "mean": pl.Float64,
    "std": pl.Float64, "users": pl.Int64, "best": pl.String, "p_vs_best": pl.Float64, "gap_closed": pl.Float64, "bold": pl.Boolean,
    "reference": pl.Boolean, "note": pl.String, "emg2pose_config": pl.String,
}  # fmt: skip


def tables(cells: dict, nets) -> tuple[pl.DataFrame, str, str]:
    """The long-format results, and Tables 1 and 2 as Markdown. `nets`: the rows (the
    reference rows `REFERENCES` are added first when they have cells)."""
    from e2t.models import emg2pose_config

    refs = [r for r in REFERENCES if r not in nets and any(k[1] == r for k in cells)]
    nets = (*refs, *nets)
    rows = []
    for g in GROUPS:
        for s in SETTINGS:
            rows += [{"table": 1, **r} for r in _column(cells, s, g, nets, "angle_mae_deg")]
        pose_nets = [n for n in nets if any((("emg2tendon", n, gg) in cells) for gg in GROUPS)]
        for m in CONTROL_METRICS:
            rows += [{"table": 2, **r} for r in _column(cells, "emg2tendon", g, pose_nets, m)]
    for r in rows:
        r["emg2pose_config"] = None if r["network"] in REFERENCES else emg2pose_config(r["network"])
    df = pl.DataFrame(rows, schema=SCHEMA)
    by = {(r["table"], r["group"], r["network"], r["setting"], r["metric"]): r for r in rows}
    t1 = ["| Test Set | Row | " + " | ".join(SETTINGS.values()) + " |", "| --- | --- | " + " | ".join("---" for _ in SETTINGS) + " |"]
    for g, gl in GROUPS.items():
        for i, n in enumerate(nets):
            t1.append(f"| {gl if i == 0 else ''} | {label(n)} | " + " | ".join(_cell(by[(1, g, n, s, "angle_mae_deg")], 1) for s in SETTINGS) + " |")
    t2 = ["| Test Set | Row | " + " | ".join(CONTROL_METRICS.values()) + " |", "| --- | --- | --- | --- |"]
    for g, gl in GROUPS.items():
        pose_nets = [n for n in nets if (2, g, n, "emg2tendon", "rmse") in by]
        for i, n in enumerate(pose_nets):
            t2.append(f"| {gl if i == 0 else ''} | {label(n)} | " + " | ".join(_cell(by[(2, g, n, "emg2tendon", m)], 3) for m in CONTROL_METRICS) + " |")
    return df, "\n".join(t1) + "\n", "\n".join(t2) + "\n"


TASK_LABELS = {"emg2pose": "sEMG -> pose", "emg2tendon": "sEMG -> controls", "tendon2pose": "controls -> pose"}
FIELD_LABELS = {"emg": "sEMG", "ctrl": "controls", "joint_angles": "joint angles"}


def _cldm_stages(plan: Plan, task_name: str, network: str, steps: int | None) -> tuple[str, str]:
    """A CLDM's training in the rows' legend, from its stage files in DIR/runs/cldm/:
    the diffusion model's steps and each autoencoder's steps and reconstruction R^2;
    and the diffusion model's best validation loss."""
    from e2t.learn.cldm_stages import stage_report
    from e2t.learn.tasks import task

    folder = plan.out / "runs" / "cldm" / network
    diff = stage_report(folder / f"{network}-{task_name}.pt") or {}
    steps = diff.get("step", steps)
    parts = [f"diffusion {steps:,} steps" if steps else "diffusion"]
    t = task(task_name)
    for field in (t.input, t.target):
        r = stage_report(folder / f"ae-{field}-{network}.pt") or {}
        if "r2" in r:
            parts.append(f"{FIELD_LABELS.get(field, field)} autoencoder {r.get('step', 0):,} steps, R^2 {r['r2']:.2f}")
    best = f"{diff['val_loss']:.4g} (diffusion)" if diff.get("val_loss") is not None else ""
    return "; ".join(parts), best


def rows_legend(plan: Plan, tasks) -> str:
    """How each row's models of `tasks` were trained, as a Markdown table read from DIR's
    checkpoints (parameters, windows, batch, learning rate, loss) and DIR/losses.json
    (steps, best validation loss): what a cell of the tables is the work of. No times:
    they are not a function of the inputs (DIR/losses.json has them).
    Models DIR lacks are left out; the reference rows are not trained."""
    from e2t.learn.checkpoint import load_checkpoint

    got = json.loads((plan.out / "losses.json").read_text()) if (plan.out / "losses.json").is_file() else {}
    lines = ["| Row | task | parameters | left context (samples) | windows: train / validation | batch | Adam lr | loss | trained | best val_loss |",
             "| --- | --- | ---: | ---: | --- | ---: | ---: | --- | --- | ---: |"]  # fmt: skip
    for n in plan.networks:
        for t in tasks:
            path = plan.out / "models" / t / f"{n}.pt"
            if not path.is_file():
                continue
            m, meta = load_checkpoint(path)
            params = sum(x.numel() for x in m.parameters())
            rec, note = meta.get("recipe") or {}, got.get(f"{t}/{n}", {})
            steps = note.get("steps")
            if n.startswith("cldm"):
                c = m.cfg
                ae = c.output_ae
                win = f"pieces of {c.sample_size} (latent {ae.latent} channels at 1/{ae.factor} the rate)"
                batch, lr = plan.train_kw.get("batch_size", ""), plan.cldm_lr if plan.cldm_lr is not None else "the paper's 1e-4"
                loss = f"autoencoders: squared error + KL; UNet: {c.prediction}; scored: {m.sampler.upper()} {m.steps} steps, mean of {plan.cldm_samples or m.samples} samples"
                trained, best = _cldm_stages(plan, t, n, steps)
            else:
                win = " / ".join(f"{rec[k]:,}" if isinstance(rec.get(k), int) else "?" for k in ("window", "val_window"))
                batch, lr = rec.get("batch_size", ""), rec.get("lr", "")
                lo = rec.get("loss") or {}
                if t == "emg2tendon":
                    loss = f"controls: {str(lo.get('control', rec.get('control_loss', '?'))).upper()}"
                else:
                    fw = lo.get("fingertip_weight") or 0
                    loss = f"L1 + {fw:g} x fingertip distance" if fw else "L1 (no fingertip term: no emg2pose checkout)"
                trained = f"{steps:,} steps" if steps else ""
                best = f"{note['best_val_loss']:.4g}" if note.get("best_val_loss") is not None else ""
            ctx = getattr(m, "left_context", 0)
            lines.append(f"| {label(n)} | {TASK_LABELS.get(t, t)} | {params:,} | {ctx:,} | {win} | {batch} | {lr} | {loss} | {trained} | {best} |")
    return "\n".join(lines) + "\n"


def figure(df: pl.DataFrame, path: Path, nets) -> Path | None:
    """Table 1 as grouped bars (mean ± std across users), one panel per test group."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    t1 = df.filter(pl.col("table") == 1)
    nets = [n for n in (*REFERENCES, *nets) if t1.filter(pl.col("network") == n).height]
    fig, axes = plt.subplots(1, len(GROUPS), figsize=(4.6 * len(GROUPS), 3.8), sharey=True, squeeze=False)
    width = 0.8 / max(1, len(nets))
    for ax, (g, gl) in zip(axes[0], GROUPS.items()):
        for k, n in enumerate(nets):
            sub = t1.filter((pl.col("group") == g) & (pl.col("network") == n))
            vals = [sub.filter(pl.col("setting") == s)["mean"].to_list() for s in SETTINGS]
            errs = [sub.filter(pl.col("setting") == s)["std"].to_list() for s in SETTINGS]
            y = [v[0] if v and v[0] is not None else np.nan for v in vals]
            e = [v[0] if v and v[0] is not None else 0.0 for v in errs]
            ax.bar(np.arange(len(SETTINGS)) + (k - (len(nets) - 1) / 2) * width, y, width, yerr=e, label=label(n), capsize=2, hatch="//" if n in REFERENCES else None)
        ax.set_xticks(np.arange(len(SETTINGS)), [s.replace(" ", "\n", 1).replace(" (", "\n(") for s in SETTINGS.values()], fontsize=6)
        ax.set_title(f"Test set: {gl}", fontsize=9)
    axes[0][0].set_ylabel("angular error (deg), mean ± std across users")
    axes[0][-1].legend(fontsize=5)
    fig.tight_layout()
    _write_atomic(path, lambda p: fig.savefig(p, dpi=120, format="png"))
    plt.close(fig)
    return path


def learning_curves(out: Path, path: Path) -> Path | None:
    """Every trained model's training loss (per step, smoothed) and validation loss
    (per epoch) from the runs' CSV logs, one panel per task."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    runs = out / "runs"
    # a panel per task with a CSV log (runs/cldm/, the CLDMs' stages, keeps none)
    tasks_ = sorted(p.name for p in runs.iterdir() if p.is_dir() and next(p.rglob("metrics.csv"), None)) if runs.is_dir() else []
    if not tasks_:
        return None
    fig, axes = plt.subplots(1, len(tasks_), figsize=(4.6 * len(tasks_), 3.6), squeeze=False)
    for ax, t in zip(axes[0], tasks_):
        for k, run in enumerate(sorted(p for p in (out / "runs" / t).iterdir() if p.is_dir())):
            logs = sorted(run.rglob("metrics.csv"))
            if not logs:
                continue
            frames = [pl.read_csv(f, infer_schema_length=10000) for f in logs]
            colour = f"C{k % 10}"
            for name, f in zip([p.relative_to(run).parts[0] if len(logs) > 1 else "" for p in logs], frames):
                tag = f"{run.name}{' ' + name if name and name != 'csv' else ''}"
                tl = next((c for c in ("train_loss_step", "train_loss") if c in f.columns), None)
                if tl is not None and "step" in f.columns:
                    d = f.select("step", tl).drop_nulls()
                    if d.height:
                        y = d[tl].to_numpy().astype(float)
                        w = max(1, len(y) // 30)
                        ys = np.convolve(y, np.ones(w) / w, mode="valid")
                        ax.plot(d["step"].to_numpy()[w - 1 :], ys, color=colour, lw=0.8, alpha=0.6)
                if "val_loss" in f.columns and "step" in f.columns:
                    d = f.select("step", "val_loss").drop_nulls()
                    if d.height:
                        ax.plot(d["step"].to_numpy(), d["val_loss"].to_numpy(), "o-", color=colour, ms=3, lw=1.2, label=tag)
        ax.set_title(f"{t}: train (thin, smoothed), validation (dots)", fontsize=8)
        ax.set_xlabel("step")
        ax.set_ylabel("loss")
        ax.set_yscale("log")
        ax.legend(fontsize=6)
    fig.tight_layout()
    _write_atomic(path, lambda p: fig.savefig(p, dpi=120, format="png"))
    plt.close(fig)
    return path


def run(
    store,
    out,
    *,
    quick: bool = False,
    preset: str | None = None,
    budget_minutes: float | None = None,
    nets: tuple[str, ...] | None = None,
    steps: int | None = None,
    accelerator: str = "auto",
    devices="auto",
    precision: str | None = "auto",
    workers: int = 0,
    eval_window: int | None = None,
    eval_batch: int = 8,
    reset_s: float = 5.0,
    control_loss: str | None = None,
    emg2pose: str | None = None,
    output_init: str | None = None,
    jobs: int = 1,
    threads: int = 1,
    progress: bool = True,
) -> dict[str, Path]:
    """Train what is missing, evaluate every cell, write the tables, the figure and the
    learning curves. `preset` ("cpu"): the small networks with `PRESETS`' settings;
    `budget_minutes`: the training's wall time, split evenly over the models still to
    train (Lightning's `max_time` per model), `jobs` of them at a time (`jobs` > 1: in
    that many processes, before the evaluation; `_train_parallel`), each on `threads`
    torch threads (the default 1: a model's bits are then the same on any machine and
    under any `jobs`; torch's own default, the machine's cores, would make them
    depend on the machine). Returns the paths written."""
    from e2t.learn.lightning import lightning_module

    lightning_module()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from e2t.models import network_names

    if preset is not None and preset not in PRESETS:
        raise BenchmarkError(f"unknown preset {preset!r}; presets: {', '.join(PRESETS)}")
    if quick and preset:
        raise BenchmarkError("--quick and --preset are two different runs: pick one")
    small = quick or preset is not None
    nets = tuple(nets) if nets else networks(small)
    unknown = [n for n in nets if n not in network_names()]
    if unknown:
        raise BenchmarkError(f"unknown network(s) {unknown}; networks: {', '.join(network_names())}")
    if not reset_s > 0:
        raise BenchmarkError(f"the simulation's reset period must be > 0 s, got {reset_s}")
    if not (isinstance(jobs, int) and jobs >= 1):
        raise BenchmarkError(f"--jobs must be a whole number >= 1, got {jobs!r}")
    if not (isinstance(threads, int) and threads >= 1):
        raise BenchmarkError(f"--threads must be a whole number >= 1, got {threads!r}")
    kw: dict = {"accelerator": accelerator, "devices": devices, "precision": precision, "workers": workers}
    if control_loss is not None:
        kw["control_loss"] = control_loss
    if emg2pose is not None:
        kw["emg2pose"] = emg2pose
    if output_init is not None:
        kw["output_init"] = output_init
    ew = eval_window
    plan_kw: dict = {}  # the preset's settings of the plan (Plan.cldm_lr, Plan.cldm_samples, Plan.per_network)
    if quick:
        kw.update(window=600, val_window=1000, batch_size=4, epochs=10**6, patience=NO_EARLY_STOP, max_steps=steps or 3)
        ew = ew or 1000
    elif preset is not None:
        p, plan_kw = preset_settings(preset, budget=budget_minutes is not None, steps=steps)
        preset_ew = p.pop("eval_window")
        ew = ew or preset_ew
        kw.update(p)
    elif steps is not None:
        kw["max_steps"] = steps
    if budget_minutes is not None:
        if not budget_minutes > 0:
            raise BenchmarkError(f"--budget must be > 0 minutes, got {budget_minutes}")
        kw["max_time_s"] = _share_seconds(out, nets, budget_minutes, jobs)
    dev = None
    try:
        import torch

        dev = "cuda" if accelerator in ("auto", "gpu", "cuda") and torch.cuda.is_available() else None
    except ImportError:
        pass
    plan = Plan(
        str(store), out, nets, quick, {k: v for k, v in kw.items() if k != "max_time_s"}, ew or 10000, eval_batch, dev,
        reset_s=float(reset_s), use_config=not small, max_time_s=kw.get("max_time_s"), threads=threads, **plan_kw,
    )  # fmt: skip
    (out / "benchmark.json").write_text(json.dumps({
        "store": str(store), "networks": list(nets), "quick": quick, "preset": preset, "budget_minutes": budget_minutes,
        "train": {k: v for k, v in kw.items() if k != "devices"}, "train_threads": threads, "eval_window": plan.eval_window, **plan_kw,
        "simulation": {"two_step_sim": f"protocol run, reset every {plan.reset_s:g} s", "two_step_sim_run": "protocol run, reset once per run"},
        "std": "across users, population (ddof 0)",
    }, indent=1))  # fmt: skip
    if jobs > 1:
        _train_parallel(plan, jobs, progress)
    cells = _evaluate_all(plan, progress, jobs)
    df, t1, t2 = tables(cells, nets)
    paths = {"csv": out / "results.csv", "table1_md": out / "table1.md", "table2_md": out / "table2.md", "table1_csv": out / "table1.csv", "table2_csv": out / "table2.csv"}
    _write_atomic(paths["csv"], lambda p: df.write_csv(p))
    for k in (1, 2):
        _write_atomic(paths[f"table{k}_csv"], lambda p, k=k: df.filter(pl.col("table") == k).drop("table").write_csv(p))
    head = (
        "mean ± std across users (std: population, ddof 0); **bold**: the best network of its column when better than every other row "
        "(the floor excepted) by a two-sided Wilcoxon signed-rank test across users, p < 0.05; (best): the best network, not significantly so; "
        "(p=): the test against the best network. Reference rows: the training split's per-channel mean as a predictor, and in the simulation "
        "columns the recorded controls simulated under the same protocol (the floor). results.csv: gap_closed = (mean row - cell) / (mean row - floor).\n\n"
    )
    sim_note = f"Simulation: the model predicts each valid run whole; MyoHand starts from the recorded state at its first frame and is reset to the recorded state every {plan.reset_s:g} s, or once per run.\n\n"
    head1 = "Table 1: angular error (degrees, lower is better), " + head + sim_note
    head2 = "Table 2: sEMG -> tendon controls, RMSE and MAE, " + head
    how = ("\nHow each row's models were trained (DIR/models, DIR/losses.json; left context: the samples before a window's first output "
           "that the network reads, 0 for one that sees its window whole, NeuroPose and the CLDM's pieces):\n\n")
    legend1, legend2 = rows_legend(plan, ("emg2pose", "tendon2pose", "emg2tendon")), rows_legend(plan, ("emg2tendon",))
    _write_atomic(paths["table1_md"], lambda p: Path(p).write_text(head1 + t1 + how + legend1))
    _write_atomic(paths["table2_md"], lambda p: Path(p).write_text(head2 + t2 + how + legend2))
    fig = figure(df, out / "table1.png", nets)
    if fig is not None:
        paths["figure"] = fig
    curves = learning_curves(out, out / "curves.png")
    if curves is not None:
        paths["curves"] = curves
    return paths


def preset_settings(preset: str, *, budget: bool = False, steps: int | None = None) -> tuple[dict, dict]:
    """A preset's training settings (for `e2t.learn.fit.fit`, with its `eval_window`) and its
    settings of the plan: the CLDM's (`Plan.cldm_lr`, `Plan.cldm_samples`) and single
    networks' own (`Plan.per_network`). `steps` replaces its
    `max_steps`; under a time budget (`budget`) it has none, and no early stopping: the
    budget bounds the training, and the best checkpoint on `val_loss` picks the model.
    Time a model hands back goes to no other model, and a noisy validation loss stopped
    vemg2pose's decoder before it learnt (tendon -> pose: best val 0.326 at step 128,
    stopped at step 1,160; trained its whole 353 s, 0.287; docs/benchmarks.md)."""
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


def _models_to_train(out: Path, nets) -> list[tuple[str, str]]:
    """(task, network) pairs the grid needs that DIR has no finished model of."""
    from e2t.models import POSE_ONLY, family, needs_initial_pose

    need = set()
    for n in nets:
        if not (family(n) in POSE_ONLY or needs_initial_pose(n)):
            need.add(("emg2tendon", n))
        need.add(("emg2pose", n))
        need.add(("tendon2pose", n))
        need.add(("emg2tendon", _first_step(n)))
    return sorted(p for p in need if not (out / "models" / p[0] / f"{p[1]}.pt").is_file())


def _stages_to_train(out: Path, nets) -> int:
    """What `--budget` is split over: each regressor still to train, and each stage of
    the CLDMs still to train (a diffusion model per task, and each autoencoder its
    tasks share, once)."""
    from e2t.learn.tasks import task

    todo = _models_to_train(out, nets)
    n = sum(1 for _, net in todo if not net.startswith("cldm"))
    for net in {net for _, net in todo if net.startswith("cldm")}:
        tasks = [t for t, m in todo if m == net]
        aes = {f for t in tasks for f in (task(t).input, task(t).target)}
        done = {f for f in aes if (out / "runs" / "cldm" / net / f"ae-{f}-{net}.pt").is_file()}
        n += len(tasks) + len(aes - done)
    return n


def _share_seconds(out: Path, nets, budget_minutes: float, jobs: int = 1) -> float:
    """Each stage's training time: `budget_minutes` of wall time, `jobs` stages at a
    time, split evenly over the stages still to train; no longer than lets the CLDM's
    stages (run in turn in one process) finish within the budget."""
    stages = max(1, _stages_to_train(out, nets))
    per = budget_minutes * 60.0 * min(jobs, stages) / stages
    regressors = sum(1 for _, n in _models_to_train(out, nets) if not n.startswith("cldm"))
    cldm_stages = stages - regressors
    if jobs > 1 and cldm_stages > 0:
        per = min(per, budget_minutes * 60.0 / cldm_stages)
    return per


def _timer(seconds: float):
    """Lightning's Timer: stop a model's training after `seconds`."""
    from lightning.pytorch.callbacks import Timer

    return Timer(duration={"seconds": float(seconds)}, interval="step")


__all__ = ["BenchmarkError", "PRESETS", "constant_predictor", "figure", "learning_curves", "networks", "run", "tables", "training_mean"]
