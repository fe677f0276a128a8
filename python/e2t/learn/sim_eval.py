"""The paper's two-step simulation setting, scored: an emg2tendon model's predicted
controls drive MyoHand (`e2t.tendon.simulate`) from the recorded state, reset as a protocol
says (`PROTOCOLS`: at each test window's start, or once per run of valid frames, and
optionally every N seconds), and the simulated pose is scored per user as
`e2t.learn.evaluate.evaluate` scores poses.
`e2t evaluate STORE A.pt --simulate` and `e2t benchmark` use it."""

from __future__ import annotations

import sys

import numpy as np

from e2t.errors import SimulateError, TrainError


PROTOCOLS = ("window", "run")
"""How a simulation is reset to the recorded state (the paper leaves it open):
``"window"``: at the start of every test window (the windows `e2t.learn.evaluate.evaluate`
scores), and every `reset_s` seconds within it when given; ``"run"``: the model
predicts each whole run of valid frames at once, and MyoHand starts from the recorded
state at the run's first predicted frame, then every `reset_s` seconds (None: once per
run)."""


def _model_controls(pred_2k: np.ndarray, o: int, n: int) -> np.ndarray:
    """A model's (39, samples) 2 kHz output from sample `o` on -> (n, 39) controls at
    500 Hz: clipped to [0, 1], resampled, clipped again (the filter's overshoot)."""
    from e2t.tendon.resample import to_model_rate

    return np.clip(to_model_rate(np.clip(pred_2k[:, o:], 0.0, 1.0).T, 4)[:n], 0.0, 1.0)


def _simulate_spans(s, spans, reset_frames: int | None, threads):
    """`spans`: (first 2 kHz sample, samples, controls (n, 39) at 500 Hz from the first
    model frame on or after the first sample, or None for the stored controls). Each span
    simulated from the recorded state at that frame, and again every `reset_frames`
    frames. Returns per span the (20, samples) 2 kHz poses (NaN where not simulated)."""
    from e2t.tendon.simulate import simulate_session

    f = 4
    k0s, ctrls, where = [], [], []
    out = []
    for w, (start, length, c) in enumerate(spans):
        o = (-start) % f  # first sample of the span on the model grid
        k0 = (start + o) // f
        n = -(-(length - o) // f)
        if c is None:
            c = np.asarray(s.tendon.ctrl[k0 : k0 + n], dtype=np.float64)
        step = reset_frames or n
        for a in range(0, n, step):
            k0s.append(k0 + a)
            ctrls.append(c[a : a + step])
            where.append((w, o + f * a))
        out.append(np.full((20, length), np.nan))
    ups = simulate_session(s, ctrls, k0s, threads=threads, at_source=True)
    for (w, at), up in zip(where, ups):
        length = out[w].shape[1]
        m = max(0, min(length - at, len(up)))
        out[w][:, at : at + m] = up[:m].T
    return out


def evaluate_simulated(
    model, store, *, split: str = "test", generalization: str | None = None, window: int = 10000, batch_size: int = 8,
    threads: int | None = None, progress: bool = True, protocol: str = "window", reset_s: float | None = None,
):  # fmt: skip
    """The two-step simulation setting: scores, per user, of the pose MyoHand reaches
    under an emg2tendon `model`'s predicted controls, as `e2t.learn.evaluate.evaluate` scores the
    emg2pose task (angular MAE in degrees over valid samples; mean and std across users,
    and pooled).

    `protocol` (`PROTOCOLS`) ``"window"``: every window of `window` 2 kHz samples (plus
    the model's left context, the whole span inside one valid tendon run, as
    `e2t.learn.evaluate.evaluate` cuts them) is a test window, simulated from the recorded state
    at its first frame (and every `reset_s` seconds when given); ``"run"``: every valid
    tendon run whole, the model's controls for all of it, simulated from the recorded
    state at its first predicted frame and every `reset_s` seconds (None: once).
    The model's controls (its output at 2 kHz clipped to [0, 1], resampled to the
    model's 500 Hz, clipped again) drive MyoHand; the simulated pose, brought back to
    2 kHz, is scored against the recorded joint angles where the IK did not fail.
    ``model=None``: the stored (ground-truth) controls instead, which reproduce the
    stored achieved pose (the floor: the score is the tracking error of the stored run).

    Returns ``(per_user, summary)`` as `e2t.learn.evaluate.evaluate`."""
    from tqdm import tqdm

    from e2t.loader import WindowDataset
    from e2t.store import Store, open_store
    from e2t.learn.tasks import report, window_sums

    if protocol not in PROTOCOLS:
        raise SimulateError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    if reset_s is not None and not reset_s > 0:
        raise SimulateError(f"reset_s must be > 0 seconds, got {reset_s!r}")
    reset_frames = None if reset_s is None else max(1, round(reset_s * 500))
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

    def predict(emg: np.ndarray, what: str) -> np.ndarray:
        with torch.no_grad():
            pred = model(torch.from_numpy(np.ascontiguousarray(emg, dtype=np.float32)))
        pred = np.asarray(pred.detach().cpu().numpy() if hasattr(pred, "detach") else pred, dtype=np.float64)
        want = emg.shape[-1] - left
        if pred.ndim != 3 or pred.shape[1] != 39 or pred.shape[2] != want:
            raise SimulateError(f"the model gave {pred.shape} for {what} of {want} samples; the two-step simulation needs (N, 39, {want}) controls")
        if not np.all(np.isfinite(pred)):
            raise SimulateError(f"the model's controls for {what} have NaN or inf values")
        return pred

    fields = ("joint_angles", "no_ik_failure", "tendon_valid") + (("emg",) if model is not None else ())
    try:
        ds = WindowDataset(st, split, generalization, window=window + left, padding=(0, 0), fields=fields, jitter=False)
    except ValueError as e:
        raise SimulateError(str(e)) from None
    user_of = dict(zip(st.manifest["filename"].to_list(), st.manifest["user"].to_list()))
    sums: dict[str, list] = {"values": [], "abs": [], "sq": []}
    users: list[str] = []

    def add(sim, target, mask, names):
        mask = mask & np.isfinite(sim).all(axis=1)
        sm_ = window_sums("emg2pose", np.nan_to_num(sim), target, mask)
        for k in sums:
            sums[k].append(sm_[k])
        users.extend(user_of[n] for n in names)

    if protocol == "run":
        rs, ra, rl = ds.runs
        runs = [(ds.sessions[i], int(a), int(n)) for i, a, n in zip(rs, ra, rl) if n > left + 4]
        if not runs:
            raise SimulateError(f"{st.url}: no valid tendon runs longer than the model's context ({left} samples) in split {split!r}" + (f", group {generalization!r}" if generalization else ""))
        bar = tqdm(total=sum(n for *_, n in runs), unit="sample", unit_scale=True, desc="simulate", disable=not progress, dynamic_ncols=True, file=sys.stderr)
        for nm, a, n in runs:
            s = st.session(nm)
            what = f"session {nm!r}, run at sample {a}"
            c = None
            if model is not None:
                emg = np.asarray(s.emg[a : a + n], dtype=np.float32).T[None]
                pred = predict(emg, what)[0]
                o = (-(a + left)) % 4
                c = _model_controls(pred, o, -(-(n - left - o) // 4))
            (sim,) = _simulate_spans(s, [(a + left, n - left, c)], reset_frames, threads)
            target = np.asarray(s.joint_angles[a + left : a + n], dtype=np.float64).T[None]
            mask = np.asarray(s.ik_valid[a + left : a + n], dtype=bool)[None]
            o = (-(a + left)) % 4
            mask[:, :o] = False
            add(sim[None], target, mask, [nm])
            bar.update(n)
        bar.close()
        return report("emg2pose", users, {k: np.concatenate(v) for k, v in sums.items()})

    if len(ds) == 0:
        raise SimulateError(f"{st.url}: no windows of {window} samples (+{left} of context) inside valid tendon runs in split {split!r}" + (f", group {generalization!r}" if generalization else ""))
    bar = tqdm(total=len(ds), unit="window", desc="simulate", disable=not progress, dynamic_ncols=True, file=sys.stderr)
    for b in ds.batches(batch_size, shuffle=False):
        names, starts = b["session"], [int(x) + left for x in b["start"]]  # the cores' first samples
        pred = predict(b["emg"], f"windows of session {names[0]!r} at sample {starts[0]}") if model is not None else None
        target = b["joint_angles"][..., left:]
        mask = b["no_ik_failure"][..., left:] & b["tendon_valid"][..., left:]
        sim = np.full(target.shape, np.nan)
        by_session: dict[str, list[int]] = {}
        for w, nm in enumerate(names):
            by_session.setdefault(nm, []).append(w)
        for nm, ws in by_session.items():
            s = st.session(nm)
            spans = []
            for w in ws:
                o = (-starts[w]) % 4
                c = None if pred is None else _model_controls(pred[w], o, -(-(window - o) // 4))
                spans.append((starts[w], window, c))
                mask[w, :o] = False
            for w, got in zip(ws, _simulate_spans(s, spans, reset_frames, threads)):
                sim[w] = got
        add(sim, target, mask, names)
        bar.update(len(names))
    bar.close()
    return report("emg2pose", users, {k: np.concatenate(v) for k, v in sums.items()})


__all__ = ["PROTOCOLS", "evaluate_simulated"]
