"""Training the benchmark regressors from an e2t store (PyTorch Lightning), and any
network of the benchmark in its run directory (`train_network`).

`fit` trains one of `e2t.models`' networks for a task of `e2t.learn.tasks` with emg2pose's
recipe (`Recipe`): Adam at 1e-3, batches of 64 windows of the target length plus the
network's left context, validation windows of 10,000 samples plus context every epoch,
gradient norm clipped to 1, emg2pose's rotation augmentation of the 16 electrodes
(train only), the best checkpoint by validation loss and the last one, early stopping
after 50 epochs without improvement, at most 500 epochs, a learning-rate monitor,
CSV and TensorBoard logs. The networks stay plain `torch.nn` modules; `LitRegressor`
and `WindowDataModule` (`e2t.learn.lightning`) wrap them. Loss and metrics count only
the task's valid samples (`e2t.learn.losses`); the same loss is `val_loss`, which picks
the best checkpoint and stops early. A window, training or validation, is emg2pose's:
its whole span, the network's left context included, lies in one run of valid frames
(IK-valid; for tendon tasks tendon-valid; `e2t.learn.data`).

Windows are sharded by rank (`e2t.learn.data.EpochSampler`), so a multi-GPU or
multi-node run is Lightning's flags (`devices`, `num_nodes`, `strategy`). Every training
step's randomness (dropout, the rotation) is seeded by (seed, step, rank) and the window
order by (seed, epoch), so a run resumed from its last checkpoint repeats an
uninterrupted one. ``last.ckpt`` is written at every epoch's end and after the step that
reaches max_steps, with the loader's position in the epoch (`e2t.learn.data.loader`'s
`state_dict`), so a run stopped mid-epoch resumes mid-epoch.

`train_network` trains a network in its run directory, resuming from the last
checkpoint there: a regressor by `fit`, a CLDM by its stages
(`e2t.learn.cldm_stages.fit_stages`) on the same trainer. Checkpoints: `e2t.learn.checkpoint`;
scores: `e2t.learn.evaluate`.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from e2t.errors import TrainError
from e2t.learn.checkpoint import load_checkpoint, model_checkpoint_meta
from e2t.learn.data import MEAN_START_SESSIONS, training_mean
from e2t.learn.lightning import lightning_module, lit_classes, quiet, torch_module, trainer
from e2t.learn.losses import loss_for
from e2t.learn.tasks import Task, task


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
        """The recipe as a plain dict (what a checkpoint records)."""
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


RECIPE_KEYS = tuple(f.name for f in dataclasses.fields(Recipe))
"""The settings of a `Recipe` (what an experiment file or a flag may set)."""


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
    Lightning checkpoint of an earlier run to continue, or an e2t model checkpoint
    (`e2t.learn.checkpoint.save`'s: e2t train's model, e2t import-emg2pose's) to
    fine-tune: its weights (of this network and task), a fresh optimizer, no mean start. `accelerator`, `devices`, `precision`
    ("auto": bf16-mixed on GPUs, 32-bit otherwise), `strategy`, `num_nodes`:
    Lightning's; `callbacks`: more Lightning callbacks. `control_loss`,
    `fingertip_weight`, `emg2pose`: the loss (`loss_for`; what it is goes into the
    recipe's ``loss`` and, without a progress bar hidden, onto stderr). Returns the best
    model (by validation loss) and every step's loss."""
    torch = torch_module()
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
    start = None  # an e2t model checkpoint to fine-tune from
    if resume is not None and Path(resume).is_file() and _is_model_checkpoint(resume):
        start, resume = resume, None
        _start_from(model, start, network, t)
    if output_init not in ("mean", "default"):
        raise TrainError(f"output_init must be 'mean' or 'default', got {output_init!r}")
    recipe = Recipe(
        window=window, val_window=val_window, batch_size=batch_size, lr=lr, grad_clip=grad_clip, rotation=rotation, epochs=epochs,
        patience=patience, workers=workers, seed=seed, control_loss=control_loss, fingertip_weight=fingertip_weight, emg2pose=emg2pose,
        output_init=output_init,
    )  # fmt: skip
    if output_init == "mean" and resume is None and start is None and getattr(model, "starts_at_mean", False):
        model.init_output(training_mean(store, t.target, split, sessions=MEAN_START_SESSIONS))
    loss = loss_for(t, control_loss=control_loss, fingertip_weight=fingertip_weight, emg2pose=emg2pose)
    if progress:
        import sys

        print(f"{t.name} {network}: loss {loss.note}", file=sys.stderr)
    LitRegressor, WindowDataModule = lit_classes()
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
    with quiet(progress):
        tr, ck = trainer(
            run, epochs=epochs, max_steps=max_steps, grad_clip=grad_clip, patience=patience, validate=val_split is not None,
            accelerator=accelerator, devices=devices, precision=precision, strategy=strategy, num_nodes=num_nodes, progress=progress,
            extra=callbacks,
        )  # fmt: skip
    t0 = time.perf_counter()
    import pickle

    with quiet(progress):
        try:  # weights_only=True: tensors and plain data only, no pickled code runs (passed explicitly, so TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD cannot override it)
            tr.fit(module, datamodule=dm, ckpt_path=str(resume) if resume is not None else None, weights_only=True)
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
        model=model, task=t, losses=[float(v) for v in module.step_losses], epochs=int(tr.current_epoch),
        seconds=seconds, windows=len(dm.train_ds), network=network, recipe=recorded, best_val_loss=best_score,
        best_path=best if run is not None else None, last_path=str(last) if last is not None and last.exists() else None,
        run_dir=str(run) if run is not None else None, is_global_zero=tr.is_global_zero, steps=int(tr.global_step),
    )  # fmt: skip


def _is_model_checkpoint(path) -> bool:
    try:
        return model_checkpoint_meta(path) is not None
    except TrainError:  # not one of e2t's model files: Lightning reads (or refuses) it
        return False


def _start_from(model, path, network: str, t: Task) -> None:
    """`model` given the weights of the e2t model checkpoint `path`, which must be of
    the same network (its description) and task."""
    from e2t.models import describe

    src, meta = load_checkpoint(path)
    if meta.get("task") != t.name:
        raise TrainError(f"{path}: a {meta.get('task')} model; this run trains {t.name}")
    if describe(src) != describe(model):
        raise TrainError(f"{path}: its network ({meta.get('name') or src.__class__.__name__}) is not {network} as e2t builds it: pass --network {meta.get('name') or '?'}")
    model.load_state_dict(src.state_dict())


def train_network(store, task_name: str, network: str, out_dir, *, resume: bool = True, stage_seconds: float | None = None, **kwargs) -> FitResult:
    """Train `network` for `task_name` with its run directory in `out_dir` (resuming from
    its last checkpoint there when `resume` and one exists). CLDM networks are trained
    by their stages (`e2t.learn.cldm_stages.fit_stages`, each resumed from its file in
    `out_dir`) when the CLDM is installed; `stage_seconds` bounds each of their stages'
    training time (Lightning's `max_time`); `cldm_lr`, their learning rate (default: the
    CLDM's own, the paper's 1e-4)."""
    out = Path(out_dir)
    if network.startswith("cldm"):
        from e2t.models import cldm_available

        if cldm_available():
            return _train_stages(store, task_name, network, out, stage_seconds, kwargs)
    kwargs.pop("cldm_lr", None)
    last = out / "checkpoints" / "last.ckpt"
    return fit(store, task_name, network=network, run_dir=out, resume=last if (resume and last.is_file()) else None, **kwargs)


def _train_stages(store, task_name: str, network: str, out: Path, stage_seconds: float | None, kwargs: dict) -> FitResult:
    """`train_network` for a CLDM: the regressors' settings that the stages share (split,
    batch, workers, seed, progress; `max_steps` caps each stage, else `epochs` bounds
    it), the device settings, and the precision as the regressors resolve it."""
    from e2t.learn import cldm_stages

    ck = {k: kwargs[k] for k in ("split", "batch_size", "workers", "seed", "progress") if k in kwargs}
    if kwargs.get("cldm_lr") is not None:  # the stages' own rate (the regressors' `lr` is not theirs)
        ck["lr"] = float(kwargs["cldm_lr"])
    steps = kwargs.get("max_steps")
    if steps:
        ck["ae_steps"] = ck["diffusion_steps"] = int(steps)
    trainer_kwargs = {k: kwargs[k] for k in ("accelerator", "devices") if k in kwargs}
    trainer_kwargs["precision"] = kwargs.get("precision")  # None / "auto": bf16-mixed on GPUs, as the regressors train
    if not steps and "epochs" in kwargs:
        trainer_kwargs["max_epochs"] = int(kwargs["epochs"])
    if stage_seconds:
        trainer_kwargs["max_time"] = {"seconds": float(stage_seconds)}
    t0 = time.perf_counter()
    model = cldm_stages.fit_stages(store, task_name, out, network, **ck, **trainer_kwargs)
    seconds = time.perf_counter() - t0
    diffusion = (getattr(model, "stage_report", None) or {}).get("diffusion") or {}
    # the diffusion stage's losses and epochs (one validation each); the seconds of every stage this call trained
    return FitResult(model=model, task=task(task_name), losses=list(getattr(model, "losses", [])), epochs=int(diffusion.get("validations", 0)),
                     seconds=seconds, windows=0, network=network, steps=diffusion.get("step"))  # fmt: skip


__all__ = ["RECIPE_KEYS", "FitResult", "Recipe", "fit", "train_network"]
