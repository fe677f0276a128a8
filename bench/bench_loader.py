"""Random-window reading: e2t's WindowDataset against emg2pose's way, same sessions.

    .venv/bin/python bench/bench_loader.py [--sessions 8] [--seconds 60] [--reads 2000]
    .venv/bin/python bench/bench_loader.py --construct STORE   # dataset construction time

emg2pose's way (its loader, restated): every HDF5 file opened at start-up, the whole
joint-angle column read to build the IK mask, each item one contiguous h5py slice of
the compound dataset. Both read the same sessions from warm page cache (each pass is
run twice, the second is reported), one process, random windows; e2t reads compressed
data through its chunk cache (sized below the data, so most reads decode).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import h5py
import numpy as np

import e2t
import e2t.synth
from e2t.convert import convert
from e2t.loader import WindowDataset


class Emg2poseStyle:
    def __init__(self, paths, window):
        self.files = [h5py.File(p, "r") for p in paths]
        self.ds = [f["emg2pose/timeseries"] for f in self.files]
        self.index = []
        for k, d in enumerate(self.ds):
            ja = d.fields("joint_angles")[:]
            valid = np.any(ja != 0, axis=1)
            edges = np.flatnonzero(np.diff(np.concatenate([[0], valid.view(np.int8), [0]])))
            for a, b in zip(edges[::2], edges[1::2]):
                for t in range(a, b - window + 1, window):
                    self.index.append((k, t))
        self.window = window

    def __len__(self):
        return len(self.index)

    def __getitem__(self, i):
        k, t = self.index[i]
        rec = self.ds[k][t : t + self.window]
        return {"emg": rec["emg"].T, "joint_angles": rec["joint_angles"].T}


def rate(ds, reads, seed=0):
    idx = np.random.default_rng(seed).integers(0, len(ds), reads)
    for _ in range(2):  # the first pass warms the page cache
        t = time.perf_counter()
        nbytes = 0
        for i in idx:
            w = ds[int(i)]
            nbytes += w["emg"].nbytes + w["joint_angles"].nbytes
        dt = time.perf_counter() - t
    return reads / dt, nbytes / dt / 1e6


def local_rate(ds, reads, seed=0):
    """Windows/s of `batches(pool_chunks=8)` (a chunk-local shuffle), batches of 32."""
    for _ in range(2):
        t = time.perf_counter()
        n = nbytes = 0
        for b in ds.batches(32, pool_chunks=8, seed=seed):
            n += len(b["session"])
            nbytes += b["emg"].nbytes + b["joint_angles"].nbytes
            if n >= reads:
                break
        dt = time.perf_counter() - t
    return n / dt, nbytes / dt / 1e6


def construct(store: str, count: int = 25_000) -> None:
    """Dataset construction over `count` sessions: a store whose manifest has `count`
    rows (copies of the given store's rows under new names; construction reads only the
    root metadata and the manifest)."""
    import shutil

    import polars as pl

    with TemporaryDirectory() as tmp:
        big = Path(tmp) / "big.zarr"
        big.mkdir()
        shutil.copy(Path(store) / "zarr.json", big / "zarr.json")
        m = pl.read_parquet(Path(store) / "manifest.parquet").filter(pl.col("status") == "ok")
        reps = -(-count // m.height)
        rows = pl.concat([m.with_columns((pl.col("filename") + f"-copy{k}").alias("filename")) for k in range(reps)]).head(count)
        rows.write_parquet(big / "manifest.parquet")
        for window in (2000, 10000):
            t = time.perf_counter()
            ds = WindowDataset(big, window=window)
            dt = time.perf_counter() - t
            print(f"WindowDataset over {len(ds.sessions):,} sessions, window {window}: {len(ds):,} windows, built in {dt:.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--reads", type=int, default=2000)
    ap.add_argument("--data", type=Path, default=None, help="reuse a folder with src/ (e2t synth) and store.zarr")
    ap.add_argument("--construct", default=None, help="only time dataset construction over this store")
    args = ap.parse_args()
    if args.construct:
        construct(args.construct)
        return
    with TemporaryDirectory() as tmp:
        root = args.data or Path(tmp)
        src, store = root / "src", root / "store.zarr"
        if not (src / "metadata.csv").exists():
            e2t.synth.synthesize(src, sessions=args.sessions, seconds=args.seconds, seed=2, progress=False)
        if not (store / "manifest.parquet").exists():
            convert(src, store, workers=2, progress=False)
        paths = e2t.open_source(src).metadata["path"].to_list()
        print(f"{len(paths)} sessions of {args.seconds:g} s; {args.reads} random windows per row, one process, warm cache")
        print(f"| {'reader':<34} | {'window':>6} | {'windows/s':>9} | {'MB/s':>7} | {'vs emg2pose':>11} |")
        print(f"|{'-' * 36}|{'-' * 8}|{'-' * 11}|{'-' * 9}|{'-' * 13}|")
        for window in (2000, 10000):
            base, base_mb = rate(Emg2poseStyle(paths, window), args.reads)
            print(f"| {'emg2pose-style h5py slices':<34} | {window:>6} | {base:>9.0f} | {base_mb:>7.0f} | {1.0:>10.2f}x |")
            for label, fields in (("e2t emg + joint_angles", ("emg", "joint_angles")), ("e2t emg + joint_angles + ctrl", ("emg", "joint_angles", "ctrl"))):
                ds = WindowDataset(store, window=window, fields=fields, cache_mb=64)
                r, mb = rate(ds, args.reads)
                print(f"| {label:<34} | {window:>6} | {r:>9.0f} | {mb:>7.0f} | {r / base:>10.2f}x |")
            ds = WindowDataset(store, window=window, fields=("emg", "joint_angles"), cache_mb=64)
            r, mb = local_rate(ds, args.reads)
            print(f"| {'e2t batches(pool_chunks=8)':<34} | {window:>6} | {r:>9.0f} | {mb:>7.0f} | {r / base:>10.2f}x |")


if __name__ == "__main__":
    main()
