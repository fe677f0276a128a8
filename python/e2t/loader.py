"""Training loaders: windows of a split of an e2t store, local or remote.

`WindowDataset` is a map-style dataset (``len``, ``[i]``) of fixed-length windows, as
emg2pose's loader gives, plus tendon controls. It is a valid
`torch.utils.data.Dataset` without importing torch, picklable for worker processes
(spawn or forkserver), and `batches()` yields ready batches for other frameworks.

Reading is built for random access: the window index comes from the manifest alone
(valid runs are stored there; the index is computed in Rust), arrays are read a whole
inner chunk at a time straight from the Zarr v3 shards (the shard index, then one byte
range per chunk, decoded with numcodecs; zarr-python is the fallback for layouts this
reader does not know), and decoded chunks are kept in a bounded per-process LRU cache.
Any fsspec URL works: a local path, ``file://``, ``http(s)://`` (a plain static server),
object storage.
"""

from __future__ import annotations

import json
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


class LoaderError(E2TError):
    """A store cannot be read as asked."""


class _LRU:
    """Decoded chunks, bounded in bytes; one per process (thread-safe enough for
    DataLoader threads)."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.bytes = 0
        self.items: OrderedDict = OrderedDict()
        self.lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, key):
        with self.lock:
            v = self.items.get(key)
            if v is not None:
                self.items.move_to_end(key)
                self.hits += 1
            else:
                self.misses += 1
            return v

    def put(self, key, value: np.ndarray) -> None:
        with self.lock:
            if key in self.items:
                return
            self.items[key] = value
            self.bytes += value.nbytes
            while self.bytes > self.max_bytes and len(self.items) > 1:
                _, old = self.items.popitem(last=False)
                self.bytes -= old.nbytes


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
    """Row ranges of one array of the store, read chunk-wise through the cache."""

    def __init__(self, fs, path: str, meta: dict, cache: _LRU):
        self.fs, self.path, self.cache = fs, path, cache
        self.shape = tuple(meta["shape"])
        self.dtype = np.dtype({"float32": "f4", "float64": "f8", "bool": "?", "uint8": "u1", "int32": "i4", "int64": "i8"}[meta["data_type"]])
        fill = meta.get("fill_value", 0)
        self.fill = np.nan if isinstance(fill, str) and fill.lower() == "nan" else fill
        outer = tuple(meta["chunk_grid"]["configuration"]["chunk_shape"])
        codecs = meta["codecs"]
        sep = meta.get("chunk_key_encoding", {}).get("configuration", {}).get("separator", "/")
        self.sep = sep
        self._zarr = None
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

    def _chunk(self, c: int) -> np.ndarray:
        """Inner chunk `c`, decoded, time on the LAST axis ((C, rows) for 2-D arrays,
        which is how e2t stores them: channel-major through a transpose codec)."""
        key = (self.path, c)
        x = self.cache.get(key)
        if x is not None:
            return x
        n_valid = min(self.rows, self.shape[0] - c * self.rows)
        if not self.sharded:
            r0 = c * self.rows
            x = np.ascontiguousarray(np.asarray(self._zarr_array()[r0 : r0 + n_valid]).T)
        else:
            shard, k = divmod(c, self.per_shard)
            off, nb = self._shard_index(shard)[k]
            if off == _EMPTY:
                x = np.full(self.inner[::-1], self.fill, dtype=self.dtype)
            else:
                raw = self.fs.cat_file(self._key(shard), start=int(off), end=int(off + nb))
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
        self.cache.put(key, x)
        return x

    def read(self, r0: int, r1: int) -> np.ndarray:
        """Rows r0..r1 (clipped to the array) with time on the last axis: (C, T) for 2-D
        arrays, (T,) for 1-D. Whole chunks are read and cached."""
        r0, r1 = max(0, r0), min(self.shape[0], r1)
        if r1 <= r0:
            return np.zeros((*self.shape[1:], 0), dtype=self.dtype)
        c0, c1 = r0 // self.rows, (r1 - 1) // self.rows
        base = c0 * self.rows
        if c0 == c1:
            return self._chunk(c0)[..., r0 - base : r1 - base].copy()
        x = np.concatenate([self._chunk(c) for c in range(c0, c1 + 1)], axis=-1)
        return x[..., r0 - base : r1 - base]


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
    `cache_mb`: the per-process chunk cache.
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
        storage_options: dict | None = None,
    ):
        from e2t.store import Store, open_store

        unknown = [f for f in fields if f not in FIELDS]
        if unknown:
            raise ValueError(f"unknown field(s) {unknown}; fields are {FIELDS}")
        if tendon_rate not in ("source", "model"):
            raise ValueError(f"tendon_rate must be 'source' or 'model', got {tendon_rate!r}")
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
        rows = st.select(split, generalization, where=where)
        self.sessions = rows["filename"].to_list()
        self.lengths = rows["samples"].cast(pl.Int64).to_numpy() if rows.height else np.zeros(0, np.int64)
        self.frames = rows["frames"].cast(pl.Int64).to_numpy() if rows.height else np.zeros(0, np.int64)
        self.factor = 4
        self._runs = self._valid_runs(st, rows)
        self._build_index()
        self._state = None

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
            self._state = {"fs": fs, "root": root.rstrip("/"), "cache": _LRU(int(self.cache_mb * 2**20)), "arrays": {}}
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
            a = _Array(s["fs"], path, meta, s["cache"])
            s["arrays"][key] = a
        return a

    def _tendon(self, session: str, name: str, i0: int, i1: int) -> np.ndarray:
        """ctrl or act for source samples i0..i1 (2 kHz) or the frames they cover."""
        f = self.factor
        arr = self._array(session, f"tendon/{name}")
        if self.tendon_rate == "model":
            k0, k1 = -(-max(i0, 0) // f), -(-i1 // f)
            return np.ascontiguousarray(arr.read(k0, k1), dtype=np.float32)
        from e2t import _core

        margin = 32  # frames: more than half the upsampling filter (207 taps at 2 kHz)
        k0, k1 = max(0, i0 // f - margin), min(arr.shape[0], -(-i1 // f) + margin)
        y = _fill_nan(arr.read(k0, k1).T.astype(np.float64))
        up = _core.resample(y, f, 1)  # sample j is at source sample k0*f + j
        a, b = i0 - k0 * f, i1 - k0 * f
        out = np.full((b - a, y.shape[1]), np.nan)
        lo, hi = max(a, 0), min(b, len(up))
        if hi > lo:
            out[lo - a : hi - a] = up[lo:hi]
        return np.clip(out, 0.0, 1.0).T.astype(np.float32)

    def __getitem__(self, i: int) -> dict:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"window {i} out of range ({len(self)} windows)")
        s = int(self.index_session[i])
        name = self.sessions[s]
        t = int(self.index_start[i])
        i0, i1 = t - self.padding[0], t + self.window + self.padding[1]
        out: dict = {"session": name, "start": t, "window_start": i0, "window_end": i1}
        for f in self.fields:
            if f == "emg":
                out["emg"] = self._array(name, "emg").read(i0, i1)
            elif f == "joint_angles":
                out["joint_angles"] = self._array(name, "joint_angles").read(i0, i1)
            elif f == "no_ik_failure":
                out["no_ik_failure"] = np.asarray(self._array(name, "ik_valid").read(i0, i1))
            elif f in ("ctrl", "act"):
                out[f] = self._tendon(name, f, i0, i1)
            elif f == "tendon_valid":
                v = self._array(name, "tendon/valid")
                k0 = i0 // self.factor
                fr = v.read(k0, -(-i1 // self.factor) + 1)
                idx = np.arange(i0, i1) // self.factor - k0
                out["tendon_valid"] = fr[np.clip(idx, 0, max(len(fr) - 1, 0))] if len(fr) else np.zeros(i1 - i0, bool)
        return out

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
        (a shuffle buffer), so each chunk is decoded about once per pass. Keep the cache
        (`cache_mb`) larger than `pool_chunks` chunks of every field read."""
        rng = np.random.default_rng(self.seed + self.epoch if seed is None else seed)
        order = self._local_order(rng, pool_chunks) if (shuffle and pool_chunks > 0) else np.arange(len(self))
        if shuffle and pool_chunks <= 0:
            rng.shuffle(order)
        for b in range(0, len(order), batch_size):
            idx = order[b : b + batch_size]
            if drop_last and len(idx) < batch_size:
                return
            items = [self[int(i)] for i in idx]
            yield collate(items)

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
    """Hold the nearest valid row over NaN rows (edges of valid runs) before filtering."""
    bad = np.isnan(y).any(axis=1)
    if not bad.any():
        return y
    if bad.all():
        return np.zeros_like(y)
    idx = np.where(~bad, np.arange(len(y)), -1)
    np.maximum.accumulate(idx, out=idx)
    first = int(np.argmax(~bad))
    idx[idx < 0] = first
    return y[idx]


__all__ = ["FIELDS", "LoaderError", "WindowDataset", "collate"]
