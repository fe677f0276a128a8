"""The streaming decoder: chunks of sEMG (or controls) in, the model's outputs out.

A network of `e2t.models` is cut into a *step* that takes exactly one network stride
of new samples and the per-layer left context as state, and gives one frame
(`e2t.stream.steps`: `TdsStep`, `WindowStep`, exportable to ONNX; a TDS is run in torch
column by column as its samples arrive, `e2t.stream.runner.StreamingTdsRunner`, the
same numbers); `FrameStream` (`e2t.stream.runner`) feeds it samples of any chunk
length; `Decoder` turns frames into the offline model's outputs at the output rate
(interpolating between frames as the offline model does, or holding the last frame),
and runs the stateful decoders (`StatefulPose`: the LSTM of vemg2pose, the MLP fed its
previous output of e2t's tds; `RolloutStep` their exportable step) step by step with
their state kept between calls. `e2t.stream.offline.offline_outputs`: the offline
outputs it reproduces.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from e2t.errors import StreamError
from e2t.stream.runner import FrameStream, TorchRunner, lstm_plan, mlp_plan, run_lstm, run_mlp
from e2t.stream.steps import frame_step

SAMPLE_HZ = 2000.0


# ---------------------------------------------------------------------------
# frames -> the model's outputs


@dataclasses.dataclass
class Output:
    """What one `push` completes: `values` (k, channels) at input sample numbers
    `index` (k,) (counted from the first sample pushed), and their `times` (k,): the
    pushed times of those samples, or index / 2000 + t0."""

    index: np.ndarray
    times: np.ndarray
    values: np.ndarray

    def __len__(self) -> int:
        return len(self.index)


def _sigmoid(v: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-v))


def aligned(rel: int, period: int) -> tuple[int, int]:
    """Where output sample `rel` (counted from the first output sample) falls among
    frames (or rollout steps) one `period` of samples apart, as emg2pose's
    `align_predictions` puts them (torch's linear interpolation without aligned
    corners; `e2t.models.align_predictions`): at coordinate (rel + 0.5) / period - 0.5,
    held at frame 0 before it. Returns (k, r): between frame k and k + 1 with weight
    r / (2 * period) on k + 1 (r = 0: frame k itself)."""
    num = 2 * rel + 1 - period
    return (0, 0) if num <= 0 else divmod(num, 2 * period)


class _FrameOutputs:
    """Frames f_k (frame k: the samples up to left + k*stride) -> outputs at samples
    left + j*every: linear interpolation between neighbouring frames as the offline
    network's (`interpolate`: `aligned`, frame k at sample left + k*stride + (stride -
    1) / 2, as on a window of left + stride*m samples) or the last frame held (`hold`:
    frame (o - left) // stride at sample o, no look-ahead). A push's outputs are
    computed together (numpy, element by element the same as one at a time)."""

    def __init__(self, left: int, stride: int, every: int, mode: str, bounded: bool):
        self.left, self.S, self.E, self.mode, self.bounded = left, stride, every, mode, bounded
        self.first = -(-left // every) * every  # output samples are the multiples of `every` from the left context on
        self.reset()

    def reset(self):
        self.frames: np.ndarray | None = None  # rows from frame number k0 on
        self.k0 = 0
        self.j = 0  # next output number
        self.n_frames = 0

    def add_frames(self, frames: np.ndarray):
        self.frames = np.array(frames, np.float32) if self.frames is None or not len(self.frames) else np.concatenate([self.frames, frames])
        self.n_frames += len(frames)

    def _where(self, o: int) -> tuple[int, int]:
        """Output sample o's frame and the numerator of the next frame's weight (of 2 * stride)."""
        return ((o - self.left) // self.S, 0) if self.mode == "hold" else aligned(o - self.left, self.S)

    def take(self, samples_seen: int) -> tuple[np.ndarray, np.ndarray]:
        ks, ws = [], []  # per ready output: its frame (from k0) and the weight of the next
        o = self.first + self.j * self.E
        while o < samples_seen:
            k, r = self._where(o)
            if (k + 1 if r else k) >= self.n_frames:
                break
            ks.append(k - self.k0)
            ws.append(r / (2 * self.S))
            o += self.E
        n = len(ks)
        if n == 0:
            return _NO_INDEX, _NO_VALUES
        idx = self.first + self.E * np.arange(self.j, self.j + n, dtype=np.int64)
        v = _lerp(self.frames, ks, ws)
        self.j += n
        keep = self._where(self.first + self.j * self.E)[0]  # the first frame a later output needs
        if keep > self.k0:
            self.frames = self.frames[keep - self.k0 :]
            self.k0 = keep
        return idx, (_sigmoid(v) if self.bounded else v)

    def needed(self, o: int) -> int:
        """The input sample whose arrival completes output sample o (no output comes
        before its own sample, though the frames it needs may be in earlier)."""
        if self.mode == "hold":
            return o
        k, r = aligned(o - self.left, self.S)
        return max(o, self.left + (k + 1 if r else k) * self.S)


_NO_VALUES = np.zeros((0, 0), np.float32)


_NO_INDEX = np.zeros(0, np.int64)


def _lerp(rows, ks: list, ws: list) -> np.ndarray:
    """(1 - w) * rows[k] + w * rows[k + 1] per (k, w), in float32 (rows[k] where w is 0)."""
    k = np.asarray(ks)
    if not any(ws):
        return np.asarray(rows[k[0] : k[-1] + 1])[k - k[0]] if isinstance(rows, list) else rows[k]
    lo, hi = int(k[0]), min(int(k[-1]) + 2, len(rows))
    s = np.asarray(rows[lo:hi])
    w = np.asarray(ws, np.float32)[:, None]
    return (1 - w) * s[k - lo] + w * s[np.minimum(k + 1 - lo, hi - lo - 1)]


class _Rollout:
    """A `StatefulPose` decoder (LSTM or MLP fed its previous output) rolled out on a
    fixed grid: step i at sample left + i*R (R = sample_hz / rollout_hz), its features
    interpolated from the TDS frames at coordinate i*R/stride (step i waits for frame
    ceil(i*R/stride)); outputs at samples left + j*every interpolated between steps as
    the offline model's (`interpolate`: `aligned`, step i at sample left + i*R + (R -
    1) / 2), or (`hold`) the last step that the samples up to the output's own give:
    min(i, floor(k*stride/R)) with k the last frame in (where the stride exceeds R, as
    the full TDS's 80 samples to 40, the steps between two frames wait for the next
    frame: a hold output shows the last step at or before its frame)."""

    def __init__(self, model, every: int, mode: str, initial=None, onnx=None):
        cfg = model.config
        self.model, self.cfg, self.E, self.mode = model, cfg, every, mode
        self.left, self.S = int(model.left_context), int(model.net.stride)
        R = cfg.sample_hz / cfg.rollout_hz
        if abs(R - round(R)) > 1e-9:
            raise StreamError(f"a rollout every {R} samples: the streaming decoder needs a whole number")
        self.R = int(round(R))
        self.first = -(-self.left // every) * every
        if cfg.provide_initial_pose and initial is None:
            raise StreamError("this model starts from the true pose at its first output sample: pass initial_pose")
        self.initial = None if initial is None else torch.as_tensor(np.asarray(initial, np.float32)).reshape(1, -1)
        if self.initial is not None and self.initial.shape[1] != model.out_channels:
            raise StreamError(f"the initial pose has {self.initial.shape[1]} values; the model gives {model.out_channels}")
        self.mlp = mlp_plan(model.head) if cfg.decoder == "mlp" else None
        self.lstm = lstm_plan(model.lstm) if cfg.decoder == "lstm" else None
        self.lstm_head = mlp_plan(model.head) if cfg.decoder == "lstm" else None  # LeakyReLU, Linear
        self.onnx = onnx  # an OnnxRolloutRunner: the step in onnxruntime
        self.reset()

    def reset(self):
        self.feats: list[np.ndarray] = []  # frames from number f0 on
        self.f0 = 0
        self.n_frames = 0
        self.i = 0  # next step
        self.states: list[np.ndarray] = []  # step states from step s0 on
        self.s0 = 0
        self.state = self.initial.clone() if self.initial is not None else torch.zeros(1, self.model.out_channels)
        self.hidden = None
        self.j = 0

    def add_frames(self, frames: np.ndarray):
        self.feats.extend(frames)
        self.n_frames += len(frames)

    def _step(self, fk: np.ndarray, fk1: np.ndarray | None, w: float):
        m, cfg = self.model, self.cfg
        if self.onnx is not None:
            self.state, self.hidden = self.onnx(fk, fk if fk1 is None else fk1, w, self.state, self.i < m.position_steps, self.hidden)
            return
        feat = fk if fk1 is None else (1 - np.float32(w)) * fk + np.float32(w) * fk1
        f = torch.from_numpy(np.ascontiguousarray(feat, dtype=np.float32))[None]
        inputs = torch.cat([f, self.state], dim=-1) if cfg.state_condition else f
        if self.mlp is not None:
            o = run_mlp(self.mlp, inputs)
        else:
            h, self.hidden = run_lstm(self.lstm, inputs, self.hidden)
            o = run_mlp(self.lstm_head, h)
        self.state = m.next_state(o, self.state, self.i)

    def _frame_needed(self, i: int) -> int:
        return -(-(i * self.R) // self.S)

    def take(self, samples_seen: int):
        with torch.inference_mode():
            while self._frame_needed(self.i) < self.n_frames:
                k, r = divmod(self.i * self.R, self.S)
                self._step(self.feats[k - self.f0], self.feats[k + 1 - self.f0] if r else None, r / self.S)
                s = self.state[0]
                self.states.append(s.numpy().copy() if isinstance(s, torch.Tensor) else np.array(s, np.float32))
                self.i += 1
        steps, ws = [], []  # per ready output: its step (from s0) and the weight of the next
        o = self.first + self.j * self.E
        while o < samples_seen:
            i, r = self._where(o)
            if (i + 1 if r else i) >= self.i:
                break
            steps.append(i - self.s0)
            ws.append(r / (2 * self.R))
            o += self.E
        n = len(steps)
        if n:
            o, v = self.first + self.E * np.arange(self.j, self.j + n, dtype=np.int64), _lerp(self.states, steps, ws)
            self.j += n
        else:
            o, v = _NO_INDEX, _NO_VALUES
        # forget what no later output needs
        lo_step = self._where(self.first + self.j * self.E)[0]
        if lo_step - 1 > self.s0:
            del self.states[: lo_step - 1 - self.s0]
            self.s0 = lo_step - 1
        lo_frame = (self.i * self.R) // self.S
        if lo_frame - 1 > self.f0:
            del self.feats[: lo_frame - 1 - self.f0]
            self.f0 = lo_frame - 1
        return o, v

    def _where(self, o: int) -> tuple[int, int]:
        """Output sample o's step and the numerator of the next step's weight (of 2 * R)."""
        if self.mode == "hold":
            rel = o - self.left
            return min(rel // self.R, rel // self.S * self.S // self.R), 0
        return aligned(o - self.left, self.R)

    def needed(self, o: int) -> int:
        if self.mode == "hold":
            return o
        i, r = aligned(o - self.left, self.R)
        return max(o, self.left + self._frame_needed(i + 1 if r else i) * self.S)


def _task_of(model, task_name: str | None):
    from e2t.learn.tasks import task

    return task(task_name) if task_name else None


class Decoder:
    """The streaming decoder of an e2t model (tasks emg2tendon, emg2pose, tendon2pose).

    `push(x)` takes a chunk (n, in_channels) of samples at 2 kHz (n >= 1; sEMG, or
    muscle controls for tendon2pose) and optionally their `times` (n,), and returns an
    `Output` of the frames it completes: output samples every `2000 / output_hz`
    samples from the model's left context on. `mode="interpolate"` (default) gives the
    offline model's outputs (equal to `offline_outputs`), which between two network
    frames needs the later one (look-ahead `lookahead` samples); `mode="hold"` gives
    each output sample the last frame computed (no look-ahead; the offline model's
    frames, or rollout steps, themselves: `offline_frames`).

    `Decoder.from_checkpoint(path, then=None)`; `Decoder.chain(first, second)` for the
    two-step sEMG -> controls -> pose regression (the first's 2 kHz outputs fed to the
    second). `initial_pose`: the true pose at the first output sample, for the
    tracking models (`needs_initial_pose`). `backend="onnx"` runs the frame step (and
    a stateful decoder's step) in onnxruntime (`e2t.stream.export`). `spread=False`:
    the TDS's work for a frame all in the push that completes the frame (for
    comparison; by default each layer computes its columns as their samples arrive).
    """

    def __init__(self, model, task_name: str | None = None, *, output_hz: float = 500.0, mode: str = "interpolate", initial_pose=None, backend: str = "torch", onnx_path=None, spread: bool = True):
        from e2t.models.tds import Regressor
        from e2t.models.vemg2pose import StatefulPose

        if mode not in ("interpolate", "hold"):
            raise StreamError(f"mode must be 'interpolate' or 'hold', got {mode!r}")
        every = SAMPLE_HZ / float(output_hz)
        if every < 1 or abs(every - round(every)) > 1e-9:
            raise StreamError(f"an output rate of {output_hz} Hz is not 2000 Hz divided by a whole number")
        self.model, self.task = model, _task_of(model, task_name)
        self.every, self.mode, self.output_hz = int(round(every)), mode, float(output_hz)
        self.in_channels, self.out_channels = int(model.in_channels), int(model.out_channels)
        self.inner: Decoder | None = None
        if type(model).__name__ == "Chain":
            self.inner = Decoder(model.first, output_hz=SAMPLE_HZ, mode=mode, backend=backend, spread=spread)
            self.outer = Decoder(model.second, output_hz=output_hz, mode=mode, initial_pose=initial_pose, backend=backend, spread=spread)
            self.left = int(model.left_context)
            self._t0 = None
            return
        model.eval()
        self.step = frame_step(model)
        runner = None
        if backend == "onnx":
            from e2t.stream.onnx_step import OnnxRunner

            runner = OnnxRunner.from_step(self.step, onnx_path)
            if runner.meta.get("network", type(model).__name__) != type(model).__name__:
                raise StreamError(f"{onnx_path}: exported from a {runner.meta['network']}, not a {type(model).__name__}")
            if runner.fold:  # the decoder's steps run inside the frame step's graph, from this state
                runner.set_initial(initial_pose)
        elif backend == "torch-modules":  # the step's own modules (what is exported), not the fast path
            runner = TorchRunner(self.step)
        elif backend != "torch":
            raise StreamError(f"backend must be 'torch', 'torch-modules' or 'onnx', got {backend!r}")
        self.frames = FrameStream(self.step, runner, spread)
        self.left = int(model.left_context)
        if isinstance(model, StatefulPose):
            onnx_rollout = runner.rollout_runner() if backend == "onnx" else None
            self.out = _Rollout(model, self.every, mode, initial_pose, onnx_rollout)
        else:
            if isinstance(model, Regressor) and initial_pose is not None:
                raise StreamError("this model does not take an initial pose")
            self.out = _FrameOutputs(self.left, int(self.step.stride), self.every, mode, bool(model.bounded))
        self.samples = 0
        self._times: np.ndarray = np.zeros(0)
        self._times_from = 0
        self._t0 = None

    # -- construction
    @staticmethod
    def from_checkpoint(path, then=None, **kwargs) -> Decoder:
        """A decoder from an e2t checkpoint (read with weights_only=True); with `then`,
        the two-step chain (an emg2tendon checkpoint, then a tendon2pose one)."""
        from e2t.learn.checkpoint import load

        model, name = load(path)
        if then is not None:
            second, name2 = load(then)
            if (name, name2) != ("emg2tendon", "tendon2pose"):
                raise StreamError(f"a two-step chain is an emg2tendon model then a tendon2pose model; got {name} then {name2}")
            return Decoder.chain(model, second, **kwargs)
        return Decoder(model, name, **kwargs)

    @staticmethod
    def chain(first, second, **kwargs) -> Decoder:
        """A decoder of the two-step chain: an emg2tendon model's controls into a tendon2pose model."""
        from e2t.models.chain import Chain

        return Decoder(Chain(first, second), "emg2pose", **kwargs)

    # -- properties
    @property
    def first(self) -> int:
        """The first output's sample number: the first multiple of 2000 / output_hz at
        or after the left context (outputs fall on the same samples as the store's
        500 Hz frames)."""
        if self.inner is not None:
            return self.inner.left + self.outer.first
        return self.out.first

    @property
    def stride(self) -> int:
        """Input samples per network frame (per step of the stream)."""
        return self.outer.stride if self.inner is not None else int(self.step.stride)

    def needed(self, o: int) -> int:
        """The input sample number whose arrival completes output sample number o."""
        if self.inner is not None:
            mid = self.outer.needed(o - self.inner.left)  # in the second network's input samples
            return self.inner.needed(mid + self.inner.left)
        return self.out.needed(o)

    @property
    def lookahead(self) -> int:
        """The most samples an output waits for after its own sample (0 in hold mode)."""
        period = math.lcm(self.every, 4000)
        first = self.first
        return max(self.needed(first + j * self.every) - (first + j * self.every) for j in range(period // self.every + 1))

    # -- streaming
    def reset(self) -> None:
        """Forget every pushed sample: the next push starts a new stream from sample 0."""
        if self.inner is not None:
            self.inner.reset()
            self.outer.reset()
            self._t0 = None
            return
        self.frames.reset()
        self.out.reset()
        self.samples = 0
        self._times = np.zeros(0)
        self._times_from = 0
        self._t0 = None

    def push(self, x, times=None) -> Output:
        """Push a chunk of sEMG, (n, 16) float32 at 2 kHz (optionally its LSL `times`); returns the outputs it completes."""
        x = np.asarray(x, dtype=np.float32)
        if x.ndim == 1 and self.in_channels == x.shape[0]:
            x = x[None]
        if x.ndim != 2 or x.shape[1] != self.in_channels:
            raise StreamError(f"a chunk must be (samples, {self.in_channels}) at 2 kHz; got {x.shape}")
        if not np.isfinite(x).all():
            raise StreamError("the chunk holds NaN or infinite samples")
        if times is not None:
            times = np.asarray(times, dtype=np.float64).reshape(-1)
            if times.shape[0] != x.shape[0]:
                raise StreamError(f"{x.shape[0]} samples but {times.shape[0]} times")
        if self.inner is not None:
            mid = self.inner.push(x, times)
            out = self.outer.push(mid.values, mid.times) if len(mid) else self.outer.push(np.zeros((0, self.outer.in_channels), np.float32), np.zeros(0))
            return Output(out.index + self.inner.left, out.times, out.values)
        if times is None:
            if self._t0 is None:
                self._t0 = 0.0
            times = self._t0 + (self.samples + np.arange(x.shape[0])) / SAMPLE_HZ
        self._times = np.concatenate([self._times, times])
        if x.shape[0]:
            frames, _ = self.frames.push(x)
            if len(frames):
                self.out.add_frames(frames)
        self.samples += x.shape[0]
        idx, v = self.out.take(self.samples)
        t = self._times[idx - self._times_from] if len(idx) else np.zeros(0)
        keep_from = self.out.first + self.out.j * self.every  # the next output's sample
        drop = min(max(0, keep_from - self._times_from), len(self._times))
        self._times, self._times_from = self._times[drop:], self._times_from + drop
        v = v.astype(np.float32, copy=False) if len(idx) else np.zeros((0, self.out_channels), np.float32)
        return Output(idx, t, v)

    def run(self, x, chunk: int = 40, times=None) -> Output:
        """The whole of x (n, in_channels) pushed in chunks of `chunk` samples."""
        outs = [self.push(x[i : i + chunk], None if times is None else times[i : i + chunk]) for i in range(0, len(x), chunk)]
        return Output(
            np.concatenate([o.index for o in outs]) if outs else np.zeros(0, np.int64),
            np.concatenate([o.times for o in outs]) if outs else np.zeros(0),
            np.concatenate([o.values for o in outs]) if outs else np.zeros((0, self.out_channels), np.float32),
        )


__all__ = ["SAMPLE_HZ", "Decoder", "Output", "StreamError", "aligned"]
