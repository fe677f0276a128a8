"""The joint map: UmeTrack's kinematics, the calibration fit, the shipped map.

The fit is checked against a map it must recover exactly (a target hand made from a
small synthetic UmeTrack-format model seen through a known map and palm rotation).
With an emg2pose checkout (``E2T_EMG2POSE=path``) the kinematics is also checked
against emg2pose's own code and the calibration against the shipped numbers."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from e2t.hand.calibrate import fit, structure_mask
from e2t.errors import E2TError, HandModelError
from e2t.hand.myohand import JOINT_NAMES, JointMap
from e2t.hand.umetrack import HAND_MODEL_RELPATH, load_hand_model

EMG2POSE = os.environ.get("E2T_EMG2POSE")
needs_emg2pose = pytest.mark.skipif(not EMG2POSE, reason="E2T_EMG2POSE is not set: needs an emg2pose checkout (github.com/facebookresearch/emg2pose), whose hand model e2t does not ship (CC BY-NC)")


def _rot(rotvec) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rotvec).as_matrix()


def synthetic_model(path: Path, seed: int = 3) -> Path:
    """A small hand in UmeTrack's format: five digits of four hinge joints (two at the
    base, one at each later joint), generic axes, a fingertip landmark per digit."""
    rng = np.random.default_rng(seed)
    axes, centres, tips = [], [], []
    for d in range(5):
        base = np.array([0.0 if d else 20.0, 0.0, 25.0 - 15.0 * d if d else 30.0])
        along = np.array([1.0, -0.3 if d == 0 else 0.0, 0.4 if d == 0 else 0.05 * (2 - d)])
        along /= np.linalg.norm(along)
        lengths = (30.0, 25.0, 20.0, 18.0)
        pts = [base + np.array([60.0 if d else 0.0, 0, 0])]
        for L in lengths[1:]:
            pts.append(pts[-1] + L * along)
        flex = np.array([0.0, 0.0, -1.0]) + 0.2 * rng.normal(size=3)
        abd = np.array([0.0, -1.0, 0.0]) + 0.2 * rng.normal(size=3)
        ax = [abd, flex, flex + 0.1 * rng.normal(size=3), flex + 0.1 * rng.normal(size=3)]
        axes += [a / np.linalg.norm(a) for a in ax]
        centres += [pts[0], pts[0] + (np.array([8.0, 1.0, 2.0]) if d == 0 else 0.0), pts[1], pts[2]]
        tips.append(pts[3])
    doc = {
        "joint_rotation_axes": np.vstack(axes + [[0, 1, 0], [0, 0, 1]]).tolist(),
        "joint_rest_positions": np.vstack(centres + [[0, 0, 0], [0, 0, 0]]).tolist(),
        "landmark_rest_positions": np.vstack(tips + [np.zeros(3)] * 16).tolist(),
        "landmark_rest_bone_indices": [[2 + 3 * d + 2] * 3 for d in range(5)] + [[1, 1, 1]] * 16,
        "joint_limits": [[-3.0, 3.0]] * 22,
    }
    f = path / HAND_MODEL_RELPATH
    f.parent.mkdir(parents=True)
    f.write_text(json.dumps(doc))
    return f


@pytest.mark.parametrize("structure", ["thumb-cmc", "digit"])
def test_fit_recovers_a_known_map(tmp_path, structure):
    synthetic_model(tmp_path)
    src = load_hand_model(tmp_path)
    # the "target hand" is the source seen through q_src = C q_tgt + d and a palm rotation
    C = np.eye(20)
    C[:2, :2] = [[-0.9, 0.25], [0.15, -1.1]]  # the thumb's CMC pair, mixed and reversed
    C[2, 2], C[3, 3] = -1.05, -0.95
    for f in range(1, 5):
        C[4 * f, 4 * f], C[4 * f + 1, 4 * f + 1] = 1.2, 1.0
        C[4 * f + 2, 4 * f + 2], C[4 * f + 3, 4 * f + 3] = 0.95, 1.05
    d = np.linspace(-0.2, 0.25, 20)
    R = _rot([0.3, -0.2, 0.5])
    target = lambda q: src.points(np.asarray(q) @ C.T + d) @ R.T  # noqa: E731
    ranges = np.tile([-0.3, 1.0], (20, 1))
    cal = fit(src, target, ranges, src.palm_points() @ R.T, structure=structure, n_fit=80, n_eval=30, n_start=20, seed=1)
    np.testing.assert_allclose(cal.C, C, atol=1e-5)
    np.testing.assert_allclose(cal.d, d, atol=1e-5)
    np.testing.assert_allclose(cal.rotation, R, atol=1e-6)
    assert np.all(cal.A[~structure_mask(structure)] == 0)
    for d_ in ("THUMB", "INDEX", "PINKY"):
        assert cal.errors["fit"][d_]["max"] < 1e-3
        assert cal.errors["floor"][d_]["max"] < 1e-2
        assert cal.errors["identity"][d_]["median"] > 1.0
    # the evidence: each joint's other sign, and the swapped CMC pairing, lose clearly
    for j in ("THUMB_CMC_FE", "THUMB_IP_FE", "INDEX_PIP_FE"):
        e = cal.evidence[j]
        assert e["fit_sign"] == ("-" if j.startswith("THUMB") else "+")
        assert e["median_deg"] < 1e-3 and e["median_deg_sign_reversed"] > 1.0
    assert cal.evidence["THUMB_CMC_pairing"]["swapped_median_deg"] > 1.0


def test_shipped_map_round_trips_and_records_its_calibration():
    jm = JointMap.default()
    assert jm.name == "calibrated"
    rng = np.random.default_rng(0)
    x = rng.uniform(-1.5, 1.5, (200, 20))
    np.testing.assert_allclose(jm.to_emg2pose(jm.to_myohand(x)), x, atol=1e-9, rtol=0)
    np.testing.assert_allclose(jm.to_myohand(jm.to_emg2pose(x)), x, atol=1e-9, rtol=0)
    # MyoHand's thumb runs the other way (its flexion is negative), the fingers not
    assert np.all(np.diag(jm.A)[:4] < 0) and np.all(np.diag(jm.A)[4:] > 0)
    cal = jm.calibration
    assert len(cal["hand_model"]["sha256"]) == 64
    assert cal["command"].startswith("e2t calibrate-joints")
    for key in ("identity", "fit", "floor"):
        assert set(cal["residuals_deg"][key]) == {"THUMB", "INDEX", "MIDDLE", "RING", "PINKY"}
    # the goal: thumb <= 5 deg median (and far better than identity)
    assert cal["residuals_deg"]["fit"]["THUMB"]["median"] <= 5.0 < cal["residuals_deg"]["identity"]["THUMB"]["median"]
    # the JSON form reads back to the same map, identity stays selectable
    again = JointMap.from_dict(json.loads(json.dumps(jm.to_dict())))
    assert again == jm and again.digest() == jm.digest()
    ident = JointMap.named("identity")
    assert np.array_equal(ident.A, np.eye(20)) and np.array_equal(ident.b, np.zeros(20)) and ident != jm


def test_old_sign_offset_maps_load(tmp_path):
    rows = [{"emg2pose": n, "myohand": f"j{i}", "sign": -1.0 if i < 4 else 1.0, "offset": 0.1 * i} for i, n in enumerate(JOINT_NAMES)]
    f = tmp_path / "old.json"
    f.write_text(json.dumps({"joints": rows, "held_at_zero": ["w"]}))
    jm = JointMap.named(f)
    np.testing.assert_array_equal(jm.A, np.diag([-1.0] * 4 + [1.0] * 16))
    np.testing.assert_array_equal(jm.b, 0.1 * np.arange(20))
    assert jm.name == str(f.resolve())
    assert JointMap.from_record(jm.record()) == jm
    f.write_text(json.dumps({"joints": rows[:3]}))
    with pytest.raises(E2TError, match="old.json.*20 emg2pose joints"):
        JointMap.named(f)
    with pytest.raises(E2TError, match="missing.json: no such joint-map file"):
        JointMap.named(tmp_path / "missing.json")


def test_conversion_records_the_joint_map(tmp_path):
    from e2t.convert.driver import conversion_params
    from e2t.errors import ConvertError
    from e2t.store import params_hash

    cal, ident = conversion_params(), conversion_params(joint_map="identity")
    assert cal["joint_map"] == {"name": "calibrated", "digest": JointMap.default().digest()}
    assert ident["joint_map"]["name"] == "identity"
    assert params_hash(cal) != params_hash(ident)
    with pytest.raises(ConvertError, match="--joint-map: .*nope.json"):
        conversion_params(joint_map=str(tmp_path / "nope.json"))


def test_bad_hand_model_files_are_named(tmp_path):
    with pytest.raises(HandModelError, match=f"{tmp_path}.*not an emg2pose checkout"):
        load_hand_model(tmp_path)
    f = synthetic_model(tmp_path)
    doc = json.loads(f.read_text())
    f.write_text("{not json")
    with pytest.raises(HandModelError, match="generic_hand_model.json: not valid JSON"):
        load_hand_model(tmp_path)
    del doc["joint_rotation_axes"]
    f.write_text(json.dumps(doc))
    with pytest.raises(HandModelError, match="'joint_rotation_axes' is missing"):
        load_hand_model(tmp_path)


def test_mirrored_model_gives_mirrored_poses(tmp_path):
    synthetic_model(tmp_path)
    h = load_hand_model(tmp_path)
    q = np.random.default_rng(2).uniform(-0.5, 1.0, (5, 20))
    p, pm = h.points(q), h.mirrored().points(q)
    np.testing.assert_allclose(pm, p * [-1.0, 1.0, 1.0], atol=1e-9)
    assert {h.handedness(), h.mirrored().handedness()} == {"left", "right"}


@needs_emg2pose
def test_kinematics_equal_emg2pose_own():
    torch = pytest.importorskip("torch", reason="comparing with emg2pose's own forward kinematics needs PyTorch")
    import sys

    sys.path.insert(0, EMG2POSE)
    try:
        from emg2pose.UmeTrack.lib.common.hand import HandModel as TorchHand
        from emg2pose.UmeTrack.lib.common.hand_skinning import skin_landmarks
    finally:
        sys.path.remove(EMG2POSE)
    raw = json.loads((Path(EMG2POSE) / HAND_MODEL_RELPATH).read_text())
    hand = TorchHand(**{k: torch.tensor(v).expand(20, *np.shape(v)) for k, v in raw.items()})  # batched, as emg2pose does
    q = np.random.default_rng(0).uniform(-1.0, 1.5, (20, 22))
    q[:, 20:] = 0
    lm = skin_landmarks(hand, torch.tensor(q, dtype=torch.float32), torch.eye(4).repeat(20, 1, 1)).numpy()
    pts = load_hand_model(EMG2POSE).points(q[:, :20])
    np.testing.assert_allclose(pts[:, :, 3], lm[:, :5], atol=1e-3)  # fingertips (mm, float32)
    np.testing.assert_allclose(pts[:, 0, 1:3], lm[:, 6:8], atol=1e-3)  # thumb joints
    for f in range(1, 5):
        np.testing.assert_allclose(pts[:, f, :3], lm[:, 8 + 3 * (f - 1) : 11 + 3 * (f - 1)], atol=1e-3)


@needs_emg2pose
def test_calibration_reproduces_the_shipped_map():
    from e2t.hand.calibrate import calibrate_joint_map

    shipped = JointMap.default()
    s = shipped.calibration["sampling"]
    jm, cal = calibrate_joint_map(EMG2POSE, structure=shipped.calibration["structure"], seed=s["seed"], n_fit=s["n_fit"], n_eval=s["n_eval"], n_start=s["n_start"], refine_rotation=s["refine_rotation"])
    assert jm.calibration["hand_model"]["sha256"] == shipped.calibration["hand_model"]["sha256"]
    np.testing.assert_allclose(jm.A, shipped.A, atol=1e-4)
    np.testing.assert_allclose(jm.b, shipped.b, atol=1e-4)
    for key in ("identity", "fit"):
        for digit, e in shipped.calibration["residuals_deg"][key].items():
            assert abs(cal.errors[key][digit]["median"] - e["median"]) < 0.01


def test_synth_writes_emg2pose_convention(synth_dir):
    """e2t synth writes MyoHand's motion through the inverse of the default map: mapped
    back, the written angles are the ground-truth MyoHand pose (the thumb reversed)."""
    import e2t
    from e2t.hand.myohand import load_model
    from e2t.source.synth import GROUND_TRUTH

    jm = JointMap.default()
    name = e2t.open_source(synth_dir).metadata["filename"][0]
    truth = np.load(synth_dir / GROUND_TRUTH / f"{name}.npz")
    q = truth["qpos"][:, jm.qpos_index(load_model())]
    s = e2t.read_session(synth_dir / f"{name}.hdf5")
    n = min(len(q), (len(s.joint_angles) + 3) // 4)
    written = s.joint_angles[: 4 * n : 4].astype(np.float64)[:n]
    ok = np.all(written != 0, axis=1)  # IK-failure frames are zeros
    np.testing.assert_allclose(jm.to_myohand(written[ok]), q[:n][ok], atol=3e-3)
    # in emg2pose's convention the thumb flexes positive: the written angles are not MyoHand's
    assert np.abs(written[ok, :4] - q[:n][ok, :4]).max() > 0.3
