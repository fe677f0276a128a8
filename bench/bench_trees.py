"""One benchmark, two source trees, alternating in one run: did a change cost speed?

    git worktree add /tmp/e2t-old <commit>          # with its own compiled core:
    cp python/e2t/_core.abi3.so /tmp/e2t-old/python/e2t/   # (or one built at <commit>)
    .venv/bin/python bench/bench_trees.py --old /tmp/e2t-old --rounds 4 -- bench/bench_tendon.py --seconds 20

Each round runs the benchmark once per tree, each in a fresh process with that tree's
`python/` first on the path and that tree's copy of the script (old, new; then new, old
in the next round, so neither always runs first). Every figure the script prints is
collected: the numeric cells of its markdown tables (keyed by the row's first cell and
the column's header) and ``<number> <unit>`` after a ``label:``. Reports, per figure, the
median over the rounds for each tree and new / old. The machine is shared: trust the
ratios, not the figures, and the median of several rounds over any one.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
NUMBER = re.compile(r"^[~+-]?\d[\d,]*(\.\d+)?(e[+-]?\d+)?")


def _number(cell: str) -> float | None:
    m = NUMBER.match(cell.strip().replace("**", ""))
    return float(m.group(0).replace(",", "").lstrip("~")) if m else None


def figures(text: str) -> dict[str, float]:
    """Every figure of a benchmark's output, by a key that names it."""
    out: dict[str, float] = {}
    header: list[str] | None = None
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("|") and s.endswith("|"):
            cells = [c.strip() for c in s.strip("|").split("|")]
            if all(set(c) <= set("-: ") for c in cells):
                continue
            if header is None or all(_number(c) is None for c in cells[1:]):
                header = cells
                continue
            row = cells[0]
            while f"{row} | {header[-1]}" in out or any(k.startswith(f"{row} | ") for k in out):
                row += " (again)"  # a row label that comes back (another window, another table)
            for name, c in zip(header[1:], cells[1:]):
                v = _number(c)
                if v is not None:
                    out[f"{row} | {name}"] = v
            continue
        header = None
        m = re.match(r"^\s*([^:|]{3,80}):\s*([~\d][\d,.]*(?:e[+-]?\d+)?)\s*([A-Za-z/%]+(?:/[a-z]+)?)?", line)
        if m and _number(m.group(2)) is not None:
            out[f"{m.group(1).strip()} ({m.group(3) or ''})"] = _number(m.group(2))
    return out


def run(tree: Path, script: str, args: list[str]) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(tree / "python"))
    p = subprocess.run([sys.executable, str(tree / script), *args], env=env, capture_output=True, text=True, cwd=tree)
    if p.returncode != 0:
        raise SystemExit(f"{tree / script} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    return figures(p.stdout)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old", type=Path, required=True, help="the other tree's root (a git worktree)")
    ap.add_argument("--new", type=Path, default=HERE, help="this tree by default")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--grep", default="", help="report only the figures whose key holds this (case-insensitive)")
    ap.add_argument("bench", nargs=argparse.REMAINDER, help="-- SCRIPT [ARGS]: the benchmark (a path inside both trees)")
    a = ap.parse_args(argv)
    bench = a.bench[1:] if a.bench[:1] == ["--"] else a.bench
    if not bench:
        ap.error("name the benchmark after --")
    script, args = bench[0], bench[1:]
    got: dict[str, dict[str, list[float]]] = {"old": {}, "new": {}}
    for r in range(a.rounds):
        order = (("old", a.old), ("new", a.new)) if r % 2 == 0 else (("new", a.new), ("old", a.old))
        for name, tree in order:
            for k, v in run(tree.resolve(), script, args).items():
                got[name].setdefault(k, []).append(v)
        print(f"round {r + 1}/{a.rounds} done", file=sys.stderr, flush=True)
    keys = [k for k in got["new"] if k in got["old"] and a.grep.lower() in k.lower()]
    print(f"{script} {' '.join(args)}: {a.rounds} rounds, median per tree")
    print(f"| {'figure':<70} | {'old':>11} | {'new':>11} | {'new / old':>9} |")
    print(f"|{'-' * 72}|{'-' * 13}|{'-' * 13}|{'-' * 11}|")
    for k in keys:
        o, n = statistics.median(got["old"][k]), statistics.median(got["new"][k])
        ratio = f"{n / o:.3f}" if o else "n/a"
        print(f"| {k[:70]:<70} | {o:>11.4g} | {n:>11.4g} | {ratio:>9} |")


if __name__ == "__main__":
    main()
