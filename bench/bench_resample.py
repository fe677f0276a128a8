"""Throughput of e2t._core.resample against scipy.signal.resample_poly, same run.

A 16-channel, 10-minute, 2 kHz float64 signal (1.2 M frames), resampled 4:1 down
(2000 -> 500 Hz) and 1:4 up (500 -> 2000 Hz, i.e. the same array read as 500 Hz).
Rows:
- e2t resample          one-shot, default filter (80 dB, transition 0.2: 207 taps)
- e2t Resampler         streaming in 2000-frame blocks, same filter
- scipy default         resample_poly(x, up, down, axis=0): Kaiser beta=5, 81 taps,
                        zero padding (a shorter, weaker filter: less work per sample)
- scipy same filter     resample_poly(..., window=our taps / up, padtype="antireflect"):
                        the same operator as ours (outputs agree to ~1e-14)
Times are the best of --repeat runs, one thread. "Mch/s" counts input channel-samples
per second; "vs scipy" is scipy default's time divided by the row's time.

    .venv/bin/python bench/bench_resample.py [--minutes 10] [--channels 16] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time
from typing import Callable

import numpy as np
import scipy.signal as ss  # type: ignore[import-untyped]

from e2t import _core


def best_time(fn: Callable[[], np.ndarray], repeat: int) -> tuple[float, np.ndarray]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
        if best > 30.0:
            break
    assert out is not None
    return best, out


def streaming(x: np.ndarray, up: int, down: int, block: int) -> np.ndarray:
    r = _core.Resampler(x.shape[1], up, down)
    parts = [r.process(x[i : i + block]) for i in range(0, len(x), block)]
    parts.append(r.finish())
    return np.concatenate(parts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--rate", type=float, default=2000.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--block", type=int, default=2000)
    args = ap.parse_args()

    n = int(args.minutes * 60 * args.rate)
    c = args.channels
    rng = np.random.default_rng(0)
    x = rng.standard_normal((n, c)).cumsum(axis=0) * 1e-2  # smooth-ish, float64, C order
    print(f"signal: {n} frames x {c} channels ({n * c / 1e6:.1f} M channel-samples, float64)")
    print(f"{'case':<10} {'implementation':<20} {'taps':>5} {'time s':>8} {'Mch/s':>8} {'vs scipy':>9} {'max|diff|':>10}")

    for label, up, down in [("4:1 down", 1, 4), ("1:4 up", 4, 1)]:
        taps = _core.Resampler(1, up, down).taps
        rows = []
        t_scipy, y_scipy = best_time(lambda: ss.resample_poly(x, up, down, axis=0), args.repeat)
        t_ours, y_ours = best_time(lambda: _core.resample(x, up, down), args.repeat)
        t_stream, y_stream = best_time(lambda: streaming(x, up, down, args.block), args.repeat)
        t_same, y_same = best_time(
            lambda: ss.resample_poly(x, up, down, axis=0, window=taps / up, padtype="antireflect"),
            args.repeat,
        )
        n_scipy_taps = 2 * 10 * max(up, down) + 1
        rows.append(("e2t resample", len(taps), t_ours, 0.0))
        rows.append((f"e2t Resampler/{args.block}", len(taps), t_stream, np.abs(y_stream - y_ours).max()))
        rows.append(("scipy default", n_scipy_taps, t_scipy, np.nan))
        rows.append(("scipy same filter", len(taps), t_same, np.abs(y_same - y_ours).max()))
        for name, nt, t, d in rows:
            dtxt = "-" if np.isnan(d) else f"{d:.1e}"
            print(f"{label:<10} {name:<20} {nt:>5} {t:>8.3f} {n * c / t / 1e6:>8.1f} {t_scipy / t:>8.1f}x {dtxt:>10}")
        del y_scipy, y_ours, y_stream, y_same


if __name__ == "__main__":
    main()
