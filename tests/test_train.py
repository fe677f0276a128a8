"""Training on PyTorch Lightning: the new networks (SensingDynamics, the stateful
vemg2pose decoder), the augmentation, rank sharding, resuming, checkpoints read with
and without Lightning, experiments and the command line."""

from __future__ import annotations

import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lightning")

from e2t.learn import tasks
from e2t.errors import TrainError  # noqa: E402
from e2t.learn.checkpoint import load, load_checkpoint, save  # noqa: E402
from e2t.learn.data import EpochSampler  # noqa: E402
from e2t.learn.evaluate import evaluate, score  # noqa: E402
from e2t.learn.experiments import experiment  # noqa: E402
from e2t.learn.fit import fit  # noqa: E402
from e2t.learn.lightning import lit_classes  # noqa: E402
from e2t.convert.driver import convert  # noqa: E402
from e2t.models import build, describe, from_description  # noqa: E402


@pytest.fixture(scope="module")
def store(synth_dir, tmp_path_factory):
    dst = tmp_path_factory.mktemp("train") / "store.zarr"
    assert convert(synth_dir, dst, workers=0, progress=False).failed == 0
    return dst


TINY = dict(window=600, val_window=1000, batch_size=2, progress=False)


# ---------------------------------------------------------------------------
# the networks


def test_sensingdynamics_ring_and_receptive_field():
    from e2t.models.sensingdynamics import SensingDynamics, SensingDynamicsConfig

    cfg = SensingDynamicsConfig.small()
    torch.manual_seed(0)
    net = SensingDynamics(16, 20, cfg).double().eval()
    length = cfg.left_context + 4 * cfg.stride + 3
    x = torch.randn(1, 16, length, dtype=torch.float64, requires_grad=True)
    f = net.features(x)  # (1, C, electrodes, frames)
    assert f.shape[-1] == 5
    for j in (0, 2, 4):
        (g,) = torch.autograd.grad(f[..., j].sum(), x, retain_graph=True)
        used = np.flatnonzero(g.abs().sum(dim=1)[0].numpy() > 0)
        # frame j sees exactly the left_context + 1 samples ending at its own sample
        assert used[0] == j * cfg.stride and used[-1] == j * cfg.stride + cfg.left_context
    with torch.no_grad():
        # the band is a ring: rotating the electrodes rotates the features (circular padding)
        torch.testing.assert_close(net.features(torch.roll(x, 3, dims=1)), torch.roll(net.features(x), 3, dims=2))
        y = net(x)
    assert tuple(y.shape) == (1, 20, length - cfg.left_context)
    full = SensingDynamicsConfig.full()
    assert full.left_context == 62 + 54 * 32 == 1790  # the event search (63 samples) and 55 frames of 32 samples: TDS's context
    with pytest.raises(ValueError, match="left context"):
        net(torch.randn(1, 16, cfg.left_context, dtype=torch.float64))


def test_vemg2pose_rolls_out_from_the_initial_pose():
    from e2t.models.vemg2pose import StatefulConfig, StatefulPose

    torch.manual_seed(0)
    m = StatefulPose(16, 20, StatefulConfig.small()).eval()
    x = torch.randn(2, 16, m.left_context + 400)
    init = torch.randn(2, 20)
    with torch.no_grad():
        for p in m.head.parameters():
            p.zero_()  # no velocity: the pose stays where it started
        torch.testing.assert_close(m(x, init), init[:, :, None].expand(-1, -1, 400))
        m.head[1].bias.fill_(1.0)  # a constant velocity of 0.01 a step: 50 steps a second
        y = m(x, init)
    steps = round(400 / 2000 * 50)  # 10 steps, interpolated onto the 400 samples
    torch.testing.assert_close(y[..., 0], init + 0.01)
    torch.testing.assert_close(y[..., -1], init + 0.01 * steps)
    with pytest.raises(ValueError, match="initial"):
        m(x)
    # the regression configuration: positions for num_position_steps, then velocities
    cfg = StatefulConfig(tds=StatefulConfig.small().tds, hidden=8, layers=1, provide_initial_pose=False, num_position_steps=200)
    r = StatefulPose(16, 3, cfg).eval()
    with torch.no_grad():
        r.head[1].weight.zero_()
        r.head[1].bias.copy_(torch.tensor([1.0, 2.0, 3.0, 10.0, 10.0, 10.0]))  # positions, velocities (x 0.01)
        z = r(torch.randn(1, 16, r.left_context + 2000), None)  # 50 steps, the first 5 positions
    ramp = torch.tensor([0.01, 0.02, 0.03])
    torch.testing.assert_close(z[0, :, 0], ramp)
    torch.testing.assert_close(z[0, :, -1], ramp + 0.1 * 45)
    with pytest.raises(ValueError, match="poses"):
        build("vemg2pose-small", tasks.task("emg2tendon"))


class _Integrating(torch.utils.data.Dataset):
    """EMG-like noise whose per-channel amplitude varies slowly; the pose moves at a
    speed set by a fixed mix of the amplitudes (a task for a velocity decoder)."""

    def __init__(self, n, length, left):
        g = np.random.default_rng(0)
        t = np.arange(left + length) / 2000.0
        amp = 1.0 + 0.8 * np.sin(2 * np.pi * g.uniform(1, 4, (n, 16, 1)) * t + g.uniform(0, 6.3, (n, 16, 1)))
        self.x = (amp * g.standard_normal((n, 16, t.size))).astype(np.float32)
        w = np.random.default_rng(99).normal(size=(20, 16)) / 4
        self.y = (np.cumsum(np.einsum("oc,nct->not", w, amp), axis=-1) / 1000.0).astype(np.float32)
        self.m = np.ones((n, t.size), bool)

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"emg": self.x[i], "joint_angles": self.y[i], "no_ik_failure": self.m[i]}


def test_vemg2pose_learns_through_lightning():
    import lightning as L

    torch.manual_seed(0)
    model = build("vemg2pose-small", tasks.task("emg2pose"))
    LitRegressor, _ = lit_classes()
    module = LitRegressor(model, "emg2pose", lr=1e-2, rotation=False)
    dl = torch.utils.data.DataLoader(_Integrating(16, 640, model.left_context), batch_size=4, shuffle=True, generator=torch.Generator().manual_seed(0))
    L.Trainer(max_steps=40, accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False).fit(module, dl)
    losses = [float(v) for v in module.step_losses]
    assert len(losses) == 40 and np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3])


def test_descriptions_round_trip():
    for name, t in (("sensingdynamics-small", "tendon2pose"), ("vemg2pose-small", "emg2pose"), ("vemg2pose-regression", "tendon2pose")):
        m = build(name, tasks.task(t))
        again = from_description(describe(m))
        again.load_state_dict(m.state_dict())
        assert type(again) is type(m) and again.config == m.config


# ---------------------------------------------------------------------------
# augmentation and sharding


def test_rotation_is_a_roll_by_minus_one_zero_or_one():
    x = torch.randn(64, 16, 5)
    g = torch.Generator().manual_seed(1)
    from e2t.models.augment import rotate_electrodes

    y = rotate_electrodes(x, g)
    shifts = torch.randint(-1, 2, (64,), generator=torch.Generator().manual_seed(1))
    for i in range(64):
        torch.testing.assert_close(y[i], torch.roll(x[i], int(shifts[i]), dims=0))
    assert set(shifts.tolist()) == {-1, 0, 1}


class _Windows:
    jitter, epoch = False, 0

    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n


def test_epoch_sampler_shards_windows_by_rank():
    ds = _Windows(10)
    shards = []
    for rank in range(3):
        s = EpochSampler(ds, shuffle=True, seed=5, rank=rank, world=3)
        s.set_epoch(2)
        shards.append([i for _, i in s])
        assert len(s) == 4 and all(e == 2 for e, _ in s)
    flat = sum(shards, [])
    assert len(flat) == 12 and set(flat) == set(range(10))  # every window, two repeated to even the ranks
    s = EpochSampler(ds, shuffle=True, seed=5)
    s.set_epoch(2)
    again = [i for _, i in s]
    assert sorted(again) == list(range(10)) and again == [i for _, i in s]
    s.set_epoch(3)
    assert [i for _, i in s] != again  # a new order each epoch


# ---------------------------------------------------------------------------
# through a store


def test_resumed_run_repeats_the_uninterrupted_one(store, tmp_path):
    kw = dict(network="sensingdynamics-small", seed=3, **TINY)  # dropout, batch norm, jitter, rotation
    whole = fit(store, "emg2pose", epochs=3, run_dir=tmp_path / "a", **kw)
    first = fit(store, "emg2pose", epochs=2, run_dir=tmp_path / "b", **kw)
    k = len(first.losses)
    assert 0 < k < len(whole.losses) and first.losses == whole.losses[:k]
    rest = fit(store, "emg2pose", epochs=3, run_dir=tmp_path / "b", resume=first.last_path, **kw)
    np.testing.assert_allclose(rest.losses, whole.losses[k:], rtol=1e-6)
    with pytest.raises(TrainError, match="no checkpoint"):
        fit(store, "emg2pose", epochs=1, run_dir=tmp_path / "c", resume=tmp_path / "missing.ckpt", **kw)


def test_lightning_and_plain_scores_agree(store, tmp_path):
    res = fit(store, "tendon2pose", network="vemg2pose-small", epochs=2, run_dir=tmp_path / "run", **TINY)
    assert res.best_path and res.last_path and res.best_val_loss is not None
    assert (tmp_path / "run" / "csv").is_dir() and (tmp_path / "run" / "tensorboard").is_dir()
    _, lit = score(res.best_path, store, split="test", generalization="user", window=1000)
    model, name = load(res.best_path)  # Lightning's checkpoint, read without Lightning
    assert name == "tendon2pose"
    _, plain = evaluate(model, store, name, split="test", generalization="user", window=1000)
    assert lit["angle_mae_deg"] == pytest.approx(plain["angle_mae_deg"], rel=1e-6)
    # the returned model is the best checkpoint's, and an e2t checkpoint of it loads the same
    pt = save(res, tmp_path / "m.pt")
    again, meta = load_checkpoint(pt)
    assert meta["format"] == "e2t-model/2" and meta["name"] == "vemg2pose-small" and meta["recipe"]["val_window"] == 1000
    x, init = torch.randn(1, 39, model.left_context + 300), torch.randn(1, 20)
    with torch.no_grad():
        torch.testing.assert_close(again(x, init), model(x, init))
        torch.testing.assert_close(res.model(x, init), model(x, init))


def test_old_checkpoints_still_load(tmp_path):
    m = build("tds-small", tasks.task("emg2pose")).eval()
    path = tmp_path / "old.pt"
    torch.save({"format": "e2t-model/1", "task": "emg2pose", "network": describe(m), "state": m.state_dict()}, path)
    again, name = load(path)
    x = torch.randn(1, 16, m.left_context + 100)
    with torch.no_grad():
        torch.testing.assert_close(again(x), m(x))
    torch.save({"format": "something/9"}, tmp_path / "other.pt")
    with pytest.raises(TrainError, match="other.pt"):
        load(tmp_path / "other.pt")


def test_cli_list_config_and_resume(store, tmp_path, capsys):
    from e2t.cli import main

    assert main(["train", "--list"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    nets = ("tds", "neuropose", "sensingdynamics")
    assert set(listed) == {f"{t}-{n}" for t in tasks.TASKS for n in nets} | {f"{t}-vemg2pose{v}" for t in ("emg2pose", "tendon2pose") for v in ("", "-regression")}
    assert experiment("emg2pose-vemg2pose-regression")["grad_clip"] == 0.0  # regression_vemg2pose: no clipping
    assert experiment("emg2pose-vemg2pose")["window"] == 10000  # emg2pose's 11,790 less the context
    ck = tmp_path / "pose.pt"
    import torch

    mine = torch.get_num_threads()
    args = ["train", str(store), "--config", "emg2pose-neuropose", "--network", "neuropose-small", "--window", "640", "--val-window", "1000", "--batch-size", "2", "--epochs", "1",
            "--threads", "1", "-o", str(ck), "--quiet"]  # fmt: skip
    assert main(args) == 0
    assert "emg2pose: neuropose-small" in capsys.readouterr().out
    _, meta = load_checkpoint(ck)
    assert meta["recipe"]["grad_clip"] == 0.0 and meta["recipe"]["window"] == 640  # the config's, then the flags
    assert meta["recipe"]["threads"] == 1 and torch.get_num_threads() == mine  # the count trained on, recorded; the caller's given back
    assert (tmp_path / "pose.run" / "checkpoints" / "last.ckpt").is_file()
    assert main(args[:-3] + ["--epochs", "2", "--resume", "-o", str(ck), "--quiet"]) == 0
    assert "2 epoch(s)" in capsys.readouterr().out
    assert main(["train", str(store), "--config", "nothing-here", "--quiet"]) == 2
    assert "unknown experiment" in capsys.readouterr().err
    assert main(["train", str(store), "--task", "emg2tendon", "--network", "vemg2pose-small", "--quiet"]) == 2
    assert "predicts poses" in capsys.readouterr().err


def test_evaluate_simulate_needs_the_simulation(store, tmp_path, monkeypatch, capsys):
    from e2t.cli import main

    m = build("tds-small", tasks.task("emg2tendon"))
    pt = save(m, tmp_path / "e2t.pt", "emg2tendon")
    monkeypatch.setitem(sys.modules, "e2t.learn.sim_eval", None)  # as without it
    assert main(["evaluate", str(store), str(pt), "--simulate", "--window", "1000"]) == 2
    assert "needs e2t.tendon.simulate" in capsys.readouterr().err
    pose = save(build("tds-small", tasks.task("emg2pose")), tmp_path / "pose.pt", "emg2pose")
    assert main(["evaluate", str(store), str(pose), "--simulate"]) == 2
    assert "emg2tendon model" in capsys.readouterr().err


def test_gpu_check_runs_on_the_cpu(store, synth_dir, tmp_path):
    import os
    import shutil
    import subprocess
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "bench" / "gpu_check.sh"
    shutil.copytree(synth_dir, tmp_path / "data" / "src")  # the store it would make, made already
    shutil.copytree(store, tmp_path / "data" / "store.zarr")
    env = {**os.environ, "PYTHON": sys.executable, "DATA": str(tmp_path / "data"), "NETWORKS": "tds-small,vemg2pose-small", "STEPS": "2"}
    r = subprocess.run(["bash", str(script), "--cpu"], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [line.split("|") for line in r.stdout.splitlines() if line.startswith("| emg2") or line.startswith("| tendon2")]
    got = {(c[1].strip(), c[2].strip()) for c in rows}
    assert got == {(t, n) for t in ("emg2pose", "emg2tendon", "tendon2pose") for n in ("tds-small", "vemg2pose-small")} - {("emg2tendon", "vemg2pose-small")}
    for c in rows:
        assert float(c[3]) > 0 and float(c[4]) > 0 and 0 <= float(c[5].strip().rstrip("%")) <= 100  # steps/s, windows/s, loader share
    env["NETWORKS"] = "no-such-network"
    r = subprocess.run(["bash", str(script), "--cpu"], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode != 0 and "FAILED" in r.stdout
