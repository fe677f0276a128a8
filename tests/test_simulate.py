"""The two-step simulation (e2t.tendon.simulate): stored start states, batched MyoHand
rollouts, and the simulated-pose evaluation. One tiny synthetic store (2 sessions of
14 s) for the module."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

import e2t
from e2t.tendon import simulate as sim
from e2t.learn.sim_eval import evaluate_simulated
from e2t.tendon.engine import engine, replay
from e2t.tendon.params import Params
from e2t.convert.driver import convert, validate
from e2t.hand.myohand import JointMap
from e2t.source.synth import synthesize

WINDOW = 2500  # model frames: 5 s


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    synthesize(root / "src", sessions=2, seconds=14.0, seed=3, progress=False)
    convert(root / "src", root / "st.zarr", workers=0, progress=False)
    return root / "st.zarr"


@pytest.fixture(scope="module")
def store(store_dir):
    return e2t.open_store(store_dir)


@pytest.fixture(scope="module")
def long_run(store):
    """(session, first frame, frames) of the longest valid run of the store."""
    best = max(((store.session(n), r["first_frame"], r["frames"]) for n in store.sessions() for r in store.session(n).runs), key=lambda x: x[2])
    assert best[2] >= WINDOW + 200, f"the synthetic store has no valid run of {WINDOW + 200} frames"
    return best


def _ctrl(s, k, n):
    return np.asarray(s.tendon.ctrl[k : k + n], dtype=np.float64)


def test_stored_controls_from_a_stored_state_give_back_the_stored_pose(long_run):
    s, f0, n = long_run
    k = f0 + 137  # not a keyframe: 37 frames replayed from the one before
    assert k not in set(np.asarray(s.array("tendon/keyframe")[:]).tolist())
    got = sim.simulate_session(s, _ctrl(s, k, WINDOW), start_frame=k)
    assert got.shape == (WINDOW, 20)
    stored = np.asarray(s.tendon.joint_angles[k : k + WINDOW], dtype=np.float64)
    rms = np.degrees(np.sqrt(np.mean((got - stored) ** 2)))
    assert rms < 0.05, rms
    # the oracle: the loop's own (stock) model stepped by plain mj_step from the run's
    # first state (e2t.tendon.engine.replay), the same stored controls
    eng = engine(Params(**{k_: v for k_, v in s.params.items() if k_ in Params.__dataclass_fields__}))
    run = s.runs[[r["first_frame"] for r in s.runs].index(f0)]
    q = replay(eng, run, _ctrl(s, f0, k - f0 + WINDOW))[k - f0 :]
    jm = JointMap.from_dict(s.report["model"]["joint_map"])
    want = jm.to_emg2pose(q[:, jm.qpos_index(eng.model)])
    assert np.max(np.abs(got - want)) < 1e-9
    # and the state at a frame is that replay's state
    st = sim.start_state(s, k)
    np.testing.assert_allclose(st["qpos"], q[0], rtol=0, atol=1e-12)


def test_rounding_the_controls_after_the_fact_would_not_do(long_run):
    """Why the loop applies the stored precision (Params.ctrl_bits): the same state driven
    by controls 2^-17 away from the applied ones drifts far from the stored motion."""
    s, f0, n = long_run
    k = f0 + 100
    c = _ctrl(s, k, WINDOW)
    rng = np.random.default_rng(0)
    nudged = np.clip(c * (1 + rng.choice([-1, 1], c.shape) * 2.0**-17), 0, 1)
    a, b = sim.simulate_session(s, c, k), sim.simulate_session(s, nudged, k)
    first, last = np.degrees(np.abs(a - b)[:250]).max(), np.degrees(np.abs(a - b)[-500:]).max()
    assert first < 0.01 and last > 10 * max(first, 1e-6), (first, last)


def test_a_changed_control_changes_the_pose_and_only_after_it(long_run):
    s, f0, n = long_run
    k = f0 + 250
    c = _ctrl(s, k, 1000)
    base = sim.simulate_session(s, c, k)
    c2 = c.copy()
    c2[300:400, :] = np.clip(c2[300:400, :] + 0.4, 0, 1)
    changed = sim.simulate_session(s, c2, k)
    # ctrl[300] acts on activation 301, hence on the pose from frame 302 on
    assert np.array_equal(base[:302], changed[:302])
    assert np.degrees(np.abs(changed[302:] - base[302:])).max() > 1.0


def test_batched_and_one_window_paths_agree_exactly(long_run, store):
    s, f0, n = long_run
    end = f0 + n
    starts = [f0, f0 + 211, end - 300]  # the last reaches the end of the run
    ctrls = [_ctrl(s, f0, 400), _ctrl(s, f0 + 211, 600), np.full((700, 39), 0.2)]
    batch = sim.simulate_session(s, ctrls, starts, threads=2)
    for k, c, b in zip(starts, ctrls, batch):
        one = sim.simulate_session(s, c, start_frame=k, threads=1)
        assert np.array_equal(one, b, equal_nan=True)
    last = batch[2]
    assert np.isfinite(last[:300]).all() and np.isnan(last[300:]).all()  # stopped at the run's end
    # the low-level simulate: a batch of states equals each alone
    states = [sim.start_state(s, k) for k in starts[:2]]
    rng = np.random.default_rng(1)
    c = rng.uniform(0, 1, (2, 300, 39))
    both = sim.simulate({k: np.stack([x[k] for x in states]) for k in ("qpos", "qvel", "act")}, c, params=s.params, threads=2)
    for i in range(2):
        assert np.array_equal(both[i], sim.simulate(states[i], c[i], params=s.params, threads=1))
    # 2 kHz on request: frame k is sample 4k (the resampler's passband ripple aside)
    up = sim.simulate_session(s, ctrls[1], starts[1], at_source=True)
    assert up.shape == (4 * 600, 20) and np.isnan(up[-3:]).all()
    assert np.max(np.abs(up[::4][10:-10] - batch[1][10:-10])) < 1e-4


def test_the_reduced_model_steps_bitwise_like_the_loops(long_run):
    """No unused sites, no contact: checked against the stock model in rollouts from a
    stored state under random controls (which move the hand far from the recording).
    Bitwise on any CPU: both models run here, on the same MuJoCo code (built for AVX, no
    run-time dispatch) and libm; what once made this CPU-dependent was the joint map's
    BLAS product, whose rounding changed with a row's place in the matrix on some
    kernels (the 400 compared frames against 401), now summed in a fixed order."""
    import mujoco
    from mujoco import rollout

    s, f0, n = long_run
    sm = sim.sim_model(s.params)
    assert "contact" in sm.changed and "sites" in sm.changed
    assert sm.model.nsite < engine(Params()).model.nsite
    st = sim.start_state(s, f0 + 50)
    ref = engine(Params()).model
    d = mujoco.MjData(ref)
    d.qpos[:], d.qvel[:], d.act[:] = st["qpos"], st["qvel"], st["act"]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
    s0 = np.empty(mujoco.mj_stateSize(ref, spec))
    mujoco.mj_getState(ref, d, s0, spec)
    c = np.random.default_rng(2).uniform(0, 1, (3, 400, 39))
    want, _ = rollout.rollout(ref, mujoco.MjData(ref), np.tile(s0, (3, 1)), c, initial_warmstart=np.zeros((3, ref.nv)))
    got = sim.simulate({k: np.tile(v, (3, 1)) for k, v in st.items()}, np.concatenate([c, c[:, -1:]], axis=1), params=s.params)
    jm = JointMap.default()
    assert np.array_equal(got[:, 1:], jm.to_emg2pose(want[:, :, 1 : 1 + ref.nq][:, :, jm.qpos_index(ref)]))


_SIM_SCRIPT = """
import sys
import numpy as np
import e2t
store, name, k, n, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
s = e2t.open_store(store).session(name)
np.save(out, e2t.simulate_session(s, np.asarray(s.tendon.ctrl[k : k + n], dtype=np.float64), start_frame=k, threads=1))
"""


def test_simulating_on_a_cpu_without_fma_stays_within_1e_4_deg_over_5_s_cpu_dependent(store_dir, long_run, tmp_path):
    """CPU-dependent: a store simulated on a CPU whose libm takes another path (emulated:
    glibc's code for CPUs without FMA, through its tunables) is not bitwise the store's
    machine's simulation. Measured: 1e-13 deg from the first frames, at most 3e-9 deg
    after 5 s under the stored controls (the system is unstable, but 1e-13 e-folds only
    to that); the test allows 1e-4 deg, the stored pose's own rounding."""
    import os
    import platform
    import subprocess
    import sys

    if platform.libc_ver()[0] != "glibc" or "fma" not in open("/proc/cpuinfo").read().split():
        pytest.skip("CPU-dependent: needs glibc on a CPU with FMA (to emulate one without)")
    s, f0, n = long_run
    k = f0 + 137
    here = sim.simulate_session(s, _ctrl(s, k, WINDOW), start_frame=k, threads=1)
    env = {kk: v for kk, v in os.environ.items() if kk != "GLIBC_TUNABLES"}
    env["GLIBC_TUNABLES"] = "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX512F"
    out = tmp_path / "nofma.npy"
    p = subprocess.run([sys.executable, "-W", "ignore", "-c", _SIM_SCRIPT, str(store_dir), s.name, str(k), str(WINDOW), str(out)], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    there = np.load(out)
    d = np.degrees(np.abs(there - here))
    assert d.max() < 1e-4, d.max()
    assert d[:250].max() < 1e-9, d[:250].max()  # the first 0.5 s: rounding only


def test_bad_controls_and_frames_are_errors_naming_the_window(long_run):
    s, f0, n = long_run
    c = _ctrl(s, f0, 50)
    bad = c.copy()
    bad[10, 3] = np.nan
    with pytest.raises(sim.SimulateError, match=r"window 1 .*NaN"):
        sim.simulate_session(s, [c, bad], [f0, f0], threads=1)
    bad[10, 3] = 1.2
    with pytest.raises(sim.SimulateError, match=r"outside \[0, 1\].*frame 10, muscle 3"):
        sim.simulate_session(s, bad, f0)
    with pytest.raises(sim.SimulateError, match="not in a valid run"):
        sim.simulate_session(s, c, f0 + n)
    with pytest.raises(sim.SimulateError, match=r"window 0: values outside"):
        sim.simulate(sim.start_state(s, f0), np.full((5, 39), -0.1), params=s.params)


def test_ground_truth_controls_score_the_stored_tracking_error(store):
    from e2t import _core
    from e2t.loader import WindowDataset

    window = 2000
    per_user, summary = evaluate_simulated(None, store, split=None, window=window, batch_size=4, progress=False)
    assert per_user.height == len(set(store.manifest["user"].to_list()))
    # the stored achieved pose scored on the same windows, without the simulator
    ds = WindowDataset(store, None, window=window, fields=("joint_angles", "no_ik_failure", "tendon_valid"))
    err, cnt = 0.0, 0
    for i in range(len(ds)):
        w = ds[i]
        s = store.session(w["session"])
        k0 = w["start"] // 4
        ach = np.asarray(s.tendon.joint_angles[k0 : k0 + window // 4], dtype=np.float64)
        up = _core.resample(np.ascontiguousarray(ach), 4, 1)[:window].T  # as the loader brings tendon outputs to 2 kHz
        m = w["no_ik_failure"] & w["tendon_valid"]
        m[window - 3 :] = False  # past the last frame of the window
        err += np.abs(up - w["joint_angles"])[:, m].sum()
        cnt += int(m.sum()) * 20
    stored_mae = np.degrees(err / cnt)
    assert abs(summary["pooled_angle_mae_deg"] - stored_mae) < 0.1, (summary, stored_mae)  # the goal
    assert abs(summary["pooled_angle_mae_deg"] - stored_mae) < 0.005  # what it is: the stored pose's rounding


def test_predicted_controls_are_clipped_and_nan_is_an_error(store):
    torch = pytest.importorskip("torch")

    class Const(torch.nn.Module):
        left_context = 0
        out_channels = 39

        def __init__(self, v):
            super().__init__()
            self.v = v

        def forward(self, x):
            return torch.full((x.shape[0], 39, x.shape[2]), self.v)

    kw = dict(split=None, window=2000, batch_size=8, progress=False)
    _, at1 = evaluate_simulated(Const(1.0), store, **kw)
    _, above = evaluate_simulated(Const(1.3), store, **kw)
    assert above["pooled_angle_mae_deg"] == at1["pooled_angle_mae_deg"]
    _, truth = evaluate_simulated(None, store, **kw)
    assert at1["pooled_angle_mae_deg"] > truth["pooled_angle_mae_deg"] + 1.0  # full co-contraction is not the motion
    with pytest.raises(sim.SimulateError, match="NaN"):
        evaluate_simulated(Const(float("nan")), store, **kw)


def test_old_stores_open_and_say_what_is_missing(store_dir, tmp_path):
    old = tmp_path / "old.zarr"
    shutil.copytree(store_dir, old)
    st = e2t.open_store(old)
    name = st.sessions()[0]
    for a in sim.KEYFRAME_ARRAYS:
        shutil.rmtree(old / "sessions" / name / a)
    import json

    marker = old / "sessions" / name / "zarr.json"  # an older e2t's marker lists no such arrays
    doc = json.loads(marker.read_text())
    for a in sim.KEYFRAME_ARRAYS:
        doc["attributes"]["e2t"]["arrays"].pop(a, None)
    marker.write_text(json.dumps(doc))
    s = e2t.open_store(old).session(name)
    assert s.tendon.frames > 0  # it opens and reads
    with pytest.raises(sim.SimulateError, match="no stored start states.*Convert it again"):
        sim.simulate_session(s, np.full((10, 39), 0.1), s.runs[0]["first_frame"])


def test_validate_checks_the_start_states(store_dir, tmp_path):
    assert validate(store_dir).ok
    bad = tmp_path / "bad.zarr"
    shutil.copytree(store_dir, bad)
    import zarr

    name = e2t.open_store(bad).sessions()[0]
    a = zarr.open_array(bad / "sessions" / name / "tendon" / "keyframe", mode="r+")
    a[0] = a[0] + 1  # the first run's first frame loses its state
    rep = validate(bad)
    assert any("has no start state" in p for p in rep.problems), rep.problems


def _pendulum(length: float, hinge_range: str = "-180 180", box_x: float | None = None):
    import mujoco

    box = f'<geom name="box" type="box" size="0.1 0.1 0.1" pos="{box_x} 0 1" contype="0" conaffinity="0"/>' if box_x is not None else ""
    pair = '<contact><pair geom1="box" geom2="rod"/></contact>' if box_x is not None else ""
    xml = f"""<mujoco><worldbody><geom type="plane" size="5 5 0.1"/>{box}
      <body pos="0 0 2"><joint name="j" type="hinge" axis="0 1 0" range="{hinge_range}" limited="true"/>
        <geom name="rod" type="capsule" fromto="0 0 0 0 0 -{length}" size="0.05" contype="1" conaffinity="1"/>
      </body></worldbody>{pair}</mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def test_contact_is_only_switched_off_when_no_pose_can_touch():
    """The bound behind turning contact off in the simulation model, on small models
    whose answer is known: a rod hinged 2 m above the floor reaches it only if longer
    than 2 m minus its radius; a box beside it (an explicit pair) only in part of the
    hinge's range."""
    assert sim.contact_clearance(_pendulum(1.0)) > 0.5
    assert sim.contact_clearance(_pendulum(2.5)) <= 0
    # a box 0.8 m to the side and 1 m below the hinge: a 1.3 m rod reaches it swinging out
    assert sim.contact_clearance(_pendulum(1.3, "-180 180", box_x=0.8)) <= 0
    ok = sim.contact_clearance(_pendulum(1.3, "-20 20", box_x=0.8))  # a limited swing never gets there
    assert ok is not None and 0 < ok < 0.6
