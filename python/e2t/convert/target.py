"""The destination of `e2t convert`: found (`locate_target`), checked against the source
(`overlap`), made ready under the store's lock (`prepare_target`: `--overwrite` deletes
only what e2t made), and weighed against its free space (`check_free_space`)."""

from __future__ import annotations

import contextlib
import os
import sys

import polars as pl

import e2t.store as st
from e2t.errors import ConvertError


def locate_target(dst: str, storage_options: dict | None) -> st.Location:
    """The destination's Location; nothing in it is read or changed yet."""
    try:
        loc = st.Location(dst, storage_options)
    except st.StoreError as e:
        raise ConvertError(str(e)) from None
    if loc.local and os.path.exists(loc.root) and not os.path.isdir(loc.root):
        raise ConvertError(f"{dst}: exists and is a file, not a store folder")
    return loc


def overlap(src: str, loc: st.Location) -> str | None:
    """How the source and a local destination overlap (one inside the other, or the
    same folder), or None."""
    if not (loc.local or loc.protocol in ("file", "local")) or st.is_url(src):
        return None
    a, b = os.path.realpath(src), os.path.realpath(loc.root)
    if a == b:
        return "the destination is the source folder"
    if a.startswith(b.rstrip(os.sep) + os.sep):
        return f"the source {src} is inside the destination"
    if b.startswith(a.rstrip(os.sep) + os.sep):
        return f"the destination is inside the source {src}"
    return None


def prepare_target(loc: st.Location, overwrite: bool, src: str) -> None:
    """Check the destination and create its root if needed; with `overwrite`, delete an
    existing e2t store's contents first, and only if everything in it is e2t's (it is
    refused, naming what is not, and where the source and the destination overlap).
    Called only while holding the store's lock (`store_lock`): a concurrent run is
    refused before anything is deleted."""
    dst = loc.url
    attrs = st.read_root_attrs(loc)
    if attrs is None:
        if not loc.is_empty():
            raise ConvertError(f"{dst}: exists and is not an e2t store (no zarr.json with e2t attributes); choose another destination or empty it")
    elif overwrite:
        why = overlap(src, loc)
        if why is not None:
            raise ConvertError(f"{dst}: --overwrite refused: {why}, and e2t deletes nothing it did not make; choose another destination")
        foreign = st.foreign_entries(loc)
        if foreign:
            raise ConvertError(
                f"{dst}: --overwrite refused: the store holds what e2t did not make ({', '.join(foreign)}), "
                "and e2t deletes nothing it did not make; move those away or choose another destination"
            )
        for name in loc.list_dir(""):
            if name != st.LOCK:
                loc.delete(name)
        attrs = None
    elif not str(attrs.get("format")) == st.FORMAT:
        raise ConvertError(f"{dst}: store format {attrs.get('format')!r}, this e2t writes {st.FORMAT!r}; use --overwrite to replace it")
    if attrs is None:
        st.create_root(loc)


STORE_RATIO_GUESS = {"compact": 0.80, "fast": 1.20}
"""Stored bytes per source byte assumed, per layout, before a store has converted
sessions of its own (measured 0.73-0.76 compact, 1.14 fast: docs/store.md), a little
above the measurements so the warning comes early rather than late."""


def check_free_space(loc: st.Location, tasks: list[dict], old: pl.DataFrame) -> int | None:
    """Before converting: compare the destination's free space with the bytes the
    selection will need (its source sizes times the store's measured ratio, or the
    layout's `STORE_RATIO_GUESS`); warn when it will not fit. Returns the estimate (bytes)."""
    import shutil

    if not loc.local or not tasks:
        return None
    sizes = 0
    for t in tasks:
        with contextlib.suppress(OSError):
            sizes += os.stat(t["path"]).st_size
    ratio = STORE_RATIO_GUESS.get(tasks[0]["params"].get("layout", st.DEFAULT_LAYOUT), max(STORE_RATIO_GUESS.values()))
    ok = old.filter(pl.col("status") == "ok") if old.height else old
    if ok.height and "stored_bytes" in ok.columns:
        sb, ss = ok["stored_bytes"].sum() or 0, ok["source_size"].sum() or 0
        if sb and ss:
            ratio = float(sb) / float(ss)
    need = int(sizes * ratio)
    try:
        free = shutil.disk_usage(loc.root).free
    except OSError:
        return need
    if need > free:
        print(
            f"e2t convert: warning: the {len(tasks)} session(s) to convert need about {need / 1e9:,.2f} GB "
            f"({sizes / 1e9:,.2f} GB of source x {ratio:.2f}), and {loc.url} has {free / 1e9:,.2f} GB free: "
            "the run will stop when the disk is full (what is converted by then is kept)",
            file=sys.stderr,
        )
    return need
