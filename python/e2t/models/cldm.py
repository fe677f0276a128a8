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
"""

from __future__ import annotations

import dataclasses
import math
import sys
import warnings
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from e2t.models.augment import rotate_electrodes
from e2t.models.autoencoder import Autoencoder1d, AutoencoderConfig

MASK_OF = {"emg": None, "joint_angles": "no_ik_failure", "ctrl": "tendon_valid", "act": "tendon_valid"}
"""The mask field of each signal's valid samples (None: all samples count)."""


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
    prediction: str = "v_prediction"  # what the UNet predicts: "v_prediction" (chosen by validation, docs/cldm.md), "epsilon" (the noise) or "sample"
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


# ---------------------------------------------------------------------------
# training: Lightning modules for the two stages


def _lightning():
    try:
        import lightning.pytorch as pl
    except ImportError:
        from e2t.errors import TrainError

        raise TrainError("training the CLDM needs Lightning and diffusers: pip install 'e2t[models]'") from None
    return pl


def reconstruction_sums(ae: Autoencoder1d, x, mask=None) -> dict:
    """Per channel, over the valid samples of a batch (in `mask`, finite), in the
    normalised units the autoencoder is trained in: the squared error of the
    reconstruction from the posterior mean (`sse`), and the sums for the signal's
    own variance (`n`, `s`, `s2`). `reconstruction_r2` of summed dicts is the R^2."""
    xn = ae.normalise(x, mask)
    rec = ae.decoder(ae.moments(xn)[0])
    valid = torch.isfinite(x)
    if mask is not None:
        valid &= mask[:, None, :].to(torch.bool)
    v = valid.to(torch.float64)
    xd, rd = xn.to(torch.float64), rec.to(torch.float64)
    return {"sse": (((rd - xd) ** 2) * v).sum(dim=(0, 2)), "n": v.sum(dim=(0, 2)), "s": (xd * v).sum(dim=(0, 2)), "s2": (xd**2 * v).sum(dim=(0, 2))}


def reconstruction_r2(sums: dict) -> float:
    """1 - the reconstruction's squared error / the signal's, over all channels
    (each normalised to the training windows' standard deviation)."""
    n = sums["n"].clamp(min=1)
    sst = (sums["s2"] - sums["s"] ** 2 / n).sum()
    return float(1.0 - sums["sse"].sum() / sst) if float(sst) > 0 else float("nan")


def _add(acc: dict, d: dict) -> None:
    for k, v in d.items():
        v = v.detach().to("cpu", torch.float64)
        acc[k] = acc[k] + v if k in acc else v


def _stage_modules():
    pl = _lightning()

    class _Stage(pl.LightningModule):
        """What both stages share, as the regressors' training has it: Adam with
        ReduceLROnPlateau (on the validation loss when there is validation), an
        exponential moving average of the trained weights (`ema` decay; the EMA weights
        are what is validated and kept), the best weights by validation loss,
        electrode rotation of EMG inputs (`rotate`: the batch keys rolled)."""

        def __init__(self, trained: nn.Module, *, lr: float, patience: int, ema: float | None, seed: int, rotate=()):
            super().__init__()
            self.trained = trained
            self.lr, self.patience, self.ema_decay, self.seed, self.rotate = lr, patience, ema, int(seed), tuple(rotate)
            self.ema = [p.detach().clone() for p in trained.parameters()] if ema else None
            self.monitor = "train_loss"
            self.losses: list[float] = []
            self.history: list[dict] = []  # per validation: epoch, val_loss and the stage's scores
            self.best: tuple[float, int, dict] | None = None
            self._acc: dict = {}

        def on_fit_start(self):
            if self.ema is not None:
                self.ema = [e.to(p.device) for e, p in zip(self.ema, self.trained.parameters())]

        def _augment(self, batch):
            if not self.rotate:
                return batch
            g = torch.Generator().manual_seed((self.seed * 1_000_003 + self.global_step) % (2**63 - 1))
            return {**batch, **{k: rotate_electrodes(batch[k], g) for k in self.rotate}}

        def on_train_batch_end(self, outputs, batch, batch_idx):
            if self.ema is None:
                return
            n = self.global_step
            d = min(float(self.ema_decay), (1.0 + n) / (10.0 + n))  # a short warm-up: early weights fade fast
            with torch.no_grad():
                for e, p in zip(self.ema, self.trained.parameters()):
                    e.lerp_(p.detach(), 1.0 - d)

        def _swap(self):
            with torch.no_grad():
                for e, p in zip(self.ema, self.trained.parameters()):
                    tmp = p.detach().clone()
                    p.copy_(e)
                    e.copy_(tmp)

        def on_validation_epoch_start(self):
            self._acc = {}
            if self.ema is not None:
                self._swap()  # validate the EMA weights

        def on_validation_epoch_end(self):
            try:
                if self._acc:
                    loss, scores = self._score(self._acc)
                    self.log("val_loss", loss, prog_bar=True)
                    self.history.append({"epoch": int(self.current_epoch), "step": int(self.global_step), "val_loss": loss, **scores})
                    if self.best is None or loss < self.best[0]:
                        self.best = (loss, int(self.current_epoch), {k: t.detach().cpu().clone() for k, t in self.trained.state_dict().items()})
            finally:
                if self.ema is not None:
                    self._swap()

        def finish(self) -> None:
            """The stage's result into the trained module: the best validated weights,
            else the EMA weights (no validation), else the last ones."""
            if self.best is not None:
                self.trained.load_state_dict(self.best[2])
            elif self.ema is not None:
                with torch.no_grad():
                    for e, p in zip(self.ema, self.trained.parameters()):
                        p.copy_(e.to(p.device))

        def configure_optimizers(self):
            opt = torch.optim.Adam([p for p in self.trained.parameters() if p.requires_grad], lr=self.lr)
            sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5, patience=self.patience)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "monitor": self.monitor, "interval": "epoch"}}

    class AutoencoderStage(_Stage):
        """Stage 1: an autoencoder of field `key` (mask `mask_key`), reconstruction + KL;
        validated on the reconstruction from the posterior mean (loss and R^2)."""

        def __init__(self, ae: Autoencoder1d, key: str, mask_key: str | None, lr: float = 1e-4, patience: int = 10, ema: float | None = 0.999,
                     seed: int = 0, rotate: bool = False):  # fmt: skip
            super().__init__(ae, lr=lr, patience=patience, ema=ema, seed=seed, rotate=(key,) if rotate else ())
            self.ae, self.key, self.mask_key = ae, key, mask_key

        def training_step(self, batch, _):
            batch = self._augment(batch)
            x = batch[self.key]
            total, rec, kl = self.ae.loss(x, batch[self.mask_key] if self.mask_key else None)
            self.log("train_loss", total, on_step=False, on_epoch=True, batch_size=x.shape[0])
            self.losses.append(float(rec.detach()))
            return total

        def validation_step(self, batch, _):
            _add(self._acc, reconstruction_sums(self.ae, batch[self.key], batch[self.mask_key] if self.mask_key else None))

        def _score(self, acc):
            loss = float(acc["sse"].sum() / (acc["n"].sum()).clamp(min=1))
            return loss, {"r2": reconstruction_r2(acc)}

    class DiffusionStage(_Stage):
        """Stage 2: the UNet of `model` (both autoencoders frozen), the DDPM objective;
        validated on the same objective with a fixed draw of timesteps and noise per
        validation batch (comparable from epoch to epoch)."""

        def __init__(self, model: Cldm, input_key: str, target_key: str, mask_key: str | None, lr: float = 1e-4, patience: int = 10,
                     ema: float | None = 0.999, seed: int = 0, rotate: bool = False):  # fmt: skip
            for p in list(model.input_ae.parameters()) + list(model.output_ae.parameters()):
                p.requires_grad_(False)
            super().__init__(model.unet, lr=lr, patience=patience, ema=ema, seed=seed, rotate=(input_key,) if rotate else ())
            self.model, self.keys = model, (input_key, target_key, mask_key)

        def training_step(self, batch, _):
            batch = self._augment(batch)
            ik, tk, mk = self.keys
            loss = self.model.diffusion_loss(batch[ik], batch[tk], batch[mk] if mk else None)
            self.log("train_loss", loss, on_step=False, on_epoch=True, batch_size=batch[ik].shape[0])
            self.losses.append(float(loss.detach()))
            return loss

        def validation_step(self, batch, batch_idx):
            ik, tk, mk = self.keys
            g = torch.Generator().manual_seed(self.seed * 100_003 + batch_idx)
            loss = self.model.diffusion_loss(batch[ik], batch[tk], batch[mk] if mk else None, generator=g)
            n = torch.tensor(float(batch[ik].shape[0]))
            _add(self._acc, {"sum": loss * n, "n": n})

        def _score(self, acc):
            return float(acc["sum"] / acc["n"].clamp(min=1)), {}

    return AutoencoderStage, DiffusionStage


def _trainer(progress: bool, steps: int | None, validate: bool, stop_patience: int, **kw):
    pl = _lightning()
    from lightning.pytorch.callbacks import EarlyStopping

    callbacks = [EarlyStopping(monitor="val_loss", mode="min", patience=stop_patience, check_on_train_epoch_end=False)] if validate else []
    opts = dict(accelerator="auto", devices=1, logger=False, enable_checkpointing=False, enable_model_summary=False,
                enable_progress_bar=progress, gradient_clip_val=1.0, max_epochs=-1 if steps is not None else 500,
                num_sanity_val_steps=0, use_distributed_sampler=False, limit_val_batches=None if validate else 0,
                callbacks=callbacks)  # fmt: skip
    if steps is not None:
        opts["max_steps"] = steps
    opts.update(kw)
    return pl.Trainer(**opts)


def _fit(module, loader, val_loader, progress, steps, stop_patience, trainer_kwargs):
    import logging

    lg = logging.getLogger("lightning.pytorch")
    level = lg.level
    if not progress:  # quiet: no "GPU available" and tips either
        lg.setLevel(logging.WARNING)
    if val_loader is not None:
        module.monitor = "val_loss"
    with warnings.catch_warnings():
        # the frozen autoencoders stay in eval mode while the UNet trains
        warnings.filterwarnings("ignore", message=".*(num_workers|does not have many workers|in eval mode at the start of training|LeafSpec|smaller than the logging interval).*")
        try:
            _trainer(progress, steps, val_loader is not None, stop_patience, **trainer_kwargs).fit(module, loader, val_loader)
        finally:
            lg.setLevel(level)
    module.finish()


def _first(loader, n: int = 32):
    out = []
    for i, b in enumerate(loader):
        if i >= n:
            break
        out.append(b)
    return out


def _report(module) -> dict:
    """What a stage's run says of itself: the best validation (epoch, loss, scores), and
    the epochs validated."""
    if module.best is None:
        return {"validated": False}
    best = next(h for h in module.history if h["val_loss"] == module.best[0])
    return {"validated": True, "best_epoch": module.best[1], "validations": len(module.history), **{k: v for k, v in best.items() if k not in ("epoch",)}}


def train_autoencoder(ae: Autoencoder1d, loader, key: str, mask_key: str | None = None, *, lr: float = 1e-4, steps: int | None = None,
                      progress: bool = True, stat_batches: int = 32, val_loader=None, patience: int = 10, stop_patience: int = 20,
                      ema: float | None = 0.999, seed: int = 0, rotate: bool = False, report: dict | None = None, **trainer_kwargs) -> list[float]:  # fmt: skip
    """Stage 1 for one signal: normalisation statistics from the first `stat_batches`
    batches of `loader` (dicts of tensors), Lightning training (validated on
    `val_loader` every epoch, early stopping after `stop_patience` epochs without a
    better validation loss, the best EMA weights kept), then the latent scale.
    Returns every step's reconstruction loss; `report` (a dict) receives the stage's
    validation figures (`r2`: the reconstruction R^2 of the best weights)."""
    AutoencoderStage, _ = _stage_modules()
    first = _first(loader, stat_batches)
    ae.fit_statistics(first, mask_key, key)
    stage = AutoencoderStage(ae, key, mask_key, lr=lr, patience=patience, ema=ema, seed=seed, rotate=rotate)
    _fit(stage, loader, val_loader, progress, steps, stop_patience, trainer_kwargs)
    ae.eval()
    ae.fit_latent_scale(first, mask_key, key)
    if report is not None:
        report.update(_report(stage), history=stage.history)
    return stage.losses


def train_diffusion(model: Cldm, loader, input_key: str, target_key: str, mask_key: str | None = None, *, lr: float = 1e-4,
                    steps: int | None = None, progress: bool = True, val_loader=None, patience: int = 10, stop_patience: int = 20,
                    ema: float | None = 0.999, seed: int = 0, rotate: bool = False, report: dict | None = None, **trainer_kwargs) -> list[float]:  # fmt: skip
    """Stage 2: the UNet on `loader`'s pieces (windows of `sample_size` samples), both
    autoencoders frozen, validated and kept as `train_autoencoder`. Returns every
    step's loss."""
    _, DiffusionStage = _stage_modules()
    stage = DiffusionStage(model, input_key, target_key, mask_key, lr=lr, patience=patience, ema=ema, seed=seed, rotate=rotate)
    _fit(stage, loader, val_loader, progress, steps, stop_patience, trainer_kwargs)
    model.eval()
    if report is not None:
        report.update(_report(stage), history=stage.history)
    return stage.losses


STAGE_FORMAT = "e2t-cldm-stage/1"


def _save_stage(path: Path, what: dict, module: nn.Module, report: dict | None = None) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"format": STAGE_FORMAT, **what, "report": _plain(report or {}), "state": module.state_dict()}, tmp)
    tmp.replace(path)  # a killed run leaves no half-written stage


def _plain(d):
    """A report with plain numbers only (a checkpoint loaded with weights_only)."""
    if isinstance(d, dict):
        return {str(k): _plain(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_plain(v) for v in d]
    return d if isinstance(d, (int, float, str, bool)) or d is None else float(d)


def _load_stage(path: Path, what: dict, module: nn.Module) -> dict | None:
    """Load a finished stage into `module` if `path` holds one of the same description;
    its report (or None: no such file)."""
    if not path.exists():
        return None
    from e2t.errors import TrainError

    from e2t.regular import open_regular

    try:
        with open_regular(path) as f:
            ck = torch.load(f, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same error
        raise TrainError(f"{path}: not a readable CLDM stage checkpoint ({e}); delete it to train the stage again") from None
    if not isinstance(ck, dict) or ck.get("format") != STAGE_FORMAT or {k: ck.get(k) for k in what} != what:
        raise TrainError(f"{path}: a stage checkpoint of another configuration ({ {k: ck.get(k) for k in what} if isinstance(ck, dict) else ck!r}); use another out_dir or delete it")
    module.load_state_dict(ck["state"])
    return ck.get("report") or {}


def stage_report(path) -> dict | None:
    """The report a finished stage's file holds (its validation figures: `step`,
    `val_loss`, an autoencoder's `r2`), or None when there is no such file."""
    path = Path(path)
    if not path.is_file():
        return None
    from e2t.regular import open_regular

    with open_regular(path) as f:
        ck = torch.load(f, map_location="cpu", weights_only=True)
    return dict(ck.get("report") or {}) if isinstance(ck, dict) and ck.get("format") == STAGE_FORMAT else None


def _describe_report(r: dict) -> str:
    if not r.get("validated"):
        return "no validation"
    out = f"best validation loss {r['val_loss']:.4g} (epoch {r['best_epoch']}, {r['validations']} validations)"
    if "r2" in r:
        out += f", reconstruction R^2 {r['r2']:.4f} on the validation windows"
    return out


def fit_loaders(model: Cldm, task, loader, out_dir=None, *, network: str = "cldm", lr: float = 1e-4, ae_steps: int | dict | None = None,
                diffusion_steps: int | None = None, progress: bool = True, log=None, val_loader=None, patience: int = 10,
                stop_patience: int = 20, ema: float | None = 0.999, seed: int = 0, rotation: bool = True, tag: str = "", **trainer_kwargs) -> dict:  # fmt: skip
    """The stages in order on `loader` (dict batches of the task's fields, windows of
    `sample_size` samples): the input's and the output's autoencoders, then the
    diffusion model, each validated on `val_loader` (when given) every epoch, stopped
    after `stop_patience` epochs without a better validation loss, its best EMA
    weights (`ema` decay; None: no EMA) kept. EMG inputs are rotated by -1, 0 or +1
    electrodes (`rotation`, 16-channel EMG). With `out_dir`, each finished stage is
    saved there (``ae-<field>-<network>.pt``, ``<network>-<task>.pt``) and reused by a
    later run (an autoencoder is shared by the tasks of its signal; `tag` is added to
    the diffusion stage's name, ``<network>-<task>-<tag>.pt``). `ae_steps`: a cap
    on each autoencoder's steps, or a dict of caps by field. Returns the stages'
    losses; `model.stage_report` holds each stage's validation figures (the
    autoencoders' reconstruction R^2), which the log also gives."""
    say = log or (lambda m: print(m, file=sys.stderr))
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    losses: dict[str, list[float]] = {}
    reports: dict[str, dict] = {}
    common = dict(progress=progress, val_loader=val_loader, patience=patience, stop_patience=stop_patience, ema=ema, seed=seed, **trainer_kwargs)
    for field, ae in ((task.input, model.input_ae), (task.target, model.output_ae)):
        what = {"stage": "autoencoder", "field": field, "channels": ae.channels, "config": ae.cfg.to_dict()}
        path = out / f"ae-{field}-{network}.pt" if out is not None else None
        got = _load_stage(path, what, ae) if path is not None else None
        if got is not None:
            reports[f"ae-{field}"] = got
            say(f"cldm: autoencoder of {field}: reusing {path} ({_describe_report(got)})")
            continue
        say(f"cldm: training the autoencoder of {field}")
        steps = ae_steps.get(field) if isinstance(ae_steps, dict) else ae_steps
        rep: dict = {}
        losses[f"ae-{field}"] = train_autoencoder(ae, loader, field, MASK_OF.get(field), lr=lr, steps=steps, rotate=rotation and field == "emg" and ae.channels == 16, report=rep, **common)
        reports[f"ae-{field}"] = rep
        say(f"cldm: autoencoder of {field}: {_describe_report(rep)}")
        if path is not None:
            _save_stage(path, what, ae, rep)
    what = {"stage": "diffusion", "task": task.name, "in_channels": model.in_channels, "out_channels": model.out_channels, "config": model.cfg.to_dict()}
    path = out / f"{network}-{task.name}{'-' + tag if tag else ''}.pt" if out is not None else None
    got = _load_stage(path, what, model) if path is not None else None
    if got is not None:
        reports["diffusion"] = got
        say(f"cldm: diffusion model of {task.name}: reusing {path} ({_describe_report(got)})")
    else:
        say(f"cldm: training the diffusion model of {task.name}")
        rep = {}
        rotate = rotation and task.input == "emg" and model.in_channels == 16
        losses["diffusion"] = train_diffusion(model, loader, task.input, task.target, task.mask, lr=lr, steps=diffusion_steps, rotate=rotate, report=rep, **common)
        reports["diffusion"] = rep
        say(f"cldm: diffusion model of {task.name}: {_describe_report(rep)}")
        if path is not None:
            _save_stage(path, what, model, rep)
    model.eval()
    model.stage_report = reports
    return losses


class EpochOrder(torch.utils.data.Sampler):
    """Window indices shuffled by (seed, epoch); `set_epoch` (Lightning calls it at
    every epoch) also gives a jittered dataset that epoch's window offsets. The
    DataLoader's workers are started per epoch (not persistent), so they copy the
    dataset with the epoch's offsets."""

    def __init__(self, ds, seed: int = 0, shuffle: bool = True):
        self.ds, self.seed, self.shuffle, self.epoch = ds, int(seed), bool(shuffle), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if getattr(self.ds, "jitter", False) and getattr(self.ds, "epoch", None) != self.epoch:
            self.ds.set_epoch(self.epoch)

    def __len__(self) -> int:
        return len(self.ds)

    def __iter__(self):
        import numpy as np

        n = len(self.ds)
        order = np.random.default_rng([self.seed, self.epoch]).permutation(n) if self.shuffle else np.arange(n)
        return iter(order.tolist())


def window_loader(ds, batch_size: int, *, seed: int = 0, shuffle: bool = True, workers: int = 0):
    """A DataLoader of `ds` in `EpochOrder`."""
    from torch.utils.data import DataLoader

    return DataLoader(ds, batch_size=batch_size, sampler=EpochOrder(ds, seed, shuffle), num_workers=workers,
                      multiprocessing_context="spawn" if workers else None, drop_last=shuffle and len(ds) > batch_size)  # fmt: skip


def fit_stages(store, task_name: str, out_dir, network: str = "cldm", *, split: str = "train", val_split: str | None = "val",
               val_windows: int | None = 512, batch_size: int = 16, workers: int = 0, seed: int = 0, lr: float = 1e-4,
               ae_steps: int | None = None, diffusion_steps: int | None = None, progress: bool = True, patience: int = 10,
               stop_patience: int = 20, ema: float | None = 0.999, rotation: bool = True, log=None, config: dict | None = None,
               **trainer_kwargs) -> Cldm:  # fmt: skip
    """Train a CLDM (`network`: "cldm" or "cldm-small") for `task_name` on `split` of
    `store`: jittered windows of `sample_size` samples through `WindowDataset` (new
    offsets every epoch), the needed autoencoders, then the diffusion model, each
    validated every epoch on `val_windows` windows of `val_split` (evenly spaced; None:
    all; `val_split` None: no validation), early-stopped and kept at its best EMA
    weights (`fit_loaders`), each stage saved in `out_dir` and reused when it is
    already there. `trainer_kwargs` go to Lightning's `Trainer` (`max_epochs`,
    `max_time`, `val_check_interval`, `accelerator`, ...); `ae_steps` /
    `diffusion_steps` cap the stages. `config`: settings of the network's
    `CldmConfig` replaced (e.g. ``{"prediction": "epsilon"}``; the diffusion stage's
    file then names them). Returns the trained model."""
    from e2t.errors import TrainError
    from e2t.loader import WindowDataset
    from e2t.learn.tasks import task

    say = log or (lambda m: print(m, file=sys.stderr))
    t = task(task_name)
    torch.manual_seed(seed)
    try:
        model = build(network, t)
        if config:
            model = Cldm(t.in_channels, t.out_channels, dataclasses.replace(model.cfg, **config), bounded=t.bounded)
    except (ValueError, TypeError) as e:
        raise TrainError(f"{network}: {e}") from None
    tag = "-".join(f"{k}={v}" for k, v in sorted((config or {}).items()))
    fields = tuple(dict.fromkeys(f for f in (t.input, t.target, t.mask, MASK_OF.get(t.input), MASK_OF.get(t.target)) if f))
    p = model.cfg.sample_size
    try:
        ds = WindowDataset(store, split, window=p, jitter=True, seed=seed, fields=fields, window_info=False)
    except ValueError as e:
        raise TrainError(str(e)) from None
    if len(ds) == 0:
        raise TrainError(f"{ds.url}: no windows of {p} samples in split {split!r} (the CLDM's pieces)")
    loader = window_loader(ds, batch_size, seed=seed, workers=workers)
    val_loader = None
    if val_split is not None:
        try:
            vds = WindowDataset(store, val_split, window=p, jitter=False, seed=seed, fields=fields, window_info=False)
        except ValueError as e:
            raise TrainError(f"validation: {e} (none: val_split=None)") from None
        if len(vds) == 0:
            raise TrainError(f"{vds.url}: no validation windows of {p} samples in split {val_split!r} (none: val_split=None)")
        if val_windows is not None and len(vds) > val_windows:
            import numpy as np

            vds = torch.utils.data.Subset(vds, np.linspace(0, len(vds) - 1, int(val_windows)).round().astype(int).tolist())
        val_loader = window_loader(vds, batch_size, shuffle=False, workers=workers)
        say(f"cldm: {len(ds)} training windows of {p} samples ({split}), {len(vds)} validation windows ({val_split})")
    stage_losses = fit_loaders(model, t, loader, out_dir, network=network, lr=lr, ae_steps=ae_steps, diffusion_steps=diffusion_steps, progress=progress,
                               log=say, val_loader=val_loader, patience=patience, stop_patience=stop_patience, ema=ema, seed=seed, rotation=rotation,
                               tag=tag, **trainer_kwargs)  # fmt: skip
    model.stage_losses = stage_losses  # every step's loss of the stages trained in this run
    model.losses = stage_losses.get("diffusion", [])
    return model


__all__ = ["CONFIGS", "NETWORKS", "Cldm", "CldmConfig", "EpochOrder", "build", "describe", "fit_loaders", "fit_stages", "from_description",
           "piece_starts", "piece_weights", "reconstruction_r2", "reconstruction_sums", "stage_report", "train_autoencoder",
           "train_diffusion", "window_loader"]  # fmt: skip
