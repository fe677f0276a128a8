"""Two networks in a row: the paper's two-step regression (EMG -> controls -> pose)."""

from __future__ import annotations

import torch
from torch import nn


class Chain(nn.Module):
    """`second(first(x))`: its left context is the sum of theirs. With an `emg2tendon`
    model first and a `tendon2pose` model second, it is an `emg2pose` model. A second
    network that starts from the true initial pose (`needs_initial_pose`) is given it."""

    def __init__(self, first: nn.Module, second: nn.Module):
        super().__init__()
        if getattr(first, "out_channels", None) != getattr(second, "in_channels", None):
            raise ValueError(f"the first network gives {getattr(first, 'out_channels', '?')} channels, the second takes {getattr(second, 'in_channels', '?')}")
        if getattr(first, "needs_initial_pose", False):
            raise ValueError("the first network of a chain cannot need the initial pose")
        self.first, self.second = first, second
        self.left_context = first.left_context + second.left_context
        self.in_channels, self.out_channels = first.in_channels, second.out_channels
        self.needs_initial_pose = bool(getattr(second, "needs_initial_pose", False))

    def forward(self, x: torch.Tensor, initial: torch.Tensor | None = None) -> torch.Tensor:
        mid = self.first(x)
        return self.second(mid, initial) if self.needs_initial_pose else self.second(mid)
