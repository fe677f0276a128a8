"""Solve time per frame of the tendon box QP: warm-started projected Newton vs Clarabel.

A sequence of real MyoHand frames (steps 1-3 of the method along a smooth 23-joint
reference trajectory at 500 Hz, tausmooth = 5, qfrc / 100) gives 39-variable QPs
(P = 2 AM'AM of rank <= 23). Rows, all in the same run:
- boxqp newton warm      e2t._core.boxqp_solve, x0 = the previous frame's solution
- boxqp newton cold      the same, x0 = None (start at 0)
- boxqp clarabel         e2t._core.boxqp_solve(..., solver="clarabel") (Rust Clarabel)
- python clarabel        the clarabel Python package on the same QP (with --python-clarabel)
- stepper.run newton     TendonStepper.run over all frames: forming the QP from the
                         frame data plus the warm-started solve, no per-frame Python
- stepper.run clarabel   the same with solver="clarabel"
The boxqp rows include one Python call per frame (a few microseconds). Times are the
median and mean over frames of the best of --repeat passes; "x newton" is the row's
mean divided by "boxqp newton warm"'s (for the stepper rows: by "stepper.run newton").

    .venv/bin/python bench/bench_qp.py [--frames 1000] [--effort 0] [--repeat 3] [--python-clarabel]
"""

from __future__ import annotations

import argparse
import time
import warnings

import mujoco
import numpy as np

from e2t import _core


def load_model(tausmooth: float) -> mujoco.MjModel:
    import myo_sim  # type: ignore[import-untyped]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m, _ = myo_sim.load("myohand")
    m.actuator_dynprm[:, 2] = tausmooth
    return m


def frames(m: mujoco.MjModel, T: int, seed: int = 0):
    """qfrc (T, nv), moment (T, nu, nv), length and velocity (T, nu)."""
    d, d2 = mujoco.MjData(m), mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    dt = m.opt.timestep
    t = np.arange(T + 2) * dt
    lo, hi = m.jnt_range.T
    mid, amp = (lo + hi) / 2, (hi - lo) / 2 * 0.6
    f, ph = rng.uniform(0.5, 2, m.nv), rng.uniform(0, 2 * np.pi, m.nv)
    qref = mid + amp * np.sin(2 * np.pi * f * t[:, None] + ph)
    qfrc = np.zeros((T, m.nv))
    moment = np.zeros((T, m.nu, m.nv))
    length = np.zeros((T, m.nu))
    velocity = np.zeros((T, m.nu))
    for i in range(T):
        qpos, target = qref[i + 1], qref[i + 2]
        qvel = (qref[i + 1] - qref[i]) / dt
        d.qpos[:], d.qvel[:] = qpos, qvel
        d.qacc[:] = ((target - qpos) / dt - qvel) / dt
        flags = m.opt.disableflags
        m.opt.disableflags = flags | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        mujoco.mj_inverse(m, d)
        m.opt.disableflags = flags
        qfrc[i] = d.qfrc_inverse / 100
        d2.qpos[:], d2.qvel[:] = target, (target - qpos) / dt / 5
        mujoco.mj_fwdPosition(m, d2)
        mujoco.mj_fwdVelocity(m, d2)
        mujoco.mju_sparse2dense(moment[i], d2.actuator_moment, d2.moment_rownnz, d2.moment_rowadr,
                                d2.moment_colind)
        length[i], velocity[i] = d2.actuator_length, d2.actuator_velocity
    return qfrc, moment, length, velocity


def qps(m, qfrc, moment, length, velocity, effort):
    """The QP of every frame by the paper's equations, with the activation chained
    through the Newton solutions (so that consecutive QPs are what a run sees)."""
    dt = m.opt.timestep
    lr, acc0 = m.actuator_lengthrange, m.actuator_acc0
    dp = m.actuator_dynprm
    act = np.full(m.nu, 0.1)
    out = []
    x = None
    for t in range(len(qfrc)):
        gain = np.minimum(-1.0, _core.muscle_gain(length[t], velocity[t], lr, acc0, m.actuator_gainprm))
        bias = _core.muscle_bias(length[t], lr, acc0, m.actuator_biasprm)
        tA = dp[:, 0] * (0.5 + 1.5 * act)
        tD = dp[:, 1] / (0.5 + 1.5 * act)
        tau1, tau2 = (tA - tD) * 1.875 / dp[:, 2], (tA + tD) / 2
        AM = moment[t].T
        k = AM @ (gain * act + bias) - qfrc[t]
        P = 2 * AM.T @ AM + effort * np.eye(m.nu)
        q = 2 * AM.T @ k
        lb = dt * gain * (1 - act) / ((1 - act) * tau1 + tau2)
        ub = dt * gain * (-act) / (-act * tau1 + tau2)
        out.append((P, q, lb, ub))
        x, status, _ = _core.boxqp_solve(P, q, lb, ub, x)
        assert status == "converged", status
        ctrl = np.clip(act + x * tau2 / (dt * gain - x * tau1), 0, 1)
        act = _core.next_activation(ctrl, act, dp, dt)
    return out


def python_clarabel(P, q, lb, ub):
    import clarabel  # type: ignore[import-untyped]
    import scipy.sparse as sp  # type: ignore[import-untyped]

    n = len(q)
    s = 1.0 / max(np.abs(P).max(), np.abs(q).max())
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-10
    A = sp.csc_matrix(np.vstack([np.eye(n), -np.eye(n)]))
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(P * s)), q * s, A, np.r_[ub, -lb],
                                 [clarabel.NonnegativeConeT(2 * n)], st).solve()
    return np.clip(np.array(sol.x), lb, ub), str(sol.status), sol.iterations


def per_frame(solve, problems, repeat):
    """Best-of-repeat per-frame times (s), and the last pass's results."""
    best = np.full(len(problems), np.inf)
    results = []
    for _ in range(repeat):
        results = []
        x = None
        for i, (P, q, lb, ub) in enumerate(problems):
            t0 = time.perf_counter()
            r = solve(P, q, lb, ub, x)
            best[i] = min(best[i], time.perf_counter() - t0)
            x = r[0]
            results.append(r)
    return best, results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--effort", type=float, default=0.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--python-clarabel", action="store_true")
    a = ap.parse_args()

    m = load_model(5.0)
    data = frames(m, a.frames)
    problems = qps(m, *data, a.effort)
    obj = lambda P, q, x: 0.5 * x @ P @ x + q @ x  # noqa: E731

    rows = []
    solvers = {
        "boxqp newton warm": lambda P, q, lb, ub, x: _core.boxqp_solve(P, q, lb, ub, x),
        "boxqp newton cold": lambda P, q, lb, ub, x: _core.boxqp_solve(P, q, lb, ub),
        "boxqp clarabel": lambda P, q, lb, ub, x: _core.boxqp_solve(P, q, lb, ub, solver="clarabel"),
    }
    if a.python_clarabel:
        solvers["python clarabel"] = lambda P, q, lb, ub, x: python_clarabel(P, q, lb, ub)
    f_ref = None
    for name, solve in solvers.items():
        times, res = per_frame(solve, problems, a.repeat if "python" not in name else 1)
        f = np.array([obj(P, q, r[0]) for (P, q, _, _), r in zip(problems, res)])
        if f_ref is None:
            f_ref = f
        rel = np.max((f - f_ref) / np.abs(f_ref))
        statuses = {s: sum(r[1] == s for r in res) for s in {r[1] for r in res}}
        rows.append((name, np.median(times), np.mean(times), np.mean([r[2] for r in res]), rel, statuses))

    lr, acc0, gp, bp, dp, dt = (m.actuator_lengthrange, m.actuator_acc0, m.actuator_gainprm, m.actuator_biasprm,
                                m.actuator_dynprm, m.opt.timestep)
    for solver in ("newton", "clarabel"):
        best, out = np.inf, None
        for _ in range(a.repeat):
            st = _core.TendonStepper(lr, acc0, gp, bp, dp, dt, solver=solver, effort=a.effort)
            t0 = time.perf_counter()
            out = st.run(*data, np.full(m.nu, 0.1))
            best = min(best, time.perf_counter() - t0)
        assert out is not None
        statuses = {s: out[2].count(s) for s in set(out[2])}
        rows.append((f"stepper.run {solver}", np.nan, best / a.frames, float(np.mean(out[3])), np.nan, statuses))

    print(f"{a.frames} MyoHand frames, 39 muscles x 23 joints, effort = {a.effort:g}")
    print(f"{'row':22} {'median us':>10} {'mean us':>9} {'x newton':>9} {'iters':>6} {'obj vs warm':>12}  statuses")
    base = {"boxqp": rows[0][2], "stepper": rows[-2][2]}
    for name, med, mean, its, rel, statuses in rows:
        ratio = mean / base["stepper" if name.startswith("stepper") else "boxqp"]
        med_s = "" if np.isnan(med) else f"{med * 1e6:10.1f}"
        rel_s = "" if np.isnan(rel) else f"{rel:12.1e}"
        print(f"{name:22} {med_s:>10} {mean * 1e6:9.1f} {ratio:9.1f} {its:6.2f} {rel_s:>12}  {statuses}")


if __name__ == "__main__":
    main()
