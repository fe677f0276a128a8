"""What two conversions of the same source must agree on, bitwise: every array of the
store (its decoded bytes, dtype and shape) and every numeric column of the manifest,
less the ones that differ by design (how long a session took, when and by which write
it was stored)."""

from __future__ import annotations

import hashlib
import re
import warnings
from pathlib import Path

import numpy as np
import polars as pl
import zarr

BY_DESIGN = re.compile(r"convert_seconds|write|written|_at$|wall|elapsed|mtime")
"""Manifest columns that differ between two runs by design: times, write ids and the
source files' modification times (a checkout sets them)."""


def store_digest(dst: Path) -> dict[str, object]:
    """{array path: sha256 of its bytes, dtype, shape} and {"manifest:" column: values}."""
    out: dict[str, object] = {}

    def walk(g, pre: str) -> None:
        for k, a in sorted(g.arrays()):
            v = np.ascontiguousarray(np.asarray(a[...]))
            out[pre + k] = (hashlib.sha256(v.tobytes()).hexdigest(), str(v.dtype), v.shape)
        for k, sub in sorted(g.groups()):
            walk(sub, f"{pre}{k}/")

    with warnings.catch_warnings():  # the manifest (parquet) beside the groups is not zarr's
        warnings.filterwarnings("ignore", message=".*not recognized as a component of a Zarr hierarchy")
        walk(zarr.open_group(str(dst), mode="r"), "")
    m = pl.read_parquet(Path(dst) / "manifest.parquet").sort("filename")
    out["manifest:filename"] = repr(m["filename"].to_list())
    for c in m.columns:
        if m[c].dtype.is_numeric() and not BY_DESIGN.search(c):
            out["manifest:" + c] = repr(m[c].to_list())  # repr: exact for floats, NaN equal to NaN
    return out


def differences(a: dict, b: dict) -> list[str]:
    """What differs between two digests (keys missing on one side, or other values)."""
    keys = sorted(set(a) | set(b))
    return [k for k in keys if a.get(k) != b.get(k)]
