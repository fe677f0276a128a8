"""The Time-Depth Separable (TDS) convolutional network, emg2pose's featurizer.

Written from the TDS design of Hannun et al. (2019, "Sequence-to-sequence speech
recognition with time-depth separable convolutions") with emg2pose's published
hyperparameters (`TdsConfig.emg2pose()`): two strided 1-D convolutions, then two TDS
stages, each a strided convolution into `channels x feature_width` features followed by
blocks of (a 2-D convolution over time only, per feature column) and (a two-layer
fully-connected block), each residual and layer-normalised.

No padding anywhere: an output frame depends on `left_context + 1` input samples, the
last of which is the frame's own; outputs cover the input from sample `left_context`
on, at the network's overall stride. `Regressor` adds a linear read-out and brings the
frames back onto every input sample past the left context (linear interpolation, as
emg2pose's `align_predictions`: `e2t.models.align_predictions`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from e2t.models import MeanStart, align_predictions, count_parameters  # count_parameters: re-exported


@dataclasses.dataclass(frozen=True)
class ConvSpec:
    out_channels: int
    kernel: int
    stride: int


@dataclasses.dataclass(frozen=True)
class StageSpec:
    in_kernel: int  # the stage's strided input convolution
    in_stride: int
    blocks: int
    channels: int  # features = channels * feature_width
    feature_width: int
    kernel: int  # of the TDS convolutions over time
    out_channels: int | None = None  # a linear projection at the end of the stage


@dataclasses.dataclass(frozen=True)
class TdsConfig:
    convs: tuple[ConvSpec, ...]
    stages: tuple[StageSpec, ...]
    dropout: float = 0.0
    norm: str = "layer"  # of the strided convolutions (ConvBlock): "layer" (emg2pose's, per frame over channels) or "batch"

    @staticmethod
    def emg2pose() -> TdsConfig:
        """emg2pose's `config/network/tds.yaml`: 1,790 samples of left context, stride 80
        (25 frames a second at 2 kHz), 64 output features."""
        return TdsConfig(
            convs=(ConvSpec(256, 11, 5), ConvSpec(256, 5, 2)),
            stages=(
                StageSpec(in_kernel=17, in_stride=4, blocks=2, channels=16, feature_width=16, kernel=9),
                StageSpec(in_kernel=9, in_stride=2, blocks=2, channels=16, feature_width=16, kernel=5, out_channels=64),
            ),
        )

    @staticmethod
    def small() -> TdsConfig:
        """A small network for CPU runs and tests: emg2pose's two strided convolutions
        at 32 channels, then one stage of two TDS blocks (kernel 9, 32 features) behind
        a stride-4 input convolution: 750 samples (375 ms) of left context at a stride
        of 40, and batch norm in the strided convolutions. With emg2pose's per-frame
        layer norm there, the pose models sat at the mean pose's loss for thousands of
        steps (docs/notes/small-tds-batchnorm.md)."""
        return TdsConfig(
            convs=(ConvSpec(32, 11, 5), ConvSpec(32, 5, 2)),
            stages=(StageSpec(in_kernel=9, in_stride=4, blocks=2, channels=4, feature_width=8, kernel=9, out_channels=32),),
            norm="batch",
        )

    @property
    def left_context(self) -> int:
        """Input samples before an output frame's own sample that it depends on."""
        left, stride = 0, 1
        for c in self.convs:
            left += (c.kernel - 1) * stride
            stride *= c.stride
        for s in self.stages:
            left += (s.in_kernel - 1) * stride
            stride *= s.in_stride
            left += s.blocks * (s.kernel - 1) * stride
        return left

    @property
    def stride(self) -> int:
        out = 1
        for c in self.convs:
            out *= c.stride
        for s in self.stages:
            out *= s.in_stride
        return out

    @property
    def out_features(self) -> int:
        last = self.stages[-1] if self.stages else None
        if last is None:
            return self.convs[-1].out_channels
        return last.out_channels or last.channels * last.feature_width

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> TdsConfig:
        return TdsConfig(
            convs=tuple(ConvSpec(**c) for c in d["convs"]),
            stages=tuple(StageSpec(**s) for s in d["stages"]),
            dropout=float(d.get("dropout", 0.0)),
            norm=str(d.get("norm", "layer")),  # checkpoints from before the field: emg2pose's layer norm
        )


class _ChannelNorm(nn.LayerNorm):
    """LayerNorm over the channels of an (N, C, T) tensor."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.transpose(1, 2)).transpose(1, 2)


NORMS = ("layer", "batch")


class ConvBlock(nn.Module):
    """Strided 1-D convolution (no padding), ReLU, dropout, then a norm: "layer" (over
    the channels of each frame, emg2pose's) or "batch" (each channel over the batch and
    time in training, its running statistics in eval mode: a per-channel affine map, so
    a frame still depends only on its own samples)."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int, dropout: float = 0.0, norm: str = "layer"):
        super().__init__()
        if norm not in NORMS:
            raise ValueError(f"norm must be one of {', '.join(map(repr, NORMS))}, got {norm!r}")
        self.conv = nn.Conv1d(in_channels, out_channels, kernel, stride=stride)
        self.dropout = nn.Dropout(dropout)
        self.norm = _ChannelNorm(out_channels) if norm == "layer" else nn.BatchNorm1d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.dropout(F.relu(self.conv(x))))


class TdsConvBlock(nn.Module):
    """A 2-D convolution over time only, shared across the `width` feature columns of
    each of `channels` channels; residual (the input cropped to the output's frames,
    which are its last ones), then layer norm over all `channels * width` features."""

    def __init__(self, channels: int, width: int, kernel: int):
        super().__init__()
        self.channels, self.width = channels, width
        self.conv = nn.Conv2d(channels, channels, kernel_size=(1, kernel))
        self.norm = _ChannelNorm(channels * width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, f, t = x.shape
        y = F.relu(self.conv(x.reshape(n, self.channels, self.width, t)))
        y = y.reshape(n, f, y.shape[-1])
        return self.norm(y + x[..., t - y.shape[-1] :])


class TdsFcBlock(nn.Module):
    """Two linear layers with a ReLU between, residual, layer norm, per frame."""

    def __init__(self, features: int):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(features, features), nn.Linear(features, features)
        self.norm = nn.LayerNorm(features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.transpose(1, 2)
        return self.norm(h + self.fc2(F.relu(self.fc1(h)))).transpose(1, 2)


class TdsNetwork(nn.Module):
    """(N, in_channels, L) -> (N, out_features, frames), frames = the outputs of the
    valid convolutions (about (L - left_context) / stride)."""

    def __init__(self, in_channels: int, config: TdsConfig | None = None):
        super().__init__()
        cfg = config or TdsConfig.emg2pose()
        self.config = cfg
        layers: list[nn.Module] = []
        c = in_channels
        for spec in cfg.convs:
            layers.append(ConvBlock(c, spec.out_channels, spec.kernel, spec.stride, cfg.dropout, cfg.norm))
            c = spec.out_channels
        for s in cfg.stages:
            f = s.channels * s.feature_width
            layers.append(ConvBlock(c, f, s.in_kernel, s.in_stride, cfg.dropout, cfg.norm))
            for _ in range(s.blocks):
                layers += [TdsConvBlock(s.channels, s.feature_width, s.kernel), TdsFcBlock(f)]
            c = f
            if s.out_channels is not None:
                layers.append(Pointwise(f, s.out_channels))
                c = s.out_channels
        self.layers = nn.Sequential(*layers)
        self.left_context = cfg.left_context
        self.stride = cfg.stride
        self.out_features = c

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class Pointwise(nn.Module):
    """A linear map of each frame's features, (N, in_features, T) -> (N, out_features,
    T): a stage's projection to `StageSpec.out_channels` (`linear`, read by the
    streaming decoder's ops, `e2t.stream.steps`)."""

    def __init__(self, in_features: int, out_features: int):
        super().__init__()
        self.linear = nn.Linear(in_features, out_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(x.transpose(1, 2)).transpose(1, 2)


class Regressor(MeanStart, nn.Module):
    """TDS features, a linear read-out to `out_channels`, interpolated onto every input
    sample after the left context as emg2pose does (`e2t.models.align_predictions`;
    frame k at sample (k + 0.5) * n / frames - 0.5 of the n outputs): (N, in_channels,
    L) -> (N, out_channels, L - left_context). `bounded=True` squashes the outputs into [0, 1] (muscle controls)."""

    def __init__(self, in_channels: int, out_channels: int, config: TdsConfig | None = None, bounded: bool = False):
        super().__init__()
        self.net = TdsNetwork(in_channels, config)
        self.head = nn.Conv1d(self.net.out_features, out_channels, 1)
        self.in_channels, self.out_channels, self.bounded = in_channels, out_channels, bounded
        self.left_context = self.net.left_context

    def _output_layer(self):
        return self.head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n_out = x.shape[-1] - self.left_context
        if n_out < 1:
            raise ValueError(f"input of {x.shape[-1]} samples: the network needs more than its left context of {self.left_context}")
        y = self.head(self.net(x))
        y = align_predictions(y, n_out)
        return torch.sigmoid(y) if self.bounded else y


__all__: Sequence[str] = ["ConvSpec", "Regressor", "StageSpec", "TdsConfig", "TdsNetwork", "count_parameters"]
