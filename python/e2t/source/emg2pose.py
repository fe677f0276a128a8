"""Reading one emg2pose session file: its attributes (`read_meta`) and its samples
(`read_session`), checked.

Strict about the format (group, dataset, fields, shapes, time, finite values, sample
rate, side), lenient where real recordings vary (float widths, attributes stored as
bytes or numpy scalars, stray files). Every error is a `SourceError` naming the file.

Which value wins when two places disagree:
- file name vs. the ``filename``/``side`` attributes: the file name wins (it is the key
  of metadata.csv and of every emg2pose tool); the disagreement is a warning.
- metadata.csv row vs. the ``user``/``stage``/``session``/``side`` attributes: the
  row wins; the disagreement is a warning.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from e2t.errors import SourceError
from e2t.hand.myohand import EMG_CHANNELS, JOINT_NAMES, SAMPLE_RATE
from e2t.source.files import DATASET, GROUP, open_h5

FIELDS = ("time", "joint_angles", "emg")
RATE_TOLERANCE = 0.01  # relative: median sample interval vs. 1/2000 s
IK_TOLERANCE = 1e-6  # rad: a frame whose 20 angles are all within this of 0 is an IK failure
TIME_TOLERANCE = 0.75  # of a sample period: a step further from 1/2000 s than this breaks a run (a missing sample makes it 1; jitter stays well below)

MAX_ROWS = 1 << 31
"""Most samples a session file may declare (12 days at 2 kHz): beyond, it is refused
before anything is allocated."""

_STEM_RE = re.compile(r"^(?P<session>.+)-recording-(?P<recording>\d+)_(?P<side>left|right)$")


@dataclass(frozen=True)
class SessionMeta:
    """What is known of a session file: its attributes, reconciled with its name."""

    filename: str
    session: str
    stage: str
    user: str
    side: str
    sample_rate: float
    start: float
    end: float
    num_samples: int
    path: str
    warnings: tuple[str, ...] = ()


@dataclass
class Session:
    """One emg2pose session file (or a time range of it), in memory."""

    time: np.ndarray  # (T,) float64, unix seconds
    emg: np.ndarray  # (T, 16) float32
    joint_angles: np.ndarray  # (T, 20) float32, radians
    meta: SessionMeta
    offset: int = 0  # index of time[0] in the file

    @property
    def ik_valid(self) -> np.ndarray:
        """(T,) bool: false where all 20 joint angles are (close to) zero."""
        return ik_valid(self.joint_angles)

    @property
    def name(self) -> str:
        """The session's name: its file name without `.hdf5`."""
        return self.meta.filename

    @property
    def time_report(self) -> dict:
        """Holes (dropped samples), repeated and backwards timestamps: see `time_report`."""
        return time_report(self.time)

    def __len__(self) -> int:
        return len(self.time)

    def __repr__(self) -> str:
        m = self.meta
        return (
            f"Session({m.filename!r}, user={m.user!r}, stage={m.stage!r}, side={m.side!r}, "
            f"samples={len(self)}, seconds={len(self) / SAMPLE_RATE:.1f})"
        )


def ik_valid(joint_angles: np.ndarray, tol: float = IK_TOLERANCE) -> np.ndarray:
    """True where a frame is not an IK failure (not all angles within `tol` of zero)."""
    return np.any(np.abs(joint_angles) > tol, axis=-1)


def time_breaks(time: np.ndarray, rate: float = SAMPLE_RATE, tol: float = TIME_TOLERANCE) -> np.ndarray:
    """Indices i where the step from sample i to i+1 is not one sample period (within
    `tol` of a period): a hole (dropped samples), a repeated or a backwards timestamp.
    Samples on either side of a break are not continuous: runs are split there."""
    steps = np.diff(np.asarray(time, dtype=np.float64)) * rate
    return np.flatnonzero((steps > 1 + tol) | (steps < 1 - tol))


def time_report(time: np.ndarray, rate: float = SAMPLE_RATE, tol: float = TIME_TOLERANCE) -> dict:
    """What the time column does other than advance one sample period per sample:
    ``holes`` (steps longer than 1 + tol periods), ``missing_samples`` (the samples the
    holes lack), ``longest_hole_s`` (the longest missing stretch), ``repeated`` (zero
    steps), ``backwards`` (negative steps), ``short`` (positive steps under 1 - tol
    periods), ``breaks`` (all of them: where runs are split), ``jitter_s`` (the robust std
    of the other steps' departures from one period)."""
    steps = np.diff(np.asarray(time, dtype=np.float64)) * rate
    holes = steps > 1 + tol
    bad = holes | (steps < 1 - tol)
    missing = steps[holes] - 1
    ok = steps[~bad] - 1
    jitter = float(1.4826 * np.median(np.abs(ok - np.median(ok))) / rate) if ok.size else 0.0
    return {
        "holes": int(holes.sum()),
        "missing_samples": int(np.round(missing).sum()),
        "longest_hole_s": float(missing.max() / rate) if missing.size else 0.0,
        "repeated": int(np.sum(steps == 0)),
        "backwards": int(np.sum(steps < 0)),
        "short": int(np.sum((steps > 0) & (steps < 1 - tol))),
        "breaks": int(bad.sum()),
        "jitter_s": jitter,
    }


def parse_stem(stem: str) -> dict[str, str] | None:
    """``<session>-recording-<k>_<side>`` -> its parts, or None if it does not match."""
    m = _STEM_RE.match(stem)
    return m.groupdict() if m else None


def _attr_str(value) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        value = value.item() if value.size == 1 else value.tolist()
        return _attr_str(value)
    if isinstance(value, np.generic):
        return _attr_str(value.item())
    return str(value)


def _attr_float(path: str, attrs, key: str) -> float | None:
    if key not in attrs:
        return None
    try:
        return float(_attr_str(attrs[key]))
    except ValueError:
        raise SourceError(path, f"attribute {key!r} is not a number: {attrs[key]!r}") from None


def _check_dataset(path: str, f):
    """The timeseries dataset, checked for layout (group, fields, shapes, dtypes)."""
    import h5py

    if GROUP not in f or not isinstance(f[GROUP], h5py.Group):
        raise SourceError(path, f"missing group '/{GROUP}'")
    group = f[GROUP]
    if DATASET not in group or not isinstance(group[DATASET], h5py.Dataset):
        raise SourceError(path, f"missing dataset '/{GROUP}/{DATASET}'")
    ds = group[DATASET]
    dt = ds.dtype
    if dt.names is None:
        raise SourceError(path, f"'/{GROUP}/{DATASET}' is not a compound dataset (dtype {dt})")
    if ds.ndim != 1:
        raise SourceError(path, f"'/{GROUP}/{DATASET}' must be 1-D, has shape {ds.shape}")
    if ds.shape[0] > MAX_ROWS:
        raise SourceError(path, f"'/{GROUP}/{DATASET}' declares {ds.shape[0]:,} samples (more than {MAX_ROWS:,}, {MAX_ROWS / SAMPLE_RATE / 86400:.0f} days at 2 kHz): not a session file")
    want = {"time": (), "joint_angles": (len(JOINT_NAMES),), "emg": (EMG_CHANNELS,)}
    for name, shape in want.items():
        if name not in dt.names:
            raise SourceError(path, f"missing field {name!r} in '/{GROUP}/{DATASET}' (has {dt.names})")
        fdt = dt.fields[name][0]
        base, fshape = fdt.base, fdt.shape
        if fshape != shape:
            raise SourceError(path, f"field {name!r} has shape {fshape}, expected {shape}")
        if base.kind != "f":
            raise SourceError(path, f"field {name!r} has dtype {base}, expected a float")
    return group, ds


def read_meta(path: str | os.PathLike, row: dict | None = None, *, allow_external: bool = False) -> SessionMeta:
    """A session file's metadata without reading its samples.

    `row` is its metadata.csv row, if known: it wins over the file's attributes.
    """
    path = os.fspath(path)
    with open_h5(path, allow_external) as f:
        group, ds = _check_dataset(path, f)
        return _meta(path, group.attrs, ds.shape[0], row)


def _meta(path: str, attrs, num_samples: int, row: dict | None) -> SessionMeta:
    stem = Path(path).name.removesuffix(".hdf5").removesuffix(".h5")
    parts = parse_stem(stem)
    warns: list[str] = []
    a = {k: _attr_str(attrs[k]) for k in ("filename", "session", "stage", "user", "side") if k in attrs}

    if "filename" in a and a["filename"] != stem:
        warns.append(f"attribute filename={a['filename']!r} differs from the file name {stem!r}; the file name wins")

    side = None
    if parts is not None:
        side = parts["side"]
        if "side" in a and a["side"] != side:
            warns.append(f"attribute side={a['side']!r} differs from the file name's {side!r}; the file name wins")
    elif "side" in a:
        side = a["side"]
    if row is not None and row.get("side") is not None and side is not None and row["side"] != side:
        warns.append(f"metadata side={row['side']!r} differs from the file's {side!r}; the file name wins")
    if side is None and row is not None:
        side = row.get("side")
    if side not in ("left", "right"):
        raise SourceError(path, f"side must be 'left' or 'right', got {side!r}")

    def pick(key: str, fallback: str | None) -> str:
        attr = a.get(key)
        val = row.get(key) if row is not None else None
        if val is not None:
            val = str(val)
            if attr is not None and attr != val:
                warns.append(f"attribute {key}={attr!r} differs from metadata {val!r}; metadata wins")
            return val
        if attr is not None:
            return attr
        if fallback is not None:
            return fallback
        raise SourceError(path, f"missing attribute {key!r} (and no metadata row gives it)")

    session = pick("session", parts["session"] if parts else None)
    stage = pick("stage", None)
    user = pick("user", None)

    rate = _attr_float(path, attrs, "sample_rate")
    if rate is None:
        raise SourceError(path, "missing attribute 'sample_rate'")
    if abs(rate - SAMPLE_RATE) > 1e-6 * SAMPLE_RATE:
        raise SourceError(path, f"sample_rate is {rate:g} Hz, e2t reads 2 kHz emg2pose data only")
    nch = _attr_float(path, attrs, "num_channels")
    if nch is not None and int(nch) != EMG_CHANNELS:
        raise SourceError(path, f"num_channels is {int(nch)}, expected {EMG_CHANNELS}")
    start = _attr_float(path, attrs, "start")
    end = _attr_float(path, attrs, "end")
    return SessionMeta(
        filename=stem,
        session=session,
        stage=stage,
        user=user,
        side=side,
        sample_rate=rate,
        start=float("nan") if start is None else start,
        end=float("nan") if end is None else end,
        num_samples=int(num_samples),
        path=path,
        warnings=tuple(warns),
    )


def _check_time(path: str, time: np.ndarray, offset: int) -> list[str]:
    """Errors for time that cannot be 2 kHz data (non-finite, the wrong rate); warnings
    for what real recordings do (dropped samples, repeated or backwards timestamps),
    which the tendon loop handles by splitting runs there (never read as continuous)."""
    if time.size == 0:
        return []
    if not np.all(np.isfinite(time)):
        i = int(np.flatnonzero(~np.isfinite(time))[0]) + offset
        raise SourceError(path, f"time is not finite at sample {i}")
    if time.size < 2:
        return []
    dt = np.diff(time)
    med = float(np.median(dt))
    if abs(med * SAMPLE_RATE - 1.0) > RATE_TOLERANCE:
        raise SourceError(path, f"time advances {med * 1e3:.4f} ms per sample (median); 2 kHz data advances 0.5 ms")
    warnings = []
    for kind, bad in (("duplicate", dt == 0), ("non-monotonic", dt < 0)):
        idx = np.flatnonzero(bad)
        if idx.size:
            i = int(idx[0]) + offset
            warnings.append(f"{kind} time at sample {i + 1}: {time[idx[0] + 1]!r} after {time[idx[0]]!r} ({idx.size} such samples; runs are split there)")
    rep = time_report(time)
    if rep["holes"]:
        warnings.append(f"{rep['holes']} hole(s) in time ({rep['missing_samples']} samples missing, the longest {rep['longest_hole_s'] * 1e3:.1f} ms; runs are split there)")
    return warnings


def _check_finite(path: str, name: str, x: np.ndarray, offset: int) -> None:
    ok = np.isfinite(x)
    if not ok.all():
        flat = np.flatnonzero(~ok.reshape(len(x), -1).all(axis=1))
        raise SourceError(path, f"{name} has NaN or inf values at {flat.size} samples, first at sample {int(flat[0]) + offset}")


def _index_of_time(ds, n: int, t: float) -> int:
    """First index whose time is >= t, by bisection with single-element reads."""
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) // 2
        if float(ds[mid]["time"]) < t:
            lo = mid + 1
        else:
            hi = mid
    return lo


def _check_stored(path: str, ds, i0: int, i1: int) -> None:
    """The rows i0..i1 are stored in the file: a chunked dataset whose chunks were never
    written would read as its fill value (data made up), a contiguous one whose bytes
    are not allocated likewise."""
    if i1 <= i0:
        return
    if ds.chunks:
        c = int(ds.chunks[0])
        need = set(range(i0 // c, (i1 - 1) // c + 1))
        have = set()
        try:
            for k in range(ds.id.get_num_chunks()):
                have.add(int(ds.id.get_chunk_info(k).chunk_offset[0]) // c)
        except (AttributeError, OSError, ValueError):
            return  # an HDF5 library that cannot list chunks: reading proceeds
        missing = sorted(need - have)
        if missing:
            raise SourceError(path, f"'/{GROUP}/{DATASET}': {len(missing)} of its chunks of {c} samples are not stored (the first at sample {missing[0] * c}); they would read as fill values")
    elif ds.id.get_storage_size() < ds.shape[0] * ds.dtype.itemsize and not ds.is_virtual and not ds.id.get_create_plist().get_external_count():
        raise SourceError(path, f"'/{GROUP}/{DATASET}' declares {ds.shape[0]:,} samples but stores {ds.id.get_storage_size():,} bytes of the {ds.shape[0] * ds.dtype.itemsize:,} they need")


def read_session(
    path: str | os.PathLike,
    start: float | None = None,
    end: float | None = None,
    *,
    row: dict | None = None,
    allow_external: bool = False,
) -> Session:
    """Read an emg2pose session file, checked.

    `start`/`end` select a time range ``start <= time < end`` in seconds from the first
    sample (not unix time); only that range is read from the file. `row` is the file's
    metadata.csv row, if known. A file reading bytes from other files (HDF5 external
    links, external storage, virtual datasets) is refused unless `allow_external`.
    """
    path = os.fspath(path)
    with open_h5(path, allow_external) as f:
        group, ds = _check_dataset(path, f)
        n = ds.shape[0]
        meta = _meta(path, group.attrs, n, row)
        i0, i1 = 0, n
        if n and (start is not None or end is not None):
            t0 = float(ds[0]["time"])
            if start is not None:
                i0 = _index_of_time(ds, n, t0 + float(start))
            if end is not None:
                i1 = max(i0, _index_of_time(ds, n, t0 + float(end)))
        _check_stored(path, ds, i0, i1)
        try:
            rec = ds[i0:i1]
        except OSError as e:
            raise SourceError(path, f"cannot read samples {i0}..{i1} (truncated file?): {e}") from None
        except MemoryError:
            raise SourceError(path, f"samples {i0}..{i1} ({(i1 - i0) * ds.dtype.itemsize / 1e9:,.1f} GB) do not fit in memory") from None
    time = np.ascontiguousarray(rec["time"], dtype=np.float64)
    time_warnings = _check_time(path, time, i0)
    if time_warnings:
        meta = replace(meta, warnings=meta.warnings + tuple(time_warnings))
    emg = np.ascontiguousarray(rec["emg"], dtype=np.float32)
    ja = np.ascontiguousarray(rec["joint_angles"], dtype=np.float32)
    del rec
    _check_finite(path, "emg", emg, i0)
    _check_finite(path, "joint_angles", ja, i0)
    return Session(time=time, emg=emg, joint_angles=ja, meta=meta, offset=i0)
