"""Tendon (muscle) controls from joint angles: the MuJoCo tracking loop.

For one session: find the valid (non-IK-failure) runs, bring each run's joint angles to
the model's 500 Hz, map them to MyoHand by name (the joint map), clip to MyoHand's
ranges, and drive a simulation along them, choosing at every model step the 39 muscle
controls with a small QP (solved in Rust). The simulated pose is the "achieved" pose;
its distance to the reference is the fidelity of the controls. See docs/tendon.md.

Presets (`PRESETS`):
- ``paper``: the closed-loop method of the paper and of MyoSuite's inverse-dynamics
  tutorial, with its constants (`qfrc_scaler`, `qvel_scaler`, `tausmooth`, constraints
  off in inverse dynamics). Computed with a cheaper but equal sequence of MuJoCo calls.
- ``track``: e2t's own. One step of look-ahead makes the muscle forces of the next step
  the decision variable: inverse dynamics consistent with MuJoCo's discrete Euler step
  (implicit damping), muscle quantities at the state where the force acts, the exact
  reachable activation range as bounds, an effort term that makes the redundant solution
  unique, and MuJoCo's own activation dynamics inverted exactly for the control.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass, field

import numpy as np

from e2t.hand.myohand import JOINT_NAMES, SAMPLE_RATE, THUMB_JOINTS, JointMap, model_versions
from e2t.source.emg2pose import time_breaks, time_report
from e2t.tendon.engine import condition_run, engine, simulate_run
from e2t.tendon.params import DEFAULT_PRESET, STATUS_CODE, Params
from e2t.tendon.resample import ratio, to_times


# ---------------------------------------------------------------------------
# a session


def valid_runs(valid: np.ndarray, factor: int, min_frames: int, breaks: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Runs of valid source samples, snapped inwards to the model grid (sample indices
    that are multiples of `factor`): [(first_frame, frame_count)]. A run is also split
    between samples i and i+1 for every i in `breaks` (time holes, repeated or backwards
    timestamps: samples there are not continuous)."""
    v = np.concatenate([[False], np.asarray(valid, bool), [False]])
    edges = np.flatnonzero(np.diff(v.view(np.int8)))
    bounds = list(zip(edges[::2].tolist(), edges[1::2].tolist()))
    if breaks is not None and len(breaks):
        cut = np.asarray(breaks, dtype=np.int64) + 1  # a new run starts at sample i+1
        split = []
        for i0, i1 in bounds:
            inner = cut[(cut > i0) & (cut < i1)]
            ends = [i0, *inner.tolist(), i1]
            split += list(zip(ends[:-1], ends[1:]))
        bounds = split
    runs = []
    for i0, i1 in bounds:
        f0 = -(-int(i0) // factor)
        f1 = (int(i1) - 1) // factor + 1
        if f1 - f0 >= max(2, min_frames):
            runs.append((f0, f1 - f0))
    return runs


@dataclass
class TendonResult:
    """The tendon outputs of one session, at the model rate (500 Hz).

    Frame k is at source sample ``k * factor`` (time ``time[k]``). ``ctrl[k]`` is applied
    from frame k to k+1. Outside valid runs everything is NaN and ``valid`` is False.
    """

    time: np.ndarray  # (n,) float64
    ctrl: np.ndarray  # (n, 39)
    act: np.ndarray  # (n, 39)
    joint_angles: np.ndarray  # (n, 20) achieved pose, emg2pose order, radians
    reference: np.ndarray  # (n, 20) the clipped reference it tracked, emg2pose order
    qpos: np.ndarray  # (n, 23) full MyoHand state
    valid: np.ndarray  # (n,) bool
    status: np.ndarray  # (n,) uint8, QP_STATUS
    runs: list[dict]  # per valid run: first frame, frames, initial state
    report: dict
    params: Params
    source: dict | None = None  # the same quantities on the source timestamps, on request
    muscle_names: tuple[str, ...] = field(default=())
    qvel: np.ndarray | None = None  # (n, 23) MyoHand velocities (with qpos and act: the state of each frame)
    tracking_error: np.ndarray | None = None  # (n,) float32: the worst joint's |achieved - reference| (deg), NaN outside runs


def compute_tendons(session, preset: str = DEFAULT_PRESET, *, at_source: bool = False, joint_map: JointMap | None = None, progress=None, **params) -> TendonResult:
    """The 39 MyoHand muscle controls that reproduce a session's hand pose.

    `session`: an `e2t.Session` (or anything with ``time`` (T,) and ``joint_angles``
    (T, 20), and optionally ``ik_valid``). `preset` and keyword parameters: see `Params`.
    With `at_source`, ``result.source`` holds ctrl, act, the achieved pose and the mask on
    the session's own timestamps.
    """
    p = Params.preset_(preset, **params)
    p.check()
    jm = joint_map or JointMap.default()
    eng = engine(p)
    time = np.asarray(session.time, dtype=np.float64)
    angles = np.asarray(session.joint_angles)
    valid_src = np.asarray(session.ik_valid) if hasattr(session, "ik_valid") else np.any(angles != 0, axis=1)
    if time.ndim != 1 or angles.shape != (len(time), len(JOINT_NAMES)):
        raise ValueError(f"need time (T,) and joint_angles (T, 20), got {time.shape} and {angles.shape}")
    factor = ratio(SAMPLE_RATE, 1.0 / eng.dt)
    n = -(-len(time) // factor)
    qidx = jm.qpos_index(eng.model)
    lo, hi = eng.lo[qidx], eng.hi[qidx]
    nj = len(JOINT_NAMES)
    breaks = time_breaks(time, SAMPLE_RATE, p.time_tolerance)
    # per-joint weights of the track QP's force fit (hinge joints: qpos address = dof address)
    base_w = np.ones(eng.nv)
    base_w[np.setdiff1d(np.arange(eng.nv), qidx)] = p.wrist_weight
    weighted = p.preset != "paper" and (p.wrist_weight != 1.0 or p.limit_weight != 1.0)

    out_q = np.full((n, eng.nq), np.nan)
    out_v = np.full((n, eng.nv), np.nan)
    out_ctrl = np.full((n, eng.nu), np.nan)
    out_act = np.full((n, eng.nu), np.nan)
    out_ref = np.full((n, nj), np.nan)
    status = np.zeros(n, dtype=np.uint8)
    iters = np.zeros(n, dtype=np.int32)
    outside = np.zeros((n, nj), dtype=bool)
    noise_sq, noise_n = np.zeros(nj), 0
    outliers, removed_sq = np.zeros(nj, dtype=np.int64), np.zeros(nj)
    runs = []
    min_frames = int(np.ceil(p.min_run_seconds / eng.dt))
    for f0, count in valid_runs(valid_src, factor, min_frames, breaks):
        i0 = f0 * factor
        i1 = min(len(time), (f0 + count - 1) * factor + 1)
        c = condition_run(jm.to_myohand(angles[i0:i1]), count, factor, p, lo, hi)
        sl = slice(f0, f0 + count)
        outside[sl] = c.outside
        if np.all(np.isfinite(c.noise)):
            noise_sq += c.noise**2 * (i1 - i0)
            noise_n += i1 - i0
        outliers += c.outliers
        removed_sq += c.removed_sq
        ref = np.zeros((count, eng.nq))
        ref[:, qidx] = c.ref
        weights = None
        if weighted:
            weights = np.tile(base_w, (count, 1))
            if p.limit_weight != 1.0:
                w = weights[:, qidx]
                w[c.limited] = p.limit_weight
                weights[:, qidx] = w
        r = simulate_run(eng, ref, weights)
        out_q[sl], out_ctrl[sl], out_act[sl], out_v[sl] = r.qpos, r.ctrl, r.act, r.qvel
        out_ref[sl] = jm.to_emg2pose(c.ref)
        status[sl], iters[sl] = r.status, r.iterations
        runs.append({"first_frame": f0, "frames": count, "qpos": r.qpos[0].tolist(), "qvel": r.qvel[0].tolist(), "act": r.act[0].tolist()})
        if progress is not None:
            progress(count)
    valid = np.zeros(n, dtype=bool)
    for run in runs:
        valid[run["first_frame"] : run["first_frame"] + run["frames"]] = True
    achieved = np.full((n, nj), np.nan)
    achieved[valid] = jm.to_emg2pose(out_q[valid][:, qidx])
    tracking_error = np.full(n, np.nan, dtype=np.float32)
    tracking_error[valid] = np.degrees(np.max(np.abs(achieved[valid] - out_ref[valid]), axis=1))
    t_model = time[::factor][:n]  # frame k is at source sample k*factor
    report = fidelity_report(achieved, out_ref, valid, status, outside.any(axis=1), iters)
    vf = max(int(valid.sum()), 1)
    report["out_of_range"] = {
        "fraction": {j: float(outside[valid, k].sum() / vf) for k, j in enumerate(JOINT_NAMES)},
        "seconds": {j: float(outside[valid, k].sum() * eng.dt) for k, j in enumerate(JOINT_NAMES)},
        "any_fraction": float(outside[valid].any(axis=1).sum() / vf),
    }
    report["conditioning"] = {
        "on": bool(p.condition),
        "noise_deg": {j: (float(np.degrees(np.sqrt(noise_sq[k] / noise_n))) if noise_n else None) for k, j in enumerate(JOINT_NAMES)},
        "outliers": {j: int(outliers[k]) for k, j in enumerate(JOINT_NAMES)},
        "removed_rms_deg": {j: float(np.degrees(np.sqrt(removed_sq[k] / vf))) for k, j in enumerate(JOINT_NAMES)},
    }
    report["time"] = time_report(time, SAMPLE_RATE, p.time_tolerance)
    report["tracking_error_deg"] = {
        "median": float(np.median(tracking_error[valid])) if valid.any() else None,
        "p99": float(np.percentile(tracking_error[valid], 99)) if valid.any() else None,
        "max": float(np.max(tracking_error[valid])) if valid.any() else None,
    }
    report["model"] = {
        "versions": model_versions(),
        "platform": platform.platform(),
        "changed": eng.changed,
        "joint_map": {**jm.to_dict(provenance=False), "digest": jm.digest()},
        "timestep": eng.dt,
        "factor": factor,
    }
    result = TendonResult(
        time=t_model,
        ctrl=out_ctrl,
        act=out_act,
        joint_angles=achieved,
        reference=out_ref,
        qpos=out_q,
        valid=valid,
        status=status,
        runs=runs,
        report=report,
        params=p,
        muscle_names=tuple(eng.model.actuator(i).name for i in range(eng.nu)),
        qvel=out_v,
        tracking_error=tracking_error,
    )
    if at_source:
        result.source = to_source(result, time)
    return result


def to_source(result: TendonResult, time: np.ndarray) -> dict:
    """ctrl, act and the achieved pose on the source timestamps (band-limited
    interpolation within each run; NaN and ``valid=False`` outside runs)."""
    n_src = len(time)
    out = {k: np.full((n_src, w), np.nan, dtype=np.float32) for k, w in (("ctrl", result.ctrl.shape[1]), ("act", result.act.shape[1]), ("joint_angles", result.joint_angles.shape[1]))}
    valid = np.zeros(n_src, dtype=bool)
    factor = result.report["model"]["factor"]
    rate = SAMPLE_RATE / factor
    for run in result.runs:
        f0, count = run["first_frame"], run["frames"]
        i0, i1 = f0 * factor, min(n_src, (f0 + count - 1) * factor + 1)
        t = time[i0:i1]
        for k in out:
            y = getattr(result, k)[f0 : f0 + count]
            out[k][i0:i1] = to_times(y, time[i0], rate, t)
        valid[i0:i1] = True
    out["ctrl"] = np.clip(out["ctrl"], 0, 1, out=out["ctrl"], where=valid[:, None])
    out["act"] = np.clip(out["act"], 0, 1, out=out["act"], where=valid[:, None])
    out["valid"] = valid
    out["time"] = time
    return out


def fidelity_report(achieved, reference, valid, status, clipped, iterations) -> dict:
    """How well the controls reproduce the pose: per-joint RMS and max tracking error in
    degrees over the valid frames (the thumb separately), clipped frames, failed solves."""
    err = np.degrees(achieved[valid] - reference[valid]) if valid.any() else np.zeros((0, len(JOINT_NAMES)))
    rms = np.sqrt(np.mean(err**2, axis=0)) if len(err) else np.full(len(JOINT_NAMES), np.nan)
    mx = np.max(np.abs(err), axis=0) if len(err) else np.full(len(JOINT_NAMES), np.nan)
    thumb = list(THUMB_JOINTS)
    fingers = [i for i in range(len(JOINT_NAMES)) if i not in thumb]
    solved = valid & (status != STATUS_CODE["final"])
    failed = int(np.sum(status[solved] == STATUS_CODE["failed"]))
    maxit = int(np.sum(status[solved] == STATUS_CODE["max_iterations"]))

    def _f(x):
        return float(x) if np.isfinite(x) else None

    return {
        "frames": int(len(valid)),
        "valid_frames": int(valid.sum()),
        "valid_fraction": float(valid.mean()) if len(valid) else 0.0,
        "rms_deg": {n: _f(v) for n, v in zip(JOINT_NAMES, rms)},
        "max_deg": {n: _f(v) for n, v in zip(JOINT_NAMES, mx)},
        "rms_deg_median": _f(np.median(rms)) if len(err) else None,
        "rms_deg_max": _f(np.max(rms)) if len(err) else None,
        "thumb_rms_deg_max": _f(np.max(rms[thumb])) if len(err) else None,
        "fingers_rms_deg_max": _f(np.max(rms[fingers])) if len(err) else None,
        "clipped_fraction": float(clipped[valid].mean()) if valid.any() else 0.0,
        "solves": int(solved.sum()),
        "failed_solves": failed,
        "max_iteration_solves": maxit,
        "mean_iterations": float(iterations[solved].mean()) if solved.any() else 0.0,
    }
