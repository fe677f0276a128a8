"""Two-step simulation: muscle controls drive MyoHand, and the simulated pose is scored.

The paper's "two-step simulation" setting: an sEMG -> tendon model's predicted controls
are applied to MyoHand in MuJoCo, from the recorded state at the start of each window,
and the simulated pose is scored as emg2pose scores poses. Three layers:

- `simulate(init_states, ctrl)`: batched open-loop forward simulation of MyoHand on
  MuJoCo's multithreaded `mujoco.rollout` (the GIL is released while it runs), returning
  the 20 emg2pose joint angles at the model rate (and at 2 kHz on request).
- `simulate_session(session, ctrl, start_frame=k)` (also `e2t.simulate_session`): windows
  of a stored session (an `e2t.store.StoredSession`), each from the recorded state at its
  first frame; `start_state(session, k)` is that state. The store keeps the
  exact (float64) state every `KEYFRAME_EVERY` frames of each valid run
  (``tendon/keyframe*``); the state at any frame is that keyframe resumed with the stored
  controls, which are exactly the controls the tracking loop applied
  (`e2t.tendon.params.Params.ctrl_bits`). A window that reaches the end of its run stops there
  (NaN after it).
- `e2t.learn.sim_eval.evaluate_simulated(model, store)` (its own module, above the store and
  the loader): the setting's scores, per user, as
  `e2t.learn.evaluate.evaluate` gives them for the emg2pose task; ``model=None`` uses the stored
  (ground-truth) controls.

Why exact states and exact controls: MyoHand driven open loop is unstable (the
linearised one-step map has eigenvalues up to about 1.005: a perturbation grows e-fold
every 0.3-0.5 s), so float32 states or controls rounded after the fact reproduce the
recorded motion for a second or two, not for a 5 s window (docs/tendon.md, "Simulating
stored sessions").

The simulation model is the tracking loop's model (`e2t.tendon.engine.Engine`: the same
myo-sim MyoHand, `tausmooth`, hand) with two changes that provably change nothing in
the dynamics and are checked when it is built: the 864 sites no tendon passes through
are removed (MuJoCo computes every site's pose at every step), and contact is switched
off when no geom that can collide can ever reach another (a bound over every pose the
joints allow). Rollouts of the two models are bitwise equal (tested; on any CPU, as both
run the same code there); the simulation is about 1.4x as fast (bench/bench_simulate.py).
A store simulated on a CPU whose libm takes other code than the converting machine's
(no FMA, another glibc) differs by 1e-13 deg at first, a few 1e-9 deg after 5 s
(docs/distributed.md, "The same bits everywhere").
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import threading
import warnings
import weakref
from collections.abc import Mapping, Sequence

import numpy as np

from e2t.errors import SimulateError
from e2t.hand.myohand import JOINT_NAMES, JointMap

KEYFRAME_EVERY = 100
"""Model frames between stored start states in a run (0.2 s at 500 Hz): a window starts
at most 99 replayed frames after one. Measured costs in docs/store.md."""
KEYFRAME_ARRAYS = ("tendon/keyframe", "tendon/keyframe_qpos", "tendon/keyframe_qvel", "tendon/keyframe_act")


# ---------------------------------------------------------------------------
# the model


@dataclasses.dataclass
class SimModel:
    """The MuJoCo model the simulation steps, and what it changed from the loop's."""

    model: object  # mujoco.MjModel
    dt: float
    nq: int
    nv: int
    na: int
    nu: int
    changed: dict  # what differs from e2t.tendon.engine.Engine's model, and why it changes nothing
    qpos_adr: int  # where qpos starts in a mjSTATE_FULLPHYSICS state


def _tendon_params(params) -> object:
    """An e2t.tendon.params.Params from a Params, a stored parameter dict, or None (default)."""
    from e2t.tendon.params import Params

    if params is None:
        return Params()
    if isinstance(params, Params):
        return params
    if isinstance(params, Mapping):
        names = {f.name for f in dataclasses.fields(Params)}
        return Params(**{k: v for k, v in params.items() if k in names})
    raise TypeError(f"params must be an e2t.tendon.params.Params or a dict, got {type(params).__name__}")


def _spec(hand: str):
    """The uncompiled MjSpec of the MyoHand `e2t.hand.myohand.load_model` compiles."""
    import myo_sim

    from e2t.hand.myohand import myo_sim_build

    with myo_sim_build():  # myo-sim's build without BLAS, as load_model's
        if hand == "right":
            name = "myohand"
            return myo_sim.load_spec(name, build_kwargs={"postures": True} if myo_sim.list_postures(name) else None)
        return myo_sim.FRAGMENT_SPEC_BUILDERS["myohand_l"]()


def _used_sites(m) -> set[str]:
    """Names of the sites tendons pass through (path sites and wrapping side sites)."""
    out = set()
    for w in range(m.nwrap):
        t = int(m.wrap_type[w])
        if t == 3:  # mjWRAP_SITE
            out.add(m.site(int(m.wrap_objid[w])).name)
        elif t in (4, 5) and m.wrap_prm[w] >= 0:  # sphere / cylinder: the side site
            out.add(m.site(int(m.wrap_prm[w])).name)
    return out


_PHYSICS_PREFIXES = ("body_", "jnt_", "dof_", "geom_", "actuator_", "tendon_", "eq_", "qpos0", "qpos_spring")


def _same_physics(a, b) -> str | None:
    """None if models a and b have the same bodies, joints, geoms, actuators, tendons,
    options and tendon sites (by name), else what differs."""
    for name in dir(a):
        if not name.startswith(_PHYSICS_PREFIXES):
            continue
        x, y = getattr(a, name), getattr(b, name, None)
        if isinstance(x, np.ndarray) and not (isinstance(y, np.ndarray) and x.shape == y.shape and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")):
            return name
    for name in ("timestep", "integrator", "cone", "solver", "iterations", "tolerance", "ls_iterations", "gravity", "disableflags", "enableflags", "jacobian"):
        if not np.array_equal(np.asarray(getattr(a.opt, name)), np.asarray(getattr(b.opt, name))):
            return f"opt.{name}"
    for s in _used_sites(a):
        i, j = a.site(s).id, b.site(s).id
        if not (np.array_equal(a.site_pos[i], b.site_pos[j]) and np.array_equal(a.site_quat[i], b.site_quat[j]) and a.site_bodyid[i] == b.site_bodyid[j]):
            return f"site {s}"
    return None


def contact_clearance(m) -> float | None:
    """A lower bound on the distance between any two geoms that may collide (by their
    contype/conaffinity, or as an explicit pair), over every pose the joints allow; None
    if it cannot be bounded this way (free or slide joints, two moving geoms that may
    collide). Each moving geom stays inside a sphere about the anchor of the first joint
    of its chain, of radius the sum of the fixed distances along the chain (anchor to
    anchor, then to the geom) plus its bounding radius; a static geom is its bounding
    sphere, a plane its half-space. Margins are added."""
    import mujoco

    hinge, ball = mujoco.mjtJoint.mjJNT_HINGE.value, mujoco.mjtJoint.mjJNT_BALL.value
    if np.any((m.jnt_type != hinge) & (m.jnt_type != ball)):
        return None
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    moving = m.body_weldid[m.geom_bodyid] != 0

    def sphere(g: int) -> tuple[np.ndarray, float]:
        body, js = int(m.geom_bodyid[g]), []
        while body > 0 and m.body_weldid[body] != 0:  # joints from the root-most to the geom's body
            a, n = m.body_jntadr[body], m.body_jntnum[body]
            js = list(range(a, a + n)) + js
            body = m.body_parentid[body]
        pts = [d.xanchor[j] for j in js] + [d.geom_xpos[g]]
        return pts[0], sum(float(np.linalg.norm(p1 - p0)) for p0, p1 in zip(pts[:-1], pts[1:])) + float(m.geom_rbound[g])

    pairs = [(g1, g2, 0.0) for g1 in range(m.ngeom) for g2 in range(g1 + 1, m.ngeom) if (m.geom_contype[g1] & m.geom_conaffinity[g2]) or (m.geom_contype[g2] & m.geom_conaffinity[g1])]
    pairs += [(int(m.pair_geom1[i]), int(m.pair_geom2[i]), float(m.pair_margin[i])) for i in range(m.npair)]
    best = math.inf
    for g1, g2, margin in pairs:
        if moving[g1] == moving[g2]:
            if moving[g1]:
                return None  # two moving geoms that may touch: not bounded here
            continue  # static geoms never collide with each other
        mov, sta = (g1, g2) if moving[g1] else (g2, g1)
        c, r = sphere(mov)
        margins = margin + float(m.geom_margin[mov]) + float(m.geom_margin[sta])
        if m.geom_type[sta] == mujoco.mjtGeom.mjGEOM_PLANE.value:
            dist = float(d.geom_xmat[sta].reshape(3, 3)[:, 2] @ (c - d.geom_xpos[sta])) - r - margins
        else:
            dist = float(np.linalg.norm(c - d.geom_xpos[sta])) - r - float(m.geom_rbound[sta]) - margins
            if dist <= 0:
                dist = _swept_distance(m, mov, sta) - margins
        best = min(best, dist)
    return best


def _swept_distance(m, mov: int, sta: int, samples: int = 721) -> float:
    """A lower bound on the distance between static geom `sta` and geom `mov` moved by a
    single limited hinge over its whole range (-inf if `mov` has another chain): the
    exact distance (mj_geomDistance) at `samples` angles, less what the geom can move
    between two of them (half the step times its largest distance from the axis)."""
    import mujoco

    body, js = int(m.geom_bodyid[mov]), []
    while body > 0 and m.body_weldid[body] != 0:
        js += list(range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body]))
        body = m.body_parentid[body]
    if len(js) != 1 or m.jnt_type[js[0]] != mujoco.mjtJoint.mjJNT_HINGE.value or not m.jnt_limited[js[0]]:
        return -math.inf
    j = js[0]
    d = mujoco.MjData(m)
    lo, hi = m.jnt_range[j]
    angles = np.linspace(lo, hi, samples)
    dists = []
    for a in angles:
        d.qpos[m.jnt_qposadr[j]] = a
        mujoco.mj_kinematics(m, d)
        dists.append(mujoco.mj_geomDistance(m, d, mov, sta, 10.0, None))
    lever = float(np.linalg.norm(d.geom_xpos[mov] - d.xanchor[j])) + float(m.geom_rbound[mov])
    return float(min(dists)) - 0.5 * float(angles[1] - angles[0]) * lever


@functools.cache
def _sim_model(hand: str, tausmooth: float) -> SimModel:
    import mujoco

    from e2t.tendon.params import Params
    from e2t.tendon.engine import engine

    ref = engine(Params(tausmooth=tausmooth, hand=hand)).model
    changed: dict = {}
    m = None
    try:
        spec = _spec(hand)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
            keep = _used_sites(ref)  # the same spec compiled: the same site names
            dropped = 0
            for s in list(spec.sites):
                if s.name not in keep:
                    spec.delete(s)
                    dropped += 1
            m = spec.compile()
        m.actuator_dynprm[:, 2] = tausmooth
        why = _same_physics(ref, m)
        if why is not None:
            warnings.warn(f"e2t.tendon.simulate: the model without unused sites differs from the tracking loop's in {why}; simulating the loop's model (slower)", stacklevel=3)
            m = None
        else:
            changed["sites"] = f"{dropped} sites no tendon passes through removed ({m.nsite} kept)"
    except Exception as e:  # an unexpected myo-sim: the loop's own model is always right
        warnings.warn(f"e2t.tendon.simulate: could not build the reduced model ({type(e).__name__}: {e}); simulating the loop's model (slower)", stacklevel=3)
        m = None
    if m is None:
        m = copy.copy(ref)
    clearance = contact_clearance(m)
    if clearance is not None and clearance > 0:
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT.value
        changed["contact"] = "disabled: " + (f"no geom that may collide can reach another in any pose (clearance >= {clearance:.3f} m)" if math.isfinite(clearance) else "no two geoms may collide")
    return SimModel(
        model=m, dt=float(m.opt.timestep), nq=m.nq, nv=m.nv, na=m.na, nu=m.nu, changed=changed,
        qpos_adr=int(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_TIME.value)),
    )  # fmt: skip


def sim_model(params=None) -> SimModel:
    """The simulation model for tendon parameters `params` (an `e2t.tendon.params.Params`, a
    store's parameter dict, or None for the defaults), built once per process."""
    p = _tendon_params(params)
    return _sim_model(p.hand, float(p.tausmooth))


# ---------------------------------------------------------------------------
# batched simulation

_POOLS: dict[int, tuple] = {}
_POOL_LOCK = threading.Lock()


def _pool(sm: SimModel, threads: int):
    """A rollout thread pool and its MjData per thread, kept per process."""
    import mujoco
    from mujoco import rollout

    key = (id(sm.model), threads)
    got = _POOLS.get(key)
    if got is None:
        got = _POOLS[key] = (rollout.Rollout(nthread=threads if threads > 1 else 0), [mujoco.MjData(sm.model) for _ in range(threads)], sm)
    return got


def default_threads() -> int:
    import os

    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def _as_states(init_states, sm: SimModel, batch: int | None) -> dict[str, np.ndarray]:
    if isinstance(init_states, Mapping):
        st = {k: np.atleast_2d(np.asarray(init_states[k], dtype=np.float64)) for k in ("qpos", "qvel", "act")}
    elif isinstance(init_states, Sequence):
        st = {k: np.stack([np.asarray(s[k], dtype=np.float64) for s in init_states]) for k in ("qpos", "qvel", "act")}
    else:
        raise SimulateError(f"init_states: expected a dict of arrays qpos/qvel/act (or a list of such dicts), got {type(init_states).__name__}")
    for k, w in (("qpos", sm.nq), ("qvel", sm.nv), ("act", sm.na)):
        if st[k].ndim != 2 or st[k].shape[1] != w:
            raise SimulateError(f"init_states[{k!r}]: expected (windows, {w}), got {st[k].shape}")
        if not np.all(np.isfinite(st[k])):
            raise SimulateError(f"init_states[{k!r}]: NaN or inf in window(s) {np.flatnonzero(~np.isfinite(st[k]).all(axis=1))[:5].tolist()}")
    b = {len(v) for v in st.values()} | ({batch} if batch is not None else set())
    if len(b) != 1:
        raise SimulateError(f"init_states and ctrl disagree on the number of windows: {sorted(b)}")
    return st


def check_ctrl(ctrl: np.ndarray, names: Sequence[str] | None = None) -> None:
    """Controls must be finite and in [0, 1]: a SimulateError naming the first bad window
    (by `names[i]`, or its index) otherwise."""
    bad = ~np.isfinite(ctrl) | (ctrl < 0) | (ctrl > 1)
    if bad.any():
        w, k, j = (int(v[0]) for v in np.nonzero(bad))
        where = names[w] if names is not None else f"window {w}"
        x = ctrl[w]
        what = "NaN or inf" if not np.all(np.isfinite(x)) else f"values outside [0, 1] (min {np.nanmin(x):.4g}, max {np.nanmax(x):.4g})"
        raise SimulateError(f"ctrl of {where}: {what}, first at frame {k}, muscle {j} ({int(bad[w].sum())} bad values)")


def _rollout(sm: SimModel, st: dict[str, np.ndarray], ctrl: np.ndarray, threads: int) -> np.ndarray:
    """qpos (B, n, nq) of frames 0..n-1 from states `st`, under ctrl (B, n - 1, nu)."""
    import mujoco

    m = sm.model
    b = len(st["qpos"])
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
    nstate = mujoco.mj_stateSize(m, spec)
    s0 = np.empty((b, nstate))
    with _POOL_LOCK:
        pool, datas, _ = _pool(sm, max(1, min(int(threads), b)))
        d = datas[0]
        for i in range(b):
            mujoco.mj_resetData(m, d)
            d.qpos[:], d.qvel[:], d.act[:] = st["qpos"][i], st["qvel"][i], st["act"][i]
            mujoco.mj_getState(m, d, s0[i], spec)
        n = ctrl.shape[1] + 1
        q = np.empty((b, n, sm.nq))
        q[:, 0] = st["qpos"]
        if n > 1:
            for dd in datas:
                dd.warning[mujoco.mjtWarning.mjWARN_BADQACC.value].number = 0
            state, _ = pool.rollout(m, datas, s0, np.ascontiguousarray(ctrl, dtype=np.float64), initial_warmstart=np.zeros((b, m.nv)))
            q[:, 1:] = state[:, :, sm.qpos_adr : sm.qpos_adr + sm.nq]
            if any(dd.warning[mujoco.mjtWarning.mjWARN_BADQACC.value].number for dd in datas):
                warnings.warn("e2t.tendon.simulate: MuJoCo reported an unstable simulation (bad qacc) in this batch; its poses after that are not meaningful", stacklevel=3)
    return q


def simulate(init_states, ctrl, *, threads: int | None = None, at_source: bool = False, params=None, joint_map: JointMap | None = None, names: Sequence[str] | None = None):
    """Simulate MyoHand under `ctrl` from `init_states`, many windows at once.

    `init_states`: a dict with ``qpos`` (B, 23), ``qvel`` (B, 23), ``act`` (B, 39) (or a
    list of B such dicts, or one state without the B axis). `ctrl`: (B, n, 39) controls in
    [0, 1] at the model rate (500 Hz), ``ctrl[:, k]`` applied from frame k to k+1 (the
    last one is not used), or (n, 39) for one window. `params`: the tendon parameters
    of the run (an `e2t.tendon.params.Params` or a store's parameter dict: ``tausmooth`` and
    ``hand`` decide the model); `joint_map`: the map of the run (default: e2t's).
    `threads`: rollout threads (default: the cores this process may use).

    Returns the 20 emg2pose angles (radians) of frames 0..n-1, (B, n, 20) (or (n, 20)),
    frame 0 being the initial state's pose; with `at_source`, also the same at 2 kHz,
    (B, 4 n, 20) (sample j at 2 kHz time j/2000 s after frame 0), as a pair.
    """
    sm = sim_model(params)
    c = np.asarray(ctrl, dtype=np.float64)
    single = c.ndim == 2
    if single:
        c = c[None]
    if c.ndim != 3 or c.shape[2] != sm.nu or c.shape[1] < 1:
        raise SimulateError(f"ctrl: expected (windows, frames >= 1, {sm.nu}) or (frames, {sm.nu}), got {np.shape(ctrl)}")
    if isinstance(init_states, Mapping) and np.ndim(init_states["qpos"]) == 1 and not single:
        raise SimulateError("init_states: one state given for several windows of ctrl")
    st = _as_states(init_states, sm, len(c))
    check_ctrl(c[:, :-1], names)
    jm = joint_map or JointMap.default()
    qidx = jm.qpos_index(sm.model)
    q = _rollout(sm, st, c[:, :-1], threads or default_threads())
    angles = jm.to_emg2pose(q[:, :, qidx])
    if at_source:
        up = np.stack([upsample(a) for a in angles])
        return (angles[0], up[0]) if single else (angles, up)
    return angles[0] if single else angles


def upsample(angles: np.ndarray, factor: int = 4) -> np.ndarray:
    """(n, C) model-rate values -> (factor n, C) at the source rate, by the Rust
    polyphase resampler (as the loader brings the stored controls to 2 kHz): sample j is
    at frame j / factor. The samples after the last simulated frame are NaN (and so is a
    NaN tail: a window stopped at the end of its run)."""
    import e2t._core as _core

    a = np.asarray(angles, dtype=np.float64)
    ok = np.flatnonzero(~np.isnan(a).any(axis=1))
    out = np.full((factor * len(a), a.shape[1]), np.nan)
    n = int(ok[-1]) + 1 if len(ok) else 0
    if n:
        m = factor * (n - 1) + 1
        out[:m] = np.asarray(_core.resample(np.ascontiguousarray(a[:n]), factor, 1))[:m]
    return out


# ---------------------------------------------------------------------------
# start states in the store


def keyframe_arrays(result, every: int = KEYFRAME_EVERY) -> dict[str, np.ndarray]:
    """The start states a store keeps for a tendon result: the exact float64 qpos, qvel
    and act at the first frame of every valid run and every `every` frames after it
    (``tendon/keyframe*``). Empty if the result has no velocities (an older or a
    stand-in computation)."""
    qvel = getattr(result, "qvel", None)
    if qvel is None or getattr(result, "qpos", None) is None:
        return {}
    frames = [f for r in result.runs for f in range(int(r["first_frame"]), int(r["first_frame"]) + int(r["frames"]), every)]
    f = np.asarray(frames, dtype=np.int64)
    return {
        "tendon/keyframe": f,
        "tendon/keyframe_qpos": np.ascontiguousarray(np.asarray(result.qpos, dtype=np.float64)[f]),
        "tendon/keyframe_qvel": np.ascontiguousarray(np.asarray(qvel, dtype=np.float64)[f]),
        "tendon/keyframe_act": np.ascontiguousarray(np.asarray(result.act, dtype=np.float64)[f]),
    }


def keyframe_attrs(every: int = KEYFRAME_EVERY) -> dict:
    return {
        "every": int(every),
        "arrays": list(KEYFRAME_ARRAYS),
        "meaning": "exact (float64) MyoHand state at each keyframe: the first frame of every valid run and every `every` frames after it; "
        "the state at any frame is the keyframe before it resumed with the stored controls (the ones the loop applied)",
    }


def _missing(session) -> str:
    return (
        f"session {session.name!r} of {session.store.url} has no stored start states ({', '.join(KEYFRAME_ARRAYS)}): "
        "it was converted by an older e2t. Convert it again (e2t convert SRC DST: sessions converted with other parameters are redone) to simulate it"
    )


_KEYFRAMES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _states(session) -> dict:
    """A session's keyframes, read once per session object (kept while it lives)."""
    got = _KEYFRAMES.get(session)
    if got is not None:
        return got
    try:
        arrs = {k.split("/", 1)[1]: np.asarray(session.array(k)[...]) for k in KEYFRAME_ARRAYS}
    except KeyError:
        raise SimulateError(_missing(session)) from None
    p = session.params
    if int(p.get("ctrl_bits", 52)) != int(p.get("keep_bits", session.attrs.get("keep_bits", 23))):
        raise SimulateError(f"session {session.name!r}: its controls were applied at {p.get('ctrl_bits')} mantissa bits but stored at {p.get('keep_bits')}: the stored controls do not reproduce its states")
    runs = [(int(r["first_frame"]), int(r["frames"])) for r in session.runs]
    jm = (session.report.get("model") or {}).get("joint_map")
    got = {**arrs, "runs": runs, "params": p, "joint_map": JointMap.from_dict(jm) if jm else JointMap.default()}
    _KEYFRAMES[session] = got
    return got


def _run_of(runs: list[tuple[int, int]], k: int) -> tuple[int, int] | None:
    for f0, n in runs:
        if f0 <= k < f0 + n:
            return f0, n
    return None


def start_state(session, frame: int, *, threads: int | None = None) -> dict[str, np.ndarray]:
    """The recorded MyoHand state (qpos, qvel, act) at model frame `frame` of a stored
    session: its keyframe resumed with the stored controls."""
    kf = _states(session)
    run = _run_of(kf["runs"], int(frame))
    if run is None:
        raise SimulateError(f"session {session.name!r}: frame {frame} is not in a valid run (runs: {kf['runs'][:5]})")
    i = int(np.searchsorted(kf["keyframe"], frame, side="right")) - 1
    j = int(kf["keyframe"][i])
    st = {"qpos": kf["keyframe_qpos"][i], "qvel": kf["keyframe_qvel"][i], "act": kf["keyframe_act"][i]}
    if j == frame:
        return {k: v.copy() for k, v in st.items()}
    import mujoco

    sm = sim_model(kf["params"])
    ctrl = np.asarray(session.tendon.ctrl[j:frame], dtype=np.float64)
    s0 = np.empty((1, mujoco.mj_stateSize(sm.model, mujoco.mjtState.mjSTATE_FULLPHYSICS.value)))
    with _POOL_LOCK:
        pool, datas, _ = _pool(sm, 1)
        d = datas[0]
        mujoco.mj_resetData(sm.model, d)
        d.qpos[:], d.qvel[:], d.act[:] = st["qpos"], st["qvel"], st["act"]
        mujoco.mj_getState(sm.model, d, s0[0], mujoco.mjtState.mjSTATE_FULLPHYSICS.value)
        state, _ = pool.rollout(sm.model, datas, s0, ctrl[None], initial_warmstart=np.zeros((1, sm.nv)))
        mujoco.mj_setState(sm.model, d, state[0, -1], mujoco.mjtState.mjSTATE_FULLPHYSICS.value)
        return {"qpos": d.qpos.copy(), "qvel": d.qvel.copy(), "act": d.act.copy()}


def simulate_session(session, ctrl, start_frame=0, *, threads: int | None = None, at_source: bool = False):
    """Windows of a stored session, each simulated from the recorded state at its first
    frame. `ctrl`: (n, 39) for one window starting at model frame `start_frame` (an int),
    or (B, n, 39) / a list of B arrays with `start_frame` a list of B frames. A window
    that reaches the end of its valid run stops there: its poses after the run are NaN.

    Returns (n, 20) radians at the model rate (or a list of them), frame 0 being the
    recorded pose at `start_frame`; with `at_source` the 2 kHz poses (4 n, 20) instead.

    Every window replays the stored controls from the keyframe before its start (at most
    `KEYFRAME_EVERY` - 1 frames) in the same rollout: one window and a batch give
    exactly the same poses."""
    kf = _states(session)
    one = np.ndim(start_frame) == 0
    starts = [int(start_frame)] if one else [int(k) for k in start_frame]
    ctrls = [np.asarray(ctrl, dtype=np.float64)] if one else [np.asarray(c, dtype=np.float64) for c in ctrl]
    if len(starts) != len(ctrls):
        raise SimulateError(f"{len(starts)} start frames for {len(ctrls)} windows of controls")
    sm = sim_model(kf["params"])
    plans = []
    for w, (k, c) in enumerate(zip(starts, ctrls)):
        where = f"window {w} of session {session.name!r} (frame {k})"
        if c.ndim != 2 or c.shape[1] != sm.nu or len(c) < 1:
            raise SimulateError(f"ctrl of {where}: expected (frames >= 1, {sm.nu}), got {c.shape}")
        run = _run_of(kf["runs"], k)
        if run is None:
            raise SimulateError(f"{where}: frame {k} is not in a valid run (runs: {kf['runs'][:5]}{'...' if len(kf['runs']) > 5 else ''})")
        f0, nr = run
        n = min(len(c), f0 + nr - k)  # stops at the end of the run
        check_ctrl(c[None, : n - 1], [where])
        i = int(np.searchsorted(kf["keyframe"], k, side="right")) - 1
        j = int(kf["keyframe"][i])
        plans.append((i, j, k, n, c))
    steps = max(k - j + n - 1 for _, j, k, n, _ in plans)
    b = len(plans)
    cc = np.zeros((b, steps, sm.nu))
    st = {"qpos": np.empty((b, sm.nq)), "qvel": np.empty((b, sm.nv)), "act": np.empty((b, sm.na))}
    for w, (i, j, k, n, c) in enumerate(plans):
        st["qpos"][w], st["qvel"][w], st["act"][w] = kf["keyframe_qpos"][i], kf["keyframe_qvel"][i], kf["keyframe_act"][i]
        if k > j:
            cc[w, : k - j] = np.asarray(session.tendon.ctrl[j:k], dtype=np.float64)
        cc[w, k - j : k - j + n - 1] = c[: n - 1]
        cc[w, k - j + n - 1 :] = cc[w, max(0, k - j + n - 2)]  # padding to the batch's length: not looked at
    q = _rollout(sm, st, cc, threads or default_threads())
    jm = kf["joint_map"]
    qidx = jm.qpos_index(sm.model)
    out = []
    for w, (i, j, k, n, c) in enumerate(plans):
        a = np.full((len(c), len(JOINT_NAMES)), np.nan)
        a[:n] = jm.to_emg2pose(q[w, k - j : k - j + n][:, qidx])
        out.append(upsample(a) if at_source else a)
    return out[0] if one else out


# ---------------------------------------------------------------------------
# the benchmark setting


__all__ = [
    "KEYFRAME_EVERY",
    "SimModel",
    "SimulateError",
    "check_ctrl",
    "contact_clearance",
    "keyframe_arrays",
    "sim_model",
    "simulate",
    "simulate_session",
    "start_state",
    "upsample",
]
