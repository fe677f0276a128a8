"""Reading: an opened store (manifest in memory) and its sessions (arrays lazy)."""

from __future__ import annotations

import math
import os
import warnings

import numpy as np
import polars as pl

from e2t.dataformat import JOINT_NAMES, SAMPLE_RATE, split_filter
from e2t.store.checks import check_marker, check_session_arrays
from e2t.store.common import EMG_NAMES, warnings_off
from e2t.errors import StoreError
from e2t.store.layout import regular_time
from e2t.store.location import Location
from e2t.store.manifest import read_manifest
from e2t.store.markers import check_name, parse_marker, read_markers, read_root_attrs, session_key


class CheckedArray:
    """A session array as zarr-python reads it, with what zarr-python does not check:
    zarr returns the fill value for a shard that is missing or empty (a deleted file, an
    HTTP error read as "not found"), and reads whatever version is at the path now. So
    each read first finds every shard file it touches present and non-empty, and after
    the read the session's marker still the version this session was opened at (a
    reconvert swaps a new version in). Either failing raises StoreError naming session,
    array and shard. Attributes other than indexing are the zarr array's."""

    def __init__(self, session: StoredSession, path: str, array):
        self._s, self._path, self._a = session, path, array
        self._rows = int((array.shards or array.chunks)[0]) if array.ndim else 1

    def __getattr__(self, name):
        return getattr(self._a, name)

    def __len__(self) -> int:
        return len(self._a)

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self[...], dtype=dtype)

    def __repr__(self) -> str:
        return f"CheckedArray({self._s.name!r}, {self._path!r}, shape={self._a.shape})"

    def _shards(self, sel) -> range:
        n = int(self._a.shape[0]) if self._a.ndim else 1
        first = sel[0] if isinstance(sel, tuple) and sel else sel
        if isinstance(first, slice) and first.step in (None, 1):
            r0, r1, _ = first.indices(n)
        elif isinstance(first, (int, np.integer)):
            r0 = int(first) % n if n else 0
            r1 = r0 + 1
        else:  # fancy selections, Ellipsis: every shard
            r0, r1 = 0, n
        if r1 <= r0:
            return range(0)
        return range(r0 // self._rows, (r1 - 1) // self._rows + 1)

    def __getitem__(self, sel):
        s = self._s
        loc = s.store.loc
        base = f"{session_key(s.name)}/{self._path}"
        for k in self._shards(sel):
            key = f"{base}/{self._a.metadata.encode_chunk_key((k,) + (0,) * (self._a.ndim - 1))}"
            size = loc.stored_size(key)
            if not size:
                raise StoreError(f"{loc.url}/{key}", f"session {s.name!r}, array {self._path!r}, shard {k}: {'missing' if size is None else 'empty'} (the store's data is incomplete; e2t never leaves a chunk unwritten)")
        try:
            out = self._a[sel]
        except StoreError:
            raise
        except Exception as e:  # zarr's codecs: a checksum that fails, bytes that do not decode, a shard cut short
            raise StoreError(f"{loc.url}/{base}", f"session {s.name!r}, array {self._path!r}: the stored bytes cannot be read back ({type(e).__name__}: {e})"[:600]) from None
        s.check_version()
        return out


class TendonArrays:
    """The 500 Hz arrays of a stored session (zarr arrays: slicing reads only the chunks
    it needs)."""

    def __init__(self, group, attrs: dict, session: StoredSession | None = None):
        self._g = group
        self.attrs = attrs

        def arr(name: str):
            a = group[name]
            return a if session is None else CheckedArray(session, f"tendon/{name}", a)

        self.ctrl = arr("ctrl")
        self.act = arr("act")
        self.joint_angles = arr("joint_angles")
        self.status = arr("status")
        self.valid = arr("valid")
        self._time = arr("time") if attrs["time"]["storage"] == "array" else None
        try:  # stores made before it existed have no per-frame tracking error
            self.tracking_error = arr("tracking_error")
        except KeyError:
            self.tracking_error = None

    @property
    def frames(self) -> int:
        """Number of 500 Hz tendon frames."""
        return int(self.ctrl.shape[0])

    @property
    def rate(self) -> float:
        """The tendon arrays' rate in Hz (500)."""
        return float(self.attrs["rate_hz"])

    @property
    def factor(self) -> int:
        """Source samples per tendon frame (4): frame k is at source sample 4k."""
        return int(self.attrs["factor"])

    @property
    def muscle_names(self) -> tuple[str, ...]:
        """MyoHand's 39 actuators, in the order of the ctrl and act columns."""
        return tuple(self.attrs["muscles"])

    def time(self, k0: int = 0, k1: int | None = None) -> np.ndarray:
        """Unix seconds of tendon frames k0..k1."""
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
        self.emg = CheckedArray(self, "emg", group["emg"])
        self.joint_angles = CheckedArray(self, "joint_angles", group["joint_angles"])
        self.ik_valid = CheckedArray(self, "ik_valid", group["ik_valid"])
        self._time = CheckedArray(self, "time", group["time"]) if attrs["time"]["storage"] == "array" else None
        tg = group["tendon"]
        self.tendon = TendonArrays(tg, tg.attrs["e2t"], self)
        self._time_cache: np.ndarray | None = None

    def check_version(self) -> None:
        """The session's group is still the version this session was opened at (same
        ``write_id``, complete); StoreError "the store changed" otherwise."""
        loc = self.store.loc
        marker = parse_marker(loc.read_bytes(f"{session_key(self.name)}/zarr.json"))
        if marker is None:
            raise StoreError(self.store.url, f"session {self.name!r}: the store changed since it was opened (its group is gone or incomplete: a convert running?); open the store again")
        if marker.get("write_id") != self.attrs.get("write_id"):
            raise StoreError(self.store.url, f"session {self.name!r}: the store changed since it was opened (its group is version {marker.get('write_id')}, this session was opened at {self.attrs.get('write_id')}); open the store again")

    # metadata
    @property
    def meta(self) -> dict:
        """The session's manifest row (a dict)."""
        return self.row

    @property
    def report(self) -> dict:
        """The fidelity report of the tendon computation (e2t.tendon.loop's, as JSON)."""
        return self.tendon.attrs.get("report") or {}

    @property
    def params(self) -> dict:
        """Every conversion parameter (the tendon method's and ``keep_bits``)."""
        return self.attrs.get("params") or {}

    @property
    def runs(self) -> list[dict]:
        """The simulated runs: first frame, frame count, initial qpos/qvel/act."""
        return self.tendon.attrs.get("runs") or []

    def array(self, path: str) -> CheckedArray:
        """Any array of the session by its path in the group (``emg``,
        ``tendon/keyframe_qpos``, ...), read as the others are (`CheckedArray`);
        KeyError if the group has none."""
        return CheckedArray(self, path, self._g[path])

    @property
    def channel_names(self) -> tuple[str, ...]:
        """Names of the 16 EMG channels, in the file's order."""
        return tuple(self.attrs.get("channels", EMG_NAMES))

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Names of the 20 emg2pose joints, in the order of the joint-angle columns."""
        return tuple(self.attrs.get("joints", JOINT_NAMES))

    @property
    def samples(self) -> int:
        """Number of 2 kHz source samples."""
        return int(self.emg.shape[0])

    def __len__(self) -> int:
        return self.samples

    @property
    def duration(self) -> float:
        """Length of the session in seconds (samples / 2000)."""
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
        """The store's path or URL, as opened."""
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
        df = self.manifest.filter(split_filter(split, generalization))
        if status is not None:
            df = df.filter(pl.col("status") == status)
        return df.filter(where) if where is not None else df

    def sessions(self, split: str | None = None, generalization: str | None = None, *, where: pl.Expr | None = None) -> list[str]:
        """Names (file stems) of the converted sessions of a split / generalization group."""
        return self.select(split, generalization, where=where)["filename"].to_list()

    def session(self, name: str) -> StoredSession:
        """A converted session, its arrays lazy. Raises StoreError if its name is not a
        usable session name (`check_name`: never a path outside the store), it is not
        ``ok`` in the manifest, its group is not complete, or its group does not agree
        with the manifest: source checksum, parameters, ``write_id`` (the version the
        manifest describes: a different one means the store changed since it was
        opened), and every array's ``zarr.json`` (`check_array_meta`: shapes against
        the manifest's ``samples`` and ``frames``, data types, bounded chunk sizes)."""
        s = self._sessions.get(name)
        if s is not None:
            return s
        check_name(name)
        rows = self.manifest.filter(pl.col("filename") == name)
        if rows.height == 0:
            raise StoreError(self.url, f"no session {name!r} in the manifest")
        row = rows.row(0, named=True)
        if row["status"] != "ok":
            raise StoreError(self.url, f"session {name!r} is {row['status']}" + (f": {row['error']}" if row.get("error") else ""))
        marker = parse_marker(self.loc.read_bytes(f"{session_key(name)}/zarr.json"))
        if marker is None:
            raise StoreError(self.url, f"session {name!r}: its group is missing or incomplete (interrupted conversion?); run e2t convert again")
        check_marker(self.url, name, row, marker)
        check_session_arrays(self.loc, name, row, marker)
        with warnings_off():
            g = self.loc.group(session_key(name), mode="r")
        s = StoredSession(self, name, row, g, marker)
        self._sessions[name] = s
        return s

    def complete(self, names: list[str] | None = None) -> list[str]:
        """Of `names` (default: every ``ok`` session), those whose name is usable and
        whose group is complete and agrees with the manifest (marker only: one small read
        per session, concurrent on remote stores). The others are left out with a
        warning naming them and why."""
        names = self.sessions() if names is None else list(names)
        usable, bad = [], []
        for n in names:
            try:
                check_name(n)
                usable.append(n)
            except StoreError as e:
                bad.append(f"{n!r}: {e.problem}")
        markers = read_markers(self.loc, usable)
        rows = {r["filename"]: r for r in self.manifest.filter(pl.col("filename").is_in(usable)).iter_rows(named=True)}
        out = []
        for n in usable:
            m, row = markers.get(n), rows.get(n)
            if row is None or row.get("status") != "ok":
                bad.append(f"{n!r}: not ok in the manifest")
            elif m is None:
                bad.append(f"{n!r}: its group is missing or incomplete")
            else:
                try:
                    check_marker(self.url, n, row, m)
                except StoreError as e:
                    bad.append(e.problem)
                    continue
                out.append(n)
        if bad:
            warnings.warn(f"{self.url}: {len(bad)} session(s) left out: " + "; ".join(bad[:10]) + (" ..." if len(bad) > 10 else ""), stacklevel=2)
        return out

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
