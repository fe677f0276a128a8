"""`e2t convert --scheduler`: the conversion on a real Dask cluster (a scheduler and two
workers started here on 127.0.0.1), with one worker killed during the run."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pytest

distributed = pytest.importorskip("distributed")

from store_digest import differences, store_digest  # noqa: E402

from e2t.convert.driver import convert, validate  # noqa: E402
from e2t.source.synth import synthesize  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask_bin(name: str) -> str:
    exe = Path(sys.executable).with_name(name)
    if not exe.exists():
        pytest.skip(f"no {name} next to {sys.executable}")
    return str(exe)


@pytest.fixture
def cluster(tmp_path):
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    log = open(tmp_path / "dask.log", "w")
    procs = [subprocess.Popen([_dask_bin("dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"], stdout=log, stderr=log, env=env)]
    workers = []
    for k in range(2):
        workers.append(subprocess.Popen([_dask_bin("dask"), "worker", addr, "--nthreads", "1", "--nworkers", "1", "--no-dashboard", "--name", f"w{k}", "--no-nanny"], stdout=log, stderr=log, env=env))
    procs += workers
    client = None
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                client = distributed.Client(addr, timeout=5)
                if len(client.scheduler_info()["workers"]) == 2:
                    break
            except OSError:
                pass
            time.sleep(0.5)
        else:
            pytest.fail("the Dask cluster did not come up: " + (tmp_path / "dask.log").read_text()[-2000:])
        yield addr, client, workers
    finally:
        if client is not None:
            client.close()
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


@pytest.fixture
def src(tmp_path):
    root = tmp_path / "src"
    synthesize(root, sessions=6, seconds=2.0, seed=21, progress=False)
    return root


def test_convert_on_a_cluster_survives_a_dead_worker(cluster, src, tmp_path):
    addr, client, workers = cluster
    dst = tmp_path / "store.zarr"

    # kill one worker as soon as it has started a task
    killed = {}

    def killer():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and "pid" not in killed:
            proc = client.run_on_scheduler(lambda dask_scheduler: {w.name: len(w.processing) for w in dask_scheduler.workers.values()})
            if proc.get("w0", 0) > 0:
                workers[0].send_signal(signal.SIGKILL)
                killed["pid"] = workers[0].pid
            time.sleep(0.05)

    import threading

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    rep = convert(src, dst, scheduler=addr, progress=False)
    t.join(timeout=5)
    assert killed, "the worker was killed during the run"
    m = pl.read_parquet(dst / "manifest.parquet")
    assert rep.failed == 0, rep.failures
    assert m.height == 6 and set(m["status"]) == {"ok"}
    assert validate(dst).ok

    # a rerun resumes: nothing to do
    again = convert(src, dst, scheduler=addr, progress=False)
    assert again.converted == 0 and again.up_to_date == 6


def test_local_scheduler_matches_the_in_process_run_bitwise(src, tmp_path):
    """A Dask local cluster (its nanny gives each worker one BLAS/OpenMP thread) and the
    in-process run (this process's thread settings; 2 OpenBLAS threads on a 2-core
    machine unless told otherwise): the same store arrays, byte for byte, and the same
    manifest numbers. (Once the 9th digit of rms_deg_median differed on a 2-core AVX2
    machine: the joint map's BLAS product depended on the thread count.)"""
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    convert(src, a, workers=0, progress=False)
    convert(src, b, scheduler="local", workers=2, progress=False)
    da, db = store_digest(a), store_digest(b)
    assert sum(k.endswith("tendon/ctrl") for k in da) == 6
    assert not differences(da, db), differences(da, db)[:8]
    assert validate(b).ok
    shutil.rmtree(a)


def test_unreachable_scheduler_is_a_clear_error(src, tmp_path, monkeypatch):
    import functools

    import e2t.convert.dask
    from e2t.errors import E2TError

    # the client's connect timeout (30 s by default) cut to 2 s: the error is the same, the wait shorter
    init = e2t.convert.dask.DaskPool.__init__
    monkeypatch.setattr(e2t.convert.dask.DaskPool, "__init__", functools.partialmethod(init, timeout=2.0))
    with pytest.raises(E2TError, match="Dask scheduler"):
        convert(src, tmp_path / "x.zarr", scheduler=f"tcp://127.0.0.1:{_free_port()}", progress=False)
