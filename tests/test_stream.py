"""The streaming decoder (e2t.stream): equal to the offline model for every chunk size,
its latency, ONNX export, LSL end to end, replay with --simulate, the stream log."""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the streaming decoder needs PyTorch (the models extra)")

# LSL on this machine only: resolution on the loopback, no IPv6, no multicast beyond the machine
_LSL_CFG = Path(__import__("tempfile").gettempdir()) / f"e2t-lsl-test-{os.getpid()}.cfg"

from e2t.models import build  # noqa: E402
from e2t.stream import Decoder, offline_frames, offline_outputs  # noqa: E402
from e2t.errors import StreamError
from e2t.learn.tasks import task  # noqa: E402

CHUNKS = (1, 7, 20, 40, 1000)


def _model(name, task_name, seed=0):
    torch.manual_seed(seed)
    return _perturbed(build(name, task(task_name)).eval(), seed)


def _perturbed(m, seed):
    """Untrained LayerNorm/BatchNorm parameters are 1 and 0: perturb every parameter
    (and floating buffer: batch norm's statistics) so that no layer is an identity the
    test could not see through."""
    with torch.no_grad():
        g = torch.Generator().manual_seed(seed + 1)
        for p in m.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
        for b in m.buffers():
            if b.dtype.is_floating_point:
                b.add_(0.05 * torch.rand(b.shape, generator=g))
    return m


def _fwd(model, x, *more):
    with torch.inference_mode():
        return model(torch.from_numpy(np.ascontiguousarray(x.T))[None], *more)


def _stride20_model(name, task_name, seed=0):
    """A stateful decoder on the earlier small TDS (layer norm, stride 20: half a rollout
    step), perturbed as `_model`'s."""
    from e2t.models.tds import ConvSpec, StageSpec, TdsConfig
    from e2t.models.vemg2pose import StatefulConfig, StatefulPose

    tds = TdsConfig(convs=(ConvSpec(32, 11, 5), ConvSpec(32, 5, 2)), stages=(StageSpec(9, 2, 1, 4, 8, 5, out_channels=32),))
    base = StatefulConfig.emg2pose_regression_small() if name.startswith("tds") else StatefulConfig.regression_small()
    t = task(task_name)
    torch.manual_seed(seed)
    m = StatefulPose(t.in_channels, t.out_channels, dataclasses.replace(base, tds=tds), bounded=t.bounded).eval()
    assert m.net.stride == 20
    return _perturbed(m, seed)


def _input(model, n_extra, channels, seed=0):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((model.left_context + n_extra, channels)).astype(np.float32)


CASES = [
    ("tds-small", "emg2tendon"),  # e2t's tds: the MLP decoder fed its previous controls
    ("tds-linear-small", "emg2tendon"),
    ("sensingdynamics-small", "emg2tendon"),
    ("vemg2pose-small", "emg2pose"),  # the LSTM, started from the true pose
    ("vemg2pose-regression-small", "emg2pose"),  # positions then velocities
    ("tds-small", "emg2pose"),
    ("tds-linear-small", "tendon2pose"),
]


@pytest.mark.parametrize("name,task_name", CASES)
def test_equal_to_offline_for_every_chunk_size(name, task_name):
    t = task(task_name)
    m = _model(name, task_name)
    x = _input(m, 700, t.in_channels)
    init = np.random.default_rng(3).standard_normal(t.out_channels).astype(np.float32) if getattr(m, "needs_initial_pose", False) else None
    i_ref, v_ref = offline_outputs(m, x, 4, init)
    assert len(i_ref) > 150 and (i_ref % 4 == 0).all() and i_ref[0] >= m.left_context
    for chunk in CHUNKS:
        d = Decoder(m, task_name, initial_pose=init)
        o = d.run(x, chunk)
        n = len(i_ref) if chunk == 1 else min(len(o), len(i_ref))
        assert len(o) >= len(i_ref) - 1, (chunk, len(o), len(i_ref))
        np.testing.assert_array_equal(o.index[:n], i_ref[:n])
        np.testing.assert_allclose(o.values[:n], v_ref[:n], atol=1e-5, rtol=0, err_msg=f"chunk {chunk}")
        np.testing.assert_allclose(o.times, o.index / 2000.0)
    if t.bounded:
        assert (v_ref >= 0).all() and (v_ref <= 1).all()
    assert np.ptp(v_ref, axis=0).max() > 1e-3  # the outputs move: the comparison sees something


def test_two_layer_lstm_equals_offline():
    """The LSTM stepped layer by layer (as vemg2pose's two layers) gives the offline
    rollout of torch's LSTM module."""
    import dataclasses

    from e2t.models.vemg2pose import StatefulConfig, StatefulPose

    torch.manual_seed(0)
    m = StatefulPose(16, 20, dataclasses.replace(StatefulConfig.small(), layers=2)).eval()
    with torch.no_grad():
        for q in m.parameters():
            q.add_(0.1 * torch.randn(q.shape))
    x = _input(m, 700, 16)
    init = np.random.default_rng(3).standard_normal(20).astype(np.float32)
    i_ref, v_ref = offline_outputs(m, x, 4, init)
    for chunk in (1, 40):
        o = Decoder(m, "emg2pose", initial_pose=init).run(x, chunk)
        n = min(len(o), len(i_ref))
        assert n >= len(i_ref) - 1
        np.testing.assert_allclose(o.values[:n], v_ref[:n], atol=1e-5)
    assert np.ptp(v_ref, axis=0).max() > 1e-3


def test_frame_networks_offline_is_their_forward():
    """The oracle of the frame networks is their own forward pass on the whole input:
    the decoder's output at sample o is model(x)[o - left] (a window of left + S*m
    samples, on which the frames are brought to 2 kHz as emg2pose's align_predictions
    does: frame k at sample k*S + (S - 1) / 2), up to the last frame's own sample."""
    m = _model("tds-linear-small", "emg2tendon")
    S = m.net.stride
    x = _input(m, 40 * S, 16)  # left + S*m samples
    y = _fwd(m, x)[0].numpy().T
    o = Decoder(m, "emg2tendon").run(x, 13)
    np.testing.assert_allclose(o.values, y[o.index - m.left_context], atol=1e-5)
    last = m.left_context + 39 * S + (S - 1) // 2  # after it the window holds its last frame; the stream waits for the next
    assert list(o.index) == list(range(-(-m.left_context // 4) * 4, last + 1, 4))
    assert (np.abs(np.diff(o.values[:3], axis=0)) < 1e-7).all()  # before frame 0's place the outputs hold it, as emg2pose's


def test_stateful_rollout_matches_forward_where_grids_meet():
    """A StatefulPose's forward spreads its steps over the window; where the window is
    a whole number of rollout steps and the steps fall on the TDS frames (the small TDS:
    a stride of 40 samples, one step), its outputs are the streaming rollout's, every
    sample up to the last step's place; at the first output sample (step 0, frame 0)
    they agree on every window."""
    m = _model("tds-small", "emg2pose")
    assert m.net.stride == 40
    x = _input(m, 40 * 100, 16)
    y = _fwd(m, x)[0].numpy().T
    o = Decoder(m, "emg2pose", output_hz=2000).run(x, 40)
    assert o.index[0] == m.left_context and o.index[-1] == m.left_context + 40 * 99 + 19
    np.testing.assert_allclose(o.values, y[o.index - m.left_context], atol=1e-5)
    x = _input(m, 4001, 16)
    y = _fwd(m, x)[0].numpy().T
    o = Decoder(m, "emg2pose", output_hz=2000).run(x, 40)
    np.testing.assert_allclose(o.values[0], y[0], atol=1e-5)


def test_full_size_tds_emg2tendon():
    m = _model("tds", "emg2tendon")
    x = _input(m, 500, 16)
    i_ref, v_ref = offline_outputs(m, x, 4)
    for chunk in (7, 40):
        o = Decoder(m, "emg2tendon").run(x, chunk)
        n = min(len(o), len(i_ref))
        assert n >= len(i_ref) - 1
        np.testing.assert_allclose(o.values[:n], v_ref[:n], atol=1e-5)


def test_chain_equals_the_offline_two_steps():
    a, b = _model("tds-small", "emg2tendon"), _model("tds-linear-small", "tendon2pose", seed=1)
    x = _input(a, b.left_context + 500, 16)
    i_ref, v_ref = offline_outputs(__import__("e2t.models.chain", fromlist=["Chain"]).Chain(a, b), x, 4)
    # the oracle composed by hand: the second network's forward on the first's forward
    y1 = _fwd(a, x)  # 2 kHz controls from sample left_a (a stateful model: the fixed grid differs)
    assert y1.shape[-1] == len(x) - a.left_context
    for chunk in CHUNKS:
        o = Decoder.chain(a, b).run(x, chunk)
        n = min(len(o), len(i_ref))
        assert n >= len(i_ref) - 1
        np.testing.assert_array_equal(o.index[:n], i_ref[:n])
        np.testing.assert_allclose(o.values[:n], v_ref[:n], atol=1e-5)
    assert i_ref[0] >= a.left_context + b.left_context


def test_chain_of_frame_networks_against_their_forwards():
    """The chain's stream is the second network's forward on the first's, each on a
    window of left + S*m samples, wherever the first's outputs are its stream's (up to
    its last frame's place)."""
    a, b = _model("tds-linear-small", "emg2tendon"), _model("tds-linear-small", "tendon2pose", seed=1)
    Sa, Sb = a.net.stride, b.net.stride
    x = _input(a, 60 * Sa, 16)
    mid = _fwd(a, x)[0].numpy().T
    streamed = 59 * Sa + (Sa - 1) // 2 + 1  # the first's outputs its stream gives too
    L2 = b.left_context + (streamed - b.left_context) // Sb * Sb
    y = _fwd(b, mid[:L2])[0].numpy().T
    o = Decoder.chain(a, b, output_hz=2000).run(x, 40)
    k = o.index - a.left_context - b.left_context
    sel = k <= (L2 - b.left_context) // Sb * Sb - Sb + (Sb - 1) // 2
    np.testing.assert_allclose(o.values[sel], y[k[sel]], atol=1e-5)
    assert sel.sum() > 100


def test_hold_mode_has_no_lookahead_and_the_frames_are_exact():
    m = _model("tds-linear-small", "emg2tendon")
    S = m.net.stride
    x = _input(m, 800, 16)
    at, frames = offline_frames(m, x)
    d = Decoder(m, "emg2tendon", mode="hold")
    assert d.lookahead == 0
    seen = 0
    for i in range(len(x)):
        o = d.push(x[i : i + 1])
        seen += 1
        assert all(idx == seen - 1 for idx in o.index)  # out as soon as its own sample is in
        for idx, v in zip(o.index, o.values):
            k = (idx - m.left_context) // S  # the last frame whose samples are in
            assert at[k] <= idx < at[k] + S
            np.testing.assert_allclose(v, frames[k], atol=1e-5)  # the held frame is the offline one


def _stride80_pose_model(seed=0):
    """A small StatefulPose (the MLP decoder, controls) whose TDS stride (80 samples) is
    longer than its rollout step (40), as the full TDS's: a rollout step between two
    frames needs the later frame."""
    from e2t.models.tds import ConvSpec, StageSpec, TdsConfig
    from e2t.models.vemg2pose import StatefulConfig, StatefulPose

    tds = TdsConfig(
        convs=(ConvSpec(8, 5, 5), ConvSpec(8, 2, 2)),
        stages=(StageSpec(4, 4, 1, 2, 4, 3), StageSpec(2, 2, 1, 2, 4, 3, out_channels=8)),
    )  # fmt: skip
    cfg = StatefulConfig(tds=tds, decoder="mlp", mlp=(16,), predict_vel=False, provide_initial_pose=False)
    torch.manual_seed(seed)
    m = StatefulPose(16, 39, cfg, bounded=True).eval()
    with torch.no_grad():
        for q in m.parameters():
            q.add_(0.05 * torch.randn(q.shape))
    assert m.net.stride == 80 and round(cfg.sample_hz / cfg.rollout_hz) == 40
    return m


def test_hold_mode_of_a_rollout_slower_than_its_steps_has_no_lookahead():
    """hold: every output is out when its own sample is in (chunks of 1), and it is the
    offline rollout's value at the last step its samples give (a step between two
    frames waits for the later frame: the step before it); interpolate: the offline
    outputs, waiting for that frame. The same for every chunk size."""
    m = _stride80_pose_model()
    left, S, R = m.left_context, 80, 40
    x = _input(m, 900, 16)
    at, steps = offline_frames(m, x)  # the rollout's steps, step i at sample left + i*R
    assert at[0] == left and (np.diff(at) == R).all()
    d = Decoder(m, "emg2tendon", mode="hold")
    assert d.lookahead == 0
    held = []
    for i in range(len(x)):
        o = d.push(x[i : i + 1])
        assert all(idx == i for idx in o.index)
        held.append(o)
    idx = np.concatenate([o.index for o in held])
    vals = np.concatenate([o.values for o in held])
    assert len(idx) > 150 and (np.diff(idx) == 4).all()
    step = np.minimum((idx - left) // R, ((idx - left) // S) * S // R)  # the last step the samples up to idx give
    assert (step < (idx - left) // R).any()  # some outputs do hold an earlier step
    np.testing.assert_allclose(vals, steps[step], atol=1e-5)
    for chunk in (7, 40):
        o = Decoder(m, "emg2tendon", mode="hold").run(x, chunk)
        np.testing.assert_array_equal(o.index, idx[: len(o)])
        np.testing.assert_allclose(o.values, vals[: len(o)], atol=1e-6)
    i4, v4 = offline_outputs(m, x, 4)
    for chunk in (1, 40):
        o = Decoder(m, "emg2tendon").run(x, chunk)
        n = min(len(o), len(i4))
        np.testing.assert_array_equal(o.index[:n], i4[:n])
        np.testing.assert_allclose(o.values[:n], v4[:n], atol=1e-5)
    # interpolate: the output just after a frame's sample waits for the next frame, less
    # the half step by which emg2pose's alignment puts a step after its own sample
    assert Decoder(m, "emg2tendon").lookahead == S - ((-left) % 4 or 4) - R // 2 > R


def test_streaming_runner_with_partial_sums_equals_the_step():
    """The column-by-column runner, its strided convolutions summing their windows'
    taps ahead (every one, partial_weights=0), gives the step's frames (the step's own
    modules fed a stride at a time) for chunks of any length; so does it given whole
    strides only (spread=False)."""
    from e2t.stream.runner import FrameStream, StreamingTdsRunner, TorchRunner
    from e2t.stream.steps import frame_step

    m = _model("tds-small", "emg2tendon")
    step = frame_step(m)
    x = _input(m, 1200, 16)
    ref, _ = FrameStream(step, TorchRunner(step)).push(x)
    assert len(ref) > 20
    for chunk in (1, 7, 40):
        fs = FrameStream(step, StreamingTdsRunner(step, partial_weights=0))
        assert fs.runner.partial  # the partial sums are in use
        got = np.concatenate([f for f, _ in (fs.push(x[i : i + chunk]) for i in range(0, len(x), chunk)) if len(f)])
        np.testing.assert_allclose(got, ref, atol=1e-5, err_msg=f"chunk {chunk}")
        whole = FrameStream(step, StreamingTdsRunner(step), spread=False)  # a frame's work all in the push completing it
        got = np.concatenate([f for f, _ in (whole.push(x[i : i + chunk]) for i in range(0, len(x), chunk)) if len(f)])
        np.testing.assert_allclose(got, ref, atol=1e-5, err_msg=f"chunk {chunk}, not spread")


def test_interpolate_mode_lookahead_is_what_it_states():
    for name, tn in (("tds-linear-small", "emg2tendon"), ("tds-small", "emg2tendon"), ("vemg2pose-regression-small", "emg2pose")):
        m = _model(name, tn)
        x = _input(m, 600, 16)
        d = Decoder(m, tn)
        worst = 0
        for i in range(len(x)):
            o = d.push(x[i : i + 1])
            for idx in o.index:
                assert d.needed(int(idx)) == i  # completed by exactly the sample the decoder says
                worst = max(worst, i - int(idx))
        assert worst == d.lookahead > 0


def test_times_are_carried():
    m = _model("tds-small", "emg2tendon")
    x = _input(m, 400, 16)
    times = 1000.0 + np.cumsum(np.full(len(x), 0.0005)) + np.random.default_rng(0).uniform(0, 1e-5, len(x))
    o = Decoder(m, "emg2tendon").run(x, 33, times=times)
    np.testing.assert_array_equal(o.times, times[o.index])


def test_what_does_not_stream_says_so():
    m = _model("neuropose-small", "emg2tendon")
    with pytest.raises(StreamError, match="NeuroPose does not stream"):
        Decoder(m, "emg2tendon")
    from e2t.models import cldm_available

    if cldm_available():
        c = build("cldm-small", task("emg2tendon"))
        with pytest.raises(StreamError, match="CLDM does not stream"):
            Decoder(c, "emg2tendon")
    d = Decoder(_model("tds-small", "emg2tendon"), "emg2tendon")
    with pytest.raises(StreamError, match=r"\(samples, 16\)"):
        d.push(np.zeros((10, 15), np.float32))
    with pytest.raises(StreamError, match="NaN"):
        d.push(np.full((3, 16), np.nan, np.float32))
    with pytest.raises(StreamError, match="output rate"):
        Decoder(_model("tds-small", "emg2tendon"), output_hz=300)
    with pytest.raises(StreamError, match="initial_pose"):
        Decoder(_model("vemg2pose-small", "emg2pose"), "emg2pose")


def test_from_checkpoint_weights_only(tmp_path):
    from e2t.learn.checkpoint import save

    m = _model("tds-small", "emg2tendon")
    p = save(m, tmp_path / "m.pt", task_name="emg2tendon", network="tds-small")
    b = _model("tds-linear-small", "tendon2pose", seed=1)
    q = save(b, tmp_path / "b.pt", task_name="tendon2pose", network="tds-linear-small")
    x = _input(m, b.left_context + 600, 16)
    np.testing.assert_allclose(Decoder.from_checkpoint(p).run(x).values, Decoder(m, "emg2tendon").run(x).values, atol=1e-6)
    np.testing.assert_allclose(Decoder.from_checkpoint(p, q).run(x).values, Decoder.chain(m, b).run(x).values, atol=1e-6)
    with pytest.raises(StreamError, match="emg2tendon model then a tendon2pose"):
        Decoder.from_checkpoint(q, p)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    from e2t.errors import E2TError

    with pytest.raises(E2TError, match="bad.pt"):
        Decoder.from_checkpoint(tmp_path / "bad.pt")


# ---------------------------------------------------------------------------
# ONNX


@pytest.mark.parametrize(
    "name,task_name",
    [("tds-linear-small", "emg2tendon"), ("tds-small", "emg2tendon"), ("sensingdynamics-small", "emg2tendon"), ("vemg2pose-small", "emg2pose"),
     ("vemg2pose-regression-small", "emg2pose"), ("tds-stride20", "emg2tendon"), ("vemg2pose-regression-stride20", "emg2pose")],
)  # fmt: skip
def test_onnx_step_equals_torch(name, task_name, tmp_path):
    """The exported frame step, and for the stateful decoders (the MLP of tds, the LSTM
    of vemg2pose, positions then velocities) the decoder step, run by onnxruntime: the
    torch decoder's outputs to 1e-4. The small TDS's stride (40 samples) is one rollout
    step, so its decoder step is folded into the frame step's graph; a TDS of stride 20
    (half a rollout step) has it in a second file beside it."""
    pytest.importorskip("onnx", reason="ONNX export needs onnx (the stream extra)")
    pytest.importorskip("onnxruntime", reason="running the exported step needs onnxruntime (the stream extra)")
    from e2t.stream.export import decoder_path, export_onnx, read_metadata

    t = task(task_name)
    m = _stride20_model(name, task_name) if name.endswith("-stride20") else _model(name, task_name)
    p = export_onnx(m, tmp_path / "step.onnx")
    meta = read_metadata(p)
    assert meta["left_context"] == m.left_context
    stateful = name.startswith(("tds-small", "tds-stride20", "vemg2pose"))
    folded = bool(meta.get("fold"))
    assert folded == (stateful and not name.endswith("-stride20"))
    apart = stateful and not folded
    assert decoder_path(p).is_file() == apart and (meta.get("decoder") == "step.decoder.onnx") == apart
    init = np.random.default_rng(3).standard_normal(t.out_channels).astype(np.float32) if getattr(m, "needs_initial_pose", False) else None
    x = _input(m, 700, 16)
    a = Decoder(m, task_name, initial_pose=init).run(x, 40)
    d = Decoder(m, task_name, initial_pose=init, backend="onnx", onnx_path=p)
    assert (getattr(d.out, "onnx", None) is not None) == stateful  # the decoder step runs in onnxruntime too (folded: in the frame step)
    b = d.run(x, 40)
    c = Decoder(m, task_name, initial_pose=init, backend="torch-modules").run(x, 40)
    np.testing.assert_array_equal(a.index, b.index)
    np.testing.assert_allclose(b.values, a.values, atol=1e-4)
    np.testing.assert_allclose(c.values, a.values, atol=1e-5)
    assert np.ptp(a.values, axis=0).max() > 1e-3
    other = _model("tds-linear-small", "tendon2pose")
    with pytest.raises(StreamError, match="another network"):
        Decoder(other, "tendon2pose", backend="onnx", onnx_path=p)
    if apart:
        decoder_path(p).unlink()
        with pytest.raises(StreamError, match="decoder step file is missing"):
            Decoder(m, task_name, initial_pose=init, backend="onnx", onnx_path=p)


@pytest.mark.parametrize("stride", [40, 20])
def test_export_command(stride, tmp_path, capsys):
    """`e2t export` of tds-small (stride 40, one rollout step: the decoder folded into
    the frame step, one file) and of a stride-20 TDS (the decoder step in a second
    file), each checked against torch."""
    pytest.importorskip("onnxruntime", reason="e2t export checks with onnxruntime (the stream extra)")
    pytest.importorskip("onnx", reason="ONNX export needs onnx (the stream extra)")
    from e2t.cli import main
    from e2t.learn.checkpoint import save

    m = _model("tds-small", "emg2tendon") if stride == 40 else _stride20_model("tds-stride20", "emg2tendon")
    assert m.net.stride == stride
    p = save(m, tmp_path / "m.pt", task_name="emg2tendon", network="tds-small")
    assert main(["export", str(p), "--onnx", str(tmp_path / "m.onnx")]) == 0
    out = capsys.readouterr().out
    assert "onnxruntime vs torch max |diff|" in out and (tmp_path / "m.onnx").is_file()
    assert (tmp_path / "m.decoder.onnx").is_file() == (stride == 20)
    assert ("the decoder steps folded into it" in out) == (stride == 40)
    diffs = [float(s.split()[0]) for s in out.split("max |diff| ")[1:]]
    assert len(diffs) == 2 and max(diffs) <= 1e-4  # the frame step and the decoder's


def _stride80_lstm_model(seed=0):
    """A small vemg2pose (a two-layer LSTM, started from the true pose, positions then
    velocities) whose TDS stride is two rollout steps, as the full-size networks'."""
    from e2t.models.tds import ConvSpec, StageSpec, TdsConfig
    from e2t.models.vemg2pose import StatefulConfig, StatefulPose

    tds = TdsConfig(convs=(ConvSpec(8, 5, 5), ConvSpec(8, 2, 2)), stages=(StageSpec(4, 4, 1, 2, 4, 3), StageSpec(2, 2, 1, 2, 4, 3, out_channels=8)))
    cfg = StatefulConfig(tds=tds, hidden=16, layers=2, provide_initial_pose=True, num_position_steps=200)
    torch.manual_seed(seed)
    m = StatefulPose(16, 20, cfg).eval()
    with torch.no_grad():
        for q in m.parameters():
            q.add_(0.05 * torch.randn(q.shape))
    assert m.net.stride == 80 and m.position_steps == 5
    return m


@pytest.mark.parametrize("kind", ["mlp", "lstm"])
def test_onnx_decoder_steps_folded_into_the_frame_step(kind, tmp_path):
    """Where the TDS stride is a whole number of rollout steps (the full-size networks:
    two), the decoder's steps are in the frame step's graph (one onnxruntime call a
    frame, no second file): the torch decoder's outputs for every chunk size, the
    initial pose and the position steps carried, and again after a reset."""
    pytest.importorskip("onnx", reason="ONNX export needs onnx (the stream extra)")
    pytest.importorskip("onnxruntime", reason="running the exported step needs onnxruntime (the stream extra)")
    from e2t.stream.export import decoder_path, export_onnx, read_metadata

    m, tn = (_stride80_pose_model(), "emg2tendon") if kind == "mlp" else (_stride80_lstm_model(), "emg2pose")
    init = np.random.default_rng(3).standard_normal(20).astype(np.float32) if kind == "lstm" else None
    p = export_onnx(m, tmp_path / "step.onnx")
    meta = read_metadata(p)
    assert meta["fold"] == 2 and "decoder" not in meta and not decoder_path(p).exists() and meta["batched"] is False
    x = _input(m, 1200, 16)
    a = Decoder(m, tn, initial_pose=init).run(x, 40)
    assert len(a) > 250 and np.ptp(a.values, axis=0).max() > 1e-3
    for chunk in (1, 7, 40, 1000):
        d = Decoder(m, tn, initial_pose=init, backend="onnx", onnx_path=p)
        b = d.run(x, chunk)
        np.testing.assert_array_equal(b.index, a.index[: len(b)])
        assert len(b) >= len(a) - 1
        np.testing.assert_allclose(b.values, a.values[: len(b)], atol=1e-5, err_msg=f"chunk {chunk}")
    d.reset()
    np.testing.assert_allclose(d.run(x, 40).values, a.values, atol=1e-5)
    if kind == "lstm":  # the initial pose reaches the graph's decoder: another one, torch's other outputs
        c = Decoder(m, tn, initial_pose=init + 1, backend="onnx", onnx_path=p).run(x, 40)
        ct = Decoder(m, tn, initial_pose=init + 1).run(x, 40)
        assert np.abs(ct.values - a.values).max() > 1e-4
        np.testing.assert_allclose(c.values, ct.values, atol=1e-5)
    from e2t.models.tds import Regressor

    other = Regressor(16, 39, m.net.config, bounded=True).eval()  # the same TDS (state shapes), another model
    with pytest.raises(StreamError, match="exported from a StatefulPose, not a Regressor"):
        Decoder(other, "emg2tendon", backend="onnx", onnx_path=p)


# the int8 option's documented bound (docs/stream.md): the full-size TDS emg2tendon's
# outputs on a stored session against float32's, in control units (0-1)
INT8_MAX_ABS, INT8_RMS_OF_STD = 0.1, 0.1


def test_int8_export_is_an_option_within_its_bound(synth_store, tmp_path, capsys):
    """`e2t export --quantize int8` writes onnxruntime's int8 graph (a quarter of the
    weight bytes, integer matrix products), marked as such; on a stored session's sEMG
    its controls differ from float32's, within the documented bound. The default
    export is unchanged: float32, no such mark, torch's outputs to 1e-5."""
    pytest.importorskip("onnx", reason="ONNX export needs onnx (the stream extra)")
    pytest.importorskip("onnxruntime", reason="running the exported step needs onnxruntime (the stream extra)")
    import onnx

    from e2t.cli import main
    from e2t.store import open_store
    from e2t.stream.export import read_metadata
    from e2t.learn.checkpoint import save

    m = _model("tds", "emg2tendon")
    ck = save(m, tmp_path / "tds.pt", task_name="emg2tendon", network="tds")
    assert main(["export", str(ck), "--onnx", str(tmp_path / "f32.onnx")]) == 0
    assert main(["export", str(ck), "--onnx", str(tmp_path / "int8.onnx"), "--quantize", "int8"]) == 0
    out = capsys.readouterr().out
    assert "int8 weights: approximate" in out
    f32, q8 = tmp_path / "f32.onnx", tmp_path / "int8.onnx"
    assert "quantize" not in read_metadata(f32) and read_metadata(q8)["quantize"] == "int8"
    ops32 = {n.op_type for n in onnx.load(str(f32)).graph.node}
    ops8 = {n.op_type for n in onnx.load(str(q8)).graph.node}
    assert "MatMulInteger" in ops8 and not ops32 & {"MatMulInteger", "DynamicQuantizeLinear"}
    assert q8.stat().st_size < 0.35 * f32.stat().st_size  # 8-bit weights (and their scales)
    st = open_store(synth_store)
    emg = np.asarray(st.session(st.sessions()[0]).emg[:], np.float32)
    a = Decoder(m, "emg2tendon").run(emg, 40)
    b = Decoder(m, "emg2tendon", backend="onnx", onnx_path=f32).run(emg, 40)
    c = Decoder(m, "emg2tendon", backend="onnx", onnx_path=q8).run(emg, 40)
    assert len(a) > 500 and len(b) == len(c) == len(a)
    np.testing.assert_allclose(b.values, a.values, atol=1e-5)  # the default: the float32 model
    e = c.values - a.values
    rms, sd = float(np.sqrt((e**2).mean())), float(a.values.std())
    print(f"int8 on {len(a)} outputs: max |diff| {np.abs(e).max():.4f}, RMS {rms:.5f} = {rms / sd:.3f} of the controls' std {sd:.4f}")
    assert np.abs(e).max() > 1e-4  # a different model numerically
    assert np.abs(e).max() <= INT8_MAX_ABS and rms <= INT8_RMS_OF_STD * sd
    # e2t stream runs it, and says it is approximate
    assert main(["stream", str(ck), "--replay", str(synth_store), st.sessions()[0], "--speed", "0", "--onnx", str(q8), "--quiet"]) == 0
    assert "int8 weights" in capsys.readouterr().out


# ---------------------------------------------------------------------------
# LSL, replay, --simulate, the log


def _lsl():
    os.environ.setdefault("LSLAPICFG", str(_LSL_CFG))
    _LSL_CFG.write_text("[ports]\nIPv6 = disable\n[multicast]\nResolveScope = machine\nMachineAddresses = {127.0.0.1}\n[lab]\nKnownPeers = {127.0.0.1}\n")
    try:
        from e2t.stream.lsl import pylsl

        return pylsl()
    except StreamError as e:
        pytest.skip(f"pylsl cannot load liblsl here: {e}")


@pytest.fixture
def tendon_ckpt(tmp_path):
    from e2t.learn.checkpoint import save

    return save(_model("tds-small", "emg2tendon"), tmp_path / "tendon.pt", task_name="emg2tendon", network="tds-small")


def test_lsl_end_to_end(synth_store, tendon_ckpt, tmp_path):
    """A stored session published by an LSL outlet, decoded by `e2t stream --lsl-in`,
    published again and read by an LSL inlet: no frame lost, the values the offline
    model's, the timestamps those of the output samples."""
    lsl = _lsl()
    from e2t.cli import main
    from e2t.store import open_store
    from e2t.stream.lsl import replay_to_lsl

    store = open_store(synth_store)
    name = store.manifest.filter(store.manifest["status"] == "ok")["filename"][0]
    tag = f"{os.getpid()}-{time.monotonic_ns()}"
    src_name, out_name = f"e2t-test-emg-{tag}", f"e2t-test-ctrl-{tag}"
    seconds = 1.5
    th = replay_to_lsl(synth_store, name, src_name, speed=0, seconds=seconds)
    rc = {}
    cmd = ["stream", str(tendon_ckpt), "--lsl-in", src_name, "--lsl-out", out_name, "--mode", "interpolate", "--wait-consumer", "15", "--idle", "2", "--timeout", "15", "--quiet", "--log", str(tmp_path / "log.csv")]
    worker = threading.Thread(target=lambda: rc.setdefault("rc", main(cmd)), daemon=True)
    worker.start()
    found = lsl.resolve_byprop("name", out_name, 1, 20)
    assert found, "the stream's outlet did not appear"
    assert found[0].channel_count() == 39 and found[0].nominal_srate() == 500
    inlet = lsl.StreamInlet(found[0], max_buflen=60)
    inlet.open_stream(10)
    emg = th.source.emg
    m = Decoder.from_checkpoint(tendon_ckpt).model
    i_ref, v_ref = offline_outputs(m, emg, 4)
    vals, ts = [], []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and sum(len(v) for v in vals) < len(i_ref):
        v, t = inlet.pull_chunk(timeout=0.2, max_samples=4096)
        if t:
            vals.append(np.asarray(v, np.float32))
            ts.extend(t)
    worker.join(30)
    th.join(5)
    assert rc.get("rc") == 0
    got = np.concatenate(vals)
    assert len(got) >= len(i_ref)  # no frame lost (the stream may complete one more than the aligned offline window)
    np.testing.assert_allclose(got[: len(i_ref)], v_ref, atol=1e-5)
    offline_times = th.source.t0 + i_ref / 2000.0
    assert np.max(np.abs(np.asarray(ts[: len(i_ref)]) - offline_times)) < 1e-3
    assert (tmp_path / "log.csv").is_file()


def test_paced_replay_gives_a_late_consumer_the_chunks_due():
    """A consumer slower than the pacing gets the whole chunks due at once (as an LSL
    inlet would), every sample once, in order, with its own time; one that keeps up
    gets one chunk at a time."""
    from e2t.stream.lsl import paced_chunks

    x = np.arange(4000 * 2, dtype=np.float32).reshape(4000, 2)
    got = []
    for c, t in paced_chunks(x, 10.0, 50.0, 40):  # a 40-sample chunk due every 0.4 ms
        got.append((c, t))
        time.sleep(0.004)
    sizes = [len(c) for c, _ in got]
    assert max(sizes) > 40 and all(s % 40 == 0 for s in sizes[:-1])
    np.testing.assert_array_equal(np.concatenate([c for c, _ in got]), x)
    np.testing.assert_allclose(np.concatenate([t for _, t in got]), 10.0 + np.arange(4000) / 2000.0)
    t0 = time.perf_counter()
    assert [len(c) for c, _ in paced_chunks(x[:200], 0.0, 2.0, 40)] == [40] * 5  # keeping up (10 ms a chunk): paced, one at a time
    assert time.perf_counter() - t0 >= 200 / 2000 / 2 * 0.9


def test_replay_simulate_and_the_log_plot(synth_store, tendon_ckpt, tmp_path, capsys):
    pytest.importorskip("matplotlib", reason="the log's plot needs matplotlib (the plot extra)")
    from e2t.cli import main
    from e2t.pictures.gl import gl_available

    ok, why = gl_available()
    if not ok:
        pytest.skip(f"offscreen rendering unavailable: {why}")
    from e2t.store import open_store

    name = open_store(synth_store).manifest["filename"][0]
    gif, log = tmp_path / "hand.gif", tmp_path / "log.csv"
    args = ["stream", str(tendon_ckpt), "--replay", str(synth_store), name, "--speed", "0", "--seconds", "0.6", "--quiet", "--simulate", str(gif), "--fps", "10", "--log", str(log)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "pose error" in out and "latency: compute per chunk" in out
    err = float(out.split("pose error ")[1].split()[0])
    assert np.isfinite(err) and err >= 0
    assert gif.stat().st_size > 1000
    assert main(["plot", str(log), "--stream-log", "-o", str(tmp_path / "lat.png")]) == 0
    assert (tmp_path / "lat.png").stat().st_size > 1000
    (tmp_path / "notlog.csv").write_text("a,b\n1,2\n")
    assert main(["plot", str(tmp_path / "notlog.csv"), "--stream-log", "-o", str(tmp_path / "x.png")]) == 2
