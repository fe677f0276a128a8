"""The command line of `e2t synth`, `e2t inspect`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _cmd_synth(args: argparse.Namespace) -> int:
    from e2t.source.synth import Measurement, synthesize

    try:
        m = Measurement(
            noise_deg=args.noise_deg, capture_noise_deg=args.capture_noise_deg, capture_hz=args.capture_hz,
            spikes=args.spikes, spike_deg=args.spike_deg, past_range_joint=args.past_range, past_range_deg=args.past_range_deg,
            ik_gap_seconds=args.ik_gap, clock_jitter_ms=args.clock_jitter_ms, dropped_ms=args.dropped_ms,
        )  # fmt: skip
    except ValueError as e:
        print(f"e2t synth: error: {e}", file=sys.stderr)
        return 2
    plans = synthesize(args.out, sessions=args.sessions, seconds=args.seconds, seed=args.seed, progress=not args.quiet, measurement=m, moving_wrist=args.moving_wrist, test_users=args.test_users, workers=args.workers)
    what = "clean" if m.clean else "measured (" + ", ".join(f"{k}={v}" for k, v in m.to_dict().items() if v != getattr(Measurement(), k)) + ")"
    print(f"wrote {len(plans)} sessions of {args.seconds:g} s to {args.out}, angles {what}{', moving wrist' if args.moving_wrist else ''} (clean ground truth in {Path(args.out) / 'ground_truth'})")
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    from e2t.source.summary import inspect_path

    report, ok = inspect_path(args.src)
    print(report)
    return 0 if ok else 1


def add_commands(sub) -> None:
    s = sub.add_parser("synth", help="write a synthetic emg2pose-format dataset with ground truth")
    s.add_argument("out", help="output folder")
    s.add_argument("--sessions", type=int, default=6, help="number of session files (default 6)")
    s.add_argument("--seconds", type=float, default=10.0, help="length of each session in seconds (default 10)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--test-users", dest="test_users", type=int, default=1, help="users in each test group (held-out users, and other users in the held-out stage; default 1)")
    s.add_argument("--workers", type=int, default=0, help="processes making sessions at once (default 0: this one; the files are the same either way)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    g = s.add_argument_group("measurement models (the written angles depart from the true motion; default clean)")
    g.add_argument("--noise-deg", type=float, default=0.0, help="iid Gaussian noise per 2 kHz sample (deg, std)")
    g.add_argument("--capture-noise-deg", type=float, default=0.0, help="noise drawn at the capture rate and interpolated (deg, std)")
    g.add_argument("--capture-hz", type=float, default=60.0, help="the motion-capture rate of --capture-noise-deg (default 60)")
    g.add_argument("--spikes", type=int, default=0, help="single-sample outliers per session")
    g.add_argument("--spike-deg", type=float, default=10.0, help="size of each outlier (default 10 deg)")
    g.add_argument("--past-range", metavar="JOINT", default=None, help="push this emg2pose joint past MyoHand's range mid-session")
    g.add_argument("--past-range-deg", type=float, default=25.0, help="how far past the range (default 25 deg)")
    g.add_argument("--ik-gap", type=float, default=0.0, metavar="SECONDS", help="an extra IK-failure gap of this length mid-session")
    g.add_argument("--clock-jitter-ms", type=float, default=0.0, help="Gaussian jitter on the time column (ms, std, < 0.25)")
    g.add_argument("--dropped-ms", type=float, default=0.0, help="a hole of this length in the time column (dropped samples)")
    g.add_argument("--moving-wrist", action="store_true", help="the wrist moves under its own muscles (not written, as in emg2pose)")
    s.set_defaults(func=_cmd_synth)

    i = sub.add_parser("inspect", help="summarise an emg2pose dataset folder or one session file")
    i.add_argument("src", help="dataset folder or .hdf5 file")
    i.set_defaults(func=_cmd_inspect)
