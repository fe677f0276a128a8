"""The ONNX frame hop of the full TDS emg2tendon in the formats e2t has exported, timed
against each other in one process (alternating blocks: the same machine state).

A frame hop is what onnxruntime does for the hop that completes a frame: the frame step
(one stride, 80 samples) and the two MLP decoder steps the frame completes. Formats:

- 0: the frame step with a static time axis, the decoder steps in torch (the revision
  before the decoder step was exported to ONNX);
- A: the frame step with a dynamic time axis, the decoder step a second session (two
  decoder calls a frame): what `e2t export` wrote at the start of this work;
- B: A with a static time axis;
- C: B with the decoder's steps folded into the frame step's graph (one call a frame);
- D: C time-major, every convolution a matrix product over its windows (`e2t.stream.
  steps.TdsStep(time_major=True)`, `FoldedStep`: what `e2t export` writes now), run with
  numpy feeds;
- E: D run by e2t's runner (`OnnxRunner`: onnxruntime's I/O binding, double-buffered);
- F, G: D and E with `--quantize int8`;
- and D under other session options (spinning on or off, no CPU memory arena, graph
  optimisation level EXTENDED instead of ALL).

All on one thread (intra- and inter-op 1, sequential). Prints the CPU time per frame
hop (median, mean, p99) and, first, that every float32 format gives the same controls.

    python bench/bench_onnx_formats.py [--blocks 16] [--per 40] [--lead 2]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

import e2t.stream.export as E
from e2t.models import build
from e2t.stream.steps import RolloutStep, TdsStep, frame_step, time_major_shape
from e2t.stream.onnx_step import OnnxRunner
from e2t.learn.tasks import task


class _ConvFold(nn.Module):
    """C: the channels-major frame step (onnxruntime's Conv) and the two decoder steps."""

    def __init__(self, model):
        super().__init__()
        self.tds, self.rs = TdsStep(model.net), RolloutStep(model)

    def forward(self, x, fprev, dstate, first, *state):
        out = self.tds(x, *state)
        f = out[0][..., -1]
        zero = torch.zeros_like(first)
        s1 = first * dstate + (1 - first) * self.rs(fprev, f, zero + 0.5, dstate, zero)[0]
        s2 = self.rs(f, f, zero, s1, zero)[0]
        return (f, torch.stack([s1, s2], 1), *out[1:])


def _session(path, spin=None, arena=True, level=ort.GraphOptimizationLevel.ORT_ENABLE_ALL):
    o = ort.SessionOptions()
    o.intra_op_num_threads = o.inter_op_num_threads = 1
    o.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    o.graph_optimization_level = level
    o.enable_cpu_mem_arena = arena
    if spin is not None:
        o.add_session_config_entry("session.intra_op.allow_spinning", spin)
    return ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])


class _Separate:
    """A, B: the frame step, then the decoder step twice (its own session)."""

    def __init__(self, frame_path, dec_path, shapes, names):
        self.fs, self.ds, self.names = _session(frame_path), _session(dec_path), names
        self.state = [np.zeros(s, np.float32) for s in shapes]
        self.fprev = self.d = None

    def hop(self, x):
        out = self.fs.run(None, {"x": np.ascontiguousarray(x.T)[None], **dict(zip(self.names, self.state))})
        f, self.state = out[0][0, :, -1][None], out[1:]
        fprev = f if self.fprev is None else self.fprev
        d = np.zeros((1, 39), np.float32) if self.d is None else self.d
        if self.fprev is not None:  # the step between the previous frame and this one
            d = self.ds.run(None, {"fa": fprev, "fb": f, "w": np.full((1, 1), 0.5, np.float32), "state": d})[0]
        self.d = self.ds.run(None, {"fa": f, "fb": f, "w": np.zeros((1, 1), np.float32), "state": d})[0]
        self.fprev = f
        return self.d


class _TorchDecoder(_Separate):
    """0: the frame step (static time axis) in onnxruntime, the decoder steps in torch
    (`e2t.stream.runner.run_mlp`): the revision before the decoder step was exported."""

    def __init__(self, frame_path, model, shapes, names):
        from e2t.stream.runner import mlp_plan

        self.fs, self.names, self.model = _session(frame_path), names, model
        self.plan = mlp_plan(model.head)
        self.state = [np.zeros(s, np.float32) for s in shapes]
        self.fprev = self.d = None

    def _dec(self, fa, fb, w, d):
        from e2t.stream.runner import run_mlp

        feat = (1 - np.float32(w)) * fa + np.float32(w) * fb
        o = run_mlp(self.plan, torch.cat([torch.from_numpy(feat), torch.from_numpy(d)], -1))
        return self.model.next_state(o, torch.from_numpy(d), 0).numpy()

    def hop(self, x):
        out = self.fs.run(None, {"x": np.ascontiguousarray(x.T)[None], **dict(zip(self.names, self.state))})
        f, self.state = out[0][0, :, -1][None], out[1:]
        d = np.zeros((1, 39), np.float32) if self.d is None else self.d
        if self.fprev is not None:
            d = self._dec(self.fprev, f, 0.5, d)
        self.d = self._dec(f, f, 0.0, d)
        self.fprev = f
        return self.d


class _Folded:
    """C, D, F: one graph a frame, numpy feeds."""

    def __init__(self, path, shapes, names, **opts):
        self.s, self.names = _session(path, **opts), names
        self.inputs = {i.name for i in self.s.get_inputs()}
        self.state = [np.zeros(s, np.float32) for s in shapes]
        self.fprev, self.d = np.zeros((1, 64), np.float32), np.zeros((1, 39), np.float32)
        self.first = np.ones((1, 1), np.float32)

    def hop(self, x):
        feed = {"x": np.ascontiguousarray(x.T)[None], "fprev": self.fprev, "dstate": self.d, "first": self.first, **dict(zip(self.names, self.state))}
        out = self.s.run(None, {k: v for k, v in feed.items() if k in self.inputs})
        self.fprev, self.d, self.state = out[0].reshape(1, -1), out[1][0, -1:], out[2:]
        self.first = np.zeros((1, 1), np.float32)
        return self.d


class _Runner:
    """E, G: e2t's runner (I/O binding), its first call the first kept frame."""

    def __init__(self, path):
        self.r = OnnxRunner(path)
        self.st = self.r.initial_state()
        self.r.calls = self.r.kept_from

    def hop(self, x):
        _, self.st = self.r(x, self.st)
        self.r.steps.clear()
        return np.array(self.r.io.out["steps"][0, -1:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--blocks", type=int, default=16, help="alternating blocks (default 16)")
    ap.add_argument("--per", type=int, default=40, help="timed frame hops per block (default 40)")
    ap.add_argument("--lead", type=int, default=2, help="untimed frame hops at the start of each block, so that a block does not time the cache the previous one left (default 2)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    d = Path(tempfile.mkdtemp(prefix="e2t-bench-onnx-"))
    m = build("tds", task("emg2tendon")).eval()
    step = frame_step(m).eval()
    st0 = step.initial_state()
    names = [f"state{i}" for i in range(len(st0))]
    outs = ["frame", *(n + "_out" for n in names)]
    x0, rs = torch.zeros(1, 16, 80), RolloutStep(m).eval()
    E.write_graph(step, (x0, *st0), d / "static.onnx", ["x", *names], outs, {}, 17)
    E.write_graph(step, (x0, *st0), d / "dynamic.onnx", ["x", *names], outs, {}, 17, {"x": {2: "samples"}, "frame": {2: "frames"}})
    E.write_graph(rs, (torch.zeros(1, 64), torch.zeros(1, 64), torch.zeros(1, 1), torch.zeros(1, 39), torch.zeros(1, 1)), d / "decoder.onnx", ["fa", "fb", "w", "state", "position"], ["state_out"], {}, 17)
    E.write_graph(_ConvFold(m).eval(), (x0, torch.zeros(1, 64), torch.zeros(1, 39), torch.zeros(1, 1), *st0), d / "conv-fold.onnx", ["x", "fprev", "dstate", "first", *names], ["frame", "steps", *outs[1:]], {}, 17)
    f32, q8 = E.export_onnx(m, d / "f32.onnx"), E.export_onnx(m, d / "int8.onnx", quantize="int8")
    cm = [tuple(s) for s in step.state_shapes]
    tm = [time_major_shape(s) for s in step.state_shapes]
    variants = {
        "0: static time axis, the decoder in torch (the revision before the decoder step was exported)": _TorchDecoder(d / "static.onnx", m, cm, names),
        "A: dynamic time axis, decoder a second session (at the start of this work)": _Separate(d / "dynamic.onnx", d / "decoder.onnx", cm, names),
        "B: A with a static time axis": _Separate(d / "static.onnx", d / "decoder.onnx", cm, names),
        "C: B, the decoder's steps folded into the frame step's graph": _Folded(d / "conv-fold.onnx", cm, names),
        "D: C time-major, the convolutions matrix products (e2t export now)": _Folded(f32, tm, names),
        "E: D run by e2t's runner (I/O binding: the default)": _Runner(f32),
        "F: D int8 (--quantize int8)": _Folded(q8, tm, names),
        "G: E int8 (--quantize int8, e2t's runner)": _Runner(q8),
        "D, spinning off": _Folded(f32, tm, names, spin="0"),
        "D, spinning on": _Folded(f32, tm, names, spin="1"),
        "D, no CPU memory arena": _Folded(f32, tm, names, arena=False),
        "D, optimisation level EXTENDED": _Folded(f32, tm, names, level=ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED),
    }
    x = np.random.default_rng(0).standard_normal((2000, 80, 16)).astype(np.float32)
    last = {k: [v.hop(x[i]) for i in range(30)][-1] for k, v in variants.items()}
    ref = last[next(iter(variants))]
    print("the controls after 30 frames, max |diff| against 0: " + "; ".join(f"{k.split(':')[0]} {float(np.abs(v - ref).max()):.1e}" for k, v in last.items()))
    res: dict[str, list[float]] = {k: [] for k in variants}
    i = 30
    with torch.inference_mode():
        for blk in range(args.blocks):
            for k, v in (list(variants.items()) if blk % 2 == 0 else list(variants.items())[::-1]):
                for j in range(args.lead + args.per):
                    t0 = time.thread_time()
                    v.hop(x[i % len(x)])
                    if j >= args.lead:
                        res[k].append((time.thread_time() - t0) * 1e3)
                    i += 1
    print(f"\nthe full TDS emg2tendon's ONNX frame hop (the frame step and its two decoder steps), CPU ms, one thread; {args.blocks} alternating blocks of {args.per} timed after {args.lead} untimed; load average {os.getloadavg()[0]:.1f}\n")
    print("| format | median | mean | p99 |")
    print("| --- | ---: | ---: | ---: |")
    for k, a in res.items():
        a = np.asarray(a)
        print(f"| {k} | {np.median(a):.3f} | {a.mean():.3f} | {np.percentile(a, 99):.3f} |")


if __name__ == "__main__":
    main()
