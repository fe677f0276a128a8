"""Two source trees, alternating in one run: is a change to e2t's conversion or loader
free?

    git worktree add /tmp/e2t-old <commit>
    .venv/bin/python bench/bench_ab.py --old /tmp/e2t-old/python [--store STORE] [--rounds 5]

Each round runs, in a fresh process for each tree (old, new, then new, old in the next
round): a conversion of the same source in-process (`convert_s`: MyoHand's build, the
tendon loop, the writes), then on the store, the same random windows: dataset
construction, the first pass (sessions opened, chunks decoded: the checks at open are
in it), and the best of 3 warm passes (the cache holds the data). The compiled core
(`e2t._core`) is this tree's for both: only the Python differs. Reports the median of
each figure per tree and new / old.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]

_RUN = r"""
import json, sys, time, warnings, tempfile, os
import numpy as np
warnings.simplefilter("ignore")
from e2t.convert import convert  # (both layouts: a module before, a package re-exporting it now)
from e2t.loader import WindowDataset
store, window, reads, src = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
with tempfile.TemporaryDirectory() as tmp:
    c0 = time.perf_counter()
    assert convert(src, os.path.join(tmp, "s.zarr"), workers=0, progress=False).exit_code == 0
    c1 = time.perf_counter()
t0 = time.perf_counter()
ds = WindowDataset(store, window=window, fields=("emg", "joint_angles", "ctrl"))
t1 = time.perf_counter()
idx = np.random.default_rng(0).integers(0, len(ds), reads)
t2 = time.perf_counter()
for i in idx:
    ds[int(i)]
t3 = time.perf_counter()
warm = []
for _ in range(3):
    a = time.perf_counter()
    for i in idx:
        ds[int(i)]
    warm.append(time.perf_counter() - a)
print(json.dumps({"convert_s": c1 - c0, "construct_ms": 1e3 * (t1 - t0), "first_pass_ms": 1e3 * (t3 - t2), "warm_us_per_window": 1e6 * min(warm) / reads}))
"""


def _run(pythonpath: Path, store: Path, window: int, reads: int, src: Path) -> dict:
    core = next((HERE / "python" / "e2t").glob("_core*.so"))
    with tempfile.TemporaryDirectory() as tmp:  # the tree's Python with this tree's compiled core
        pkg = Path(tmp) / "e2t"
        subprocess.run(["cp", "-r", str(pythonpath / "e2t"), str(pkg)], check=True)
        for old in pkg.glob("_core*.so"):
            old.unlink()
        os.symlink(core, pkg / core.name)
        env = {**os.environ, "PYTHONPATH": tmp, "OMP_NUM_THREADS": "1"}
        p = subprocess.run([sys.executable, "-c", _RUN, str(store), str(window), str(reads), str(src)], capture_output=True, text=True, env=env, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old", type=Path, required=True, help="the other tree's python/ folder")
    ap.add_argument("--store", type=Path, default=None, help="a store to read (default: 6 synthetic sessions of 30 s)")
    ap.add_argument("--convert", type=Path, default=None, help="a source to convert (default: 2 synthetic sessions of 10 s)")
    ap.add_argument("--window", type=int, default=2000)
    ap.add_argument("--reads", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        store = a.store
        if store is None:
            from e2t.convert.driver import convert
            from e2t.source.synth import synthesize

            synthesize(Path(tmp) / "src", sessions=6, seconds=30.0, seed=0, progress=False)
            store = Path(tmp) / "store.zarr"
            convert(Path(tmp) / "src", store, workers=0, progress=False)
        src = a.convert
        if src is None:
            from e2t.source.synth import synthesize

            src = Path(tmp) / "convert-src"
            synthesize(src, sessions=2, seconds=10.0, seed=1, progress=False)
        res: dict[str, list[dict]] = {"old": [], "new": []}
        for r in range(a.rounds):
            for tree in (("old", "new") if r % 2 == 0 else ("new", "old")):
                res[tree].append(_run(a.old if tree == "old" else HERE / "python", store, a.window, a.reads, src))
    print(f"{'figure':<22} {'old':>10} {'new':>10} {'new/old':>8}   (median of {a.rounds} rounds, window {a.window}, {a.reads} random windows)")
    for k in res["old"][0]:
        o, n = (statistics.median(x[k] for x in res[t]) for t in ("old", "new"))
        print(f"{k:<22} {o:>10.2f} {n:>10.2f} {n / o:>8.3f}")


if __name__ == "__main__":
    main()
