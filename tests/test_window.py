"""The loaders' window index (Rust), against a direct enumeration in numpy."""

from __future__ import annotations

import numpy as np
import pytest

from e2t import _core


def _brute(lengths, masks, window, stride, pad_left, pad_right):
    out = []
    for s, (n, m) in enumerate(zip(lengths, masks)):
        starts, lens = _core.runs_of(m)
        for a, ln in zip(starts, lens):
            t = max(a, pad_left)
            while t + window <= min(a + ln, n - pad_right):
                assert m[t : t + window].all()
                out.append((s, t))
                t += stride
    return out


def test_runs_of_matches_numpy():
    rng = np.random.default_rng(0)
    m = rng.random(10_000) > 0.05
    starts, lens = _core.runs_of(m)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], m.astype(np.int8), [0]])))
    np.testing.assert_array_equal(starts, edges[::2])
    np.testing.assert_array_equal(lens, edges[1::2] - edges[::2])


@pytest.mark.parametrize("seed", range(5))
def test_windows_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(2_000, 20_000, 6)
    masks = []
    for n in lengths:
        m = np.ones(n, bool)
        for _ in range(rng.integers(0, 6)):
            a = rng.integers(0, n)
            m[a : a + rng.integers(1, 2_000)] = False
        masks.append(m)
    runs = [(s, a, ln) for s, m in enumerate(masks) for a, ln in zip(*_core.runs_of(m))]
    rs, ra, rl = (np.array(x, dtype=np.int64) for x in zip(*runs))
    window, stride, pl, pr = 2_000, 1_500, 100, 50
    s, t = _core.window_index(lengths.astype(np.int64), rs, ra, rl, window, stride, pad_left=pl, pad_right=pr)
    assert list(zip(s.tolist(), t.tolist())) == _brute(lengths, masks, window, stride, pl, pr)


def test_jitter_is_deterministic_per_seed_and_epoch():
    lengths = np.array([50_000, 30_000], dtype=np.int64)
    rs, ra, rl = np.array([0, 1], np.int64), np.array([0, 1_000], np.int64), np.array([50_000, 29_000], np.int64)
    a = _core.window_index(lengths, rs, ra, rl, 2_000, 2_000, jitter=True, seed=1, epoch=0)
    b = _core.window_index(lengths, rs, ra, rl, 2_000, 2_000, jitter=True, seed=1, epoch=0)
    c = _core.window_index(lengths, rs, ra, rl, 2_000, 2_000, jitter=True, seed=1, epoch=1)
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[1], c[1])
    plain = _core.window_index(lengths, rs, ra, rl, 2_000, 2_000)
    assert len(plain[1]) - 2 <= len(a[1]) <= len(plain[1])


def test_bad_arguments():
    z = np.zeros(0, np.int64)
    with pytest.raises(ValueError, match="window must be at least 1"):
        _core.window_index(np.array([10], np.int64), z, z, z, 0, 1)
    with pytest.raises(ValueError, match="past its"):
        _core.window_index(np.array([10], np.int64), np.array([0], np.int64), np.array([5], np.int64), np.array([10], np.int64), 2, 1)
