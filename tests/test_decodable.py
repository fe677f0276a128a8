"""The ridge yardstick's features (bench/bench_decodable.py) against a direct loop."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "bench" / "bench_decodable.py"


@pytest.fixture(scope="module")
def bd():
    spec = importlib.util.spec_from_file_location("bench_decodable", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_emg_features_are_trailing_log_mean_squares(bd):
    rng = np.random.default_rng(0)
    emg = rng.normal(size=(4001, 3))
    f = bd.features(emg)
    assert f.shape == (len(range(0, 4001, bd.FACTOR)), 3 * len(bd.WINDOWS_MS))
    for j, i in enumerate(range(0, 4001, bd.FACTOR)):
        if j % 97:
            continue
        for k, ms in enumerate(bd.WINDOWS_MS):
            seg = emg[max(0, i + 1 - 2 * ms) : i + 1]
            np.testing.assert_allclose(f[j, 3 * k : 3 * k + 3], np.log((seg**2).mean(0) + 1e-12), rtol=1e-9)


def test_control_features_skip_frames_without_controls(bd):
    rng = np.random.default_rng(1)
    ctrl = rng.uniform(size=(700, 2))
    ctrl[100:140] = np.nan  # an invalid tendon run
    ctrl[300] = np.nan
    f = bd.control_features(ctrl)
    assert f.shape == (700, 2 * len(bd.WINDOWS_MS))
    for i in (0, 5, 99, 100, 120, 139, 140, 150, 299, 300, 301, 699):
        for k, ms in enumerate(bd.WINDOWS_MS):
            w = max(1, 2 * ms // bd.FACTOR)
            seg = ctrl[max(0, i + 1 - w) : i + 1]
            seg = seg[np.isfinite(seg).all(axis=1)]
            want = np.log(seg.mean(0) + 1e-3) if len(seg) else np.full(2, np.nan)
            np.testing.assert_allclose(f[i, 2 * k : 2 * k + 2], want, rtol=1e-9, equal_nan=True)
    assert np.isnan(f[120, :4]).all()  # 10 and 25 ms (5 and 12 frames) inside the gap: nothing to average
    assert np.isfinite(f[120, 4:]).all()  # 50 ms and longer reach back before it
