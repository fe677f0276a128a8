"""The per-frame steps: one network stride of samples in, one frame out, the left
context as state (plain `torch.nn` modules, exportable to ONNX).

`TdsStep` is the TDS network cut so; its layers' arithmetic on time-major rows (`ConvOp`,
`TdsConvOp`, `FcOp`, `LinearOp`: the convolutions as matrix products of their windows,
the norms, the fully connected blocks, the read-out) is written here once, and serves
both the torch runner (`e2t.stream.runner.StreamingTdsRunner`, column by column as the
samples arrive) and the ONNX export (`TdsStep(..., time_major=True)`, one stride a call).
`WindowStep` is any network whose frames are a function of a window of samples
(SensingDynamics); `RolloutStep` a stateful decoder's step; `frame_step` picks a model's.
"""

from __future__ import annotations

import torch
from torch import nn

from e2t.errors import StreamError


def layer_norm_args(norm: nn.LayerNorm) -> tuple:
    """torch.layer_norm's arguments after the input (the op itself: no Python wrapper per call)."""
    return (tuple(norm.normalized_shape), norm.weight.detach(), norm.bias.detach(), float(norm.eps), False)


def conv_norm(norm: nn.Module) -> tuple:
    """A strided convolution's norm as (op, its arguments after the input) for
    time-major frames (q, channels): torch.layer_norm, or torch.batch_norm with the
    running statistics (the model in eval mode)."""
    if isinstance(norm, nn.BatchNorm1d):
        return (torch.batch_norm, (norm.weight.detach(), norm.bias.detach(), norm.running_mean, norm.running_var, False, 0.0, float(norm.eps), False))
    return (torch.layer_norm, layer_norm_args(norm))


# ---------------------------------------------------------------------------
# a TDS's layers on time-major rows (time, features): the weights reordered once


class ConvOp:
    """A strided convolution block (`ConvBlock`: convolution, ReLU, its norm) on its
    windows u (q, kernel * channels): row j the input rows j*stride .. j*stride +
    kernel - 1 end to end (tap-major), one `addmm` with the weights reordered so. A
    runner that has the first window's leading rows before the rest sums their taps
    ahead (`ahead`) and finishes the window with `run(u, (sum, rows))`."""

    kind = "conv"

    def __init__(self, layer):
        w = layer.conv.weight.detach()  # (out, in, k)
        self.k, self.s, self.c = int(w.shape[2]), int(layer.conv.stride[0]), int(w.shape[1])
        self.wt = w.permute(0, 2, 1).reshape(w.shape[0], -1).contiguous().t()  # (k*in, out), tap-major rows
        self.b = layer.conv.bias.detach()[None]
        self.norm, self.norm_args = conv_norm(layer.norm)

    def ahead(self, acc, seg: torch.Tensor, start: int, end: int):
        """The first window's partial sum `acc` (None: none yet) with the taps of its input
        rows start .. end - 1 (`seg`, (1, (end - start) * channels)) added."""
        ws = self.wt[start * self.c : end * self.c]
        return torch.addmm(self.b, seg, ws) if acc is None else acc.addmm_(seg, ws)

    def run(self, u: torch.Tensor, partial=None) -> torch.Tensor:
        """The block's output rows (q, out) for windows u."""
        if partial is None:
            y = torch.addmm(self.b, u, self.wt)
        else:  # the first window's taps of its first `rows` rows are summed in `acc` already
            acc, rows = partial
            y = acc.addmm_(u[:1, rows * self.c :], self.wt[rows * self.c :])
            if u.shape[0] > 1:
                y = torch.cat([y, torch.addmm(self.b, u[1:], self.wt)])
        return self.norm(y.relu_(), *self.norm_args)


class TdsConvOp:
    """A TDS block's convolution over time (`TdsConvBlock`: stride 1, shared across the
    `width` feature columns; ReLU, residual, layer norm) on its windows win (q, kernel *
    channels, width), or one window (kernel * channels, width): a window's rows (kernel,
    channels * width) as they lie, channels outer; `resid` (q, channels * width) the
    windows' last rows."""

    kind = "tds"

    def __init__(self, layer):
        self.ch, self.width = int(layer.channels), int(layer.width)
        w = layer.conv.weight.detach()[:, :, 0]  # (ch_out, ch_in, k)
        self.k, self.s, self.c = int(w.shape[2]), 1, self.ch * self.width
        self.wk = w.permute(0, 2, 1).reshape(self.ch, -1).contiguous()  # (ch_out, k*ch_in), tap-major as a window's rows lie
        self.b = layer.conv.bias.detach()[:, None]
        self.ln = layer_norm_args(layer.norm)

    def run(self, win: torch.Tensor, resid: torch.Tensor) -> torch.Tensor:
        y = torch.addmm(self.b, self.wk, win) if win.dim() == 2 else torch.matmul(self.wk, win).add_(self.b)  # (q, ch, width)
        return torch.layer_norm(y.relu_().reshape(-1, self.c).add_(resid), *self.ln)


class FcOp:
    """A TDS block's fully connected part (`TdsFcBlock`: two linear layers, ReLU
    between, residual, layer norm) on rows h (q, features)."""

    kind = "fc"

    def __init__(self, layer):
        self.w1, self.b1 = layer.fc1.weight.detach().t(), layer.fc1.bias.detach()[None]
        self.w2, self.b2 = layer.fc2.weight.detach().t(), layer.fc2.bias.detach()[None]
        self.ln = layer_norm_args(layer.norm)

    def run(self, h: torch.Tensor) -> torch.Tensor:
        return torch.layer_norm(torch.addmm(self.b2, torch.addmm(self.b1, h, self.w1).relu_(), self.w2).add_(h), *self.ln)


class LinearOp:
    """A per-frame linear map on rows h (q, in): `Pointwise`'s, or a read-out's (a
    kernel-1 `Conv1d`)."""

    kind = "linear"

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor):
        self.w, self.b = weight.detach().reshape(weight.shape[0], -1).t(), bias.detach()[None]

    def run(self, h: torch.Tensor) -> torch.Tensor:
        return torch.addmm(self.b, h, self.w)


def tds_ops(layers, head: nn.Module | None = None) -> list:
    """A TDS network's layers (and an optional kernel-1 read-out) as ops on time-major rows."""
    from e2t.models.tds import ConvBlock, Pointwise, TdsConvBlock, TdsFcBlock

    ops: list = []
    for layer in layers:
        if isinstance(layer, ConvBlock):
            ops.append(ConvOp(layer))
        elif isinstance(layer, TdsConvBlock):
            ops.append(TdsConvOp(layer))
        elif isinstance(layer, TdsFcBlock):
            ops.append(FcOp(layer))
        elif isinstance(layer, Pointwise):
            ops.append(LinearOp(layer.linear.weight, layer.linear.bias))
        else:
            raise StreamError(f"a TDS layer the streaming decoder does not know: {type(layer).__name__}")
    if head is not None:
        ops.append(LinearOp(head.weight, head.bias))
    return ops


def time_major_shape(shape) -> tuple[int, int]:
    """`TdsStep`'s state shape (1, channels, frames) as the time-major step's (frames, channels)."""
    return (int(shape[2]), int(shape[1]))


# ---------------------------------------------------------------------------
# steps: one network stride of samples in, one frame out, the left context as state


class TdsStep(nn.Module):
    """The TDS network (and an optional per-frame head) as one step: `forward(x, *state)`
    with x (1, in_channels, stride) gives (frame (1, features, 1), *new_state). The state
    is, per convolution, its last `kernel - stride` input frames (`state_shapes`): (1,
    channels, frames), the network's own modules run on them; with `time_major=True`
    (what `e2t export` writes) (frames, channels), the layers run as `ops` (the same
    arithmetic as the torch runner's: every convolution one matrix product of its
    windows, gathered by constant indices)."""

    def __init__(self, net, head: nn.Module | None = None, time_major: bool = False):
        super().__init__()
        from e2t.models.tds import ConvBlock, TdsConvBlock

        self.layers = net.layers
        self.head = head
        self.time_major = bool(time_major)
        self.stride = int(net.stride)
        self.left_context = int(net.left_context)
        self.in_channels = int(net.layers[0].conv.in_channels)
        self.ops = tds_ops(net.layers, head)
        specs: list[tuple[int, int] | None] = []
        shapes: list[tuple[int, int, int]] = []
        for layer, op in zip(net.layers, self.ops):
            if not isinstance(layer, (ConvBlock, TdsConvBlock)):
                specs.append(None)
                continue
            if op.k < op.s:
                raise StreamError(f"a convolution of kernel {op.k} and stride {op.s} skips samples: it does not stream")
            specs.append((op.k, op.s))
            shapes.append((1, op.c, op.k - op.s))
        self.specs = specs
        self.state_shapes = [time_major_shape(s) for s in shapes] if self.time_major else shapes

    def initial_state(self) -> list[torch.Tensor]:
        p = next(self.parameters())
        return [torch.zeros(s, dtype=p.dtype, device=p.device) for s in self.state_shapes]

    def forward(self, x: torch.Tensor, *state: torch.Tensor):
        if self.time_major:
            return self._forward_time_major(x, *state)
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

    def _forward_time_major(self, x: torch.Tensor, *state: torch.Tensor):
        h, new, i = x[0].t(), [], 0
        for op in self.ops:
            if op.kind == "conv" or op.kind == "tds":
                k, s = op.k, op.s
                buf = torch.cat([state[i], h], 0)
                t = int(buf.shape[0])
                new.append(buf[t - (k - s) :])
                i += 1
                q = (t - k) // s + 1
                win = buf[(torch.arange(q)[:, None] * s + torch.arange(k)[None]).reshape(-1)]
                if op.kind == "conv":
                    h = op.run(win.reshape(q, k * op.c))
                else:
                    h = op.run(win.reshape(k * op.ch, op.width) if q == 1 else win.reshape(q, k * op.ch, op.width), buf[k - 1 :])
            else:
                h = op.run(h)
        return (h.t()[None], *new)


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


def network_frames(model, x: torch.Tensor) -> torch.Tensor:
    """A frame network's frames on a whole input x (N, in_channels, L): (N, out, F), as
    its forward computes them before bringing them to 2 kHz and any sigmoid (the TDS
    read-out's `head(net(x))`, SensingDynamics' MLP on its features)."""
    from e2t.models.sensingdynamics import SensingDynamics
    from e2t.models.tds import Regressor

    if isinstance(model, Regressor):
        return model.head(model.net(x))
    if isinstance(model, SensingDynamics):
        return _SensingDynamicsFrame(model)(x)
    raise StreamError(no_stream_reason(model))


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
        o, hid = m.decode_step(inputs, (hidden[0], hidden[1]) if self.lstm else None)
        late = m.next_state(o, state, m.position_steps)  # the rule after the position steps
        nxt = position * m.next_state(o, state, 0) + (1 - position) * late if m.position_steps else late
        return (nxt, *hid) if self.lstm else (nxt,)


def frame_step(model, time_major: bool = False) -> nn.Module:
    """The step of a network's frame stage (before any interpolation, sigmoid or
    stateful decoder): a `TdsStep` (`time_major`: as exported) or `WindowStep`."""
    from e2t.models.sensingdynamics import SensingDynamics
    from e2t.models.tds import Regressor
    from e2t.models.vemg2pose import StatefulPose

    if isinstance(model, Regressor):
        return TdsStep(model.net, model.head, time_major)
    if isinstance(model, StatefulPose):
        return TdsStep(model.net, time_major=time_major)
    if isinstance(model, SensingDynamics):
        return WindowStep(_SensingDynamicsFrame(model), model.in_channels, model.left_context, model.stride)
    raise StreamError(no_stream_reason(model))


def no_stream_reason(model) -> str:
    """Why a model the streaming decoder does not take does not stream, in words."""
    name = type(model).__name__
    if name == "NeuroPose":
        return "NeuroPose does not stream: its 'same'-padded convolutions and pooling make every output depend on the whole window (future samples included)"
    if "cldm" in type(model).__module__ or getattr(model, "family", None) == "cldm":
        return "the CLDM does not stream: it denoises a whole window of latents at once (every output depends on the whole window); use e2t evaluate on windows"
    if name == "Chain":
        return "a Chain streams as Decoder.chain(first, second)"
    return f"{name} is not a network the streaming decoder knows"


__all__ = ["ConvOp", "FcOp", "LinearOp", "RolloutStep", "TdsConvOp", "TdsStep", "WindowStep", "conv_norm", "frame_step", "layer_norm_args", "network_frames", "no_stream_reason", "tds_ops", "time_major_shape"]
