"""The box-QP solvers and the tendon step of e2t._core against independent references.

References: Python Clarabel (an interior-point solver, not ours) on the same QPs, and a
direct numpy implementation of steps 4-6 of the method, built from MuJoCo's own muscle
functions, on real MyoHand frames.
"""

from __future__ import annotations

import warnings

import clarabel
import mujoco
import numpy as np
import pytest
import scipy.sparse as sp

from e2t import _core

# ---------------------------------------------------------------------------------
# helpers


def clarabel_box(P, q, lb, ub, tol=1e-10):
    """Python Clarabel on min 1/2 x'Px + q'x, lb <= x <= ub (finite bounds rows only).
    The objective is scaled to O(1) data so that its tolerances act as relative ones.
    Returns x clamped into the bounds (interior-point iterates miss them by tol)."""
    n = len(q)
    s = 1.0 / max(np.abs(P).max(), np.abs(q).max(), 1e-300)
    rows, b = [], []
    for i in range(n):
        if np.isfinite(ub[i]):
            r = np.zeros(n)
            r[i] = 1
            rows.append(r)
            b.append(ub[i])
    for i in range(n):
        if np.isfinite(lb[i]):
            r = np.zeros(n)
            r[i] = -1
            rows.append(r)
            b.append(-lb[i])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
    solver = clarabel.DefaultSolver(sp.csc_matrix(np.triu(P * s)), q * s, sp.csc_matrix(np.array(rows)),
                                    np.array(b), [clarabel.NonnegativeConeT(len(b))], settings)
    sol = solver.solve()
    assert str(sol.status) == "Solved", sol.status
    return np.clip(np.array(sol.x), lb, ub)


def objective(P, q, x):
    return 0.5 * x @ P @ x + q @ x


def kkt_residual(P, q, lb, ub, x):
    """Largest violation of the box-QP optimality conditions, relative to the gradient's
    scale: g = Px + q must vanish inside the box and point outwards at a bound."""
    g = P @ x + q
    scale = max(np.abs(q).max(), np.abs(P @ x).max(), 1e-300)
    at_lb, at_ub = x <= lb, x >= ub
    viol = np.where(at_lb & at_ub, 0.0,
                    np.where(at_lb, np.maximum(-g, 0), np.where(at_ub, np.maximum(g, 0), np.abs(g))))
    return max(viol.max() / scale, (lb - x).max(), (x - ub).max())


def assert_same_optimum(P, q, lb, ub, x, x_ref, rtol=1e-8):
    f, f_ref = objective(P, q, x), objective(P, q, x_ref)
    scale = max(abs(f), abs(f_ref), 1e-300)
    assert np.all(x >= lb) and np.all(x <= ub)
    # the reference is feasible, so it bounds the optimum from above
    assert f <= f_ref + rtol * scale, (f, f_ref)
    assert abs(f - f_ref) <= rtol * scale, (f, f_ref, (f - f_ref) / scale)
    assert kkt_residual(P, q, lb, ub, x) < 1e-9


# ---------------------------------------------------------------------------------
# random problems


def random_problem(rng, kind, n=39, r=23):
    if kind == "pd":
        B = rng.normal(size=(n + 5, n))
        P = B.T @ B + 1e-3 * np.eye(n)
        q = 3 * rng.normal(size=n)
    elif kind in ("psd_range", "psd_generic"):
        A = rng.normal(size=(r, n))
        P = 2 * A.T @ A
        q = 2 * A.T @ (5 * rng.normal(size=r)) if kind == "psd_range" else rng.normal(size=n)
    elif kind == "zero":
        P = np.zeros((n, n))
        q = rng.normal(size=n)
    else:
        raise ValueError(kind)
    lb = -2 * rng.random(n)
    ub = lb + 2 * rng.random(n)
    return P, q, lb, ub


@pytest.mark.parametrize("kind", ["pd", "psd_range", "psd_generic", "zero"])
def test_random_problems_match_python_clarabel(kind):
    rng = np.random.default_rng({"pd": 1, "psd_range": 2, "psd_generic": 3, "zero": 4}[kind])
    iters = []
    for trial in range(25):
        P, q, lb, ub = random_problem(rng, kind)
        x0 = 3 * rng.normal(size=len(q)) if trial % 2 else None
        x, status, it = _core.boxqp_solve(P, q, lb, ub, x0)
        assert status == "converged"
        iters.append(it)
        x_ref = clarabel_box(P, q, lb, ub)
        assert_same_optimum(P, q, lb, ub, x, x_ref)
        # the Rust Clarabel path gives the same optimum too
        xc, status_c, it_c = _core.boxqp_solve(P, q, lb, ub, solver="clarabel")
        assert status_c == "converged" and it_c > 0
        assert_same_optimum(P, q, lb, ub, x, xc)
    assert max(iters) < 100


def test_degenerate_problems():
    rng = np.random.default_rng(5)
    n = 12
    A = rng.normal(size=(5, n))
    P = A.T @ A
    P[3, :] = P[:, 3] = 0.0  # a variable that does not enter the quadratic
    q = np.zeros(n)
    q[3] = 1.0
    lb, ub = -np.ones(n), np.ones(n)
    lb[0] = ub[0] = 0.25  # fixed variables
    lb[5] = ub[5] = -0.5
    x, status, _ = _core.boxqp_solve(P, q, lb, ub, np.full(n, 100.0))
    assert status == "converged"
    assert x[0] == 0.25 and x[5] == -0.5 and x[3] == -1.0
    assert_same_optimum(P, q, lb, ub, x, clarabel_box(P, q, lb, ub))
    # infinite bounds with a positive definite P: the unconstrained minimiser
    B = rng.normal(size=(n, n))
    P = B.T @ B + np.eye(n)
    q = rng.normal(size=n)
    x, status, it = _core.boxqp_solve(P, q, np.full(n, -np.inf), np.full(n, np.inf))
    assert status == "converged" and it == 1
    np.testing.assert_allclose(P @ x, -q, atol=1e-10)
    # warm start at the solution: no iteration needed
    P, q, lb, ub = random_problem(rng, "psd_range")
    x, status, _ = _core.boxqp_solve(P, q, lb, ub)
    x2, status2, it2 = _core.boxqp_solve(P, q, lb, ub, x)
    assert status2 == "converged" and it2 == 0 and np.array_equal(x, x2)


def test_boxqp_statuses_and_validation():
    P = np.eye(2)
    with pytest.raises(ValueError, match="P"):
        _core.boxqp_solve(np.eye(3), np.zeros(2), -np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match="lb"):
        _core.boxqp_solve(P, np.zeros(2), -np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match="x0"):
        _core.boxqp_solve(P, np.zeros(2), -np.ones(2), np.ones(2), np.zeros(1))
    with pytest.raises(ValueError, match="solver"):
        _core.boxqp_solve(P, np.zeros(2), -np.ones(2), np.ones(2), solver="osqp")
    for solver in ("newton", "clarabel"):
        _, status, _ = _core.boxqp_solve(P, np.array([np.nan, 0.0]), -np.ones(2), np.ones(2), solver=solver)
        assert status == "non_finite_input"
        _, status, _ = _core.boxqp_solve(P, np.zeros(2), np.array([1.0, -1.0]), np.array([0.0, 1.0]),
                                         solver=solver)
        assert status == "invalid_bounds"
    # singular P, a free null direction with a linear term: unbounded below
    _, status, _ = _core.boxqp_solve(np.diag([1.0, 0.0]), np.array([0.5, 1.0]), np.array([-1.0, -np.inf]),
                                     np.array([1.0, np.inf]))
    assert status == "unbounded"


# ---------------------------------------------------------------------------------
# real MyoHand frames

TAUSMOOTH = 5.0


@pytest.fixture(scope="module")
def hand():
    import myo_sim

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m, _ = myo_sim.load("myohand")
    m.actuator_dynprm[:, 2] = TAUSMOOTH  # as the paper and the tutorial
    return m


def myohand_frames(m, T, seed=0):
    """Per-frame QP inputs along a smooth reference trajectory, by steps 1-3 of the
    method (open loop: the 'current' state is the previous reference frame)."""
    d, d2 = mujoco.MjData(m), mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    dt = m.opt.timestep
    t = np.arange(T + 2) * dt
    lo, hi = m.jnt_range.T
    mid, amp = (lo + hi) / 2, (hi - lo) / 2 * 0.6
    f, ph = rng.uniform(0.5, 2, m.nv), rng.uniform(0, 2 * np.pi, m.nv)
    qref = mid + amp * np.sin(2 * np.pi * f * t[:, None] + ph)
    frames = []
    for i in range(T):
        qpos, target = qref[i + 1], qref[i + 2]
        qvel = (qref[i + 1] - qref[i]) / dt
        d.qpos[:], d.qvel[:] = qpos, qvel
        d.qacc[:] = ((target - qpos) / dt - qvel) / dt
        flags = m.opt.disableflags
        m.opt.disableflags = flags | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        mujoco.mj_inverse(m, d)
        m.opt.disableflags = flags
        qfrc = d.qfrc_inverse.copy() / 100
        d2.qpos[:], d2.qvel[:] = target, (target - qpos) / dt / 5
        mujoco.mj_fwdPosition(m, d2)
        mujoco.mj_fwdVelocity(m, d2)
        moment = np.zeros((m.nu, m.nv))
        mujoco.mju_sparse2dense(moment, d2.actuator_moment, d2.moment_rownnz, d2.moment_rowadr, d2.moment_colind)
        frames.append((qfrc, moment, d2.actuator_length.copy(), d2.actuator_velocity.copy()))
    return frames


def reference_qp(m, qfrc, moment, length, velocity, act, effort=0.0):
    """Steps 4-5 of the method in numpy, with MuJoCo's own muscle functions."""
    dt = m.opt.timestep
    gain = np.array([min(-1.0, mujoco.mju_muscleGain(length[i], velocity[i], m.actuator_lengthrange[i],
                                                     m.actuator_acc0[i], m.actuator_gainprm[i, :9]))
                     for i in range(m.nu)])
    bias = np.array([mujoco.mju_muscleBias(length[i], m.actuator_lengthrange[i], m.actuator_acc0[i],
                                           m.actuator_biasprm[i, :9]) for i in range(m.nu)])
    dp = m.actuator_dynprm
    tA = dp[:, 0] * (0.5 + 1.5 * act)
    tD = dp[:, 1] / (0.5 + 1.5 * act)
    tau1 = (tA - tD) * 1.875 / dp[:, 2]
    tau2 = (tA + tD) / 2
    AM = moment.T
    k = AM @ (gain * act) + AM @ bias - qfrc
    P = 2 * AM.T @ AM + effort * np.eye(m.nu)
    q = 2 * AM.T @ k
    lb = dt * gain * (1 - act) / ((1 - act) * tau1 + tau2)
    ub = dt * gain * (-act) / (-act * tau1 + tau2)
    return P, q, lb, ub, gain, tau1, tau2


def reference_ctrl(m, act, x, gain, tau1, tau2):
    """Step 6 and MuJoCo's activation update."""
    dt = m.opt.timestep
    ctrl = np.clip(act + x * tau2 / (dt * gain - x * tau1), 0, 1)
    act_next = act + dt * np.array([mujoco.mju_muscleDynamics(ctrl[i], act[i], m.actuator_dynprm[i, :3])
                                    for i in range(m.nu)])
    return ctrl, act_next


def stepper(m, **kw):
    return _core.TendonStepper(m.actuator_lengthrange, m.actuator_acc0, m.actuator_gainprm, m.actuator_biasprm,
                               m.actuator_dynprm, m.opt.timestep, **kw)


def test_boxqp_on_myohand_frames_matches_clarabel(hand):
    m = hand
    frames = myohand_frames(m, 60, seed=1)
    rng = np.random.default_rng(0)
    act = rng.uniform(0.0, 0.6, m.nu)
    x = None
    iters = []
    interior_counts = []
    for qfrc, moment, length, velocity in frames:
        P, q, lb, ub, gain, tau1, tau2 = reference_qp(m, qfrc, moment, length, velocity, act)
        assert np.linalg.matrix_rank(P) <= m.nv < m.nu
        x, status, it = _core.boxqp_solve(P, q, lb, ub, x)  # warm-started from the last frame
        assert status == "converged"
        iters.append(it)
        assert_same_optimum(P, q, lb, ub, x, clarabel_box(P, q, lb, ub))
        interior_counts.append(int(np.sum((x > lb) & (x < ub))))
        ctrl, act = reference_ctrl(m, act, x, gain, tau1, tau2)
        assert np.all((ctrl >= 0) & (ctrl <= 1))
    assert np.mean(iters) < 4, iters
    # the optimum is not at a vertex: there are free variables (the tracking is exact
    # in some joints) yet they are fewer than the 39 muscles
    assert 0 < max(interior_counts) < m.nu


def test_tendon_stepper_with_effort_matches_numpy_reference(hand):
    """effort > 0: the optimum is unique, so the controls must agree."""
    m = hand
    effort = 1e-5
    frames = myohand_frames(m, 40, seed=2)
    st = stepper(m, effort=effort)
    act = np.full(m.nu, 0.05)
    worst = 0.0
    for qfrc, moment, length, velocity in frames:
        P, q, lb, ub, gain, tau1, tau2 = reference_qp(m, qfrc, moment, length, velocity, act, effort)
        x_ref = clarabel_box(P, q, lb, ub, tol=1e-12)
        ctrl_ref, act_next_ref = reference_ctrl(m, act, x_ref, gain, tau1, tau2)
        ctrl, act_next, status, it = st.step(qfrc, moment, length, velocity, act)
        assert status == "converged"
        np.testing.assert_allclose(ctrl, ctrl_ref, rtol=0, atol=1e-6)
        np.testing.assert_allclose(act_next, act_next_ref, rtol=0, atol=1e-6)
        f_ref = objective(P, q, x_ref)
        assert st.last_objective <= f_ref + 1e-8 * abs(f_ref)
        assert abs(st.last_objective - f_ref) <= 1e-8 * abs(f_ref)
        worst = max(worst, np.abs(ctrl - ctrl_ref).max())
        act = act_next_ref
    assert worst < 1e-6


def test_tendon_stepper_without_effort_reaches_the_optimum(hand):
    """effort = 0 (the paper's QP): the minimiser is not unique; the objective is."""
    m = hand
    frames = myohand_frames(m, 40, seed=3)
    sts = {s: stepper(m, solver=s) for s in ("newton", "clarabel")}
    act = np.full(m.nu, 0.2)
    ctrl_gap = 0.0
    for qfrc, moment, length, velocity in frames:
        P, q, lb, ub, gain, tau1, tau2 = reference_qp(m, qfrc, moment, length, velocity, act)
        f_ref = objective(P, q, clarabel_box(P, q, lb, ub))
        out = {s: st.step(qfrc, moment, length, velocity, act) for s, st in sts.items()}
        assert out["newton"][2] == "converged"
        assert out["clarabel"][2] in ("converged", "stalled")
        for s, st in sts.items():
            tol = 1e-8 if s == "newton" else 1e-6  # Rust Clarabel at its own 1e-10 tolerances
            assert abs(st.last_objective - f_ref) <= tol * abs(f_ref), (s, st.last_objective, f_ref)
        assert sts["newton"].last_objective <= f_ref + 1e-8 * abs(f_ref)
        ctrl, act_next = out["newton"][0], out["newton"][1]
        assert np.all((ctrl >= 0) & (ctrl <= 1))
        ctrl_gap = max(ctrl_gap, np.abs(ctrl - out["clarabel"][0]).max())
        act = act_next
    # (not unique: the two solvers' controls do differ)
    assert ctrl_gap > 1e-4


def test_run_equals_steps_and_reset(hand):
    m = hand
    frames = myohand_frames(m, 12, seed=4)
    qfrc = np.stack([f[0] for f in frames])
    moment = np.stack([f[1] for f in frames])
    length = np.stack([f[2] for f in frames])
    velocity = np.stack([f[3] for f in frames])
    act0 = np.full(m.nu, 0.1)
    st = stepper(m, effort=1e-6)
    ctrl, act, statuses, iters = st.run(qfrc, moment, length, velocity, act0)
    assert ctrl.shape == act.shape == (12, m.nu) and iters.shape == (12,)
    assert statuses == ["converged"] * 12
    st2 = stepper(m, effort=1e-6)
    a = act0
    for t in range(12):
        c, a, status, it = st2.step(qfrc[t], moment[t], length[t], velocity[t], a)
        assert np.array_equal(c, ctrl[t]) and np.array_equal(a, act[t]) and it == iters[t]
    # warm start: the same frame again needs no iteration; reset drops the warm start
    _, _, _, it = st2.step(qfrc[-1], moment[-1], length[-1], velocity[-1], act[-2])
    assert it == 0
    st2.reset()
    assert st2.last_objective is None
    _, _, _, it = st2.step(qfrc[-1], moment[-1], length[-1], velocity[-1], act[-2])
    assert it > 0


def test_fortran_ordered_inputs_are_read_by_rows(hand):
    """A moment matrix (or a run's block of them) in Fortran order, as a transpose gives,
    steps exactly as its C-ordered copy: the data is read in C order, not memory order."""
    m = hand
    frames = myohand_frames(m, 6, seed=5)
    act0 = np.full(m.nu, 0.1)
    args = (m.actuator_lengthrange, m.actuator_acc0, m.actuator_gainprm, m.actuator_biasprm, m.actuator_dynprm, m.opt.timestep)
    for cls in (_core.TendonStepper, _core.TrackStepper):
        c_st, f_st = cls(*args), cls(*args)
        for qfrc, moment, length, velocity in frames:
            f_moment = np.asfortranarray(moment)
            assert f_moment.flags.f_contiguous and not f_moment.flags.c_contiguous
            want = c_st.step(qfrc, np.ascontiguousarray(moment), length, velocity, act0)
            got = f_st.step(qfrc, f_moment, length, velocity, act0)
            assert all(np.array_equal(g, w) for g, w in zip(got, want))
    qfrc, moment, length, velocity = (np.stack([f[k] for f in frames]) for k in range(4))
    want = stepper(m).run(qfrc, moment, length, velocity, act0)
    got = stepper(m).run(np.asfortranarray(qfrc), np.asfortranarray(moment), np.asfortranarray(length),
                         np.asfortranarray(velocity), act0)
    assert all(np.array_equal(g, w) for g, w in zip(got, want))


def test_both_steppers_show_their_settings(hand):
    m = hand
    args = (m.actuator_lengthrange, m.actuator_acc0, m.actuator_gainprm, m.actuator_biasprm, m.actuator_dynprm, 0.002)
    for cls in (_core.TendonStepper, _core.TrackStepper):
        st = cls(*args, solver="clarabel", effort=0.5)
        assert repr(st) == f'{cls.__name__}(nu={m.nu}, dt=0.002, solver="clarabel", effort=0.5)'


def test_stepper_validation(hand):
    m = hand
    with pytest.raises(ValueError, match="tausmooth"):
        _core.TendonStepper(m.actuator_lengthrange, m.actuator_acc0, m.actuator_gainprm, m.actuator_biasprm,
                            np.tile([0.01, 0.04, 0.0], (m.nu, 1)), m.opt.timestep)
    with pytest.raises(ValueError, match="gainprm"):
        _core.TendonStepper(m.actuator_lengthrange, m.actuator_acc0, m.actuator_gainprm[:, :8],
                            m.actuator_biasprm, m.actuator_dynprm, m.opt.timestep)
    with pytest.raises(ValueError, match="dt"):
        stepper(m, solver="newton").__class__(m.actuator_lengthrange, m.actuator_acc0, m.actuator_gainprm,
                                              m.actuator_biasprm, m.actuator_dynprm, -1.0)
    with pytest.raises(ValueError, match="effort"):
        stepper(m, effort=-1.0)
    with pytest.raises(ValueError, match="solver"):
        stepper(m, solver="osqp")
    st = stepper(m)
    assert st.nu == m.nu and st.solver == "newton" and st.effort == 0.0 and st.dt == m.opt.timestep
    qfrc, moment, length, velocity = myohand_frames(m, 1)[0]
    act = np.full(m.nu, 0.1)
    with pytest.raises(ValueError, match="moment"):
        st.step(qfrc, moment[:, :-1], length, velocity, act)
    with pytest.raises(ValueError, match="act"):
        st.step(qfrc, moment, length, velocity, act[:-1])
    bad = qfrc.copy()
    bad[0] = np.nan
    ctrl, act_next, status, it = st.step(bad, moment, length, velocity, act)
    assert status == "non_finite_input" and np.all(np.isnan(ctrl)) and np.all(np.isnan(act_next))
