"""Training-time augmentation shared by every network's training (the regressors' in
`e2t.learn.lightning`, the CLDM's stages in `e2t.learn.cldm_stages`)."""

from __future__ import annotations

import torch


def rotate_electrodes(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """emg2pose's `RotationAugmentation`: each window's channels (x: (n, channels, t))
    rolled by a random choice of -1, 0 or +1 positions (the band is a ring)."""
    n, c, _ = x.shape
    shift = torch.randint(-1, 2, (n,), generator=generator).to(x.device)
    src = (torch.arange(c, device=x.device)[None, :] - shift[:, None]) % c  # out[i] = x[i - shift]
    return torch.gather(x, 1, src[:, :, None].expand(-1, -1, x.shape[-1]))


__all__ = ["rotate_electrodes"]
