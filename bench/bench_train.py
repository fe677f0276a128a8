"""Baseline networks on the CPU: training throughput, and what they learn on synthetic data.

    .venv/bin/python bench/bench_train.py --data /tmp/tbench [--sessions 24] [--seconds 30]
        [--networks tds-small,neuropose-small,tds] [--steps 300] [--tasks emg2tendon,emg2pose,tendon2pose]
        [--lightning --workers 2 --lightning-steps 30] [--check --accelerator gpu --precision bf16-mixed]

1. Throughput: training steps/s and windows/s of each network (batches of 16 windows of
   4,000 target samples plus the network's left context), after two warm-up steps.
   `--lightning`: the same networks trained by `e2t.learn.fit.fit` (Lightning, the store's
   windows through `WindowDataset` and `--workers` DataLoader processes) for
   `--lightning-steps` steps: steps/s, windows/s and the share of each step spent
   waiting for the loader (`StepTimer`). `--check` runs only that, for every network on
   every task it suits, and exits non-zero on any failure (bench/gpu_check.sh).
2. Learning: each network trained `--steps` steps on the train split of an `e2t synth`
   dataset (converted here if missing), then scored on val and on each test group, per
   user (mean +- std across users), beside the constant predictor (the train split's
   mean target per channel). Synthetic EMG is each user's own mix of the muscle
   activations, so held-out users are hard by construction; held-out stages of
   training users are not.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

import e2t.source.synth
from e2t.learn import tasks
from e2t.learn.evaluate import evaluate
from e2t.learn.fit import fit, train_network
from e2t.convert.driver import convert
from e2t.loader import WindowDataset
from e2t.models import build, count_parameters


class MeanPredictor(torch.nn.Module):
    """Predicts the train split's mean target, per channel, everywhere."""

    left_context = 0

    def __init__(self, mean: np.ndarray):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))

    def forward(self, x):
        return self.mean[None, :, None].expand(x.shape[0], -1, x.shape[-1])


def train_mean(store, t) -> np.ndarray:
    ds = WindowDataset(store, "train", window=4000, fields=(t.target, t.mask))
    tot, n = 0.0, 0
    for b in ds.batches(32, shuffle=False):
        m = b[t.mask][:, None, :]
        tot = tot + (b[t.target] * m).sum(axis=(0, 2))
        n += m.sum()
    return tot / max(n, 1)


def throughput(store, networks, batch=16, window=4000):
    print("\n| network | parameters | left context | steps/s | windows/s |\n| --- | --- | --- | --- | --- |")
    t = tasks.task("emg2tendon")
    for name in networks:
        torch.manual_seed(0)
        model = build(name, t)
        opt = torch.optim.Adam(model.parameters(), 1e-3)
        x = torch.randn(batch, t.in_channels, window + model.left_context)
        y = torch.rand(batch, t.out_channels, window)
        times = []
        for k in range(7):
            t0 = time.perf_counter()
            loss = ((model(x) - y) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            if k >= 2:
                times.append(time.perf_counter() - t0)
        dt = float(np.median(times))
        print(f"| {name} | {count_parameters(model):,} | {model.left_context} | {1 / dt:.2f} | {batch / dt:.1f} |", flush=True)


class StepTimer:
    """Per training step: the time spent waiting for the batch (from the end of the
    previous step to the start of this one: the loader's share) and the time of the step
    itself (forward, backward, optimizer; synchronised on GPUs)."""

    def __new__(cls, *a, **k):
        import lightning as L

        class _Timer(L.Callback):
            def __init__(self, sync: bool):
                self.sync, self.wait, self.work, self._end, self._start = sync, [], [], None, None

            def on_train_batch_start(self, trainer, module, batch, batch_idx):
                now = time.perf_counter()
                if self._end is not None:
                    self.wait.append(now - self._end)
                    self._start = now
                else:
                    self._start = None  # the first step: the loader's start-up

            def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
                if self.sync:
                    torch.cuda.synchronize()
                now = time.perf_counter()
                if self._start is not None:
                    self.work.append(now - self._start)
                self._end = now

            def on_validation_start(self, trainer, module):
                self._end = None  # validation is not the loader's wait

            def summary(self, skip: int = 2):
                skip = min(skip, max(0, min(len(self.wait), len(self.work)) - 1))  # keep one step at least
                w, k = np.array(self.wait[skip:]), np.array(self.work[skip:])
                n = min(len(w), len(k))
                w, k = w[:n], k[:n]
                total = float((w + k).sum())
                return {"steps": n, "seconds": total, "data_share": float(w.sum() / total) if total else float("nan")}

        return _Timer(*a, **k)


def lightning_throughput(store, networks, task_names, steps, *, batch=16, window=4000, workers=2, accelerator="cpu", precision="32-true", fail_fast=False) -> int:
    """Train each network on each task it suits for `steps` steps through e2t.learn.fit.fit;
    print steps/s, windows/s and the loader's share. Returns the number of failures."""
    import traceback

    from e2t.models import suits

    print(f"\nLightning training, {accelerator} {precision}, batches of {batch} windows of {window} samples plus context, {workers} DataLoader workers, {steps} steps")
    print("\n| task | network | steps/s | windows/s | loader share of a step |\n| --- | --- | --- | --- | --- |")
    failures = 0
    for name in task_names:
        t = tasks.task(name)
        for net in networks:
            if not suits(net, t):
                continue
            timer = StepTimer(sync=accelerator in ("gpu", "cuda"))
            if net.startswith("cldm"):  # trained in stages by e2t.learn.cldm_stages: timed whole
                import tempfile

                try:
                    with tempfile.TemporaryDirectory() as d:
                        t0 = time.perf_counter()
                        train_network(store, name, net, d, max_steps=steps, batch_size=batch, workers=workers, accelerator=accelerator, devices=1, precision=precision, progress=False)
                        dt = time.perf_counter() - t0
                    print(f"| {name} | {net} | {steps / dt:.2f} (each stage, with set-up) | {batch * steps / dt:.1f} | n/a (staged) |", flush=True)
                except Exception as e:  # noqa: BLE001
                    failures += 1
                    print(f"| {name} | {net} | FAILED: {type(e).__name__}: {e} | | |", flush=True)
                    traceback.print_exc()
                continue
            try:
                fit(
                    store, name, network=net, val_split=None, window=window, batch_size=batch, epochs=10**6, max_steps=steps,
                    workers=workers, accelerator=accelerator, devices=1, precision=precision, progress=False, callbacks=[timer],
                )  # fmt: skip
                s = timer.summary()
                print(f"| {name} | {net} | {s['steps'] / s['seconds']:.2f} | {batch * s['steps'] / s['seconds']:.1f} | {100 * s['data_share']:.1f}% |", flush=True)
            except Exception as e:  # noqa: BLE001 - a check reports every failure
                failures += 1
                print(f"| {name} | {net} | FAILED: {type(e).__name__}: {e} | | |", flush=True)
                traceback.print_exc()
                if fail_fast:
                    return failures
    return failures


def learning(store, networks, task_names, steps, batch=16, window=2000):
    from e2t.store import open_store

    st = open_store(store)
    groups = [("val", None)] + [("test", g) for g in ("stage", "user", "user_stage") if st.select("test", g).height]
    head = " | ".join(f"{s}{'/' + g if g else ''}" for s, g in groups)
    for name in task_names:
        t = tasks.task(name)
        metric = t.metrics[0]
        print(f"\n{name} ({t.description}), {metric} per user, mean +- std across users; {steps} steps of {batch} windows of {window} samples\n")
        print(f"| model | train s | {head} |\n| --- | --- | " + " | ".join("---" for _ in groups) + " |")
        models = [("constant (train mean)", MeanPredictor(train_mean(store, t)), 0.0)]
        for net in networks:
            res = fit(store, name, network=net, window=window, epochs=10**6, max_steps=steps, batch_size=batch, lr=1e-3, progress=False)
            models.append((net, res.model, res.seconds))
        for label, model, secs in models:
            cells = []
            for split, g in groups:
                _, s = evaluate(model, st, name, split=split, generalization=g, window=window)
                cells.append(f"{s[metric]:.3f} +- {s[metric + '_std']:.3f}")
            print(f"| {label} | {secs:.0f} | " + " | ".join(cells) + " |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="folder for src/ (e2t synth) and store.zarr, kept between runs")
    ap.add_argument("--sessions", type=int, default=24)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--networks", default="tds-small,neuropose-small,tds")
    ap.add_argument("--tasks", default="emg2tendon,emg2pose,tendon2pose")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--skip-learning", action="store_true")
    ap.add_argument("--lightning", action="store_true", help="also time training through e2t.learn.fit.fit with the store's windows")
    ap.add_argument("--check", action="store_true", help="only the Lightning timing, every network on every task; exit 1 on any failure")
    ap.add_argument("--lightning-steps", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--window", type=int, default=4000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--accelerator", default="cpu")
    ap.add_argument("--precision", default="32-true")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    ap.add_argument("--convert-workers", type=int, default=None)
    args = ap.parse_args()
    src, store = args.data / "src", args.data / "store.zarr"
    if not (src / "metadata.csv").exists():
        e2t.source.synth.synthesize(src, sessions=args.sessions, seconds=args.seconds, seed=3, progress=False)
    if not (store / "manifest.parquet").exists():
        res = convert(src, store, progress=False, **({} if args.convert_workers is None else {"workers": args.convert_workers}))
        if res.failed:
            raise SystemExit(f"bench_train: {res.failed} session(s) failed to convert into {store}")
    torch.set_num_threads(args.threads)
    nets = args.networks.split(",")
    dev = torch.cuda.get_device_name(0) if args.accelerator in ("gpu", "cuda") and torch.cuda.is_available() else "CPU"
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {dev}")
    if args.check:
        failures = lightning_throughput(store, nets, args.tasks.split(","), args.lightning_steps, batch=args.batch_size, window=args.window, workers=args.workers, accelerator=args.accelerator, precision=args.precision)
        print(f"\n{failures} failure(s)")
        raise SystemExit(1 if failures else 0)
    if not args.skip_throughput:
        throughput(store, nets)
    if args.lightning:
        lightning_throughput(store, nets, args.tasks.split(","), args.lightning_steps, batch=args.batch_size, window=args.window, workers=args.workers, accelerator=args.accelerator, precision=args.precision)
    if not args.skip_learning:
        learning(store, nets, args.tasks.split(","), args.steps)


if __name__ == "__main__":
    main()
