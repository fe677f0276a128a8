"""Writing: a new store's root, and one session's group.

A session is written whole under a temporary name (``sessions/.e2t-new-<hex>``: it
starts with '.', which `check_name` refuses for sessions, so it can never be a
session's name), its marker last; only then does it take the session's place:

- local stores (a folder, or ``file://``): one ``renameat2(RENAME_EXCHANGE)`` swaps the
  two directories atomically (Linux); where that is not available, two renames (old
  version to ``.e2t-old-<hex>``, new one into place; the next run's
  `remove_temp_files` puts a stranded old version back). A reader sees the old complete
  version or the new complete one, never a mix, never none (with the exchange).
- other fsspec stores (object stores, ``memory://``): there is no atomic directory
  rename. The old version's marker is removed first, then its files; the new version's
  files are moved in, its marker last. From the start of the swap to its end the
  session reads as incomplete (refused, never mixed); a kill in between leaves it
  incomplete, and the next run converts it again.

A failure before the swap (full disk, a kill, any error) leaves the old version as it
was and only the temporary group, which is removed (or, after a kill, by the next run).
"""

from __future__ import annotations

import contextlib
import hashlib
import ctypes
import os
import shutil
import uuid

import numpy as np

from e2t.errors import StoreError
from e2t.store.common import FORMAT, MANIFEST, SESSION_FORMAT, SESSIONS, warnings_off, e2t_version, utcnow
from e2t.store.layout import ARRAY_ATTRS, array_spec
from e2t.store.location import Location
from e2t.store.manifest import empty_manifest, write_manifest
from e2t.store.markers import TEMP_PREFIX, check_name, session_key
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
    """Write one session: a group created under a temporary name with ``complete:
    false``, every array written, then the attributes with ``complete: true``; then it
    replaces the session's group (see the module's docstring). The old version is
    untouched until the new one is complete. Returns the final attributes."""
    name = payload.name
    check_name(name)
    tmp = f"{TEMP_PREFIX}new-{uuid.uuid4().hex}"
    try:
        with warnings_off():
            sessions = loc.group(SESSIONS, mode="a")
            g = sessions.create_group(tmp, attributes={"e2t": {"format": SESSION_FORMAT, "complete": False, "filename": name, "started_at": utcnow()}})
            g.create_group("tendon", attributes={"e2t": payload.tendon_attrs})
            write_arrays(loc, session_key(tmp), payload)
            payload.attrs["array_meta_sha256"] = _array_meta_digests(loc, session_key(tmp), payload)
            stored = loc.size_bytes(session_key(tmp))
            payload.attrs["stored_bytes"] = stored
            if isinstance(payload.attrs.get("row"), dict):
                payload.attrs["row"]["stored_bytes"] = stored
            # last: the marker (zarr.json rewritten whole; LocalStore writes it atomically)
            g.attrs.put({"e2t": payload.attrs})
        _swap_in(loc, tmp, name)
    except BaseException:
        with contextlib.suppress(Exception):
            loc.delete(session_key(tmp))
        raise
    return payload.attrs


def _array_meta_digests(loc: Location, base: str, payload: SessionPayload) -> dict[str, str]:
    """SHA-256 of each array's ``zarr.json`` as written: the marker records them, and
    readers refuse an array whose document is not the one written (another data type,
    shape, codec chain or order, or an array moved in from another session)."""
    raw = loc.read_many([f"{base}/{p}/zarr.json" for p in payload.arrays])
    out = {}
    for p in payload.arrays:
        b = raw.get(f"{base}/{p}/zarr.json")
        if b is None:
            raise StoreError(loc.url, f"{base}/{p}: zarr.json was not written")
        out[p] = hashlib.sha256(b).hexdigest()
    return out


def _local_root(loc: Location) -> bool:
    """Whether the store's keys are plain paths of this machine's filesystem."""
    return loc.local or loc.protocol in ("file", "local")


_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100


def _rename_exchange(a: str, b: str) -> bool:
    """Swap two existing paths atomically (Linux renameat2 RENAME_EXCHANGE); False
    where the C library or the filesystem cannot (the caller falls back)."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0


def _swap_in(loc: Location, tmp: str, name: str) -> None:
    """The complete group at ``sessions/<tmp>`` takes the place of session `name`."""
    new_key, key = session_key(tmp), session_key(name)
    new, dst = loc.path(new_key), loc.path(key)
    if _local_root(loc):
        if not os.path.lexists(dst):
            os.rename(new, dst)
            return
        if _rename_exchange(new, dst):  # `new` now holds the old version
            shutil.rmtree(new, ignore_errors=True)
            return
        old = loc.path(session_key(f"{TEMP_PREFIX}old-{uuid.uuid4().hex}"))
        os.rename(dst, old)  # kept complete: remove_temp_files puts it back if the next rename never happens
        os.rename(new, dst)
        shutil.rmtree(old, ignore_errors=True)
        return
    fs = loc.fs
    invalidate_session(loc, name)
    marker = f"{new}/zarr.json"
    for f in sorted(fs.find(new)):
        f = "/" + f.lstrip("/") if new.startswith("/") else f
        if f != marker:
            fs.mv(f, dst + f[len(new) :])
    fs.mv(marker, f"{dst}/zarr.json")
    loc.delete(new_key)


def write_arrays(loc: Location, base: str, payload: SessionPayload) -> None:
    """Create and fill a session's arrays concurrently (one event-loop round trip:
    zarr's per-call overhead is milliseconds, which tiny sessions would feel)."""
    import asyncio

    from numcodecs import blosc
    from zarr.api.asynchronous import create_array
    from zarr.core.sync import sync

    # Blosc on one thread per call: its multi-threaded compression writes the blocks in
    # the order its threads finish them, so the stored bytes (and `stored_bytes`) would
    # differ from run to run and between the driver and the workers. A module setting
    # of numcodecs (the context API: thread-safe); decoding is unaffected.
    blosc.use_threads = False

    async def one(path: str, x: np.ndarray) -> None:
        a = await create_array(
            loc.zstore,
            name=f"{base}/{path}",
            shape=x.shape,
            dtype=x.dtype,
            attributes={**ARRAY_ATTRS[path](payload), "write_id": payload.attrs["write_id"]},  # the version it belongs to (readers check it against the marker)
            config={"write_empty_chunks": True},
            overwrite=False,
            **array_spec(path, x, payload.layout),
        )
        if x.size:
            await a.setitem(Ellipsis, x)

    async def all_() -> None:
        await asyncio.gather(*(one(p, x) for p, x in payload.arrays.items()))

    sync(all_())
