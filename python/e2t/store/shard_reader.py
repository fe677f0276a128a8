"""What one process keeps to read an e2t store's shards (`ShardReader`): the fsspec
file system, a bounded cache of decoded chunks (`ChunkCache`), read-only memory maps of
local shard files (`MappedFiles`), output buffers reused (`OutputBuffers`) and the
sessions opened, each checked against its
marker before its arrays are read (`ShardReader.open_session`) and again whenever a
read fetched remote chunks (`ShardReader.after_read`)."""

from __future__ import annotations

import json
import sys
import threading
from collections import OrderedDict

import numpy as np

from e2t.errors import LoaderError, NotRegular, StoreChanged
from e2t.regular import cat as regular_cat
from e2t.store.shards import ShardArray


class ChunkCache:
    """Decoded chunks (and, for remote stores, compressed chunk bytes), bounded in
    bytes; one per process (thread-safe enough for DataLoader threads)."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.bytes = 0
        self.items: OrderedDict = OrderedDict()
        self.lock = threading.Lock()
        self.hits = self.misses = 0
        self.free: dict[int, list[np.ndarray]] = {}

    def get(self, key):
        with self.lock:
            v = self.items.get(key)
            if v is not None:
                self.items.move_to_end(key)
                self.hits += 1
            else:
                self.misses += 1
            return v

    def buffer(self, n: int) -> np.ndarray:
        """A float32 buffer of `n` values for a decoded chunk: one an evicted chunk left
        (fresh memory costs page faults, on some virtual machines ~6 us a page), or new."""
        with self.lock:
            free = self.free.get(n)
            if free:
                return free.pop()
        return np.empty(n, dtype=np.float32)

    def _recycle(self, old) -> None:
        base = old.base if isinstance(old, np.ndarray) else None
        while isinstance(base, np.ndarray) and base.base is not None:
            base = base.base
        # ours (a 1-D float32 buffer) and referenced by nothing else: old, base, and the
        # getrefcount argument; a view still held elsewhere keeps it out of the free list
        if isinstance(base, np.ndarray) and base.ndim == 1 and base.dtype == np.float32 and sys.getrefcount(base) <= 3:
            free = self.free.setdefault(base.size, [])
            if len(free) < 16:
                free.append(base)

    def __contains__(self, key) -> bool:
        return key in self.items

    def put(self, key, value) -> None:
        size = value.nbytes if isinstance(value, np.ndarray) else len(value)
        with self.lock:
            if key in self.items:
                return
            self.items[key] = value
            self.bytes += size
            while self.bytes > self.max_bytes and len(self.items) > 1:
                _, old = self.items.popitem(last=False)
                self.bytes -= old.nbytes if isinstance(old, np.ndarray) else len(old)
                self._recycle(old)
                del old

    def clear(self) -> None:
        """Drop every entry (it may hold bytes of a version that is gone)."""
        with self.lock:
            self.items.clear()
            self.bytes = 0


class OutputBuffers:
    """Output buffers handed out again once nothing refers to them any more: a batch of
    windows is megabytes of fresh memory otherwise, and first touches of fresh pages
    (page faults) cost as much as the copy itself. A buffer is reused only when its
    reference count says no array, view, tensor or memoryview of it is alive."""

    KEEP = 4  # buffers kept per shape

    def __init__(self) -> None:
        self.free: dict[tuple, list[np.ndarray]] = {}
        self.lock = threading.Lock()

    def get(self, shape: tuple, dtype=np.float32) -> np.ndarray:
        key = (tuple(shape), np.dtype(dtype).str)
        with self.lock:  # (threads reading batches at once must not get one buffer)
            pool = self.free.setdefault(key, [])
            for b in pool:
                # referenced by the pool's list, `b` and getrefcount's argument only: unused
                if sys.getrefcount(b) <= 3:
                    return b
            b = np.empty(shape, dtype=dtype)
            if len(pool) < self.KEEP:
                pool.append(b)
            return b


class MappedFiles:
    """Read-only memory maps of local shard files (bounded number kept open): chunk
    bytes are sliced out without copying and only the pages decoded are touched.

    A map keeps the file it was opened on, even after a reconvert renames a new version
    into its place; a file opened again after its map was dropped must be the same file
    (device, inode) as the first time, else `StoreChanged` is raised."""

    def __init__(self, max_open: int = 256):  # each map holds a file descriptor
        self.max_open = max_open
        self.maps: OrderedDict = OrderedDict()
        self.ids: dict[str, tuple[int, int]] = {}

    def get(self, path: str):
        """The map of `path`; None if it does not exist (an empty file: an empty view)."""
        m = self.maps.get(path)
        if m is None:
            import mmap
            import os

            from e2t.regular import open_regular

            try:
                with open_regular(path) as f:
                    st = os.fstat(f.fileno())
                    ident = (st.st_dev, st.st_ino)
                    if self.ids.setdefault(path, ident) != ident:
                        raise StoreChanged(path)
                    m = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)) if st.st_size else memoryview(b"")
            except (FileNotFoundError, NotADirectoryError):
                return None
            except NotRegular as e:
                raise LoaderError(f"{path}: {e.strerror} (a store holds only regular files)") from None
            self.maps[path] = m
            while len(self.maps) > self.max_open:
                self.maps.popitem(last=False)
        else:
            self.maps.move_to_end(path)
        return m

class ShardReader:
    """The reading state of one store in one process (not picklable: each DataLoader
    worker makes its own): `fs` and `root` (fsspec), `cache` (a `ChunkCache` of
    `cache_bytes`), `files` (`MappedFiles`, local stores only, else None), `outputs`
    (`OutputBuffers` for the batches read), `verify` (CRC32C checked), and `sessions`:
    the arrays of each session opened, by name."""

    def __init__(self, url: str, storage_options: dict | None, cache_bytes: int, *, verify_checksums: bool = True):
        import fsspec

        fs, root = fsspec.core.url_to_fs(url, **(storage_options or {}))
        local = "file" in (fs.protocol if isinstance(fs.protocol, tuple) else (fs.protocol,))
        self.url, self.fs, self.root = url, fs, root.rstrip("/")
        self.verify = bool(verify_checksums)
        self.cache = ChunkCache(int(cache_bytes))
        self.files = MappedFiles() if local else None
        self.outputs = OutputBuffers()
        self.sessions: dict[str, dict[str, ShardArray]] = {}
        self.write_ids: dict[str, str | None] = {}
        self.recheck: set[str] = set()

    def check_version(self, session: str) -> dict:
        """The session's marker, read now: complete and carrying the write id it was
        opened with (the manifest's); LoaderError "the store changed" otherwise."""
        from e2t.store import parse_marker

        f = f"{self.root}/sessions/{session}/zarr.json"
        try:
            raw = regular_cat(self.fs, f)
        except FileNotFoundError:
            raw = None
        except Exception as e:
            raise LoaderError(f"{self.url}: session {session!r}: reading its marker failed ({type(e).__name__}: {e})") from None
        m = parse_marker(raw)
        if m is None:
            raise LoaderError(f"{self.url}: session {session!r}: the store changed: its group is missing or incomplete now (converted again while this dataset reads it?); open the dataset again")
        want = self.write_ids[session]
        if want is not None and m.get("write_id") != want:
            raise LoaderError(f"{self.url}: session {session!r}: the store changed: the session was converted again (write id {m.get('write_id')!r}, the manifest this dataset read says {want!r}); open the dataset again")
        return m

    def open_session(self, session: str, names: list[str], *, samples: int, frames: int, write_id: str | None) -> dict[str, ShardArray]:
        """The arrays `names` of a session (the manifest says `samples`, `frames` and
        `write_id`), opened once and checked: its marker complete and of that write id,
        the manifest's lengths against the marker's (`e2t.store.expected_arrays`), every
        array's zarr.json against the marker's SHA-256 (`check_array_meta_digests`), the
        reader's layouts and bounds (`ShardArray`) and the marker's record of it
        (`check_record`), the shard files (local) mapped, then the marker
        checked again, so that what was opened is the version the manifest describes."""
        got = self.sessions.get(session)
        if got is not None:
            return got
        from e2t.store import array_write_id, check_array_meta_digests, check_record, expected_arrays
        from e2t.errors import StoreError

        self.write_ids[session] = write_id
        marker = self.check_version(session)
        try:  # the marker's record of each array, the manifest's lengths agreeing with it (as Store.session checks)
            expected = expected_arrays({"filename": session, "samples": samples, "frames": frames}, marker)
        except StoreError as e:
            raise LoaderError(f"{self.url}: session {session!r}: {e.problem}") from None
        wid = array_write_id(marker)
        arrays = {}
        for name in names:
            path = f"{self.root}/sessions/{session}/{name}"
            where = f"{self.url}: session {session!r}, array {name!r}"
            try:
                raw = regular_cat(self.fs, f"{path}/zarr.json")
                check_array_meta_digests(where, marker, {name: raw})
                meta = json.loads(raw)
            except StoreError as e:
                raise LoaderError(f"{self.url}: session {session!r}, array {name!r}: {e.problem}") from None
            except FileNotFoundError:
                raise LoaderError(f"{self.url}: session {session!r} has no array {name!r}") from None
            except (ValueError, UnicodeDecodeError) as e:
                raise LoaderError(f"{where}: zarr.json is not valid JSON ({e})") from None
            except LoaderError:
                raise
            except Exception as e:
                raise LoaderError(f"{where}: reading zarr.json failed ({type(e).__name__}: {e})") from None
            if not isinstance(meta, dict):
                raise LoaderError(f"{where}: zarr.json is not a JSON object")
            a = ShardArray(self, path, meta, where, session)
            if name not in expected:
                raise LoaderError(f"{where}: the session's marker records no such array")
            try:  # as the marker records it, of this version (as Store.session checks)
                check_record(meta, where, shape=expected[name][0], dtype=expected[name][1], write_id=wid)
            except StoreError as e:
                raise LoaderError(str(e)) from None
            rows = frames if name.startswith("tendon/") else samples
            ndim = 2 if name in ("emg", "joint_angles", "tendon/ctrl", "tendon/act") else 1
            if len(a.shape) != ndim or a.shape[0] != rows:
                unit = "frames" if name.startswith("tendon/") else "samples"
                raise LoaderError(f"{where}: shape {list(a.shape)}, but the manifest says {rows} {unit} ({ndim}-D): manifest and arrays disagree")
            a.open_shards()
            arrays[name] = a
        self.check_version(session)
        self.sessions[session] = arrays
        return arrays

    def fetched(self, session: str) -> None:
        """A remote chunk of `session` was fetched: its marker is checked again at the end
        of the read (`after_read`: a reconvert between the session's check and this
        fetch shows)."""
        self.recheck.add(session)

    def after_read(self) -> None:
        """Check again the markers of the sessions whose remote chunks a read fetched; a
        session converted again is closed, the cache emptied (it may hold the new
        version's bytes) and LoaderError "the store changed" raised."""
        while self.recheck:
            name = self.recheck.pop()
            try:
                self.check_version(name)
            except LoaderError:
                self.sessions.pop(name, None)
                self.cache.clear()
                raise
