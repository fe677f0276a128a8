"""The emg2tendon store: one Zarr v3 hierarchy holding sources and tendon outputs.

Layout (docs/store.md has the measurements behind every choice)::

    DST/
      zarr.json                     root group; attributes["e2t"]: format, version, layout
      manifest.parquet              one row per session, keyed by `filename` (Polars)
      sessions/                     group
        <filename>/                 group per session; attributes["e2t"]: metadata, report,
                                    runs, parameters, checksums, and the completeness marker
          emg            (T, 16) float32   as in the source, bit-exact
          joint_angles   (T, 20) float32   as in the source, bit-exact
          ik_valid       (T,)    bool
          time           (T,)    float64   only when the source time is not regular
          tendon/                   group, 500 Hz: frame k is at source sample 4k
            ctrl         (n, 39) float32
            act          (n, 39) float32
            joint_angles (n, 20) float32   achieved pose, emg2pose order, radians
            status       (n,)    uint8     codes into attributes["codes"] (e2t.tendon.QP_STATUS)
            valid        (n,)    bool
            time         (n,)    float64   only when the source time is not regular

Every array is one shard (one object) per session, cut into ~1 MiB chunks along time;
floating arrays are transposed inside the chunk (each channel's series contiguous), then
Blosc-Zstd with byte shuffle. Only codecs of zarr-python itself are used, so plain
zarr-python reads everything.

A session group is trusted only when its ``zarr.json`` says ``attributes.e2t.complete``
is true: that attribute is written last, after every array, and removed first when a
session is rewritten. A manifest row is trusted only when its session's marker exists
and agrees with it (source checksum and parameter hash).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import io
import json
import math
import os
import shutil
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from e2t.errors import E2TError
from e2t.myohand import EMG_CHANNELS, JOINT_NAMES, SAMPLE_RATE

FORMAT = "e2t-store/1"
SESSION_FORMAT = "e2t-session/1"
SESSIONS = "sessions"
MANIFEST = "manifest.parquet"
LOCK = ".e2t-convert.lock"

EMG_NAMES: tuple[str, ...] = tuple(f"emg{i:02d}" for i in range(EMG_CHANNELS))
"""Names of the 16 EMG channels (emg2pose gives none: their order in the file)."""

SOURCE_ARRAYS = ("emg", "joint_angles", "ik_valid")
TENDON_ARRAYS = ("tendon/ctrl", "tendon/act", "tendon/joint_angles", "tendon/status", "tendon/valid")

DEFAULT_KEEP_BITS = 16
"""Mantissa bits kept in the float32 tendon outputs (23 = all of float32)."""

CHUNK_SAMPLES = 16384  # rows per chunk of the 2 kHz 2-D arrays: 1 MiB of EMG, 1.25 MiB of joint angles
CHUNK_FRAMES = 8192  # rows per chunk of the 500 Hz 2-D arrays: 1.25 MiB of ctrl or act
BLOSC_LEVEL = 3  # zstd level inside Blosc: 5 compresses 0.4-2% better at half the speed (docs/store.md)
BLOSC_BLOCK = 1 << 20  # blosc block size: one block per ~1 MiB chunk compresses better than blosc's default
LONG = 4
"""``compact``: LONG_ARRAYS in chunks and Blosc blocks LONG times as long (65,536 samples,
32,768 frames: ~5 MiB): zstd's longer context takes 4-12% off them (docs/store.md)."""
LONG_ARRAYS = ("joint_angles", "tendon/ctrl", "tendon/act", "tendon/joint_angles")
LAYOUTS = ("compact", "fast")
"""Array layouts: ``compact`` (Blosc-zstd in 1 MiB blocks: the smallest store) and
``fast`` (EMG and joint angles uncompressed, channel-major: a random window is a copy
out of the page cache, no decoding; docs/store.md)."""
DEFAULT_LAYOUT = "compact"
FAST_CODEC: tuple[str, int] | None = None
"""``fast``'s codec for FAST_ARRAYS: None = uncompressed (the measured winner for random
windows); ``("lz4hc", 5)`` is the earlier fast layout (Blosc
blocks of FAST_BLOCK bytes), which the loader still reads in part."""
FAST_BLOCK = 8192  # bytes: 2,048 samples of one channel (only with a FAST_CODEC)
FAST_ARRAYS = ("emg", "joint_angles")  # ctrl/act windows are resampled: that, not decoding, is their cost


class StoreError(E2TError):
    """A store is missing, not an e2t store, or inconsistent: names the store and the problem."""

    def __init__(self, where: str, problem: str) -> None:
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")


@contextlib.contextmanager
def _warnings_off():
    """zarr warns about things this store does on purpose (a Parquet file at the root,
    no consolidated metadata, Numcodecs-free codecs): silence exactly those."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*is not recognized as a component of a Zarr hierarchy")
        warnings.filterwarnings("ignore", message=".*[Cc]onsolidated metadata.*")
        yield


def utcnow() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def e2t_version() -> str:
    try:
        from e2t import __version__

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
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(bufsize)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def array_sha256(x: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(x).view(np.uint8).reshape(-1).data).hexdigest()


def round_mantissa(x: np.ndarray, keep_bits: int) -> np.ndarray:
    """float32 copy of x with the mantissa rounded (to nearest, ties to even) to
    `keep_bits` bits; relative error at most 2**-(keep_bits+1). NaN and inf kept."""
    y = np.array(x, dtype=np.float32, copy=True, order="C")
    if keep_bits >= 23:
        return y
    if keep_bits < 1:
        raise ValueError("keep_bits must be in 1..23")
    drop = np.uint32(23 - keep_bits)
    b = y.view(np.uint32)
    finite = np.isfinite(y)
    half = np.uint32((1 << (23 - keep_bits - 1)) - 1)
    mask = np.uint32((0xFFFFFFFF >> int(drop)) << int(drop))
    r = (b + half + ((b >> drop) & np.uint32(1))) & mask
    b[finite] = r[finite]
    return y


# ---------------------------------------------------------------------------
# where a store lives: a local folder or an fsspec URL


def is_url(s: str) -> bool:
    return "://" in s


@dataclass
class Location:
    """A store's place: the zarr store object, and raw file access beside it (for the
    manifest and the lock). Local paths use zarr's LocalStore (atomic writes); URLs use
    FsspecStore."""

    url: str
    storage_options: dict | None = None
    read_only: bool = False
    zstore: Any = field(init=False, repr=False)
    fs: Any = field(init=False, default=None, repr=False)
    root: str = field(init=False)

    def __post_init__(self) -> None:
        import zarr.storage

        url = os.fspath(self.url)
        self.url = url
        if is_url(url):
            import fsspec

            opts = dict(self.storage_options or {})
            protocol = url.split("://", 1)[0]
            if protocol == "file":
                opts.setdefault("auto_mkdir", True)
            try:
                self.fs, self.root = fsspec.url_to_fs(url, **opts)
            except (ImportError, ValueError) as e:
                raise StoreError(url, f"cannot open this URL: {e}") from None
            self.root = self.root.rstrip("/")
            self.zstore = zarr.storage.FsspecStore.from_url(url, storage_options=opts, read_only=self.read_only)
        else:
            self.root = str(Path(url).absolute())
            if self.read_only and not Path(self.root).is_dir():
                raise StoreError(url, "no such store (not a directory)")
            self.zstore = zarr.storage.LocalStore(self.root, read_only=self.read_only)

    # which processes can see it
    @property
    def local(self) -> bool:
        return self.fs is None

    @property
    def protocol(self) -> str:
        if self.fs is None:
            return "local"
        p = self.fs.protocol
        return p[0] if isinstance(p, (tuple, list)) else str(p)

    @property
    def shared(self) -> bool:
        """Whether another process on this machine sees the same store (memory:// does not)."""
        return self.protocol != "memory"

    def picklable(self) -> tuple:
        return (self.url, self.storage_options)

    # raw files
    def _path(self, key: str) -> str:
        return f"{self.root}/{key}" if key else self.root

    def read_bytes(self, key: str) -> bytes | None:
        p = self._path(key)
        try:
            if self.fs is None:
                with open(p, "rb") as f:
                    return f.read()
            return self.fs.cat_file(p)
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            return None

    def read_many(self, keys: list[str]) -> dict[str, bytes | None]:
        if self.fs is None or not keys:
            return {k: self.read_bytes(k) for k in keys}
        paths = [self._path(k) for k in keys]
        got = self.fs.cat(paths, on_error="omit")
        out = {}
        for k, p in zip(keys, paths):
            v = got.get(p)
            if v is None:  # some filesystems key results without the protocol or a leading slash
                v = got.get(p.lstrip("/"))
            out[k] = v if isinstance(v, (bytes, bytearray)) else None
        return out

    def write_bytes(self, key: str, data: bytes) -> None:
        """Write a raw file atomically: temp then rename (local), temp then move (fsspec),
        plain write (memory://, whose writes are atomic already)."""
        p = self._path(key)
        tmp = f"{p}.tmp-{uuid.uuid4().hex[:12]}"
        if self.fs is None:
            Path(p).parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, p)
        elif self.protocol == "memory":
            self.fs.pipe_file(p, data)
        else:
            self.fs.pipe_file(tmp, data)
            self.fs.mv(tmp, p)

    def exists(self, key: str) -> bool:
        p = self._path(key)
        return os.path.exists(p) if self.fs is None else bool(self.fs.exists(p))

    def delete(self, key: str) -> None:
        p = self._path(key)
        with contextlib.suppress(FileNotFoundError):
            if self.fs is None:
                if os.path.isdir(p):
                    shutil.rmtree(p)
                elif os.path.exists(p):
                    os.remove(p)
            elif self.fs.exists(p):
                self.fs.rm(p, recursive=True)

    def list_dir(self, key: str) -> list[str]:
        p = self._path(key)
        try:
            if self.fs is None:
                return sorted(os.listdir(p))
            return sorted(e.rstrip("/").rsplit("/", 1)[-1] for e in self.fs.ls(p, detail=False))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def is_empty(self) -> bool:
        return not [n for n in self.list_dir("") if n != LOCK]

    def size_bytes(self, key: str = "") -> int | None:
        """Bytes stored under `key` (None if the filesystem cannot say)."""
        p = self._path(key)
        if self.fs is not None:
            try:
                return int(self.fs.du(p))
            except Exception:
                return None
        total = 0
        for dirpath, _, files in os.walk(p):
            for f in files:
                with contextlib.suppress(OSError):
                    total += os.path.getsize(os.path.join(dirpath, f))
        return total

    # zarr
    def group(self, path: str = "", mode: str = "r"):
        import zarr

        with _warnings_off():
            return zarr.open_group(self.zstore, path=path, mode=mode, zarr_format=3, use_consolidated=False)


_LOCATIONS: dict[tuple, Location] = {}


def location(url: str, storage_options: dict | None = None, read_only: bool = False) -> Location:
    """A Location, cached per process (keeps zarr's store object and handles open)."""
    key = (os.fspath(url), json.dumps(storage_options or {}, sort_keys=True), read_only)
    loc = _LOCATIONS.get(key)
    if loc is None:
        loc = _LOCATIONS[key] = Location(os.fspath(url), storage_options, read_only)
    return loc


def _e2t_attrs(raw: bytes | None) -> dict | None:
    """The ``e2t`` attributes of a group's zarr.json, if it has them."""
    if raw is None:
        return None
    try:
        doc = json.loads(raw)
    except ValueError:
        return None
    e = (doc.get("attributes") or {}).get("e2t") if isinstance(doc, dict) else None
    return e if isinstance(e, dict) else None


def read_root_attrs(loc: Location) -> dict | None:
    """The root group's e2t attributes, or None if there is no e2t store there."""
    e = _e2t_attrs(loc.read_bytes("zarr.json"))
    if e is None or not str(e.get("format", "")).startswith("e2t-store/"):
        return None
    return e


def create_root(loc: Location) -> dict:
    """Create an empty e2t store (root group, sessions group, empty manifest)."""
    attrs = {
        "format": FORMAT,
        "created_at": utcnow(),
        "created_by": f"e2t {e2t_version()}",
        "layout": "sessions/<filename>/{emg,joint_angles,ik_valid,time?,tendon/{ctrl,act,joint_angles,status,valid,time?}}",
        "manifest": MANIFEST,
        "description": "emg2tendon: emg2pose sEMG and joint angles with MyoHand muscle controls (see docs/store.md)",
    }
    root = loc.group("", mode="a")
    root.attrs.update({"e2t": attrs})
    root.require_group(SESSIONS)
    write_manifest(loc, empty_manifest())
    return attrs


# ---------------------------------------------------------------------------
# one session: arrays and attributes


@dataclass
class SessionPayload:
    """Everything written for one session: arrays by path inside the session group, and
    the e2t attributes of the session and tendon groups."""

    name: str
    arrays: dict[str, np.ndarray]
    attrs: dict
    tendon_attrs: dict
    layout: str = DEFAULT_LAYOUT

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.arrays.values())


def time_layout(time: np.ndarray, rate: float = SAMPLE_RATE) -> dict:
    """How a session's time is stored: ``regular`` (time[k] == start + k / rate, checked
    bit for bit in float64) or ``array`` (the exact float64 timestamps)."""
    time = np.asarray(time, dtype=np.float64)
    if len(time) and np.array_equal(time, time[0] + np.arange(len(time), dtype=np.float64) / rate):
        return {"storage": "regular", "start": float(time[0]), "rate_hz": float(rate), "formula": "time[k] = start + k / rate_hz (float64)"}
    return {"storage": "array", "rate_hz": float(rate), "array": "time"}


def regular_time(layout: dict, i0: int, i1: int) -> np.ndarray:
    return layout["start"] + np.arange(i0, i1, dtype=np.float64) / layout["rate_hz"]


def session_payload(session, result, *, row: dict, source: dict, params: dict, phash: str, keep_bits: int = DEFAULT_KEEP_BITS, layout: str = DEFAULT_LAYOUT) -> SessionPayload:
    """Arrays and attributes of one converted session (`session`: an e2t.Session;
    `result`: its e2t.tendon.TendonResult)."""
    from e2t.tendon import QP_STATUS

    name = session.meta.filename
    time = np.asarray(session.time, dtype=np.float64)
    factor = int(result.report.get("model", {}).get("factor", 4))
    t_layout = time_layout(time)
    n = len(result.time)
    if n != -(-len(time) // factor):
        raise ValueError(f"the tendon result has {n} frames for {len(time)} samples (expected ceil(T/{factor}))")
    for k, w in (("ctrl", None), ("act", None), ("joint_angles", len(JOINT_NAMES)), ("valid", 0), ("status", 0)):
        shape = np.shape(getattr(result, k))
        if shape[0] != n or (w == 0 and len(shape) != 1) or (w and shape[1:] != (w,)):
            raise ValueError(f"the tendon result's {k} has shape {shape} for {n} frames")
    arrays: dict[str, np.ndarray] = {
        "emg": np.ascontiguousarray(session.emg, dtype=np.float32),
        "joint_angles": np.ascontiguousarray(session.joint_angles, dtype=np.float32),
        "ik_valid": np.ascontiguousarray(session.ik_valid, dtype=bool),
    }
    if t_layout["storage"] == "array":
        arrays["time"] = time
    valid = np.asarray(result.valid, dtype=bool)
    for k in ("ctrl", "act", "joint_angles"):
        y = round_mantissa(getattr(result, k), keep_bits)
        y[~valid] = np.nan  # the contract: NaN outside valid frames, nowhere else
        arrays[f"tendon/{k}"] = y
    arrays["tendon/status"] = np.ascontiguousarray(result.status, dtype=np.uint8)
    arrays["tendon/valid"] = valid
    if getattr(result, "tracking_error", None) is not None:  # the worst joint's departure per frame (deg)
        te = np.asarray(result.tracking_error, dtype=np.float32).copy()
        te[~valid] = np.nan
        arrays["tendon/tracking_error"] = te
    from e2t.simulate import keyframe_arrays, keyframe_attrs

    keyframes = keyframe_arrays(result)  # exact start states for simulations (e2t.simulate)
    arrays.update(keyframes)
    tendon_rate = SAMPLE_RATE / factor
    if t_layout["storage"] == "regular" and np.array_equal(np.asarray(result.time, dtype=np.float64), regular_time({"start": t_layout["start"], "rate_hz": tendon_rate}, 0, n)):
        tt_layout = {"storage": "regular", "start": t_layout["start"], "rate_hz": tendon_rate, "formula": "time[k] = start + k / rate_hz (float64)"}
    else:
        tt_layout = {"storage": "array", "rate_hz": tendon_rate, "array": "time"}
        arrays["tendon/time"] = np.ascontiguousarray(result.time, dtype=np.float64)
    muscles = list(getattr(result, "muscle_names", ()) or ())
    arrays_doc = {k: {"shape": list(v.shape), "dtype": str(v.dtype), "sha256": array_sha256(v)} for k, v in arrays.items()}
    report = jsonable(result.report)
    attrs = {
        "format": SESSION_FORMAT,
        "complete": True,
        "filename": name,
        "samples": int(len(time)),
        "frames": int(n),
        "rate_hz": SAMPLE_RATE,
        "time": t_layout,
        "source": jsonable(source),
        "params": jsonable(params),
        "params_hash": phash,
        "keep_bits": int(keep_bits),
        "layout": layout,
        "arrays": arrays_doc,
        "channels": list(EMG_NAMES),
        "joints": list(JOINT_NAMES),
        "muscles": muscles,
        "warnings": list(session.meta.warnings),
        "e2t_version": e2t_version(),
        "converted_at": utcnow(),
        "row": jsonable(row),
    }
    tendon_attrs = {
        "rate_hz": tendon_rate,
        "factor": factor,
        "frames": int(n),
        "time": tt_layout,
        "frame_to_sample": f"frame k is at source sample {factor}*k",
        "muscles": muscles,
        "joints": list(JOINT_NAMES),
        "status_codes": list(QP_STATUS),
        "keep_bits": int(keep_bits),
        "nan_outside_valid": True,
        "report": report,
        "runs": jsonable(result.runs),
    }
    if keyframes:
        tendon_attrs["keyframes"] = keyframe_attrs()
    return SessionPayload(name=name, arrays=arrays, attrs=attrs, tendon_attrs=tendon_attrs, layout=layout)


def _array_spec(path: str, x: np.ndarray, layout: str = DEFAULT_LAYOUT) -> dict:
    """Chunks, shard and codecs of one array (the measured choice: docs/store.md)."""
    from zarr.codecs import BloscCodec, TransposeCodec, ZstdCodec

    rows = x.shape[0]
    if x.dtype == np.float32 and x.ndim == 2:
        long = LONG if (layout != "fast" and path in LONG_ARRAYS) else 1
        target = (CHUNK_SAMPLES if not path.startswith("tendon/") else CHUNK_FRAMES) * long
        filters = [TransposeCodec(order=(1, 0))]
        if layout == "fast" and path in FAST_ARRAYS:
            compressors = None if FAST_CODEC is None else [BloscCodec(cname=FAST_CODEC[0], clevel=FAST_CODEC[1], shuffle="shuffle", typesize=4, blocksize=FAST_BLOCK)]
        else:
            compressors = [BloscCodec(cname="zstd", clevel=BLOSC_LEVEL, shuffle="shuffle", typesize=4, blocksize=BLOSC_BLOCK * long)]
    elif x.dtype == np.float32:  # 1-D (tendon/tracking_error): byte shuffle halves what zstd alone leaves
        target = CHUNK_SAMPLES * 4 if not path.startswith("tendon/") else CHUNK_FRAMES * 4
        filters = []
        compressors = [BloscCodec(cname="zstd", clevel=BLOSC_LEVEL, shuffle="shuffle", typesize=4, blocksize=BLOSC_BLOCK)]
    elif x.dtype == np.float64:
        target = CHUNK_SAMPLES * 4 if not path.startswith("tendon/") else CHUNK_FRAMES * 4
        filters = []
        compressors = [BloscCodec(cname="zstd", clevel=BLOSC_LEVEL, shuffle="shuffle", typesize=8, blocksize=BLOSC_BLOCK)]
    else:  # bool, uint8
        target = CHUNK_SAMPLES * 16 if not path.startswith("tendon/") else CHUNK_FRAMES * 16
        filters = []
        compressors = [ZstdCodec(level=3)]
    chunk = max(1, min(target, rows))
    if layout == "fast" and path in FAST_ARRAYS and FAST_CODEC is None and rows > chunk:
        chunk = -(-rows // -(-rows // chunk))  # uncompressed: equal chunks, the last one barely padded
    shard = max(chunk, -(-rows // chunk) * chunk)
    dims = {
        "emg": ("time", "channel"),
        "joint_angles": ("time", "joint"),
        "ik_valid": ("time",),
        "time": ("time",),
        "tendon/ctrl": ("frame", "muscle"),
        "tendon/act": ("frame", "muscle"),
        "tendon/joint_angles": ("frame", "joint"),
        "tendon/status": ("frame",),
        "tendon/valid": ("frame",),
        "tendon/tracking_error": ("frame",),
        "tendon/time": ("frame",),
        "tendon/keyframe": ("keyframe",),
        "tendon/keyframe_qpos": ("keyframe", "qpos"),
        "tendon/keyframe_qvel": ("keyframe", "qvel"),
        "tendon/keyframe_act": ("keyframe", "muscle"),
    }.get(path)
    fill = np.nan if x.dtype.kind == "f" and path.startswith("tendon/") else (False if x.dtype == bool else 0)
    return {
        "chunks": (chunk, *x.shape[1:]),
        "shards": (shard, *x.shape[1:]),
        "filters": filters,
        "compressors": compressors,
        "dimension_names": dims,
        "fill_value": fill,
    }


_ARRAY_ATTRS = {
    "emg": lambda p: {"channels": list(EMG_NAMES), "rate_hz": SAMPLE_RATE, "units": "as in the source (high-pass filtered sEMG)"},
    "joint_angles": lambda p: {"joints": list(JOINT_NAMES), "rate_hz": SAMPLE_RATE, "units": "rad"},
    "ik_valid": lambda p: {"rate_hz": SAMPLE_RATE, "meaning": "false where all 20 joint angles are within 1e-6 rad of zero (IK failure)"},
    "time": lambda p: {"units": "unix seconds", "rate_hz": SAMPLE_RATE},
    "tendon/ctrl": lambda p: {"muscles": p.tendon_attrs["muscles"], "meaning": "control applied from frame k to k+1", "units": "1", "keep_bits": p.tendon_attrs["keep_bits"]},
    "tendon/act": lambda p: {"muscles": p.tendon_attrs["muscles"], "meaning": "muscle activation at frame k", "units": "1", "keep_bits": p.tendon_attrs["keep_bits"]},
    "tendon/joint_angles": lambda p: {"joints": list(JOINT_NAMES), "meaning": "achieved (simulated) pose, emg2pose order", "units": "rad", "keep_bits": p.tendon_attrs["keep_bits"]},
    "tendon/status": lambda p: {"codes": p.tendon_attrs["status_codes"]},
    "tendon/valid": lambda p: {"meaning": "frame simulated (inside a valid run); tendon outputs are NaN elsewhere"},
    "tendon/time": lambda p: {"units": "unix seconds", "rate_hz": p.tendon_attrs["rate_hz"]},
    "tendon/tracking_error": lambda p: {"meaning": "per frame, the largest |achieved - conditioned reference| over the 20 joints", "units": "deg"},
    "tendon/keyframe": lambda p: {"meaning": "model frames of the stored start states (first frame of every valid run, then every attributes['keyframes']['every'] frames)"},
    "tendon/keyframe_qpos": lambda p: {"meaning": "exact MyoHand qpos at each keyframe (MuJoCo order)", "units": "rad"},
    "tendon/keyframe_qvel": lambda p: {"meaning": "exact MyoHand qvel at each keyframe (MuJoCo order)", "units": "rad/s"},
    "tendon/keyframe_act": lambda p: {"muscles": p.tendon_attrs["muscles"], "meaning": "exact muscle activation at each keyframe", "units": "1"},
}


def session_key(name: str) -> str:
    return f"{SESSIONS}/{name}"


def check_name(name: str) -> None:
    if not name or "/" in name or name in (".", "..") or name.startswith("__") or name.startswith("."):
        raise StoreError(name, "not a usable session name (empty, has '/', or starts with '.' or '__')")


def invalidate_session(loc: Location, name: str) -> None:
    """Remove a session group, its marker first: a kill at any point of the removal
    leaves no group that looks complete."""
    key = session_key(name)
    loc.delete(f"{key}/zarr.json")
    loc.delete(key)


def write_session(loc: Location, payload: SessionPayload) -> dict:
    """Write one session: old group removed (marker first), group created with
    ``complete: false``, every array written, then the attributes with ``complete:
    true`` last. Returns the final attributes."""
    name = payload.name
    check_name(name)
    invalidate_session(loc, name)
    with _warnings_off():
        sessions = loc.group(SESSIONS, mode="a")
        g = sessions.create_group(name, attributes={"e2t": {"format": SESSION_FORMAT, "complete": False, "filename": name, "started_at": utcnow()}})
        g.create_group("tendon", attributes={"e2t": payload.tendon_attrs})
        _write_arrays(loc, session_key(name), payload)
        stored = loc.size_bytes(session_key(name))
        payload.attrs["stored_bytes"] = stored
        if isinstance(payload.attrs.get("row"), dict):
            payload.attrs["row"]["stored_bytes"] = stored
        # last: the marker (zarr.json rewritten whole; LocalStore writes it atomically)
        g.attrs.put({"e2t": payload.attrs})
    return payload.attrs


def _write_arrays(loc: Location, base: str, payload: SessionPayload) -> None:
    """Create and fill a session's arrays concurrently (one event-loop round trip:
    zarr's per-call overhead is milliseconds, which tiny sessions would feel)."""
    import asyncio

    from zarr.api.asynchronous import create_array
    from zarr.core.sync import sync

    async def one(path: str, x: np.ndarray) -> None:
        a = await create_array(
            loc.zstore,
            name=f"{base}/{path}",
            shape=x.shape,
            dtype=x.dtype,
            attributes=_ARRAY_ATTRS[path](payload),
            config={"write_empty_chunks": True},
            overwrite=False,
            **_array_spec(path, x, payload.layout),
        )
        if x.size:
            await a.setitem(Ellipsis, x)

    async def all_() -> None:
        await asyncio.gather(*(one(p, x) for p, x in payload.arrays.items()))

    sync(all_())


def parse_marker(raw: bytes | None) -> dict | None:
    """A session group's e2t attributes from its zarr.json, if it is complete."""
    e = _e2t_attrs(raw)
    if e is None or e.get("complete") is not True or e.get("format") != SESSION_FORMAT:
        return None
    return e


def read_markers(loc: Location, names: list[str]) -> dict[str, dict | None]:
    """The completeness markers of many sessions (None: absent or incomplete)."""
    raw = loc.read_many([f"{session_key(n)}/zarr.json" for n in names])
    return {n: parse_marker(raw[f"{session_key(n)}/zarr.json"]) for n in names}


def is_temp_name(name: str) -> bool:
    """A temporary file of zarr's LocalStore (``zarr.<hex>.partial``): it writes
    ``zarr.json`` through one, and creating a group writes one for each parent group
    (dropped when the parent exists). A process killed at that moment leaves it. Also
    e2t's own ``<name>.tmp-<hex>`` of :meth:`Location.write_bytes` (the manifest)."""
    return name.endswith(".partial") or ".tmp-" in name


def list_session_groups(loc: Location) -> list[str]:
    return [n for n in loc.list_dir(SESSIONS) if n != "zarr.json" and not n.startswith(".") and not is_temp_name(n)]


def remove_temp_files(loc: Location) -> list[str]:
    """Delete the temporary files an interrupted run left at the root and in
    ``sessions/`` (call only while holding the store's lock). Returns their keys.
    Temporary files inside a session group need no care: such a group has no
    completeness marker and is rewritten whole."""
    gone = []
    for base in ("", SESSIONS):
        for n in loc.list_dir(base):
            if is_temp_name(n):
                key = f"{base}/{n}" if base else n
                loc.delete(key)
                gone.append(key)
    return gone


# ---------------------------------------------------------------------------
# the manifest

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
    buf = io.BytesIO()
    df.write_parquet(buf, compression="zstd", statistics=False)
    loc.write_bytes(MANIFEST, buf.getvalue())


def read_manifest(loc: Location) -> pl.DataFrame:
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


# ---------------------------------------------------------------------------
# reading


class TendonArrays:
    """The 500 Hz arrays of a stored session (zarr arrays: slicing reads only the chunks
    it needs)."""

    def __init__(self, group, attrs: dict):
        self._g = group
        self.attrs = attrs
        self.ctrl = group["ctrl"]
        self.act = group["act"]
        self.joint_angles = group["joint_angles"]
        self.status = group["status"]
        self.valid = group["valid"]
        self._time = group["time"] if attrs["time"]["storage"] == "array" else None
        try:  # stores made before it existed have no per-frame tracking error
            self.tracking_error = group["tracking_error"]
        except KeyError:
            self.tracking_error = None

    @property
    def frames(self) -> int:
        return int(self.ctrl.shape[0])

    @property
    def rate(self) -> float:
        return float(self.attrs["rate_hz"])

    @property
    def factor(self) -> int:
        return int(self.attrs["factor"])

    @property
    def muscle_names(self) -> tuple[str, ...]:
        return tuple(self.attrs["muscles"])

    def time(self, k0: int = 0, k1: int | None = None) -> np.ndarray:
        k1 = self.frames if k1 is None else min(k1, self.frames)
        if self._time is not None:
            return np.asarray(self._time[k0:k1])
        return regular_time(self.attrs["time"], k0, k1)


class StoredSession:
    """One session of a store: metadata in memory, arrays lazy (zarr arrays; a slice
    reads only the chunks it touches)."""

    def __init__(self, store: Store, name: str, row: dict, group, attrs: dict):
        self.store = store
        self.name = name
        self.row = row
        self.attrs = attrs
        self._g = group
        self.emg = group["emg"]
        self.joint_angles = group["joint_angles"]
        self.ik_valid = group["ik_valid"]
        self._time = group["time"] if attrs["time"]["storage"] == "array" else None
        tg = group["tendon"]
        self.tendon = TendonArrays(tg, tg.attrs["e2t"])
        self._time_cache: np.ndarray | None = None

    # metadata
    @property
    def meta(self) -> dict:
        return self.row

    @property
    def report(self) -> dict:
        """The fidelity report of the tendon computation (e2t.tendon's, as JSON)."""
        return self.tendon.attrs.get("report") or {}

    @property
    def params(self) -> dict:
        """Every conversion parameter (the tendon method's and ``keep_bits``)."""
        return self.attrs.get("params") or {}

    @property
    def runs(self) -> list[dict]:
        """The simulated runs: first frame, frame count, initial qpos/qvel/act."""
        return self.tendon.attrs.get("runs") or []

    def simulate(self, ctrl, start_frame: int = 0, *, threads: int | None = None) -> np.ndarray:
        """MyoHand driven by `ctrl` ((n, 39) in [0, 1], 500 Hz) from the recorded state at
        model frame `start_frame`: the (n, 20) emg2pose angles (radians) of frames
        start_frame.. (NaN past the end of its valid run). See `e2t.simulate`."""
        from e2t.simulate import simulate_session

        return simulate_session(self, ctrl, int(start_frame), threads=threads)

    def start_state(self, frame: int) -> dict[str, np.ndarray]:
        """The recorded MyoHand state (qpos, qvel, act) at model frame `frame`."""
        from e2t.simulate import start_state

        return start_state(self, frame)

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(self.attrs.get("channels", EMG_NAMES))

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.attrs.get("joints", JOINT_NAMES))

    @property
    def samples(self) -> int:
        return int(self.emg.shape[0])

    def __len__(self) -> int:
        return self.samples

    @property
    def duration(self) -> float:
        return self.samples / SAMPLE_RATE

    def __repr__(self) -> str:
        r = self.row
        return f"StoredSession({self.name!r}, user={r.get('user')!r}, stage={r.get('stage')!r}, split={r.get('split')!r}, samples={self.samples}, frames={self.tendon.frames})"

    # time
    def time(self, i0: int = 0, i1: int | None = None) -> np.ndarray:
        """Unix seconds of source samples i0..i1."""
        i1 = self.samples if i1 is None else min(i1, self.samples)
        if self._time is None:
            return regular_time(self.attrs["time"], i0, i1)
        if self._time_cache is not None:
            return self._time_cache[i0:i1]
        return np.asarray(self._time[i0:i1])

    def index(self, seconds: float) -> int:
        """First sample whose time is >= time[0] + seconds."""
        if self.samples == 0:
            return 0
        if self._time is None:
            return int(min(self.samples, max(0, math.ceil(seconds * self.attrs["time"]["rate_hz"] - 1e-9))))
        if self._time_cache is None:
            self._time_cache = np.asarray(self._time[:])
        t = self._time_cache
        return int(np.searchsorted(t, t[0] + seconds, side="left"))

    def read(self, start: float | None = None, end: float | None = None) -> dict[str, np.ndarray]:
        """A time range ``start <= t - t0 < end`` (seconds from the first sample) of every
        array; only the chunks that cover it are read. Tendon arrays (``tendon_*``) cover
        the model frames whose source sample lies in the range."""
        i0 = 0 if start is None else self.index(start)
        i1 = self.samples if end is None else max(i0, self.index(end))
        f = self.tendon.factor
        k0, k1 = -(-i0 // f), min(self.tendon.frames, -(-i1 // f))
        k1 = max(k0, k1)
        out = {
            "time": self.time(i0, i1),
            "emg": np.asarray(self.emg[i0:i1]),
            "joint_angles": np.asarray(self.joint_angles[i0:i1]),
            "ik_valid": np.asarray(self.ik_valid[i0:i1]),
            "tendon_time": self.tendon.time(k0, k1),
            "tendon_ctrl": np.asarray(self.tendon.ctrl[k0:k1]),
            "tendon_act": np.asarray(self.tendon.act[k0:k1]),
            "tendon_joint_angles": np.asarray(self.tendon.joint_angles[k0:k1]),
            "tendon_status": np.asarray(self.tendon.status[k0:k1]),
            "tendon_valid": np.asarray(self.tendon.valid[k0:k1]),
        }
        out["offset"] = np.int64(i0)
        out["tendon_offset"] = np.int64(k0)
        return out


class Store:
    """An e2t store, opened: the manifest in memory, sessions opened on demand."""

    def __init__(self, loc: Location, attrs: dict, manifest: pl.DataFrame):
        self.loc = loc
        self.attrs = attrs
        self.manifest = manifest
        self._sessions: dict[str, StoredSession] = {}
        self._groups = None

    @property
    def url(self) -> str:
        return self.loc.url

    def __repr__(self) -> str:
        counts = dict(self.manifest.group_by("status").len().iter_rows()) if self.manifest.height else {}
        return f"Store({self.url!r}, sessions={self.manifest.height}, {counts})"

    def __len__(self) -> int:
        return self.manifest.height

    def __contains__(self, name: str) -> bool:
        return name in self._ok_names()

    def _ok_names(self) -> set[str]:
        return set(self.manifest.filter(pl.col("status") == "ok")["filename"].to_list())

    def select(self, split: str | None = None, generalization: str | None = None, *, status: str | None = "ok", where: pl.Expr | None = None) -> pl.DataFrame:
        """Manifest rows of a split / generalization group (``ok`` rows by default)."""
        from e2t.source import split_filter

        df = self.manifest.filter(split_filter(split, generalization))
        if status is not None:
            df = df.filter(pl.col("status") == status)
        return df.filter(where) if where is not None else df

    def sessions(self, split: str | None = None, generalization: str | None = None, *, where: pl.Expr | None = None) -> list[str]:
        """Names (file stems) of the converted sessions of a split / generalization group."""
        return self.select(split, generalization, where=where)["filename"].to_list()

    def session(self, name: str) -> StoredSession:
        """A converted session, its arrays lazy. Raises StoreError if it is not ``ok`` in
        the manifest or its group is not complete and in agreement with the manifest."""
        s = self._sessions.get(name)
        if s is not None:
            return s
        rows = self.manifest.filter(pl.col("filename") == name)
        if rows.height == 0:
            raise StoreError(self.url, f"no session {name!r} in the manifest")
        row = rows.row(0, named=True)
        if row["status"] != "ok":
            raise StoreError(self.url, f"session {name!r} is {row['status']}" + (f": {row['error']}" if row.get("error") else ""))
        marker = parse_marker(self.loc.read_bytes(f"{session_key(name)}/zarr.json"))
        if marker is None:
            raise StoreError(self.url, f"session {name!r}: its group is missing or incomplete (interrupted conversion?); run e2t convert again")
        if marker.get("params_hash") != row.get("params_hash") or (marker.get("source") or {}).get("sha256") != row.get("source_sha256"):
            raise StoreError(self.url, f"session {name!r}: its group does not match the manifest (source checksum or parameters differ)")
        with _warnings_off():
            g = self.loc.group(session_key(name), mode="r")
        s = StoredSession(self, name, row, g, marker)
        self._sessions[name] = s
        return s

    def __iter__(self):
        return iter(self.sessions())


def open_store(url: str | os.PathLike, *, storage_options: dict | None = None) -> Store:
    """Open an e2t store (a local path or an fsspec URL) for reading. Reads only the root
    metadata and the manifest; sessions open on demand with `Store.session`."""
    url = os.fspath(url)
    loc = Location(url, storage_options, read_only=True)
    attrs = read_root_attrs(loc)
    if attrs is None:
        raise StoreError(url, "not an e2t store (no zarr.json with e2t attributes at its root)")
    return Store(loc, attrs, read_manifest(loc))
