"""`e2t view` against `e2t plot` and `e2t render`, on the same stored session, in one run.

    .venv/bin/python bench/bench_view.py [--seconds 60] [--rounds 3]

A synthetic session of `--seconds` is converted once; then, alternating in each round, the
three commands run in-process on it (one thread each for the MuJoCo and BLAS work; the
viewer's recording is written to a .rrd file): `view_session` over the whole session
(with MyoHand's bones, and without), `plot_stored_session` over the whole session, and
`render_session` of 5 s at 25 fps, 320x240 a hand (its defaults). Reports the best time of
each over the rounds, and seconds of session per second of work.

Then the live view's cost to the decoder (`e2t stream --view`): the full-size TDS
emg2tendon decoder (untrained, one torch thread) fed 20 ms hops of the session's sEMG,
with and without a `LiveView` logging each hop, in alternating blocks of 100 hops; the
median time per hop the decoder's thread spends (its push, and the view's queue put).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-render", action="store_true", help="leave e2t render out (it needs OSMesa)")
    ap.add_argument("--no-live", action="store_true", help="leave the live view's cost out (it needs PyTorch)")
    a = ap.parse_args()
    import e2t
    from e2t.convert import convert
    from e2t.pictures.plot import plot_stored_session
    from e2t.pictures.view import view_session
    from e2t.source.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        synthesize(tmp / "src", sessions=1, seconds=a.seconds, seed=0, progress=False)
        assert convert(tmp / "src", tmp / "s.zarr", workers=0, progress=False).exit_code == 0
        store = e2t.open_store(tmp / "s.zarr")
        name = store.sessions()[0]
        jobs = {
            "e2t view (with the hand)": lambda: view_session(store, name, tmp / "a.rrd", progress=False),
            "e2t view --no-hand": lambda: view_session(store, name, tmp / "b.rrd", hand=False, progress=False),
            "e2t plot (the whole session)": lambda: plot_stored_session(store, name, tmp / "a.png", seconds=None),
        }
        if not a.no_render:
            from e2t.pictures.render import render_session

            jobs["e2t render (5 s, 25 fps)"] = lambda: render_session(store, name, tmp / "a.gif", seconds=5.0, progress=False)
        best = {k: float("inf") for k in jobs}
        for r in range(a.rounds):
            for k in list(jobs) if r % 2 == 0 else list(jobs)[::-1]:
                t0 = time.perf_counter()
                jobs[k]()
                best[k] = min(best[k], time.perf_counter() - t0)
        size = (tmp / "a.rrd").stat().st_size
        if not a.no_live:
            live_cost(store, name, tmp)
    print(f"one session of {a.seconds:g} s, best of {a.rounds} rounds; the recording with the hand: {size / 1e6:.1f} MB")
    print("| command | seconds | session seconds per second |")
    print("| --- | ---: | ---: |")
    for k, v in best.items():
        covered = 5.0 if "render" in k else a.seconds
        print(f"| {k} | {v:.2f} | {covered / v:.1f} |")


def live_cost(store, name: str, tmp: Path, blocks: int = 8, hops: int = 100) -> None:
    import statistics

    import numpy as np
    import torch

    from e2t.learn.tasks import task
    from e2t.models import build
    from e2t.pictures.view import LiveView
    from e2t.stream.decoder import Decoder

    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = build("tds", task("emg2tendon")).eval()
    emg = np.asarray(store.session(name).emg[:], dtype=np.float32)
    hop = 40  # 20 ms
    times = {"without": [], "with": []}
    with torch.inference_mode():
        for b in range(blocks):
            for kind in (("without", "with") if b % 2 == 0 else ("with", "without")):
                dec = Decoder(model, output_hz=500.0)
                live = LiveView(tmp / f"live{b}.rrd", outputs=39) if kind == "with" else None
                for k in range(dec.lookahead // hop + 10):  # fill the left context first
                    dec.push(emg[k * hop : (k + 1) * hop])
                base = (dec.lookahead // hop + 10) * hop
                for k in range(hops):
                    x = emg[base + k * hop : base + (k + 1) * hop]
                    t0 = time.perf_counter()
                    out = dec.push(x)
                    if live is not None:
                        live.push(x, out)
                    times[kind].append(time.perf_counter() - t0)
                if live is not None:
                    live.close()
    w, wo = statistics.median(times["with"]) * 1e3, statistics.median(times["without"]) * 1e3
    print(f"\nthe live view's cost (full TDS, 20 ms hops, {blocks} alternating blocks of {hops}): "
          f"median {wo:.3f} ms a hop without, {w:.3f} ms with ({w / wo:.2f}x)")


if __name__ == "__main__":
    main()
