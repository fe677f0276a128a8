//! Anti-aliasing / anti-imaging lowpass design: a Kaiser-windowed sinc, split into
//! polyphase sub-filters.
//!
//! The prototype filter runs at the intermediate rate `up * fs_in`. Frequencies below are
//! in cycles per intermediate sample, so the intermediate Nyquist is 0.5 and the lower of
//! the input and output Nyquist frequencies is `nyq = 0.5 / max(up, down)`.
//!
//! - stop-band edge  `f_stop = nyq` (nothing above the lower Nyquist survives, so nothing
//!   aliases and no image leaks, to the design attenuation);
//! - pass-band edge  `f_pass = (1 - transition) * nyq`;
//! - cut-off of the sinc at the middle of the transition band, `fc = (1 - transition/2) * nyq`;
//! - Kaiser window `beta` and length from Kaiser's empirical formulas (Kaiser 1974, as given
//!   in Oppenheim & Schafer, *Discrete-Time Signal Processing*, sec. 7.5.3), the length made
//!   odd so that the filter is symmetric about an integer centre `delay = (len - 1) / 2`.
//!
//! Kaiser's formulas are approximations that can miss the target by about a dB, so the
//! window is designed for `atten_db + DESIGN_MARGIN_DB`; the achieved stop band then meets
//! `atten_db` (checked on dense frequency grids in the tests).
//!
//! The ripple of a Kaiser design is about the same in both bands, so an 80 dB design has
//! pass-band ripple of about 1e-4 (relative), well inside the 1e-3 amplitude budget.

use super::ResampleError;

/// Filter parameters. The defaults suit 2 kHz <-> 500 Hz: for the 4:1 decimation the pass
/// band is 0..200 Hz and everything above 250 Hz is attenuated by at least `atten_db`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ResampleOptions {
    /// Stop-band attenuation in dB (also sets the pass-band ripple, `10^(-atten_db/20)`).
    /// Accepted range 20..=200.
    pub atten_db: f64,
    /// Width of the transition band as a fraction of the lower Nyquist frequency, in
    /// (0, 1). The pass band is `[0, (1 - transition) * nyq]`, the stop band starts at `nyq`.
    /// The filter length grows as `1 / transition`.
    pub transition: f64,
}

impl Default for ResampleOptions {
    fn default() -> Self {
        Self {
            atten_db: 80.0,
            transition: 0.2,
        }
    }
}

impl ResampleOptions {
    pub(crate) fn validate(&self) -> Result<(), ResampleError> {
        if !(self.atten_db.is_finite() && (20.0..=200.0).contains(&self.atten_db)) {
            return Err(ResampleError::InvalidOption(format!(
                "atten_db must be between 20 and 200 dB, got {}",
                self.atten_db
            )));
        }
        if !(self.transition.is_finite() && self.transition > 0.0 && self.transition < 1.0) {
            return Err(ResampleError::InvalidOption(format!(
                "transition must be in (0, 1) (a fraction of the lower Nyquist frequency), got {}",
                self.transition
            )));
        }
        Ok(())
    }
}

/// Extra attenuation (dB) the Kaiser formulas are asked for, so that the achieved stop band
/// reaches the requested one.
pub const DESIGN_MARGIN_DB: f64 = 1.5;

/// Longest prototype filter accepted (taps), to keep absurd ratios from exhausting memory.
pub const MAX_TAPS: usize = 1 << 24;

/// Modified Bessel function of the first kind, order 0, by its power series
/// `sum_k ((x/2)^k / k!)^2` (converges fast for the arguments a Kaiser window needs).
pub(crate) fn bessel_i0(x: f64) -> f64 {
    let half = 0.5 * x;
    let mut term = 1.0;
    let mut sum = 1.0;
    let mut k = 1.0;
    loop {
        let r = half / k;
        term *= r * r;
        sum += term;
        if term < sum * 1e-17 {
            return sum;
        }
        k += 1.0;
    }
}

/// Kaiser's `beta` for a stop-band attenuation of `a` dB.
pub fn kaiser_beta(a: f64) -> f64 {
    if a > 50.0 {
        0.1102 * (a - 8.7)
    } else if a >= 21.0 {
        0.5842 * (a - 21.0).powf(0.4) + 0.07886 * (a - 21.0)
    } else {
        0.0
    }
}

/// Odd filter length from Kaiser's formula `N - 1 = (A - 7.95) / (2.285 * dw)`, `dw` the
/// transition width in radians per sample.
pub fn kaiser_len(a: f64, dw: f64) -> f64 {
    ((a - 7.95) / (2.285 * dw)).ceil() + 1.0
}

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let px = std::f64::consts::PI * x;
        px.sin() / px
    }
}

/// The designed filter and its polyphase decomposition.
#[derive(Clone, Debug)]
pub struct PolyphaseFilter {
    /// Reduced interpolation factor.
    pub up: usize,
    /// Reduced decimation factor.
    pub down: usize,
    /// Prototype taps at the intermediate rate (odd length, symmetric, sum `up`), after the
    /// per-phase moment correction (see [`PolyphaseFilter::new`]).
    pub taps: Vec<f64>,
    /// Centre (group delay) of the prototype, in intermediate samples: `(taps.len()-1)/2`.
    pub delay: usize,
    /// Taps per phase (`ceil(taps.len() / up)`); shorter phases are zero-padded.
    pub q: usize,
    /// `up * q` coefficients: phase `r` holds, in increasing input-time order, the weights of
    /// input samples `m_max - q + 1 ..= m_max`, where `m_max = (k*down + delay) / up` and
    /// `r = (k*down + delay) % up` for output `k`.
    pub phases: Vec<f64>,
}

impl PolyphaseFilter {
    /// Design the filter for the reduced ratio `up/down` (`up`, `down` coprime, not both 1).
    ///
    /// After the windowed-sinc design each polyphase sub-filter is given the smallest
    /// window-weighted correction that makes its gain exactly 1 and its first moment
    /// exactly the output instant: every phase then reproduces constants and straight lines
    /// exactly (the plain windowed sinc misses both by the stop-band ripple, ~1e-4 for 80 dB).
    /// The correction is of the order of that ripple, so the response barely moves.
    pub fn new(up: usize, down: usize, opts: &ResampleOptions) -> Result<Self, ResampleError> {
        opts.validate()?;
        let m = up.max(down) as f64;
        let nyq = 0.5 / m;
        let fc = nyq * (1.0 - 0.5 * opts.transition);
        let dw = 2.0 * std::f64::consts::PI * nyq * opts.transition;
        let a = opts.atten_db + DESIGN_MARGIN_DB;
        let len_f = kaiser_len(a, dw);
        if !(len_f.is_finite() && len_f <= MAX_TAPS as f64) {
            return Err(ResampleError::InvalidOption(format!(
                "filter for ratio {up}/{down} would need {len_f} taps (max {MAX_TAPS}); \
                 use a wider transition or a simpler ratio"
            )));
        }
        let mut len = len_f as usize;
        if len % 2 == 0 {
            len += 1;
        }
        let delay = (len - 1) / 2;
        let beta = kaiser_beta(a);
        let i0b = bessel_i0(beta);
        let window: Vec<f64> = (0..len)
            .map(|i| {
                let r = (i as f64 - delay as f64) / delay.max(1) as f64;
                bessel_i0(beta * (1.0 - r * r).max(0.0).sqrt()) / i0b
            })
            .collect();
        let mut taps: Vec<f64> = (0..len)
            .map(|i| {
                let t = i as f64 - delay as f64;
                up as f64 * 2.0 * fc * sinc(2.0 * fc * t) * window[i]
            })
            .collect();

        // Per-phase moment correction: delta_j = w_j (l0 + l1 t_j) with t_j the tap's offset
        // from the output instant (input samples), chosen so that sum c = 1, sum c t = 0.
        for r in 0..up.min(len) {
            let idx: Vec<usize> = (r..len).step_by(up).collect();
            let t = |j: usize| (delay as f64 - j as f64) / up as f64;
            let (mut s0, mut s1) = (0.0, 0.0);
            let (mut w0, mut w1, mut w2) = (0.0, 0.0, 0.0);
            for &j in &idx {
                let (c, w, tj) = (taps[j], window[j], t(j));
                s0 += c;
                s1 += c * tj;
                w0 += w;
                w1 += w * tj;
                w2 += w * tj * tj;
            }
            let (b0, b1) = (1.0 - s0, -s1);
            let det = w0 * w2 - w1 * w1;
            let (l0, l1) = if idx.len() >= 2 && det.abs() > 1e-300 {
                ((b0 * w2 - b1 * w1) / det, (w0 * b1 - w1 * b0) / det)
            } else {
                (b0 / w0, 0.0)
            };
            for &j in &idx {
                taps[j] += window[j] * (l0 + l1 * t(j));
            }
        }

        let q = len.div_ceil(up);
        let mut phases = vec![0.0; up * q];
        for r in 0..up {
            // weight of input m_max - p (p = 0..q-1) is taps[r + p*up]; store by increasing m.
            for p in 0..q {
                let j = r + p * up;
                if j < len {
                    phases[r * q + (q - 1 - p)] = taps[j];
                }
            }
        }
        Ok(Self {
            up,
            down,
            taps,
            delay,
            q,
            phases,
        })
    }
}
