"""KL-regularised 1-D autoencoders, one per signal (the CLDM's first stage).

The emg2tendon paper's autoencoders compress each signal (sEMG, joint angles, tendon
controls) into a 16-channel latent with a four-level encoder and decoder of channels
[32, 64, 64, 64], ResNet blocks, attention at every level and down/upsampling blocks,
trained with a reconstruction loss plus a KL term. That is Stable Diffusion's
`AutoencoderKL` (Rombach et al. 2022) in one dimension. diffusers has the 2-D one
(`AutoencoderKL`, Conv2d throughout) and 1-D audio autoencoders of another design
(`AutoencoderOobleck`: Snake activations, weight norm, no attention), so the 1-D
version is written here from the paper's description, block for block:

- encoder: a 3-wide convolution to `channels[0]`; per level `layers` ResNet blocks
  (GroupNorm, SiLU, 3-wide convolution, twice, with a skip), a single-head
  self-attention block over time (GroupNorm, q/k/v projections, a residual), and a
  2x downsampling convolution after every level but the last; a middle of ResNet,
  attention, ResNet; GroupNorm, SiLU and a convolution to 2 x `latent` channels (the
  mean and log-variance of a diagonal Gaussian).
- decoder: the mirror image (`layers + 1` ResNet blocks and attention per level,
  nearest-neighbour 2x upsampling and a convolution).

The signal is normalised per channel with statistics of the training windows
(buffers `shift`, `scale`, kept in the checkpoint), and the latent is scaled to unit
variance (`latent_scale`), as Stable Diffusion's scaling factor does. Samples outside
the signal's mask (IK failures, frames without tendon outputs) are filled with the
channel mean at the input and left out of the reconstruction loss.
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import nn


@dataclasses.dataclass(frozen=True)
class AutoencoderConfig:
    channels: tuple[int, ...] = (32, 64, 64, 64)  # per level; the latent is 2**(levels - 1) times shorter
    latent: int = 16
    layers: int = 1  # ResNet blocks per encoder level (the decoder has one more)
    attention: bool = True  # self-attention at every level (and in the middle)
    groups: int = 8  # GroupNorm groups
    kl_weight: float = 1e-6

    @classmethod
    def paper(cls) -> AutoencoderConfig:
        return cls()

    @classmethod
    def small(cls) -> AutoencoderConfig:
        return cls(channels=(16, 32), latent=4, groups=4, kl_weight=1e-6)

    @property
    def factor(self) -> int:
        return 2 ** (len(self.channels) - 1)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> AutoencoderConfig:
        d = dict(d)
        d["channels"] = tuple(d["channels"])
        return cls(**d)


LOGVAR_INIT = -8.0
"""Initial log-variance of the encoder's posterior (the bias of its log-variance half)."""


class ResnetBlock(nn.Module):
    def __init__(self, cin: int, cout: int, groups: int):
        super().__init__()
        self.norm1, self.conv1 = nn.GroupNorm(groups, cin), nn.Conv1d(cin, cout, 3, padding=1)
        self.norm2, self.conv2 = nn.GroupNorm(groups, cout), nn.Conv1d(cout, cout, 3, padding=1)
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x):
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return self.skip(x) + h


class AttentionBlock(nn.Module):
    """Single-head self-attention over time with a residual (PyTorch's fused
    scaled-dot-product attention, memory-efficient on long windows)."""

    def __init__(self, c: int, groups: int):
        super().__init__()
        self.norm = nn.GroupNorm(groups, c)
        self.qkv = nn.Conv1d(c, 3 * c, 1)
        self.out = nn.Conv1d(c, c, 1)
        nn.init.zeros_(self.out.weight)  # starts as the identity: attention is learnt in
        nn.init.zeros_(self.out.bias)

    def forward(self, x):
        q, k, v = self.qkv(self.norm(x)).transpose(1, 2).chunk(3, dim=-1)  # (N, L, C) each
        h = F.scaled_dot_product_attention(q[:, None], k[:, None], v[:, None])[:, 0]
        return x + self.out(h.transpose(1, 2))


class Encoder(nn.Module):
    def __init__(self, cin: int, cfg: AutoencoderConfig):
        super().__init__()
        ch, g = cfg.channels, cfg.groups
        self.conv_in = nn.Conv1d(cin, ch[0], 3, padding=1)
        self.levels = nn.ModuleList()
        c = ch[0]
        for i, co in enumerate(ch):
            blocks: list[nn.Module] = []
            for _ in range(cfg.layers):
                blocks.append(ResnetBlock(c, co, g))
                c = co
                if cfg.attention:
                    blocks.append(AttentionBlock(c, g))
            if i < len(ch) - 1:
                blocks.append(nn.Conv1d(c, c, 3, stride=2, padding=1))  # 2x down
            self.levels.append(nn.Sequential(*blocks))
        self.mid = nn.Sequential(ResnetBlock(c, c, g), AttentionBlock(c, g) if cfg.attention else nn.Identity(), ResnetBlock(c, c, g))
        self.norm_out = nn.GroupNorm(g, c)
        self.conv_out = nn.Conv1d(c, 2 * cfg.latent, 3, padding=1)
        with torch.no_grad():  # the posterior starts narrow (std ~0.02), not N(0, 1): the
            self.conv_out.bias[cfg.latent :].fill_(LOGVAR_INIT)  # decoder learns from signal, not noise

    def forward(self, x):
        h = self.conv_in(x)
        for level in self.levels:
            h = level(h)
        return self.conv_out(F.silu(self.norm_out(self.mid(h))))


class Decoder(nn.Module):
    def __init__(self, cout: int, cfg: AutoencoderConfig):
        super().__init__()
        ch, g = cfg.channels[::-1], cfg.groups
        c = ch[0]
        self.conv_in = nn.Conv1d(cfg.latent, c, 3, padding=1)
        self.mid = nn.Sequential(ResnetBlock(c, c, g), AttentionBlock(c, g) if cfg.attention else nn.Identity(), ResnetBlock(c, c, g))
        self.levels = nn.ModuleList()
        for i, co in enumerate(ch):
            blocks: list[nn.Module] = []
            for _ in range(cfg.layers + 1):
                blocks.append(ResnetBlock(c, co, g))
                c = co
                if cfg.attention:
                    blocks.append(AttentionBlock(c, g))
            if i < len(ch) - 1:
                blocks += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv1d(c, c, 3, padding=1)]  # 2x up
            self.levels.append(nn.Sequential(*blocks))
        self.norm_out = nn.GroupNorm(g, c)
        self.conv_out = nn.Conv1d(c, cout, 3, padding=1)

    def forward(self, z):
        h = self.mid(self.conv_in(z))
        for level in self.levels:
            h = level(h)
        return self.conv_out(F.silu(self.norm_out(h)))


class Autoencoder1d(nn.Module):
    """A KL-regularised autoencoder of a `channels`-channel signal. Lengths must be
    multiples of `factor`; `encode` normalises, `decode` brings the signal back to its
    units."""

    def __init__(self, channels: int, cfg: AutoencoderConfig | None = None):
        super().__init__()
        self.cfg = cfg or AutoencoderConfig()
        self.channels, self.factor = channels, self.cfg.factor
        self.encoder, self.decoder = Encoder(channels, self.cfg), Decoder(channels, self.cfg)
        self.register_buffer("shift", torch.zeros(channels))
        self.register_buffer("scale", torch.ones(channels))
        self.register_buffer("latent_scale", torch.ones(()))

    def normalise(self, x, mask=None):
        """(x - shift) / scale, with NaN and samples outside `mask` (N, L) at 0 (the mean)."""
        if x.shape[1] != self.channels:
            raise ValueError(f"the autoencoder takes {self.channels} channels, got {x.shape[1]}")
        if x.shape[-1] % self.factor:
            raise ValueError(f"the autoencoder takes windows of a multiple of {self.factor} samples, got {x.shape[-1]}")
        x = (x - self.shift[:, None]) / self.scale[:, None]
        if mask is not None:
            x = torch.where(mask[:, None, :].to(torch.bool), x, torch.zeros((), dtype=x.dtype))
        return torch.nan_to_num(x, nan=0.0)

    def moments(self, xn):
        """Mean and log-variance of the posterior of normalised `xn`."""
        mean, logvar = self.encoder(xn).chunk(2, dim=1)
        return mean, logvar.clamp(-30.0, 20.0)

    def encode(self, x, mask=None):
        """The posterior mean of `x` (signal units), scaled to unit variance: (N, latent, L / factor)."""
        return self.moments(self.normalise(x, mask))[0] * self.latent_scale

    def decode(self, z):
        """A scaled latent back to the signal, in its units."""
        return self.decoder(z / self.latent_scale) * self.scale[:, None] + self.shift[:, None]

    def loss(self, x, mask=None, kl_weight: float | None = None):
        """(total, reconstruction, KL): the squared error of the normalised signal over
        valid samples, and the KL divergence from N(0, I) per latent value."""
        xn = self.normalise(x, mask)
        mean, logvar = self.moments(xn)
        z = mean + torch.exp(0.5 * logvar) * torch.randn_like(mean)
        rec = self.decoder(z)
        d2 = (rec - xn) ** 2
        if mask is not None:
            m = mask[:, None, :].to(d2.dtype)
            recon = (d2 * m).sum() / (m.sum() * d2.shape[1]).clamp(min=1)
        else:
            recon = d2.mean()
        kl = 0.5 * (mean**2 + logvar.exp() - 1.0 - logvar).mean()
        w = self.cfg.kl_weight if kl_weight is None else kl_weight
        return recon + w * kl, recon, kl

    @torch.no_grad()
    def fit_statistics(self, batches, mask_key=None, key="x") -> None:
        """Per-channel mean and standard deviation over valid samples of `batches`
        (dicts of tensors): the normalisation."""
        s = torch.zeros(self.channels, dtype=torch.float64)
        s2 = torch.zeros_like(s)
        n = torch.zeros_like(s)
        for b in batches:
            x = b[key].to(torch.float64)
            m = torch.isfinite(x)
            if mask_key is not None:
                m &= b[mask_key][:, None, :].to(torch.bool)
            x = torch.where(m, x, torch.zeros((), dtype=x.dtype))
            s += x.sum(dim=(0, 2))
            s2 += (x**2).sum(dim=(0, 2))
            n += m.sum(dim=(0, 2))
        n = n.clamp(min=1)
        mean = s / n
        std = (s2 / n - mean**2).clamp(min=0).sqrt()
        self.shift.copy_(mean.to(self.shift.dtype))
        self.scale.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)).to(self.scale.dtype))

    @torch.no_grad()
    def fit_latent_scale(self, batches, mask_key=None, key="x") -> None:
        """`latent_scale` = 1 / the standard deviation of the posterior means over `batches`."""
        self.latent_scale.fill_(1.0)
        acc, n = 0.0, 0
        for b in batches:
            z = self.encode(b[key], b[mask_key] if mask_key else None).to(torch.float64)
            acc += float((z**2).sum())
            n += z.numel()
        std = math.sqrt(acc / max(n, 1))
        self.latent_scale.fill_(1.0 / std if std > 1e-8 else 1.0)


__all__ = ["AttentionBlock", "Autoencoder1d", "AutoencoderConfig", "Decoder", "Encoder", "ResnetBlock"]
