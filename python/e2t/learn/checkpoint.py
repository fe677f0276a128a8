"""e2t's model checkpoints, read and written without Lightning: `save` (format
e2t-model/2: the weights, the task, the network's description and name, the recipe, the
best validation loss), `load_checkpoint` (that format, e2t-model/1, or a Lightning
checkpoint written by `e2t.learn.fit.fit`), always with ``weights_only=True`` and
only from a regular file, and the network checked against its task. Training and
scoring (`e2t.learn.fit`, `e2t.learn.evaluate`) and live decoding (`e2t.stream`) read
checkpoints here."""

from __future__ import annotations

import os
from pathlib import Path

from e2t.errors import TrainError
from e2t.learn.tasks import task

FORMAT = "e2t-model/2"  # adds the network's name, the recipe and the validation loss to e2t-model/1
FORMATS = ("e2t-model/1", FORMAT)


def _torch():
    try:
        import torch
    except ImportError:
        raise TrainError("checkpoints need PyTorch, which is not installed: pip install torch (or e2t[models])") from None
    return torch


def save(result_or_model, path, task_name: str | None = None, *, network: str | None = None, recipe: dict | None = None, val_loss: float | None = None) -> Path:
    """A checkpoint (format e2t-model/2): the weights, the task, the network's
    configuration and name, the recipe and the best validation loss. Written to a
    temporary file and renamed, so a killed run leaves no partial checkpoint."""
    torch = _torch()
    model = getattr(result_or_model, "model", result_or_model)
    name = task_name or result_or_model.task.name
    path = Path(path)
    from e2t.models import describe

    t = task(name)
    if (getattr(model, "in_channels", None), getattr(model, "out_channels", None)) != (t.in_channels, t.out_channels):
        raise TrainError(f"{path}: a network of {getattr(model, 'in_channels', '?')} -> {getattr(model, 'out_channels', '?')} channels cannot be saved as task {t.name!r} ({t.in_channels} -> {t.out_channels})")
    ck = {
        "format": FORMAT, "task": name, "network": describe(model), "state": model.state_dict(),
        "name": network or getattr(result_or_model, "network", ""), "recipe": recipe or getattr(result_or_model, "recipe", {}),
        "val_loss": val_loss if val_loss is not None else getattr(result_or_model, "best_val_loss", None),
    }  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(ck, tmp)
    os.replace(tmp, path)
    return path


def read_checkpoint(path) -> dict:
    """The raw contents of a checkpoint file (e2t's or Lightning's `.ckpt`), read with `weights_only=True`."""
    torch = _torch()
    import pickle

    from e2t.regular import open_regular

    try:
        f = open_regular(path)
    except OSError as e:  # missing, not a regular file (NotRegular), no permission
        raise TrainError(f"{path}: cannot read the checkpoint: {e.strerror or e}") from None
    with f:
        try:
            ck = torch.load(f, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, ValueError, EOFError, pickle.UnpicklingError) as e:
            raise TrainError(f"{path}: not a readable checkpoint ({e})") from None
    if not isinstance(ck, dict):
        raise TrainError(f"{path}: not an e2t model checkpoint")
    return ck


def model_checkpoint_meta(path) -> dict | None:
    """The metadata (task, network description and name, recipe) of an e2t model
    checkpoint (`save`'s, e2t-model/1 or /2: e2t train's -o, e2t import-emg2pose's), or
    None for another checkpoint (a Lightning run's)."""
    ck = read_checkpoint(path)
    return {k: v for k, v in ck.items() if k != "state"} if ck.get("format") in FORMATS else None


def load_checkpoint(path) -> tuple[object, dict]:
    """(model, metadata) from an e2t checkpoint (`save`, formats e2t-model/1 and /2) or
    a Lightning checkpoint written by `fit`; metadata has the task, the network's name
    and the recipe when known. Needs no Lightning."""
    from e2t.models import from_description

    ck = read_checkpoint(path)
    if "e2t" in ck and "state_dict" in ck:  # Lightning's, with e2t's description
        meta = dict(ck["e2t"])
        state = {k.removeprefix("model."): v for k, v in ck["state_dict"].items() if k.startswith("model.")}
    elif ck.get("format") in FORMATS:
        meta = {k: v for k, v in ck.items() if k != "state"}
        state = ck["state"]
    else:
        raise TrainError(f"{path}: not an e2t model checkpoint")
    try:
        t = task(meta["task"])
        model = from_description(meta["network"])
        model.load_state_dict(state)
    except (KeyError, ValueError, RuntimeError) as e:
        raise TrainError(f"{path}: the checkpoint does not describe a network e2t builds ({e})") from None
    got = (getattr(model, "in_channels", None), getattr(model, "out_channels", None))
    if got != (t.in_channels, t.out_channels):
        raise TrainError(
            f"{path}: labelled task {t.name!r} ({t.input} -> {t.target}: {t.in_channels} -> {t.out_channels} channels), "
            f"but its network maps {got[0]} -> {got[1]} channels: a mislabelled checkpoint, refused"
        )
    model.eval()
    return model, meta


def load(path):
    """(model, task name) from a checkpoint written by `save` or by `fit` (Lightning)."""
    model, meta = load_checkpoint(path)
    return model, meta["task"]


__all__ = ["FORMAT", "FORMATS", "load", "load_checkpoint", "model_checkpoint_meta", "read_checkpoint", "save"]
