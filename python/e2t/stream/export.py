"""The streaming step as ONNX, and onnxruntime running it.

`export_onnx(model, path)` writes the frame step of a streaming model (`e2t.stream.
decoder.frame_step`): inputs `x` (1, in_channels, stride) and `state0..` (the
per-layer left context), outputs `frame` (1, features, 1) and `state0_out..` (the
new state, the same shapes). The graph's metadata holds what a runtime needs to feed
it (`left_context`, `stride`, `in_channels`, the state shapes). For a TDS read-out or
SensingDynamics the frame is the network's output before its interpolation (and the
sigmoid of muscle controls); for the stateful decoders (`StatefulPose`) it is the TDS
features, and the decoder (an MLP or LSTM step every 20 ms) stays in torch.
`OnnxRunner` runs such a file in onnxruntime on one thread, in place of the torch step
inside `Decoder(..., backend="onnx")`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from e2t.stream.decoder import StreamError, frame_step


def _need(module: str, what: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise StreamError(f"{what} needs {module}, which is not installed: pip install 'e2t[stream]'") from None


def export_onnx(model, path, opset: int = 17) -> Path:
    """Write the streaming frame step of `model` to `path` (ONNX); returns the path."""
    import torch

    _need("onnx", "ONNX export")
    step = frame_step(model).eval()
    x = torch.zeros(1, step.in_channels, step.stride)
    state = step.initial_state()
    names = [f"state{i}" for i in range(len(state))]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    import warnings

    with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            step, (x, *state), str(tmp), input_names=["x", *names], output_names=["frame", *(n + "_out" for n in names)],
            opset_version=opset, dynamo=False, do_constant_folding=True,
        )  # fmt: skip
    onnx = _need("onnx", "ONNX export")
    m = onnx.load(str(tmp))
    meta = {
        "e2t": "stream-step/1", "left_context": step.left_context, "stride": step.stride, "in_channels": step.in_channels,
        "state_shapes": [list(s) for s in step.state_shapes], "network": type(model).__name__,
    }  # fmt: skip
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, json.dumps(v)
    onnx.save(m, str(tmp))
    tmp.replace(path)
    return path


def read_metadata(path) -> dict:
    onnx = _need("onnx", "reading an ONNX step")
    try:
        m = onnx.load(str(path), load_external_data=False)
    except Exception as e:  # onnx raises its own DecodeError and friends
        raise StreamError(f"{path}: not a readable ONNX file ({e})") from None
    meta = {p.key: json.loads(p.value) for p in m.metadata_props}
    if meta.get("e2t") != "stream-step/1":
        raise StreamError(f"{path}: not an e2t streaming step (written by e2t export)")
    return meta


class OnnxRunner:
    """An exported step in onnxruntime (one thread): `(x (stride, channels), state) ->
    (frame (features,), state)`, as `e2t.stream.decoder.TorchRunner`."""

    def __init__(self, path, threads: int = 1):
        ort = _need("onnxruntime", "running an ONNX step")
        self.path = Path(path)
        self.meta = read_metadata(path)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = int(threads)
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.shapes = [tuple(s) for s in self.meta["state_shapes"]]
        self.names = [f"state{i}" for i in range(len(self.shapes))]
        self.stride, self.left_context, self.in_channels = int(self.meta["stride"]), int(self.meta["left_context"]), int(self.meta["in_channels"])

    @staticmethod
    def from_step(step, path) -> OnnxRunner:
        if path is None:
            raise StreamError("backend='onnx' needs onnx_path (a file written by e2t export)")
        r = OnnxRunner(path)
        if (r.stride, r.left_context, r.in_channels, r.shapes) != (step.stride, step.left_context, step.in_channels, [tuple(s) for s in step.state_shapes]):
            raise StreamError(f"{path}: exported from another network (stride {r.stride}, left context {r.left_context}, {r.in_channels} channels)")
        return r

    def initial_state(self):
        return [np.zeros(s, np.float32) for s in self.shapes]

    def __call__(self, x: np.ndarray, state):
        feed = {"x": np.ascontiguousarray(x.T)[None], **dict(zip(self.names, state))}
        out = self.session.run(None, feed)
        return out[0][0, :, -1], out[1:]


__all__ = ["OnnxRunner", "export_onnx", "read_metadata"]
