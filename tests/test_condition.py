"""Reference conditioning for measured joint angles (docs/tendon.md, "Measured input"):
the Rust filters against scipy and direct implementations, runs conditioned on their
own, time holes, joints past their range, the report's measurement fields and the
loader's tracking-error mask."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
import scipy.signal

import e2t
from e2t import _core
from e2t.hand.myohand import JOINT_NAMES
from e2t.source.synth import Measurement, make_session, plan_dataset
from e2t.tendon.params import PRESETS, Params


@dataclass
class _S:
    time: np.ndarray
    joint_angles: np.ndarray


# --- the filters -------------------------------------------------------------------


@pytest.mark.parametrize("order", [2, 4, 6])
def test_lowpass_equals_scipy_butterworth_filtfilt(order):
    """The zero-phase low-pass is scipy's Butterworth design run forwards and backwards:
    equal away from the ends (where the two choose different padding)."""
    rng = np.random.default_rng(order)
    x = np.cumsum(rng.standard_normal((3000, 3)), axis=0)
    ours = _core.lowpass_zero_phase(x, 10.0, 500.0, order)
    sos = scipy.signal.butter(order, 10.0, fs=500.0, output="sos")
    ref = scipy.signal.sosfiltfilt(sos, x, axis=0, padtype="odd", padlen=600)
    np.testing.assert_allclose(ours[400:-400], ref[400:-400], rtol=0, atol=1e-8 * np.abs(x).max())
    w, h = scipy.signal.sosfreqz(sos, worN=[1.0, 5.0, 10.0, 20.0, 50.0], fs=500.0)
    np.testing.assert_allclose(_core.lowpass_gain(list(w), 10.0, 500.0, order), np.abs(h) ** 2, rtol=1e-9, atol=1e-12)


def test_sine_below_cutoff_passes():
    t = np.arange(5000) / 500.0
    x = np.stack([np.sin(2 * np.pi * 2.0 * t + 0.4), 0.3 * np.cos(2 * np.pi * 1.0 * t)], axis=1)
    y = _core.lowpass_zero_phase(x, 10.0, 500.0, 4)
    amp = np.abs(x).max(axis=0)
    inner = slice(100, -100)  # 0.2 s (two periods of the cutoff) from the run's ends
    assert np.all(np.abs(y - x)[inner].max(axis=0) / amp < 1e-3)
    # at the ends the odd reflection continues value and slope but not curvature
    assert np.all(np.abs(y - x).max(axis=0) / amp < 5e-3)


def _hampel_direct(x, half, k, floor):
    """The Hampel filter written out, one sample at a time (windows cut at the ends)."""
    y = x.copy()
    n = len(x)
    for c in range(x.shape[1]):
        for i in range(n):
            w = x[max(0, i - half) : min(n, i + half + 1), c]
            med = np.median(w)
            mad = np.median(np.abs(w - med))
            dev = abs(x[i, c] - med)
            if dev > floor and dev > k * 1.482602218505602 * mad:
                y[i, c] = med
    return y


def test_hampel_equals_its_definition_and_removes_spikes():
    rng = np.random.default_rng(1)
    t = np.arange(3000) / 2000.0
    clean = np.stack([np.sin(2 * np.pi * 1.5 * t), 0.5 * np.sin(2 * np.pi * 0.7 * t + 1)], axis=1)
    x = clean + 0.002 * rng.standard_normal(clean.shape)
    spikes = [(50, 0), (51, 0), (1400, 1), (2200, 0)]
    for i, c in spikes:
        x[i, c] += 0.2
    y, replaced = _core.hampel(x, 10, 4.0, 0.001)
    np.testing.assert_array_equal(y, _hampel_direct(x, 10, 4.0, 0.001))
    assert replaced.sum() >= len(spikes)
    for i, c in spikes:
        assert abs(y[i, c] - clean[i, c]) < 0.02  # the local median: within a few samples of slope


def test_white_noise_estimate_ignores_smooth_motion():
    rng = np.random.default_rng(2)
    t = np.arange(20000) / 2000.0
    x = np.stack([np.sin(2 * np.pi * 0.8 * t), np.sin(2 * np.pi * 3 * t)], axis=1) + np.radians(0.5) * rng.standard_normal((len(t), 2))
    np.testing.assert_allclose(np.degrees(_core.white_noise_std(x)), 0.5, rtol=0.05)


def test_fortran_ordered_runs_are_read_by_rows():
    """A (frames, channels) run in Fortran order (the transpose of a channel-major block)
    is filtered exactly as its C-ordered copy."""
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.standard_normal((3, 800)), axis=1).T
    x[::97] += 5.0
    assert x.flags.f_contiguous and not x.flags.c_contiguous
    c = np.ascontiguousarray(x)
    np.testing.assert_array_equal(_core.lowpass_zero_phase(x, 10.0, 500.0), _core.lowpass_zero_phase(c, 10.0, 500.0))
    for got, want in zip(_core.hampel(x, 5, 3.0), _core.hampel(c, 5, 3.0)):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(_core.white_noise_std(x), _core.white_noise_std(c))


def test_filters_reject_bad_input():
    with pytest.raises(ValueError, match="non-finite value at frame 3"):
        _core.lowpass_zero_phase(np.array([[0.0], [1.0], [2.0], [np.nan]]), 10.0, 500.0)
    with pytest.raises(ValueError, match="cutoff"):
        _core.lowpass_zero_phase(np.zeros((10, 1)), 300.0, 500.0)
    with pytest.raises(ValueError, match="order"):
        _core.lowpass_zero_phase(np.zeros((10, 1)), 10.0, 500.0, 3)


# --- the tendon loop on measured input ---------------------------------------------


def test_preset_defaults():
    assert PRESETS["track"].condition and PRESETS["track"].smooth_hz == 10.0 and PRESETS["track"].limit_margin_deg > 0 and PRESETS["track"].limit_weight < 1
    assert not PRESETS["paper"].condition  # the paper's method unless asked
    assert Params.preset_("paper", condition=True).condition
    with pytest.raises(ValueError, match="smooth_order"):
        Params.preset_("track", smooth_order=3).check()
    with pytest.raises(ValueError, match="time_tolerance"):
        Params.preset_("track", time_tolerance=1.5).check()


@pytest.fixture(scope="module")
def plan():
    return plan_dataset(2, 4.0, seed=7)[0]  # the bench's first session (bench/bench_robust.py)


@pytest.fixture(scope="module")
def clean(plan):
    d = make_session(plan, moving_wrist=True)
    return d, e2t.compute_tendons(_S(d["time"], d["joint_angles"]))


def _truth_rms(result, truth):
    v = result.valid
    ref = np.stack([np.interp(result.time[v], truth["time"], truth["joint_angles"][:, j]) for j in range(20)], axis=1)
    return np.degrees(np.sqrt(np.mean((result.joint_angles[v] - ref) ** 2, axis=0)))


def test_each_run_is_conditioned_on_its_own(clean):
    """Nothing is read across an IK gap: a run's reference and controls are the same when
    the session is cut down to that run alone."""
    d, r = clean
    assert len(r.runs) >= 2
    run = r.runs[1]
    f0, count = run["first_frame"], run["frames"]
    i0, i1 = 4 * f0, 4 * (f0 + count - 1) + 1
    alone = e2t.compute_tendons(_S(d["time"][i0:i1], d["joint_angles"][i0:i1]))
    assert alone.runs[0]["frames"] == count
    np.testing.assert_array_equal(alone.reference, r.reference[f0 : f0 + count])
    np.testing.assert_array_equal(alone.ctrl, r.ctrl[f0 : f0 + count])


def test_noise_and_spikes_do_not_reach_the_controls(plan, clean):
    d0, r0 = clean
    base = _truth_rms(r0, d0["truth"])
    d = make_session(plan, measurement=Measurement(noise_deg=0.5, spikes=20, spike_deg=10), moving_wrist=True)
    r = e2t.compute_tendons(_S(d["time"], d["joint_angles"]))
    err = _truth_rms(r, d["truth"])
    assert np.median(err) < np.median(base) + 0.2 and err.max() < 1.2, (np.median(err), err.max())
    rough0 = np.nanmean(np.abs(np.diff(r0.ctrl, axis=0)))
    rough = np.nanmean(np.abs(np.diff(r.ctrl, axis=0)))
    assert rough < 2.0 * rough0
    # without conditioning the same input is tracked far worse: the test can fail
    raw = e2t.compute_tendons(_S(d["time"], d["joint_angles"]), condition=False)
    assert np.median(_truth_rms(raw, d["truth"])) > 3 * np.median(err)
    cond = r.report["conditioning"]
    noise = np.array(list(cond["noise_deg"].values()))
    assert abs(np.median(noise) - 0.5) < 0.05 and np.all(np.abs(noise - 0.5) < 0.25), noise  # the injected 0.5 deg
    assert sum(cond["outliers"].values()) >= 20
    # the per-frame tracking error: the worst joint's departure, NaN outside runs
    te = r.tracking_error
    assert te.shape == r.valid.shape and np.all(np.isnan(te[~r.valid])) and np.all(te[r.valid] >= 0)
    dep = np.degrees(np.abs(r.joint_angles - r.reference)).max(axis=1)
    np.testing.assert_allclose(te[r.valid], dep[r.valid], rtol=1e-6)


def test_a_joint_past_its_range_disturbs_only_itself(plan):
    """The hand bends MIDDLE_PIP_FE to MyoHand's limit; the measured angle goes 25 deg
    further. Every other joint is tracked as well as when the angle stops at the limit."""
    j = JOINT_NAMES.index("MIDDLE_PIP_FE")
    at_limit = Measurement(past_range_joint="MIDDLE_PIP_FE", past_range_deg=0, past_range_seconds=1.5)
    d0 = make_session(plan, measurement=at_limit, moving_wrist=True)
    r0 = e2t.compute_tendons(_S(d0["time"], d0["joint_angles"]))
    d = make_session(plan, measurement=replace(at_limit, past_range_deg=25), moving_wrist=True)
    np.testing.assert_array_equal(d["truth"]["joint_angles"], d0["truth"]["joint_angles"])  # the same motion
    r = e2t.compute_tendons(_S(d["time"], d["joint_angles"]))
    others = np.delete(_truth_rms(r, d["truth"]) - _truth_rms(r0, d0["truth"]), j)
    assert np.all(others < 0.2), others
    # and with the held joint at full weight in the QP
    rw = e2t.compute_tendons(_S(d["time"], d["joint_angles"]), limit_weight=1.0)
    rw0 = e2t.compute_tendons(_S(d0["time"], d0["joint_angles"]), limit_weight=1.0)
    assert np.all(np.delete(_truth_rms(rw, d["truth"]) - _truth_rms(rw0, d0["truth"]), j) < 0.2)
    oor = r.report["out_of_range"]["fraction"]
    oor0 = r0.report["out_of_range"]["fraction"]
    assert oor["MIDDLE_PIP_FE"] > 0.05 + oor0["MIDDLE_PIP_FE"]
    assert all(abs(v - oor0[k]) < 0.005 for k, v in oor.items() if k != "MIDDLE_PIP_FE")  # counted for that joint only
    assert r.report["out_of_range"]["seconds"]["MIDDLE_PIP_FE"] > 0.2


def test_dropped_samples_split_the_run(plan, clean):
    d0, r0 = clean
    d = make_session(plan, measurement=Measurement(dropped_ms=20), moving_wrist=True)
    r = e2t.compute_tendons(_S(d["time"], d["joint_angles"]))
    t = r.report["time"]
    assert t["holes"] == 1 and t["missing_samples"] == 40 and abs(t["longest_hole_s"] - 0.02) < 1e-6
    hole = int(np.flatnonzero(np.diff(d["time"]) > 1e-3)[0])  # last sample before the hole
    starts = [4 * run["first_frame"] for run in r.runs]
    ends = [4 * (run["first_frame"] + run["frames"] - 1) for run in r.runs]
    assert any(e <= hole < s for e, s in zip(ends, starts[1:]))  # a run ends before it, the next starts after
    err, base = _truth_rms(r, d["truth"]), _truth_rms(r0, d0["truth"])
    assert np.all(err - base < 0.2), err - base
