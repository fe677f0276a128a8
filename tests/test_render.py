"""`e2t render`: MyoHand offscreen (OSMesa), aimed at the hand, as GIF / MP4 / PNG files.

Renders are tiny (a few frames of 160x120) to stay fast on two cores. Tests that draw
skip, saying why, only when no OSMesa (or MUJOCO_GL's backend) context can be made.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import e2t
from e2t.errors import RenderError
from e2t.pictures import frames, render
from e2t.pictures import gl as glctx
from e2t.convert.driver import convert
from e2t.hand.myohand import JOINT_NAMES
from e2t.store import open_store

W, H = 160, 120


@pytest.fixture(scope="module")
def gl():
    ok, why = glctx.gl_available()
    if not ok:
        pytest.skip(f"no offscreen OpenGL here (MUJOCO_GL={glctx.gl_backend()}): {why}")
    return why


@pytest.fixture(scope="module")
def store_path(synth_dir, tmp_path_factory) -> Path:
    """One synthetic session (3 s) converted."""
    dst = tmp_path_factory.mktemp("renderstore") / "store.zarr"
    first = sorted(p.stem for p in synth_dir.glob("*.hdf5"))[0]
    rep = convert(synth_dir, dst, sessions=[first], workers=0, progress=False)
    assert rep.exit_code == 0, rep.table()
    return dst


@pytest.fixture(scope="module")
def stored(store_path):
    st = open_store(store_path)
    return st, st.session(st.sessions()[0])


def moving_window(session, seconds: float) -> float:
    """A start time inside the longest simulated run, `seconds` long."""
    run = max(session.runs, key=lambda r: r["frames"])
    assert run["frames"] / 500 > seconds + 0.1
    return run["first_frame"] / 500 + 0.05


def cli(argv: list[str]) -> int:
    """The e2t command line, as the console script runs it."""
    from e2t.cli import main

    return main(argv)


def gif_frames(path: Path) -> list[np.ndarray]:
    out = []
    with Image.open(path) as im:
        for i in range(im.n_frames):
            im.seek(i)
            out.append(np.asarray(im.convert("RGB")))
    return out


def hand_band(panel: np.ndarray) -> np.ndarray:
    """The middle of a panel: no labels (top), time or colour bar (bottom)."""
    h = panel.shape[0]
    return panel[int(0.28 * h) : int(0.85 * h)]


def bright(px: np.ndarray) -> np.ndarray:
    """Bone pixels: much brighter than the dark backdrop."""
    return px.astype(int).sum(axis=-1) > 3 * 110


# ---------------------------------------------------------------------------
# no GL needed


def test_camera_fit_holds_every_point():
    rng = np.random.default_rng(0)
    pts = rng.normal([0.2, -0.5, 1.5], [0.05, 0.08, 0.03], (500, 3))
    for az, el in ((225, -45), (0, 0), (90, 30), (180, -80)):
        cam = render.fit_camera(pts, azimuth=az, elevation=el, fovy_deg=45.0, aspect=4 / 3, margin=1.0)
        fwd, right, up = render.camera_axes(az, el)
        pos = cam.lookat - cam.distance * fwd
        rel = pts - pos
        z = rel @ fwd
        assert np.all(z > 0)
        ty = np.tan(np.radians(22.5))
        assert np.all(np.abs(rel @ up) / z <= ty * (1 + 1e-9))
        assert np.all(np.abs(rel @ right) / z <= ty * 4 / 3 * (1 + 1e-9))
        # tight: some point touches the frame's edge within a few percent
        edge = np.maximum(np.abs(rel @ up) / z / ty, np.abs(rel @ right) / z / (ty * 4 / 3))
        assert edge.max() > 0.8


def test_frame_indices_and_hold():
    idx = render.frame_indices(501, 500.0, 25.0)
    assert len(idx) == 26 and idx[0] == 0 and idx[-1] == 500 and np.all(np.diff(idx) == 20)
    assert list(render.frame_indices(100, 500.0, 25.0, still=True)) == [0]
    poses = np.arange(5, dtype=float)[:, None] * np.ones((1, 20))
    held = render.hold_valid(poses, np.array([False, True, False, False, True]))
    assert list(held[:, 0]) == [1, 1, 1, 1, 4]


def test_compose_dims_a_panel_without_a_pose():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    ok = frames.compose_frame(a, a, t=1.0)
    bad = frames.compose_frame(a, a, t=1.0, achieved_ok=False)
    assert ok.shape == bad.shape == (H, 2 * W + 2, 3)
    assert bad[:, :W].mean() < 0.6 * ok[:, :W].mean()
    np.testing.assert_array_equal(bad[:, W + 2 :], ok[:, W + 2 :])
    c = frames.activation_rgb(np.array([0.0, 0.25, 1.0]))
    assert c.shape == (3, 3) and c[2, 0] > 0.9 and c[2, 2] < 0.1 and c[0, 2] > c[0, 0]


def test_bad_output_is_an_error_before_rendering(tmp_path):
    with pytest.raises(RenderError, match="use .mp4, .gif or .png"):
        render.render_trajectory(tmp_path / "x.avi", np.zeros((10, 20)))
    with pytest.raises(RenderError, match="folder does not exist"):
        render.render_trajectory(tmp_path / "no" / "x.gif", np.zeros((10, 20)))


# ---------------------------------------------------------------------------
# drawing


def test_gif_of_a_stored_session(gl, stored, tmp_path):
    st, s = stored
    start = moving_window(s, 0.4)
    info = render.render_session(st, s.name, tmp_path / "hand.gif", start=start, seconds=0.4, fps=10, width=W, height=H)
    assert info.frames == 4
    frames = gif_frames(tmp_path / "hand.gif")
    assert len(frames) == info.frames
    assert frames[0].shape == (H, 2 * W + 2, 3)
    for f in frames:
        for panel in (f[:, :W], f[:, W + 2 :]):
            band = hand_band(panel)
            assert band.std() > 15 and len(np.unique(band.reshape(-1, 3), axis=0)) > 12
            # the camera is on the hand: bones fill a good part of the middle, not an edge
            b = bright(band)
            assert 0.03 < b.mean() < 0.7
            cols = np.flatnonzero(b.any(axis=0))
            assert cols.max() - cols.min() > 0.4 * W
    # the hand moves, so consecutive frames differ where the hand is, in both panels
    for f0, f1 in zip(frames, frames[1:]):
        for sl in (slice(0, W), slice(W + 2, None)):
            d = np.abs(hand_band(f0[:, sl]).astype(int) - hand_band(f1[:, sl]).astype(int)).sum(axis=-1)
            assert (d > 30).mean() > 0.002
    # the muscle paths are coloured in the achieved panel only
    sat = lambda px: ((px.max(axis=-1).astype(int) - px.min(axis=-1)) > 60).mean()  # noqa: E731
    assert sat(hand_band(frames[0][:, :W])) > 5 * max(sat(hand_band(frames[0][:, W + 2 :])), 1e-4)


def test_still_frame_and_a_pose_that_does_not_move(gl, tmp_path):
    pose = np.zeros((60, len(JOINT_NAMES)))
    pose[:, [5, 6, 9, 10]] = 0.8  # index and middle MCP/PIP flexed
    info = render.render_trajectory(tmp_path / "still.gif", pose, fps=100, width=W, height=H)
    assert info.frames == 12 and info.width == W
    frames = gif_frames(tmp_path / "still.gif")
    assert len(frames) == 12 and frames[0].shape == (H, W, 3)
    # nothing moves: the hand band is the same in every frame (only the time label changes)
    for f in frames[1:]:
        np.testing.assert_array_equal(hand_band(f), hand_band(frames[0]))
    png = render.render_trajectory(tmp_path / "still.png", pose, reference=np.zeros_like(pose), width=W, height=H)
    assert png.frames == 1
    with Image.open(tmp_path / "still.png") as im:
        assert im.size == (2 * W + 2, H)
        img = np.asarray(im.convert("RGB"))
    # a flexed hand beside a flat one: the two pictures differ
    a, b = hand_band(img[:, :W]), hand_band(img[:, W + 2 :])
    assert (np.abs(a.astype(int) - b.astype(int)).sum(axis=-1) > 30).mean() > 0.01


def test_mp4_from_a_session_and_its_result(gl, synth_dir, tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    from e2t.pictures.plot import session_data

    path = sorted(synth_dir.glob("*.hdf5"))[1]
    s = e2t.read_session(path, start=0.0, end=1.0)
    r = e2t.compute_tendons(s)
    data = session_data(s, r)
    k = int(np.flatnonzero(data["tendon_valid"])[0])
    cut = {key: (v[k : k + 101] if key.startswith("tendon_") and np.ndim(v) else v) for key, v in data.items()}
    cut["tendon_offset"] = np.int64(k)
    info = render.render_data(cut, tmp_path / "hand.mp4", fps=25, width=W, height=H)
    assert info.frames == 6
    reader = imageio_ffmpeg.read_frames(str(tmp_path / "hand.mp4"))
    meta = next(reader)
    assert tuple(meta["size"]) == (2 * W + 2, H)
    frames = [np.frombuffer(f, dtype=np.uint8).reshape(H, 2 * W + 2, 3) for f in reader]
    assert len(frames) == 6
    assert all(hand_band(f).std() > 15 for f in frames)


def test_cli_render(gl, store_path, stored, tmp_path, capsys):
    st, s = stored
    start = moving_window(s, 0.2)
    out = tmp_path / "c.gif"
    rc = cli(["render", str(store_path), s.name[-25:], "-o", str(out), "--start", f"{start:.3f}", "--seconds", "0.2", "--fps", "10", "--width", "96", "--height", "72", "--quiet"])
    assert rc == 0
    assert "wrote" in capsys.readouterr().out
    with Image.open(out) as im:
        assert im.n_frames == 2 and im.size == (2 * 96 + 2, 72)
    rc = cli(["render", str(store_path), s.name, "-o", str(tmp_path / "x.gif"), "--no-reference", "--seconds", "0.05", "--width", "96", "--height", "72", "--quiet"])
    assert rc == 0
    with Image.open(tmp_path / "x.gif") as im:
        assert im.size == (96, 72)


@pytest.mark.parametrize(
    "extra, words",
    [
        (["-o", "{tmp}/x.webm"], ["unknown output kind '.webm'"]),
        (["-o", "{tmp}/x.gif", "--start", "50"], ["past its end", "{name}"]),
        (["-o", "{tmp}/x.gif", "--fps", "0"], ["--fps must be in"]),
        (["-o", "{tmp}/x.gif", "--width", "4"], ["out of range"]),
    ],
)
def test_cli_render_errors(store_path, stored, tmp_path, capsys, extra, words):
    st, s = stored
    fill = {"tmp": str(tmp_path), "name": s.name}
    rc = cli(["render", str(store_path), s.name, "--quiet", *[a.format(**fill) for a in extra]])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("e2t render: error: ") and "Traceback" not in err
    for w in words:
        assert w.format(**fill) in err
    rc = cli(["render", str(store_path), "nope", "-o", str(tmp_path / "x.gif")])
    err = capsys.readouterr().err
    assert rc == 2 and "no session 'nope'" in err and str(store_path) in err


_EXIT_SCRIPT = """
import sys
from e2t.pictures import gl
ok, why = gl.gl_available()
if not ok:
    print("NO-GL", why)
    sys.exit(0)
import mujoco
model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="0.1"/></worldbody></mujoco>')
scene = mujoco.MjvScene(model, maxgeom=10)
mujoco.mjv_updateScene(model, mujoco.MjData(model), mujoco.MjvOption(), None, mujoco.MjvCamera(), mujoco.mjtCatBit.mjCAT_ALL, scene)
kept = []
left = gl.Offscreen(model, 32, 24)  # the render target of HandRenderer, never closed: freed at exit
assert left.render(scene).shape == (24, 32, 3)
closed = gl.Offscreen(model, 32, 24)
closed.render(scene)
closed.close()
closed.close()  # twice is fine
kept.append(closed)  # a closed one alive at exit
ctx = gl.context_class()(8, 8)  # a bare context, made current and left for __del__
ctx.make_current()
kept.append(ctx)
print("DREW")
"""


def test_no_traceback_at_interpreter_exit():
    """Render targets (HandRenderer's, on a one-geom model to stay fast) left open,
    closed twice, or alive at exit, and a bare context: the process exits without
    MuJoCo's GL context `__del__` printing a traceback (its OpenGL module is torn down
    by then)."""
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-c", _EXIT_SCRIPT], capture_output=True, text=True, timeout=120)
    if p.stdout.startswith("NO-GL"):
        pytest.skip(f"no offscreen OpenGL here (MUJOCO_GL={glctx.gl_backend()}): {p.stdout[6:].strip()}")
    assert p.returncode == 0, p.stderr
    assert "DREW" in p.stdout
    assert "Traceback" not in p.stderr and "Exception ignored" not in p.stderr, p.stderr


def test_rendering_then_training_in_one_process_does_not_crash():
    """OSMesa loads the system's libLLVM; triton (which Lightning imports) crashed the
    process when it loaded after it. e2t.pictures.gl loads triton first where it is
    installed."""
    import subprocess
    import sys

    pytest.importorskip("lightning", reason="the crash needs PyTorch's stack (the models extra)")
    code = "import e2t.pictures.render\nimport lightning\nprint('both loaded')"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "both loaded" in p.stdout, p.stderr[-2000:]
