"""`e2t inspect`: a readable summary of an emg2pose dataset folder or one file."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import polars as pl

from e2t.errors import SourceError
from e2t.hand.myohand import SAMPLE_RATE
from e2t.source.emg2pose import read_session
from e2t.source.metadata import Problem, open_source


def scan_sessions(source, progress: bool = True) -> tuple[pl.DataFrame, list[Problem]]:
    """Read and check every session of a source: samples, hours, IK-failure fraction.
    A bad file becomes a problem; the others are still read."""
    from tqdm import tqdm

    rows, problems = [], []
    for r in tqdm(source.metadata.iter_rows(named=True), total=len(source), desc="inspect", unit="file", disable=not progress):
        try:
            s = read_session(r["path"], row=r)
        except SourceError as e:
            problems.append(Problem(e.path, e.problem, "error"))
            continue
        problems.extend(Problem(r["path"], w) for w in s.meta.warnings)
        rows.append({"filename": r["filename"], "samples": len(s), "ik_failures": int((~s.ik_valid).sum())})
    stats = pl.DataFrame(rows, schema={"filename": pl.String, "samples": pl.Int64, "ik_failures": pl.Int64})
    return stats, problems


def _table(df: pl.DataFrame, by: list[str]) -> str:
    g = (
        df.group_by(by)
        .agg(pl.len().alias("files"), (pl.col("samples").sum() / SAMPLE_RATE / 3600).alias("hours"))
        .sort(by, nulls_last=True)
    )
    lines = [f"  {'/'.join(by):<24} {'files':>6} {'hours':>9}"]
    for r in g.iter_rows(named=True):
        key = "/".join("-" if r[c] is None else str(r[c]) for c in by)
        lines.append(f"  {key:<24} {r['files']:>6} {r['hours']:>9.3f}")
    return "\n".join(lines)


def inspect_folder(root: str | os.PathLike, progress: bool = True) -> tuple[str, bool]:
    src = open_source(root)
    stats, problems = scan_sessions(src, progress=progress)
    problems = src.problems + problems
    df = src.metadata.join(stats, on="filename", how="inner")
    total = int(df["samples"].sum()) if df.height else 0
    fail = int(df["ik_failures"].sum()) if df.height else 0
    out = [
        f"dataset {src.root}",
        f"  metadata      {src.metadata_path}",
        f"  files read    {df.height} of {len(src)} listed and present",
        f"  users         {df['user'].n_unique() if df.height else 0}",
        f"  sessions      {df['session'].n_unique() if df.height else 0}",
        f"  hours         {total / SAMPLE_RATE / 3600:.3f}",
        f"  IK failures   {fail / total:.1%} of frames" if total else "  IK failures   -",
        "",
        _table(df, ["split", "generalization"]) if df.height else "",
        "",
        _table(df, ["side"]) if df.height else "",
        "",
        _table(df, ["stage"]) if df.height else "",
        "",
        _table(df, ["user"]) if df.height else "",
        "",
        f"problems: {len(problems)}",
        *(f"  {p}" for p in problems),
    ]
    return "\n".join(out), not any(p.level == "error" for p in problems)


def inspect_file(path: str | os.PathLike) -> tuple[str, bool]:
    s = read_session(path)
    m = s.meta
    valid = s.ik_valid
    runs = np.flatnonzero(np.diff(np.concatenate([[0], valid.view(np.int8), [0]])) == 1)
    out = [
        f"session {m.filename}",
        f"  path          {m.path}",
        f"  session       {m.session}",
        f"  user          {m.user}",
        f"  stage         {m.stage}",
        f"  side          {m.side}",
        f"  samples       {len(s)} ({len(s) / SAMPLE_RATE:.2f} s at {m.sample_rate:g} Hz)",
        f"  time          {s.time[0]:.4f} .. {s.time[-1]:.4f}" if len(s) else "  time          -",
        f"  IK failures   {1 - valid.mean():.1%} of frames, {len(runs)} valid runs" if len(s) else "",
        f"  emg           {s.emg.shape}, rms {float(np.sqrt(np.mean(s.emg.astype(np.float64) ** 2))):.4g}",
        f"warnings: {len(m.warnings)}",
        *(f"  {w}" for w in m.warnings),
    ]
    return "\n".join(out), True


def inspect_path(path: str | os.PathLike, progress: bool = True) -> tuple[str, bool]:
    p = Path(path)
    if p.is_dir():
        return inspect_folder(p, progress=progress)
    return inspect_file(p)
