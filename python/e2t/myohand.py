"""The MyoHand model (from myo-sim) and the emg2pose <-> MyoHand joint mapping.

The model is loaded once per process (`load_model`) and copied from there. The joint
mapping is data (`data/joint_map.json`): per emg2pose joint, the MyoHand joint name, a
sign and an offset, with ``q_myohand = sign * q_emg2pose + offset``.
"""

from __future__ import annotations

import functools
import json
import warnings
from dataclasses import dataclass
from importlib import resources

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "THUMB_CMC_FE", "THUMB_CMC_AA", "THUMB_MCP_FE", "THUMB_IP_FE",
    *(f"{f}_{j}" for f in ("INDEX", "MIDDLE", "RING", "PINKY")
      for j in ("MCP_AA", "MCP_FE", "PIP_FE", "DIP_FE")),
)  # fmt: skip
"""The 20 emg2pose joint angles, in file order."""

THUMB_JOINTS: tuple[int, ...] = (0, 1, 2, 3)
EMG_CHANNELS: int = 16
SAMPLE_RATE: float = 2000.0


@functools.cache
def load_model(hand: str = "right"):  # -> mujoco.MjModel
    """MyoHand from myo-sim (the right hand, or its mirror image the left hand),
    compiled once per process. Do not modify it: take ``copy.copy``."""
    import myo_sim

    if hand not in ("right", "left"):
        raise ValueError(f"hand must be 'right' or 'left', got {hand!r}")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
        if hand == "right":
            model, _ = myo_sim.load("myohand")
        else:
            model = myo_sim.FRAGMENT_SPEC_BUILDERS["myohand_l"]().compile()
    return model


def model_versions() -> dict[str, str]:
    """Versions of everything that decides the model's behaviour."""
    import mujoco
    import myo_sim

    return {"mujoco": mujoco.__version__, "myo_sim": myo_sim.__version__, "model": "myohand"}


@dataclass(frozen=True)
class JointMap:
    """emg2pose joint order -> MyoHand qpos, as data."""

    emg2pose: tuple[str, ...]
    myohand: tuple[str, ...]
    sign: np.ndarray  # (20,)
    offset: np.ndarray  # (20,)
    held_at_zero: tuple[str, ...]

    @classmethod
    def default(cls) -> JointMap:
        return _default_map()

    @classmethod
    def from_dict(cls, doc: dict) -> JointMap:
        rows = doc["joints"]
        names = tuple(r["emg2pose"] for r in rows)
        if names != JOINT_NAMES:
            raise ValueError(f"joint map must list the 20 emg2pose joints in order {JOINT_NAMES}, got {names}")
        sign = np.array([float(r.get("sign", 1.0)) for r in rows])
        if np.any(sign == 0):
            raise ValueError("joint map: sign must be non-zero")
        return cls(
            emg2pose=names,
            myohand=tuple(r["myohand"] for r in rows),
            sign=sign,
            offset=np.array([float(r.get("offset", 0.0)) for r in rows]),
            held_at_zero=tuple(doc.get("held_at_zero", ())),
        )

    def to_dict(self) -> dict:
        return {
            "joints": [
                {"emg2pose": e, "myohand": m, "sign": float(s), "offset": float(o)}
                for e, m, s, o in zip(self.emg2pose, self.myohand, self.sign, self.offset)
            ],
            "held_at_zero": list(self.held_at_zero),
        }

    def qpos_index(self, model) -> np.ndarray:
        """qpos address of each mapped MyoHand joint (by name, never by position)."""
        import mujoco

        idx = []
        left = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, self.myohand[0]) < 0
        for name in self.myohand:
            if left and name.endswith("_r"):  # the left MyoHand names its joints *_l
                name = name[:-2] + "_l"
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise ValueError(f"joint map: MyoHand has no joint named {name!r}")
            idx.append(model.jnt_qposadr[jid])
        return np.asarray(idx, dtype=np.intp)

    def to_myohand(self, angles: np.ndarray) -> np.ndarray:
        """(..., 20) emg2pose angles -> (..., 20) MyoHand joint values (same order)."""
        return np.asarray(angles, dtype=np.float64) * self.sign + self.offset

    def to_emg2pose(self, q: np.ndarray) -> np.ndarray:
        """(..., 20) MyoHand joint values (mapped order) -> emg2pose angles."""
        return (np.asarray(q, dtype=np.float64) - self.offset) / self.sign


@functools.cache
def _default_map() -> JointMap:
    text = resources.files("e2t").joinpath("data/joint_map.json").read_text()
    return JointMap.from_dict(json.loads(text))
