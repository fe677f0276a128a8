"""Fidelity of the tendon presets on `e2t synth` data (physically feasible motion).

    .venv/bin/python bench/bench_fidelity.py [--sessions 4] [--seconds 20] [--png bench/out/fidelity.png]

For each preset (and e2t's track preset in dead-beat form, bandwidth 0, for the record):
per-joint RMS tracking error in degrees over all valid frames of all sessions, the
median over joints, the worst joint, the worst thumb joint, failed solves, and the
model frames per second of the whole computation. Goal of the default preset: median
below 0.5 degrees and no joint above 3 degrees.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np

import e2t
from e2t.hand.myohand import JOINT_NAMES, THUMB_JOINTS
from e2t.source.synth import synthesize
from e2t.tendon.loop import compute_tendons

VARIANTS = {
    "paper": ("paper", {}),
    "track": ("track", {}),
    "track, dead-beat": ("track", {"bandwidth_hz": 0.0}),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--png", type=Path, default=None, help="write a per-joint bar chart here")
    args = ap.parse_args()

    with TemporaryDirectory() as tmp:
        root = Path(tmp) / "src"
        synthesize(root, sessions=args.sessions, seconds=args.seconds, seed=args.seed, progress=False)
        src = e2t.open_source(root)
        sessions = [src.read(n) for n in src.metadata["filename"]]
        results = {}
        for label, (preset, params) in VARIANTS.items():
            err2, n, failed, frames = np.zeros(len(JOINT_NAMES)), 0, 0, 0
            t = time.perf_counter()
            for s in sessions:
                r = compute_tendons(s, preset, **params)
                e = np.degrees(r.joint_angles[r.valid] - r.reference[r.valid])
                err2 += (e**2).sum(axis=0)
                n += len(e)
                failed += r.report["failed_solves"]
                frames += int(r.valid.sum())
            rms = np.sqrt(err2 / n)
            results[label] = (rms, failed, frames / (time.perf_counter() - t))

    print(f"{len(sessions)} synthetic sessions of {args.seconds:g} s (seed {args.seed}), {n} valid model frames each preset")
    print(f"| {'preset':<18} | {'median':>7} | {'worst joint':>22} | {'worst thumb':>11} | {'failed':>6} | {'frames/s':>8} |")
    print(f"|{'-' * 20}|{'-' * 9}|{'-' * 24}|{'-' * 13}|{'-' * 8}|{'-' * 10}|")
    for label, (rms, failed, fps) in results.items():
        w = int(np.argmax(rms))
        print(f"| {label:<18} | {np.median(rms):>7.3f} | {rms[w]:>7.3f} {JOINT_NAMES[w]:>14} | {rms[list(THUMB_JOINTS)].max():>11.3f} | {failed:>6} | {fps:>8.0f} |")
    print("\nper-joint RMS (degrees):")
    print(f"  {'joint':<14} " + " ".join(f"{k:>16}" for k in results))
    for j, name in enumerate(JOINT_NAMES):
        print(f"  {name:<14} " + " ".join(f"{results[k][0][j]:>16.3f}" for k in results))

    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        args.png.parent.mkdir(parents=True, exist_ok=True)
        fig, ax = plt.subplots(figsize=(12, 4))
        width = 0.8 / len(results)
        x = np.arange(len(JOINT_NAMES))
        for i, (label, (rms, _, _)) in enumerate(results.items()):
            ax.bar(x + i * width, rms, width, label=f"{label} (median {np.median(rms):.2f})")
        ax.set_yscale("log")
        ax.set_xticks(x + 0.4 - width / 2, JOINT_NAMES, rotation=60, ha="right", fontsize=8)
        ax.set_ylabel("RMS tracking error (deg)")
        ax.axhline(0.5, color="k", lw=0.8, ls="--")
        ax.axhline(3.0, color="r", lw=0.8, ls="--")
        ax.set_title("Tendon presets on e2t synth data: per-joint RMS tracking error")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.png, dpi=110)
        print(f"\nwrote {args.png}")


if __name__ == "__main__":
    main()
