"""Calibrating the emg2pose -> MyoHand joint map from the two hand models' geometry.

Both hands are put through poses and compared where their bones point, each in its own
palm frame: UmeTrack's (emg2pose's hand model, `e2t.hand.umetrack`, e2t's own forward
kinematics) and MyoHand's (MuJoCo, `MyoHandKinematics`). The map
``q_myohand = A q_emg2pose + b`` is fitted so that the bone directions agree:

- Poses are drawn uniformly within MyoHand's joint ranges (what the tendon loop can
  use: it clips to them); the fit uses those whose emg2pose angles (through the map)
  also lie within UmeTrack's joint limits, so both models are within their ranges.
- The palm frames are registered first (the wrist and the four MCP centres, rigid in
  both palms; UmeTrack's generic hand is a left hand and is mirrored, as UmeTrack itself
  does for the other hand), then that rotation is refined together with the map (about
  the palm's long axis by default: a twist no offset can imitate).
- A is block structured: a full 4 x 4 block per digit (``structure="digit"``, the
  default: a joint's MyoHand value may mix its digit's four angles, which takes up part
  of the two models' different axes and composition orders), or the diagonal (a scale
  and sign per joint) plus the thumb's CMC 2 x 2 block (``"thumb-cmc"``), or only the
  diagonal (``"diagonal"``). b is an offset per joint. Each digit is first fitted
  (diagonal + CMC block) from every sign pattern and both CMC pairings, and the best
  kept; then refitted in full with a robust loss; then the palm rotation and all digits
  together. The evidence per joint: the error with its sign reversed (and the CMC
  names swapped), everything else refitted.
- Reported per digit: the bone-direction error (deg, median / 90th percentile / max
  over poses and the digit's three bones) of the identity map (palms registered by
  their points alone), of the fit, and the
  per-pose floor (for each pose, the MyoHand pose within its ranges closest to the
  UmeTrack one: what no map, however complex, can beat, since the two models' bones
  and joint axes differ).

The result is a joint map (`e2t.hand.myohand.JointMap`) whose ``calibration`` records how it
was obtained; `e2t calibrate-joints --emg2pose PATH -o FILE` writes it.
"""

from __future__ import annotations

import copy
import datetime as _dt
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from e2t.errors import E2TError
from e2t.hand.myohand import JOINT_NAMES, JointMap, load_model, model_versions
from e2t.hand.umetrack import DIGITS, HAND_MODEL_RELPATH, HandModel, load_hand_model, segment_directions

TIP_SITES: tuple[str, ...] = ("THtip", "IFtip", "MFtip", "RFtip", "LFtip")
PALM_BODY = "capitate"  # the metacarpals 2-5 are welded to it
WRIST_BODY = "lunate"  # carries the wrist's deviation and flexion joints
STRUCTURES: tuple[str, ...] = ("diagonal", "thumb-cmc", "digit")
LOSS, F_SCALE = "soft_l1", 0.05
"""The refits' robust loss on the bone-direction chords (0.05: about 3 degrees)."""
DEFAULT_STRUCTURE = "digit"

Points = Callable[[np.ndarray], np.ndarray]
"""(N, 20) joint values -> (N, 5, 4, 3) chain points per digit in the palm frame."""


# ---------------------------------------------------------------------------
# MyoHand's bones, from MuJoCo


class MyoHandKinematics:
    """MyoHand's digit chains in its palm frame (the capitate's body frame), from
    MuJoCo's own kinematics (`mj_kinematics`), the wrist held at zero.

    Per digit the points are the origins of the bodies its joints move (MyoHand's joints
    sit at their bodies' origins) and its fingertip site: thumb ``[firstmc,
    proximal_thumb, distal_thumb, THtip]``, fingers ``[proxph, midph, distph, tip]``."""

    def __init__(self, joint_map: JointMap | None = None):
        import mujoco

        self.mj = mujoco
        self.jm = joint_map or JointMap.default()
        self.model = copy.copy(load_model("right"))
        m = self.model
        self.data = mujoco.MjData(m)
        jid = self.jm.joint_ids(m)
        self.qidx = m.jnt_qposadr[jid]
        self.ranges = m.jnt_range[jid].copy()
        body = m.jnt_bodyid[jid]
        self.bodies = []
        for d in range(5):
            b = body[4 * d : 4 * d + 4]
            if b[0] != b[1] or len({int(b[1]), int(b[2]), int(b[3])}) != 3:
                raise ValueError(f"MyoHand digit {DIGITS[d]}: expected joints 1-2 on one body and 3, 4 on the next two, got bodies {b.tolist()}")
            self.bodies.append([int(b[0]), int(b[2]), int(b[3])])
        self.bodies = np.array(self.bodies)
        name = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
        self.tips = np.array([name(mujoco.mjtObj.mjOBJ_SITE, f"{s}_r") for s in TIP_SITES])
        self.palm = name(mujoco.mjtObj.mjOBJ_BODY, f"{PALM_BODY}_r")
        self.wrist = name(mujoco.mjtObj.mjOBJ_BODY, f"{WRIST_BODY}_r")
        if min(self.tips.min(), self.palm, self.wrist) < 0:
            raise ValueError("MyoHand: fingertip sites, palm or wrist body not found")

    def _pose(self, q: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        d = self.data
        d.qpos[:] = 0.0
        if q is not None:
            d.qpos[self.qidx] = q
        self.mj.mj_kinematics(self.model, d)
        return d.xpos[self.palm].copy(), d.xmat[self.palm].reshape(3, 3).copy()

    def points(self, q: np.ndarray) -> np.ndarray:
        """(N, 20) MyoHand joint values (mapped order) -> (N, 5, 4, 3), palm frame."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, 20)
        out = np.empty((len(q), 5, 4, 3))
        d = self.data
        for i in range(len(q)):
            o, r = self._pose(q[i])
            pts = np.concatenate([d.xpos[self.bodies], d.site_xpos[self.tips][:, None]], axis=1)
            out[i] = (pts - o) @ r
        return out

    def palm_points(self) -> np.ndarray:
        """(5, 3): the wrist and the index..pinky MCP centres in the palm frame."""
        o, r = self._pose(None)
        pts = np.vstack([self.data.xpos[self.wrist], self.data.xpos[self.bodies[1:, 0]]])
        return (pts - o) @ r


# ---------------------------------------------------------------------------
# the map's parametrisation


def structure_mask(structure: str) -> np.ndarray:
    """(20, 20) boolean: which entries of A are free."""
    if structure not in STRUCTURES:
        raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")
    mask = np.eye(20, dtype=bool)
    if structure == "thumb-cmc":
        mask[:2, :2] = True
    elif structure == "digit":
        for d in range(5):
            mask[4 * d : 4 * d + 4, 4 * d : 4 * d + 4] = True
    return mask


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi): an offset of 2 pi is the same rotation."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _digit_joints(d: int) -> np.ndarray:
    return np.arange(4 * d, 4 * d + 4)


def _angle_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle between unit vectors (..., 3), robust at 0 and 180 degrees."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1)))


def _summary(err: np.ndarray) -> dict:
    """err (N, 3 bones) in degrees -> median / p90 / max over poses and bones, and per bone."""
    return {
        "median": round(float(np.median(err)), 3),
        "p90": round(float(np.percentile(err, 90)), 3),
        "max": round(float(err.max()), 3),
        "bone_median": [round(float(x), 3) for x in np.median(err, axis=0)],
    }


@dataclass
class Calibration:
    """The fit's result: the inverse map ``q_e = C q_m + d`` (what is optimised, since
    poses are drawn in MyoHand's space), the palm rotation (source palm -> target palm),
    the error tables and the per-joint evidence."""

    C: np.ndarray
    d: np.ndarray
    rotation: np.ndarray
    structure: str
    errors: dict = field(default_factory=dict)
    evidence: dict = field(default_factory=dict)
    sampling: dict = field(default_factory=dict)
    out_of_range: dict = field(default_factory=dict)

    @property
    def A(self) -> np.ndarray:
        return np.linalg.inv(self.C)

    @property
    def b(self) -> np.ndarray:
        return -np.linalg.solve(self.C, self.d)

    def table(self) -> str:
        rows = [f"{'bone-direction error (deg)':<28}" + "".join(f"{d:>16}" for d in DIGITS)]
        rows.append(f"{'median / max':<28}" + "".join(f"{'':>16}" for _ in DIGITS))
        for key, label in (("identity", "identity map"), ("fit", f"fitted map ({self.structure})"), ("floor", "per-pose floor")):
            if key in self.errors:
                e = self.errors[key]
                rows.append(f"{label:<28}" + "".join(f"{e[d]['median']:>8.2f} / {e[d]['max']:<5.1f}" for d in DIGITS))
        return "\n".join(rows)


class _Problem:
    """Source (UmeTrack) and target (MyoHand) kinematics and the pose samples."""

    def __init__(self, source: HandModel, target: Points, ranges: np.ndarray, target_palm: np.ndarray, limits: np.ndarray):
        self.source = source
        self.target = target
        self.ranges = np.asarray(ranges, dtype=np.float64)
        self.limits = np.asarray(limits, dtype=np.float64)
        self.target_palm = target_palm

    def source_dirs(self, qe: np.ndarray, rot: np.ndarray, digits=(0, 1, 2, 3, 4)) -> np.ndarray:
        return self.source.bone_directions(qe, digits) @ rot.T


def _palm_rotation(source_palm: np.ndarray, target_palm: np.ndarray) -> np.ndarray:
    """Rotation taking the source's palm points onto the target's (centred, scaled)."""
    from scipy.spatial.transform import Rotation

    a = source_palm - source_palm.mean(0)
    b = target_palm - target_palm.mean(0)
    rot, _ = Rotation.align_vectors(b / np.linalg.norm(b), a / np.linalg.norm(a))
    return rot.as_matrix()


def _digit_params(C: np.ndarray, d: np.ndarray, mask: np.ndarray, dig: int) -> np.ndarray:
    J = _digit_joints(dig)
    m = mask[np.ix_(J, J)]
    return np.concatenate([C[np.ix_(J, J)][m], d[J]])


def _set_digit(C: np.ndarray, d: np.ndarray, mask: np.ndarray, dig: int, x: np.ndarray) -> None:
    J = _digit_joints(dig)
    m = mask[np.ix_(J, J)]
    block = C[np.ix_(J, J)].copy()
    block[m] = x[: m.sum()]
    C[np.ix_(J, J)] = block
    d[J] = _wrap(x[m.sum() :])


def _starts(mask: np.ndarray, dig: int) -> list[np.ndarray]:
    """Initial 4x4 blocks: every sign pattern of the diagonal and, where the mask frees
    the first two joints' cross terms (the thumb's CMC pair), also their swapped pairing."""
    J = _digit_joints(dig)
    m = mask[np.ix_(J, J)]
    perms = [np.eye(4)]
    if m[0, 1] and m[1, 0]:
        perms.append(np.eye(4)[[1, 0, 2, 3]])
    out = []
    for p in perms:
        for signs in itertools.product((1.0, -1.0), repeat=4):
            out.append(np.diag(signs) @ p)
    return out


def _fit_digit(prob: _Problem, qm: np.ndarray, target_dirs: np.ndarray, rot: np.ndarray, mask: np.ndarray, dig: int, C: np.ndarray, d: np.ndarray, robust: bool = False) -> float:
    """Least squares of one digit's block and offsets from C, d (in place); returns the
    final cost (mean squared chord per bone)."""
    from scipy.optimize import least_squares

    def resid(x):
        Ct, dt = C.copy(), d.copy()
        _set_digit(Ct, dt, mask, dig, x)
        qe = qm @ Ct.T + dt
        return (prob.source_dirs(qe, rot, (dig,))[:, 0] - target_dirs[:, dig]).ravel()

    x0 = _digit_params(C, d, mask, dig)
    if robust:  # the robust loss aims at the median error rather than the mean square
        r = least_squares(resid, x0, method="trf", tr_solver="lsmr", loss=LOSS, f_scale=F_SCALE, x_scale=1.0)
    else:
        r = least_squares(resid, x0, method="lm", x_scale=1.0)
    _set_digit(C, d, mask, dig, r.x)
    return float(np.mean(r.fun**2) * 3)


def fit(
    source: HandModel,
    target: Points,
    ranges: np.ndarray,
    target_palm: np.ndarray,
    *,
    structure: str = DEFAULT_STRUCTURE,
    n_fit: int = 1500,
    n_eval: int = 500,
    n_start: int = 150,
    seed: int = 0,
    refine_rotation: str = "twist",
    progress: bool = False,
) -> Calibration:
    """Fit the map taking `source`'s angles (a right hand: mirror a left one first) to
    `target`'s joint values, from bone directions. `ranges` (20, 2) are the target's
    joint ranges; `target_palm` (5, 3) its wrist and MCP centres (`palm_points`)."""
    from tqdm.auto import tqdm

    mask = structure_mask(structure)
    mask0 = mask & structure_mask("thumb-cmc")  # the multi-start's blocks: signs and the CMC pairing
    ranges = np.asarray(ranges, dtype=np.float64)
    prob = _Problem(source, target, ranges, target_palm, source.limits)
    rng = np.random.default_rng(seed)
    lo, hi = ranges[:, 0], ranges[:, 1]
    q_fit = lo + (hi - lo) * rng.random((n_fit, 20))
    q_eval = lo + (hi - lo) * rng.random((n_eval, 20))
    steps = tqdm(total=5 + 1 + 3, desc="calibrate", disable=not progress, leave=False)
    t_fit = segment_directions(target(q_fit))
    steps.update(1)
    t_eval = segment_directions(target(q_eval))
    steps.update(1)
    rot0 = rot = _palm_rotation(source.palm_points(), target_palm)
    C, d = np.eye(20), np.zeros(20)
    evidence: dict = {}
    sub = slice(0, min(n_start, n_fit))
    for dig in range(5):
        J = _digit_joints(dig)
        best = None
        for start in _starts(mask0, dig):
            Ct, dt = C.copy(), d.copy()
            Ct[np.ix_(J, J)] = start
            dt[J] = 0.0
            Ct[np.ix_(J, J)] = np.where(mask0[np.ix_(J, J)], Ct[np.ix_(J, J)], 0.0)
            cost = _fit_digit(prob, q_fit[sub], t_fit[sub], rot, mask0, dig, Ct, dt)
            if best is None or cost < best[0]:
                best = (cost, Ct, dt)
        C, d = best[1], best[2]
        evidence.update(_evidence(prob, q_fit[sub], t_fit[sub], rot, mask0, dig, C, d))
        steps.update(1)
    # refit each digit on the poses inside both models' ranges (twice: the set depends on the map)
    for _ in range(2):
        for dig in range(5):
            J = _digit_joints(dig)
            qe = q_fit @ C.T + d
            inside = np.all((qe[:, J] >= prob.limits[J, 0]) & (qe[:, J] <= prob.limits[J, 1]), axis=1)
            if inside.sum() < 50:  # too few: use them all
                inside[:] = True
            _fit_digit(prob, q_fit[inside], t_fit[inside], rot, mask, dig, C, d, robust=True)
    steps.update(1)
    if refine_rotation != "none":
        qe = q_fit @ C.T + d
        inside = np.stack([np.all((qe[:, J] >= prob.limits[J, 0]) & (qe[:, J] <= prob.limits[J, 1]), axis=1) for J in map(_digit_joints, range(5))], axis=1)
        rot = _refine_rotation(prob, q_fit, t_fit, inside, rot, mask, C, d, _rotation_axes(refine_rotation, target_palm))
    steps.update(1)
    qe_eval = q_eval @ C.T + d
    errors = {
        "identity": _digit_errors(prob.source_dirs(q_eval, rot0), t_eval),  # the palm registration alone
        "fit": _digit_errors(prob.source_dirs(qe_eval, rot), t_eval),
    }
    steps.update(1)
    errors["floor"] = _floor(prob, q_eval, prob.source_dirs(qe_eval, rot))
    steps.update(1)
    steps.close()
    inside = np.mean((qe_eval >= prob.limits[:, 0]) & (qe_eval <= prob.limits[:, 1]), axis=0)
    sampling = {
        "poses": "uniform within MyoHand's joint ranges (wrist at 0), numpy default_rng",
        "seed": seed,
        "n_fit": n_fit,
        "n_eval": n_eval,
        "n_start": min(n_start, n_fit),
        "fit_poses": "those of the n_fit whose mapped emg2pose angles lie within UmeTrack's joint limits, per digit",
        "palm": "wrist and MCP 2-5 centres registered (UmeTrack mirrored to a right hand)" + {"none": "", "twist": ", then the rotation about the palm's long axis refined with the map", "full": ", then the rotation refined with the map"}[refine_rotation],
        "refine_rotation": refine_rotation,
    }
    return Calibration(
        C=C, d=d, rotation=rot, structure=structure, errors=errors, evidence=evidence, sampling=sampling,
        out_of_range={"share_of_myohand_poses_outside_umetrack_limits": {JOINT_NAMES[j]: round(1 - float(inside[j]), 3) for j in range(20)}},
    )  # fmt: skip


def _evidence(prob: _Problem, qm, tdirs, rot, mask, dig, C, d) -> dict:
    """Per joint of the digit: the median bone error (deg) of the fit, and of the best fit
    with that joint's coefficient reversed (its magnitude kept, the rest refitted); for
    the thumb's CMC pair also the best fit with the two names swapped."""
    J = _digit_joints(dig)

    def median(Ct, dt):
        return round(float(np.median(_angle_deg(prob.source_dirs(qm @ Ct.T + dt, rot, (dig,))[:, 0], tdirs[:, dig]))), 2)

    out = {}
    for j in J:
        Ct, dt = C.copy(), d.copy()
        Ct[j, j] = -Ct[j, j]
        m = mask.copy()
        m[j, j] = False
        _fit_digit(prob, qm, tdirs, rot, m, dig, Ct, dt)
        out[JOINT_NAMES[j]] = {"fit_sign": "+" if C[j, j] > 0 else "-", "median_deg": median(C, d), "median_deg_sign_reversed": median(Ct, dt)}
    if dig == 0 and mask[0, 1] and mask[1, 0]:
        m = mask.copy()
        m[0, 0] = m[1, 1] = False
        best = None
        for s0, s1 in itertools.product((1.0, -1.0), repeat=2):
            Ct, dt = C.copy(), d.copy()
            Ct[:2, :2] = [[0.0, s0], [s1, 0.0]]
            _fit_digit(prob, qm, tdirs, rot, m, dig, Ct, dt)
            med = median(Ct, dt)
            best = med if best is None else min(best, med)
        out["THUMB_CMC_pairing"] = {"by_name_median_deg": median(C, d), "swapped_median_deg": best}
    return out


ROTATIONS: tuple[str, ...] = ("none", "twist", "full")


def _rotation_axes(kind: str, target_palm: np.ndarray) -> np.ndarray:
    """How the palm rotation is refined: ``twist`` about the palm's long axis (wrist to
    middle MCP) only, ``full`` about any axis."""
    if kind == "full":
        return np.eye(3)
    if kind == "twist":
        a = target_palm[2] - target_palm[0]
        return (a / np.linalg.norm(a))[None]
    raise ValueError(f"refine_rotation must be one of {ROTATIONS}, got {kind!r}")


def _digit_errors(src_dirs: np.ndarray, tgt_dirs: np.ndarray) -> dict:
    err = _angle_deg(src_dirs, tgt_dirs)  # (N, 5, 3)
    return {DIGITS[d]: _summary(err[:, d]) for d in range(5)}


def _refine_rotation(prob: _Problem, qm, tdirs, inside, rot, mask, C, d, axes: np.ndarray) -> np.ndarray:
    """The palm rotation (about the unit `axes` (k, 3), target frame) and every digit's
    block and offsets together (each digit's bones counted on the poses `inside` (N, 5)
    both models' ranges for it)."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix
    from scipy.spatial.transform import Rotation

    sizes = [mask[np.ix_(_digit_joints(g), _digit_joints(g))].sum() + 4 for g in range(5)]
    k = len(axes)
    x0 = np.concatenate([np.zeros(k)] + [_digit_params(C, d, mask, g) for g in range(5)])

    def unpack(x):
        Ct, dt = C.copy(), d.copy()
        o = k
        for g in range(5):
            _set_digit(Ct, dt, mask, g, x[o : o + sizes[g]])
            o += sizes[g]
        return Rotation.from_rotvec(x[:k] @ axes).as_matrix() @ rot, Ct, dt

    def resid(x):
        r, Ct, dt = unpack(x)
        return ((prob.source_dirs(qm @ Ct.T + dt, r) - tdirs) * w).ravel()

    n = len(qm)
    w = inside[:, :, None, None].astype(np.float64)
    sp = lil_matrix((n * 45, len(x0)), dtype=int)
    sp[:, :k] = 1
    o = k
    for g in range(5):
        rows = (np.arange(n)[:, None] * 45 + g * 9 + np.arange(9)).ravel()
        for c in range(o, o + sizes[g]):
            sp[rows, c] = 1
        o += sizes[g]
    r = least_squares(resid, x0, jac_sparsity=sp, method="trf", tr_solver="lsmr", loss=LOSS, f_scale=F_SCALE, x_scale=1.0)
    rot_new, Cn, dn = unpack(r.x)
    C[:] = Cn
    d[:] = dn
    return rot_new


def _floor(prob: _Problem, q0: np.ndarray, src_dirs: np.ndarray) -> dict:
    """Per pose, the target pose within its ranges whose bones best match the source's."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    n = len(q0)
    lo, hi = prob.ranges[:, 0], prob.ranges[:, 1]
    x0 = np.clip(q0, lo, hi).ravel()

    def resid(x):
        return (segment_directions(prob.target(x.reshape(n, 20))) - src_dirs).ravel()

    sp = lil_matrix((n * 45, n * 20), dtype=int)
    for i in range(n):
        for g in range(5):
            sp[i * 45 + g * 9 : i * 45 + g * 9 + 9, i * 20 + 4 * g : i * 20 + 4 * g + 4] = 1
    r = least_squares(resid, x0, jac_sparsity=sp, bounds=(np.tile(lo, n), np.tile(hi, n)), method="trf", x_scale=1.0, max_nfev=60)
    best = segment_directions(prob.target(r.x.reshape(n, 20)))
    return _digit_errors(src_dirs, best)


# ---------------------------------------------------------------------------
# the calibrated joint map


def calibrate_joint_map(emg2pose: str, *, structure: str = DEFAULT_STRUCTURE, seed: int = 0, n_fit: int = 1500, n_eval: int = 500, n_start: int = 150, refine_rotation: str = "twist", progress: bool = False, command: str | None = None) -> tuple[JointMap, Calibration]:
    """UmeTrack's hand model from the emg2pose checkout `emg2pose`, MyoHand from MuJoCo:
    the fitted joint map, with its provenance and residual tables."""
    try:
        import scipy.optimize  # noqa: F401
    except ImportError:
        raise E2TError("e2t calibrate-joints needs SciPy: pip install 'e2t[calibrate]'") from None
    hand = load_hand_model(emg2pose)
    source = hand.mirrored() if hand.handedness() == "left" else hand
    base = JointMap.identity()
    mh = MyoHandKinematics(base)
    cal = fit(source, mh.points, mh.ranges, mh.palm_points(), structure=structure, n_fit=n_fit, n_eval=n_eval, n_start=n_start, seed=seed, refine_rotation=refine_rotation, progress=progress)
    A, b = cal.A, cal.b
    A[np.abs(A) < 1e-12] = 0.0
    provenance = {
        "method": "bone-segment directions of UmeTrack's hand model (e2t's forward kinematics) and MyoHand's (MuJoCo), each in its palm frame; least squares per digit over every sign pattern, then the palm rotation and all digits together (e2t.hand.calibrate, docs/joint-map.md)",
        "command": command or f"e2t calibrate-joints --emg2pose PATH --structure {structure} --palm {refine_rotation} --seed {seed}",
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d"),
        "hand_model": {"file": HAND_MODEL_RELPATH, "sha256": hand.sha256, "handedness": hand.handedness(), "mirrored": source is not hand},
        "myohand": model_versions(),
        "structure": structure,
        "sampling": cal.sampling,
        "palm_rotation": np.round(cal.rotation, 6).tolist(),
        "residuals_deg": cal.errors,
        "evidence": cal.evidence,
        "out_of_range": cal.out_of_range,
    }
    jm = JointMap(base.emg2pose, base.myohand, A, b, base.held_at_zero, name="calibrated", calibration=provenance)
    return jm, cal


# ---------------------------------------------------------------------------
# the command
