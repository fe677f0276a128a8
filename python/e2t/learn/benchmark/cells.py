"""The benchmark's cells: the trained model of each (task, network) (`model`: loaded from
DIR, or trained, resumed and saved; in `--jobs` processes: `train_parallel`), and
every cell's per-user scores (`evaluate_all`), each cached in DIR as it is written."""

from __future__ import annotations

import dataclasses
import inspect
import json
import sys
from pathlib import Path

import numpy as np
import polars as pl

from e2t.errors import BenchmarkError, E2TError
from e2t.learn.benchmark.plan import (
    FLOOR, GROUPS, MEAN, NO_SIM, REFERENCES, SETTINGS, SIM_SETTINGS, Plan, first_step, models_to_train, timer, train_kw,
    write_atomic,
)  # fmt: skip
from e2t.learn.data import training_mean


def _simulator():
    import importlib

    try:
        simulate = importlib.import_module("e2t.learn.sim_eval")
    except ImportError:
        return None
    return getattr(simulate, "evaluate_simulated", None)


class Memo:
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
    outputs memoised (`Memo`)."""
    from e2t.learn import checkpoint, fit, lightning

    path = plan.out / "models" / task_name / f"{network}.pt"
    if network.startswith("cldm"):
        kept = plan.loaded.get((task_name, network))
        if kept is None and path.is_file():
            kept = plan.loaded[(task_name, network)] = checkpoint.load(path)[0]
            if plan.cldm_samples is not None and hasattr(kept, "set_sampler"):
                kept.set_sampler(kept.sampler, kept.steps, kept.seed, plan.cldm_samples)
            kept.forward = Memo(kept.forward)
        if kept is not None:
            return kept
    if path.is_file():
        return checkpoint.load(path)[0]
    if bar is not None:
        bar.set_postfix_str(f"training {task_name} {network}")
    kw = train_kw(network, task_name, plan)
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
        kw["callbacks"] = (timer(plan.max_time_s),)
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
        write_atomic(path, lambda p: Path(p).write_text(json.dumps(got, indent=1)))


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


def training_groups(todo: list[tuple[str, str]]) -> list[list[tuple[str, str]]]:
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


def train_parallel(plan: Plan, jobs: int, progress: bool) -> None:
    """Train every model the grid still needs, `jobs` processes at a time (each on
    `plan.threads` torch threads), before the evaluation. A failed model stops the
    run with its name; the models already saved are kept (a rerun resumes)."""
    import concurrent.futures as cf
    import multiprocessing as mp

    from tqdm import tqdm

    todo = models_to_train(plan.out, plan.networks)
    if not todo:
        return
    bar = tqdm(total=len(todo), desc="training", unit="model", disable=not progress, file=sys.stderr, dynamic_ncols=True)
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_train_group, plan, g) for g in training_groups(todo)]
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
    write_atomic(path, lambda p: Path(p).write_text(json.dumps({k: v.tolist() for k, v in got.items()})))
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
        write_atomic(empty, lambda p: Path(p).write_text(why))
        return None
    write_atomic(path, lambda p: per_user.write_parquet(p))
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
                chain = evaluate.two_step(model(plan, "emg2tendon", first_step(n), bar), model(plan, "tendon2pose", n, bar))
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


def evaluate_all(plan: Plan, progress: bool, jobs: int = 1) -> dict:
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


__all__ = ["Memo", "constant_predictor", "evaluate_all", "model", "train_parallel", "training_groups"]
