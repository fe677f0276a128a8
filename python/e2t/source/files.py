"""A session file as bytes: what it is (a regular file, found by `source_stat`), the
files beyond it that reading it would use (HDF5 external links, external raw storage,
virtual-dataset sources), its checksum over all of them, and its opening as HDF5,
refusing what reads outside it unless asked."""

from __future__ import annotations

import hashlib
import os
import stat as _stat
from pathlib import Path

from e2t.errors import SourceError, UnreadableSource

GROUP = "emg2pose"
DATASET = "timeseries"


def source_stat(path: str | os.PathLike) -> os.stat_result:
    """`os.stat` of a session file (symbolic links followed), refusing what is not a
    regular file by its type, without opening it (a FIFO would block). Raises
    `UnreadableSource`."""
    path = os.fspath(path)
    try:
        st = os.stat(path)
    except OSError as e:
        if os.path.islink(path):
            raise UnreadableSource(path, f"a symbolic link to a missing file ({os.readlink(path)})") from None
        if isinstance(e, FileNotFoundError):
            raise UnreadableSource(path, "no such file") from None
        raise UnreadableSource(path, f"cannot stat the file: {e.strerror or e}") from None
    if not _stat.S_ISREG(st.st_mode):
        from e2t.regular import kind

        raise UnreadableSource(path, f"{kind(st.st_mode)}, not a regular file: only regular files are read")
    return st


def _sha256_regular(path: str, h, bufsize: int = 1 << 22) -> None:
    """Feed a regular file's bytes to `h`: opened non-blocking (a FIFO put in its place
    since the stat cannot block) and checked again on the open descriptor."""
    from e2t.regular import open_regular
    from e2t.errors import NotRegular

    try:
        f = open_regular(path)
    except NotRegular as e:
        raise UnreadableSource(path, f"{e.strerror}: only regular files are read") from None
    except OSError as e:
        raise UnreadableSource(path, f"cannot open the file: {e.strerror or e}") from None
    with f:
        try:
            while True:
                b = f.read(bufsize)
                if not b:
                    break
                h.update(b)
        except OSError as e:
            raise UnreadableSource(path, f"cannot read the file: {e.strerror or e}") from None


def _outside(f) -> tuple[list[str], list[str]]:
    """(files, descriptions) of what reading the timeseries of open file `f` would read
    from other files: an external link (or a soft link through one) to the group or the
    dataset, external raw storage, virtual-dataset sources."""
    import h5py

    base = Path(f.filename).parent
    files: list[str] = []
    what: list[str] = []

    def add(name: str, desc: str) -> None:
        files.append(str((base / name).absolute()))
        what.append(desc)

    glink = f.get(GROUP, getlink=True)
    if isinstance(glink, h5py.ExternalLink):
        add(glink.filename, f"/{GROUP} is an external link to {glink.filename}")
    try:
        g = f.get(GROUP)
    except (KeyError, OSError):  # a link that does not resolve
        return files, what
    if not isinstance(g, h5py.Group):
        return files, what
    if g.file.filename != f.filename and not isinstance(glink, h5py.ExternalLink):
        add(g.file.filename, f"/{GROUP} resolves into another file, {g.file.filename}")
    dlink = g.get(DATASET, getlink=True)
    if isinstance(dlink, h5py.ExternalLink):
        add(dlink.filename, f"/{GROUP}/{DATASET} is an external link to {dlink.filename}")
    try:
        ds = g.get(DATASET)
    except (KeyError, OSError):
        return files, what
    if not isinstance(ds, h5py.Dataset):
        return files, what
    if ds.file.filename != g.file.filename and not isinstance(dlink, h5py.ExternalLink):
        add(ds.file.filename, f"/{GROUP}/{DATASET} resolves into another file, {ds.file.filename}")
    plist = ds.id.get_create_plist()
    for i in range(plist.get_external_count()):
        n = plist.get_external(i)[0]
        n = n.decode() if isinstance(n, bytes) else str(n)
        add(n, f"/{GROUP}/{DATASET} keeps its bytes in the external file {n}")
    if ds.is_virtual:
        for vs in ds.virtual_sources():
            if vs.file_name != ".":
                add(vs.file_name, f"/{GROUP}/{DATASET} is a virtual dataset reading {vs.file_name}")
    return files, what


def external_files(path: str | os.PathLike) -> list[str]:
    """The files outside `path` whose bytes reading its timeseries would read: HDF5
    external links on the way to it, external raw storage, virtual-dataset sources
    (absolute paths, in a fixed order, no repeats). Empty for an ordinary file."""
    path = os.fspath(path)
    with open_h5(path, allow_external=True) as f:
        files, _ = _outside(f)
    me = str(Path(path).absolute())
    return sorted({x for x in files if x != me})


def source_checksum(path: str | os.PathLike, *, allow_external: bool = False) -> tuple[str, list[str]]:
    """(SHA-256, external files) of a session file: the file's own bytes; with
    `allow_external`, then each external file's (`external_files`, in order), so the
    checksum covers every byte reading it uses. Without it a file that reads bytes from
    elsewhere is refused (`SourceError`). A file with no externals has the plain
    SHA-256 of its bytes either way."""
    path = os.fspath(path)
    source_stat(path)
    h = hashlib.sha256()
    _sha256_regular(path, h)
    try:
        with open_h5(path, allow_external=True) as f:
            files, what = _outside(f)
    except SourceError:  # not readable as HDF5: its own bytes are all it has (reading it then says why)
        return h.hexdigest(), []
    me = str(Path(path).absolute())
    ext = sorted({x for x in files if x != me})
    if what and not allow_external:
        raise SourceError(path, _external_message(what))
    for e in ext:
        source_stat(e)
        _sha256_regular(e, h)
    return h.hexdigest(), ext


def _external_message(what: list[str]) -> str:
    return (
        f"reads data from outside the file ({'; '.join(what[:3])}" + (" ..." if len(what) > 3 else "")
        + "): refused; pass --allow-external (allow_external=True) to read it (the outside files' bytes are then part of the recorded checksum)"
    )


def open_h5(path: str, allow_external: bool = False):
    import h5py

    source_stat(path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise SourceError(path, f"not a readable HDF5 file (truncated or not HDF5): {e}") from None
    if not allow_external:
        try:
            _refuse_external(path, f)
        except BaseException:
            f.close()
            raise
    return f


def _refuse_external(path: str, f) -> None:
    """SourceError if reading the timeseries would read bytes of another file."""
    _, what = _outside(f)
    if what:
        raise SourceError(path, _external_message(what))

