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

from e2t.learn import benchmark
from e2t.learn.benchmark import cells as bcells, plan as bplan
from e2t.learn.checkpoint import load, save  # noqa: E402
from e2t.learn.evaluate import evaluate, two_step  # noqa: E402
from e2t.convert.driver import convert  # noqa: E402
from e2t.store import open_store  # noqa: E402

NETS = ("sensingdynamics-small", "neuropose-small", "tds-small", "vemg2pose-regression-small")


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
    mean_row = base + 5.0
    cells = {}
    for g in benchmark.GROUPS:
        for s in benchmark.SETTINGS:
            cells[(s, "tds", g)] = _users(dict(zip(users, base)))
            cells[(s, "neuropose", g)] = _users(dict(zip(users, base + rng.uniform(0.5, 1.0, 6))))  # worse for every user
            cells[(s, "vemg2pose-regression", g)] = "—"
            cells[(s, benchmark.MEAN, g)] = _users(dict(zip(users, mean_row)))
            cells[(s, benchmark.FLOOR, g)] = _users(dict(zip(users, base - 4.0))) if s in benchmark.SIM_SETTINGS else "—"
    df, t1, t2 = benchmark.tables(cells, ("neuropose", "tds", "vemg2pose-regression"))
    row = df.filter((pl.col("table") == 1) & (pl.col("group") == "user") & (pl.col("setting") == "emg2pose") & (pl.col("network") == "neuropose"))
    # exact two-sided signed-rank p-value with all 6 differences of one sign: 2 / 2**6
    assert row["p_vs_best"][0] == pytest.approx(2 / 64) and row["best"][0] == "tds"
    assert row["mean"][0] == pytest.approx(float(np.mean(cells[("emg2pose", "neuropose", "user")]["angle_mae_deg"].to_numpy())))
    assert row["std"][0] == pytest.approx(float(np.std(cells[("emg2pose", "neuropose", "user")]["angle_mae_deg"].to_numpy())))
    assert row["emg2pose_config"][0] == "regression_neuropose"
    # the share of the gap from the mean row closed: to 0 outside the simulation, to the floor in it
    tds = df.filter((pl.col("table") == 1) & (pl.col("group") == "user") & (pl.col("network") == "tds"))
    gap = dict(zip(tds["setting"].to_list(), tds["gap_closed"].to_list()))
    assert gap["emg2pose"] == pytest.approx(5.0 / np.mean(mean_row)) and gap["two_step_sim"] == pytest.approx(5.0 / 9.0)
    lines = t1.splitlines()
    assert lines[0] == "| Test Set | Row | " + " | ".join(benchmark.SETTINGS.values()) + " |"
    tds_line = next(line for line in lines if "| TDS (regression_emg2pose) |" in line)
    assert tds_line.count("**") == 10 and f"**{np.mean(base):.1f} ± {np.std(base):.1f}**" in tds_line  # best, p < 0.05 against every row
    assert "(p=0.031)" in next(line for line in lines if "| NeuroPose (regression_neuropose) |" in line)
    floor_line = next(line for line in lines if benchmark.REF_LABELS[benchmark.FLOOR] in line)
    assert floor_line.count("—") == 3 and "**" not in floor_line  # the floor: in the simulation columns only, never bold
    assert "User, Stage" in t1 and t2.splitlines()[0] == "| Test Set | Row | RMSE | MAE |"
    # better on average but not for enough users: the best, not bold
    few = {k: (_users(dict(zip(users[:4], v["angle_mae_deg"].to_list()[:4]))) if isinstance(v, pl.DataFrame) else v) for k, v in cells.items()}
    df4, t4, _ = benchmark.tables(few, ("neuropose", "tds"))
    assert "**" not in t4 and "(best)" in t4  # 4 users: the smallest two-sided p is 2 / 16 = 0.125
    assert not df4["bold"].any()


def test_grid_includes_the_cldm_when_present(monkeypatch):
    import e2t.models
    from e2t.models import needs_initial_pose

    monkeypatch.setattr(e2t.models, "cldm_available", lambda: True)
    assert benchmark.networks(True) == (*NETS, "cldm-small") and benchmark.networks(False)[-1] == "cldm"
    monkeypatch.setattr(e2t.models, "cldm_available", lambda: False)
    assert benchmark.networks(True) == NETS
    assert not any(needs_initial_pose(n) for n in benchmark.networks(False))  # tracking variants only on request


def test_simulation_protocols_and_the_floor(store):
    from e2t.learn.sim_eval import evaluate_simulated

    kw = dict(split="test", window=1000, batch_size=8, progress=False)
    floors = [evaluate_simulated(None, store, protocol="run", reset_s=r, **kw)[1]["pooled_angle_mae_deg"] for r in (None, 0.5)]
    _, window_floor = evaluate_simulated(None, store, **kw)
    # the recorded controls replay the recorded run exactly, however often the state is reset
    assert floors[0] == pytest.approx(floors[1], abs=0.02) and floors[0] < 2.0 and window_floor["pooled_angle_mae_deg"] < 2.0
    const = benchmark.constant_predictor(np.full(39, 0.3), 16)
    once = evaluate_simulated(const, store, protocol="run", **kw)[1]["pooled_angle_mae_deg"]
    often = evaluate_simulated(const, store, protocol="run", reset_s=0.1, **kw)[1]["pooled_angle_mae_deg"]
    assert often < once  # reset to the recorded state every 0.1 s, wrong controls drift less far
    with pytest.raises(Exception, match="protocol"):
        evaluate_simulated(None, store, protocol="sometimes", **kw)


def test_quick_benchmark_end_to_end_and_resumed(store, tmp_path, monkeypatch, capsys):
    from e2t.cli import main

    monkeypatch.setitem(sys.modules, "e2t.learn.sim_eval", None)  # the simulation column says what it needs
    out = tmp_path / "bench"
    args = ["benchmark", str(store), "--out", str(out), "--quick", "--networks", ",".join(NETS), "--max-steps", "1", "--quiet"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    t1, t2 = (out / "table1.md").read_text(), (out / "table2.md").read_text()
    assert t1 in printed and t2 in printed
    labels = [benchmark.label(n) for n in NETS]
    assert labels == ["SensingDynamics (small)", "NeuroPose (small; regression_neuropose)", "TDS (small; regression_emg2pose)", "vemg2pose (small; regression_vemg2pose)"]
    (t1_rows, legend1), (t2_rows, legend2) = (t.split("\nHow each row's models were trained") for t in (t1, t2))
    for lab in (*labels, *benchmark.REF_LABELS.values()):
        assert t1_rows.count(f"| {lab} |") == 3  # one row per test group
    assert t2_rows.count(f"| {labels[3]} |") == 0 and t2_rows.count(f"| {labels[2]} |") == 3 and t2.count(benchmark.REF_LABELS[benchmark.FLOOR]) == 0
    # under each table, how each row's models were trained, read from their checkpoints
    tds = load(out / "models" / "emg2pose" / "tds-small.pt")[0]
    row = next(line for line in legend1.splitlines() if line.startswith(f"| {labels[2]} | sEMG -> pose |"))
    assert f"| {sum(p.numel() for p in tds.parameters()):,} | {tds.left_context:,} | 600 / 1,000 | 4 | 0.001 |" in row and "| 1 steps |" in row
    assert legend2.count(f"| {labels[2]} | sEMG -> controls |") == 1 and "controls -> pose" not in legend2 and "| controls: L1 |" in legend2
    assert legend1.count(f"| {labels[3]} | ") == 2  # vemg2pose's two models (sEMG -> pose, controls -> pose)
    assert len(legend1.splitlines()) == 4 + 3 * 3 + 2 and len(legend2.splitlines()) == 4 + 3  # a heading and a blank, the header, a line per model
    assert t1.count(benchmark.NO_SIM) == 2 * 3 * 5 and (out / "table1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    df = pl.read_csv(out / "results.csv")
    assert df.filter(pl.col("table") == 1).height == 3 * 5 * 6 and df.filter(pl.col("table") == 2).height == 3 * 2 * 4
    # the mean row: the training split's per-channel mean, scored as a model
    mean_pose = benchmark.training_mean(store, "joint_angles")
    st = open_store(store)
    direct = [np.asarray(st.session(n).joint_angles[:], dtype=np.float64)[np.asarray(st.session(n).ik_valid[:])] for n in st.sessions(split="train")]
    np.testing.assert_allclose(mean_pose, np.concatenate(direct).mean(axis=0), rtol=1e-9)
    _, sm = evaluate(benchmark.constant_predictor(mean_pose, 16), store, "emg2pose", split="test", generalization="stage", window=1000)
    cell = df.filter((pl.col("table") == 1) & (pl.col("group") == "stage") & (pl.col("network") == benchmark.MEAN) & (pl.col("setting") == "emg2pose"))
    assert cell["mean"][0] == pytest.approx(sm["angle_mae_deg"], rel=1e-9)
    # a cell is the model's score, as e2t evaluate gives it
    model, _ = load(out / "models" / "emg2pose" / "tds-small.pt")
    _, s = evaluate(model, store, "emg2pose", split="test", generalization="stage", window=1000)
    cell = df.filter((pl.col("table") == 1) & (pl.col("group") == "stage") & (pl.col("network") == "tds-small") & (pl.col("setting") == "emg2pose"))
    assert cell["mean"][0] == pytest.approx(s["angle_mae_deg"], rel=1e-9)
    chain = two_step(load(out / "models" / "emg2tendon" / "tds-small.pt")[0], load(out / "models" / "tendon2pose" / "vemg2pose-regression-small.pt")[0])
    _, s2 = evaluate(chain, store, "emg2pose", split="test", generalization="user", window=1000)
    cell = df.filter((pl.col("group") == "user") & (pl.col("network") == "vemg2pose-regression-small") & (pl.col("setting") == "two_step"))
    assert cell["mean"][0] == pytest.approx(s2["angle_mae_deg"], rel=1e-9)  # vemg2pose's first step is TDS's

    # killed: a model trained but not saved, a table and a score not written; started again
    models = sorted((out / "models").rglob("*.pt"))
    stamps = {p: p.stat().st_mtime_ns for p in models}
    lost = out / "models" / "emg2pose" / "neuropose-small.pt"
    before, _ = load(lost)
    lost.unlink()
    (out / "table1.md").unlink()
    (out / "scores" / "emg2pose" / "neuropose-small" / "user.parquet").unlink()
    assert main(args) == 0
    assert (out / "table1.md").read_text() == t1 and (out / "table2.md").read_text() == t2
    assert all(p.stat().st_mtime_ns == stamps[p] for p in models if p != lost)  # nothing else retrained
    again, _ = load(lost)  # the interrupted run resumed from its last checkpoint: the same weights
    for a, b in zip(before.state_dict().values(), again.state_dict().values()):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    assert main(["benchmark", str(store), "--out", str(out), "--networks", "tds,nothing"]) == 2
    assert "unknown network" in capsys.readouterr().err


def test_synth_test_groups_with_several_users():
    from e2t.source.synth import plan_dataset

    plans = plan_dataset(48, 60.0, 0, test_users=6)  # the CPU recipe's store
    assert len({p.user for p in plans}) == 16
    for g in benchmark.GROUPS:
        assert len({p.user for p in plans if p.generalization == g}) == 6  # enough users for a Wilcoxon p below 0.05
    train_users = {p.user for p in plans if p.split == "train"}
    assert not train_users & {p.user for p in plans if p.generalization in ("user", "user_stage")}  # held out
    assert {p.user for p in plans if p.generalization == "stage"} <= {p.user for p in plans if p.split != "test"}  # known users, a new stage
    with pytest.raises(ValueError, match="test group"):
        plan_dataset(10, 1.0, 0, test_users=4)


def test_presets_budget_and_curves_checked(tmp_path):
    with pytest.raises(benchmark.BenchmarkError, match="pick one"):
        benchmark.run("nowhere", tmp_path / "a", quick=True, preset="cpu")
    with pytest.raises(benchmark.BenchmarkError, match="unknown preset"):
        benchmark.run("nowhere", tmp_path / "a", preset="gpu-farm")
    with pytest.raises(benchmark.BenchmarkError, match="budget"):
        benchmark.run("nowhere", tmp_path / "a", preset="cpu", budget_minutes=0)
    assert benchmark.networks(True)[:4] == NETS  # the preset's networks are the small ones
    # a fixed number of steps with early stopping; under a time budget, neither: the best checkpoint picks the model
    steps, plan_kw = benchmark.preset_settings("cpu")
    assert (steps["max_steps"], steps["patience"], plan_kw["cldm_lr"], plan_kw["cldm_samples"]) == (1500, 8, 1e-3, 2)
    # the stateful decoders (TDS's MLP, vemg2pose's LSTM) train on windows as long as the validation windows; the others on the preset's
    stateful = ("tds-small", "vemg2pose-regression-small")
    assert plan_kw["per_network"] == {n: {"window": steps["val_window"]} for n in stateful} and steps["window"] == 1000
    plan = benchmark.Plan("s", tmp_path, NETS, False, steps, 2000, 8, None, use_config=False, **plan_kw)
    assert {n: bplan.train_kw(n, "emg2pose", plan)["window"] for n in NETS} == {n: 2000 if n in stateful else 1000 for n in NETS}
    timed, _ = benchmark.preset_settings("cpu", budget=True)
    assert "max_steps" not in timed and timed["patience"] > timed["epochs"]  # never reached
    assert {k: v for k, v in timed.items() if k != "patience"} == {k: v for k, v in steps.items() if k not in ("patience", "max_steps")}
    assert benchmark.preset_settings("cpu", budget=True, steps=7)[0]["max_steps"] == 7
    # learning curves from the runs' CSV logs, one panel per task
    log = tmp_path / "out" / "runs" / "emg2pose" / "tds-small" / "csv" / "version_0"
    log.mkdir(parents=True)
    rows = ["epoch,step,train_loss_step,val_loss"] + [f"0,{k},{1.0 / (k + 1)}," for k in range(40)] + ["0,39,,0.05"]
    (log / "metrics.csv").write_text("\n".join(rows) + "\n")
    got = benchmark.learning_curves(tmp_path / "out", tmp_path / "out" / "curves.png")
    assert got is not None and got.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert benchmark.learning_curves(tmp_path / "empty", tmp_path / "c.png") is None  # nothing trained: no figure
    (tmp_path / "bare" / "runs" / "cldm" / "cldm-small").mkdir(parents=True)  # the CLDMs' stages keep no CSV log
    assert benchmark.learning_curves(tmp_path / "bare", tmp_path / "c.png") is None  # so no empty panel


def test_budget_is_split_over_regressors_and_cldm_stages(tmp_path):
    """--budget counts each regressor still to train once and each CLDM stage once: a
    diffusion model per task and each autoencoder its tasks share (EMG, controls, joint
    angles) once; what is on disk already is not counted."""
    nets = ("tds-small", "cldm-small")
    # tds-small: emg2tendon, emg2pose, tendon2pose; cldm-small: 3 diffusion models + 3 autoencoders
    assert bplan.stages_to_train(tmp_path, nets) == 3 + 3 + 3
    cl = tmp_path / "runs" / "cldm" / "cldm-small"
    cl.mkdir(parents=True)
    (cl / "ae-emg-cldm-small.pt").write_bytes(b"")
    (tmp_path / "models" / "emg2pose").mkdir(parents=True)
    (tmp_path / "models" / "emg2pose" / "tds-small.pt").write_bytes(b"")
    assert bplan.stages_to_train(tmp_path, nets) == 2 + 3 + 2
    (tmp_path / "models" / "emg2pose" / "cldm-small.pt").write_bytes(b"")
    assert bplan.stages_to_train(tmp_path, nets) == 2 + 2 + 2  # emg2tendon, tendon2pose: ctrl, joint_angles


def test_jobs_share_the_budget_and_keep_a_cldm_in_one_process(tmp_path):
    """--jobs J: the budget is wall time, so each stage gets J times the serial share,
    but no more than lets a CLDM's stages (one process, in turn) finish within it; a
    CLDM's tasks are one group (they share autoencoders), scheduled first."""
    nets = ("tds-small", "cldm-small")  # 3 regressors + 6 CLDM stages
    assert bplan.share_seconds(tmp_path, nets, 9.0, 1) == pytest.approx(60.0)
    assert bplan.share_seconds(tmp_path, nets, 9.0, 2) == pytest.approx(9 * 60 / 6)  # capped by the CLDM's 6 stages
    assert bplan.share_seconds(tmp_path, ("tds-small", "sensingdynamics-small"), 9.0, 2) == pytest.approx(9 * 60 * 2 / 6)
    assert bplan.share_seconds(tmp_path, ("tds-small",), 9.0, 8) == pytest.approx(9 * 60)  # never more than the budget
    groups = bcells.training_groups(bplan.models_to_train(tmp_path, nets))
    assert groups[0] == [("emg2pose", "cldm-small"), ("emg2tendon", "cldm-small"), ("tendon2pose", "cldm-small")]
    assert sorted(g[0] for g in groups[1:]) == [("emg2pose", "tds-small"), ("emg2tendon", "tds-small"), ("tendon2pose", "tds-small")]
    with pytest.raises(benchmark.BenchmarkError, match="--jobs"):
        benchmark.run("nowhere", tmp_path / "a", quick=True, jobs=0)


def test_jobs_train_the_same_models_as_one_process(store, tmp_path):
    """Models trained by two processes at once (`--jobs 2`) are the ones a serial run
    trains, bit for bit (the same steps from the same seed, on the same `--threads`,
    1 by default, whatever the machine's cores: torch's thread count changes the order
    of float32 sums), every one noted in losses.json with that count, and the tables
    are the same bytes (scored by two processes too). The serial run gives the process
    its own thread count back."""
    import os

    import torch

    nets = ("sensingdynamics-small", "tds-small")
    kw = dict(quick=True, nets=nets, steps=2, progress=False)
    threads, mine = 1, torch.get_num_threads()
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sys.modules, "e2t.learn.sim_eval", None)
        benchmark.run(store, tmp_path / "serial", **kw)
        assert torch.get_num_threads() == mine
        mp.setattr(os, "cpu_count", lambda: 64)  # a bigger machine: the workers' threads are still --threads'
        benchmark.run(store, tmp_path / "jobs", jobs=2, **kw)
    with pytest.raises(benchmark.BenchmarkError, match="--threads"):
        benchmark.run(store, tmp_path / "x", threads=0, **kw)
    import json

    a, b = (json.loads((tmp_path / d / "losses.json").read_text()) for d in ("serial", "jobs"))
    assert sorted(a) == sorted(b) and len(b) == 6 and all(b[k]["steps"] == a[k]["steps"] == 2 for k in b)
    assert {v["threads"] for v in a.values()} == {v["threads"] for v in b.values()} == {threads}  # to the end of each training
    for p in sorted((tmp_path / "serial" / "models").rglob("*.pt")):
        m1, _ = load(p)
        m2, _ = load(tmp_path / "jobs" / p.relative_to(tmp_path / "serial"))
        for (k, x), y in zip(m1.state_dict().items(), m2.state_dict().values()):
            np.testing.assert_array_equal(y.numpy(), x.numpy(), err_msg=f"{p} {k}")

    def pids(d):  # TensorBoard names its event files events.out.tfevents.<time>.<host>.<pid>.<n>
        return {int(f.name.split(".")[-2]) for f in (tmp_path / d / "runs").rglob("events.out.tfevents.*")}

    assert pids("serial") == {os.getpid()} and len(pids("jobs")) >= 1 and os.getpid() not in pids("jobs")  # trained elsewhere
    # scored in two processes too, by row and test group, on the same one thread: the same bytes
    for f in ("results.csv", "table1.md", "table2.md"):
        assert (tmp_path / "jobs" / f).read_bytes() == (tmp_path / "serial" / f).read_bytes(), f
    assert "n/a" in (tmp_path / "jobs" / "table1.md").read_text()  # the workers too left the simulation out, as this process has none


def test_memo_gives_a_repeated_call_its_first_output():
    """The CLDM's outputs are memoised by the input's bytes: a repeated input is not
    computed again and gets the same values (a copy); any other input, or inputs past
    the byte limit, are computed."""
    import torch

    calls = []

    def sample(x):  # stands for a sampler: a different draw at every call
        calls.append(x.shape)
        return x * 2 + torch.rand(x.shape, generator=torch.Generator().manual_seed(len(calls)))

    memo = bcells.Memo(sample)
    x = torch.arange(12.0).reshape(1, 3, 4)
    a = memo(x)
    b = memo(x.clone())
    assert len(calls) == 1 and memo.hits == 1 and torch.equal(a, b)
    b += 1  # the caller's copy, not the kept one
    assert torch.equal(memo(x), a) and len(calls) == 1
    c = memo(x + 1)
    assert len(calls) == 2 and not torch.equal(c, a)
    tight = bcells.Memo(sample, limit=0)
    tight(x), tight(x)
    assert len(calls) == 4 and tight.hits == 0


def test_cpu_preset_gives_the_cldm_its_own_rate_and_samples(tmp_path, monkeypatch):
    """The preset's `cldm_lr` reaches the CLDM's stages (fit_stages' `lr`) and not the
    regressors' `fit`; `cldm_samples` is what the loaded CLDM averages."""
    from e2t.models import cldm_available

    if not cldm_available():
        pytest.skip("needs e2t.models.cldm (diffusers)")
    from e2t.learn import cldm_stages
    from e2t.learn import fit as fitting
    from e2t.models import cldm

    seen: dict = {}

    def fake_stages(store, task_name, out, network, **kw):
        seen["stages"] = kw
        raise RuntimeError("stop here")

    def fake_fit(store, task_name, **kw):
        seen["fit"] = kw
        raise RuntimeError("stop here")

    monkeypatch.setattr(cldm_stages, "fit_stages", fake_stages)
    monkeypatch.setattr(fitting, "fit", fake_fit)
    for net in ("cldm-small", "tds-small"):
        with pytest.raises(RuntimeError, match="stop here"):
            fitting.train_network("STORE", "emg2tendon", net, tmp_path / net, lr=3e-3, cldm_lr=1e-3, progress=False)
    assert seen["stages"]["lr"] == 1e-3
    assert seen["fit"]["lr"] == 3e-3 and "cldm_lr" not in seen["fit"]
    p = benchmark.PRESETS["cpu"]
    plan = benchmark.Plan("STORE", tmp_path, ("cldm-small",), False, {}, 2000, 8, None, cldm_lr=p["cldm_lr"], cldm_samples=p["cldm_samples"])
    m = cldm.build("cldm-small", __import__("e2t.learn.tasks", fromlist=["task"]).task("emg2tendon"))
    path = tmp_path / "models" / "emg2tendon" / "cldm-small.pt"
    save(m, path, "emg2tendon", network="cldm-small")
    got = benchmark.model(plan, "emg2tendon", "cldm-small")
    assert got.samples == p["cldm_samples"] != m.cfg.samples
    assert isinstance(got.forward, bcells.Memo) and benchmark.model(plan, "emg2tendon", "cldm-small") is got


def test_rows_legend_reads_the_cldm_stages(tmp_path):
    """The rows' legend gives a CLDM's pieces, latent and sampler from its checkpoint,
    and each stage's steps, the autoencoders' reconstruction R^2 and the diffusion
    model's validation loss from its stage files in DIR/runs/cldm/."""
    pytest.importorskip("diffusers")
    from e2t.learn.cldm_stages import save_stage, stage_report
    from e2t.learn.tasks import task
    from e2t.models import cldm

    m = cldm.build("cldm-small", task("emg2tendon"))
    save(m, tmp_path / "models" / "emg2tendon" / "cldm-small.pt", "emg2tendon", network="cldm-small")
    folder = tmp_path / "runs" / "cldm" / "cldm-small"
    folder.mkdir(parents=True)
    save_stage(folder / "cldm-small-emg2tendon.pt", {"stage": "diffusion"}, m, {"step": 7365, "val_loss": 0.21889})
    save_stage(folder / "ae-emg-cldm-small.pt", {"stage": "autoencoder"}, m.input_ae, {"step": 5522, "r2": 0.326})
    save_stage(folder / "ae-ctrl-cldm-small.pt", {"stage": "autoencoder"}, m.output_ae, {"step": 6770, "r2": 0.624})
    plan = benchmark.Plan("s", tmp_path, ("cldm-small",), False, {"batch_size": 16}, 2000, 8, None, cldm_lr=1e-3, cldm_samples=2)
    lines = benchmark.rows_legend(plan, ("emg2pose", "emg2tendon")).splitlines()
    assert len(lines) == 3  # the header, and the one model DIR has
    line = lines[-1]
    assert line.startswith("| CLDM (small) | sEMG -> controls |") and f"| {sum(p.numel() for p in m.parameters()):,} | 0 |" in line
    assert "| pieces of 64 (latent 4 channels at 1/2 the rate) | 16 | 0.001 |" in line and "mean of 2 samples" in line
    assert "| diffusion 7,365 steps; sEMG autoencoder 5,522 steps, R^2 0.33; controls autoencoder 6,770 steps, R^2 0.62 | 0.2189 (diffusion) |" in line
    assert stage_report(folder / "missing.pt") is None
