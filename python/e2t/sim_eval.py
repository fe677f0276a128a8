"""The paper's two-step simulation setting, scored: an emg2tendon model's predicted
controls drive MyoHand (`e2t.simulate`) from the recorded state at each test window's
start, and the simulated pose is scored per user as `e2t.train.evaluate` scores poses.
`e2t evaluate STORE A.pt --simulate` and `e2t benchmark` use it."""

from __future__ import annotations

import sys

import numpy as np

from e2t.errors import TrainError
from e2t.simulate import SimulateError, simulate_session


def evaluate_simulated(model, store, *, split: str = "test", generalization: str | None = None, window: int = 10000, batch_size: int = 8, threads: int | None = None, progress: bool = True):
    """The two-step simulation setting: scores, per user, of the pose MyoHand reaches
    under an emg2tendon `model`'s predicted controls, as `e2t.train.evaluate` scores the
    emg2pose task (angular MAE in degrees over valid samples; mean and std across users,
    and pooled).

    Every window of `window` 2 kHz samples of the split (or test group) inside a valid
    tendon run is a test window: the model's controls for it (its output at 2 kHz
    clipped to [0, 1], resampled to the model's 500 Hz, clipped again) drive MyoHand from the recorded
    state at the window's first frame; the simulated pose, brought back to 2 kHz, is
    scored against the recorded joint angles where the IK did not fail.
    ``model=None``: the stored (ground-truth) controls instead, which reproduce the
    stored achieved pose (so the score is the tracking error of the stored run).

    Returns ``(per_user, summary)`` as `e2t.train.evaluate`."""
    from tqdm import tqdm

    from e2t.loader import WindowDataset
    from e2t.resample import to_model_rate
    from e2t.store import Store, open_store
    from e2t.tasks import report, window_sums

    st = store if isinstance(store, Store) else open_store(store)
    torch = None
    left = 0
    if model is not None:
        try:
            import torch
        except ImportError:
            raise TrainError("scoring a model needs PyTorch, which is not installed: pip install torch (or e2t[models])") from None
        left = int(getattr(model, "left_context", 0))
        if getattr(model, "out_channels", 39) != 39:
            raise SimulateError(f"the two-step simulation needs an emg2tendon model (39 controls out), this one gives {model.out_channels}")
        model.eval()
    fields = ("joint_angles", "no_ik_failure", "tendon_valid") + (("emg",) if model is not None else ())
    try:
        ds = WindowDataset(st, split, generalization, window=window, padding=(left, 0), fields=fields, jitter=False)
    except ValueError as e:
        raise SimulateError(str(e)) from None
    if len(ds) == 0:
        raise SimulateError(f"{st.url}: no windows of {window} samples inside valid tendon runs in split {split!r}" + (f", group {generalization!r}" if generalization else ""))
    user_of = dict(zip(st.manifest["filename"].to_list(), st.manifest["user"].to_list()))
    f = 4
    sums: dict[str, list] = {"values": [], "abs": [], "sq": []}
    users: list[str] = []
    bar = tqdm(total=len(ds), unit="window", desc="simulate", disable=not progress, dynamic_ncols=True, file=sys.stderr)
    for b in ds.batches(batch_size, shuffle=False):
        names, starts = b["session"], [int(s) for s in b["start"]]
        if model is not None:
            with torch.no_grad():
                pred = model(torch.from_numpy(b["emg"]))
            pred = np.asarray(pred.detach().cpu().numpy() if hasattr(pred, "detach") else pred, dtype=np.float64)
            if pred.ndim != 3 or pred.shape[1] != 39 or pred.shape[2] != window:
                raise SimulateError(f"the model gave {pred.shape} for windows of {window} samples; the two-step simulation needs (N, 39, {window}) controls")
        target = b["joint_angles"][..., left:]
        mask = b["no_ik_failure"][..., left:] & b["tendon_valid"][..., left:]
        sim = np.full(target.shape, np.nan)
        by_session: dict[str, list[int]] = {}
        for w, nm in enumerate(names):
            by_session.setdefault(nm, []).append(w)
        for nm, ws in by_session.items():
            s = st.session(nm)
            k0s, ctrls, offs = [], [], []
            for w in ws:
                o = (-starts[w]) % f  # first sample of the window on the model grid
                k0 = (starts[w] + o) // f
                n = -(-(window - o) // f)
                if model is None:
                    c = np.asarray(s.tendon.ctrl[k0 : k0 + n], dtype=np.float64)
                else:
                    # clipped to [0, 1], resampled, clipped again (the filter's overshoot)
                    c = np.clip(to_model_rate(np.clip(pred[w][:, o:], 0.0, 1.0).T, f)[:n], 0.0, 1.0)
                    if not np.all(np.isfinite(c)):
                        raise SimulateError(f"the model's controls for session {nm!r} at sample {starts[w]} have NaN or inf values")
                k0s.append(k0)
                ctrls.append(c)
                offs.append(o)
            ups = simulate_session(s, ctrls, k0s, threads=threads, at_source=True)
            for w, o, up in zip(ws, offs, ups):
                m = min(window - o, len(up))
                sim[w, :, o : o + m] = up[:m].T
                mask[w, :o] = False
        mask &= np.isfinite(sim).all(axis=1)
        sm_ = window_sums("emg2pose", np.nan_to_num(sim), target, mask)
        for k in sums:
            sums[k].append(sm_[k])
        users += [user_of[n] for n in names]
        bar.update(len(names))
    bar.close()
    return report("emg2pose", users, {k: np.concatenate(v) for k, v in sums.items()})


__all__ = ["evaluate_simulated"]
