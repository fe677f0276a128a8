"""An array's ``zarr.json``, checked before anything is allocated from it: valid JSON,
a Zarr v3 array of a known data type, a regular chunk grid, known codecs, and shapes and
chunk sizes within bounds. One function, `check_array_meta`, for every reader (`Store`,
`e2t validate`; the training loader's shard reader knows its own layouts and checks the
marker's record with `check_record`): a bad document is a `StoreError` naming the array
and the problem, never a ``KeyError``, ``JSONDecodeError``, ``MemoryError`` or an abort.
"""

from __future__ import annotations

import json
import math
from typing import Any

from e2t.errors import StoreError

DTYPES = {"bool": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2, "int32": 4, "uint32": 4, "int64": 8, "uint64": 8, "float32": 4, "float64": 8}
"""The data types an e2t array may have, with their item sizes."""

CODECS = frozenset({"bytes", "transpose", "blosc", "zstd", "gzip", "crc32c", "sharding_indexed"})
"""Codecs of zarr-python itself that an e2t store may use (it writes transpose, bytes,
blosc, zstd, crc32c and sharding_indexed; gzip is read)."""

MAX_ROWS = 1 << 33
"""Largest first dimension accepted (8.6e9 samples: 50 days at 2 kHz)."""
MAX_CHUNK_BYTES = 64 << 20
"""Largest decoded inner chunk accepted (e2t writes ~1-5 MiB)."""
MAX_CHUNKS_PER_SHARD = 1 << 22
"""Largest number of inner chunks one shard may declare (its index is 16 bytes each)."""
MAX_META_BYTES = 1 << 20
"""Largest zarr.json accepted (e2t's are ~1-3 KiB)."""


def _ints(v: Any, what: str, where: str) -> tuple[int, ...]:
    if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in v):
        raise StoreError(where, f"zarr.json: {what} must be a list of non-negative integers, got {v!r}"[:300])
    return tuple(v)


def _codec_names(codecs: Any, where: str, what: str) -> list[tuple[str, dict]]:
    if not isinstance(codecs, list) or not codecs:
        raise StoreError(where, f"zarr.json: {what} must be a non-empty list of codecs")
    out = []
    for c in codecs:
        conf: Any
        if isinstance(c, str):
            name, conf = c, {}
        elif isinstance(c, dict) and isinstance(c.get("name"), str):
            name, conf = c["name"], c.get("configuration") or {}
        else:
            raise StoreError(where, f"zarr.json: {what}: not a codec: {c!r}"[:300])
        if name not in CODECS:
            raise StoreError(where, f"zarr.json: unknown codec {name!r} in {what} (e2t reads {', '.join(sorted(CODECS))})")
        if not isinstance(conf, dict):
            raise StoreError(where, f"zarr.json: codec {name!r}: configuration is not an object")
        out.append((name, conf))
    return out


def check_array_meta(raw: bytes | str | dict | None, where: str, *, shape: tuple[int, ...] | None = None, dtype: str | None = None, write_id: str | None = None) -> dict:
    """Check one array's ``zarr.json`` (its bytes, text or parsed document) and return
    what a reader needs: ``shape``, ``dtype``, ``itemsize``, ``shard`` (the chunk-grid
    shape), ``chunk`` (the inner chunk shape: the shard itself when unsharded),
    ``codecs`` (the inner chain, names in order), ``index_codecs`` (names, sharded
    only), ``fill_value`` and ``doc`` (the parsed document). `where` names the array
    (``STORE/sessions/NAME/emg``) in every error. With `shape` / `dtype`, the array must
    have them (the marker's record); with `write_id`, its attributes must carry that
    ``write_id`` (the session version it belongs to: an array moved from another session
    or version is refused). Raises `StoreError` for a missing,
    oversized or invalid document, an unknown data type or codec, a non-regular grid,
    or a shape or chunk beyond the bounds (`MAX_ROWS`, `MAX_CHUNK_BYTES`,
    `MAX_CHUNKS_PER_SHARD`) -- before anything is allocated from it."""
    if raw is None:
        raise StoreError(where, "zarr.json is missing (the array does not exist)")
    if isinstance(raw, dict):
        doc = raw
    else:
        if len(raw) > MAX_META_BYTES:
            raise StoreError(where, f"zarr.json is {len(raw):,} bytes (more than {MAX_META_BYTES:,}): not an e2t array")
        try:
            doc = json.loads(raw)
        except (ValueError, UnicodeDecodeError) as e:
            raise StoreError(where, f"zarr.json is not valid JSON: {e}") from None
    if not isinstance(doc, dict):
        raise StoreError(where, "zarr.json is not a JSON object")
    if doc.get("zarr_format") != 3 or doc.get("node_type") != "array":
        raise StoreError(where, f"zarr.json: not a Zarr v3 array (zarr_format {doc.get('zarr_format')!r}, node_type {doc.get('node_type')!r})")
    shp = _ints(doc.get("shape"), "shape", where)
    dt = doc.get("data_type")
    if not isinstance(dt, str) or dt not in DTYPES:
        raise StoreError(where, f"zarr.json: unknown data type {dt!r} (e2t reads {', '.join(DTYPES)})")
    itemsize = DTYPES[dt]
    if shp and shp[0] > MAX_ROWS:
        raise StoreError(where, f"zarr.json: shape {list(shp)} declares more than {MAX_ROWS:,} rows")
    if math.prod(shp[1:]) > MAX_CHUNK_BYTES:
        raise StoreError(where, f"zarr.json: shape {list(shp)}: rows of more than {MAX_CHUNK_BYTES:,} elements")
    grid = doc.get("chunk_grid")
    if not isinstance(grid, dict) or grid.get("name") != "regular" or not isinstance(grid.get("configuration"), dict):
        raise StoreError(where, f"zarr.json: chunk_grid must be regular, got {grid!r}"[:300])
    shard = _ints(grid["configuration"].get("chunk_shape"), "chunk_grid chunk_shape", where)
    if len(shard) != len(shp) or any(c == 0 for c in shard):
        raise StoreError(where, f"zarr.json: chunk shape {list(shard)} does not fit shape {list(shp)} (wrong rank or a zero)")
    codecs = _codec_names(doc.get("codecs"), where, "codecs")
    chunk, inner, index = shard, codecs, None
    if codecs[0][0] == "sharding_indexed":
        if len(codecs) != 1:
            raise StoreError(where, "zarr.json: codecs after sharding_indexed are not supported")
        conf = codecs[0][1]
        chunk = _ints(conf.get("chunk_shape"), "sharding chunk_shape", where)
        if len(chunk) != len(shp) or any(c == 0 for c in chunk) or any(s % c for s, c in zip(shard, chunk)):
            raise StoreError(where, f"zarr.json: inner chunk shape {list(chunk)} does not divide the shard shape {list(shard)}")
        inner = _codec_names(conf.get("codecs"), where, "the sharding codecs")
        index = _codec_names(conf.get("index_codecs") or [{"name": "bytes"}, {"name": "crc32c"}], where, "the sharding index codecs")
        if any(n == "sharding_indexed" for n, _ in inner):
            raise StoreError(where, "zarr.json: nested sharding is not supported")
        per_shard = math.prod(s // c for s, c in zip(shard, chunk))
        if per_shard > MAX_CHUNKS_PER_SHARD:
            raise StoreError(where, f"zarr.json: {per_shard:,} inner chunks per shard (more than {MAX_CHUNKS_PER_SHARD:,})")
    if shp and shard[0] > max(shp[0], chunk[0]) + chunk[0]:
        raise StoreError(where, f"zarr.json: shard of {shard[0]:,} rows for an array of {shp[0]:,}: not an e2t layout")
    nbytes = math.prod(chunk) * itemsize
    if nbytes > MAX_CHUNK_BYTES:
        raise StoreError(where, f"zarr.json: a chunk of shape {list(chunk)} is {nbytes:,} bytes decoded (more than {MAX_CHUNK_BYTES:,})")
    check_record(doc, where, shape=shape, dtype=dtype, write_id=write_id)
    return {
        "shape": shp,
        "dtype": dt,
        "itemsize": itemsize,
        "shard": shard,
        "chunk": chunk,
        "codecs": [n for n, _ in inner],
        "index_codecs": None if index is None else [n for n, _ in index],
        "fill_value": doc.get("fill_value"),
        "doc": doc,
    }


def check_record(doc: dict, where: str, *, shape: tuple[int, ...] | None = None, dtype: str | None = None, write_id: str | None = None) -> None:
    """An array's parsed ``zarr.json`` (shape and data type already found well formed)
    against its session marker's record: the `shape` and `dtype` the marker records
    (`e2t.store.checks.expected_arrays`) and, with `write_id`, the session version its
    attributes must name (an array moved from another session or version is refused).
    Raises `StoreError` naming the array (`where`)."""
    shp, dt = tuple(doc.get("shape") or ()), doc.get("data_type")
    if shape is not None and tuple(shape) != shp:
        raise StoreError(where, f"shape {list(shp)} in zarr.json, but the manifest and marker say {list(shape)}")
    if dtype is not None and str(dtype) != dt:
        raise StoreError(where, f"data type {dt} in zarr.json, but the manifest and marker say {dtype}")
    if write_id is not None:
        attrs = doc.get("attributes")
        got = attrs.get("write_id") if isinstance(attrs, dict) else None
        if got != write_id:
            raise StoreError(where, f"the array belongs to another session or version (write id {got!r} in its zarr.json, the session's marker says {write_id!r})")
