"""The benchmark's figures: Table 1 as grouped bars (`figure`) and the runs' learning
curves (`learning_curves`), when matplotlib is installed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from e2t.learn.benchmark.plan import GROUPS, REFERENCES, SETTINGS, label, write_atomic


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
    write_atomic(path, lambda p: fig.savefig(p, dpi=120, format="png"))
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
    write_atomic(path, lambda p: fig.savefig(p, dpi=120, format="png"))
    plt.close(fig)
    return path


__all__ = ["figure", "learning_curves"]
