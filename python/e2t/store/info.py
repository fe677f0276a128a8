"""`e2t info`: what a person wants to see first of a store (sessions and hours by split
and test group, failures, fidelity, the measured input, the parameters), and the
tables it and `e2t convert` print."""

from __future__ import annotations

import os
from typing import Any

import polars as pl

import e2t.store as st
from e2t.dataformat import JOINT_NAMES


def _fmt_table(header: list[str], rows: list[list[Any]], left: int = 2) -> str:
    """A plain-text table; the first `left` columns left-aligned, numbers right-aligned."""
    cells = [[str(h) for h in header]] + [["" if v is None else (f"{v:,.2f}" if isinstance(v, float) else f"{v:,}" if isinstance(v, int) else str(v)) for v in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    out = []
    for j, r in enumerate(cells):
        out.append("  ".join(c.ljust(w) if i < left else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip())
        if j == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


def section(title: str, items: list[str], limit: int | None = 20) -> list[str]:
    """A report's listing: a blank line, ``title (count):``, the first `limit` items
    indented, and how many more; nothing for no items."""
    if not items:
        return []
    shown = items if limit is None else items[:limit]
    more = [f"  ... and {len(items) - len(shown)} more"] if len(items) > len(shown) else []
    return ["", f"{title} ({len(items)}):", *(f"  {x}" for x in shown), *more]


def group_table(df: pl.DataFrame) -> str:
    """Sessions and hours by split and generalization, by status."""
    if df.height == 0:
        return "(no sessions)"
    d = df.with_columns(pl.col("generalization").fill_null("-"), pl.col("split").fill_null("?"), (pl.col("duration_s").fill_null(0.0) / 3600).alias("_h"))
    g = (
        d.group_by("split", "generalization")
        .agg(
            (pl.col("status") == "ok").sum().alias("ok"),
            (pl.col("status") == "failed").sum().alias("failed"),
            (pl.col("status") == "skipped").sum().alias("skipped"),
            (pl.col("status") == "pending").sum().alias("pending"),
            pl.col("_h").filter(pl.col("status") == "ok").sum().alias("hours"),
            pl.col("user").n_unique().alias("users"),
        )
        .with_columns(pl.col("split").replace_strict({"train": 0, "val": 1, "test": 2}, default=3).alias("_o"))
        .sort("_o", "generalization")
    )
    total_h = float(g["hours"].sum())
    hfmt = (lambda h: f"{h:,.2f}") if total_h >= 10 else (lambda h: f"{h:.4f}")
    rows = [[r["split"], r["generalization"], int(r["ok"]), int(r["failed"]), int(r["skipped"]), int(r["pending"]), hfmt(float(r["hours"])), int(r["users"])] for r in g.iter_rows(named=True)]
    tot = ["total", "", int(g["ok"].sum()), int(g["failed"].sum()), int(g["skipped"].sum()), int(g["pending"].sum()), hfmt(total_h), int(d["user"].n_unique())]
    rows.append(tot)
    if not any(r[5] for r in rows):
        header = ["split", "generalization", "ok", "failed", "skipped", "hours", "users"]
        rows = [r[:5] + r[6:] for r in rows]
    else:
        header = ["split", "generalization", "ok", "failed", "skipped", "pending", "hours", "users"]
    return _fmt_table(header, rows)



def _quantiles(x: pl.Series, qs=(0.05, 0.5, 0.95)) -> list[float | None]:
    x = x.drop_nulls().drop_nans() if x.dtype.is_float() else x.drop_nulls()
    if x.len() == 0:
        return [None] * (len(qs) + 1)
    return [float(x.quantile(q, interpolation="linear")) for q in qs] + [float(x.max())]


def _measurement_lines(ok: pl.DataFrame) -> list[str]:
    """What the measured input did (noise, ranges, time): readable without ground truth."""
    if "noise_deg_median" not in ok.columns or ok["noise_deg_median"].is_null().all():
        return []
    lines = ["", "the measured input (no ground truth needed):"]
    rows = []
    for col, label in (
        ("noise_deg_median", "reference noise, median joint (deg)"),
        ("noise_deg_max", "reference noise, worst joint (deg)"),
        ("tracking_error_deg_median", "per-frame worst-joint departure, median (deg)"),
        ("tracking_error_deg_p99", "per-frame worst-joint departure, p99 (deg)"),
        ("out_of_range_fraction", "frames with a joint outside MyoHand's range"),
    ):
        if col in ok.columns and not ok[col].is_null().all():
            rows.append([label, *_quantiles(ok[col])])
    lines.append(_fmt_table(["figure", "p5", "median", "p95", "max"], rows, left=1))
    oor = {j: ok[f"out_of_range_{j}"].mean() for j in JOINT_NAMES if f"out_of_range_{j}" in ok.columns}
    top = sorted(((v, j) for j, v in oor.items() if v), reverse=True)[:5]
    if top:
        lines.append("joints most often outside MyoHand's range (share of valid frames): " + ", ".join(f"{j} {v:.1%}" for v, j in top))
    if "time_breaks" in ok.columns:
        holes = int(ok["time_holes"].sum() or 0)
        breaks = int(ok["time_breaks"].sum() or 0)
        if breaks:
            longest = float(ok["time_longest_hole_s"].max() or 0.0)
            missing = int(ok["time_missing_samples"].sum() or 0)
            n_sess = int((ok["time_breaks"] > 0).sum())
            lines.append(f"time: {holes} hole(s) ({missing:,} samples missing, the longest {longest * 1e3:.1f} ms) and {breaks - holes} repeated/backwards step(s) in {n_sess} session(s); runs were split there")
        else:
            lines.append("time: no holes, repeated or backwards timestamps")
    outl = int(ok["outliers"].sum() or 0) if "outliers" in ok.columns else 0
    lines.append(f"outlier samples replaced by the conditioning: {outl:,}")
    return lines


def info(url: str | os.PathLike, *, storage_options: dict | None = None, failures: int = 20) -> str:
    """What a person wants to see first: sessions and hours by split and generalization
    group, failures, the fidelity distribution, the parameters."""
    s = st.open_store(url, storage_options=storage_options)
    m = s.manifest
    lines = [f"e2t store {s.url}  ({s.attrs.get('format')}, created {s.attrs.get('created_at')} by {s.attrs.get('created_by')})"]
    counts = {k: 0 for k in st.STATUSES}
    for k, v in m.group_by("status").len().iter_rows():
        counts[k] = v
    ok = m.filter(pl.col("status") == "ok")
    hours = float(ok["duration_s"].sum() or 0) / 3600 if ok.height else 0.0
    size = int(ok["stored_bytes"].sum() or 0) if ok.height and "stored_bytes" in ok.columns else None
    src = int(ok["source_size"].sum() or 0) if ok.height else 0
    lines.append(
        f"{m.height} sessions: {counts['ok']} ok, {counts['failed']} failed, {counts['skipped']} skipped"
        + (f", {counts['pending']} pending (interrupted: run e2t convert again)" if counts["pending"] else "")
        + f"; {hours:,.2f} h converted, {ok['user'].n_unique() if ok.height else 0} users"
    )
    if size:
        ratio = f" = {size / src:.2f}x the {src / 1e9:,.3f} GB of their source files" if src else ""
        lines.append(f"stored: {size / 1e9:,.3f} GB in the ok sessions' groups{ratio}")
    lines.append("")
    lines.append(group_table(m))
    if ok.height:
        lines.append("")
        lines.append(f"fidelity over {ok.height} ok sessions (tracking error of the achieved pose, degrees):")
        rows = []
        for col, label in (
            ("rms_deg_median", "median joint RMS"),
            ("rms_deg_max", "worst joint RMS"),
            ("thumb_rms_deg_max", "worst thumb joint RMS"),
            ("fingers_rms_deg_max", "worst finger joint RMS"),
            ("clipped_fraction", "clipped frames (fraction)"),
            ("valid_fraction", "simulated frames (fraction)"),
        ):
            if col in ok.columns:
                rows.append([label, *_quantiles(ok[col])])
        lines.append(_fmt_table(["figure", "p5", "median", "p95", "max"], rows, left=1))
        fs = int(ok["failed_solves"].sum() or 0) if "failed_solves" in ok.columns else 0
        sv = int(ok["solves"].sum() or 0) if "solves" in ok.columns else 0
        lines.append(f"QP solves: {sv:,}, failed: {fs:,}")
        lines.extend(_measurement_lines(ok))
        worst = ok.sort("rms_deg_max", descending=True, nulls_last=True).head(3)
        if worst.height and worst["rms_deg_max"][0] is not None:
            lines.append("worst sessions (worst joint RMS): " + ", ".join(f"{r['filename']} ({r['rms_deg_max']:.2f})" for r in worst.iter_rows(named=True) if r["rms_deg_max"] is not None))
        hashes = ok["params_hash"].unique().to_list()
        lines.append("")
        if len(hashes) == 1:
            prow = ok.row(0, named=True)
            lines.append(f"parameters ({hashes[0]}): {prow.get('params')}")
        else:
            lines.append(f"{len(hashes)} different parameter sets: " + ", ".join(f"{h} ({int((ok['params_hash'] == h).sum())} sessions)" for h in hashes))
        vers = ok["e2t_version"].unique().to_list()
        lines.append(f"e2t version(s): {', '.join(str(v) for v in vers)}")
    bad = m.filter(pl.col("status").is_in(["failed", "skipped"]))
    lines += section("failures and skips", [f"{r['status']}: {r['filename']}: {r['error']}" for r in bad.iter_rows(named=True)], failures)
    for col, title in (
        ("source_problem", "source unreadable at the last run, the converted version kept"),
        ("rerun_error", "the last run failed to convert again, the converted version kept"),
    ):
        kept = m.filter(pl.col(col).is_not_null()) if col in m.columns else m.clear()
        lines += section(title, [f"{r['filename']}: {r[col]}" for r in kept.iter_rows(named=True)], failures)
    return "\n".join(lines)
