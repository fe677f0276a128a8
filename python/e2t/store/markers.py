"""A session's completeness marker (its group's e2t attributes), the root's
attributes, session names and the temporary files an interrupted run leaves."""

from __future__ import annotations

import json

from e2t.store.common import SESSION_FORMAT, SESSIONS, StoreError
from e2t.store.location import Location


def _e2t_attrs(raw: bytes | None) -> dict | None:
    """The ``e2t`` attributes of a group's zarr.json, if it has them."""
    if raw is None:
        return None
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
    return f"{SESSIONS}/{name}"


def check_name(name: str) -> None:
    if not name or "/" in name or name in (".", "..") or name.startswith("__") or name.startswith("."):
        raise StoreError(name, "not a usable session name (empty, has '/', or starts with '.' or '__')")


def parse_marker(raw: bytes | None) -> dict | None:
    """A session group's e2t attributes from its zarr.json, if it is complete."""
    e = _e2t_attrs(raw)
    if e is None or e.get("complete") is not True or e.get("format") != SESSION_FORMAT:
        return None
    return e


def read_markers(loc: Location, names: list[str]) -> dict[str, dict | None]:
    """The completeness markers of many sessions (None: absent or incomplete)."""
    raw = loc.read_many([f"{session_key(n)}/zarr.json" for n in names])
    return {n: parse_marker(raw[f"{session_key(n)}/zarr.json"]) for n in names}


def is_temp_name(name: str) -> bool:
    """A temporary file of zarr's LocalStore (``zarr.<hex>.partial``): it writes
    ``zarr.json`` through one, and creating a group writes one for each parent group
    (dropped when the parent exists). A process killed at that moment leaves it. Also
    e2t's own ``<name>.tmp-<hex>`` of :meth:`Location.write_bytes` (the manifest)."""
    return name.endswith(".partial") or ".tmp-" in name


def list_session_groups(loc: Location) -> list[str]:
    return [n for n in loc.list_dir(SESSIONS) if n != "zarr.json" and not n.startswith(".") and not is_temp_name(n)]


def remove_temp_files(loc: Location) -> list[str]:
    """Delete the temporary files an interrupted run left at the root and in
    ``sessions/`` (call only while holding the store's lock). Returns their keys.
    Temporary files inside a session group need no care: such a group has no
    completeness marker and is rewritten whole."""
    gone = []
    for base in ("", SESSIONS):
        for n in loc.list_dir(base):
            if is_temp_name(n):
                key = f"{base}/{n}" if base else n
                loc.delete(key)
                gone.append(key)
    return gone
