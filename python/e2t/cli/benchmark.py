"""The command line of `e2t benchmark`."""

from __future__ import annotations

from e2t.learn.benchmark import PRESETS, run


def _cmd_benchmark(args) -> int:
    nets = tuple(args.networks.split(",")) if args.networks else None
    paths = run(
        args.store, args.out, quick=args.quick, preset=args.preset, budget_minutes=args.budget, nets=nets, steps=args.max_steps,
        accelerator=args.accelerator, devices=args.devices, precision=args.precision, workers=args.workers, eval_window=args.window,
        eval_batch=args.batch_size, reset_s=args.sim_reset, control_loss=args.control_loss, emg2pose=args.emg2pose, output_init=args.output_init, jobs=args.jobs, threads=args.threads,
        progress=not args.quiet,
    )  # fmt: skip
    print(paths["table1_md"].read_text())
    print(paths["table2_md"].read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def add_commands(sub) -> None:
    from e2t.cli.learn import parse_devices

    b = sub.add_parser("benchmark", help="the paper's Tables 1 and 2: train what is missing, evaluate every network in every setting (needs PyTorch Lightning)")
    b.add_argument("store")
    b.add_argument("--out", required=True, help="folder for models, runs, scores, tables and figures (reused: a stopped benchmark resumes)")
    b.add_argument("--quick", action="store_true", help="the small networks, tiny windows and a few steps each: a check of the pipeline (< 10 min), not of the networks")
    b.add_argument("--preset", choices=tuple(PRESETS), default=None, help="cpu: the small networks trained long enough to learn on 2 CPU cores (docs/models.md)")
    b.add_argument("--budget", type=float, default=None, metavar="MINUTES", help="training (wall) time in all, split evenly over the models still to train, --jobs at a time")
    b.add_argument("--jobs", type=int, default=1, help="models trained at once, each in its own process, before the evaluation, which then runs in as many processes (default 1: each model when first needed, one process)")
    b.add_argument("--threads", type=int, default=1, help="torch threads per model while it trains, and per process while the cells are scored (default 1: the models' and the scores' bits are the same on any machine and under any --jobs; more changes their last bits)")
    b.add_argument("--networks", default=None, help="comma-separated networks (default: the paper's rows from emg2pose's regression experiments, SensingDynamics, and the CLDM when present; tracking variants such as vemg2pose only when named)")
    b.add_argument("--max-steps", type=int, default=None, help="training steps per model (default: the recipe's epochs and early stopping; --quick: 3)")
    b.add_argument("--window", type=int, default=None, help="test window in samples, plus each network's context (default 10000; --quick: 1000; --preset cpu: 2000)")
    b.add_argument("--batch-size", type=int, default=8, help="test windows per batch")
    b.add_argument("--sim-reset", dest="sim_reset", type=float, default=5.0, metavar="SECONDS", help="the simulation column's reset to the recorded state, every this many seconds (default 5; the other column resets once per run)")
    b.add_argument("--control-loss", dest="control_loss", choices=("l1", "mse"), default=None, help="loss on muscle controls (default l1, emg2pose's)")
    b.add_argument("--output-init", dest="output_init", choices=("mean", "default"), default=None, help="how the networks' outputs start: at the training split's mean (default: the controls, and the 0.01-scaled pose decoders of TDS and vemg2pose) or PyTorch's initialisation")
    b.add_argument("--emg2pose", default=None, metavar="PATH", help="an emg2pose checkout for the fingertip loss (default $E2T_EMG2POSE; without one: L1 alone, noted in losses.json)")
    b.add_argument("--accelerator", default="auto")
    b.add_argument("--devices", type=parse_devices, default="auto")
    b.add_argument("--precision", default="auto")
    b.add_argument("--workers", type=int, default=0, help="DataLoader workers per device for training")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=_cmd_benchmark)
