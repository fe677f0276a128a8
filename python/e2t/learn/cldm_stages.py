"""Training the CLDM (`e2t.models.cldm`) in its stages, on the regressors' trainer.

Stages (paper, "Networks Training"): a KL-regularised autoencoder per signal (the
input's and the output's, `train_autoencoder`), then, both frozen, the UNet as a DDPM
(`train_diffusion`). Each stage is a LightningModule of its own (Adam with
ReduceLROnPlateau, an exponential moving average of the weights, the best validated
weights kept, electrode rotation of EMG inputs) trained by `e2t.learn.lightning.trainer`
(the regressors' Trainer: early stopping on ``val_loss``, gradient norm clipped to 1, no
files), quieted by `e2t.learn.lightning.quiet`, on windows in
`e2t.learn.data.EpochSampler`'s order (`window_loader`). `fit_loaders` runs the stages
on given loaders, saving each finished stage in a folder and reusing it there;
`fit_stages` makes the loaders of a store's windows and runs them.

What differs from the regressors' training, kept as the CLDM has always trained: the
stages seed torch once (`fit_stages`) and their rotation by (seed, step); their
training batches leave out a last short one (`window_loader`'s `drop_last`), their
loader workers start afresh every epoch, and they run at 32-bit precision unless told
otherwise (`STAGE_PRECISION`; `e2t.learn.fit.train_network` passes the regressors'
"auto").
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

from e2t.errors import TrainError
from e2t.learn import data
from e2t.learn.lightning import lightning_module, quiet, trainer
from e2t.models.augment import rotate_electrodes
from e2t.models.autoencoder import Autoencoder1d
from e2t.models.cldm import Cldm, build

MASK_OF = {"emg": None, "joint_angles": "no_ik_failure", "ctrl": "tendon_valid", "act": "tendon_valid"}
"""The mask field of each signal's valid samples (None: all samples count)."""

STAGE_PRECISION = "32-true"
"""The stages' precision when none is given (the regressors' default is "auto")."""


# ---------------------------------------------------------------------------
# the stages' validation figures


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


def add_sums(acc: dict, d: dict) -> None:
    """Add the tensors of `d` into `acc` (float64, on the CPU), key by key."""
    for k, v in d.items():
        v = v.detach().to("cpu", torch.float64)
        acc[k] = acc[k] + v if k in acc else v


# ---------------------------------------------------------------------------
# the stages as LightningModules


def stage_modules():
    """(AutoencoderStage, DiffusionStage), made when asked for (Lightning imported then)."""
    pl = lightning_module()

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
            add_sums(self._acc, reconstruction_sums(self.ae, batch[self.key], batch[self.mask_key] if self.mask_key else None))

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
            add_sums(self._acc, {"sum": loss * n, "n": n})

        def _score(self, acc):
            return float(acc["sum"] / acc["n"].clamp(min=1)), {}

    return AutoencoderStage, DiffusionStage


def _fit(module, loader, val_loader, progress, steps, stop_patience, trainer_kwargs):
    """Train a stage on `e2t.learn.lightning.trainer` (no files; the stage keeps its own
    best weights): at most `steps` steps (None: 500 epochs), early stopping after
    `stop_patience` epochs without a better validation loss, gradient norm clipped to
    1, one device and `STAGE_PRECISION` unless `trainer_kwargs` (Lightning's Trainer
    arguments) say otherwise; then the stage's result into its module."""
    kw = dict(trainer_kwargs)
    if val_loader is not None:
        module.monitor = "val_loss"
    common = {k: kw.pop(k) for k in ("accelerator", "devices", "strategy", "num_nodes") if k in kw}
    with quiet(progress):
        tr, _ = trainer(
            None, epochs=kw.pop("max_epochs", -1 if steps is not None else 500), max_steps=kw.pop("max_steps", steps), grad_clip=1.0,
            patience=stop_patience, validate=val_loader is not None, precision=kw.pop("precision", STAGE_PRECISION),
            progress=progress, keep_best=False, **{"devices": 1, **common}, **kw,
        )  # fmt: skip
        tr.fit(module, loader, val_loader)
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
    AutoencoderStage, _ = stage_modules()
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
    _, DiffusionStage = stage_modules()
    stage = DiffusionStage(model, input_key, target_key, mask_key, lr=lr, patience=patience, ema=ema, seed=seed, rotate=rotate)
    _fit(stage, loader, val_loader, progress, steps, stop_patience, trainer_kwargs)
    model.eval()
    if report is not None:
        report.update(_report(stage), history=stage.history)
    return stage.losses


# ---------------------------------------------------------------------------
# stage files


STAGE_FORMAT = "e2t-cldm-stage/1"


def save_stage(path: Path, what: dict, module: nn.Module, report: dict | None = None) -> None:
    """Write a finished stage to `path`: its description `what`, its `report` (plain
    numbers) and `module`'s weights (a temporary file renamed: whole or not at all)."""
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
            save_stage(path, what, ae, rep)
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
            save_stage(path, what, model, rep)
    model.eval()
    model.stage_report = reports
    return losses


def window_loader(ds, batch_size: int, *, seed: int = 0, shuffle: bool = True, workers: int = 0):
    """A DataLoader of `ds` in `e2t.learn.data.EpochSampler`'s order (shuffled by (seed,
    epoch) when `shuffle`; `set_epoch`, which Lightning calls every epoch, also gives a
    jittered dataset that epoch's window offsets), through `e2t.learn.data.loader`: a
    shuffled one leaves out a last short batch; workers start afresh every epoch."""
    return data.loader(ds, batch_size, data.EpochSampler(ds, shuffle=shuffle, seed=seed), workers, drop_last=shuffle and len(ds) > batch_size, persistent=False)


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
    from e2t.learn.tasks import task
    from e2t.loader import WindowDataset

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
    train_loader = window_loader(ds, batch_size, seed=seed, workers=workers)
    val_loader = None
    if val_split is not None:
        try:
            vds = WindowDataset(store, val_split, window=p, jitter=False, seed=seed, fields=fields, window_info=False)
        except ValueError as e:
            raise TrainError(f"validation: {e} (none: val_split=None)") from None
        if len(vds) == 0:
            raise TrainError(f"{vds.url}: no validation windows of {p} samples in split {val_split!r} (none: val_split=None)")
        if val_windows is not None and len(vds) > val_windows:
            vds = torch.utils.data.Subset(vds, np.linspace(0, len(vds) - 1, int(val_windows)).round().astype(int).tolist())
        val_loader = window_loader(vds, batch_size, shuffle=False, workers=workers)
        say(f"cldm: {len(ds)} training windows of {p} samples ({split}), {len(vds)} validation windows ({val_split})")
    stage_losses = fit_loaders(model, t, train_loader, out_dir, network=network, lr=lr, ae_steps=ae_steps, diffusion_steps=diffusion_steps, progress=progress,
                               log=say, val_loader=val_loader, patience=patience, stop_patience=stop_patience, ema=ema, seed=seed, rotation=rotation,
                               tag=tag, **trainer_kwargs)  # fmt: skip
    model.stage_losses = stage_losses  # every step's loss of the stages trained in this run
    model.losses = stage_losses.get("diffusion", [])
    return model


__all__ = ["MASK_OF", "STAGE_PRECISION", "add_sums", "fit_loaders", "fit_stages", "reconstruction_r2", "reconstruction_sums", "save_stage",
           "stage_modules", "stage_report", "train_autoencoder", "train_diffusion", "window_loader"]  # fmt: skip
