"""Between the data's 2 kHz and the model's 500 Hz, via the Rust polyphase resampler.

Convention: a run of source samples ``i0, i0+1, ...`` (2 kHz) becomes model frames at the
times of samples ``i0, i0+4, i0+8, ...``; the anti-aliasing filter is linear-phase with its
delay compensated, so nothing shifts in time.
"""

from __future__ import annotations

import numpy as np

import e2t._core as _core


def ratio(source_rate: float, model_rate: float) -> int:
    """Source samples per model frame; e2t needs an integer ratio (2000/500 = 4)."""
    r = source_rate / model_rate
    k = int(round(r))
    if k < 1 or abs(r - k) > 1e-9 * r:
        raise ValueError(f"source rate {source_rate:g} Hz is not an integer multiple of the model rate {model_rate:g} Hz")
    return k


def to_model_rate(x: np.ndarray, factor: int) -> np.ndarray:
    """(T, C) samples -> (ceil(T/factor), C), anti-aliased; frame k is at sample k*factor."""
    return np.asarray(_core.resample(np.ascontiguousarray(x, dtype=np.float64), 1, factor))


def to_times(y: np.ndarray, t0: float, rate: float, times: np.ndarray) -> np.ndarray:
    """(n, C) samples at ``t0 + k/rate`` -> values at the sorted `times` (band-limited
    interpolation; exact on the grid)."""
    y = np.ascontiguousarray(y, dtype=np.float64)
    return np.asarray(_core.interp_to_times(y, float(t0), float(rate), np.ascontiguousarray(times, dtype=np.float64)))
