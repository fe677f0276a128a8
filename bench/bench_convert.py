"""Benchmark: `e2t convert` with 1 and 2 worker processes, in the same run.

    .venv/bin/python bench/bench_convert.py [--sessions 48] [--seconds 20] [--repeat 2] [--work DIR]

Synthesises an emg2pose-format dataset (kept in --work for the next run), converts it
into a fresh store with --workers 1 and --workers 2, alternating, `--repeat` times each,
and prints wall times, model frames/s and the speedup (best of each). Wall time includes
everything a user waits for: spawning the workers, loading MyoHand in each, reading,
checksumming, computing and writing.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path


def _kernel(args) -> float:
    """compute_tendons on one session, `k` times after a warm-up: seconds."""
    path, k = args
    import warnings

    warnings.filterwarnings("ignore")
    import e2t
    from e2t.tendon.loop import compute_tendons

    s = e2t.read_session(path)
    compute_tendons(s)
    t = time.perf_counter()
    for _ in range(k):
        compute_tendons(s)
    return time.perf_counter() - t


def ceiling(path: str, k: int = 3) -> tuple[float, float, float]:
    """The machine's own limit for this work: the same compute_tendons loop in one
    process alone, then in two processes at once. Returns (alone s, together s, ratio)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        pool.map(time.sleep, [0.2, 0.2])
        alone = pool.map(_kernel, [(path, k)])[0]
        both = pool.map(_kernel, [(path, k), (path, k)])
    together = max(both)
    return alone, together, 2 * alone / together


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=48)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--work", default=None, help="folder for the dataset and stores (default: a temporary one)")
    args = ap.parse_args(argv)

    from e2t.convert.driver import convert
    from e2t.source.synth import synthesize

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="e2t-bench-convert-"))
    src = work / f"src-{args.sessions}x{args.seconds:g}s"
    if not (src / "metadata.csv").exists():
        t = time.perf_counter()
        synthesize(src, sessions=args.sessions, seconds=args.seconds, seed=11, progress=False)
        print(f"synthesised {args.sessions} sessions of {args.seconds:g} s in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    best: dict[int, float] = {}
    busy_best: dict[int, float] = {}
    work_best: dict[int, float] = {}  # summed per-session conversion time
    frames = 0
    rows = []
    for r in range(args.repeat):
        for w in args.workers if r % 2 == 0 else list(reversed(args.workers)):
            dst = work / f"store-w{w}.zarr"
            shutil.rmtree(dst, ignore_errors=True)
            t = time.perf_counter()
            rep = convert(src, dst, workers=w, progress=False)
            dt = time.perf_counter() - t
            assert rep.exit_code == 0, rep.table()
            frames = rep.frames
            busy = rep.busy_seconds / (w * dt)
            rows.append((r, w, dt, rep.frames / dt, busy))
            if dt < best.get(w, float("inf")):
                best[w] = dt
                busy_best[w] = busy
                work_best[w] = rep.busy_seconds
            print(f"run {r}: {w} worker(s): {dt:.2f} s, {rep.frames / dt:,.0f} frames/s, workers busy {busy:.0%} of the wall time", file=sys.stderr)
    first = sorted(src.glob("*.hdf5"))[0]
    alone, together, lim = ceiling(str(first))
    print(f"\n`e2t convert` of {args.sessions} synthetic sessions of {args.seconds:g} s ({frames:,} model frames), best of {args.repeat}:\n")
    print("| workers | wall time (s) | model frames/s | speedup vs 1 | workers busy | speedup without start-up |")
    print("| --- | --- | --- | --- | --- | --- |")
    w0 = min(best)
    base = best[w0]
    for w in sorted(best):
        steady = (work_best[w0] / w0) / (work_best[w] / w)
        print(f"| {w} | {best[w]:.2f} | {frames / best[w]:,.0f} | {base / best[w]:.2f}x | {busy_best[w]:.0%} | {steady:.2f}x |")
    print(
        "\n'workers busy': the time the workers spent converting sessions / (workers x wall time); the rest is "
        "start-up (spawning, imports, loading MyoHand: about 1.5 s per run, whatever its size) and the tail. "
        "'without start-up': the same ratio of time spent converting, per worker."
    )
    print(
        f"\nThis machine's ceiling, same run: compute_tendons x3 on one session takes {alone:.2f} s in one process alone "
        f"and {together:.2f} s in each of two processes at once: two processes do {lim:.2f}x the work of one."
    )
    if not args.work:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
