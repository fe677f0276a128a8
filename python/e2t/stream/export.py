"""The streaming step as ONNX, and onnxruntime running it.

`export_onnx(model, path)` writes the frame step of a streaming model (`e2t.stream.
decoder.frame_step`): inputs `x` (1, in_channels, stride) and `state0..` (the
per-layer left context), outputs `frame` (1, features, 1) and `state0_out..` (the
new state, the same shapes); a TDS step (metadata `batched`) takes any whole number n
of strides at once, `x` (1, in_channels, n * stride) -> `frame` (1, features, n). The graph's metadata holds what a runtime needs to feed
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

from e2t.stream.decoder import TdsStep, frame_step
from e2t.stream.onnx_step import OnnxRunner, read_metadata  # re-exported: the writer and its reader in one place
from e2t.stream.onnx_step import need as _need


def decoder_path(path) -> Path:
    """Where `export_onnx` writes a stateful decoder's decoder step: beside the frame
    step, `NAME.decoder.onnx` for `NAME.onnx`."""
    path = Path(path)
    return path.with_name(f"{path.stem}.decoder.onnx")


def _export(module, args, path: Path, inputs: list[str], outputs: list[str], meta: dict, opset: int, dynamic_axes=None) -> Path:
    import warnings

    import torch

    onnx = _need("onnx", "ONNX export")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(tmp), input_names=inputs, output_names=outputs, opset_version=opset, dynamo=False, do_constant_folding=True, dynamic_axes=dynamic_axes)
    m = onnx.load(str(tmp))
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, json.dumps(v)
    onnx.save(m, str(tmp))
    tmp.replace(path)
    return path


def export_onnx(model, path, opset: int = 17) -> Path:
    """Write the streaming frame step of `model` to `path` (ONNX), and for a stateful
    decoder (`StatefulPose`) its decoder step to `decoder_path(path)`; returns `path`."""
    import torch

    from e2t.models.vemg2pose import StatefulPose
    from e2t.stream.decoder import RolloutStep

    _need("onnx", "ONNX export")
    path = Path(path)
    step = frame_step(model).eval()
    x = torch.zeros(1, step.in_channels, step.stride)
    state = step.initial_state()
    names = [f"state{i}" for i in range(len(state))]
    meta = {
        "e2t": "stream-step/1", "left_context": step.left_context, "stride": step.stride, "in_channels": step.in_channels,
        "state_shapes": [list(s) for s in step.state_shapes], "network": type(model).__name__,
    }  # fmt: skip
    if isinstance(model, StatefulPose):
        rs = RolloutStep(model).eval()
        cfg = model.config
        args = (torch.zeros(1, rs.features), torch.zeros(1, rs.features), torch.zeros(1, 1), torch.zeros(1, rs.out_channels), torch.zeros(1, 1), *rs.initial_hidden())
        hid = ["h", "c"] if rs.lstm else []
        dmeta = {
            "e2t": "stream-decoder/1", "features": rs.features, "out_channels": rs.out_channels, "hidden_shape": list(rs.hidden_shape) if rs.lstm else None,
            "rollout_every": int(round(cfg.sample_hz / cfg.rollout_hz)), "position_steps": int(model.position_steps), "frame_stride": step.stride,
        }  # fmt: skip
        dp = _export(rs, args, decoder_path(path), ["fa", "fb", "w", "state", "position", *hid], ["state_out", *(h + "_out" for h in hid)], dmeta, opset)
        meta["decoder"] = dp.name
    # a TDS step takes any whole number of strides at once (n frames out); a window step one stride
    batched = isinstance(step, TdsStep)
    meta["batched"] = batched
    axes = {"x": {2: "samples"}, "frame": {2: "frames"}} if batched else None
    return _export(step, (x, *state), path, ["x", *names], ["frame", *(n + "_out" for n in names)], meta, opset, axes)


__all__ = ["OnnxRunner", "decoder_path", "export_onnx", "read_metadata"]
