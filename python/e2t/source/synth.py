"""`e2t synth`: an emg2pose-format dataset with ground truth, made by simulation.

Real emg2pose data cannot be fetched here, and tests must not pretend. This writes HDF5
files laid out exactly as emg2pose's (see docs/source-format.md) and a metadata.csv,
whose hand motion is physically feasible: it is MyoHand (myo-sim) forward-simulated at
its own 500 Hz step under smooth muscle controls. The controls come from a simple
feedback controller that steers the hand along a smooth random posture target kept in
the interior of the joint ranges (inverse dynamics + a bounded least-squares muscle
allocation with MuJoCo's ``mju_boxQP``, at 100 Hz, ramped linearly in between). The
controller is only a way to make varied, plausible motion: the ground truth is what
the simulation did under the controls it was given, not the target.

The simulated MyoHand joints are mapped to emg2pose order by name (the joint map),
brought to 2 kHz by cubic Hermite interpolation from the simulated positions and
velocities, and written as float32 (as the real files appear to have). IK failures are
runs of all-zero frames. EMG is band-limited noise whose amplitude follows the muscle
activations through a per-user mixing matrix, so EMG genuinely predicts the controls:
the muscles lie around the forearm where one anatomy puts them, moved a little per
user, and each user's band sits rotated by up to one electrode (emg2pose's rotation
augmentation assumes as much), so a decoder can carry over from user to user.

Next to the dataset, ``ground_truth/<filename>.npz`` holds the applied controls, the
activations, the 500 Hz joint trajectory and the initial state (see `write_session`).
"""

from __future__ import annotations

import csv
import json
import os
import time as _time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from e2t.hand.myohand import EMG_CHANNELS, JOINT_NAMES, SAMPLE_RATE, JointMap, load_model

STAGES = ("HandOpenClose", "FingerTaps", "ThumbSwipes", "Counting", "FreeForm", "PinchGrasp")
GROUND_TRUTH = "ground_truth"
MUSCLE_ANGLE_SEED = 39  # where each MyoHand muscle lies around the forearm, the same for every user
_DAY = 86400


@dataclass(frozen=True)
class SessionPlan:
    filename: str
    session: str
    user: str
    stage: str
    side: str
    start: float
    seconds: float
    seed: int
    held_out_user: bool
    held_out_stage: bool
    split: str
    generalization: str | None


def plan_dataset(sessions: int, seconds: float, seed: int, test_users: int = 1) -> list[SessionPlan]:
    """Who, what and when for each file: several users and stages, both hands, and
    test files that hold out a user, a stage, and both. `test_users`: how many users
    each test group has (held-out users, and as many other users in the held-out
    stage; 1: the first three files are the test groups, as always)."""
    if sessions < 1:
        raise ValueError("sessions must be at least 1")
    k_test = int(test_users)
    if k_test < 1:
        raise ValueError("test_users must be at least 1")
    rng = np.random.default_rng(seed)
    n_users = max(3, -(-sessions // 3))
    if k_test > 1 and (n_users < 2 * k_test + 1 or sessions < 3 * k_test + 1):
        raise ValueError(f"{test_users} users per test group need at least {3 * k_test + 1} sessions and {2 * k_test + 1} users ({sessions} sessions make {n_users} users)")
    users = [f"{rng.integers(16**6):06x}" for _ in range(n_users)]
    days = {u: 1_670_284_800 + _DAY * int(rng.integers(0, 300)) for u in users}
    tags = {u: f"{rng.integers(16**5):05x}" for u in users}
    held_users, held_stage = set(users[:k_test]), STAGES[0]
    # the first files cover every test group; the rest are train/val
    combos = [(u, st) for u in users[:k_test] for st in STAGES[:2]] + [(u, STAGES[0]) for u in users[k_test : 2 * k_test]]
    plans: list[SessionPlan] = []
    recording: dict[str, int] = {}
    for i in range(sessions):
        if i < len(combos):
            user, stage = combos[i]
        else:
            user = users[k_test + (i % (n_users - k_test))]
            stage = STAGES[1 + int(rng.integers(len(STAGES) - 1))]
        side = "left" if i % 2 else "right"
        session = f"{_date(days[user])}-{days[user]}-{tags[user]}-cv-emg-pose-train@2"
        k = recording.get(session, 0)
        recording[session] = k + 1
        hu, hs = user in held_users, stage == held_stage
        if hu or hs:
            split, gen = "test", ("user_stage" if hu and hs else "user" if hu else "stage")
        else:
            split, gen = ("val" if i % 5 == 4 else "train"), None
        start = days[user] + 36_000 + 600.0 * k
        plans.append(
            SessionPlan(
                filename=f"{session}-recording-{k}_{side}",
                session=session,
                user=user,
                stage=stage,
                side=side,
                start=start,
                seconds=float(seconds),
                seed=int(rng.integers(2**31)),
                held_out_user=hu,
                held_out_stage=hs,
                split=split,
                generalization=gen,
            )
        )
    return plans


def _date(unix_midnight: int) -> str:
    return _time.strftime("%Y-%m-%d", _time.gmtime(unix_midnight))


# ---------------------------------------------------------------------------
# motion


class _Target:
    """A smooth random posture target inside the joint ranges, with derivatives.

    Each joint is a sum of a few sinusoids (0.1-1.0 Hz); PIP flexion follows the
    finger's MCP flexion and DIP follows PIP, as in a real hand (MyoHand's extrinsic
    finger muscles cannot move DIP independently of PIP). Wrist joints stay at 0 unless
    `moving_wrist`: then they move too (at half the fingers' relative amplitude), driven
    by their own muscles like every other joint, as a real wrist does while emg2pose
    records no wrist angle.
    """

    push: tuple[int, float, float, float] | None = None
    """(qpos address, centre time, half width, value): a joint blended to `value` (its
    upper limit) by a smooth bump, as a person bending it as far as it goes."""

    def __init__(self, model, rng: np.random.Generator, margin: float = 0.15, k: int = 4, moving_wrist: bool = False):
        nq = model.nq
        lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
        self.f = 2 * np.pi * rng.uniform(0.1, 1.0, (nq, k))
        self.ph = rng.uniform(0, 2 * np.pi, (nq, k))
        a = rng.uniform(0.2, 1.0, (nq, k))
        self.a = a / a.sum(axis=1, keepdims=True)
        self.mid = (lo + hi) / 2
        self.amp = (0.5 - margin) * (hi - lo)
        wrist = [model.joint(n).qposadr[0] for n in ("pro_sup_r", "deviation_r", "flexion_r")]
        if moving_wrist:
            self.mid[wrist] = np.clip(0.0, lo[wrist] + margin, hi[wrist] - margin)
            self.amp[wrist] = 0.5 * np.minimum(self.mid[wrist] - lo[wrist], hi[wrist] - self.mid[wrist])
        else:
            self.mid[wrist] = 0.0
            self.amp[wrist] = 0.0
        self.chains = []
        for n in (2, 3, 4, 5):
            mcp, pip, dip = (model.joint(f"{j}{n}_flexion_r").qposadr[0] for j in ("mcp", "pm", "md"))
            self.chains.append((mcp, pip, dip))

    def __call__(self, t: float):
        ph = self.f * t + self.ph
        s = (self.a * np.sin(ph)).sum(1)
        sd = (self.a * self.f * np.cos(ph)).sum(1)
        sdd = -(self.a * self.f**2 * np.sin(ph)).sum(1)
        q, qd, qdd = self.mid + self.amp * s, self.amp * sd, self.amp * sdd
        for mcp, pip, dip in self.chains:
            q[pip] = self.mid[pip] + self.amp[pip] * (0.8 * s[mcp] + 0.3 * s[pip])
            qd[pip] = self.amp[pip] * (0.8 * sd[mcp] + 0.3 * sd[pip])
            qdd[pip] = self.amp[pip] * (0.8 * sdd[mcp] + 0.3 * sdd[pip])
            q[dip], qd[dip], qdd[dip] = 0.1 + 0.35 * q[pip], 0.35 * qd[pip], 0.35 * qdd[pip]
        if self.push is not None:  # one joint blended towards its upper limit and back
            j, c, h, v = self.push
            w, w1, w2 = _bump(t, c, h)
            e, e1, e2 = v - q[j], -qd[j], -qdd[j]
            q[j], qd[j], qdd[j] = q[j] + w * e, qd[j] + w1 * e + w * e1, qdd[j] + w2 * e + 2 * w1 * e1 + w * e2
        return q, qd, qdd


def _bump(t: float, c: float, h: float) -> tuple[float, float, float]:
    """w(t) = sin^2(pi/2 (1 - |t - c| / h)) inside |t - c| < h, else 0; and w', w''."""
    u = 1.0 - abs(t - c) / h
    if u <= 0:
        return 0.0, 0.0, 0.0
    du = -np.sign(t - c) / h
    return np.sin(np.pi * u / 2) ** 2, np.pi / 2 * np.sin(np.pi * u) * du, np.pi**2 / 2 * np.cos(np.pi * u) * du * du


def simulate(
    n_steps: int, rng: np.random.Generator, *, kp: float = 400.0, kv: float = 30.0, every: int = 5, reg: float = 1e-4,
    moving_wrist: bool = False, push: tuple[int, float, float, float] | None = None,
) -> dict:
    """Forward-simulate MyoHand for `n_steps` model steps under feedback muscle control.

    Every `every` steps: joint forces by inverse dynamics for a desired acceleration
    (PD on the target with `kp`) at a desired velocity (target velocity plus `kv` times
    the position error: the finger joints are light and damped, so velocity feedback is
    what moves them), then muscle activations in [0, 1] whose forces best produce them
    (bounded least squares, `reg` pulls towards a small co-contraction).

    Returns per step k (state k is at time k*dt; ctrl[k] acts from state k to k+1):
    ``qpos`` (n, nq), ``qvel`` (n, nv), ``act`` (n, nu), ``ctrl`` (n, nu).
    """
    import mujoco

    model = load_model()
    d, probe = mujoco.MjData(model), mujoco.MjData(model)
    nu, nv = model.nu, model.nv
    dt = model.opt.timestep
    target = _Target(model, rng, moving_wrist=moving_wrist)
    target.push = push
    q0, v0, _ = target(0.0)
    d.qpos[:], d.qvel[:] = q0, v0
    d.act[:] = 0.05
    mujoco.mj_forward(model, d)

    kd = 2 * np.sqrt(kp)
    moment = np.zeros((nu, nv))
    chol = np.zeros(nu * (nu + 7))
    sol = np.full(nu, 0.05)
    lower, upper = np.zeros(nu), np.ones(nu)
    gainprm, biasprm = model.actuator_gainprm[:, :9].copy(), model.actuator_biasprm[:, :9].copy()
    lrange, acc0 = model.actuator_lengthrange.copy(), model.actuator_acc0.copy()
    # a per-muscle baseline co-contraction the allocation is pulled towards
    base = 0.03 + 0.02 * rng.random(nu)

    out = {
        "qpos": np.empty((n_steps, model.nq)),
        "qvel": np.empty((n_steps, nv)),
        "act": np.empty((n_steps, nu)),
        "ctrl": np.empty((n_steps, nu)),
    }
    prev = new = np.full(nu, 0.05)
    for i in range(n_steps):
        if i % every == 0:
            qt, vt, at = target((i + every / 2) * dt)
            probe.qpos[:], probe.qvel[:], probe.act[:] = d.qpos, vt + kv * (qt - d.qpos), d.act
            probe.qacc[:] = at + kp * (qt - d.qpos) + kd * (vt - d.qvel)
            mujoco.mj_inverse(model, probe)
            mujoco.mju_sparse2dense(moment, probe.actuator_moment, probe.moment_rownnz, probe.moment_rowadr, probe.moment_colind)
            length, vel = probe.actuator_length, probe.actuator_velocity
            gain = np.array([mujoco.mju_muscleGain(length[k], vel[k], lrange[k], acc0[k], gainprm[k]) for k in range(nu)])
            bias = np.array([mujoco.mju_muscleBias(length[k], lrange[k], acc0[k], biasprm[k]) for k in range(nu)])
            b = moment.T * gain
            r = probe.qfrc_inverse - moment.T @ bias
            hess = 2 * (b.T @ b + reg * np.eye(nu))
            grad = -2 * (b.T @ r) - 2 * reg * base
            if mujoco.mju_boxQP(sol, chol, None, hess, grad, lower, upper) < 0:
                sol[:] = base  # the allocation failed; relax to the baseline
            prev, new = new, np.clip(sol, 0.0, 1.0)
        w = (i % every + 1) / every
        out["qpos"][i], out["qvel"][i], out["act"][i] = d.qpos, d.qvel, d.act
        d.ctrl[:] = (1 - w) * prev + w * new
        out["ctrl"][i] = d.ctrl
        mujoco.mj_step(model, d)
    return out


def hermite(t_src: np.ndarray, y: np.ndarray, dy: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of samples `y` with derivatives `dy` at uniform
    times `t_src` onto times `t` (inside [t_src[0], t_src[-1]])."""
    h = t_src[1] - t_src[0]
    u = (t - t_src[0]) / h
    i = np.clip(np.floor(u).astype(np.int64), 0, len(t_src) - 2)
    s = (u - i)[:, None]
    s2, s3 = s * s, s * s * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
    return h00 * y[i] + h10 * h * dy[i] + h01 * y[i + 1] + h11 * h * dy[i + 1]


def _bandlimited_noise(rng: np.random.Generator, n: int, channels: int, lo: float = 20.0, hi: float = 450.0) -> np.ndarray:
    spec = np.fft.rfft(rng.standard_normal((channels, n)), axis=1)
    f = np.fft.rfftfreq(n, 1 / SAMPLE_RATE)
    spec[:, (f < lo) | (f > hi)] = 0
    x = np.fft.irfft(spec, n=n, axis=1).T
    return x / (x.std(axis=0, keepdims=True) + 1e-12)


def user_mixing(user: str, nu: int) -> np.ndarray:
    """A user's (16, nu) non-negative mixing of muscle activations into EMG amplitude:
    each electrode picks up the muscles nearest to it around the forearm. The muscles
    lie where the anatomy puts them (one layout for everyone, `MUSCLE_ANGLE_SEED`),
    moved by a few degrees per user; the band sits rotated by up to one electrode;
    each muscle's size and each electrode's contact vary by user."""
    anatomy = np.random.default_rng(MUSCLE_ANGLE_SEED).uniform(0, 2 * np.pi, nu)
    rng = np.random.default_rng(int(user, 16))
    angle_ch = np.linspace(0, 2 * np.pi, EMG_CHANNELS, endpoint=False) + rng.uniform(0, 2 * np.pi / EMG_CHANNELS)
    angle_mu = anatomy + rng.normal(0.0, 0.1, nu)
    dist = np.abs(np.angle(np.exp(1j * (angle_ch[:, None] - angle_mu[None, :]))))
    w = np.exp(-((dist / 0.6) ** 2)) * rng.uniform(0.7, 1.3, nu)[None, :] * rng.uniform(0.8, 1.2, EMG_CHANNELS)[:, None]
    return w / w.sum(axis=1, keepdims=True)


def _ik_failures(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,) bool, True where the IK failed: runs of 0.1 s to min(2 s, a fifth of the
    session), about one per 12 s and at least one from 2 s on, none in the first 0.5 s."""
    fail = np.zeros(n, dtype=bool)
    seconds = n / SAMPLE_RATE
    for _ in range(rng.poisson(seconds / 12.0) + (1 if seconds >= 2 else 0)):
        length = int(rng.uniform(0.1, min(2.0, max(0.1, 0.2 * seconds))) * SAMPLE_RATE)
        start = int(rng.integers(int(0.5 * SAMPLE_RATE), max(int(0.5 * SAMPLE_RATE) + 1, n - length)))
        fail[start : start + length] = True
    return fail


@dataclass(frozen=True)
class Measurement:
    """How the written joint angles depart from the hand's true motion, the way measured
    data does (motion capture, then inverse kinematics). All off by default (clean data).
    The ground truth beside the dataset is always the clean motion.

    - `noise_deg`: iid Gaussian noise on every 2 kHz sample (degrees, std).
    - `capture_noise_deg` at `capture_hz`: noise drawn at a motion-capture rate and
      interpolated (cubic) to 2 kHz, so band-limited to about `capture_hz / 2`.
    - `spikes` single-sample outliers of `spike_deg` (random joint, sign, time).
    - `past_range_joint`: for `past_range_seconds` in the middle of the session the hand
      bends this emg2pose joint as far as MyoHand's range goes (a smooth bump in the
      motion itself, so also in the ground truth), and the written angle goes up to
      `past_range_deg` further while the joint is at the limit, as IK does when the person's hand bends further than
      MyoHand's (0: the motion without the excursion, the baseline to compare with).
    - `ik_gap_seconds`: an extra IK-failure gap (all 20 angles exactly 0) of this length
      in the middle of the session.
    - `clock_jitter_ms`: Gaussian jitter (std) on the time column (samples stay uniform).
    - `dropped_ms`: a run of samples of this length is missing from the file at 40% of
      the session (a hole in the time column, as a wireless band that loses packets).
    """

    noise_deg: float = 0.0
    capture_noise_deg: float = 0.0
    capture_hz: float = 60.0
    spikes: int = 0
    spike_deg: float = 10.0
    past_range_joint: str | None = None
    past_range_deg: float = 25.0
    past_range_seconds: float = 2.0
    ik_gap_seconds: float = 0.0
    clock_jitter_ms: float = 0.0
    dropped_ms: float = 0.0

    def __post_init__(self) -> None:
        for k in ("noise_deg", "capture_noise_deg", "spike_deg", "past_range_deg", "past_range_seconds", "ik_gap_seconds", "clock_jitter_ms", "dropped_ms"):
            v = getattr(self, k)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"measurement: {k} must be finite and >= 0, got {v!r}")
        if self.spikes < 0:
            raise ValueError(f"measurement: spikes must be >= 0, got {self.spikes!r}")
        if not self.capture_hz > 0:
            raise ValueError(f"measurement: capture_hz must be > 0, got {self.capture_hz!r}")
        if self.past_range_joint is not None and self.past_range_joint not in JOINT_NAMES:
            raise ValueError(f"measurement: past_range_joint must be one of {JOINT_NAMES}, got {self.past_range_joint!r}")
        if self.clock_jitter_ms >= 0.25:
            raise ValueError("measurement: clock_jitter_ms must stay below a quarter sample (0.25 ms) so time stays monotonic")

    @property
    def clean(self) -> bool:
        return self == Measurement()

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _measure(m: Measurement, angles: np.ndarray, fail: np.ndarray, time: np.ndarray, jm: JointMap, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Apply the measurement model to clean 2 kHz emg2pose angles (float64, IK failures
    not yet applied). Returns angles, IK-failure mask and time (samples dropped) and a
    record of what was done."""
    n = len(angles)
    x = angles.copy()
    info: dict = {}
    if m.noise_deg > 0:
        x += np.radians(m.noise_deg) * rng.standard_normal(x.shape)
    if m.capture_noise_deg > 0:
        from scipy.interpolate import CubicSpline

        tc = np.arange(0.0, n / SAMPLE_RATE + 2.0 / m.capture_hz, 1.0 / m.capture_hz)
        z = np.radians(m.capture_noise_deg) * rng.standard_normal((len(tc), x.shape[1]))
        x += CubicSpline(tc, z, axis=0)(np.arange(n) / SAMPLE_RATE)
    if m.past_range_joint is not None and m.past_range_deg > 0:
        # the motion took the joint to its upper limit (see `_push`); the written angle
        # goes up to past_range_deg further while the joint is within PAST_RANGE_ONSET of
        # the limit (in MyoHand coordinates): IK past the range where the hand is at it
        j, c, h, top = _push(m, n, jm)
        q = jm.to_myohand(x)
        onset = np.radians(PAST_RANGE_ONSET_DEG)
        q[:, j] += np.radians(m.past_range_deg) * np.clip((q[:, j] - (top - onset)) / onset, 0.0, 1.0)
        x = jm.to_emg2pose(q)
        info["past_range"] = {"joint": m.past_range_joint, "seconds": [c - h, c + h], "limit": top}
    if m.spikes > 0:
        idx = rng.choice(np.arange(int(0.2 * SAMPLE_RATE), n - int(0.2 * SAMPLE_RATE)), size=m.spikes, replace=False)
        joint = rng.integers(0, x.shape[1], m.spikes)
        x[idx, joint] += np.radians(m.spike_deg) * rng.choice([-1.0, 1.0], m.spikes)
        info["spikes"] = {"samples": np.sort(idx).tolist()}
    fail = fail.copy()
    if m.ik_gap_seconds > 0:
        g = int(m.ik_gap_seconds * SAMPLE_RATE)
        g0 = max(0, n // 2 - g // 2 + int(0.1 * n))
        fail[g0 : g0 + g] = True
        info["ik_gap"] = [g0, g0 + g]
    x[fail] = 0.0
    t = time.copy()
    if m.clock_jitter_ms > 0:
        t += 1e-3 * m.clock_jitter_ms * rng.standard_normal(n)
    keep = np.ones(n, dtype=bool)
    if m.dropped_ms > 0:
        d = max(1, int(round(m.dropped_ms * 1e-3 * SAMPLE_RATE)))
        d0 = int(0.4 * n)
        keep[d0 : d0 + d] = False
        info["dropped"] = [d0, d0 + d]
    return x[keep], fail[keep], t[keep], info | {"kept": keep}


PAST_RANGE_ONSET_DEG = 1.0
"""deg: the past-range excursion grows from 0 to `past_range_deg` over the last this much
of the joint's range."""


def _push(m: Measurement, n_src: int, jm: JointMap | None = None) -> tuple[int, float, float, float]:
    """The past-range joint's bump: (index in the mapped order, centre s, half width s,
    MyoHand's upper limit of that joint)."""
    model = load_model()
    jm = jm or JointMap.default()
    j = JOINT_NAMES.index(m.past_range_joint)
    adr = int(jm.qpos_index(model)[j])
    jid = int(np.flatnonzero(model.jnt_qposadr == adr)[0])
    return j, 0.5 * n_src / SAMPLE_RATE, 0.5 * m.past_range_seconds, float(model.jnt_range[jid, 1])


PUSH_BEYOND_DEG = 10.0
"""deg: the motion's target for the past-range joint lies this far beyond its limit, so
the simulated hand presses the joint against the limit (MuJoCo's constraint holds it)."""


def make_session(plan: SessionPlan, joint_map: JointMap | None = None, *, measurement: Measurement | None = None, moving_wrist: bool = False) -> dict:
    """Simulate one session: the 2 kHz file contents and the 500 Hz ground truth.
    `measurement` perturbs the written angles (and time); the truth stays clean.
    `moving_wrist`: the wrist moves under its own muscles (its angles are not written,
    as emg2pose records none)."""
    model = load_model()
    jm = joint_map or JointMap.default()
    m = measurement or Measurement()
    rng = np.random.default_rng(plan.seed)
    dt = model.opt.timestep
    n_src = int(round(plan.seconds * SAMPLE_RATE))
    ratio = int(round(dt * SAMPLE_RATE))  # 2 kHz samples per model step (4)
    n_steps = (n_src - 1) // ratio + 2
    push = None
    if m.past_range_joint is not None:
        j, c, h, top = _push(m, n_src, jm)
        push = (int(jm.qpos_index(model)[j]), c, h, top + np.radians(PUSH_BEYOND_DEG))
    sim = simulate(n_steps, rng, moving_wrist=moving_wrist, push=push)
    t_model = np.arange(n_steps) * dt
    t_src = np.arange(n_src) / SAMPLE_RATE
    qidx = jm.qpos_index(model)
    q2k = hermite(t_model, sim["qpos"][:, qidx], sim["qvel"][:, qidx], t_src)
    fail = _ik_failures(rng, n_src)
    act2k = np.stack([np.interp(t_src, t_model, a) for a in sim["act"].T], axis=1)
    envelope = 0.02 + act2k @ user_mixing(plan.user, model.nu).T
    emg = (envelope * _bandlimited_noise(rng, n_src, EMG_CHANNELS)).astype(np.float32)
    time = plan.start + t_src
    if m.clean:
        angles = jm.to_emg2pose(q2k).astype(np.float32)
        angles[fail] = 0.0
        info: dict = {}
    else:
        mrng = np.random.default_rng([plan.seed, 1])  # the clean data stays the same
        a64, fail, time, info = _measure(m, jm.to_emg2pose(q2k), fail, time, jm, mrng)
        angles = a64.astype(np.float32)
        emg = emg[info.pop("kept")]
    return {
        "time": time,
        "joint_angles": angles,
        "emg": emg,
        "ik_failure": fail,
        "measurement": {"model": m.to_dict(), "moving_wrist": moving_wrist, **info},
        "truth": {
            "time": plan.start + t_model,
            "ctrl": sim["ctrl"],
            "act": sim["act"],
            "qpos": sim["qpos"],
            "qvel": sim["qvel"],
            "joint_angles": jm.to_emg2pose(sim["qpos"][:, qidx]),
        },
    }


def write_session(path: Path, plan: SessionPlan, data: dict, *, angle_dtype=np.float32) -> None:
    """One session file, laid out as emg2pose's: group /emg2pose, compound dataset
    `timeseries` with fields time (f8), joint_angles (20,) and emg (16,), attributes."""
    import h5py

    n = len(data["time"])
    dtype = np.dtype([("time", "<f8"), ("joint_angles", angle_dtype, (len(JOINT_NAMES),)), ("emg", "<f4", (EMG_CHANNELS,))])
    rec = np.empty(n, dtype=dtype)
    rec["time"], rec["joint_angles"], rec["emg"] = data["time"], data["joint_angles"], data["emg"]
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        g = f.create_group("emg2pose")
        g.create_dataset("timeseries", data=rec)
        attrs = {
            "filename": plan.filename,
            "session": plan.session,
            "stage": plan.stage,
            "user": plan.user,
            "side": plan.side,
            "sample_rate": SAMPLE_RATE,
            "num_channels": np.int64(EMG_CHANNELS),
            "start": float(data["time"][0]),
            "end": float(data["time"][-1]),
        }
        for k, v in attrs.items():
            g.attrs[k] = v
    os.replace(tmp, path)


def write_truth(path: Path, data: dict) -> None:
    import mujoco
    import myo_sim

    model = load_model()
    t = data["truth"]
    np.savez_compressed(
        path,
        time=t["time"],
        ctrl=t["ctrl"],
        act=t["act"],
        qpos=t["qpos"],
        qvel=t["qvel"],
        joint_angles=t["joint_angles"],
        ik_failure=data["ik_failure"],
        measurement=np.array(json.dumps(data.get("measurement", {}))),
        qpos_names=np.array([model.joint(i).name for i in range(model.njnt)]),
        muscle_names=np.array([model.actuator(i).name for i in range(model.nu)]),
        joint_names=np.array(JOINT_NAMES),
        versions=np.array([mujoco.__version__, myo_sim.__version__]),
    )


METADATA_COLUMNS = (
    "session", "user", "stage", "start", "end", "side", "filename", "moving_hand",
    "held_out_user", "held_out_stage", "split", "generalization",
)  # fmt: skip


def _make_and_write(out: Path, plan: SessionPlan, measurement: Measurement | None, moving_wrist: bool) -> dict:
    """Simulate and write one session and its ground truth; its metadata.csv row."""
    data = make_session(plan, measurement=measurement, moving_wrist=moving_wrist)
    write_session(out / f"{plan.filename}.hdf5", plan, data)
    write_truth(out / GROUND_TRUTH / f"{plan.filename}.npz", data)
    return {
        "session": plan.session,
        "user": plan.user,
        "stage": plan.stage,
        "start": repr(float(data["time"][0])),
        "end": repr(float(data["time"][-1])),
        "side": plan.side,
        "filename": plan.filename,
        "moving_hand": plan.side,
        "held_out_user": str(plan.held_out_user),
        "held_out_stage": str(plan.held_out_stage),
        "split": plan.split,
        "generalization": plan.generalization or "",
    }


def synthesize(
    out: str | os.PathLike, sessions: int = 6, seconds: float = 10.0, seed: int = 0, progress: bool = True,
    *, measurement: Measurement | None = None, moving_wrist: bool = False, test_users: int = 1, workers: int = 0,
) -> list[SessionPlan]:
    """Write a synthetic emg2pose-format dataset (and its clean ground truth) to `out`;
    `measurement` and `moving_wrist` as in `make_session`, `test_users` as in
    `plan_dataset`. `workers` > 1: that many processes, each session made from its own
    plan's seed, so the files are the same as a serial run's."""
    from tqdm import tqdm

    out = Path(out)
    (out / GROUND_TRUTH).mkdir(parents=True, exist_ok=True)
    plans = plan_dataset(sessions, seconds, seed, test_users)
    bar = tqdm(total=len(plans), desc="synth", unit="session", disable=not progress)
    if workers > 1:
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(_make_and_write, out, plan, measurement, moving_wrist) for plan in plans]
            for f in cf.as_completed(futures):
                f.result()
                bar.update()
            rows = [f.result() for f in futures]
    else:
        rows = []
        for plan in plans:
            rows.append(_make_and_write(out, plan, measurement, moving_wrist))
            bar.update()
    bar.close()
    with open(out / "metadata.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METADATA_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    return plans
