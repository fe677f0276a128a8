"""`e2t convert --scheduler`: the conversion's per-session tasks on a Dask cluster.

The driver (the `e2t convert` process) plans the work exactly as a local run does, then
submits one task per session to Dask instead of its own process pool; results come back
as they finish and are handled by the same code (manifest rows, progress, summary). The
guarantees are the local run's: a session is written atomically with its completeness
marker last (a task killed halfway leaves nothing that looks complete), a failing
session becomes a ``failed`` row, the manifest is written from the results, and a rerun
resumes. A worker that dies mid-task: Dask reschedules the task on another worker
(tasks are idempotent); a task that kills workers repeatedly (Dask's `KilledWorker`)
becomes a failed row naming the file.

Workers compute with `e2t.tendon.loop.compute_tendons`, which builds MyoHand once per worker
process and reuses it. Sources and the store must be reachable from every worker under
the same path or URL (a shared filesystem, or object storage via fsspec).

Dask is an optional dependency: ``pip install 'e2t[dask]'``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from e2t.errors import SchedulerError


def _require_distributed():
    try:
        import distributed
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise SchedulerError("--scheduler needs Dask: pip install 'e2t[dask]' (dask and distributed)") from None
    return distributed


def _task(task: dict) -> dict:
    """Runs on a Dask worker: the same per-session unit as a local worker's."""
    import warnings

    warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
    from e2t.convert.task import load_compute, run_task

    compute = load_compute(task["compute"]) if task.get("compute") else None
    return run_task(task, compute=compute)


class DaskPool:
    """The interface of `e2t.convert.pool.Pool` (run / pending / close) over a Dask client.

    `scheduler`: ``tcp://host:port`` of a running scheduler, or ``local`` to start a
    `LocalCluster` of `workers` single-threaded worker processes on this machine.
    """

    def __init__(self, scheduler: str, workers: int | None = None, *, retries: int = 3, timeout: float = 30.0):
        distributed = _require_distributed()
        self.cluster = None
        self.client = None
        try:
            if scheduler == "local":
                import os

                n = workers or os.cpu_count() or 1
                self.cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
                self.client = distributed.Client(self.cluster, timeout=timeout)
            else:
                self.client = distributed.Client(scheduler, timeout=timeout)
        except OSError as e:
            raise SchedulerError(f"cannot connect to the Dask scheduler {scheduler!r}: {e}") from None
        self.retries = retries
        self.futures: dict = {}
        self.tasks: dict = {}

    @property
    def n_workers(self) -> int:
        return len(self.client.scheduler_info().get("workers", {}))

    def run(self, tasks: list[dict], stop: Callable[[], bool] = lambda: False):
        distributed = _require_distributed()
        # one worker thread per task: the tendon loop is single-threaded and holds the GIL
        for t in tasks:
            key = f"e2t-convert-{t['filename']}-{t['params_hash'][:12]}-{time.time_ns()}"
            fut = self.client.submit(_task, t, key=key, pure=False, retries=self.retries)
            self.futures[fut.key] = fut
            self.tasks[fut.key] = t
        for fut in distributed.as_completed(list(self.futures.values())):
            t = self.tasks.pop(fut.key)
            self.futures.pop(fut.key, None)
            try:
                res = fut.result()
            except Exception as e:  # KilledWorker, a lost scheduler, ...
                res = _failed(t, f"{t['path']}: the Dask task failed: {type(e).__name__}: {e}")
            yield res
            if stop():
                break

    def pending(self) -> list[dict]:
        return list(self.tasks.values())

    def close(self, kill: bool = False) -> None:
        if self.client is None:
            return
        for fut in list(self.futures.values()):
            fut.cancel()
        self.futures.clear()
        self.client.close()
        self.client = None
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None


def _failed(t: dict, msg: str) -> dict:
    import e2t.store as st

    row = st.manifest_row(t["row"], status="failed", error=msg, source={"path": t["path"]}, params=t["params"], phash=t["params_hash"])
    return {"filename": t["filename"], "status": "failed", "error": msg, "row": row, "frames": 0, "seconds": 0.0}
