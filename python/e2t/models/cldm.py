"""The emg2tendon paper's conditional latent diffusion model (CLDM).

Stages (paper, "Conditional Latent Diffusion Model" and "Networks Training"):

1. a KL-regularised autoencoder per signal (`e2t.models.autoencoder`): the input's
   (sEMG or controls) and the output's (joint angles or controls);
2. with both autoencoders frozen, a UNet over the output's latent, conditioned on the
   input's latent, trained as a DDPM (1000 steps, linear betas 1e-4 -> 0.02; Adam 1e-4
   with ReduceLROnPlateau): it predicts the noise added to the output latent.

Inference: Gaussian noise in the output latent, the reverse chain (the full DDPM chain,
or DDIM with N steps) conditioned on the input's latent, then the output decoder.

The UNet is diffusers' `UNet1DModel` with the paper's arguments: `sample_size` 4000
(signal samples per piece), `extra_in_channels` 16 (the input's latent, concatenated
to the noisy output latent along channels), `block_out_channels` (32, 64, 128, 256),
in its temporal-ResNet form (`DownResnetBlock1D` / `UpResnetBlock1D`, a learned
positional timestep embedding added in every block): the one form of `UNet1DModel`
whose first block takes `in_channels + extra_in_channels` without also concatenating
the timestep embedding there (the Dance-Diffusion blocks do that, and would need
`extra_in_channels` for it).

`Cldm` has the baselines' interface: `forward(x: (N, Cin, L)) -> (N, Cout, L)` samples
(left context 0) with the sampler, step count and seed set on the module
(`set_sampler`); windows of any length are cut into pieces of `sample_size` samples
overlapping by at least `overlap` and joined by a linear cross-fade (see `Cldm.forward`).

This module is the network alone: its configuration (`CldmConfig`, `CONFIGS`), its
modeling (`Cldm`: the autoencoders, the UNet, the diffusion objective
`diffusion_loss`) and its sampling (`set_sampler`, `reverse`, `forward`); `build`,
`describe` and `from_description` for `e2t.models`. Its training, stage by stage on
the regressors' trainer, is `e2t.learn.cldm_stages`.
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import nn

from e2t.models.autoencoder import Autoencoder1d, AutoencoderConfig


@dataclasses.dataclass(frozen=True)
class CldmConfig:
    sample_size: int = 4000  # signal samples per piece the diffusion model sees
    overlap: int = 1000  # least overlap of consecutive pieces of a longer window
    unet_channels: tuple[int, ...] = (32, 64, 128, 256)
    layers_per_block: int = 1
    timesteps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02
    beta_schedule: str = "linear"
    prediction: str = "v_prediction"  # what the UNet predicts: "v_prediction" (chosen by validation, docs/notes/cldm-sampler.md), "epsilon" (the noise) or "sample"
    clip: float | None = 4.0  # the clean latent estimate clipped to [-clip, clip] at every sampling step (latents have unit variance); None: no clipping
    full_up: bool = True  # as many up blocks as down blocks (the finest skip used); False: one fewer (checkpoints of before)
    renoise_pad: bool = True  # the latent's padded positions (500 -> 504) set to noised zeros, as in training, after every sampling step
    sampler: str = "ddim"  # "ddim" (steps) or "ddpm" (the full chain)
    steps: int = 50
    seed: int = 0
    samples: int = 4  # samples averaged per prediction (RMSE, MAE and angles reward the conditional mean; chosen by validation)
    input_ae: AutoencoderConfig = dataclasses.field(default_factory=AutoencoderConfig)
    output_ae: AutoencoderConfig = dataclasses.field(default_factory=AutoencoderConfig)

    @classmethod
    def paper(cls) -> CldmConfig:
        return cls()

    @classmethod
    def small(cls) -> CldmConfig:
        """A tiny CLDM for tests and CPU trials: pieces of 64 samples, 4 latent channels,
        DDIM 10 steps."""
        return cls(sample_size=64, overlap=16, unet_channels=(16, 32), steps=10,
                   input_ae=AutoencoderConfig.small(), output_ae=AutoencoderConfig.small())  # fmt: skip

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["unet_channels"] = list(self.unet_channels)
        d["input_ae"], d["output_ae"] = self.input_ae.to_dict(), self.output_ae.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CldmConfig:
        d = dict(d)
        # descriptions written before these settings existed: the UNet of then (one up
        # block fewer), its sampler (no clipping, the padding left free, one sample)
        for k, old in (("full_up", False), ("clip", None), ("renoise_pad", False), ("samples", 1)):
            d.setdefault(k, old)
        d["unet_channels"] = tuple(d["unet_channels"])
        d["input_ae"], d["output_ae"] = AutoencoderConfig.from_dict(d["input_ae"]), AutoencoderConfig.from_dict(d["output_ae"])
        return cls(**d)


CONFIGS = {"cldm": CldmConfig.paper, "cldm-small": CldmConfig.small}
NETWORKS = {
    "cldm": "the paper's conditional latent diffusion model (autoencoders [32, 64, 64, 64], UNet [32, 64, 128, 256]; v-prediction, DDIM 50 steps, mean of 4 samples)",
    "cldm-small": "the CLDM design at test size (pieces of 64 samples, 4 latent channels; DDIM 10 steps, mean of 4 samples)",
}


def _ddpm(cfg: CldmConfig):
    from diffusers import DDPMScheduler

    # clip_sample off: latents are not images in [-1, 1]
    return DDPMScheduler(num_train_timesteps=cfg.timesteps, beta_start=cfg.beta_start, beta_end=cfg.beta_end,
                         beta_schedule=cfg.beta_schedule, clip_sample=False, prediction_type=cfg.prediction)  # fmt: skip


def piece_starts(length: int, size: int, overlap: int) -> list[int]:
    """First samples of the pieces of `size` covering `length` samples: one piece if
    it fits, else the fewest pieces overlapping by at least `overlap`, evenly spaced,
    the first at 0 and the last ending at `length`."""
    if length <= size:
        return [0]
    k = math.ceil((length - overlap) / (size - overlap))
    return [round(i * (length - size) / (k - 1)) for i in range(k)]


def piece_weights(starts: list[int], size: int) -> torch.Tensor:
    """(K, size) cross-fade weights: each piece's weight rises linearly from ~0 to 1
    across its overlap with the previous piece and falls to ~0 across its overlap
    with the next; 1 elsewhere."""
    j = torch.arange(size, dtype=torch.float64) + 0.5
    w = torch.ones(len(starts), size, dtype=torch.float64)
    for k, s in enumerate(starts):
        if k > 0:
            w[k] = torch.minimum(w[k], j / (starts[k - 1] + size - s))
        if k < len(starts) - 1:
            w[k] = torch.minimum(w[k], (size - j) / (s + size - starts[k + 1]))
    return w


class Cldm(nn.Module):
    """The conditional latent diffusion model of one task: `input_ae`, `output_ae`
    (`Autoencoder1d`) and the UNet. `forward` samples (see `set_sampler`)."""

    def __init__(self, in_channels: int, out_channels: int, cfg: CldmConfig | None = None, bounded: bool = False):
        super().__init__()
        from diffusers import UNet1DModel

        cfg = cfg or CldmConfig()
        if cfg.input_ae.factor != cfg.output_ae.factor:
            raise ValueError(f"the two autoencoders must shorten the signal alike (factors {cfg.input_ae.factor}, {cfg.output_ae.factor})")
        if cfg.sample_size % cfg.output_ae.factor or not 0 <= cfg.overlap <= cfg.sample_size // 2:
            raise ValueError(f"sample_size must be a multiple of {cfg.output_ae.factor} and overlap at most half of it")
        if cfg.prediction not in ("epsilon", "v_prediction", "sample"):
            raise ValueError(f"prediction must be 'epsilon', 'v_prediction' or 'sample', got {cfg.prediction!r}")
        if cfg.clip is not None and not cfg.clip > 0:
            raise ValueError(f"clip must be positive or None, got {cfg.clip!r}")
        self.cfg = cfg
        self.in_channels, self.out_channels, self.bounded = in_channels, out_channels, bool(bounded)
        self.left_context = 0
        self.input_ae = Autoencoder1d(in_channels, cfg.input_ae)
        self.output_ae = Autoencoder1d(out_channels, cfg.output_ae)
        n = len(cfg.unet_channels)
        self.unet = UNet1DModel(
            sample_size=cfg.sample_size, in_channels=cfg.output_ae.latent, out_channels=cfg.output_ae.latent,
            extra_in_channels=cfg.input_ae.latent, block_out_channels=tuple(cfg.unet_channels),
            down_block_types=("DownResnetBlock1D",) * n, up_block_types=("UpResnetBlock1D",) * (n if cfg.full_up else n - 1),
            mid_block_type="MidResTemporalBlock1D", out_block_type="OutConv1DBlock", act_fn="mish",
            time_embedding_type="positional", use_timestep_embedding=True, flip_sin_to_cos=False, freq_shift=1.0,
            layers_per_block=cfg.layers_per_block, norm_num_groups=8,
        )  # fmt: skip
        self.unet_factor = 2 ** (n - 1)
        self.scheduler = _ddpm(cfg)
        self.set_sampler(cfg.sampler, cfg.steps, cfg.seed, cfg.samples)
        self.piece_batch = max(8, 128_000 // cfg.sample_size)  # pieces denoised at once (32 of 4,000 samples), times `samples`

    # -- settings

    def set_sampler(self, sampler: str = "ddim", steps: int | None = None, seed: int | None = None, samples: int | None = None) -> Cldm:
        """`"ddpm"`: the full chain of `timesteps` steps; `"ddim"`: DDIM (eta 0) with
        `steps` steps. `seed`: the noise's, so a seed gives the same prediction.
        `samples`: how many samples are averaged into a prediction (1: one sample)."""
        if sampler not in ("ddim", "ddpm"):
            raise ValueError(f"sampler must be 'ddim' or 'ddpm', got {sampler!r}")
        steps = int(steps if steps is not None else getattr(self, "steps", self.cfg.steps))
        if sampler == "ddim" and not 1 <= steps <= self.cfg.timesteps:
            raise ValueError(f"DDIM steps must be in 1..{self.cfg.timesteps}, got {steps}")
        samples = int(samples if samples is not None else getattr(self, "samples", self.cfg.samples))
        if samples < 1:
            raise ValueError(f"samples must be at least 1, got {samples}")
        self.sampler, self.steps, self.samples = sampler, steps, samples
        self.seed = int(seed if seed is not None else getattr(self, "seed", self.cfg.seed))
        return self

    def describe(self) -> dict:
        cfg = dataclasses.replace(self.cfg, sampler=self.sampler, steps=self.steps, seed=self.seed, samples=self.samples)
        return {"family": "cldm", "config": cfg.to_dict(), "in_channels": self.in_channels, "out_channels": self.out_channels, "bounded": self.bounded}

    # -- the latent diffusion

    def _pad(self, z):
        extra = (-z.shape[-1]) % self.unet_factor
        return F.pad(z, (0, extra)) if extra else z

    def diffusion_loss(self, x, y, mask=None, generator: torch.Generator | None = None):
        """The DDPM objective on a batch of pieces: the mean squared error of the UNet's
        prediction (of the noise, v or the clean latent: `prediction`) over the latent
        positions that cover valid target samples. `generator` (a CPU one): the
        timesteps and noise drawn from it (a fixed validation draw)."""
        with torch.no_grad():
            c = self._pad(self.input_ae.encode(x))
            z0 = self.output_ae.encode(y, mask)
        lz = z0.shape[-1]
        m = None
        if mask is not None:
            f = self.output_ae.factor
            m = F.max_pool1d(mask[:, None, :].float(), f, f)  # a latent position counts if any of its samples does
        return self.latent_loss(c, self._pad(z0), lz, m, generator)

    def latent_loss(self, c, z0, length: int, mask=None, generator: torch.Generator | None = None):
        """The objective in latent space: padded conditioning `c` and clean latent `z0`
        (zeros past `length`), the error counted on positions before `length` where
        `mask` (N, 1, length) is set."""
        if generator is None:
            noise = torch.randn_like(z0)
            t = torch.randint(0, self.cfg.timesteps, (z0.shape[0],), device=z0.device)
        else:
            noise = torch.randn(z0.shape, generator=generator, dtype=z0.dtype).to(z0.device)
            t = torch.randint(0, self.cfg.timesteps, (z0.shape[0],), generator=generator).to(z0.device)
        zt = self.scheduler.add_noise(z0, noise, t)
        pred = self.unet(torch.cat([zt, c], dim=1), t).sample
        if self.cfg.prediction == "epsilon":
            target = noise
        elif self.cfg.prediction == "sample":
            target = z0
        else:
            target = self.scheduler.get_velocity(z0, noise, t)
        d2 = ((pred - target) ** 2)[..., :length]
        if mask is None:
            return d2.mean()
        m = mask.to(d2.dtype)
        return (d2 * m).sum() / (m.sum() * d2.shape[1]).clamp(min=1)

    def _scheduler(self):
        """The sampler's scheduler: the training one's schedule and prediction type,
        with the clean estimate clipped to [-clip, clip] (`clip`)."""
        from diffusers import DDIMScheduler, DDPMScheduler

        clip = {"clip_sample": self.cfg.clip is not None, "clip_sample_range": float(self.cfg.clip or 1.0)}
        if self.sampler == "ddpm":
            s = DDPMScheduler.from_config(self.scheduler.config, **clip)
            s.set_timesteps(self.cfg.timesteps)
            return s
        s = DDIMScheduler.from_config(self.scheduler.config, **clip)
        s.set_timesteps(self.steps)
        return s

    @torch.no_grad()
    def reverse(self, c, length: int, generator: torch.Generator | None = None):
        """The reverse chain: latent samples (B, latent, `length`) given the padded
        conditioning latent `c` (B, input latent, padded length). With `renoise_pad`,
        the positions past `length` (the padding, zeros in training, where they are
        noised like the rest) are set after every step to what training shows the
        UNet there: the starting noise scaled to the next step's noise level."""
        z = torch.randn((c.shape[0], self.cfg.output_ae.latent, c.shape[-1]), generator=generator, device=c.device, dtype=c.dtype)
        sched = self._scheduler()
        z = z * sched.init_noise_sigma
        pad = z[..., length:].clone()
        ts = [int(t) for t in sched.timesteps]
        for i, t in enumerate(ts):
            tt = torch.full((z.shape[0],), t, device=z.device, dtype=torch.long)
            pred = self.unet(torch.cat([z, c], dim=1), tt).sample
            z = sched.step(pred, t, z, generator=generator).prev_sample
            if self.cfg.renoise_pad and pad.shape[-1]:
                a = float(sched.alphas_cumprod[ts[i + 1]]) if i + 1 < len(ts) else 1.0
                z = torch.cat([z[..., :length], pad * math.sqrt(1.0 - a)], dim=-1)
        return z[..., :length]

    @torch.no_grad()
    def sample_pieces(self, x, generator: torch.Generator | None = None):
        """Predictions for inputs of exactly `sample_size` samples: (B, Cin, P) ->
        (B, Cout, P), each the mean of `samples` samples (each clamped to [0, 1] for
        controls)."""
        c = self.input_ae.encode(x)
        lz = c.shape[-1]
        c = self._pad(c)
        k = self.samples
        z = self.reverse(c.repeat_interleave(k, dim=0), lz, generator)
        y = self.output_ae.decode(z)
        if self.bounded:
            y = y.clamp(0.0, 1.0)
        return y.reshape(x.shape[0], k, *y.shape[1:]).mean(dim=1) if k > 1 else y

    @torch.no_grad()
    def forward(self, x):
        """Samples (N, Cout, L) for inputs (N, Cin, L) of any length L.

        A window of at most `sample_size` samples is padded on the right (its last
        sample repeated) and the output cropped. A longer one is cut into the fewest
        pieces of `sample_size` that overlap by at least `overlap`, evenly spaced
        (`piece_starts`); every output sample is the weighted mean of the pieces
        covering it, each piece's weight rising linearly across its overlap with the
        previous piece and falling across its overlap with the next
        (`piece_weights`), so the joined output is continuous: no seams. The noise
        comes from a generator seeded with `seed` for each call."""
        if x.ndim != 3 or x.shape[1] != self.in_channels:
            raise ValueError(f"the CLDM takes (N, {self.in_channels}, L) inputs, got {tuple(x.shape)}")
        n, _, length = x.shape
        p = self.cfg.sample_size
        if length < p:
            x = F.pad(x, (0, p - length), mode="replicate")
        starts = piece_starts(length, p, self.cfg.overlap)
        pieces = torch.stack([x[..., s : s + p] for s in starts], dim=1).reshape(n * len(starts), self.in_channels, p)
        gen = torch.Generator(device=x.device).manual_seed(self.seed)
        pb = max(1, self.piece_batch // self.samples)
        out = torch.cat([self.sample_pieces(pieces[i : i + pb], gen) for i in range(0, len(pieces), pb)])
        out = out.reshape(n, len(starts), self.out_channels, p)
        if len(starts) == 1:
            return out[:, 0, :, :length]
        w = piece_weights(starts, p).to(out)
        acc = torch.zeros((n, self.out_channels, length), dtype=out.dtype, device=out.device)
        wsum = torch.zeros(length, dtype=out.dtype, device=out.device)
        for k, s in enumerate(starts):
            acc[..., s : s + p] += out[:, k] * w[k]
            wsum[s : s + p] += w[k]
        return acc / wsum


def build(name: str, task) -> Cldm:
    """A CLDM for `task` (an `e2t.learn.tasks.Task`): "cldm" (the paper's) or "cldm-small"."""
    if name not in CONFIGS:
        raise ValueError(f"unknown CLDM {name!r}; CLDMs: {', '.join(CONFIGS)}")
    return Cldm(task.in_channels, task.out_channels, CONFIGS[name](), bounded=task.bounded)


def describe(model: Cldm) -> dict:
    return model.describe()


def from_description(d: dict) -> Cldm:
    if d.get("family") != "cldm":
        raise ValueError(f"not a CLDM description (family {d.get('family')!r})")
    cfg = CldmConfig.from_dict(d["config"])
    return Cldm(d["in_channels"], d["out_channels"], cfg, bounded=d["bounded"])


__all__ = ["CONFIGS", "NETWORKS", "Cldm", "CldmConfig", "build", "describe", "from_description", "piece_starts", "piece_weights"]
