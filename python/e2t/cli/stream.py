"""`e2t stream` and `e2t export` (imported by the command line without torch)."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

import numpy as np


def _torch():
    from e2t.errors import StreamError

    try:
        import torch
    except ImportError:
        raise StreamError("streaming needs PyTorch, which is not installed: pip install 'e2t[models,stream]'") from None
    return torch


def _decoder(args, initial_pose=None):
    from e2t.stream.decoder import Decoder

    backend = "onnx" if getattr(args, "onnx", None) else "torch"
    return Decoder.from_checkpoint(args.model, args.then, output_hz=args.output_hz, mode=args.mode, initial_pose=initial_pose, backend=backend, onnx_path=getattr(args, "onnx", None))


def _initial_pose(args, src):
    """The recorded pose at the first output sample, for the tracking models."""
    from e2t.stream.decoder import Decoder
    from e2t.learn.checkpoint import load_checkpoint

    last = args.then or args.model
    model, _ = load_checkpoint(last)
    if not getattr(model, "needs_initial_pose", False):
        return None
    if src is None:
        raise_ = f"{last} starts from the true pose at its first output: e2t stream gives it one only with --replay (the recorded pose)"
        from e2t.errors import StreamError

        raise StreamError(raise_)
    probe = Decoder.from_checkpoint(args.model, args.then, output_hz=args.output_hz, mode=args.mode, initial_pose=np.zeros(model.out_channels, np.float32))
    i = src.i0 + probe.first
    return np.nan_to_num(np.asarray(src.session.joint_angles[i], dtype=np.float32))


def _cmd_stream(args: argparse.Namespace) -> int:
    from e2t.errors import StreamError
    from e2t.stream.lsl import LslSink, LslSource, ReplaySource, run_stream

    torch = _torch()
    torch.set_num_threads(max(1, args.threads))  # a step is a few small matrix products: more threads only wait on each other
    if (args.lsl_in is None) == (args.replay is None):
        raise StreamError("give one source: --lsl-in NAME (an LSL sEMG stream) or --replay STORE SESSION")
    if args.simulate and args.replay is None:
        raise StreamError("--simulate needs --replay STORE SESSION (the session's recorded start state and pose)")
    src = ReplaySource(args.replay[0], args.replay[1], speed=args.speed, chunk=args.chunk, start=args.start, seconds=args.seconds) if args.replay else None
    dec = _decoder(args, _initial_pose(args, src))
    runner = getattr(getattr(dec, "frames", None), "runner", None)
    if getattr(runner, "quantize", None):
        print(f"e2t stream: {args.onnx} has {runner.quantize} weights (e2t export --quantize): approximate outputs, not the float32 model's (docs/stream.md)")
    source = src if src is not None else LslSource(args.lsl_in, dec.in_channels, timeout=args.timeout, idle=args.idle, seconds=args.seconds)
    sink = None
    if args.lsl_out:
        pose = dec.out_channels != 39
        sink = LslSink(args.lsl_out, dec.out_channels, dec.output_hz, "Pose" if pose else "Control")
        if args.wait_consumer > 0:
            sink.outlet.wait_for_consumers(args.wait_consumer)
    view = None
    if args.view:
        from e2t.pictures.view import LiveView

        view = LiveView(args.view, outputs=dec.out_channels)
    try:
        log = run_stream(dec, source, sink, progress=not args.quiet, view=view)
    except BaseException:
        if view is not None:
            with contextlib.suppress(Exception):  # the stream's own error is the one to report
                view.close()
        raise
    print(f"e2t stream: {log.summary()}; algorithmic latency {log.hop_ms + log.lookahead_ms:.1f} ms (hop {log.hop_ms:.1f} + look-ahead {log.lookahead_ms:.1f})")
    if args.log:
        print(f"stream log: {log.write(args.log)}")
    if args.simulate:
        _simulate(args, dec, src, log, view)
    if view is not None:
        print(f"wrote {view.close()}: the stream's {view.chunks} chunks" + (" and the simulated hand" if args.simulate else "") + "; open it with `rerun FILE.rrd`")
    return 0


def _simulate(args, dec, src, log, view=None) -> None:
    from e2t.pictures.render import render_trajectory
    from e2t.tendon.simulate import simulate_session
    from e2t.errors import SimulateError
    from e2t.errors import StreamError

    out = log.output()
    if not len(out):
        raise StreamError("the stream gave no outputs to simulate")
    s, f = src.session, int(src.session.tendon.factor)
    if dec.every != f:
        raise StreamError(f"--simulate drives MyoHand at its {s.tendon.rate:g} Hz frames: use --output-hz {s.tendon.rate:g}")
    frames = (src.i0 + out.index) // f
    ref = np.asarray(s.joint_angles[src.i0 + out.index[0] : src.i0 + out.index[-1] + 1 : f], dtype=np.float64)
    ref_ok = np.asarray(s.ik_valid[src.i0 + out.index[0] : src.i0 + out.index[-1] + 1 : f], dtype=bool)
    if dec.out_channels == 39:
        try:
            pose = simulate_session(s, np.clip(out.values.astype(np.float64), 0.0, 1.0), start_frame=int(frames[0]))
        except SimulateError as e:
            raise StreamError(f"--simulate: {e}") from None
        what = "MyoHand driven by the streamed controls"
    else:
        pose, what = out.values.astype(np.float64), "the streamed pose"
    ok = np.all(np.isfinite(pose), axis=1) & ref_ok
    err = float(np.degrees(np.mean(np.abs(pose[ok] - ref[ok])))) if ok.any() else float("nan")
    print(f"--simulate: {what} from the recorded state at frame {int(frames[0])} ({len(pose)} frames, {int(ok.sum())} scored): pose error {err:.2f} deg (mean absolute, 20 joints) against the recorded pose")
    c = np.asarray(log.compute_ms)
    a = np.asarray(log.age_ms)
    a = a[np.isfinite(a)]
    print(f"latency: compute per chunk median {np.median(c):.3f} ms, p99 {np.percentile(c, 99):.3f} ms, max {c.max():.3f} ms; look-ahead {log.lookahead_ms:.1f} ms" + (f"; output age at publication median {np.median(a):.1f} ms" if len(a) else ""))
    t0 = float(src.i0 + out.index[0]) / 2000.0
    if view is not None:  # the simulated hand on the stream's timeline, at the model frames
        view.add_hand(np.asarray(out.index, dtype=np.float64) / 2000.0, pose, hand=(s.params or {}).get("hand", "right"))
    info = render_trajectory(args.simulate, pose, reference=ref, reference_valid=ref_ok, rate=500.0, t0=t0, fps=args.fps, title=f"streamed: {Path(args.model).name}", progress=not args.quiet)
    print(f"wrote {info.path} ({info.frames} frames, {info.seconds:.1f} s to render)")


def _cmd_export(args: argparse.Namespace) -> int:
    torch = _torch()

    from e2t.stream.decoder import Decoder
    from e2t.stream.steps import frame_step
    from e2t.stream.export import OnnxRunner, export_onnx
    from e2t.learn.checkpoint import load

    model, name = load(args.model)
    quantize = None if args.quantize == "none" else args.quantize
    path = export_onnx(model, args.onnx, quantize=quantize)
    # the check: torch's step and onnxruntime's on the same random input, a few strides
    step = frame_step(model).eval()
    r = OnnxRunner(path)
    rng = np.random.default_rng(0)
    st_t, st_o, worst = step.initial_state(), r.initial_state(), 0.0
    with torch.inference_mode():
        for _ in range(max(3, -(-step.left_context // step.stride) + 2)):
            x = rng.standard_normal((step.stride, step.in_channels)).astype(np.float32)
            yt, *st_t = step(torch.from_numpy(np.ascontiguousarray(x.T))[None], *st_t)
            yo, st_o = r(x, st_o)
            worst = max(worst, float(np.abs(yt[0, :, -1].numpy() - yo).max()))
    d = Decoder(model, name)
    what = f"{len(step.state_shapes)} state tensors" + (f", the decoder's {r.fold} steps a frame in the same graph" if r.fold else "")
    q = f" (int8 weights: approximate, {path.stat().st_size / 1e6:.1f} MB)" if quantize else ""
    print(f"wrote {path}{q}: the {name} model's streaming step ({step.stride} samples in, one frame out, {what}; left context {step.left_context} samples, look-ahead {d.lookahead} at 500 Hz); onnxruntime vs torch max |diff| {worst:.2e}")
    if r.fold:
        dworst, n = _check_decoder(model, name, path, rng)
        print(f"its decoder's outputs (the frame step and the decoder steps folded into it): onnxruntime vs torch max |diff| {dworst:.2e} over {n} outputs")
        worst = max(worst, dworst)
    elif r.meta.get("decoder"):
        dworst = _check_decoder_step(model, r.rollout_runner(), rng)
        print(f"wrote {r.rollout_runner().path}: its decoder step (features and the previous output in, the next out, every {d.out.R} samples); onnxruntime vs torch max |diff| {dworst:.2e} over 30 chained steps")
        worst = max(worst, dworst)
    if quantize:
        # an approximate model: no 1e-4 check; its error on a real session is the bench's (docs/stream.md)
        print("int8: the differences above are the quantization's on random input; docs/stream.md gives its error on a real session")
        if not np.isfinite(worst):
            print("e2t export: error: the int8 step gives non-finite outputs", file=sys.stderr)
            return 1
        return 0
    if worst > 1e-4:
        print("e2t export: error: onnxruntime's frames differ from torch's by more than 1e-4", file=sys.stderr)
        return 1
    return 0


def _check_decoder(model, name, path, rng, strides: int = 30) -> tuple[float, int]:
    """The whole decoder in torch and with the exported file in onnxruntime on the same
    random input (a random initial pose where the model takes one): the largest
    difference of their outputs, and how many."""
    from e2t.stream.decoder import Decoder

    x = rng.standard_normal((model.left_context + strides * int(model.net.stride), int(model.in_channels))).astype(np.float32)
    init = rng.standard_normal(int(model.out_channels)).astype(np.float32) if getattr(model, "needs_initial_pose", False) else None
    a = Decoder(model, name, initial_pose=init).run(x, 40)
    b = Decoder(model, name, initial_pose=init, backend="onnx", onnx_path=path).run(x, 40)
    n = min(len(a), len(b))
    return (float(np.abs(a.values[:n] - b.values[:n]).max()) if n else float("nan")), n


def _check_decoder_step(model, runner, rng) -> float:
    """torch's `RolloutStep` and onnxruntime's on the same random features, each fed its
    own previous state, over 30 steps (positions first where the model has them)."""
    import torch

    from e2t.stream.steps import RolloutStep

    rs = RolloutStep(model).eval()
    st_t = st_o = torch.zeros(1, rs.out_channels)
    hid_t, hid_o = rs.initial_hidden(), None
    worst = 0.0
    with torch.inference_mode():
        for t in range(30):
            fa, fb = (torch.from_numpy(rng.standard_normal((1, rs.features)).astype(np.float32)) for _ in range(2))
            w = float(t % 2) / 2
            pos = t < model.position_steps
            st_t, *hid_t = rs(fa, fb, torch.full((1, 1), w), st_t, torch.full((1, 1), float(pos)), *hid_t)
            st_o, hid_o = runner(fa.numpy(), fb.numpy(), w, st_o, pos, hid_o)
            worst = max(worst, float(np.abs(st_t.numpy() - st_o).max()))
            st_o = torch.from_numpy(np.asarray(st_o))
    return worst


def add_commands(sub) -> None:
    st = sub.add_parser(
        "stream", help="decode sEMG live: from an LSL stream or a replayed session, to LSL (muscle controls or the pose)",
        description="Stream a model (an e2t checkpoint; two for the two-step chain) over sEMG as it arrives: "
        "--lsl-in NAME (a 16-channel 2 kHz LSL stream) or --replay STORE SESSION (a stored session at --speed x real time), "
        "outputs at --output-hz to the LSL outlet --lsl-out NAME, each stamped with its input sample's timestamp. docs/stream.md.",
    )  # fmt: skip
    st.add_argument("model", help="checkpoint written by e2t train (emg2tendon, emg2pose or tendon2pose)")
    st.add_argument("then", nargs="?", default=None, help="a tendon2pose checkpoint fed the first's controls (the two-step chain)")
    st.add_argument("--lsl-in", default=None, metavar="NAME", help="the LSL sEMG stream to decode (by name)")
    st.add_argument("--replay", nargs=2, default=None, metavar=("STORE", "SESSION"), help="a stored session's sEMG as the source")
    st.add_argument("--lsl-out", default=None, metavar="NAME", help="publish the outputs as this LSL stream")
    st.add_argument("--speed", type=float, default=1.0, help="--replay at this many times real time; 0: as fast as it goes (default 1)")
    st.add_argument("--chunk", type=int, default=40, help="--replay's chunk in samples (default 40: 20 ms hops)")
    st.add_argument("--start", type=float, default=0.0, help="--replay from this many seconds into the session")
    st.add_argument("--seconds", type=float, default=None, help="stop after this many seconds of samples")
    st.add_argument("--output-hz", type=float, default=500.0, help="outputs per second, 2000 / a whole number (default 500)")
    st.add_argument("--mode", choices=("hold", "interpolate"), default="hold", help="hold (default): each output from the samples up to its own, the last frame held (no look-ahead); interpolate: the offline outputs (a look-ahead of up to one frame)")
    st.add_argument("--onnx", default=None, metavar="FILE", help="run the step in onnxruntime from this file (e2t export)")
    st.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for --lsl-in to appear (default 10)")
    st.add_argument("--idle", type=float, default=2.0, help="stop after this many seconds without a sample from --lsl-in (default 2)")
    st.add_argument("--wait-consumer", type=float, default=0.0, metavar="S", help="wait up to S seconds for a consumer of --lsl-out first")
    st.add_argument("--log", default=None, metavar="CSV", help="write the stream log (per chunk: compute time, output age); e2t plot --stream-log draws it")
    st.add_argument("--simulate", default=None, metavar="OUT", help="with --replay: MyoHand driven by the streamed controls (or the streamed pose) beside the recorded pose, to OUT (.gif/.mp4/.png)")
    st.add_argument("--fps", type=float, default=25.0, help="--simulate's video frames per second (default 25)")
    st.add_argument("--threads", type=int, default=1, help="torch threads for the decoder (default 1: one core)")
    st.add_argument("--view", default=None, metavar="FILE.rrd", help="log the incoming sEMG and the decoded outputs (with --simulate, the simulated hand too) to a Rerun recording as they happen (the view extra)")
    st.add_argument("--quiet", action="store_true")
    st.set_defaults(func=_cmd_stream)

    ex = sub.add_parser("export", help="export a model's streaming step (state in, state out) to ONNX, checked against torch")
    ex.add_argument("model", help="checkpoint written by e2t train")
    ex.add_argument("--onnx", required=True, metavar="OUT", help="the ONNX file to write")
    ex.add_argument(
        "--quantize", choices=("none", "int8"), default="none",
        help="none (default): the float32 model, checked against torch to 1e-4; int8: onnxruntime's dynamic int8 quantization of the matrix products "
        "(~4x fewer weight bytes, faster per hop; approximate: its error against float32 is in docs/stream.md)",
    )  # fmt: skip
    ex.set_defaults(func=_cmd_export)


__all__ = ["add_commands"]
