"""Benchmark: writing sessions with and without the per-chunk CRC32C, in the same run.

    .venv/bin/python bench/bench_write.py [--sessions 2] [--seconds 60] [--repeat 5] [--layout compact] [--work DIR]

Converts a small synthetic dataset once (kept in --work), then writes its sessions'
payloads (arrays and attributes read back from the store) into fresh stores with
`e2t.store.layout.CHUNK_CRC32C` on and off, alternating, `--repeat` times each, and
prints the best wall time of each, the MB/s of array data written and the ratio. This is
the part of `e2t convert` the checksum touches (the tendon computation is the rest).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def payloads(store: Path) -> list:
    import numpy as np

    import e2t.store as st

    s = st.open_store(store)
    out = []
    for name in s.sessions():
        ss = s.session(name)
        arrays = {p: np.asarray(ss.array(p)[...]) for p in ss.attrs["arrays"]}
        attrs = dict(ss.attrs)
        out.append(st.SessionPayload(name=name, arrays=arrays, attrs=attrs, tendon_attrs=dict(ss.tendon.attrs), layout=attrs.get("layout", "compact")))
    return out


def write_all(ps, root: Path, crc: bool) -> float:
    import e2t.store as st

    st.layout.CHUNK_CRC32C = crc
    shutil.rmtree(root, ignore_errors=True)
    loc = st.Location(str(root))
    st.create_root(loc)
    t = time.perf_counter()
    for p in ps:
        st.write_session(loc, p)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--layout", default="compact", choices=("compact", "fast"))
    ap.add_argument("--work", default=None)
    a = ap.parse_args()
    work = Path(a.work or tempfile.mkdtemp(prefix="e2t-bench-write-"))
    src, dst = work / f"src-{a.sessions}x{a.seconds:g}", work / f"store-{a.sessions}x{a.seconds:g}-{a.layout}.zarr"
    from e2t.convert.driver import convert
    from e2t.source.synth import synthesize

    if not src.exists():
        synthesize(src, sessions=a.sessions, seconds=a.seconds, seed=0, progress=True)
    if not dst.exists():
        convert(src, dst, workers=0, progress=True, layout=a.layout)
    ps = payloads(dst)
    nbytes = sum(p.nbytes for p in ps)
    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(a.repeat):
        for crc in (False, True):
            times[crc].append(write_all(ps, work / "out.zarr", crc))
    b0, b1 = min(times[False]), min(times[True])
    print(f"{len(ps)} sessions of {a.seconds:g} s, layout {a.layout}, {nbytes / 1e6:,.1f} MB of arrays; best of {a.repeat}:")
    print(f"  without crc32c  {b0:.3f} s  {nbytes / b0 / 1e6:,.0f} MB/s")
    print(f"  with crc32c     {b1:.3f} s  {nbytes / b1 / 1e6:,.0f} MB/s")
    print(f"  time ratio with/without: {b1 / b0:.3f}")


if __name__ == "__main__":
    main()
