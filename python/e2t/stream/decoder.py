"""The streaming decoder: chunks of sEMG (or controls) in, the model's outputs out.

A network of `e2t.models` is cut into a *step* that takes exactly one network stride
of new samples and the per-layer left context as state, and gives one frame
(`TdsStep`, `WindowStep`: plain `torch.nn` modules, exportable to ONNX; a TDS is run
in torch column by column as its samples arrive, `StreamingTdsRunner`, the same
numbers); `FrameStream` feeds it samples of any chunk length; `Decoder` turns frames
into the offline model's outputs at the output rate (interpolating between frames as
the offline model does, or holding the last frame), and runs the stateful decoders
(`StatefulPose`: the LSTM of vemg2pose, the MLP fed its previous output of e2t's tds;
`RolloutStep` their exportable step) step by step with their state kept between calls.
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


class RolloutStep(nn.Module):
    """One step of a `StatefulPose`'s decoder (the MLP or LSTM fed its previous output)
    as a module: `forward(fa, fb, w, state, position, *hidden)` -> `(state, *hidden)`.
    The step's features are `(1 - w) * fa + w * fb` (the TDS frames either side of its
    coordinate); `position` is 1.0 for the steps that predict positions (the first
    `position_steps`), else 0.0 (the model's `next_state` both ways, one kept: exact);
    `hidden` the LSTM's (h, c), (layers, 1, hidden) each. Exported to ONNX by `e2t
    export` beside the frame step, so that a runtime without Python runs the whole model."""

    def __init__(self, model):
        super().__init__()
        self.model = model
        cfg = model.config
        self.lstm = cfg.decoder == "lstm"
        self.hidden_shape = (int(cfg.layers), 1, int(cfg.hidden)) if self.lstm else None
        self.features, self.out_channels = int(model.net.out_features), int(model.out_channels)

    def initial_hidden(self) -> list[torch.Tensor]:
        return [torch.zeros(self.hidden_shape), torch.zeros(self.hidden_shape)] if self.lstm else []

    def forward(self, fa, fb, w, state, position, *hidden):
        m = self.model
        feat = (1 - w) * fa + w * fb
        inputs = torch.cat([feat, state], dim=-1) if m.config.state_condition else feat
        o, hid = m._decode(inputs, (hidden[0], hidden[1]) if self.lstm else None)
        late = m.next_state(o, state, m.position_steps)  # the rule after the position steps
        nxt = position * m.next_state(o, state, 0) + (1 - position) * late if m.position_steps else late
        return (nxt, *hid) if self.lstm else (nxt,)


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


class _Rows:
    """Time-major rows (time, features) of one layer's input: appended at the end,
    dropped from the front, compacted (one copy) when the end reaches the capacity.
    Starts with `keep` zero rows (the layer's zero left context, as `TdsStep`'s state)."""

    def __init__(self, width: int, keep: int):
        self.width, self.keep = int(width), int(keep)
        self.buf = torch.zeros(max(64, 4 * (self.keep + 8)), self.width)
        self.lo, self.hi = 0, self.keep

    def append(self, rows: torch.Tensor) -> None:
        m, n = rows.shape[0], self.hi - self.lo
        if self.hi + m > self.buf.shape[0]:
            if 2 * (n + m) > self.buf.shape[0]:
                new = torch.empty(2 * (n + m), self.width)
                new[:n] = self.buf[self.lo : self.hi]
                self.buf = new
            else:
                self.buf[:n] = self.buf[self.lo : self.hi].clone()
            self.lo, self.hi = 0, n
        self.buf[self.hi : self.hi + m] = rows
        self.hi += m

    def windows(self, k: int, s: int) -> tuple[torch.Tensor, int]:
        """The complete windows of k rows at stride s from the front, as a (q, k*width)
        strided view (tap-major: row j is rows j*s .. j*s+k-1 end to end), and q; the
        rows no later window needs are dropped."""
        n = self.hi - self.lo
        if n < k:
            return self.buf[:0], 0
        q = (n - k) // s + 1
        u = self.buf.as_strided((q, k * self.width), (s * self.width, 1), self.lo * self.width)
        self.lo += q * s
        return u, q


PARTIAL_WEIGHTS = 1 << 19  # a strided convolution of this many weights sums the taps that are in ahead of its window's last rows


class StreamingTdsRunner:
    """A `TdsStep` computed column by column as the samples arrive: every layer keeps
    its input rows (time-major) and computes each of its output columns as soon as the
    column's window is complete, so a hop shorter than the network's stride computes
    the early layers' columns in the hop their samples arrive instead of all of a
    frame's work in the frame's hop; and a push that completes no frame sums, for
    each strided convolution of at least `partial_weights` weights, the taps of its
    next window whose rows are in (the full TDS's last two: the hop that completes a
    frame does the rest). A convolution is one `addmm` over its windows (a strided view
    of its input rows, the weights reordered tap-major); the same numbers as the step
    to float rounding. `push(x (n, channels))` -> the frames completed (k, features),
    frame by frame those of `TdsStep` fed the same samples a stride at a time from its
    zero state."""

    incremental = True

    def __init__(self, step: TdsStep, partial_weights: int = PARTIAL_WEIGHTS):
        from e2t.models.tds import ConvBlock, TdsConvBlock, TdsFcBlock, Pointwise

        self.step, self.partial_weights = step, int(partial_weights)
        self.plan = []  # (kind, params): built once; push walks it
        for layer, spec in zip(step.layers, step.specs):
            if isinstance(layer, ConvBlock):
                k, s = spec
                w = layer.conv.weight.detach()  # (out, in, k)
                wt = w.permute(0, 2, 1).reshape(w.shape[0], -1).contiguous().t()  # (k*in, out), tap-major rows
                self.plan.append(("conv", (k, s, int(w.shape[1]), wt, layer.conv.bias.detach()[None], _conv_norm(layer.norm))))
            elif isinstance(layer, TdsConvBlock):
                k = spec[0]
                ch, width = int(layer.channels), int(layer.width)
                w = layer.conv.weight.detach()[:, :, 0]  # (ch_out, ch_in, k)
                wk = w.permute(0, 2, 1).reshape(ch, -1).contiguous()  # (ch_out, k*ch_in), tap-major: a window's rows (k, ch_in, width) are (k*ch_in, width) as they lie
                self.plan.append(("tds", (k, ch, width, wk, layer.conv.bias.detach()[:, None], _ln(layer.norm))))
            elif isinstance(layer, TdsFcBlock):
                p = (layer.fc1.weight.detach().t(), layer.fc1.bias.detach()[None], layer.fc2.weight.detach().t(), layer.fc2.bias.detach()[None], _ln(layer.norm))
                self.plan.append(("fc", p))
            elif isinstance(layer, Pointwise):
                self.plan.append(("linear", (layer.linear.weight.detach().t(), layer.linear.bias.detach()[None])))
            else:
                raise StreamError(f"a TDS layer the streaming decoder does not know: {type(layer).__name__}")
        if step.head is not None:
            self.plan.append(("linear", (step.head.weight.detach()[:, :, 0].t(), step.head.bias.detach()[None])))
        self.reset()

    def reset(self) -> None:
        self.rows = []  # per convolution its input rows, from its zero left context
        self.partial: dict[int, list] = {}
        for kind, p in self.plan:
            if kind == "conv":
                k, s, c = p[:3]
                self.rows.append(_Rows(c, k - s))
                if s > 1 and p[3].numel() >= self.partial_weights:
                    self.partial[len(self.rows) - 1] = [None, 0]  # (the sum so far, the taps in it)
            elif kind == "tds":
                k, ch, width = p[:3]
                self.rows.append(_Rows(ch * width, k - 1))
            else:
                self.rows.append(None)

    def _ahead(self) -> np.ndarray:
        """A push that completes no frame sums, for each large strided convolution, the
        taps of its next window whose rows are in (so that the push completing the
        frame has only the rest to do); returns no frames."""
        for j, part in self.partial.items():
            rows, (_, _, c, wt, b, _) = self.rows[j], self.plan[j][1]
            n = rows.hi - rows.lo
            if n > part[1]:
                seg, ws = rows.buf[rows.lo + part[1] : rows.hi].reshape(1, -1), wt[part[1] * c : n * c]
                part[0] = torch.addmm(b, seg, ws) if part[0] is None else part[0].addmm_(seg, ws)
                part[1] = n
        return _NO_FRAMES

    def push(self, x: np.ndarray) -> np.ndarray:
        h = torch.from_numpy(x)
        for j, ((kind, p), rows) in enumerate(zip(self.plan, self.rows)):
            if kind == "conv":
                k, s, c, wt, b, (norm, norm_args) = p
                rows.append(h)
                u, q = rows.windows(k, s)
                part = self.partial.get(j)
                if q == 0:
                    return self._ahead()
                if part is not None and part[0] is not None:
                    y = part[0].addmm_(u[:1, part[1] * c :], wt[part[1] * c :])
                    if q > 1:
                        y = torch.cat([y, torch.addmm(b, u[1:], wt)])
                    part[0], part[1] = None, 0
                else:
                    y = torch.addmm(b, u, wt)
                h = norm(y.relu_(), *norm_args)
            elif kind == "tds":
                k, ch, width, wk, b, ln = p
                rows.append(h)
                lo = rows.lo
                _, q = rows.windows(k, 1)
                if q == 0:
                    return self._ahead()
                f = ch * width
                if q == 1:  # (ch_out, k*ch_in) @ (k*ch_in, width): the window as it lies
                    y = torch.addmm(b, wk, rows.buf[lo : lo + k].view(k * ch, width))
                else:
                    y = torch.matmul(wk, rows.buf.as_strided((q, k * ch, width), (f, width, 1), lo * f)).add_(b)
                h = torch.layer_norm(y.relu_().reshape(q, f).add_(rows.buf[lo + k - 1 : lo + k - 1 + q]), *ln)
            elif kind == "fc":
                w1, b1, w2, b2, ln = p
                h = torch.layer_norm(torch.addmm(b2, torch.addmm(b1, h, w1).relu_(), w2).add_(h), *ln)
            else:
                h = torch.addmm(p[1], h, p[0])
        return h.numpy()


def _ln(norm: nn.LayerNorm) -> tuple:
    """torch.layer_norm's arguments after the input (the op itself: no Python wrapper per call)."""
    return (tuple(norm.normalized_shape), norm.weight.detach(), norm.bias.detach(), float(norm.eps), False)


def _conv_norm(norm: nn.Module) -> tuple:
    """A strided convolution's norm as (op, its arguments after the input) for
    time-major frames (q, channels): torch.layer_norm, or torch.batch_norm with the
    running statistics (the model in eval mode)."""
    if isinstance(norm, nn.BatchNorm1d):
        return (torch.batch_norm, (norm.weight.detach(), norm.bias.detach(), norm.running_mean, norm.running_var, False, 0.0, float(norm.eps), False))
    return (torch.layer_norm, _ln(norm))


_NO_FRAMES = np.zeros((0, 0), np.float32)


class FrameStream:
    """Feeds a step samples of any chunk length. Frame k stands for input sample
    `left_context + k * stride` (its last one), as the offline network's frame k does;
    frames before the left context has filled are dropped. The state starts at zeros
    and the samples before the first at zeros, which no kept frame sees. With an
    incremental runner (spread), a push that completes a frame gives it the samples up
    to that frame's last one and keeps the rest for the next push (they belong to the
    next frame: the hop that completes a frame does no more than it must)."""

    def __init__(self, step: nn.Module, runner=None, spread: bool = True):
        self.step = step
        if runner is None:
            runner = StreamingTdsRunner(step) if isinstance(step, TdsStep) else TorchRunner(step)
        self.runner = runner  # incremental: push(samples) -> frames; else (x (stride, channels), state) -> (frame, state)
        # spread=False: an incremental runner is given whole strides only (a frame's work all in the push that completes it)
        self.incremental = bool(getattr(runner, "incremental", False))
        self.spread = bool(spread) and self.incremental
        self.left, self.stride, self.channels = int(step.left_context), int(step.stride), int(step.in_channels)
        self.reset()

    def reset(self) -> None:
        e0 = self.left % self.stride
        prefix = np.zeros((self.stride - 1 - e0, self.channels), dtype=np.float32)
        self.next_end = e0  # the sample index the next frame ends at
        self.frames = 0  # kept frames so far
        self.seen = 0  # samples given to the runner (spread), from the first real one
        if self.spread:
            self.runner.reset()
            with torch.inference_mode():
                self.runner.push(prefix)  # less than a stride: no frame
            self.pending = prefix[:0]
        elif self.incremental:
            self.runner.reset()
            self.pending = prefix
        else:
            self.state = self.runner.initial_state()
            self.pending = prefix

    def push(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x (n, channels) -> (frames (k, features) float32, their frame numbers (k,))."""
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.channels:
            raise StreamError(f"a chunk must be (samples, {self.channels}); got {x.shape}")
        with torch.inference_mode():
            if self.spread:
                # a push that completes a frame gives the runner the samples up to the last frame's own;
                # the rest wait for the next push (no output needs them before the next frame)
                buf = np.concatenate([self.pending, x], axis=0) if len(self.pending) else x
                end = self.seen + len(buf)  # samples in, counting those pending
                last = self.next_end + (end - 1 - self.next_end) // self.stride * self.stride if end > self.next_end else -1
                cut = len(buf) if last < 0 else last + 1 - self.seen
                ys = self.runner.push(np.array(buf[:cut]) if cut < len(buf) or not (buf.flags.writeable and buf.flags.c_contiguous) else buf)
                self.pending, self.seen = np.array(buf[cut:], np.float32), self.seen + cut
            elif self.incremental:
                buf = np.concatenate([self.pending, x], axis=0) if len(self.pending) else x
                n = buf.shape[0] // self.stride
                ys = self.runner.push(np.array(buf[: n * self.stride])) if n else _NO_FRAMES
                self.pending = np.array(buf[n * self.stride :], dtype=np.float32)
            else:
                buf = np.concatenate([self.pending, x], axis=0) if len(self.pending) else x
                n = buf.shape[0] // self.stride
                if n and getattr(self.runner, "batched", False):  # the chunk's whole strides in one call
                    ys, self.state = self.runner(buf[: n * self.stride], self.state)
                else:
                    ys = []
                    for i in range(n):
                        y, self.state = self.runner(buf[i * self.stride : (i + 1) * self.stride], self.state)
                        ys.append(y)
                self.pending = np.array(buf[n * self.stride :], dtype=np.float32)
        skip = 0
        for _ in range(len(ys)):
            if self.next_end < self.left:
                skip += 1
            self.next_end += self.stride
        if skip == len(ys):
            return _NO_FRAMES, np.zeros(0, np.int64)
        outs = np.asarray(ys[skip:] if skip else ys, dtype=np.float32)
        ks = np.arange(self.frames, self.frames + len(outs), dtype=np.int64)
        self.frames += len(outs)
        return outs, ks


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
    or the last frame held (`hold`: no look-ahead). A push's outputs are computed
    together (numpy, element by element the same as one at a time)."""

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

    def take(self, samples_seen: int) -> tuple[np.ndarray, np.ndarray]:
        ks, ws = [], []  # per ready output: its frame (from k0) and the weight of the next
        o = self.first + self.j * self.E
        while o < samples_seen:
            k, r = divmod(o - self.left, self.S)
            if (k if self.mode == "hold" or r == 0 else k + 1) >= self.n_frames:
                break
            ks.append(k - self.k0)
            ws.append(0.0 if self.mode == "hold" else r / self.S)
            o += self.E
        n = len(ks)
        if n == 0:
            return _NO_INDEX, _NO_VALUES
        idx = self.first + self.E * np.arange(self.j, self.j + n, dtype=np.int64)
        v = _lerp(self.frames, ks, ws)
        self.j += n
        keep = (self.first + self.j * self.E - self.left) // self.S  # the first frame a later output needs
        if keep > self.k0:
            self.frames = self.frames[keep - self.k0 :]
            self.k0 = keep
        return idx, (_sigmoid(v) if self.bounded else v)

    def needed(self, o: int) -> int:
        """The input sample whose arrival completes output sample o."""
        k, r = divmod(o - self.left, self.S)
        if self.mode == "hold":
            return o
        return self.left + (k if r == 0 else k + 1) * self.S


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
    ceil(i*R/stride)); outputs at samples left + j*every interpolated between steps
    (`interpolate`), or (`hold`) the last step that the samples up to the output's own
    give: min(i, floor(k*stride/R)) with k the last frame in (where the stride exceeds
    R, as the full TDS's 80 samples to 40, the steps between two frames wait for the
    next frame: a hold output shows the last step at or before its frame)."""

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
        self.mlp = _mlp_plan(model.head) if cfg.decoder == "mlp" else None
        self.lstm = _lstm_plan(model.lstm) if cfg.decoder == "lstm" else None
        self.lstm_head = _mlp_plan(model.head) if cfg.decoder == "lstm" else None  # LeakyReLU, Linear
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
            o = _run_mlp(self.mlp, inputs)
        else:
            h, self.hidden = _run_lstm(self.lstm, inputs, self.hidden)
            o = _run_mlp(self.lstm_head, h)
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
            i, r = divmod(o - self.left, self.R)
            if self.mode == "hold":
                i, r = min(i, (o - self.left) // self.S * self.S // self.R), 0
            if (i if r == 0 else i + 1) >= self.i:
                break
            steps.append(i - self.s0)
            ws.append(r / self.R)
            o += self.E
        n = len(steps)
        if n:
            o, v = self.first + self.E * np.arange(self.j, self.j + n, dtype=np.int64), _lerp(self.states, steps, ws)
            self.j += n
        else:
            o, v = _NO_INDEX, _NO_VALUES
        # forget what no later output needs
        nxt = self.first + self.j * self.E
        lo_step = (nxt - self.left) // self.R
        if self.mode == "hold":
            lo_step = min(lo_step, (nxt - self.left) // self.S * self.S // self.R)
        if lo_step - 1 > self.s0:
            del self.states[: lo_step - 1 - self.s0]
            self.s0 = lo_step - 1
        lo_frame = (self.i * self.R) // self.S
        if lo_frame - 1 > self.f0:
            del self.feats[: lo_frame - 1 - self.f0]
            self.f0 = lo_frame - 1
        return o, v

    def needed(self, o: int) -> int:
        i, r = divmod(o - self.left, self.R)
        if self.mode == "hold":
            return o
        last = i if r == 0 else i + 1
        return self.left + self._frame_needed(last) * self.S


def _mlp_plan(head: nn.Sequential) -> list:
    """The MLP decoder's layers as (op, parameters), run by `_run_mlp` without the
    modules' call overhead (the same operations as `head(inputs)`)."""
    plan = []
    for layer in head:
        if isinstance(layer, nn.Linear):
            plan.append(("linear", (layer.bias.detach()[None], layer.weight.detach().t())))
        elif isinstance(layer, nn.LayerNorm):
            plan.append(("ln", _ln(layer)))
        elif isinstance(layer, nn.LeakyReLU):
            plan.append(("leaky", float(layer.negative_slope)))
        else:
            raise StreamError(f"a layer of the MLP decoder the streaming decoder does not know: {type(layer).__name__}")
    return plan


def _lstm_plan(lstm: nn.LSTM) -> list:
    """The LSTM's layers as (W_ih^T, W_hh^T, b_ih + b_hh), run a step at a time by
    `_run_lstm` (torch's LSTM module takes ~15x longer for one step on one core)."""
    if lstm.bidirectional or getattr(lstm, "proj_size", 0):
        raise StreamError("a bidirectional or projected LSTM does not stream")
    return [
        (getattr(lstm, f"weight_ih_l{k}").detach().t(), getattr(lstm, f"weight_hh_l{k}").detach().t(), (getattr(lstm, f"bias_ih_l{k}") + getattr(lstm, f"bias_hh_l{k}")).detach()[None])
        for k in range(lstm.num_layers)
    ]  # fmt: skip


def _run_lstm(plan: list, x: torch.Tensor, hidden):
    """One LSTM step (gates i, f, g, o as torch's LSTM): x (1, in), hidden (h, c) each
    (layers, 1, hidden) or None (zeros) -> (the last layer's h (1, hidden), (h, c))."""
    if hidden is None:
        z = torch.zeros(len(plan), 1, plan[0][1].shape[0])
        hidden = (z, z)
    h0, c0 = (torch.as_tensor(np.asarray(t)) if not isinstance(t, torch.Tensor) else t for t in hidden)
    hs, cs = [], []
    for k, (wi, wh, b) in enumerate(plan):
        i, f, g, o = torch.addmm(b, x, wi).addmm_(h0[k], wh).chunk(4, 1)
        c = torch.sigmoid(f).mul_(c0[k]).add_(torch.sigmoid(i).mul_(torch.tanh(g)))
        x = torch.sigmoid(o).mul_(torch.tanh(c))
        hs.append(x)
        cs.append(c)
    return x, (torch.stack(hs), torch.stack(cs))


def _run_mlp(plan: list, h: torch.Tensor) -> torch.Tensor:
    F = torch.nn.functional
    for op, p in plan:
        if op == "linear":
            h = torch.addmm(p[0], h, p[1])
        elif op == "ln":
            h = torch.layer_norm(h, *p)
        else:
            h = F.leaky_relu_(h, p)
    return h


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
    each output sample the last frame computed (no look-ahead; equal to the offline
    output at the frames' own samples).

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


__all__ = ["Decoder", "FrameStream", "Output", "RolloutStep", "StreamError", "TdsStep", "WindowStep", "frame_step", "offline_outputs"]
