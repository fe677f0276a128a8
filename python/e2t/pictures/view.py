"""A stored session as one synchronized recording for the Rerun viewer (`e2t view`).

Everything is logged on one timeline, ``time``: seconds from the session's first sample
(a duration), so the sEMG at 2 kHz and the tendon outputs at the model rate line up.
The entities (`ENTITIES` lists them with their rate and unit):

- ``emg``: the 16 sEMG channels as recorded (or, with ``envelope=True``, their RMS over
  50 ms at the model rate);
- ``joint_angles/reference`` (2 kHz) and ``joint_angles/achieved`` (model rate): the
  recorded pose and the pose the controls reach, the 20 emg2pose angles in radians;
- ``tendon/ctrl`` and ``tendon/act``: the 39 controls and activations;
- ``tendon/tracking_error`` (degrees: the worst joint's) and ``tendon/status`` (the QP
  status codes of `e2t.tendon.params.QP_STATUS`);
- ``valid/ik`` and ``valid/tendon``: 1 where the recording's pose is valid (no IK
  failure) and where the controls are, 0 elsewhere, logged at each change (a square wave);
- ``hand/<body>``: each MyoHand body's pose at every model frame (a Transform3D in the
  world frame) from the achieved pose through MuJoCo's forward kinematics, with the
  bones' meshes logged once under ``hand/<body>/<geom>``.

Long sessions go out in batches of columns (`rr.send_columns`), with a progress bar.
Reading back: Rerun's catalog API over a local server (tests/test_view.py does).
Needs the ``view`` extra (``pip install 'e2t[view]'``).
"""

from __future__ import annotations

import os
import time as _time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from e2t.errors import E2TError, PlotError

ENTITIES = {
    "emg": ("2 kHz (envelope: the model rate)", "as recorded"),
    "joint_angles/reference": ("2 kHz", "rad"),
    "joint_angles/achieved": ("model rate", "rad"),
    "tendon/ctrl": ("model rate", "0..1"),
    "tendon/act": ("model rate", "0..1"),
    "tendon/tracking_error": ("model rate", "deg"),
    "tendon/status": ("model rate", "QP_STATUS code"),
    "valid/ik": ("at each change", "0 / 1"),
    "valid/tendon": ("at each change", "0 / 1"),
    "hand/<body>": ("model rate", "m, quaternion xyzw"),
}
"""Entity path -> (rate, unit) of what `view_session` logs."""

BATCH_SECONDS = 10.0  # of session time per send_columns call
ENVELOPE_SECONDS = 0.05
BONE = [0.9, 0.88, 0.82]  # the meshes' colour
SEND_EVERY_S = 0.1  # the live view sends what is queued at most this often


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise E2TError("e2t view needs Rerun: pip install 'e2t[view]'") from None
    return rr


@dataclass
class ViewInfo:
    """What was logged: where to, how much, and how long it took."""

    out: str | None
    session: str
    start: float
    end: float
    samples: int
    frames: int
    bodies: int
    seconds: float


def envelope(emg: np.ndarray, factor: int, window: int) -> np.ndarray:
    """(T, C) sEMG -> (ceil(T / factor), C) its RMS over `window` samples centred on every
    `factor`-th sample (shorter at the ends)."""
    x = np.asarray(emg, dtype=np.float64) ** 2
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    centre = np.arange(0, len(x), factor)
    lo = np.clip(centre - window // 2, 0, len(x))
    hi = np.clip(centre + (window - window // 2), 0, len(x))
    return np.sqrt((c[hi] - c[lo]) / np.maximum(hi - lo, 1)[:, None])


def changes(t: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The times and 0/1 values of a square wave that is `valid` along `t`: the first
    value, then at each change the old value at the last sample before it and the new one
    at the change (so a line plot draws the steps)."""
    v = np.asarray(valid, dtype=bool)
    if len(v) == 0:
        return np.zeros(0), np.zeros(0)
    k = np.flatnonzero(v[1:] != v[:-1]) + 1
    times = [t[:1]]
    values = [v[:1].astype(np.float64)]
    for i in k:
        times.append(t[[i - 1, i]])
        values.append(np.array([float(v[i - 1]), float(v[i])]))
    times.append(t[-1:])
    values.append(v[-1:].astype(np.float64))
    return np.concatenate(times), np.concatenate(values)


class HandPoses:
    """MyoHand's bones for the viewer: the bodies of the forearm and hand, their bone
    meshes (in each body's frame), and their world poses at given joint angles."""

    def __init__(self, hand: str = "right", joint_map=None):
        import mujoco

        from e2t.hand.myohand import JointMap, body_id, load_model, subtree

        self.mj = mujoco
        self.model = m = load_model(hand)
        self.joint_map = joint_map or JointMap.default()
        self.data = mujoco.MjData(m)
        inside = subtree(m, body_id(m, "ulna"))
        self.geoms = [g for g in range(m.ngeom) if inside[m.geom_bodyid[g]] and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and m.geom_group[g] == 0]
        self.bodies = sorted({int(m.geom_bodyid[g]) for g in self.geoms})

    def body_name(self, b: int) -> str:
        return self.mj.mj_id2name(self.model, self.mj.mjtObj.mjOBJ_BODY, b) or f"body{b}"

    def geom_name(self, g: int) -> str:
        return self.mj.mj_id2name(self.model, self.mj.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"

    def mesh(self, g: int) -> tuple[np.ndarray, np.ndarray]:
        """The vertices (in its body's frame) and triangles of bone geom `g`."""
        m = self.model
        k = int(m.geom_dataid[g])
        v0, nv = int(m.mesh_vertadr[k]), int(m.mesh_vertnum[k])
        f0, nf = int(m.mesh_faceadr[k]), int(m.mesh_facenum[k])
        v = np.asarray(m.mesh_vert[v0 : v0 + nv], dtype=np.float64)
        rot = np.zeros(9)
        self.mj.mju_quat2Mat(rot, m.geom_quat[g])
        v = v @ rot.reshape(3, 3).T + m.geom_pos[g]
        return v.astype(np.float32), np.asarray(m.mesh_face[f0 : f0 + nf], dtype=np.uint32)

    def log_bones(self, rec, rr) -> None:
        """Each bone's mesh, once (static), under ``hand/<body>/<geom>``."""
        for g in self.geoms:
            v, f = self.mesh(g)
            rec.log(f"hand/{self.body_name(int(self.model.geom_bodyid[g]))}/{self.geom_name(g)}", rr.Mesh3D(vertex_positions=v, triangle_indices=f, albedo_factor=BONE), static=True)

    def send_poses(self, rec, rr, times: np.ndarray, angles: np.ndarray) -> None:
        """Each body's world pose at (n, 20) `angles`, at `times` (seconds on the
        ``time`` timeline), under ``hand/<body>``."""
        pos, quat = self.poses(angles)
        index = [rr.TimeColumn("time", duration=np.asarray(times, dtype=np.float64))]
        for i, body in enumerate(self.bodies):
            rec.send_columns(f"hand/{self.body_name(body)}", indexes=index, columns=rr.Transform3D.columns(translation=pos[:, i], quaternion=quat[:, i]))

    def poses(self, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 20) emg2pose angles -> world positions (n, bodies, 3) and quaternions
        (n, bodies, 4, Rerun's xyzw) of `bodies` (a non-finite row: the rest pose)."""
        m, d = self.model, self.data
        q = self.joint_map.qpos(m, np.asarray(angles, dtype=np.float64).reshape(-1, 20))
        pos = np.empty((len(q), len(self.bodies), 3))
        quat = np.empty((len(q), len(self.bodies), 4))
        for i, qi in enumerate(q):
            d.qpos[:] = qi
            self.mj.mj_kinematics(m, d)
            pos[i] = d.xpos[self.bodies]
            quat[i] = d.xquat[self.bodies][:, [1, 2, 3, 0]]
        return pos, quat


def blueprint(hand: bool = True, points: np.ndarray | None = None):
    """The viewer's layout: MyoHand in 3D on the left (with `hand`; the camera aimed at
    `points`, (n, 3) world positions of its bodies, when given); on the right the time
    series, legends hidden where a view has many channels."""
    import rerun.blueprint as rrb

    quiet = rrb.PlotLegend(visible=False)
    series = rrb.Grid(
        rrb.TimeSeriesView(origin="emg", name="sEMG", plot_legend=quiet),
        rrb.TimeSeriesView(origin="joint_angles/reference", name="joint angles, recorded (rad)", plot_legend=quiet),
        rrb.TimeSeriesView(origin="joint_angles/achieved", name="joint angles, achieved (rad)", plot_legend=quiet),
        rrb.TimeSeriesView(origin="tendon/ctrl", name="controls", plot_legend=quiet),
        rrb.TimeSeriesView(origin="tendon/act", name="activations", plot_legend=quiet),
        rrb.TimeSeriesView(origin="/", contents=["tendon/tracking_error", "tendon/status", "valid/**"], name="tracking error (deg), QP status, valid"),
    )
    if not hand:
        return rrb.Blueprint(series, collapse_panels=True)
    eye = None
    if points is not None and len(points):
        centre = (points.min(axis=0) + points.max(axis=0)) / 2
        size = float(np.max(points.max(axis=0) - points.min(axis=0))) or 0.2
        eye = rrb.EyeControls3D(position=centre + size * np.array([0.55, -0.6, 0.45]), look_target=centre, eye_up=[0.0, 0.0, 1.0])
    view3d = rrb.Spatial3DView(origin="hand", name="MyoHand (achieved)", eye_controls=eye) if eye is not None else rrb.Spatial3DView(origin="hand", name="MyoHand (achieved)")
    return rrb.Blueprint(rrb.Horizontal(view3d, series, column_shares=[2, 3]), collapse_panels=True)


def view_session(
    store, name: str, out: str | os.PathLike | None = None, *, start: float = 0.0, end: float | None = None,
    envelope_emg: bool = False, hand: bool = True, serve: bool = False, web: bool = False, progress: bool = True,
) -> ViewInfo:
    """Log a stored session's window [start, end) (seconds from its first sample) for
    Rerun: to the ``.rrd`` file `out`, or, with `serve` (or `web`, which also opens a
    browser), to a gRPC server and Rerun's web viewer on this machine until interrupted.
    `store`: an `e2t.store.Store` or its URL; `name`: a session name, or a part of one
    that only one session has. The entities are `ENTITIES`."""
    from tqdm import tqdm

    from e2t.store import open_store
    from e2t.store.session_window import check_window, resolve_session

    rr = _rerun()
    if out is None and not (serve or web):
        raise PlotError("e2t view", "say where the recording goes: -o FILE.rrd, --serve or --web")
    if out is not None:
        out = Path(out)
        if out.suffix != ".rrd":
            raise PlotError(str(out), "a Rerun recording is a .rrd file")
        if not out.parent.is_dir():
            raise PlotError(str(out), "its folder does not exist")
    t_begin = _time.perf_counter()
    if isinstance(store, (str, os.PathLike)):
        store = open_store(store)
    name = resolve_session(store, name)
    s = store.session(name)
    if end is not None and not end > start:
        raise PlotError(f"{store.url}: session {name!r}", f"--end {end:g} must be after --start {start:g}")
    start, stop = check_window(s, start, None if end is None else end - start, PlotError)
    data = s.read(start, stop)
    t0 = float(s.time(0, 1)[0])
    rate = float(s.tendon.rate)
    factor = int(s.tendon.factor)
    k0 = int(data["tendon_offset"])
    k1 = k0 + len(data["tendon_time"])
    err = np.asarray(s.tendon.tracking_error[k0:k1]) if s.tendon.tracking_error is not None else None

    poses = HandPoses((s.params or {}).get("hand", "right")) if hand else None
    points = poses.poses(data["tendon_joint_angles"][:1])[0][0] if poses is not None and len(data["tendon_joint_angles"]) else None
    rec = rr.RecordingStream("e2t", recording_id=f"{store.url}#{name}")
    if out is not None:
        tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
        rec.save(str(tmp), default_blueprint=blueprint(hand, points))
    else:
        server = rec.serve_grpc(default_blueprint=blueprint(hand, points))
        rr.serve_web_viewer(connect_to=server, open_browser=web)
    try:
        ts = np.asarray(data["time"], dtype=np.float64) - t0
        tf = np.asarray(data["tendon_time"], dtype=np.float64) - t0
        if poses is not None:
            poses.log_bones(rec, rr)
        rec.log("emg", rr.SeriesLines(names=[f"emg{c}" for c in range(data["emg"].shape[1])]), static=True)
        rec.log("joint_angles/reference", rr.SeriesLines(names=list(_joint_names())), static=True)
        rec.log("joint_angles/achieved", rr.SeriesLines(names=list(_joint_names())), static=True)

        def send(path: str, t: np.ndarray, values: np.ndarray) -> None:
            if len(t):
                rec.send_columns(path, indexes=[rr.TimeColumn("time", duration=t)], columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)))

        emg = envelope(data["emg"], factor, round(ENVELOPE_SECONDS * 2000)) if envelope_emg else data["emg"]
        emg_t = ts[::factor] if envelope_emg else ts
        step_s = max(1, int(BATCH_SECONDS * 2000))
        step_f = max(1, int(BATCH_SECONDS * rate))
        n_batches = max(1, -(-len(ts) // step_s))
        with tqdm(total=n_batches, desc=f"e2t view {name[:24]}", unit="batch", disable=not progress) as bar:
            for b in range(n_batches):
                i0, i1 = b * step_s, min(len(ts), (b + 1) * step_s)
                j0, j1 = b * step_f, min(len(tf), (b + 1) * step_f) if b < n_batches - 1 else len(tf)
                e0, e1 = (j0, j1) if envelope_emg else (i0, i1)
                send("emg", emg_t[e0:e1], emg[e0:e1])
                send("joint_angles/reference", ts[i0:i1], data["joint_angles"][i0:i1])
                send("joint_angles/achieved", tf[j0:j1], data["tendon_joint_angles"][j0:j1])
                send("tendon/ctrl", tf[j0:j1], data["tendon_ctrl"][j0:j1])
                send("tendon/act", tf[j0:j1], data["tendon_act"][j0:j1])
                send("tendon/status", tf[j0:j1], data["tendon_status"][j0:j1, None])
                if err is not None:
                    send("tendon/tracking_error", tf[j0:j1], err[j0:j1, None])
                if poses is not None and j1 > j0:
                    poses.send_poses(rec, rr, tf[j0:j1], data["tendon_joint_angles"][j0:j1])
                bar.update(1)
        for path, t, v in (("valid/ik", ts, data["ik_valid"]), ("valid/tendon", tf, data["tendon_valid"])):
            ct, cv = changes(t, v)
            send(path, ct, cv[:, None])
    except BaseException:
        if out is not None:
            rec.disconnect()
            Path(tmp).unlink(missing_ok=True)
        raise
    rec.flush()
    if out is not None:
        rec.disconnect()
        os.replace(tmp, out)
    info = ViewInfo(
        out=None if out is None else str(out), session=name, start=start, end=stop, samples=len(ts), frames=len(tf),
        bodies=0 if poses is None else len(poses.bodies), seconds=_time.perf_counter() - t_begin,
    )
    if out is None:
        _serve_forever()
    return info


class LiveView:
    """A live stream as a Rerun recording (`e2t stream --view FILE.rrd`): each chunk of
    sEMG pushed and the outputs it completed, on the ``time`` timeline (seconds from the
    first sample pushed, at 2 kHz), under ``stream/emg`` and ``stream/ctrl`` (39
    controls) or ``stream/joint_angles`` (a pose); `add_hand` adds MyoHand's bones at
    a pose (the simulated one of ``--simulate``) under ``hand/<body>``.

    The decoder's thread only queues each chunk (`push`); a thread of its own sends
    what is queued every `SEND_EVERY_S`, so logging costs the decoder a queue put per
    hop and the view lags the stream by at most about that. `close` sends what is
    left and renames the recording into place."""

    def __init__(self, out: str | os.PathLike, *, outputs: int, sample_hz: float = 2000.0):
        import queue
        import threading

        rr = self.rr = _rerun()
        self.out = Path(out)
        if self.out.suffix != ".rrd":
            raise PlotError(str(self.out), "a Rerun recording is a .rrd file")
        if not self.out.parent.is_dir():
            raise PlotError(str(self.out), "its folder does not exist")
        self.tmp = self.out.with_name(f".{self.out.name}.tmp-{os.getpid()}")
        self.rec = rr.RecordingStream("e2t-stream")
        self.rec.save(str(self.tmp))
        self.output = "stream/ctrl" if outputs == 39 else "stream/joint_angles"
        self.rate = float(sample_hz)
        self.pushed = 0
        self.chunks = 0
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="e2t-view", daemon=True)
        self._thread.start()

    def push(self, x: np.ndarray, out) -> None:
        """Queue one chunk of sEMG (n, channels) and the decoder's `Output` for it."""
        self._q.put((self.pushed, x, out))
        self.pushed += len(x)

    def _run(self) -> None:
        """Send the queued chunks, all that are waiting at once, every `SEND_EVERY_S` at
        most: few large sends leave the decoder's thread the interpreter."""
        import queue

        rr = self.rr
        done = False
        while not done:
            items = [self._q.get()]
            while True:
                try:
                    items.append(self._q.get_nowait())
                except queue.Empty:
                    break
            if items[-1] is None:
                items.pop()
                done = True
            if not items:
                continue
            try:
                t = np.concatenate([first + np.arange(len(x)) for first, x, _ in items]) / self.rate
                x = np.concatenate([np.asarray(x, dtype=np.float64) for _, x, _ in items])
                self.rec.send_columns("stream/emg", indexes=[rr.TimeColumn("time", duration=t)], columns=rr.Scalars.columns(scalars=x))
                outs = [o for _, _, o in items if len(o)]
                if outs:
                    self.rec.send_columns(
                        self.output, indexes=[rr.TimeColumn("time", duration=np.concatenate([o.index for o in outs]) / self.rate)],
                        columns=rr.Scalars.columns(scalars=np.concatenate([np.asarray(o.values, dtype=np.float64) for o in outs])),
                    )
                self.chunks += len(items)
            except BaseException as e:  # reported by close(); the stream goes on
                self._error = e
                return
            if not done:
                _time.sleep(SEND_EVERY_S)

    def add_hand(self, times: np.ndarray, angles: np.ndarray, hand: str = "right") -> None:
        """MyoHand's bones at (n, 20) emg2pose `angles`, at `times` (seconds on the
        stream's timeline), with their meshes."""
        poses = HandPoses(hand)
        poses.log_bones(self.rec, self.rr)
        poses.send_poses(self.rec, self.rr, times, angles)

    def close(self) -> Path:
        """Send what is queued, close the recording and rename it into place."""
        self._q.put(None)
        self._thread.join()
        self.rec.flush()
        self.rec.disconnect()
        if self._error is not None:
            self.tmp.unlink(missing_ok=True)
            raise PlotError(str(self.out), f"the live view failed: {type(self._error).__name__}: {self._error}")
        os.replace(self.tmp, self.out)
        return self.out


def _joint_names() -> tuple[str, ...]:
    from e2t.hand.myohand import JOINT_NAMES  # as plot and render name them

    return JOINT_NAMES


def _serve_forever() -> None:  # pragma: no cover (interactive)
    print("e2t view: serving the recording; the web viewer's address is above; Ctrl-C to stop", flush=True)
    try:
        while True:
            _time.sleep(3600)
    except KeyboardInterrupt:
        pass
