"""Training and evaluating the benchmark regressors from an e2t store (PyTorch).

`fit` trains an `e2t.models.tds.Regressor` on a split through `WindowDataset` and a
`DataLoader`; `evaluate` scores a model on a split or a test generalization group, per
user (`e2t.tasks`). Windows carry the network's left context as padding, so every
target sample of a window gets a prediction; loss and metrics count only the task's
valid samples. The loss is the task's metric made differentiable: L1 for joint angles
(the angular MAE), mean squared error for controls (the RMSE).

PyTorch is needed here and nowhere else in e2t (`pip install torch`).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

from e2t.errors import E2TError
from e2t.tasks import Task, report, task, window_sums


class TrainError(E2TError):
    """Training or evaluation cannot run as asked (no torch, no windows, bad checkpoint)."""


def _torch():
    try:
        import torch
    except ImportError:
        raise TrainError("training needs PyTorch, which is not installed: pip install torch (or e2t[models])") from None
    return torch


@dataclasses.dataclass
class FitResult:
    model: object  # e2t.models.tds.Regressor
    task: Task
    losses: list[float]  # every step's
    epochs: int
    seconds: float
    windows: int  # per epoch


def _dataset(store, t: Task, split, generalization, window: int, left: int, seed: int, jitter: bool, storage_options=None):
    from e2t.loader import WindowDataset

    try:
        ds = WindowDataset(
            store, split, generalization, window=window, padding=(left, 0), jitter=jitter, seed=seed,
            fields=(t.input, t.target, t.mask), storage_options=storage_options,
        )  # fmt: skip
    except ValueError as e:
        raise TrainError(str(e)) from None
    if len(ds) == 0:
        raise TrainError(f"{ds.url}: no windows of {window} samples (+{left} of context) in split {split!r}" + (f", group {generalization!r}" if generalization else ""))
    return ds


def _loss(torch, t: Task, pred, target, mask):
    m = mask[:, None, :].to(torch.bool)
    d = torch.where(m, pred - target, torch.zeros((), dtype=pred.dtype))  # NaN targets outside the mask stay out
    denom = (m.sum() * pred.shape[1]).clamp(min=1)
    return (d.abs().sum() if not t.bounded else (d**2).sum()) / denom


def fit(
    store,
    task_name: str = "emg2tendon",
    *,
    network: str = "tds",
    split: str = "train",
    window: int = 4000,
    epochs: int = 10,
    batch_size: int = 32,
    lr: float = 1e-3,
    grad_clip: float = 1.0,
    workers: int = 0,
    seed: int = 0,
    max_steps: int | None = None,
    progress: bool = True,
) -> FitResult:
    """Train a network for `task_name` on `split` of `store` (a path, URL or open
    store). `network`: a name of `e2t.models.NETWORKS` (default: emg2pose's TDS). Adam at `lr`,
    gradient norm clipped to `grad_clip`, jittered windows of `window` samples (plus
    the network's left context), shuffled each epoch; `workers` DataLoader processes
    (spawn). Returns the trained model and every step's loss."""
    torch = _torch()
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from e2t.models import build

    t = task(task_name)
    torch.manual_seed(seed)
    try:
        model = build(network, t)
    except ValueError as e:
        raise TrainError(str(e)) from None
    left = model.left_context
    ds = _dataset(store, t, split, None, window, left, seed, jitter=True)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    losses: list[float] = []
    t0 = time.perf_counter()
    done = 0
    total = epochs * math.ceil(len(ds) / batch_size)
    if max_steps is not None:
        total = min(total, max_steps)
    bar = tqdm(total=total, unit="step", desc=f"train {t.name}", disable=not progress, dynamic_ncols=True, file=sys.stderr)
    model.train()
    for epoch in range(epochs):
        ds.set_epoch(epoch)
        loader = DataLoader(
            ds, batch_size=batch_size, shuffle=True, generator=gen, num_workers=workers,
            multiprocessing_context="spawn" if workers else None,
        )  # fmt: skip
        for batch in loader:
            x = batch[t.input]
            y, m = batch[t.target][..., left:], batch[t.mask][..., left:]
            loss = _loss(torch, t, model(x), y, m)
            opt.zero_grad()
            loss.backward()
            if grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
            opt.step()
            losses.append(float(loss.item()))
            done += 1
            bar.update(1)
            bar.set_postfix(epoch=epoch, loss=f"{losses[-1]:.4g}")
            if max_steps is not None and done >= max_steps:
                break
        if max_steps is not None and done >= max_steps:
            break
    bar.close()
    model.eval()
    return FitResult(model=model, task=t, losses=losses, epochs=epoch + 1, seconds=time.perf_counter() - t0, windows=len(ds))


def evaluate(model, store, task_name: str, *, split: str = "test", generalization: str | None = None, window: int = 10000, batch_size: int = 8):
    """Scores of `model` on every window of `window` samples of a split (or test group,
    `generalization`): a per-user Polars frame and the summary (the metrics' mean and
    std across users, and pooled over all windows)."""
    torch = _torch()
    from e2t.store import Store, open_store

    t = task(task_name)
    st = store if isinstance(store, Store) else open_store(store)
    ds = _dataset(st, t, split, generalization, window, model.left_context, 0, jitter=False)
    user_of = dict(zip(st.manifest["filename"].to_list(), st.manifest["user"].to_list()))
    left = model.left_context
    sums: dict[str, list] = {"values": [], "abs": [], "sq": []}
    users: list[str] = []
    model.eval()
    with torch.no_grad():
        for b in ds.batches(batch_size, shuffle=False):
            pred = model(torch.from_numpy(b[t.input])).numpy()
            s = window_sums(t.name, pred, b[t.target][..., left:], b[t.mask][..., left:])
            for k in sums:
                sums[k].append(s[k])
            users += [user_of[n] for n in b["session"]]
    return report(t.name, users, {k: np.concatenate(v) for k, v in sums.items()})


def save(result_or_model, path, task_name: str | None = None) -> Path:
    """A checkpoint: the weights, the task and the network's configuration."""
    torch = _torch()
    model = getattr(result_or_model, "model", result_or_model)
    name = task_name or result_or_model.task.name
    path = Path(path)
    from e2t.models import describe

    torch.save({"format": "e2t-model/1", "task": name, "network": describe(model), "state": model.state_dict()}, path)
    return path


def load(path):
    """(model, task name) from a checkpoint written by `save`."""
    torch = _torch()
    from e2t.models import from_description

    import pickle

    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, ValueError, EOFError, pickle.UnpicklingError) as e:
        raise TrainError(f"{path}: not a readable checkpoint ({e})") from None
    if not isinstance(ck, dict) or ck.get("format") != "e2t-model/1":
        raise TrainError(f"{path}: not an e2t model checkpoint")
    t = task(ck["task"])
    try:
        model = from_description(ck["network"])
        model.load_state_dict(ck["state"])
    except (KeyError, ValueError, RuntimeError) as e:
        raise TrainError(f"{path}: the checkpoint does not describe a network e2t builds ({e})") from None
    model.eval()
    return model, t.name


__all__ = ["FitResult", "TrainError", "evaluate", "fit", "load", "save", "two_step"]


# ---------------------------------------------------------------------------
# the command line


def _cmd_train(args) -> int:
    from e2t.models import count_parameters

    res = fit(
        args.store, args.task, network=args.network, split=args.split, window=args.window, epochs=args.epochs,
        batch_size=args.batch_size, lr=args.lr, workers=args.workers, seed=args.seed, max_steps=args.max_steps,
        progress=not args.quiet,
    )  # fmt: skip
    path = save(res, args.output)
    k = max(1, len(res.losses) // 10)
    print(
        f"{res.task.name}: {args.network} ({count_parameters(res.model):,} parameters, left context {res.model.left_context} samples), "
        f"{len(res.losses)} steps over {res.epochs} epoch(s) of {res.windows} windows in {res.seconds:.0f} s; "
        f"loss {np.mean(res.losses[:k]):.4g} -> {np.mean(res.losses[-k:]):.4g}; saved {path}"
    )
    return 0


def two_step(first, second):
    """The paper's two-step regression: an `emg2tendon` model, then a `tendon2pose`
    model on its predicted controls; score it as the `emg2pose` task."""
    _torch()
    from e2t.models.chain import Chain

    return Chain(first, second)


def _cmd_evaluate(args) -> int:
    model, name = load(args.model)
    if args.then is not None:
        second, name2 = load(args.then)
        if (name, name2) != ("emg2tendon", "tendon2pose"):
            raise TrainError(f"a two-step evaluation chains an emg2tendon model and a tendon2pose model, got {name} then {name2}")
        model, name = two_step(model, second), "emg2pose"
    per_user, summary = evaluate(model, args.store, name, split=args.split, generalization=args.generalization, window=args.window, batch_size=args.batch_size)
    import polars as pl

    with pl.Config(tbl_rows=-1, tbl_hide_dataframe_shape=True, float_precision=4):
        print(per_user)
    t = task(name)
    where = args.split + (f"/{args.generalization}" if args.generalization else "")
    print(f"{name} on {where}, {per_user.height} users: " + ", ".join(f"{m} {summary[m]:.4g} +- {summary[m + '_std']:.4g} (pooled {summary['pooled_' + m]:.4g})" for m in t.metrics))
    return 0


def add_commands(sub) -> None:
    from e2t.tasks import TASKS

    tr = sub.add_parser("train", help="train a baseline regressor (TDS) on a store's split (needs PyTorch)")
    tr.add_argument("store")
    tr.add_argument("--task", choices=list(TASKS), default="emg2tendon", help="; ".join(f"{k}: {v.description}" for k, v in TASKS.items()))
    from e2t.models import NETWORKS

    tr.add_argument("--network", choices=list(NETWORKS), default="tds", help="; ".join(f"{k}: {v}" for k, v in NETWORKS.items()))
    tr.add_argument("--split", choices=("train", "val", "test"), default="train")
    tr.add_argument("--window", type=int, default=4000, help="target samples per window (the network's left context is added; default 4000)")
    tr.add_argument("--epochs", type=int, default=10)
    tr.add_argument("--batch-size", type=int, default=32)
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--max-steps", type=int, default=None)
    tr.add_argument("-o", "--output", default="model.pt", help="checkpoint file (default model.pt)")
    tr.add_argument("--quiet", action="store_true")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("evaluate", help="score a trained model on a split or test group, per user")
    ev.add_argument("store")
    ev.add_argument("model", help="checkpoint written by e2t train")
    ev.add_argument("then", nargs="?", default=None, help="a second checkpoint fed the first's output: emg2tendon then tendon2pose scores the two-step EMG -> tendon -> pose regression")
    ev.add_argument("--split", choices=("train", "val", "test"), default="test")
    ev.add_argument("--generalization", choices=("user", "stage", "user_stage"), default=None)
    ev.add_argument("--window", type=int, default=10000)
    ev.add_argument("--batch-size", type=int, default=8)
    ev.set_defaults(func=_cmd_evaluate)
