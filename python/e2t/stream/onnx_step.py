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
    """The e2t metadata of an exported ONNX step; StreamError if the file is not one."""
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
    (frame (features,), state)`, as `e2t.stream.runner.TorchRunner`, through
    onnxruntime's I/O binding (`_Bindings`); a `batched` step (an earlier e2t's TDS
    export, a dynamic time axis) takes n whole strides, `(x (n * stride, channels),
    state) -> (frames (n, features), state)`. A `fold` step (a stateful decoder's frame step with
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
        self.initial_state()

    @staticmethod
    def from_step(step, path) -> OnnxRunner:
        """A runner of the ONNX file at `path`, checked to be the export of `step`'s network."""
        if path is None:
            raise StreamError("backend='onnx' needs onnx_path (a file written by e2t export)")
        r = OnnxRunner(path)
        shapes = [tuple(s) for s in step.state_shapes]
        if r.meta.get("state_layout") == "time-major":  # the exported TDS step's state: (frames, channels) per convolution
            shapes = [(int(s[2]), int(s[1])) for s in shapes]
        if (r.stride, r.left_context, r.in_channels, r.shapes) != (step.stride, step.left_context, step.in_channels, shapes):
            raise StreamError(f"{path}: exported from another network (stride {r.stride}, left context {r.left_context}, {r.in_channels} channels)")
        return r

    def set_initial(self, pose) -> None:
        """A fold step's decoder state before its first step: the initial pose (tracking
        models) or zeros."""
        self.initial = np.zeros((1, self.out_channels), np.float32) if pose is None else np.asarray(pose, np.float32).reshape(1, -1)

    def initial_state(self):
        """The state before the first call: zeros, in fresh buffers."""
        if self.fold:
            self.calls = 0
            self.steps: collections.deque = collections.deque()  # (state (1, out), None) per step, for the rollout
        if self.batched:
            return [np.zeros(s, np.float32) for s in self.shapes]
        self.io = _Bindings(self)  # fresh buffers: nothing of an earlier stream is read again
        return self.io.state_in()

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
        if self.batched:  # an older export's TDS step: any whole number of strides in one call
            out = self.session.run(None, {"x": np.ascontiguousarray(x.T)[None], **dict(zip(self.names, state))})
            return out[0][0].T, out[1:]
        io = self.io
        if not self.fold:
            return io.run(x, state)[0, :, -1].copy(), io.state_out()
        m, k = self.fold, self.calls - self.kept_from  # k: the kept frame number (< 0: dropped)
        if k <= 0:  # up to the first kept frame the decoder's state is the initial one
            io.set_decoder(self.initial)
        io.first[...] = 1.0 if k == 0 else 0.0
        if io.position is not None:
            io.position[0] = [1.0 if 0 <= (k - 1) * m + j < self.position_steps else 0.0 for j in range(1, m + 1)]
        frame = io.run(x, state)
        self.calls += 1
        if k >= 0:
            steps = io.out["steps"][0]
            for j in range(0 if k else m - 1, m):
                self.steps.append((steps[j : j + 1].copy(), None))
        return frame[0].copy(), io.state_out()


class _Bindings:
    """onnxruntime's I/O binding of a step, double-buffered: call n writes its outputs
    into buffer set n % 2 and reads its recurrent inputs (the state, and a fold step's
    previous frame, decoder output and LSTM state) from the other set, where call n - 1
    wrote them, so nothing is allocated or rebound per call (the input samples and the
    fold's flags are copied into bound buffers). `state_out()` are the arrays of the set
    just written; given back as `state`, they are the next call's inputs as they lie
    (other arrays are copied in)."""

    def __init__(self, r: OnnxRunner):
        sess = r.session
        self.session, self.names, self.k = sess, r.names, 0
        self.sets = [{o.name: np.zeros([int(d) for d in o.shape], np.float32) for o in sess.get_outputs()} for _ in range(2)]
        shapes = {i.name: [int(d) for d in i.shape] for i in sess.get_inputs()}
        self.x = np.zeros(shapes["x"], np.float32)
        self.first = np.zeros((1, 1), np.float32)
        self.position = np.zeros(shapes["position"], np.float32) if "position" in shapes else None
        src = {n: n + "_out" for n in r.names} | {"fprev": "frame", "dstate": "steps", "h": "h_out", "c": "c_out"}
        self.bindings = []
        for a in range(2):
            b, prev = sess.io_binding(), self.sets[1 - a]
            for name in shapes:
                if name in ("x", "first", "position"):
                    arr = {"x": self.x, "first": self.first, "position": self.position}[name]
                elif name == "dstate":
                    arr = prev["steps"][0, -1:]  # the last step's output: the state before the next frame's steps
                elif name == "fprev":
                    arr = prev["frame"].reshape(shapes[name])
                else:
                    arr = prev[src[name]]
                self._bind(b.bind_input, name, arr)
            for name, arr in self.sets[a].items():
                self._bind(b.bind_output, name, arr)
            self.bindings.append(b)
        self.out = self.sets[1]  # as if call -1 wrote zeros: the zero state

    @staticmethod
    def _bind(fn, name, arr):
        if not arr.flags.c_contiguous:
            raise StreamError(f"ONNX step input {name}: a bound buffer must be contiguous")
        fn(name, "cpu", 0, np.float32, list(arr.shape), arr.ctypes.data)

    def state_in(self) -> list[np.ndarray]:
        return [self.out[n + "_out"] for n in self.names]

    def state_out(self) -> list[np.ndarray]:
        return [self.out[n + "_out"] for n in self.names]

    def set_decoder(self, initial) -> None:
        """The decoder's state before the next call: `initial` (1, out), the LSTM's zero."""
        self.out["steps"][0, -1:] = initial
        for n in ("h_out", "c_out"):
            if n in self.out:
                self.out[n][...] = 0.0

    def run(self, x: np.ndarray, state) -> np.ndarray:
        """One call on samples x (stride, channels) and the state; returns the frame
        output (a view of this call's buffer: copy it before the next call)."""
        for n, v in zip(self.names, state):
            if v is not self.out[n + "_out"]:
                np.copyto(self.out[n + "_out"], v)
        self.x[0] = x.T
        a = self.k % 2
        self.session.run_with_iobinding(self.bindings[a])
        self.k += 1
        self.out = self.sets[a]
        return self.out["frame"]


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
    """An exported decoder step (`e2t.stream.steps.RolloutStep`) in onnxruntime (one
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
