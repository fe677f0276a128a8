"""Train a small convolutional network from sEMG to MyoHand's 39 muscle controls,
reading windows of an e2t store through a PyTorch DataLoader.

    python docs/examples/train_emg_to_ctrl.py STORE [--epochs 10] [--workers 2]

The loss is the mean squared error of the controls over valid samples (the window's
`tendon_valid` mask); it prints the mean loss of each epoch and returns every step's.
A starting point, not one of the paper's baselines.
"""

from __future__ import annotations

import argparse

import torch
from torch.utils.data import DataLoader

from e2t.loader import WindowDataset


def main(argv: list[str] | None = None) -> list[float]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("store")
    ap.add_argument("--split", default="train")
    ap.add_argument("--window", type=int, default=2000)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    torch.manual_seed(args.seed)
    train = WindowDataset(args.store, args.split, window=args.window, jitter=True, seed=args.seed, fields=("emg", "ctrl", "tendon_valid"))
    loader = DataLoader(
        train, batch_size=args.batch_size, shuffle=True, num_workers=args.workers,
        multiprocessing_context="spawn" if args.workers else None,  # workers re-created each epoch: they see set_epoch
    )  # fmt: skip
    model = torch.nn.Sequential(
        torch.nn.BatchNorm1d(16),  # sEMG arrives in the source's units: standardise it
        torch.nn.Conv1d(16, 64, 9, padding=4), torch.nn.GELU(),
        torch.nn.Conv1d(64, 64, 9, padding=4), torch.nn.GELU(),
        torch.nn.Conv1d(64, 39, 9, padding=4), torch.nn.Sigmoid(),  # controls lie in [0, 1]
    )  # fmt: skip
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    losses: list[float] = []
    for epoch in range(args.epochs):
        train.set_epoch(epoch)  # new jitter offsets
        first = len(losses)
        for batch in loader:
            pred = model(batch["emg"])  # (B, 39, T)
            mask = batch["tendon_valid"][:, None, :].float()
            loss = ((pred - batch["ctrl"]) ** 2 * mask).sum() / (mask.sum() * 39).clamp(min=1)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        if len(losses) > first:
            print(f"epoch {epoch}: {len(losses) - first} steps, mean loss {sum(losses[first:]) / (len(losses) - first):.5f}")
    return losses


if __name__ == "__main__":
    main()
