"""`e2t benchmark`: the paper's tables from a store, end to end (quick), resumed, and
their statistics."""

from __future__ import annotations

import sys

import numpy as np
import polars as pl
import pytest

pytest.importorskip("torch")
pytest.importorskip("lightning")
pytest.importorskip("scipy")

from e2t import benchmark, train  # noqa: E402
from e2t.convert import convert  # noqa: E402

NETS = ("sensingdynamics-small", "neuropose-small", "tds-small", "vemg2pose-small")


@pytest.fixture(scope="module")
def store(synth_dir, tmp_path_factory):
    dst = tmp_path_factory.mktemp("bench") / "store.zarr"
    assert convert(synth_dir, dst, workers=0, progress=False).failed == 0
    return dst


def _users(values: dict[str, float]) -> pl.DataFrame:
    return pl.DataFrame({"user": list(values), "windows": [1] * len(values), "angle_mae_deg": list(values.values())})


def test_tables_bold_the_best_and_test_against_it():
    users = [f"u{i}" for i in range(6)]
    rng = np.random.default_rng(0)
    base = rng.uniform(10, 12, 6)
    cells = {}
    for g in benchmark.GROUPS:
        for s in benchmark.SETTINGS:
            cells[(s, "tds", g)] = _users(dict(zip(users, base)))
            cells[(s, "neuropose", g)] = _users(dict(zip(users, base + rng.uniform(0.5, 1.0, 6))))  # worse for every user
            cells[(s, "vemg2pose", g)] = "—"
    df, t1, t2 = benchmark.tables(cells, ("neuropose", "tds", "vemg2pose"))
    row = df.filter((pl.col("table") == 1) & (pl.col("group") == "user") & (pl.col("setting") == "emg2pose") & (pl.col("network") == "neuropose"))
    # exact two-sided signed-rank p-value with all 6 differences of one sign: 2 / 2**6
    assert row["p_vs_best"][0] == pytest.approx(2 / 64) and row["best"][0] == "tds"
    assert row["mean"][0] == pytest.approx(float(np.mean(cells[("emg2pose", "neuropose", "user")]["angle_mae_deg"].to_numpy())))
    assert row["std"][0] == pytest.approx(float(np.std(cells[("emg2pose", "neuropose", "user")]["angle_mae_deg"].to_numpy())))
    lines = t1.splitlines()
    assert lines[0] == "| Test Set | Network | sEMG-to-Pose | Tendon-to-Pose | Two-Step | Two-Step Simulation |"
    tds_line = next(line for line in lines if "| TDS |" in line)
    assert tds_line.count("**") == 8 and f"**{np.mean(base):.1f} ± {np.std(base):.1f}**" in tds_line
    assert "(p=0.031)" in next(line for line in lines if "| NeuroPose |" in line)
    assert "User, Stage" in t1 and t2.splitlines()[0] == "| Test Set | Network | RMSE | MAE |"


def test_grid_includes_the_cldm_when_present(monkeypatch):
    import e2t.models

    monkeypatch.setattr(e2t.models, "cldm_available", lambda: True)
    assert benchmark.networks(True) == (*NETS, "cldm-small") and benchmark.networks(False)[-1] == "cldm"
    monkeypatch.setattr(e2t.models, "cldm_available", lambda: False)
    assert benchmark.networks(True) == NETS


def test_quick_benchmark_end_to_end_and_resumed(store, tmp_path, monkeypatch, capsys):
    from e2t.cli import main

    monkeypatch.setitem(sys.modules, "e2t.sim_eval", None)  # the simulation column says what it needs
    out = tmp_path / "bench"
    args = ["benchmark", str(store), "--out", str(out), "--quick", "--networks", ",".join(NETS), "--max-steps", "1", "--quiet"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    t1, t2 = (out / "table1.md").read_text(), (out / "table2.md").read_text()
    assert t1 in printed and t2 in printed
    for lab in ("SensingDynamics (small)", "NeuroPose (small)", "TDS (small)", "vemg2pose (small)"):
        assert t1.count(f"| {lab} |") == 3  # one row per test group
    assert t2.count("| vemg2pose (small) |") == 0 and t2.count("| TDS (small) |") == 3
    assert t1.count(benchmark.NO_SIM) == 9 and (out / "table1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    df = pl.read_csv(out / "results.csv")
    assert df.filter(pl.col("table") == 1).height == 3 * 4 * 4 and df.filter(pl.col("table") == 2).height == 3 * 2 * 3
    # a cell is the model's score, as e2t evaluate gives it
    model, _ = train.load(out / "models" / "emg2pose" / "tds-small.pt")
    _, s = train.evaluate(model, store, "emg2pose", split="test", generalization="stage", window=1000)
    cell = df.filter((pl.col("table") == 1) & (pl.col("group") == "stage") & (pl.col("network") == "tds-small") & (pl.col("setting") == "emg2pose"))
    assert cell["mean"][0] == pytest.approx(s["angle_mae_deg"], rel=1e-9)
    chain = train.two_step(train.load(out / "models" / "emg2tendon" / "tds-small.pt")[0], train.load(out / "models" / "tendon2pose" / "vemg2pose-small.pt")[0])
    _, s2 = train.evaluate(chain, store, "emg2pose", split="test", generalization="user", window=1000)
    cell = df.filter((pl.col("group") == "user") & (pl.col("network") == "vemg2pose-small") & (pl.col("setting") == "two_step"))
    assert cell["mean"][0] == pytest.approx(s2["angle_mae_deg"], rel=1e-9)  # vemg2pose's first step is TDS's

    # killed: a model trained but not saved, a table and a score not written; started again
    models = sorted((out / "models").rglob("*.pt"))
    stamps = {p: p.stat().st_mtime_ns for p in models}
    lost = out / "models" / "emg2pose" / "neuropose-small.pt"
    before, _ = train.load(lost)
    lost.unlink()
    (out / "table1.md").unlink()
    (out / "scores" / "emg2pose" / "neuropose-small" / "user.parquet").unlink()
    assert main(args) == 0
    assert (out / "table1.md").read_text() == t1 and (out / "table2.md").read_text() == t2
    assert all(p.stat().st_mtime_ns == stamps[p] for p in models if p != lost)  # nothing else retrained
    again, _ = train.load(lost)  # the interrupted run resumed from its last checkpoint: the same weights
    for a, b in zip(before.state_dict().values(), again.state_dict().values()):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    assert main(["benchmark", str(store), "--out", str(out), "--networks", "tds,nothing"]) == 2
    assert "unknown network" in capsys.readouterr().err
