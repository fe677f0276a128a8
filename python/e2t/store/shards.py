"""The training loader's reader of an e2t store's shards: one array of one session read
chunk-wise straight from its Zarr v3 shard files (`ShardArray`), faster than
zarr-python for random windows (docs/notes/two-readers.md).

A read takes the shard index, then one byte range per inner chunk: local shards are
memory-mapped and sliced without a copy (`e2t.store.shard_reader.MappedFiles`), remote
ones fetched by byte range through fsspec. Uncompressed float32 chunks (``--layout
fast``) are copied out of the mapped shard; Blosc chunks are decoded in Rust, whole
(into the per-process `e2t.store.shard_reader.ChunkCache`) or only the blocks a window
needs (`blosc_gather`). Other codec chains the store may hold (zstd, Blosc of other
types) are decoded with numcodecs.

Nothing is made up: every chunk a read needs must be in its shard's index and within
the shard, the shard indexes' and chunks' CRC32C are verified, and any failure is a
`LoaderError` naming session, array and chunk.
"""

from __future__ import annotations

import warnings

import numpy as np

from e2t.errors import LoaderError
from e2t.regular import cat as regular_cat

_EMPTY = (1 << 64) - 1
PARTIAL_MAX_BLOCK = 1 << 16
"""Largest Blosc block (bytes) for which a window decodes only its blocks (``decode=
"window"``); chunks of larger blocks are decoded whole and cached."""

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



class ShardArray:
    """Row ranges of one array of one session, read chunk-wise from its shards.

    Two ways to a window's rows: decode the whole inner chunk and keep it in the cache
    (`_chunk`), or, for e2t's float32 arrays (channel-major Blosc chunks inside shards),
    decode only the Blosc blocks the window touches (`plan`, in Rust, no cache).

    Nothing is made up: every chunk a read needs must be in its shard's index, within
    the shard, and (when the codec chain ends in ``crc32c``) match its checksum; the
    shard index must match its CRC32C. Anything else raises LoaderError naming the
    session, the array and the chunk.

    `reader` (the process's `e2t.store.shard_reader.ShardReader`) gives the file system,
    the cache, the file maps (local stores) and whether checksums are verified; `path` is the array's folder there, `meta` its parsed
    ``zarr.json`` (refused here if it is not a layout this reader knows) and `where` the
    words naming it in errors. Public attributes: `shape`, `dtype`, `rows` (of an inner
    chunk), `n_chunks`, `chunk_crc` (chunks carry a CRC32C), `raw_f32` (uncompressed
    and mapped: copied straight out), `verified` (mapped chunks whose CRC32C was
    checked: each once), `write_id` (its attributes'), `session`, `cache`."""

    def __init__(self, reader, path: str, meta: dict, where: str, session: str | None = None):
        self.reader, self.path, self.where, self.session = reader, path, where, session
        self.fs, self.cache, self.files = reader.fs, reader.cache, reader.files
        self.verify = reader.verify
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
        if not self.chunk_crc and self.verify and self.reader.url not in _WARNED_UNCHECKED:
            _WARNED_UNCHECKED.add(self.reader.url)
            warnings.warn(f"{self.reader.url}: written by an e2t without chunk checksums ({where}): its chunks cannot be verified; convert it again to a new store", stacklevel=4)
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
        from e2t.errors import RemoteError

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
            if crc32c(raw[:-4]) != stored:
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
            self.reader.fetched(self.session)
            if self.chunk_crc:
                if self.verify:
                    self._check(raw, c)
                raw = memoryview(raw)[:-4]
            self.cache.put(key, raw)
        return raw

    def _check(self, raw, c: int) -> None:
        if len(raw) < 4:
            raise self._fail(f"{len(raw)} bytes: shorter than its CRC32C checksum", c)
        if crc32c(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
            raise self._fail("its bytes do not match their CRC32C checksum (corrupt chunk)", c)

    def _decode_py(self, raw, c: int) -> np.ndarray:
        """A chunk of any supported codec chain, decoded into the declared chunk shape
        (sizes checked against the compressed headers before anything is allocated)."""
        import e2t._core as _core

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
            return decode_many(need, 1, keep)[key]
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
        be decoded whole in Rust (for `decode_many`: a batch's chunks at once, on the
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


def crc32c(data) -> int:
    """The CRC32C (Castagnoli) of `data`, as Zarr's ``crc32c`` codec stores it (in Rust)."""
    import e2t._core as _core

    return _core.crc32c(data)


def _task_failed(e: ValueError, items: list) -> LoaderError:
    """The Rust decoder's error for task k ("task k: why") as the LoaderError of the
    array and chunk of ``items[k]`` ((array, chunk, ...) each)."""
    msg = str(e)
    k = int(msg.split()[1].rstrip(":")) if msg.startswith("task ") else 0
    a, c = items[k][0], items[k][1]
    return a._fail("cannot be decoded: " + msg.split(": ", 1)[-1], c)


def decode_many(need: dict, threads: int, keep: bool = True) -> dict:
    """Decode the chunks `ShardArray.missing` collected, on `threads` threads, into the
    cache (if `keep`); returns them by key."""
    if not need:
        return {}
    import e2t._core as _core

    items = list(need.values())
    try:
        _core.blosc_decompress_into([(raw, out) for _, _, raw, out in items], threads=threads)
    except ValueError as e:
        raise _task_failed(e, items) from None
    got = {}
    for key, (a, c, _, out) in need.items():
        n_valid = min(a.rows, a.shape[0] - c * a.rows)
        got[key] = out.reshape(a.shape[1], a.rows)[:, :n_valid]
        if keep:
            a.cache.put(key, got[key])
    return got


def blosc_gather(tasks: list, out: np.ndarray, threads: int) -> None:
    """Run the block-decoding tasks `ShardArray.plan` collected (only the Blosc blocks
    each window touches, into `out`), on `threads` threads; a chunk that cannot be
    decoded raises the LoaderError naming its array and chunk."""
    if not tasks:
        return
    import e2t._core as _core

    try:
        _core.blosc_gather([t for _, t in tasks], out, threads=threads)
    except ValueError as e:
        raise _task_failed(e, [key for key, _ in tasks]) from None
