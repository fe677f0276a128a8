"""e2t's rows are emg2pose's experiments: emg2pose's own modules, built from its own code
and configs (`config/experiment/*.yaml`, through its `train.make_lightning_module`),
given e2t's weights through the one key map (`e2t.models.emg2pose_keys`), give e2t's
outputs to 1e-5 on emg2pose's window lengths (4,000 and 10,000 target samples) and an
odd one; its loss (L1 + 0.01 x fingertip distance, the IK-failure mask), its rotation
augmentation and its angular error are e2t's on the same batch.

Skipped, saying why, without ``E2T_EMG2POSE`` (emg2pose's checkout) or where its code
cannot be imported (it needs hydra-core, omegaconf, pytorch_lightning)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the parity tests need PyTorch (the models extra)")

from emg2pose_oracle import EMG2POSE, NOT_SET, lightning_module, perturbed  # noqa: E402

pytestmark = pytest.mark.skipif(not EMG2POSE, reason=NOT_SET)

from e2t.learn.tasks import task  # noqa: E402
from e2t.models import EMG2POSE_CONFIG, build  # noqa: E402
from e2t.models.emg2pose_keys import LIGHTNING_PREFIX, from_emg2pose, key_pairs, to_emg2pose  # noqa: E402

ROWS = {exp: name for name, exp in EMG2POSE_CONFIG.items()}  # emg2pose experiment -> e2t network
LENGTHS = (4000, 10000, 4321)  # target samples: emg2pose's training and test windows, and an odd one
TOL = 1e-5




def pair(experiment: str, seed: int = 0):
    """(e2t's network with perturbed weights, emg2pose's Lightning module given them), in eval mode."""
    torch.manual_seed(seed)
    mine = perturbed(build(ROWS[experiment], task("emg2pose")), seed).eval()
    theirs = lightning_module(experiment)
    theirs.load_state_dict(to_emg2pose(mine, LIGHTNING_PREFIX), strict=True)
    return mine, theirs.eval()


def batch(left: int, n: int, seed: int = 0, windows: int = 2) -> dict:
    """A batch as emg2pose's dataset gives it: emg (N, 16, T), joint angles (N, 20, T),
    no_ik_failure (N, T), with an IK failure inside the first window."""
    g = torch.Generator().manual_seed(seed)
    T = left + n
    mask = torch.ones(windows, T, dtype=torch.bool)
    mask[0, left + n // 3 : left + n // 3 + 777] = False
    angles = 0.4 * torch.randn(windows, 20, T, generator=g)
    angles = angles.masked_fill(~mask[:, None], 0.0)  # emg2pose's IK failures are zeros
    return {"emg": torch.randn(windows, 16, T, generator=g), "joint_angles": angles, "no_ik_failure": mask}


def e2t_outputs(model, b):
    from e2t.learn.lightning import predict

    left = model.left_context
    with torch.no_grad():
        return predict(model, b["emg"], b["joint_angles"][..., left:])


@pytest.mark.parametrize("experiment", sorted(ROWS))
def test_outputs_equal_emg2pose(ns, experiment):
    mine, theirs = pair(experiment)
    worst = {}
    for n in LENGTHS:
        b = batch(mine.left_context, n, seed=n)
        with torch.no_grad():
            pred, target, _ = theirs({k: v.clone() for k, v in b.items()})
        got = e2t_outputs(mine, b)
        assert got.shape == pred.shape == target.shape, (n, got.shape, pred.shape)
        worst[n] = float((got - pred).abs().max())
        assert float(pred.std()) > 1e-3  # the outputs move: the comparison sees something
    assert max(worst.values()) <= TOL, f"{experiment}: max |e2t - emg2pose| per target length {worst}"


@pytest.mark.parametrize("experiment", sorted(ROWS))
def test_key_map_is_one_to_one_both_ways(ns, experiment):
    """Every e2t entry has one emg2pose name and every entry of emg2pose's module is
    named: the map read back gives e2t's own state."""
    mine, theirs = pair(experiment)
    pairs = key_pairs(mine)
    assert len({t for _, t in pairs}) == len(pairs) == len(mine.state_dict())
    assert {LIGHTNING_PREFIX + t for _, t in pairs} == set(theirs.state_dict())
    back = from_emg2pose(mine, theirs.state_dict(), LIGHTNING_PREFIX)
    for k, v in mine.state_dict().items():
        assert torch.equal(back[k], v), k


def emg2pose_step(theirs, b, stage="train"):
    """emg2pose's `Emg2PoseModule._step` on batch b: (its loss, the metrics it logs)."""
    logged: dict = {}
    theirs.log_dict = lambda d, **kw: logged.update({k: float(v) for k, v in d.items()})
    theirs.log = lambda name, v, **kw: logged.__setitem__(name, float(v))
    with torch.no_grad():
        loss = theirs._step({k: v.clone() for k, v in b.items()}, stage)
    return float(loss), logged


@pytest.mark.parametrize("experiment", ["tracking_emg2pose", "regression_vemg2pose"])
def test_loss_and_angular_error_equal_emg2pose(ns, experiment):
    """L1 + 0.01 x the fingertip distance (UmeTrack's hand, every 40th sample) over the
    samples the IK-failure mask keeps; a tracking network's window that starts in an IK
    failure counts for nothing (emg2pose's `update_ik_failure_mask`); the angular error
    (e2t's degrees, pooled) is emg2pose's `mae`."""
    from e2t.learn.losses import fingertip_distance, initial_pose_mask, loss_for, task_loss
    from e2t.learn.tasks import scores, window_sums

    t = task("emg2pose")
    mine, theirs = pair(experiment)
    left = mine.left_context
    b = batch(left, 4000, seed=5, windows=3)
    b["no_ik_failure"][1, left : left + 300] = False  # window 1 starts in an IK failure
    b["joint_angles"][1, :, left : left + 300] = 0.0
    want, logged = emg2pose_step(theirs, b)
    y, m = b["joint_angles"][..., left:], b["no_ik_failure"][..., left:]
    m = initial_pose_mask(m, mine.needs_initial_pose)
    assert bool(m[1].any()) != mine.needs_initial_pose
    pred = e2t_outputs(mine, b)
    loss = loss_for(t, emg2pose=EMG2POSE)
    assert loss.hand is not None and loss.fingertip_weight == 0.01
    got = float(task_loss(torch, t, pred, y, m, loss))
    fd = float(fingertip_distance(torch, loss, pred, y, m))
    assert abs(fd - logged["train_fingertip_distance"]) <= 1e-3 and fd > 1.0  # mm
    assert abs(got - want) <= TOL * max(1.0, abs(want)), (got, want)
    mae = scores("emg2pose", window_sums("emg2pose", pred.numpy(), y.numpy(), m.numpy()))["angle_mae_deg"]
    assert abs(np.radians(mae) - logged["train_mae"]) <= TOL


def test_rotation_augmentation_equals_emg2pose(ns, monkeypatch):
    """e2t's rotation (a shift of -1, 0 or +1 electrodes per window) is emg2pose's
    `RotationAugmentation` (torch.roll of the window's (time, electrode) samples) with
    the same draw."""
    from e2t.models.augment import roll_electrodes, rotate_electrodes

    g = torch.Generator().manual_seed(3)
    x = torch.randn(12, 16, 50, generator=g)
    got = rotate_electrodes(x, torch.Generator().manual_seed(11))
    shifts = torch.randint(-1, 2, (12,), generator=torch.Generator().manual_seed(11))  # the same draw
    assert set(shifts.tolist()) == {-1, 0, 1}
    aug = ns.transforms.RotationAugmentation()
    for i, s in enumerate(shifts.tolist()):
        monkeypatch.setattr(ns.transforms.np.random, "choice", lambda options, s=s: (options.index(s), s)[1])
        want = aug(x[i].T.clone()).T  # emg2pose's windows are (time, electrodes) when it rotates them
        assert torch.equal(got[i], want), (i, s)
        assert torch.equal(roll_electrodes(x[i : i + 1], torch.tensor([s]))[0], want)


def test_test_windows_tile_every_run_as_emg2pose(ns, synth_dir, synth_store):
    """`e2t evaluate`'s windows (tile=True) are emg2pose's test windows
    (`test_analysis.py`: window + context samples stepping by the window, inside runs
    without IK failures) on the same sessions: every one of emg2pose's spans is one of
    e2t's; e2t has more only where emg2pose's run ends stop two samples early (its
    `blocks` take a run's last index, inclusive, minus one as the end)."""
    import numpy as np

    from e2t.learn.data import dataset
    from e2t.store import open_store

    W, left = 1000, 790
    st = open_store(synth_store)
    mine: dict[str, set] = {}
    for split in sorted(set(st.manifest["split"].to_list())):
        ds = dataset(st, task("emg2pose"), split, None, W, left, 0, jitter=False, tile=True)
        for i in range(len(ds)):
            w = ds[i]
            mine.setdefault(w["session"], set()).add(int(w["start"]))
    from emg2pose.data import WindowedEmgDataset

    extra = 0
    for name, starts in mine.items():
        theirs = WindowedEmgDataset(synth_dir / f"{name}.hdf5", window_length=W + left, stride=W, jitter=False, skip_ik_failures=True)
        want = {int(a) for a, _ in theirs.windows}
        assert want <= starts, name
        for a in starts - want:  # within two samples of its run's end
            valid = np.asarray(st.session(name).ik_valid[:], dtype=bool)
            tail = valid[a + W + left : a + W + left + 2]
            assert len(tail) < 2 or not tail.all(), (name, a)
            extra += 1
        steps = np.diff(sorted(starts))
        assert ((steps == W) | (steps > W + left)).all()  # tiles inside a run, a gap between runs
    assert sum(len(s) for s in mine.values()) > 5 and extra <= len(mine)
