"""Where a store lives: a local folder or an fsspec URL, with raw file access beside
zarr's store object."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from e2t.store.common import LOCK, warnings_off
from e2t.errors import StoreError


def is_url(s: str) -> bool:
    """Whether `s` is a URL (has a scheme) rather than a local path."""
    return "://" in s


@dataclass
class Location:
    """A store's place: the zarr store object, and raw file access beside it (for the
    manifest and the lock). Local paths use zarr's LocalStore (atomic writes); URLs use
    FsspecStore."""

    url: str
    storage_options: dict | None = None
    read_only: bool = False
    zstore: Any = field(init=False, repr=False)
    fs: Any = field(init=False, default=None, repr=False)
    root: str = field(init=False)

    def __post_init__(self) -> None:
        import zarr.storage

        url = os.fspath(self.url)
        self.url = url
        if is_url(url):
            import fsspec

            from e2t.store.remote import http_options

            opts = dict(self.storage_options or {})
            protocol = url.split("://", 1)[0]
            if protocol == "file":
                opts.setdefault("auto_mkdir", True)
            opts = http_options(url, opts) or {}  # HTTP(S): the loader's client (timeouts, retries, Range and encoding checks, same origin)
            try:
                self.fs, self.root = fsspec.url_to_fs(url, **opts)
            except (ImportError, ValueError) as e:
                raise StoreError(url, f"cannot open this URL: {e}") from None
            self.root = self.root.rstrip("/")
            self.zstore = zarr.storage.FsspecStore.from_url(url, storage_options=opts, read_only=self.read_only)
        else:
            self.root = str(Path(url).absolute())
            if self.read_only and not Path(self.root).is_dir():
                raise StoreError(url, "no such store (not a directory)")
            self.zstore = zarr.storage.LocalStore(self.root, read_only=self.read_only)

    # which processes can see it
    @property
    def local(self) -> bool:
        """Whether the store is a local folder (no fsspec file system)."""
        return self.fs is None

    @property
    def protocol(self) -> str:
        """The store's protocol: "local", or fsspec's ("file", "memory", "s3", "http", ...)."""
        if self.fs is None:
            return "local"
        p = self.fs.protocol
        return p[0] if isinstance(p, (tuple, list)) else str(p)

    @property
    def shared(self) -> bool:
        """Whether another process on this machine sees the same store (memory:// does not)."""
        return self.protocol != "memory"

    def picklable(self) -> tuple:
        """(url, storage_options): what another process needs to open the same location."""
        return (self.url, self.storage_options)

    # raw files
    def path(self, key: str) -> str:
        """Where `key` (``sessions/NAME/zarr.json``; "" for the root) is: a local path, or
        the file system's path under the store's root."""
        return f"{self.root}/{key}" if key else self.root

    def read_bytes(self, key: str) -> bytes | None:
        """A raw file's bytes; None if there is none (or a folder is there). Local files
        only if regular (`e2t.regular`): a FIFO or a device is a StoreError naming it."""
        from e2t.regular import cat
        from e2t.errors import NotRegular

        p = self.path(key)
        try:
            return cat(self.fs, p)
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            return None
        except NotRegular as e:
            if os.path.isdir(p):
                return None
            raise StoreError(self.url, f"{key}: {e.strerror} (a store holds only regular files and folders)") from None

    def read_many(self, keys: list[str]) -> dict[str, bytes | None]:
        """The bytes of several keys (None for a missing one), in one request where the file system allows."""
        if self.fs is None or not keys:
            return {k: self.read_bytes(k) for k in keys}
        paths = [self.path(k) for k in keys]
        got = self.fs.cat(paths, on_error="omit")
        out = {}
        for k, p in zip(keys, paths):
            v = got.get(p)
            if v is None:  # some filesystems key results without the protocol or a leading slash
                v = got.get(p.lstrip("/"))
            out[k] = v if isinstance(v, (bytes, bytearray)) else None
        return out

    def write_bytes(self, key: str, data: bytes) -> None:
        """Write a raw file atomically: temp then rename (local), temp then move (fsspec),
        plain write (memory://, whose writes are atomic already)."""
        p = self.path(key)
        tmp = f"{p}.tmp-{uuid.uuid4().hex[:12]}"
        if self.fs is None:
            Path(p).parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, p)
        elif self.protocol == "memory":
            self.fs.pipe_file(p, data)
        else:
            self.fs.pipe_file(tmp, data)
            self.fs.mv(tmp, p)

    def exists(self, key: str) -> bool:
        """Whether a file or folder is at `key`."""
        p = self.path(key)
        return os.path.exists(p) if self.fs is None else bool(self.fs.exists(p))

    def delete(self, key: str) -> None:
        """Delete the file or folder at `key` (nothing if there is none)."""
        p = self.path(key)
        with contextlib.suppress(FileNotFoundError):
            if self.fs is None:
                if os.path.isdir(p):
                    shutil.rmtree(p)
                elif os.path.exists(p):
                    os.remove(p)
            elif self.fs.exists(p):
                self.fs.rm(p, recursive=True)

    def list_dir(self, key: str) -> list[str]:
        """The sorted names in the folder at `key` ([] if there is none)."""
        p = self.path(key)
        try:
            if self.fs is None:
                return sorted(os.listdir(p))
            return sorted(e.rstrip("/").rsplit("/", 1)[-1] for e in self.fs.ls(p, detail=False))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def is_empty(self) -> bool:
        """Whether the store's root holds nothing but its lock file."""
        return not [n for n in self.list_dir("") if n != LOCK]

    def stored_size(self, key: str) -> int | None:
        """The size of the one object (file) at `key`, None if there is none."""
        p = self.path(key)
        try:
            if self.fs is None:
                return os.path.getsize(p) if os.path.isfile(p) else None
            size = self.fs.size(p)
            return None if size is None else int(size)
        except (OSError, ValueError, TypeError):
            return None

    def size_bytes(self, key: str = "") -> int | None:
        """Bytes stored under `key` (None if the filesystem cannot say)."""
        p = self.path(key)
        if self.fs is not None:
            try:
                return int(self.fs.du(p))
            except Exception:
                return None
        total = 0
        for dirpath, _, files in os.walk(p):
            for f in files:
                with contextlib.suppress(OSError):
                    total += os.path.getsize(os.path.join(dirpath, f))
        return total

    # zarr
    def group(self, path: str = "", mode: str = "r"):
        """The Zarr v3 group at `path` (the root by default), opened through zarr-python."""
        import zarr

        with warnings_off():
            return zarr.open_group(self.zstore, path=path, mode=mode, zarr_format=3, use_consolidated=False)


_LOCATIONS: dict[tuple, Location] = {}


def location(url: str, storage_options: dict | None = None, read_only: bool = False) -> Location:
    """A Location, cached per process (keeps zarr's store object and handles open)."""
    key = (os.fspath(url), json.dumps(storage_options or {}, sort_keys=True), read_only)
    loc = _LOCATIONS.get(key)
    if loc is None:
        loc = _LOCATIONS[key] = Location(os.fspath(url), storage_options, read_only)
    return loc
