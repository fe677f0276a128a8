//! Conditioning of a measured reference trajectory, one valid run at a time.
//!
//! emg2pose's joint angles come from motion capture and inverse kinematics: white noise,
//! capture-rate noise and outliers (single samples or a few) ride on the motion. The tendon
//! loop differentiates its reference twice (feed-forward acceleration), so it needs the
//! motion without them. Three pieces, each on a `(frames, channels)` row-major block
//! holding exactly one run (never across an IK gap or a time hole):
//!
//! - [`hampel`]: outlier rejection. A sample further than `threshold` robust standard
//!   deviations (1.4826 x the median absolute deviation) from the median of the
//!   `2 half + 1` samples around it, and further than `floor`, is replaced by that median.
//!   Windows are truncated at the run's ends, never filled from outside it.
//! - [`Butterworth`] + [`filtfilt`]: a zero-phase low-pass: a digital Butterworth filter
//!   (biquad sections of the bilinear transform with pre-warping, the cookbook form) run
//!   forwards then backwards, so the magnitude response is `1 / (1 + (f/fc)^(2N))` and the
//!   phase zero. The run is extended at each end by an odd reflection about its end
//!   sample (value and slope continue) and each pass starts in the filter's steady state
//!   for that end value, so the run's edges carry no start-up transient.
//! - [`white_noise_std`]: the standard deviation of white noise on a channel estimated
//!   from its second differences (1.4826 x MAD / sqrt(6)), robust to smooth motion.

use crate::error::{bad_shape, invalid, Error};

fn check_block(x: &[f64], frames: usize, channels: usize) -> Result<(), Error> {
    if channels == 0 {
        return bad_shape("the block needs at least one channel");
    }
    if frames.checked_mul(channels) != Some(x.len()) {
        return bad_shape(format!(
            "the block has {} values, not frames x channels = {frames} x {channels}",
            x.len()
        ));
    }
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return invalid(format!(
            "non-finite value at frame {}, channel {}",
            i / channels,
            i % channels
        ));
    }
    Ok(())
}

/// Median of `v` (reorders it). `v` must not be empty.
fn median(v: &mut [f64]) -> f64 {
    let n = v.len();
    let mid = n / 2;
    let (lower, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    let hi = *m;
    if n % 2 == 1 {
        hi
    } else {
        let lo = lower.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lo + hi)
    }
}

/// Robust scale of the normal distribution from the median absolute deviation.
pub const MAD_TO_STD: f64 = 1.482_602_218_505_602;

/// The k-th smallest (0-based) of `|s[i] - m|` over a sorted slice `s` whose median is
/// `m` (at index `mid`): the deviations left and right of the median are each sorted, so
/// a merge of the two finds it in O(k).
fn kth_deviation(s: &[f64], mid: usize, m: f64, k: usize) -> f64 {
    // left candidates: s[mid - 1 - a] (a = 0..), right: s[mid + b] (b = 0..), both increasing
    let (mut a, mut b) = (0usize, 0usize);
    let mut last = 0.0;
    for _ in 0..=k {
        let l = if a < mid {
            Some(m - s[mid - 1 - a])
        } else {
            None
        };
        let r = if mid + b < s.len() {
            Some(s[mid + b] - m)
        } else {
            None
        };
        match (l, r) {
            (Some(x), Some(y)) if x <= y => {
                last = x.abs();
                a += 1;
            }
            (_, Some(y)) => {
                last = y.abs();
                b += 1;
            }
            (Some(x), None) => {
                last = x.abs();
                a += 1;
            }
            (None, None) => break,
        }
    }
    last
}

/// Median of a sorted, non-empty slice (as `np.median`: the mean of the two middle
/// values for an even count).
fn sorted_median(s: &[f64]) -> f64 {
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// Median absolute deviation of a sorted, non-empty slice whose median is `med`.
fn sorted_mad(s: &[f64], med: f64) -> f64 {
    let n = s.len();
    // split point: the first index whose value is >= med
    let mid = s.partition_point(|v| *v < med);
    if n % 2 == 1 {
        kth_deviation(s, mid, med, n / 2)
    } else {
        0.5 * (kth_deviation(s, mid, med, n / 2 - 1) + kth_deviation(s, mid, med, n / 2))
    }
}

/// Hampel outlier rejection in place on a `(frames, channels)` row-major block (one run).
/// Returns the number of samples replaced per channel. The window slides over a sorted
/// copy (one removal and one insertion per sample), so a sample costs O(window).
pub fn hampel(
    x: &mut [f64],
    frames: usize,
    channels: usize,
    half: usize,
    threshold: f64,
    floor: f64,
) -> Result<Vec<usize>, Error> {
    check_block(x, frames, channels)?;
    if half == 0 {
        return invalid("hampel: the half window must be at least 1 sample");
    }
    if !(threshold > 0.0 && threshold.is_finite() && floor >= 0.0 && floor.is_finite()) {
        return invalid("hampel: threshold must be > 0 and floor >= 0, both finite");
    }
    let mut replaced = vec![0usize; channels];
    let mut col = vec![0.0; frames];
    let mut out = vec![0.0; frames];
    let mut win: Vec<f64> = Vec::with_capacity(2 * half + 2);
    for c in 0..channels {
        for (i, v) in col.iter_mut().enumerate() {
            *v = x[i * channels + c];
        }
        win.clear();
        for &v in &col[..(half + 1).min(frames)] {
            let at = win.partition_point(|w| w.total_cmp(&v).is_lt());
            win.insert(at, v);
        }
        for i in 0..frames {
            // the window of sample i is [i - half, i + half] within the run
            if i > 0 {
                if i + half < frames {
                    let v = col[i + half];
                    let at = win.partition_point(|w| w.total_cmp(&v).is_lt());
                    win.insert(at, v);
                }
                if i > half {
                    let v = col[i - half - 1];
                    let at = win.partition_point(|w| w.total_cmp(&v).is_lt());
                    win.remove(at);
                }
            }
            let med = sorted_median(&win);
            let dev = (col[i] - med).abs();
            out[i] = col[i];
            if dev > floor {
                let mad = sorted_mad(&win, med);
                if dev > threshold * MAD_TO_STD * mad {
                    out[i] = med;
                    replaced[c] += 1;
                }
            }
        }
        for (i, v) in out.iter().enumerate() {
            x[i * channels + c] = *v;
        }
    }
    Ok(replaced)
}

/// One second-order section, `b0 + b1 z^-1 + b2 z^-2` over `1 + a1 z^-1 + a2 z^-2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Biquad {
    pub b: [f64; 3],
    pub a: [f64; 2],
}

/// A digital Butterworth low-pass as a cascade of biquads (even order).
#[derive(Debug, Clone, PartialEq)]
pub struct Butterworth {
    pub sections: Vec<Biquad>,
    pub cutoff_hz: f64,
    pub rate_hz: f64,
    pub order: usize,
}

impl Butterworth {
    /// Low-pass of even `order` with its -3 dB point at `cutoff_hz` (one pass; run
    /// forwards and backwards the -3 dB point becomes -6 dB) for samples at `rate_hz`.
    pub fn lowpass(order: usize, cutoff_hz: f64, rate_hz: f64) -> Result<Self, Error> {
        if order == 0 || order % 2 == 1 || order > 16 {
            return invalid(format!(
                "butterworth: order must be even and in 2..=16, got {order}"
            ));
        }
        if !(rate_hz > 0.0 && rate_hz.is_finite()) {
            return invalid(format!("butterworth: rate must be > 0, got {rate_hz}"));
        }
        if !(cutoff_hz > 0.0 && cutoff_hz < 0.5 * rate_hz) {
            return invalid(format!(
                "butterworth: cutoff must be in (0, {}) Hz (below Nyquist), got {cutoff_hz}",
                0.5 * rate_hz
            ));
        }
        let w0 = 2.0 * std::f64::consts::PI * cutoff_hz / rate_hz;
        let (sw, cw) = w0.sin_cos();
        let sections = (0..order / 2)
            .map(|k| {
                // the Butterworth poles' quality factors
                let q = 1.0
                    / (2.0
                        * ((2 * k + 1) as f64 * std::f64::consts::PI / (2 * order) as f64).sin());
                let alpha = sw / (2.0 * q);
                let a0 = 1.0 + alpha;
                let b0 = (1.0 - cw) / 2.0 / a0;
                Biquad {
                    b: [b0, 2.0 * b0, b0],
                    a: [-2.0 * cw / a0, (1.0 - alpha) / a0],
                }
            })
            .collect();
        Ok(Butterworth {
            sections,
            cutoff_hz,
            rate_hz,
            order,
        })
    }

    /// Samples of reflection at each end that let the filter settle (its impulse
    /// response decays within a few periods of the cutoff).
    pub fn settle_samples(&self) -> usize {
        (3.0 * self.rate_hz / self.cutoff_hz).ceil() as usize
    }

    /// The magnitude of the zero-phase (forwards-backwards) response at `f` Hz.
    pub fn zero_phase_gain(&self, f: f64) -> f64 {
        let w = 2.0 * std::f64::consts::PI * f / self.rate_hz;
        let mut g = 1.0;
        for s in &self.sections {
            // |H(e^jw)|^2 of the section
            let (z1, z2) = ((-w).cos(), (-2.0 * w).cos());
            let (s1, s2) = ((-w).sin(), (-2.0 * w).sin());
            let nr = s.b[0] + s.b[1] * z1 + s.b[2] * z2;
            let ni = s.b[1] * s1 + s.b[2] * s2;
            let dr = 1.0 + s.a[0] * z1 + s.a[1] * z2;
            let di = s.a[0] * s1 + s.a[1] * s2;
            g *= (nr * nr + ni * ni) / (dr * dr + di * di);
        }
        g
    }

    /// One pass over `x` in place (direct form II transposed), each section starting
    /// in its steady state for the constant input `x[0]`.
    fn pass(&self, x: &mut [f64]) {
        let Some(&x0) = x.first() else { return };
        for s in &self.sections {
            let [b0, b1, b2] = s.b;
            let [a1, a2] = s.a;
            // steady state for a constant input u (unit DC gain): z2 = (b2 - a2) u,
            // z1 = (b1 + b2 - a1 - a2) u
            let u = x0;
            let mut z2 = (b2 - a2) * u;
            let mut z1 = (b1 - a1) * u + z2;
            for v in x.iter_mut() {
                let xi = *v;
                let y = b0 * xi + z1;
                z1 = b1 * xi - a1 * y + z2;
                z2 = b2 * xi - a2 * y;
                *v = y;
            }
        }
    }
}

/// Zero-phase low-pass in place on a `(frames, channels)` row-major block (one run).
/// Runs of fewer than 3 frames are left as they are.
pub fn filtfilt(
    filter: &Butterworth,
    x: &mut [f64],
    frames: usize,
    channels: usize,
) -> Result<(), Error> {
    check_block(x, frames, channels)?;
    if frames < 3 {
        return Ok(());
    }
    let pad = filter.settle_samples().min(frames - 1);
    let mut ext = vec![0.0; frames + 2 * pad];
    for c in 0..channels {
        let first = x[c];
        let last = x[(frames - 1) * channels + c];
        for k in 0..pad {
            // odd reflection about the end samples: value and slope continue
            ext[pad - 1 - k] = 2.0 * first - x[(k + 1) * channels + c];
            ext[pad + frames + k] = 2.0 * last - x[(frames - 2 - k) * channels + c];
        }
        for i in 0..frames {
            ext[pad + i] = x[i * channels + c];
        }
        filter.pass(&mut ext);
        ext.reverse();
        filter.pass(&mut ext);
        ext.reverse();
        for i in 0..frames {
            x[i * channels + c] = ext[pad + i];
        }
    }
    Ok(())
}

/// Per channel, the standard deviation of white noise on a `(frames, channels)` block,
/// estimated from the second differences (which remove smooth motion):
/// `1.4826 MAD(d2) / sqrt(6)`. NaN for channels of fewer than 3 frames.
pub fn white_noise_std(x: &[f64], frames: usize, channels: usize) -> Result<Vec<f64>, Error> {
    check_block(x, frames, channels)?;
    if frames < 3 {
        return Ok(vec![f64::NAN; channels]);
    }
    let mut d2 = vec![0.0; frames - 2];
    let mut out = Vec::with_capacity(channels);
    for c in 0..channels {
        for i in 1..frames - 1 {
            d2[i - 1] =
                x[(i + 1) * channels + c] - 2.0 * x[i * channels + c] + x[(i - 1) * channels + c];
        }
        let med = median(&mut d2);
        for v in d2.iter_mut() {
            *v = (*v - med).abs();
        }
        out.push(MAD_TO_STD * median(&mut d2) / 6f64.sqrt());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64) / ((1u64 << 53) as f64)
    }

    fn gauss(seed: &mut u64) -> f64 {
        let (u, v) = (lcg(seed).max(1e-300), lcg(seed));
        (-2.0 * u.ln()).sqrt() * (2.0 * PI * v).cos()
    }

    #[test]
    fn butterworth_response_is_the_formula() {
        for order in [2, 4, 6] {
            let f = Butterworth::lowpass(order, 15.0, 500.0).unwrap();
            // DC gain 1 per section
            for s in &f.sections {
                let dc = (s.b[0] + s.b[1] + s.b[2]) / (1.0 + s.a[0] + s.a[1]);
                assert!((dc - 1.0).abs() < 1e-12);
            }
            // bilinear transform: the analog response at the pre-warped frequency
            for fq in [1.0, 5.0, 15.0, 30.0, 100.0] {
                let wa = (PI * fq / 500.0).tan() / (PI * 15.0 / 500.0).tan();
                let want = 1.0 / (1.0 + wa.powi(2 * order as i32));
                let got = f.zero_phase_gain(fq);
                assert!(
                    (got - want).abs() < 1e-9,
                    "order {order} f {fq}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn sine_below_cutoff_passes_and_edges_are_clean() {
        let f = Butterworth::lowpass(4, 15.0, 500.0).unwrap();
        let n = 2000;
        // two channels, one with an offset and a ramp (odd reflection keeps the slope)
        let mut x = vec![0.0; n * 2];
        for i in 0..n {
            let t = i as f64 / 500.0;
            x[2 * i] = (2.0 * PI * 2.5 * t + 0.3).sin();
            x[2 * i + 1] = 0.7 + 0.5 * t + 0.2 * (2.0 * PI * 2.0 * t).sin();
        }
        let orig = x.clone();
        filtfilt(&f, &mut x, n, 2).unwrap();
        let g = f.zero_phase_gain(2.5);
        for i in 0..n {
            // interior: the sine scaled by the zero-phase gain, no phase shift
            if (200..n - 200).contains(&i) {
                assert!((x[2 * i] - g * orig[2 * i]).abs() < 1e-6, "frame {i}");
            }
            // at the edges: the odd reflection continues value and slope, not curvature
            // (a 2.5 Hz sine of 1 rad is fast finger motion): within 0.15 deg
            assert!(
                (x[2 * i] - orig[2 * i]).abs() < 2.5e-3,
                "frame {i}: {} vs {}",
                x[2 * i],
                orig[2 * i]
            );
            assert!(
                (x[2 * i + 1] - orig[2 * i + 1]).abs() < 2e-3,
                "ramp frame {i}"
            );
        }
    }

    #[test]
    fn noise_above_cutoff_is_removed() {
        let f = Butterworth::lowpass(4, 15.0, 500.0).unwrap();
        let mut s = 7u64;
        let n = 20_000;
        let mut x: Vec<f64> = (0..n).map(|_| gauss(&mut s)).collect();
        filtfilt(&f, &mut x, n, 1).unwrap();
        let var = x.iter().map(|v| v * v).sum::<f64>() / n as f64;
        // white noise of unit variance keeps about 2 * ENBW / rate of it (~0.06)
        assert!(var < 0.08 && var > 0.04, "{var}");
    }

    #[test]
    fn hampel_removes_spikes_and_keeps_motion() {
        let n = 4000;
        let mut s = 3u64;
        let clean: Vec<f64> = (0..n)
            .map(|i| (2.0 * PI * 2.0 * i as f64 / 2000.0).sin())
            .collect();
        let mut x: Vec<f64> = clean.iter().map(|v| v + 0.002 * gauss(&mut s)).collect();
        let spikes = [100usize, 101, 1500, 2999, 3998];
        for &i in &spikes {
            x[i] += 0.3;
        }
        let noisy = x.clone();
        let r = hampel(&mut x, n, 1, 10, 4.0, 0.0).unwrap();
        assert!(r[0] >= spikes.len());
        for &i in &spikes {
            // replaced by the local median: within the window's slope bias (the window is
            // truncated at the run's end, so the last samples' median lags the motion)
            let tol = if i + 10 >= n { 0.04 } else { 0.02 };
            assert!(
                (x[i] - clean[i]).abs() < tol,
                "spike at {i} left: {}",
                x[i] - clean[i]
            );
        }
        // elsewhere, samples are kept or moved by at most a little
        let moved = (0..n).filter(|&i| x[i] != noisy[i]).count();
        assert!(moved < spikes.len() + 40, "{moved} samples changed");
        let worst = (0..n - 10)
            .map(|i| (x[i] - clean[i]).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.02);
    }

    /// The sliding sorted window gives what sorting every window from scratch gives,
    /// ties and truncated (even) windows included.
    #[test]
    fn hampel_equals_the_naive_definition() {
        fn naive(x: &[f64], half: usize, k: f64, floor: f64) -> Vec<f64> {
            let n = x.len();
            (0..n)
                .map(|i| {
                    let mut w: Vec<f64> = x[i.saturating_sub(half)..(i + half + 1).min(n)].to_vec();
                    let med = median(&mut w);
                    let mut d: Vec<f64> = w.iter().map(|v| (v - med).abs()).collect();
                    let mad = median(&mut d);
                    let dev = (x[i] - med).abs();
                    if dev > floor && dev > k * MAD_TO_STD * mad {
                        med
                    } else {
                        x[i]
                    }
                })
                .collect()
        }
        let mut s = 5u64;
        for (n, half) in [(1, 3), (2, 1), (7, 3), (50, 4), (300, 10)] {
            // rounded values make ties
            let x: Vec<f64> = (0..n)
                .map(|_| (gauss(&mut s) * 4.0).round() / 4.0)
                .collect();
            let mut y = x.clone();
            hampel(&mut y, n, 1, half, 2.0, 0.1).unwrap();
            assert_eq!(y, naive(&x, half, 2.0, 0.1), "n {n} half {half}");
        }
    }

    #[test]
    fn hampel_looks_only_inside_the_block() {
        // a block is one run: its first sample is judged by samples after it only
        let mut x = vec![0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        let r = hampel(&mut x, 7, 1, 3, 3.0, 0.1).unwrap();
        assert_eq!(r, vec![1]);
        assert_eq!(x[0], 1.0);
    }

    #[test]
    fn white_noise_estimate() {
        let n = 20_000;
        let mut s = 11u64;
        let x: Vec<f64> = (0..n)
            .map(|i| 0.5 * (i as f64 / 2000.0).sin() + 0.01 * gauss(&mut s))
            .collect();
        let sd = white_noise_std(&x, n, 1).unwrap()[0];
        assert!((sd - 0.01).abs() < 0.0005, "{sd}");
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(Butterworth::lowpass(3, 15.0, 500.0).is_err());
        assert!(Butterworth::lowpass(4, 300.0, 500.0).is_err());
        let mut x = vec![0.0, f64::NAN, 0.0];
        assert!(hampel(&mut x, 3, 1, 1, 3.0, 0.0).is_err());
        let mut y = vec![0.0; 5];
        assert!(filtfilt(&Butterworth::lowpass(2, 10.0, 500.0).unwrap(), &mut y, 2, 2).is_err());
    }
}
