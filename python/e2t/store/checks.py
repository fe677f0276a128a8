"""The session checks every reader makes before it trusts a session: its complete marker
against its manifest row (`check_lengths`, `check_marker`), the marker's record of each
array (`expected_arrays`), and each array's ``zarr.json`` against that record
(`e2t.store.arraymeta.check_record`) and against the SHA-256 the marker recorded
(`check_array_meta_digests`). One set, for `Store.session`, `Store.complete`, the
training loader (`e2t.store.shard_reader.ShardReader`, `e2t.loader.WindowDataset`) and
`e2t validate`."""

from __future__ import annotations

import hashlib

from e2t.store.arraymeta import check_array_meta
from e2t.errors import MarkerDisagrees, StoreError
from e2t.store.location import Location
from e2t.store.markers import session_key, split_disagreement

SAMPLE_ARRAYS = ("emg", "joint_angles", "ik_valid", "time")
FRAME_ARRAYS = ("tendon/ctrl", "tendon/act", "tendon/joint_angles", "tendon/status", "tendon/valid", "tendon/time", "tendon/tracking_error")


def check_lengths(row: dict, marker: dict) -> None:
    """The manifest row's ``samples`` (2 kHz arrays) and ``frames`` (500 Hz tendon
    arrays) against the marker's: the manifest is an index, the marker the record.
    Raises `MarkerDisagrees`."""
    for what in ("samples", "frames"):
        if row.get(what) is not None and marker.get(what) is not None and int(row[what]) != int(marker[what]):
            raise MarkerDisagrees(
                f"sessions/{row.get('filename')}",
                f"the manifest says {row[what]} {what}, the session's marker {marker[what]}: the manifest does not describe this group",
                f"the manifest says {row.get('samples')} samples and {row.get('frames')} frames, its marker {marker.get('samples')} and {marker.get('frames')}",
            )


def check_marker(url: str, name: str, row: dict, marker: dict) -> None:
    """A complete session marker against its manifest row: source checksum, parameter
    hash and ``write_id`` (one per written version; stores written before it have none
    in either), and the split. Raises `MarkerDisagrees` (a StoreError)."""
    if marker.get("write_id") != row.get("write_id"):
        raise MarkerDisagrees(
            url,
            f"session {name!r}: the store changed since it was opened (its group is version {marker.get('write_id')}, the manifest read describes {row.get('write_id')}); open the store again",
            "its group was written by another convert than the manifest's: a convert running?",
        )
    if marker.get("params_hash") != row.get("params_hash") or (marker.get("source") or {}).get("sha256") != row.get("source_sha256"):
        raise MarkerDisagrees(url, f"session {name!r}: its group does not match the manifest (source checksum or parameters differ)", "its group does not match the manifest's source checksum or parameters")
    why = split_disagreement(marker, row)
    if why is not None:
        raise MarkerDisagrees(url, f"session {name!r}: {why}: the manifest does not describe this group", why)


def expected_arrays(row: dict, marker: dict) -> dict[str, tuple[tuple[int, ...], str]]:
    """The shape and data type each array of a session must have: the marker's record.
    The manifest is an index: its ``samples`` (2 kHz arrays) and ``frames`` (500 Hz
    tendon arrays) must agree with the marker's (`check_lengths`), or the session is
    refused (StoreError)."""
    arrays = marker.get("arrays")
    where = f"sessions/{row.get('filename')}"
    if not isinstance(arrays, dict):
        raise StoreError(where, "the marker has no array list")
    check_lengths(row, marker)
    samples, frames = marker.get("samples", row.get("samples")), marker.get("frames", row.get("frames"))
    out = {}
    for path, spec in arrays.items():
        try:
            shape = tuple(int(x) for x in spec["shape"])
            dt = str(spec["dtype"])
        except (KeyError, TypeError, ValueError):
            raise StoreError(f"{where}/{path}", "the marker's record of this array has no usable shape and dtype") from None
        n = samples if path in SAMPLE_ARRAYS else frames if path in FRAME_ARRAYS else None
        if n is not None and shape and int(n) != shape[0]:
            raise StoreError(f"{where}/{path}", f"the marker records {shape[0]} rows, but {n} {'samples' if path in SAMPLE_ARRAYS else 'frames'}: a damaged marker")
        out[path] = (shape, dt)
    return out


def array_write_id(marker: dict) -> str | None:
    """The ``write_id`` every array of the session must carry (None: the marker says its
    arrays carry none, a store written before they did)."""
    return marker.get("write_id") if marker.get("array_identity") == "write_id" else None


def check_session_arrays(loc: Location, name: str, row: dict, marker: dict) -> dict[str, dict]:
    """Every array of a session: its zarr.json checked (`check_array_meta`) against the
    marker's shapes and dtypes with the manifest's ``samples``/``frames`` as first
    dimension. One concurrent read of the small zarr.json files. Returns
    `check_array_meta`'s result per array path. Raises StoreError naming the array."""
    want = expected_arrays(row, marker)
    for k in ("emg", "joint_angles", "ik_valid", "tendon/ctrl", "tendon/valid"):
        if k not in want:
            raise StoreError(f"{loc.url}/{session_key(name)}", f"the marker lists no {k!r} array")
    keys = {p: f"{session_key(name)}/{p}/zarr.json" for p in want}
    raw = loc.read_many(list(keys.values()))
    wid = array_write_id(marker)
    out = {p: check_array_meta(raw.get(k), f"{loc.url}/{session_key(name)}/{p}", shape=want[p][0], dtype=want[p][1], write_id=wid) for p, k in keys.items()}
    check_array_meta_digests(f"{loc.url}/{session_key(name)}", marker, {p: raw.get(k) for p, k in keys.items()})
    return out


def check_array_meta_digests(where: str, marker: dict, docs: dict[str, bytes | None]) -> None:
    """Each array's ``zarr.json`` bytes against the SHA-256 the marker recorded when it
    was written (`array_meta_sha256`; stores written before it have none): any change
    to an array's document (data type, shape, codecs, order, attributes) or an array
    moved in from another session is refused. Raises StoreError naming the array."""
    want = marker.get("array_meta_sha256")
    if want is None:
        return
    if not isinstance(want, dict):
        raise StoreError(where, "the marker's array_meta_sha256 is not a table")
    for p, raw in docs.items():
        if raw is None or want.get(p) != hashlib.sha256(raw).hexdigest():
            raise StoreError(f"{where}/{p}", "zarr.json is not the document written with this session (the marker records another SHA-256): the array was changed or replaced since it was converted")
