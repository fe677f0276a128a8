//! Uniform signal -> arbitrary (sorted) timestamps.
//!
//! The signal, sampled at `rate` from time `t0` (sample `m` at `t0 + m / rate`), is first
//! resampled by `up / down` with the polyphase filter onto the grid
//! `g_j = t0 + j * down / (up * rate)` (the target's nominal rate), then read at each target
//! time by linear interpolation between the two neighbouring grid samples. On the grid
//! (fractional position within `SNAP` of an integer) the grid sample is returned as is, so
//! timestamps on the nominal grid get exactly the [`resample`](super::resample) output.
//! Small jitter then costs only a tiny linear-interpolation step between band-limited
//! samples, and gaps are handled like any other time.
//!
//! Times before `t0`, or after the last grid sample (`t0 + (G-1) * down / (up * rate)`,
//! `G = ceil(n * up / down)`), take the first / last grid value (held, not extrapolated).
//!
//! The grid is produced and consumed in streaming fashion (times are sorted), so memory is
//! that of the output plus a bounded working buffer.

use super::{output_len, reduce_ratio, ResampleError, ResampleOptions, Resampler, Sample};

/// Positions within this many grid steps of a grid sample are taken as on the grid.
pub const SNAP: f64 = 1e-9;

const CHUNK: usize = 8192;

/// The integer ratio that brings `rate` to the nominal rate of `times`: with
/// `r = (1 / median positive spacing of times) / rate`, `(round(r), 1)` when `r >= 1`, else
/// `(1, round(1 / r))`. `(1, 1)` when `times` has no positive spacing.
pub fn nominal_ratio(times: &[f64], rate: f64) -> (usize, usize) {
    let mut d: Vec<f64> = times
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    if d.is_empty() || !(rate.is_finite() && rate > 0.0) {
        return (1, 1);
    }
    let mid = d.len() / 2;
    let (_, med, _) = d.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let r = 1.0 / (*med * rate);
    if r >= 1.0 {
        (r.round().max(1.0) as usize, 1)
    } else {
        (1, (1.0 / r).round().max(1.0) as usize)
    }
}

/// Values of the `channels`-channel signal `x` (frame-major, sampled at `rate` from `t0`)
/// at the sorted `times`, via the polyphase grid at `rate * up / down` and linear
/// interpolation (see the module docs). Returns `times.len() * channels` values.
#[allow(clippy::too_many_arguments)]
pub fn interp_to_times<T: Sample>(
    x: &[T],
    channels: usize,
    t0: f64,
    rate: f64,
    times: &[f64],
    up: usize,
    down: usize,
    opts: &ResampleOptions,
) -> Result<Vec<f64>, ResampleError> {
    if channels == 0 {
        return Err(ResampleError::ZeroChannels);
    }
    if x.len() % channels != 0 {
        return Err(ResampleError::BadLength {
            len: x.len(),
            channels,
        });
    }
    let (up, down) = reduce_ratio(up, down)?;
    if !(rate.is_finite() && rate > 0.0) {
        return Err(ResampleError::InvalidOption(format!(
            "rate must be positive and finite, got {rate}"
        )));
    }
    if !t0.is_finite() {
        return Err(ResampleError::InvalidOption(format!(
            "t0 must be finite, got {t0}"
        )));
    }
    if times.iter().any(|t| !t.is_finite()) {
        return Err(ResampleError::BadTimes("times must be finite".into()));
    }
    if times.windows(2).any(|w| w[1] < w[0]) {
        return Err(ResampleError::BadTimes(
            "times must be sorted in non-decreasing order".into(),
        ));
    }
    let n = x.len() / channels;
    let c = channels;
    let mut out = vec![0.0; times.len() * c];
    if times.is_empty() {
        return Ok(out);
    }
    if n == 0 {
        return Err(ResampleError::Empty);
    }
    let mut rs = Resampler::new(c, up, down, opts)?;
    let g_len = output_len(n, up, down);
    let scale = rate * up as f64 / down as f64;

    let mut grid: Vec<f64> = Vec::new();
    let mut grid_start = 0usize; // grid index of grid[0]
    let mut fed = 0usize; // input frames fed
    let mut finished = false;

    for (ti, &t) in times.iter().enumerate() {
        let p = (t - t0) * scale;
        let (j, frac) = if p <= 0.0 {
            (0, 0.0)
        } else if p >= (g_len - 1) as f64 {
            (g_len - 1, 0.0)
        } else {
            let j = p.floor();
            let fr = p - j;
            let j = j as usize;
            if fr < SNAP {
                (j, 0.0)
            } else if fr > 1.0 - SNAP {
                (j + 1, 0.0)
            } else {
                (j, fr)
            }
        };
        let need = if frac > 0.0 { j + 1 } else { j };
        while grid_start + grid.len() / c <= need {
            if fed < n {
                let end = (fed + CHUNK).min(n);
                rs.process(&x[fed * c..end * c], &mut grid)?;
                fed = end;
            } else if !finished {
                rs.finish(&mut grid)?;
                finished = true;
            } else {
                unreachable!("grid index beyond the resampled length");
            }
        }
        // drop grid frames before j once they are the larger part of the buffer
        let dead = j - grid_start;
        if dead >= CHUNK && 2 * dead * c >= grid.len() {
            grid.copy_within(dead * c.., 0);
            grid.truncate(grid.len() - dead * c);
            grid_start = j;
        }
        let a = &grid[(j - grid_start) * c..(j - grid_start + 1) * c];
        let o = &mut out[ti * c..(ti + 1) * c];
        if frac > 0.0 {
            let b = &grid[(j + 1 - grid_start) * c..(j + 2 - grid_start) * c];
            for ch in 0..c {
                o[ch] = a[ch] + frac * (b[ch] - a[ch]);
            }
        } else {
            o.copy_from_slice(a);
        }
    }
    Ok(out)
}
