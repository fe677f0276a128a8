"""Throughput of the tendon loop on one long session, one core, with a breakdown.

    .venv/bin/python bench/bench_tendon.py [--seconds 60] [--preset track]

Measured in the same run, on the same reference trajectory:
- end to end: `compute_tendons` (resampling, mapping, the loop, the report), model frames/s;
- the MuJoCo calls of the loop alone (the same sequence, replayed on the recorded states);
- the Rust step alone (the recorded QP inputs, replayed through the stepper);
- Python overhead = end-to-end loop time minus the two;
- the tutorial's sequence of MuJoCo calls per frame (mj_inverse, a second MjData run
  through mj_step1, mj_step; the calls only, not the MjData copies the tutorial makes),
  for comparison with e2t's cheaper sequences;
- memory: peak traced allocation per model frame, for two session lengths.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
from pathlib import Path
from tempfile import TemporaryDirectory

import mujoco
import numpy as np

import e2t
from e2t.source.synth import synthesize
from e2t.tendon.params import Params
from e2t.tendon.engine import engine
from e2t.tendon.loop import compute_tendons


def _best(f, repeat=3):
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def mujoco_sequences(eng, qpos, qvel, act):
    """Seconds per frame of: e2t track's calls, e2t paper's calls, the tutorial's calls."""
    m = eng.model
    d, probe = mujoco.MjData(m), mujoco.MjData(m)
    n = len(qpos)
    out = np.zeros(m.nv)
    moment = np.zeros((m.nu, m.nv))

    def track():
        for k in range(n):
            d.qpos[:], d.qvel[:], d.act[:] = qpos[k], qvel[k], act[k]
            mujoco.mj_step1(m, d)
            mujoco.mj_mulM(m, d, out, qvel[k])
            mujoco.mju_sparse2dense(moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
            mujoco.mj_step2(m, d)

    def paper():
        for k in range(n):
            d.qpos[:], d.qvel[:], d.act[:] = qpos[k], qvel[k], act[k]
            mujoco.mj_step1(m, d)
            mujoco.mj_mulM(m, d, out, qvel[k])
            probe.qpos[:], probe.qvel[:] = qpos[min(k + 1, n - 1)], qvel[k]
            mujoco.mj_fwdPosition(m, probe)
            mujoco.mj_fwdVelocity(m, probe)
            mujoco.mju_sparse2dense(moment, probe.actuator_moment, probe.moment_rownnz, probe.moment_rowadr, probe.moment_colind)
            mujoco.mj_step2(m, d)

    inv, tgt = mujoco.MjData(m), mujoco.MjData(m)

    def tutorial():  # its MuJoCo calls only: the MjData copies it makes are not counted
        for k in range(n):
            d.qpos[:], d.qvel[:], d.act[:] = qpos[k], qvel[k], act[k]
            inv.qpos[:], inv.qvel[:], inv.qacc[:] = d.qpos, d.qvel, qvel[k]
            m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
            mujoco.mj_inverse(m, inv)
            m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
            tgt.qpos[:], tgt.qvel[:] = qpos[min(k + 1, n - 1)], qvel[k]
            mujoco.mj_step1(m, tgt)
            mujoco.mju_sparse2dense(moment, tgt.actuator_moment, tgt.moment_rownnz, tgt.moment_rowadr, tgt.moment_colind)
            mujoco.mj_step(m, d)

    return {k: _best(f, 2) / n for k, f in (("track", track), ("paper", paper), ("tutorial", tutorial))}


def rust_step(eng, params, session, frames):
    """Seconds per frame of the Rust step alone, on inputs recorded from real frames."""
    from e2t import _core

    m = eng.model
    d = mujoco.MjData(m)
    r = compute_tendons(session, params.preset, **{k: v for k, v in params.__dict__.items() if k != "preset"})
    idx = np.flatnonzero(r.valid)[:frames]
    inputs = []
    moment = np.zeros((m.nu, m.nv))
    for k in idx:
        d.qpos[:] = r.qpos[k]
        mujoco.mj_step1(m, d)
        mujoco.mju_sparse2dense(moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
        inputs.append((d.qfrc_bias.copy(), moment.copy(), d.actuator_length.copy(), d.actuator_velocity.copy(), np.nan_to_num(r.act[k])))
    args = (m.actuator_lengthrange, m.actuator_acc0, m.actuator_gainprm[:, :9], m.actuator_biasprm[:, :9], m.actuator_dynprm[:, :3], eng.dt)
    cls = _core.TrackStepper if params.preset == "track" else _core.TendonStepper
    stepper = cls(*args, solver=params.solver, effort=params.effort)

    def run():
        stepper.reset()
        for x in inputs:
            stepper.step(*x)

    return _best(run, 3) / len(inputs)


def peak_bytes_per_frame(session, preset):
    tracemalloc.start()
    tracemalloc.reset_peak()
    before = tracemalloc.get_traced_memory()[0]
    r = compute_tendons(session, preset)
    peak = tracemalloc.get_traced_memory()[1] - before
    tracemalloc.stop()
    return peak / len(r.valid)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--preset", default="track")
    ap.add_argument("--data", type=Path, default=None, help="reuse an `e2t synth` folder")
    args = ap.parse_args()

    with TemporaryDirectory() as tmp:
        root = args.data or Path(tmp) / "src"
        if args.data is None:
            synthesize(root, sessions=1, seconds=args.seconds, seed=11, progress=False)
        src = e2t.open_source(root)
        session = src.read(src.metadata["filename"][0])
        params = Params.preset_(args.preset)
        eng = engine(params)
        compute_tendons(session.__class__(session.time[:4000], session.emg[:4000], session.joint_angles[:4000], session.meta), args.preset)  # warm-up

        t = time.perf_counter()
        r = compute_tendons(session, args.preset)
        total = time.perf_counter() - t
        frames = int(r.valid.sum())
        e2e = total / frames

        idx = np.flatnonzero(r.valid)
        seq = mujoco_sequences(eng, r.qpos[idx[:3000]], np.nan_to_num(np.gradient(r.qpos[idx[:3000]], axis=0) / eng.dt), np.nan_to_num(r.act[idx[:3000]]))
        rust = rust_step(eng, params, session.__class__(session.time[:20000], session.emg[:20000], session.joint_angles[:20000], session.meta), 3000)
        mj = seq[args.preset]
        py = e2e - mj - rust

        half = session.__class__(session.time[: len(session) // 2], session.emg[: len(session) // 2], session.joint_angles[: len(session) // 2], session.meta)
        mem_half, mem_full = peak_bytes_per_frame(half, args.preset), peak_bytes_per_frame(session, args.preset)

    print(f"session: {len(session) / 2000:.0f} s, {frames} valid model frames, preset {args.preset!r}, one process")
    print(f"| {'part':<44} | {'us/frame':>9} | {'share':>6} |")
    print(f"|{'-' * 46}|{'-' * 11}|{'-' * 8}|")
    for name, v in (("end to end (compute_tendons)", e2e), ("MuJoCo calls of the loop", mj), ("Rust step (QP build + solve + inversion)", rust), ("Python overhead (the rest)", py)):
        print(f"| {name:<44} | {v * 1e6:>9.1f} | {v / e2e:>6.1%} |")
    print(f"\nend to end: {1 / e2e:,.0f} model frames/s")
    print("\nMuJoCo calls per frame, same states:")
    for k, v in seq.items():
        print(f"  {k:<9} {v * 1e6:7.1f} us  ({v / seq['tutorial']:.2f}x the tutorial's)")
    print(f"\npeak traced memory per model frame: {mem_half:,.0f} B ({len(half) / 2000:.0f} s session), {mem_full:,.0f} B ({len(session) / 2000:.0f} s)")


if __name__ == "__main__":
    main()
