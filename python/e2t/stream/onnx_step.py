"""An exported streaming step run by onnxruntime (one thread), in place of the torch
step inside `Decoder(..., backend="onnx")`; the file's metadata checked first. The
files are written by `e2t.stream.export`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from e2t.errors import StreamError


def need(module: str, what: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise StreamError(f"{what} needs {module}, which is not installed: pip install 'e2t[stream]'") from None


def read_metadata(path, kind: str = "stream-step/1") -> dict:
    onnx = need("onnx", "reading an ONNX step")
    try:
        m = onnx.load(str(path), load_external_data=False)
    except Exception as e:  # onnx raises its own DecodeError and friends
        raise StreamError(f"{path}: not a readable ONNX file ({e})") from None
    meta = {p.key: json.loads(p.value) for p in m.metadata_props}
    if meta.get("e2t") != kind:
        raise StreamError(f"{path}: not an e2t streaming {'step' if kind == 'stream-step/1' else 'decoder step'} (written by e2t export)")
    return meta


class OnnxRunner:
    """An exported step in onnxruntime (one thread): `(x (stride, channels), state) ->
    (frame (features,), state)`, as `e2t.stream.decoder.TorchRunner`; a `batched` step
    (a TDS) takes n whole strides, `(x (n * stride, channels), state) -> (frames (n,
    features), state)`."""

    def __init__(self, path, threads: int = 1):
        ort = need("onnxruntime", "running an ONNX step")
        self.path = Path(path)
        self.meta = read_metadata(path)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = int(threads)
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.shapes = [tuple(s) for s in self.meta["state_shapes"]]
        self.names = [f"state{i}" for i in range(len(self.shapes))]
        self.stride, self.left_context, self.in_channels = int(self.meta["stride"]), int(self.meta["left_context"]), int(self.meta["in_channels"])
        self.batched = bool(self.meta.get("batched", False))  # any whole number of strides in one call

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

    def rollout_runner(self) -> OnnxRolloutRunner:
        """The decoder step written beside a stateful decoder's frame step."""
        name = self.meta.get("decoder")
        if not name:
            raise StreamError(f"{self.path}: a stateful decoder's frame step without its decoder step (written by an older e2t export): export it again")
        return OnnxRolloutRunner(self.path.parent / name)

    def __call__(self, x: np.ndarray, state):
        feed = {"x": np.ascontiguousarray(x.T)[None], **dict(zip(self.names, state))}
        out = self.session.run(None, feed)
        return (out[0][0].T if self.batched else out[0][0, :, -1]), out[1:]


class OnnxRolloutRunner:
    """An exported decoder step (`e2t.stream.decoder.RolloutStep`) in onnxruntime (one
    thread): `(fa, fb, w, state, position, hidden) -> (state (1, out), hidden)`, hidden
    the LSTM's [h, c] (None: zeros) or None for the MLP."""

    def __init__(self, path, threads: int = 1):
        ort = need("onnxruntime", "running an ONNX decoder step")
        self.path = Path(path)
        if not self.path.is_file():
            raise StreamError(f"{self.path}: the decoder step file is missing (e2t export writes it beside the frame step)")
        self.meta = read_metadata(path, "stream-decoder/1")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = int(threads)
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.hidden_shape = tuple(self.meta["hidden_shape"]) if self.meta.get("hidden_shape") else None
        self.inputs = {i.name for i in self.session.get_inputs()}  # `position` only where the model has position steps

    def __call__(self, fa, fb, w: float, state, position: bool, hidden):
        feed = {
            "fa": np.asarray(fa, np.float32).reshape(1, -1), "fb": np.asarray(fb, np.float32).reshape(1, -1),
            "w": np.full((1, 1), w, np.float32), "state": np.asarray(state, np.float32).reshape(1, -1),
            "position": np.full((1, 1), 1.0 if position else 0.0, np.float32),
        }  # fmt: skip
        if self.hidden_shape is not None:
            h, c = hidden if hidden is not None else (np.zeros(self.hidden_shape, np.float32),) * 2
            feed["h"], feed["c"] = np.asarray(h, np.float32), np.asarray(c, np.float32)
        out = self.session.run(None, {k: v for k, v in feed.items() if k in self.inputs})
        return out[0], (out[1:] if self.hidden_shape is not None else None)


__all__ = ["OnnxRolloutRunner", "OnnxRunner", "read_metadata", "need"]
