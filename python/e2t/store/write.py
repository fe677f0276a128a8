"""Writing: a new store's root, and one session's group (marker last)."""

from __future__ import annotations

import numpy as np

from e2t.store.common import FORMAT, MANIFEST, SESSION_FORMAT, SESSIONS, _warnings_off, e2t_version, utcnow
from e2t.store.layout import _ARRAY_ATTRS, _array_spec
from e2t.store.location import Location
from e2t.store.manifest import empty_manifest, write_manifest
from e2t.store.markers import check_name, session_key
from e2t.store.payload import SessionPayload


def create_root(loc: Location) -> dict:
    """Create an empty e2t store (root group, sessions group, empty manifest)."""
    attrs = {
        "format": FORMAT,
        "created_at": utcnow(),
        "created_by": f"e2t {e2t_version()}",
        "layout": "sessions/<filename>/{emg,joint_angles,ik_valid,time?,tendon/{ctrl,act,joint_angles,status,valid,time?}}",
        "manifest": MANIFEST,
        "description": "emg2tendon: emg2pose sEMG and joint angles with MyoHand muscle controls (see docs/store.md)",
    }
    root = loc.group("", mode="a")
    root.attrs.update({"e2t": attrs})
    root.require_group(SESSIONS)
    write_manifest(loc, empty_manifest())
    return attrs


def invalidate_session(loc: Location, name: str) -> None:
    """Remove a session group, its marker first: a kill at any point of the removal
    leaves no group that looks complete."""
    key = session_key(name)
    loc.delete(f"{key}/zarr.json")
    loc.delete(key)


def write_session(loc: Location, payload: SessionPayload) -> dict:
    """Write one session: old group removed (marker first), group created with
    ``complete: false``, every array written, then the attributes with ``complete:
    true`` last. Returns the final attributes."""
    name = payload.name
    check_name(name)
    invalidate_session(loc, name)
    with _warnings_off():
        sessions = loc.group(SESSIONS, mode="a")
        g = sessions.create_group(name, attributes={"e2t": {"format": SESSION_FORMAT, "complete": False, "filename": name, "started_at": utcnow()}})
        g.create_group("tendon", attributes={"e2t": payload.tendon_attrs})
        _write_arrays(loc, session_key(name), payload)
        stored = loc.size_bytes(session_key(name))
        payload.attrs["stored_bytes"] = stored
        if isinstance(payload.attrs.get("row"), dict):
            payload.attrs["row"]["stored_bytes"] = stored
        # last: the marker (zarr.json rewritten whole; LocalStore writes it atomically)
        g.attrs.put({"e2t": payload.attrs})
    return payload.attrs


def _write_arrays(loc: Location, base: str, payload: SessionPayload) -> None:
    """Create and fill a session's arrays concurrently (one event-loop round trip:
    zarr's per-call overhead is milliseconds, which tiny sessions would feel)."""
    import asyncio

    from zarr.api.asynchronous import create_array
    from zarr.core.sync import sync

    async def one(path: str, x: np.ndarray) -> None:
        a = await create_array(
            loc.zstore,
            name=f"{base}/{path}",
            shape=x.shape,
            dtype=x.dtype,
            attributes=_ARRAY_ATTRS[path](payload),
            config={"write_empty_chunks": True},
            overwrite=False,
            **_array_spec(path, x, payload.layout),
        )
        if x.size:
            await a.setitem(Ellipsis, x)

    async def all_() -> None:
        await asyncio.gather(*(one(p, x) for p, x in payload.arrays.items()))

    sync(all_())
