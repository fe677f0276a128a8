"""What every part of the store shares: format names, the store's error, JSON and
checksum helpers."""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from e2t.dataformat import EMG_CHANNELS

FORMAT = "e2t-store/1"
SESSION_FORMAT = "e2t-session/1"
SESSIONS = "sessions"
MANIFEST = "manifest.parquet"
LOCK = ".e2t-convert.lock"

EMG_NAMES: tuple[str, ...] = tuple(f"emg{i:02d}" for i in range(EMG_CHANNELS))
"""Names of the 16 EMG channels (emg2pose gives none: their order in the file)."""

SOURCE_ARRAYS = ("emg", "joint_angles", "ik_valid")
TENDON_ARRAYS = ("tendon/ctrl", "tendon/act", "tendon/joint_angles", "tendon/status", "tendon/valid")


@contextlib.contextmanager
def warnings_off():
    """zarr warns about things this store does on purpose (a Parquet file at the root,
    no consolidated metadata, Numcodecs-free codecs): silence exactly those."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*is not recognized as a component of a Zarr hierarchy")
        warnings.filterwarnings("ignore", message=".*[Cc]onsolidated metadata.*")
        yield


def utcnow() -> str:
    """The current UTC time, ISO 8601 to the second."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def e2t_version() -> str:
    """The installed e2t version ("unknown" without the compiled core)."""
    try:
        from e2t._core import __version__

        return str(__version__)
    except Exception:  # the compiled core missing must not stop reading a store
        return "unknown"


def jsonable(x: Any) -> Any:
    """Strict-JSON version of x: numpy scalars and arrays to Python, NaN/inf to None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x


def params_hash(params: dict) -> str:
    """A short, stable hash of every conversion parameter (and the store format)."""
    doc = json.dumps({"format": FORMAT, "params": jsonable(params)}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(doc.encode()).hexdigest()[:16]


def file_sha256(path: str | os.PathLike, bufsize: int = 1 << 22) -> str:
    """The SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(bufsize)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def array_sha256(x: np.ndarray) -> str:
    """The SHA-256 (hex) of an array's data in C order (what the store records per array)."""
    return hashlib.sha256(np.ascontiguousarray(x).view(np.uint8).reshape(-1).data).hexdigest()
