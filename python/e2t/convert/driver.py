"""`e2t convert`: an emg2pose dataset into an e2t store (and the command-line wiring
of `e2t convert`, `e2t validate` and `e2t info`).

The pieces, one job each: `e2t.convert.task` (one session, as a worker converts it),
`e2t.convert.pool` (the local worker processes), `e2t.convert.dask` (the same on Dask),
`e2t.convert.validate` and `e2t.store.info` (checking and summarising a store); this module is the
driver.

The driver (this process) selects sessions, decides what is already done, hands the
rest to worker processes (spawned, one MyoHand per process), and keeps the manifest.
A worker reads a session, checksums its file, computes its tendon controls and writes
its group (or, for a ``memory://`` store no other process can see, sends it back for
the driver to write). Safety rests on the per-session completeness marker (see
`e2t.store`): the manifest is rewritten atomically from time to time and at the end,
and a killed run's sessions are found and redone by the next.

Workers die with the driver: they ask the kernel for SIGKILL when it goes
(``PR_SET_PDEATHSIG``) and watch their parent's pid as well, so no orphan goes on
writing into a store that a new run is already repairing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl

import e2t.store as st
from e2t.errors import ConvertError, E2TError, SourceError
from e2t.convert.target import check_free_space, locate_target, prepare_target
from e2t.store.info import group_table, info, section
from e2t.hand.myohand import SAMPLE_RATE
from e2t.convert.pool import Pool, pool_size, default_workers
from e2t.convert.task import (
    DEFAULT_COMPUTE,
    destination_message,
    load_compute,
    destination_error,
    run_task,
    write_payload,
)
from e2t.convert.validate import ValidationReport, validate

__all__ = ["ConvertError", "ConvertReport", "DEFAULT_COMPUTE", "ValidationReport", "conversion_params", "convert", "info", "validate"]
"""`validate`, `info` and `DEFAULT_COMPUTE` live in e2t.convert.validate, e2t.store.info and
e2t.convert.task; they are named here too, where the command line's users look."""

MANIFEST_EVERY_S = 10.0  # rewrite the manifest at most this often during a run
BYTES_PER_SAMPLE = 152  # float64 time + 20 float32 angles + 16 float32 EMG: for ETA estimates


# ---------------------------------------------------------------------------
# parameters


def conversion_params(preset: str = "track", overrides: dict | None = None, keep_bits: int = st.DEFAULT_KEEP_BITS, layout: str = st.DEFAULT_LAYOUT, joint_map=None) -> dict:
    """Every parameter that decides a converted session's content: the tendon method's
    (`e2t.tendon.params.Params`, in full), the store's rounding of tendon outputs, and the
    array layout (`e2t.store.LAYOUTS`), and the joint map (name and content digest;
    ``calibrated``, the default, ``identity`` or a file, docs/joint-map.md)."""
    from e2t.hand.myohand import JointMap
    from e2t.tendon.params import Params

    if not 1 <= int(keep_bits) <= 23:
        raise ConvertError(f"--keep-bits must be in 1..23, got {keep_bits}")
    overrides = dict(overrides or {})
    if overrides.setdefault("ctrl_bits", int(keep_bits)) != int(keep_bits):  # the stored controls are the applied ones
        raise ConvertError(f"ctrl_bits ({overrides['ctrl_bits']}) must equal keep_bits ({keep_bits}): the loop applies the controls as stored")
    try:
        p = Params.preset_(preset, **overrides)
        p.check()
    except (ValueError, TypeError) as e:
        raise ConvertError(f"tendon parameters: {e}") from None
    if layout not in st.LAYOUTS:
        raise ConvertError(f"--layout must be one of {', '.join(st.LAYOUTS)}, got {layout!r}")
    try:
        jm = JointMap.named(joint_map)
    except E2TError as e:
        raise ConvertError(f"--joint-map: {e}") from None
    return {**dataclasses.asdict(p), "keep_bits": int(keep_bits), "layout": layout, "joint_map": jm.record()}


# ---------------------------------------------------------------------------
# the driver


@dataclass
class ConvertReport:
    """What a conversion did."""

    src: str
    dst: str
    selected: int = 0
    converted: int = 0
    up_to_date: int = 0
    unchanged: int = 0
    failed: int = 0
    skipped: int = 0
    pending: int = 0
    frames: int = 0
    seconds: float = 0.0
    busy_seconds: float = 0.0  # summed over sessions: time spent converting them (in the workers)
    workers: int = 0
    failures: list[tuple[str, str]] = field(default_factory=list)
    skips: list[tuple[str, str]] = field(default_factory=list)
    kept: list[tuple[str, str]] = field(default_factory=list)  # source unreadable: the converted version kept as it was
    kept_failed: list[tuple[str, str]] = field(default_factory=list)  # the rerun failed: the converted version kept as it was
    source_problems: list[str] = field(default_factory=list)
    stopped: str | None = None
    manifest: pl.DataFrame | None = None
    names: list[str] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        """The CLI's exit status: 1 when a session failed or is pending, or the run was stopped; else 0."""
        return 0 if self.failed == 0 and self.pending == 0 and self.stopped is None else 1

    @property
    def frames_per_second(self) -> float:
        """Model frames converted per second of the run's wall time."""
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def table(self) -> str:
        """The run's summary as `e2t convert` prints it: counts, speed, the sessions by split and every failure."""
        lines = [f"e2t convert: {self.src} -> {self.dst}"]
        lines.append(
            f"  {self.selected} sessions selected: {self.converted} converted, {self.up_to_date + self.unchanged} up to date, "
            f"{self.failed} failed, {self.skipped} skipped" + (f", {len(self.kept)} kept (source unreadable)" if self.kept else "") + (f", {self.pending} not done" if self.pending else "")
        )
        lines.append(f"  {self.frames:,} model frames in {self.seconds:.1f} s ({self.frames_per_second:,.0f} frames/s, {self.workers} worker{'s' if self.workers != 1 else ''})")
        if self.stopped:
            lines.append(f"  stopped: {self.stopped}")
        if self.manifest is not None and self.manifest.height and self.names:
            lines.append("")
            lines.append(group_table(self.manifest.filter(pl.col("filename").is_in(self.names))))
        lines += section("failed", [f"{n}: {e}" for n, e in self.failures], None)
        lines += section("the rerun failed, the converted version kept as it was (manifest column rerun_error)", [n for n, _ in self.kept_failed])
        lines += section("source unreadable, the converted version kept as it was", [f"{n}: {e}" for n, e in self.kept])
        lines += section("skipped", [f"{n}: {e}" for n, e in self.skips])
        lines += section("source problems, not converted", list(self.source_problems))
        if self.pending:
            lines.append("")
            lines.append(f"{self.pending} session(s) were not finished: run the same command again to finish them")
        return "\n".join(lines)


def _select(source, *, sessions=None, users=None, split=None, generalization=None) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(present rows, metadata rows without a file) of the selection, as `Source.select` has them."""
    try:
        present = source.select(split, generalization, users=users, sessions=sessions)
        missing = source.select(split, generalization, users=users, sessions=sessions, absent=True)
    except ValueError as e:
        raise ConvertError(str(e)) from None
    if sessions:
        known = set(present["filename"].to_list()) | set(missing["filename"].to_list()) | set(present["session"].to_list()) | set(missing["session"].to_list())
        unknown = [n for n in sessions if n not in known]
        if unknown:
            raise ConvertError(f"{source.root}: no such session(s) in the dataset: {', '.join(unknown[:10])}" + (" ..." if len(unknown) > 10 else ""))
    return present, missing


def _estimate_frames(row: dict) -> int:
    s, e = row.get("start"), row.get("end")
    if s is not None and e is not None and math.isfinite(s) and math.isfinite(e) and e > s:
        return max(1, int((e - s) * SAMPLE_RATE / 4))
    try:
        return max(1, os.path.getsize(row["path"]) // BYTES_PER_SAMPLE // 4)
    except OSError:
        return 1


def _meta_row(row: dict) -> dict:
    return {k: v for k, v in row.items() if k != "path"}


def _refresh_meta(row: dict, meta: dict) -> dict:
    """A stored row with its metadata columns taken from the current metadata.csv."""
    r = dict(row)
    r["source_problem"] = None
    r["rerun_error"] = None
    for k, v in meta.items():
        if k in ("path", "filename", "start", "end"):
            continue
        if k in st.BASE_COLUMNS or k.startswith("held_out"):
            r[k] = v
    return r


def convert(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    *,
    sessions: list[str] | None = None,
    users: list[str] | None = None,
    split: str | None = None,
    generalization: str | None = None,
    limit: int | None = None,
    preset: str = "track",
    params: dict | None = None,
    keep_bits: int = st.DEFAULT_KEEP_BITS,
    layout: str = st.DEFAULT_LAYOUT,
    workers: int | None = None,
    strict: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    storage_options: dict | None = None,
    compute: str | None = None,
    pool: Any = None,
    scheduler: str | None = None,
    joint_map=None,
    allow_external: bool = False,
) -> ConvertReport:
    """Convert an emg2pose dataset folder (or a selection of it) into an e2t store.

    Resumable and idempotent: sessions whose group is complete with the same source
    checksum and parameters are not redone. `workers`: processes (default: the cores;
    0 converts in this process). `compute`: ``"module:function"`` replacing
    `e2t.tendon.loop.compute_tendons` (for tests). `pool`: an object with `Pool`'s
    interface (``run(tasks, stop)`` yielding results, ``close(kill)``, and ``workers``
    or ``n_workers``) to use instead of local worker processes; it is closed at the end.
    `scheduler`: run the sessions on a Dask cluster instead (``tcp://host:port``, or
    ``local`` for a LocalCluster of `workers` processes; see `e2t.convert.dask`).
    `layout`: ``"compact"`` (default: smallest store) or ``"fast"`` (faster random
    windows when the data does not fit the loader's cache; docs/store.md).
    `joint_map`: ``"calibrated"`` (default), ``"identity"``, a joint-map file or a
    `JointMap` (docs/joint-map.md); its name and digest are in the parameters and hash.
    `allow_external`: read session files whose data lie partly in other files (HDF5
    external links, external storage, virtual datasets); refused by default. Their
    checksum then covers those files' bytes, and a rerun checksums them again.
    Only regular files are read; a source that cannot be stat'ed, opened or read on a
    rerun (a dangling link, an unmounted disk) leaves its converted version and manifest
    row as they were (`ConvertReport.kept`, with the reason).
    Returns a `ConvertReport`; its `exit_code` is non-zero if any session failed or was
    left unfinished.
    """
    from e2t.source.metadata import open_source

    t_start = time.perf_counter()
    src, dst = os.fspath(src), os.fspath(dst)
    cparams = conversion_params(preset, params, keep_bits, layout, joint_map)
    phash = st.params_hash(cparams)
    try:
        source = open_source(src)
    except SourceError as e:
        raise ConvertError(str(e)) from None
    if workers is not None and int(workers) < 0:
        raise ConvertError(f"--workers must be >= 0 (0: in this process), got {workers}")
    present, missing = _select(source, sessions=sessions, users=users, split=split, generalization=generalization)
    if limit is not None:
        if limit < 0:
            raise ConvertError("--limit must be >= 0")
        present = present.head(limit)
        missing = missing.head(max(0, limit - present.height))
    report = ConvertReport(src=src, dst=dst)
    report.source_problems = [str(p) for p in source.problems if "metadata row has no file" not in p.message]
    if scheduler is not None and pool is None:
        from e2t.convert.dask import DaskPool

        pool = DaskPool(scheduler, workers)
    if pool is None:
        n_workers = default_workers() if workers is None else int(workers)
        n_workers = max(0, min(n_workers, present.height))
        # workers start now: they import and load MyoHand while this process plans; they
        # touch the store only when given a session, after the lock is taken
        pool = Pool(n_workers, {"parent_pid": os.getpid(), "compute": compute, "warm": None if compute else cparams}) if n_workers else None
    try:
        loc = locate_target(dst, storage_options)
        with contextlib.ExitStack() as held:
            try:
                held.enter_context(st.store_lock(loc))  # first: nothing is deleted or written before the lock is held
            except st.StoreError as e:
                raise ConvertError(str(e)) from None
            prepare_target(loc, overwrite, src)
            return _convert_locked(loc, source, present, missing, report, cparams, phash, pool, strict, progress, compute, t_start, allow_external)
    finally:
        if pool is not None:
            pool.close(kill=True)  # no-op if already closed


def _convert_locked(loc, source, present, missing, report, cparams, phash, pool, strict, progress, compute, t_start, allow_external=False) -> ConvertReport:
    st.remove_temp_files(loc)
    old, all_markers = _index_from_markers(loc)
    old_rows = {r["filename"]: r for r in old.iter_rows(named=True)}
    names = present["filename"].to_list() + missing["filename"].to_list()
    report.names = names
    report.selected = len(names)
    markers = {n: all_markers.get(n) for n in names}

    rows: dict[str, dict] = {}
    tasks: list[dict] = []
    keep: dict[str, dict] = {}  # the row of a converted version to keep if the source turns out unreadable
    for meta in present.iter_rows(named=True):
        name = meta["filename"]
        mrow = _meta_row(meta)
        marker = markers.get(name)
        task = {
            "filename": name,
            "path": meta["path"],
            "row": mrow,
            "params": cparams,
            "params_hash": phash,
            "store": loc.picklable(),
            "write_in_worker": loc.shared,
            "compute": compute,
            "estimate": _estimate_frames(meta),
            "allow_external": bool(allow_external),
        }
        if marker is not None:  # a complete version: it stays unless a complete newer one replaces it
            keep[name] = old_rows[name]
        if marker is not None and marker.get("params_hash") == phash:
            msrc = marker.get("source") or {}
            known = dict(msrc)
            orow = old_rows.get(name)
            if orow and orow.get("status") == "ok" and orow.get("source_sha256") == msrc.get("sha256") and orow.get("params_hash") == phash:
                known.update(size=orow.get("source_size"), mtime_ns=orow.get("source_mtime_ns"))
            try:
                stt = os.stat(meta["path"])
                # a file reading other files' bytes is checksummed again: its own stat cannot tell
                same = known.get("size") == stt.st_size and known.get("mtime_ns") == stt.st_mtime_ns and not msrc.get("external")
            except OSError:
                same = False
            base = dict(orow) if orow and orow.get("status") == "ok" and orow.get("params_hash") == phash and orow.get("source_sha256") == msrc.get("sha256") else dict(marker.get("row") or {})
            base.setdefault("filename", name)
            base["status"], base["error"] = "ok", None
            if same:
                rows[name] = _refresh_meta(base, mrow)
                report.up_to_date += 1
                continue
            task["verify_sha256"] = msrc.get("sha256")
            task["known_row"] = _refresh_meta(base, mrow)
            keep.setdefault(name, base)
        tasks.append(task)
    for meta in missing.iter_rows(named=True):
        name = meta["filename"]
        marker = markers.get(name)
        orow = old_rows.get(name)
        if marker is not None and orow and orow.get("status") == "ok" and orow.get("params_hash") == marker.get("params_hash"):
            rows[name] = _refresh_meta(orow, meta)  # converted before; its file is gone now: keep it
            report.up_to_date += 1
            continue
        msg = f"{Path(source.root) / (name + '.hdf5')}: metadata row has no file"
        rows[name] = st.manifest_row(meta, status="skipped", error=msg)
        report.skipped += 1
        report.skips.append((name, msg))
    for t in tasks:
        orow = old_rows.get(t["filename"])
        prow = dict(orow) if orow else dict(t["row"])
        prow.update(status="pending", error=None)
        rows[t["filename"]] = _refresh_meta(prow, t["row"]) if orow else st.manifest_row(t["row"], status="pending")
    for name, r in rows.items():  # metadata.csv moved a converted session: its marker says so first, then the manifest
        if r.get("status") == "ok" and markers.get(name) is not None and st.split_disagreement(markers[name], r):
            st.set_marker_split(loc, name, r)
    manifest = st.merge_manifest(old, list(rows.values()))
    _write_manifest(loc, manifest)
    check_free_space(loc, tasks, old)

    report.workers = 0
    tasks.sort(key=lambda t: -t["estimate"])  # longest first: the last ones to finish are short
    if tasks:
        report.workers = _run(loc, tasks, rows, report, old, pool, strict, progress, keep)
        manifest = st.merge_manifest(old, list(rows.values()))
        _write_manifest(loc, manifest)
    report.manifest = manifest
    report.pending = sum(1 for n in names if rows.get(n, {}).get("status") == "pending")
    report.seconds = time.perf_counter() - t_start
    return report


def _index_from_markers(loc: st.Location) -> tuple[pl.DataFrame, dict[str, dict | None]]:
    """The manifest as the markers say it must be, and every session group's marker
    (None: incomplete). The markers are the authority, the manifest an index: a group
    with a complete marker has an ``ok`` row describing that version (the manifest's
    own row where it agrees with the marker, source checksum and parameters, else the
    row the marker carries), whatever the manifest said or if it is lost; a row that
    says ``ok`` without a complete group becomes ``pending`` (it is converted again)."""
    try:
        old = st.read_manifest(loc) if loc.exists(st.MANIFEST) else st.empty_manifest()
    except st.StoreError as e:
        print(f"e2t convert: {e}; rebuilding it from the sessions' markers", file=sys.stderr)
        old = st.empty_manifest()
    rows = {r["filename"]: r for r in old.iter_rows(named=True)}
    markers = st.read_markers(loc, st.list_session_groups(loc))
    fixed = []
    for name, m in markers.items():
        r = rows.get(name)
        if m is None:
            continue
        agrees = r is not None and r.get("status") in ("ok", "pending") and r.get("params_hash") == m.get("params_hash") and r.get("source_sha256") == (m.get("source") or {}).get("sha256")
        if agrees and r.get("status") == "ok" and not st.split_disagreement(m, r):
            continue
        base = dict(r) if agrees else dict(m.get("row") or {})
        base.update(filename=name, status="ok", error=None, **(st.split_of(m) or {}))
        fixed.append(base)
    for name, r in rows.items():
        if r.get("status") == "ok" and markers.get(name) is None:
            fixed.append({**r, "status": "pending", "error": None})
    return (st.merge_manifest(old, fixed) if fixed else old), markers


def _write_manifest(loc: st.Location, manifest: pl.DataFrame) -> None:
    try:
        st.write_manifest(loc, manifest)
    except Exception as e:
        dest = destination_error(e)
        if dest is None:
            raise
        raise ConvertError(f"cannot write the manifest: {destination_message(loc, dest)}") from None


def _run(loc, tasks, rows, report, old, pool, strict, progress, keep=None) -> int:
    from tqdm import tqdm

    n_workers = 0 if pool is None else min(pool_size(pool), len(tasks))
    total = sum(t["estimate"] for t in tasks)
    bar = tqdm(total=total, unit="frame", unit_scale=True, desc="convert", disable=not progress, dynamic_ncols=True, smoothing=0.1, file=sys.stderr)
    done = 0
    last_write = time.monotonic()
    stop = {"why": None}
    by_name = {t["filename"]: t for t in tasks}

    def handle(res: dict) -> None:
        nonlocal done, last_write
        name = res["filename"]
        t = by_name[name]
        status = res["status"]
        if status == "ok" and "payload" in res:
            try:
                fault = write_payload(loc, res["payload"])
            except Exception as e:
                msg = f"{t['path']}: writing the session failed: {type(e).__name__}: {e}"
                res = {"filename": name, "status": "failed", "error": msg, "row": st.manifest_row(t["row"], status="failed", error=msg, params=t["params"], phash=t["params_hash"]), "frames": 0}
                status = "failed"
            else:
                if fault is not None:
                    res, status = {"filename": name, "status": "destination", "error": fault, "frames": 0}, "destination"
                else:
                    res["row"]["stored_bytes"] = res["payload"].attrs.get("stored_bytes")
        if status == "destination":  # not the session's fault: it stays pending, the run stops
            if stop["why"] is None:
                stop["why"] = res["error"]
            bar.update(t["estimate"])
            return
        if status == "unreadable":
            kept = (keep or {}).get(name)
            if kept is not None:  # the converted version and its row stay as they were; the reason is reported
                rows[name] = {**kept, "status": "ok", "error": None, "source_problem": res["error"]}
                report.kept.append((name, res["error"]))
            else:
                res = {**res, "row": st.manifest_row(t["row"], status="failed", error=res["error"], source={"path": t["path"]}, params=t["params"], phash=t["params_hash"])}
                status = "failed"
        kept_failed = status == "failed" and (keep or {}).get(name) is not None
        if kept_failed:  # the new version never replaced the old one: the old version and its row stay
            rows[name] = {**keep[name], "status": "ok", "error": None, "rerun_error": res["error"]}
            report.kept_failed.append((name, res["error"]))
        if status == "unreadable":
            pass
        elif status == "unchanged":
            row = dict(t["known_row"])
            row.update(source_size=res["source"]["size"], source_mtime_ns=res["source"]["mtime_ns"])
            rows[name] = row
            report.unchanged += 1
        elif status == "ok":
            rows[name] = res["row"]
            report.converted += 1
            report.frames += res["frames"]
        else:
            if not kept_failed:
                rows[name] = res["row"]
            report.failed += 1
            report.failures.append((name, res["error"]))
            if strict and stop["why"] is None:
                stop["why"] = f"--strict: the first failure ({name})"
        done += 1
        report.busy_seconds += float(res.get("seconds") or 0.0)
        actual = res["frames"] if status == "ok" else t["estimate"]
        if actual != t["estimate"]:
            bar.total += actual - t["estimate"]
        bar.update(actual)
        bar.set_postfix_str(f"sessions {done}/{len(tasks)}" + (f", {report.failed} failed" if report.failed else ""), refresh=False)
        if time.monotonic() - last_write > MANIFEST_EVERY_S:
            _write_manifest(loc, st.merge_manifest(old, list(rows.values())))
            last_write = time.monotonic()

    try:
        if pool is None:
            for t in tasks:
                if stop["why"]:
                    break
                handle(run_task(t, compute=load_compute(t["compute"]) if t.get("compute") else None, loc=loc))
        else:
            for res in pool.run(tasks, stop=lambda: stop["why"] is not None):
                handle(res)
                if stop["why"]:
                    break
    except KeyboardInterrupt:
        stop["why"] = "interrupted"
    finally:
        if pool is not None:
            pool.close(kill=stop["why"] is not None)
        bar.close()
    report.stopped = stop["why"]
    return n_workers
