"""`e2t synth`: the data is in emg2pose's format, feasible, deterministic and has the
ground truth it claims."""

from __future__ import annotations

import h5py
import mujoco
import numpy as np
import polars as pl
import pytest

import e2t
from e2t.hand.myohand import JointMap, load_model
from e2t.source.synth import GROUND_TRUTH, synthesize, user_mixing


def _truth(root, name):
    return np.load(root / GROUND_TRUTH / f"{name}.npz")


def test_dataset_has_every_group(synth_dir):
    src = e2t.open_source(synth_dir)
    md = src.metadata
    assert src.problems == []
    assert set(md["side"]) == {"left", "right"}
    assert md["user"].n_unique() >= 2 and md["stage"].n_unique() >= 2
    assert {"train", "test"} <= set(md["split"])
    assert set(md.filter(pl.col("split") == "test")["generalization"]) == {"user", "stage", "user_stage"}
    for r in md.iter_rows(named=True):
        with h5py.File(r["path"]) as f:
            ds = f["emg2pose/timeseries"]
            assert ds.dtype.names == ("time", "joint_angles", "emg")
            assert ds.dtype["joint_angles"].base == np.float32
            assert dict(f["emg2pose"].attrs)["side"] == r["side"]
        s = src.read(r["filename"])
        assert s.meta.warnings == ()
        assert abs(len(s) / 2000.0 - 3.0) < 1e-9


def test_files_match_ground_truth(synth_dir):
    src = e2t.open_source(synth_dir)
    for name in src.metadata["filename"]:
        s = src.read(name)
        t = _truth(synth_dir, name)
        # the 2 kHz file is the 500 Hz truth interpolated: every 4th sample is a model step
        n = len(s.time[::4])
        np.testing.assert_allclose(s.time[::4], t["time"][:n], rtol=0, atol=1e-6)
        valid = s.ik_valid[::4]
        np.testing.assert_allclose(s.joint_angles[::4][valid], t["joint_angles"][:n][valid], atol=1e-6)
        np.testing.assert_array_equal(~s.ik_valid, t["ik_failure"])
        assert 0.02 < t["ik_failure"].mean() < 0.5  # IK-failure runs exist, in moderation


def test_motion_is_feasible_replay(synth_dir):
    """Replaying the applied controls from the recorded initial state reproduces the
    ground-truth trajectory: it is what MyoHand does under those controls."""
    model = load_model()
    name = e2t.open_source(synth_dir).metadata["filename"][0]
    t = _truth(synth_dir, name)
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:], d.act[:] = t["qpos"][0], t["qvel"][0], t["act"][0]
    for k in range(len(t["ctrl"]) - 1):
        d.ctrl[:] = t["ctrl"][k]
        mujoco.mj_step(model, d)
        np.testing.assert_array_equal(d.qpos, t["qpos"][k + 1])
    np.testing.assert_array_equal(d.act, t["act"][-1])


def test_motion_is_varied_and_mostly_off_the_limits(synth_dir):
    model = load_model()
    qi = JointMap.default().qpos_index(model)
    lo, hi = model.jnt_range[qi, 0], model.jnt_range[qi, 1]
    near = []
    for name in e2t.open_source(synth_dir).metadata["filename"]:
        q = _truth(synth_dir, name)["qpos"][:, qi]
        assert np.degrees(q.std(axis=0)).min() > 0.3  # every joint moves
        near.append((q < lo + 0.02 * (hi - lo)) | (q > hi - 0.02 * (hi - lo)))
    frac = np.concatenate(near).mean()
    assert frac < 0.15, f"{frac:.1%} of joint samples within 2% of a limit"


def test_emg_follows_the_activations(synth_dir):
    """The EMG amplitude is the user's mixing of the activations: the smoothed rectified
    EMG correlates with the mixed activations."""
    src = e2t.open_source(synth_dir)
    r = src.metadata.row(0, named=True)
    s, t = src.read(r["filename"]), _truth(synth_dir, r["filename"])
    n = len(s)
    act = np.stack([np.interp(np.arange(n) / 2000, np.arange(len(t["act"])) / 500, a) for a in t["act"].T], 1)
    expect = act @ user_mixing(r["user"], act.shape[1]).T
    k = np.ones(200) / 200
    env = np.stack([np.convolve(np.abs(c), k, mode="same") for c in s.emg.T.astype(np.float64)], 1)
    sl = slice(300, n - 300)
    corr = [np.corrcoef(env[sl, c], expect[sl, c])[0, 1] for c in range(16)]
    assert np.median(corr) > 0.7, corr


def test_deterministic_for_a_seed(tmp_path):
    a, b, c = (tmp_path / x for x in "abc")
    synthesize(a, sessions=1, seconds=0.5, seed=3, progress=False)
    synthesize(b, sessions=1, seconds=0.5, seed=3, progress=False)
    synthesize(c, sessions=1, seconds=0.5, seed=4, progress=False)
    fa, fb = sorted(a.glob("*.hdf5")), sorted(b.glob("*.hdf5"))
    assert [f.name for f in fa] == [f.name for f in fb]
    sa, sb = e2t.read_session(fa[0]), e2t.read_session(fb[0])
    np.testing.assert_array_equal(sa.emg, sb.emg)
    np.testing.assert_array_equal(sa.joint_angles, sb.joint_angles)
    assert (a / "metadata.csv").read_text() == (b / "metadata.csv").read_text()
    sc = e2t.read_session(sorted(c.glob("*.hdf5"))[0])
    assert not np.array_equal(sa.emg, sc.emg)


def test_workers_write_what_one_process_writes(tmp_path):
    """`--workers 2`: the same files (data, ground truth, metadata.csv rows in order) as a
    serial run of the same seed."""
    a, b = tmp_path / "serial", tmp_path / "workers"
    synthesize(a, sessions=3, seconds=0.3, seed=5, progress=False)
    synthesize(b, sessions=3, seconds=0.3, seed=5, progress=False, workers=2)
    assert (a / "metadata.csv").read_text() == (b / "metadata.csv").read_text()
    fa = sorted(a.glob("*.hdf5"))
    assert [f.name for f in fa] == [f.name for f in sorted(b.glob("*.hdf5"))] and len(fa) == 3
    for f in fa:
        sa, sb = e2t.read_session(f), e2t.read_session(b / f.name)
        for k in ("emg", "joint_angles", "time"):
            np.testing.assert_array_equal(getattr(sb, k), getattr(sa, k))
        ta, tb = _truth(a, f.stem), _truth(b, f.stem)
        assert sorted(ta.files) == sorted(tb.files)
        for k in ta.files:
            np.testing.assert_array_equal(tb[k], ta[k])


def test_cli_prints_no_mujoco_spec_warning_and_has_a_version(tmp_path):
    """MuJoCo's C-level "Attaching a spec with an empty prefix" warning (printed on the
    process's stdout while myo-sim builds MyoHand) does not reach the user; the rest of
    the output does."""
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).with_name("e2t")
    out = subprocess.run([str(exe), "synth", str(tmp_path / "d"), "--sessions", "1", "--seconds", "1", "--quiet"], capture_output=True, text=True, check=True)
    assert "Attaching a spec" not in out.stdout + out.stderr
    assert "wrote 1 sessions of 1 s" in out.stdout
    code = "from e2t.hand.myohand import load_model; load_model('left'); load_model('right'); print('loaded')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path)
    assert out.stdout == "loaded\n" and "Attaching" not in out.stderr
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()  # MuJoCo's log file is not written into the working directory
    v = subprocess.run([str(exe), "--version"], capture_output=True, text=True, check=True)
    assert v.stdout.strip() == f"e2t {e2t.__version__}"
    assert e2t.WindowDataset is e2t.loader.WindowDataset


def test_measurement_models_perturb_only_the_written_angles():
    """Each measurement model does what it says to the written angles or time, and the
    ground truth (the motion) stays the clean one."""
    from e2t.source.synth import Measurement, make_session, plan_dataset

    plan = plan_dataset(1, 3.0, seed=5)[0]
    clean = make_session(plan)
    q0 = clean["joint_angles"].astype(np.float64)
    ok = ~clean["ik_failure"]

    def written(**kw):
        d = make_session(plan, measurement=Measurement(**kw))
        np.testing.assert_array_equal(d["truth"]["joint_angles"], clean["truth"]["joint_angles"])
        return d

    d = written(noise_deg=0.5)
    dx = np.degrees(d["joint_angles"].astype(np.float64) - q0)[ok]
    assert abs(dx.std() - 0.5) < 0.02 and abs(dx.mean()) < 0.02
    d = written(capture_noise_deg=0.5, capture_hz=60)
    dx = np.degrees(d["joint_angles"].astype(np.float64) - q0)[ok]
    assert 0.3 < dx.std() < 0.7
    # band-limited: consecutive 2 kHz samples of capture noise are nearly equal, iid ones are not
    assert np.degrees(np.diff(d["joint_angles"].astype(np.float64) - q0, axis=0))[ok[1:]].std() < 0.05
    d = written(spikes=7, spike_deg=10)
    big = np.abs(np.degrees(d["joint_angles"].astype(np.float64) - q0)) > 5
    at = [i for i in d["measurement"]["spikes"]["samples"] if ok[i]]  # IK failures stay all zero
    assert big.sum() == len(at) > 0 and set(np.flatnonzero(big.any(axis=1))) == set(at)
    d = written(ik_gap_seconds=0.5)
    g0, g1 = d["measurement"]["ik_gap"]
    assert g1 - g0 == 1000 and np.all(d["joint_angles"][g0:g1] == 0) and np.all(d["ik_failure"][g0:g1])
    d = written(dropped_ms=20)
    steps = np.diff(d["time"])
    assert len(d["time"]) == len(clean["time"]) - 40 and np.sum(steps > 1e-3) == 1
    assert abs(steps.max() - 0.0205) < 1e-6 and len(d["emg"]) == len(d["time"]) == len(d["joint_angles"])
    d = written(clock_jitter_ms=0.05)
    assert 4e-5 < np.std(d["time"] - clean["time"]) < 6e-5 and np.all(np.diff(d["time"]) > 0)
    with pytest.raises(ValueError, match="past_range_joint"):
        Measurement(past_range_joint="WRIST")
    with pytest.raises(ValueError, match="noise_deg"):
        Measurement(noise_deg=-1)


def test_moving_wrist_moves_the_wrist_and_writes_only_the_20_angles():
    from e2t.source.synth import make_session, plan_dataset

    plan = plan_dataset(1, 3.0, seed=5)[0]
    model = load_model()
    wrist = [model.joint(n).qposadr[0] for n in ("pro_sup_r", "deviation_r", "flexion_r")]
    still = make_session(plan)["truth"]["qpos"][:, wrist]
    moving = make_session(plan, moving_wrist=True)
    assert np.abs(still).max() < np.radians(2) and np.degrees(np.ptp(moving["truth"]["qpos"][:, wrist], axis=0)).min() > 5
    assert moving["joint_angles"].shape[1] == 20


def test_the_command_line_works_without_pytorch():
    """The data side (synth, convert, info, ...) needs no PyTorch: the command line
    builds, and lists the baselines, with torch absent."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['diffusers'] = None\n"
        "from e2t.cli import build_parser; from e2t.models import network_names, cldm_available\n"
        "build_parser().parse_args(['info', 'x']); assert not cldm_available(); assert 'tds' in network_names()\n"
        "assert 'cldm' not in network_names(); print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_users_share_one_anatomy():
    """Every user's EMG mixing has the muscles where one anatomy puts them: two users'
    mixings agree far more than two anatomies would (each muscle's strongest electrode
    within one electrode of the other user's, for most muscles), yet they differ (the
    band's rotation, each muscle's size, each electrode's contact)."""
    nu = 39
    users = [f"{k:06x}" for k in (0x1A2B3C, 0x00FF10, 0xABCDEF, 0x123456)]
    mix = [user_mixing(u, nu) for u in users]
    for a in mix:
        assert a.shape == (16, nu) and (a >= 0).all() and np.allclose(a.sum(axis=1), 1.0)
    for i in range(len(mix)):
        for j in range(i + 1, len(mix)):
            a, b = mix[i], mix[j]
            assert np.abs(a - b).max() > 1e-3  # not the same user
            d = np.abs(((a.argmax(0) - b.argmax(0)) + 8) % 16 - 8)  # electrodes apart, around the ring
            assert (d <= 1).mean() > 0.8, d
