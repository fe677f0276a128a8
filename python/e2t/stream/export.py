"""The streaming step as ONNX, and onnxruntime running it.

`export_onnx(model, path)` writes the frame step of a streaming model (`e2t.stream.
steps.frame_step`), one network stride a call: inputs `x` (1, in_channels, stride)
and `state0..` (the per-layer left context), outputs `frame` and `state0_out..` (the
new state, the same shapes). A TDS is exported time-major (`TdsStep(...,
time_major=True)`: its layers the ops the torch runner runs, every convolution one
matrix product of its windows gathered by constant indices; each state (frames,
channels), metadata `state_layout`). onnxruntime runs these products faster than its
`Conv` (full TDS emg2tendon, the frame step and its two decoder steps, one core: 0.79
against 1.30 ms a frame) and quantizes them (`--quantize int8`). The graph's metadata
holds what a runtime needs to feed it (`left_context`, `stride`, `in_channels`, the
state shapes). For a TDS read-out or SensingDynamics the frame is the network's output
before its interpolation (and the sigmoid of muscle controls). For the stateful
decoders (`StatefulPose`) the frame is the TDS features, and the decoder's steps are
exported too: where the TDS stride is a whole number m of rollout steps (the
full-size networks: 80 samples, 2 steps) folded into the frame step's graph
(`FoldedStep`, metadata `fold`: m; one onnxruntime call per frame), else as a second
file beside it (`decoder_path`, `RolloutStep`). `quantize="int8"` writes
onnxruntime's dynamic int8 quantization of the same graphs instead (`e2t.stream.
quantize`: an explicit, approximate option). `e2t.stream.onnx_step.OnnxRunner` runs
such a file in onnxruntime on one thread, in place of the torch step inside
`Decoder(..., backend="onnx")`.
"""

from __future__ import annotations

import json
from pathlib import Path

from torch import nn

from e2t.errors import StreamError
from e2t.stream.steps import RolloutStep, TdsStep, frame_step
from e2t.stream.onnx_step import OnnxRunner, read_metadata  # re-exported: the writer and its reader in one place
from e2t.stream.onnx_step import need as _need


def decoder_path(path) -> Path:
    """Where `export_onnx` writes a stateful decoder's decoder step: beside the frame
    step, `NAME.decoder.onnx` for `NAME.onnx`."""
    path = Path(path)
    return path.with_name(f"{path.stem}.decoder.onnx")


def write_graph(module, args, path: Path, inputs: list[str], outputs: list[str], meta: dict, opset: int, dynamic_axes=None, quantize: str | None = None) -> Path:
    """`module` traced on `args` to ONNX at `path` (written whole, then moved into place):
    the named inputs and outputs, `meta` as JSON metadata, its constants as initializers,
    `quantize="int8"` quantized; returns `path`."""
    import warnings

    import torch

    onnx = _need("onnx", "ONNX export")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(tmp), input_names=inputs, output_names=outputs, opset_version=opset, dynamo=False, do_constant_folding=True, dynamic_axes=dynamic_axes)
    m = constants_as_initializers(onnx.load(str(tmp)))
    if quantize:
        from e2t.stream.quantize import quantize_int8

        m = quantize_int8(m)
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, json.dumps(v)
    onnx.save(m, str(tmp))
    tmp.replace(path)
    return path


def constants_as_initializers(model):
    """The graph's `Constant` tensors as initializers (in place; returns the model): a
    time-major `TdsStep`'s weights are its ops' reordered tensors, which the trace
    records as constants; as initializers they are where tools look for weights (the
    int8 quantizer among them), as a module's parameters would be."""
    from onnx import helper

    g, nodes = model.graph, []
    for n in g.node:
        if n.op_type == "Constant" and len(n.attribute) == 1 and n.attribute[0].name == "value":
            t = helper.get_attribute_value(n.attribute[0])
            t.name = n.output[0]
            g.initializer.append(t)
        else:
            nodes.append(n)
    del g.node[:]
    g.node.extend(nodes)
    return model


class FoldedStep(nn.Module):
    """A stateful decoder's frame step and the m decoder steps its frame completes, as
    one module (exported as one graph: one onnxruntime call per frame), where the TDS
    stride is m rollout steps: `forward(x, fprev, dstate, first, position, *state,
    *hidden)` -> `(frame (1, features), steps (1, m, outputs), *state_out,
    *hidden_out)`. For frame k the steps are (k - 1) m + j, j = 1..m: step j < m lies
    between the previous frame `fprev` and this one (weight j / m of this one), step m
    on this frame; `dstate` is the output before them, `position` (1, m) 1.0 for the
    steps that predict positions, `hidden` the LSTM's (h, c). `first` (1, 1) is 1.0 at
    the first kept frame, whose steps before step m do not exist: they leave the state
    as it is (exactly: `first * kept + (1 - first) * new`). `steps[:, j - 1]` is step
    j's output, the state after it."""

    def __init__(self, model, step):
        super().__init__()
        cfg = model.config
        every = int(round(cfg.sample_hz / cfg.rollout_hz))
        self.step, self.rs, self.m = step, RolloutStep(model), step.stride // every
        self.n_state = len(step.state_shapes)

    def forward(self, x, fprev, dstate, first, position, *rest):
        """One frame step and its m decoder steps (the inputs and outputs of the class docstring)."""
        import torch

        out = self.step(x, *rest[: self.n_state])
        f = out[0][..., -1]
        s, hid, steps = dstate, list(rest[self.n_state :]), []
        for j in range(1, self.m + 1):
            pos = position[:, j - 1 : j]
            if j < self.m:
                r = self.rs(fprev, f, torch.full_like(first, j / self.m), s, pos, *hid)
                s, hid = first * s + (1 - first) * r[0], [first * a + (1 - first) * b for a, b in zip(hid, r[1:])]
            else:
                r = self.rs(f, f, torch.zeros_like(first), s, pos, *hid)
                s, hid = r[0], list(r[1:])
            steps.append(s)
        return (f, torch.stack(steps, 1), *out[1:], *hid)


def fold_steps(model, step) -> int:
    """The decoder steps a frame completes where a stateful decoder's steps fold into its
    frame step (the TDS stride a whole number of rollout steps), else 0."""
    from e2t.models.vemg2pose import StatefulPose

    if not isinstance(model, StatefulPose) or not isinstance(step, TdsStep):
        return 0
    cfg = model.config
    every = cfg.sample_hz / cfg.rollout_hz
    if abs(every - round(every)) > 1e-9 or step.stride % int(round(every)):
        return 0
    return step.stride // int(round(every))


def export_onnx(model, path, opset: int = 17, quantize: str | None = None) -> Path:
    """Write the streaming frame step of `model` to `path` (ONNX); a stateful decoder's
    steps folded into it (`FoldedStep`) or, where they do not fold, to
    `decoder_path(path)`; returns `path`. `quantize="int8"`: onnxruntime's dynamic int8
    quantization of the graphs' matrix products (`e2t.stream.quantize`), not the exact
    float32 model."""
    import torch

    from e2t.models.vemg2pose import StatefulPose

    _need("onnx", "ONNX export")
    if quantize not in (None, "int8"):
        raise StreamError(f"quantize must be None or 'int8', got {quantize!r}")
    path = Path(path)
    step = frame_step(model, time_major=True).eval()  # a TDS time-major: its ops, the state (frames, channels)
    state = step.initial_state()
    x = torch.zeros(1, step.in_channels, step.stride)
    names = [f"state{i}" for i in range(len(state))]
    meta = {
        "e2t": "stream-step/1", "left_context": step.left_context, "stride": step.stride, "in_channels": step.in_channels,
        "state_shapes": [list(s) for s in step.state_shapes], "network": type(model).__name__, "batched": False,
        "state_layout": "time-major" if getattr(step, "time_major", False) else "channels-major",
    }  # fmt: skip
    if quantize:
        meta["quantize"] = quantize
    m = fold_steps(model, step)
    if isinstance(model, StatefulPose):
        rs = RolloutStep(model).eval()
        cfg = model.config
        hid = ["h", "c"] if rs.lstm else []
        dmeta = {
            "features": rs.features, "out_channels": rs.out_channels, "hidden_shape": list(rs.hidden_shape) if rs.lstm else None,
            "rollout_every": int(round(cfg.sample_hz / cfg.rollout_hz)), "position_steps": int(model.position_steps), "frame_stride": step.stride,
        }  # fmt: skip
        if m:  # one graph, one call per frame
            fs = FoldedStep(model, step).eval()
            meta.update(dmeta, fold=m)
            args = (x, torch.zeros(1, rs.features), torch.zeros(1, rs.out_channels), torch.zeros(1, 1), torch.zeros(1, m), *state, *rs.initial_hidden())
            ins = ["x", "fprev", "dstate", "first", "position", *names, *hid]
            outs = ["frame", "steps", *(n + "_out" for n in names), *(h + "_out" for h in hid)]
            return write_graph(fs, args, path, ins, outs, meta, opset, quantize=quantize)
        args = (torch.zeros(1, rs.features), torch.zeros(1, rs.features), torch.zeros(1, 1), torch.zeros(1, rs.out_channels), torch.zeros(1, 1), *rs.initial_hidden())
        dmeta = {"e2t": "stream-decoder/1", **dmeta, **({"quantize": quantize} if quantize else {})}
        dp = write_graph(rs, args, decoder_path(path), ["fa", "fb", "w", "state", "position", *hid], ["state_out", *(h + "_out" for h in hid)], dmeta, opset, quantize=quantize)
        meta["decoder"] = dp.name
    return write_graph(step, (x, *state), path, ["x", *names], ["frame", *(n + "_out" for n in names)], meta, opset, quantize=quantize)


__all__ = ["FoldedStep", "OnnxRunner", "constants_as_initializers", "decoder_path", "export_onnx", "fold_steps", "read_metadata", "write_graph"]
