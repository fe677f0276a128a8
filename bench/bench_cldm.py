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

    .venv/bin/python bench/bench_cldm.py --toy [--toy-steps 150]

3. The sampler's choices on a latent toy whose answer is known (the clean latent is
   the conditioning latent with its channels rotated: the condition determines it, the
   mean predictor's squared error is 1): `cldm-small`'s UNet trained `--toy-steps` Adam
   steps (batch 32, lr 3e-3) per prediction target (v, epsilon), then held-out squared
   error by DDIM steps, with and without clipping the clean estimate, the mean of K
   samples, and the last latent positions with the padding re-noised or left free
   (a latent of 14 positions padded to 16).

    .venv/bin/python bench/bench_cldm.py --store STORE --out DIR [--minutes 2] [--lr 1e-4] [--prediction v_prediction]
        [--regressor tds-small] [--regressor-steps 300] [--window 2000] [--windows 32] [--split test]

4. On a store: `cldm-small` for `emg2tendon` trained by `fit_stages` (each stage
   capped at `--minutes` of wall time, validated, early-stopped, EMA), a small
   regressor (`--regressor`, `e2t.learn.fit.fit`, `--regressor-steps` steps) and the
   training split's per-channel mean, scored (RMSE, MAE over valid samples) on the same
   `--windows` evenly spaced windows of `--window` samples of `--split`, the CLDM
   with the mean of K samples for each K of `--samples` (1 2 4 8). Stages already in DIR are reused.
"""

from __future__ import annotations

import argparse
import time

import torch

from e2t.models import cldm
from e2t.learn.tasks import TASKS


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


def toy(steps: int) -> None:
    import dataclasses

    def data(n, g, length=16):
        c = torch.randn(n, 4, length, generator=g)
        return c, c.roll(1, dims=1)

    print(f"latent toy: {steps} training steps per target, held-out squared error (mean predictor: 1.0)\n")
    print("| target | clip | DDIM steps | samples averaged | squared error (padding re-noised) | last 2 real positions, padding re-noised | left free |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for pred in ("v_prediction", "epsilon"):
        torch.manual_seed(0)
        m = cldm.Cldm(3, 2, dataclasses.replace(cldm.CldmConfig.small(), prediction=pred))
        opt = torch.optim.Adam(m.unet.parameters(), lr=3e-3)
        g = torch.Generator().manual_seed(0)
        for _ in range(steps):  # latents of 14 positions, padded to 16 with zeros (as 500 -> 504)
            c, z0 = data(32, g)
            z0[..., 14:] = 0
            loss = m.latent_loss(c, z0, 14)
            opt.zero_grad()
            loss.backward()
            opt.step()
        m.eval()
        c, z0 = data(256, torch.Generator().manual_seed(9))
        z0 = z0[..., :14]
        for clip in (4.0, None):
            for n in (10, 50):
                for k in (1, 4):
                    row = []
                    for renoise in (True, False):
                        m.cfg = dataclasses.replace(m.cfg, clip=clip, renoise_pad=renoise)
                        m.set_sampler("ddim", n)
                        z = torch.stack([m.reverse(c, 14, torch.Generator().manual_seed(1 + j)) for j in range(k)]).mean(0)
                        row.append(((z - z0) ** 2).mean().item())
                        row.append(((z - z0)[..., -2:] ** 2).mean().item())
                    print(f"| {pred} | {clip} | {n} | {k} | {row[0]:.3f} | {row[1]:.3f} | {row[3]:.3f} |", flush=True)


def store_run(args) -> None:
    import json
    import time
    from pathlib import Path

    import numpy as np

    from e2t.learn.cldm_stages import fit_stages
    from e2t.learn.fit import fit
    from e2t.learn.tasks import task
    from e2t.loader import WindowDataset

    t = task("emg2tendon")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    model = fit_stages(args.store, t.name, out, "cldm-small", batch_size=32, progress=False, max_time={"minutes": args.minutes}, val_windows=256, lr=args.lr,
                       config={"prediction": args.prediction} if args.prediction != "v_prediction" else None)  # fmt: skip
    print(f"cldm-small stages: {time.perf_counter() - t0:.0f} s; reports: {json.dumps({k: {kk: v for kk, v in r.items() if kk != 'history'} for k, r in model.stage_report.items()})}")
    t0 = time.perf_counter()
    reg = None
    if args.regressor_steps:
        reg = fit(args.store, t.name, network=args.regressor, max_steps=args.regressor_steps, window=2000, val_window=2000, batch_size=32, progress=False).model
        print(f"{args.regressor}: {args.regressor_steps} steps, {time.perf_counter() - t0:.0f} s")
    tr = WindowDataset(args.store, "train", window=args.window, fields=(t.target, t.mask), window_info=False)
    b = tr.read_batch(np.linspace(0, len(tr) - 1, min(len(tr), 256)).round().astype(int).tolist())
    y, m = b[t.target], b[t.mask].astype(bool)
    mean = np.array([np.nanmean(y[:, c][m]) for c in range(y.shape[1])])
    left = reg.left_context if reg is not None else 0
    ds = WindowDataset(args.store, args.split, window=args.window, padding=(left, 0), fields=(t.input, t.target, t.mask), window_info=False)
    idx = np.linspace(0, len(ds) - 1, min(len(ds), args.windows)).round().astype(int).tolist()
    b = ds.read_batch(idx)
    x = torch.as_tensor(b[t.input])
    y, m = b[t.target][..., left:], b[t.mask][..., left:].astype(bool)

    def score(pred):
        d = np.where(m[:, None, :], pred - y, 0.0)
        n = m.sum() * y.shape[1]
        return float(np.sqrt((d**2).sum() / n)), float(np.abs(d).sum() / n)

    rows = [("training mean (per channel)", score(np.broadcast_to(mean[None, :, None], y.shape)))]
    with torch.no_grad():
        if reg is not None:
            rows.append((f"{args.regressor} ({args.regressor_steps} steps)", score(reg.eval()(x).numpy())))
        for k in args.samples:
            model.set_sampler("ddim", model.cfg.steps, seed=0, samples=k)
            rows.append((f"cldm-small ({args.prediction}), mean of {k}", score(model(x[..., left:]).numpy())))
    print(f"\n{args.split}: {len(idx)} windows of {args.window} samples\n")
    print("| predictor | RMSE | MAE |")
    print("| --- | --- | --- |")
    for name, (r, a) in rows:
        print(f"| {name} | {r:.4f} | {a:.4f} |", flush=True)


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
    ap.add_argument("--toy", action="store_true", help="only the sampler's choices on the latent toy (3.)")
    ap.add_argument("--toy-steps", type=int, default=150)
    ap.add_argument("--store", help="train and score on this store (4.)")
    ap.add_argument("--out", default="bench/out/cldm-store")
    ap.add_argument("--minutes", type=float, default=2.0, help="wall-time cap per CLDM stage")
    ap.add_argument("--prediction", default="v_prediction", choices=["v_prediction", "epsilon"])
    ap.add_argument("--lr", type=float, default=1e-4, help="the CLDM stages' learning rate (the paper's 1e-4)")
    ap.add_argument("--regressor", default="tds-small")
    ap.add_argument("--regressor-steps", type=int, default=300)
    ap.add_argument("--window", type=int, default=2000)
    ap.add_argument("--windows", type=int, default=32)
    ap.add_argument("--split", default="test")
    ap.add_argument("--samples", type=int, nargs="+", default=[1, 2, 4, 8], help="the K of the CLDM's means of K samples scored")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.toy:
        toy(args.toy_steps)
        return
    if args.store:
        store_run(args)
        return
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
