"""Regular files only: the one place e2t opens a local file it reads (checkpoints,
stage files, lists) after checking its type, so that a FIFO, a device or a folder put
where a file belongs is an error naming it, never a read that blocks forever.

`open_regular` opens without blocking (``O_NONBLOCK``: opening a FIFO for reading
would wait for a writer) and checks the type on the open descriptor, so a file swapped
for a FIFO between a check and the open is caught too. Source session files go through
`e2t.source.files.source_stat` and its non-blocking open, which report `UnreadableSource`.
"""

from __future__ import annotations

import os
import stat
from typing import BinaryIO
from e2t.errors import NotRegular

_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


def kind(mode: int) -> str:
    return next((k for f, k in _KINDS if f(mode)), "not a regular file")


def open_regular(path: str | os.PathLike) -> BinaryIO:
    """`path` opened for reading in binary, if it is a regular file (symbolic links
    followed). Raises `NotRegular` (an OSError naming the path) if it is something
    else, and the OS's own error (FileNotFoundError, PermissionError, ...) if it cannot
    be opened."""
    p = os.fspath(path)
    fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise NotRegular(0, f"{kind(mode)}, not a regular file", p)
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def is_local(fs) -> bool:
    """Whether an fsspec filesystem (or None: plain paths) is this machine's own."""
    if fs is None:
        return True
    proto = getattr(fs, "protocol", None)
    protos = proto if isinstance(proto, (tuple, list)) else (proto,)
    return any(p in ("file", "local") for p in protos)


def cat(fs, path: str, start: int | None = None, end: int | None = None) -> bytes:
    """The bytes of `path` (``start..end`` if given), through `fs` (fsspec) or the local
    file system: local files through `open_regular`, so that a FIFO or a device in a
    store is `NotRegular`, not a read that never returns. A missing file raises
    FileNotFoundError, as fsspec's ``cat_file`` does."""
    if not is_local(fs):
        return fs.cat_file(path, start=start, end=end)
    p = path.split("://", 1)[1] if "://" in path else path
    with open_regular(p) as f:
        if start is None and end is None:
            return f.read()
        size = os.fstat(f.fileno()).st_size
        a = 0 if start is None else (start if start >= 0 else max(0, size + start))
        b = size if end is None else (end if end >= 0 else size + end)
        f.seek(a)
        return f.read(max(0, b - a))
