"""The tendon loop: equal to MuJoCo's own calls and to a direct implementation of the
tutorial, replayable exactly, masked where the IK failed, and faithful on feasible data."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest
from tendon_reference import tutorial_loop

import e2t
from e2t.hand.myohand import JointMap
from e2t.source.emg2pose import Session
from e2t.source.synth import GROUND_TRUTH
from e2t.tendon.params import PRESETS, QP_STATUS, Params
from e2t.tendon.engine import engine, replay, simulate_run
from e2t.tendon.loop import compute_tendons


@pytest.fixture(scope="module")
def session(synth_dir):
    src = e2t.open_source(synth_dir)
    return src.read(src.metadata["filename"][0])


def _truth_ref(synth_dir, session, frames):
    t = np.load(synth_dir / GROUND_TRUTH / f"{session.name}.npz")
    return t["qpos"][:frames]


@pytest.mark.parametrize("discrete", [False, True])
def test_inverse_force_is_mj_inverse(discrete):
    eng = engine(PRESETS["track"])
    m = eng.model
    rng = np.random.default_rng(0)
    for _ in range(5):
        d = mujoco.MjData(m)
        d.qpos[:] = rng.uniform(eng.lo, eng.hi)
        d.qvel[:] = rng.normal(0, 2, m.nv)
        qacc = rng.normal(0, 50, m.nv)
        mujoco.mj_step1(m, d)
        ours = eng.inverse_force(d, qacc, discrete=discrete)
        ref = mujoco.MjData(m)
        ref.qpos[:], ref.qvel[:], ref.qacc[:] = d.qpos, d.qvel, qacc
        mm = copy.copy(m)
        mm.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        if discrete:
            mm.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_INVDISCRETE
        mujoco.mj_inverse(mm, ref)
        np.testing.assert_allclose(ours, ref.qfrc_inverse, rtol=1e-9, atol=1e-12 * np.abs(ref.qfrc_inverse).max())


def test_paper_preset_equals_the_tutorial(synth_dir, session):
    """The `paper` preset (cheaper MuJoCo calls, Rust QP) against the tutorial done
    plainly (mj_inverse, a target-state MjData, MuJoCo's muscle functions, Clarabel).
    A small effort term makes the optimum unique, so the two must agree."""
    effort = 1e-4
    p = Params.preset_("paper", effort=effort)
    eng = engine(p)
    ref = _truth_ref(synth_dir, session, 300)
    ours = simulate_run(eng, ref)
    model = copy.copy(eng.model)
    q_ref, ctrl_ref = tutorial_loop(model, ref, qfrc_scaler=p.qfrc_scaler, qvel_scaler=p.qvel_scaler, effort=effort)
    np.testing.assert_allclose(ours.ctrl[:-1], ctrl_ref, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ours.qpos, q_ref, rtol=0, atol=1e-6)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_replay_reproduces_the_achieved_trajectory_exactly(session, preset):
    r = compute_tendons(session, preset)
    eng = engine(r.params)
    assert r.runs, "the session has valid runs"
    for run in r.runs:
        sl = slice(run["first_frame"], run["first_frame"] + run["frames"])
        q = replay(eng, run, r.ctrl[sl])
        np.testing.assert_array_equal(q, r.qpos[sl])


def test_ik_failures_are_masked_and_runs_start_on_their_reference(session):
    valid = session.ik_valid
    assert not valid.all(), "the fixture has IK failures"
    r = compute_tendons(session, "track")
    frames_valid = valid[::4][: len(r.valid)]
    # a frame is simulated only if its source sample is valid
    assert not np.any(r.valid & ~frames_valid)
    assert np.isnan(r.ctrl[~r.valid]).all() and np.isnan(r.joint_angles[~r.valid]).all()
    assert np.isfinite(r.ctrl[r.valid]).all()
    assert (r.status[~r.valid] == QP_STATUS.index("masked")).all()
    assert len(r.runs) >= 2
    jm = JointMap.default()
    for run in r.runs:
        f0 = run["first_frame"]
        np.testing.assert_allclose(r.joint_angles[f0], r.reference[f0], atol=1e-12)
        expect = jm.to_myohand(session.joint_angles[4 * f0].astype(np.float64))
        np.testing.assert_allclose(r.reference[f0], jm.to_emg2pose(np.clip(expect, *engine(r.params).model.jnt_range[jm.qpos_index(engine(r.params).model)].T)), atol=2e-3)


def test_track_preset_is_faithful_on_feasible_motion(session):
    """On simulated (hence feasible) motion the default preset tracks to well under a
    degree, thumb included, and better than the paper's method."""
    track = compute_tendons(session, "track").report
    paper = compute_tendons(session, "paper").report
    assert track["failed_solves"] == 0
    assert track["rms_deg_median"] < 0.5
    assert track["rms_deg_max"] < 3.0
    assert track["thumb_rms_deg_max"] < 3.0
    assert track["rms_deg_median"] < paper["rms_deg_median"]


def test_outputs_on_source_timestamps(session):
    r = compute_tendons(session, "track", at_source=True)
    s = r.source
    T = len(session)
    assert s["ctrl"].shape == (T, 39) and s["act"].shape == (T, 39) and s["joint_angles"].shape == (T, 20)
    assert s["ctrl"].dtype == np.float32
    on_grid = np.zeros(T, bool)
    on_grid[::4] = True
    both = s["valid"] & on_grid
    k = np.flatnonzero(both) // 4
    # band-limited interpolation (the resampler's filter is not a Nyquist filter): close
    # to the model-rate samples, closer for the smooth pose than for the activations
    np.testing.assert_allclose(s["joint_angles"][both], r.joint_angles[k], atol=1e-4)
    np.testing.assert_allclose(s["act"][both], r.act[k], atol=0.05)
    assert np.abs(s["act"][both] - r.act[k]).mean() < 1e-3
    assert np.isnan(s["ctrl"][~s["valid"]]).all()
    assert not np.any(s["valid"] & ~session.ik_valid)
    assert np.nanmin(s["ctrl"]) >= 0 and np.nanmax(s["ctrl"]) <= 1


def test_clipping_is_counted_and_respected():
    n = 2000
    t = 1.7e9 + np.arange(n) / 2000.0
    jm = JointMap.default()
    rng = engine(PRESETS["track"]).model.jnt_range[jm.qpos_index(engine(PRESETS["track"]).model)]
    angles = np.tile(jm.to_emg2pose(rng.mean(axis=1)), (n, 1)).astype(np.float32)  # mid-range
    angles[:, 5] = np.linspace(0.5, 2.2, n)  # INDEX_MCP_FE runs past MyoHand's 1.57
    s = Session(time=t, emg=np.zeros((n, 16), np.float32), joint_angles=angles, meta=None)
    r = compute_tendons(s, "track")
    assert 0.2 < r.report["clipped_fraction"] < 0.7
    hi = rng[5, 1]
    assert np.nanmax(r.reference[:, 5]) <= hi + 1e-12
    assert np.nanmax(r.joint_angles[:, 5]) < hi + np.radians(1.0)


def test_bad_parameters_are_refused(session):
    with pytest.raises(ValueError, match="unknown preset"):
        compute_tendons(session, "fast")
    with pytest.raises(TypeError, match="unknown tendon parameter"):
        compute_tendons(session, "track", qfrc_scale=3)
    with pytest.raises(ValueError, match="solver"):
        compute_tendons(session, "track", solver="osqp")


def test_left_hand_model_is_the_mirror_of_the_right():
    """Why one model serves both hands: in myo-sim's left MyoHand every muscle has the
    same length and the same moment arms as in the right one at the same joint angles
    (the joint conventions are mirrored), so the same angles take the same muscle
    forces. What differs is the hand's placement under gravity, which emg2pose does not
    record for either hand."""
    from e2t.hand.myohand import load_model

    right, left = load_model("right"), load_model("left")
    dr, dl = mujoco.MjData(right), mujoco.MjData(left)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(right.jnt_range[:, 0], right.jnt_range[:, 1])
        dr.qpos[:], dl.qpos[:] = q, q
        mujoco.mj_fwdPosition(right, dr)
        mujoco.mj_fwdPosition(left, dl)
        mr, ml = np.zeros((right.nu, right.nv)), np.zeros((left.nu, left.nv))
        mujoco.mju_sparse2dense(mr, dr.actuator_moment, dr.moment_rownnz, dr.moment_rowadr, dr.moment_colind)
        mujoco.mju_sparse2dense(ml, dl.actuator_moment, dl.moment_rownnz, dl.moment_rowadr, dl.moment_colind)
        np.testing.assert_allclose(dl.actuator_length, dr.actuator_length, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ml, mr, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(left.actuator_gainprm, right.actuator_gainprm)
    np.testing.assert_array_equal(left.jnt_range, right.jnt_range)


def test_left_model_can_be_chosen(session):
    r = compute_tendons(session, "track", hand="left")
    assert r.report["rms_deg_median"] < 0.5
    assert r.report["model"]["changed"]["hand"] == "left"
