"""Training loaders: windows of a split of an e2t store, local or remote.

`WindowDataset` is a map-style dataset (``len``, ``[i]``) of fixed-length windows, as
emg2pose's loader gives, plus tendon controls. It is a valid
`torch.utils.data.Dataset` without importing torch, picklable for worker processes
(spawn or forkserver), and `batches()` yields ready batches for other frameworks.

Reading is built for random access: the window index comes from the manifest alone
(valid runs are stored there; the index is computed in Rust), and arrays are read
straight from the Zarr v3 shards (the shard index, then one byte range per chunk;
zarr-python is the fallback for layouts this reader does not know). Uncompressed arrays
(``--layout fast``) are copied out of the memory-mapped shards; Blosc chunks are decoded
in Rust, whole into a bounded per-process LRU cache or only the blocks a window needs.
Output buffers are reused once nothing refers to them.
Any fsspec URL works: a local path, ``file://``, ``http(s)://`` (a plain static server),
object storage.
"""

from __future__ import annotations

import json
import sys
import threading
from collections import OrderedDict
from collections.abc import Iterator, Sequence

import numpy as np
import polars as pl

from e2t.errors import E2TError

FIELDS = ("emg", "joint_angles", "ctrl", "act", "no_ik_failure", "tendon_valid")
"""Fields a window can carry. emg (C, T), joint_angles (20, T): the source; ctrl and act
(39, T): the tendon outputs brought onto the 2 kHz samples by the Rust resampler (or at
500 Hz, (39, n), with ``tendon_rate="model"``); no_ik_failure and tendon_valid (T,) masks."""

_EMPTY = (1 << 64) - 1
UP_ROWS = 16384
"""Source samples per cached stretch of ctrl/act brought to 2 kHz (chunk decoding)."""
PARTIAL_MAX_BLOCK = 1 << 16
"""Largest Blosc block (bytes) for which a window decodes only its blocks (``decode=
"window"``); chunks of larger blocks are decoded whole and cached."""


class LoaderError(E2TError):
    """A store cannot be read as asked."""


class _LRU:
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


class _Outputs:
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


class _Files:
    """Read-only memory maps of local shard files (bounded number kept open): chunk
    bytes are sliced out without copying and only the pages decoded are touched."""

    def __init__(self, max_open: int = 256):  # each map holds a file descriptor
        self.max_open = max_open
        self.maps: OrderedDict = OrderedDict()

    def get(self, path: str):
        m = self.maps.get(path)
        if m is None:
            import mmap

            try:
                with open(path, "rb") as f:
                    m = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
            except FileNotFoundError:
                return None
            except ValueError:  # an empty file cannot be mapped
                return memoryview(b"")
            self.maps[path] = m
            while len(self.maps) > self.max_open:
                self.maps.popitem(last=False)
        else:
            self.maps.move_to_end(path)
        return m


def _decoder(codecs: list[dict]):
    """bytes -> ndarray decoder for an inner chunk's codec chain, or None if unknown."""
    import numcodecs

    order = None
    endian = "little"
    comp = []
    for c in codecs:
        name, cfg = c["name"], c.get("configuration", {})
        if name == "transpose":
            order = tuple(cfg["order"])
        elif name == "bytes":
            endian = cfg.get("endian", "little") or "little"
        elif name == "blosc":
            comp.append(numcodecs.Blosc())
        elif name == "zstd":
            comp.append(numcodecs.Zstd())
        elif name == "gzip":
            comp.append(numcodecs.GZip())
        else:
            return None
    return order, endian, comp


class _Array:
    """Row ranges of one array of the store, read chunk-wise.

    Two ways to a window's rows: decode the whole inner chunk and keep it in the cache
    (`_chunk`), or, for e2t's float32 arrays (channel-major Blosc chunks inside shards),
    decode only the Blosc blocks the window touches (`plan`, in Rust, no cache)."""

    def __init__(self, fs, path: str, meta: dict, cache: _LRU, files: _Files | None):
        self.fs, self.path, self.cache, self.files = fs, path, cache, files
        self.shape = tuple(meta["shape"])
        self.dtype = np.dtype({"float32": "f4", "float64": "f8", "bool": "?", "uint8": "u1", "int32": "i4", "int64": "i8"}[meta["data_type"]])
        fill = meta.get("fill_value", 0)
        self.fill = np.nan if isinstance(fill, str) and fill.lower() == "nan" else fill
        outer = tuple(meta["chunk_grid"]["configuration"]["chunk_shape"])
        codecs = meta["codecs"]
        sep = meta.get("chunk_key_encoding", {}).get("configuration", {}).get("separator", "/")
        self.sep = sep
        self._zarr = None
        self.partial = self.blosc_f32 = self.raw_f32 = False
        self.sharded = len(codecs) == 1 and codecs[0]["name"] == "sharding_indexed" and codecs[0]["configuration"].get("index_location", "end") == "end"
        if self.sharded:
            cfg = codecs[0]["configuration"]
            self.inner = tuple(cfg["chunk_shape"])
            self.outer = outer
            self.dec = _decoder(cfg["codecs"])
            idx_names = [c["name"] for c in cfg["index_codecs"]]
            self.index_crc = "crc32c" in idx_names
            if self.dec is None or any(n not in ("bytes", "crc32c") for n in idx_names) or any(o % i for o, i in zip(outer, self.inner)):
                self.sharded = False
            else:
                names = [c["name"] for c in cfg["codecs"]]
                order, endian, _ = self.dec
                block = int(cfg["codecs"][-1].get("configuration", {}).get("blocksize", 0) or 0)
                # rows of every channel contiguous, float32 little-endian, Blosc only: decoded
                # in Rust; in part when the blocks are small against the chunk
                self.blosc_f32 = (
                    names == ["transpose", "bytes", "blosc"] and order == (1, 0) and endian == "little"
                    and self.dtype == np.float32 and len(self.shape) == 2 and self.inner[1] == self.shape[1]
                )  # fmt: skip
                self.partial = self.blosc_f32 and 0 < block <= PARTIAL_MAX_BLOCK
                # uncompressed channel-major float32 in local shards (`--layout fast`): a
                # window's rows are copied straight out of the memory-mapped shard
                self.raw_f32 = (
                    names == ["transpose", "bytes"] and order == (1, 0) and endian == "little"
                    and self.dtype == np.float32 and len(self.shape) == 2 and self.inner[1] == self.shape[1]
                    and files is not None
                )  # fmt: skip
        if not self.sharded:
            self.inner = outer
            self.outer = outer
        self.rows = self.inner[0]
        self.per_shard = self.outer[0] // self.inner[0]

    def _zarr_array(self):
        if self._zarr is None:
            import zarr

            self._zarr = zarr.open_array(store=zarr.storage.FsspecStore(self.fs, path=self.path.rstrip("/"), read_only=True), mode="r")
        return self._zarr

    def _shard_index(self, shard: int) -> np.ndarray:
        key = (self.path, "index", shard)
        idx = self.cache.get(key)
        if idx is None:
            n = self.per_shard * int(np.prod([o // i for o, i in zip(self.outer[1:], self.inner[1:])], dtype=np.int64))
            nbytes = 16 * n + (4 if self.index_crc else 0)
            f = self._key(shard)
            raw = None
            if self.files is not None:
                m = self.files.get(f)
                if m is not None and len(m) >= nbytes:
                    raw = bytes(m[len(m) - nbytes :])
            else:
                try:
                    size = self.fs.size(f)
                    raw = self.fs.cat_file(f, start=size - nbytes, end=size)
                except FileNotFoundError:
                    raw = None
            if raw is None:
                idx = np.full((n, 2), _EMPTY, dtype=np.uint64)
            else:
                idx = np.frombuffer(raw[: 16 * n], dtype="<u8").reshape(n, 2).copy()
            self.cache.put(key, idx)
        return idx

    def _key(self, shard: int) -> str:
        return f"{self.path}/c{self.sep}" + self.sep.join([str(shard)] + ["0"] * (len(self.shape) - 1))

    def _raw(self, c: int):
        """The stored (compressed) bytes of inner chunk `c`, or None if it was never
        written. Local: a slice of the memory-mapped shard; remote: fetched once and
        kept in the cache."""
        shard, k = divmod(c, self.per_shard)
        off, nb = self._shard_index(shard)[k]
        if off == _EMPTY:
            return None
        off, nb = int(off), int(nb)
        if self.files is not None:
            m = self.files.get(self._key(shard))
            if m is None or off + nb > len(m):
                raise LoaderError(f"{self.path}: shard {shard} is shorter than its index says (truncated file?)")
            return m[off : off + nb]
        key = (self.path, "raw", c)
        raw = self.cache.get(key)
        if raw is None:
            raw = self.fs.cat_file(self._key(shard), start=off, end=off + nb)
            self.cache.put(key, raw)
        return raw

    def _chunk(self, c: int, keep: bool = True) -> np.ndarray:
        """Inner chunk `c`, decoded, time on the LAST axis ((C, rows) for 2-D arrays,
        which is how e2t stores them: channel-major through a transpose codec); kept in
        the cache unless `keep` is false."""
        key = (self.path, c)
        x = self.cache.get(key)
        if x is not None:
            return x
        n_valid = min(self.rows, self.shape[0] - c * self.rows)
        if not self.sharded:
            r0 = c * self.rows
            x = np.ascontiguousarray(np.asarray(self._zarr_array()[r0 : r0 + n_valid]).T)
        else:
            raw = self._raw(c)
            if raw is None:
                x = np.full(self.inner[::-1], self.fill, dtype=self.dtype)
            elif self.blosc_f32:
                need = {key: (self, c, raw, self.cache.buffer(self.shape[1] * self.rows) if keep else np.empty(self.shape[1] * self.rows, np.float32))}
                return _decode_many(need, 1, keep)[key]
            else:
                order, endian, comp = self.dec
                for codec in reversed(comp):
                    raw = codec.decode(raw)
                dt = self.dtype.newbyteorder("<" if endian == "little" else ">")
                stored = self.inner if order is None else tuple(self.inner[o] for o in order)
                x = np.frombuffer(raw, dtype=dt, count=int(np.prod(stored))).reshape(stored)
                if order is None or order[-1] != 0:  # stored time-major: bring time last
                    x = x.transpose(np.argsort(order)) if order is not None else x
                    x = np.ascontiguousarray(np.moveaxis(x, 0, -1))
                x = x.astype(self.dtype, copy=False)
            x = x[..., :n_valid]
        if keep:
            self.cache.put(key, x)
        return x

    def read(self, r0: int, r1: int, keep: bool = True) -> np.ndarray:
        """Rows r0..r1 (clipped to the array) with time on the last axis: (C, T) for 2-D
        arrays, (T,) for 1-D. Whole chunks are read, and cached if `keep`."""
        r0, r1 = max(0, r0), min(self.shape[0], r1)
        if r1 <= r0:
            return np.zeros((*self.shape[1:], 0), dtype=self.dtype)
        c0, c1 = r0 // self.rows, (r1 - 1) // self.rows
        base = c0 * self.rows
        if c0 == c1:
            return self._chunk(c0, keep)[..., r0 - base : r1 - base].copy()
        x = np.concatenate([self._chunk(c, keep) for c in range(c0, c1 + 1)], axis=-1)
        return x[..., r0 - base : r1 - base]

    def missing(self, r0: int, r1: int, need: dict, whole: bool = True) -> None:
        """Add to `need` the chunks of rows r0..r1 that are not in the cache and are to
        be decoded whole in Rust (for `_decode_many`: a batch's chunks at once, on the
        dataset's threads): all of them with `whole`, else those of a layout that cannot
        be decoded in part."""
        if not self.blosc_f32 or (self.partial and not whole):
            return
        for c in range(r0 // self.rows, (r1 - 1) // self.rows + 1):
            key = (self.path, c)
            if key not in need and key not in self.cache:
                raw = self._raw(c)
                if raw is not None:
                    need[key] = (self, c, raw, self.cache.buffer(self.shape[1] * self.rows))

    def plan(self, r0: int, r1: int, out: np.ndarray, w: int, at: int, tasks: list, whole: bool) -> None:
        """Put rows r0..r1 (inside the array) into ``out[w, :, at:]``: from a cached
        decoded chunk, by decoding the chunk whole (`whole`, or a layout that cannot be
        read in part), or as a task for `_core.blosc_gather` (the blocks it needs)."""
        c0, c1 = r0 // self.rows, (r1 - 1) // self.rows
        for c in range(c0, c1 + 1):
            a, b = max(r0, c * self.rows) - c * self.rows, min(r1, (c + 1) * self.rows) - c * self.rows
            o = at + c * self.rows + a - r0
            if self.raw_f32:  # uncompressed: a copy out of the mapped shard, nothing cached
                raw = self._raw(c)
                if raw is None:
                    out[w, :, o : o + b - a] = self.fill
                    continue
                if len(raw) != 4 * self.rows * self.shape[1]:
                    raise LoaderError(f"{self.path}: chunk {c} holds {len(raw)} bytes, expected {self.rows} x {self.shape[1]} float32")
                out[w, :, o : o + b - a] = np.frombuffer(raw, dtype="<f4").reshape(self.shape[1], self.rows)[:, a:b]
                continue
            x = self.cache.get((self.path, c)) if (whole or not self.partial) else None
            if x is None and self.partial and not whole:
                raw = self._raw(c)
                if raw is None:
                    out[w, :, o : o + b - a] = self.fill
                else:
                    tasks.append((raw, self.rows, a, b, w, o))
                continue
            if x is None:
                x = self._chunk(c)
            out[w, :, o : o + b - a] = x[:, a:b]

def _decode_many(need: dict, threads: int, keep: bool = True) -> dict:
    """Decode the chunks `_Array.missing` collected, on `threads` threads, into the cache
    (if `keep`); returns them by key."""
    if not need:
        return {}
    from e2t import _core

    try:
        _core.blosc_decompress_into([(raw, out) for _, _, raw, out in need.values()], threads=threads)
    except ValueError as e:
        raise LoaderError(f"{next(iter(need.values()))[0].path}...: {e}") from None
    got = {}
    for key, (a, c, _, out) in need.items():
        n_valid = min(a.rows, a.shape[0] - c * a.rows)
        got[key] = out.reshape(a.shape[1], a.rows)[:, :n_valid]
        if keep:
            a.cache.put(key, got[key])
    return got


def _runs_from_manifest(df: pl.DataFrame, col: str):
    """Per session, the valid runs' starts and lengths (source samples) from the
    manifest's list columns ``<col>_start`` and ``<col>_len``; None if the store
    predates them."""
    a, b = f"{col}_start", f"{col}_len"
    if a not in df.columns or b not in df.columns or df[a].null_count() or df[b].null_count():
        return None
    return df[a].to_list(), df[b].to_list()


class WindowDataset:
    """Fixed-length windows of the sessions of a split of an e2t store.

    `store`: a path or URL (or an open `e2t.store.Store`). Selection: `split`
    (train / val / test), `generalization` (user / stage / user_stage) and `where` (any
    Polars expression on the manifest). Windows: `window` samples at 2 kHz stepping by
    `stride` (default: the window), `jitter` (random first offset per run, changed with
    `set_epoch`), `padding=(left, right)` samples of context, `skip_invalid` (windows
    whose core touches an IK failure, or frames without tendon outputs when tendon
    fields are asked for, are skipped; with False windows tile the sessions and the
    masks say what is valid). `fields`: see `FIELDS`. `tendon_rate`: ``"source"`` (2 kHz,
    default) or ``"model"`` (500 Hz). `seed`: for jitter and `batches` shuffling.
    `cache_mb`: the per-process chunk cache. `decode`: ``"window"`` decodes only the
    compressed blocks a window touches (no cache of decoded data: for data larger than
    the cache), ``"chunk"`` decodes whole chunks into the cache, ``"auto"`` (default)
    picks ``"chunk"`` when the selection's decoded fields fit in `cache_mb`. `threads`:
    decode threads per process (the GIL is released; keep 1 with DataLoader workers).
    `max_tracking_error_deg`: frames whose controls do not reproduce the pose (the worst
    joint's achieved pose further than this from the conditioned reference, the store's
    ``tendon/tracking_error``) are False in ``tendon_valid``, so a loss masked by it skips
    them (needs the ``tendon_valid`` field and a store that has the array).
    `window_info`: every window carries ``session``, ``start``, ``window_start`` and
    ``window_end`` (default); False leaves only the fields, which torch's DataLoader
    workers then pass faster (each collated key is one more shared-memory tensor).
    """

    def __init__(
        self,
        store,
        split: str | None = None,
        generalization: str | None = None,
        where: pl.Expr | None = None,
        *,
        window: int = 2000,
        stride: int | None = None,
        jitter: bool = False,
        padding: tuple[int, int] = (0, 0),
        skip_invalid: bool = True,
        fields: Sequence[str] = ("emg", "joint_angles", "no_ik_failure"),
        tendon_rate: str = "source",
        seed: int = 0,
        epoch: int = 0,
        cache_mb: float = 256,
        decode: str = "auto",
        threads: int = 1,
        storage_options: dict | None = None,
        max_tracking_error_deg: float | None = None,
        window_info: bool = True,
    ):
        from e2t.store import Store, open_store

        unknown = [f for f in fields if f not in FIELDS]
        if unknown:
            raise ValueError(f"unknown field(s) {unknown}; fields are {FIELDS}")
        if tendon_rate not in ("source", "model"):
            raise ValueError(f"tendon_rate must be 'source' or 'model', got {tendon_rate!r}")
        if decode not in ("auto", "window", "chunk"):
            raise ValueError(f"decode must be 'auto', 'window' or 'chunk', got {decode!r}")
        if int(threads) < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        if window < 1 or (stride is not None and stride < 1) or min(padding) < 0:
            raise ValueError("window and stride must be >= 1 and padding >= 0")
        st = store if isinstance(store, Store) else open_store(store, storage_options=storage_options)
        self.url = st.url
        self.storage_options = storage_options
        self.window, self.stride = int(window), int(stride or window)
        self.jitter, self.padding, self.skip_invalid = bool(jitter), (int(padding[0]), int(padding[1])), bool(skip_invalid)
        self.fields = tuple(fields)
        self.tendon_rate = tendon_rate
        self.seed, self.epoch = int(seed), int(epoch)
        self.cache_mb = cache_mb
        self.decode, self.threads = decode, int(threads)
        self.window_info = bool(window_info)
        rows = st.select(split, generalization, where=where)
        self.max_tracking_error_deg = None if max_tracking_error_deg is None else float(max_tracking_error_deg)
        if self.max_tracking_error_deg is not None:
            if not self.max_tracking_error_deg >= 0:
                raise ValueError(f"max_tracking_error_deg must be >= 0, got {max_tracking_error_deg!r}")
            if "tendon_valid" not in self.fields:
                raise ValueError("max_tracking_error_deg masks the tendon_valid field: ask for it in fields=")
            lacking = [r["filename"] for r in rows.select("filename", "arrays").iter_rows(named=True) if "tendon/tracking_error" not in (r["arrays"] or "")]
            if lacking:
                raise ValueError(
                    f"{st.url}: {len(lacking)} session(s) have no per-frame tracking error (e.g. {lacking[0]}): "
                    "the store was made by an older e2t; convert again to a new store to mask by it"
                )
        self.sessions = rows["filename"].to_list()
        self.lengths = rows["samples"].cast(pl.Int64).to_numpy() if rows.height else np.zeros(0, np.int64)
        self.frames = rows["frames"].cast(pl.Int64).to_numpy() if rows.height else np.zeros(0, np.int64)
        self.factor = 4
        self._runs = self._valid_runs(st, rows)
        self._build_index()
        self._state = None
        # decoded bytes of the fields read, over the selection: "auto" caches whole
        # chunks only when all of them fit the cache
        per_sample = {"emg": 64, "joint_angles": 80, "no_ik_failure": 1}
        up = 5 if tendon_rate == "source" else 1  # the frames, and 4 samples a frame at 2 kHz
        per_frame = {"ctrl": 156 * up, "act": 156 * up, "tendon_valid": 1}
        self.decoded_bytes = int(self.lengths.sum()) * sum(per_sample.get(f, 0) for f in self.fields) + int(self.frames.sum()) * sum(per_frame.get(f, 0) for f in self.fields)
        self.whole_chunks = decode == "chunk" or (decode == "auto" and self.decoded_bytes <= self.cache_mb * 2**20)

    # -- the index ---------------------------------------------------------------

    @property
    def _needs_tendon(self) -> bool:
        return any(f in ("ctrl", "act", "tendon_valid") for f in self.fields)

    def _valid_runs(self, st, rows: pl.DataFrame):
        """Valid runs (2 kHz samples) per session: from the manifest's run columns, or
        (older stores) from each session's masks."""
        col = "tendon_runs" if self._needs_tendon else "ik_runs"
        got = _runs_from_manifest(rows, col)
        if got is not None:
            starts, lens = got
        else:
            from e2t import _core

            starts, lens = [], []
            for name in self.sessions:
                s = st.session(name)
                if self._needs_tendon:
                    v = np.repeat(np.asarray(s.tendon.valid[:]), self.factor)[: s.samples]
                else:
                    v = np.asarray(s.ik_valid[:])
                a, b = _core.runs_of(np.ascontiguousarray(v, dtype=bool))
                starts.append(a.tolist())
                lens.append(b.tolist())
        rs = np.array([i for i, a in enumerate(starts) for _ in a], dtype=np.int64)
        ra = np.array([x for a in starts for x in a], dtype=np.int64)
        rl = np.array([x for a in lens for x in a], dtype=np.int64)
        return rs, ra, rl

    def _build_index(self) -> None:
        from e2t import _core

        rs, ra, rl = self._runs
        self.index_session, self.index_start = _core.window_index(
            np.ascontiguousarray(self.lengths, dtype=np.int64), rs, ra, rl, self.window, self.stride,
            pad_left=self.padding[0], pad_right=self.padding[1], jitter=self.jitter,
            require_valid=self.skip_invalid, seed=self.seed, epoch=self.epoch,
        )  # fmt: skip

    def set_epoch(self, epoch: int) -> None:
        """New jitter offsets (deterministic for the seed and epoch)."""
        self.epoch = int(epoch)
        if self.jitter:
            self._build_index()

    def __len__(self) -> int:
        return len(self.index_start)

    # -- reading -----------------------------------------------------------------

    def __getstate__(self):
        d = self.__dict__.copy()
        d["_state"] = None  # file handles and caches are per process
        return d

    def _open(self):
        if self._state is None:
            import fsspec

            fs, root = fsspec.core.url_to_fs(self.url, **(self.storage_options or {}))
            local = "file" in (fs.protocol if isinstance(fs.protocol, tuple) else (fs.protocol,))
            self._state = {"fs": fs, "root": root.rstrip("/"), "cache": _LRU(int(self.cache_mb * 2**20)), "arrays": {}, "files": _Files() if local else None, "outputs": _Outputs()}
        return self._state

    def _array(self, session: str, name: str) -> _Array:
        s = self._open()
        key = (session, name)
        a = s["arrays"].get(key)
        if a is None:
            path = f"{s['root']}/sessions/{session}/{name}"
            try:
                meta = json.loads(s["fs"].cat_file(f"{path}/zarr.json"))
            except FileNotFoundError:
                raise LoaderError(f"{self.url}: session {session!r} has no array {name!r}") from None
            a = _Array(s["fs"], path, meta, s["cache"], s["files"])
            s["arrays"][key] = a
        return a

    def __getitem__(self, i: int) -> dict:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"window {i} out of range ({len(self)} windows)")
        b = self._read([i])
        return {k: (v[0] if isinstance(v, (list, np.ndarray)) else v) for k, v in b.items()}

    def __getitems__(self, indices: Sequence[int]) -> list[dict]:
        """Many windows in one read (torch's DataLoader calls this for a batch)."""
        n = len(self)
        idx = [int(i) + n if int(i) < 0 else int(i) for i in indices]
        bad = [i for i in idx if not 0 <= i < n]
        if bad:
            raise IndexError(f"window {bad[0]} out of range ({n} windows)")
        b = self._read(idx)
        return [{k: v[j] for k, v in b.items()} for j in range(len(idx))]

    def read_batch(self, indices: Sequence[int]) -> dict:
        """Windows `indices` as one batch: arrays stacked on a first axis, and lists of
        session names and offsets (what `collate` of the single windows gives)."""
        n = len(self)
        idx = [int(i) + n if int(i) < 0 else int(i) for i in indices]
        if any(not 0 <= i < n for i in idx):
            raise IndexError(f"a window of {list(indices)[:5]}... is out of range ({n} windows)")
        return self._read(idx)

    def _read(self, idx: list[int], whole: bool | None = None) -> dict:

        whole = self.whole_chunks if whole is None else whole
        sess = [int(self.index_session[i]) for i in idx]
        starts = [int(self.index_start[i]) for i in idx]
        names = [self.sessions[k] for k in sess]
        length = self.window + self.padding[0] + self.padding[1]
        i0s = [t - self.padding[0] for t in starts]
        out: dict = {"session": names, "start": starts, "window_start": i0s, "window_end": [a + length for a in i0s]} if self.window_info else {}
        nw = len(idx)
        for f in self.fields:
            if f in ("emg", "joint_angles"):
                arrs = [self._array(nm, f) for nm in names]
                cols = arrs[0].shape[1] if arrs else (16 if f == "emg" else 20)
                buf = self._open()["outputs"].get((nw, cols, length))
                for w, (a, i0) in enumerate(zip(arrs, i0s)):
                    if a.shape[1] != cols:
                        raise LoaderError(f"{self.url}: {names[w]}/{f} has {a.shape[1]} columns, others {cols}")
                    if i0 < 0 or i0 + length > a.shape[0]:
                        buf[w] = 0.0  # outside the session (padding at its edges)
                self._fill(arrs, i0s, length, buf, whole, f, names)
                out[f] = buf
            elif f == "no_ik_failure":
                v = np.zeros((nw, length), dtype=bool)
                for w, (nm, i0) in enumerate(zip(names, i0s)):
                    a = self._array(nm, "ik_valid")
                    r0, r1 = max(0, i0), min(a.shape[0], i0 + length)
                    if r1 > r0:
                        v[w, r0 - i0 : r1 - i0] = a.read(r0, r1)
                out[f] = v
            elif f in ("ctrl", "act"):
                out[f] = self._tendon(names, f, i0s, length, whole)
            elif f == "tendon_valid":
                v = np.zeros((nw, length), dtype=bool)
                for w, (nm, i0) in enumerate(zip(names, i0s)):
                    a = self._array(nm, "tendon/valid")
                    k0 = max(0, i0) // self.factor
                    k1 = -(-(i0 + length) // self.factor) + 1
                    fr = a.read(k0, k1)
                    if self.max_tracking_error_deg is not None and len(fr):
                        te = self._array(nm, "tendon/tracking_error").read(k0, k1)
                        fr = fr & (te <= self.max_tracking_error_deg)  # NaN (no output) is not <=
                    if len(fr):
                        j = np.arange(i0, i0 + length) // self.factor - k0
                        inside = (j >= 0) & (j < len(fr)) & (np.arange(i0, i0 + length) >= 0)
                        v[w, inside] = fr[j[inside]]
                out[f] = v
        return out

    def _fill(self, arrs: list[_Array], starts: list[int], n: int, buf: np.ndarray, whole: bool, label: str, names: list[str]) -> None:
        """Rows ``start .. start + n`` of window w's array into ``buf[w]`` (rows outside
        the array are left as they are): the batch's whole chunks decoded first (on the
        dataset's threads), then copies out of decoded chunks, or block decoding."""
        from e2t import _core

        spans = [(max(0, s0), min(a.shape[0], s0 + n)) for a, s0 in zip(arrs, starts)]
        need: dict = {}
        for a, (r0, r1) in zip(arrs, spans):
            if r1 > r0:
                a.missing(r0, r1, need, whole)
        _decode_many(need, self.threads)
        tasks: list = []
        for w, (a, s0, (r0, r1)) in enumerate(zip(arrs, starts, spans)):
            if r1 > r0:
                a.plan(r0, r1, buf, w, r0 - s0, tasks, whole)
        if tasks:
            try:
                _core.blosc_gather(tasks, buf, threads=self.threads)
            except ValueError as e:
                raise LoaderError(f"{self.url}: {label} of {sorted(set(names))[:3]}: {e}") from None

    def _tendon(self, names: list[str], name: str, i0s: list[int], length: int, whole: bool) -> np.ndarray:
        """ctrl or act of each window: the stored 500 Hz frames brought onto the 2 kHz
        samples by the Rust resampler (per cached stretch of a session when decoding
        whole chunks, else per window), or the frames the window covers
        (``tendon_rate="model"``)."""
        from e2t import _core

        f = self.factor
        arrs = [self._array(nm, f"tendon/{name}") for nm in names]
        cols = arrs[0].shape[1] if arrs else 39
        nw = len(names)
        if self.tendon_rate == "source" and whole:
            res = self._open()["outputs"].get((nw, cols, length))
            for w, (a, i0) in enumerate(zip(arrs, i0s)):
                for c in range(i0 // UP_ROWS, (i0 + length - 1) // UP_ROWS + 1):
                    x = self._upsampled(a, c)
                    lo, hi = max(i0, c * UP_ROWS), min(i0 + length, (c + 1) * UP_ROWS)
                    res[w, :, lo - i0 : hi - i0] = x[:, lo - c * UP_ROWS : hi - c * UP_ROWS]
            return res
        if self.tendon_rate == "model":
            k0s = [-(-i0 // f) for i0 in i0s]
            n_each = [-(-(i0 + length) // f) - k0 for i0, k0 in zip(i0s, k0s)]
            nf = max(n_each, default=-(-length // f))
        else:
            margin = 32  # frames: more than half the upsampling filter (207 taps at 2 kHz)
            k0s = [i0 // f - margin for i0 in i0s]
            nf = (length + f - 1) // f + 2 + 2 * margin
        buf = np.full((nw, cols, nf), np.nan, dtype=np.float32)
        self._fill(arrs, k0s, nf, buf, whole, f"tendon/{name}", names)
        if self.tendon_rate == "model":
            if nw and len(set(n_each)) > 1:  # windows covering one frame fewer: NaN-padded at the end
                for w, n in enumerate(n_each):
                    buf[w, :, n:] = np.nan
            return buf
        res = self._open()["outputs"].get((nw, cols, length))
        for w, (i0, k0) in enumerate(zip(i0s, k0s)):
            # NaN frames (outside valid runs) held from the nearest valid frame
            y = _fill_nan(buf[w].T.astype(np.float64))
            up = _core.resample(y, f, 1)  # sample j is at source sample k0*f + j
            a = i0 - k0 * f
            res[w] = np.clip(up[a : a + length], 0.0, 1.0).T
        return res

    def _upsampled(self, a: _Array, c: int) -> np.ndarray:
        """Chunk `c` (source samples c*UP_ROWS ..) of a tendon array brought to 2 kHz,
        (muscles, UP_ROWS) float32, cached: the chunk-decoding path resamples each
        stretch of a session once, not once per window."""
        from e2t import _core

        key = (a.path, "2kHz", c)
        x = a.cache.get(key)
        if x is not None:
            return x
        f, m = self.factor, 32  # frames of margin: more than half the filter (207 taps at 2 kHz)
        k0, k1 = c * UP_ROWS // f - m, (c + 1) * UP_ROWS // f + m
        r0, r1 = max(0, k0), min(a.shape[0], k1)
        y = np.full((k1 - k0, a.shape[1]), np.nan)
        if r1 > r0:
            y[r0 - k0 : r1 - k0] = a.read(r0, r1, keep=False).T  # the 2 kHz stretch is what is kept
        up = _core.resample(_fill_nan(y), f, 1)  # sample j is at source sample k0*f + j
        x = np.ascontiguousarray(np.clip(up[m * f : m * f + UP_ROWS], 0.0, 1.0).T, dtype=np.float32)
        a.cache.put(key, x)
        return x

    def batches(
        self,
        batch_size: int,
        *,
        shuffle: bool = True,
        drop_last: bool = False,
        seed: int | None = None,
        pool_chunks: int = 0,
    ) -> Iterator[dict]:
        """Ready batches (dicts of stacked arrays, plus lists of names and starts) over
        one pass of the windows; shuffled with `seed` (default: the dataset's seed plus
        its epoch).

        `pool_chunks > 0` shuffles locally, for speed on compressed data: windows are
        grouped by the stored chunk they start in, the groups are visited in random
        order, and the windows of `pool_chunks` groups at a time are shuffled together
        (a shuffle buffer), so each chunk is decoded whole about once per pass and
        every window is cut from decoded chunks. Keep the cache (`cache_mb`) larger than
        `pool_chunks` + 1 chunks of every field read (in the default layout: 16,384
        samples = 1 MiB of EMG, 65,536 samples = 5 MiB of joint angles, 32,768 frames =
        5 MiB of ctrl or act; the `fast` layout's EMG and joint angles are not cached)."""
        rng = np.random.default_rng(self.seed + self.epoch if seed is None else seed)
        order = self._local_order(rng, pool_chunks) if (shuffle and pool_chunks > 0) else np.arange(len(self))
        if shuffle and pool_chunks <= 0:
            rng.shuffle(order)
        whole = True if pool_chunks > 0 else None
        for b in range(0, len(order), batch_size):
            idx = order[b : b + batch_size]
            if drop_last and len(idx) < batch_size:
                return
            yield self._read([int(i) for i in idx], whole=whole)

    def _local_order(self, rng: np.random.Generator, pool_chunks: int) -> np.ndarray:
        if len(self) == 0:
            return np.zeros(0, dtype=np.int64)
        rows = self._array(self.sessions[int(self.index_session[0])], "emg").rows if "emg" in self.fields else 16384
        key = self.index_session.astype(np.int64) * (1 << 32) + self.index_start // rows
        groups = np.unique(key, return_inverse=True)[1]
        perm = rng.permutation(groups.max() + 1)  # a random visiting order of the groups
        rank = perm[groups]
        order = np.lexsort((rng.random(len(self)), rank))  # by group rank, random within
        ranks = rank[order]  # sorted: each pool of groups is one slice
        bounds = np.searchsorted(ranks, np.arange(0, int(ranks.max()) + 1 + pool_chunks, pool_chunks))
        for a, b in zip(bounds[:-1], bounds[1:]):
            rng.shuffle(order[a:b])
        return order

    def cache_stats(self) -> dict:
        c = self._open()["cache"]
        return {"hits": c.hits, "misses": c.misses, "bytes": c.bytes}


def collate(items: list[dict]) -> dict:
    """Stack a list of windows into a batch (arrays stacked on a new first axis)."""
    out: dict = {}
    for k in items[0]:
        v = [it[k] for it in items]
        out[k] = np.stack(v) if isinstance(v[0], np.ndarray) else v
    return out


def _fill_nan(y: np.ndarray) -> np.ndarray:
    """Each NaN row (outside valid runs) replaced by the nearest valid row, before
    filtering: a valid run is then extended by holding its own edge values (when the
    gap to the next run is at least twice the filter's half length), so its filtered
    values do not depend on where the stretch being filtered begins."""
    bad = np.isnan(y).any(axis=1)
    if not bad.any():
        return y
    if bad.all():
        return np.zeros_like(y)
    n = len(y)
    pos = np.arange(n)
    left = np.where(~bad, pos, -1)
    np.maximum.accumulate(left, out=left)
    right = np.where(~bad, pos, n)
    right = np.minimum.accumulate(right[::-1])[::-1]
    use_right = (left < 0) | ((right < n) & (right - pos < pos - left))
    return y[np.where(use_right, right, left)]


__all__ = ["FIELDS", "LoaderError", "WindowDataset", "collate"]
