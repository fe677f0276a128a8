"""The streaming decoder: chunks of sEMG (or controls) in, the model's outputs out.

A network of `e2t.models` is cut into a *step* that takes exactly one network stride
of new samples and the per-layer left context as state, and gives one frame
(`FrameStep`, `TdsStep`, `WindowStep`: plain `torch.nn` modules, exportable to ONNX);
`FrameStream` feeds it samples of any chunk length; `Decoder` turns frames into the
offline model's outputs at the output rate (interpolating between frames as the
offline model does, or holding the last frame), and runs the stateful decoders
(`StatefulPose`: the LSTM of vemg2pose, the MLP fed its previous output of e2t's tds)
step by step with their state kept between calls.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import nn

from e2t.errors import StreamError

SAMPLE_HZ = 2000.0


# ---------------------------------------------------------------------------
# steps: one network stride of samples in, one frame out, the left context as state


class TdsStep(nn.Module):
    """The TDS network (and an optional per-frame head) as one step: `forward(x, *state)`
    with x (1, in_channels, stride) gives (frame (1, features, 1), *new_state). The state
    is, per convolution, its last `kernel - stride` input frames (`state_shapes`)."""

    def __init__(self, net, head: nn.Module | None = None):
        super().__init__()
        from e2t.models.tds import ConvBlock, TdsConvBlock

        self.layers = net.layers
        self.head = head
        self.stride = int(net.stride)
        self.left_context = int(net.left_context)
        self.in_channels = int(net.layers[0].conv.in_channels)
        specs: list[tuple[int, int] | None] = []
        shapes: list[tuple[int, int, int]] = []
        for layer in net.layers:
            if isinstance(layer, ConvBlock):
                k, s, c = int(layer.conv.kernel_size[0]), int(layer.conv.stride[0]), int(layer.conv.in_channels)
            elif isinstance(layer, TdsConvBlock):
                k, s, c = int(layer.conv.kernel_size[1]), 1, int(layer.channels * layer.width)
            else:
                specs.append(None)
                continue
            if k < s:
                raise StreamError(f"a convolution of kernel {k} and stride {s} skips samples: it does not stream")
            specs.append((k, s))
            shapes.append((1, c, k - s))
        self.specs = specs
        self.state_shapes = shapes

    def initial_state(self) -> list[torch.Tensor]:
        p = next(self.parameters())
        return [torch.zeros(s, dtype=p.dtype, device=p.device) for s in self.state_shapes]

    def forward(self, x: torch.Tensor, *state: torch.Tensor):
        h, new, i = x, [], 0
        for layer, spec in zip(self.layers, self.specs):
            if spec is None:
                h = layer(h)
                continue
            k, s = spec
            buf = torch.cat([state[i], h], dim=-1)
            h = layer(buf)
            new.append(buf[..., buf.shape[-1] - (k - s) :])
            i += 1
        if self.head is not None:
            h = self.head(h)
        return (h, *new)


class WindowStep(nn.Module):
    """Any network whose frames are a function of the last `left_context + 1` samples,
    as one step: the state is the last `left_context + 1 - stride` samples and every
    frame is computed afresh from them (SensingDynamics: `frame(window)`)."""

    def __init__(self, frame: nn.Module, in_channels: int, left_context: int, stride: int):
        super().__init__()
        if left_context + 1 < stride:
            raise StreamError(f"a stride of {stride} samples over a context of {left_context + 1}: frames skip samples")
        self.frame, self.in_channels, self.left_context, self.stride = frame, int(in_channels), int(left_context), int(stride)
        self.state_shapes = [(1, self.in_channels, self.left_context + 1 - self.stride)]

    def initial_state(self) -> list[torch.Tensor]:
        p = next(self.parameters())
        return [torch.zeros(self.state_shapes[0], dtype=p.dtype, device=p.device)]

    def forward(self, x: torch.Tensor, *state: torch.Tensor):
        buf = torch.cat([state[0], x], dim=-1)
        return self.frame(buf), buf[..., self.stride :]


class _SensingDynamicsFrame(nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, x):
        f = self.model.features(x)
        return self.model.mlp(f.flatten(1, 2).transpose(1, 2)).transpose(1, 2)


def frame_step(model) -> nn.Module:
    """The step of a network's frame stage (before any interpolation, sigmoid or
    stateful decoder): a `TdsStep` or `WindowStep`."""
    from e2t.models.sensingdynamics import SensingDynamics
    from e2t.models.tds import Regressor
    from e2t.models.vemg2pose import StatefulPose

    if isinstance(model, Regressor):
        return TdsStep(model.net, model.head)
    if isinstance(model, StatefulPose):
        return TdsStep(model.net)
    if isinstance(model, SensingDynamics):
        return WindowStep(_SensingDynamicsFrame(model), model.in_channels, model.left_context, model.stride)
    raise StreamError(_no_stream(model))


def _no_stream(model) -> str:
    name = type(model).__name__
    if name == "NeuroPose":
        return "NeuroPose does not stream: its 'same'-padded convolutions and pooling make every output depend on the whole window (future samples included)"
    if "cldm" in type(model).__module__ or getattr(model, "family", None) == "cldm":
        return "the CLDM does not stream: it denoises a whole window of latents at once (every output depends on the whole window); use e2t evaluate on windows"
    if name == "Chain":
        return "a Chain streams as Decoder.chain(first, second)"
    return f"{name} is not a network the streaming decoder knows"


# ---------------------------------------------------------------------------
# samples of any chunk length -> frames


class TorchRunner:
    """Runs a step module in torch: `(x (stride, channels) float32, state) -> (frame
    (features,), state)`."""

    def __init__(self, step: nn.Module):
        self.step = step

    def initial_state(self):
        return self.step.initial_state()

    def __call__(self, x: np.ndarray, state):
        y, *state = self.step(torch.from_numpy(np.ascontiguousarray(x.T))[None], *state)
        return y[0, :, -1].numpy(), state


def _layer_norm(norm: nn.LayerNorm, h: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.layer_norm(h, norm.normalized_shape, norm.weight, norm.bias, norm.eps)


class FastTdsRunner:
    """A `TdsStep` computed time-major with each convolution as one matrix product over
    its unfolded input (5-10x fewer microseconds than torch's convolutions on the few
    frames of a step, on one core); the same numbers as the step to float rounding."""

    batched = True  # takes any whole number of strides at once, gives a frame per stride

    def __init__(self, step: TdsStep):
        from e2t.models.tds import ConvBlock, TdsConvBlock, TdsFcBlock, _Pointwise

        self.step = step
        self.ops = []
        for layer, spec in zip(step.layers, step.specs):
            if isinstance(layer, ConvBlock):
                w = layer.conv.weight.detach()
                self.ops.append(("conv", spec, w.reshape(w.shape[0], -1).contiguous(), layer.conv.bias.detach(), layer.norm))
            elif isinstance(layer, TdsConvBlock):
                w = layer.conv.weight.detach()  # (ch, ch, 1, k)
                self.ops.append(("tds", spec, w.reshape(w.shape[0], -1).contiguous(), layer.conv.bias.detach(), layer))
            elif isinstance(layer, TdsFcBlock):
                self.ops.append(("fc", None, layer, None, None))
            elif isinstance(layer, _Pointwise):
                self.ops.append(("linear", None, layer.linear.weight.detach(), layer.linear.bias.detach(), None))
            else:
                raise StreamError(f"a TDS layer the streaming decoder does not know: {type(layer).__name__}")
        head = step.head
        self.head = None if head is None else (head.weight.detach()[:, :, 0].contiguous(), head.bias.detach())

    def initial_state(self):
        return [torch.zeros(s[2], s[1]) for s in self.step.state_shapes]

    def __call__(self, x: np.ndarray, state):
        from torch.nn import functional as F

        h = torch.from_numpy(x)  # (stride, channels)
        new, i = [], 0
        for kind, spec, w, b, mod in self.ops:
            if kind == "fc":
                h = w.norm(h + w.fc2(F.relu(w.fc1(h))))
                continue
            if kind == "linear":
                h = F.linear(h, w, b)
                continue
            k, s = spec
            buf = torch.cat([state[i], h], dim=0)
            new.append(buf[buf.shape[0] - (k - s) :])
            i += 1
            if kind == "conv":
                u = buf.unfold(0, k, s)  # (n, C, k)
                h = _layer_norm(mod, F.relu(F.linear(u.reshape(u.shape[0], -1), w, b)))
            else:
                ch, width = mod.channels, mod.width
                u = buf.reshape(buf.shape[0], ch, width).unfold(0, k, 1)  # (n, ch, width, k)
                n = u.shape[0]
                y = F.linear(u.permute(0, 2, 1, 3).reshape(n * width, ch * k), w, b)  # (n * width, ch)
                y = F.relu(y).reshape(n, width, ch).transpose(1, 2).reshape(n, ch * width)
                h = _layer_norm(mod.norm, y + buf[buf.shape[0] - n :])
        if self.head is not None:
            h = F.linear(h, *self.head)
        return h.numpy(), new


class FrameStream:
    """Feeds a step samples of any chunk length. Frame k stands for input sample
    `left_context + k * stride` (its last one), as the offline network's frame k does;
    frames before the left context has filled are dropped. The state starts at zeros
    and the samples before the first at zeros, which no kept frame sees."""

    def __init__(self, step: nn.Module, runner=None):
        self.step = step
        if runner is None:
            runner = FastTdsRunner(step) if isinstance(step, TdsStep) else TorchRunner(step)
        self.runner = runner  # (x (stride, channels), state) -> (frame, state)
        self.left, self.stride, self.channels = int(step.left_context), int(step.stride), int(step.in_channels)
        self.reset()

    def reset(self) -> None:
        self.state = self.runner.initial_state()
        e0 = self.left % self.stride
        self.pending = np.zeros((self.stride - 1 - e0, self.channels), dtype=np.float32)
        self.next_end = e0  # the sample index the next step ends at
        self.frames = 0  # kept frames so far

    def push(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x (n, channels) -> (frames (k, features) float32, their frame numbers (k,))."""
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.channels:
            raise StreamError(f"a chunk must be (samples, {self.channels}); got {x.shape}")
        buf = np.concatenate([self.pending, x], axis=0) if len(self.pending) else x
        n = buf.shape[0] // self.stride
        outs, ks = [], []
        with torch.inference_mode():
            if n and getattr(self.runner, "batched", False):  # all the chunk's strides in one pass
                ys, self.state = self.runner(buf[: n * self.stride], self.state)
            else:
                ys = []
                for i in range(n):
                    y, self.state = self.runner(buf[i * self.stride : (i + 1) * self.stride], self.state)
                    ys.append(y)
            for y in ys:
                if self.next_end >= self.left:
                    outs.append(y)
                    ks.append(self.frames)
                    self.frames += 1
                self.next_end += self.stride
        self.pending = np.array(buf[n * self.stride :], dtype=np.float32)
        if not outs:
            return np.zeros((0, 0), np.float32), np.zeros(0, np.int64)
        return np.stack(outs).astype(np.float32, copy=False), np.asarray(ks, np.int64)


# ---------------------------------------------------------------------------
# the decoder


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


class _FrameOutputs:
    """Frames f_k at samples left + k*stride -> outputs at samples left + j*every:
    linear interpolation between neighbouring frames (`interpolate`, as the offline
    network's align-corners interpolation on a window of left + stride*m + 1 samples)
    or the last frame held (`hold`: no look-ahead)."""

    def __init__(self, left: int, stride: int, every: int, mode: str, bounded: bool):
        self.left, self.S, self.E, self.mode, self.bounded = left, stride, every, mode, bounded
        self.first = -(-left // every) * every  # output samples are the multiples of `every` from the left context on
        self.reset()

    def reset(self):
        self.frames: list[np.ndarray] = []  # from frame number k0 on
        self.k0 = 0
        self.j = 0  # next output number
        self.n_frames = 0

    def add_frames(self, frames: np.ndarray):
        for f in frames:
            self.frames.append(f)
            self.n_frames += 1

    def take(self, samples_seen: int) -> tuple[list[int], list[np.ndarray]]:
        idx, vals = [], []
        while True:
            o = self.first + self.j * self.E
            rel = o - self.left
            k, r = divmod(rel, self.S)
            if self.mode == "hold":
                if o >= samples_seen or k >= self.n_frames:
                    break
                v = self.frames[k - self.k0]
            else:
                need = k if r == 0 else k + 1
                if need >= self.n_frames:
                    break
                if r == 0:
                    v = self.frames[k - self.k0]
                else:
                    w = np.float32(r / self.S)
                    v = (1 - w) * self.frames[k - self.k0] + w * self.frames[k + 1 - self.k0]
            idx.append(o)
            vals.append(_sigmoid(v) if self.bounded else v)
            self.j += 1
        keep = (self.first + self.j * self.E - self.left) // self.S  # the first frame a later output needs
        if keep > self.k0:
            del self.frames[: keep - self.k0]
            self.k0 = keep
        return idx, vals

    def needed(self, o: int) -> int:
        """The input sample whose arrival completes output sample o."""
        k, r = divmod(o - self.left, self.S)
        if self.mode == "hold":
            return o
        return self.left + (k if r == 0 else k + 1) * self.S


class _Rollout:
    """A `StatefulPose` decoder (LSTM or MLP fed its previous output) rolled out on a
    fixed grid: step i at sample left + i*R (R = sample_hz / rollout_hz), its features
    interpolated from the TDS frames at coordinate i*R/stride; outputs at samples
    left + j*every interpolated between steps."""

    def __init__(self, model, every: int, mode: str, initial=None):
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
        self.reset()

    def reset(self):
        self.feats: dict[int, np.ndarray] = {}
        self.n_frames = 0
        self.i = 0  # next step
        self.states: dict[int, np.ndarray] = {}
        self.state = self.initial.clone() if self.initial is not None else torch.zeros(1, self.model.out_channels)
        self.hidden = None
        self.j = 0

    def add_frames(self, frames: np.ndarray):
        for f in frames:
            self.feats[self.n_frames] = f
            self.n_frames += 1

    def _step(self, feat: np.ndarray):
        m, cfg = self.model, self.cfg
        f = torch.from_numpy(np.ascontiguousarray(feat, dtype=np.float32))[None]
        inputs = torch.cat([f, self.state], dim=-1) if cfg.state_condition else f
        o, self.hidden = m._decode(inputs, self.hidden)
        self.state = m.next_state(o, self.state, self.i)

    def _frame_needed(self, i: int) -> int:
        return -(-(i * self.R) // self.S)

    def take(self, samples_seen: int):
        with torch.inference_mode():
            while self._frame_needed(self.i) < self.n_frames:
                num = self.i * self.R
                k, r = divmod(num, self.S)
                feat = self.feats[k] if r == 0 else (1 - np.float32(r / self.S)) * self.feats[k] + np.float32(r / self.S) * self.feats[k + 1]
                self._step(feat)
                self.states[self.i] = self.state[0].numpy().copy()
                self.i += 1
        idx, vals = [], []
        while True:
            o = self.first + self.j * self.E
            i, r = divmod(o - self.left, self.R)
            if self.mode == "hold":
                if o >= samples_seen or i >= self.i:
                    break
                v = self.states[i]
            else:
                if (i if r == 0 else i + 1) >= self.i:
                    break
                v = self.states[i] if r == 0 else (1 - np.float32(r / self.R)) * self.states[i] + np.float32(r / self.R) * self.states[i + 1]
            idx.append(o)
            vals.append(v)
            self.j += 1
        # forget what no later output needs
        lo_step = (self.first + self.j * self.E - self.left) // self.R
        for d in [s for s in self.states if s < lo_step - 1]:
            del self.states[d]
        lo_frame = (self.i * self.R) // self.S
        for d in [f for f in self.feats if f < lo_frame - 1]:
            del self.feats[d]
        return idx, vals

    def needed(self, o: int) -> int:
        i, r = divmod(o - self.left, self.R)
        if self.mode == "hold":
            return o
        last = i if r == 0 else i + 1
        return self.left + self._frame_needed(last) * self.S


def _task_of(model, task_name: str | None):
    from e2t.tasks import task

    return task(task_name) if task_name else None


class Decoder:
    """The streaming decoder of an e2t model (tasks emg2tendon, emg2pose, tendon2pose).

    `push(x)` takes a chunk (n, in_channels) of samples at 2 kHz (n >= 1; sEMG, or
    muscle controls for tendon2pose) and optionally their `times` (n,), and returns an
    `Output` of the frames it completes: output samples every `2000 / output_hz`
    samples from the model's left context on. `mode="interpolate"` (default) gives the
    offline model's outputs (equal to `offline_outputs`), which between two network
    frames needs the later one (look-ahead `lookahead` samples); `mode="hold"` gives
    each output sample the last frame computed (no look-ahead; equal to the offline
    output at the frames' own samples).

    `Decoder.from_checkpoint(path, then=None)`; `Decoder.chain(first, second)` for the
    two-step sEMG -> controls -> pose regression (the first's 2 kHz outputs fed to the
    second). `initial_pose`: the true pose at the first output sample, for the
    tracking models (`needs_initial_pose`). `backend="onnx"` runs the frame step in
    onnxruntime (`e2t.stream.export`).
    """

    def __init__(self, model, task_name: str | None = None, *, output_hz: float = 500.0, mode: str = "interpolate", initial_pose=None, backend: str = "torch", onnx_path=None):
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
            self.inner = Decoder(model.first, output_hz=SAMPLE_HZ, mode=mode, backend=backend)
            self.outer = Decoder(model.second, output_hz=output_hz, mode=mode, initial_pose=initial_pose, backend=backend)
            self.left = int(model.left_context)
            self._t0 = None
            return
        model.eval()
        self.step = frame_step(model)
        runner = None
        if backend == "onnx":
            from e2t.stream.onnx_step import OnnxRunner

            runner = OnnxRunner.from_step(self.step, onnx_path)
        elif backend == "torch-modules":  # the step's own modules (what is exported), not the fast path
            runner = TorchRunner(self.step)
        elif backend != "torch":
            raise StreamError(f"backend must be 'torch', 'torch-modules' or 'onnx', got {backend!r}")
        self.frames = FrameStream(self.step, runner)
        self.left = int(model.left_context)
        if isinstance(model, StatefulPose):
            self.out = _Rollout(model, self.every, mode, initial_pose)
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
        from e2t.train import load

        model, name = load(path)
        if then is not None:
            second, name2 = load(then)
            if (name, name2) != ("emg2tendon", "tendon2pose"):
                raise StreamError(f"a two-step chain is an emg2tendon model then a tendon2pose model; got {name} then {name2}")
            return Decoder.chain(model, second, **kwargs)
        return Decoder(model, name, **kwargs)

    @staticmethod
    def chain(first, second, **kwargs) -> Decoder:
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
        idx, vals = self.out.take(self.samples)
        idx_a = np.asarray(idx, np.int64)
        t = self._times[idx_a - self._times_from] if len(idx_a) else np.zeros(0)
        keep_from = self.out.first + self.out.j * self.every  # the next output's sample
        drop = min(max(0, keep_from - self._times_from), len(self._times))
        self._times, self._times_from = self._times[drop:], self._times_from + drop
        v = np.stack(vals).astype(np.float32) if vals else np.zeros((0, self.out_channels), np.float32)
        return Output(idx_a, t, v)

    def run(self, x, chunk: int = 40, times=None) -> Output:
        """The whole of x (n, in_channels) pushed in chunks of `chunk` samples."""
        outs = [self.push(x[i : i + chunk], None if times is None else times[i : i + chunk]) for i in range(0, len(x), chunk)]
        return Output(
            np.concatenate([o.index for o in outs]) if outs else np.zeros(0, np.int64),
            np.concatenate([o.times for o in outs]) if outs else np.zeros(0),
            np.concatenate([o.values for o in outs]) if outs else np.zeros((0, self.out_channels), np.float32),
        )


# ---------------------------------------------------------------------------
# the offline outputs the decoder reproduces


def offline_outputs(model, x, every: int = 4, initial_pose=None) -> tuple[np.ndarray, np.ndarray]:
    """The offline model's outputs on a whole input x (n, in_channels) at samples
    left + j*every: (index (k,), values (k, out_channels)). Frame networks (TDS read-out,
    SensingDynamics) are run as they are (`model(x)`) on the longest window of
    left + stride*m + 1 samples, on which their interpolation puts frame k at sample
    left + k*stride. A `StatefulPose` is rolled out by its own modules on the fixed grid
    of one step every sample_hz / rollout_hz samples from its first output sample (its
    `forward` spreads round(n / 40) steps over the n samples of a window instead, a
    grid that depends on the window's length and so cannot be streamed); its TDS
    features are the offline network's on the whole input. A `Chain`: the second
    network's offline outputs on the first's."""
    from e2t.models.tds import Regressor
    from e2t.models.vemg2pose import StatefulPose

    x = np.asarray(x, np.float32)
    if type(model).__name__ == "Chain":
        i1, mid = offline_outputs(model.first, x, 1)
        i2, v2 = offline_outputs(model.second, mid, every, initial_pose)
        return i2 + i1[0], v2
    left = int(model.left_context)
    with torch.inference_mode():
        if isinstance(model, StatefulPose):
            return _offline_rollout(model, x, every, initial_pose)
        if not isinstance(model, Regressor) and type(model).__name__ != "SensingDynamics":
            raise StreamError(_no_stream(model))
        S = int(model.net.stride if isinstance(model, Regressor) else model.stride)
        m = (x.shape[0] - left - 1) // S
        if m < 1:
            raise StreamError(f"{x.shape[0]} samples: the offline outputs need at least left context + 1 + stride = {left + 1 + S}")
        L = left + S * m + 1
        y = model(torch.from_numpy(np.ascontiguousarray(x[:L].T))[None])[0].numpy().T  # (S*m + 1, out)
    j = np.arange(-(-left // every) * every, L, every) - left
    return left + j, y[j]


def _offline_rollout(model, x, every, initial_pose):
    cfg = model.config
    left, S = int(model.left_context), int(model.net.stride)
    R = int(round(cfg.sample_hz / cfg.rollout_hz))
    feats = model.net(torch.from_numpy(np.ascontiguousarray(x.T))[None])[0]  # (features, F)
    F_ = feats.shape[-1]
    steps = (F_ - 1) * S // R + 1  # the steps whose features lie within the frames
    if steps < 2:
        raise StreamError("the input is too short for two rollout steps")
    coord = torch.arange(steps, dtype=torch.float64) * R / S
    k0 = coord.floor().long().clamp(max=F_ - 1)
    k1 = (k0 + 1).clamp(max=F_ - 1)
    w = (coord - k0).to(feats.dtype)
    g = feats[:, k0] * (1 - w) + feats[:, k1] * w  # (features, steps)
    if cfg.provide_initial_pose:
        if initial_pose is None:
            raise StreamError("this model starts from the true initial pose: pass initial_pose")
        state = torch.as_tensor(np.asarray(initial_pose, np.float32)).reshape(1, -1)
    else:
        state = torch.zeros(1, model.out_channels)
    hidden, preds = None, []
    for t in range(steps):
        inputs = torch.cat([g[:, t][None], state], dim=-1) if cfg.state_condition else g[:, t][None]
        o, hidden = model._decode(inputs, hidden)
        state = model.next_state(o, state, t)
        preds.append(state[0])
    y = torch.stack(preds, dim=-1)[None]  # (1, out, steps): step i at sample i*R
    n = (steps - 1) * R + 1
    y = torch.nn.functional.interpolate(y, size=n, mode="linear", align_corners=True)[0].numpy().T
    j = np.arange(-(-left // every) * every, left + n, every) - left
    return left + j, y[j]


__all__ = ["Decoder", "FrameStream", "Output", "StreamError", "TdsStep", "WindowStep", "frame_step", "offline_outputs"]
