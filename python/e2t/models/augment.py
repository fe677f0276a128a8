"""Training-time augmentation shared by every network's training (the regressors' in
`e2t.learn.lightning`, the CLDM's stages in `e2t.learn.cldm_stages`)."""

from __future__ import annotations

import torch


def roll_electrodes(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Each window's channels (x: (n, channels, t)) rolled by its own `shift` (n,)
    positions, as `torch.roll` rolls them: out[:, i] = x[:, i - shift] (the band is a
    ring)."""
    n, c, _ = x.shape
    src = (torch.arange(c, device=x.device)[None, :] - shift.to(x.device)[:, None]) % c
    return torch.gather(x, 1, src[:, :, None].expand(-1, -1, x.shape[-1]))


def rotate_electrodes(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """emg2pose's `RotationAugmentation`: each window's channels (x: (n, channels, t))
    rolled by a random choice of -1, 0 or +1 positions (`roll_electrodes`), drawn from
    `generator` (emg2pose draws from numpy's global generator, per window)."""
    shift = torch.randint(-1, 2, (x.shape[0],), generator=generator)
    return roll_electrodes(x, shift)


__all__ = ["roll_electrodes", "rotate_electrodes"]
