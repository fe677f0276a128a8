"""The paper's benchmark in one command: `e2t benchmark STORE --out DIR [--quick]`.

Trains what is missing (or reuses the finished checkpoints in DIR), evaluates every
network in every setting the paper reports on the three test groups, and writes
Table 1 (angular error, degrees: sEMG -> pose, tendon -> pose, two-step, two-step
simulation) and Table 2 (sEMG -> tendon: controls RMSE and MAE) in the paper's layout,
as Markdown and CSV, with Wilcoxon signed-rank p-values across users between each
network and the best of its column (scipy), and a figure.

DIR holds `models/<task>/<network>.pt` (e2t checkpoints, written whole or not at all),
`runs/<task>/<network>/` (Lightning checkpoints and logs; an interrupted training
resumes from its `last.ckpt`), `scores/<setting>/<network>/<group>.parquet` (per-user
scores, each written whole), and the tables and figure. A killed benchmark, started
again, picks up where it stopped.

`--quick` runs the whole grid with the small networks, tiny windows and a few steps
each: a check of the pipeline, not of the networks.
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

GROUPS = {"user": "User", "stage": "Stage", "user_stage": "User, Stage"}
SETTINGS = {"emg2pose": "sEMG-to-Pose", "tendon2pose": "Tendon-to-Pose", "two_step": "Two-Step", "two_step_sim": "Two-Step Simulation"}
CONTROL_METRICS = {"rmse": "RMSE", "mae": "MAE"}
FULL = ("sensingdynamics", "neuropose", "tds", "vemg2pose")
QUICK = tuple(f"{n}-small" for n in FULL)
LABELS = {"sensingdynamics": "SensingDynamics", "neuropose": "NeuroPose", "tds": "TDS", "vemg2pose": "vemg2pose", "cldm": "CLDM"}
NO_SIM = "n/a (needs e2t.simulate)"


class BenchmarkError(E2TError):
    """The benchmark cannot run as asked."""


@dataclasses.dataclass
class Plan:
    store: str
    out: Path
    networks: tuple[str, ...]
    quick: bool
    train_kw: dict  # for e2t.train.fit
    eval_window: int
    eval_batch: int
    device: str | None


def networks(quick: bool) -> tuple[str, ...]:
    """The grid's networks: the paper's baselines and vemg2pose, and the CLDM when
    `e2t.models.cldm` is importable."""
    from e2t.models import cldm_available

    base = QUICK if quick else FULL
    if cldm_available():
        base = base + (("cldm-small",) if quick else ("cldm",))
    return base


def label(network: str) -> str:
    from e2t.models import family

    lab = LABELS.get(family(network), network)
    return lab + (" (small)" if network.endswith("-small") else "")


def _first_step(network: str) -> str:
    """The emg2tendon network of a two-step chain: the network's own, or TDS's for
    pose-only networks (vemg2pose is TDS features with a pose decoder)."""
    from e2t.models import POSE_ONLY, family

    if family(network) in POSE_ONLY:
        return "tds-small" if network.endswith("-small") else "tds"
    return network


def _simulator():
    import importlib

    try:
        simulate = importlib.import_module("e2t.sim_eval")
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
    from e2t.train import RECIPE_KEYS, Recipe, experiments

    kw = Recipe().to_dict()
    if not plan.quick:
        exp = experiments().get(f"{task_name}-{family(network)}", {})
        kw.update({k: v for k, v in exp.items() if k in RECIPE_KEYS})
    kw.update(plan.train_kw)
    return kw


def model(plan: Plan, task_name: str, network: str, bar=None):
    """The trained model for (task, network): loaded from DIR, or trained (resuming an
    interrupted run) and saved."""
    from e2t import train

    path = plan.out / "models" / task_name / f"{network}.pt"
    if path.is_file():
        return train.load(path)[0]
    if bar is not None:
        bar.set_postfix_str(f"training {task_name} {network}")
    kw = _train_kw(network, task_name, plan)
    res = train.train_network(plan.store, task_name, network, plan.out / "runs" / task_name / network, progress=False, **kw)
    if res.is_global_zero:
        train.save(res, path, task_name, network=network)
    return res.model


def _scores(plan: Plan, setting: str, network: str, group: str, compute):
    """Per-user scores of one cell, cached in DIR/scores (None: no windows)."""
    path = plan.out / "scores" / setting / network / f"{group}.parquet"
    empty = path.with_suffix(".empty")
    if path.is_file():
        return pl.read_parquet(path)
    if empty.is_file():
        return None
    from e2t.train import TrainError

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


def _evaluate_all(plan: Plan, progress: bool) -> dict:
    """{(setting, network, group): per-user frame or None or NO_SIM}."""
    from tqdm import tqdm

    from e2t import train
    from e2t.models import POSE_ONLY, family

    sim = _simulator()
    cells: dict = {}
    jobs = []
    for n in plan.networks:
        for g in GROUPS:
            for s in (*SETTINGS, "emg2tendon"):
                if s == "emg2tendon" and family(n) in POSE_ONLY:
                    continue
                jobs.append((s, n, g))
    bar = tqdm(jobs, desc="benchmark", unit="cell", disable=not progress, file=sys.stderr, dynamic_ncols=True)
    ev = dict(window=plan.eval_window, batch_size=plan.eval_batch)
    for s, n, g in bar:
        bar.set_postfix_str(f"{s} {n} {g}")
        if s == "two_step_sim":
            if family(n) in POSE_ONLY:
                cells[(s, n, g)] = "—"
                continue
            if sim is None:
                cells[(s, n, g)] = NO_SIM
                continue

            def compute(n=n, g=g):
                m = model(plan, "emg2tendon", n, bar)
                kw = {"progress": False} if "progress" in inspect.signature(sim).parameters else {}
                return sim(m, plan.store, split="test", generalization=g, **ev, **kw)
        elif s == "two_step":

            def compute(n=n, g=g):
                chain = train.two_step(model(plan, "emg2tendon", _first_step(n), bar), model(plan, "tendon2pose", n, bar))
                return train.evaluate(chain, plan.store, "emg2pose", split="test", generalization=g, device=plan.device, **ev)
        else:

            def compute(s=s, n=n, g=g):
                return train.evaluate(model(plan, s, n, bar), plan.store, s, split="test", generalization=g, device=plan.device, **ev)

        if s == "two_step_sim":
            try:
                cells[(s, n, g)] = _scores(plan, s, n, g, compute)
            except E2TError as e:  # e.g. a store without the simulation's start states: say so, retry next time
                cells[(s, n, g)] = f"n/a (simulation: {e})"
        else:
            cells[(s, n, g)] = _scores(plan, s, n, g, compute)
    bar.close()
    return cells


# ---------------------------------------------------------------------------
# the tables


def _wilcoxon(a: pl.DataFrame, b: pl.DataFrame, metric: str) -> float:
    """Two-sided Wilcoxon signed-rank p-value between two networks' per-user scores,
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
    """The rows of one column of a table: mean, std, users, p-value against the best."""
    have = {n: cells.get((setting, n, group)) for n in nets}
    frames = {n: v for n, v in have.items() if isinstance(v, pl.DataFrame) and v.height}
    means = {n: float(np.nanmean(v[metric].to_numpy())) for n, v in frames.items()}
    best = min(means, key=means.get) if means else None
    rows = []
    for n in nets:
        v = have[n]
        row = {"group": group, "network": n, "setting": setting, "metric": metric, "mean": None, "std": None, "users": 0, "best": best, "p_vs_best": None, "note": ""}
        if isinstance(v, pl.DataFrame) and v.height:
            x = v[metric].to_numpy()
            row.update(mean=float(np.nanmean(x)), std=float(np.nanstd(x)), users=int(v.height))
            row["p_vs_best"] = None if n == best else _wilcoxon(v, frames[best], metric)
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
    if r["network"] == r["best"]:
        return f"**{s}**"
    p = r["p_vs_best"]
    return s + (f" (p={p:.2g})" if p is not None and not math.isnan(p) else " (p n/a)")


def tables(cells: dict, nets) -> tuple[pl.DataFrame, str, str]:
    """The long-format results, and Tables 1 and 2 as Markdown."""
    rows = []
    for g in GROUPS:
        for s in SETTINGS:
            rows += [{"table": 1, **r} for r in _column(cells, s, g, nets, "angle_mae_deg")]
        pose_nets = [n for n in nets if any((("emg2tendon", n, gg) in cells) for gg in GROUPS)]
        for m in CONTROL_METRICS:
            rows += [{"table": 2, **r} for r in _column(cells, "emg2tendon", g, pose_nets, m)]
    df = pl.DataFrame(rows, schema={"table": pl.Int64, "group": pl.String, "network": pl.String, "setting": pl.String, "metric": pl.String, "mean": pl.Float64, "std": pl.Float64, "users": pl.Int64, "best": pl.String, "p_vs_best": pl.Float64, "note": pl.String})
    by = {(r["table"], r["group"], r["network"], r["setting"], r["metric"]): r for r in rows}
    t1 = ["| Test Set | Network | " + " | ".join(SETTINGS.values()) + " |", "| --- | --- | " + " | ".join("---" for _ in SETTINGS) + " |"]
    for g, gl in GROUPS.items():
        for i, n in enumerate(nets):
            t1.append(f"| {gl if i == 0 else ''} | {label(n)} | " + " | ".join(_cell(by[(1, g, n, s, "angle_mae_deg")], 1) for s in SETTINGS) + " |")
    t2 = ["| Test Set | Network | " + " | ".join(CONTROL_METRICS.values()) + " |", "| --- | --- | --- | --- |"]
    for g, gl in GROUPS.items():
        pose_nets = [n for n in nets if (2, g, n, "emg2tendon", "rmse") in by]
        for i, n in enumerate(pose_nets):
            t2.append(f"| {gl if i == 0 else ''} | {label(n)} | " + " | ".join(_cell(by[(2, g, n, "emg2tendon", m)], 3) for m in CONTROL_METRICS) + " |")
    return df, "\n".join(t1) + "\n", "\n".join(t2) + "\n"


def figure(df: pl.DataFrame, path: Path, nets) -> Path | None:
    """Table 1 as grouped bars (mean ± std across users), one panel per test group."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    t1 = df.filter(pl.col("table") == 1)
    fig, axes = plt.subplots(1, len(GROUPS), figsize=(4.2 * len(GROUPS), 3.6), sharey=True, squeeze=False)
    width = 0.8 / max(1, len(nets))
    for ax, (g, gl) in zip(axes[0], GROUPS.items()):
        for k, n in enumerate(nets):
            sub = t1.filter((pl.col("group") == g) & (pl.col("network") == n))
            vals = [sub.filter(pl.col("setting") == s)["mean"].to_list() for s in SETTINGS]
            errs = [sub.filter(pl.col("setting") == s)["std"].to_list() for s in SETTINGS]
            y = [v[0] if v and v[0] is not None else np.nan for v in vals]
            e = [v[0] if v and v[0] is not None else 0.0 for v in errs]
            ax.bar(np.arange(len(SETTINGS)) + (k - (len(nets) - 1) / 2) * width, y, width, yerr=e, label=label(n), capsize=2)
        ax.set_xticks(np.arange(len(SETTINGS)), [s.replace(" ", "\n", 1) for s in SETTINGS.values()], fontsize=7)
        ax.set_title(f"Test set: {gl}", fontsize=9)
    axes[0][0].set_ylabel("angular error (deg), mean ± std across users")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    _write_atomic(path, lambda p: fig.savefig(p, dpi=120, format="png"))
    plt.close(fig)
    return path


def run(
    store,
    out,
    *,
    quick: bool = False,
    nets: tuple[str, ...] | None = None,
    steps: int | None = None,
    accelerator: str = "auto",
    devices="auto",
    precision: str | None = "auto",
    workers: int = 0,
    eval_window: int | None = None,
    eval_batch: int = 8,
    progress: bool = True,
) -> dict[str, Path]:
    """Train what is missing, evaluate every cell, write the tables and the figure.
    Returns the paths written."""
    from e2t import train

    train._lightning()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from e2t.models import network_names

    nets = tuple(nets) if nets else networks(quick)
    unknown = [n for n in nets if n not in network_names()]
    if unknown:
        raise BenchmarkError(f"unknown network(s) {unknown}; networks: {', '.join(network_names())}")
    kw: dict = {"accelerator": accelerator, "devices": devices, "precision": precision, "workers": workers}
    if quick:
        kw.update(window=600, val_window=1000, batch_size=4, epochs=10**6, patience=10**6, max_steps=steps or 3)
    elif steps is not None:
        kw["max_steps"] = steps
    dev = None
    try:
        import torch

        dev = "cuda" if accelerator in ("auto", "gpu", "cuda") and torch.cuda.is_available() else None
    except ImportError:
        pass
    plan = Plan(str(store), out, nets, quick, kw, eval_window or (1000 if quick else 10000), eval_batch, dev)
    (out / "benchmark.json").write_text(json.dumps({"store": str(store), "networks": list(nets), "quick": quick, "train": {k: v for k, v in kw.items() if k != "devices"}, "eval_window": plan.eval_window}, indent=1))
    cells = _evaluate_all(plan, progress)
    df, t1, t2 = tables(cells, nets)
    paths = {"csv": out / "results.csv", "table1_md": out / "table1.md", "table2_md": out / "table2.md", "table1_csv": out / "table1.csv", "table2_csv": out / "table2.csv"}
    _write_atomic(paths["csv"], lambda p: df.write_csv(p))
    for k in (1, 2):
        _write_atomic(paths[f"table{k}_csv"], lambda p, k=k: df.filter(pl.col("table") == k).drop("table").write_csv(p))
    head1 = "Table 1: angular error (degrees, lower is better), mean ± std across users; bold: the best of its column; (p=): two-sided Wilcoxon signed-rank test across users against it.\n\n"
    head2 = "Table 2: sEMG -> tendon controls, RMSE and MAE, mean ± std across users; bold and p-values as in Table 1.\n\n"
    _write_atomic(paths["table1_md"], lambda p: Path(p).write_text(head1 + t1))
    _write_atomic(paths["table2_md"], lambda p: Path(p).write_text(head2 + t2))
    fig = figure(df, out / "table1.png", nets)
    if fig is not None:
        paths["figure"] = fig
    return paths


def _cmd_benchmark(args) -> int:
    nets = tuple(args.networks.split(",")) if args.networks else None
    paths = run(
        args.store, args.out, quick=args.quick, nets=nets, steps=args.max_steps, accelerator=args.accelerator, devices=args.devices,
        precision=args.precision, workers=args.workers, eval_window=args.window, eval_batch=args.batch_size, progress=not args.quiet,
    )  # fmt: skip
    print(paths["table1_md"].read_text())
    print(paths["table2_md"].read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def add_commands(sub) -> None:
    from e2t.train import _devices

    b = sub.add_parser("benchmark", help="the paper's Tables 1 and 2: train what is missing, evaluate every network in every setting (needs PyTorch Lightning)")
    b.add_argument("store")
    b.add_argument("--out", required=True, help="folder for models, runs, scores, tables and the figure (reused: a stopped benchmark resumes)")
    b.add_argument("--quick", action="store_true", help="the small networks, tiny windows and a few steps each: a check of the pipeline")
    b.add_argument("--networks", default=None, help="comma-separated networks (default: the paper's, plus vemg2pose and the CLDM when present)")
    b.add_argument("--max-steps", type=int, default=None, help="training steps per model (default: the recipe's epochs and early stopping; --quick: 3)")
    b.add_argument("--window", type=int, default=None, help="test window in samples (default 10000; --quick: 1000)")
    b.add_argument("--batch-size", type=int, default=8, help="test windows per batch")
    b.add_argument("--accelerator", default="auto")
    b.add_argument("--devices", type=_devices, default="auto")
    b.add_argument("--precision", default="auto")
    b.add_argument("--workers", type=int, default=0, help="DataLoader workers per device for training")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=_cmd_benchmark)


__all__ = ["BenchmarkError", "figure", "networks", "run", "tables"]
