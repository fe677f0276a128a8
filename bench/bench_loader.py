"""Random-window reading: e2t's WindowDataset against emg2pose's way, same sessions.

    .venv/bin/python bench/bench_loader.py [--sessions 6] [--seconds 60] [--reads 1000] [--data DIR]
    .venv/bin/python bench/bench_loader.py --construct STORE   # dataset construction time

emg2pose's way (its loader, restated): every HDF5 file opened at start-up, the whole
joint-angle column read to build the IK mask, each item one contiguous h5py slice of
the compound dataset. Every reader reads the same random windows several times in one
process (the first pass warms the page cache and e2t's chunk cache); the best later
pass is reported, so a busy second core disturbs the ratios less.

e2t is measured in two regimes:
- warm: its chunk cache (default 256 MB) holds the selection's decoded arrays, as the
  page cache holds the HDF5 files for emg2pose; each chunk was decoded once, in the
  first pass;
- cache a third of the data (`cache_mb` = a third of the selection's decoded EMG and
  joint angles): random windows decode on every read: whole chunks (compact), only the
  Blosc blocks they touch (the earlier lz4hc `fast` layout, "blocks": a copy of the
  compact store with EMG and joint angles re-encoded so), or nothing (`fast`:
  uncompressed, a copy out of the page cache); and the chunk-local shuffle
  `batches(pool_chunks=8)`.
`--rows zarr`: the same windows through zarr-python (`Store.session`'s checked arrays,
nothing cached), against the loader's reader decoding every read (why both readers
exist: docs/notes/two-readers.md).
`--rows verify`: the cost of verifying the CRC32C checksums (shard indexes and chunks),
the same reads with `verify_checksums` True and False alternated, in both regimes.
Both readers are also measured through torch's DataLoader with 2 spawned workers
(batches of 32, the default collate), best of 3 passes after a warm one.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import h5py
import numpy as np

import e2t
import e2t.source.synth
from e2t.convert.driver import convert
from e2t.loader import WindowDataset


class Emg2poseStyle:
    def __init__(self, paths, window):
        self.paths = list(paths)
        self.index = []
        for k, p in enumerate(self.paths):
            with h5py.File(p, "r") as f:
                ja = f["emg2pose/timeseries"].fields("joint_angles")[:]
            valid = np.any(ja != 0, axis=1)
            edges = np.flatnonzero(np.diff(np.concatenate([[0], valid.view(np.int8), [0]])))
            for a, b in zip(edges[::2], edges[1::2]):
                for t in range(a, b - window + 1, window):
                    self.index.append((k, t))
        self.window = window
        self.ds = None

    def __getstate__(self):
        return {**self.__dict__, "ds": None}  # h5py files are opened in each process

    def __len__(self):
        return len(self.index)

    def __getitem__(self, i):
        if self.ds is None:  # every file opened at start-up, as emg2pose's loader does
            self.ds = [h5py.File(p, "r")["emg2pose/timeseries"] for p in self.paths]
        k, t = self.index[i]
        rec = self.ds[k][t : t + self.window]
        return {"emg": rec["emg"].T, "joint_angles": rec["joint_angles"].T}


class ZarrStyle:
    """The windows of `ds` (a WindowDataset) read through zarr-python instead: each one
    a slice of `Store.session(name).emg` and `.joint_angles` (the store's checked
    arrays: shard files present, the marker's version after the read)."""

    def __init__(self, ds):
        self.ds, self.store, self.window = ds, e2t.open_store(ds.url), ds.window

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        s = self.store.session(self.ds.sessions[int(self.ds.index_session[i])])
        t = int(self.ds.index_start[i])
        return {"emg": np.asarray(s.emg[t : t + self.window]).T, "joint_angles": np.asarray(s.joint_angles[t : t + self.window]).T}


def _nbytes(b) -> int:
    return sum(v.nbytes for k, v in b.items() if isinstance(v, np.ndarray) and k in ("emg", "joint_angles", "ctrl", "act"))


def rate(ds, reads, batch=0, passes=4, seed=0):
    """Best windows/s (and MB/s) over passes 2.. of the same random windows: one by one
    (`ds[i]`), or `batch` at a time (`read_batch`)."""
    idx = np.random.default_rng(seed).integers(0, len(ds), reads)
    best = (0.0, 0.0)
    for k in range(passes):
        t = time.perf_counter()
        nbytes = 0
        if batch:
            for b in range(0, reads, batch):
                nbytes += _nbytes(ds.read_batch(idx[b : b + batch]))
        else:
            for i in idx:
                nbytes += _nbytes(ds[int(i)])
        dt = time.perf_counter() - t
        if k and reads / dt > best[0]:
            best = (reads / dt, nbytes / dt / 1e6)
    return best


def local_rate(ds, reads, passes=4, seed=0):
    """Windows/s of `batches(32, pool_chunks=8)` (a chunk-local shuffle)."""
    best = (0.0, 0.0)
    for k in range(passes):
        t = time.perf_counter()
        n = nbytes = 0
        while n < reads:
            for b in ds.batches(32, pool_chunks=8, seed=seed + n):
                n += len(b["session"])
                nbytes += _nbytes(b)
                if n >= reads:
                    break
        dt = time.perf_counter() - t
        if k and n / dt > best[0]:
            best = (n / dt, nbytes / dt / 1e6)
    return best


def loader_rate(ds, reads, workers=2, batch=32, passes=4, seed=0):
    """Best windows/s (and MB/s) through torch's DataLoader (spawned workers kept between
    passes, the default collate) over passes 2.. of the same random windows."""
    import torch

    idx = np.random.default_rng(seed).integers(0, len(ds), reads).tolist()
    dl = torch.utils.data.DataLoader(ds, batch_size=batch, sampler=idx, num_workers=workers, multiprocessing_context="spawn", persistent_workers=True)
    best = (0.0, 0.0)
    for k in range(passes):
        t = time.perf_counter()
        n = nbytes = 0
        for b in dl:
            n += len(b["emg"])
            nbytes += sum(v.numel() * v.element_size() for f, v in b.items() if f in ("emg", "joint_angles", "ctrl", "act"))
        dt = time.perf_counter() - t
        if k and n / dt > best[0]:
            best = (n / dt, nbytes / dt / 1e6)
    del dl
    return best


def recode(src: Path, dst: Path, codec: tuple[str, int] | None) -> None:
    """A copy of store `src` whose EMG and joint angles are re-encoded as `fast` would
    write them with FAST_CODEC = `codec` (values, attributes and checksums unchanged)."""
    import hashlib
    import shutil

    import zarr

    import e2t.store as st

    shutil.copytree(src, dst)
    old = st.layout.FAST_CODEC
    st.layout.FAST_CODEC = codec  # the module array_spec reads it from
    try:
        for g in sorted(p for p in (dst / "sessions").iterdir() if p.is_dir()):
            grp = zarr.open_group(g, mode="r+")
            for name in st.FAST_ARRAYS:
                a = grp[name]
                x, attrs, dims = a[...], dict(a.attrs), a.metadata.dimension_names
                del grp[name]
                b = grp.create_array(name, shape=x.shape, dtype=x.dtype, attributes=attrs, dimension_names=dims, **{k: v for k, v in st.array_spec(name, x, "fast").items() if k != "dimension_names"})
                b[...] = x
            # the copy's marker records its re-encoded arrays' documents, as a conversion
            # writing them would (readers refuse an array whose zarr.json is not the one recorded)
            e = dict(grp.attrs["e2t"])
            e["array_meta_sha256"] = {**e["array_meta_sha256"], **{n: hashlib.sha256((g / n / "zarr.json").read_bytes()).hexdigest() for n in st.FAST_ARRAYS}}
            grp.attrs.put({"e2t": e})
    finally:
        st.layout.FAST_CODEC = old


def construct(store: str, count: int = 25_000) -> None:
    """Dataset construction over `count` sessions: a store whose manifest has `count`
    rows (copies of the given store's rows under new names, each with a copy of its
    session's marker: construction reads the root metadata, the manifest and every
    selected session's marker)."""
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
        for name in rows["filename"].to_list():
            (big / "sessions" / name).mkdir(parents=True)
            shutil.copy(Path(store) / "sessions" / name.rsplit("-copy", 1)[0] / "zarr.json", big / "sessions" / name / "zarr.json")
        for window in (2000, 10000):
            t = time.perf_counter()
            ds = WindowDataset(big, window=window)
            dt = time.perf_counter() - t
            print(f"WindowDataset over {len(ds.sessions):,} sessions, window {window}: {len(ds):,} windows, built in {dt:.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--reads", type=int, default=1000)
    ap.add_argument("--data", type=Path, default=None, help="reuse a folder with src/ (e2t synth), store.zarr and store-fast.zarr")
    ap.add_argument("--construct", default=None, help="only time dataset construction over this store")
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers for the DataLoader rows (0: none)")
    ap.add_argument("--rows", default="warm,cache,dataloader", help="which groups of rows: warm, cache (a third of the data), dataloader, zarr (zarr-python's reads), verify (checksums on and off)")
    args = ap.parse_args()
    if args.construct:
        construct(args.construct)
        return
    with TemporaryDirectory() as tmp:
        root = args.data or Path(tmp)
        src = root / "src"
        if not (src / "metadata.csv").exists():
            e2t.source.synth.synthesize(src, sessions=args.sessions, seconds=args.seconds, seed=2, progress=False)
        stores = {"compact": root / "store.zarr", "fast": root / "store-fast.zarr"}
        for layout, store in stores.items():
            if not (store / "manifest.parquet").exists():
                convert(src, store, workers=2, progress=False, layout=layout)
        stores["blocks"] = root / "store-blocks.zarr"
        if not (stores["blocks"] / "manifest.parquet").exists():
            recode(stores["compact"], stores["blocks"], ("lz4hc", 5))
        paths = e2t.open_source(src).metadata["path"].to_list()
        seconds = sum(h5py.File(p, "r")["emg2pose/timeseries"].shape[0] for p in paths) / 2000
        third = WindowDataset(stores["compact"], window=2000, fields=("emg", "joint_angles")).decoded_bytes / 3 / 2**20
        print(f"{len(paths)} sessions, {seconds:.0f} s in all; {args.reads} random windows per row, best of 3 passes after a first; cache a third: cache_mb={third:.1f}")
        print(f"| {'reader':<58} | {'window':>6} | {'windows/s':>9} | {'MB/s':>6} | {'vs emg2pose':>11} |")
        print(f"|{'-' * 60}|{'-' * 8}|{'-' * 11}|{'-' * 8}|{'-' * 13}|")
        ej, ejc = ("emg", "joint_angles"), ("emg", "joint_angles", "ctrl")
        for window in (2000, 10000):
            h5 = Emg2poseStyle(paths, window)
            base = {"one": rate(h5, args.reads)}

            def row(label, r, mb, against="one"):
                print(f"| {label:<58} | {window:>6} | {r:>9.0f} | {mb:>6.0f} | {r / base[against][0]:>10.2f}x |", flush=True)

            row("emg2pose-style h5py slices (emg + joint_angles)", *base["one"])
            rows = set(args.rows.split(","))
            if "warm" in rows:
                for layout in ("compact", "fast"):
                    st = stores[layout]
                    row(f"e2t warm, {layout}: emg + joint_angles, ds[i]", *rate(WindowDataset(st, window=window, fields=ej), args.reads))
                    row(f"e2t warm, {layout}: emg + joint_angles, read_batch(32)", *rate(WindowDataset(st, window=window, fields=ej), args.reads, batch=32))
                    row(f"e2t warm, {layout}: + ctrl at 2 kHz, read_batch(32)", *rate(WindowDataset(st, window=window, fields=ejc), args.reads, batch=32))
            if "zarr" in rows:
                ds = WindowDataset(stores["compact"], window=window, fields=ej, cache_mb=third, decode="window")
                row("zarr-python, Store.session: emg + joint_angles, one by one", *rate(ZarrStyle(ds), max(100, args.reads // 4)))
                row("e2t cache 1/3, compact: decode chunks, ds[i]", *rate(ds, args.reads))
            for layout in ("compact", "blocks", "fast") if "cache" in rows else ():
                st = stores[layout]
                how = {"compact": "decode chunks", "blocks": "decode blocks", "fast": "no decoding"}[layout]
                ds = WindowDataset(st, window=window, fields=ej, cache_mb=third, decode="window")
                if layout == "fast":
                    row(f"e2t cache 1/3, {layout}: {how}, ds[i]", *rate(ds, args.reads))
                for threads in (1, 2) if layout != "fast" else (1,):
                    ds = WindowDataset(st, window=window, fields=ej, cache_mb=third, decode="window", threads=threads)
                    row(f"e2t cache 1/3, {layout}: {how}, read_batch(32), {threads} thr", *rate(ds, args.reads, batch=32))
                row(f"e2t cache 1/3, {layout}: batches(pool_chunks=8)", *local_rate(WindowDataset(st, window=window, fields=ej, cache_mb=third), args.reads))
            for f in ("ctrl", "act") if "cache" in rows else ():
                ds = WindowDataset(stores["fast"], window=window, fields=(*ej, f), cache_mb=third, decode="window")
                row(f"e2t cache 1/3, fast: + {f} at 2 kHz, read_batch(32)", *rate(ds, max(100, args.reads // 4), batch=32))
            if "verify" in rows:  # the checksums' cost: the same reads with and without, alternated
                for layout in ("compact", "fast"):
                    for regime, mb, dec in (("warm", 256, "auto"), ("cache 1/3", third, "window")):
                        got: dict[bool, tuple[float, float]] = {True: (0.0, 0.0), False: (0.0, 0.0)}
                        for _ in range(2):
                            for v in (False, True):
                                r = rate(WindowDataset(stores[layout], window=window, fields=ej, cache_mb=mb, decode=dec, verify_checksums=v), args.reads, batch=32)
                                got[v] = max(got[v], r)
                        key = f"nv-{layout}-{regime}"
                        base[key] = got[False]
                        row(f"e2t {regime}, {layout}: checksums not verified (1.00x)", *got[False])
                        row(f"e2t {regime}, {layout}: CRC32C verified (vs not)", *got[True], against=key)
            if args.workers and "dataloader" in rows:
                base["dl"] = loader_rate(h5, args.reads, workers=args.workers)
                row(f"emg2pose-style h5py, DataLoader {args.workers} workers", *base["dl"], against="dl")
                for layout in ("compact", "fast"):
                    ds = WindowDataset(stores[layout], window=window, fields=ej, cache_mb=third, decode="window")
                    row(f"e2t cache 1/3, {layout}, DataLoader {args.workers} workers", *loader_rate(ds, args.reads, workers=args.workers), against="dl")
                ds = WindowDataset(stores["fast"], window=window, fields=ej, cache_mb=third, decode="window", window_info=False)
                row(f"e2t cache 1/3, fast, window_info=False, DataLoader {args.workers} w.", *loader_rate(ds, args.reads, workers=args.workers), against="dl")
                ds = WindowDataset(stores["fast"], window=window, fields=ejc, cache_mb=third, decode="window")
                row(f"e2t cache 1/3, fast: + ctrl, DataLoader {args.workers} workers", *loader_rate(ds, max(128, args.reads // 4), workers=args.workers), against="dl")


if __name__ == "__main__":
    main()
