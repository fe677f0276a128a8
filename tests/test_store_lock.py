"""The store's writer lock (e2t.store.lock) holds: never two holders at once, from a
clean start or from a lock file left by a killed holder, whatever the timing; a clear
error, not a traceback or a stray file, where it cannot be made."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from e2t import store as st

_RACER = r"""
import os, sys, time
import e2t.store as st
root, until = sys.argv[1], float(sys.argv[2])
loc = st.Location(root)
got = clashes = 0
while time.time() < until:
    try:
        with st.store_lock(loc):
            try:
                os.mkdir(os.path.join(root, "inside"))  # fails if another holder is inside
            except FileExistsError:
                clashes += 1
                continue
            got += 1
            time.sleep(0.002)
            os.rmdir(os.path.join(root, "inside"))
    except st.StoreLocked:
        pass
print(got, clashes)
"""


@pytest.mark.parametrize("start", ["clean", "left by a killed holder"])
def test_never_two_holders_at_once(tmp_path, start):
    root = tmp_path / "store"
    root.mkdir()
    if start != "clean":  # a holder killed mid-run: the file stays, with its (dead) holder's name
        p = subprocess.Popen([sys.executable, "-c", "import sys, time, e2t.store as st; cm = st.store_lock(st.Location(sys.argv[1])); cm.__enter__(); print(1, flush=True); time.sleep(60)", str(root)], stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "1"
        p.kill()
        p.wait()
        assert (root / st.LOCK).read_text().startswith("{")
    until = time.time() + 4.0
    procs = [subprocess.Popen([sys.executable, "-c", _RACER, str(root), str(until)], stdout=subprocess.PIPE, text=True) for _ in range(6)]
    results = [tuple(map(int, p.communicate(timeout=60)[0].split())) for p in procs]
    assert sum(c for _, c in results) == 0, results
    assert sum(g for g, _ in results) >= 20, results  # the lock was taken, often, by many
    assert sum(g > 0 for g, _ in results) >= 2, results


def test_the_same_process_cannot_take_it_twice(tmp_path):
    loc = st.Location(str(tmp_path / "s"))
    with st.store_lock(loc):
        with pytest.raises(st.StoreLocked, match=rf"pid {os.getpid()} on .*holding it since"):
            with st.store_lock(loc):
                pass
    with st.store_lock(loc):  # released
        pass


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes whatever the permissions")
def test_a_read_only_destination_is_a_clear_error_and_leaves_no_file(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(st.StoreError, match=r"cannot open the store's lock file .*permission denied"):
            with st.store_lock(st.Location(str(ro / "s.zarr"))):
                pass
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


def test_a_lock_file_that_is_a_link_is_refused(tmp_path):
    root = tmp_path / "s"
    root.mkdir()
    target = tmp_path / "elsewhere"
    target.write_text("not e2t's")
    (root / st.LOCK).symlink_to(target)
    with pytest.raises(st.StoreError, match="symbolic link"):
        with st.store_lock(st.Location(str(root))):
            pass
    assert target.read_text() == "not e2t's"


def test_read_only_file_system(tmp_path):
    """EROFS, as a read-only mount gives it (emulated with a file system that refuses
    opens for writing: /proc's files)."""
    loc = st.Location("/proc/self")
    with pytest.raises(st.StoreError, match=r"/proc/self: cannot open the store's lock file"):
        with st.store_lock(loc):
            pass
    assert not Path("/proc/self", st.LOCK).exists()
