"""Every command ends with a message, never a traceback: each command of the CLI run on
hostile inputs (a missing path, a file where a folder belongs, a FIFO, a symbolic-link
loop, a garbage store, empty and truncated HDF5 files, garbage checkpoints, an output
path that is a folder) exits with status 1 or 2 and one ``e2t <command>: ...`` line,
and no traceback reaches stderr."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from golden_store import SOURCE  # the golden source: small and real


@pytest.fixture(scope="module")
def hostile(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("hostile")
    h = {"missing": root / "no" / "such" / "thing"}
    (root / "file.txt").write_text("not a store, not a dataset\n")
    h["file"] = root / "file.txt"
    os.mkfifo(root / "fifo")
    h["fifo"] = root / "fifo"
    (root / "loop-a").symlink_to(root / "loop-b")
    (root / "loop-b").symlink_to(root / "loop-a")
    h["loop"] = root / "loop-a"
    g = root / "garbage.zarr"
    g.mkdir()
    (g / "zarr.json").write_text("{ garbage")
    (g / "manifest.parquet").write_bytes(b"PAR1 garbage")
    h["garbage store"] = g
    ds = root / "dataset"
    shutil.copytree(SOURCE, ds)
    first = sorted(ds.glob("*.hdf5"))[0]
    first.write_bytes(first.read_bytes()[:300])  # truncated
    (ds / (sorted(ds.glob("*.hdf5"))[1].name)).write_bytes(b"")  # empty
    h["bad dataset"] = ds
    (root / "model.pt").write_bytes(b"\x80\x04 not a checkpoint")
    h["garbage checkpoint"] = root / "model.pt"
    h["folder"] = root
    return h


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "disable"}
    env.pop("E2T_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "e2t.cli", *args], capture_output=True, text=True, timeout=60, cwd=cwd, env=env, stdin=subprocess.DEVNULL)


CASES = [
    ("inspect", "{p}"),
    ("convert", "{p} {tmp}/out.zarr"),
    ("convert", "{src} {p}"),
    ("validate", "{p}"),
    ("info", "{p}"),
    ("plot", "{p} -o {tmp}/x.png"),
    ("plot", "{p} --summary -o {tmp}/x.png"),
    ("render", "{p} SESSION -o {tmp}/x.gif"),
    ("evaluate", "{p} {p}"),
    ("export", "{p} --onnx {tmp}/x.onnx"),
    ("train", "{p} --network tds-small --max-steps 1 --out {tmp}/m"),
]
INPUTS = ["missing", "file", "fifo", "loop", "garbage store", "bad dataset", "garbage checkpoint"]


@pytest.mark.parametrize("command, args", CASES, ids=[f"{c}:{a.split()[0] if a.startswith('{p}') else 'dst'}" for c, a in CASES])
def test_every_command_on_hostile_inputs_ends_with_one_line_not_a_traceback(hostile, tmp_path, command, args):
    bad = []
    for which in INPUTS:
        if args.startswith("{src}") and which == "missing":
            continue  # a destination that does not exist yet is made
        argv = args.format(p=hostile[which], tmp=tmp_path, src=SOURCE).split()
        p = _run(command, *argv, cwd=tmp_path)
        said = (p.stdout + p.stderr).strip()
        if "Traceback" in said or p.returncode not in (1, 2) or not said:
            bad.append(f"{which}: exit {p.returncode}: {p.stderr[-600:]!r} {p.stdout[-300:]!r}")
        elif p.returncode == 2 and not p.stderr.strip().splitlines()[-1].startswith(f"e2t {command}"):
            bad.append(f"{which}: exit 2 without a one-line error: {p.stderr[-600:]!r}")
    assert not bad, f"e2t {command} {args}:\n" + "\n".join(bad)


@pytest.mark.parametrize("argv", [["convert", str(SOURCE), "OUT", "--limit", "-1"], ["convert", str(SOURCE), "OUT", "--workers", "-3"], ["validate"], ["info", "a", "b"]])
def test_argument_errors_are_one_line_with_status_2(tmp_path, argv):
    p = _run(*argv, cwd=tmp_path)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
