"""Benchmarks behind the store's layout and codec choices (docs/notes/store-codecs.md, docs/notes/fast-layout.md).

    .venv/bin/python bench/bench_store.py codecs  [--sessions 4 --seconds 60] [--work DIR]
    .venv/bin/python bench/bench_store.py layout  [--sessions 4 --seconds 60] [--work DIR]
    .venv/bin/python bench/bench_store.py size    [--sessions 4 --seconds 60] [--work DIR]
    .venv/bin/python bench/bench_store.py open    [--count 25000] [--work DIR]
    .venv/bin/python bench/bench_store.py all

codecs: compression ratio and encode/decode speed of candidate codec chains per array,
        on synthetic sessions and their real tendon outputs (e2t.tendon.loop.compute_tendons).
layout: one shard per array per session vs plain chunks, and chunk sizes: objects per
        session, bytes, write time, time to read random training windows.
size:   a real `e2t convert` of the dataset; store bytes / source HDF5 bytes, per array,
        for several --keep-bits and layouts; then every float32 array of the default
        store re-encoded with other codec options (zstd level, byte or bit shuffle,
        chunk and Blosc block length), bytes / source bytes and encoding speed.
open:   a store of --count tiny sessions (written directly, two processes); time of
        open_store + manifest listing + selecting a split + opening one session.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
import types
import warnings
from pathlib import Path

import numpy as np

warnings.filterwarnings("ignore")


def dataset(work: Path, sessions: int, seconds: float, moving_wrist: bool = False) -> Path:
    from e2t.source.synth import synthesize

    src = work / f"src-{sessions}x{seconds:g}s{'-moving-wrist' if moving_wrist else ''}"
    if not (src / "metadata.csv").exists():
        t = time.perf_counter()
        synthesize(src, sessions=sessions, seconds=seconds, seed=3, progress=False, moving_wrist=moving_wrist)
        print(f"synthesised {sessions} x {seconds:g} s in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    return src


def tendon_arrays(src: Path) -> list[dict[str, np.ndarray]]:
    """Per session: the arrays the store holds (tendon outputs as float32, NaN outside valid)."""
    import e2t
    from e2t.tendon.loop import compute_tendons

    cache = src / "tendon-cache.npz"
    if cache.exists():
        z = np.load(cache)
        n = int(z["n"])
        return [{k.split("/", 1)[1]: z[k] for k in z.files if k.startswith(f"{i}/")} for i in range(n)]
    out = []
    for p in sorted(src.glob("*.hdf5")):
        s = e2t.read_session(p)
        r = compute_tendons(s)
        d = {"emg": s.emg, "joint_angles": s.joint_angles, "valid": r.valid, "status": r.status}
        for k in ("ctrl", "act", "joint_angles"):
            y = getattr(r, k).astype(np.float32)
            y[~r.valid] = np.nan
            d["tendon_" + k] = y
        out.append(d)
    np.savez(cache, n=len(out), **{f"{i}/{k}": v for i, d in enumerate(out) for k, v in d.items()})
    return out


# ---------------------------------------------------------------------------
# codecs


def _chains():
    from zarr.codecs import BloscCodec, TransposeCodec, ZstdCodec

    T = TransposeCodec(order=(1, 0))
    chains = {
        "zstd (zarr default)": dict(compressors=[ZstdCodec(level=0)]),
        "blosc-zstd3 shuffle": dict(compressors=[BloscCodec(cname="zstd", clevel=3, shuffle="shuffle", blocksize=1 << 20)]),
        "T + blosc-lz4 shuffle": dict(filters=[T], compressors=[BloscCodec(cname="lz4", clevel=5, shuffle="shuffle", blocksize=1 << 20)]),
        "T + blosc-zstd3 bitshuffle": dict(filters=[T], compressors=[BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle", blocksize=1 << 20)]),
        "T + blosc-zstd1 shuffle": dict(filters=[T], compressors=[BloscCodec(cname="zstd", clevel=1, shuffle="shuffle", blocksize=1 << 20)]),
        "T + blosc-zstd3 shuffle (chosen)": dict(filters=[T], compressors=[BloscCodec(cname="zstd", clevel=3, shuffle="shuffle", blocksize=1 << 20)]),
        "T + blosc-zstd5 shuffle": dict(filters=[T], compressors=[BloscCodec(cname="zstd", clevel=5, shuffle="shuffle", blocksize=1 << 20)]),
        "T + blosc-zstd9 shuffle": dict(filters=[T], compressors=[BloscCodec(cname="zstd", clevel=9, shuffle="shuffle", blocksize=1 << 20)]),
    }
    try:
        from zarr.codecs.numcodecs import PCodec

        import pcodec

        del pcodec
        chains["pcodec level 8"] = dict(serializer=PCodec(level=8))
    except Exception:
        pass
    return chains


def _measure(xs: list[np.ndarray], kw: dict, chunk_rows: int, repeat: int = 3) -> tuple[float, float, float]:
    """(ratio, encode MB/s, decode MB/s), speeds best of `repeat` (the machine is shared)."""
    import zarr

    raw = sum(x.nbytes for x in xs)
    tw = tr = float("inf")
    for _ in range(repeat):
        store = zarr.storage.MemoryStore()
        g = zarr.group(store)
        t = time.perf_counter()
        arrs = []
        for i, x in enumerate(xs):
            a = g.create_array(str(i), shape=x.shape, dtype=x.dtype, chunks=(min(chunk_rows, len(x)), *x.shape[1:]), **kw)
            a[...] = x
            arrs.append(a)
        tw = min(tw, time.perf_counter() - t)
        nbytes = sum(len(v) for k, v in store._store_dict.items() if not k.endswith("zarr.json"))
        t = time.perf_counter()
        ys = [a[...] for a in arrs]
        tr = min(tr, time.perf_counter() - t)
        for y, x in zip(ys, xs):
            assert y.tobytes() == np.ascontiguousarray(x).tobytes(), "not lossless"
    return raw / nbytes, raw / tw / 1e6, raw / tr / 1e6


def bench_codecs(args) -> None:
    from e2t.store import round_mantissa

    src = dataset(Path(args.work), args.sessions, args.seconds, args.moving_wrist)
    data = tendon_arrays(src)
    print(f"\n### Codecs ({len(data)} synthetic sessions of {args.seconds:g} s; T = transpose to channel-major inside the chunk)\n")
    print("| array | codec chain | ratio | encode MB/s | decode MB/s |")
    print("| --- | --- | --- | --- | --- |")
    for name, rows, keeps in (("emg", 16384, [None]), ("joint_angles", 16384, [None]), ("tendon_ctrl", 8192, [None, 16]), ("tendon_act", 8192, [None, 16]), ("tendon_joint_angles", 8192, [None, 16])):
        for keep in keeps:
            xs = [d[name] for d in data]
            label = name if keep is None else f"{name}, {keep} mantissa bits"
            if keep is not None:
                xs = [round_mantissa(x, keep) for x in xs]
            for cn, kw in _chains().items():
                if keep is not None and "chosen" not in cn and "default" not in cn:
                    continue
                try:
                    r, w, d = _measure(xs, kw, rows)
                except AssertionError:
                    print(f"| {label} | {cn} | not lossless here | | |")
                    continue
                print(f"| {label} | {cn} | {r:.2f} | {w:.0f} | {d:.0f} |", flush=True)


# ---------------------------------------------------------------------------
# layout


def bench_layout(args) -> None:
    import zarr
    from zarr.codecs import BloscCodec, TransposeCodec

    src = dataset(Path(args.work), args.sessions, args.seconds, args.moving_wrist)
    data = tendon_arrays(src)
    rng = np.random.default_rng(0)
    print(f"\n### Layout ({len(data)} sessions of {args.seconds:g} s, EMG + joint angles; a window = EMG and joint angles of one random time range)\n")
    print("| layout | objects per session (these 2 arrays) | compression ratio | write s | window 2,000 samples ms | window 10,000 ms |")
    print("| --- | --- | --- | --- | --- | --- |")
    for label, rows, shard in (
        ("chunks of 4,096 samples (256 KiB EMG)", 4096, False),
        ("chunks of 16,384 (1 MiB)", 16384, False),
        ("chunks of 65,536 (4 MiB)", 65536, False),
        ("one shard per array, chunks of 4,096", 4096, True),
        ("one shard per array, chunks of 16,384 (chosen)", 16384, True),
    ):
        root = Path(args.work) / "layout.zarr"
        shutil.rmtree(root, ignore_errors=True)
        g = zarr.open_group(str(root), mode="w")
        t = time.perf_counter()
        arrs = []
        for i, d in enumerate(data):
            pair = []
            for k in ("emg", "joint_angles"):
                x = d[k]
                kw = dict(filters=[TransposeCodec(order=(1, 0))], compressors=[BloscCodec(cname="zstd", clevel=3, shuffle="shuffle", blocksize=1 << 20)])
                ch = (rows, x.shape[1])
                sh = (-(-len(x) // rows) * rows, x.shape[1]) if shard else None
                a = g.create_array(f"s{i}/{k}", shape=x.shape, dtype=x.dtype, chunks=ch, shards=sh, **kw)
                a[...] = x
                pair.append(a)
            arrs.append(pair)
        tw = time.perf_counter() - t
        objects = sum(1 for p in root.rglob("*") if p.is_file()) / len(data)
        stored = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
        raw = sum(d["emg"].nbytes + d["joint_angles"].nbytes for d in data)
        times = {}
        for win in (2000, 10000):
            ts = []
            for _ in range(100):
                i = int(rng.integers(len(arrs)))
                n = arrs[i][0].shape[0]
                s0 = int(rng.integers(0, n - win))
                t = time.perf_counter()
                for a in arrs[i]:
                    a[s0 : s0 + win]
                ts.append(time.perf_counter() - t)
            times[win] = 1e3 * float(np.median(ts))
        print(f"| {label} | {objects:.0f} | {raw / stored:.3f} | {tw:.2f} | {times[2000]:.1f} | {times[10000]:.1f} |", flush=True)
        shutil.rmtree(root, ignore_errors=True)


# ---------------------------------------------------------------------------
# size


def bench_size(args) -> None:
    from e2t.convert.driver import convert

    src = dataset(Path(args.work), args.sessions, args.seconds, args.moving_wrist)
    src_bytes = sum(p.stat().st_size for p in src.glob("*.hdf5"))
    print(f"\n### Size ({args.sessions} synthetic sessions of {args.seconds:g} s, {src_bytes / 1e6:.1f} MB of HDF5)\n")
    print("| layout | keep_bits | store / source | emg | joint_angles | ik_valid | tendon/ctrl | tendon/act | tendon/joint_angles | tendon/other (status, valid, tracking error, keyframes) | metadata |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    default = None
    for layout, keep in ((a, int(b)) for a, b in (x.split(":") for x in args.layouts.split(","))):
        dst = Path(args.work) / f"size-{layout}-{keep}.zarr"
        shutil.rmtree(dst, ignore_errors=True)
        rep = convert(src, dst, workers=None, progress=False, keep_bits=keep, layout=layout)
        assert rep.exit_code == 0, rep.table()
        per: dict[str, int] = {}
        total = 0
        for p in dst.rglob("*"):
            if not p.is_file():
                continue
            total += p.stat().st_size
            rel = p.relative_to(dst).parts
            if p.name == "zarr.json" or len(rel) < 3 or rel[0] != "sessions":
                key = "metadata"
            elif rel[2] == "tendon":
                key = "tendon/" + rel[3] if rel[3] in ("ctrl", "act", "joint_angles") else "tendon/other"
            else:
                key = rel[2]
            per[key] = per.get(key, 0) + p.stat().st_size
        cols = ["emg", "joint_angles", "ik_valid", "tendon/ctrl", "tendon/act", "tendon/joint_angles", "tendon/other", "metadata"]
        print(f"| {layout} | {keep} | {total / src_bytes:.3f}x | " + " | ".join(f"{per.get(c, 0) / src_bytes:.3f}" for c in cols) + " |", flush=True)
        if (layout, keep) == ("compact", 16):
            default = dst
    print("\n(each column: its bytes / the source HDF5 bytes)")
    if default is not None:
        size_options(default, src_bytes)


def size_options(store: Path, src_bytes: int) -> None:
    """Each float32 array of `store` re-encoded with other options; bytes / source bytes."""
    import zarr
    from zarr.codecs import BloscCodec, TransposeCodec, ZstdCodec

    import e2t.store as st

    groups = [zarr.open_group(g, mode="r") for g in sorted(p for p in (store / "sessions").iterdir() if p.is_dir())]
    print("\n### Per-array options (the compact store's arrays re-encoded; bytes / source HDF5 bytes)\n")
    print("| array | zstd level | shuffle | chunk (rows) | bytes / source | encode MB/s |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name in ("emg", "joint_angles", "tendon/ctrl", "tendon/act", "tendon/joint_angles", "tendon/tracking_error"):
        if name not in groups[0]:
            continue
        xs = [np.asarray(g[name][...]) for g in groups]
        base = st.CHUNK_FRAMES if name.startswith("tendon/") else st.CHUNK_SAMPLES
        for mul in (1, st.LONG):
            for level, shuffle in ((3, "shuffle"), (3, "bitshuffle"), (5, "shuffle"), (9, "shuffle")):
                filters = [TransposeCodec(order=(1, 0))] if xs[0].ndim == 2 else []
                rows = base * mul if xs[0].ndim == 2 else base * 4
                comp = [BloscCodec(cname="zstd", clevel=level, shuffle=shuffle, typesize=4, blocksize=st.BLOSC_BLOCK * (mul if xs[0].ndim == 2 else 1))]
                g = zarr.group(zarr.storage.MemoryStore())
                t = time.perf_counter()
                for i, x in enumerate(xs):
                    a = g.create_array(str(i), shape=x.shape, dtype=x.dtype, chunks=(min(rows, len(x)), *x.shape[1:]), filters=filters, compressors=comp)
                    a[...] = x
                dt = time.perf_counter() - t
                nb = sum(len(v) for k, v in g.store._store_dict.items() if not k.endswith("zarr.json"))
                print(f"| {name} | {level} | {shuffle} | {rows:,} | {nb / src_bytes:.4f} | {sum(x.nbytes for x in xs) / dt / 1e6:.0f} |", flush=True)
            if xs[0].ndim == 1:  # one chunk length; and zstd alone, the earlier choice
                g = zarr.group(zarr.storage.MemoryStore())
                for i, x in enumerate(xs):
                    g.create_array(str(i), shape=x.shape, dtype=x.dtype, chunks=(min(base * 16, len(x)),), compressors=[ZstdCodec(level=3)])[...] = x
                nb = sum(len(v) for k, v in g.store._store_dict.items() if not k.endswith("zarr.json"))
                print(f"| {name} | 3 (zstd, no Blosc) | none | {base * 16:,} | {nb / src_bytes:.4f} | |", flush=True)
                break


# ---------------------------------------------------------------------------
# open


def _tiny_writer(args) -> int:
    root, lo, hi = args
    warnings.filterwarnings("ignore")
    from e2t import store as st
    from e2t.convert.payload import session_payload
    from e2t.tendon.params import Params
    from e2t.tendon.loop import TendonResult

    loc = st.location(root)
    rng = np.random.default_rng(lo)
    T, n = 40, 10
    params = {**dataclasses.asdict(Params()), "keep_bits": 16}
    phash = st.params_hash(params)
    splits = ("train", "train", "train", "val", "test")
    rows = []
    for i in range(lo, hi):
        name = f"2023-01-01-1672531200-{i:05x}-cv-emg-pose-train@2-recording-0_{'left' if i % 2 else 'right'}"
        meta = types.SimpleNamespace(filename=name, warnings=())
        s = types.SimpleNamespace(meta=meta, time=1.6725e9 + i + np.arange(T) / 2000.0, emg=rng.standard_normal((T, 16)).astype("f4"), joint_angles=rng.uniform(0.1, 1, (T, 20)).astype("f4"), ik_valid=np.ones(T, bool))
        r = TendonResult(time=s.time[::4], ctrl=rng.uniform(0, 1, (n, 39)), act=rng.uniform(0, 1, (n, 39)), joint_angles=rng.uniform(0, 1, (n, 20)), reference=np.zeros((n, 20)), qpos=np.zeros((n, 23)), valid=np.ones(n, bool), status=np.ones(n, np.uint8), runs=[], report={"rms_deg_max": float(rng.uniform(0.1, 1)), "model": {"factor": 4}}, params=Params(), muscle_names=tuple(f"m{j}" for j in range(39)))
        split = splits[i % 5]
        mrow = {"filename": name, "user": f"u{i % 193:03d}", "session": name.split("-recording-")[0], "stage": "FingerTaps", "side": "left" if i % 2 else "right", "split": split, "generalization": ("user", "stage", "user_stage")[i % 3] if split == "test" else None, "held_out_user": False, "held_out_stage": False}
        src = {"path": f"/data/{name}.hdf5", "size": 6080, "mtime_ns": 0, "sha256": f"{i:064x}"}
        p = session_payload(s, r, row=mrow, source=src, params=params, phash=phash)
        row = st.manifest_row(mrow, status="ok", source=src, params=params, phash=phash, payload=p)
        p.attrs["row"] = st.jsonable(row)
        st.write_session(loc, p)
        rows.append(row)
    Path(root, f".rows-{lo}.json").write_text(json.dumps(st.jsonable(rows)))
    return hi - lo


def bench_open(args) -> None:
    import polars as pl

    from e2t import store as st

    root = Path(args.work) / f"open-{args.count}.zarr"
    if not (root / st.MANIFEST).exists() or st.read_manifest(st.Location(str(root))).height != args.count:
        shutil.rmtree(root, ignore_errors=True)
        st.create_root(st.Location(str(root)))
        t = time.perf_counter()
        step = 500
        jobs = [(str(root), lo, min(args.count, lo + step)) for lo in range(0, args.count, step)]
        with mp.get_context("spawn").Pool(2) as pool:
            done = 0
            for k in pool.imap_unordered(_tiny_writer, jobs):
                done += k
                print(f"\rwriting tiny sessions: {done}/{args.count}", end="", file=sys.stderr)
        rows = []
        for f in sorted(root.glob(".rows-*.json")):
            rows.extend(json.loads(f.read_text()))
            f.unlink()
        st.write_manifest(st.Location(str(root)), st.manifest_frame(rows))
        print(f"\nwrote {args.count} sessions in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    files = sum(1 for p in root.rglob("*") if p.is_file())
    timings = []
    for _ in range(5):
        t0 = time.perf_counter()
        s = st.open_store(root)
        t1 = time.perf_counter()
        m = s.manifest
        names = s.sessions(split="test", generalization="user")
        allnames = s.sessions()
        t2 = time.perf_counter()
        one = s.session(names[len(names) // 2])
        x = one.emg[:10]
        t3 = time.perf_counter()
        timings.append((t1 - t0, t2 - t1, t3 - t2))
    a = np.median(np.array(timings), axis=0)
    print(f"\n### Open and list ({args.count:,} sessions, {files:,} files, manifest {os.path.getsize(root / st.MANIFEST) / 1e6:.1f} MB, {m.width} columns)\n")
    print("| step | median of 5 (ms) |")
    print("| --- | --- |")
    print(f"| `open_store(path)` (root metadata + manifest) | {1e3 * a[0]:.0f} |")
    print(f"| `.manifest`, `.sessions(split='test', generalization='user')`, `.sessions()` ({len(allnames):,} names) | {1e3 * a[1]:.0f} |")
    print(f"| `.session(name)` + read 10 samples of EMG | {1e3 * a[2]:.0f} |")
    print(f"| total | {1e3 * a.sum():.0f} |")
    assert len(allnames) == args.count and isinstance(m, pl.DataFrame) and x.shape == (10, 16)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("codecs", "layout", "size", "open", "all"))
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--count", type=int, default=25000)
    ap.add_argument("--moving-wrist", action="store_true", help="synthetic motion with the moving wrist (e2t synth --moving-wrist)")
    ap.add_argument("--layouts", default="compact:23,compact:16,compact:12,fast:16", help="size: the conversions measured, LAYOUT:KEEP_BITS,...")
    ap.add_argument("--work", default=None, help="folder kept between runs (default: a temporary one)")
    args = ap.parse_args(argv)
    tmp = None
    if args.work is None:
        tmp = args.work = tempfile.mkdtemp(prefix="e2t-bench-store-")
    Path(args.work).mkdir(parents=True, exist_ok=True)
    for w in ("codecs", "layout", "size", "open") if args.what == "all" else (args.what,):
        {"codecs": bench_codecs, "layout": bench_layout, "size": bench_size, "open": bench_open}[w](args)
    if tmp:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
