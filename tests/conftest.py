from __future__ import annotations

import http.server
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from e2t.source.synth import synthesize

STEM = "2022-12-06-1670313600-e3096-cv-emg-pose-train@2-recording-9_left"


@pytest.fixture(scope="session")
def synth_dir(tmp_path_factory) -> Path:
    """A small synthetic dataset (5 sessions of 3 s), made once per test run."""
    out = tmp_path_factory.mktemp("synth") / "src"
    synthesize(out, sessions=5, seconds=3.0, seed=7, progress=False)
    return out


@pytest.fixture(scope="session")
def synth_store(synth_dir, tmp_path_factory) -> Path:
    """`synth_dir` converted into an e2t store (splits train, val, test), once per test
    run. Do not modify it: copy it."""
    from e2t.convert.driver import convert

    dst = tmp_path_factory.mktemp("synth_store") / "store.zarr"
    assert convert(synth_dir, dst, workers=0, progress=False).failed == 0
    return dst


@pytest.fixture
def dataset(synth_dir, tmp_path) -> Path:
    """A private, modifiable copy of the synthetic dataset."""
    dst = tmp_path / "src"
    shutil.copytree(synth_dir, dst)
    return dst


def write_h5(path: Path, n: int = 400, *, angle_dtype="<f4", emg_dtype="<f4", time_dtype="<f8", fields=None,
             emg_shape=(16,), angle_shape=(20,), attrs=None, time=None, mutate=None) -> Path:
    """A session file in emg2pose's layout, with knobs to break it."""
    names = fields or ("time", "joint_angles", "emg")
    spec = {"time": (time_dtype, ()), "joint_angles": (angle_dtype, angle_shape), "emg": (emg_dtype, emg_shape)}
    dtype = np.dtype([(k, spec[k][0], spec[k][1]) if spec[k][1] else (k, spec[k][0]) for k in names])
    rec = np.zeros(n, dtype=dtype)
    rng = np.random.default_rng(0)
    if "time" in names:
        rec["time"] = time if time is not None else 1670313600.0 + 36000 + np.arange(n) / 2000.0
    if "joint_angles" in names:
        rec["joint_angles"] = rng.uniform(0.1, 1.0, (n, *angle_shape))
    if "emg" in names:
        rec["emg"] = rng.standard_normal((n, *emg_shape))
    if mutate is not None:
        mutate(rec)
    base = {
        "filename": path.stem,
        "session": path.stem.split("-recording-")[0],
        "stage": "FingerTaps",
        "user": "abc123",
        "side": path.stem.rsplit("_", 1)[-1],
        "sample_rate": 2000.0,
        "num_channels": np.int64(16),
        "start": float(rec["time"][0]) if "time" in names and n else 0.0,
        "end": float(rec["time"][-1]) if "time" in names and n else 0.0,
    }
    base.update(attrs or {})
    with h5py.File(path, "w") as f:
        g = f.create_group("emg2pose")
        g.create_dataset("timeseries", data=rec)
        for k, v in base.items():
            if v is not None:
                g.attrs[k] = v
    return path


class RangeHandler(http.server.SimpleHTTPRequestHandler):
    """A static file server on a folder (``functools.partial(RangeHandler,
    directory=...)``) that honours byte ranges, as object storage, nginx or a CDN do:
    ``bytes=a-b``, ``bytes=a-`` and ``bytes=-n``. Quiet."""

    def log_message(self, *args):
        pass

    def send_head(self):
        rng = self.headers.get("Range")
        path = self.translate_path(self.path)
        if not rng or not os.path.isfile(path):
            return super().send_head()
        size = os.path.getsize(path)
        a, b = rng.split("=", 1)[1].split("-")
        start, end = (max(0, size - int(b)), size - 1) if a == "" else (int(a), min(int(b) if b else size - 1, size - 1))
        f = open(path, "rb")  # noqa: SIM115 (closed by the server)
        f.seek(start)
        self.send_response(206)
        self.send_header("Content-Type", "application/octet-stream")
        self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.send_header("Content-Length", str(end - start + 1))
        self.end_headers()
        self._left = end - start + 1
        return f

    def copyfile(self, source, outputfile):
        n = getattr(self, "_left", None)
        if n is None:
            return super().copyfile(source, outputfile)
        outputfile.write(source.read(n))


@pytest.fixture(scope="module")
def ns():
    """emg2pose's own package (tests/emg2pose_oracle.py), or the test skips saying why it
    cannot be imported."""
    from emg2pose_oracle import oracle

    got, why = oracle()
    if got is None:
        pytest.skip(why)
    return got
