"""MyoHand rendered offscreen: the achieved trajectory, beside the recorded pose.

`e2t render STORE SESSION -o out.mp4` (or ``.gif``, or ``.png`` for one still) draws, for
each video frame, MyoHand at the *achieved* pose of the tendon computation, its muscle
paths coloured by activation, and beside it the *reference* pose the session recorded
(bones only). Rendering is MuJoCo's own, offscreen, on the CPU: OSMesa (Debian's
``libosmesa6``, installed by ``make setup``) unless ``MUJOCO_GL`` says otherwise
(``egl`` for a GPU or software EGL). docs/pictures.md has the choices and the timings.

The GL backend is chosen by e2t (`e2t.pictures.gl`), not by MuJoCo's import-time
default; the frames and their files are `e2t.pictures.frames`'.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import sys
import time as _time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from e2t.errors import RenderError
from e2t.hand.myohand import JOINT_NAMES, SAMPLE_RATE, JointMap, body_id, load_model, subtree
from e2t.pictures.gl import Offscreen, mujoco
from e2t.pictures.frames import BACKDROP, activation_rgb, compose_frame, writer_for


FORMATS = (".mp4", ".gif", ".png")
"""Output kinds, by file suffix: a video (H.264), an animated GIF, or one still frame."""

MODEL_RATE = 500.0  # Hz, the tendon outputs' rate
DEFAULT_AZIMUTH = 225.0  # degrees: a three-quarter view of the back of the hand, from above
DEFAULT_ELEVATION = -45.0
_TENDON_WIDTH = 0.6  # muscle paths drawn thinner than the model's, so the bones stay visible
_TENDON_ALPHA = 1.0  # opaque: transparency costs 40% more time a frame
_SLICES, _STACKS = 12, 4  # capsule tessellation of the muscle paths (MuJoCo's 28, 16 look the same here, 3x slower)
_HIDDEN_GROUP = 5  # geoms of everything but the forearm and hand go here, and group 5 is not drawn



# ---------------------------------------------------------------------------
# the hand


@dataclass
class Camera:
    """A free camera aimed at the hand (MuJoCo's mjvCamera fields)."""

    lookat: np.ndarray
    distance: float
    azimuth: float
    elevation: float

    def mjv(self):
        c = mujoco.MjvCamera()
        c.type = mujoco.mjtCamera.mjCAMERA_FREE
        c.lookat[:] = self.lookat
        c.distance = self.distance
        c.azimuth = self.azimuth
        c.elevation = self.elevation
        return c


def camera_axes(azimuth: float, elevation: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """forward, right and up unit vectors of MuJoCo's free camera at these angles (degrees)."""
    az, el = math.radians(azimuth), math.radians(elevation)
    fwd = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    up = np.array([-math.sin(el) * math.cos(az), -math.sin(el) * math.sin(az), math.cos(el)])
    return fwd, np.cross(fwd, up), up


def fit_camera(points: np.ndarray, *, azimuth: float, elevation: float, fovy_deg: float, aspect: float, margin: float = 1.12) -> Camera:
    """The free camera looking along (azimuth, elevation) whose view holds every point
    (world coordinates, (N, 3)), centred on their extent in the image plane."""
    fwd, right, up = camera_axes(azimuth, elevation)
    x, y, z = points @ right, points @ up, points @ fwd
    cx, cy, cz = (x.max() + x.min()) / 2, (y.max() + y.min()) / 2, (z.max() + z.min()) / 2
    ty = math.tan(math.radians(fovy_deg) / 2)
    tx = ty * aspect
    # a point at depth dz beyond the centre is inside the view when |x - cx| <= tx (D + dz)
    need = np.maximum(np.abs(x - cx) * margin / tx, np.abs(y - cy) * margin / ty) - (z - cz)
    distance = max(float(need.max()), float((z.max() - cz)) + 1e-3)
    centre = right * cx + up * cy + fwd * cz
    return Camera(lookat=centre, distance=float(distance), azimuth=float(azimuth), elevation=float(elevation))


class HandRenderer:
    """MyoHand drawn offscreen at given joint angles, one image of `width` x `height`.

    Only the forearm and the hand are drawn (bones; muscle paths optional, coloured by
    activation) against a plain backdrop, without shadows or reflections (each would cost
    as much as the hand). Works on a copy of the model; the shared one is not touched.
    """

    def __init__(self, width: int = 320, height: int = 240, *, hand: str = "right", joint_map: JointMap | None = None):
        if width < 16 or height < 16 or width > 4096 or height > 4096:
            raise RenderError("render", f"image size {width}x{height} is out of range (16..4096 pixels a side)")
        self.width, self.height = int(width), int(height)
        m = copy.copy(load_model(hand))
        m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), self.width)
        m.vis.global_.offheight = max(int(m.vis.global_.offheight), self.height)
        m.vis.quality.numslices, m.vis.quality.numstacks = _SLICES, _STACKS
        arm = subtree(m, body_id(m, "ulna"))
        in_hand = subtree(m, body_id(m, "lunate"))
        m.geom_group[~arm[m.geom_bodyid]] = _HIDDEN_GROUP
        self.model = m
        self.data = mujoco.MjData(m)
        self.joint_map = joint_map or JointMap.default()
        self.hand_geoms = np.flatnonzero(in_hand[m.geom_bodyid] & (m.geom_group == 0))
        self.muscle_tendon = np.array([m.actuator_trnid[i, 0] if m.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_TENDON else -1 for i in range(m.nu)])
        self.rest_tendon_rgba = m.tendon_rgba.copy()
        m.tendon_width[:] *= _TENDON_WIDTH
        self.opt = mujoco.MjvOption()
        self.opt.geomgroup[:] = 0
        self.opt.geomgroup[0] = 1  # bones
        self.opt.sitegroup[:] = 0
        self.scene = mujoco.MjvScene(m, maxgeom=4000)
        self.camera = Camera(lookat=np.zeros(3), distance=1.0, azimuth=DEFAULT_AZIMUTH, elevation=DEFAULT_ELEVATION)
        self._offscreen = Offscreen(m, self.width, self.height)

    def close(self) -> None:
        self._offscreen.close()

    def __enter__(self) -> HandRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # pose and camera
    def set_pose(self, angles: np.ndarray | None) -> None:
        """emg2pose joint angles (20,) in radians (None or NaN: the rest pose); the
        wrist at 0 as in the tendon computation."""
        d = self.data
        d.qpos[:] = self.model.qpos0 if angles is None else self.joint_map.qpos(self.model, np.asarray(angles).reshape(len(JOINT_NAMES)))
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        mujoco.mj_tendon(self.model, d)

    def hand_points(self) -> np.ndarray:
        """(8 * geoms, 3) world corners of the hand bones' bounding boxes at the current pose."""
        m, d, g = self.model, self.data, self.hand_geoms
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        aabb = m.geom_aabb[g]  # (k, 6): local centre, half sizes
        local = aabb[:, None, :3] + corners[None] * aabb[:, None, 3:]
        mats = d.geom_xmat[g].reshape(-1, 3, 3)
        return (np.einsum("kij,kcj->kci", mats, local) + d.geom_xpos[g][:, None, :]).reshape(-1, 3)

    def aim(self, poses: np.ndarray | None = None, *, azimuth: float = DEFAULT_AZIMUTH, elevation: float = DEFAULT_ELEVATION, margin: float = 1.06) -> Camera:
        """Aim the camera at the hand so that it holds the hand in every pose of `poses`
        ((k, 20) emg2pose angles; NaN rows skipped) and at rest."""
        pts = []
        rows = [] if poses is None else [p for p in np.asarray(poses, dtype=np.float64).reshape(-1, len(JOINT_NAMES)) if np.all(np.isfinite(p))]
        for p in [None, *rows]:
            self.set_pose(p)
            pts.append(self.hand_points())
        self.camera = fit_camera(np.concatenate(pts), azimuth=azimuth, elevation=elevation, fovy_deg=float(self.model.vis.global_.fovy), aspect=self.width / self.height, margin=margin)
        return self.camera

    # drawing
    def _backdrop(self) -> None:
        """A plain panel behind the hand, square to the view, filling the picture."""
        s = self.scene
        if s.ngeom >= s.maxgeom:
            return
        fwd, right, up = camera_axes(self.camera.azimuth, self.camera.elevation)
        behind = 0.5
        half = (self.camera.distance + behind) * math.tan(math.radians(float(self.model.vis.global_.fovy)) / 2) * 2.5 * max(1.0, self.width / self.height)
        mat = np.column_stack([right, up, fwd]).reshape(-1)
        g = s.geoms[s.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_BOX, np.array([half, half, 0.001]), self.camera.lookat + fwd * behind, mat, np.array([*BACKDROP, 1.0], dtype=np.float32))
        g.emission = 0.0
        g.specular = 0.0
        g.shininess = 0.0
        s.ngeom += 1

    def draw(self, angles: np.ndarray | None, act: np.ndarray | None = None, *, tendons: bool = True) -> np.ndarray:
        """(height, width, 3) uint8 image of the hand at `angles`; with `tendons`, the 39
        muscle paths, coloured by `act` (39,) (grey where it is None or NaN)."""
        m = self.model
        self.set_pose(angles)
        if tendons:
            rgba = self.rest_tendon_rgba.copy()
            a = np.zeros(m.nu) if act is None else np.nan_to_num(np.asarray(act, dtype=np.float64), nan=0.0)
            ok = self.muscle_tendon >= 0
            rgba[self.muscle_tendon[ok], :3] = activation_rgb(a[ok])
            rgba[:, 3] = _TENDON_ALPHA
            m.tendon_rgba[:] = rgba
        self.opt.flags[mujoco.mjtVisFlag.mjVIS_TENDON] = bool(tendons)
        mujoco.mjv_updateScene(m, self.data, self.opt, None, self.camera.mjv(), mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
            self.scene.flags[flag] = 0
        self._backdrop()
        return self._offscreen.render(self.scene)



# ---------------------------------------------------------------------------
# trajectories to files


@dataclass
class RenderInfo:
    """What `render_trajectory` wrote, and how long it took."""

    path: Path
    frames: int
    width: int
    height: int
    fps: float
    seconds: float  # wall time of rendering and writing
    camera: Camera

    @property
    def seconds_per_frame(self) -> float:
        return self.seconds / max(1, self.frames)


def frame_indices(n: int, rate: float, fps: float, *, still: bool = False) -> np.ndarray:
    """Which of `n` samples at `rate` Hz each video frame at `fps` shows (the nearest)."""
    if n <= 0:
        return np.zeros(0, dtype=np.intp)
    if still:
        return np.zeros(1, dtype=np.intp)
    count = int(math.floor((n - 1) * fps / rate + 1e-9)) + 1
    return np.minimum(np.rint(np.arange(count) * rate / fps).astype(np.intp), n - 1)


def hold_valid(poses: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Each row replaced by the last row where `ok` (the first such row before any)."""
    idx = np.where(ok, np.arange(len(ok)), -1)
    idx = np.maximum.accumulate(idx) if len(idx) else idx
    if np.any(ok):
        idx[idx < 0] = int(np.flatnonzero(ok)[0])
        return poses[idx]
    return np.full_like(poses, np.nan)


def render_trajectory(
    out: str | os.PathLike,
    achieved: np.ndarray,
    *,
    reference: np.ndarray | None = None,
    act: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    reference_valid: np.ndarray | None = None,
    rate: float = MODEL_RATE,
    t0: float = 0.0,
    fps: float = 25.0,
    width: int = 320,
    height: int = 240,
    hand: str = "right",
    azimuth: float = DEFAULT_AZIMUTH,
    elevation: float = DEFAULT_ELEVATION,
    title: str | None = None,
    progress: bool = False,
    joint_map: JointMap | None = None,
) -> RenderInfo:
    """Render a hand trajectory to `out` (.mp4, .gif, or .png: the first frame).

    `achieved` (n, 20): emg2pose joint angles in radians at `rate` Hz, NaN where not
    simulated; `reference` (n, 20) the recorded pose at the same instants, drawn beside
    it; `act` (n, 39) muscle activations colouring the muscle paths; `valid`,
    `reference_valid` (n,) masks (default: rows without NaN; the reference: not all
    zero). `t0` is the time of row 0 in seconds, shown on each frame.
    """
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise RenderError(str(out), f"unknown output kind {out.suffix or '(no suffix)'!r}: use .mp4, .gif or .png")
    if not out.parent.is_dir():
        raise RenderError(str(out), "its folder does not exist")
    if not (0 < fps <= 120):
        raise RenderError(str(out), f"--fps must be in (0, 120], got {fps:g}")
    if out.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise RenderError(str(out), "writing .mp4 needs imageio-ffmpeg (pip install 'e2t[plot]'); or write a .gif") from None
    achieved = np.asarray(achieved, dtype=np.float64)
    n = len(achieved)
    if achieved.ndim != 2 or achieved.shape[1] != len(JOINT_NAMES):
        raise RenderError(str(out), f"achieved angles must be (n, {len(JOINT_NAMES)}), got {achieved.shape}")
    if n == 0:
        raise RenderError(str(out), "nothing to render (no frames in the range)")
    ok = np.all(np.isfinite(achieved), axis=1) if valid is None else np.asarray(valid, dtype=bool) & np.all(np.isfinite(achieved), axis=1)
    if reference is not None:
        reference = np.asarray(reference, dtype=np.float64)
        if reference.shape != achieved.shape:
            raise RenderError(str(out), f"reference must have the shape of the achieved angles {achieved.shape}, got {reference.shape}")
        ref_ok = np.any(np.abs(reference) > 1e-6, axis=1) if reference_valid is None else np.asarray(reference_valid, dtype=bool)
        ref_ok &= np.all(np.isfinite(reference), axis=1)
    if act is not None:
        act = np.asarray(act, dtype=np.float64)
    still = out.suffix.lower() == ".png"
    idx = frame_indices(n, rate, fps, still=still)
    shown = hold_valid(achieved, ok)
    shown_ref = hold_valid(reference, ref_ok) if reference is not None else None
    tmp = out.with_name(f".{out.stem}.part{out.suffix}")
    t_start = _time.perf_counter()
    from tqdm import tqdm

    frame_width = 2 * width + 2 if reference is not None else width
    with HandRenderer(width, height, hand=hand, joint_map=joint_map) as r:
        sample = idx[:: max(1, len(idx) // 24)]
        poses = [shown[sample]] + ([shown_ref[sample]] if shown_ref is not None else [])
        r.aim(np.concatenate(poses), azimuth=azimuth, elevation=elevation)
        writer = writer_for(tmp, fps, frame_width, height)
        try:
            for k in tqdm(idx, desc=f"render {out.name}", unit="frame", disable=not progress, file=sys.stderr, dynamic_ncols=True):
                a = r.draw(shown[k], None if act is None or not ok[k] else act[k], tendons=True)
                b = r.draw(shown_ref[k], tendons=False) if shown_ref is not None else None
                err = None
                if shown_ref is not None and ok[k] and ref_ok[k]:
                    err = float(np.degrees(np.mean(np.abs(achieved[k] - reference[k]))))
                writer.add(compose_frame(a, b, t=t0 + k / rate, achieved_ok=bool(ok[k]), reference_ok=bool(ref_ok[k]) if shown_ref is not None else True, title=title, error_deg=err))
            writer.close()
        except BaseException:
            with contextlib.suppress(Exception):
                writer.close()
            tmp.unlink(missing_ok=True)
            raise
        camera = r.camera
    os.replace(tmp, out)
    return RenderInfo(path=out, frames=len(idx), width=frame_width, height=height, fps=fps, seconds=_time.perf_counter() - t_start, camera=camera)


def render_data(data: dict[str, Any], out: str | os.PathLike, *, reference: bool = True, rate: float = MODEL_RATE, **kw) -> RenderInfo:
    """Render a dict as `StoredSession.read` returns it (or `e2t.pictures.plot.session_data`
    makes from a Session and its TendonResult): the achieved pose ``tendon_joint_angles``
    with activations ``tendon_act``, beside the reference ``joint_angles`` at the frames'
    instants."""
    achieved = np.asarray(data["tendon_joint_angles"], dtype=np.float64)
    valid = np.asarray(data["tendon_valid"], dtype=bool)
    ref = ref_ok = None
    if reference:
        time, ttime = np.asarray(data["time"], dtype=np.float64), np.asarray(data["tendon_time"], dtype=np.float64)
        if len(time) == 0:
            raise RenderError(str(out), "nothing to render (no samples in the range)")
        i = np.clip(np.searchsorted(time, ttime - 0.25 / SAMPLE_RATE), 0, len(time) - 1)
        ref = np.asarray(data["joint_angles"], dtype=np.float64)[i]
        ref_ok = np.asarray(data["ik_valid"], dtype=bool)[i]
    time0 = np.asarray(data["time"], dtype=np.float64)
    t0 = float(data.get("offset", 0)) / SAMPLE_RATE + (float(data["tendon_time"][0]) - float(time0[0]) if len(time0) and len(data["tendon_time"]) else 0.0)
    return render_trajectory(out, achieved, reference=ref, act=data.get("tendon_act"), valid=valid, reference_valid=ref_ok, rate=rate, t0=t0, **kw)


# ---------------------------------------------------------------------------
# stores


def render_session(store, name: str, out: str | os.PathLike, *, start: float = 0.0, seconds: float | None = 5.0, **kw) -> RenderInfo:
    """Render a stored session's window [start, start + seconds) (seconds from its first
    sample) to `out`. `store`: an `e2t.store.Store` or its URL; `name`: a session name
    or a part of one that only one session has."""
    from e2t.store.session_window import check_window, resolve_session
    from e2t.store import open_store

    if isinstance(store, (str, os.PathLike)):
        store = open_store(store)
    name = resolve_session(store, name)
    s = store.session(name)
    start, end = check_window(s, start, seconds, RenderError)
    data = s.read(start, end)
    if len(data["tendon_time"]) == 0:
        raise RenderError(f"{store.url}: session {name!r}", f"no model frames in {start:g}..{end:g} s")
    kw.setdefault("hand", (s.params or {}).get("hand", "right"))
    kw.setdefault("title", name if len(name) <= 44 else name[:20] + "\u2026" + name[-23:])
    return render_data(data, out, rate=float(getattr(s.tendon, "rate", MODEL_RATE)), **kw)
