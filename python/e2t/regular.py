"""Regular files only: the one place e2t opens a local file it reads (checkpoints,
stage files, lists) after checking its type, so that a FIFO, a device or a folder put
where a file belongs is an error naming it, never a read that blocks forever.

`open_regular` opens without blocking (``O_NONBLOCK``: opening a FIFO for reading
would wait for a writer) and checks the type on the open descriptor, so a file swapped
for a FIFO between a check and the open is caught too. Source session files go through
`e2t.source.emg2pose.source_stat` and its non-blocking open, which report `UnreadableSource`.
"""

from __future__ import annotations

import os
import stat
from typing import BinaryIO

_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


class NotRegular(OSError):
    """The path is not a regular file (or cannot be opened): `filename` names it and
    `strerror` says what it is."""


def kind(mode: int) -> str:
    return next((k for f, k in _KINDS if f(mode)), "not a regular file")


def open_regular(path: str | os.PathLike) -> BinaryIO:
    """`path` opened for reading in binary, if it is a regular file (symbolic links
    followed). Raises `NotRegular` (an OSError naming the path) otherwise."""
    p = os.fspath(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise NotRegular(e.errno, e.strerror, p) from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise NotRegular(0, f"{kind(mode)}, not a regular file", p)
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
