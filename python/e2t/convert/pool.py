"""The local worker pool of `e2t convert`: spawned processes, each converting one session
at a time (`e2t.convert.task.run_task`), that die with their parent, can be killed and
replaced, and load MyoHand while the driver plans."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections import deque
from multiprocessing.connection import wait as mp_wait
from typing import Any, Callable

import e2t.store as st
from e2t.convert.task import load_compute, split_params, run_task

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
            from e2t.tendon.params import Params
            from e2t.tendon.engine import engine

            preset, tendon, _ = split_params(init["warm"])
            engine(Params.preset_(preset, **tendon))


def _worker_main(conn, init: dict) -> None:
    _worker_init(init)
    compute = load_compute(init["compute"]) if init.get("compute") else None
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
        # one thread per worker: parallelism is across processes (BLAS/OpenMP pools would
        # oversubscribe). Results do not depend on it: each task pins its own thread pools
        # (e2t.convert.task.one_thread) and the conversion makes no BLAS call.
        # No GL in the workers (they never render): with MUJOCO_GL=osmesa, `import mujoco`
        # loads libOSMesa, which brings the system's libzstd into the global symbol scope,
        # and Blosc's own zstd calls then bind to that library: valid but other bytes
        # (measured: 216,002 instead of 217,659 for the same EMG chunk).
        saved = {k: os.environ.get(k) for k in (*_SINGLE_THREAD, "MUJOCO_GL")}
        for k, v in _SINGLE_THREAD.items():
            os.environ.setdefault(k, v)
        os.environ["MUJOCO_GL"] = "disable"
        try:
            return _Worker(self.ctx, self.init)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                elif k == "MUJOCO_GL":
                    os.environ[k] = v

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


def pool_size(pool) -> int:
    """How many workers a pool (e2t's `Pool` or a Dask client) runs."""
    w = getattr(pool, "workers", None)
    return len(w) if isinstance(w, list) else int(getattr(pool, "n_workers", 1) or 1)


def default_workers() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)
