"""Two networks in a row: the paper's two-step regression (EMG -> controls -> pose)."""

from __future__ import annotations

import torch
from torch import nn


class Chain(nn.Module):
    """`second(first(x))`: its left context is the sum of theirs. With an `emg2tendon`
    model first and a `tendon2pose` model second, it is an `emg2pose` model."""

    def __init__(self, first: nn.Module, second: nn.Module):
        super().__init__()
        if getattr(first, "out_channels", None) != getattr(second, "in_channels", None):
            raise ValueError(f"the first network gives {getattr(first, 'out_channels', '?')} channels, the second takes {getattr(second, 'in_channels', '?')}")
        self.first, self.second = first, second
        self.left_context = first.left_context + second.left_context
        self.in_channels, self.out_channels = first.in_channels, second.out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.second(self.first(x))
