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

import copy
import functools
import platform
from dataclasses import dataclass, field, fields, replace

import numpy as np

import e2t._core as _core
from e2t.hand.myohand import JOINT_NAMES, SAMPLE_RATE, THUMB_JOINTS, JointMap, load_model, model_versions
from e2t.tendon.resample import ratio, to_model_rate, to_times
from e2t.source.emg2pose import time_breaks, time_report

QP_STATUS: tuple[str, ...] = ("masked", "converged", "stalled", "max_iterations", "failed", "final")
"""Per-frame status codes (uint8 index into this tuple): the status of the QP solve that
gave ``ctrl[k]``. ``masked``: not simulated (IK failure or too short a run); ``final``:
last frame of a run (nothing left to track: its control repeats the previous one)."""
_STATUS_CODE = {s: i for i, s in enumerate(QP_STATUS)}
OUT_OF_RANGE_DEG = 1.0
"""deg: a frame's joint counts as out of MyoHand's range (the report, the manifest, `e2t
info`) when its conditioned reference lies further than this outside the range."""
CLIP_TOLERANCE = 1e-4
"""rad: a frame counts as clipped when a joint's reference lies further than this outside
MyoHand's range (smaller excursions are resampling ripple at a limit)."""


@dataclass(frozen=True)
class Params:
    """Every parameter of the tendon computation. Stored with the results."""

    preset: str = "track"
    tausmooth: float = 5.0
    """MuJoCo's `tausmooth` (actuator_dynprm[2]) set on every muscle, as the paper does."""
    qfrc_scaler: float = 1.0
    """paper: joint forces from inverse dynamics are divided by this (the tutorial: 100)."""
    qvel_scaler: float = 1.0
    """paper: velocity of the target state, (target - qpos)/dt divided by this (tutorial: 5)."""
    effort: float = 0.0
    """Weight of a Tikhonov term on the QP variable: makes the redundant optimum unique."""
    solver: str = "newton"
    """QP solver: ``newton`` (projected Newton, warm-started) or ``clarabel``."""
    min_run_seconds: float = 0.05
    """Valid runs shorter than this are not simulated (masked)."""
    hand: str = "right"
    """The MyoHand model: ``right`` for every session (the default: emg2pose's angles are
    in the right-hand convention and MyoHand's left hand is its mirror image, so it needs
    the same controls, see docs/tendon.md), or ``left`` (myo-sim's left hand)."""
    bandwidth_hz: float = 0.0
    """track: the desired acceleration is the reference's (finite differences) plus PD
    feedback with natural frequency `bandwidth_hz`, critically damped; 0 means dead-beat
    (land exactly on the next reference frame, like the paper)."""
    condition: bool = False
    """Condition the measured reference before tracking it, per valid run (never across
    an IK gap or a time hole): outlier rejection at 2 kHz (`outlier_*`), then a
    zero-phase low-pass at the model rate (`smooth_hz`). On for ``track``; off for
    ``paper`` (the paper's method), where it is an option. See docs/tendon.md."""
    outlier_window_s: float = 0.005
    """Hampel filter: half window (s); 0.005 s is 10 samples at 2 kHz, so outliers up to
    about 10 samples long are replaced by the local median."""
    outlier_threshold: float = 4.0
    """Hampel filter: a sample further than this many robust standard deviations from
    the local median (and further than `outlier_floor_deg`) is an outlier; 0 turns it off."""
    outlier_floor_deg: float = 0.25
    """Hampel filter: deviations below this (deg) are never outliers (flat stretches)."""
    smooth_hz: float = 10.0
    """Cutoff (-6 dB) of the zero-phase Butterworth low-pass of the reference; 0 turns it
    off. 10 Hz keeps the bandwidth of voluntary finger motion (gain > 0.98 up to 6 Hz)
    and removes the noise above it, which the loop would differentiate (docs/tendon.md)."""
    smooth_order: int = 4
    """Order of the Butterworth low-pass (run forwards and backwards: twice that)."""
    limit_margin_deg: float = 0.0
    """Conditioned references are held this far inside MyoHand's joint ranges (deg)."""
    limit_weight: float = 1.0
    """track: weight, in the force fit of the QP, of a joint while its reference is held
    inside its range by conditioning (0.01 for ``track``): MuJoCo's constraint rather
    than the muscles it shares with other joints holds it there. Measured: median joint
    error 0.126 deg against 0.188 with 1 (docs/tendon.md), for ~10% of the loop's speed."""
    wrist_weight: float = 1.0
    """track: weight of the three wrist joints (not recorded by emg2pose, referenced at
    0) in the force fit."""
    time_tolerance: float = 0.75
    """A time step further than this fraction of a sample period from 1/2000 s (a hole,
    a repeated or backwards timestamp) splits a valid run. One missing sample makes a
    step one period too long; clock jitter of real bands stays far below 0.75."""
    ctrl_bits: int = 52
    """Mantissa bits of the controls the loop applies: 52 applies them as computed
    (float64); 1..23 rounds each control, before it acts, to a float32 with this many
    mantissa bits (`e2t convert` sets it to the store's ``keep_bits``), so that the
    stored controls are exactly the ones that produced the stored states and pose.
    MyoHand driven open loop amplifies a perturbation about e-fold every 0.3-0.5 s
    (docs/tendon.md, "Simulating stored sessions"): without this, the stored, rounded
    controls would not reproduce the stored motion for more than a second or two."""

    @classmethod
    def preset_(cls, name: str, **overrides) -> Params:
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; presets are {sorted(PRESETS)}")
        unknown = set(overrides) - {f.name for f in fields(cls)}
        if unknown:
            raise TypeError(f"unknown tendon parameter(s) {sorted(unknown)}")
        return replace(PRESETS[name], **overrides)

    def check(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}")
        if self.solver not in ("newton", "clarabel"):
            raise ValueError(f"solver must be 'newton' or 'clarabel', got {self.solver!r}")
        if self.tausmooth <= 0:
            raise ValueError("tausmooth must be positive (the QP's linearisation divides by it)")
        if self.qfrc_scaler <= 0 or self.qvel_scaler <= 0:
            raise ValueError("qfrc_scaler and qvel_scaler must be positive")
        if self.effort < 0:
            raise ValueError("effort must be >= 0")
        if self.hand not in ("right", "left"):
            raise ValueError(f"hand must be 'right' or 'left', got {self.hand!r}")
        if self.bandwidth_hz < 0:
            raise ValueError("bandwidth_hz must be >= 0")
        for k in ("outlier_window_s", "outlier_threshold", "outlier_floor_deg", "smooth_hz", "limit_margin_deg", "limit_weight", "wrist_weight", "time_tolerance"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{k} must be finite and >= 0, got {v!r}")
        if self.smooth_order < 2 or self.smooth_order % 2 or self.smooth_order > 16:
            raise ValueError(f"smooth_order must be even, 2..16, got {self.smooth_order!r}")
        if not 0 < self.time_tolerance < 1:
            raise ValueError(f"time_tolerance must be in (0, 1) sample periods, got {self.time_tolerance!r}")
        if not (1 <= self.ctrl_bits <= 23 or self.ctrl_bits == 52):
            raise ValueError(f"ctrl_bits must be in 1..23 (float32 mantissa bits) or 52 (no rounding), got {self.ctrl_bits}")


PRESETS: dict[str, Params] = {
    "paper": Params(preset="paper", tausmooth=5.0, qfrc_scaler=100.0, qvel_scaler=5.0, effort=1e-7),
    "track": Params(preset="track", tausmooth=5.0, effort=1e-6, bandwidth_hz=30.0, condition=True, limit_margin_deg=0.5, limit_weight=0.01),
}
DEFAULT_PRESET = "track"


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
        out.status[t] = _STATUS_CODE.get(status, _STATUS_CODE["failed"])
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
    frame, codes, failed = eng.stepper.frame, _STATUS_CODE, _STATUS_CODE["failed"]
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
    out.status[n - 1] = _STATUS_CODE["final"]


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
    solved = valid & (status != _STATUS_CODE["final"])
    failed = int(np.sum(status[solved] == _STATUS_CODE["failed"]))
    maxit = int(np.sum(status[solved] == _STATUS_CODE["max_iterations"]))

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
