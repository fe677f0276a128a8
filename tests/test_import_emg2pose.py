"""`e2t import-emg2pose`: checkpoints written by emg2pose's own Lightning module (random
weights, saved by Lightning as emg2pose's training saves them) become e2t checkpoints
that give emg2pose's outputs (1e-5) and that `e2t evaluate`, `e2t train --resume`
(fine-tuning) and `e2t stream` take; unknown, missing or mismatched entries are named;
the checkpoint's pickled code never runs.

Skipped, saying why, without ``E2T_EMG2POSE`` or where emg2pose cannot be imported."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="importing emg2pose's checkpoints needs PyTorch (the models extra)")

from emg2pose_oracle import EMG2POSE, NOT_SET, lightning_module, perturbed  # noqa: E402

pytestmark = pytest.mark.skipif(not EMG2POSE, reason=NOT_SET)

from e2t.errors import KeyMapError, TrainError  # noqa: E402
from e2t.learn.import_emg2pose import EXPERIMENTS, import_emg2pose  # noqa: E402




def emg2pose_checkpoint(experiment: str, path, seed=0):
    """emg2pose's Emg2PoseModule of `experiment`, random weights, saved by Lightning as
    its training's ModelCheckpoint saves it; the module (eval mode)."""
    import pytorch_lightning as pl

    torch.manual_seed(seed)
    module = perturbed(lightning_module(experiment), seed)
    tr = pl.Trainer(logger=False, enable_checkpointing=False, accelerator="cpu", devices=1, enable_progress_bar=False, enable_model_summary=False)
    tr.strategy.connect(module)
    tr.save_checkpoint(str(path))
    return module.eval()


def emg2pose_batch(left: int, n: int, seed=0):
    g = torch.Generator().manual_seed(seed)
    T = left + n
    return {"emg": torch.randn(1, 16, T, generator=g), "joint_angles": 0.4 * torch.randn(1, 20, T, generator=g), "no_ik_failure": torch.ones(1, T, dtype=torch.bool)}


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_imported_checkpoint_gives_emg2pose_outputs(ns, experiment, tmp_path):
    from e2t.learn.checkpoint import load_checkpoint
    from e2t.learn.lightning import predict
    from e2t.models import EMG2POSE_CONFIG

    theirs = emg2pose_checkpoint(experiment, tmp_path / "e.ckpt")
    import_emg2pose(tmp_path / "e.ckpt", tmp_path / "model.pt")
    model, meta = load_checkpoint(tmp_path / "model.pt")  # e2t's own reader: weights_only
    assert meta["task"] == "emg2pose" and EMG2POSE_CONFIG[meta["name"]] == experiment
    assert meta["recipe"]["imported"]["emg2pose_experiment"] == experiment
    b = emg2pose_batch(model.left_context, 4000)
    with torch.no_grad():
        want, target, _ = theirs({k: v.clone() for k, v in b.items()})
        got = predict(model, b["emg"], b["joint_angles"][..., model.left_context :])
    assert float((got - want).abs().max()) <= 1e-5 and float(want.std()) > 1e-3


def _state_only(src, dst, edit=None, drop_config=False):
    ck = torch.load(src, map_location="cpu", weights_only=False)  # the test's own file
    if edit is not None:
        edit(ck["state_dict"])
    if drop_config:
        ck.pop("hyper_parameters", None)
    torch.save(ck, dst)
    return dst


def test_unknown_missing_and_mismatched_entries_are_named(ns, tmp_path):
    emg2pose_checkpoint("tracking_vemg2pose", tmp_path / "e.ckpt")

    def edit(sd):
        sd["model.decoder.extra.weight"] = torch.zeros(3)
        del sd["model.network.layers.0.norm.bias"]
        sd["model.decoder.lstm.weight_hh_l1"] = torch.zeros(8, 8)

    bad = _state_only(tmp_path / "e.ckpt", tmp_path / "bad.ckpt", edit)
    with pytest.raises(KeyMapError) as e:
        import_emg2pose(bad, tmp_path / "m.pt")
    msg = str(e.value)
    assert "model.decoder.extra.weight" in msg and "model.network.layers.0.norm.bias" in msg and "model.decoder.lstm.weight_hh_l1 (8x8" in msg
    assert not (tmp_path / "m.pt").exists()


def test_a_checkpoint_without_its_configuration(ns, tmp_path):
    """Without `hyper_parameters` the weights tell the experiment, but for the MLP
    decoder (regression and tracking alike): then --experiment names it."""
    emg2pose_checkpoint("regression_vemg2pose", tmp_path / "v.ckpt")
    _, meta = import_emg2pose(_state_only(tmp_path / "v.ckpt", tmp_path / "v0.ckpt", drop_config=True))
    assert meta["name"] == "vemg2pose-regression"
    emg2pose_checkpoint("tracking_emg2pose", tmp_path / "t.ckpt")
    bare = _state_only(tmp_path / "t.ckpt", tmp_path / "t0.ckpt", drop_config=True)
    with pytest.raises(TrainError, match="--experiment"):
        import_emg2pose(bare)
    assert import_emg2pose(bare, experiment="tracking_emg2pose")[1]["name"] == "tds-tracking"
    with pytest.raises(TrainError, match="not regression_emg2pose"):  # the configuration says otherwise
        import_emg2pose(tmp_path / "t.ckpt", experiment="regression_emg2pose")


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_the_checkpoints_pickled_code_does_not_run(ns, tmp_path):
    emg2pose_checkpoint("regression_emg2pose", tmp_path / "e.ckpt")
    ck = torch.load(tmp_path / "e.ckpt", map_location="cpu", weights_only=False)
    marker = tmp_path / "code-ran"
    ck["callbacks"] = {"evil": _Payload(marker)}
    torch.save(ck, tmp_path / "evil.ckpt")
    _, meta = import_emg2pose(tmp_path / "evil.ckpt", tmp_path / "m.pt")
    assert meta["name"] == "tds" and not marker.exists()


def test_the_command_and_evaluate_stream_and_fine_tune_take_it(ns, synth_store, tmp_path, capsys):
    from e2t.cli import main
    from e2t.learn.checkpoint import load_checkpoint
    from e2t.stream import Decoder, offline_outputs

    emg2pose_checkpoint("regression_emg2pose", tmp_path / "e.ckpt")
    out = tmp_path / "model.pt"
    assert main(["import-emg2pose", str(tmp_path / "e.ckpt"), "-o", str(out)]) == 0
    assert "regression_emg2pose -> e2t's tds" in capsys.readouterr().out
    assert main(["evaluate", str(synth_store), str(out), "--window", "1000", "--batch-size", "2"]) == 0
    assert "angle_mae_deg" in capsys.readouterr().out
    model, _ = load_checkpoint(out)
    x = np.random.default_rng(0).standard_normal((model.left_context + 600, 16)).astype(np.float32)
    i_ref, v_ref = offline_outputs(model, x, 4)
    o = Decoder.from_checkpoint(out).run(x, 40)
    n = min(len(o), len(i_ref))
    assert n >= len(i_ref) - 1
    np.testing.assert_allclose(o.values[:n], v_ref[:n], atol=1e-5)
    tuned = tmp_path / "tuned.pt"
    args = ["train", str(synth_store), "--resume", str(out), "--max-steps", "1", "--lr", "0", "--window", "400", "--batch-size", "2", "--no-val", "--no-rotation", "--quiet", "-o", str(tuned)]
    assert main(args) == 0, capsys.readouterr().err
    after, meta = load_checkpoint(tuned)
    assert meta["name"] == "tds" and meta["task"] == "emg2pose"  # the imported model's, by default
    for (k, a), b in zip(after.state_dict().items(), model.state_dict().values()):
        assert torch.equal(a, b), k  # a step at learning rate 0: the imported weights, so fine-tuning started from them
