"""The `e2t` command line: `main` and the parser; each group of commands (its parsers
and what they run) in a file of its own: `source` (synth, inspect), `convert` (convert,
validate, info), `pictures` (plot, render, view), `learn` (train, evaluate), `benchmark`,
`hand` (calibrate-joints), `stream` (stream, export)."""

from __future__ import annotations

import argparse
import sys

from e2t.errors import E2TError, os_problem


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="e2t", description="emg2tendon: MyoHand muscle controls from emg2pose data.")
    from e2t._core import __version__

    p.add_argument("--version", action="version", version=f"e2t {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    from e2t.cli import benchmark, convert, hand, learn, pictures, source, stream

    for group in (source, convert, pictures, learn, benchmark, hand, stream):  # the order of `e2t --help`
        group.add_commands(sub)
    return p


def _os_message(e: OSError) -> str:
    """One line for an OS error: the path(s) and the problem in words."""
    problem = os_problem(e)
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

