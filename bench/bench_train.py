"""Baseline networks on the CPU: training throughput, and what they learn on synthetic data.

    .venv/bin/python bench/bench_train.py --data /tmp/tbench [--sessions 24] [--seconds 30]
        [--networks tds-small,neuropose-small,tds] [--steps 300] [--tasks emg2tendon,emg2pose,tendon2pose]

1. Throughput: training steps/s and windows/s of each network (batches of 16 windows of
   4,000 target samples plus the network's left context), after two warm-up steps.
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

import e2t.synth
from e2t import tasks, train
from e2t.convert import convert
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
            res = train.fit(store, name, network=net, window=window, epochs=10**6, max_steps=steps, batch_size=batch, lr=1e-3, progress=False)
            models.append((net, res.model, res.seconds))
        for label, model, secs in models:
            cells = []
            for split, g in groups:
                _, s = train.evaluate(model, st, name, split=split, generalization=g, window=window)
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
    args = ap.parse_args()
    src, store = args.data / "src", args.data / "store.zarr"
    if not (src / "metadata.csv").exists():
        e2t.synth.synthesize(src, sessions=args.sessions, seconds=args.seconds, seed=3, progress=False)
    if not (store / "manifest.parquet").exists():
        convert(src, store, progress=False)
    torch.set_num_threads(2)
    nets = args.networks.split(",")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU")
    if not args.skip_throughput:
        throughput(store, nets)
    learning(store, nets, args.tasks.split(","), args.steps)


if __name__ == "__main__":
    main()
