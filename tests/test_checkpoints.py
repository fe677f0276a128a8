"""Checkpoints are read with ``weights_only=True`` on every path, resume included, so a
checkpoint whose pickle runs code is refused, whatever TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD
says (torch lets that variable override only calls that do not pass weights_only)."""

from __future__ import annotations

import csv
import pickle
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lightning")

from conftest import write_h5  # noqa: E402
from e2t.learn.checkpoint import FORMAT, load, load_checkpoint, save  # noqa: E402
from e2t.learn.evaluate import score  # noqa: E402
from e2t.learn.fit import fit  # noqa: E402
from e2t.convert.driver import convert  # noqa: E402
from e2t.errors import TrainError  # noqa: E402

BASE = "2023-03-01-1677628800-ckpts-cv-emg-pose-train@2"
HEADER = ["session", "user", "stage", "start", "end", "side", "filename", "moving_hand", "held_out_user", "held_out_stage", "split", "generalization"]


class Payload:
    """Unpickling this runs `Path.touch(marker)`: what a hostile checkpoint does."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ckpt")
    src = root / "src"
    src.mkdir()
    rows = [("train", "", "left"), ("train", "", "right"), ("val", "", "left"), ("test", "user", "right")]
    with (src / "metadata.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for k, (split, gen, side) in enumerate(rows):
            stem = f"{BASE}-recording-{k}_{side}"
            w.writerow([BASE, f"user{k}", "FingerTaps", "", "", side, stem, side, "False", "False", split, gen])
            write_h5(src / f"{stem}.hdf5", n=2400, attrs={"session": BASE, "user": f"user{k}"})
    dst = root / "store.zarr"
    assert convert(src, dst, workers=0, progress=False).failed == 0
    return dst


@pytest.fixture
def evil(tmp_path, monkeypatch) -> tuple[Path, Path]:
    marker = tmp_path / "code-ran"
    path = tmp_path / "last.ckpt"
    with path.open("wb") as f:
        pickle.dump({"state_dict": {}, "e2t": Payload(marker), "pytorch-lightning_version": "2.4.0"}, f)
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    return path, marker


def test_resume_refuses_a_code_running_checkpoint(store, evil, tmp_path):
    path, marker = evil
    with pytest.raises(TrainError, match="refused: this checkpoint holds more than tensors"):
        fit(store, "emg2pose", network="sensingdynamics-small", epochs=1, run_dir=tmp_path / "run", resume=path, window=600, val_window=1000, batch_size=2, progress=False)
    assert not marker.exists()


def test_score_and_load_refuse_a_code_running_checkpoint(store, evil):
    path, marker = evil
    with pytest.raises(TrainError, match="not a readable checkpoint"):
        score(path, store)
    with pytest.raises(TrainError):
        load(path)
    assert not marker.exists()


@pytest.fixture
def mislabelled(tmp_path) -> Path:
    """An emg2tendon network (16 -> 39 channels) saved as an emg2pose checkpoint."""
    from e2t.models import build, describe
    from e2t.learn.tasks import task

    model = build("tds-small", task("emg2tendon"))
    path = tmp_path / "mislabelled.pt"
    torch.save({"format": FORMAT, "task": "emg2pose", "network": describe(model), "state": model.state_dict(), "name": "tds-small", "recipe": {}, "val_loss": None}, path)
    with pytest.raises(TrainError, match="cannot be saved as task 'emg2pose'"):
        save(model, tmp_path / "refused.pt", "emg2pose")
    return path


def test_a_checkpoint_whose_network_does_not_match_its_task_is_refused_by_every_consumer(store, mislabelled, tmp_path, capsys):
    from e2t.cli import main
    from e2t.store import open_store

    SESSION = open_store(store).sessions()[0]
    with pytest.raises(TrainError, match=r"labelled task 'emg2pose' \(emg -> joint_angles: 16 -> 20 channels\), but its network maps 16 -> 39"):
        load_checkpoint(mislabelled)
    for argv in (["evaluate", str(store), str(mislabelled)], ["export", str(mislabelled), "--onnx", str(tmp_path / "x.onnx")],
                 ["stream", "--replay", str(store), SESSION, str(mislabelled)]):  # fmt: skip
        assert main(argv) == 2, argv
        assert "labelled task 'emg2pose'" in capsys.readouterr().err, argv
