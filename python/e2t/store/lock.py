"""The store's one writer lock: an OS lock (``flock``) on the store's lock file.

Only a process holding it deletes or writes anything in a store (`e2t convert` takes it
before it looks at the destination). The lock belongs to the open file, not to the
file's existence: it is never taken over by deleting the file, and the kernel releases
it when its holder exits or dies (SIGKILL included), so a stale lock cannot exist. The
file itself stays (it is e2t's, like the store's other files) and says who holds it:
pid, host, the process's start time and since when, written after the lock is taken
and read only by a process that failed to take it.

On object stores (s3://, gs://, memory://, ...) there is no such lock; see
`store_lock` for what is done there.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path

from e2t.errors import StoreError, StoreLocked, os_problem
from e2t.store.common import LOCK, utcnow
from e2t.store.location import Location


def process_start(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (Linux's /proc), or None: with
    the pid, it names one process (pids are reused)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _holder(fd: int) -> dict:
    try:
        raw = os.pread(fd, 4096, 0)
        holder = json.loads(raw.decode() or "{}")
    except (OSError, ValueError, UnicodeDecodeError):
        return {}
    return holder if isinstance(holder, dict) else {}


def _describe(holder: dict) -> str:
    if not holder:
        return "another e2t convert (it has not yet written who it is)"
    return (
        f"another e2t convert (pid {holder.get('pid')} on {holder.get('host')}, "
        f"started {holder.get('started', '?')}, holding it since {holder.get('since')})"
    )


def _lock_file(loc: Location, path: Path) -> int:
    """The lock file open and locked. The file is never deleted by e2t; if it was
    replaced between the open and the lock (by hand), the lock is taken again on the file
    the path names now, so that two holders always hold the same file."""
    for _ in range(8):
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0), 0o644)
        except OSError as e:
            raise StoreError(loc.url, f"cannot open the store's lock file {path}: {os_problem(e)}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise StoreLocked(loc.url, f"{_describe(holder)} is writing this store") from None
        except OSError as e:
            os.close(fd)
            raise StoreError(loc.url, f"cannot lock the store's lock file {path}: {os_problem(e)}") from None
        try:
            same = os.stat(path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino
        except OSError:
            same = False
        if same:
            return fd
        os.close(fd)
    raise StoreError(loc.url, f"the store's lock file {path} keeps being replaced; is something deleting it?")


@contextlib.contextmanager
def store_lock(loc: Location) -> Iterator[None]:
    """Hold the store's writer lock while the block runs, or raise at once:
    `StoreLocked` naming the holder if another process (or another `store_lock` in this
    one) holds it; `StoreError` naming the lock file and the problem if it cannot be
    made (a read-only or full destination, no permission).

    Stores on object storage have no OS lock and no conditional writes that e2t can use
    through fsspec: there the block runs without a lock, and running two converts into
    one such store at once is the caller's to avoid (docs/store.md, "What is
    guaranteed")."""
    if not loc.local and loc.protocol not in ("file", "local"):
        yield
        return
    path = Path(loc.root) / LOCK
    fd = _lock_file(loc, path)
    try:
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": process_start(os.getpid()), "since": utcnow()}
        with contextlib.suppress(OSError):  # who holds it is for others' messages only: a full disk does not stop the run
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(me).encode(), 0)
        try:
            yield
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # releases the lock
