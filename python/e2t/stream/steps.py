"""The per-frame steps: one network stride of samples in, one frame out, the left
context as state (plain `torch.nn` modules, exportable to ONNX): `TdsStep` (the TDS
network), `WindowStep` (any network whose frames are a function of a window of
samples: SensingDynamics), `RolloutStep` (a stateful decoder's step); `frame_step`
picks a model's.
"""

from __future__ import annotations

import torch
from torch import nn

from e2t.errors import StreamError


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


__all__ = ["RolloutStep", "TdsStep", "WindowStep", "frame_step", "no_stream_reason"]
