//! Rational polyphase resampling (`up / down`), anti-aliased, linear-phase and
//! delay-compensated, for multi-channel signals, one-shot or streamed in blocks.
//!
//! # Conventions
//!
//! - **Layout.** Signals are frame-major (time-major) `f64` slices: `x[t * channels + c]`,
//!   the layout of a C-order numpy array of shape `(T, C)`.
//! - **Ratio.** `up / down` is reduced by its gcd first (2000 -> 500 Hz is `1/4`,
//!   500 -> 2000 Hz is `4/1`, 44.1 -> 48 kHz is `160/147`). A reduced `1/1` is an exact copy.
//! - **Alignment.** Input sample `m` sits at time `m` (input-sample units); output sample
//!   `k` is the band-limited signal at time exactly `k * down / up`. The filter is symmetric
//!   about an integer centre and that centre is taken out when the windows are placed, so
//!   there is no delay at all: a signal resampled down and back up lines up with itself.
//! - **Length.** `T` input samples give [`output_len`]`(T, up, down) = ceil(T * up / down)`
//!   outputs: every output instant `k * down / up` in `[0, T)`. (The last instants may lie
//!   a little after the last input sample, inside `(T - 1, T)`; they use the end extension.)
//! - **Edges.** The signal is extended past both ends by odd (point) reflection about the
//!   end sample, `x[-j] = 2 x[0] - x[j]` and `x[T-1+j] = 2 x[T-1] - x[T-1-j]`. This continues
//!   the value *and* the slope, so constants and straight lines are continued exactly and a
//!   smooth signal gets no step or kink at the ends (constant extension would keep
//!   constants but bend ramps; zero padding would pull the ends towards 0). Together with
//!   the per-phase moment correction of the filter (see [`PolyphaseFilter::new`]) a
//!   constant stays constant and a ramp stays a ramp to rounding error, ends included.
//!   When the signal is shorter than the reflection needs, the reflection is repeated
//!   about the other end (lines still continue exactly).
//! - **Filter.** See [`design`]: Kaiser-windowed sinc, stop band from the lower Nyquist
//!   frequency, defaults `atten_db = 80`, `transition = 0.2` (of the lower Nyquist).
//!
//! # Streaming
//!
//! [`Resampler`] takes blocks of any size and appends every output it can already compute;
//! [`Resampler::finish`] adds the end extension and flushes the rest. It keeps only the last
//! filter window of input (`~ taps / up` frames, plus the current block), so memory does not
//! grow with the length of the session. The outputs of any block partition are bit-identical
//! to the one-shot [`resample`] (which is this same machinery fed in chunks).
//! Output `k` is emitted as soon as input `floor((k*down + delay)/up)` has arrived, a
//! latency of about `delay / up` input samples (the filter's half length: 103 input
//! samples, ~52 ms, for the default 2 kHz -> 500 Hz filter).
//!
//! # Speed
//!
//! The inner loop keeps 16-channel (or narrower) accumulators in vector registers and
//! computes several outputs at once; on x86-64 an AVX build of the same loop is chosen at
//! run time (same arithmetic, same results). One core of a Xeon (Sapphire Rapids, 2.6 GHz)
//! does the 4:1 decimation of 16 channels at ~150 M input channel-samples/s
//! (`bench/bench_resample.py`).

pub mod design;
mod interp;
mod kernel;

#[cfg(test)]
mod tests;

pub use design::{PolyphaseFilter, ResampleOptions};
pub use interp::{interp_to_times, nominal_ratio};

use std::fmt;

/// Errors from building or running a resampler.
#[derive(Clone, Debug, PartialEq)]
pub enum ResampleError {
    /// `up` or `down` was 0.
    ZeroFactor,
    /// `channels` was 0.
    ZeroChannels,
    /// A buffer's length is not a whole number of frames.
    BadLength {
        /// the buffer's length
        len: usize,
        /// the channel count
        channels: usize,
    },
    /// An option (attenuation, transition, rate, ...) out of range.
    InvalidOption(String),
    /// Target timestamps not finite or not sorted.
    BadTimes(String),
    /// A signal with no samples where one is needed.
    Empty,
    /// Sample counts so large that the index arithmetic would overflow.
    TooLong,
}

impl fmt::Display for ResampleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ZeroFactor => write!(f, "up and down must be positive"),
            Self::ZeroChannels => write!(f, "channels must be positive"),
            Self::BadLength { len, channels } => write!(
                f,
                "buffer length {len} is not a multiple of the channel count {channels}"
            ),
            Self::InvalidOption(s) | Self::BadTimes(s) => write!(f, "{s}"),
            Self::Empty => write!(f, "the signal has no samples"),
            Self::TooLong => write!(f, "signal too long for the index arithmetic"),
        }
    }
}

impl std::error::Error for ResampleError {}

/// Input sample types (converted to `f64` on the way in).
pub trait Sample: Copy + Send + Sync + 'static {
    /// The value as `f64`.
    fn to_f64(self) -> f64;
}
impl Sample for f64 {
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
}
impl Sample for f32 {
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
}

/// Greatest common divisor.
pub fn gcd(mut a: usize, mut b: usize) -> usize {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}

/// `up / down` reduced to lowest terms.
pub fn reduce_ratio(up: usize, down: usize) -> Result<(usize, usize), ResampleError> {
    if up == 0 || down == 0 {
        return Err(ResampleError::ZeroFactor);
    }
    let g = gcd(up, down);
    Ok((up / g, down / g))
}

/// Number of outputs for `n_in` input samples: `ceil(n_in * up / down)` (0 for 0).
pub fn output_len(n_in: usize, up: usize, down: usize) -> usize {
    assert!(up > 0 && down > 0, "up and down must be positive");
    let num = n_in as u128 * up as u128;
    num.div_ceil(down as u128) as usize
}

/// Streaming rational resampler for `channels`-channel frame-major signals.
#[derive(Clone, Debug)]
pub struct Resampler {
    channels: usize,
    up: usize,
    down: usize,
    /// `None` for the identity ratio 1/1.
    filt: Option<PolyphaseFilter>,
    /// Left-extension frames needed before input 0.
    left_ext: usize,
    /// Real input frames always retained (for the right extension at `finish`).
    keep: usize,
    avx: bool,
    // --- stream state ---
    /// Frames of the extended signal, from extended index `buf_start`.
    buf: Vec<f64>,
    buf_start: i64,
    n_in: u64,
    k_next: u64,
    started: bool,
}

impl Resampler {
    /// A resampler by `up / down` (reduced by their gcd) with filter `opts`.
    pub fn new(
        channels: usize,
        up: usize,
        down: usize,
        opts: &ResampleOptions,
    ) -> Result<Self, ResampleError> {
        if channels == 0 {
            return Err(ResampleError::ZeroChannels);
        }
        let (up, down) = reduce_ratio(up, down)?;
        opts.validate()?;
        let filt = if up == 1 && down == 1 {
            None
        } else {
            Some(PolyphaseFilter::new(up, down, opts)?)
        };
        let (left_ext, keep) = match &filt {
            None => (0, 0),
            Some(f) => {
                let m_start0 = (f.delay / up) as i64 - (f.q as i64 - 1);
                ((-m_start0).max(0) as usize, f.delay.div_ceil(up) + 2)
            }
        };
        Ok(Self {
            channels,
            up,
            down,
            filt,
            left_ext,
            keep,
            avx: kernel::detect_avx(),
            buf: Vec::new(),
            buf_start: 0,
            n_in: 0,
            k_next: 0,
            started: false,
        })
    }

    /// Channel count.
    pub fn channels(&self) -> usize {
        self.channels
    }
    /// Reduced interpolation factor.
    pub fn up(&self) -> usize {
        self.up
    }
    /// Reduced decimation factor.
    pub fn down(&self) -> usize {
        self.down
    }
    /// The designed filter (`None` for the identity ratio).
    pub fn filter(&self) -> Option<&PolyphaseFilter> {
        self.filt.as_ref()
    }
    /// Input frames received since the last `finish`/`reset`.
    pub fn samples_in(&self) -> u64 {
        self.n_in
    }
    /// Output frames produced since the last `finish`/`reset`.
    pub fn samples_out(&self) -> u64 {
        if self.filt.is_none() {
            self.n_in
        } else {
            self.k_next
        }
    }
    /// Frames currently buffered (bounded by the filter length plus the last block).
    pub fn buffered_frames(&self) -> usize {
        self.buf.len() / self.channels
    }

    /// Forget the stream; the next `process` starts a new signal.
    pub fn reset(&mut self) {
        self.buf.clear();
        self.buf_start = 0;
        self.n_in = 0;
        self.k_next = 0;
        self.started = false;
    }

    /// Feed `block` (`n * channels` frame-major values, any `n` including 0); append every
    /// output that is now computable to `out`. Returns the number of frames appended.
    pub fn process<T: Sample>(
        &mut self,
        block: &[T],
        out: &mut Vec<f64>,
    ) -> Result<usize, ResampleError> {
        let c = self.channels;
        if block.len() % c != 0 {
            return Err(ResampleError::BadLength {
                len: block.len(),
                channels: c,
            });
        }
        let n = (block.len() / c) as u64;
        let n_in = self.n_in.checked_add(n).ok_or(ResampleError::TooLong)?;
        if n_in
            .checked_mul(self.up.max(self.down) as u64 * 4)
            .is_none_or(|v| v > i64::MAX as u64)
        {
            return Err(ResampleError::TooLong);
        }
        if self.filt.is_none() {
            out.extend(block.iter().map(|v| v.to_f64()));
            self.n_in = n_in;
            return Ok(n as usize);
        }
        self.buf.extend(block.iter().map(|v| v.to_f64()));
        self.n_in = n_in;
        if !self.started {
            if self.n_in > self.left_ext as u64 {
                self.start();
            } else {
                return Ok(0);
            }
        }
        // Outputs whose window ends at or before the last received sample:
        // floor((k*down + delay) / up) <= n_in - 1  <=>  k*down <= n_in*up - 1 - delay.
        let f = self.filt.as_ref().unwrap();
        let lim = self.n_in as i64 * self.up as i64 - 1 - f.delay as i64;
        let k_end = if lim < 0 {
            0
        } else {
            (lim as u64 / self.down as u64) + 1
        };
        let produced = self.emit(k_end.max(self.k_next), out);
        self.trim();
        Ok(produced)
    }

    /// End of the signal: extend it past its last sample, append the remaining outputs
    /// (so that the total is `output_len(samples_in, up, down)`), and reset for a new stream.
    /// Returns the number of frames appended.
    pub fn finish(&mut self, out: &mut Vec<f64>) -> Result<usize, ResampleError> {
        if self.filt.is_none() || self.n_in == 0 {
            self.reset();
            return Ok(0);
        }
        if !self.started {
            self.start();
        }
        let (up, down) = (self.up as u64, self.down as u64);
        let k_total = (self.n_in * up).div_ceil(down);
        let mut produced = 0;
        if self.k_next < k_total {
            let f = self.filt.as_ref().unwrap();
            let m_last = ((k_total - 1) * down + f.delay as u64) / up;
            let t = self.n_in as i64;
            let c = self.channels;
            // append the odd reflection about the last sample for extended indices t ..= m_last
            let n_right = (m_last as i64 - (t - 1)).max(0);
            self.buf.reserve(n_right as usize * c);
            for m in t..=t - 1 + n_right {
                for ch in 0..c {
                    let v = self.ext_value(m, ch);
                    self.buf.push(v);
                }
            }
            produced = self.emit(k_total, out);
        }
        self.reset();
        Ok(produced)
    }

    /// Value of the extended signal at extended index `m`, channel `ch`, from the real
    /// samples in the buffer (`n_in` of them, so only at `finish` for the right end).
    ///
    /// Odd reflection about the end samples, `x[-j] = 2 x[0] - x[j]` and
    /// `x[P+j] = 2 x[P] - x[P-j]` (`P = T-1`). When the signal is shorter than the reflection
    /// needs, the reflected index is reflected again about the other end, and so on: every
    /// point reflection maps a straight line onto itself, so lines stay exact at any length.
    fn ext_value(&self, m: i64, ch: usize) -> f64 {
        let c = self.channels;
        let p = self.n_in as i64 - 1;
        let at = |i: i64| self.buf[(i - self.buf_start) as usize * c + ch];
        if p == 0 {
            return at(0);
        }
        // value = s * x(m) + off, reflecting m until it lies in [0, p]
        let (mut m, mut s, mut off) = (m, 1.0f64, 0.0f64);
        loop {
            if m < 0 {
                off += s * 2.0 * at(0);
                s = -s;
                m = -m;
            } else if m > p {
                off += s * 2.0 * at(p);
                s = -s;
                m = 2 * p - m;
            } else {
                return off + s * at(m);
            }
        }
    }

    /// Prepend the left extension (extended indices `-left_ext ..= -1`).
    fn start(&mut self) {
        debug_assert!(!self.started && self.buf_start == 0);
        let c = self.channels;
        let l = self.left_ext as i64;
        let mut ext = Vec::with_capacity(l as usize * c + self.buf.len());
        for m in -l..0 {
            for ch in 0..c {
                ext.push(self.ext_value(m, ch));
            }
        }
        ext.extend_from_slice(&self.buf);
        self.buf = ext;
        self.buf_start = -l;
        self.started = true;
    }

    /// Compute outputs `k_next .. k_end` from the buffer; append them to `out`.
    fn emit(&mut self, k_end: u64, out: &mut Vec<f64>) -> usize {
        let k0 = self.k_next;
        if k_end <= k0 {
            return 0;
        }
        let f = self.filt.as_ref().unwrap();
        let c = self.channels;
        let n_out = (k_end - k0) as usize;
        let cur = kernel::Cursor::new(
            &f.phases,
            &self.buf,
            self.buf_start,
            c,
            f.q,
            (self.up, self.down, f.delay),
            k0,
        );
        let base = out.len();
        out.resize(base + n_out * c, 0.0);
        kernel::run(self.avx, &cur, n_out, &mut out[base..]);
        self.k_next = k_end;
        n_out
    }

    /// Drop buffered frames no longer needed (amortised: only when that frees at least
    /// half the buffer), keeping the next window and the last `keep` real frames.
    fn trim(&mut self) {
        let f = self.filt.as_ref().unwrap();
        let c = self.channels;
        let num = self.k_next * self.down as u64 + f.delay as u64;
        let m_start = (num / self.up as u64) as i64 - (f.q as i64 - 1);
        let keep_from = m_start.min(self.n_in as i64 - self.keep as i64);
        let drop = keep_from - self.buf_start;
        let frames = (self.buf.len() / c) as i64;
        if drop > 0 && 2 * drop >= frames {
            let d = drop as usize * c;
            self.buf.copy_within(d.., 0);
            self.buf.truncate(self.buf.len() - d);
            self.buf_start = keep_from;
        }
    }
}

/// Frames fed at a time by the one-shot [`resample`] (keeps its working buffer small).
const ONE_SHOT_CHUNK: usize = 2048;

/// One-shot resampling of a frame-major `channels`-channel signal by `up / down`.
/// Returns `output_len(T, up, down) * channels` values.
pub fn resample<T: Sample>(
    x: &[T],
    channels: usize,
    up: usize,
    down: usize,
    opts: &ResampleOptions,
) -> Result<Vec<f64>, ResampleError> {
    let mut rs = Resampler::new(channels, up, down, opts)?;
    if x.len() % channels != 0 {
        return Err(ResampleError::BadLength {
            len: x.len(),
            channels,
        });
    }
    let n = x.len() / channels;
    let mut out = Vec::with_capacity(output_len(n, rs.up, rs.down) * channels);
    for block in x.chunks(ONE_SHOT_CHUNK * channels) {
        rs.process(block, &mut out)?;
    }
    rs.finish(&mut out)?;
    debug_assert_eq!(out.len(), output_len(n, rs.up, rs.down) * channels);
    Ok(out)
}
