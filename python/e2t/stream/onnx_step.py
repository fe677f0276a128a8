"""An exported streaming step run by onnxruntime (one thread), in place of the torch
step inside `Decoder(..., backend="onnx")`; the file's metadata checked first. The
files are written by `e2t.stream.export`."""

from __future__ import annotations

import collections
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


def _json_or_text(v: str):
    """e2t writes its metadata as JSON; other tools' (onnxruntime's quantizer) are text."""
    try:
        return json.loads(v)
    except ValueError:
        return v


def read_metadata(path, kind: str = "stream-step/1") -> dict:
    onnx = need("onnx", "reading an ONNX step")
    try:
        m = onnx.load(str(path), load_external_data=False)
    except Exception as e:  # onnx raises its own DecodeError and friends
        raise StreamError(f"{path}: not a readable ONNX file ({e})") from None
    meta = {p.key: _json_or_text(p.value) for p in m.metadata_props}
    if meta.get("e2t") != kind:
        raise StreamError(f"{path}: not an e2t streaming {'step' if kind == 'stream-step/1' else 'decoder step'} (written by e2t export)")
    return meta


def _session(path, threads: int):
    ort = need("onnxruntime", "running an ONNX step")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = int(threads)
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


class OnnxRunner:
    """An exported step in onnxruntime (one thread): `(x (stride, channels), state) ->
    (frame (features,), state)`, as `e2t.stream.decoder.TorchRunner`; a `batched` step
    (a TDS read-out) takes n whole strides, `(x (n * stride, channels), state) ->
    (frames (n, features), state)`. A `fold` step (a stateful decoder's frame step with
    its decoder steps in the graph, `e2t.stream.export.FoldedStep`) keeps the decoder's
    state itself (from `set_initial`'s pose, or zeros) and queues each kept frame's
    step outputs for the rollout (`rollout_runner`): the frames before the left context
    has filled (the first `left_context // stride` calls since `initial_state`) run no
    decoder step, as `FrameStream` drops them."""

    def __init__(self, path, threads: int = 1):
        self.path = Path(path)
        self.meta = read_metadata(path)
        self.session = _session(path, threads)
        self.inputs = {i.name for i in self.session.get_inputs()}
        self.shapes = [tuple(s) for s in self.meta["state_shapes"]]
        self.names = [f"state{i}" for i in range(len(self.shapes))]
        self.stride, self.left_context, self.in_channels = int(self.meta["stride"]), int(self.meta["left_context"]), int(self.meta["in_channels"])
        self.batched = bool(self.meta.get("batched", False))  # any whole number of strides in one call
        self.quantize = self.meta.get("quantize")  # "int8": an approximate model (e2t export --quantize)
        self.fold = int(self.meta.get("fold", 0))  # decoder steps per frame in the graph; 0: none
        if self.fold:
            self.out_channels, self.features = int(self.meta["out_channels"]), int(self.meta["features"])
            self.hidden_shape = tuple(self.meta["hidden_shape"]) if self.meta.get("hidden_shape") else None
            self.position_steps, self.kept_from = int(self.meta["position_steps"]), self.left_context // self.stride
            self.set_initial(None)

    @staticmethod
    def from_step(step, path) -> OnnxRunner:
        if path is None:
            raise StreamError("backend='onnx' needs onnx_path (a file written by e2t export)")
        r = OnnxRunner(path)
        if (r.stride, r.left_context, r.in_channels, r.shapes) != (step.stride, step.left_context, step.in_channels, [tuple(s) for s in step.state_shapes]):
            raise StreamError(f"{path}: exported from another network (stride {r.stride}, left context {r.left_context}, {r.in_channels} channels)")
        return r

    def set_initial(self, pose) -> None:
        """A fold step's decoder state before its first step: the initial pose (tracking
        models) or zeros."""
        self.initial = np.zeros((1, self.out_channels), np.float32) if pose is None else np.asarray(pose, np.float32).reshape(1, -1)
        self.initial_state()

    def initial_state(self):
        if self.fold:
            self.calls = 0
            self.dstate, self.fprev = self.initial.copy(), np.zeros((1, self.features), np.float32)
            self.hidden = [np.zeros(self.hidden_shape, np.float32)] * 2 if self.hidden_shape else []
            self.steps: collections.deque = collections.deque()  # (state (1, out), None) per step, for the rollout
        return [np.zeros(s, np.float32) for s in self.shapes]

    def rollout_runner(self):
        """The decoder step: a fold step's queued step outputs, or the decoder step
        written beside a stateful decoder's frame step."""
        if self.fold:
            return _FoldedSteps(self)
        name = self.meta.get("decoder")
        if not name:
            raise StreamError(f"{self.path}: a stateful decoder's frame step without its decoder step (written by an older e2t export): export it again")
        return OnnxRolloutRunner(self.path.parent / name)

    def __call__(self, x: np.ndarray, state):
        feed = {"x": np.ascontiguousarray(x.T)[None], **dict(zip(self.names, state))}
        if not self.fold:
            out = self.session.run(None, feed)
            return (out[0][0].T if self.batched else out[0][0, :, -1]), out[1:]
        m, k = self.fold, self.calls - self.kept_from  # k: the kept frame number (< 0: dropped)
        first = np.full((1, 1), 1.0 if k == 0 else 0.0, np.float32)
        pos = np.asarray([[1.0 if 0 <= (k - 1) * m + j < self.position_steps else 0.0 for j in range(1, m + 1)]], np.float32)
        more = {"fprev": self.fprev, "dstate": self.dstate, "first": first, "position": pos, **dict(zip(("h", "c"), self.hidden))}
        feed.update((n, v) for n, v in more.items() if n in self.inputs)
        out = self.session.run(None, feed)
        n = len(self.names)
        frame, steps, new_state, hidden = out[0], out[1][0], out[2 : 2 + n], out[2 + n :]
        self.calls += 1
        self.fprev = frame
        if k >= 0:
            for j in range(0 if k else m - 1, m):
                self.steps.append((steps[j : j + 1], None))
            self.dstate, self.hidden = steps[-1:], hidden
        return frame[0], new_state


class _FoldedSteps:
    """A fold step's decoder steps as the rollout asks for them, one at a time, in
    order: the outputs its frame call queued (the arguments, which the graph had then,
    are not needed again)."""

    def __init__(self, runner: OnnxRunner):
        self.runner = runner

    def __call__(self, fa, fb, w: float, state, position: bool, hidden):
        if not self.runner.steps:
            raise StreamError(f"{self.runner.path}: the rollout asked for a decoder step its frames have not given")
        return self.runner.steps.popleft()


class OnnxRolloutRunner:
    """An exported decoder step (`e2t.stream.decoder.RolloutStep`) in onnxruntime (one
    thread): `(fa, fb, w, state, position, hidden) -> (state (1, out), hidden)`, hidden
    the LSTM's [h, c] (None: zeros) or None for the MLP."""

    def __init__(self, path, threads: int = 1):
        need("onnxruntime", "running an ONNX decoder step")
        self.path = Path(path)
        if not self.path.is_file():
            raise StreamError(f"{self.path}: the decoder step file is missing (e2t export writes it beside the frame step)")
        self.meta = read_metadata(path, "stream-decoder/1")
        self.session = _session(path, threads)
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
