"""The command line of `e2t train`, `e2t evaluate`, `e2t import-emg2pose`."""

from __future__ import annotations

from pathlib import Path
import numpy as np

from e2t.errors import TrainError
from e2t.learn.checkpoint import load, model_checkpoint_meta, save
from e2t.learn.evaluate import evaluate, two_step
from e2t.learn.experiments import experiment, experiments
from e2t.learn.fit import RECIPE_KEYS, Recipe, fit, train_network
from e2t.learn.import_emg2pose import EXPERIMENTS
from e2t.learn.lightning import torch_threads
from e2t.learn.tasks import task


def _train(args, taskname: str, network: str, run_dir: Path, resume, kw: dict):
    """`e2t train`'s training: a CLDM's stages, or `fit`."""
    if network.startswith("cldm"):  # the stages in order (autoencoders, then diffusion), each resumed from run_dir
        return train_network(
            args.store, taskname, network, run_dir, split=args.split, max_steps=args.max_steps, accelerator=args.accelerator,
            devices=args.devices, precision=args.precision, progress=not args.quiet,
            **{k: kw[k] for k in ("batch_size", "workers", "seed", "epochs") if k in kw},
        )  # fmt: skip
    return fit(
        args.store, taskname, network=network, split=args.split, val_split=None if args.no_val else args.val_split,
        max_steps=args.max_steps, accelerator=args.accelerator, devices=args.devices, precision=args.precision,
        strategy=args.strategy, num_nodes=args.num_nodes, run_dir=run_dir, resume=resume, progress=not args.quiet, **kw,
    )  # fmt: skip


def _cmd_train(args) -> int:
    from e2t.models import count_parameters, network_names

    if args.list:
        for name, e in experiments().items():
            print(f"{name:32s} {e.get('description', '')}")
        return 0
    if args.store is None:
        raise TrainError("e2t train needs a STORE (or --list)")
    conf: dict = {}
    if args.config:
        conf = dict(experiment(args.config))
    out = Path(args.output)
    run_dir = Path(args.run_dir) if args.run_dir else out.with_name(out.stem + ".run")
    resume = None
    if args.resume is not None:
        resume = Path(args.resume) if args.resume != "last" else run_dir / "checkpoints" / "last.ckpt"
    start: dict = {}  # an e2t model to fine-tune (train's -o, import-emg2pose's): its task and network by default
    if resume is not None and resume.is_file():
        try:
            start = model_checkpoint_meta(resume) or {}
        except TrainError:  # a Lightning checkpoint that fit reads (or refuses, saying why)
            pass
    taskname = args.task or conf.get("task") or start.get("task") or "emg2tendon"
    network = args.network or conf.get("network") or start.get("name") or "tds"
    if network not in network_names():
        raise TrainError(f"unknown network {network!r}; networks: {', '.join(network_names())}")
    rec = Recipe()
    kw = {k: conf.get(k, getattr(rec, k)) for k in RECIPE_KEYS}
    for k in RECIPE_KEYS:
        v = getattr(args, k, None)
        if v is not None:
            kw[k] = v
    if args.threads is not None and args.threads < 1:
        raise TrainError(f"--threads must be >= 1, got {args.threads}")
    with torch_threads(args.threads):
        res = _train(args, taskname, network, run_dir, resume, kw)
    if not res.is_global_zero:
        return 0
    path = save(res, out)
    k = max(1, len(res.losses) // 10)
    val = f"; best val loss {res.best_val_loss:.4g}" if res.best_val_loss is not None else ""
    print(
        f"{res.task.name}: {network} ({count_parameters(res.model):,} parameters, left context {res.model.left_context} samples), "
        f"{len(res.losses)} steps over {res.epochs} epoch(s) of {res.windows} windows in {res.seconds:.0f} s; "
        f"loss {np.mean(res.losses[:k]):.4g} -> {np.mean(res.losses[-k:]):.4g}{val}; saved {path} (run: {run_dir})"
    )
    return 0


def _cmd_evaluate(args) -> int:
    model, name = load(args.model)
    if args.simulate:
        if args.then is not None:
            raise TrainError("--simulate scores one emg2tendon model (MyoHand makes the pose), not a chain")
        if name != "emg2tendon":
            raise TrainError(f"--simulate drives MyoHand with an emg2tendon model's controls; {args.model} is a {name} model")
        try:
            from e2t.learn.sim_eval import evaluate_simulated
        except ImportError:
            raise TrainError("--simulate needs e2t.tendon.simulate (the two-step simulation), which this e2t does not have") from None
        per_user, summary = evaluate_simulated(model, args.store, split=args.split, generalization=args.generalization, window=args.window, batch_size=args.batch_size)
        name = "emg2pose"
    else:
        if args.then is not None:
            second, name2 = load(args.then)
            if (name, name2) != ("emg2tendon", "tendon2pose"):
                raise TrainError(f"a two-step evaluation chains an emg2tendon model and a tendon2pose model, got {name} then {name2}")
            model, name = two_step(model, second), "emg2pose"
        per_user, summary = evaluate(model, args.store, name, split=args.split, generalization=args.generalization, window=args.window, batch_size=args.batch_size, device=args.device, tile=not args.no_tile)
    import polars as pl

    with pl.Config(tbl_rows=-1, tbl_hide_dataframe_shape=True, float_precision=4):
        print(per_user)
    t = task(name)
    where = args.split + (f"/{args.generalization}" if args.generalization else "")
    print(f"{name}{' (simulated)' if args.simulate else ''} on {where}, {per_user.height} users: " + ", ".join(f"{m} {summary[m]:.4g} +- {summary[m + '_std']:.4g} (pooled {summary['pooled_' + m]:.4g})" for m in t.metrics))
    return 0


def _cmd_import_emg2pose(args) -> int:
    from e2t.learn.import_emg2pose import import_emg2pose
    from e2t.models import count_parameters

    model, meta = import_emg2pose(args.checkpoint, args.output, experiment=args.experiment)
    src = meta["recipe"]["imported"]
    print(f"{args.checkpoint}: emg2pose's {src['emg2pose_experiment']} -> e2t's {meta['name']} ({count_parameters(model):,} parameters, left context {model.left_context} samples); saved {args.output}")
    return 0


def parse_devices(v: str):
    return v if v == "auto" or not v.lstrip("-").isdigit() else int(v)


def add_commands(sub) -> None:
    from e2t.models import network_names
    from e2t.learn.tasks import TASKS

    tr = sub.add_parser("train", help="train a benchmark network for a task (PyTorch Lightning, emg2pose's recipe)")
    tr.add_argument("store", nargs="?", default=None)
    tr.add_argument("--list", action="store_true", help="list the packaged experiments (one per network x task) and exit")
    tr.add_argument("--config", default=None, help="an experiment of --list: its task, network and settings (flags given override them)")
    tr.add_argument("--task", choices=list(TASKS), default=None, help="; ".join(f"{k}: {v.description}" for k, v in TASKS.items()) + " (default emg2tendon)")
    tr.add_argument("--network", default=None, help="; ".join(f"{k}: {v}" for k, v in network_names().items()) + " (default tds)")
    tr.add_argument("--split", choices=("train", "val", "test"), default="train")
    tr.add_argument("--val-split", choices=("train", "val", "test"), default="val", help="validated every epoch (default val)")
    tr.add_argument("--no-val", action="store_true", help="no validation: no early stopping, the last weights are kept")
    tr.add_argument("--window", type=int, default=None, help="target samples per training window; the network's left context is added (default 4000)")
    tr.add_argument("--val-window", dest="val_window", type=int, default=None, help="target samples per validation window (default 10000)")
    tr.add_argument("--epochs", type=int, default=None, help="at most this many epochs (default 500)")
    tr.add_argument("--patience", type=int, default=None, help="early stopping after this many epochs without a better val loss (default 50)")
    tr.add_argument("--batch-size", dest="batch_size", type=int, default=None, help="default 64")
    tr.add_argument("--lr", type=float, default=None, help="Adam's learning rate (default 1e-3)")
    tr.add_argument("--grad-clip", dest="grad_clip", type=float, default=None, help="gradient norm clip, 0 for none (default 1)")
    tr.add_argument("--no-rotation", dest="rotation", action="store_const", const=False, default=None, help="no electrode rotation augmentation")
    tr.add_argument("--workers", type=int, default=None, help="DataLoader worker processes per device (default 0)")
    tr.add_argument("--seed", type=int, default=None)
    tr.add_argument("--threads", type=int, default=None, help="torch threads while training (default torch's: the machine's cores); the checkpoint's recipe records the count, which sets a model's last bits")
    tr.add_argument("--control-loss", dest="control_loss", choices=("l1", "mse"), default=None, help="loss on muscle controls (default l1, emg2pose's mae)")
    tr.add_argument("--fingertip-weight", dest="fingertip_weight", type=float, default=None, help="weight of the fingertip distance (mm) added to L1 on joint angles (default 0.01, emg2pose's; 0: L1 alone)")
    tr.add_argument("--emg2pose", default=None, metavar="PATH", help="an emg2pose checkout, for UmeTrack's hand in the fingertip loss (default $E2T_EMG2POSE; without one: L1 alone)")
    tr.add_argument("--output-init", dest="output_init", choices=("mean", "default"), default=None, help="mean (default): the outputs start at the training split's mean (controls: the bias is the mean's logit; the 0.01-scaled pose decoders of tds and vemg2pose-regression: mean / 0.01); default: PyTorch's initialisation")
    tr.add_argument("--max-steps", type=int, default=None, help="stop after this many training steps")
    tr.add_argument("--accelerator", default="auto", help="Lightning's: auto, cpu, gpu, ... (default auto)")
    tr.add_argument("--devices", type=parse_devices, default="auto", help="Lightning's: a count, a list such as 0,1, or auto")
    tr.add_argument("--precision", default="auto", help="Lightning's (32-true, bf16-mixed, 16-mixed); auto: bf16-mixed on GPUs, else 32-true")
    tr.add_argument("--strategy", default="auto", help="Lightning's (ddp, ...); auto picks DDP for several devices")
    tr.add_argument("--num-nodes", dest="num_nodes", type=int, default=1)
    tr.add_argument("--run-dir", default=None, help="Lightning checkpoints and logs (default: OUTPUT without its suffix + .run)")
    tr.add_argument("--resume", nargs="?", const="last", default=None, help="continue from a checkpoint (default: the run directory's last.ckpt); an e2t model (e2t train's -o, e2t import-emg2pose's): fine-tune it (its weights, task and network; a fresh optimizer)")
    tr.add_argument("-o", "--output", default="model.pt", help="the best model as an e2t checkpoint (default model.pt)")
    tr.add_argument("--quiet", action="store_true")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("evaluate", help="score a trained model on a split or test group, per user")
    ev.add_argument("store")
    ev.add_argument("model", help="checkpoint written by e2t train (.pt, or a Lightning .ckpt of its run)")
    ev.add_argument("then", nargs="?", default=None, help="a second checkpoint fed the first's output: emg2tendon then tendon2pose scores the two-step EMG -> tendon -> pose regression")
    ev.add_argument("--simulate", action="store_true", help="the two-step simulation: an emg2tendon model's controls drive MyoHand, the simulated pose is scored (needs e2t.tendon.simulate)")
    ev.add_argument("--split", choices=("train", "val", "test"), default="test")
    ev.add_argument("--generalization", choices=("user", "stage", "user_stage"), default=None)
    ev.add_argument("--window", type=int, default=10000, help="scored samples per window; the model's left context is added before them (default 10000, emg2pose's)")
    ev.add_argument("--no-tile", action="store_true", help="windows step by their whole span, context included, instead of by --window (emg2pose's test windows, whose scored samples tile every run)")
    ev.add_argument("--batch-size", type=int, default=8)
    ev.add_argument("--device", default=None, help="torch device to run the model on (default cpu)")
    ev.set_defaults(func=_cmd_evaluate)

    im = sub.add_parser("import-emg2pose", help="an emg2pose Lightning checkpoint (e.g. its published regression_vemg2pose.ckpt) as an e2t checkpoint, for evaluate, train --resume and stream")
    im.add_argument("checkpoint", help="emg2pose's .ckpt (read without running its pickled code)")
    im.add_argument("-o", "--output", default="model.pt", help="the e2t checkpoint to write (default model.pt)")
    im.add_argument("--experiment", default=None, choices=EXPERIMENTS, help="emg2pose's experiment (default: the checkpoint's configuration says; needed only for an MLP decoder's checkpoint without one)")
    im.set_defaults(func=_cmd_import_emg2pose)
