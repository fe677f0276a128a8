"""Resuming training: `last.ckpt` is the last step's state (model, optimizer, loop and
loader position), and a run stopped at any step (mid-epoch or at an epoch's end) and
resumed from it gives the uninterrupted run's losses and weights, through `e2t.learn.fit.fit`,
`e2t train --resume` and `e2t benchmark` (which resumes an interrupted model's run)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lightning")

from e2t.learn.data import EpochSampler  # noqa: E402
from e2t.learn.fit import fit  # noqa: E402

# a tiny network, tiny windows: 4 training windows of the synthetic store's train split,
# 2 batches an epoch; TDS-small on emg2pose: jitter, shuffling and the electrode rotation
KW = dict(network="tds-small", seed=3, window=300, val_window=600, batch_size=2, progress=False)
EPOCHS = 3


def _last(run_dir) -> dict:
    return torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)


def _weights(ck: dict) -> dict:
    return {k: v for k, v in ck["state_dict"].items()}


def _same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(a[k].numpy(), b[k].numpy(), rtol=1e-6, atol=1e-7, err_msg=k)


@pytest.fixture(scope="module")
def whole(synth_store, tmp_path_factory):
    """The uninterrupted run: its losses and its last checkpoint."""
    run = tmp_path_factory.mktemp("whole") / "run"
    res = fit(synth_store, "emg2pose", epochs=EPOCHS, run_dir=run, **KW)
    steps_per_epoch = len(res.losses) // EPOCHS
    assert steps_per_epoch >= 2 and len(res.losses) == EPOCHS * steps_per_epoch  # stops mid-epoch exist
    return res, _last(run)


def test_a_run_stopped_anywhere_resumes_exactly(synth_store, whole, tmp_path):
    ref, ref_last = whole
    n = len(ref.losses)
    run = tmp_path / "run"
    losses: list[float] = []
    for stop in (1, 3, None):  # mid-epoch 0, mid-epoch 1, then to the end (each resumed from the last)
        last = run / "checkpoints" / "last.ckpt"
        res = fit(synth_store, "emg2pose", epochs=EPOCHS, max_steps=stop, run_dir=run, resume=last if last.is_file() else None, **KW)
        losses += res.losses
        ck = _last(run)
        assert ck["global_step"] == (stop or n)  # last.ckpt: the last step's state, rewritten by every resumed run
    assert len(losses) == n
    np.testing.assert_allclose(losses, ref.losses, rtol=1e-6, atol=0)
    _same_weights(_weights(ck), _weights(ref_last))
    for k in ("optimizer_states",):  # Adam's moments too
        a, b = ck[k][0]["state"], ref_last[k][0]["state"]
        for p in a:
            np.testing.assert_allclose(a[p]["exp_avg"].numpy(), b[p]["exp_avg"].numpy(), rtol=1e-6, atol=1e-9)


def test_sampler_resumes_its_rank_share_mid_epoch():
    class Windows:
        jitter, epoch = False, 0

        def __len__(self):
            return 10

    s = EpochSampler(Windows(), shuffle=True, seed=5, rank=1, world=2)
    s.set_epoch(4)
    full = [i for _, i in s]
    s.resume_at(4, 2)
    assert [i for _, i in s] == full[2:]  # the first 2 windows of this rank's share left out, once
    assert [i for _, i in s] == full
    s.resume_at(3, 1)  # an epoch other than the one iterated: nothing left out
    s.set_epoch(4)
    assert [i for _, i in s] == full


def test_cli_train_resume_continues_from_the_stop(synth_store, whole, tmp_path, capsys):
    from e2t.cli import main

    ref, ref_last = whole
    n = len(ref.losses)
    args = ["train", str(synth_store), "--task", "emg2pose", "--network", "tds-small", "--seed", "3", "--window", "300", "--val-window", "600",
            "--batch-size", "2", "--epochs", str(EPOCHS), "-o", str(tmp_path / "m.pt"), "--quiet"]  # fmt: skip
    assert main([*args, "--max-steps", "3"]) == 0
    assert _last(tmp_path / "m.run")["global_step"] == 3
    assert main([*args, "--resume"]) == 0
    assert f"{n - 3} steps" in capsys.readouterr().out  # the steps after the stop, not a restarted epoch
    _same_weights(_weights(_last(tmp_path / "m.run")), _weights(ref_last))


def test_benchmark_resumes_an_interrupted_model(synth_store, whole, tmp_path):
    from e2t.learn import benchmark

    ref, ref_last = whole
    n = len(ref.losses)

    def plan(steps):
        kw = {k: v for k, v in KW.items() if k not in ("network", "progress")}
        kw.update(epochs=EPOCHS, max_steps=steps)
        return benchmark.Plan(store=str(synth_store), out=tmp_path / "bench", networks=("tds-small",), quick=True, train_kw=kw,
                              eval_window=1000, eval_batch=2, device=None, use_config=False)  # fmt: skip

    benchmark.model(plan(3), "emg2pose", "tds-small")
    (tmp_path / "bench" / "models" / "emg2pose" / "tds-small.pt").unlink()  # killed before it saved the model
    run = tmp_path / "bench" / "runs" / "emg2pose" / "tds-small"
    assert _last(run)["global_step"] == 3
    benchmark.model(plan(n), "emg2pose", "tds-small")  # started again: resumes from last.ckpt
    _same_weights(_weights(_last(run)), _weights(ref_last))
