"""The two-step simulation (e2t.tendon.simulate): speed, store bytes of the start states, and
why the states and controls must be exact.

    .venv/bin/python bench/bench_simulate.py speed [--sessions 2 --seconds 20 --windows 16]
    .venv/bin/python bench/bench_simulate.py size [--sessions 4 --seconds 60]
    .venv/bin/python bench/bench_simulate.py sensitivity [--seconds 20]

speed: model steps/s of batched rollouts (windows of 5 s from stored states) on 1 and 2
threads, for e2t's simulation model and for the tracking loop's stock model; one 5 s
window through `simulate_session` (the keyframe replay included), median of 7.
size: bytes of the stored start states (keyframes every K frames) and of the other ways
to keep them, against the store and the sources, with the store's own codecs.
sensitivity: open-loop MyoHand from an exact state under the applied controls, under
the same controls rounded after the fact (16 and 23 mantissa bits), and from a state
rounded to float32: when the pose leaves the recorded one.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np

import e2t
from e2t.tendon import simulate as sim
from e2t.source.synth import synthesize


def _store(tmp: Path, sessions: int, seconds: float, seed: int = 3) -> e2t.Store:
    from e2t.convert.driver import convert

    synthesize(tmp / "src", sessions=sessions, seconds=seconds, seed=seed, progress=False)
    convert(tmp / "src", tmp / "st.zarr", workers=2, progress=False)
    return e2t.open_store(tmp / "st.zarr")


def _windows(store, n: int, frames: int):
    """Up to n (session, start frame) pairs with `frames` frames inside a valid run."""
    out = []
    for name in store.sessions():
        s = store.session(name)
        for r in s.runs:
            k = r["first_frame"] + 37
            while k + frames <= r["first_frame"] + r["frames"] and len(out) < n:
                out.append((s, k))
                k += 311
    return out


def speed(args) -> None:
    import mujoco
    from mujoco import rollout

    from e2t.tendon.engine import engine
    from e2t.tendon.params import Params

    with TemporaryDirectory() as tmp:
        st = _store(Path(tmp), args.sessions, args.seconds)
        n = 2500
        wins = _windows(st, args.windows, n)
        if not wins:
            raise SystemExit("no valid run of 5 s in the synthetic store: use more --seconds")
        s0 = wins[0][0]
        sm = sim.sim_model(s0.params)
        states = [sim.start_state(s, k) for s, k in wins]
        ctrl = np.stack([np.asarray(s.tendon.ctrl[k : k + n], dtype=np.float64) for s, k in wins])
        b = len(wins)
        print(f"{b} windows of {n} frames (5 s) from stored states; simulation model: {sm.changed}")
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
        for label, m in (("e2t.tendon.simulate model", sm.model), ("stock model (tracking loop's)", engine(Params()).model)):
            d = mujoco.MjData(m)
            s_init = np.empty((b, mujoco.mj_stateSize(m, spec)))
            for i, x in enumerate(states):
                d.qpos[:], d.qvel[:], d.act[:] = x["qpos"], x["qvel"], x["act"]
                mujoco.mj_getState(m, d, s_init[i], spec)
            for threads in (1, 2):
                with rollout.Rollout(nthread=threads if threads > 1 else 0) as pool:
                    datas = [mujoco.MjData(m) for _ in range(threads)]
                    best = cpu = float("inf")
                    for _ in range(3):
                        t, c0 = time.perf_counter(), time.process_time()
                        pool.rollout(m, datas, s_init, ctrl[:, : n - 1], initial_warmstart=np.zeros((b, m.nv)))
                        best, cpu = min(best, time.perf_counter() - t), min(cpu, time.process_time() - c0)
                steps = b * (n - 1)
                print(f"  {label}, {threads} thread(s): {steps / best:,.0f} model steps/s ({best:.2f} s for the batch; {cpu / steps * 1e6:.1f} us of CPU a step)")
        # the public paths
        for threads in (1, 2):
            best = float("inf")
            for _ in range(3):
                t = time.perf_counter()
                sim.simulate(dict(zip(("qpos", "qvel", "act"), (np.stack([x[k] for x in states]) for k in ("qpos", "qvel", "act")))), ctrl, params=s0.params, threads=threads)
                best = min(best, time.perf_counter() - t)
            print(f"  e2t.tendon.simulate.simulate, {threads} thread(s): {b * (n - 1) / best:,.0f} model steps/s")
        times, cpus = [], []
        for s, k in wins[:7]:
            c = np.asarray(s.tendon.ctrl[k : k + n], dtype=np.float64)
            sim.simulate_session(s, c, k)  # keyframes read, pool built
            t, c0 = time.perf_counter(), time.process_time()
            sim.simulate_session(s, c, k)
            times.append(time.perf_counter() - t)
            cpus.append(time.process_time() - c0)
        print(f"  one 5 s window, simulate_session (replay from the keyframe included): median {statistics.median(times) * 1e3:.0f} ms, min {min(times) * 1e3:.0f} ms (CPU: median {statistics.median(cpus) * 1e3:.0f} ms)")
        import os

        print(f"  load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


def size(args) -> None:
    import zarr

    from e2t import store as est
    from e2t.convert.payload import session_payload
    from e2t.store import array_spec, round_mantissa

    with TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        synthesize(tmp / "src", sessions=args.sessions, seconds=args.seconds, seed=0, progress=False)
        src = e2t.open_source(tmp / "src")
        loc = est.location(str(tmp / "st.zarr"))
        est.create_root(loc)
        extra = zarr.open_group(str(tmp / "alt.zarr"), mode="w")
        src_bytes = 0
        for i, path in enumerate(src.select()["path"].to_list()):
            src_bytes += Path(path).stat().st_size
            s = e2t.read_session(path)
            r = e2t.compute_tendons(s, ctrl_bits=16)
            p = session_payload(s, r, row={"filename": s.meta.filename}, source={"path": path}, params={}, phash="x")
            est.write_session(loc, p)
            v = r.valid
            alts = {
                "per-frame float32 qpos+qvel (16 bits)": [round_mantissa(np.where(v[:, None], r.qpos, np.nan), 16), round_mantissa(np.where(v[:, None], r.qvel, np.nan), 16)],
                "per-frame float64 qpos+qvel+act (exact)": [np.where(v[:, None], r.qpos, np.nan), np.where(v[:, None], r.qvel, np.nan), np.where(v[:, None], r.act, np.nan)],
            }
            for every in (25, 500):
                kf = sim.keyframe_arrays(r, every)
                alts[f"keyframes every {every} frames"] = [kf[k] for k in sim.KEYFRAME_ARRAYS]
            for label, arrs in alts.items():
                for j, x in enumerate(arrs):
                    x = np.ascontiguousarray(x)
                    spec = array_spec("tendon/act" if x.dtype == np.float32 else "tendon/keyframe_qpos", x)
                    a = extra.create_array(f"{label}/{i}/{j}".replace(" ", "_").replace("+", "_").replace("(", "").replace(")", ""), shape=x.shape, dtype=x.dtype, **{k: v for k, v in spec.items() if k != "dimension_names"})
                    a[...] = x
        total = loc.size_bytes("")
        base = tmp / "st.zarr" / "sessions"
        kf_bytes = sum(f.stat().st_size for d in base.iterdir() if d.is_dir() for a in sim.KEYFRAME_ARRAYS for f in (d / a).rglob("*") if f.is_file())
        print(f"{args.sessions} sessions of {args.seconds:g} s: sources {src_bytes / 1e6:.1f} MB, store {total / 1e6:.2f} MB ({total / src_bytes:.3f}x)")
        print("| start states | bytes | of the store | of the sources |")
        print("| --- | --- | --- | --- |")
        print(f"| keyframes every {sim.KEYFRAME_EVERY} frames (stored) | {kf_bytes:,} | {kf_bytes / total:.2%} | {kf_bytes / src_bytes:.2%} |")
        for label in alts:
            key = label.replace(" ", "_").replace("+", "_").replace("(", "").replace(")", "")
            b = sum(f.stat().st_size for f in (tmp / "alt.zarr" / key).rglob("*") if f.is_file() and f.name != "zarr.json")
            print(f"| {label} | {b:,} | {b / total:.2%} | {b / src_bytes:.2%} |")


def sensitivity(args) -> None:
    from e2t.hand.myohand import JointMap
    from e2t.store import round_mantissa

    with TemporaryDirectory() as tmp:
        synthesize(Path(tmp) / "src", sessions=1, seconds=args.seconds, seed=3, progress=False)
        s = e2t.read_session(e2t.open_source(Path(tmp) / "src").select()["path"][0])
    r = e2t.compute_tendons(s, ctrl_bits=16)
    f0, n = max(((x["first_frame"], x["frames"]) for x in r.runs), key=lambda x: x[1])
    k, w = f0 + 250, 2500
    if n < 250 + w:
        raise SystemExit("no valid run of 5.5 s: use more --seconds")
    jm = JointMap.default()
    st = {"qpos": r.qpos[k], "qvel": r.qvel[k], "act": r.act[k]}
    c = r.ctrl[k : k + w]
    ref = sim.simulate(st, c, params=r.params)

    def report(label, a):
        e = np.degrees(np.abs(a - ref)).max(axis=1)
        t01 = np.argmax(e > 0.01) / 500 if (e > 0.01).any() else float("nan")
        t1 = np.argmax(e > 1) / 500 if (e > 1).any() else float("nan")
        rms = np.degrees(np.sqrt(np.mean((a - ref) ** 2)))
        print(f"| {label} | {t01:.2f} | {t1:.2f} | {rms:.3g} |")

    print("Open loop from frame k of a run, 5 s, against the exact state under the applied controls:")
    print("| start, controls | first > 0.01 deg (s) | first > 1 deg (s) | RMS over 5 s (deg) |")
    print("| --- | --- | --- | --- |")
    rng = np.random.default_rng(0)
    for bits in (16, 23):
        report(f"exact state, controls nudged by 2^-{bits + 1} (relative)", sim.simulate(st, np.clip(c * (1 + rng.choice([-1, 1], c.shape) * 2.0 ** -(bits + 1)), 0, 1), params=r.params))
    st32 = {k_: round_mantissa(v, 16).astype(np.float64) for k_, v in st.items()}
    report("state rounded to 16 mantissa bits, applied controls", sim.simulate(st32, c, params=r.params))
    st23 = {k_: v.astype(np.float32).astype(np.float64) for k_, v in st.items()}
    report("state rounded to float32, applied controls", sim.simulate(st23, c, params=r.params))
    import mujoco

    m = sim.sim_model(r.params).model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = st["qpos"], st["qvel"], st["act"], c[0]
    mujoco.mj_forward(m, d)
    nx = 2 * m.nv + m.na
    A = np.zeros((nx, nx))
    mujoco.mjd_transitionFD(m, d, 1e-7, 1, A, None, None, None)
    lam = np.max(np.abs(np.linalg.eigvals(A)))
    print(f"largest |eigenvalue| of the one-step map at frame k: {lam:.5f} (e-fold every {1 / np.log(lam) * m.opt.timestep:.2f} s)" if lam > 1 else f"largest |eigenvalue| {lam:.5f}")
    del jm


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=("speed", "size", "sensitivity"), nargs="?", default="speed")
    ap.add_argument("--sessions", type=int, default=None)
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--windows", type=int, default=16)
    args = ap.parse_args()
    defaults = {"speed": (2, 20.0), "size": (4, 60.0), "sensitivity": (1, 20.0)}[args.mode]
    args.sessions = args.sessions or defaults[0]
    args.seconds = args.seconds or defaults[1]
    {"speed": speed, "size": size, "sensitivity": sensitivity}[args.mode](args)


if __name__ == "__main__":
    main()
