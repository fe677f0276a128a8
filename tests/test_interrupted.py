"""Property test: a convert killed at any step, then run again, loses no converted
session (docs/store.md, "What is guaranteed").

A "step" is any call that changes the file system: ``open`` for writing, ``os.open``
with a write flag, ``mkdir``, ``rename``/``replace``/``link``, ``unlink``/``remove``/
``rmdir``/``rmtree`` and e2t's atomic exchange. The killed run (``--keep-bits 12`` over
a store converted with the defaults: every session is rewritten) is SIGKILLed just
before its k-th step; then a second run either fails for every session (a failing
computation with other parameters still) or converts with the killed run's parameters.
After it, every session has a complete group holding exactly one of the two versions
(the first conversion's or the killed run's), the manifest describes each group, every
reader returns the group's values, and `e2t validate` passes.

Hypothesis picks k (derandomized: the same steps in every CI run); all of them with
``E2T_PROPERTY_EXAMPLES`` at least the step count."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as hs  # noqa: E402
from test_store_faults import make_dataset, stem  # noqa: E402

from e2t import store as st  # noqa: E402
from e2t.convert.driver import convert, validate  # noqa: E402

HERE = Path(__file__).resolve().parent
EXAMPLES = int(os.environ.get("E2T_PROPERTY_EXAMPLES", "12"))

_KILLER = r"""
import builtins, io, os, shutil, signal, sys, threading
sys.path.insert(0, sys.argv[4])
at = int(sys.argv[3])
count = [0]
lock = threading.Lock()

def step(what):
    with lock:
        count[0] += 1
        if count[0] == at:
            os.kill(os.getpid(), signal.SIGKILL)

def wrap(mod, name, writes=None):
    f = getattr(mod, name)
    def g(*a, **k):
        if writes is None or writes(*a, **k):
            step(name)
        return f(*a, **k)
    setattr(mod, name, g)

def _mode_writes(file, mode="r", *a, **k):
    return any(c in mode for c in "wax+")
def _flags_write(path, flags, *a, **k):
    return bool(flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC))

for name in ("rename", "replace", "link", "unlink", "remove", "rmdir", "mkdir"):
    wrap(os, name)
wrap(shutil, "rmtree")
wrap(io, "open", _mode_writes)
wrap(builtins, "open", _mode_writes)
wrap(os, "open", _flags_write)

import e2t.store.write as w
wrap(w, "_rename_exchange")

from e2t.convert.driver import convert
if __name__ == "__main__":
    convert(sys.argv[1], sys.argv[2], workers=0, keep_bits=12, progress=False)
    print("steps", count[0])
"""


def _digest(store: Path) -> dict[str, str]:
    out = {}
    for name in (stem(0), stem(1)):
        s = st.open_store(store).session(name)
        out[name] = hashlib.sha256(b"".join(np.ascontiguousarray(np.asarray(a[...])).tobytes() for a in (s.tendon.ctrl, s.tendon.act, s.tendon.joint_angles))).hexdigest()
    return out


@pytest.fixture(scope="module")
def versions(tmp_path_factory):
    """The source, the store converted with the defaults (version A), the digests of
    version A and of version B (``keep_bits=12``), and the killed run's step count."""
    root = tmp_path_factory.mktemp("kill")
    src = make_dataset(root / "src", [stem(0), stem(1)], n=800)
    a = root / "a.zarr"
    assert convert(src, a, workers=0, progress=False).exit_code == 0
    b = root / "b.zarr"
    shutil.copytree(a, b)
    p = subprocess.run([sys.executable, "-c", _KILLER, str(src), str(b), "0", str(HERE)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    steps = int(p.stdout.split("steps")[-1])
    da, db = _digest(a), _digest(b)
    assert all(da[n] != db[n] for n in da)  # the killed run rewrites every session
    return src, a, da, db, steps


class _Versions(tuple):
    def __repr__(self) -> str:
        return "<store versions>"


def failing_compute(session, preset="track", **params):
    raise RuntimeError("this rerun's computation fails")


@pytest.mark.parametrize("rerun", ["fails", "succeeds"])
def test_a_convert_killed_at_any_step_then_rerun_loses_no_session(versions, rerun):
    src, a, da, db, steps = versions
    assert steps > 40, steps

    @settings(max_examples=min(EXAMPLES, steps), derandomize="E2T_PROPERTY_EXAMPLES" not in os.environ, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])  # fmt: skip
    @given(k=hs.integers(1, steps))
    def killed_at(k):
        with tempfile.TemporaryDirectory() as tmp:
            dst = Path(tmp) / "s.zarr"
            shutil.copytree(a, dst)
            p = subprocess.run([sys.executable, "-c", _KILLER, str(src), str(dst), str(k), str(HERE)], capture_output=True, text=True, timeout=300)
            assert p.returncode == -9, f"step {k}: the run was not killed ({p.returncode}): {p.stderr[-1500:]}"
            for name in (stem(0), stem(1)):
                assert st.read_markers(st.Location(str(dst)), [name])[name] is not None, f"killed at step {k}: {name} has no complete group"
            if rerun == "fails":
                rep = convert(src, dst, workers=0, keep_bits=10, progress=False, compute="test_interrupted:failing_compute")
                assert rep.converted == 0 and rep.failed == 2, rep.table()
            else:
                rep = convert(src, dst, workers=0, keep_bits=12, progress=False)
                assert rep.exit_code == 0, rep.table()
            got = _digest(dst)  # every reader: Store.session opens each, the manifest agreeing
            for name in (stem(0), stem(1)):
                assert got[name] in (da[name], db[name]), f"killed at step {k}: {name} holds neither version"
                if rerun == "succeeds":
                    assert got[name] == db[name]
            v = validate(dst)
            assert v.ok, f"killed at step {k}: {v.text()}"

    killed_at()
