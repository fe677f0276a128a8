"""Training and evaluating the benchmark regressors from an e2t store (PyTorch Lightning).

`fit` trains one of `e2t.models`' networks for a task of `e2t.learn.tasks` with emg2pose's
recipe (`Recipe`): Adam at 1e-3, batches of 64 windows of the target length plus the
network's left context, validation windows of 10,000 samples plus context every epoch,
gradient norm clipped to 1, emg2pose's rotation augmentation of the 16 electrodes
(train only), the best checkpoint by validation loss and the last one, early stopping
after 50 epochs without improvement, at most 500 epochs, a learning-rate monitor,
CSV and TensorBoard logs. The networks stay plain `torch.nn` modules; `LitRegressor`
(a LightningModule) and `WindowDataModule` (a LightningDataModule over
`e2t.loader.WindowDataset`) wrap them. Loss and metrics count only the task's valid
samples (IK-failure and tendon-validity masks), as emg2pose's (`config/base.yaml`
`loss_weights`): for joint angles L1 (the angular MAE, rad) + 0.01 x the mean fingertip
distance (mm) of UmeTrack's hand (`e2t.hand.umetrack.fingertips_torch`, from the user's
emg2pose checkout: `emg2pose=` / ``E2T_EMG2POSE``; without one, L1 alone, and the run
says so); for controls L1 (`control_loss="mse"`: mean squared error). The same loss is
`val_loss`, which picks the best checkpoint and stops early. A window, training or
validation, is emg2pose's: its whole span, the network's left context included, lies
in one run of valid frames (IK-valid; for tendon tasks tendon-valid).

Windows are sharded by rank (`EpochSampler`), so a multi-GPU or multi-node run is
Lightning's flags (`devices`, `num_nodes`, `strategy`). Every training step's
randomness (dropout, the rotation) is seeded by (seed, step, rank) and the window
order by (seed, epoch), so a run resumed from its last checkpoint repeats an
uninterrupted one. ``last.ckpt`` is written at every epoch's end and after the step that
reaches max_steps, with the loader's position in the epoch (`_loader`'s
`state_dict`), so a run stopped mid-epoch resumes mid-epoch.

`evaluate` scores a model per user on a split or test group (`e2t.learn.tasks.report`);
`save` / `load` write and read e2t checkpoints (plain dicts, no Lightning needed);
`load` also reads Lightning's `.ckpt` files written by `fit`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from e2t.errors import TrainError
from e2t.learn.tasks import Task, report, task, window_sums

from e2t.learn.checkpoint import FORMAT, load, load_checkpoint, read_checkpoint, save  # noqa: F401  (load, FORMAT, read_checkpoint used here; save and load_checkpoint also reachable as e2t.learn.train.save, .load_checkpoint)


def _torch():
    try:
        import torch
    except ImportError:
        raise TrainError("training needs PyTorch, which is not installed: pip install torch (or e2t[models])") from None
    return torch


@contextlib.contextmanager
def torch_threads(n: int | None):
    """torch on `n` intra-op threads inside the block (None: as it is), its own count
    restored after: the order of float32 sums, so a model's last bits, follow it."""
    torch = _torch()
    was = torch.get_num_threads()
    try:
        if n is not None:
            torch.set_num_threads(n)
        yield
    finally:
        torch.set_num_threads(was)


def lightning_module():
    _torch()
    try:
        import lightning
    except ImportError:
        raise TrainError("training needs PyTorch Lightning, which is not installed: pip install lightning (or e2t[models])") from None
    return lightning


MEAN_START_SESSIONS = 64
"""Training sessions the mean start (`Recipe.output_init`) averages: an initialisation
needs no more, and a full dataset's joint angles are hundreds of GB."""


@dataclasses.dataclass
class Recipe:
    """emg2pose's training settings (`config/base.yaml` and its experiments)."""

    window: int = 4000  # target samples of a training window; the network's left context is added
    val_window: int = 10000  # of validation (and test) windows, plus the left context
    batch_size: int = 64
    lr: float = 1e-3
    grad_clip: float = 1.0  # gradient norm; 0: none
    rotation: bool = True  # roll the 16 electrodes by -1, 0 or +1 (train only; EMG inputs)
    epochs: int = 500
    patience: int = 50  # epochs without a better validation loss before stopping
    workers: int = 0  # DataLoader processes per device
    seed: int = 0
    control_loss: str = "l1"  # for muscle controls: "l1" (emg2pose's mae) or "mse"
    fingertip_weight: float = 0.01  # emg2pose's fingertip_distance weight (mm) for joint angles; 0: L1 alone
    emg2pose: str | None = None  # an emg2pose checkout for UmeTrack's hand (default: $E2T_EMG2POSE)
    # "mean": the outputs start at the training split's mean (e2t's initialisation, not emg2pose's; e2t.models.MeanStart):
    # bounded controls through the logit of the mean controls, a decoder scaled by 0.01 (emg2pose's stateful decoders, on
    # poses) at mean pose / 0.01; unscaled pose outputs and velocities as PyTorch makes them. "default": PyTorch's throughout
    output_init: str = "mean"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class FitResult:
    model: object  # the best network by validation loss (the last one without validation)
    task: Task
    losses: list[float]  # every training step's, of this process
    epochs: int
    seconds: float
    windows: int  # training windows per epoch (all ranks)
    network: str = ""
    recipe: dict = dataclasses.field(default_factory=dict)
    best_val_loss: float | None = None
    best_path: str | None = None  # Lightning checkpoints (None when the run directory was temporary)
    last_path: str | None = None
    run_dir: str | None = None
    is_global_zero: bool = True
    steps: int | None = None  # optimizer steps in all, a resumed run's before it included (None: not known)


def training_mean(store, field: str, split: str = "train", sessions: int | None = None) -> np.ndarray:
    """The per-channel mean of `field` ("joint_angles": over the samples without IK
    failure; "ctrl": over the valid tendon frames) over every session of `split`, or
    over `sessions` of them spread evenly through the sorted names (a fixed choice: the
    same store gives the same mean)."""
    from e2t.store import Store, open_store

    st = store if isinstance(store, Store) else open_store(store)
    names = sorted(st.sessions(split=split))
    if not names:
        raise TrainError(f"{st.url}: no sessions in split {split!r} to take the mean of {field} from")
    if sessions is not None and 0 < sessions < len(names):
        names = [names[i] for i in np.linspace(0, len(names) - 1, int(sessions)).round().astype(int)]
    total, count = 0.0, 0
    for name in names:
        s = st.session(name)
        if field == "joint_angles":
            x, m = np.asarray(s.joint_angles[:], dtype=np.float64), np.asarray(s.ik_valid[:], dtype=bool)
        elif field == "ctrl":
            x, m = np.asarray(s.tendon.ctrl[:], dtype=np.float64), np.asarray(s.tendon.valid[:], dtype=bool)
        else:
            raise TrainError(f"no training mean of {field!r}: joint_angles or ctrl")
        total = total + np.where(m[:, None], x, 0.0).sum(axis=0)
        count += int(m.sum())
    if count == 0:
        raise TrainError(f"{st.url}: split {split!r} has no valid samples of {field}")
    return np.asarray(total / count)


# ---------------------------------------------------------------------------
# windows


def _dataset(store, t: Task, split, generalization, window: int, left: int, seed: int, jitter: bool, storage_options=None, info: bool = True):
    """The windows of a task, as emg2pose cuts them: `left + window` samples whose whole
    span (context included) lies in one valid run; the first `left` are the network's
    context. `info=False`: without their session names and offsets (training needs
    none; fewer objects through DataLoader workers). A window's ``start`` is its span's
    first sample."""
    from e2t.loader import WindowDataset

    try:
        ds = WindowDataset(
            store, split, generalization, window=window + left, padding=(0, 0), jitter=jitter, seed=seed,
            fields=(t.input, t.target, t.mask), storage_options=storage_options, window_info=info,
        )  # fmt: skip
    except ValueError as e:
        raise TrainError(str(e)) from None
    if len(ds) == 0:
        raise TrainError(f"{ds.url}: no windows of {window} samples (+{left} of context) inside valid runs in split {split!r}" + (f", group {generalization!r}" if generalization else ""))
    return ds


class EpochSampler:
    """Window indices for one epoch, as (epoch, index) pairs: shuffled by (seed, epoch)
    when `shuffle`, and this rank's share of them (every `world`-th, the order padded by
    wrapping so that all ranks take the same number of steps). `set_epoch` (called by
    Lightning) also moves the dataset's jitter to that epoch."""

    def __init__(self, ds, *, shuffle: bool, seed: int = 0, rank: int = 0, world: int = 1):
        self.ds, self.shuffle, self.seed, self.rank, self.world = ds, shuffle, int(seed), int(rank), max(1, int(world))
        self.epoch = 0
        self._resume: tuple[int, int] | None = None  # (epoch, windows of this rank's share already trained on)

    def resume_at(self, epoch: int, skip: int) -> None:
        """The next pass over epoch `epoch` leaves out the first `skip` windows of this
        rank's order (a run resumed mid-epoch continues where it stopped)."""
        self.set_epoch(epoch)
        self._resume = (int(epoch), int(skip)) if skip > 0 else None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if self.ds.jitter and self.ds.epoch != self.epoch:
            self.ds.set_epoch(self.epoch)

    def _order(self) -> np.ndarray:
        self.set_epoch(self.epoch)
        n = len(self.ds)
        order = np.random.default_rng([self.seed, self.epoch]).permutation(n) if self.shuffle else np.arange(n)
        per = -(-n // self.world)
        if per * self.world > n and n:
            order = np.resize(order, per * self.world)  # wraps around
        return order[self.rank :: self.world]

    def __iter__(self):
        order = self._order()
        if self._resume is not None and self._resume[0] == self.epoch:
            order, self._resume = order[self._resume[1] :], None
        return iter([(self.epoch, int(i)) for i in order])

    def __len__(self) -> int:
        return -(-len(self.ds) // self.world)


class _EpochWindows:
    """A map-style dataset of (epoch, index) keys: the windows of `ds` at that epoch's
    jitter (worker processes keep their own copy of `ds`, so the epoch travels with the
    keys)."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitems__(self, keys):
        epoch = keys[0][0]
        if self.ds.jitter and self.ds.epoch != epoch:
            self.ds.set_epoch(epoch)
        return self.ds.__getitems__([i for _, i in keys])

    def __getitem__(self, key):
        return self.__getitems__([key])[0]


def _loader(ds, batch_size: int, sampler, workers: int, pin: bool = False, progress=None):
    """A DataLoader of `ds` in `sampler`'s order; with `progress` (a function giving the
    batches trained so far, all epochs), one Lightning saves and restores in its
    checkpoints (`state_dict` / `load_state_dict`), so a run resumed mid-epoch goes on
    with the windows it had not trained on."""
    from torch.utils.data import DataLoader

    kw = dict(batch_size=batch_size, sampler=sampler, num_workers=workers, pin_memory=pin, multiprocessing_context="spawn" if workers else None, persistent_workers=bool(workers))
    if progress is None:
        return DataLoader(_EpochWindows(ds), **kw)

    class ResumableLoader(DataLoader):
        def state_dict(self) -> dict:
            return {"batches": int(progress()), "batches_per_epoch": len(self), "batch_size": batch_size}

        def load_state_dict(self, state: dict) -> None:
            done, per = int(state["batches"]), len(self)
            if per and (state.get("batches_per_epoch"), state.get("batch_size")) == (per, batch_size):
                sampler.resume_at(done // per, (done % per) * batch_size)

    return ResumableLoader(_EpochWindows(ds), **kw)


# ---------------------------------------------------------------------------
# loss, prediction, augmentation


FINGERTIP_STRIDE = 40  # emg2pose computes the fingertips on every 40th sample (LandmarkDistances)


@dataclasses.dataclass
class Loss:
    """What a task is trained on: `control` ("l1" or "mse") for muscle controls; for
    joint angles L1 + `fingertip_weight` x the mean fingertip distance of `hand` (a
    `e2t.hand.umetrack.HandModel`; None: L1 alone). `note` says which, for the run's log."""

    control: str = "l1"
    fingertip_weight: float = 0.0
    hand: object = None
    note: str = ""
    cache: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"control": self.control, "fingertip_weight": self.fingertip_weight if self.hand is not None else 0.0, "note": self.note}


def loss_for(t: Task, *, control_loss: str = "l1", fingertip_weight: float = 0.01, emg2pose: str | None = None) -> Loss:
    """The loss of task `t` as emg2pose trains it; the hand model read from `emg2pose`
    (a checkout; default ``$E2T_EMG2POSE``) when the target is joint angles."""
    if control_loss not in ("l1", "mse"):
        raise TrainError(f"control_loss must be 'l1' or 'mse', got {control_loss!r}")
    if t.bounded:
        return Loss(control=control_loss, note=f"controls: {'L1' if control_loss == 'l1' else 'mean squared error'}")
    if not fingertip_weight:
        return Loss(control=control_loss, note="joint angles: L1 (fingertip term off)")
    from e2t.hand.umetrack import HandModelError, default_checkout, load_hand_model

    path = emg2pose or default_checkout()
    if path is None:
        return Loss(control=control_loss, note="joint angles: L1 alone (no emg2pose checkout for UmeTrack's hand: pass emg2pose= / --emg2pose or set E2T_EMG2POSE for emg2pose's + 0.01 x fingertip distance)")
    try:
        hand = load_hand_model(path)
    except HandModelError as e:
        raise TrainError(f"the fingertip loss needs UmeTrack's hand model: {e}") from None
    return Loss(control=control_loss, fingertip_weight=float(fingertip_weight), hand=hand, note=f"joint angles: L1 + {fingertip_weight:g} x fingertip distance (mm, UmeTrack's hand from {hand.path})")


def _fingertip_distance(torch, loss: Loss, pred, target, mask):
    """emg2pose's `fingertip_distance`: the mean Euclidean distance (mm) between the
    fingertips of the predicted and the true angles, on every 40th sample that the mask
    keeps."""
    from e2t.hand.umetrack import fingertips_torch

    sl = slice(None, None, FINGERTIP_STRIDE)
    m = mask[:, sl].to(torch.bool)
    if not bool(m.any()):
        return pred.new_zeros(())
    p = pred[:, :, sl].float().transpose(1, 2)[m]  # (frames, 20)
    y = torch.nan_to_num(target[:, :, sl].float()).transpose(1, 2)[m]
    d = fingertips_torch(loss.hand, p, cache=loss.cache) - fingertips_torch(loss.hand, y, cache=loss.cache)
    return torch.linalg.norm(d, dim=-1).mean()


def _loss(torch, t: Task, pred, target, mask, loss: Loss | None = None):
    loss = loss or Loss()
    m = mask[:, None, :].to(torch.bool)
    d = torch.where(m, pred.float() - target.float(), torch.zeros((), dtype=torch.float32, device=pred.device))  # NaN targets outside the mask stay out
    denom = (m.sum() * pred.shape[1]).clamp(min=1)
    if t.bounded:
        return ((d**2).sum() if loss.control == "mse" else d.abs().sum()) / denom
    out = d.abs().sum() / denom
    if loss.hand is not None and loss.fingertip_weight:
        out = out + loss.fingertip_weight * _fingertip_distance(torch, loss, pred, target, mask)
    return out


def predict(model, x, target=None):
    """`model(x)`; a model that starts from the true pose (`needs_initial_pose`) is given
    the target at its first output sample."""
    if getattr(model, "needs_initial_pose", False):
        if target is None:
            raise TrainError("this model starts from the true initial pose: it needs the target")
        torch = _torch()
        return model(x, torch.nan_to_num(target[..., 0].to(x.dtype)))
    return model(x)


def _step_seed(seed: int, step: int, rank: int) -> int:
    return ((int(seed) * 1_000_003 + int(step)) * 1024 + int(rank)) % (2**63 - 1)


# ---------------------------------------------------------------------------
# Lightning


def _lit_classes():
    L = lightning_module()
    torch = _torch()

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
            return batch[self.t.input], batch[self.t.target][..., left:], batch[self.t.mask][..., left:]

        def on_train_batch_start(self, batch, batch_idx):
            torch.manual_seed(_step_seed(self.seed, self.global_step, self.global_rank))  # dropout

        def training_step(self, batch, batch_idx):
            x, y, m = self._split(batch)
            if self.rotation:
                from e2t.models.augment import rotate_electrodes

                g = torch.Generator().manual_seed(_step_seed(self.seed, self.global_step, self.global_rank))
                x = rotate_electrodes(x, g)
            loss = _loss(torch, self.t, self(x, y), y, m, self.loss)
            self.log("train_loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=x.shape[0])
            self.step_losses.append(loss.detach())
            return loss

        def validation_step(self, batch, batch_idx):
            x, y, m = self._split(batch)
            loss = _loss(torch, self.t, self(x, y), y, m, self.loss)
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
                self.train_ds = _dataset(self.store, self.t, self.split, None, self.window, self.left, self.seed, jitter=True, info=False)
                if self.val_split is not None:
                    try:
                        self.val_ds = _dataset(self.store, self.t, self.val_split, None, self.val_window, self.left, self.seed, jitter=False, info=False)
                    except TrainError as e:
                        raise TrainError(f"validation: {e} (shorter validation windows: --val-window / val_window; none: --no-val / val_split=None)") from None

        def _rank(self):
            tr = self.trainer
            return (tr.global_rank, tr.world_size) if tr is not None else (0, 1)

        def train_dataloader(self):
            rank, world = self._rank()
            s = EpochSampler(self.train_ds, shuffle=True, seed=self.seed, rank=rank, world=world)
            return _loader(self.train_ds, self.batch_size, s, self.workers, pin=torch.cuda.is_available(), progress=self._batches_done)

        def _batches_done(self) -> int:
            """Training batches done, all epochs (what a checkpoint's loader position is)."""
            tr = self.trainer
            return tr.fit_loop.epoch_loop.batch_progress.total.processed if tr is not None else 0

        def val_dataloader(self):
            rank, world = self._rank()
            s = EpochSampler(self.val_ds, shuffle=False, rank=rank, world=world)
            return _loader(self.val_ds, self.batch_size, s, self.workers, pin=torch.cuda.is_available())

    return LitRegressor, WindowDataModule


_NOISE = (
    r".*does not have many workers.*", r".*LeafSpec.*", r".*exists and is not empty.*", r".*callbacks used to create the checkpoint.*",
    r".*You defined a `validation_step` but have no `val_dataloader`.*", r".*is smaller than the logging interval.*",
    r".*could not find the monitored key.*",  # an epoch cut by max_steps before its validation: best.ckpt stays as it was
)  # fmt: skip


def _quiet(progress: bool):
    """Lightning's known, harmless warnings filtered; its info lines (devices found,
    tips) only with a progress bar."""
    import contextlib
    import logging
    import warnings

    @contextlib.contextmanager
    def ctx():
        loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric", "lightning")]
        levels = [lg.level for lg in loggers]
        with warnings.catch_warnings():
            for pattern in _NOISE:
                warnings.filterwarnings("ignore", message=pattern)
            if not progress:
                for lg in loggers:
                    lg.setLevel(logging.WARNING)
            try:
                yield
            finally:
                for lg, lv in zip(loggers, levels):
                    lg.setLevel(lv)

    return ctx()


def _precision(precision: str | None, accelerator: str) -> str:
    torch = _torch()
    if precision not in (None, "auto"):
        return str(precision)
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


def _trainer(run_dir: Path | None, *, epochs, max_steps, grad_clip, patience, validate, accelerator, devices, precision, strategy, num_nodes, progress, extra=()):
    """A Trainer with the recipe's callbacks; `run_dir` None: no files (no checkpoints,
    no logs), the best weights kept in memory."""
    L = lightning_module()
    from lightning.pytorch.callbacks import EarlyStopping, LearningRateMonitor, ModelCheckpoint

    if run_dir is None:
        ck = _best_in_memory()
        callbacks = [ck] + ([EarlyStopping(monitor="val_loss", mode="min", patience=patience, check_on_train_epoch_end=False)] if validate else [])
    elif validate:
        ck = ModelCheckpoint(dirpath=run_dir / "checkpoints", filename="best", monitor="val_loss", mode="min", save_last=False, save_top_k=1, enable_version_counter=False)
        callbacks = [ck, EarlyStopping(monitor="val_loss", mode="min", patience=patience, check_on_train_epoch_end=False)]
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
    tr = L.Trainer(
        max_epochs=epochs, max_steps=-1 if max_steps is None else int(max_steps), gradient_clip_val=grad_clip or None,
        accelerator=accelerator, devices=devices, precision=_precision(precision, accelerator), strategy=strategy,
        num_nodes=num_nodes, callbacks=callbacks, logger=logger, use_distributed_sampler=False,
        enable_progress_bar=progress, enable_model_summary=False, num_sanity_val_steps=0, log_every_n_steps=1,
        check_val_every_n_epoch=1, limit_val_batches=None if validate else 0, default_root_dir=run_dir,
        enable_checkpointing=run_dir is not None,
    )  # fmt: skip
    return tr, ck


def fit(
    store,
    task_name: str = "emg2tendon",
    *,
    network: str = "tds",
    split: str = "train",
    val_split: str | None = "val",
    window: int = Recipe.window,
    val_window: int = Recipe.val_window,
    epochs: int = Recipe.epochs,
    batch_size: int = Recipe.batch_size,
    lr: float = Recipe.lr,
    grad_clip: float = Recipe.grad_clip,
    rotation: bool = Recipe.rotation,
    patience: int = Recipe.patience,
    workers: int = Recipe.workers,
    seed: int = Recipe.seed,
    control_loss: str = Recipe.control_loss,
    fingertip_weight: float = Recipe.fingertip_weight,
    emg2pose: str | None = Recipe.emg2pose,
    output_init: str = Recipe.output_init,
    max_steps: int | None = None,
    accelerator: str = "auto",
    devices="auto",
    precision: str | None = "auto",
    strategy: str = "auto",
    num_nodes: int = 1,
    run_dir=None,
    resume=None,
    progress: bool = True,
    callbacks=(),
) -> FitResult:
    """Train network `network` (a name of `e2t.models.network_names()`) for
    `task_name` on `split` of `store` (a path, URL or open store) with the recipe's
    settings (see `Recipe`), validating on `val_split` every epoch (None: no
    validation, no early stopping; the last weights are the result). `run_dir` keeps
    the Lightning checkpoints (`checkpoints/best.ckpt`, `last.ckpt`) and the logs
    (`csv/`, `tensorboard/`); None: no files (the best weights are kept in memory; a
    multi-process DDP run needs a run directory). `resume`: a
    checkpoint of an earlier run to continue. `accelerator`, `devices`, `precision`
    ("auto": bf16-mixed on GPUs, 32-bit otherwise), `strategy`, `num_nodes`:
    Lightning's; `callbacks`: more Lightning callbacks. `control_loss`,
    `fingertip_weight`, `emg2pose`: the loss (`loss_for`; what it is goes into the
    recipe's ``loss`` and, without a progress bar hidden, onto stderr). Returns the best
    model (by validation loss) and every step's loss."""
    torch = _torch()
    L = lightning_module()
    from e2t.models import build, suits

    t = task(task_name)
    if not suits(network, t):
        raise TrainError(f"network {network!r} predicts poses: tasks emg2pose and tendon2pose, not {t.name}")
    L.seed_everything(seed, workers=True, verbose=False)
    try:
        model = build(network, t)
    except ValueError as e:
        raise TrainError(str(e)) from None
    if output_init not in ("mean", "default"):
        raise TrainError(f"output_init must be 'mean' or 'default', got {output_init!r}")
    recipe = Recipe(
        window=window, val_window=val_window, batch_size=batch_size, lr=lr, grad_clip=grad_clip, rotation=rotation, epochs=epochs,
        patience=patience, workers=workers, seed=seed, control_loss=control_loss, fingertip_weight=fingertip_weight, emg2pose=emg2pose,
        output_init=output_init,
    )  # fmt: skip
    if output_init == "mean" and resume is None and getattr(model, "starts_at_mean", False):
        model.init_output(training_mean(store, t.target, split, sessions=MEAN_START_SESSIONS))
    loss = loss_for(t, control_loss=control_loss, fingertip_weight=fingertip_weight, emg2pose=emg2pose)
    if progress:
        import sys

        print(f"{t.name} {network}: loss {loss.note}", file=sys.stderr)
    LitRegressor, WindowDataModule = _lit_classes()
    threads = torch.get_num_threads()  # torch's intra-op threads: the order of float32 sums, so a model's last bits
    dm = WindowDataModule(store, t.name, model.left_context, split=split, val_split=val_split, window=window, val_window=val_window, batch_size=batch_size, workers=workers, seed=seed)
    dm.setup()
    recorded = {**recipe.to_dict(), "loss": loss.to_dict(), "threads": threads}
    module = LitRegressor(model, t.name, network=network, lr=lr, rotation=rotation, seed=seed, recipe=recorded, loss=loss)
    run = Path(run_dir) if run_dir is not None else None
    if run is not None:
        run.mkdir(parents=True, exist_ok=True)
    if resume is not None and not Path(resume).is_file():
        raise TrainError(f"{resume}: no checkpoint to resume from")
    with _quiet(progress):
        trainer, ck = _trainer(
            run, epochs=epochs, max_steps=max_steps, grad_clip=grad_clip, patience=patience, validate=val_split is not None,
            accelerator=accelerator, devices=devices, precision=precision, strategy=strategy, num_nodes=num_nodes, progress=progress,
            extra=callbacks,
        )  # fmt: skip
    t0 = time.perf_counter()
    import pickle

    with _quiet(progress):
        try:  # weights_only=True: tensors and plain data only, no pickled code runs (passed explicitly, so TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD cannot override it)
            trainer.fit(module, datamodule=dm, ckpt_path=str(resume) if resume is not None else None, weights_only=True)
        except pickle.UnpicklingError as e:
            if resume is None:
                raise
            raise TrainError(f"{resume}: refused: this checkpoint holds more than tensors and plain data (e2t reads checkpoints with weights_only=True; {str(e).splitlines()[-1][:200]})") from None
    seconds = time.perf_counter() - t0
    best = ck.best_model_path or None
    best_score = float(ck.best_model_score) if ck.best_model_score is not None else None
    if run is None:
        if val_split is not None and ck.state is not None:
            model.load_state_dict(ck.state)
    elif val_split is not None and best:
        state = torch.load(best, map_location="cpu", weights_only=True)["state_dict"]
        model.load_state_dict({k.removeprefix("model."): v for k, v in state.items() if k.startswith("model.")})
    # else no validation ran (or none was asked for): the last weights
    model = model.cpu().eval()
    last = run / "checkpoints" / "last.ckpt" if run is not None else None
    return FitResult(
        model=model, task=t, losses=[float(v) for v in module.step_losses], epochs=int(trainer.current_epoch),
        seconds=seconds, windows=len(dm.train_ds), network=network, recipe=recorded, best_val_loss=best_score,
        best_path=best if run is not None else None, last_path=str(last) if last is not None and last.exists() else None,
        run_dir=str(run) if run is not None else None, is_global_zero=trainer.is_global_zero, steps=int(trainer.global_step),
    )  # fmt: skip


def score(checkpoint, store, task_name: str | None = None, *, split: str = "test", generalization: str | None = None, window: int = 10000, batch_size: int = 8, accelerator: str = "cpu", progress: bool = False):
    """The scores of a Lightning checkpoint written by `fit`, computed through
    Lightning (`Trainer.test`): the same `(per_user, summary)` as `evaluate`."""
    lightning_module()
    import lightning as L

    from e2t.models import from_description
    from e2t.store import Store, open_store

    ck = read_checkpoint(checkpoint)
    if "e2t" not in ck:
        raise TrainError(f"{checkpoint}: not a Lightning checkpoint written by e2t train")
    meta = ck["e2t"]
    name = task_name or meta["task"]
    LitRegressor, _ = _lit_classes()
    module = LitRegressor(from_description(meta["network"]), name, network=meta.get("name", ""))
    st = store if isinstance(store, Store) else open_store(store)
    module.user_of = dict(zip(st.manifest["filename"].to_list(), st.manifest["user"].to_list()))
    ds = _dataset(st, task(name), split, generalization, window, module.model.left_context, 0, jitter=False)
    with _quiet(progress):
        tr = L.Trainer(accelerator=accelerator, devices=1, logger=False, enable_progress_bar=progress, enable_model_summary=False, enable_checkpointing=False)
    with _quiet(progress):
        tr.test(module, dataloaders=_loader(ds, batch_size, EpochSampler(ds, shuffle=False), 0), ckpt_path=str(checkpoint), weights_only=True, verbose=False)
    return module.test_results


# ---------------------------------------------------------------------------
# evaluation and checkpoints


def evaluate(model, store, task_name: str, *, split: str = "test", generalization: str | None = None, window: int = 10000, batch_size: int = 8, device: str | None = None):
    """Scores of `model` on every window of `window` samples of a split (or test group,
    `generalization`): a per-user Polars frame and the summary (the metrics' mean and
    std across users, and pooled over all windows). `device`: where to run the model
    (default: where its weights are)."""
    torch = _torch()
    from e2t.store import Store, open_store

    t = task(task_name)
    st = store if isinstance(store, Store) else open_store(store)
    ds = _dataset(st, t, split, generalization, window, model.left_context, 0, jitter=False)
    user_of = dict(zip(st.manifest["filename"].to_list(), st.manifest["user"].to_list()))
    left = model.left_context
    sums: dict[str, list] = {"values": [], "abs": [], "sq": []}
    users: list[str] = []
    if device is not None:
        model = model.to(device)
    dev = next(iter(model.parameters())).device if any(True for _ in model.parameters()) else torch.device("cpu")
    model.eval()
    with torch.no_grad():
        for b in ds.batches(batch_size, shuffle=False):
            y = b[t.target][..., left:]
            pred = predict(model, torch.from_numpy(b[t.input]).to(dev), torch.from_numpy(y).to(dev)).float().cpu().numpy()
            s = window_sums(t.name, pred, y, b[t.mask][..., left:])
            for k in sums:
                sums[k].append(s[k])
            users += [user_of[n] for n in b["session"]]
    return report(t.name, users, {k: np.concatenate(v) for k, v in sums.items()})


def two_step(first, second):
    """The paper's two-step regression: an `emg2tendon` model, then a `tendon2pose`
    model on its predicted controls; score it as the `emg2pose` task."""
    _torch()
    from e2t.models.chain import Chain

    return Chain(first, second)


# ---------------------------------------------------------------------------
# experiments (python/e2t/learn/experiments/*.toml)


def experiments() -> dict[str, dict]:
    """The packaged experiment configurations, by name (`<task>-<network>`)."""
    import tomllib
    from importlib import resources

    out = {}
    for f in sorted(resources.files("e2t.learn.experiments").iterdir(), key=lambda p: p.name):
        if f.name.endswith(".toml"):
            with f.open("rb") as fh:
                out[f.name[: -len(".toml")]] = tomllib.load(fh)
    return out


def experiment(name: str) -> dict:
    exps = experiments()
    if name not in exps:
        raise TrainError(f"unknown experiment {name!r}; e2t train --list shows them: {', '.join(exps)}")
    return exps[name]


RECIPE_KEYS = tuple(f.name for f in dataclasses.fields(Recipe))


def train_network(store, task_name: str, network: str, out_dir, *, resume: bool = True, stage_seconds: float | None = None, **kwargs) -> FitResult:
    """Train `network` for `task_name` with its run directory in `out_dir` (resuming from
    its last checkpoint there when `resume` and one exists). CLDM networks are trained
    by `e2t.models.cldm.fit_stages` when that exists; `stage_seconds` bounds each of
    their stages' training time (Lightning's `max_time`); `cldm_lr`, their learning rate
    (default: the CLDM's own, the paper's 1e-4)."""
    out = Path(out_dir)
    if network.startswith("cldm"):
        from e2t.models import cldm_available

        if cldm_available():
            from e2t.models import cldm

            if hasattr(cldm, "fit_stages"):
                ck = {k: kwargs[k] for k in ("split", "batch_size", "workers", "seed", "progress") if k in kwargs}
                if kwargs.get("cldm_lr") is not None:  # the stages' own rate (the regressors' `lr` is not theirs)
                    ck["lr"] = float(kwargs["cldm_lr"])
                steps = kwargs.get("max_steps")
                if steps:
                    ck["ae_steps"] = ck["diffusion_steps"] = int(steps)
                trainer_kwargs = {k: kwargs[k] for k in ("accelerator", "devices") if k in kwargs}
                trainer_kwargs["precision"] = _precision(kwargs.get("precision"), kwargs.get("accelerator", "auto"))
                if not steps and "epochs" in kwargs:
                    trainer_kwargs["max_epochs"] = int(kwargs["epochs"])
                if stage_seconds:
                    trainer_kwargs["max_time"] = {"seconds": float(stage_seconds)}
                t0 = time.perf_counter()
                got = cldm.fit_stages(store, task_name, out, network, **ck, **trainer_kwargs)
                seconds = time.perf_counter() - t0
                if isinstance(got, FitResult):
                    return got
                model = getattr(got, "model", got)
                if isinstance(got, (str, Path)):
                    model, _ = load(got)
                diffusion = (getattr(model, "stage_report", None) or {}).get("diffusion") or {}
                # the diffusion stage's losses and epochs (one validation each); the seconds of every stage this call trained
                return FitResult(model=model, task=task(task_name), losses=list(getattr(got, "losses", [])), epochs=int(diffusion.get("validations", 0)),
                                 seconds=seconds, windows=0, network=network, steps=diffusion.get("step"))  # fmt: skip
    kwargs.pop("cldm_lr", None)
    last = out / "checkpoints" / "last.ckpt"
    return fit(store, task_name, network=network, run_dir=out, resume=last if (resume and last.is_file()) else None, **kwargs)


__all__ = [
    "EpochSampler", "FitResult", "Recipe", "TrainError", "evaluate", "experiment", "experiments", "fit", "load",
    "load_checkpoint", "predict", "save", "score", "train_network", "two_step",
]  # fmt: skip


# ---------------------------------------------------------------------------
# training as `e2t train` asks for it (e2t.cli.learn)


def train_for_cli(args, taskname: str, network: str, run_dir: Path, resume, kw: dict):
    """`e2t train`'s training: a CLDM's stages, or `fit`."""
    if network.startswith("cldm"):  # the stages in order (autoencoders, then diffusion), each resumed from run_dir
        return train_network(
            args.store, taskname, network, run_dir, split=args.split, max_steps=args.max_steps, accelerator=args.accelerator,
            devices=args.devices, precision=args.precision, progress=not args.quiet,
            **{k: kw[k] for k in ("batch_size", "workers", "seed", "epochs") if k in kw},
        )  # fmt: skip
    return fit(
        args.store, taskname, network=network, split=args.split, val_split=None if args.no_val else args.val_split,
        max_steps=args.max_steps, accelerator=args.accelerator, devices=args.devices, precision=args.precision,
        strategy=args.strategy, num_nodes=args.num_nodes, run_dir=run_dir, resume=resume, progress=not args.quiet, **kw,
    )  # fmt: skip
