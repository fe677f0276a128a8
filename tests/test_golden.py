"""The documented promise, checked against bits another machine made: the committed
source `tests/golden/source` converts, on this machine, to the committed digest of
every array and every numeric manifest column (`tests/golden/digest.json`, made by
`tests/golden/regenerate.py` when the algorithm changes on purpose). Emulating other
CPUs on this one (tests/test_determinism.py) cannot catch a machine whose own kernels
round differently; this test does, on every CI machine."""

from __future__ import annotations

import json

import numpy as np
import pytest
from golden_store import DIGEST, convert_golden, golden_versions
from store_digest import differences, store_digest


def test_the_golden_source_converts_to_the_committed_bits(tmp_path):
    want = json.loads(DIGEST.read_text())
    if want["versions"] != golden_versions():
        pytest.skip(f"the golden digest was made with {want['versions']}, this venv has {golden_versions()}: "
                    "MyoHand differs between MuJoCo / myo-sim releases (regenerate: tests/golden/regenerate.py)")
    got = json.loads(json.dumps(store_digest(convert_golden(tmp_path)), default=list))
    assert sum(k.endswith("tendon/ctrl") for k in got) == 2 and "manifest:rms_deg_median" in got
    diff = differences(want["store"], got)
    assert not diff, f"this machine's conversion of tests/golden/source differs from the committed bits in {len(diff)} entries: {diff[:10]}"


def test_myohand_is_the_committed_model():
    from e2t.hand.myohand import _model_digest_key, known_model_digests, load_model, model_digest

    known = known_model_digests()
    for hand in ("right", "left"):
        key = _model_digest_key(hand)
        if key not in known:
            pytest.skip(f"no committed digest for {key} (tests/golden/regenerate.py adds it)")
        assert model_digest(load_model(hand)) == known[key], key


def test_a_model_other_than_the_committed_one_is_refused_naming_the_versions(monkeypatch):
    import e2t.hand.myohand as mh
    from e2t.errors import ModelError

    model = mh.load_model("right")
    monkeypatch.setattr(mh, "known_model_digests", lambda: {mh._model_digest_key("right"): "0" * 64})
    monkeypatch.delenv("E2T_ALLOW_OTHER_MODEL", raising=False)
    with pytest.raises(ModelError, match=r"myo-sim 0\.\S+ with MuJoCo 3\.\S+.*not the committed 0000"):
        mh.check_model_digest(model, "right")
    monkeypatch.setenv("E2T_ALLOW_OTHER_MODEL", "1")
    assert mh.check_model_digest(model, "right") == mh.model_digest(model)
    monkeypatch.setattr(mh, "known_model_digests", lambda: {})  # versions never checked: recorded, not refused
    assert mh.check_model_digest(model, "right") == mh.model_digest(model)


def test_myo_sims_product_is_computed_in_fixed_order_and_only_while_e2t_builds():
    """The replacement computes R(q)^T v (oracle: the rotation matrix from the
    quaternion's own formula, to rounding) and is bound only inside `myo_sim_build`."""
    from myo_sim.build import hand

    from e2t.hand.myohand import _rotate_by_inverse_quaternion, myo_sim_build

    theirs = hand.rotate_by_inverse_quaternion
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        v = rng.normal(size=3)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])  # fmt: skip
        np.testing.assert_allclose(_rotate_by_inverse_quaternion(q, v), R.T @ v, rtol=0, atol=1e-14)
    with myo_sim_build():
        assert hand.rotate_by_inverse_quaternion is _rotate_by_inverse_quaternion
    assert hand.rotate_by_inverse_quaternion is theirs
    with pytest.raises(RuntimeError), myo_sim_build():
        raise RuntimeError("a failed build")
    assert hand.rotate_by_inverse_quaternion is theirs


def test_a_myo_sim_without_the_product_is_refused(monkeypatch):
    """A myo-sim whose build has no `rotate_by_inverse_quaternion` (another version) cannot
    be built the same on every CPU: a `ModelError` naming the fix, not a NameError."""
    from myo_sim.build import hand

    from e2t.errors import ModelError
    from e2t.hand.myohand import myo_sim_build

    monkeypatch.delattr(hand, "rotate_by_inverse_quaternion")
    with pytest.raises(ModelError, match="install myo-sim"), myo_sim_build():
        pass
