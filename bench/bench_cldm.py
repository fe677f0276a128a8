"""The CLDM's networks and its inference speed on this machine.

    .venv/bin/python bench/bench_cldm.py [--network cldm] [--task emg2tendon] [--ddim-steps 50]
        [--ddim-windows 4] [--ddpm-windows 1] [--threads 2] [--device cpu] [--no-ddpm]

1. Architecture: for every task, the parameter counts of the input autoencoder, the
   output autoencoder and the UNet, and the tensor shapes level by level for one
   window of `sample_size` (4,000) samples.
2. Speed: windows of 4,000 samples per second through `Cldm.forward` (encode the input,
   the reverse chain, decode) with DDIM `--ddim-steps` steps and with the full DDPM
   chain (1000 steps), after one warm-up call. Untrained weights: the speed does not
   depend on them.
"""

from __future__ import annotations

import argparse
import time

import torch

from e2t.models import cldm
from e2t.tasks import TASKS


def count(m) -> int:
    return sum(p.numel() for p in m.parameters())


def shapes(model) -> list[tuple[str, str]]:
    """(stage, shape) of one window through the autoencoders and the UNet, by hooks."""
    rows: list[tuple[str, str]] = []
    hooks = []

    def hook(name):
        def f(_m, _i, out):
            o = out[0] if isinstance(out, tuple) else out
            o = getattr(o, "sample", o)
            rows.append((name, "x".join(str(s) for s in o.shape[1:])))

        return f

    for prefix, ae in (("input encoder", model.input_ae.encoder), ("output decoder", model.output_ae.decoder)):
        for i, lv in enumerate(ae.levels):
            hooks.append(lv.register_forward_hook(hook(f"{prefix} level {i}")))
        hooks.append(ae.mid.register_forward_hook(hook(f"{prefix} middle")))
    for i, b in enumerate(model.unet.down_blocks):
        hooks.append(b.register_forward_hook(hook(f"UNet down {i}")))
    hooks.append(model.unet.mid_block.register_forward_hook(hook("UNet middle")))
    for i, b in enumerate(model.unet.up_blocks):
        hooks.append(b.register_forward_hook(hook(f"UNet up {i}")))
    hooks.append(model.unet.register_forward_hook(hook("UNet out")))
    model.set_sampler("ddim", 1)
    with torch.no_grad():
        model(torch.randn(1, model.in_channels, model.cfg.sample_size))
    for h in hooks:
        h.remove()
    seen, out = set(), []
    for r in rows:  # one row per stage (the chain calls the UNet once here)
        if r[0] not in seen:
            seen.add(r[0])
            out.append(r)
    return out


def speed(model, sampler: str, steps: int, windows: int, device: str) -> float:
    x = torch.randn(windows, model.in_channels, model.cfg.sample_size, device=device)
    model.set_sampler("ddim", 1, seed=0)
    model(x[:1])  # warm-up: the same kernels, one step
    model.set_sampler(sampler, steps, seed=0)
    if device == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    model(x)
    if device == "cuda":
        torch.cuda.synchronize()
    return windows / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--network", default="cldm", choices=list(cldm.CONFIGS))
    ap.add_argument("--task", default="emg2tendon", choices=list(TASKS), help="the task whose model is timed")
    ap.add_argument("--ddim-steps", type=int, default=50)
    ap.add_argument("--ddim-windows", type=int, default=4)
    ap.add_argument("--ddpm-windows", type=int, default=1)
    ap.add_argument("--no-ddpm", action="store_true", help="skip the (slow) full DDPM chain")
    ap.add_argument("--no-ddim", action="store_true", help="time only the full DDPM chain")
    ap.add_argument("--no-tables", action="store_true", help="skip the parameter and shape tables")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {args.device}\n")
    t = TASKS[args.task]
    m = cldm.build(args.network, t).eval()
    if not args.no_tables:
        print("| task | input autoencoder | output autoencoder | UNet | total |")
        print("| --- | --- | --- | --- | --- |")
        for name, tk in TASKS.items():
            mk = cldm.build(args.network, tk)
            a, b, u = count(mk.input_ae), count(mk.output_ae), count(mk.unet)
            print(f"| {name} ({tk.input} -> {tk.target}) | {a:,} | {b:,} | {u:,} | {a + b + u:,} |")
        print(f"\n{args.task}: one window of {m.cfg.sample_size} samples, shapes (channels x length) after each stage\n")
        print("| stage | output |")
        print("| --- | --- |")
        for stage, shp in shapes(m):
            print(f"| {stage} | {shp} |")
    m = m.to(args.device)
    print(f"\n{args.task}: windows of {m.cfg.sample_size} samples per second\n")
    print("| sampler | steps | windows timed | windows/s | s/window |")
    print("| --- | --- | --- | --- | --- |")
    runs = ([] if args.no_ddim else [("ddim", args.ddim_steps, args.ddim_windows)]) + ([] if args.no_ddpm else [("ddpm", m.cfg.timesteps, args.ddpm_windows)])
    for sampler, steps, n in runs:
        w = speed(m, sampler, steps, n, args.device)
        print(f"| {sampler.upper()} | {steps} | {n} | {w:.3g} | {1 / w:.3g} |", flush=True)


if __name__ == "__main__":
    main()
