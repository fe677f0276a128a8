"""The streaming step as ONNX, and onnxruntime running it.

`export_onnx(model, path)` writes the frame step of a streaming model (`e2t.stream.
decoder.frame_step`): inputs `x` (1, in_channels, stride) and `state0..` (the
per-layer left context), outputs `frame` (1, features, 1) and `state0_out..` (the
new state, the same shapes). The graph's metadata holds what a runtime needs to feed
it (`left_context`, `stride`, `in_channels`, the state shapes). For a TDS read-out or
SensingDynamics the frame is the network's output before its interpolation (and the
sigmoid of muscle controls); for the stateful decoders (`StatefulPose`) it is the TDS
features, and the decoder (an MLP or LSTM step every 20 ms) stays in torch.
`e2t.stream.onnx_step.OnnxRunner` runs such a file in onnxruntime on one thread, in
place of the torch step inside `Decoder(..., backend="onnx")`.
"""

from __future__ import annotations

import json
from pathlib import Path

from e2t.stream.decoder import frame_step
from e2t.stream.onnx_step import OnnxRunner, read_metadata  # re-exported: the writer and its reader in one place
from e2t.stream.onnx_step import need as _need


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


__all__ = ["OnnxRunner", "export_onnx", "read_metadata"]
