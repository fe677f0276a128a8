"""MyoHand driven along one valid run: the model once per process with the steppers of
a preset (`Engine`, `engine`), one run tracked (`simulate_run`: the paper's closed loop or
e2t's look-ahead), the reference conditioned for it (`condition_run`), stored controls
replayed (`replay`), and the rounding of the controls (`quantizer`)."""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass

import numpy as np

import e2t._core as _core
from e2t.hand.myohand import SAMPLE_RATE, load_model
from e2t.tendon.params import OUT_OF_RANGE_DEG, STATUS_CODE, Params
from e2t.tendon.resample import to_model_rate


# ---------------------------------------------------------------------------
# the model, once per process


class Engine:
    """MyoHand with the parameters a preset changes, its MjData and the Rust steppers."""

    def __init__(self, params: Params):
        import mujoco

        self.mj = mujoco
        self.params = params
        self.model = copy.copy(load_model(params.hand))
        m = self.model
        m.actuator_dynprm[:, 2] = params.tausmooth
        self.changed = {"actuator_dynprm[:, 2] (tausmooth)": params.tausmooth, "hand": params.hand}
        self.data = mujoco.MjData(m)
        self.probe = mujoco.MjData(m)
        self.dt = float(m.opt.timestep)
        self.nu, self.nv, self.nq = m.nu, m.nv, m.nq
        self.lo, self.hi = m.jnt_range[:, 0].copy(), m.jnt_range[:, 1].copy()
        self.damping = m.dof_damping.copy()
        self.moment = np.zeros((m.nu, m.nv))
        self.mqacc = np.zeros(m.nv)
        args = (
            np.ascontiguousarray(m.actuator_lengthrange),
            np.ascontiguousarray(m.actuator_acc0),
            np.ascontiguousarray(m.actuator_gainprm[:, :9]),
            np.ascontiguousarray(m.actuator_biasprm[:, :9]),
            np.ascontiguousarray(m.actuator_dynprm[:, :3]),
            self.dt,
        )
        if params.preset == "paper":
            self.stepper = _core.TendonStepper(*args, solver=params.solver, effort=params.effort)
        else:
            self.stepper = _core.TrackStepper(*args, solver=params.solver, effort=params.effort)

    def densify(self, d) -> np.ndarray:
        self.mj.mju_sparse2dense(self.moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
        return self.moment

    def inverse_force(self, d, qacc: np.ndarray, discrete: bool) -> np.ndarray:
        """Joint forces that give `qacc` at d's state, from d's position and velocity
        stages (equal to mj_inverse with constraints disabled; with `discrete`, to the
        same with mjENBL_INVDISCRETE for the Euler integrator's implicit damping)."""
        self.mj.mj_mulM(self.model, d, self.mqacc, qacc)
        f = self.mqacc + d.qfrc_bias - d.qfrc_passive
        if discrete:
            f += self.dt * self.damping * qacc
        return f


@functools.cache
def engine(params: Params) -> Engine:
    """The process's engine for these parameters (built once, reused)."""
    return Engine(params)


def quantizer(bits: int):
    """x -> x rounded to nearest at `bits` mantissa bits (Veltkamp's splitting, in
    float64), exactly representable as such a float32, so the store's own rounding
    (`e2t.store.round_mantissa`) leaves it unchanged; values below float32's normal
    range become 0. None for 52 (no rounding)."""
    if bits >= 52:
        return None
    k = float(2 ** (52 - bits) + 1)
    tiny = 2.0**-126

    def q(x: np.ndarray) -> np.ndarray:
        c = x * k
        h = c - (c - x)
        h[np.abs(h) < tiny] = 0.0
        return h

    return q


# ---------------------------------------------------------------------------
# one valid run


@dataclass
class RunOutput:
    qpos: np.ndarray  # (n, nq) simulated state at each frame
    qvel: np.ndarray  # (n, nv)
    act: np.ndarray  # (n, nu) activation at each frame
    ctrl: np.ndarray  # (n, nu) control applied from frame k to k+1 (last: repeated)
    status: np.ndarray  # (n,) uint8, QP_STATUS codes
    iterations: np.ndarray  # (n,) int32 QP iterations


def _paper_run(eng: Engine, ref: np.ndarray) -> RunOutput:
    """The tutorial's closed loop, one frame per model step:
    inverse dynamics at the current state for the acceleration that reaches the next
    reference frame in one step, muscle quantities at that target state, the QP, step.
    MuJoCo calls: mj_step1 (current state; gives what mj_inverse would compute), the
    position and velocity stages at the target state, mj_step2 (= the rest of mj_step)."""
    mj, m, d, probe, p = eng.mj, eng.model, eng.data, eng.probe, eng.params
    n, dt = len(ref), eng.dt
    out = _alloc(eng, n)
    quant = quantizer(p.ctrl_bits)
    mj.mj_resetData(m, d)
    d.qpos[:] = ref[0]
    eng.stepper.reset()
    for t in range(n):
        mj.mj_step1(m, d)
        out.qpos[t], out.qvel[t], out.act[t] = d.qpos, d.qvel, d.act
        if t == n - 1:
            break
        target = ref[t + 1]
        qacc = ((target - d.qpos) / dt - d.qvel) / dt
        qfrc = eng.inverse_force(d, qacc, discrete=False) / p.qfrc_scaler
        probe.qpos[:] = target
        probe.qvel[:] = (target - d.qpos) / dt / p.qvel_scaler
        mj.mj_fwdPosition(m, probe)
        mj.mj_fwdVelocity(m, probe)
        ctrl, _, status, iters = eng.stepper.step(qfrc, eng.densify(probe), probe.actuator_length, probe.actuator_velocity, d.act)
        if quant is not None:  # the control that acts is the one stored
            ctrl = quant(np.asarray(ctrl, dtype=np.float64))
        out.status[t] = STATUS_CODE.get(status, STATUS_CODE["failed"])
        out.iterations[t] = iters
        d.ctrl[:] = ctrl
        out.ctrl[t] = ctrl
        mj.mj_step2(m, d)
    _finish(out, n)
    return out


def _track_run(eng: Engine, ref: np.ndarray, weights: np.ndarray | None = None) -> RunOutput:
    """e2t's tracking loop. ctrl[t] sets the activation of frame t+1, and so the muscle
    force of the step from t+1 to t+2: it is chosen once the state of frame t+1 is known
    (it does not depend on ctrl[t]), for the force that brings frame t+2 onto the
    reference. One position stage per frame, at the state where the force acts."""
    mj, m, d, dt = eng.mj, eng.model, eng.data, eng.dt
    n = len(ref)
    w = 2 * np.pi * eng.params.bandwidth_hz
    kp, kd = w * w, 2 * w
    out = _alloc(eng, n)
    mj.mj_resetData(m, d)
    d.qpos[:] = ref[0]
    d.qvel[:] = (ref[1] - ref[0]) / dt if n > 1 else 0.0
    eng.stepper.reset()
    # per-joint weights of the force fit: frame t's QP aims at ref[t + 2]; set on change
    w_at: dict[int, np.ndarray] = {}  # frame t -> weights[t + 2], where it changes
    if weights is not None:
        eng.stepper.set_weights(weights[min(1, n - 1)])  # the initial QP aims at ref[1]
        for t in np.flatnonzero(np.any(weights[2:] != weights[1:-1], axis=1)):
            w_at[int(t)] = weights[t + 2]
    else:
        eng.stepper.set_weights([])
    mj.mj_step1(m, d)
    # the initial activation: the force that reaches ref[1] from the initial state
    if n > 1:
        qacc = ((ref[1] - d.qpos) / dt - d.qvel) / dt
        act0, status, iters = eng.stepper.initial(eng.inverse_force(d, qacc, discrete=True), eng.densify(d), d.actuator_length, d.actuator_velocity)
        d.act[:] = act0
    out.qpos[0], out.qvel[0], out.act[0] = d.qpos, d.qvel, d.act
    # qacc = c[t] - kp qpos - kd qvel at frame t+1, for the step to t+2
    if kp > 0:  # feed-forward of the reference plus PD feedback
        c = (ref[2:] - 2 * ref[1:-1] + ref[:-2]) / dt**2 + kp * ref[1:-1] + kd * (ref[1:-1] - ref[:-2]) / dt
    else:  # dead-beat: land on ref[t + 2]
        c, kp, kd = ref[2:] / dt**2, 1 / dt**2, 1 / dt
    c = np.ascontiguousarray(c)
    mass = np.zeros((eng.nv, eng.nv))
    frame, codes, failed = eng.stepper.frame, STATUS_CODE, STATUS_CODE["failed"]
    dynprm = np.ascontiguousarray(m.actuator_dynprm[:, :3])
    quant = quantizer(eng.params.ctrl_bits)
    for t in range(n - 1):
        mj.mj_step2(m, d)  # frame t -> t+1 under act[t] (ctrl[t] only changes act[t+1])
        mj.mj_step1(m, d)  # position and velocity stages of frame t+1
        out.qpos[t + 1], out.qvel[t + 1] = d.qpos, d.qvel
        if t + 2 < n:
            if t in w_at:
                eng.stepper.set_weights(w_at[t])
            mj.mj_fullM(m, d, mass)
            status, iters = frame(
                c[t], kp, kd, d.qpos, d.qvel, mass, eng.damping, d.qfrc_bias, d.qfrc_passive,
                d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind,
                d.actuator_length, d.actuator_velocity, out.act[t], out.ctrl[t], out.act[t + 1],
            )  # fmt: skip
            out.status[t], out.iterations[t] = codes.get(status, failed), iters
            if quant is not None:  # the control that acts is the one stored: act[t+1] from it
                out.ctrl[t] = quant(out.ctrl[t])
                out.act[t + 1] = _core.next_activation(out.ctrl[t], out.act[t], dynprm, dt)
        else:  # nothing left to track: hold the control
            out.ctrl[t] = out.ctrl[t - 1] if t > 0 else (out.act[t] if quant is None else quant(out.act[t].copy()))
            out.act[t + 1] = _core.next_activation(out.ctrl[t], out.act[t], dynprm, dt)
            out.status[t] = codes["final"]
        d.act[:] = out.act[t + 1]
        d.ctrl[:] = out.ctrl[t]
    _finish(out, n)
    return out


def _alloc(eng: Engine, n: int) -> RunOutput:
    return RunOutput(
        qpos=np.zeros((n, eng.nq)),
        qvel=np.zeros((n, eng.nv)),
        act=np.zeros((n, eng.nu)),
        ctrl=np.zeros((n, eng.nu)),
        status=np.zeros(n, dtype=np.uint8),
        iterations=np.zeros(n, dtype=np.int32),
    )


def _finish(out: RunOutput, n: int) -> None:
    if n > 1:
        out.ctrl[n - 1] = out.ctrl[n - 2]
    out.status[n - 1] = STATUS_CODE["final"]


def simulate_run(eng: Engine, ref: np.ndarray, weights: np.ndarray | None = None) -> RunOutput:
    """Drive MyoHand along `ref` ((n, nq) MyoHand qpos at 500 Hz). `weights` ((n, nv),
    track only): per frame, each joint's weight in the force fit of the QP aiming at it."""
    ref = np.ascontiguousarray(ref, dtype=np.float64)
    if ref.ndim != 2 or ref.shape[1] != eng.nq or len(ref) < 1:
        raise ValueError(f"reference must be (n >= 1, {eng.nq}), got {ref.shape}")
    if eng.params.preset == "paper":
        return _paper_run(eng, ref)
    if weights is not None:
        weights = np.ascontiguousarray(weights, dtype=np.float64)
        if weights.shape != (len(ref), eng.nv):
            raise ValueError(f"weights must be (n, {eng.nv}) like the reference, got {weights.shape}")
    return _track_run(eng, ref, weights)


@dataclass
class Conditioned:
    """One run's reference at the model rate, and what conditioning found."""

    ref: np.ndarray  # (count, 20) MyoHand joint values, conditioned and within range
    outside: np.ndarray  # (count, 20) bool: the measured reference lay outside MyoHand's range
    limited: np.ndarray  # (count, 20) bool: held inside the range (margin) by conditioning
    noise: np.ndarray  # (20,) white-noise std of the 2 kHz input (rad), NaN if too short
    outliers: np.ndarray  # (20,) samples replaced by the outlier filter
    removed_sq: np.ndarray  # (20,) sum over frames of (resampled - conditioned)^2, in range


def condition_run(x: np.ndarray, count: int, factor: int, p: Params, lo: np.ndarray, hi: np.ndarray) -> Conditioned:
    """A run's measured MyoHand joint values `x` ((T, 20) at 2 kHz, one valid run) to
    the model rate, conditioned as `p` says (docs/tendon.md): outliers replaced (Hampel,
    at 2 kHz, before the resampler can spread them), resampled 4:1, held inside the
    joint ranges (by `limit_margin_deg`), low-passed without phase (`smooth_hz`), and
    clipped to the ranges. Nothing outside the run is read."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    noise = _core.white_noise_std(x) if len(x) >= 3 else np.full(x.shape[1], np.nan)
    outliers = np.zeros(x.shape[1], dtype=np.int64)
    if p.condition and p.outlier_threshold > 0 and len(x) >= 3:
        half = max(1, int(round(p.outlier_window_s * SAMPLE_RATE)))
        x, replaced = _core.hampel(x, half, p.outlier_threshold, np.radians(p.outlier_floor_deg))
        outliers = replaced.astype(np.int64)
    ref = to_model_rate(x, factor)[:count]
    margin = np.radians(p.limit_margin_deg)
    lo_in, hi_in = np.minimum(lo + margin, (lo + hi) / 2), np.maximum(hi - margin, (lo + hi) / 2)
    smoothing = p.condition and p.smooth_hz > 0 and count >= 3
    rate = SAMPLE_RATE / factor

    def lowpass(y):
        return _core.lowpass_zero_phase(y, min(p.smooth_hz, 0.45 * rate), rate, p.smooth_order) if smoothing else y

    smooth = lowpass(ref)
    # out of range: judged on the conditioned motion, so that noise at a limit is not,
    # and by more than OUT_OF_RANGE_DEG, so that contact with a limit is not
    tol = np.radians(OUT_OF_RANGE_DEG)
    outside = (smooth < lo - tol) | (smooth > hi + tol)
    limited = (smooth < lo_in) | (smooth > hi_in)
    held = smooth
    if limited.any():  # held inside the range; the kink of the clip smoothed again
        held = np.clip(lowpass(np.clip(smooth, lo_in, hi_in)), lo_in, hi_in)
    removed = np.where(outside, 0.0, ref - smooth)
    return Conditioned(ref=held, outside=outside, limited=limited, noise=noise, outliers=outliers, removed_sq=np.sum(removed**2, axis=0))


def replay(eng: Engine, init: dict, ctrl: np.ndarray) -> np.ndarray:
    """Replay controls open-loop from a run's initial state (qpos, qvel, act) with
    mj_step; returns the (n, nq) trajectory, frame 0 being the initial state."""
    mj, m = eng.mj, eng.model
    d = mj.MjData(m)
    d.qpos[:], d.qvel[:], d.act[:] = init["qpos"], init["qvel"], init["act"]
    q = np.empty((len(ctrl), m.nq))
    q[0] = d.qpos
    for k in range(len(ctrl) - 1):
        d.ctrl[:] = ctrl[k]
        mj.mj_step(m, d)
        q[k + 1] = d.qpos
    return q
