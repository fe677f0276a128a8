"""Every error e2t raises for bad input or a run it cannot do, in one place: each names
the file (or store, session, array) and the problem. All but `NotRegular` (an OSError,
for the callers that handle OS errors) derive from `E2TError`."""

from __future__ import annotations

import errno
from pathlib import Path


class E2TError(Exception):
    """Base class of e2t's own errors."""


class SourceError(E2TError):
    """A source file (or metadata file) is unusable: names the file and the problem."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class ConvertError(E2TError):
    """A conversion cannot start (bad source, bad store, bad options)."""


class LoaderError(E2TError):
    """A store cannot be read as asked (the training loader, `e2t.loader.WindowDataset`,
    and its shard reader, `e2t.store.shards`): names session, array and chunk."""


class StoreChanged(LoaderError):
    """A file of the store was replaced since the session was checked."""

    def __init__(self, path: str):
        super().__init__(f"{path}: the store changed: this file was replaced since the dataset opened it (the session was converted again); open the dataset again")


class TrainError(E2TError):
    """Training or evaluation cannot run as asked (no torch, no windows, bad checkpoint)."""


class KeyMapError(TrainError):
    """e2t's network and emg2pose's do not correspond (`e2t.models.emg2pose_keys`): a
    network emg2pose does not have, or a checkpoint whose entries are not the
    network's; names the entries unknown, missing or of another shape."""


class StreamError(E2TError):
    """The streaming decoder cannot run as asked (a model that does not stream, a bad
    chunk, an LSL stream of the wrong shape): names which and why."""


class ModelError(E2TError):
    """The MyoHand model e2t builds from myo-sim is not the one it was checked against
    (other bits on this machine, or a myo-sim it cannot build the same everywhere):
    names the library versions and both digests."""


class RenderError(E2TError):
    """Rendering cannot be done: names what (the store, the session, the file, the GL
    backend) and why."""

    def __init__(self, where: str, problem: str) -> None:
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")


class StoreError(E2TError):
    """A store is missing, not an e2t store, or inconsistent: names the store and the problem."""

    def __init__(self, where: str, problem: str) -> None:
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")


class StoreLocked(StoreError):
    """Another process holds the store's lock: names it (pid, host, since when)."""


class MarkerDisagrees(StoreError):
    """A session's marker is not the version its manifest row describes. `problem` says
    how (the error of `Store.session`); `reason` says it in a few words, for a list of
    sessions left out (`Store.complete`, the loader's warning)."""

    def __init__(self, where: str, problem: str, reason: str) -> None:
        super().__init__(where, problem)
        self.reason = reason


class RemoteError(E2TError):
    """A remote read failed (after its retries), or its answer was refused."""


class UnreadableSource(SourceError):
    """The file could not be found, stat'ed, opened or read (an OS error: a dangling
    symbolic link, an unmounted disk, no permission), or is not a regular file (a FIFO,
    a device, a directory): as opposed to read and found bad. `e2t convert` keeps an
    earlier converted version of such a session as it was."""


class HandModelError(E2TError):
    """The emg2pose checkout or its hand-model file is missing or unusable."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class SimulateError(E2TError):
    """A simulation cannot run as asked: names the window, session or store, and the problem."""


class SchedulerError(E2TError):
    """The Dask scheduler cannot be reached or used."""


class BenchmarkError(E2TError):
    """The benchmark cannot run as asked."""


class PlotError(E2TError):
    """A picture cannot be made: names the store / session / file and the problem."""

    def __init__(self, where: str, problem: str) -> None:
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")


class NotRegular(OSError):
    """The path is not a regular file: `filename` names it and `strerror` says what it
    is."""


_OS_PROBLEMS = {
    errno.EROFS: "the file system is read-only",
    errno.ENOSPC: "no space left on the device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ELOOP: "a symbolic link where e2t follows none, or a loop of symbolic links",
    errno.ENOENT: "no such file or folder",
    errno.ENOTDIR: "a part of the path is not a folder",
    errno.EISDIR: "is a folder",
    errno.ENAMETOOLONG: "the name is too long",
}


def os_problem(e: OSError) -> str:
    """An OS error's problem in words (the ones a user meets named plainly)."""
    return _OS_PROBLEMS.get(e.errno) or e.strerror or str(e) or type(e).__name__
