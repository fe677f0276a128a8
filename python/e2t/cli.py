"""The `e2t` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from e2t.errors import E2TError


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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="e2t", description="emg2tendon: MyoHand muscle controls from emg2pose data.")
    from e2t._core import __version__

    p.add_argument("--version", action="version", version=f"e2t {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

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

    from e2t.convert.driver import add_commands

    add_commands(sub)

    from e2t.pictures.plot import add_commands as add_picture_commands

    add_picture_commands(sub)

    from e2t.learn.train import add_commands as add_training_commands

    add_training_commands(sub)

    from e2t.learn.benchmark import add_commands as add_benchmark_commands

    add_benchmark_commands(sub)

    from e2t.hand.calibrate import add_commands as add_calibration_commands

    add_calibration_commands(sub)

    from e2t.stream.commands import add_commands as add_stream_commands

    add_stream_commands(sub)
    return p


_OS_PROBLEMS = {
    "EROFS": "the file system is read-only",
    "ENOSPC": "no space left on the device",
    "EDQUOT": "disk quota exceeded",
    "EACCES": "permission denied",
    "EPERM": "operation not permitted",
    "ELOOP": "too many levels of symbolic links (a link loop?)",
    "ENOENT": "no such file or folder",
    "ENOTDIR": "a part of the path is not a folder",
    "EISDIR": "is a folder",
    "ENAMETOOLONG": "the name is too long",
}


def _os_message(e: OSError) -> str:
    """One line for an OS error: the path(s) and the problem in words."""
    import errno

    name = errno.errorcode.get(e.errno or -1, "")
    problem = _OS_PROBLEMS.get(name) or e.strerror or str(e) or type(e).__name__
    where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
    return f"{where}: {problem}" if where else f"{problem} ({type(e).__name__}: {e})"


def main(argv: list[str] | None = None) -> int:
    """Run one command. It ends with a message, never a traceback: e2t's own errors,
    OS errors (the path and the problem in words) and any other failure are one line on
    stderr with exit status 2 (3 for an error inside e2t: please report it;
    ``E2T_DEBUG=1`` shows its traceback); Ctrl-C exits with 130."""
    import os

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except E2TError as e:
        print(f"e2t {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # h5py's and the file system's errors: the path and the problem
        if os.environ.get("E2T_DEBUG"):
            raise
        print(f"e2t {args.command}: error: {_os_message(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"e2t {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError) as e:  # a bad value that reached a library unchecked
        if os.environ.get("E2T_DEBUG"):
            raise
        print(f"e2t {args.command}: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        if os.environ.get("E2T_DEBUG"):
            raise
        print(f"e2t {args.command}: internal error: {type(e).__name__}: {e} (please report it; E2T_DEBUG=1 shows the traceback)"[:2000], file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
