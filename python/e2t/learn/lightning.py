"""PyTorch Lightning for both trainers: the regressors' (`e2t.learn.fit`) and the
CLDM's stages (`e2t.learn.cldm_stages`) are built by the same `trainer`, quieted by
the same `quiet`, and run at the precision `precision_for` gives.

`lit_classes` gives `LitRegressor` (a LightningModule wrapping a plain `torch.nn`
network of `e2t.models`: masked loss, Adam, rotation augmentation, test-time scores per
user) and `WindowDataModule` (a LightningDataModule over `e2t.loader.WindowDataset`,
each rank reading its share through `e2t.learn.data.EpochSampler`). Every training
step's randomness (dropout, the rotation) is seeded by (seed, step, rank) and the window
order by (seed, epoch), so a run resumed from its last checkpoint repeats an
uninterrupted one. `torch_module` and `lightning_module` import the optional
dependencies, or say how to install them; `torch_threads` sets torch's thread count for
a block.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from e2t.errors import TrainError
from e2t.learn.checkpoint import FORMAT
from e2t.learn.data import EpochSampler, dataset, loader
from e2t.learn.losses import Loss, initial_pose_mask, task_loss
from e2t.learn.tasks import report, task, window_sums


def torch_module():
    """`torch`, or a TrainError saying how to install it."""
    try:
        import torch
    except ImportError:
        raise TrainError("training needs PyTorch, which is not installed: pip install torch (or e2t[models])") from None
    return torch


@contextlib.contextmanager
def torch_threads(n: int | None):
    """torch on `n` intra-op threads inside the block (None: as it is), its own count
    restored after: the order of float32 sums, so a model's last bits, follow it."""
    torch = torch_module()
    was = torch.get_num_threads()
    try:
        if n is not None:
            torch.set_num_threads(n)
        yield
    finally:
        torch.set_num_threads(was)


def lightning_module():
    """`lightning`, or a TrainError saying how to install it (and torch)."""
    torch_module()
    try:
        import lightning
    except ImportError:
        raise TrainError("training needs PyTorch Lightning, which is not installed: pip install lightning (or e2t[models])") from None
    return lightning


def predict(model, x, target=None):
    """`model(x)`; a model that starts from the true pose (`needs_initial_pose`) is given
    the target at its first output sample."""
    if getattr(model, "needs_initial_pose", False):
        if target is None:
            raise TrainError("this model starts from the true initial pose: it needs the target")
        torch = torch_module()
        return model(x, torch.nan_to_num(target[..., 0].to(x.dtype)))
    return model(x)


def _step_seed(seed: int, step: int, rank: int) -> int:
    return ((int(seed) * 1_000_003 + int(step)) * 1024 + int(rank)) % (2**63 - 1)


# ---------------------------------------------------------------------------
# the regressors' LightningModule and LightningDataModule


def lit_classes():
    """(LitRegressor, WindowDataModule), made when asked for (Lightning imported then)."""
    L = lightning_module()
    torch = torch_module()

    class LitRegressor(L.LightningModule):
        """A `torch.nn` network of `e2t.models` trained for a task: masked loss, Adam,
        rotation augmentation, test-time scores per user."""

        def __init__(self, model, task_name: str, *, network: str = "", lr: float = 1e-3, rotation: bool = True, seed: int = 0, recipe: dict | None = None, loss: Loss | None = None):
            super().__init__()
            self.model, self.t, self.network, self.lr, self.seed = model, task(task_name), network, lr, seed
            self.loss = loss or Loss()
            self.rotation = rotation and self.t.input == "emg" and model.in_channels == 16
            self.recipe = recipe or {}
            self.step_losses: list = []
            self._test: dict = {}
            self.test_results = None
            self.user_of: dict = {}

        def forward(self, x, target=None):
            return predict(self.model, x, target)

        def _split(self, batch):
            left = self.model.left_context
            m = initial_pose_mask(batch[self.t.mask][..., left:], bool(getattr(self.model, "needs_initial_pose", False)))
            return batch[self.t.input], batch[self.t.target][..., left:], m

        def on_train_batch_start(self, batch, batch_idx):
            torch.manual_seed(_step_seed(self.seed, self.global_step, self.global_rank))  # dropout

        def training_step(self, batch, batch_idx):
            x, y, m = self._split(batch)
            if self.rotation:
                from e2t.models.augment import rotate_electrodes

                g = torch.Generator().manual_seed(_step_seed(self.seed, self.global_step, self.global_rank))
                x = rotate_electrodes(x, g)
            loss = task_loss(torch, self.t, self(x, y), y, m, self.loss)
            self.log("train_loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=x.shape[0])
            self.step_losses.append(loss.detach())
            return loss

        def validation_step(self, batch, batch_idx):
            x, y, m = self._split(batch)
            loss = task_loss(torch, self.t, self(x, y), y, m, self.loss)
            self.log("val_loss", loss, on_epoch=True, prog_bar=True, sync_dist=True, batch_size=x.shape[0])

        def on_test_epoch_start(self):
            self._test = {"values": [], "abs": [], "sq": [], "users": []}

        def test_step(self, batch, batch_idx):
            x, y, m = self._split(batch)
            pred = self(x, y).float().cpu().numpy()
            s = window_sums(self.t.name, pred, y.float().cpu().numpy(), m.cpu().numpy())
            for k in ("values", "abs", "sq"):
                self._test[k].append(s[k])
            self._test["users"] += [self.user_of[n] for n in batch["session"]]

        def on_test_epoch_end(self):
            sums = {k: np.concatenate(self._test[k]) for k in ("values", "abs", "sq")}
            self.test_results = report(self.t.name, self._test["users"], sums)

        def configure_optimizers(self):
            return torch.optim.Adam(self.model.parameters(), lr=self.lr)

        def on_save_checkpoint(self, checkpoint):
            from e2t.models import describe

            checkpoint["e2t"] = {"format": FORMAT, "task": self.t.name, "network": describe(self.model), "name": self.network, "recipe": dict(self.recipe)}

    class WindowDataModule(L.LightningDataModule):
        """Training and validation windows of a store for a task and a network's left
        context; each rank reads its share."""

        def __init__(self, store, task_name: str, left: int, *, split="train", val_split: str | None = "val", window=4000, val_window=10000, batch_size=64, workers=0, seed=0):
            super().__init__()
            self.store, self.t, self.left = store, task(task_name), int(left)
            self.split, self.val_split, self.window, self.val_window = split, val_split, int(window), int(val_window)
            self.batch_size, self.workers, self.seed = int(batch_size), int(workers), int(seed)
            self.train_ds = self.val_ds = None

        def setup(self, stage=None):
            if self.train_ds is None:
                self.train_ds = dataset(self.store, self.t, self.split, None, self.window, self.left, self.seed, jitter=True, info=False)
                if self.val_split is not None:
                    try:
                        self.val_ds = dataset(self.store, self.t, self.val_split, None, self.val_window, self.left, self.seed, jitter=False, info=False)
                    except TrainError as e:
                        raise TrainError(f"validation: {e} (shorter validation windows: --val-window / val_window; none: --no-val / val_split=None)") from None

        def _rank(self):
            tr = self.trainer
            return (tr.global_rank, tr.world_size) if tr is not None else (0, 1)

        def train_dataloader(self):
            rank, world = self._rank()
            s = EpochSampler(self.train_ds, shuffle=True, seed=self.seed, rank=rank, world=world)
            return loader(self.train_ds, self.batch_size, s, self.workers, pin=torch.cuda.is_available(), progress=self._batches_done)

        def _batches_done(self) -> int:
            """Training batches done, all epochs (what a checkpoint's loader position is)."""
            tr = self.trainer
            return tr.fit_loop.epoch_loop.batch_progress.total.processed if tr is not None else 0

        def val_dataloader(self):
            rank, world = self._rank()
            s = EpochSampler(self.val_ds, shuffle=False, rank=rank, world=world)
            return loader(self.val_ds, self.batch_size, s, self.workers, pin=torch.cuda.is_available())

    return LitRegressor, WindowDataModule


# ---------------------------------------------------------------------------
# the trainer, for the regressors and the CLDM's stages alike


NOISE = (
    r".*does not have many workers.*", r".*num_workers.*", r".*LeafSpec.*", r".*exists and is not empty.*",
    r".*callbacks used to create the checkpoint.*", r".*You defined a `validation_step` but have no `val_dataloader`.*",
    r".*is smaller than the logging interval.*",
    r".*could not find the monitored key.*",  # an epoch cut by max_steps before its validation: best.ckpt stays as it was
    r".*in eval mode at the start of training.*",  # the CLDM's frozen autoencoders stay in eval mode while its UNet trains
)  # fmt: skip
"""Lightning's known, harmless warnings (message patterns) that `quiet` filters."""


@contextlib.contextmanager
def quiet(progress: bool):
    """Lightning's known, harmless warnings (`NOISE`) filtered inside the block; its
    info lines (devices found, tips) only with a progress bar."""
    import logging
    import warnings

    loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric", "lightning")]
    levels = [lg.level for lg in loggers]
    with warnings.catch_warnings():
        for pattern in NOISE:
            warnings.filterwarnings("ignore", message=pattern)
        if not progress:
            for lg in loggers:
                lg.setLevel(logging.WARNING)
        try:
            yield
        finally:
            for lg, lv in zip(loggers, levels):
                lg.setLevel(lv)


def precision_for(value: str | None, accelerator: str) -> str:
    """Lightning's precision for `value`: itself, or for None / "auto" bf16-mixed on a
    GPU (`accelerator` gpu or cuda, or auto with CUDA present) and 32-true otherwise."""
    torch = torch_module()
    if value not in (None, "auto"):
        return str(value)
    gpu = accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available())
    return "bf16-mixed" if gpu else "32-true"


def _best_in_memory():
    """A callback keeping the weights of the lowest validation loss in memory (runs
    without a run directory write no checkpoints)."""
    L = lightning_module()

    class BestState(L.Callback):
        def __init__(self):
            self.best_model_score, self.state, self.best_model_path = None, None, ""

        def on_validation_end(self, trainer, module):
            v = trainer.callback_metrics.get("val_loss")
            if v is None or trainer.sanity_checking:
                return
            if self.best_model_score is None or float(v) < self.best_model_score:
                self.best_model_score = float(v)
                self.state = {k: t.detach().cpu().clone() for k, t in module.model.state_dict().items()}

    return BestState()


def _last_checkpoint(path: Path):
    """A callback writing `path` (the run's ``last.ckpt``) at the end of every epoch
    (after its validation) and after the step that reaches the run's max_steps: that
    step's model, optimizer, loop and loader position, written to a temporary file and
    renamed (a run killed while writing keeps the one before). (ModelCheckpoint's
    save_last writes it at epoch ends only, and also at the end of an epoch cut short by
    max_steps, in a state Lightning resumes from as if that epoch were done: a run
    stopped mid-epoch resumed at the next one. A checkpoint written at the step's end
    resumes mid-epoch.) The step's randomness needs no saved state: it is seeded by
    (seed, step, rank), the window order and jitter by (seed, epoch)."""
    L = lightning_module()

    def save(trainer):
        tmp = path.with_name(f".{path.name}.part")
        trainer.save_checkpoint(tmp, weights_only=False)
        if trainer.is_global_zero:
            os.replace(tmp, path)

    class LastCheckpoint(L.Callback):
        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            if 0 < trainer.max_steps <= trainer.global_step:
                save(trainer)

        def on_train_epoch_end(self, trainer, module):
            if trainer.fit_loop.epoch_loop.batch_progress.current.processed >= trainer.num_training_batches:  # not an epoch cut by max_steps
                save(trainer)

    return LastCheckpoint()


def trainer(run_dir: Path | None = None, *, epochs: int = 500, max_steps: int | None = None, grad_clip: float | None = 1.0,
            patience: int = 50, validate: bool = True, accelerator: str = "auto", devices="auto", precision: str | None = "auto",
            strategy: str = "auto", num_nodes: int = 1, progress: bool = True, extra=(), keep_best: bool = True, **options):  # fmt: skip
    """A Trainer and its best-weights callback, as both trainers use it: at most `epochs`
    epochs (-1: no limit) and `max_steps` steps (None: no limit), gradient norm clipped
    to `grad_clip` (0 / None: not), validation every epoch when `validate` (else none)
    with early stopping after `patience` epochs without a better ``val_loss``, no sanity
    validation, no model summary, Lightning's distributed sampler off (the loaders deal
    windows out by rank), `precision_for(precision, accelerator)`. `run_dir`: the best
    checkpoint by ``val_loss`` (``checkpoints/best.ckpt``), ``last.ckpt`` after every
    epoch and at max_steps, CSV and TensorBoard logs, a learning-rate monitor; None: no
    files, and with `keep_best` the best weights kept in memory (the callback returned;
    without `keep_best`, None: a module that keeps its own best, as the CLDM's stages
    do). `extra`: more callbacks; `options`: more of Lightning's Trainer arguments
    (`max_time`, `val_check_interval`, ...), over these."""
    L = lightning_module()
    from lightning.pytorch.callbacks import EarlyStopping, LearningRateMonitor, ModelCheckpoint

    stop = [EarlyStopping(monitor="val_loss", mode="min", patience=patience, check_on_train_epoch_end=False)] if validate else []
    if run_dir is None:
        ck = _best_in_memory() if keep_best else None
        callbacks = ([ck] if ck is not None else []) + stop
    elif validate:
        ck = ModelCheckpoint(dirpath=run_dir / "checkpoints", filename="best", monitor="val_loss", mode="min", save_last=False, save_top_k=1, enable_version_counter=False)
        callbacks = [ck, *stop]
    else:
        ck = ModelCheckpoint(dirpath=run_dir / "checkpoints", filename="best", save_last=False, save_top_k=1, enable_version_counter=False)
        callbacks = [ck]
    if run_dir is not None:
        callbacks.append(_last_checkpoint(run_dir / "checkpoints" / "last.ckpt"))
    callbacks += list(extra)
    logger: object = False
    if run_dir is not None:
        from lightning.pytorch.loggers import CSVLogger

        logger = [CSVLogger(run_dir, name="csv")]
        try:
            from lightning.pytorch.loggers import TensorBoardLogger

            import tensorboard  # noqa: F401

            logger.append(TensorBoardLogger(run_dir, name="tensorboard"))
        except ImportError:
            pass
        callbacks.append(LearningRateMonitor(logging_interval="epoch"))
    opts = dict(
        max_epochs=epochs, max_steps=-1 if max_steps is None else int(max_steps), gradient_clip_val=grad_clip or None,
        accelerator=accelerator, devices=devices, precision=precision_for(precision, accelerator), strategy=strategy,
        num_nodes=num_nodes, callbacks=callbacks, logger=logger, use_distributed_sampler=False,
        enable_progress_bar=progress, enable_model_summary=False, num_sanity_val_steps=0, log_every_n_steps=1,
        check_val_every_n_epoch=1, limit_val_batches=None if validate else 0, default_root_dir=run_dir,
        enable_checkpointing=run_dir is not None,
    )  # fmt: skip
    opts.update(options)
    return L.Trainer(**opts), ck


__all__ = ["NOISE", "lightning_module", "lit_classes", "precision_for", "quiet", "torch_module", "torch_threads", "trainer"]
