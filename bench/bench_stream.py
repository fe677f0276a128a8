"""The streaming decoder's compute per hop on one CPU core, per network (full and small).

For each network: hops of 10 ms and 20 ms of 2 kHz sEMG pushed into `e2t.stream.Decoder`
(torch, one thread; and onnxruntime, one thread, where the step exports: the frame step
and, for the stateful decoders, the decoder step), after the left context has filled;
the median, mean and p99 of the CPU time per push (a frame comes every stride, so the
hops that complete one and those that do not make two groups: the p99 is the former),
and the algorithmic latency: the hop plus the decoder's look-ahead (interpolate mode:
the offline outputs; hold mode: none). Then the replay throughput: 30 s of sEMG through
the full-size TDS emg2tendon decoder (hold mode, torch, ONNX and ONNX int8) in 20 ms chunks out
through a real LSL outlet (`run_stream`), unpaced and paced at 20x and 40x real time
(a decoder that falls behind is handed the chunks due at once, as an LSL inlet hands
it every sample that has arrived: paced, it keeps up if the wall time is the
session's over the speed), as a multiple of real time. Untrained weights (time
does not depend on them). Prints a markdown table (docs/notes/stream-latency.md holds them).

Before the table: for `--variants` (default the full TDS), the decoder in torch float32,
ONNX float32 and ONNX int8 (`e2t export --quantize int8`) timed in alternating blocks in
one process, each as a ratio to torch float32, then each alone (one stretch of hops, as
a live stream runs it); with `--int8-error CKPT STORE SESSION`, a
trained model's int8 outputs against its float32 ones on a stored session.

    python bench/bench_stream.py [--hops 300] [--networks tds,tds-small,...] [--variants tds] [--int8-error CKPT STORE SESSION] [--no-onnx] [--no-lsl] [--baseline OLD_DECODER_PY]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch

from e2t.models import build, count_parameters
from e2t.stream.decoder import Decoder
from e2t.learn.tasks import task

NETWORKS = {
    "tds": "emg2tendon", "tds-small": "emg2tendon", "tds-linear": "emg2tendon", "tds-linear-small": "emg2tendon",
    "sensingdynamics": "emg2tendon", "sensingdynamics-small": "emg2tendon",
    "vemg2pose": "emg2pose", "vemg2pose-small": "emg2pose", "vemg2pose-regression": "emg2pose", "vemg2pose-regression-small": "emg2pose",
}  # fmt: skip


def time_hops(dec: Decoder, x: np.ndarray, hop: int, warm: int, hops: int, clock=time.thread_time) -> np.ndarray:
    """Milliseconds per push of `hop` samples; by default the CPU time of this thread
    (what one core spends on the hop, whatever else the machine runs: on a shared
    machine the wall time adds the time the thread waited for a core)."""
    dec.reset()
    dec.run(x[:warm], hop)
    ts = np.empty(hops)
    with torch.inference_mode():
        for k in range(hops):
            i = warm + k * hop
            t0 = clock()
            dec.push(x[i : i + hop])
            ts[k] = clock() - t0
    return ts * 1e3


def step_mflop(model) -> float:
    """Floating-point operations of one frame step (torch's count of the step's own
    modules: convolutions and matrix products), in millions."""
    from torch.utils.flop_counter import FlopCounterMode

    from e2t.stream.steps import frame_step

    step = frame_step(model).eval()
    st = step.initial_state()
    with torch.inference_mode(), FlopCounterMode(display=False) as fc:
        step(torch.zeros(1, step.in_channels, step.stride), *st)
    return fc.get_total_flops() / 1e6


def compare_baseline(path: str, hops: int, blocks: int = 6) -> None:
    """The full TDS emg2tendon's CPU time per hop, this decoder and the one of an
    earlier revision's decoder module (`path`), in alternating blocks of hops in one
    process (the same machine state for both); split into the hops that complete a
    frame and those that do not."""
    import importlib.util
    from pathlib import Path

    if "from e2t.stream." in Path(path).read_text():  # a decoder of the split package: its steps and runner would be this tree's
        raise SystemExit(f"--baseline {path}: it imports other e2t.stream modules, which would load from this tree; time such a revision in its own process (PYTHONPATH=OLD/python)")
    spec = importlib.util.spec_from_file_location("e2t_stream_decoder_baseline", path)
    base = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(base)
    m = build("tds", task("emg2tendon")).eval()
    per = max(1, hops // blocks)
    print(f"\nagainst the baseline {path}: the full TDS emg2tendon, {blocks} alternating blocks of {per} hops each (CPU ms per hop)\n")
    print("| decoder | hop | median | mean | p99 | frame hops: median | frame hops: p99 | other hops: median |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for hop in (20, 40):
        x = np.random.default_rng(1).standard_normal((m.left_context + 400 + 2 * blocks * per * hop, 16)).astype(np.float32)
        decs = {"baseline": base.Decoder(m, "emg2tendon"), "this": Decoder(m, "emg2tendon")}
        res: dict[str, tuple[list, list]] = {k: ([], []) for k in decs}
        with torch.inference_mode():
            for blk in range(2 * blocks):
                for name, d in (list(decs.items()) if blk % 2 else list(decs.items())[::-1]):
                    if blk < 2:
                        d.run(x[: m.left_context + 400], hop)
                    for k in range(per):
                        i = m.left_context + 400 + ((blk // 2) * per + k) * hop
                        n0 = d.frames.frames
                        t0 = time.thread_time()
                        d.push(x[i : i + hop])
                        res[name][d.frames.frames > n0].append((time.thread_time() - t0) * 1e3)
        for name, (other, frame) in res.items():
            a = np.asarray(other + frame)
            print(f"| {name} | {hop / 2:g} ms | {np.median(a):.3f} | {a.mean():.3f} | {np.percentile(a, 99):.3f} | {np.median(frame):.3f} | {np.percentile(frame, 99):.3f} | {np.median(other):.3f} |", flush=True)
    print()


def compare_variants(name: str, hops: int, tmp: str, blocks: int = 6) -> None:
    """One network's decoder per hop, torch float32 (the default), ONNX float32 (`e2t
    export`) and ONNX int8 (`e2t export --quantize int8`), in alternating blocks of
    hops in one process (the same machine state for all); each against torch float32
    in the same run. Split into the hops that complete a frame and those that do not."""
    from e2t.stream.export import export_onnx

    tn = NETWORKS[name]
    m = build(name, task(tn)).eval()
    init = np.zeros(m.out_channels, np.float32) if getattr(m, "needs_initial_pose", False) else None
    decs = {"torch float32": Decoder(m, tn, initial_pose=init)}
    for q in (None, "int8"):
        p = export_onnx(m, os.path.join(tmp, f"{name}-{q or 'f32'}.onnx"), quantize=q)
        decs[f"ONNX {q or 'float32'}"] = Decoder(m, tn, initial_pose=init, backend="onnx", onnx_path=p)
    per, lead = max(1, hops // blocks), 4
    print(
        f"\n{name} {tn}: the variants in {blocks} alternating blocks of {per} timed hops each (after {lead} untimed ones: a block does not time the cache "
        "the previous block's decoder left), CPU ms per hop; x: against torch float32 in this run\n"
    )
    print("| decoder | hop | median | mean | p99 | median x | p99 x | frame hops: median | frame hops: p99 | other hops: median |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    warm = m.left_context + 400
    for hop in (20, 40):
        x = np.random.default_rng(1).standard_normal((warm + blocks * (lead + per) * hop + hop, 16)).astype(np.float32)
        res: dict[str, tuple[list, list]] = {k: ([], []) for k in decs}
        with torch.inference_mode():
            for d in decs.values():
                d.reset()
                d.run(x[:warm], hop)
            for blk in range(blocks):
                for k, d in (list(decs.items()) if blk % 2 == 0 else list(decs.items())[::-1]):
                    for j in range(lead + per):
                        i = warm + (blk * (lead + per) + j) * hop
                        n0 = d.frames.frames
                        t0 = time.thread_time()
                        d.push(x[i : i + hop])
                        if j >= lead:
                            res[k][d.frames.frames > n0].append((time.thread_time() - t0) * 1e3)
        base = np.asarray(sum(res["torch float32"], []))
        for k, (other, frame) in res.items():
            a = np.asarray(other + frame)
            print(
                f"| {k} | {hop / 2:g} ms | {np.median(a):.3f} | {a.mean():.3f} | {np.percentile(a, 99):.3f} | {np.median(a) / np.median(base):.2f} | {np.percentile(a, 99) / np.percentile(base, 99):.2f} | "
                f"{np.median(frame):.3f} | {np.percentile(frame, 99):.3f} | {np.median(other) if other else float('nan'):.3f} |",
                flush=True,
            )
    # each decoder alone, as a live stream runs it: one stretch of hops after its warm-up, nothing else in between
    print(f"\n{name} {tn}: each decoder alone, {hops} hops in one stretch after its warm-up (as in a live stream), CPU ms per hop; x: against torch float32, alone, in this run\n")
    print("| decoder | hop | median | mean | p99 | median x | p99 x |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for hop in (20, 40):
        x = np.random.default_rng(2).standard_normal((warm + hops * hop + hop, 16)).astype(np.float32)
        alone = {k: time_hops(d, x, hop, warm, hops) for k, d in decs.items()}
        base = alone["torch float32"]
        for k, a in alone.items():
            print(f"| {k} | {hop / 2:g} ms | {np.median(a):.3f} | {a.mean():.3f} | {np.percentile(a, 99):.3f} | {np.median(a) / np.median(base):.2f} | {np.percentile(a, 99) / np.percentile(base, 99):.2f} |", flush=True)
    print()


def int8_error(ckpt: str, store: str, session: str, tmp: str) -> None:
    """`e2t export --quantize int8` against the float32 model on a stored session: the
    whole session's sEMG through the torch float32 decoder and the ONNX int8 one (20 ms
    hops, interpolate mode): the largest and RMS difference of the outputs (control
    units 0-1, or radians), as a fraction of the float32 outputs' standard deviation,
    and both models' RMSE against the recorded controls."""
    from e2t.store.session_window import resolve_session
    from e2t.store import open_store
    from e2t.stream.export import export_onnx
    from e2t.learn.checkpoint import load

    model, tn = load(ckpt)
    st = open_store(store)
    s = st.session(resolve_session(st, session))
    emg = np.asarray(s.emg[:], np.float32)
    ref = Decoder(model, tn).run(emg, 40)
    print(f"\nint8 against float32: {ckpt} ({tn}) on session {s.name} ({len(emg) / 2000:.0f} s of sEMG, {len(ref)} outputs at 500 Hz)\n")
    print("| decoder | max abs diff | RMS diff | RMS diff / std | p99 abs diff | RMSE against the recorded |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    truth = np.asarray(s.tendon.ctrl[:], np.float32)[ref.index // int(s.tendon.factor)] if model.out_channels == 39 else np.asarray(s.joint_angles[:], np.float32)[ref.index]
    ok = np.isfinite(truth).all(axis=1)
    rec = lambda v: float(np.sqrt(((v[ok] - truth[ok]) ** 2).mean()))  # noqa: E731
    sd = float(ref.values.std())
    print(f"| torch float32 | - | - | - | - | {rec(ref.values):.4f} |")
    for q in (None, "int8"):
        p = export_onnx(model, os.path.join(tmp, f"err-{q or 'f32'}.onnx"), quantize=q)
        o = Decoder(model, tn, backend="onnx", onnx_path=p).run(emg, 40)
        n = min(len(o), len(ref))
        e = o.values[:n] - ref.values[:n]
        rms = float(np.sqrt((e**2).mean()))
        print(f"| ONNX {q or 'float32'} | {np.abs(e).max():.2e} | {rms:.2e} | {rms / sd:.3f} | {np.percentile(np.abs(e), 99):.2e} | {rec(o.values):.4f} |", flush=True)
    print(f"\nthe float32 outputs' standard deviation (all channels): {sd:.4f}\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hops", type=int, default=300, help="timed hops per network and hop size (default 300)")
    ap.add_argument("--networks", default=",".join(NETWORKS))
    ap.add_argument("--no-onnx", action="store_true")
    ap.add_argument("--no-lsl", action="store_true")
    ap.add_argument("--variants", default="tds", help="networks whose torch float32, ONNX float32 and ONNX int8 decoders are timed against each other in one process ('' for none; default tds)")
    ap.add_argument("--int8-error", nargs=3, default=None, metavar=("CKPT", "STORE", "SESSION"), help="int8 against float32 on a stored session, for a trained checkpoint")
    ap.add_argument("--baseline", default=None, metavar="DECODER_PY", help="an earlier revision's e2t/stream/decoder.py, from before it was split into steps, runner and decoder (git show REV:python/e2t/stream/decoder.py > FILE): its full TDS decoder timed against this one, interleaved in one process")
    args = ap.parse_args()
    unknown = [n for n in filter(None, args.networks.split(",")) if n not in NETWORKS]
    if unknown:
        ap.error(f"--networks: unknown {', '.join(unknown)}; known: {', '.join(NETWORKS)}")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    onnx_ok = not args.no_onnx
    if onnx_ok:
        try:
            import onnx  # noqa: F401
            import onnxruntime  # noqa: F401
        except ImportError:
            onnx_ok = False
    print(f"one thread; load average at start {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; {args.hops} hops each")
    if args.baseline:
        compare_baseline(args.baseline, args.hops)
    tmp = tempfile.mkdtemp(prefix="e2t-bench-stream-")
    if onnx_ok:
        for name in filter(None, args.variants.split(",")):
            compare_variants(name, args.hops, tmp)
        if args.int8_error:
            int8_error(*args.int8_error, tmp)
    nets = list(filter(None, args.networks.split(",")))
    if nets:
        print()
        print("CPU time of the decoding thread per hop (ms); wall: the same hops' wall-clock time")
        print()
        print("| network | task | parameters | frame every | MFLOP a frame | hop | torch median | torch mean | torch p99 | torch p99, a frame's work in one hop | ONNX median | ONNX mean | ONNX p99 | torch wall p99 | look-ahead (ms) | algorithmic latency (ms): interpolate / hold |")
        print("| --- | --- |" + " ---: |" * 14)
    rng = np.random.default_rng(0)
    for name in nets:
        tn = NETWORKS[name]
        t = task(tn)
        m = build(name, t).eval()
        init = np.zeros(t.out_channels, np.float32) if getattr(m, "needs_initial_pose", False) else None
        warm = m.left_context + 400
        x = rng.standard_normal((warm + args.hops * 40 + 40, t.in_channels)).astype(np.float32)
        dec = Decoder(m, tn, initial_pose=init)
        whole = Decoder(m, tn, initial_pose=init, spread=False)  # the TDS's work for a frame all in the hop completing it
        onnx_dec = None
        if onnx_ok:
            from e2t.stream.export import export_onnx

            p = export_onnx(m, os.path.join(tmp, f"{name}.onnx"))
            onnx_dec = Decoder(m, tn, initial_pose=init, backend="onnx", onnx_path=p)
        look = dec.lookahead / 2.0
        mflop = step_mflop(m)
        for hop in (20, 40):
            a = time_hops(dec, x, hop, warm, args.hops)
            w = time_hops(dec, x, hop, warm, args.hops, clock=time.perf_counter)
            b = time_hops(whole, x, hop, warm, args.hops)
            o = time_hops(onnx_dec, x, hop, warm, args.hops) if onnx_dec is not None else None
            on = f"{np.median(o):.3f} | {o.mean():.3f} | {np.percentile(o, 99):.3f}" if o is not None else "- | - | -"
            hop_ms = hop / 2.0
            print(f"| {name} | {tn} | {count_parameters(m):,} | {dec.stride / 2:g} ms | {mflop:.1f} | {hop_ms:g} ms | {np.median(a):.3f} | {a.mean():.3f} | {np.percentile(a, 99):.3f} | {np.percentile(b, 99):.3f} | {on} | {np.percentile(w, 99):.3f} | {look:.1f} | {hop_ms + look:.1f} / {hop_ms:.1f} |", flush=True)
    print()
    if not args.no_lsl:
        from e2t.stream.lsl import LslSink, paced_chunks, pylsl, run_stream

        try:
            pylsl()
        except Exception as e:  # noqa: BLE001
            print(f"replay through LSL: skipped ({e})")
            return
        m = build("tds", task("emg2tendon")).eval()
        seconds = 30.0
        x = rng.standard_normal((int(seconds * 2000), 16)).astype(np.float32)
        backends = [("torch", {})]
        if onnx_ok:
            from e2t.stream.export import export_onnx

            backends.append(("ONNX", {"backend": "onnx", "onnx_path": export_onnx(m, os.path.join(tmp, "replay-tds.onnx"))}))
            backends.append(("ONNX int8", {"backend": "onnx", "onnx_path": export_onnx(m, os.path.join(tmp, "replay-tds-int8.onnx"), quantize="int8")}))
        for label, kw in backends:
            for speed in (0.0, 20.0, 40.0):
                # a paced replay hands a decoder that fell behind the chunks due at once (as LSL does): at 20x it keeps up if it can
                chunks = paced_chunks(x, 100.0, speed, 40)
                sink = LslSink(f"e2t-bench-{os.getpid()}-{label}-{speed:g}", 39, 500.0)
                c0 = time.process_time()
                log = run_stream(Decoder(m, "emg2tendon", mode="hold", **kw), chunks, sink, keep=False)
                cpu = time.process_time() - c0
                pace = "unpaced" if not speed else f"paced at {speed:g}x"
                print(
                    f"replay, full-size TDS emg2tendon ({label}, hold), 20 ms chunks {pace} out through an LSL outlet: {seconds:g} s of sEMG in {log.wall_s:.2f} s wall "
                    f"= {seconds / log.wall_s:.1f}x real time ({len(log.samples)} pushes); {cpu:.2f} s of CPU (all threads) = {seconds / cpu:.1f}x real time per core",
                    flush=True,
                )
        print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
