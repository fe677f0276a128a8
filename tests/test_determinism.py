"""A conversion is a function of its inputs and parameters: the same source gives the same
store, bitwise (every array's bytes, every numeric manifest column but the times), run
in-process or by the local pool with 1 or 2 workers, at 1 or 2 BLAS/OpenMP threads, and
with the BLAS kernels and numpy SIMD paths of other CPU kinds (AVX-512, AVX2, AVX
without FMA). tests/test_golden.py checks the same promise against bits made on
another machine. Each setting is its own
subprocess, as thread counts and kernel choice are fixed when the libraries load.

What is *not* the same on every CPU kind (glibc's libm picks FMA code on CPUs that have
it; MuJoCo and e2t's Rust core call it) is measured, with its tolerance, by
`test_a_cpu_without_fma_agrees_to_a_tolerance_cpu_dependent` (docs/distributed.md,
"The same bits everywhere"). The Dask path is compared in tests/test_distributed.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import zarr
from store_digest import differences, store_digest

from e2t.source.synth import synthesize

_SCRIPT = """
import sys
from e2t.convert.driver import convert

if __name__ == "__main__":  # spawned pool workers import this file again
    src, out = sys.argv[1], sys.argv[2]
    for workers in sys.argv[3:]:
        rep = convert(src, f"{out}/w{workers}.zarr", workers=int(workers), progress=False)
        assert rep.exit_code == 0, rep.table()
"""

_THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS")


def _threads(n: int) -> dict[str, str]:
    return {k: str(n) for k in _THREADS}


def _cpu_flags() -> set[str]:
    try:
        return set(Path("/proc/cpuinfo").read_text().split("flags", 2)[1].split("\n", 1)[0].split(":", 1)[-1].split())
    except (OSError, IndexError):
        return set()


def _other_cpus() -> dict[str, dict[str, str]]:
    """The kernels other CPUs would run, emulated on this one: OpenBLAS's Sandy Bridge
    kernels (AVX, no FMA) with numpy's dispatched SIMD paths all off (X86_V3: AVX2/FMA,
    X86_V4: AVX-512, ...); and OpenBLAS's AVX-512 kernels (SkylakeX) where this CPU has
    AVX-512, its AVX2 ones (Haswell) otherwise: whichever OpenBLAS would not pick here
    itself on a machine of the other kind."""
    from numpy._core import _multiarray_umath as mu

    flags = _cpu_flags()
    out = {"sandybridge": {"OPENBLAS_CORETYPE": "Sandybridge", "NPY_DISABLE_CPU_FEATURES": " ".join(getattr(mu, "__cpu_dispatch__", []))}}
    if "avx512f" in flags:
        out["skylakex"] = {"OPENBLAS_CORETYPE": "SkylakeX"}
    if "avx2" in flags and "fma" in flags:
        out["haswell"] = {"OPENBLAS_CORETYPE": "Haswell"}
    return out


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("det") / "src"
    synthesize(root, sessions=2, seconds=2.0, seed=21, progress=False)
    return root


def _convert(src: Path, out: Path, env: dict[str, str], *workers: int) -> Path:
    out.mkdir(parents=True)
    script = out / "convert_here.py"
    script.write_text(_SCRIPT)
    clean = {k: v for k, v in os.environ.items() if k not in _THREADS and k not in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "GLIBC_TUNABLES", "MUJOCO_GL", "PYOPENGL_PLATFORM")}
    p = subprocess.run([sys.executable, "-W", "ignore", str(script), str(src), str(out), *map(str, workers)], env={**clean, **env}, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def native(src, tmp_path_factory) -> Path:
    """In-process and by a pool of 2 workers, at 2 threads, this CPU's own kernels; with
    MUJOCO_GL=osmesa where OSMesa is there (what e2t.pictures.render sets: GL loaded beside the
    store's compressors must not change the stored bytes)."""
    import ctypes.util

    gl = {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"} if ctypes.util.find_library("OSMesa") else {}
    return _convert(src, tmp_path_factory.mktemp("det") / "native", {**_threads(2), **gl}, 0, 2)


@pytest.mark.parametrize("kind", sorted(_other_cpus()))
def test_in_process_and_pool_at_1_and_2_threads_and_other_cpu_kernels_are_bitwise_equal(src, native, tmp_path, kind):
    workers = (0, 1) if kind == "sandybridge" else (0,)
    other = _convert(src, tmp_path / "other", {**_threads(1), **_other_cpus()[kind]}, *workers)
    ref = store_digest(native / "w0.zarr")
    assert sum(k.endswith("tendon/ctrl") for k in ref) == 2 and "manifest:rms_deg_median" in ref
    for run in (native / "w2.zarr", *(other / f"w{w}.zarr" for w in workers)):
        got = store_digest(run)
        assert not differences(ref, got), f"{run} ({kind}) differs from in-process at 2 threads in {differences(ref, got)[:8]}"


def _glibc_without_fma() -> str | None:
    """GLIBC_TUNABLES that make glibc's libm take its code for CPUs without FMA/AVX2, or
    None where that cannot be asked (not glibc, or this CPU has no FMA anyway)."""
    import platform

    if platform.libc_ver()[0] != "glibc" or tuple(int(x) for x in platform.libc_ver()[1].split(".")[:2]) < (2, 33):
        return None
    try:
        flags = Path("/proc/cpuinfo").read_text().split("flags", 2)[1].split("\n", 1)[0].split()
    except (OSError, IndexError):
        return None
    return "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX512F" if "fma" in flags else None


def test_a_cpu_without_fma_agrees_to_a_tolerance_cpu_dependent(src, native, tmp_path):
    """CPU-dependent, measured: with libm's code for CPUs without FMA (emulated here
    through glibc's tunables) the tendon loop rounds differently from its first frames
    on. Being a closed loop it stays on the reference: the achieved pose differs by at
    most 8e-6 rad (a few float32 ulps), `rms_deg_median` by 2e-6 of itself; the controls
    by 4e-6 at the 99th percentile, but by up to 0.023 in a few frames where the QP is
    nearly degenerate (two muscles nearly interchangeable) and QP iteration counts can
    differ (measured on 2 sessions of 2 s). So the store is bitwise equal only between
    CPUs whose libm takes the same path (all x86-64 CPUs with AVX2 and FMA, given the
    same glibc and package versions)."""
    tun = _glibc_without_fma()
    if tun is None:
        pytest.skip("CPU-dependent: needs glibc >= 2.33 on a CPU with FMA (to emulate one without)")
    a = native / "w0.zarr"
    b = _convert(src, tmp_path / "nofma", {**_threads(2), "GLIBC_TUNABLES": tun}, 0) / "w0.zarr"
    sessions = sorted(zarr.open_group(str(a / "sessions"), mode="r").group_keys())
    for s in sessions:
        for name, tol, p99 in (("tendon/ctrl", 0.1, 1e-4), ("tendon/act", 1e-2, 1e-5), ("tendon/joint_angles", 1e-4, 1e-5)):
            x = np.asarray(zarr.open_array(str(a / "sessions" / s / name), mode="r")[...], dtype=np.float64)
            y = np.asarray(zarr.open_array(str(b / "sessions" / s / name), mode="r")[...], dtype=np.float64)
            assert np.array_equal(np.isnan(x), np.isnan(y)), (s, name)
            d = np.abs(x - y)
            assert np.nanmax(d) <= tol and np.nanpercentile(d, 99) <= p99, (s, name, np.nanmax(d), np.nanpercentile(d, 99))
    ma, mb = (pl.read_parquet(p / "manifest.parquet").sort("filename") for p in (a, b))
    for c in ("rms_deg_median", "rms_deg_max", "tracking_error_deg_median"):
        np.testing.assert_allclose(mb[c].to_numpy(), ma[c].to_numpy(), rtol=1e-4, atol=0, err_msg=c)
