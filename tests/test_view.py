"""`e2t view`: a stored session as a Rerun recording, read back with Rerun's own reader
(its catalog API over a local server) and compared with the store, entity by entity."""

from __future__ import annotations

import numpy as np
import pytest

rr = pytest.importorskip("rerun", reason="the view extra (pip install 'e2t[view]') is not installed")
pytest.importorskip("datafusion", reason="reading a recording back needs rerun-sdk[catalog] (the view extra)")

import e2t  # noqa: E402
from e2t.cli import main as cli  # noqa: E402
from e2t.errors import PlotError  # noqa: E402
from e2t.pictures import view  # noqa: E402


def _read(path, contents: str, index: str | None = "time"):
    """The recording's rows for `contents` on the ``time`` timeline (None: its static
    data), as a pyarrow table."""
    with rr.server.Server(datasets={"v": [str(path)]}) as server:
        ds = rr.catalog.CatalogClient(server.url()).get_dataset("v")
        return ds.filter_contents(contents).reader(index=index).to_arrow_table()


def _seconds(col) -> np.ndarray:
    return np.array([t.total_seconds() if hasattr(t, "total_seconds") else t / 1e9 for t in col.to_pylist()])


def _series(path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    tbl = _read(path, f"/{entity}")
    col = f"/{entity}:Scalars:scalars"
    keep = [i for i, v in enumerate(tbl.column(col).to_pylist()) if v is not None]
    t = _seconds(tbl.column("time"))[keep]
    v = np.array([tbl.column(col).to_pylist()[i] for i in keep], dtype=np.float64)
    return t, v


@pytest.fixture(scope="module")
def recording(synth_store, tmp_path_factory):
    store = e2t.open_store(synth_store)
    name = store.sessions()[0]
    out = tmp_path_factory.mktemp("view") / "s.rrd"
    info = view.view_session(store, name, out, start=0.5, end=2.0, progress=False)
    return store, name, out, info


def test_every_entity_holds_the_stored_values_at_their_times(recording):
    store, name, out, info = recording
    s = store.session(name)
    data = s.read(0.5, 2.0)
    t0 = float(s.time(0, 1)[0])
    ts, tf = data["time"] - t0, data["tendon_time"] - t0
    assert info.samples == len(ts) and info.frames == len(tf) and info.bodies > 10
    for entity, t, want in (
        ("emg", ts, data["emg"]),
        ("joint_angles/reference", ts, data["joint_angles"]),
        ("joint_angles/achieved", tf, data["tendon_joint_angles"]),
        ("tendon/ctrl", tf, data["tendon_ctrl"]),
        ("tendon/act", tf, data["tendon_act"]),
        ("tendon/status", tf, data["tendon_status"][:, None]),
        ("tendon/tracking_error", tf, np.asarray(s.tendon.tracking_error[int(data["tendon_offset"]) : int(data["tendon_offset"]) + len(tf)])[:, None]),
    ):
        got_t, got = _series(out, entity)
        np.testing.assert_allclose(got_t, t, rtol=0, atol=1e-9, err_msg=entity)  # nanosecond durations
        np.testing.assert_array_equal(got, np.asarray(want, dtype=np.float64), err_msg=entity)  # float32 -> float64 exactly (NaN where stored)


def test_validity_is_a_square_wave_of_the_stored_flags(recording):
    store, name, out, _ = recording
    s = store.session(name)
    data = s.read(0.5, 2.0)
    t0 = float(s.time(0, 1)[0])
    for entity, t, flags in (("valid/ik", data["time"] - t0, data["ik_valid"]), ("valid/tendon", data["tendon_time"] - t0, data["tendon_valid"])):
        got_t, got = _series(out, entity)
        # the wave's value at each stored time (the last point at or before it) is the stored flag
        k = np.searchsorted(got_t, t, side="right") - 1
        np.testing.assert_array_equal(got[k, 0].astype(bool), np.asarray(flags, bool), err_msg=entity)
        assert len(got_t) <= 2 * (np.count_nonzero(np.diff(np.asarray(flags, np.int8))) + 1), entity


def test_the_hand_bodies_follow_mujocos_forward_kinematics(recording):
    import mujoco

    store, name, out, _ = recording
    s = store.session(name)
    data = s.read(0.5, 2.0)
    hp = view.HandPoses((s.params or {}).get("hand", "right"))
    body = hp.bodies[-1]
    tbl = _read(out, f"/hand/{hp.body_name(body)}")
    col = f"/hand/{hp.body_name(body)}:Transform3D:translation"
    rows = [(i, v) for i, v in enumerate(tbl.column(col).to_pylist()) if v is not None]
    got = np.array([v[0] for _, v in rows])
    quat = np.array([tbl.column(col.replace("translation", "quaternion")).to_pylist()[i][0] for i, _ in rows])
    assert len(got) == len(data["tendon_time"])
    # an independent path: the joint map's qpos for frame k, then MuJoCo's mj_kinematics
    m = hp.model
    d = mujoco.MjData(m)
    for k in (0, len(got) // 2, len(got) - 1):
        d.qpos[:] = m.qpos0
        a = data["tendon_joint_angles"][k]
        if np.all(np.isfinite(a)):
            q = hp.joint_map.to_myohand(a.astype(np.float64))
            jnt = hp.joint_map.joint_ids(m)
            d.qpos[hp.joint_map.qpos_index(m)] = np.clip(q, m.jnt_range[jnt, 0], m.jnt_range[jnt, 1])
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(got[k], d.xpos[body], rtol=0, atol=1e-6)
        np.testing.assert_allclose(quat[k], d.xquat[body][[1, 2, 3, 0]], rtol=0, atol=1e-6)


def test_meshes_are_logged_once_in_their_bodys_frame(recording):
    store, name, out, _ = recording
    hp = view.HandPoses((store.session(name).params or {}).get("hand", "right"))
    g = hp.geoms[0]
    entity = f"/hand/{hp.body_name(int(hp.model.geom_bodyid[g]))}/{hp.geom_name(g)}"
    tbl = _read(out, entity, index=None)
    assert tbl.num_rows == 1
    v = tbl.column(f"{entity}:Mesh3D:vertex_positions").to_pylist()[0]
    want, faces = hp.mesh(g)
    np.testing.assert_array_equal(np.array(v, dtype=np.float32), want)
    assert len(tbl.column(f"{entity}:Mesh3D:triangle_indices").to_pylist()[0]) == len(faces)


def test_envelope_is_the_rms_over_50_ms():
    x = np.random.default_rng(0).normal(size=(400, 3)).astype(np.float32)
    env = view.envelope(x, 4, 100)
    assert env.shape == (100, 3)
    k = 50  # sample 200, centred window [150, 250)
    np.testing.assert_allclose(env[k], np.sqrt(np.mean(x[150:250].astype(np.float64) ** 2, axis=0)), rtol=1e-12)
    np.testing.assert_allclose(env[0], np.sqrt(np.mean(x[0:50].astype(np.float64) ** 2, axis=0)), rtol=1e-12)


def test_cli_view_writes_a_recording_and_refuses_bad_requests(synth_store, tmp_path, capsys):
    name = e2t.open_store(synth_store).sessions()[0]
    out = tmp_path / "a.rrd"
    assert cli(["view", str(synth_store), name, "-o", str(out), "--end", "1", "--no-hand", "--envelope", "--quiet"]) == 0
    assert out.is_file() and "wrote" in capsys.readouterr().out
    assert not list(tmp_path.glob(".a.rrd.tmp-*"))  # written under a temporary name, then renamed
    assert _read(out, "/hand/**", index=None).num_rows == 0
    for argv, words in (
        (["-o", str(tmp_path / "x.png")], "a Rerun recording is a .rrd file"),
        (["-o", str(tmp_path / "no" / "x.rrd")], "its folder does not exist"),
        (["-o", str(tmp_path / "x.rrd"), "--start", "1e6"], "past its end"),
    ):
        assert cli(["view", str(synth_store), name, *argv]) == 2
        assert words in capsys.readouterr().err
    with pytest.raises(PlotError, match="-o FILE.rrd, --serve or --web"):
        view.view_session(synth_store, name, None)


def test_without_the_extra_the_message_says_how_to_install_it(synth_store, tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError
    name = e2t.open_store(synth_store).sessions()[0]
    assert cli(["view", str(synth_store), name, "-o", str(tmp_path / "a.rrd")]) == 2
    assert "pip install 'e2t[view]'" in capsys.readouterr().err


def test_a_live_stream_is_logged_as_it_goes(synth_store, tmp_path):
    """`run_stream` with a LiveView: the recording holds every pushed sEMG sample and
    every output, at their sample times, as the stream log has them."""
    torch = pytest.importorskip("torch", reason="streaming needs PyTorch (the models extra)")
    from e2t.learn.tasks import task
    from e2t.models import build
    from e2t.stream.decoder import Decoder
    from e2t.stream.lsl import ReplaySource, run_stream

    torch.manual_seed(0)
    dec = Decoder(build("tds-small", task("emg2tendon")).eval(), output_hz=500.0)
    src = ReplaySource(synth_store, e2t.open_store(synth_store).sessions()[0], speed=0, chunk=40, seconds=0.6)
    live = view.LiveView(tmp_path / "live.rrd", outputs=dec.out_channels)
    log = run_stream(dec, src, view=live)
    out = live.close()
    assert live.chunks == len(log.samples) > 0
    t, emg = _series(out, "stream/emg")
    np.testing.assert_allclose(t, np.arange(len(src.emg)) / 2000.0, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(emg, src.emg.astype(np.float64))
    o = log.output()
    t, ctrl = _series(out, "stream/ctrl")
    np.testing.assert_allclose(t, o.index / 2000.0, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ctrl, o.values.astype(np.float64))
    assert not list(tmp_path.glob(".live.rrd.tmp-*"))


def test_cli_stream_view_writes_the_recording(synth_store, tmp_path, capsys):
    torch = pytest.importorskip("torch", reason="streaming needs PyTorch (the models extra)")
    from e2t.learn.checkpoint import save
    from e2t.learn.tasks import task
    from e2t.models import build

    torch.manual_seed(0)
    ck = save(build("tds-small", task("emg2tendon")).eval(), tmp_path / "t.pt", task_name="emg2tendon", network="tds-small")
    name = e2t.open_store(synth_store).sessions()[0]
    out = tmp_path / "live.rrd"
    assert cli(["stream", str(ck), "--replay", str(synth_store), name, "--speed", "0", "--seconds", "1", "--quiet", "--view", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    t, ctrl = _series(out, "stream/ctrl")
    assert ctrl.shape[1] == 39 and len(t) > 0
    assert cli(["stream", str(ck), "--replay", str(synth_store), name, "--speed", "0", "--seconds", "0.3", "--quiet", "--view", str(tmp_path / "x.png")]) == 2
    assert "a Rerun recording is a .rrd file" in capsys.readouterr().err


def test_the_live_views_hand_is_the_simulated_pose(tmp_path):
    """`LiveView.add_hand` (the pose of `e2t stream --simulate`): MyoHand's bodies at the
    given angles and times, as `HandPoses` computes them."""
    from e2t.dataformat import JOINT_NAMES

    live = view.LiveView(tmp_path / "h.rrd", outputs=39)
    angles = np.random.default_rng(1).uniform(-0.3, 0.8, size=(5, len(JOINT_NAMES)))
    times = np.arange(5) / 500.0
    live.add_hand(times, angles)
    out = live.close()
    hp = view.HandPoses("right")
    body = hp.bodies[len(hp.bodies) // 2]
    entity = f"/hand/{hp.body_name(body)}"
    tbl = _read(out, entity)
    got = np.array([v[0] for v in tbl.column(f"{entity}:Transform3D:translation").to_pylist()])
    pos, _ = hp.poses(angles)
    np.testing.assert_allclose(_seconds(tbl.column("time")), times, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got, pos[:, hp.bodies.index(body)], rtol=0, atol=1e-6)
