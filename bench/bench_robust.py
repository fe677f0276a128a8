"""Tendon controls from measured joint angles: error against the clean motion.

For each measurement model of `e2t synth` (noise, capture-rate noise, spikes, a joint past
its range, an IK gap, clock jitter, dropped samples) at two or three levels, on motion
with a moving wrist (emg2pose records no wrist angle), compute the controls with each
preset from the *perturbed* angles and score the achieved pose against the *clean*
motion (what the hand really did): per-joint RMS error (deg), median and worst joint,
control roughness (mean |ctrl[k+1] - ctrl[k]| per frame) and failed solves.

    python bench/bench_robust.py --sessions 4 --seconds 20 [--presets track paper] [--md out.md]

The same sessions (same seeds) are used for every row, so rows compare directly.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, replace

import numpy as np

import e2t
from e2t.hand.myohand import JOINT_NAMES
from e2t.source.synth import Measurement, make_session, plan_dataset

CASES: list[tuple[str, Measurement]] = [
    ("clean", Measurement()),
    ("iid noise 0.1 deg", Measurement(noise_deg=0.1)),
    ("iid noise 0.5 deg", Measurement(noise_deg=0.5)),
    ("iid noise 1.0 deg", Measurement(noise_deg=1.0)),
    ("60 Hz capture noise 0.5 deg", Measurement(capture_noise_deg=0.5, capture_hz=60)),
    ("60 Hz capture noise 1.0 deg", Measurement(capture_noise_deg=1.0, capture_hz=60)),
    ("120 Hz capture noise 0.5 deg", Measurement(capture_noise_deg=0.5, capture_hz=120)),
    ("20 spikes of 10 deg", Measurement(spikes=20, spike_deg=10)),
    ("100 spikes of 20 deg", Measurement(spikes=100, spike_deg=20)),
    ("MIDDLE_PIP_FE 10 deg past range", Measurement(past_range_joint="MIDDLE_PIP_FE", past_range_deg=10)),
    ("MIDDLE_PIP_FE 25 deg past range", Measurement(past_range_joint="MIDDLE_PIP_FE", past_range_deg=25)),
    ("IK gap 1.5 s", Measurement(ik_gap_seconds=1.5)),
    ("clock jitter 0.05 ms", Measurement(clock_jitter_ms=0.05)),
    ("20 ms dropped", Measurement(dropped_ms=20)),
    ("100 ms dropped", Measurement(dropped_ms=100)),
]


@dataclass
class _Session:
    time: np.ndarray
    joint_angles: np.ndarray


def score(result, truth: dict, exclude: np.ndarray | None = None) -> dict:
    """Per-joint RMS (deg) of the achieved pose against the clean truth, on the result's
    valid frames (truth interpolated to the frames' times), and control roughness."""
    t_true = truth["time"]
    valid = result.valid.copy()
    if exclude is not None:
        valid &= ~exclude
    tq = result.time[valid]
    ref = np.stack([np.interp(tq, t_true, truth["joint_angles"][:, j]) for j in range(len(JOINT_NAMES))], axis=1)
    err = np.degrees(result.joint_angles[valid] - ref)
    rms = np.sqrt(np.mean(err**2, axis=0))
    c = result.ctrl
    dc = np.abs(np.diff(c, axis=0))
    both = result.valid[1:] & result.valid[:-1]
    return {
        "rms": rms,
        "frames": int(valid.sum()),
        "roughness": float(dc[both].mean()),
        "failed": int(result.report["failed_solves"]),
    }


def _pooled(plans, m: Measurement, preset: str, overrides: dict, moving_wrist: bool) -> np.ndarray:
    """Per-joint RMS against the clean motion, pooled over the sessions."""
    sq, frames = 0.0, 0
    for plan in plans:
        data = make_session(plan, measurement=m, moving_wrist=moving_wrist)
        r = e2t.compute_tendons(_Session(time=data["time"], joint_angles=data["joint_angles"]), preset, **overrides)
        sc = score(r, data["truth"])
        sq = sq + sc["rms"] ** 2 * sc["frames"]
        frames += sc["frames"]
    return np.sqrt(sq / frames)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--presets", nargs="+", default=["track", "paper"])
    ap.add_argument("--cases", nargs="*", default=None, help="substrings of case names to run (default all)")
    ap.add_argument("--fixed-wrist", action="store_true", help="the wrist held at zero in the motion (as e2t synth's default)")
    ap.add_argument("--md", default=None, help="also write the table as Markdown here")
    ap.add_argument("--param", action="append", default=[], help="tendon parameter override NAME=VALUE (repeatable)")
    args = ap.parse_args(argv)
    overrides = {}
    for kv in args.param:
        k, v = kv.split("=", 1)
        try:
            overrides[k] = float(v)
        except ValueError:
            overrides[k] = {"true": True, "false": False}.get(v.lower(), v)
    plans = plan_dataset(args.sessions, args.seconds, seed=7)
    cases = [c for c in CASES if not args.cases or any(s in c[0] for s in args.cases)]
    rows = []
    clean_rms: dict[str, np.ndarray] = {}
    t0 = time.perf_counter()
    for name, m in cases:
        for preset in args.presets:
            rms_all, frames, rough, failed = [], 0, [], 0
            for plan in plans:
                data = make_session(plan, measurement=m, moving_wrist=not args.fixed_wrist)
                s = _Session(time=data["time"], joint_angles=data["joint_angles"])
                r = e2t.compute_tendons(s, preset, **overrides)
                sc = score(r, data["truth"])
                rms_all.append(sc["rms"] ** 2 * sc["frames"])
                frames += sc["frames"]
                rough.append(sc["roughness"])
                failed += sc["failed"]
            rms = np.sqrt(np.sum(rms_all, axis=0) / frames)
            if name == "clean":
                clean_rms[preset] = rms
            d = rms - clean_rms[preset] if preset in clean_rms else np.full_like(rms, np.nan)
            if m.past_range_joint is not None:
                # the motion itself bends the joint to its limit: compare with that motion
                # written without the excursion; the joint itself cannot follow, the
                # others must not suffer
                base = _pooled(plans, replace(m, past_range_deg=0.0), preset, overrides, not args.fixed_wrist)
                d = np.delete(rms - base, JOINT_NAMES.index(m.past_range_joint))
            worst = int(np.argmax(rms))
            row = {
                "case": name,
                "preset": preset,
                "median": float(np.median(rms)),
                "worst": float(rms[worst]),
                "worst_joint": JOINT_NAMES[worst],
                "d_median": float(np.median(d)),
                "d_worst": float(np.max(d)),
                "roughness": float(np.mean(rough)),
                "failed": failed,
                "frames": frames,
            }
            rows.append(row)
            print(
                f"{name:32s} {preset:6s} median {row['median']:6.3f}  worst {row['worst']:6.3f} ({row['worst_joint']:14s}) "
                f"vs clean {row['d_median']:+.3f}/{row['d_worst']:+.3f}  roughness {row['roughness']:.4f}  failed {failed}",
                flush=True,
            )
    print(f"# {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if args.md:
        with open(args.md, "w") as f:
            f.write("| input | preset | median joint RMS (deg) | worst joint (deg) | vs clean: median / worst (deg; past range: the other joints) | control roughness | failed solves |\n")
            f.write("| --- | --- | --- | --- | --- | --- | --- |\n")
            for r in rows:
                f.write(
                    f"| {r['case']} | {r['preset']} | {r['median']:.3f} | {r['worst']:.3f} ({r['worst_joint']}) | "
                    f"{r['d_median']:+.3f} / {r['d_worst']:+.3f} | {r['roughness']:.4f} | {r['failed']} |\n"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
