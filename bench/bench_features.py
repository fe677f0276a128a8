"""Whether a trained TDS network's features still follow its input: a diagnostic.

For a checkpoint of a network on the TDS featurizer (e2t's `tds*`, `vemg2pose*` and
`tds-linear*`), runs windows of a store's validation split through the featurizer one
layer at a time and prints, per layer, the standard deviation of its outputs over time
(the mean over channels and windows) and their mean absolute value. A layer whose
outputs no longer vary over time passes on nothing of the sEMG: what follows it can only
give a constant. With a pose model, also the predictions' and the targets' standard
deviation over time.

    python bench/bench_features.py MODEL.pt STORE [MODEL2.pt ...] [--windows 8]

docs/notes/mean-start.md has what it showed for TDS (small).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from e2t.learn.checkpoint import load_checkpoint
from e2t.loader import WindowDataset
from e2t.learn.tasks import task


def layer_table(path: str, store: str, windows: int) -> list[str]:
    model, meta = load_checkpoint(path)
    net = getattr(model, "net", None)
    if net is None or not hasattr(net, "layers"):
        raise SystemExit(f"{path}: not a network on the TDS featurizer")
    t = task(meta["task"])
    length = 2000 + model.left_context
    ds = WindowDataset(store, "val", window=length, jitter=False, fields=(t.input, t.target))
    batch = next(iter(ds.batches(windows, shuffle=False)))
    x = torch.from_numpy(np.asarray(batch[t.input], dtype=np.float32))
    rows = [f"{path} ({meta.get('name') or meta['network'].get('family', '?')}, {t.name}): {x.shape[0]} validation windows of {length} samples",
            "", "| layer | kind | std over time | mean abs |", "| ---: | --- | ---: | ---: |"]  # fmt: skip
    with torch.no_grad():
        h = x
        for i, layer in enumerate(net.layers):
            h = layer(h)
            rows.append(f"| {i} | {type(layer).__name__} | {h.std(-1).mean().item():.4f} | {h.abs().mean().item():.3f} |")
        if not t.bounded:
            y = model(x).numpy()
            target = np.asarray(batch[t.target])[..., model.left_context :]
            rows.append("")
            rows.append(f"predictions' std over time {y.std(-1).mean():.4f} rad; targets' {target.std(-1).mean():.4f} rad")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="+", help="MODEL.pt [MODEL2.pt ...] STORE")
    ap.add_argument("--windows", type=int, default=8)
    a = ap.parse_args()
    *models, store = a.paths
    if not models:
        ap.error("give one or more models, then the store")
    for m in models:
        print("\n".join(layer_table(m, store, a.windows)))
        print()


if __name__ == "__main__":
    main()
