"""The pictures in README.md and docs/pictures.md, remade by the commands printed beside
them, and compared with the committed files: which figures those commands produce, and
which are stale.

    .venv/bin/python bench/docs_figures.py            # remake in --work, report same / differs
    .venv/bin/python bench/docs_figures.py --write    # and copy the new ones into docs/img

Each figure is one `e2t` command on one synthetic store (DATA, below); PNGs are then
reduced to 256 colours with Pillow (to keep the repository small), as the docs say.
tests/test_docs.py checks that every command here is the one printed beside its figure.
Rendering is deterministic on one machine (OSMesa); matplotlib's text may differ by a
pixel across versions, so "differs" gives the share of pixels changed.
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

DATA = (
    "e2t synth docsrc --sessions 10 --seconds 6 --noise-deg 0.3 --spikes 10 --dropped-ms 20 --moving-wrist --quiet",
    "e2t convert docsrc docst --quiet",
)
"""The store the figures are drawn from (made in --work)."""

FIGURES = {
    "session.png": "e2t plot docst 2cde5-cv-emg-pose-train@2-recording-1_left -o session.png --dpi 80",
    "summary.png": "e2t plot docst --summary -o summary.png --dpi 80",
    "hand.png": "e2t render docst 2cde5-cv-emg-pose-train@2-recording-1_left -o hand.png --start 5.1",
}
"""docs/img/<file>: the command that makes it (printed beside it in docs/pictures.md)."""

MEASURED = {
    "benchmark_cpu_curves.png": ("docs/benchmarks.md", "e2t benchmark STORE --out DIR --preset cpu --budget 50 --jobs 2"),
    "benchmark_cpu_table1.png": ("docs/benchmarks.md", "e2t benchmark STORE --out DIR --preset cpu --budget 50 --jobs 2"),
    "view.png": ("docs/view.md", "rerun --serve-web FILE.rrd"),  # a screenshot of Rerun's web viewer (headless Chromium)
}
"""Pictures of long measured runs (not remade here): the page that prints the command
beside them, and the command (its start: the page has it whole)."""


def _run(cmd: str, cwd: Path) -> float:
    exe = Path(sys.executable).with_name("e2t")
    words = shlex.split(cmd)
    t0 = time.perf_counter()
    r = subprocess.run([str(exe), *words[1:]], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"`{cmd}` failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


def _quantise(path: Path) -> None:
    from PIL import Image

    with Image.open(path) as im:
        q = im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    q.save(path, optimize=True)


def _compare(new: Path, old: Path) -> str:
    import numpy as np
    from PIL import Image

    if not old.is_file():
        return "missing in docs/img"
    with Image.open(new) as a, Image.open(old) as b:
        if a.size != b.size:
            return f"differs: {b.size[0]}x{b.size[1]} committed, {a.size[0]}x{a.size[1]} now"
        x, y = np.asarray(a.convert("RGB"), dtype=np.int16), np.asarray(b.convert("RGB"), dtype=np.int16)
    changed = float(np.any(x != y, axis=-1).mean())
    return "same" if changed == 0 else f"differs: {changed:.1%} of pixels"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/e2t-docs-figures"))
    ap.add_argument("--write", action="store_true", help="copy the remade figures into docs/img")
    ap.add_argument("--only", nargs="*", default=None, help="these figures (file names) only")
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    if not (args.work / "docst" / "manifest.parquet").is_file():
        shutil.rmtree(args.work / "docsrc", ignore_errors=True)
        for cmd in DATA:
            print(f"$ {cmd}  ({_run(cmd, args.work):.0f} s)", flush=True)
    rows = []
    for name, cmd in FIGURES.items():
        if args.only and name not in args.only:
            continue
        s = _run(cmd, args.work)
        _quantise(args.work / name)
        verdict = _compare(args.work / name, ROOT / "docs" / "img" / name)
        rows.append((name, cmd, verdict, s))
        if args.write and verdict != "same":
            shutil.copy(args.work / name, ROOT / "docs" / "img" / name)
    print("| figure | command | against docs/img | s |\n| --- | --- | --- | --- |")
    for name, cmd, verdict, s in rows:
        print(f"| docs/img/{name} | `{cmd}` | {verdict}{' (written)' if args.write and verdict != 'same' else ''} | {s:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
