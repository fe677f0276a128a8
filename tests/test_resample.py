"""e2t._core.resample / Resampler / interp_to_times through the Python bindings.

Oracles:
- scipy.signal.resample_poly given *our* filter (``window=taps/up``) and the same edge
  rule (``padtype="antireflect"``: 2*x[0] - x[j]) is an independent polyphase
  implementation of the same operator: it must agree to rounding everywhere.
- scipy.signal.resample_poly with its *own* default filter (Kaiser beta=5, cut-off at the
  Nyquist frequency, zero padding) is a different design: we compare both against the
  true band-limited signal in the interior. Ours must be within 3e-4 (pass-band ripple of
  the 80 dB design, ~1e-4 relative, on a signal of peak ~3); scipy's default is within
  5e-3 on the same signal (its filter rolls off towards Nyquist: ~1e-3 relative at 0.78 of
  Nyquist), so the two differ by at most the sum.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import scipy.signal as ss  # type: ignore[import-untyped]

from e2t import _core

RATIOS = [(1, 4), (4, 1), (3, 2), (2, 3), (160, 147), (147, 160)]


def out_len(n: int, up: int, down: int) -> int:
    return -(-n * up // down)


def out_times(n: int, up: int, down: int) -> np.ndarray:
    return np.arange(out_len(n, up, down)) * down / up


def band_limited(n: int, up: int, down: int, seed: int = 1, channels: int | None = None):
    """Sum of sinusoids up to 0.78 of the lower Nyquist (inside the 0.8 pass band)."""
    nyq = 0.5 * min(1.0, up / down)
    rng = np.random.default_rng(seed)
    fr = np.array([0.02, 0.1, 0.25, 0.4, 0.55, 0.7, 0.78]) * nyq
    c = 1 if channels is None else channels
    ph = rng.uniform(0, 2 * np.pi, (len(fr), c))
    am = rng.uniform(0.2, 1.0, (len(fr), c))

    def sig(t: np.ndarray) -> np.ndarray:
        v = np.einsum("fc,tfc->tc", am, np.sin(2 * np.pi * fr[None, :, None] * t[:, None, None] + ph))
        return v[:, 0] if channels is None else v

    return sig


# ----------------------------------------------------------------- shapes, dtypes


@pytest.mark.parametrize("up,down", RATIOS)
@pytest.mark.parametrize("n", [1, 2, 7, 100, 1001])
def test_output_shape(up: int, down: int, n: int) -> None:
    x = np.random.default_rng(0).standard_normal((n, 3))
    y = _core.resample(x, up, down)
    assert y.shape == (out_len(n, up, down), 3)
    assert y.dtype == np.float64
    y1 = _core.resample(x[:, 0].copy(), up, down)
    assert y1.shape == (out_len(n, up, down),)
    np.testing.assert_array_equal(y1, y[:, 0])


def test_empty_input() -> None:
    assert _core.resample(np.zeros((0, 2)), 1, 4).shape == (0, 2)
    assert _core.resample(np.zeros(0), 4, 1).shape == (0,)


def test_float32_and_non_contiguous_inputs() -> None:
    rng = np.random.default_rng(2)
    x = rng.standard_normal((999, 4)).astype(np.float32)
    ref = _core.resample(x.astype(np.float64), 1, 4)
    np.testing.assert_array_equal(_core.resample(x, 1, 4), ref)
    np.testing.assert_array_equal(_core.resample(np.asfortranarray(x), 1, 4), ref)
    big = rng.standard_normal((999, 8))
    np.testing.assert_array_equal(
        _core.resample(big[:, ::2], 3, 2), _core.resample(np.ascontiguousarray(big[:, ::2]), 3, 2)
    )
    np.testing.assert_array_equal(
        _core.resample(big[::-1, 1], 3, 2), _core.resample(big[::-1, 1].copy(), 3, 2)
    )


def test_unreduced_ratio_and_identity() -> None:
    x = np.random.default_rng(3).standard_normal((500, 2))
    np.testing.assert_array_equal(_core.resample(x, 500, 2000), _core.resample(x, 1, 4))
    np.testing.assert_array_equal(_core.resample(x, 3, 3), x)


# ----------------------------------------------------------------- scipy oracles


@pytest.mark.parametrize("up,down", RATIOS)
def test_matches_scipy_resample_poly_with_the_same_filter(up: int, down: int) -> None:
    rng = np.random.default_rng(4)
    x = rng.standard_normal((3000, 3)).cumsum(axis=0)
    taps = _core.Resampler(1, up, down).taps
    ours = _core.resample(x, up, down)
    ref = ss.resample_poly(x, up, down, axis=0, window=taps / up, padtype="antireflect")
    assert ours.shape == ref.shape
    scale = np.abs(x).max()
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-13 * scale)


@pytest.mark.parametrize("up,down", [(1, 4), (4, 1), (3, 2), (160, 147)])
def test_band_limited_signal_against_truth_and_scipy_default(up: int, down: int) -> None:
    n = 20000
    sig = band_limited(n, up, down, channels=2)
    x = sig(np.arange(n, dtype=np.float64))
    t_out = out_times(n, up, down)
    truth = sig(t_out)
    ours = _core.resample(x, up, down)
    theirs = ss.resample_poly(x, up, down, axis=0)
    inner = (t_out > 300) & (t_out < n - 300)
    err_ours = np.abs(ours - truth)[inner].max()
    err_scipy = np.abs(theirs - truth)[inner].max()
    assert err_ours < 3e-4, err_ours
    assert err_scipy < 5e-3, err_scipy
    assert np.abs(ours - theirs)[inner].max() < 3e-4 + 5e-3


# ----------------------------------------------------------------- known signals


@pytest.mark.parametrize("up,down", RATIOS)
def test_constant_and_ramp_are_kept_to_the_ends(up: int, down: int) -> None:
    for n in [1, 3, 50, 2000]:
        y = _core.resample(np.full((n, 2), -4.25), up, down)
        np.testing.assert_allclose(y, -4.25, rtol=0, atol=1e-12)
    n = 700
    x = 1.5 + 0.013 * np.arange(n)
    y = _core.resample(x, up, down)
    np.testing.assert_allclose(y, 1.5 + 0.013 * out_times(n, up, down), rtol=0, atol=1e-11)


def test_step_is_not_shifted() -> None:
    # a 0/1 step between samples m0-1 and m0 crosses 50 % at m0 - 1/2 = output 4*m0 - 2
    m0 = 300
    x = (np.arange(600) >= m0).astype(np.float64)
    y = _core.resample(x, 4, 1)
    assert abs(y[4 * m0 - 2] - 0.5) < 1e-12
    k = np.arange(1, 200)
    np.testing.assert_allclose(y[4 * m0 - 2 + k] + y[4 * m0 - 2 - k], 1.0, atol=1e-12)


def test_stopband_tone_is_rejected() -> None:
    n = 8000
    x = np.sin(2 * np.pi * 0.2 * np.arange(n))  # output Nyquist of 1/4 is 0.125
    y = _core.resample(x, 1, 4)
    assert np.abs(y[100:-100]).max() < 10 ** (-77 / 20)
    # a stricter design rejects more
    y = _core.resample(x, 1, 4, atten_db=120.0)
    assert np.abs(y[150:-150]).max() < 10 ** (-117 / 20)


def test_round_trip_down_then_up() -> None:
    n = 20000
    sig = band_limited(n, 1, 4, seed=7, channels=3)
    x = sig(np.arange(n, dtype=np.float64))
    z = _core.resample(_core.resample(x, 1, 4), 4, 1)
    assert z.shape[0] >= n
    np.testing.assert_allclose(z[500 : n - 500], x[500 : n - 500], rtol=0, atol=1e-3)


# ----------------------------------------------------------------- streaming


@pytest.mark.parametrize("up,down", RATIOS)
@pytest.mark.parametrize("channels", [1, 16])
def test_streaming_equals_one_shot(up: int, down: int, channels: int) -> None:
    rng = np.random.default_rng(up * 1000 + down + channels)
    x = rng.standard_normal((4001, channels))
    want = _core.resample(x, up, down)
    for max_block in [1, 13, 700, 5000]:
        r = _core.Resampler(channels, up, down)
        parts, pos = [], 0
        while pos < len(x):
            b = int(rng.integers(0, max_block + 1))
            y = r.process(x[pos : pos + b])
            assert y.ndim == 2 and y.shape[1] == channels
            parts.append(y)
            pos += b
        parts.append(r.finish())
        got = np.concatenate(parts)
        assert got.shape == want.shape
        np.testing.assert_array_equal(got, want)
        assert r.samples_in == 0  # finish resets


def test_resampler_accepts_1d_blocks_for_one_channel_and_float32() -> None:
    x = np.random.default_rng(5).standard_normal(1000)
    r = _core.Resampler(1, 3, 2)
    got = np.concatenate([r.process(x[:400].astype(np.float32)), r.process(x[400:].astype(np.float32)), r.finish()])
    np.testing.assert_array_equal(got[:, 0], _core.resample(x.astype(np.float32), 3, 2))


def test_resampler_properties() -> None:
    r = _core.Resampler(4, 2000, 500, atten_db=90.0, transition=0.25)
    assert (r.channels, r.up, r.down) == (4, 4, 1)
    taps = r.taps
    assert len(taps) % 2 == 1
    np.testing.assert_allclose(taps, taps[::-1], atol=1e-15)
    assert abs(taps.sum() - 4.0) < 1e-12
    r.process(np.zeros((10, 4)))
    assert r.samples_in == 10
    r.reset()
    assert r.samples_in == 0 and r.samples_out == 0
    assert "up=4" in repr(r)


def test_gil_is_released_threads_agree() -> None:
    x = np.random.default_rng(6).standard_normal((200_000, 4))
    want = _core.resample(x, 1, 4)
    results: list[np.ndarray] = []

    def work() -> None:
        results.append(_core.resample(x, 1, 4))

    ts = [threading.Thread(target=work) for _ in range(3)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert len(results) == 3
    for r in results:
        np.testing.assert_array_equal(r, want)


# ----------------------------------------------------------------- interp_to_times


def test_interp_on_grid_equals_resample() -> None:
    rate, t0 = 500.0, 3.125
    x = np.random.default_rng(8).standard_normal((1000, 3)).cumsum(axis=0)
    y = _core.resample(x, 4, 1)
    times = t0 + np.arange(len(y)) / 2000.0
    z = _core.interp_to_times(x, t0, rate, times)  # ratio 4/1 estimated from the times
    np.testing.assert_allclose(z, y, rtol=0, atol=1e-12 * np.abs(y).max())
    z = _core.interp_to_times(x, t0, rate, times, up=4)
    np.testing.assert_allclose(z, y, rtol=0, atol=1e-12 * np.abs(y).max())
    z1 = _core.interp_to_times(x[:, 1].copy(), t0, rate, times)
    assert z1.shape == (len(times),)


def test_interp_jittered_times_with_gaps() -> None:
    rate, t0, f = 500.0, -2.0, 7.0
    n = 5000
    sig = lambda t: np.sin(2 * np.pi * f * (t - t0) + 0.2)  # noqa: E731
    x = sig(t0 + np.arange(n) / rate)
    rng = np.random.default_rng(9)
    times = t0 + 0.4 + np.arange(int((n - 400) / rate * 2000)) / 2000.0
    times = times + rng.uniform(-0.1, 0.1, len(times)) / 2000.0
    times = np.delete(times, np.s_[1000:1400])  # a gap
    z = _core.interp_to_times(x, t0, rate, times)
    # linear interpolation on the 2 kHz grid: |error| <= (2 pi f / 2000)^2 / 8 ~ 1.2e-4
    assert np.abs(z - sig(times)).max() < 3e-4


def test_interp_holds_outside_and_identity_ratio() -> None:
    x = np.array([0.0, 1.0, 4.0, 9.0])
    z = _core.interp_to_times(x, 10.0, 2.0, np.array([9.0, 10.0, 10.25, 11.4, 20.0]), up=1)
    np.testing.assert_allclose(z, [0.0, 0.0, 0.5, 8.0, 9.0], atol=1e-12)


def test_interp_downsampling_target_is_anti_aliased() -> None:
    # 2 kHz source read at 500 Hz times: the estimated ratio is 1/4, so the 300 Hz tone
    # (above the 250 Hz target Nyquist) is removed instead of aliasing.
    n = 20000
    x = np.sin(2 * np.pi * 300.0 * np.arange(n) / 2000.0)
    times = np.arange(1000, 4000) / 500.0
    z = _core.interp_to_times(x, 0.0, 2000.0, times)
    assert np.abs(z).max() < 1e-3


# ----------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "call,message",
    [
        (lambda: _core.resample(np.zeros(10), 0, 4), "up and down must be positive"),
        (lambda: _core.resample(np.zeros(10), 1, -2), "up and down must be positive"),
        (lambda: _core.resample(np.zeros((2, 2, 2)), 1, 4), "x must be 1-D (T,) or 2-D (T, C), got 3-D"),
        (lambda: _core.resample(np.zeros(()), 1, 4), "x must be 1-D (T,) or 2-D (T, C), got 0-D"),
        (lambda: _core.resample(np.zeros((5, 0)), 1, 4), "x must have at least one channel"),
        (lambda: _core.resample(np.zeros(10, dtype=np.int64), 1, 4), "x must have dtype float64 or float32"),  # type: ignore[arg-type]
        (lambda: _core.resample([1.0, 2.0], 1, 4), "x must be a numpy ndarray"),  # type: ignore[arg-type]
        (lambda: _core.resample(np.zeros(10), 1, 4, atten_db=5.0), "atten_db must be between"),
        (lambda: _core.resample(np.zeros(10), 1, 4, transition=1.5), "transition must be in (0, 1)"),
        (lambda: _core.Resampler(0, 1, 4), "channels must be positive"),
        (lambda: _core.Resampler(2, 1, 0), "up and down must be positive"),
        (lambda: _core.Resampler(2, 1, 4).process(np.zeros((5, 3))), "block must have shape (n, 2)"),
        (lambda: _core.Resampler(2, 1, 4).process(np.zeros(5)), "block must have shape (n, 2)"),
        (lambda: _core.interp_to_times(np.zeros(5), 0.0, 1.0, np.array([1.0, 0.0])), "sorted"),
        (lambda: _core.interp_to_times(np.zeros(5), 0.0, 1.0, np.array([np.nan])), "finite"),
        (lambda: _core.interp_to_times(np.zeros(5), 0.0, 0.0, np.array([1.0])), "rate must be positive"),
        (lambda: _core.interp_to_times(np.zeros(5), 0.0, 1.0, np.zeros((2, 2))), "times must be 1-D"),
        (lambda: _core.interp_to_times(np.zeros(5), 0.0, 1.0, [0.0]), "times must be a 1-D numpy ndarray"),  # type: ignore[arg-type]
        (lambda: _core.interp_to_times(np.zeros(0), 0.0, 1.0, np.array([0.0])), "no samples"),
        (lambda: _core.interp_to_times(np.zeros(5), 0.0, 1.0, np.array([0.0]), up=0), "up and down must be positive"),
    ],
)
def test_invalid_input_raises_value_error(call, message: str) -> None:
    with pytest.raises(ValueError) as info:
        call()
    assert message in str(info.value), str(info.value)
