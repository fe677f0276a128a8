"""SensingDynamics (Simpetru et al. 2022), adapted to a 16-electrode wristband and to
sequence outputs.

The family (the "RaulNet" networks of the authors' group) reads a window of
high-density EMG as a 3-D volume (electrode-grid rows x columns x time) and applies
three 3-D convolutions: an "event search" convolution over time only, with a long
kernel and a stride, that looks for motor-unit action potentials in each electrode
separately; a spatio-temporal convolution across the grid (dilated along the columns,
circularly padded because the grids wrap around the forearm); a purely spatial one;
each followed by a GELU, a normalisation and (after the first) 3-D dropout; then an
MLP maps the flattened features to one prediction per window.

The adaptations here (also in docs/models.md):
- the emg2pose band is one ring of 16 electrodes: a 1 x 16 grid whose column axis is
  circularly padded, so every layer keeps the 16 positions and the network commutes
  with rotating the band (emg2pose's rotation augmentation);
- no padding in time and no flattening of time: the convolutions are valid in time,
  so one output frame depends on `left_context + 1` samples and frames come every
  `event_stride` samples; the MLP is applied to every frame (over channels x
  electrodes), and the frames are interpolated linearly onto every target sample, as
  TDS's are (emg2pose's `align_predictions`, `e2t.models.align_predictions`). The temporal context is that of TDS (1,790 samples, 0.9 s at 2 kHz: an
  event search of 63 samples at a stride of 32, then 55 frames in the spatio-temporal
  convolution), so both read the same span of EMG for each output (the earlier
  31-sample kernel at stride 8 over 18 frames saw 83 ms, a tenth of TDS's);
- batch normalisation (the 2022 paper's) instead of instance normalisation, and no
  per-window standardisation of the input: both would make a frame's output depend on
  the whole window, so on where windows are cut;
- other inputs (39 muscle controls for `tendon2pose`) are laid out the same way, as a
  1 x 39 ring.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn
from torch.nn import functional as F

from e2t.models import MeanStart, align_predictions


@dataclasses.dataclass(frozen=True)
class SensingDynamicsConfig:
    channels: tuple[int, int, int] = (32, 16, 16)  # the three 3-D convolutions' outputs
    mlp: tuple[int, int] = (128, 128)  # hidden sizes of the per-frame MLP
    event_kernel: int = 63  # the event-search convolution over time (samples)
    event_stride: int = 32
    spatial_kernel: int = 8  # along the ring, dilated
    spatial_dilation: int = 2
    temporal_kernel: int = 55  # of the spatio-temporal convolution (frames); left context 62 + 54 x 32 = 1,790 samples, TDS's
    final_spatial_kernel: int = 3
    dropout: float = 0.2

    @staticmethod
    def full() -> SensingDynamicsConfig:
        return SensingDynamicsConfig()

    @staticmethod
    def small() -> SensingDynamicsConfig:
        return SensingDynamicsConfig(channels=(4, 4, 4), mlp=(16, 16), event_kernel=31, event_stride=16, spatial_kernel=4, temporal_kernel=38)

    @property
    def left_context(self) -> int:
        return (self.event_kernel - 1) + (self.temporal_kernel - 1) * self.event_stride

    @property
    def stride(self) -> int:
        return self.event_stride

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> SensingDynamicsConfig:
        d = dict(d)
        d["channels"], d["mlp"] = tuple(int(c) for c in d["channels"]), tuple(int(c) for c in d["mlp"])
        return SensingDynamicsConfig(**d)


def _ring_pad(x: torch.Tensor, span: int) -> torch.Tensor:
    """Circular padding of the electrode (column) axis of (N, C, rows, cols, T) so that a
    kernel spanning `span` columns keeps every column."""
    if span <= 1:
        return x
    a = (span - 1) // 2
    return F.pad(x, (0, 0, a, span - 1 - a, 0, 0), mode="circular")


class SensingDynamics(MeanStart, nn.Module):
    """(N, in_channels, L) -> (N, out_channels, L - left_context); `bounded` squashes
    the outputs into [0, 1] (muscle controls)."""

    def __init__(self, in_channels: int, out_channels: int, config: SensingDynamicsConfig | None = None, bounded: bool = False):
        super().__init__()
        cfg = config or SensingDynamicsConfig.full()
        self.config, self.in_channels, self.out_channels, self.bounded = cfg, in_channels, out_channels, bounded
        c0, c1, c2 = cfg.channels
        if cfg.spatial_dilation * (cfg.spatial_kernel - 1) + 1 > in_channels or cfg.final_spatial_kernel > in_channels:
            raise ValueError(f"SensingDynamics' spatial kernels span more than the {in_channels} electrodes of the ring")
        self.event = nn.Conv3d(1, c0, kernel_size=(1, 1, cfg.event_kernel), stride=(1, 1, cfg.event_stride))
        self.norm0, self.drop0 = nn.BatchNorm3d(c0), nn.Dropout3d(cfg.dropout)
        self.spatiotemporal = nn.Conv3d(c0, c1, kernel_size=(1, cfg.spatial_kernel, cfg.temporal_kernel), dilation=(1, cfg.spatial_dilation, 1))
        self.norm1 = nn.BatchNorm3d(c1)
        self.spatial = nn.Conv3d(c1, c2, kernel_size=(1, cfg.final_spatial_kernel, 1))
        self.norm2 = nn.BatchNorm3d(c2)
        h1, h2 = cfg.mlp
        self.mlp = nn.Sequential(nn.Linear(c2 * in_channels, h1), nn.GELU(approximate="tanh"), nn.Linear(h1, h2), nn.GELU(approximate="tanh"), nn.Linear(h2, out_channels))
        self.left_context = cfg.left_context
        self.stride = cfg.stride

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(N, in_channels, L) -> (N, c2, in_channels, frames): per electrode and frame."""
        cfg = self.config
        g = x[:, None, None]  # (N, 1, rows=1, cols=electrodes, T)
        g = self.drop0(self.norm0(F.gelu(self.event(g), approximate="tanh")))
        g = _ring_pad(g, cfg.spatial_dilation * (cfg.spatial_kernel - 1) + 1)
        g = self.norm1(F.gelu(self.spatiotemporal(g), approximate="tanh"))
        g = self.norm2(F.gelu(self.spatial(_ring_pad(g, cfg.final_spatial_kernel)), approximate="tanh"))
        return g[:, :, 0]

    def _output_layer(self):
        return self.mlp[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, length = x.shape
        if c != self.in_channels:
            raise ValueError(f"expected {self.in_channels} input channels, got {c}")
        n_out = length - self.left_context
        if n_out < 1:
            raise ValueError(f"input of {length} samples: the network needs more than its left context of {self.left_context}")
        f = self.features(x)  # (N, c2, C, frames)
        y = self.mlp(f.flatten(1, 2).transpose(1, 2)).transpose(1, 2)  # (N, out, frames)
        y = align_predictions(y, n_out)
        return torch.sigmoid(y) if self.bounded else y


__all__ = ["SensingDynamics", "SensingDynamicsConfig"]
