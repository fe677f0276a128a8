"""e2t._core's vectorised muscle functions against MuJoCo's own scalar originals.

Inputs are randomised so that every piece of the FL, FV and FP curves, both ways of
fixing the peak force (explicit, or scale / acc0), clamped and unclamped controls and
activations, and both activation-switch modes (hard, tausmooth = 0, and smooth) occur;
the tests check that they do occur before comparing.
"""

from __future__ import annotations

import warnings

import mujoco
import numpy as np
import pytest

from e2t import _core

RTOL = 1e-12


def close(ours: np.ndarray, ref: np.ndarray, rtol: float = RTOL, atol=0.0) -> None:
    """Agreement to rtol relative (plus atol, by default none: exact zeros must be
    matched by exact zeros)."""
    ours = np.asarray(ours)
    ref = np.asarray(ref)
    assert ours.shape == ref.shape
    assert np.all(np.isfinite(ours)) and np.all(np.isfinite(ref))
    err = np.abs(ours - ref)
    bad = err > rtol * np.abs(ref) + atol
    assert not bad.any(), f"{bad.sum()} mismatches, worst {np.max(err / np.maximum(np.abs(ref), 1e-300))}: " \
        f"ours {ours[bad][:5]} ref {ref[bad][:5]}"


def random_muscles(rng: np.random.Generator, n: int):
    """Random muscle parameters (gainprm = biasprm layout, 10 columns as in MuJoCo)."""
    prm = np.zeros((n, 10))
    r0 = rng.uniform(0.5, 0.9, n)
    prm[:, 0] = r0
    prm[:, 1] = r0 + rng.uniform(0.1, 0.6, n)
    explicit = rng.random(n) < 0.5
    prm[:, 2] = np.where(explicit, rng.uniform(10, 500, n), -1.0)  # force < 0: scale / acc0
    prm[:, 3] = rng.uniform(50, 400, n)
    prm[:, 4] = rng.uniform(0.2, 0.9, n)  # lmin
    prm[:, 5] = rng.uniform(1.1, 2.2, n)  # lmax
    prm[:, 6] = rng.uniform(0.5, 3.0, n)  # vmax
    prm[:, 7] = rng.uniform(0.5, 2.0, n)  # fpmax
    prm[:, 8] = rng.uniform(1.05, 2.0, n)  # fvmax
    prm[:, 9] = rng.uniform(-1, 1, n)  # unused by the muscle functions
    lr0 = rng.uniform(0.05, 0.5, n)
    lengthrange = np.stack([lr0, lr0 + rng.uniform(0.01, 0.2, n)], axis=1)
    acc0 = rng.uniform(1.0, 100.0, n)
    return prm, lengthrange, acc0, explicit


def normalised(length, velocity, lengthrange, prm):
    l0 = (lengthrange[:, 1] - lengthrange[:, 0]) / (prm[:, 1] - prm[:, 0])
    return prm[:, 0] + (length - lengthrange[:, 0]) / l0, velocity / (l0 * prm[:, 6])


def lengths_for(nl, lengthrange, prm):
    """Muscle lengths whose normalised length is nl."""
    l0 = (lengthrange[:, 1] - lengthrange[:, 0]) / (prm[:, 1] - prm[:, 0])
    return lengthrange[:, 0] + (nl - prm[:, 0]) * l0


def velocities_for(nv, lengthrange, prm):
    l0 = (lengthrange[:, 1] - lengthrange[:, 0]) / (prm[:, 1] - prm[:, 0])
    return nv * l0 * prm[:, 6]


def mj_gain(length, velocity, lengthrange, acc0, prm):
    return np.array([mujoco.mju_muscleGain(length[i], velocity[i], lengthrange[i], acc0[i], prm[i, :9])
                     for i in range(len(length))])


def mj_bias(length, lengthrange, acc0, prm):
    return np.array([mujoco.mju_muscleBias(length[i], lengthrange[i], acc0[i], prm[i, :9])
                     for i in range(len(length))])


def mj_dyn(ctrl, act, dynprm):
    return np.array([mujoco.mju_muscleDynamics(ctrl[i], act[i], dynprm[i, :3]) for i in range(len(ctrl))])


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(20240601)


def test_gain_and_bias_match_mujoco_on_every_branch(rng):
    n = 6000
    prm, lr, acc0, explicit = random_muscles(rng, n)
    lmin, lmax, fvmax = prm[:, 4], prm[:, 5], prm[:, 8]
    nl = rng.uniform(lmin - 0.3, lmax + 0.3)
    nv = rng.uniform(-1.6, fvmax - 1 + 0.5)
    length = lengths_for(nl, lr, prm)
    velocity = velocities_for(nv, lr, prm)
    L, V = normalised(length, velocity, lr, prm)

    # every piece occurs
    a, b, y = 0.5 * (lmin + 1), 0.5 * (1 + lmax), fvmax - 1
    fl_pieces = [L < lmin, (L >= lmin) & (L <= a), (L > a) & (L <= 1), (L > 1) & (L <= b),
                 (L > b) & (L <= lmax), L > lmax]
    fv_pieces = [V <= -1, (V > -1) & (V <= 0), (V > 0) & (V <= y), V > y]
    fp_pieces = [L <= 1, (L > 1) & (L <= b), L > b]
    for pieces in (fl_pieces, fv_pieces, fp_pieces):
        assert all(p.sum() > 100 for p in pieces), [int(p.sum()) for p in pieces]
    assert explicit.sum() > 100 and (~explicit).sum() > 100

    g = _core.muscle_gain(length, velocity, lr, acc0, prm)
    ref = mj_gain(length, velocity, lr, acc0, prm)
    close(g, ref)
    assert (ref == 0).sum() > 500 and (ref < 0).sum() > 2000  # both zero and active outputs
    bias = _core.muscle_bias(length, lr, acc0, prm)
    ref_b = mj_bias(length, lr, acc0, prm)
    close(bias, ref_b)
    assert (ref_b == 0).sum() > 500 and (ref_b < 0).sum() > 2000

    # only the first 9 columns are read: 9-column input gives the same
    close(_core.muscle_gain(length, velocity, lr, acc0, prm[:, :9]), ref)
    # peak force from scale / acc0 really depends on acc0, explicit force does not
    g2 = _core.muscle_gain(length, velocity, lr, 2 * acc0, prm)
    act = ref != 0
    close(g2[~explicit & act], 0.5 * ref[~explicit & act])
    close(g2[explicit], ref[explicit])


def test_gain_and_bias_on_piece_boundaries_and_degenerate_parameters(rng):
    # normalised lengths / velocities exactly at the joints of the pieces
    n = 400
    prm, lr, acc0, _ = random_muscles(rng, n)
    lmin, lmax, fvmax = prm[:, 4], prm[:, 5], prm[:, 8]
    knots_l = np.stack([lmin, 0.5 * (lmin + 1), np.ones(n), 0.5 * (1 + lmax), lmax], axis=1)
    knots_v = np.stack([-np.ones(n), np.zeros(n), fvmax - 1], axis=1)
    # At a knot the normalised length is only known to rounding (it is computed from
    # the length), and at lmin, lmax and V = -1 the curves vanish quadratically: there
    # the value is of the order of F0 * 1e-32 with no correct digits on either side, so
    # the comparison gets an absolute tolerance of 1e-12 F0 (the peak force).
    f0 = np.where(prm[:, 2] < 0, prm[:, 3] / acc0, prm[:, 2])
    for kl in range(knots_l.shape[1]):
        for kv in range(knots_v.shape[1]):
            length = lengths_for(knots_l[:, kl], lr, prm)
            velocity = velocities_for(knots_v[:, kv], lr, prm)
            ref = mj_gain(length, velocity, lr, acc0, prm)
            close(_core.muscle_gain(length, velocity, lr, acc0, prm), ref, atol=1e-12 * f0)
            if kl in (1, 2, 3) and kv in (1, 2):  # away from the zeros: relative only
                close(_core.muscle_gain(length, velocity, lr, acc0, prm), ref)
            close(_core.muscle_bias(length, lr, acc0, prm), mj_bias(length, lr, acc0, prm), atol=1e-12 * f0)
    # variations of lmin / lmax / vmax / fpmax / fvmax at the edges of their ranges, and
    # the guarded denominators (lmin = 1, lmax = 1, fvmax = 1, zero length range...)
    m = 3000
    prm, lr, acc0, _ = random_muscles(rng, m)
    choice = rng.integers(0, 8, m)
    prm[choice == 0, 4] = 1.0  # lmin = 1: the rising half of FL is a step
    prm[choice == 1, 5] = 1.0  # lmax = 1: falling half and FP collapse
    prm[choice == 2, 8] = 1.0  # fvmax = 1: no lengthening gain
    prm[choice == 3, 7] = 0.0  # fpmax = 0: no passive force
    prm[choice == 4, 6] = rng.uniform(50, 100, (choice == 4).sum())  # very fast muscle
    prm[choice == 5, 4] = 0.0  # lmin = 0
    acc0[choice == 6] = 0.0  # force from scale / max(MINVAL, acc0)
    prm[choice == 6, 2] = -1.0
    prm[choice == 7, 1] = prm[choice == 7, 0]  # empty range: L0 from the MINVAL guard
    nl = rng.uniform(prm[:, 4] - 0.3, prm[:, 5] + 0.3)
    length = lengths_for(nl, lr, np.where(choice[:, None] == 7, prm + np.eye(10)[1] * 0.3, prm))
    velocity = rng.uniform(-0.5, 0.5, m)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = mj_gain(length, velocity, lr, acc0, prm)
        ref_b = mj_bias(length, lr, acc0, prm)
    ok = np.isfinite(ref) & np.isfinite(ref_b)
    assert ok.sum() > 0.9 * m
    close(_core.muscle_gain(length, velocity, lr, acc0, prm)[ok], ref[ok])
    close(_core.muscle_bias(length, lr, acc0, prm)[ok], ref_b[ok])


def test_dynamics_matches_mujoco_on_every_branch(rng):
    n = 6000
    dynprm = np.zeros((n, 10))
    dynprm[:, 0] = rng.uniform(0.005, 0.05, n)
    dynprm[:, 1] = rng.uniform(0.01, 0.2, n)
    smooth = rng.random(n) < 0.6
    dynprm[:, 2] = np.where(smooth, rng.uniform(0.05, 5.0, n), 0.0)
    ctrl = rng.uniform(-0.3, 1.3, n)
    act = rng.uniform(-0.2, 1.2, n)
    same = rng.random(n) < 0.05
    act[same] = np.clip(ctrl[same], 0, 1)  # ctrl == act: zero rate in both modes
    dctrl = np.clip(ctrl, 0, 1) - act
    x = dctrl / np.where(smooth, dynprm[:, 2], 1) + 0.5
    # hard switch both ways; smooth step saturated below, inside, saturated above
    assert (~smooth & (dctrl > 0)).sum() > 200 and (~smooth & (dctrl < 0)).sum() > 200
    assert (smooth & (x <= 0)).sum() > 50 and (smooth & (x >= 1)).sum() > 50
    assert (smooth & (x > 0) & (x < 1)).sum() > 1000
    assert ((ctrl < 0) | (ctrl > 1)).sum() > 500 and ((act < 0) | (act > 1)).sum() > 500
    ours = _core.muscle_dynamics(ctrl, act, dynprm)
    ref = mj_dyn(ctrl, act, dynprm)
    close(ours, ref)
    assert np.all(ours[same] == 0)
    close(_core.muscle_dynamics(ctrl, act, dynprm[:, :3]), ref)
    # the stock MyoHand parameters (tausmooth 0) and the paper's (tausmooth 5)
    for ts in (0.0, 5.0):
        p = np.tile([0.01, 0.04, ts], (n, 1))
        close(_core.muscle_dynamics(ctrl, act, p), mj_dyn(ctrl, act, p))


def test_shapes_are_validated():
    lr = np.array([[0.1, 0.2]] * 3)
    prm = np.ones((3, 9))
    with pytest.raises(ValueError, match="velocity"):
        _core.muscle_gain(np.zeros(3), np.zeros(2), lr, np.ones(3), prm)
    with pytest.raises(ValueError, match="gainprm"):
        _core.muscle_gain(np.zeros(3), np.zeros(3), lr, np.ones(3), np.ones((3, 8)))
    with pytest.raises(ValueError, match="lengthrange"):
        _core.muscle_bias(np.zeros(3), lr[:2], np.ones(3), prm)
    with pytest.raises(ValueError, match="dynprm"):
        _core.muscle_dynamics(np.zeros(3), np.zeros(3), np.ones((3, 2)))
    with pytest.raises(ValueError, match="act"):
        _core.next_activation(np.zeros(3), np.zeros(4), np.ones((3, 3)), 0.002)
    # lists and integer arrays convert to float64
    out = _core.muscle_dynamics([1, 0, 1], [0, 0, 1], [[1, 1, 0]] * 3)
    assert out.dtype == np.float64 and out.shape == (3,)


@pytest.fixture(scope="module")
def myohand():
    import myo_sim

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m, d = myo_sim.load("myohand")
    return m, d


@pytest.mark.parametrize("tausmooth", [0.0, 5.0])
def test_next_activation_matches_mj_step(myohand, tausmooth):
    m, d = myohand
    rng = np.random.default_rng(7)
    saved = m.actuator_dynprm.copy(), m.opt.timestep, m.actuator_actlimited.copy(), m.actuator_actrange.copy()
    try:
        m.actuator_dynprm[:, 2] = tausmooth
        assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
        assert np.all(m.actuator_dyntype == mujoco.mjtDyn.mjDYN_MUSCLE) and m.na == m.nu
        for trial in range(20):
            mujoco.mj_resetData(m, d)
            d.qpos[:] = rng.uniform(m.jnt_range[:, 0], m.jnt_range[:, 1])
            d.ctrl[:] = rng.uniform(0, 1, m.nu)
            d.act[:] = rng.uniform(0, 1, m.nu)
            if trial % 4 == 0:
                d.act[:] = d.ctrl  # no change
            act0, ctrl0 = d.act.copy(), d.ctrl.copy()
            mujoco.mj_step(m, d)
            ours = _core.next_activation(ctrl0, act0, m.actuator_dynprm, m.opt.timestep)
            close(ours, d.act)
            assert np.all((ours >= 0) & (ours <= 1))
            # act_dot agrees as well
            close(_core.muscle_dynamics(ctrl0, act0, m.actuator_dynprm), d.act_dot)
        # a long time step overshoots [0, 1]; MyoHand's muscles are not actlimited, and
        # MuJoCo does not clamp them: neither do we
        m.opt.timestep = 0.05
        mujoco.mj_resetData(m, d)
        d.ctrl[:] = np.where(np.arange(m.nu) % 2 == 0, 1.0, 0.0)
        d.act[:] = np.where(np.arange(m.nu) % 2 == 0, 0.9, 0.05)
        act0, ctrl0 = d.act.copy(), d.ctrl.copy()
        mujoco.mj_step(m, d)
        ours = _core.next_activation(ctrl0, act0, m.actuator_dynprm, m.opt.timestep)
        assert ours.max() > 1.0
        close(ours, d.act)
        # with actlimited set, mj_step clamps to actrange: so do we, given actrange
        m.actuator_actlimited[:] = 1
        m.actuator_actrange[:] = [0.0, 1.0]
        mujoco.mj_resetData(m, d)
        d.ctrl[:] = ctrl0
        d.act[:] = act0
        mujoco.mj_step(m, d)
        ours = _core.next_activation(ctrl0, act0, m.actuator_dynprm, m.opt.timestep, m.actuator_actrange)
        assert ours.max() == 1.0
        close(ours, d.act)
    finally:
        m.actuator_dynprm[:], m.opt.timestep = saved[0], saved[1]
        m.actuator_actlimited[:], m.actuator_actrange[:] = saved[2], saved[3]


def test_muscle_force_of_the_model_is_gain_times_act_plus_bias(myohand):
    """On real MyoHand states: actuator_force = gain * act + bias with our functions."""
    m, d = myohand
    rng = np.random.default_rng(3)
    for _ in range(10):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = rng.uniform(m.jnt_range[:, 0], m.jnt_range[:, 1])
        d.qvel[:] = rng.normal(0, 2.0, m.nv)
        d.act[:] = rng.uniform(0, 1, m.nu)
        mujoco.mj_forward(m, d)
        g = _core.muscle_gain(d.actuator_length, d.actuator_velocity, m.actuator_lengthrange,
                              m.actuator_acc0, m.actuator_gainprm)
        b = _core.muscle_bias(d.actuator_length, m.actuator_lengthrange, m.actuator_acc0, m.actuator_biasprm)
        close(g, mj_gain(d.actuator_length, d.actuator_velocity, m.actuator_lengthrange, m.actuator_acc0,
                         m.actuator_gainprm))
        np.testing.assert_allclose(g * d.act + b, d.actuator_force, rtol=1e-12, atol=1e-12)
