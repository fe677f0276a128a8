//! The polyphase FIR inner loop.
//!
//! Each output frame is `y[c] = sum_p coef[p] * x[p][c]` over the `q` input frames of its
//! window. The accumulation order is fixed (`p = 0, 1, ..., q-1`, one running sum per
//! output and channel, starting from 0.0), whatever the block partition, the channel count
//! or the grouping used here, so the results are bit-identical between one-shot and
//! streaming use and do not depend on how many channels share the call.
//!
//! For speed, channels go in chunks of `W` contiguous values (a fixed-size accumulator the
//! compiler keeps in vector registers), and `G` outputs are computed together so that
//! `W * G` independent sums hide the floating-point add latency even for one channel.

/// One output window: its phase coefficients (`q` values) and input frames (`q * channels`).
pub(crate) struct Window<'a> {
    pub coefs: &'a [f64],
    pub frames: &'a [f64],
}

/// Walks the windows of consecutive outputs without divisions: for output `k`,
/// `num = k*down + delay`, phase `r = num % up`, last input `m_max = num / up`; going to
/// `k + 1` adds `down = a*up + b` to `num`.
#[derive(Clone, Copy)]
pub(crate) struct Cursor<'a> {
    pub phases: &'a [f64],
    pub buf: &'a [f64],
    pub buf_start: i64,
    pub channels: usize,
    pub q: usize,
    pub up: usize,
    /// `down / up`
    pub a: i64,
    /// `down % up`
    pub b: usize,
    /// phase of the next output
    pub r: usize,
    /// last input index of the next output's window
    pub m_max: i64,
}

impl<'a> Cursor<'a> {
    pub(crate) fn new(
        phases: &'a [f64],
        buf: &'a [f64],
        buf_start: i64,
        channels: usize,
        q: usize,
        (up, down, delay): (usize, usize, usize),
        k: u64,
    ) -> Self {
        let num = k * down as u64 + delay as u64;
        Self {
            phases,
            buf,
            buf_start,
            channels,
            q,
            up,
            a: (down / up) as i64,
            b: down % up,
            r: (num % up as u64) as usize,
            m_max: (num / up as u64) as i64,
        }
    }

    #[inline(always)]
    fn next_window(&mut self) -> Window<'a> {
        let (q, c) = (self.q, self.channels);
        let off = (self.m_max - (q as i64 - 1) - self.buf_start) as usize * c;
        let w = Window {
            coefs: &self.phases[self.r * q..(self.r + 1) * q],
            frames: &self.buf[off..off + q * c],
        };
        self.r += self.b;
        self.m_max += self.a;
        if self.r >= self.up {
            self.r -= self.up;
            self.m_max += 1;
        }
        w
    }
}

/// `G` outputs, channels `ch0 .. ch0 + W`: indices run over parallel arrays (tap `p` of
/// every window of the group), hence the index loops.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn fir_group<const W: usize, const G: usize>(
    wins: &[Window<'_>; G],
    channels: usize,
    ch0: usize,
    q: usize,
    out: &mut [&mut [f64]; G],
) {
    let mut acc = [[0.0f64; W]; G];
    let coefs: [&[f64]; G] = std::array::from_fn(|g| &wins[g].coefs[..q]);
    let frames: [&[f64]; G] =
        std::array::from_fn(|g| &wins[g].frames[ch0..ch0 + (q - 1) * channels + W]);
    for p in 0..q {
        let base = p * channels;
        for g in 0..G {
            let h = coefs[g][p];
            let row: &[f64; W] = frames[g][base..base + W].try_into().unwrap();
            for (a, &v) in acc[g].iter_mut().zip(row) {
                *a += h * v;
            }
        }
    }
    for g in 0..G {
        out[g][ch0..ch0 + W].copy_from_slice(&acc[g]);
    }
}

/// Filter `n_out` consecutive outputs starting at the cursor's; `out` holds
/// `n_out * channels` values (frame-major).
#[inline(always)]
fn run_chunk<const W: usize, const G: usize>(
    cur: &Cursor<'_>,
    n_out: usize,
    ch0: usize,
    out: &mut [f64],
) {
    let mut cur = *cur;
    let (channels, q) = (cur.channels, cur.q);
    let mut frames = out.chunks_exact_mut(channels);
    let mut i = 0;
    while i + G <= n_out {
        let wins: [Window<'_>; G] = std::array::from_fn(|_| cur.next_window());
        let mut outs: [&mut [f64]; G] = std::array::from_fn(|_| frames.next().unwrap());
        fir_group::<W, G>(&wins, channels, ch0, q, &mut outs);
        i += G;
    }
    while i < n_out {
        let wins = [cur.next_window()];
        let mut outs = [frames.next().unwrap()];
        fir_group::<W, 1>(&wins, channels, ch0, q, &mut outs);
        i += 1;
    }
}

#[inline(always)]
fn run_generic(cur: &Cursor<'_>, n_out: usize, out: &mut [f64]) {
    let channels = cur.channels;
    let mut ch0 = 0;
    while ch0 < channels {
        let rem = channels - ch0;
        let w = match rem {
            16.. => 16,
            8..=15 => 8,
            4..=7 => 4,
            2..=3 => 2,
            _ => 1,
        };
        match w {
            16 => run_chunk::<16, 2>(cur, n_out, ch0, out),
            8 => run_chunk::<8, 4>(cur, n_out, ch0, out),
            4 => run_chunk::<4, 4>(cur, n_out, ch0, out),
            2 => run_chunk::<2, 8>(cur, n_out, ch0, out),
            _ => run_chunk::<1, 8>(cur, n_out, ch0, out),
        }
        ch0 += w;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn run_avx(cur: &Cursor<'_>, n_out: usize, out: &mut [f64]) {
    run_generic(cur, n_out, out)
}

/// Whether the AVX variant of the loop can be used on this CPU. (AVX only widens the
/// vectors; with no fused multiply-add the arithmetic, hence the result, is unchanged.)
pub(crate) fn detect_avx() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Filter `n_out` outputs, from the cursor's on, into `out` (`n_out * channels` values).
pub(crate) fn run(avx: bool, cur: &Cursor<'_>, n_out: usize, out: &mut [f64]) {
    debug_assert_eq!(out.len(), n_out * cur.channels);
    #[cfg(target_arch = "x86_64")]
    if avx {
        // SAFETY: `avx` is true only when `detect_avx()` reported AVX support.
        unsafe { run_avx(cur, n_out, out) };
        return;
    }
    let _ = avx;
    run_generic(cur, n_out, out)
}
