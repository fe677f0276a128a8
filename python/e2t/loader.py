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
Any fsspec URL works: a local path, ``file://``, ``http(s)://`` (a static server that
honours byte ranges; timeouts, retries and same-origin redirects from `e2t.store.remote`),
object storage.

Nothing is made up: every chunk read must be in the store (no fill values), the shard
indexes' and chunks' CRC32C are verified, the manifest is checked against the arrays and
the session markers (`write_id`), and any failure is a `LoaderError` naming session,
array and chunk.
"""

from __future__ import annotations

import json
import sys
import threading
import warnings
from collections import OrderedDict
from collections.abc import Iterator, Sequence

import numpy as np
import polars as pl

from e2t.errors import E2TError
from e2t.regular import NotRegular
from e2t.regular import cat as regular_cat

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


class _Changed(LoaderError):
    """A file of the store was replaced since the session was checked."""

    def __init__(self, path: str):
        super().__init__(f"{path}: the store changed: this file was replaced since the dataset opened it (the session was converted again); open the dataset again")


class _Files:
    """Read-only memory maps of local shard files (bounded number kept open): chunk
    bytes are sliced out without copying and only the pages decoded are touched.

    A map keeps the file it was opened on, even after a reconvert renames a new version
    into its place; a file opened again after its map was dropped must be the same file
    (device, inode) as the first time, else `_Changed` is raised."""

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
                        raise _Changed(path)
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


MAX_SAMPLES = 1 << 36
"""Longest session the manifest may declare (397 days at 2 kHz)."""
MAX_CHUNK_BYTES = 64 << 20
"""Largest decoded inner chunk the loader accepts (e2t writes ~1-5 MiB): a zarr.json
declaring more is refused before anything is allocated."""
MAX_INDEX_ENTRIES = 1 << 20
"""Most inner chunks per shard (a 16 MiB shard index)."""
MAX_COLUMNS = 4096
MAX_ROWS = 1 << 40
_DTYPES = {"float32": "f4", "float64": "f8", "bool": "?", "uint8": "u1", "int32": "i4", "int64": "i8"}
_WARNED_UNCHECKED: set[str] = set()


def _decoder(codecs: list[dict], where: str):
    """(transpose order, endian, compressor names, crc32c last?) of an inner chunk's
    codec chain; LoaderError for anything else."""
    order = None
    endian = "little"
    comp: list[str] = []
    crc = False
    for k, c in enumerate(codecs):
        if not isinstance(c, dict) or "name" not in c:
            raise LoaderError(f"{where}: zarr.json has a malformed codec entry {c!r}")
        name, cfg = c["name"], c.get("configuration") or {}
        if crc:
            raise LoaderError(f"{where}: codec {name!r} after crc32c (crc32c must be the last codec)")
        if name == "transpose" and not comp:
            order = tuple(int(o) for o in cfg["order"])
        elif name == "bytes" and not comp:
            endian = cfg.get("endian", "little") or "little"
        elif name in ("blosc", "zstd"):
            comp.append(name)
        elif name == "crc32c":
            crc = True
        else:
            raise LoaderError(f"{where}: codec {name!r} is not one this reader decodes (transpose, bytes, blosc, zstd, crc32c)")
    if len(comp) > 1:
        raise LoaderError(f"{where}: more than one compressor ({comp})")
    return order, endian, comp, crc


def _zstd_content_size(raw) -> int | None:
    """The decompressed size a Zstandard frame declares in its header (RFC 8878 3.1.1.1),
    None if it declares none."""
    b = bytes(raw[:18])
    if len(b) < 6 or b[:4] != b"\x28\xb5\x2f\xfd":
        return None
    fhd = b[4]
    fcs_flag, single = fhd >> 6, (fhd >> 5) & 1
    pos = 5 + (0 if single else 1) + (0, 1, 2, 4)[fhd & 3]
    n = (1 if single else 0, 2, 4, 8)[fcs_flag]
    if n == 0 or len(b) < pos + n:
        return None
    v = int.from_bytes(b[pos : pos + n], "little")
    return v + 256 if n == 2 else v


class _Array:
    """Row ranges of one array of one session, read chunk-wise from its shards.

    Two ways to a window's rows: decode the whole inner chunk and keep it in the cache
    (`_chunk`), or, for e2t's float32 arrays (channel-major Blosc chunks inside shards),
    decode only the Blosc blocks the window touches (`plan`, in Rust, no cache).

    Nothing is made up: every chunk a read needs must be in its shard's index, within
    the shard, and (when the codec chain ends in ``crc32c``) match its checksum; the
    shard index must match its CRC32C. Anything else raises LoaderError naming the
    session, the array and the chunk."""

    def __init__(self, ds, fs, path: str, meta: dict, cache: _LRU, files: _Files | None, where: str):
        self.ds, self.fs, self.path, self.cache, self.files, self.where = ds, fs, path, cache, files, where
        self.verify = ds.verify_checksums
        self.verified: set[int] = set()
        try:
            self._parse(meta)
        except LoaderError:
            raise
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise LoaderError(f"{where}: zarr.json is not a Zarr v3 array this reader knows ({type(e).__name__}: {e})") from None

    def _parse(self, meta: dict) -> None:
        where = self.where
        if meta.get("node_type") != "array" or meta.get("zarr_format") != 3:
            raise LoaderError(f"{where}: zarr.json is not a Zarr v3 array")
        if meta["data_type"] not in _DTYPES:
            raise LoaderError(f"{where}: unknown data type {meta['data_type']!r}")
        self.dtype = np.dtype(_DTYPES[meta["data_type"]])
        attrs = meta.get("attributes")
        self.write_id = attrs.get("write_id") if isinstance(attrs, dict) else None
        shape = tuple(meta["shape"])
        if not 1 <= len(shape) <= 2 or any(not isinstance(s, int) or s < 0 for s in shape) or shape[0] > MAX_ROWS or (len(shape) == 2 and shape[1] > MAX_COLUMNS):
            raise LoaderError(f"{where}: declared shape {list(shape)} is not (rows <= 2**40, columns <= {MAX_COLUMNS})")
        self.shape = shape
        outer = tuple(meta["chunk_grid"]["configuration"]["chunk_shape"])
        codecs = meta["codecs"]
        sep = (meta.get("chunk_key_encoding") or {}).get("configuration", {}).get("separator", "/")
        if sep not in ("/", "."):
            raise LoaderError(f"{where}: chunk key separator {sep!r}")
        self.sep = sep
        if not (len(codecs) == 1 and codecs[0]["name"] == "sharding_indexed"):
            raise LoaderError(f"{where}: not stored in shards (codecs {[c.get('name') for c in codecs]}): a layout this reader does not read; convert the store again with this e2t")
        cfg = codecs[0]["configuration"]
        self.index_at_end = cfg.get("index_location", "end") == "end"
        if cfg.get("index_location", "end") not in ("start", "end"):
            raise LoaderError(f"{where}: shard index location {cfg.get('index_location')!r}")
        self.inner = tuple(cfg["chunk_shape"])
        if len(outer) != len(shape) or len(self.inner) != len(shape) or any(not isinstance(v, int) or v < 1 for v in outer + self.inner):
            raise LoaderError(f"{where}: chunk shapes {list(outer)} / {list(self.inner)} do not fit shape {list(shape)}")
        if any(o % i for o, i in zip(outer, self.inner)) or self.inner[1:] != shape[1:] or outer[1:] != shape[1:]:
            raise LoaderError(f"{where}: shards {list(outer)} and chunks {list(self.inner)} must cover whole rows of {list(shape)} (and shards a multiple of chunks)")
        nbytes = int(np.prod(self.inner, dtype=np.float64)) * self.dtype.itemsize
        if nbytes > MAX_CHUNK_BYTES:
            raise LoaderError(f"{where}: declared chunks of {list(self.inner)} ({nbytes / 2**20:.0f} MiB decoded) are larger than the loader's bound of {MAX_CHUNK_BYTES >> 20} MiB")
        self.outer = outer
        self.per_shard = outer[0] // self.inner[0]
        if self.per_shard > MAX_INDEX_ENTRIES:
            raise LoaderError(f"{where}: shards of {self.per_shard} chunks (more than {MAX_INDEX_ENTRIES})")
        idx = [c.get("name") for c in cfg["index_codecs"]]
        if idx not in (["bytes"], ["bytes", "crc32c"]) or (cfg["index_codecs"][0].get("configuration") or {}).get("endian", "little") != "little":
            raise LoaderError(f"{where}: shard index codecs {idx} (expected little-endian bytes, then crc32c)")
        self.index_crc = idx[-1] == "crc32c"
        self.dec = _decoder(cfg["codecs"], where)
        order, endian, comp, self.chunk_crc = self.dec
        if not self.chunk_crc and self.verify and self.ds.url not in _WARNED_UNCHECKED:
            _WARNED_UNCHECKED.add(self.ds.url)
            warnings.warn(f"{self.ds.url}: written by an e2t without chunk checksums ({where}): its chunks cannot be verified; convert it again to a new store", stacklevel=4)
        if order is not None and sorted(order) != list(range(len(shape))):
            raise LoaderError(f"{where}: transpose order {list(order)}")
        fill = meta.get("fill_value", 0)
        self.fill = np.nan if isinstance(fill, str) and fill.lower() == "nan" else fill
        names = [c["name"] for c in cfg["codecs"] if c["name"] != "crc32c"]
        block = int(next((c.get("configuration") or {} for c in cfg["codecs"] if c["name"] == "blosc"), {}).get("blocksize", 0) or 0)
        two_d = self.dtype == np.float32 and len(shape) == 2 and order == (1, 0) and endian == "little"
        # rows of every channel contiguous, float32 little-endian, Blosc only: decoded in
        # Rust; in part when the blocks are small against the chunk
        self.blosc_f32 = two_d and names == ["transpose", "bytes", "blosc"]
        self.partial = self.blosc_f32 and 0 < block <= PARTIAL_MAX_BLOCK
        # uncompressed channel-major float32 in local shards (`--layout fast`): a window's
        # rows are copied straight out of the memory-mapped shard
        self.raw_f32 = two_d and names == ["transpose", "bytes"] and self.files is not None
        self.rows = self.inner[0]
        self.n_chunks = -(-shape[0] // self.rows)
        self.chunk_nbytes = int(np.prod(self.inner)) * self.dtype.itemsize

    def _fail(self, what: str, c: int | None = None, exc: BaseException | None = None) -> LoaderError:
        at = f", chunk {c}" if c is not None else ""
        return LoaderError(f"{self.where}{at}: {what}" + (f" ({type(exc).__name__}: {exc})" if exc is not None and str(exc) else ""))

    def _key(self, shard: int) -> str:
        return f"{self.path}/c{self.sep}" + self.sep.join([str(shard)] + ["0"] * (len(self.shape) - 1))

    def _fetch(self, f: str, start: int, end: int | None, c: int | None, what: str) -> bytes:
        """Bytes `start..end` of remote file `f` (a negative start without end: the last
        bytes); any failure (status other than success, timeout, missing file) raises."""
        from e2t.store.remote import RemoteError

        try:
            return regular_cat(self.fs, f, start=start, end=end)
        except FileNotFoundError as e:
            raise self._fail(f"{what}: the shard file is missing ({f})", c) from e
        except RemoteError as e:
            raise self._fail(f"{what}: {e}", c) from None
        except Exception as e:  # aiohttp's ClientResponseError (4xx), timeouts, OSError
            raise self._fail(f"{what}: reading {f} failed", c, e) from None

    def open_shards(self) -> None:
        """Map every shard file now (local stores): the session is checked once its
        files are open, and a map keeps the version it opened."""
        if self.files is not None:
            for shard in range(-(-self.n_chunks // self.per_shard)):
                self.files.get(self._key(shard))

    def _shard_index(self, shard: int) -> np.ndarray:
        key = (self.path, "index", shard)
        idx = self.cache.get(key)
        if idx is not None:
            return idx
        n = self.per_shard
        nbytes = 16 * n + (4 if self.index_crc else 0)
        f = self._key(shard)
        what = f"shard {shard}"
        if self.files is not None:
            m = self.files.get(f)
            if m is None:
                raise self._fail(f"{what}: the shard file is missing ({f})")
            size = len(m)
            if size < nbytes:
                raise self._fail(f"{what}: the shard file has {size} bytes, less than its {nbytes}-byte index (truncated or emptied?)")
            raw = m[size - nbytes :] if self.index_at_end else m[:nbytes]
            data_lo, data_hi = (0, size - nbytes) if self.index_at_end else (nbytes, size)
        else:
            raw = self._fetch(f, -nbytes if self.index_at_end else 0, None if self.index_at_end else nbytes, None, f"{what} index")
            if len(raw) != nbytes:
                raise self._fail(f"{what}: read {len(raw)} bytes of its {nbytes}-byte index (truncated shard?)")
            data_lo, data_hi = (0, None) if self.index_at_end else (nbytes, None)
        if self.index_crc and self.verify:
            stored = int.from_bytes(raw[-4:], "little")
            if _crc32c(raw[:-4]) != stored:
                raise self._fail(f"{what}: the shard index does not match its CRC32C checksum (corrupt or swapped index)")
        idx = np.frombuffer(raw[: 16 * n], dtype="<u8").reshape(n, 2).copy()
        written = idx[:, 0] != _EMPTY
        off, nb = idx[written, 0], idx[written, 1]
        limit = MAX_CHUNK_BYTES + (MAX_CHUNK_BYTES >> 4) + 64  # compressed data may be slightly larger
        bad = (off < data_lo) | (nb > limit) | (idx[written, 1] == _EMPTY)
        if data_hi is not None:
            bad |= (off > data_hi) | (nb > data_hi - np.minimum(off, data_hi))
        if bad.any():
            k = int(np.flatnonzero(written)[np.flatnonzero(bad)[0]])
            raise self._fail(f"{what}: its index places chunk {shard * n + k} at bytes {int(idx[k, 0])}..+{int(idx[k, 1])}, outside the shard's data (truncated shard or corrupt index)")
        self.cache.put(key, idx)
        return idx

    def _raw(self, c: int):
        """The stored bytes of inner chunk `c` (without its checksum, once verified).
        Local: a slice of the memory-mapped shard; remote: fetched once and kept in the
        cache. A chunk that is not in the store raises."""
        if not 0 <= c < self.n_chunks:
            raise self._fail(f"outside the array's {self.n_chunks} chunks", c)
        shard, k = divmod(c, self.per_shard)
        off, nb = self._shard_index(shard)[k]
        if off == _EMPTY:
            raise self._fail(f"not in the store (an empty slot of shard {shard}'s index): e2t writes every chunk, so the shard is damaged or from an older e2t; convert it again", c)
        off, nb = int(off), int(nb)
        if self.files is not None:
            m = self.files.get(self._key(shard))
            if m is None or off + nb > len(m):
                raise self._fail(f"shard {shard} is shorter than its index says (truncated file?)", c)
            raw = m[off : off + nb]
            if self.chunk_crc:
                if self.verify and c not in self.verified:
                    self._check(raw, c)
                    self.verified.add(c)
                raw = raw[:-4]
            return raw
        key = (self.path, "raw", c)
        raw = self.cache.get(key)
        if raw is None:
            raw = self._fetch(self._key(shard), off, off + nb, c, f"chunk bytes {off}..{off + nb} of shard {shard}")
            if len(raw) != nb:
                raise self._fail(f"read {len(raw)} of its {nb} bytes (shard {shard} truncated?)", c)
            self.ds._fetched(self)
            if self.chunk_crc:
                if self.verify:
                    self._check(raw, c)
                raw = memoryview(raw)[:-4]
            self.cache.put(key, raw)
        return raw

    def _check(self, raw, c: int) -> None:
        if len(raw) < 4:
            raise self._fail(f"{len(raw)} bytes: shorter than its CRC32C checksum", c)
        if _crc32c(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
            raise self._fail("its bytes do not match their CRC32C checksum (corrupt chunk)", c)

    def _decode_py(self, raw, c: int) -> np.ndarray:
        """A chunk of any supported codec chain, decoded into the declared chunk shape
        (sizes checked against the compressed headers before anything is allocated)."""
        from e2t import _core

        order, endian, comp, _ = self.dec
        n = self.chunk_nbytes
        if comp == ["blosc"]:
            declared = int.from_bytes(bytes(raw[4:8]), "little") if len(raw) >= 16 else -1
            if declared != n:
                raise self._fail(f"its Blosc header declares {declared} bytes, the chunk holds {n}", c)
            if n % 4 == 0:
                out = np.empty(n // 4, dtype=np.float32)
                try:
                    _core.blosc_decompress_into([(raw, out)])
                except ValueError as e:
                    raise self._fail("cannot be decoded", c, e) from None
                data = out.view(np.uint8)
            else:
                import numcodecs

                data = np.frombuffer(numcodecs.Blosc().decode(raw), dtype=np.uint8)
        elif comp == ["zstd"]:
            import numcodecs

            declared = _zstd_content_size(raw)
            if declared != n:
                raise self._fail(f"its Zstandard frame declares {declared} bytes, the chunk holds {n}", c)
            try:
                data = np.frombuffer(numcodecs.Zstd().decode(raw), dtype=np.uint8)
            except Exception as e:
                raise self._fail("cannot be decoded", c, e) from None
        else:
            data = np.frombuffer(raw, dtype=np.uint8)
        if data.size != n:
            raise self._fail(f"decodes to {data.size} bytes, expected {n}", c)
        dt = self.dtype.newbyteorder("<" if endian == "little" else ">")
        stored = self.inner if order is None else tuple(self.inner[o] for o in order)
        x = data.view(dt).reshape(stored)
        if order is not None:
            x = x.transpose(np.argsort(order))  # back to the array's axes: (rows, ...)
        x = np.ascontiguousarray(np.moveaxis(x, 0, -1))  # time last
        return x.astype(self.dtype, copy=False)

    def _chunk(self, c: int, keep: bool = True) -> np.ndarray:
        """Inner chunk `c`, decoded, time on the LAST axis ((C, rows) for 2-D arrays,
        which is how e2t stores them: channel-major through a transpose codec); kept in
        the cache unless `keep` is false."""
        key = (self.path, c)
        x = self.cache.get(key)
        if x is not None:
            return x
        n_valid = min(self.rows, self.shape[0] - c * self.rows)
        raw = self._raw(c)
        if self.blosc_f32:
            need = {key: (self, c, raw, self.cache.buffer(self.shape[1] * self.rows) if keep else np.empty(self.shape[1] * self.rows, np.float32))}
            return _decode_many(need, 1, keep)[key]
        x = self._decode_py(raw, c)[..., :n_valid]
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
                need[key] = (self, c, self._raw(c), self.cache.buffer(self.shape[1] * self.rows))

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
                if len(raw) != 4 * self.rows * self.shape[1]:
                    raise self._fail(f"holds {len(raw)} bytes, expected {self.rows} x {self.shape[1]} float32", c)
                out[w, :, o : o + b - a] = np.frombuffer(raw, dtype="<f4").reshape(self.shape[1], self.rows)[:, a:b]
                continue
            x = self.cache.get((self.path, c)) if (whole or not self.partial) else None
            if x is None and self.partial and not whole:
                tasks.append(((self, c), (self._raw(c), self.rows, a, b, w, o)))
                continue
            if x is None:
                x = self._chunk(c)
            out[w, :, o : o + b - a] = x[:, a:b]


def _crc32c(data) -> int:
    from e2t import _core

    return _core.crc32c(data)


def _decode_many(need: dict, threads: int, keep: bool = True) -> dict:
    """Decode the chunks `_Array.missing` collected, on `threads` threads, into the cache
    (if `keep`); returns them by key."""
    if not need:
        return {}
    from e2t import _core

    items = list(need.values())
    try:
        _core.blosc_decompress_into([(raw, out) for _, _, raw, out in items], threads=threads)
    except ValueError as e:
        msg = str(e)
        k = int(msg.split()[1].rstrip(":")) if msg.startswith("task ") else 0
        a, c = items[k][0], items[k][1]
        raise a._fail("cannot be decoded: " + msg.split(": ", 1)[-1], c) from None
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


def _window_indices(indices, n: int) -> list[int]:
    """`indices` as window numbers in [0, n) (negative ones count from the end), or an
    IndexError listing the ones out of range (the first 10, and how many)."""
    given = [int(i) for i in indices]
    bad = [i for i in given if not -n <= i < n]
    if bad:
        shown = ", ".join(map(str, bad[:10])) + (f", ... ({len(bad)} in all)" if len(bad) > 10 else "")
        raise IndexError(f"window{'s' if len(bad) > 1 else ''} {shown} out of range: the dataset has {n} windows (0..{n - 1}, or -{n}..-1)" if n else f"window{'s' if len(bad) > 1 else ''} {shown} out of range: the dataset has no windows")
    return [i + n if i < 0 else i for i in given]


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
    `verify_checksums`: verify the shard indexes' and chunks' CRC32C (default; False
    only to measure what it costs). `timeout` ((connect, read) seconds, default (10,
    15)), `retries` (default 2) and `redirects` (``"same-origin"`` or ``"any"``): bounds
    of HTTP(S) reads (`e2t.store.remote`).

    Nothing is made up: a chunk that is missing, short, corrupt or unreadable, an
    array that disagrees with the manifest, or a session converted again since the
    manifest was read raises `LoaderError` naming session, array and chunk
    (docs/loader.md "What is checked").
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
        verify_checksums: bool = True,
        timeout: tuple[float, float] | float | None = None,
        retries: int | None = None,
        redirects: str = "same-origin",
    ):
        from e2t.store.remote import http_options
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
        if isinstance(store, Store):
            st = store
            storage_options = http_options(st.url, st.loc.storage_options if storage_options is None else storage_options, timeout=timeout, retries=retries, redirects=redirects)
        else:
            storage_options = http_options(str(store), storage_options, timeout=timeout, retries=retries, redirects=redirects)
            st = open_store(store, storage_options=storage_options)
        self.url = st.url
        self.storage_options = storage_options
        self.verify_checksums = bool(verify_checksums)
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
        rows = self._checked_rows(st, rows)
        self.sessions = rows["filename"].to_list()
        self.write_ids = rows["write_id"].to_list() if "write_id" in rows.columns else [None] * rows.height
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

    # -- the manifest, checked ---------------------------------------------------

    def _checked_rows(self, st, rows: pl.DataFrame) -> pl.DataFrame:
        """The manifest rows to read: names usable as in `Store.session`, lengths
        bounded, and only sessions whose group is complete and is the one the manifest
        describes (others left out with a warning)."""
        from e2t.store import SPLIT_FIELDS, StoreError, check_name, read_markers, split_disagreement

        for col in ("filename", "samples", "frames"):
            if col not in rows.columns:
                raise LoaderError(f"{self.url}: the manifest has no {col!r} column")
        for name, n, nf in rows.select("filename", "samples", "frames").iter_rows():
            try:
                check_name(name)
            except StoreError as e:
                raise LoaderError(f"{self.url}: manifest row {name!r}: {e}") from None
            for what, v in (("samples", n), ("frames", nf)):
                if not isinstance(v, int) or not 0 <= v <= MAX_SAMPLES:
                    raise LoaderError(f"{self.url}: session {name!r}: the manifest says {v!r} {what}, not a session length (0 .. 2**36)")
        if not rows.height:
            return rows
        names = rows["filename"].to_list()
        markers = read_markers(st.loc, names, keep=("write_id", "params_hash", "source", "samples", "frames", "row"))
        splits = dict(zip(names, rows.select(*[c for c in SPLIT_FIELDS if c in rows.columns]).to_dicts()))
        wid = rows["write_id"].to_list() if "write_id" in rows.columns else [None] * len(names)
        lengths = rows.select("samples", "frames").iter_rows()
        keep, left = [], []
        for name, w, row, (n, nf) in zip(names, wid, rows.select("params_hash", "source_sha256").iter_rows() if {"params_hash", "source_sha256"} <= set(rows.columns) else [(None, None)] * len(names), lengths):
            m = markers.get(name)
            if m is None:
                left.append(f"{name} (its group is missing or incomplete)")
            elif (m.get("samples") is not None and m["samples"] != n) or (m.get("frames") is not None and m["frames"] != nf):
                left.append(f"{name} (the manifest says {n} samples and {nf} frames, its marker {m.get('samples')} and {m.get('frames')})")
            elif split_disagreement(m, splits[name]) is not None:
                left.append(f"{name} ({split_disagreement(m, splits[name])})")
            elif w is not None and m.get("write_id") != w:
                left.append(f"{name} (its group was written by another convert than the manifest's: a convert running?)")
            elif row[0] is not None and (m.get("params_hash") != row[0] or (m.get("source") or {}).get("sha256") != row[1]):
                left.append(f"{name} (its group does not match the manifest's source checksum or parameters)")
            else:
                keep.append(name)
        if left:
            warnings.warn(f"{self.url}: {len(left)} session(s) left out: {'; '.join(left[:5])}{' ...' if len(left) > 5 else ''}", stacklevel=3)
            rows = rows.filter(pl.col("filename").is_in(keep))
        return rows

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
        try:
            self.index_session, self.index_start = _core.window_index(
                np.ascontiguousarray(self.lengths, dtype=np.int64), rs, ra, rl, self.window, self.stride,
                pad_left=self.padding[0], pad_right=self.padding[1], jitter=self.jitter,
                require_valid=self.skip_invalid, seed=self.seed, epoch=self.epoch,
            )  # fmt: skip
        except ValueError as e:
            raise LoaderError(f"{self.url}: the manifest's lengths and valid runs give no window index: {e}") from None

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
            self._state = {
                "fs": fs, "root": root.rstrip("/"), "cache": _LRU(int(self.cache_mb * 2**20)), "sessions": {},
                "files": _Files() if local else None, "outputs": _Outputs(), "recheck": set(),
                "row": {n: k for k, n in enumerate(self.sessions)},
            }  # fmt: skip
        return self._state

    def _arrays_of(self) -> list[str]:
        names = {"emg": ["emg"], "joint_angles": ["joint_angles"], "no_ik_failure": ["ik_valid"], "ctrl": ["tendon/ctrl"], "act": ["tendon/act"], "tendon_valid": ["tendon/valid"]}
        out = [a for f in self.fields for a in names[f]]
        if self.max_tracking_error_deg is not None:
            out.append("tendon/tracking_error")
        return out

    def _marker_check(self, session: str) -> None:
        """The session's marker says complete and carries the manifest's write id."""
        from e2t.store import parse_marker

        s = self._open()
        f = f"{s['root']}/sessions/{session}/zarr.json"
        try:
            raw = regular_cat(s["fs"], f)
        except FileNotFoundError:
            raw = None
        except Exception as e:
            raise LoaderError(f"{self.url}: session {session!r}: reading its marker failed ({type(e).__name__}: {e})") from None
        m = parse_marker(raw)
        if m is None:
            raise LoaderError(f"{self.url}: session {session!r}: the store changed: its group is missing or incomplete now (converted again while this dataset reads it?); open the dataset again")
        want = self.write_ids[s["row"][session]]
        if want is not None and m.get("write_id") != want:
            raise LoaderError(f"{self.url}: session {session!r}: the store changed: the session was converted again (write id {m.get('write_id')!r}, the manifest this dataset read says {want!r}); open the dataset again")
        return m

    @staticmethod
    def _check_against_marker(a: _Array, want: tuple[tuple[int, ...], str], marker: dict, where: str) -> None:
        """An array as its session's marker records it (`want`: shape and data type from
        `e2t.store.expected_arrays`) and, where the marker says arrays carry it, with the
        session version's write id."""
        shape, dtype = want
        if a.dtype != np.dtype(dtype):
            raise LoaderError(f"{where}: data type {a.dtype} in zarr.json, but the session's marker says {dtype}: the array is not the one converted")
        if tuple(a.shape) != shape:
            raise LoaderError(f"{where}: shape {list(a.shape)} in zarr.json, but the session's marker says {list(shape)}: the array is not the one converted")
        if marker.get("array_identity") == "write_id" and a.write_id != marker.get("write_id"):
            raise LoaderError(f"{where}: the array belongs to another session or version (write id {a.write_id!r}, the session's marker says {marker.get('write_id')!r})")

    def _session(self, session: str) -> dict:
        """The arrays of a session, opened and checked: its marker complete and of the
        manifest's write id, every array's zarr.json against the manifest's lengths and
        the loader's bounds, the shard files (local) mapped, then the marker checked
        again, so that what was opened is the version the manifest describes."""
        s = self._open()
        got = s["sessions"].get(session)
        if got is not None:
            return got
        from e2t.store import StoreError, check_array_meta_digests, expected_arrays

        if session not in s["row"]:
            raise LoaderError(f"{self.url}: session {session!r} is not in this dataset's selection")
        k = s["row"][session]
        marker = self._marker_check(session)
        try:  # the marker's record of each array, the manifest's lengths agreeing with it (as Store.session checks)
            expected = expected_arrays({"filename": session, "samples": int(self.lengths[k]), "frames": int(self.frames[k])}, marker)
        except StoreError as e:
            raise LoaderError(f"{self.url}: session {session!r}: {e.problem}") from None
        arrays = {}
        for name in self._arrays_of():
            path = f"{s['root']}/sessions/{session}/{name}"
            where = f"{self.url}: session {session!r}, array {name!r}"
            try:
                raw = regular_cat(s["fs"], f"{path}/zarr.json")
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
            a = _Array(self, s["fs"], path, meta, s["cache"], s["files"], where)
            a.session = session
            if name not in expected:
                raise LoaderError(f"{where}: the session's marker records no such array")
            self._check_against_marker(a, expected[name], marker, where)
            rows = int(self.frames[k]) if name.startswith("tendon/") else int(self.lengths[k])
            ndim = 2 if name in ("emg", "joint_angles", "tendon/ctrl", "tendon/act") else 1
            if len(a.shape) != ndim or a.shape[0] != rows:
                unit = "frames" if name.startswith("tendon/") else "samples"
                raise LoaderError(f"{where}: shape {list(a.shape)}, but the manifest says {rows} {unit} ({ndim}-D): manifest and arrays disagree")
            a.open_shards()
            arrays[name] = a
        self._marker_check(session)
        s["sessions"][session] = arrays
        return arrays

    def _array(self, session: str, name: str) -> _Array:
        a = self._session(session).get(name)
        if a is None:
            raise LoaderError(f"{self.url}: session {session!r}: array {name!r} was not opened (not among the fields)")
        return a

    def _fetched(self, a: _Array) -> None:
        """A remote chunk was fetched: its session's marker is checked again at the end
        of the read (a reconvert between the session's check and this fetch shows)."""
        self._open()["recheck"].add(a.session)

    def _after_read(self) -> None:
        s = self._open()
        while s["recheck"]:
            name = s["recheck"].pop()
            try:
                self._marker_check(name)
            except LoaderError:
                s["sessions"].pop(name, None)
                s["cache"].items.clear()  # may hold the new version's bytes
                s["cache"].bytes = 0
                raise

    def __getitem__(self, i: int) -> dict:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"window {i} out of range ({len(self)} windows)")
        b = self._read([i])
        return {k: (v[0] if isinstance(v, (list, np.ndarray)) else v) for k, v in b.items()}

    def __getitems__(self, indices: Sequence[int]) -> list[dict]:
        """Many windows in one read (torch's DataLoader calls this for a batch)."""
        idx = _window_indices(indices, len(self))
        b = self._read(idx)
        return [{k: v[j] for k, v in b.items()} for j in range(len(idx))]

    def read_batch(self, indices: Sequence[int]) -> dict:
        """Windows `indices` as one batch: arrays stacked on a first axis, and lists of
        session names and offsets (what `collate` of the single windows gives)."""
        return self._read(_window_indices(indices, len(self)))

    def _read(self, idx: list[int], whole: bool | None = None) -> dict:
        out = self._read_fields(idx, whole)
        self._after_read()
        return out

    def _read_fields(self, idx: list[int], whole: bool | None = None) -> dict:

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
                _core.blosc_gather([t for _, t in tasks], buf, threads=self.threads)
            except ValueError as e:
                msg = str(e)
                k = int(msg.split()[1].rstrip(":")) if msg.startswith("task ") else 0
                a, c = tasks[k][0]
                raise a._fail("cannot be decoded: " + msg.split(": ", 1)[-1], c) from None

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
