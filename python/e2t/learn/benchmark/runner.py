"""`e2t benchmark`'s run: the plan made from its flags, the models trained, the cells
scored, the tables, the figure and the learning curves written (`run`)."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl

from e2t.learn.benchmark.cells import evaluate_all, train_parallel
from e2t.learn.benchmark.figures import figure, learning_curves
from e2t.learn.benchmark.plan import NO_EARLY_STOP, PRESETS, Plan, networks, preset_settings, share_seconds, write_atomic
from e2t.errors import BenchmarkError
from e2t.learn.benchmark.report import rows_legend, tables


def run(
    store,
    out,
    *,
    quick: bool = False,
    preset: str | None = None,
    budget_minutes: float | None = None,
    nets: tuple[str, ...] | None = None,
    steps: int | None = None,
    accelerator: str = "auto",
    devices="auto",
    precision: str | None = "auto",
    workers: int = 0,
    eval_window: int | None = None,
    eval_batch: int = 8,
    reset_s: float = 5.0,
    control_loss: str | None = None,
    emg2pose: str | None = None,
    output_init: str | None = None,
    jobs: int = 1,
    threads: int = 1,
    progress: bool = True,
) -> dict[str, Path]:
    """Train what is missing, evaluate every cell, write the tables, the figure and the
    learning curves. `preset` ("cpu"): the small networks with `PRESETS`' settings;
    `budget_minutes`: the training's wall time, split evenly over the models still to
    train (Lightning's `max_time` per model), `jobs` of them at a time (`jobs` > 1: in
    that many processes, before the evaluation; `train_parallel`), each on `threads`
    torch threads (the default 1: a model's bits are then the same on any machine and
    under any `jobs`; torch's own default, the machine's cores, would make them
    depend on the machine). Returns the paths written."""
    from e2t.learn.lightning import lightning_module

    lightning_module()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from e2t.models import network_names

    if preset is not None and preset not in PRESETS:
        raise BenchmarkError(f"unknown preset {preset!r}; presets: {', '.join(PRESETS)}")
    if quick and preset:
        raise BenchmarkError("--quick and --preset are two different runs: pick one")
    small = quick or preset is not None
    nets = tuple(nets) if nets else networks(small)
    unknown = [n for n in nets if n not in network_names()]
    if unknown:
        raise BenchmarkError(f"unknown network(s) {unknown}; networks: {', '.join(network_names())}")
    if not reset_s > 0:
        raise BenchmarkError(f"the simulation's reset period must be > 0 s, got {reset_s}")
    if not (isinstance(jobs, int) and jobs >= 1):
        raise BenchmarkError(f"--jobs must be a whole number >= 1, got {jobs!r}")
    if not (isinstance(threads, int) and threads >= 1):
        raise BenchmarkError(f"--threads must be a whole number >= 1, got {threads!r}")
    kw: dict = {"accelerator": accelerator, "devices": devices, "precision": precision, "workers": workers}
    if control_loss is not None:
        kw["control_loss"] = control_loss
    if emg2pose is not None:
        kw["emg2pose"] = emg2pose
    if output_init is not None:
        kw["output_init"] = output_init
    ew = eval_window
    plan_kw: dict = {}  # the preset's settings of the plan (Plan.cldm_lr, Plan.cldm_samples, Plan.per_network)
    if quick:
        kw.update(window=600, val_window=1000, batch_size=4, epochs=10**6, patience=NO_EARLY_STOP, max_steps=steps or 3)
        ew = ew or 1000
    elif preset is not None:
        p, plan_kw = preset_settings(preset, budget=budget_minutes is not None, steps=steps)
        preset_ew = p.pop("eval_window")
        ew = ew or preset_ew
        kw.update(p)
    elif steps is not None:
        kw["max_steps"] = steps
    if budget_minutes is not None:
        if not budget_minutes > 0:
            raise BenchmarkError(f"--budget must be > 0 minutes, got {budget_minutes}")
        kw["max_time_s"] = share_seconds(out, nets, budget_minutes, jobs)
    dev = None
    try:
        import torch

        dev = "cuda" if accelerator in ("auto", "gpu", "cuda") and torch.cuda.is_available() else None
    except ImportError:
        pass
    plan = Plan(
        str(store), out, nets, quick, {k: v for k, v in kw.items() if k != "max_time_s"}, ew or 10000, eval_batch, dev,
        reset_s=float(reset_s), use_config=not small, max_time_s=kw.get("max_time_s"), threads=threads, **plan_kw,
    )  # fmt: skip
    (out / "benchmark.json").write_text(json.dumps({
        "store": str(store), "networks": list(nets), "quick": quick, "preset": preset, "budget_minutes": budget_minutes,
        "train": {k: v for k, v in kw.items() if k != "devices"}, "train_threads": threads, "eval_window": plan.eval_window, **plan_kw,
        "simulation": {"two_step_sim": f"protocol run, reset every {plan.reset_s:g} s", "two_step_sim_run": "protocol run, reset once per run"},
        "std": "across users, population (ddof 0)",
    }, indent=1))  # fmt: skip
    if jobs > 1:
        train_parallel(plan, jobs, progress)
    cells = evaluate_all(plan, progress, jobs)
    df, t1, t2 = tables(cells, nets)
    paths = {"csv": out / "results.csv", "table1_md": out / "table1.md", "table2_md": out / "table2.md", "table1_csv": out / "table1.csv", "table2_csv": out / "table2.csv"}
    write_atomic(paths["csv"], lambda p: df.write_csv(p))
    for k in (1, 2):
        write_atomic(paths[f"table{k}_csv"], lambda p, k=k: df.filter(pl.col("table") == k).drop("table").write_csv(p))
    head = (
        "mean ± std across users (std: population, ddof 0); **bold**: the best network of its column when better than every other row "
        "(the floor excepted) by a two-sided Wilcoxon signed-rank test across users, p < 0.05; (best): the best network, not significantly so; "
        "(p=): the test against the best network. Reference rows: the training split's per-channel mean as a predictor, and in the simulation "
        "columns the recorded controls simulated under the same protocol (the floor). results.csv: gap_closed = (mean row - cell) / (mean row - floor).\n\n"
    )
    sim_note = f"Simulation: the model predicts each valid run whole; MyoHand starts from the recorded state at its first frame and is reset to the recorded state every {plan.reset_s:g} s, or once per run.\n\n"
    head1 = "Table 1: angular error (degrees, lower is better), " + head + sim_note
    head2 = "Table 2: sEMG -> tendon controls, RMSE and MAE, " + head
    how = ("\nHow each row's models were trained (DIR/models, DIR/losses.json; left context: the samples before a window's first output "
           "that the network reads, 0 for one that sees its window whole, NeuroPose and the CLDM's pieces):\n\n")
    legend1, legend2 = rows_legend(plan, ("emg2pose", "tendon2pose", "emg2tendon")), rows_legend(plan, ("emg2tendon",))
    write_atomic(paths["table1_md"], lambda p: Path(p).write_text(head1 + t1 + how + legend1))
    write_atomic(paths["table2_md"], lambda p: Path(p).write_text(head2 + t2 + how + legend2))
    fig = figure(df, out / "table1.png", nets)
    if fig is not None:
        paths["figure"] = fig
    curves = learning_curves(out, out / "curves.png")
    if curves is not None:
        paths["curves"] = curves
    return paths


__all__ = ["run"]
