"""A direct, straightforward implementation of the tutorial's per-frame procedure, as the
oracle of the `paper` preset: MuJoCo's own mj_inverse, a second MjData at the target
state advanced with mj_step1, MuJoCo's own muscle functions called per muscle, the QP
built from the paper's equations and solved by Clarabel (Python), then mj_step.
Slow by design; nothing here is shared with e2t's implementation."""

from __future__ import annotations

import clarabel
import mujoco
import numpy as np
from scipy import sparse


def solve_box_qp(P, q, lb, ub):
    n = len(q)
    scale = 1.0 / max(np.abs(P).max(), np.abs(q).max())  # objectives here are ~1e-6: scale for the tolerances
    P, q = P * scale, q * scale
    A = sparse.vstack([sparse.eye(n), -sparse.eye(n)]).tocsc()
    b = np.concatenate([ub, -lb])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
    solver = clarabel.DefaultSolver(sparse.triu(sparse.csc_matrix(P)).tocsc(), q, A, b, [clarabel.NonnegativeConeT(2 * n)], settings)
    sol = solver.solve()
    assert str(sol.status) in ("Solved", "AlmostSolved"), sol.status
    return polish(P, q, lb, ub, np.array(sol.x))


def polish(P, q, lb, ub, x, tol=1e-5, rounds=10):
    """An interior-point answer sits a hair inside its active bounds. Guess the active
    set from it (within `tol` of the box width), solve the free variables exactly, and
    correct the guess (release bounds whose multiplier has the wrong sign, fix variables
    that left the box) until the KKT conditions hold. Kept only if no worse."""
    width = np.maximum(ub - lb, 1e-300)
    at_lo, at_hi = (x - lb) < tol * width, (ub - x) < tol * width

    def obj(z):
        return 0.5 * z @ P @ z + q @ z

    for _ in range(rounds):
        y = x.copy()
        y[at_lo], y[at_hi] = lb[at_lo], ub[at_hi]
        free = ~(at_lo | at_hi)
        if free.any():
            fixed = ~free
            rhs = -(q[free] + P[np.ix_(free, fixed)] @ y[fixed])
            y[free] = np.linalg.solve(P[np.ix_(free, free)], rhs)
        g = P @ y + q
        out_lo, out_hi = free & (y < lb), free & (y > ub)
        wrong_lo, wrong_hi = at_lo & (g < 0), at_hi & (g > 0)
        if not (out_lo.any() or out_hi.any() or wrong_lo.any() or wrong_hi.any()):
            if obj(y) <= obj(x) + 1e-12 * abs(obj(x)):
                return y
            return x
        at_lo = (at_lo & ~wrong_lo) | out_lo
        at_hi = (at_hi & ~wrong_hi) | out_hi
    return x


def tutorial_loop(model, ref, *, qfrc_scaler=100.0, qvel_scaler=5.0, effort=0.0):
    """ref: (n, nq) target qpos at the model rate. Returns qpos (n, nq), ctrl (n-1, nu)."""
    m = model
    d = mujoco.MjData(m)
    d.qpos[:] = ref[0]
    mujoco.mj_forward(m, d)
    nu, nv, dt = m.nu, m.nv, m.opt.timestep
    qpos, ctrls = [d.qpos.copy()], []
    for t in range(len(ref) - 1):
        target = ref[t + 1]
        # 1-2: joint force by inverse dynamics, constraints disabled for this call only
        inv = mujoco.MjData(m)
        inv.qpos[:], inv.qvel[:], inv.act[:] = d.qpos, d.qvel, d.act
        inv.qacc[:] = ((target - d.qpos) / dt - d.qvel) / dt
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        mujoco.mj_inverse(m, inv)
        m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        qfrc = inv.qfrc_inverse.copy() / qfrc_scaler
        # 3: muscle quantities and moments at the target state
        tgt = mujoco.MjData(m)
        tgt.qpos[:] = target
        tgt.qvel[:] = (target - d.qpos) / dt / qvel_scaler
        tgt.act[:] = d.act
        mujoco.mj_step1(m, tgt)
        gain = np.array([min(-1.0, mujoco.mju_muscleGain(tgt.actuator_length[i], tgt.actuator_velocity[i],
                                                        m.actuator_lengthrange[i], m.actuator_acc0[i],
                                                        m.actuator_gainprm[i, :9])) for i in range(nu)])
        bias = np.array([mujoco.mju_muscleBias(tgt.actuator_length[i], m.actuator_lengthrange[i],
                                               m.actuator_acc0[i], m.actuator_biasprm[i, :9]) for i in range(nu)])
        moment = np.zeros((nu, nv))
        mujoco.mju_sparse2dense(moment, tgt.actuator_moment, tgt.moment_rownnz, tgt.moment_rowadr, tgt.moment_colind)
        AM = moment.T
        # 4: activation time constants
        act = d.act.copy()
        tA = m.actuator_dynprm[:, 0] * (0.5 + 1.5 * act)
        tD = m.actuator_dynprm[:, 1] / (0.5 + 1.5 * act)
        tau1 = (tA - tD) * 1.875 / m.actuator_dynprm[:, 2]
        tau2 = (tA + tD) / 2
        # 5: the QP
        k = AM @ (gain * act) + AM @ bias - qfrc
        P = 2 * AM.T @ AM + effort * np.eye(nu)
        q = 2 * AM.T @ k
        lb = dt * gain * (1 - act) / ((1 - act) * tau1 + tau2)
        ub = -dt * gain * act / (tau2 - act * tau1)
        x = solve_box_qp(P, q, lb, ub)
        # 6: controls, step
        ctrl = np.clip(act + x * tau2 / (dt * gain - x * tau1), 0, 1)
        d.ctrl[:] = ctrl
        mujoco.mj_step(m, d)
        ctrls.append(ctrl)
        qpos.append(d.qpos.copy())
    return np.array(qpos), np.array(ctrls)
