"""The manifest: one Parquet row per session, its columns and how rows are made,
merged, written and read."""

from __future__ import annotations

import io
import json
import math
from typing import Any

import numpy as np
import polars as pl

from e2t.dataformat import JOINT_NAMES, SAMPLE_RATE
from e2t.errors import StoreError
from e2t.store.common import FORMAT, MANIFEST, e2t_version, jsonable
from e2t.store.location import Location
from e2t.store.payload import SessionPayload

STATUSES = ("ok", "failed", "skipped", "pending")
"""Row status: ``ok`` converted and complete; ``failed`` (``error`` says why); ``skipped``
(not convertible as listed: a metadata row without a file, or a file without a row);
``pending``: queued by a run that did not finish (run ``e2t convert`` again)."""

FIDELITY_COLUMNS: dict[str, type[pl.DataType]] = {
    "rms_deg_median": pl.Float64,
    "rms_deg_max": pl.Float64,
    "thumb_rms_deg_max": pl.Float64,
    "fingers_rms_deg_max": pl.Float64,
    "clipped_fraction": pl.Float64,
    "solves": pl.Int64,
    "failed_solves": pl.Int64,
    "max_iteration_solves": pl.Int64,
    "mean_iterations": pl.Float64,
}

MEASUREMENT_COLUMNS: dict[str, type[pl.DataType]] = {
    "noise_deg_median": pl.Float64,  # the reference's estimated white noise, median over joints
    "noise_deg_max": pl.Float64,
    "outliers": pl.Int64,  # samples replaced by the outlier filter
    "out_of_range_fraction": pl.Float64,  # valid frames with any joint outside MyoHand's range
    "tracking_error_deg_median": pl.Float64,  # per frame: the worst joint's |achieved - reference|
    "tracking_error_deg_p99": pl.Float64,
    "time_holes": pl.Int64,
    "time_missing_samples": pl.Int64,
    "time_longest_hole_s": pl.Float64,
    "time_breaks": pl.Int64,  # holes, repeated and backwards timestamps: where runs were split
}
"""Columns from the report's measurement side (docs/tendon.md): None for stores made
before they existed."""

BASE_COLUMNS: dict[str, Any] = {
    "filename": pl.String,
    "status": pl.String,
    "error": pl.String,
    "user": pl.String,
    "session": pl.String,
    "stage": pl.String,
    "side": pl.String,
    "split": pl.String,
    "generalization": pl.String,
    "moving_hand": pl.String,
    "held_out_user": pl.Boolean,
    "held_out_stage": pl.Boolean,
    "samples": pl.Int64,
    "duration_s": pl.Float64,
    "start_time": pl.Float64,
    "time_storage": pl.String,
    "frames": pl.Int64,
    "ik_valid_fraction": pl.Float64,
    "valid_fraction": pl.Float64,
    "ik_runs_start": pl.List(pl.Int64),
    "ik_runs_len": pl.List(pl.Int64),
    "tendon_runs_start": pl.List(pl.Int64),
    "tendon_runs_len": pl.List(pl.Int64),
    **FIDELITY_COLUMNS,
    **{f"rms_deg_{j}": pl.Float64 for j in JOINT_NAMES},
    **MEASUREMENT_COLUMNS,
    **{f"out_of_range_{j}": pl.Float64 for j in JOINT_NAMES},
    "source_path": pl.String,
    "source_size": pl.Int64,
    "source_mtime_ns": pl.Int64,
    "source_sha256": pl.String,
    "arrays": pl.String,
    "stored_bytes": pl.Int64,
    "e2t_version": pl.String,
    "store_format": pl.String,
    "params_hash": pl.String,
    "params": pl.String,
    "converted_at": pl.String,
    "write_id": pl.String,
    "source_problem": pl.String,  # set when a rerun could not read the source and kept this version
    "rerun_error": pl.String,  # set when a rerun failed (worker died, new parameters failed) and kept this version
    "convert_seconds": pl.Float64,
}
PARAM_PREFIX = "param_"


def _param_dtype(v: Any):
    if isinstance(v, bool):
        return pl.Boolean
    if isinstance(v, int):
        return pl.Int64
    if isinstance(v, float):
        return pl.Float64
    return pl.String


def runs_of(mask: np.ndarray) -> tuple[list[int], list[int]]:
    """Runs of True in a boolean mask: (starts, lengths)."""
    v = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(v[1:] != v[:-1])
    starts, ends = edges[::2], edges[1::2]
    return starts.astype(np.int64).tolist(), (ends - starts).astype(np.int64).tolist()


def empty_manifest() -> pl.DataFrame:
    """A manifest with the base columns and no rows."""
    return pl.DataFrame(schema=BASE_COLUMNS)


def manifest_frame(rows: list[dict]) -> pl.DataFrame:
    """Rows (dicts) -> the manifest DataFrame, typed, base columns first, then
    ``param_*`` and any extra metadata columns (e.g. other ``held_out_*`` flags)."""
    if not rows:
        return empty_manifest()
    schema: dict[str, Any] = dict(BASE_COLUMNS)
    for r in rows:
        for k, v in r.items():
            if k in schema or v is None:
                continue
            schema[k] = _param_dtype(v) if not k.startswith("held_out") else pl.Boolean
    for k in list(schema):
        if k not in BASE_COLUMNS and not any(k in r for r in rows):
            del schema[k]
    extra = [k for k in schema if k not in BASE_COLUMNS]
    order = list(BASE_COLUMNS) + sorted(k for k in extra if k.startswith(PARAM_PREFIX)) + sorted(k for k in extra if not k.startswith(PARAM_PREFIX))
    clean = [{k: _coerce(r.get(k), schema[k]) for k in order} for r in rows]
    df = pl.DataFrame(clean, schema={k: schema[k] for k in order})
    return df.sort("filename")


def _coerce(v: Any, dtype) -> Any:
    if v is None:
        return None
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if dtype == pl.String and not isinstance(v, str):
        return json.dumps(jsonable(v), sort_keys=True) if isinstance(v, (dict, list)) else str(v)
    if dtype == pl.Int64:
        return int(v)
    if dtype == pl.Float64:
        return float(v)
    if dtype == pl.Boolean:
        if isinstance(v, str):
            return v.strip().lower() in ("true", "1")
        return bool(v)
    return v


def merge_manifest(old: pl.DataFrame, rows: list[dict]) -> pl.DataFrame:
    """The old manifest with `rows` replacing (or adding) rows of the same filename."""
    new = manifest_frame(rows)
    if old.height == 0:
        return new
    keep = old.filter(~pl.col("filename").is_in(new["filename"].to_list()))
    if keep.height == 0:
        return new
    return pl.concat([keep, new], how="diagonal_relaxed").sort("filename")


def write_manifest(loc: Location, df: pl.DataFrame) -> None:
    """Write the manifest (Parquet, zstd) to the store, atomically (`Location.write_bytes`)."""
    buf = io.BytesIO()
    df.write_parquet(buf, compression="zstd", statistics=False)
    loc.write_bytes(MANIFEST, buf.getvalue())


def read_manifest(loc: Location) -> pl.DataFrame:
    """The store's manifest; StoreError if it is missing or unreadable."""
    raw = loc.read_bytes(MANIFEST)
    if raw is None:
        raise StoreError(loc.url, f"no {MANIFEST} (not a finished e2t store?)")
    try:
        return pl.read_parquet(io.BytesIO(raw))
    except Exception as e:  # polars raises several kinds for a damaged file
        raise StoreError(loc.url, f"{MANIFEST} is unreadable: {e}") from None


def manifest_row(meta_row: dict, *, status: str, error: str | None = None, source: dict | None = None, params: dict | None = None, phash: str | None = None, payload: SessionPayload | None = None) -> dict:
    """One manifest row. `meta_row` is the session's metadata.csv row (or at least its
    filename); `payload` (for ``ok`` rows) gives shapes, checksums and fidelity."""
    r: dict[str, Any] = {k: v for k, v in meta_row.items() if k in BASE_COLUMNS or k.startswith("held_out")}
    r.pop("path", None)
    r["filename"] = meta_row["filename"]
    r["status"] = status
    r["error"] = error
    r["store_format"] = FORMAT
    r["e2t_version"] = e2t_version()
    if source:
        r["source_path"] = source.get("path")
        r["source_size"] = source.get("size")
        r["source_mtime_ns"] = source.get("mtime_ns")
        r["source_sha256"] = source.get("sha256")
    if params is not None:
        r["params"] = json.dumps(jsonable(params), sort_keys=True)
        r["params_hash"] = phash
        for k, v in params.items():
            r[PARAM_PREFIX + k] = v
    if payload is not None:
        a = payload.attrs
        rep = payload.tendon_attrs.get("report") or {}
        r["samples"] = a["samples"]
        r["frames"] = a["frames"]
        r["duration_s"] = a["samples"] / SAMPLE_RATE
        t = a["time"]
        r["time_storage"] = t["storage"]
        r["start_time"] = t.get("start") if t["storage"] == "regular" else float(payload.arrays["time"][0]) if a["samples"] else None
        iv = payload.arrays["ik_valid"]
        r["ik_valid_fraction"] = float(iv.mean()) if iv.size else 0.0
        tv = payload.arrays["tendon/valid"]
        r["valid_fraction"] = float(tv.mean()) if tv.size else 0.0
        r["ik_runs_start"], r["ik_runs_len"] = runs_of(iv)
        factor = int(payload.tendon_attrs["factor"])
        r["tendon_runs_start"], r["tendon_runs_len"] = runs_of(np.repeat(tv, factor)[: a["samples"]])
        for k in FIDELITY_COLUMNS:
            r[k] = rep.get(k)
        for j, v in (rep.get("rms_deg") or {}).items():
            r[f"rms_deg_{j}"] = v
        r.update(measurement_columns(rep))
        r["arrays"] = json.dumps(a["arrays"], sort_keys=True)
        r["converted_at"] = a.get("converted_at")
        r["write_id"] = a.get("write_id")
    return r


def measurement_columns(rep: dict) -> dict:
    """The manifest's measurement columns from a tendon report (see MEASUREMENT_COLUMNS)."""
    cond, oor, tm, te = (rep.get(k) or {} for k in ("conditioning", "out_of_range", "time", "tracking_error_deg"))
    noise = [v for v in (cond.get("noise_deg") or {}).values() if v is not None]
    r: dict[str, Any] = {
        "noise_deg_median": float(np.median(noise)) if noise else None,
        "noise_deg_max": float(np.max(noise)) if noise else None,
        "outliers": int(sum((cond.get("outliers") or {}).values())) if cond else None,
        "out_of_range_fraction": oor.get("any_fraction"),
        "tracking_error_deg_median": te.get("median"),
        "tracking_error_deg_p99": te.get("p99"),
        "time_holes": tm.get("holes"),
        "time_missing_samples": tm.get("missing_samples"),
        "time_longest_hole_s": tm.get("longest_hole_s"),
        "time_breaks": tm.get("breaks"),
    }
    for j, v in (oor.get("fraction") or {}).items():
        r[f"out_of_range_{j}"] = v
    return r
