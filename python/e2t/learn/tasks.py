"""The emg2tendon paper's benchmark tasks and their metrics.

Three regressions (paper, "Networks Training"): joint angles from sEMG (`emg2pose`),
muscle controls from sEMG (`emg2tendon`), joint angles from muscle controls
(`tendon2pose`). Each names the loader fields it reads (`e2t.loader.WindowDataset`),
the mask of valid samples, and its metrics: the angular mean absolute error in degrees
for poses (as emg2pose computes it: over valid samples and all 20 joints), RMSE and MAE
for controls (which lie in [0, 1]). Scores are reported per user and as the mean and
standard deviation across users, as the paper's tables are. Plain numpy: no torch.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import polars as pl


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    input: str  # loader field
    target: str  # loader field
    mask: str  # loader field: samples that count
    in_channels: int
    out_channels: int
    bounded: bool  # targets in [0, 1]
    metrics: tuple[str, ...]
    description: str


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task("emg2pose", "emg", "joint_angles", "no_ik_failure", 16, 20, False, ("angle_mae_deg",), "joint angles from sEMG"),
        Task("emg2tendon", "emg", "ctrl", "tendon_valid", 16, 39, True, ("rmse", "mae"), "MyoHand muscle controls from sEMG"),
        Task("tendon2pose", "ctrl", "joint_angles", "tendon_valid", 39, 20, False, ("angle_mae_deg",), "joint angles from muscle controls"),
    )
}


def task(name: str) -> Task:
    """The task of that name (`emg2pose`, `emg2tendon` or `tendon2pose`); ValueError for another."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; tasks: {', '.join(TASKS)}") from None


def _masked(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, int]:
    """Errors (N, C, T) at the masked samples, flattened, and their sample count."""
    pred, target = np.asarray(pred, dtype=np.float64), np.asarray(target, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if pred.shape != target.shape or pred.ndim != 3 or mask.shape != (pred.shape[0], pred.shape[2]):
        raise ValueError(f"pred and target must be (N, C, T) and mask (N, T); got {pred.shape}, {target.shape}, {mask.shape}")
    err = (pred - target).transpose(0, 2, 1)[mask]  # (samples, C)
    return err, int(mask.sum())


def window_sums(name: str, pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    """Per window: counts and error sums from which any of the task's metrics follow
    when pooled over windows (so scores pool exactly over users and splits)."""
    pred, target = np.asarray(pred, dtype=np.float64), np.asarray(target, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    _masked(pred, target, mask)  # shape checks
    d = np.where(mask[:, None, :], pred - target, 0.0)  # NaN targets outside the mask stay out
    n = mask.sum(axis=1).astype(np.float64) * pred.shape[1]
    return {"values": n, "abs": np.abs(d).sum(axis=(1, 2)), "sq": (d**2).sum(axis=(1, 2))}


def scores(name: str, sums: dict[str, np.ndarray]) -> dict[str, float]:
    """The task's metrics from pooled `window_sums`."""
    t = task(name)
    n = float(np.sum(sums["values"]))
    if n == 0:
        return {m: float("nan") for m in t.metrics}
    out = {}
    for m in t.metrics:
        if m == "angle_mae_deg":
            out[m] = float(np.degrees(np.sum(sums["abs"]) / n))
        elif m == "mae":
            out[m] = float(np.sum(sums["abs"]) / n)
        elif m == "rmse":
            out[m] = float(np.sqrt(np.sum(sums["sq"]) / n))
    return out


def report(name: str, users: list[str], sums: dict[str, np.ndarray]) -> tuple[pl.DataFrame, dict[str, float]]:
    """Per-user scores (a Polars frame, one row per user) and their mean and standard
    deviation across users (`<metric>` and `<metric>_std`), plus the pooled scores
    (`pooled_<metric>`)."""
    t = task(name)
    users_arr = np.asarray(users)
    rows = []
    for u in sorted(set(users)):
        sel = users_arr == u
        rows.append({"user": u, "windows": int(sel.sum()), **scores(name, {k: v[sel] for k, v in sums.items()})})
    per_user = pl.DataFrame(rows, schema={"user": pl.String, "windows": pl.Int64, **{m: pl.Float64 for m in t.metrics}})
    summary: dict[str, float] = {}
    for m in t.metrics:
        v = per_user[m].drop_nans().to_numpy() if per_user.height else np.zeros(0)
        summary[m] = float(v.mean()) if len(v) else float("nan")
        summary[f"{m}_std"] = float(v.std()) if len(v) else float("nan")
    for m, v in scores(name, sums).items():
        summary[f"pooled_{m}"] = v
    return per_user, summary


__all__ = ["TASKS", "Task", "report", "scores", "task", "window_sums"]
