"""emg2pose's hand model (UmeTrack), read from a user's emg2pose checkout.

emg2pose's 20 joint angles drive UmeTrack's generic hand model
(``emg2pose/UmeTrack/dataset/generic_hand_model.json`` in facebookresearch/emg2pose).
That model is licensed CC BY-NC and is not shipped with e2t: `load_hand_model` reads
it from a checkout the user has. The forward kinematics here is e2t's own, written from
the model's description:

- 20 hinge joints, 4 per digit in chain order (thumb, index, middle, ring, pinky), the
  same order as emg2pose's angles (`e2t.hand.myohand.JOINT_NAMES`).
- Each joint is a rotation by its angle about its unit axis ``joint_rotation_axes[j]``
  through the point ``joint_rest_positions[j]``, both in the wrist (palm) frame of the
  rest pose (all angles zero). A digit's pose is the product of its four joint motions
  in chain order (a product of exponentials in the rest-pose frame): the body after
  joint k moves by ``T_0 T_1 ... T_k``.
- The wrist frame is the palm: it does not move (emg2pose passes an identity wrist
  transform). The first five landmarks are the fingertips, each carried by the last
  body of its digit.

Bones: per digit, the points ``[p_1, p_2, p_3, tip]`` (p_j the posed centre of the
digit's joint j; for a long finger p_0 = p_1 is the MCP, for the thumb p_1 is the second
CMC axis's centre, the base of the metacarpal body) give three bone segments: thumb
metacarpal, proximal and distal phalanx; finger proximal, middle and distal phalanx.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from e2t.errors import HandModelError

HAND_MODEL_RELPATH = "emg2pose/UmeTrack/dataset/generic_hand_model.json"
"""Where the hand model lies in an emg2pose checkout."""
DIGITS: tuple[str, ...] = ("THUMB", "INDEX", "MIDDLE", "RING", "PINKY")
BONES: dict[str, tuple[str, str, str]] = {
    "THUMB": ("metacarpal", "proximal", "distal"),
    **{d: ("proximal", "middle", "distal") for d in DIGITS[1:]},
}
_NJ = 20


@dataclass(frozen=True)
class HandModel:
    """The parts of a UmeTrack hand model that its kinematics uses."""

    axes: np.ndarray  # (20, 3) unit rotation axes, rest-pose wrist frame
    centres: np.ndarray  # (20, 3) a point on each axis, rest pose
    tips: np.ndarray  # (5, 3) fingertip landmarks, rest pose
    limits: np.ndarray  # (20, 2) joint limits (rad), as the file gives them
    path: str
    sha256: str

    def mirrored(self) -> HandModel:
        """The mirror image through the plane x = 0 (how UmeTrack makes the other hand:
        positions get x -> -x, rotation axes (pseudo-vectors) y, z -> -y, -z), so the
        same angles give the mirrored pose."""
        flip = np.array([-1.0, 1.0, 1.0])
        return HandModel(-self.axes * flip, self.centres * flip, self.tips * flip, self.limits, self.path, self.sha256)

    def handedness(self) -> str:
        """'left' or 'right', from the geometry: flexion (positive MCP flexion of the
        middle finger) moves the fingertip palmar; a right hand has its thumb on the
        side of ``dorsal x fingers``."""
        rest = self.points(np.zeros((1, _NJ)))[0]
        bent = self.points(np.eye(_NJ)[None, 9] * 0.5)[0]  # MIDDLE_MCP_FE
        fingers = rest[2, 3] - rest[2, 0]
        palmar = bent[2, 3] - rest[2, 3]
        palmar -= fingers * (palmar @ fingers) / (fingers @ fingers)
        thumb = rest[0, 3] - rest[2, 0]
        side = float(thumb @ np.cross(-palmar, fingers))
        return "right" if side > 0 else "left"

    def points(self, angles: np.ndarray, digits: tuple[int, ...] = (0, 1, 2, 3, 4)) -> np.ndarray:
        """(N, 20) angles (emg2pose order, rad) -> (N, len(digits), 4, 3) posed points
        per digit, ``[p_1, p_2, p_3, tip]``, in the wrist frame."""
        q = np.asarray(angles, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != _NJ:
            raise ValueError(f"angles must be (N, 20), got {q.shape}")
        n = len(q)
        out = np.empty((n, len(digits), 4, 3))
        for o, d in enumerate(digits):
            rot = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
            trans = np.zeros((n, 3))
            for k in range(4):
                j = 4 * d + k
                if k >= 1:  # centre of joint j, moved by the joints before it
                    out[:, o, k - 1] = trans + self.centres[j] @ rot.transpose(0, 2, 1)
                r = _rodrigues(self.axes[j], q[:, j])
                # T_j x = r x + (c - r c); compose T = T @ T_j
                t_j = self.centres[j] - r @ self.centres[j]
                trans = trans + np.einsum("nij,nj->ni", rot, t_j)
                rot = rot @ r
            out[:, o, 3] = trans + rot @ self.tips[d]
        return out

    def bone_directions(self, angles: np.ndarray, digits: tuple[int, ...] = (0, 1, 2, 3, 4)) -> np.ndarray:
        """(N, 20) angles -> (N, len(digits), 3, 3) unit bone directions (digit, bone, xyz)."""
        return segment_directions(self.points(angles, digits))

    def palm_points(self) -> np.ndarray:
        """(5, 3): the wrist (the frame's origin) and the index..pinky MCP centres."""
        return np.vstack([np.zeros(3), self.centres[[4, 8, 12, 16]]])


def segment_directions(points: np.ndarray) -> np.ndarray:
    """(..., 4, 3) chain points -> (..., 3, 3) unit directions of the three segments."""
    seg = np.diff(points, axis=-2)
    return seg / np.linalg.norm(seg, axis=-1, keepdims=True)


def _rodrigues(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(N,) angles about one unit axis -> (N, 3, 3) rotation matrices."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def find_hand_model(checkout: str | Path) -> Path:
    """The hand-model JSON inside an emg2pose checkout (its root, its ``emg2pose``
    package folder, or the JSON file itself)."""
    root = Path(checkout).expanduser()
    if not root.exists():
        raise HandModelError(root, "no such file or directory (expected an emg2pose checkout, github.com/facebookresearch/emg2pose)")
    if root.is_file():
        return root
    for rel in (HAND_MODEL_RELPATH, HAND_MODEL_RELPATH.split("/", 1)[1]):
        if (root / rel).is_file():
            return root / rel
    raise HandModelError(root, f"not an emg2pose checkout: {HAND_MODEL_RELPATH} is missing")


def load_hand_model(checkout: str | Path) -> HandModel:
    """Read and check UmeTrack's hand model from an emg2pose checkout."""
    path = find_hand_model(checkout)
    raw = path.read_bytes()
    try:
        doc = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise HandModelError(path, f"not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise HandModelError(path, "expected a JSON object with the hand model's fields")

    def field(name: str, shape: tuple[int, ...]) -> np.ndarray:
        if name not in doc:
            raise HandModelError(path, f"field {name!r} is missing")
        try:
            a = np.asarray(doc[name], dtype=np.float64)
        except (TypeError, ValueError):
            raise HandModelError(path, f"field {name!r} is not a numeric array") from None
        if a.ndim != len(shape) or any(s is not None and a.shape[i] < s for i, s in enumerate(shape)):
            raise HandModelError(path, f"field {name!r} has shape {a.shape}, expected at least {shape}")
        if not np.all(np.isfinite(a)):
            raise HandModelError(path, f"field {name!r} has non-finite values")
        return a

    axes = field("joint_rotation_axes", (_NJ, 3))[:_NJ, :3]
    centres = field("joint_rest_positions", (_NJ, 3))[:_NJ, :3]
    landmarks = field("landmark_rest_positions", (5, 3))[:, :3]
    limits = field("joint_limits", (_NJ, 2))[:_NJ, :2] if "joint_limits" in doc else np.tile([-np.pi, np.pi], (_NJ, 1))
    norms = np.linalg.norm(axes, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        raise HandModelError(path, f"joint_rotation_axes must be unit vectors, norms are {np.round(norms, 4).tolist()}")
    if "landmark_rest_bone_indices" in doc:
        # the fingertips (landmarks 0-4) must be carried by each digit's last body
        # (skinning frames: 0 root, 1 wrist, then 3 per digit)
        bones = field("landmark_rest_bone_indices", (5, 1))
        expect = [2 + 3 * d + 2 for d in range(5)]
        if [int(b) for b in bones[:5, 0]] != expect:
            raise HandModelError(path, f"landmarks 0-4 should be the fingertips carried by frames {expect}, got {bones[:5, 0].astype(int).tolist()}")
    return HandModel(
        axes=axes / norms[:, None],
        centres=centres,
        tips=landmarks[:5],
        limits=limits,
        path=str(path),
        sha256=hashlib.sha256(raw).hexdigest(),
    )


def fingertips_torch(hand: HandModel, angles, *, cache: dict | None = None):
    """UmeTrack's forward kinematics in PyTorch (differentiable, batched): angles
    (..., 20) in emg2pose's order (rad) -> (..., 5, 3) fingertip positions in the wrist
    frame, in the model's units (millimetres), the same as `HandModel.points(...)[:, :, 3]`.
    emg2pose's `fingertip_distance` loss term is the mean distance between the predicted
    and the true fingertips. `cache`: a dict in which the model's tensors are kept per
    device and dtype."""
    import torch

    key = (angles.device, angles.dtype)
    got = cache.get(key) if cache is not None else None
    if got is None:
        got = tuple(torch.as_tensor(a, dtype=angles.dtype, device=angles.device) for a in (hand.axes, hand.centres, hand.tips))
        if cache is not None:
            cache[key] = got
    axes, centres, tips = got
    if angles.shape[-1] != _NJ:
        raise ValueError(f"angles must be (..., 20), got {tuple(angles.shape)}")
    lead = angles.shape[:-1]
    q = angles.reshape(-1, 5, 4)  # (B, digit, joint)
    b = q.shape[0]
    eye = torch.eye(3, dtype=angles.dtype, device=angles.device)
    rot = eye.expand(b, 5, 3, 3)
    trans = angles.new_zeros(b, 5, 3)
    ax, cs = axes.reshape(5, 4, 3), centres.reshape(5, 4, 3)
    for k in range(4):
        a, c = ax[:, k], cs[:, k]  # (5, 3)
        x, y, z = a[:, 0], a[:, 1], a[:, 2]
        zero = torch.zeros_like(x)
        kk = torch.stack([torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2)  # (5, 3, 3)
        s, co = torch.sin(q[:, :, k])[..., None, None], torch.cos(q[:, :, k])[..., None, None]
        r = eye + s * kk + (1.0 - co) * (kk @ kk)  # (B, 5, 3, 3)
        t_j = c - (r @ c[..., None])[..., 0]  # T_j x = r x + (c - r c)
        trans = trans + (rot @ t_j[..., None])[..., 0]
        rot = rot @ r
    out = trans + (rot @ tips[..., None])[..., 0]
    return out.reshape(*lead, 5, 3)


def default_checkout() -> str | None:
    """The emg2pose checkout named by the environment (``E2T_EMG2POSE``), if any."""
    import os

    return os.environ.get("E2T_EMG2POSE") or None
