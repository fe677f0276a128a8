"""The `e2t` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from e2t.errors import E2TError


def _cmd_synth(args: argparse.Namespace) -> int:
    from e2t.synth import synthesize

    plans = synthesize(args.out, sessions=args.sessions, seconds=args.seconds, seed=args.seed, progress=not args.quiet)
    print(f"wrote {len(plans)} sessions of {args.seconds:g} s to {args.out} (ground truth in {Path(args.out) / 'ground_truth'})")
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    from e2t.summary import inspect_path

    report, ok = inspect_path(args.src)
    print(report)
    return 0 if ok else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="e2t", description="emg2tendon: MyoHand muscle controls from emg2pose data.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="write a synthetic emg2pose-format dataset with ground truth")
    s.add_argument("out", help="output folder")
    s.add_argument("--sessions", type=int, default=6, help="number of session files (default 6)")
    s.add_argument("--seconds", type=float, default=10.0, help="length of each session in seconds (default 10)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_synth)

    i = sub.add_parser("inspect", help="summarise an emg2pose dataset folder or one session file")
    i.add_argument("src", help="dataset folder or .hdf5 file")
    i.set_defaults(func=_cmd_inspect)

    from e2t.convert import add_commands

    add_commands(sub)

    from e2t.plot import add_commands as add_picture_commands

    add_picture_commands(sub)

    from e2t.train import add_commands as add_training_commands

    add_training_commands(sub)

    from e2t.benchmark import add_commands as add_benchmark_commands

    add_benchmark_commands(sub)

    from e2t.calibrate import add_commands as add_calibration_commands

    add_calibration_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except E2TError as e:
        print(f"e2t {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
