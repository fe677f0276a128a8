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
            status       (n,)    uint8     codes into attributes["codes"] (e2t.tendon.params.QP_STATUS)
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

from e2t.store.common import (
    FORMAT,
    SESSION_FORMAT,
    SESSIONS,
    MANIFEST,
    LOCK,
    EMG_NAMES,
    SOURCE_ARRAYS,
    TENDON_ARRAYS,
    warnings_off,
    utcnow,
    e2t_version,
    jsonable,
    params_hash,
    file_sha256,
    array_sha256,
)
from e2t.store.arraymeta import (
    CODECS,
    DTYPES,
    MAX_CHUNK_BYTES,
    MAX_CHUNKS_PER_SHARD,
    MAX_ROWS,
    check_array_meta,
    check_record,
)
from e2t.store.location import (
    is_url,
    Location,
    location,
)
from e2t.store.lock import store_lock
from e2t.errors import MarkerDisagrees, StoreError, StoreLocked
from e2t.store.layout import (
    CHUNK_SAMPLES,
    CHUNK_CRC32C,
    CHUNK_FRAMES,
    BLOSC_LEVEL,
    BLOSC_BLOCK,
    LONG,
    LONG_ARRAYS,
    LAYOUTS,
    DEFAULT_LAYOUT,
    FAST_CODEC,
    FAST_BLOCK,
    FAST_ARRAYS,
    time_layout,
    regular_time,
    array_spec,
    ARRAY_ATTRS,
)
from e2t.store.payload import (
    DEFAULT_KEEP_BITS,
    round_mantissa,
    SessionPayload,
)
from e2t.store.markers import (
    TEMP_PREFIX,
    read_root_attrs,
    session_key,
    check_name,
    parse_marker,
    read_markers,
    is_temp_name,
    foreign_entries,
    SPLIT_FIELDS,
    split_of,
    split_disagreement,
    set_marker_split,
    list_session_groups,
    remove_temp_files,
)
from e2t.store.manifest import (
    STATUSES,
    FIDELITY_COLUMNS,
    MEASUREMENT_COLUMNS,
    BASE_COLUMNS,
    PARAM_PREFIX,
    runs_of,
    empty_manifest,
    manifest_frame,
    merge_manifest,
    write_manifest,
    read_manifest,
    manifest_row,
    measurement_columns,
)
from e2t.store.write import (
    create_root,
    invalidate_session,
    write_session,
    write_arrays,
)
from e2t.store.checks import (
    FRAME_ARRAYS,
    SAMPLE_ARRAYS,
    array_write_id,
    check_lengths,
    check_marker,
    check_array_meta_digests,
    check_session_arrays,
    expected_arrays,
)
from e2t.store.read import (
    TendonArrays,
    StoredSession,
    Store,
    open_store,
)

__all__ = [
    "CODECS",
    "DTYPES",
    "MAX_CHUNK_BYTES",
    "MAX_CHUNKS_PER_SHARD",
    "MAX_ROWS",
    "check_array_meta",
    "check_record",
    "TEMP_PREFIX",
    "FRAME_ARRAYS",
    "SAMPLE_ARRAYS",
    "MarkerDisagrees",
    "array_write_id",
    "check_lengths",
    "check_marker",
    "check_array_meta_digests",
    "foreign_entries",
    "SPLIT_FIELDS",
    "split_of",
    "split_disagreement",
    "set_marker_split",
    "check_session_arrays",
    "expected_arrays",
    "FORMAT",
    "SESSION_FORMAT",
    "SESSIONS",
    "MANIFEST",
    "LOCK",
    "StoreLocked",
    "store_lock",
    "EMG_NAMES",
    "SOURCE_ARRAYS",
    "TENDON_ARRAYS",
    "StoreError",
    "warnings_off",
    "utcnow",
    "e2t_version",
    "jsonable",
    "params_hash",
    "file_sha256",
    "array_sha256",
    "is_url",
    "Location",
    "location",
    "CHUNK_SAMPLES",
    "CHUNK_CRC32C",
    "CHUNK_FRAMES",
    "BLOSC_LEVEL",
    "BLOSC_BLOCK",
    "LONG",
    "LONG_ARRAYS",
    "LAYOUTS",
    "DEFAULT_LAYOUT",
    "FAST_CODEC",
    "FAST_BLOCK",
    "FAST_ARRAYS",
    "time_layout",
    "regular_time",
    "array_spec",
    "ARRAY_ATTRS",
    "DEFAULT_KEEP_BITS",
    "round_mantissa",
    "SessionPayload",
    "read_root_attrs",
    "session_key",
    "check_name",
    "parse_marker",
    "read_markers",
    "is_temp_name",
    "list_session_groups",
    "remove_temp_files",
    "STATUSES",
    "FIDELITY_COLUMNS",
    "MEASUREMENT_COLUMNS",
    "BASE_COLUMNS",
    "PARAM_PREFIX",
    "runs_of",
    "empty_manifest",
    "manifest_frame",
    "merge_manifest",
    "write_manifest",
    "read_manifest",
    "manifest_row",
    "measurement_columns",
    "create_root",
    "invalidate_session",
    "write_session",
    "write_arrays",
    "TendonArrays",
    "StoredSession",
    "Store",
    "open_store",
]
