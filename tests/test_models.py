"""Benchmark tasks and metrics (numpy, against direct formulas), the TDS network
(receptive field against autograd), training and evaluation from a store."""

from __future__ import annotations

import numpy as np
import pytest

from e2t.learn import tasks
from e2t.convert.driver import convert
from e2t.store import open_store


def _case(seed=0, n=6, c=20, t=50):
    rng = np.random.default_rng(seed)
    pred, target = rng.normal(size=(n, c, t)), rng.normal(size=(n, c, t))
    mask = rng.random((n, t)) > 0.3
    mask[0] = False  # a window with nothing valid
    return pred, target, mask


def test_metrics_are_the_direct_formulas():
    pred, target, mask = _case()
    users = ["a", "a", "b", "b", "c", "c"]
    sums = tasks.window_sums("emg2pose", pred, target, mask)
    err = (pred - target).transpose(0, 2, 1)[mask]  # (valid samples, joints)
    assert tasks.scores("emg2pose", sums)["angle_mae_deg"] == pytest.approx(np.degrees(np.abs(err).mean()), rel=1e-12)
    s = tasks.scores("emg2tendon", tasks.window_sums("emg2tendon", pred, target, mask))
    assert s["rmse"] == pytest.approx(np.sqrt((err**2).mean()), rel=1e-12)
    assert s["mae"] == pytest.approx(np.abs(err).mean(), rel=1e-12)
    per_user, summary = tasks.report("emg2pose", users, sums)
    direct = []
    for u in ("a", "b", "c"):
        sel = np.array(users) == u
        e = (pred[sel] - target[sel]).transpose(0, 2, 1)[mask[sel]]
        direct.append(np.degrees(np.abs(e).mean()))
    assert per_user["user"].to_list() == ["a", "b", "c"] and per_user["windows"].to_list() == [2, 2, 2]
    np.testing.assert_allclose(per_user["angle_mae_deg"].to_numpy(), direct, rtol=1e-12)
    assert summary["angle_mae_deg"] == pytest.approx(np.mean(direct)) and summary["angle_mae_deg_std"] == pytest.approx(np.std(direct))
    assert summary["pooled_angle_mae_deg"] == pytest.approx(np.degrees(np.abs(err).mean()))
    nan_outside = np.where(mask[:, None, :], target, np.nan)  # masked-out samples do not count, even NaN
    assert tasks.scores("emg2pose", tasks.window_sums("emg2pose", pred, nan_outside, mask)) == tasks.scores("emg2pose", sums)
    # a constant offset of 0.1 rad everywhere is 5.73 degrees, whatever the mask
    assert tasks.scores("emg2pose", tasks.window_sums("emg2pose", target + 0.1, target, mask))["angle_mae_deg"] == pytest.approx(np.degrees(0.1))
    with pytest.raises(ValueError, match="mask"):
        tasks.window_sums("emg2pose", pred, target, mask[:, :-1])
    with pytest.raises(ValueError, match="unknown task"):
        tasks.task("emg2nothing")


def test_tasks_name_loader_fields():
    from e2t.loader import FIELDS

    for t in tasks.TASKS.values():
        assert {t.input, t.target, t.mask} <= set(FIELDS)


# ---------------------------------------------------------------------------
# the network


@pytest.mark.parametrize("which", ["small", "emg2pose"])
def test_left_context_is_the_receptive_field(which):
    torch = pytest.importorskip("torch")
    from e2t.models.tds import TdsConfig, TdsNetwork

    cfg = getattr(TdsConfig, which)()
    torch.manual_seed(0)
    net = TdsNetwork(16, cfg).double().eval()  # eval: batch norm (the small network's) is then per channel, as in use
    length = cfg.left_context + 5 * cfg.stride + 7
    x = torch.randn(1, 16, length, dtype=torch.float64, requires_grad=True)
    y = net(x)
    assert y.shape[-1] == 6  # frames: (length - left_context - 1) // stride + 1
    for j in (0, 3, 5):
        (g,) = torch.autograd.grad(y[0, :, j].sum(), x, retain_graph=True)
        used = np.flatnonzero(g.abs().sum(dim=1)[0].numpy() > 0)
        # frame j sees exactly the left_context + 1 samples ending at its own sample
        assert used[0] == j * cfg.stride and used[-1] == j * cfg.stride + cfg.left_context, (j, used[0], used[-1])
    if which == "emg2pose":
        assert cfg.left_context == 1790 and cfg.stride == 80 and net.out_features == 64  # emg2pose's figures
        assert cfg.norm == "layer" and not any(isinstance(m, torch.nn.BatchNorm1d) for m in net.modules())
    else:
        assert (cfg.left_context, cfg.stride, cfg.norm) == (750, 40, "batch")
        assert sum(isinstance(m, torch.nn.BatchNorm1d) for m in net.modules()) == 3  # the three strided convolutions


def test_tds_norm_is_checked_and_round_trips():
    pytest.importorskip("torch")
    import dataclasses

    from e2t.models.tds import TdsConfig, TdsNetwork

    cfg = TdsConfig.small()
    assert TdsConfig.from_dict(cfg.to_dict()) == cfg
    old = cfg.to_dict()
    del old["norm"]  # a checkpoint written before the field: emg2pose's layer norm
    assert TdsConfig.from_dict(old).norm == "layer"
    with pytest.raises(ValueError, match="norm must be one of 'layer', 'batch', got 'group'"):
        TdsNetwork(16, dataclasses.replace(cfg, norm="group"))


def test_regressor_shapes_bounds_and_errors():
    torch = pytest.importorskip("torch")
    from e2t.models.tds import Regressor, TdsConfig

    r = Regressor(16, 39, TdsConfig.small(), bounded=True)
    with torch.no_grad():
        y = r(torch.randn(3, 16, r.left_context + 1234))
    assert tuple(y.shape) == (3, 39, 1234) and float(y.min()) >= 0 and float(y.max()) <= 1
    with pytest.raises(ValueError, match="left context"):
        r(torch.randn(1, 16, r.left_context))


# ---------------------------------------------------------------------------
# training and evaluation from a store


@pytest.fixture(scope="module")
def model_store(synth_dir, tmp_path_factory):
    dst = tmp_path_factory.mktemp("models") / "store.zarr"
    assert convert(synth_dir, dst, workers=0, progress=False).failed == 0
    return dst


def test_neuropose_keeps_the_window_and_pads_channels():
    torch = pytest.importorskip("torch")
    from e2t.models.neuropose import NeuroPose, NeuroPoseConfig

    cfg = NeuroPoseConfig.emg2pose()
    assert (cfg.time_pool, cfg.channel_pool, cfg.channel_gain) == (320, 16, 32)  # emg2pose's figures
    torch.manual_seed(0)
    m = NeuroPose(39, 20, NeuroPoseConfig.small()).eval()  # 39 controls: padded to 48 channels
    assert m.padded_channels == 48
    for bn in (b for b in m.modules() if isinstance(b, torch.nn.BatchNorm2d)):
        torch.nn.init.constant_(bn.bias, 1.0)  # untrained, the last ReLU may be dead everywhere: wake it
    with torch.no_grad():
        x = torch.randn(2, 39, 1000)  # not a multiple of 320
        frames = []
        hook = m.linear.register_forward_hook(lambda mod, inp, out: frames.append(out))
        y = m(x)
        hook.remove()
        assert tuple(y.shape) == (2, 20, 1000)
        # as emg2pose's: the pooling rounds down (1000 samples: 3 x 320 frames), stretched over the window
        from e2t.models import align_predictions

        assert frames[0].shape[1] == 960
        torch.testing.assert_close(y, align_predictions(frames[0].transpose(1, 2), 1000))
        # a window shorter than the pooling is zero-padded to it, the output cropped
        short = torch.zeros(2, 39, 320)
        short[..., :200] = x[..., :200]
        torch.testing.assert_close(m(x[..., :200]), m(short)[..., :200])
        assert not torch.equal(m(x[..., :640])[..., :320], y[..., :320])  # later samples matter
    with pytest.raises(ValueError, match="input channels"):
        m(torch.randn(1, 16, 320))
    # its explicitly padded convolution is PyTorch's own padding="same"
    import warnings

    from e2t.models.neuropose import _SameConv2d

    for kernel in ((3, 2), (3, 3), (4, 2)):
        mine = _SameConv2d(3, 5, kernel)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # PyTorch warns that it copies for even kernels
            ref = torch.nn.Conv2d(3, 5, kernel, padding="same")
            ref.load_state_dict(mine.state_dict())
            x = torch.randn(2, 3, 17, 8)
            torch.testing.assert_close(mine(x), ref(x))


@pytest.mark.parametrize("network", ["tds-small", "neuropose-small", "sensingdynamics-small"])
def test_fit_learns_and_evaluate_scores_per_user(network, model_store, tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("lightning")
    from e2t.errors import TrainError
    from e2t.learn.checkpoint import load, save
    from e2t.learn.evaluate import evaluate
    from e2t.learn.fit import fit
    from e2t.models import build

    st = open_store(model_store)
    split = st.manifest["split"].mode()[0]
    # from PyTorch's initialisation (a sigmoid at 0.5, far from the controls' 0.04), so that the loss has far to fall and
    # the untrained model below is where training started (the mean start is tested on its own below)
    res = fit(model_store, "emg2tendon", network=network, split=split, window=1000, val_split=None, epochs=40, batch_size=4, lr=3e-3, output_init="default", progress=False)
    assert len(res.losses) >= 40 and np.isfinite(res.losses).all()
    assert np.mean(res.losses[-5:]) < 0.5 * np.mean(res.losses[:3])
    per_user, summary = evaluate(res.model, model_store, "emg2tendon", split=split, window=1000)
    torch.manual_seed(0)
    untrained = build(network, tasks.task("emg2tendon")).eval()
    _, before = evaluate(untrained, model_store, "emg2tendon", split=split, window=1000)
    assert summary["pooled_rmse"] < 0.7 * before["pooled_rmse"]
    users = set(st.manifest.filter(st.manifest["split"] == split)["user"])
    assert set(per_user["user"]) <= users and per_user["windows"].sum() > 0
    # a checkpoint gives the same model back
    path = save(res, tmp_path / "m.pt")
    again, name = load(path)
    assert name == "emg2tendon"
    x = torch.randn(2, 16, again.left_context + 500)
    with torch.no_grad():
        np.testing.assert_array_equal(again(x).numpy(), res.model(x).numpy())
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(TrainError, match="bad.pt"):
        load(tmp_path / "bad.pt")


def test_cli_train_and_evaluate(model_store, tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("lightning")
    from e2t.cli import main

    split = open_store(model_store).manifest["split"].mode()[0]
    ck = tmp_path / "pose.pt"
    assert main(["train", str(model_store), "--task", "tendon2pose", "--network", "tds-small", "--split", split, "--window", "800", "--val-window", "800", "--epochs", "2", "--batch-size", "4", "-o", str(ck), "--quiet"]) == 0
    assert ck.exists() and "tendon2pose: tds-small" in capsys.readouterr().out
    assert main(["evaluate", str(model_store), str(ck), "--split", split, "--window", "800"]) == 0
    out = capsys.readouterr().out
    assert "angle_mae_deg" in out and f"tendon2pose on {split}" in out
    assert main(["train", str(model_store), "--split", split, "--window", "100000", "--network", "tds-small", "-o", str(ck), "--quiet"]) == 2
    assert "no windows" in capsys.readouterr().err


def test_without_torch_a_clear_error(model_store, monkeypatch, capsys):
    import sys

    from e2t.errors import TrainError
    from e2t.learn.fit import fit
    from e2t.cli import main

    monkeypatch.setitem(sys.modules, "torch", None)  # import torch now fails, as without it
    with pytest.raises(TrainError, match="PyTorch"):
        fit(model_store, "emg2pose")
    assert main(["train", str(model_store), "--quiet"]) == 2
    assert "pip install torch" in capsys.readouterr().err


def test_two_step_regression(model_store, tmp_path, capsys):
    torch = pytest.importorskip("torch")
    pytest.importorskip("lightning")
    from e2t.learn.checkpoint import save
    from e2t.learn.evaluate import evaluate, two_step
    from e2t.learn.fit import fit
    from e2t.cli import main
    from e2t.loader import WindowDataset

    split = open_store(model_store).manifest["split"].mode()[0]
    a = fit(model_store, "emg2tendon", network="tds-small", split=split, window=800, val_split=None, epochs=3, batch_size=4, progress=False)
    b = fit(model_store, "tendon2pose", network="neuropose-small", split=split, window=800, val_split=None, epochs=3, batch_size=4, progress=False)
    both = two_step(a.model, b.model)
    assert both.left_context == a.model.left_context + b.model.left_context
    per_user, summary = evaluate(both, model_store, "emg2pose", split=split, window=960)
    # the same by hand: windows of both contexts and the target, the whole span valid, stepping by the target (emg2pose's
    # test windows: the scored samples tile the runs), the second network on the first's output
    ds = WindowDataset(model_store, split, window=960 + both.left_context, stride=960, fields=("emg", "joint_angles", "no_ik_failure"))
    b_ = ds.read_batch(range(len(ds)))
    with torch.no_grad():
        pred = b.model(a.model(torch.from_numpy(b_["emg"]))).numpy()
    sums = tasks.window_sums("emg2pose", pred, b_["joint_angles"][..., both.left_context :], b_["no_ik_failure"][..., both.left_context :])
    assert summary["pooled_angle_mae_deg"] == pytest.approx(tasks.scores("emg2pose", sums)["angle_mae_deg"], rel=1e-6)
    pa, pb = save(a, tmp_path / "a.pt"), save(b, tmp_path / "b.pt")
    assert main(["evaluate", str(model_store), str(pa), str(pb), "--split", split, "--window", "960"]) == 0
    assert f"emg2pose on {split}" in capsys.readouterr().out
    assert main(["evaluate", str(model_store), str(pb), str(pa), "--split", split]) == 2
    assert "emg2tendon model and a tendon2pose model" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# the paper's rows: emg2pose's experiments, counted from emg2pose's own definitions


def _emg2pose_tds_count() -> int:
    """emg2pose's TdsNetwork (`config/network/tds.yaml`, `emg2pose/networks.py`), counted
    layer by layer from its definition: Conv1dBlock = Conv1d + LayerNorm; TdsStage = a
    Conv1dBlock, per block a TDSConv2dBlock (Conv2d (c, c, (1, k)) + LayerNorm(c w)) and a
    TDSFullyConnectedBlock (two Linear(C, C) + LayerNorm(C)), then an optional Linear."""

    def conv1d_block(cin, cout, k):
        return cin * cout * k + cout + 2 * cout

    total = conv1d_block(16, 256, 11) + conv1d_block(256, 256, 5)
    for k_in, blocks, c, w, k, out in ((17, 2, 16, 16, 9, None), (9, 2, 16, 16, 5, 64)):
        C = c * w
        total += conv1d_block(256, C, k_in)
        total += blocks * ((c * c * k + c + 2 * C) + (2 * (C * C + C) + 2 * C))
        if out is not None:
            total += C * out + out
    return total


def _mlp(sizes, layer_norm):
    n = 0
    for a, b in zip(sizes[:-1], sizes[1:]):
        n += a * b + b
    if layer_norm:
        n += sum(2 * h for h in sizes[1:-1])
    return n


def _lstm(n_in, hidden, layers, n_out):
    n = sum(4 * ((n_in if i == 0 else hidden) * hidden + hidden * hidden + 2 * hidden) for i in range(layers))  # weights and both biases
    return n + hidden * n_out + n_out  # SequentialLSTM's mlp_out


def _emg2pose_neuropose_count() -> int:
    """emg2pose's NeuroPose (`config/network/neuropose.yaml`): Conv2d (kernel 3 x 2) +
    BatchNorm2d per encoder, residual and decoder convolution, then Linear(32, 20)."""

    def conv(cin, cout):
        return cin * cout * 3 * 2 + cout + 2 * cout

    enc = conv(1, 32) + conv(32, 128) + conv(128, 256)
    res = 5 * 3 * conv(256, 256)
    dec = conv(256, 128) + conv(128, 32) + conv(32, 1)
    return enc + res + dec + 32 * 20 + 20


def test_rows_build_from_emg2pose_configs_with_its_parameter_counts():
    pytest.importorskip("torch")
    from e2t.models import build, count_parameters, emg2pose_config, needs_initial_pose

    pose = tasks.task("emg2pose")
    tds = _emg2pose_tds_count()
    expected = {
        "tds": ("regression_emg2pose", tds + _mlp((84, 512, 512, 20), True)),
        "tds-tracking": ("tracking_emg2pose", tds + _mlp((84, 512, 512, 20), True)),
        "vemg2pose-regression": ("regression_vemg2pose", tds + _lstm(84, 512, 2, 40)),
        "vemg2pose": ("tracking_vemg2pose", tds + _lstm(84, 512, 2, 20)),
        "neuropose": ("regression_neuropose", _emg2pose_neuropose_count()),
    }
    for name, (config, count) in expected.items():
        m = build(name, pose)
        assert emg2pose_config(name) == config and count_parameters(m) == count, (name, count_parameters(m), count)
        assert bool(getattr(m, "needs_initial_pose", False)) == needs_initial_pose(name) == config.startswith("tracking")
    assert build("tds", pose).left_context == build("vemg2pose-regression", pose).left_context == 1790
    assert emg2pose_config("sensingdynamics") is None and emg2pose_config("tds-small") == "regression_emg2pose"


def test_regression_emg2pose_decoder_is_fed_its_previous_output():
    torch = pytest.importorskip("torch")
    from e2t.models import build

    torch.manual_seed(0)
    m = build("tds-small", tasks.task("emg2pose")).eval()
    assert not m.needs_initial_pose and m.config.decoder == "mlp" and not m.config.predict_vel
    x = torch.randn(2, 16, m.left_context + 2000)  # 1 s: 50 rollout steps
    last = m.head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.arange(20, dtype=torch.float32))
        # a constant decoder output is a constant pose: 0.01 x the bias (positions, not velocities)
        torch.testing.assert_close(m(x), (0.01 * torch.arange(20.0))[None, :, None].expand(2, -1, 2000))
        # the previous pose is an input: changing how the decoder reads it changes the rollout
        last.weight.normal_()
        a = m(x)
        first = m.head[0]
        first.weight[:, -20:] += 1.0  # the state's columns of the first layer
        assert not torch.allclose(m(x)[..., 100:], a[..., 100:])
    c = build("tds-small", tasks.task("emg2tendon")).eval()  # controls: through a sigmoid, fed back
    with torch.no_grad():
        y = c(torch.randn(1, 16, c.left_context + 500))
    assert tuple(y.shape) == (1, 39, 500) and float(y.min()) > 0 and float(y.max()) < 1


@pytest.mark.parametrize("network", ["tds-small", "vemg2pose-regression-small"])
def test_scaled_decoders_start_at_a_given_mean(network):
    torch = pytest.importorskip("torch")
    from e2t.models import build

    torch.manual_seed(0)
    mean = np.linspace(-0.6, 1.2, 20)
    m = build(network, tasks.task("emg2pose")).eval()
    x = torch.randn(2, 16, m.left_context + 1000)
    with torch.no_grad():
        before = m(x)[..., :200].numpy()  # the first 100 ms: positions in both decoders
        m.init_output(mean)
        after = m(x)[..., :200].numpy()
    # PyTorch's initialisation starts near 0 (0.01 x the layer's O(1) outputs); now near the mean
    assert np.abs(before).max() < 0.1 and np.abs(before - mean[:, None]).max() > 1.0
    assert np.abs(after - mean[:, None]).max() < 0.1
    with pytest.raises(ValueError, match="19 values"):
        m.init_output(mean[:19])
    for name in ("vemg2pose-small", "neuropose-small", "sensingdynamics-small", "tds-linear-small"):  # velocities; unscaled poses
        other = build(name, tasks.task("emg2pose"))
        assert not other.starts_at_mean
        with pytest.raises(ValueError, match="no positions"):
            other.init_output(mean)


@pytest.mark.parametrize("network", ["tds-small", "neuropose-small", "sensingdynamics-small", "tds-linear-small"])
def test_bounded_networks_start_at_the_mean_controls(network):
    torch = pytest.importorskip("torch")
    from e2t.models import MEAN_CLIP, build

    torch.manual_seed(0)
    m = build(network, tasks.task("emg2tendon")).eval()
    assert m.starts_at_mean
    mean = np.linspace(0.0, 0.3, 39)  # a control that is always 0 starts at MEAN_CLIP
    m.init_output(mean)
    with torch.no_grad():
        m._output_layer().weight.zero_()  # the outputs are then the bias's alone: sigmoid(logit(mean))
        y = m(torch.randn(2, 16, m.left_context + 700)).numpy()
    np.testing.assert_allclose(y, np.broadcast_to(np.clip(mean, MEAN_CLIP, 1 - MEAN_CLIP)[None, :, None], y.shape), rtol=1e-5, atol=1e-7)


def test_fit_starts_a_scaled_decoder_at_the_training_mean(model_store):
    torch = pytest.importorskip("torch")
    pytest.importorskip("lightning")
    from e2t.errors import TrainError
    from e2t.learn.data import training_mean
    from e2t.learn.fit import fit

    st = open_store(model_store)
    split = st.manifest["split"].mode()[0]
    mean = training_mean(model_store, "joint_angles", split)
    assert np.abs(mean).max() > 0.3  # a mean that 0 is far from
    # over some sessions: those spread evenly through the sorted names, pooled over their valid samples
    names = sorted(st.sessions(split=split))
    assert len(names) >= 3
    some = [names[0], names[int(np.round((len(names) - 1) / 2))], names[-1]]
    x = np.concatenate([np.asarray(st.session(n).joint_angles[:])[np.asarray(st.session(n).ik_valid[:], dtype=bool)] for n in some])
    np.testing.assert_allclose(training_mean(model_store, "joint_angles", split, sessions=3), x.astype(np.float64).mean(axis=0), rtol=1e-10)
    np.testing.assert_array_equal(training_mean(model_store, "joint_angles", split, sessions=len(names) + 5), mean)
    x = torch.randn(1, 16, 3000)
    got = {}
    for init in ("mean", "default"):  # lr 0: the model as initialised
        res = fit(model_store, "emg2pose", network="tds-small", split=split, val_split=None, window=600, batch_size=2, lr=0.0, max_steps=1, output_init=init, progress=False)
        assert res.recipe["output_init"] == init
        with torch.no_grad():
            got[init] = res.model(x[..., : res.model.left_context + 400]).numpy()[0]
    assert np.abs(got["mean"] - mean[:, None]).max() < 0.1
    assert np.abs(got["default"] - mean[:, None]).max() > 0.25
    with pytest.raises(TrainError, match="output_init"):
        fit(model_store, "emg2pose", network="tds-small", split=split, val_split=None, output_init="zeros", progress=False)


def _fake_hand(tmp_path, seed=0):
    """A hand-model JSON in an emg2pose-checkout layout, with random geometry."""
    import json

    from e2t.hand.umetrack import HAND_MODEL_RELPATH

    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    doc = {"joint_rotation_axes": axes.tolist(), "joint_rest_positions": (rng.normal(size=(20, 3)) * 30).tolist(), "landmark_rest_positions": (rng.normal(size=(21, 3)) * 60).tolist()}
    path = tmp_path / "emg2pose" / HAND_MODEL_RELPATH
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(doc))
    return tmp_path / "emg2pose"


def test_torch_fingertips_are_umetracks_forward_kinematics(tmp_path):
    torch = pytest.importorskip("torch")
    from e2t.hand.umetrack import fingertips_torch, load_hand_model

    hand = load_hand_model(_fake_hand(tmp_path))
    q = np.random.default_rng(1).uniform(-1.5, 1.5, (7, 20))
    want = hand.points(q)[:, :, 3]  # e2t's numpy forward kinematics: (N, digit, xyz)
    qt = torch.tensor(q, requires_grad=True)
    got = fingertips_torch(hand, qt)
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=1e-10, atol=1e-9)
    got.sum().backward()  # differentiable
    assert qt.grad is not None and float(qt.grad.abs().sum()) > 0
    q3 = torch.tensor(q.reshape(7, 1, 20).repeat(2, axis=1))  # any leading shape
    assert tuple(fingertips_torch(hand, q3).shape) == (7, 2, 5, 3)


@pytest.mark.skipif(not __import__("os").environ.get("E2T_EMG2POSE"), reason="E2T_EMG2POSE is not set: needs an emg2pose checkout (github.com/facebookresearch/emg2pose), whose UmeTrack hand model e2t does not ship (CC BY-NC)")
def test_torch_fingertips_on_umetracks_own_hand():
    import os

    torch = pytest.importorskip("torch")
    from e2t.hand.umetrack import fingertips_torch, load_hand_model

    hand = load_hand_model(os.environ["E2T_EMG2POSE"])
    q = np.random.default_rng(2).uniform(-0.5, 1.2, (11, 20))
    np.testing.assert_allclose(fingertips_torch(hand, torch.tensor(q)).numpy(), hand.points(q)[:, :, 3], rtol=1e-9, atol=1e-7)
    rest = fingertips_torch(hand, torch.zeros(1, 20, dtype=torch.float64))[0].numpy()
    np.testing.assert_allclose(rest, hand.tips, atol=1e-9)  # at rest the tips are the model's landmarks (mm)


def test_losses_as_emg2pose(tmp_path, monkeypatch):
    torch = pytest.importorskip("torch")
    from e2t.errors import TrainError
    from e2t.learn.losses import loss_for, task_loss
    from e2t.hand.umetrack import load_hand_model

    monkeypatch.delenv("E2T_EMG2POSE", raising=False)
    pose, ctrl = tasks.task("emg2pose"), tasks.task("emg2tendon")
    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(3, 20, 200, generator=g, dtype=torch.float64), torch.randn(3, 20, 200, generator=g, dtype=torch.float64)
    mask = torch.rand(3, 200, generator=g) > 0.2
    m = mask[:, None, :].expand(-1, 20, -1)
    l1 = (pred - target).abs()[m].mean()
    alone = loss_for(pose)  # no checkout: L1 alone, and it says so
    assert alone.hand is None and "L1 alone" in alone.note and "E2T_EMG2POSE" in alone.note
    torch.testing.assert_close(task_loss(torch, pose, pred, target, mask, alone).double(), l1)
    fake = _fake_hand(tmp_path)
    full = loss_for(pose, emg2pose=str(fake))
    hand = load_hand_model(fake)
    # the oracle: numpy forward kinematics on every 40th sample the mask keeps
    sl = slice(None, None, 40)
    keep = mask[:, sl].numpy()
    p = pred[:, :, sl].numpy().transpose(0, 2, 1)[keep]
    y = target[:, :, sl].numpy().transpose(0, 2, 1)[keep]
    fd = np.linalg.norm(hand.points(p)[:, :, 3] - hand.points(y)[:, :, 3], axis=-1).mean()
    got = float(task_loss(torch, pose, pred, target, mask, full))
    assert got == pytest.approx(float(l1) + 0.01 * fd, rel=1e-5) and fd > 1.0
    monkeypatch.setenv("E2T_EMG2POSE", str(fake))  # the environment names the checkout
    assert loss_for(pose).hand is not None and loss_for(pose, fingertip_weight=0).hand is None
    # controls: L1 by default, MSE on request
    c_pred, c_target = torch.rand(2, 39, 50, generator=g), torch.rand(2, 39, 50, generator=g)
    cm = torch.ones(2, 50, dtype=torch.bool)
    torch.testing.assert_close(task_loss(torch, ctrl, c_pred, c_target, cm, loss_for(ctrl)), (c_pred - c_target).abs().mean())
    torch.testing.assert_close(task_loss(torch, ctrl, c_pred, c_target, cm, loss_for(ctrl, control_loss="mse")), ((c_pred - c_target) ** 2).mean())
    with pytest.raises(TrainError, match="control_loss"):
        loss_for(ctrl, control_loss="huber")
    with pytest.raises(TrainError, match="hand model"):
        loss_for(pose, emg2pose=str(tmp_path / "nothing"))


def test_windows_span_only_valid_samples_context_included(model_store):
    pytest.importorskip("torch")
    from e2t.learn.data import dataset

    st = open_store(model_store)
    split = st.manifest["split"].mode()[0]
    left, window = 700, 900
    ds = dataset(st, tasks.task("emg2pose"), split, None, window, left, 0, jitter=False)
    for i in range(len(ds)):
        w = ds[i]
        s = st.session(w["session"])
        a = int(w["start"])
        assert w["emg"].shape[-1] == left + window
        assert np.asarray(s.ik_valid[a : a + left + window]).all()  # the whole span, context included
