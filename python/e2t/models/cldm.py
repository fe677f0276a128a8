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
    prediction: str = "epsilon"  # what the UNet predicts: "epsilon" (the noise), "v_prediction" or "sample"
    sampler: str = "ddim"  # "ddim" (steps) or "ddpm" (the full chain)
    steps: int = 50
    seed: int = 0
    input_ae: AutoencoderConfig = dataclasses.field(default_factory=AutoencoderConfig)
    output_ae: AutoencoderConfig = dataclasses.field(default_factory=AutoencoderConfig)

    @classmethod
    def paper(cls) -> CldmConfig:
        return cls()

    @classmethod
    def small(cls) -> CldmConfig:
        """A tiny CLDM for tests and CPU trials: pieces of 64 samples, 4 latent channels,
        and the UNet predicting v (Salimans and Ho 2022), which a few hundred training
        steps learn well enough to sample from (the noise-predicting paper setting does
        not: its DDIM samples drift, docs/cldm.md)."""
        return cls(sample_size=64, overlap=16, unet_channels=(16, 32), steps=10, prediction="v_prediction",
                   input_ae=AutoencoderConfig.small(), output_ae=AutoencoderConfig.small())  # fmt: skip

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["unet_channels"] = list(self.unet_channels)
        d["input_ae"], d["output_ae"] = self.input_ae.to_dict(), self.output_ae.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CldmConfig:
        d = dict(d)
        d["unet_channels"] = tuple(d["unet_channels"])
        d["input_ae"], d["output_ae"] = AutoencoderConfig.from_dict(d["input_ae"]), AutoencoderConfig.from_dict(d["output_ae"])
        return cls(**d)


CONFIGS = {"cldm": CldmConfig.paper, "cldm-small": CldmConfig.small}
NETWORKS = {
    "cldm": "the paper's conditional latent diffusion model (autoencoders [32, 64, 64, 64], UNet [32, 64, 128, 256]; DDIM 50 steps by default)",
    "cldm-small": "the CLDM design at test size (pieces of 64 samples, 4 latent channels)",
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
        self.cfg = cfg
        self.in_channels, self.out_channels, self.bounded = in_channels, out_channels, bool(bounded)
        self.left_context = 0
        self.input_ae = Autoencoder1d(in_channels, cfg.input_ae)
        self.output_ae = Autoencoder1d(out_channels, cfg.output_ae)
        n = len(cfg.unet_channels)
        self.unet = UNet1DModel(
            sample_size=cfg.sample_size, in_channels=cfg.output_ae.latent, out_channels=cfg.output_ae.latent,
            extra_in_channels=cfg.input_ae.latent, block_out_channels=tuple(cfg.unet_channels),
            down_block_types=("DownResnetBlock1D",) * n, up_block_types=("UpResnetBlock1D",) * (n - 1),
            mid_block_type="MidResTemporalBlock1D", out_block_type="OutConv1DBlock", act_fn="mish",
            time_embedding_type="positional", use_timestep_embedding=True, flip_sin_to_cos=False, freq_shift=1.0,
            layers_per_block=cfg.layers_per_block, norm_num_groups=8,
        )  # fmt: skip
        self.unet_factor = 2 ** (n - 1)
        self.scheduler = _ddpm(cfg)
        self.set_sampler(cfg.sampler, cfg.steps, cfg.seed)
        self.piece_batch = max(8, 128_000 // cfg.sample_size)  # pieces denoised at once (32 of 4,000 samples)

    # -- settings

    def set_sampler(self, sampler: str = "ddim", steps: int | None = None, seed: int | None = None) -> Cldm:
        """`"ddpm"`: the full chain of `timesteps` steps; `"ddim"`: DDIM (eta 0) with
        `steps` steps. `seed`: the noise's, so a seed gives the same sample."""
        if sampler not in ("ddim", "ddpm"):
            raise ValueError(f"sampler must be 'ddim' or 'ddpm', got {sampler!r}")
        self.sampler = sampler
        self.steps = int(steps if steps is not None else getattr(self, "steps", self.cfg.steps))
        if sampler == "ddim" and not 1 <= self.steps <= self.cfg.timesteps:
            raise ValueError(f"DDIM steps must be in 1..{self.cfg.timesteps}, got {self.steps}")
        self.seed = int(seed if seed is not None else getattr(self, "seed", self.cfg.seed))
        return self

    def describe(self) -> dict:
        cfg = dataclasses.replace(self.cfg, sampler=self.sampler, steps=self.steps, seed=self.seed)
        return {"family": "cldm", "config": cfg.to_dict(), "in_channels": self.in_channels, "out_channels": self.out_channels, "bounded": self.bounded}

    # -- the latent diffusion

    def _pad(self, z):
        extra = (-z.shape[-1]) % self.unet_factor
        return F.pad(z, (0, extra)) if extra else z

    def diffusion_loss(self, x, y, mask=None):
        """The DDPM objective on a batch of pieces: the mean squared error of the UNet's
        prediction (of the noise, v or the clean latent: `prediction`) over the latent
        positions that cover valid target samples."""
        with torch.no_grad():
            c = self._pad(self.input_ae.encode(x))
            z0 = self.output_ae.encode(y, mask)
        lz = z0.shape[-1]
        z0 = self._pad(z0)
        noise = torch.randn_like(z0)
        t = torch.randint(0, self.cfg.timesteps, (z0.shape[0],), device=z0.device)
        zt = self.scheduler.add_noise(z0, noise, t)
        pred = self.unet(torch.cat([zt, c], dim=1), t).sample
        if self.cfg.prediction == "epsilon":
            target = noise
        elif self.cfg.prediction == "sample":
            target = z0
        else:
            target = self.scheduler.get_velocity(z0, noise, t)
        d2 = ((pred - target) ** 2)[..., :lz]
        if mask is None:
            return d2.mean()
        f = self.output_ae.factor
        m = F.max_pool1d(mask[:, None, :].to(d2.dtype), f, f)  # a latent position counts if any of its samples does
        return (d2 * m).sum() / (m.sum() * d2.shape[1]).clamp(min=1)

    def _scheduler(self):
        if self.sampler == "ddpm":
            s = self.scheduler
            s.set_timesteps(self.cfg.timesteps)
            return s
        from diffusers import DDIMScheduler

        s = DDIMScheduler.from_config(self.scheduler.config)
        s.set_timesteps(self.steps)
        return s

    @torch.no_grad()
    def sample_pieces(self, x, generator: torch.Generator | None = None):
        """Samples for inputs of exactly `sample_size` samples: (B, Cin, P) -> (B, Cout, P)."""
        c = self.input_ae.encode(x)
        lz = c.shape[-1]
        c = self._pad(c)
        z = torch.randn((c.shape[0], self.cfg.output_ae.latent, c.shape[-1]), generator=generator, device=c.device, dtype=c.dtype)
        sched = self._scheduler()
        z = z * sched.init_noise_sigma
        for t in sched.timesteps:
            tt = torch.full((z.shape[0],), int(t), device=z.device, dtype=torch.long)
            eps = self.unet(torch.cat([z, c], dim=1), tt).sample
            z = sched.step(eps, t, z, generator=generator).prev_sample
        y = self.output_ae.decode(z[..., :lz])
        return y.clamp(0.0, 1.0) if self.bounded else y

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
        out = torch.cat([self.sample_pieces(pieces[i : i + self.piece_batch], gen) for i in range(0, len(pieces), self.piece_batch)])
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
    """A CLDM for `task` (an `e2t.tasks.Task`): "cldm" (the paper's) or "cldm-small"."""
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


def _optim(params, lr: float, patience: int):
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5, patience=patience)
    return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "monitor": "train_loss", "interval": "epoch"}}


def _stage_modules():
    pl = _lightning()

    class AutoencoderStage(pl.LightningModule):
        """Stage 1: an autoencoder of field `key` (mask `mask_key`), reconstruction + KL."""

        def __init__(self, ae: Autoencoder1d, key: str, mask_key: str | None, lr: float = 1e-4, patience: int = 10):
            super().__init__()
            self.ae, self.key, self.mask_key, self.lr, self.patience = ae, key, mask_key, lr, patience
            self.losses: list[float] = []

        def training_step(self, batch, _):
            x = batch[self.key]
            total, rec, kl = self.ae.loss(x, batch[self.mask_key] if self.mask_key else None)
            self.log("train_loss", total, on_step=False, on_epoch=True, batch_size=x.shape[0])
            self.losses.append(float(rec.detach()))
            return total

        def configure_optimizers(self):
            return _optim(self.ae.parameters(), self.lr, self.patience)

    class DiffusionStage(pl.LightningModule):
        """Stage 2: the UNet of `model` (both autoencoders frozen), the DDPM objective."""

        def __init__(self, model: Cldm, input_key: str, target_key: str, mask_key: str | None, lr: float = 1e-4, patience: int = 10):
            super().__init__()
            self.model, self.keys, self.lr, self.patience = model, (input_key, target_key, mask_key), lr, patience
            for p in list(model.input_ae.parameters()) + list(model.output_ae.parameters()):
                p.requires_grad_(False)
            self.losses: list[float] = []

        def training_step(self, batch, _):
            ik, tk, mk = self.keys
            loss = self.model.diffusion_loss(batch[ik], batch[tk], batch[mk] if mk else None)
            self.log("train_loss", loss, on_step=False, on_epoch=True, batch_size=batch[ik].shape[0])
            self.losses.append(float(loss.detach()))
            return loss

        def configure_optimizers(self):
            return _optim(self.model.unet.parameters(), self.lr, self.patience)

    return AutoencoderStage, DiffusionStage


def _trainer(progress: bool, steps: int | None, **kw):
    pl = _lightning()
    opts = dict(accelerator="auto", devices=1, logger=False, enable_checkpointing=False, enable_model_summary=False,
                enable_progress_bar=progress, gradient_clip_val=1.0, max_epochs=-1 if steps is not None else 10)  # fmt: skip
    if steps is not None:
        opts["max_steps"] = steps
    opts.update(kw)
    return pl.Trainer(**opts)


def _fit(module, loader, progress, steps, trainer_kwargs):
    import logging

    lg = logging.getLogger("lightning.pytorch")
    level = lg.level
    if not progress:  # quiet: no "GPU available" and tips either
        lg.setLevel(logging.WARNING)
    with warnings.catch_warnings():
        # the frozen autoencoders stay in eval mode while the UNet trains
        warnings.filterwarnings("ignore", message=".*(num_workers|does not have many workers|in eval mode at the start of training|LeafSpec).*")
        try:
            _trainer(progress, steps, **trainer_kwargs).fit(module, loader)
        finally:
            lg.setLevel(level)


def _first(loader, n: int = 32):
    out = []
    for i, b in enumerate(loader):
        if i >= n:
            break
        out.append(b)
    return out


def train_autoencoder(ae: Autoencoder1d, loader, key: str, mask_key: str | None = None, *, lr: float = 1e-4,
                      steps: int | None = None, progress: bool = True, stat_batches: int = 32, **trainer_kwargs) -> list[float]:  # fmt: skip
    """Stage 1 for one signal: normalisation statistics from the first `stat_batches`
    batches of `loader` (dicts of tensors), Lightning training, then the latent scale.
    Returns every step's reconstruction loss."""
    AutoencoderStage, _ = _stage_modules()
    first = _first(loader, stat_batches)
    ae.fit_statistics(first, mask_key, key)
    stage = AutoencoderStage(ae, key, mask_key, lr=lr)
    _fit(stage, loader, progress, steps, trainer_kwargs)
    ae.eval()
    ae.fit_latent_scale(first, mask_key, key)
    return stage.losses


def train_diffusion(model: Cldm, loader, input_key: str, target_key: str, mask_key: str | None = None, *, lr: float = 1e-4,
                    steps: int | None = None, progress: bool = True, **trainer_kwargs) -> list[float]:  # fmt: skip
    """Stage 2: the UNet on `loader`'s pieces (windows of `sample_size` samples), both
    autoencoders frozen. Returns every step's loss."""
    _, DiffusionStage = _stage_modules()
    stage = DiffusionStage(model, input_key, target_key, mask_key, lr=lr)
    _fit(stage, loader, progress, steps, trainer_kwargs)
    model.eval()
    return stage.losses


STAGE_FORMAT = "e2t-cldm-stage/1"


def _save_stage(path: Path, what: dict, module: nn.Module) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"format": STAGE_FORMAT, **what, "state": module.state_dict()}, tmp)
    tmp.replace(path)  # a killed run leaves no half-written stage


def _load_stage(path: Path, what: dict, module: nn.Module) -> bool:
    """Load a finished stage into `module` if `path` holds one of the same description."""
    if not path.exists():
        return False
    from e2t.errors import TrainError

    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same error
        raise TrainError(f"{path}: not a readable CLDM stage checkpoint ({e}); delete it to train the stage again") from None
    if not isinstance(ck, dict) or ck.get("format") != STAGE_FORMAT or {k: ck.get(k) for k in what} != what:
        raise TrainError(f"{path}: a stage checkpoint of another configuration ({ {k: ck.get(k) for k in what} if isinstance(ck, dict) else ck!r}); use another out_dir or delete it")
    module.load_state_dict(ck["state"])
    return True


def fit_loaders(model: Cldm, task, loader, out_dir=None, *, network: str = "cldm", lr: float = 1e-4, ae_steps: int | dict | None = None,
                diffusion_steps: int | None = None, progress: bool = True, log=None, **trainer_kwargs) -> dict:  # fmt: skip
    """The stages in order on `loader` (dict batches of the task's fields, windows of
    `sample_size` samples): the input's and the output's autoencoders, then the
    diffusion model. With `out_dir`, each finished stage is saved there
    (``ae-<field>-<network>.pt``, ``<network>-<task>.pt``) and reused by a later run
    (an autoencoder is shared by the tasks of its signal). `ae_steps`: a cap on each
    autoencoder's steps, or a dict of caps by field. Returns the stages' losses."""
    say = log or (lambda m: print(m, file=sys.stderr))
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    losses: dict[str, list[float]] = {}
    for field, ae in ((task.input, model.input_ae), (task.target, model.output_ae)):
        what = {"stage": "autoencoder", "field": field, "channels": ae.channels, "config": ae.cfg.to_dict()}
        path = out / f"ae-{field}-{network}.pt" if out is not None else None
        if path is not None and _load_stage(path, what, ae):
            say(f"cldm: autoencoder of {field}: reusing {path}")
            continue
        say(f"cldm: training the autoencoder of {field}")
        steps = ae_steps.get(field) if isinstance(ae_steps, dict) else ae_steps
        losses[f"ae-{field}"] = train_autoencoder(ae, loader, field, MASK_OF.get(field), lr=lr, steps=steps, progress=progress, **trainer_kwargs)
        if path is not None:
            _save_stage(path, what, ae)
    what = {"stage": "diffusion", "task": task.name, "in_channels": model.in_channels, "out_channels": model.out_channels, "config": model.cfg.to_dict()}
    path = out / f"{network}-{task.name}.pt" if out is not None else None
    if path is not None and _load_stage(path, what, model):
        say(f"cldm: diffusion model of {task.name}: reusing {path}")
    else:
        say(f"cldm: training the diffusion model of {task.name}")
        losses["diffusion"] = train_diffusion(model, loader, task.input, task.target, task.mask, lr=lr, steps=diffusion_steps, progress=progress, **trainer_kwargs)
        if path is not None:
            _save_stage(path, what, model)
    model.eval()
    return losses


def fit_stages(store, task_name: str, out_dir, network: str = "cldm", *, split: str = "train", batch_size: int = 16,
               workers: int = 0, seed: int = 0, lr: float = 1e-4, ae_steps: int | None = None, diffusion_steps: int | None = None,
               progress: bool = True, **trainer_kwargs) -> Cldm:  # fmt: skip
    """Train a CLDM (`network`: "cldm" or "cldm-small") for `task_name` on `split` of
    `store`: jittered windows of `sample_size` samples through `WindowDataset`, the
    needed autoencoders, then the diffusion model, each stage saved in `out_dir` and
    reused when it is already there. `trainer_kwargs` go to Lightning's `Trainer`
    (`max_epochs`, `accelerator`, ...); `ae_steps` / `diffusion_steps` cap the stages.
    Returns the trained model."""
    from torch.utils.data import DataLoader

    from e2t.loader import WindowDataset
    from e2t.tasks import task
    from e2t.errors import TrainError

    t = task(task_name)
    torch.manual_seed(seed)
    try:
        model = build(network, t)
    except ValueError as e:
        raise TrainError(str(e)) from None
    fields = tuple(dict.fromkeys(f for f in (t.input, t.target, t.mask, MASK_OF.get(t.input), MASK_OF.get(t.target)) if f))
    try:
        ds = WindowDataset(store, split, window=model.cfg.sample_size, jitter=True, seed=seed, fields=fields)
    except ValueError as e:
        raise TrainError(str(e)) from None
    if len(ds) == 0:
        raise TrainError(f"{ds.url}: no windows of {model.cfg.sample_size} samples in split {split!r} (the CLDM's pieces)")
    loader = DataLoader(
        ds, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(seed), num_workers=workers,
        multiprocessing_context="spawn" if workers else None, drop_last=len(ds) > batch_size,
    )  # fmt: skip
    stage_losses = fit_loaders(model, t, loader, out_dir, network=network, lr=lr, ae_steps=ae_steps, diffusion_steps=diffusion_steps, progress=progress, **trainer_kwargs)
    model.stage_losses = stage_losses  # every step's loss of the stages trained in this run
    model.losses = stage_losses.get("diffusion", [])
    return model


__all__ = ["CONFIGS", "NETWORKS", "Cldm", "CldmConfig", "build", "describe", "fit_loaders", "fit_stages", "from_description",
           "piece_starts", "piece_weights", "train_autoencoder", "train_diffusion"]  # fmt: skip
