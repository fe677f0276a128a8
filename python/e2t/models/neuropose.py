"""NeuroPose (Liu et al. 2021) as emg2pose configures it: an encoder-decoder of 2-D
convolutions over (time, channel), treating a window as a one-feature image.

Encoder blocks (convolution, batch norm, ReLU, dropout, max-pooling over time and
channels), residual blocks of convolutions at the bottleneck, decoder blocks
(convolution, ..., nearest-neighbour upsampling), then a linear map from the
upsampled channel axis to the outputs at every sample. `NeuroPoseConfig.emg2pose()`
holds emg2pose's figures (`config/network/neuropose.yaml`: pooling 10x8x4 = 320 in time
for its 2 kHz data, 2x2x4 = 16 over channels).

No context is lost ("same" padding): outputs cover the whole window. As in emg2pose,
each max-pooling rounds its frame count down, so a window whose length the time
pooling (320) does not divide gives fewer frames than samples (4,000 samples: 3,840;
10,000: 9,920), and they are stretched linearly over the window as emg2pose's
`align_predictions` does (`e2t.models.align_predictions`). Beyond emg2pose: a window
shorter than the time pooling is zero-padded to it and the output cropped; inputs whose
channel count is not a multiple of the channel pooling (39 muscle controls) are
zero-padded in channels (16 electrodes need no padding).
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn
from torch.nn import functional as F

from e2t.models import MeanStart, align_predictions


@dataclasses.dataclass(frozen=True)
class NeuroPoseConfig:
    encoder: tuple[tuple[int, tuple[int, int]], ...]  # (out_channels, max-pool (time, channel))
    residual: tuple[int, ...]  # convolutions per residual block (channels kept)
    decoder: tuple[tuple[int, tuple[int, int]], ...]  # (out_channels, upsampling (time, channel))
    kernel: tuple[int, int] = (3, 2)
    dropout: float = 0.05

    @staticmethod
    def emg2pose() -> NeuroPoseConfig:
        return NeuroPoseConfig(
            encoder=((32, (10, 2)), (128, (8, 2)), (256, (4, 4))),
            residual=(3, 3, 3, 3, 3),
            decoder=((128, (10, 4)), (32, (8, 4)), (1, (4, 2))),
        )

    @staticmethod
    def small() -> NeuroPoseConfig:
        """emg2pose's pooling and upsampling with a quarter of its widths (8-32-64, 32-8-1)
        and one residual block of 2 convolutions. Narrower at the bottleneck (16 features
        every 160 ms, 9,354 parameters) it plateaued on the controls at val L1 0.0209 on
        the CPU recipe; this one reaches 0.0201 at the same step rate (docs/notes/cpu-preset.md)."""
        return NeuroPoseConfig(encoder=((8, (10, 2)), (32, (8, 2)), (64, (4, 4))), residual=(2,), decoder=((32, (10, 4)), (8, (8, 4)), (1, (4, 2))))

    @property
    def time_pool(self) -> int:
        return math.prod(p[0] for _, p in self.encoder)

    @property
    def channel_pool(self) -> int:
        return math.prod(p[1] for _, p in self.encoder)

    @property
    def channel_gain(self) -> int:
        return math.prod(u[1] for _, u in self.decoder)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> NeuroPoseConfig:
        return NeuroPoseConfig(
            encoder=tuple((int(c), (int(p[0]), int(p[1]))) for c, p in d["encoder"]),
            residual=tuple(int(r) for r in d["residual"]),
            decoder=tuple((int(c), (int(u[0]), int(u[1]))) for c, u in d["decoder"]),
            kernel=(int(d["kernel"][0]), int(d["kernel"][1])),
            dropout=float(d["dropout"]),
        )


class _SameConv2d(nn.Conv2d):
    """A convolution whose output has its input's size ("same" padding; for an even
    kernel the extra zero goes after, as PyTorch's own "same" does), padded explicitly."""

    def __init__(self, cin: int, cout: int, kernel: tuple[int, int]):
        super().__init__(cin, cout, kernel)
        (kt, kc) = kernel
        self.pads = ((kc - 1) // 2, kc - 1 - (kc - 1) // 2, (kt - 1) // 2, kt - 1 - (kt - 1) // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(F.pad(x, self.pads))


def _conv(cin: int, cout: int, kernel: tuple[int, int], dropout: float) -> list[nn.Module]:
    return [_SameConv2d(cin, cout, kernel), nn.BatchNorm2d(cout), nn.ReLU(), nn.Dropout(dropout)]


class _Residual(nn.Module):
    def __init__(self, channels: int, convs: int, kernel: tuple[int, int], dropout: float):
        super().__init__()
        self.body = nn.Sequential(*[m for _ in range(convs) for m in _conv(channels, channels, kernel, dropout)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class NeuroPose(MeanStart, nn.Module):
    """(N, in_channels, T) -> (N, out_channels, T); `bounded` squashes into [0, 1]."""

    left_context = 0

    def __init__(self, in_channels: int, out_channels: int, config: NeuroPoseConfig | None = None, bounded: bool = False):
        super().__init__()
        cfg = config or NeuroPoseConfig.emg2pose()
        self.config, self.in_channels, self.out_channels, self.bounded = cfg, in_channels, out_channels, bounded
        self.padded_channels = -(-in_channels // cfg.channel_pool) * cfg.channel_pool
        layers: list[nn.Module] = []
        c = 1
        for cout, pool in cfg.encoder:
            layers += [*_conv(c, cout, cfg.kernel, cfg.dropout), nn.MaxPool2d(pool, pool)]
            c = cout
        for convs in cfg.residual:
            layers.append(_Residual(c, convs, cfg.kernel, cfg.dropout))
        for cout, up in cfg.decoder:
            layers += [*_conv(c, cout, cfg.kernel, cfg.dropout), nn.Upsample(scale_factor=(float(up[0]), float(up[1])), mode="nearest")]
            c = cout
        self.body = nn.Sequential(*layers)
        width = self.padded_channels // cfg.channel_pool * cfg.channel_gain
        self.linear = nn.Linear(c * width, out_channels)
        if math.prod(u[0] for _, u in cfg.decoder) != cfg.time_pool:
            raise ValueError("the decoder's time upsampling must undo the encoder's pooling")

    def _output_layer(self):
        return self.linear

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, t = x.shape
        if c != self.in_channels:
            raise ValueError(f"expected {self.in_channels} input channels, got {c}")
        pad_t = max(0, self.config.time_pool - t)  # a window shorter than one pooled frame: zeros after it
        x = F.pad(x, (0, pad_t, 0, self.padded_channels - c))  # and zero channels up to the channel pooling
        y = self.body(x.transpose(1, 2)[:, None])  # (N, 1, T, C): time and channel as the image axes
        y = self.linear(y.permute(0, 2, 1, 3).flatten(2)).transpose(1, 2)  # (N, T', features * width) -> (N, out, T')
        y = y[..., :t] if pad_t else align_predictions(y, t)  # T' = the pooling's frames, rounded down, x 320
        return torch.sigmoid(y) if self.bounded else y


__all__ = ["NeuroPose", "NeuroPoseConfig"]
