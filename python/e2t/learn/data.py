"""The training windows: datasets, their epoch order and loaders (both trainers: the
regressors' `e2t.learn.fit` and the CLDM's stages, `e2t.learn.cldm_stages`).

`dataset` cuts a task's windows as emg2pose does; `EpochSampler` orders one epoch's
windows, shuffled by (seed, epoch) and dealt out by rank; `loader` is a DataLoader in
that order which, given the run's progress, resumes mid-epoch; `training_mean` is a
field's mean over the training split (the networks' start, the benchmark's reference
row). Nothing here imports torch until a loader is made.
"""

from __future__ import annotations

import numpy as np

from e2t.errors import TrainError
from e2t.learn.tasks import Task

MEAN_START_SESSIONS = 64
"""Training sessions the mean start (`e2t.learn.fit.Recipe.output_init`) averages: an
initialisation needs no more, and a full dataset's joint angles are hundreds of GB."""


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


def dataset(store, t: Task, split, generalization, window: int, left: int, seed: int, jitter: bool, storage_options=None, info: bool = True, tile: bool = False):
    """The windows of a task, as emg2pose cuts them: `left + window` samples whose whole
    span (context included) lies in one valid run; the first `left` are the network's
    context. Spans step by their whole length, or with `tile` by `window` (emg2pose's
    `test_analysis.py`: the spans overlap by the context, and their scored samples tile
    every run after its first `left`). `info=False`: without their session names and
    offsets (training needs none; fewer objects through DataLoader workers). A window's
    ``start`` is its span's first sample."""
    from e2t.loader import WindowDataset

    try:
        ds = WindowDataset(
            store, split, generalization, window=window + left, stride=window if tile else None, padding=(0, 0), jitter=jitter, seed=seed,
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
    Lightning) also moves the dataset's jitter to that epoch (a dataset without
    ``jitter``, such as a `torch.utils.data.Subset`, has none to move)."""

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
        if getattr(self.ds, "jitter", False) and self.ds.epoch != self.epoch:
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
    keys). A dataset without `__getitems__` is read window by window."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitems__(self, keys):
        epoch = keys[0][0]
        if getattr(self.ds, "jitter", False) and self.ds.epoch != epoch:
            self.ds.set_epoch(epoch)
        many = getattr(self.ds, "__getitems__", None)
        return many([i for _, i in keys]) if many is not None else [self.ds[i] for _, i in keys]

    def __getitem__(self, key):
        return self.__getitems__([key])[0]


def loader(ds, batch_size: int, sampler, workers: int, pin: bool = False, progress=None, *, drop_last: bool = False, persistent: bool = True):
    """A DataLoader of `ds` in `sampler`'s order (an `EpochSampler`), `workers` spawned
    processes (kept from epoch to epoch when `persistent`), the last short batch left
    out when `drop_last`. With `progress` (a function giving the batches trained so far,
    all epochs), one Lightning saves and restores in its checkpoints (`state_dict` /
    `load_state_dict`), so a run resumed mid-epoch goes on with the windows it had not
    trained on."""
    from torch.utils.data import DataLoader

    kw = dict(batch_size=batch_size, sampler=sampler, num_workers=workers, pin_memory=pin, drop_last=drop_last,
              multiprocessing_context="spawn" if workers else None, persistent_workers=persistent and bool(workers))  # fmt: skip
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


__all__ = ["MEAN_START_SESSIONS", "EpochSampler", "dataset", "loader", "training_mean"]
