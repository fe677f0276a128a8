"""`e2t convert`, `e2t validate`, `e2t info`: an emg2pose dataset into an e2t store.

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

import argparse
import contextlib
import dataclasses
import errno
import importlib
import json
import math
import multiprocessing as mp
import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import wait as mp_wait
from pathlib import Path
from typing import Any, Callable

import numpy as np
import polars as pl

from e2t import store as st
from e2t.errors import E2TError, SourceError
from e2t.myohand import JOINT_NAMES, SAMPLE_RATE

DEFAULT_COMPUTE = "e2t.tendon:compute_tendons"
MANIFEST_EVERY_S = 10.0  # rewrite the manifest at most this often during a run
BYTES_PER_SAMPLE = 152  # float64 time + 20 float32 angles + 16 float32 EMG: for ETA estimates


class ConvertError(E2TError):
    """A conversion cannot start (bad source, bad store, bad options)."""


# ---------------------------------------------------------------------------
# parameters


def conversion_params(preset: str = "track", overrides: dict | None = None, keep_bits: int = st.DEFAULT_KEEP_BITS, layout: str = st.DEFAULT_LAYOUT, joint_map=None) -> dict:
    """Every parameter that decides a converted session's content: the tendon method's
    (`e2t.tendon.Params`, in full), the store's rounding of tendon outputs, and the
    array layout (`e2t.store.LAYOUTS`), and the joint map (name and content digest;
    ``calibrated``, the default, ``identity`` or a file, docs/joint-map.md)."""
    from e2t.myohand import JointMap
    from e2t.tendon import Params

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


def _split_params(params: dict) -> tuple[str, dict, int]:
    tendon = {k: v for k, v in params.items() if k not in ("keep_bits", "preset", "layout", "joint_map")}
    return params["preset"], tendon, int(params["keep_bits"])


# ---------------------------------------------------------------------------
# the worker side


_WORKER: dict[str, Any] = {}


def _set_pdeathsig() -> None:
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(Exception):
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG


def _watch_parent(ppid: int) -> None:
    def run():
        while True:
            if os.getppid() != ppid:
                os._exit(70)
            time.sleep(0.2)

    threading.Thread(target=run, name="e2t-parent-watch", daemon=True).start()


def _worker_init(init: dict) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver handles ^C and stops us
    _set_pdeathsig()
    if os.getppid() != init["parent_pid"]:
        os._exit(70)
    _watch_parent(init["parent_pid"])
    import warnings

    warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
    _WORKER.update(init)
    if init.get("warm"):  # load MyoHand now, while the driver is still planning
        with contextlib.suppress(Exception):
            from e2t.tendon import Params, engine

            preset, tendon, _ = _split_params(init["warm"])
            engine(Params.preset_(preset, **tendon))


def _load(ref: str) -> Callable:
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


def _destination_message(loc: st.Location, e: OSError) -> str:
    what = {errno.ENOSPC: "is full", errno.EDQUOT: "is over its quota", errno.EROFS: "is read-only", errno.EFBIG: "cannot hold a file this large"}.get(e.errno, "cannot be written")
    return f"the destination {loc.url} {what} ({e.strerror or e}): the run stopped; the sessions not converted are pending; free space (or fix the permissions) and run the same command again"


def run_task(task: dict, compute: Callable | None = None, loc: st.Location | None = None) -> dict:
    """Convert one session (in a worker, or inline). Never raises for a bad session:
    returns ``{"status": "ok" | "failed" | "unchanged", ...}``."""
    from e2t.source import read_session

    t0 = time.perf_counter()
    name, path = task["filename"], task["path"]
    meta_row = task["row"]
    params, phash = task["params"], task["params_hash"]
    write_here = task["write_in_worker"]
    if loc is None and write_here:
        loc = st.location(*task["store"])
    source: dict[str, Any] = {"path": path}
    try:
        try:
            stat = os.stat(path)
        except OSError as e:
            raise SourceError(path, f"cannot stat the file: {e.strerror or e}") from None
        source.update(size=int(stat.st_size), mtime_ns=int(stat.st_mtime_ns))
        try:
            source["sha256"] = st.file_sha256(path)
        except OSError as e:
            raise SourceError(path, f"cannot read the file: {e.strerror or e}") from None
        if task.get("verify_sha256") and task["verify_sha256"] == source["sha256"]:
            return {"filename": name, "status": "unchanged", "source": source, "seconds": time.perf_counter() - t0, "frames": 0}
        session = read_session(path, row=meta_row)
        preset, tendon_params, keep_bits = _split_params(params)
        if "joint_map" in params:
            from e2t.myohand import JointMap

            tendon_params["joint_map"] = JointMap.from_record(params["joint_map"])
        fn = compute or _load(task.get("compute") or DEFAULT_COMPUTE)
        result = fn(session, preset, **tendon_params)
        payload = st.session_payload(session, result, row=meta_row, source=source, params=params, phash=phash, keep_bits=keep_bits, layout=params.get("layout", st.DEFAULT_LAYOUT))
        row = st.manifest_row(meta_row, status="ok", source=source, params=params, phash=phash, payload=payload)
        row["convert_seconds"] = time.perf_counter() - t0
        payload.attrs["row"] = st.jsonable(row)
        frames = int(payload.attrs["frames"])
        if write_here:
            try:
                st.write_session(loc, payload)
            except Exception as e:
                dest = destination_error(e)
                if dest is None:
                    raise
                with contextlib.suppress(Exception):
                    st.invalidate_session(loc, name)
                return {"filename": name, "status": "destination", "error": _destination_message(loc, dest), "frames": 0, "seconds": time.perf_counter() - t0}
            row["stored_bytes"] = payload.attrs.get("stored_bytes")
            return {"filename": name, "status": "ok", "row": row, "frames": frames, "seconds": time.perf_counter() - t0}
        return {"filename": name, "status": "ok", "row": row, "frames": frames, "payload": payload, "seconds": time.perf_counter() - t0}
    except Exception as e:  # a bad session must not stop the others
        msg = _error_message(path, e)
        if write_here and loc is not None:
            with contextlib.suppress(Exception):
                st.invalidate_session(loc, name)
        row = st.manifest_row(meta_row, status="failed", error=msg, source=source, params=params, phash=phash)
        return {"filename": name, "status": "failed", "row": row, "error": msg, "frames": 0, "seconds": time.perf_counter() - t0, "invalidate": not write_here}


def _worker_main(conn, init: dict) -> None:
    _worker_init(init)
    compute = _load(init["compute"]) if init.get("compute") else None
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            break
        if task is None:
            break
        res = run_task(task, compute=compute)
        try:
            conn.send(res)
        except (BrokenPipeError, OSError):
            break


# ---------------------------------------------------------------------------
# a small process pool: one task per worker at a time, crashes attributed to their task


_SINGLE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "RAYON_NUM_THREADS": "1"}


class _Worker:
    def __init__(self, ctx, init: dict):
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, init), name="e2t-convert-worker", daemon=True)
        self.proc.start()
        child.close()
        self.task: dict | None = None


class Pool:
    """Spawned worker processes, fed one task at a time. A worker that dies fails only
    the task it was running, and is replaced."""

    def __init__(self, n: int, init: dict, context: str = "spawn"):
        self.ctx = mp.get_context(context)
        self.init = init
        self.closed = False
        self.workers = [self._new() for _ in range(n)]

    def _new(self) -> _Worker:
        # one thread per worker: parallelism is across processes (BLAS/OpenMP pools would oversubscribe)
        saved = {k: os.environ.get(k) for k in _SINGLE_THREAD}
        for k, v in _SINGLE_THREAD.items():
            os.environ.setdefault(k, v)
        try:
            return _Worker(self.ctx, self.init)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)

    def run(self, tasks: list[dict], stop: Callable[[], bool] = lambda: False):
        queue = deque(tasks)
        while True:
            if not stop():
                for w in self.workers:
                    if w.task is None and queue:
                        w.task = queue.popleft()
                        try:
                            w.conn.send(w.task)
                        except (BrokenPipeError, OSError):
                            pass  # its death is noticed below
            busy = [w for w in self.workers if w.task is not None]
            if not busy:
                return
            ready = set(mp_wait([w.conn for w in busy] + [w.proc.sentinel for w in busy]))
            for i, w in enumerate(self.workers):
                if w.task is None:
                    continue
                res = None
                if w.conn in ready or w.proc.sentinel in ready:
                    try:
                        if w.conn.poll():
                            res = w.conn.recv()
                    except (EOFError, OSError):
                        res = None
                    if res is None and not w.proc.is_alive():
                        w.proc.join()
                        code = w.proc.exitcode
                        why = f"killed by signal {signal.Signals(-code).name}" if code is not None and code < 0 else f"exit code {code}"
                        t = w.task
                        msg = f"{t['path']}: the worker process died ({why}) while converting this session"
                        res = {
                            "filename": t["filename"],
                            "status": "failed",
                            "error": msg,
                            "row": st.manifest_row(t["row"], status="failed", error=msg, source={"path": t["path"]}, params=t["params"], phash=t["params_hash"]),
                            "frames": 0,
                            "seconds": 0.0,
                            "invalidate": True,
                        }
                        w.task = None
                        self.workers[i] = self._new() if (queue and not stop()) else w
                        yield res
                        continue
                if res is not None:
                    w.task = None
                    yield res

    def pending(self) -> list[dict]:
        return [w.task for w in self.workers if w.task is not None]

    def close(self, kill: bool = False) -> None:
        if self.closed:
            return
        self.closed = True
        for w in self.workers:
            if kill and w.proc.is_alive():
                w.proc.kill()
            else:
                with contextlib.suppress(Exception):
                    w.conn.send(None)
        for w in self.workers:
            w.proc.join(timeout=5 if not kill else 2)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(timeout=2)
            with contextlib.suppress(Exception):
                w.conn.close()


# ---------------------------------------------------------------------------
# the lock: one conversion per store at a time (local stores)


def _proc_start(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except OSError:
        return None


def _pid_alive(pid: int, start: str | None) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    if start is not None and sys.platform.startswith("linux"):
        return _proc_start(pid) == start
    return True


@contextlib.contextmanager
def store_lock(loc: st.Location):
    """An exclusive lock file for local stores; a stale one (its process gone) is taken over."""
    if not loc.local and loc.protocol not in ("file", "local"):
        yield
        return
    path = Path(loc.root) / st.LOCK
    path.parent.mkdir(parents=True, exist_ok=True)
    me = {"pid": os.getpid(), "host": socket.gethostname(), "start": _proc_start(os.getpid()), "since": st.utcnow()}
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                other = json.loads(path.read_text() or "{}")
            except (OSError, ValueError):
                other = {}
            if other.get("host") == me["host"] and other.get("pid") and not _pid_alive(int(other["pid"]), other.get("start")):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                continue
            if not other:  # written half by a process killed at that moment
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                continue
            raise ConvertError(
                f"{loc.url}: another e2t convert (pid {other.get('pid')} on {other.get('host')}, since {other.get('since')}) "
                f"is writing this store; if it is not running, remove {path}"
            ) from None
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(me))
        break
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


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
    source_problems: list[str] = field(default_factory=list)
    stopped: str | None = None
    manifest: pl.DataFrame | None = None
    names: list[str] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        return 0 if self.failed == 0 and self.pending == 0 and self.stopped is None else 1

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def table(self) -> str:
        lines = [f"e2t convert: {self.src} -> {self.dst}"]
        lines.append(
            f"  {self.selected} sessions selected: {self.converted} converted, {self.up_to_date + self.unchanged} up to date, "
            f"{self.failed} failed, {self.skipped} skipped" + (f", {self.pending} not done" if self.pending else "")
        )
        lines.append(f"  {self.frames:,} model frames in {self.seconds:.1f} s ({self.frames_per_second:,.0f} frames/s, {self.workers} worker{'s' if self.workers != 1 else ''})")
        if self.stopped:
            lines.append(f"  stopped: {self.stopped}")
        if self.manifest is not None and self.manifest.height and self.names:
            lines.append("")
            lines.append(_group_table(self.manifest.filter(pl.col("filename").is_in(self.names))))
        if self.failures:
            lines.append("")
            lines.append(f"failed ({len(self.failures)}):")
            lines.extend(f"  {n}: {e}" for n, e in self.failures)
        if self.skips:
            lines.append("")
            lines.append(f"skipped ({len(self.skips)}):")
            lines.extend(f"  {n}: {e}" for n, e in self.skips[:20])
            if len(self.skips) > 20:
                lines.append(f"  ... and {len(self.skips) - 20} more")
        if self.source_problems:
            lines.append("")
            lines.append(f"source problems ({len(self.source_problems)}), not converted:")
            lines.extend(f"  {p}" for p in self.source_problems[:20])
            if len(self.source_problems) > 20:
                lines.append(f"  ... and {len(self.source_problems) - 20} more")
        if self.pending:
            lines.append("")
            lines.append(f"{self.pending} session(s) were not finished: run the same command again to finish them")
        return "\n".join(lines)


def _fmt_table(header: list[str], rows: list[list[Any]], left: int = 2) -> str:
    """A plain-text table; the first `left` columns left-aligned, numbers right-aligned."""
    cells = [[str(h) for h in header]] + [["" if v is None else (f"{v:,.2f}" if isinstance(v, float) else f"{v:,}" if isinstance(v, int) else str(v)) for v in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    out = []
    for j, r in enumerate(cells):
        out.append("  ".join(c.ljust(w) if i < left else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip())
        if j == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


def _group_table(df: pl.DataFrame) -> str:
    """Sessions and hours by split and generalization, by status."""
    if df.height == 0:
        return "(no sessions)"
    d = df.with_columns(pl.col("generalization").fill_null("-"), pl.col("split").fill_null("?"), (pl.col("duration_s").fill_null(0.0) / 3600).alias("_h"))
    g = (
        d.group_by("split", "generalization")
        .agg(
            (pl.col("status") == "ok").sum().alias("ok"),
            (pl.col("status") == "failed").sum().alias("failed"),
            (pl.col("status") == "skipped").sum().alias("skipped"),
            (pl.col("status") == "pending").sum().alias("pending"),
            pl.col("_h").filter(pl.col("status") == "ok").sum().alias("hours"),
            pl.col("user").n_unique().alias("users"),
        )
        .with_columns(pl.col("split").replace_strict({"train": 0, "val": 1, "test": 2}, default=3).alias("_o"))
        .sort("_o", "generalization")
    )
    total_h = float(g["hours"].sum())
    hfmt = (lambda h: f"{h:,.2f}") if total_h >= 10 else (lambda h: f"{h:.4f}")
    rows = [[r["split"], r["generalization"], int(r["ok"]), int(r["failed"]), int(r["skipped"]), int(r["pending"]), hfmt(float(r["hours"])), int(r["users"])] for r in g.iter_rows(named=True)]
    tot = ["total", "", int(g["ok"].sum()), int(g["failed"].sum()), int(g["skipped"].sum()), int(g["pending"].sum()), hfmt(total_h), int(d["user"].n_unique())]
    rows.append(tot)
    if not any(r[5] for r in rows):
        header = ["split", "generalization", "ok", "failed", "skipped", "hours", "users"]
        rows = [r[:5] + r[6:] for r in rows]
    else:
        header = ["split", "generalization", "ok", "failed", "skipped", "pending", "hours", "users"]
    return _fmt_table(header, rows)


def _select(source, *, sessions=None, users=None, split=None, generalization=None) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(present rows, metadata rows without a file) of the selection."""
    from e2t.source import read_metadata, split_filter

    present = source.metadata
    full, _ = read_metadata(source.metadata_path) if source.metadata_path else (present, [])
    missing = full.filter(~pl.col("filename").is_in(present["filename"].to_list()))

    def sel(df: pl.DataFrame) -> pl.DataFrame:
        try:
            df = df.filter(split_filter(split, generalization))
        except ValueError as e:
            raise ConvertError(str(e)) from None
        if users:
            df = df.filter(pl.col("user").is_in(list(users)))
        if sessions:
            names = list(sessions)
            df = df.filter(pl.col("filename").is_in(names) | pl.col("session").is_in(names))
        return df

    present, missing = sel(present), sel(missing)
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
    for k, v in meta.items():
        if k in ("path", "filename", "start", "end"):
            continue
        if k in st.BASE_COLUMNS or k.startswith("held_out"):
            r[k] = v
    return r


def _open_target(dst: str, storage_options: dict | None, overwrite: bool) -> st.Location:
    try:
        loc = st.Location(dst, storage_options)
    except st.StoreError as e:
        raise ConvertError(str(e)) from None
    if loc.local and os.path.exists(loc.root) and not os.path.isdir(loc.root):
        raise ConvertError(f"{dst}: exists and is a file, not a store folder")
    attrs = st.read_root_attrs(loc)
    if attrs is None:
        if not loc.is_empty():
            raise ConvertError(f"{dst}: exists and is not an e2t store (no zarr.json with e2t attributes); choose another destination or empty it")
    elif overwrite:
        for name in loc.list_dir(""):
            if name != st.LOCK:
                loc.delete(name)
        attrs = None
    elif not str(attrs.get("format")) == st.FORMAT:
        raise ConvertError(f"{dst}: store format {attrs.get('format')!r}, this e2t writes {st.FORMAT!r}; use --overwrite to replace it")
    if attrs is None:
        st.create_root(loc)
    return loc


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
) -> ConvertReport:
    """Convert an emg2pose dataset folder (or a selection of it) into an e2t store.

    Resumable and idempotent: sessions whose group is complete with the same source
    checksum and parameters are not redone. `workers`: processes (default: the cores;
    0 converts in this process). `compute`: ``"module:function"`` replacing
    `e2t.tendon.compute_tendons` (for tests). `pool`: an object with `Pool`'s
    interface (``run(tasks, stop)`` yielding results, ``close(kill)``, and ``workers``
    or ``n_workers``) to use instead of local worker processes; it is closed at the end.
    `scheduler`: run the sessions on a Dask cluster instead (``tcp://host:port``, or
    ``local`` for a LocalCluster of `workers` processes; see `e2t.distributed`).
    `layout`: ``"compact"`` (default: smallest store) or ``"fast"`` (faster random
    windows when the data does not fit the loader's cache; docs/store.md).
    `joint_map`: ``"calibrated"`` (default), ``"identity"``, a joint-map file or a
    `JointMap` (docs/joint-map.md); its name and digest are in the parameters and hash.
    Returns a `ConvertReport`; its `exit_code` is non-zero if any session failed or was
    left unfinished.
    """
    from e2t.source import open_source

    t_start = time.perf_counter()
    src, dst = os.fspath(src), os.fspath(dst)
    cparams = conversion_params(preset, params, keep_bits, layout, joint_map)
    phash = st.params_hash(cparams)
    try:
        source = open_source(src)
    except SourceError as e:
        raise ConvertError(str(e)) from None
    present, missing = _select(source, sessions=sessions, users=users, split=split, generalization=generalization)
    if limit is not None:
        if limit < 0:
            raise ConvertError("--limit must be >= 0")
        present = present.head(limit)
        missing = missing.head(max(0, limit - present.height))
    report = ConvertReport(src=src, dst=dst)
    report.source_problems = [str(p) for p in source.problems if "metadata row has no file" not in p.message]
    if scheduler is not None and pool is None:
        from e2t.distributed import DaskPool

        pool = DaskPool(scheduler, workers)
    if pool is None:
        n_workers = default_workers() if workers is None else int(workers)
        n_workers = max(0, min(n_workers, present.height))
        # workers start now: they import and load MyoHand while this process plans; they
        # touch the store only when given a session, after the lock is taken
        pool = Pool(n_workers, {"parent_pid": os.getpid(), "compute": compute, "warm": None if compute else cparams}) if n_workers else None
    try:
        loc = _open_target(dst, storage_options, overwrite)
        with store_lock(loc):
            return _convert_locked(loc, source, present, missing, report, cparams, phash, pool, strict, progress, compute, t_start)
    finally:
        if pool is not None:
            pool.close(kill=True)  # no-op if already closed


def _convert_locked(loc, source, present, missing, report, cparams, phash, pool, strict, progress, compute, t_start) -> ConvertReport:
    st.remove_temp_files(loc)
    old = st.read_manifest(loc) if loc.exists(st.MANIFEST) else st.empty_manifest()
    old_rows = {r["filename"]: r for r in old.iter_rows(named=True)}
    names = present["filename"].to_list() + missing["filename"].to_list()
    report.names = names
    report.selected = len(names)
    markers = st.read_markers(loc, names)

    rows: dict[str, dict] = {}
    tasks: list[dict] = []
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
        }
        if marker is not None and marker.get("params_hash") == phash:
            msrc = marker.get("source") or {}
            known = dict(msrc)
            orow = old_rows.get(name)
            if orow and orow.get("status") == "ok" and orow.get("source_sha256") == msrc.get("sha256") and orow.get("params_hash") == phash:
                known.update(size=orow.get("source_size"), mtime_ns=orow.get("source_mtime_ns"))
            try:
                stt = os.stat(meta["path"])
                same = known.get("size") == stt.st_size and known.get("mtime_ns") == stt.st_mtime_ns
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
    manifest = st.merge_manifest(old, list(rows.values()))
    _write_manifest(loc, manifest)
    _check_free_space(loc, tasks, old)

    report.workers = 0
    tasks.sort(key=lambda t: -t["estimate"])  # longest first: the last ones to finish are short
    if tasks:
        report.workers = _run(loc, tasks, rows, report, old, pool, strict, progress)
        manifest = st.merge_manifest(old, list(rows.values()))
        _write_manifest(loc, manifest)
    report.manifest = manifest
    report.pending = sum(1 for n in names if rows.get(n, {}).get("status") == "pending")
    report.seconds = time.perf_counter() - t_start
    return report


def _write_manifest(loc: st.Location, manifest: pl.DataFrame) -> None:
    try:
        st.write_manifest(loc, manifest)
    except Exception as e:
        dest = destination_error(e)
        if dest is None:
            raise
        raise ConvertError(f"cannot write the manifest: {_destination_message(loc, dest)}") from None


STORE_RATIO_GUESS = 0.85
"""Stored bytes per source byte assumed before a store has converted sessions (measured
0.76-0.84, docs/store.md)."""


def _check_free_space(loc: st.Location, tasks: list[dict], old: pl.DataFrame) -> int | None:
    """Before converting: compare the destination's free space with the bytes the
    selection will need (its source sizes times the store's measured ratio, or
    `STORE_RATIO_GUESS`); warn when it will not fit. Returns the estimate (bytes)."""
    import shutil

    if not loc.local or not tasks:
        return None
    sizes = 0
    for t in tasks:
        with contextlib.suppress(OSError):
            sizes += os.stat(t["path"]).st_size
    ratio = STORE_RATIO_GUESS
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


def _pool_size(pool) -> int:
    w = getattr(pool, "workers", None)
    return len(w) if isinstance(w, list) else int(getattr(pool, "n_workers", 1) or 1)


def default_workers() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _run(loc, tasks, rows, report, old, pool, strict, progress) -> int:
    from tqdm import tqdm

    n_workers = 0 if pool is None else min(_pool_size(pool), len(tasks))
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
                st.write_session(loc, res["payload"])
                res["row"]["stored_bytes"] = res["payload"].attrs.get("stored_bytes")
            except Exception as e:
                with contextlib.suppress(Exception):
                    st.invalidate_session(loc, name)
                dest = destination_error(e)
                if dest is not None:
                    res, status = {"filename": name, "status": "destination", "error": _destination_message(loc, dest), "frames": 0}, "destination"
                else:
                    msg = f"{t['path']}: writing the session failed: {type(e).__name__}: {e}"
                    res = {"filename": name, "status": "failed", "error": msg, "row": st.manifest_row(t["row"], status="failed", error=msg, params=t["params"], phash=t["params_hash"]), "frames": 0}
                    status = "failed"
        if status == "destination":  # not the session's fault: it stays pending, the run stops
            if stop["why"] is None:
                stop["why"] = res["error"]
            bar.update(t["estimate"])
            return
        if status == "failed" and res.get("invalidate"):
            with contextlib.suppress(Exception):
                st.invalidate_session(loc, name)
        if status == "unchanged":
            row = dict(t["known_row"])
            row.update(source_size=res["source"]["size"], source_mtime_ns=res["source"]["mtime_ns"])
            rows[name] = row
            report.unchanged += 1
        elif status == "ok":
            rows[name] = res["row"]
            report.converted += 1
            report.frames += res["frames"]
        else:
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
                handle(run_task(t, compute=_load(t["compute"]) if t.get("compute") else None, loc=loc))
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


# ---------------------------------------------------------------------------
# validate


@dataclass
class ValidationReport:
    url: str
    problems: list[str] = field(default_factory=list)
    sessions_checked: int = 0
    arrays_checked: int = 0
    bytes_read: int = 0
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.problems

    def text(self) -> str:
        head = f"e2t validate: {self.url}: {self.sessions_checked} sessions, {self.arrays_checked} arrays, {self.bytes_read / 1e6:,.1f} MB read in {self.seconds:.1f} s"
        if self.ok:
            return head + "\nok: no problems"
        return head + f"\n{len(self.problems)} problem(s):\n" + "\n".join(f"  {p}" for p in self.problems)


def _check_session(loc: st.Location, row: dict, marker: dict, quick: bool, rep: ValidationReport) -> None:
    name = row["filename"]
    P = rep.problems.append
    where = f"sessions/{name}"
    if marker.get("params_hash") != row.get("params_hash"):
        P(f"{where}: parameter hash {marker.get('params_hash')} differs from the manifest's {row.get('params_hash')}")
    if (marker.get("source") or {}).get("sha256") != row.get("source_sha256"):
        P(f"{where}: source checksum in the group differs from the manifest's")
    try:
        want = json.loads(row.get("arrays") or "{}")
    except ValueError:
        P(f"{where}: the manifest's 'arrays' column is not valid JSON")
        return
    if not want:
        P(f"{where}: the manifest lists no arrays")
        return
    if want != marker.get("arrays"):
        P(f"{where}: the arrays listed in the manifest differ from those in the group's attributes")
    for need in (*st.SOURCE_ARRAYS, *st.TENDON_ARRAYS):
        if need not in want:
            P(f"{where}: the manifest lists no '{need}' array")
    try:
        g = loc.group(st.session_key(name), mode="r")
    except Exception as e:
        P(f"{where}: cannot open the group: {type(e).__name__}: {e}")
        return
    data: dict[str, np.ndarray] = {}
    for path, spec in want.items():
        try:
            a = g[path]
        except KeyError:
            P(f"{where}/{path}: array missing")
            continue
        except Exception as e:
            P(f"{where}/{path}: unreadable metadata: {type(e).__name__}: {e}")
            continue
        rep.arrays_checked += 1
        if list(a.shape) != list(spec["shape"]):
            P(f"{where}/{path}: shape {tuple(a.shape)}, the manifest says {tuple(spec['shape'])}")
            continue
        if str(a.dtype) != spec["dtype"]:
            P(f"{where}/{path}: dtype {a.dtype}, the manifest says {spec['dtype']}")
            continue
        if quick:
            continue
        try:
            x = np.asarray(a[...])
        except Exception as e:
            P(f"{where}/{path}: cannot read the data: {type(e).__name__}: {e}")
            continue
        rep.bytes_read += x.nbytes
        if st.array_sha256(x) != spec.get("sha256"):
            P(f"{where}/{path}: checksum mismatch (the data differ from what was written)")
        data[path] = x
    if quick:
        return
    samples, frames = row.get("samples"), row.get("frames")
    if "emg" in data and samples is not None and data["emg"].shape[0] != samples:
        P(f"{where}: emg has {data['emg'].shape[0]} samples, the manifest says {samples}")
    for k in ("emg", "joint_angles", "time"):
        if k in data and not np.all(np.isfinite(data[k])):
            P(f"{where}/{k}: NaN or inf values ({int(np.sum(~np.isfinite(data[k])))} of {data[k].size})")
    if "joint_angles" in data and "ik_valid" in data:
        from e2t.source import ik_valid

        if not np.array_equal(ik_valid(data["joint_angles"]), data["ik_valid"]):
            P(f"{where}/ik_valid: disagrees with the IK-failure rule applied to joint_angles")
        if row.get("ik_runs_start") is not None and list(st.runs_of(data["ik_valid"])) != [list(row["ik_runs_start"]), list(row["ik_runs_len"])]:
            P(f"{where}: the manifest's ik_runs disagree with ik_valid")
    if "tendon/valid" in data and samples is not None and row.get("tendon_runs_start") is not None:
        runs = st.runs_of(np.repeat(data["tendon/valid"], 4)[:samples])
        if list(runs) != [list(row["tendon_runs_start"]), list(row["tendon_runs_len"])]:
            P(f"{where}: the manifest's tendon_runs disagree with tendon/valid")
    if "time" in data and data["time"].size > 1 and not np.all(np.diff(data["time"]) > 0):
        P(f"{where}/time: not strictly increasing")
    valid = data.get("tendon/valid")
    if valid is not None:
        if frames is not None and valid.shape[0] != frames:
            P(f"{where}/tendon: {valid.shape[0]} frames, the manifest says {frames}")
        if samples is not None and valid.shape[0] != -(-samples // 4):
            P(f"{where}/tendon: {valid.shape[0]} frames for {samples} samples (expected {-(-samples // 4)})")
        for k in ("tendon/ctrl", "tendon/act", "tendon/joint_angles"):
            x = data.get(k)
            if x is None:
                continue
            nan = np.isnan(x).any(axis=1)
            bad_in = int(np.sum(nan & valid))
            if bad_in:
                P(f"{where}/{k}: NaN in {bad_in} valid frame(s)")
            bad_out = int(np.sum(~np.isnan(x).all(axis=1) & ~valid))
            if bad_out:
                P(f"{where}/{k}: values in {bad_out} masked frame(s) (expected NaN)")
            if not np.all(np.isfinite(x[valid])):
                P(f"{where}/{k}: inf values in valid frames")
            if k != "tendon/joint_angles" and valid.any() and (np.nanmin(x[valid]) < 0 or np.nanmax(x[valid]) > 1):
                P(f"{where}/{k}: values outside [0, 1]")
        status = data.get("tendon/status")
        if status is not None:
            from e2t.tendon import QP_STATUS

            if np.any(status >= len(QP_STATUS)):
                P(f"{where}/tendon/status: codes outside 0..{len(QP_STATUS) - 1}")
            masked = status == QP_STATUS.index("masked")
            if not np.array_equal(masked, ~valid):
                P(f"{where}/tendon/status: 'masked' frames differ from ~valid ({int(np.sum(masked != ~valid))} frames)")
        _check_keyframes(data, valid, f"{where}/tendon", P)


def _check_keyframes(data: dict, valid: np.ndarray, where: str, P) -> None:
    """The start states (e2t.simulate), when the session has them: frames inside valid
    runs, increasing, every run's first frame among them; states finite, one per frame."""
    kf = data.get("tendon/keyframe")
    if kf is None:
        return
    if np.any(kf < 0) or np.any(kf >= len(valid)):
        P(f"{where}/keyframe: frames outside 0..{len(valid) - 1}")
        return
    if np.any(np.diff(kf) <= 0):
        P(f"{where}/keyframe: not strictly increasing")
    if not valid[kf].all():
        P(f"{where}/keyframe: {int(np.sum(~valid[kf]))} keyframe(s) outside valid runs")
    starts, _ = st.runs_of(valid)
    if not np.isin(starts, kf).all():
        P(f"{where}/keyframe: the first frame of {int(np.sum(~np.isin(starts, kf)))} valid run(s) has no start state")
    for k in ("tendon/keyframe_qpos", "tendon/keyframe_qvel", "tendon/keyframe_act"):
        x = data.get(k)
        if x is None:
            P(f"{where}: {k.split('/', 1)[1]} missing beside keyframe")
        elif x.shape[0] != len(kf) or not np.all(np.isfinite(x)):
            P(f"{where}/{k.split('/', 1)[1]}: {x.shape[0]} rows for {len(kf)} keyframes, or NaN/inf values")
        elif k.endswith("act") and (x.min() < 0 or x.max() > 1):
            P(f"{where}/keyframe_act: activations outside [0, 1]")


def validate(url: str | os.PathLike, *, source: str | os.PathLike | None = None, quick: bool = False, storage_options: dict | None = None) -> ValidationReport:
    """Check a store: every ``ok`` session's group is complete, agrees with its manifest
    row (parameters, source checksum, arrays, shapes, dtypes), its data match their
    checksums (unless `quick`), no NaN outside masked frames; no group without a row;
    and, with `source`, that the source files still have the recorded checksums."""
    t0 = time.perf_counter()
    url = os.fspath(url)
    rep = ValidationReport(url=url)
    try:
        loc = st.Location(url, storage_options, read_only=True)
    except st.StoreError as e:
        rep.problems.append(str(e))
        return rep
    if st.read_root_attrs(loc) is None:
        rep.problems.append(f"{url}: not an e2t store (no zarr.json with e2t attributes at its root)")
        return rep
    try:
        man = st.read_manifest(loc)
    except st.StoreError as e:
        rep.problems.append(str(e))
        return rep
    P = rep.problems.append
    missing_cols = [c for c in ("filename", "status", "params_hash", "source_sha256", "arrays") if c not in man.columns]
    if missing_cols:
        P(f"{url}/{st.MANIFEST}: missing column(s) {missing_cols}")
        return rep
    dup = man.filter(pl.col("filename").is_duplicated())["filename"].unique().to_list()
    for n in dup:
        P(f"{st.MANIFEST}: filename {n!r} appears in more than one row")
    bad_status = man.filter(~pl.col("status").is_in(list(st.STATUSES)))
    for r in bad_status.iter_rows(named=True):
        P(f"{st.MANIFEST}: {r['filename']}: unknown status {r['status']!r}")
    groups = set(st.list_session_groups(loc))
    names = sorted(set(man["filename"].to_list()) | groups)
    markers = st.read_markers(loc, names)
    rows = {r["filename"]: r for r in man.iter_rows(named=True)}
    src_files: dict[str, str] = {}
    if source is not None:
        from e2t.source import open_source

        try:
            s = open_source(source)
            src_files = dict(zip(s.metadata["filename"].to_list(), s.metadata["path"].to_list()))
        except SourceError as e:
            P(f"--source: {e}")
    for name in names:
        row, marker = rows.get(name), markers.get(name)
        where = f"sessions/{name}"
        if row is None:
            P(f"{where}: group without a manifest row" + ("" if marker else " (and incomplete: left by an interrupted run)"))
            continue
        status = row["status"]
        if status == "ok":
            rep.sessions_checked += 1
            if marker is None:
                P(f"{where}: manifest says ok but the group is " + ("incomplete (interrupted write)" if name in groups else "missing"))
                continue
            _check_session(loc, row, marker, quick, rep)
            if source is not None and src_files:
                p = src_files.get(name)
                if p is None:
                    P(f"{where}: no source file for it under {source}")
                elif st.file_sha256(p) != row.get("source_sha256"):
                    P(f"{where}: the source file {p} has changed since conversion (checksum differs)")
        elif status == "pending":
            P(f"{where}: pending (a conversion was interrupted); run e2t convert again")
        elif marker is not None:
            P(f"{where}: manifest says {status} but a complete group exists")
        elif name in groups:
            P(f"{where}: manifest says {status} and a partial group is left")
    rep.seconds = time.perf_counter() - t0
    return rep


# ---------------------------------------------------------------------------
# info


def _quantiles(x: pl.Series, qs=(0.05, 0.5, 0.95)) -> list[float | None]:
    x = x.drop_nulls().drop_nans() if x.dtype.is_float() else x.drop_nulls()
    if x.len() == 0:
        return [None] * (len(qs) + 1)
    return [float(x.quantile(q, interpolation="linear")) for q in qs] + [float(x.max())]


def _measurement_lines(ok: pl.DataFrame) -> list[str]:
    """What the measured input did (noise, ranges, time): readable without ground truth."""
    if "noise_deg_median" not in ok.columns or ok["noise_deg_median"].is_null().all():
        return []
    lines = ["", "the measured input (no ground truth needed):"]
    rows = []
    for col, label in (
        ("noise_deg_median", "reference noise, median joint (deg)"),
        ("noise_deg_max", "reference noise, worst joint (deg)"),
        ("tracking_error_deg_median", "per-frame worst-joint departure, median (deg)"),
        ("tracking_error_deg_p99", "per-frame worst-joint departure, p99 (deg)"),
        ("out_of_range_fraction", "frames with a joint outside MyoHand's range"),
    ):
        if col in ok.columns and not ok[col].is_null().all():
            rows.append([label, *_quantiles(ok[col])])
    lines.append(_fmt_table(["figure", "p5", "median", "p95", "max"], rows, left=1))
    oor = {j: ok[f"out_of_range_{j}"].mean() for j in JOINT_NAMES if f"out_of_range_{j}" in ok.columns}
    top = sorted(((v, j) for j, v in oor.items() if v), reverse=True)[:5]
    if top:
        lines.append("joints most often outside MyoHand's range (share of valid frames): " + ", ".join(f"{j} {v:.1%}" for v, j in top))
    if "time_breaks" in ok.columns:
        holes = int(ok["time_holes"].sum() or 0)
        breaks = int(ok["time_breaks"].sum() or 0)
        if breaks:
            longest = float(ok["time_longest_hole_s"].max() or 0.0)
            missing = int(ok["time_missing_samples"].sum() or 0)
            n_sess = int((ok["time_breaks"] > 0).sum())
            lines.append(f"time: {holes} hole(s) ({missing:,} samples missing, the longest {longest * 1e3:.1f} ms) and {breaks - holes} repeated/backwards step(s) in {n_sess} session(s); runs were split there")
        else:
            lines.append("time: no holes, repeated or backwards timestamps")
    outl = int(ok["outliers"].sum() or 0) if "outliers" in ok.columns else 0
    lines.append(f"outlier samples replaced by the conditioning: {outl:,}")
    return lines


def info(url: str | os.PathLike, *, storage_options: dict | None = None, failures: int = 20) -> str:
    """What a person wants to see first: sessions and hours by split and generalization
    group, failures, the fidelity distribution, the parameters."""
    s = st.open_store(url, storage_options=storage_options)
    m = s.manifest
    lines = [f"e2t store {s.url}  ({s.attrs.get('format')}, created {s.attrs.get('created_at')} by {s.attrs.get('created_by')})"]
    counts = {k: 0 for k in st.STATUSES}
    for k, v in m.group_by("status").len().iter_rows():
        counts[k] = v
    ok = m.filter(pl.col("status") == "ok")
    hours = float(ok["duration_s"].sum() or 0) / 3600 if ok.height else 0.0
    size = int(ok["stored_bytes"].sum() or 0) if ok.height and "stored_bytes" in ok.columns else None
    src = int(ok["source_size"].sum() or 0) if ok.height else 0
    lines.append(
        f"{m.height} sessions: {counts['ok']} ok, {counts['failed']} failed, {counts['skipped']} skipped"
        + (f", {counts['pending']} pending (interrupted: run e2t convert again)" if counts["pending"] else "")
        + f"; {hours:,.2f} h converted, {ok['user'].n_unique() if ok.height else 0} users"
    )
    if size:
        ratio = f" = {size / src:.2f}x the {src / 1e9:,.3f} GB of their source files" if src else ""
        lines.append(f"stored: {size / 1e9:,.3f} GB in the ok sessions' groups{ratio}")
    lines.append("")
    lines.append(_group_table(m))
    if ok.height:
        lines.append("")
        lines.append(f"fidelity over {ok.height} ok sessions (tracking error of the achieved pose, degrees):")
        rows = []
        for col, label in (
            ("rms_deg_median", "median joint RMS"),
            ("rms_deg_max", "worst joint RMS"),
            ("thumb_rms_deg_max", "worst thumb joint RMS"),
            ("fingers_rms_deg_max", "worst finger joint RMS"),
            ("clipped_fraction", "clipped frames (fraction)"),
            ("valid_fraction", "simulated frames (fraction)"),
        ):
            if col in ok.columns:
                rows.append([label, *_quantiles(ok[col])])
        lines.append(_fmt_table(["figure", "p5", "median", "p95", "max"], rows, left=1))
        fs = int(ok["failed_solves"].sum() or 0) if "failed_solves" in ok.columns else 0
        sv = int(ok["solves"].sum() or 0) if "solves" in ok.columns else 0
        lines.append(f"QP solves: {sv:,}, failed: {fs:,}")
        lines.extend(_measurement_lines(ok))
        worst = ok.sort("rms_deg_max", descending=True, nulls_last=True).head(3)
        if worst.height and worst["rms_deg_max"][0] is not None:
            lines.append("worst sessions (worst joint RMS): " + ", ".join(f"{r['filename']} ({r['rms_deg_max']:.2f})" for r in worst.iter_rows(named=True) if r["rms_deg_max"] is not None))
        hashes = ok["params_hash"].unique().to_list()
        lines.append("")
        if len(hashes) == 1:
            prow = ok.row(0, named=True)
            lines.append(f"parameters ({hashes[0]}): {prow.get('params')}")
        else:
            lines.append(f"{len(hashes)} different parameter sets: " + ", ".join(f"{h} ({int((ok['params_hash'] == h).sum())} sessions)" for h in hashes))
        vers = ok["e2t_version"].unique().to_list()
        lines.append(f"e2t version(s): {', '.join(str(v) for v in vers)}")
    bad = m.filter(pl.col("status").is_in(["failed", "skipped"]))
    if bad.height:
        lines.append("")
        lines.append(f"failures and skips ({bad.height}):")
        for r in bad.head(failures).iter_rows(named=True):
            lines.append(f"  {r['status']}: {r['filename']}: {r['error']}")
        if bad.height > failures:
            lines.append(f"  ... and {bad.height - failures} more")
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# command line


def _bool(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {s!r}")


def _param_fields() -> list[tuple[str, type, Any, str]]:
    from e2t.tendon import Params

    out = []
    default = Params()
    for f in dataclasses.fields(Params):
        if f.name in ("preset", "ctrl_bits"):  # ctrl_bits follows --keep-bits
            continue
        v = getattr(default, f.name)
        typ = _bool if isinstance(v, bool) else type(v) if isinstance(v, (int, float, str)) else str
        out.append((f.name, typ, v, ""))
    return out


def _names(values: list[str] | None) -> list[str] | None:
    """--sessions/--users values: repeated, comma-separated, or @file with one a line."""
    if not values:
        return None
    out: list[str] = []
    for v in values:
        if v.startswith("@"):
            try:
                out.extend(line.strip() for line in Path(v[1:]).read_text().splitlines() if line.strip() and not line.startswith("#"))
            except OSError as e:
                raise ConvertError(f"{v[1:]}: cannot read the list: {e.strerror}") from None
        else:
            out.extend(x.strip() for x in v.split(",") if x.strip())
    return out


def _cmd_convert(args: argparse.Namespace) -> int:
    overrides = {name: getattr(args, f"p_{name}") for name, *_ in _param_fields() if getattr(args, f"p_{name}", None) is not None}
    rep = convert(
        args.src,
        args.dst,
        sessions=_names(args.sessions),
        users=_names(args.users),
        split=args.split,
        generalization=args.generalization,
        limit=args.limit,
        preset=args.preset,
        params=overrides,
        keep_bits=args.keep_bits,
        layout=args.layout,
        workers=args.workers,
        strict=args.strict,
        overwrite=args.overwrite,
        progress=not args.quiet,
        scheduler=args.scheduler,
        joint_map=args.joint_map,
    )
    print(rep.table())
    return rep.exit_code


def _cmd_validate(args: argparse.Namespace) -> int:
    rep = validate(args.dst, source=args.source, quick=args.quick)
    print(rep.text())
    return 0 if rep.ok else 1


def _cmd_info(args: argparse.Namespace) -> int:
    print(info(args.dst))
    return 0


def add_commands(subparsers) -> None:
    """Add ``convert``, ``validate`` and ``info`` to an argparse subparsers object."""
    from e2t.tendon import DEFAULT_PRESET, PRESETS

    c = subparsers.add_parser(
        "convert",
        help="convert an emg2pose dataset folder into an e2t (Zarr v3) store",
        description="Convert an emg2pose dataset folder into an e2t store. Resumable: run it again to finish "
        "or update (only sessions that are missing, or whose source or parameters changed, are converted).",
    )
    c.add_argument("src", help="emg2pose dataset folder (HDF5 files + metadata.csv)")
    c.add_argument("dst", help="store: a local path or an fsspec URL (file://, memory://, s3://, ...)")
    sel = c.add_argument_group("selection")
    sel.add_argument("--sessions", action="append", metavar="NAMES", help="file stems or session ids, comma-separated, repeatable, or @FILE")
    sel.add_argument("--users", action="append", metavar="USERS", help="user ids, comma-separated, repeatable, or @FILE")
    sel.add_argument("--split", choices=("train", "val", "test"))
    sel.add_argument("--generalization", choices=("user", "stage", "user_stage"), help="test-set group")
    sel.add_argument("--limit", type=int, help="at most this many sessions (the first of the selection)")
    tp = c.add_argument_group("tendon method")
    tp.add_argument("--preset", choices=sorted(PRESETS), default=DEFAULT_PRESET, help=f"default {DEFAULT_PRESET}")
    for name, typ, default, _ in _param_fields():
        tp.add_argument(f"--{name.replace('_', '-')}", dest=f"p_{name}", type=typ, default=None, metavar=type(default).__name__.upper(), help=f"(the preset's value unless given; track: {getattr(PRESETS[DEFAULT_PRESET], name)!r})")
    tp.add_argument("--layout", choices=st.LAYOUTS, default=st.DEFAULT_LAYOUT, help="array codecs: compact (default, smallest) or fast (EMG and joint angles uncompressed: random windows need no decoding, fastest when the data exceeds the loader cache; the store is ~1.5x larger; docs/store.md)")
    tp.add_argument("--joint-map", default="calibrated", metavar="calibrated|identity|FILE", help="emg2pose -> MyoHand joint map: calibrated (default, docs/joint-map.md), identity (the paper's public code) or a JSON file from e2t calibrate-joints")
    tp.add_argument("--keep-bits", type=int, default=st.DEFAULT_KEEP_BITS, help=f"mantissa bits kept in the float32 tendon outputs, 1..23 (default {st.DEFAULT_KEEP_BITS}; 23 = all)")
    run = c.add_argument_group("run")
    run.add_argument("--workers", type=int, default=None, help="worker processes (default: the cores; 0: in this process)")
    run.add_argument("--scheduler", default=None, metavar="ADDR", help="run on a Dask cluster: tcp://HOST:PORT of its scheduler, or 'local' (needs e2t[dask])")
    run.add_argument("--strict", action="store_true", help="stop at the first failure")
    run.add_argument("--overwrite", action="store_true", help="delete an existing e2t store at DST and start anew")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd_convert)

    v = subparsers.add_parser("validate", help="check an e2t store: completeness, shapes, dtypes, checksums, NaN")
    v.add_argument("dst", help="store path or URL")
    v.add_argument("--source", help="also check that the source files in this folder still match their checksums")
    v.add_argument("--quick", action="store_true", help="metadata only: do not read the arrays")
    v.set_defaults(func=_cmd_validate)

    i = subparsers.add_parser("info", help="summarise an e2t store: sessions and hours by split, failures, fidelity")
    i.add_argument("dst", help="store path or URL")
    i.set_defaults(func=_cmd_info)


def main_for_tests(argv: list[str] | None = None) -> int:
    """Run the e2t command line (`e2t.cli.main`) in this process."""
    from e2t.cli import main

    return main(argv)


if __name__ == "__main__":
    sys.exit(main_for_tests())
