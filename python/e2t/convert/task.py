"""One session's conversion, as a worker runs it: read the source file, compute the
tendon outputs, write the session's group (or hand it back to the driver to write).

A bad session never raises out of `run_task`: it comes back ``failed`` with a message
naming its file. A fault of the destination (full, read-only) comes back
``destination``: not the session's fault, so the driver stops the run and leaves the
sessions pending. Used by the local worker pool (`e2t.convert.pool`), the Dask pool
(`e2t.convert.dask`) and the driver itself when converting in-process (`e2t.convert.driver`).
"""

from __future__ import annotations

import errno
import importlib
import time
import traceback
from pathlib import Path
from typing import Any, Callable

from threadpoolctl import threadpool_limits  # a dependency: imported here, a missing one fails at once

import e2t.store as st
from e2t.convert.payload import session_payload
from e2t.errors import E2TError, SourceError

DEFAULT_COMPUTE = "e2t.tendon.loop:compute_tendons"


def split_params(params: dict) -> tuple[str, dict, int]:
    tendon = {k: v for k, v in params.items() if k not in ("keep_bits", "preset", "layout", "joint_map")}
    return params["preset"], tendon, int(params["keep_bits"])


def load_compute(ref: str) -> Callable:
    mod, _, fn = ref.partition(":")
    return getattr(importlib.import_module(mod), fn)


def _error_message(path: str, e: BaseException) -> str:
    """A one-line error naming the file; for unexpected exceptions, where it came from."""
    if isinstance(e, SourceError):
        return str(e)
    if isinstance(e, E2TError):
        return f"{path}: {e}"
    tb = traceback.extract_tb(e.__traceback__)
    where = ""
    if tb:
        fr = tb[-1]
        where = f" (at {Path(fr.filename).name}:{fr.lineno} in {fr.name})"
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{path}: {type(e).__name__}: {msg}{where}"


DESTINATION_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG})
"""Errors of writing that are the destination's fault, not the session's: a full disk,
an exhausted quota, a read-only or forbidden destination, a file too large for it."""


def destination_error(e: BaseException) -> OSError | None:
    """The OSError of the destination that `e` is or was caused by (through exception
    chains and groups), or None."""
    seen: set[int] = set()
    todo = [e]
    while todo:
        x = todo.pop()
        if x is None or id(x) in seen:
            continue
        seen.add(id(x))
        if isinstance(x, OSError) and x.errno in DESTINATION_ERRNOS:
            return x
        todo += [x.__cause__, x.__context__, *getattr(x, "exceptions", ())]
    return None


def destination_message(loc: st.Location, e: OSError) -> str:
    """A destination's OS error in words, with what to do (the run stopped; the rest is pending)."""
    what = {errno.ENOSPC: "is full", errno.EDQUOT: "is over its quota", errno.EROFS: "is read-only", errno.EFBIG: "cannot hold a file this large"}.get(e.errno, "cannot be written")
    return f"the destination {loc.url} {what} ({e.strerror or e}): the run stopped; the sessions not converted are pending; free space (or fix the permissions) and run the same command again"


def write_payload(loc: st.Location, payload) -> str | None:
    """Write a session's group (`e2t.store.write_session`). On any error what was written
    is removed and the session's previous version is left as it was; a fault of the destination (`destination_error`) is returned as its
    message (the session is not at fault), any other error is raised."""
    try:
        st.write_session(loc, payload)  # a failure leaves the old version as it was (and removes its own temporary group)
    except Exception as e:
        dest = destination_error(e)
        if dest is None:
            raise
        return destination_message(loc, dest)
    return None


def one_thread():
    """A context in which BLAS and OpenMP thread pools (OpenBLAS, MKL, BLIS, OpenMP) use
    one thread (threadpoolctl). Every conversion runs in it, whoever runs it (in-process,
    the local pool, a Dask worker), so no result can depend on the caller's thread
    settings. (e2t's conversion makes no BLAS call today, docs/distributed.md, "The same
    bits everywhere"; this keeps one added later from making the store depend on them.
    e2t's Rust core starts no threads; MuJoCo's mj_step is single-threaded.)"""
    return threadpool_limits(limits=1)


def run_task(task: dict, compute: Callable | None = None, loc: st.Location | None = None) -> dict:
    """Convert one session (in a worker, or inline), single-threaded (`one_thread`).
    Never raises for a bad session: returns ``{"status": "ok" | "failed" | "unchanged", ...}``."""
    with one_thread():
        return _run_task(task, compute, loc)


def _run_task(task: dict, compute: Callable | None, loc: st.Location | None) -> dict:
    from e2t.source.emg2pose import read_session
    from e2t.source.files import source_checksum, source_stat
    from e2t.errors import UnreadableSource

    t0 = time.perf_counter()
    name, path = task["filename"], task["path"]
    meta_row = task["row"]
    params, phash = task["params"], task["params_hash"]
    write_here = task["write_in_worker"]
    if loc is None and write_here:
        loc = st.location(*task["store"])
    source: dict[str, Any] = {"path": path}
    try:
        stat = source_stat(path)  # a regular file (a FIFO or device is refused unopened), or UnreadableSource
        source.update(size=int(stat.st_size), mtime_ns=int(stat.st_mtime_ns))
        allow_external = bool(task.get("allow_external"))
        source["sha256"], external = source_checksum(path, allow_external=allow_external)
        if external:  # the checksum covers their bytes too; the driver never trusts the stat alone for these
            source["external"] = external
        if task.get("verify_sha256") and task["verify_sha256"] == source["sha256"]:
            return {"filename": name, "status": "unchanged", "source": source, "seconds": time.perf_counter() - t0, "frames": 0}
        session = read_session(path, row=meta_row, allow_external=allow_external)
        preset, tendon_params, keep_bits = split_params(params)
        if "joint_map" in params:
            from e2t.hand.myohand import JointMap

            tendon_params["joint_map"] = JointMap.from_record(params["joint_map"])
        fn = compute or load_compute(task.get("compute") or DEFAULT_COMPUTE)
        result = fn(session, preset, **tendon_params)
        payload = session_payload(session, result, row=meta_row, source=source, params=params, phash=phash, keep_bits=keep_bits, layout=params.get("layout", st.DEFAULT_LAYOUT))
        row = st.manifest_row(meta_row, status="ok", source=source, params=params, phash=phash, payload=payload)
        row["convert_seconds"] = time.perf_counter() - t0
        payload.attrs["row"] = st.jsonable(row)
        frames = int(payload.attrs["frames"])
        if write_here:
            fault = write_payload(loc, payload)
            if fault is not None:
                return {"filename": name, "status": "destination", "error": fault, "frames": 0, "seconds": time.perf_counter() - t0}
            row["stored_bytes"] = payload.attrs.get("stored_bytes")
            return {"filename": name, "status": "ok", "row": row, "frames": frames, "seconds": time.perf_counter() - t0}
        return {"filename": name, "status": "ok", "row": row, "frames": frames, "payload": payload, "seconds": time.perf_counter() - t0}
    except Exception as e:  # a bad session must not stop the others
        msg = _error_message(path, e)
        if isinstance(e, UnreadableSource):  # not read at all: an earlier converted version stays as it was
            return {"filename": name, "status": "unreadable", "error": msg, "frames": 0, "seconds": time.perf_counter() - t0}
        # nothing is removed here: a new version is swapped in only when complete, so the
        # old one is intact, and the driver decides (it keeps a converted version)
        row = st.manifest_row(meta_row, status="failed", error=msg, source=source, params=params, phash=phash)
        return {"filename": name, "status": "failed", "row": row, "error": msg, "frames": 0, "seconds": time.perf_counter() - t0}
