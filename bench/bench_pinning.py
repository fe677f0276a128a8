"""Benchmark: what making conversion thread- and CPU-independent costs, in the same run.

    .venv/bin/python bench/bench_pinning.py [--sessions 2] [--seconds 10] [--repeat 3]

"after" is e2t as it is: each session converted under `threadpool_limits(1)`
(`e2t.convert.task.one_thread`) and the joint map applied and inverted in a fixed order
without BLAS (`e2t.hand.myohand._apply`, `_inverse`). "before" puts back what was there: no
thread limit and the joint map by numpy's BLAS (``x @ A.T``, ``np.linalg.inv``).
Converts the same synthetic source in-process (workers=0), alternating, `--repeat`
times each, and prints the best wall times and their ratio; then the joint map alone on
one 20 s session at 2 kHz (40,000 x 20), both ways.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def before():
    """The code of before the pinning, patched in."""
    from e2t.hand import myohand
    from e2t.convert import task as session_task

    saved = (myohand.JointMap.to_myohand, myohand.JointMap.to_emg2pose, session_task.one_thread)
    myohand.JointMap.to_myohand = lambda self, a: np.asarray(a, dtype=np.float64) @ self.A.T + self.b
    myohand.JointMap.to_emg2pose = lambda self, q: (np.asarray(q, dtype=np.float64) - self.b) @ np.linalg.inv(self.A).T
    session_task.one_thread = contextlib.nullcontext
    try:
        yield
    finally:
        myohand.JointMap.to_myohand, myohand.JointMap.to_emg2pose, session_task.one_thread = saved


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    import warnings

    warnings.filterwarnings("ignore")
    from e2t.convert.driver import convert
    from e2t.hand.myohand import JointMap
    from e2t.source.synth import synthesize

    work = Path(tempfile.mkdtemp(prefix="e2t-bench-pinning-"))
    try:
        src = work / "src"
        synthesize(src, sessions=args.sessions, seconds=args.seconds, seed=5, progress=False)
        convert(src, work / "warm.zarr", workers=0, progress=False)  # MyoHand loaded, caches warm
        best = {"before": float("inf"), "after": float("inf")}
        frames = 0
        for r in range(args.repeat):
            for name in ("before", "after") if r % 2 == 0 else ("after", "before"):
                dst = work / f"{name}.zarr"
                shutil.rmtree(dst, ignore_errors=True)
                ctx = before() if name == "before" else contextlib.nullcontext()
                with ctx:
                    t = time.perf_counter()
                    rep = convert(src, dst, workers=0, progress=False)
                    dt = time.perf_counter() - t
                assert rep.exit_code == 0, rep.table()
                frames = rep.frames
                best[name] = min(best[name], dt)
                print(f"run {r}: {name}: {dt:.2f} s, {rep.frames / dt:,.0f} model frames/s", file=sys.stderr)

        jm = JointMap.default()
        x = np.random.default_rng(0).uniform(-1, 1, (40_000, 20))
        timing = {}
        for name, f in (("BLAS", lambda: x @ jm.A.T + jm.b), ("fixed order", lambda: jm.to_myohand(x))):
            f()
            t = time.perf_counter()
            for _ in range(20):
                f()
            timing[name] = (time.perf_counter() - t) / 20
    finally:
        shutil.rmtree(work, ignore_errors=True)

    print(f"\nIn-process conversion of {args.sessions} synthetic sessions of {args.seconds:g} s ({frames:,} model frames), best of {args.repeat}:\n")
    print("| code | wall time (s) | model frames/s |")
    print("| --- | --- | --- |")
    for name in ("before", "after"):
        print(f"| {name} | {best[name]:.2f} | {frames / best[name]:,.0f} |")
    print(f"\nafter / before wall time: {best['after'] / best['before']:.3f}")
    print(f"joint map on 40,000 x 20: BLAS {timing['BLAS'] * 1e3:.2f} ms, fixed order {timing['fixed order'] * 1e3:.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
