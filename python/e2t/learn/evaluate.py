"""Scoring trained networks: `evaluate` scores a model per user on a split or test group
(`e2t.learn.tasks.report`), `score` does the same for a Lightning checkpoint of
`e2t.learn.fit.fit` through Lightning (`Trainer.test`; the two agree), `two_step`
chains an emg2tendon and a tendon2pose model (the paper's two-step regression, scored
as emg2pose), and `predict` runs a model, giving a tracking network the true initial
pose it starts from."""

from __future__ import annotations

import numpy as np

from e2t.errors import TrainError
from e2t.learn.checkpoint import read_checkpoint
from e2t.learn.data import EpochSampler, dataset, loader
from e2t.learn.lightning import lightning_module, lit_classes, predict, quiet, torch_module
from e2t.learn.losses import initial_pose_mask
from e2t.learn.tasks import report, task, window_sums


def evaluate(model, store, task_name: str, *, split: str = "test", generalization: str | None = None, window: int = 10000, batch_size: int = 8, device: str | None = None, tile: bool = True):
    """Scores of `model` on every window of `window` samples of a split (or test group,
    `generalization`): a per-user Polars frame and the summary (the metrics' mean and
    std across users, and pooled over all windows). `tile` (default, emg2pose's
    `test_analysis.py`): the windows step by `window`, their context overlapping the
    window before, so the scored samples tile every valid run after its first left
    context; False: they step by the whole span, context included (e2t's earlier
    windows: the context of each span unscored). `device`: where to run the model
    (default: where its weights are)."""
    torch = torch_module()
    from e2t.store import Store, open_store

    t = task(task_name)
    st = store if isinstance(store, Store) else open_store(store)
    ds = dataset(st, t, split, generalization, window, model.left_context, 0, jitter=False, tile=tile)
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
            s = window_sums(t.name, pred, y, initial_pose_mask(b[t.mask][..., left:], bool(getattr(model, "needs_initial_pose", False))))
            for k in sums:
                sums[k].append(s[k])
            users += [user_of[n] for n in b["session"]]
    return report(t.name, users, {k: np.concatenate(v) for k, v in sums.items()})


def two_step(first, second):
    """The paper's two-step regression: an `emg2tendon` model, then a `tendon2pose`
    model on its predicted controls; score it as the `emg2pose` task."""
    torch_module()
    from e2t.models.chain import Chain

    return Chain(first, second)


def score(checkpoint, store, task_name: str | None = None, *, split: str = "test", generalization: str | None = None, window: int = 10000, batch_size: int = 8, accelerator: str = "cpu", progress: bool = False, tile: bool = True):
    """The scores of a Lightning checkpoint written by `e2t.learn.fit.fit`, computed through
    Lightning (`Trainer.test`): the same `(per_user, summary)` as `evaluate` (`tile`: its)."""
    L = lightning_module()

    from e2t.models import from_description
    from e2t.store import Store, open_store

    ck = read_checkpoint(checkpoint)
    if "e2t" not in ck:
        raise TrainError(f"{checkpoint}: not a Lightning checkpoint written by e2t train")
    meta = ck["e2t"]
    name = task_name or meta["task"]
    LitRegressor, _ = lit_classes()
    module = LitRegressor(from_description(meta["network"]), name, network=meta.get("name", ""))
    st = store if isinstance(store, Store) else open_store(store)
    module.user_of = dict(zip(st.manifest["filename"].to_list(), st.manifest["user"].to_list()))
    ds = dataset(st, task(name), split, generalization, window, module.model.left_context, 0, jitter=False, tile=tile)
    with quiet(progress):
        tr = L.Trainer(accelerator=accelerator, devices=1, logger=False, enable_progress_bar=progress, enable_model_summary=False, enable_checkpointing=False)
    with quiet(progress):
        tr.test(module, dataloaders=loader(ds, batch_size, EpochSampler(ds, shuffle=False), 0), ckpt_path=str(checkpoint), weights_only=True, verbose=False)
    return module.test_results


__all__ = ["evaluate", "predict", "score", "two_step"]
