"""A session's completeness marker (its group's e2t attributes), the root's
attributes, session names and the temporary files an interrupted run leaves."""

from __future__ import annotations

import gc
import json
import os
import re

import orjson

from e2t.store.common import LOCK, MANIFEST, SESSION_FORMAT, SESSIONS
from e2t.errors import StoreError
from e2t.store.location import Location


def _e2t_attrs(raw: bytes | None) -> dict | None:
    """The ``e2t`` attributes of a group's zarr.json, if it has them."""
    if raw is None:
        return None
    try:
        doc = orjson.loads(raw)  # 5-6x json's speed on these float-heavy documents
    except ValueError:  # orjson is strict JSON; zarr-python may write NaN or Infinity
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


def session_key(name: str) -> str:
    """The key of a session's group in the store (``sessions/<name>``)."""
    return f"{SESSIONS}/{name}"


TEMP_PREFIX = ".e2t-"
"""Names in ``sessions/`` that start with this are e2t's own temporary groups (a new
version being written, ``.e2t-new-<hex>``; an old one being replaced, ``.e2t-old-<hex>``).
`check_name` refuses every name starting with '.', so none can be a session's."""

_ZARR_PARTIAL = re.compile(r"^zarr\.[0-9a-f]+\.partial$")  # zarr LocalStore's temp file for a zarr.json
_BYTES_TMP = re.compile(r"^" + re.escape(MANIFEST) + r"\.tmp-[0-9a-f]+$")  # Location.write_bytes' temp file


def check_name(name: str) -> None:
    """Refuse a name that cannot be a session's: empty, with '/' or '\\' or a NUL,
    '.'/'..', starting with '.' (e2t's temporary groups) or '__', or a name zarr uses
    (``zarr.json`` and its temporary files)."""
    if (
        not isinstance(name, str)
        or not name
        or "/" in name
        or "\\" in name
        or "\0" in name
        or name.startswith("__")
        or name.startswith(".")
        or name == "zarr.json"
        or _ZARR_PARTIAL.match(name)
    ):
        raise StoreError(str(name), "not a usable session name (empty, has '/', or starts with '.' or '__', or is a name zarr uses)")


def parse_marker(raw: bytes | None) -> dict | None:
    """A session group's e2t attributes from its zarr.json, if it is complete."""
    e = _e2t_attrs(raw)
    if e is None or e.get("complete") is not True or e.get("format") != SESSION_FORMAT:
        return None
    return e


def read_markers(loc: Location, names: list[str], keep: tuple[str, ...] | None = None) -> dict[str, dict | None]:
    """The completeness markers of many sessions (None: absent or incomplete); with
    `keep`, only those keys of each (what a reader checks: the whole markers of 25,000
    sessions hold millions of objects). Parsed with the cyclic garbage collector paused:
    it would walk every object parsed so far again and again (measured: 2.2x the time
    over 25,000 markers)."""
    raw = loc.read_many([f"{session_key(n)}/zarr.json" for n in names])
    was = gc.isenabled()
    gc.disable()
    try:
        out = {}
        for n in names:
            m = parse_marker(raw.pop(f"{session_key(n)}/zarr.json", None))
            out[n] = m if m is None or keep is None else {k: m[k] for k in keep if k in m}
        return out
    finally:
        if was:
            gc.enable()


def is_temp_name(name: str, base: str = SESSIONS) -> bool:
    """Whether `name` in folder `base` (``""``: the root, or ``sessions``) is a
    temporary file or group, never a session: zarr LocalStore's
    ``zarr.<hex>.partial`` (it writes each ``zarr.json`` through one; a process
    killed at that moment leaves it), e2t's ``.e2t-new-<hex>``/``.e2t-old-<hex>``
    session groups (`TEMP_PREFIX`), and, at the root only, the manifest's
    ``manifest.parquet.tmp-<hex>`` (`Location.write_bytes`). Exact patterns: a session
    whose name merely contains ``.tmp-`` or ends in ``.partial`` is a session."""
    if _ZARR_PARTIAL.match(name):
        return True
    if base == SESSIONS:
        return name.startswith(TEMP_PREFIX)
    return bool(_BYTES_TMP.match(name))


def list_session_groups(loc: Location) -> list[str]:
    """The names of the session groups in ``sessions/``, temporary groups left out."""
    return [n for n in loc.list_dir(SESSIONS) if n != "zarr.json" and not n.startswith(".") and not is_temp_name(n)]


def remove_temp_files(loc: Location) -> list[str]:
    """Delete the temporary files an interrupted run left at the root and in
    ``sessions/`` (call only while holding the store's lock). Returns their keys.
    A ``.e2t-old-<hex>`` group (a replaced version, left by a kill between the two
    renames of a swap that could not be atomic) whose session has no group now is
    renamed back instead: the complete old version comes back. Temporary files inside
    a session group need no care: such a group has no completeness marker and is
    rewritten whole."""
    gone = []
    for base in ("", SESSIONS):
        for n in loc.list_dir(base):
            if not is_temp_name(n, base):
                continue
            key = f"{base}/{n}" if base else n
            if base == SESSIONS and n.startswith(TEMP_PREFIX + "old-") and (loc.local or loc.protocol in ("file", "local")):
                m = parse_marker(loc.read_bytes(f"{key}/zarr.json"))
                target = m.get("filename") if m else None
                if isinstance(target, str) and _usable(target) and not loc.exists(session_key(target)):
                    os.rename(loc.path(key), loc.path(session_key(target)))
                    continue
            loc.delete(key)
            gone.append(key)
    return gone


def _usable(name: str) -> bool:
    try:
        check_name(name)
    except StoreError:
        return False
    return True


_ROOT_ENTRIES = ("zarr.json", SESSIONS, MANIFEST, LOCK)


def foreign_entries(loc: Location, limit: int = 20) -> list[str]:
    """What in the store is not e2t's (at most `limit` keys): at the root, anything but
    ``zarr.json``, ``sessions``, the manifest, the lock file and e2t's temporary names;
    in ``sessions/``, anything but its ``zarr.json``, temporary names and session
    groups. A session group is e2t's if its ``zarr.json`` has e2t's session attributes
    (complete or not), or, having none (what a removal stopped half way leaves), holds
    only Zarr's own names (``zarr.json`` files and ``c/`` chunk folders). e2t deletes
    nothing in a store that holds anything else (`e2t convert --overwrite`)."""
    out: list[str] = []
    for n in loc.list_dir(""):
        if n not in _ROOT_ENTRIES and not is_temp_name(n, ""):
            out.append(n)
    for n in loc.list_dir(SESSIONS):
        if n == "zarr.json" or is_temp_name(n):
            continue
        key = f"{SESSIONS}/{n}"
        e = _e2t_attrs(loc.read_bytes(f"{key}/zarr.json"))
        if e is not None and e.get("format") == SESSION_FORMAT:
            continue
        if not loc.exists(f"{key}/zarr.json") and _only_zarr_names(loc, key):
            continue
        out.append(key)
        if len(out) >= limit:
            break
    return out[:limit]


def _only_zarr_names(loc: Location, key: str) -> bool:
    """Whether every file under `key` is a Zarr node's ``zarr.json`` or a chunk (under a
    ``c/`` folder), and there is at least one."""
    root = loc.path(key)
    if loc.fs is None:
        files = [os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs]
    else:
        files = [f.rstrip("/")[len(root.rstrip("/")) + 1 :] if f.startswith(root.rstrip("/")) else f for f in loc.fs.find(root)]
    return bool(files) and all(f.split("/")[-1] == "zarr.json" or "c" in f.split("/")[:-1] for f in files)


SPLIT_FIELDS = ("split", "generalization")
"""The marker's record of where a session belongs: readers take a session's split from
its marker (`split_of`), never from the manifest alone."""


def split_of(marker: dict) -> dict | None:
    """The marker's split fields ({"split": ..., "generalization": ...}), or None for a
    marker written before it recorded them."""
    row = marker.get("row")
    if not isinstance(row, dict) or "split" not in row:
        return None
    return {k: row.get(k) for k in SPLIT_FIELDS}


def split_disagreement(marker: dict, row: dict) -> str | None:
    """How a manifest row's split differs from its marker's, or None."""
    want = split_of(marker)
    if want is None:
        return None
    for k in SPLIT_FIELDS:
        a, b = row.get(k) or None, want.get(k) or None
        if a != b:
            return f"the manifest puts it in {k} {a!r}, its marker in {b!r}"
    return None


def set_marker_split(loc: Location, name: str, values: dict) -> bool:
    """Rewrite a complete marker's split fields (metadata.csv moved the session: the same
    converted version, another split), atomically. Returns whether it changed."""
    key = f"{session_key(name)}/zarr.json"
    raw = loc.read_bytes(key)
    doc = json.loads(raw) if raw is not None else None
    e = (doc or {}).get("attributes", {}).get("e2t") if isinstance(doc, dict) else None
    if not isinstance(e, dict) or not isinstance(e.get("row"), dict) or e.get("complete") is not True:
        return False
    new = {k: values.get(k) for k in SPLIT_FIELDS}
    if {k: e["row"].get(k) for k in SPLIT_FIELDS} == new:
        return False
    e["row"].update(new)
    loc.write_bytes(key, json.dumps(doc).encode())
    return True
