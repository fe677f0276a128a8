"""The benchmark's tables: the long-format results and Tables 1 and 2 in the paper's
layout (`tables`: mean ± std across users, Wilcoxon signed-rank p-values against the
best network of each column, the share of the gap from the mean row closed), and how
each row's models were trained (`rows_legend`)."""

from __future__ import annotations

import json
import math

import numpy as np
import polars as pl

from e2t.learn.benchmark.plan import CONTROL_METRICS, FLOOR, GROUPS, MEAN, REFERENCES, SETTINGS, SIM_SETTINGS, Plan, label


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


__all__ = ["FIELD_LABELS", "SCHEMA", "TASK_LABELS", "rows_legend", "tables"]
