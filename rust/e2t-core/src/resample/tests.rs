use super::*;
use std::f64::consts::PI;

const RATIOS: [(usize, usize); 6] = [(1, 4), (4, 1), (3, 2), (2, 3), (160, 147), (147, 160)];

fn opts() -> ResampleOptions {
    ResampleOptions::default()
}

/// xorshift64*: a tiny deterministic generator for the tests.
struct Rng(u64);
impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// Output instant of output `k`, in input samples.
fn out_time(k: usize, up: usize, down: usize) -> f64 {
    (k * down) as f64 / up as f64
}

/// Lower Nyquist frequency in cycles per input sample.
fn nyq_in(up: usize, down: usize) -> f64 {
    0.5 * (up as f64 / down as f64).min(1.0)
}

/// Half length of the filter in input samples (edge zone to skip).
fn half_len_in(up: usize, down: usize) -> f64 {
    let f = PolyphaseFilter::new(up, down, &opts()).unwrap();
    f.delay as f64 / up as f64
}

/// |H(f)| of a tap vector at `f` cycles per sample.
fn mag(taps: &[f64], f: f64) -> f64 {
    let (mut re, mut im) = (0.0, 0.0);
    for (n, &h) in taps.iter().enumerate() {
        let a = -2.0 * PI * f * n as f64;
        re += h * a.cos();
        im += h * a.sin();
    }
    (re * re + im * im).sqrt()
}

/// Least-squares fit y ~ a sin(w t) + b cos(w t); returns (amplitude, phase).
fn fit_sine(t: &[f64], y: &[f64], w: f64) -> (f64, f64) {
    let (mut ss, mut sc, mut cc, mut ys, mut yc) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (&ti, &yi) in t.iter().zip(y) {
        let (s, c) = (w * ti).sin_cos();
        ss += s * s;
        sc += s * c;
        cc += c * c;
        ys += yi * s;
        yc += yi * c;
    }
    let det = ss * cc - sc * sc;
    let a = (ys * cc - yc * sc) / det;
    let b = (yc * ss - ys * sc) / det;
    ((a * a + b * b).sqrt(), b.atan2(a))
}

fn interior(n_out: usize, up: usize, down: usize, n_in: usize) -> Vec<usize> {
    let h = half_len_in(up, down) + 2.0;
    (0..n_out)
        .filter(|&k| {
            let t = out_time(k, up, down);
            t >= h && t <= n_in as f64 - 1.0 - h
        })
        .collect()
}

// ---------------------------------------------------------------- design

#[test]
fn design_is_odd_symmetric_and_unit_gain_per_phase() {
    for &(up, down) in &RATIOS {
        let f = PolyphaseFilter::new(up, down, &opts()).unwrap();
        let n = f.taps.len();
        assert_eq!(n % 2, 1);
        assert_eq!(f.delay, (n - 1) / 2);
        for i in 0..n {
            assert!(
                (f.taps[i] - f.taps[n - 1 - i]).abs() < 1e-14,
                "{up}/{down} asym at {i}"
            );
        }
        let total: f64 = f.taps.iter().sum();
        assert!(
            (total - up as f64).abs() < 1e-11,
            "{up}/{down} total gain {total}"
        );
        for r in 0..up {
            let s: f64 = f.phases[r * f.q..(r + 1) * f.q].iter().sum();
            assert!((s - 1.0).abs() < 1e-13, "{up}/{down} phase {r} gain {s}");
        }
    }
}

#[test]
fn kaiser_helpers() {
    assert!((design::bessel_i0(0.0) - 1.0).abs() < 1e-15);
    // I0(1) = 1.2660658777520082, I0(5) = 27.239871823604442
    assert!((design::bessel_i0(1.0) - 1.266_065_877_752_008_2).abs() < 1e-14);
    assert!((design::bessel_i0(5.0) - 27.239_871_823_604_442).abs() < 1e-11);
    assert!((design::kaiser_beta(80.0) - 0.1102 * 71.3).abs() < 1e-12);
    assert_eq!(design::kaiser_beta(10.0), 0.0);
}

#[test]
fn frequency_response_meets_the_design() {
    for &(up, down) in &[(1, 4), (4, 1), (3, 2), (2, 3), (1, 2), (5, 1)] {
        for &(atten, trans) in &[(80.0, 0.2), (100.0, 0.15), (60.0, 0.3)] {
            let o = ResampleOptions {
                atten_db: atten,
                transition: trans,
            };
            let f = PolyphaseFilter::new(up, down, &o).unwrap();
            let nyq = 0.5 / up.max(down) as f64;
            let f_pass = nyq * (1.0 - trans);
            let delta = 10f64.powf(-atten / 20.0);
            let g = up as f64;
            let mut worst_pass: f64 = 0.0;
            for i in 0..=400 {
                let fr = f_pass * i as f64 / 400.0;
                worst_pass = worst_pass.max((mag(&f.taps, fr) / g - 1.0).abs());
            }
            let mut worst_stop: f64 = 0.0;
            let n_stop = 40 * f.taps.len();
            for i in 0..=n_stop {
                let fr = nyq + (0.5 - nyq) * i as f64 / n_stop as f64;
                worst_stop = worst_stop.max(mag(&f.taps, fr) / g);
            }
            let stop_db = -20.0 * worst_stop.log10();
            assert!(
                worst_pass < 1.2 * delta,
                "{up}/{down} {atten} dB: pass ripple {worst_pass}"
            );
            assert!(
                stop_db > atten - 0.1,
                "{up}/{down} {atten} dB: stop band only {stop_db} dB"
            );
        }
    }
}

#[test]
fn options_are_validated() {
    for bad in [
        ResampleOptions {
            atten_db: 10.0,
            transition: 0.2,
        },
        ResampleOptions {
            atten_db: f64::NAN,
            transition: 0.2,
        },
        ResampleOptions {
            atten_db: 80.0,
            transition: 0.0,
        },
        ResampleOptions {
            atten_db: 80.0,
            transition: 1.0,
        },
    ] {
        assert!(matches!(
            Resampler::new(1, 1, 4, &bad),
            Err(ResampleError::InvalidOption(_))
        ));
    }
    assert_eq!(
        Resampler::new(1, 0, 4, &opts()).unwrap_err().to_string(),
        "up and down must be positive"
    );
    assert_eq!(
        Resampler::new(0, 1, 4, &opts()).unwrap_err(),
        ResampleError::ZeroChannels
    );
    assert!(matches!(
        resample(&[1.0, 2.0, 3.0], 2, 1, 4, &opts()),
        Err(ResampleError::BadLength {
            len: 3,
            channels: 2
        })
    ));
    // absurd ratios are refused rather than allocating gigabytes
    assert!(matches!(
        Resampler::new(1, 1_000_003, 1_000_000, &opts()),
        Err(ResampleError::InvalidOption(_))
    ));
}

// ---------------------------------------------------------------- lengths, ratios

#[test]
fn output_length_and_reduction() {
    assert_eq!(output_len(0, 1, 4), 0);
    assert_eq!(output_len(1, 1, 4), 1);
    assert_eq!(output_len(4, 1, 4), 1);
    assert_eq!(output_len(5, 1, 4), 2);
    assert_eq!(output_len(10, 4, 1), 40);
    assert_eq!(output_len(7, 3, 2), 11);
    assert_eq!(reduce_ratio(2000, 500).unwrap(), (4, 1));
    assert_eq!(reduce_ratio(500, 2000).unwrap(), (1, 4));
    assert_eq!(reduce_ratio(48000, 44100).unwrap(), (160, 147));
    for &(up, down) in &RATIOS {
        for n in [0usize, 1, 2, 3, 7, 100, 1001] {
            let x: Vec<f64> = (0..n * 2).map(|i| i as f64).collect();
            let y = resample(&x, 2, up, down, &opts()).unwrap();
            assert_eq!(y.len(), output_len(n, up, down) * 2, "{up}/{down} n={n}");
        }
    }
    // a non-reduced ratio gives the reduced one's output
    let x: Vec<f64> = (0..500).map(|i| (i as f64 * 0.01).sin()).collect();
    let a = resample(&x, 1, 2000, 500, &opts()).unwrap();
    let b = resample(&x, 1, 4, 1, &opts()).unwrap();
    assert_eq!(a, b);
}

#[test]
fn identity_ratio_is_a_copy() {
    let x: Vec<f64> = (0..300).map(|i| (i as f64 * 0.3).sin()).collect();
    let y = resample(&x, 3, 7, 7, &opts()).unwrap();
    assert_eq!(x, y);
}

// ---------------------------------------------------------------- known signals

#[test]
fn passband_sinusoids_keep_amplitude_and_phase() {
    let n = 6000;
    for &(up, down) in &RATIOS {
        for &frac in &[0.02, 0.3, 0.6, 0.78] {
            let f = frac * nyq_in(up, down);
            let w = 2.0 * PI * f;
            let phi = 0.4;
            let x: Vec<f64> = (0..n).map(|m| (w * m as f64 + phi).sin()).collect();
            let y = resample(&x, 1, up, down, &opts()).unwrap();
            let ks = interior(y.len(), up, down, n);
            let t: Vec<f64> = ks.iter().map(|&k| out_time(k, up, down)).collect();
            let yi: Vec<f64> = ks.iter().map(|&k| y[k]).collect();
            let mut worst: f64 = 0.0;
            for (&ti, &v) in t.iter().zip(&yi) {
                worst = worst.max((v - (w * ti + phi).sin()).abs());
            }
            let (amp, ph) = fit_sine(&t, &yi, w);
            assert!(worst < 1e-3, "{up}/{down} f={f}: max err {worst}");
            assert!(
                (amp - 1.0).abs() < 1e-3,
                "{up}/{down} f={f}: amplitude {amp}"
            );
            assert!(
                (ph - phi).abs() < 1e-5,
                "{up}/{down} f={f}: phase {} vs {phi}",
                ph
            );
        }
    }
}

#[test]
fn stopband_sinusoids_are_rejected() {
    // decimating ratios: input tones above the output Nyquist must not alias in.
    let n = 8000;
    let margin_db = 3.0;
    let atten = opts().atten_db;
    let lim = 10f64.powf(-(atten - margin_db) / 20.0);
    for &(up, down) in &[(1usize, 4usize), (2, 3), (147, 160), (1, 2)] {
        let nyq = nyq_in(up, down);
        for &frac in &[1.0, 1.1, 1.5, 2.3, 3.7] {
            let f = frac * nyq;
            if f >= 0.5 {
                continue;
            }
            let x: Vec<f64> = (0..n)
                .map(|m| (2.0 * PI * f * m as f64 + 0.3).sin())
                .collect();
            let y = resample(&x, 1, up, down, &opts()).unwrap();
            let ks = interior(y.len(), up, down, n);
            let worst = ks.iter().map(|&k| y[k].abs()).fold(0.0, f64::max);
            assert!(worst < lim, "{up}/{down} f={f}: leak {worst} (> {lim})");
        }
    }
    // interpolating ratios: the images of an in-band tone must be rejected; the error
    // against the ideal band-limited tone (images + pass-band error) stays tiny.
    for &(up, down) in &[(4usize, 1usize), (3, 2), (160, 147)] {
        for &frac in &[0.1, 0.5, 0.79] {
            let f = frac * nyq_in(up, down);
            let w = 2.0 * PI * f;
            let x: Vec<f64> = (0..n).map(|m| (w * m as f64).sin()).collect();
            let y = resample(&x, 1, up, down, &opts()).unwrap();
            let ks = interior(y.len(), up, down, n);
            let t: Vec<f64> = ks.iter().map(|&k| out_time(k, up, down)).collect();
            // residual after removing the fitted tone (pass-band gain/phase): images only
            let yi: Vec<f64> = ks.iter().map(|&k| y[k]).collect();
            let (amp, ph) = fit_sine(&t, &yi, w);
            let img = t
                .iter()
                .zip(&yi)
                .map(|(&ti, &v)| (v - amp * (w * ti + ph).sin()).abs())
                .fold(0.0, f64::max);
            assert!(img < lim, "{up}/{down} f={f}: image amplitude {img}");
        }
    }
}

#[test]
fn stopband_chirp_is_rejected_and_passband_chirp_is_kept() {
    let n = 40_000;
    let (up, down) = (1, 4);
    let lim = 10f64.powf(-(opts().atten_db - 3.0) / 20.0);
    // stop band chirp 0.13 -> 0.45 cycles/sample (output Nyquist 0.125)
    let (f0, f1) = (0.13, 0.45);
    let beta = (f1 - f0) / n as f64;
    let x: Vec<f64> = (0..n)
        .map(|m| {
            let t = m as f64;
            (2.0 * PI * (f0 * t + 0.5 * beta * t * t)).sin()
        })
        .collect();
    let y = resample(&x, 1, up, down, &opts()).unwrap();
    let ks = interior(y.len(), up, down, n);
    let worst = ks.iter().map(|&k| y[k].abs()).fold(0.0, f64::max);
    assert!(worst < lim, "stop-band chirp leaks {worst}");

    for &(up, down) in &[(1usize, 4usize), (4, 1), (3, 2), (147, 160)] {
        let f1 = 0.75 * nyq_in(up, down);
        let beta = f1 / n as f64;
        let chirp = |t: f64| (2.0 * PI * 0.5 * beta * t * t).sin();
        let x: Vec<f64> = (0..n).map(|m| chirp(m as f64)).collect();
        let y = resample(&x, 1, up, down, &opts()).unwrap();
        let ks = interior(y.len(), up, down, n);
        let worst = ks
            .iter()
            .map(|&k| (y[k] - chirp(out_time(k, up, down))).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-3, "{up}/{down}: pass-band chirp error {worst}");
    }
}

#[test]
fn steps_are_not_shifted() {
    // A step with the midpoint value on an output instant is odd-symmetric about it:
    // y(m0 + s) + y(m0 - s) = 1 exactly, so the 50 % crossing is at m0, no shift.
    for &(up, down, m0, k0) in &[
        (1usize, 4usize, 400usize, 100usize),
        (4, 1, 400, 1600),
        (3, 2, 400, 600),
        (2, 3, 402, 268),
        (160, 147, 441, 480),
    ] {
        assert_eq!(k0 * down, m0 * up);
        let n = 2 * m0 + 1;
        let x: Vec<f64> = (0..n)
            .map(|m| match m.cmp(&m0) {
                std::cmp::Ordering::Less => 0.0,
                std::cmp::Ordering::Equal => 0.5,
                std::cmp::Ordering::Greater => 1.0,
            })
            .collect();
        let y = resample(&x, 1, up, down, &opts()).unwrap();
        assert!(
            (y[k0] - 0.5).abs() < 1e-12,
            "{up}/{down}: y at the step {}",
            y[k0]
        );
        let span = (half_len_in(up, down) * up as f64 / down as f64) as usize;
        for j in 1..span.min(k0) {
            let s = y[k0 + j] + y[k0 - j];
            assert!((s - 1.0).abs() < 1e-12, "{up}/{down}: asymmetry {s} at {j}");
        }
    }
    // A plain 0/1 step between m0-1 and m0 crosses 50 % at m0 - 1/2, an output instant
    // when up = 4 (k = 4 m0 - 2).
    let m0 = 300;
    let x: Vec<f64> = (0..600).map(|m| if m < m0 { 0.0 } else { 1.0 }).collect();
    let y = resample(&x, 1, 4, 1, &opts()).unwrap();
    assert!((y[4 * m0 - 2] - 0.5).abs() < 1e-12);
    // and for 1/4 the crossing time, as the centroid of the output differences (samples of
    // the band-limited impulse response, whose centroid is exact for band-limited
    // samples), is m0 - 1/2 to a tiny fraction of an input sample.
    for m0 in [300usize, 301, 302, 303] {
        let x: Vec<f64> = (0..600).map(|m| if m < m0 { 0.0 } else { 1.0 }).collect();
        let y = resample(&x, 1, 1, 4, &opts()).unwrap();
        let (mut s0, mut s1) = (0.0, 0.0);
        for k in 0..y.len() - 1 {
            let d = y[k + 1] - y[k];
            s0 += d;
            s1 += d * (4.0 * k as f64 + 2.0);
        }
        let tc = s1 / s0;
        assert!(
            (tc - (m0 as f64 - 0.5)).abs() < 1e-3,
            "m0={m0}: crossing at {tc}"
        );
    }
}

#[test]
fn constants_stay_constant_to_the_ends() {
    for &(up, down) in &RATIOS {
        for n in [1usize, 2, 3, 5, 17, 100, 2000] {
            let x = vec![3.7; n];
            let y = resample(&x, 1, up, down, &opts()).unwrap();
            let worst = y.iter().map(|v| (v - 3.7).abs()).fold(0.0, f64::max);
            assert!(worst < 1e-12, "{up}/{down} n={n}: constant off by {worst}");
        }
    }
}

#[test]
fn ramps_stay_ramps_to_the_ends() {
    for &(up, down) in &RATIOS {
        for n in [2usize, 3, 10, 50, 1000] {
            let (a, b) = (1.5, 0.013);
            let x: Vec<f64> = (0..n).map(|m| a + b * m as f64).collect();
            let y = resample(&x, 1, up, down, &opts()).unwrap();
            let worst = y
                .iter()
                .enumerate()
                .map(|(k, v)| (v - (a + b * out_time(k, up, down))).abs())
                .fold(0.0, f64::max);
            assert!(worst < 1e-11, "{up}/{down} n={n}: ramp off by {worst}");
        }
    }
}

#[test]
fn smooth_signal_edges_have_no_transient() {
    // a slow sinusoid: odd reflection continues value and slope, so the ends stay close.
    let n = 4000;
    for &(up, down) in &RATIOS {
        let w = 2.0 * PI * 0.002;
        let x: Vec<f64> = (0..n).map(|m| (w * m as f64 + 1.0).sin()).collect();
        let y = resample(&x, 1, up, down, &opts()).unwrap();
        let worst = y
            .iter()
            .enumerate()
            .map(|(k, v)| (v - (w * out_time(k, up, down) + 1.0).sin()).abs())
            .fold(0.0, f64::max);
        assert!(worst < 2e-3, "{up}/{down}: edge error {worst}");
    }
}

#[test]
fn down_then_up_round_trip() {
    let n = 20_000;
    // band-limited well inside the pass band of the 1/4 leg (pass edge 0.1 cycles/sample)
    let comps = [
        (0.003, 1.0, 0.1),
        (0.021, 0.5, 1.3),
        (0.055, 0.3, 2.0),
        (0.085, 0.2, 0.7),
    ];
    let sig = |t: f64| {
        comps
            .iter()
            .map(|&(f, a, p)| a * (2.0 * PI * f * t + p).sin())
            .sum::<f64>()
    };
    let x: Vec<f64> = (0..n).map(|m| sig(m as f64)).collect();
    for &(up, down) in &[(1usize, 4usize), (147, 160), (2, 3)] {
        let y = resample(&x, 1, up, down, &opts()).unwrap();
        let z = resample(&y, 1, down, up, &opts()).unwrap();
        assert!(z.len() >= n);
        let edge = 4 * (half_len_in(up, down) + half_len_in(down, up)) as usize + 8;
        let worst = (edge..n - edge)
            .map(|m| (z[m] - x[m]).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-3, "{up}/{down} round trip error {worst}");
    }
}

// ---------------------------------------------------------------- channels, streaming

#[test]
fn channels_are_independent_and_identical_to_single_channel() {
    let n = 1500;
    let mut rng = Rng(7);
    for &(up, down) in &RATIOS {
        for c in [1usize, 2, 3, 5, 16, 19] {
            let x: Vec<f64> = (0..n * c).map(|_| rng.uniform() - 0.5).collect();
            let y = resample(&x, c, up, down, &opts()).unwrap();
            let no = y.len() / c;
            for ch in [0, c / 2, c - 1] {
                let xc: Vec<f64> = (0..n).map(|m| x[m * c + ch]).collect();
                let yc = resample(&xc, 1, up, down, &opts()).unwrap();
                for k in 0..no {
                    assert_eq!(y[k * c + ch], yc[k], "{up}/{down} c={c} ch={ch} k={k}");
                }
            }
        }
    }
}

#[test]
fn streaming_equals_one_shot_for_random_partitions() {
    let mut rng = Rng(12345);
    for &(up, down) in &RATIOS {
        for c in [1usize, 3, 16] {
            for n in [0usize, 1, 5, 60, 3001] {
                let x: Vec<f64> = (0..n * c).map(|_| rng.uniform() * 2.0 - 1.0).collect();
                let want = resample(&x, c, up, down, &opts()).unwrap();
                for trial in 0..4 {
                    let mut rs = Resampler::new(c, up, down, &opts()).unwrap();
                    let mut got = Vec::new();
                    let mut pos = 0;
                    while pos < n {
                        let max_block = [1, 7, 300, 5000][trial];
                        let b = rng.below(max_block + 1).min(n - pos); // may be 0
                        let appended = rs.process(&x[pos * c..(pos + b) * c], &mut got).unwrap();
                        assert_eq!(
                            appended * c,
                            got.len() - (rs.samples_out() as usize - appended) * c
                        );
                        pos += b;
                    }
                    rs.finish(&mut got).unwrap();
                    assert_eq!(got.len(), want.len());
                    let worst = got
                        .iter()
                        .zip(&want)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0, f64::max);
                    assert!(worst <= 1e-12, "{up}/{down} c={c} n={n}: {worst}");
                }
            }
        }
    }
}

#[test]
fn vector_and_scalar_loops_agree_exactly() {
    let mut rng = Rng(5);
    for &(up, down) in &RATIOS {
        for c in [1usize, 2, 4, 8, 16, 21] {
            let x: Vec<f64> = (0..700 * c).map(|_| rng.uniform()).collect();
            let mut outs = Vec::new();
            for avx in [false, kernel::detect_avx()] {
                let mut rs = Resampler::new(c, up, down, &opts()).unwrap();
                rs.avx = avx;
                let mut y = Vec::new();
                rs.process(&x, &mut y).unwrap();
                rs.finish(&mut y).unwrap();
                outs.push(y);
            }
            assert_eq!(outs[0], outs[1], "{up}/{down} c={c}");
        }
    }
}

#[test]
fn finish_resets_for_a_new_stream() {
    let x: Vec<f64> = (0..777).map(|i| (i as f64 * 0.05).cos()).collect();
    let want = resample(&x, 1, 3, 2, &opts()).unwrap();
    let mut rs = Resampler::new(1, 3, 2, &opts()).unwrap();
    for _ in 0..2 {
        let mut got = Vec::new();
        rs.process(&x, &mut got).unwrap();
        rs.finish(&mut got).unwrap();
        assert_eq!(got, want);
        assert_eq!(rs.samples_in(), 0);
    }
}

#[test]
fn streaming_memory_is_bounded() {
    let c = 4;
    let block = 257;
    for &(up, down) in &RATIOS {
        let mut rs = Resampler::new(c, up, down, &opts()).unwrap();
        let q = rs.filter().unwrap().q;
        let x: Vec<f64> = (0..block * c).map(|i| (i as f64).sin()).collect();
        let mut out = Vec::new();
        let mut worst = 0;
        for _ in 0..300 {
            out.clear();
            rs.process(&x, &mut out).unwrap();
            worst = worst.max(rs.buffered_frames());
        }
        assert!(
            worst <= 4 * q + 2 * block + 8,
            "{up}/{down}: {worst} frames buffered"
        );
    }
}

#[test]
fn f32_input_matches_f64() {
    let x32: Vec<f32> = (0..999).map(|i| (i as f32 * 0.01).sin()).collect();
    let x64: Vec<f64> = x32.iter().map(|&v| v as f64).collect();
    assert_eq!(
        resample(&x32, 3, 1, 4, &opts()).unwrap(),
        resample(&x64, 3, 1, 4, &opts()).unwrap()
    );
}

// ---------------------------------------------------------------- interp_to_times

#[test]
fn interp_on_the_grid_is_the_resampled_signal() {
    let c = 3;
    let n = 2000;
    let rate = 500.0;
    let t0 = 12.25;
    let x: Vec<f64> = (0..n * c)
        .map(|i| ((i / c) as f64 * 0.02 + (i % c) as f64).sin())
        .collect();
    let y = resample(&x, c, 4, 1, &opts()).unwrap();
    let ng = y.len() / c;
    let times: Vec<f64> = (0..ng).map(|j| t0 + j as f64 / 2000.0).collect();
    let z = interp_to_times(&x, c, t0, rate, &times, 4, 1, &opts()).unwrap();
    assert_eq!(z.len(), y.len());
    let worst = z
        .iter()
        .zip(&y)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-12, "on-grid error {worst}");
    // the estimated nominal ratio is 4/1 here, with gaps and jitter too
    assert_eq!(nominal_ratio(&times, rate), (4, 1));
    let mut jittered = times.clone();
    let mut rng = Rng(3);
    for t in jittered.iter_mut() {
        *t += (rng.uniform() - 0.5) * 0.1 / 2000.0;
    }
    jittered.drain(500..900);
    assert_eq!(nominal_ratio(&jittered, rate), (4, 1));
    assert_eq!(nominal_ratio(&times, 8000.0), (1, 4));
    assert_eq!(nominal_ratio(&times, 2000.0), (1, 1));
    assert_eq!(nominal_ratio(&[1.0], 2000.0), (1, 1));
}

#[test]
fn interp_jittered_times_follow_the_signal() {
    let n = 5000;
    let rate = 500.0;
    let t0 = -1.0;
    let f = 7.0; // Hz
    let sig = |t: f64| (2.0 * PI * f * (t - t0) + 0.2).sin();
    let x: Vec<f64> = (0..n).map(|m| sig(t0 + m as f64 / rate)).collect();
    let mut rng = Rng(99);
    let mut times = Vec::new();
    let mut t = t0 + 0.3;
    while t < t0 + (n as f64 - 200.0) / rate {
        times.push(t + (rng.uniform() - 0.5) * 0.2 / 2000.0);
        t += 1.0 / 2000.0;
        if rng.below(1000) == 0 {
            t += 0.05; // a gap
        }
    }
    let z = interp_to_times(&x, 1, t0, rate, &times, 4, 1, &opts()).unwrap();
    let worst = times
        .iter()
        .zip(&z)
        .map(|(&t, &v)| (v - sig(t)).abs())
        .fold(0.0, f64::max);
    // linear interpolation on the 2 kHz grid: error <= (w h)^2 / 8 = 2.4e-4 here
    assert!(worst < 4e-4, "jittered error {worst}");
    // outside the signal the end values are held
    let z = interp_to_times(&x, 1, t0, rate, &[t0 - 5.0, t0 + 1e6], 4, 1, &opts()).unwrap();
    let y = resample(&x, 1, 4, 1, &opts()).unwrap();
    assert_eq!(z, vec![y[0], *y.last().unwrap()]);
}

#[test]
fn interp_identity_ratio_is_linear_interpolation() {
    let x = [0.0, 1.0, 4.0, 9.0];
    let z = interp_to_times(
        &x,
        1,
        10.0,
        2.0,
        &[10.0, 10.25, 10.5, 11.0, 11.4],
        1,
        1,
        &opts(),
    )
    .unwrap();
    let want = [0.0, 0.5, 1.0, 4.0, 8.0];
    for (a, b) in z.iter().zip(&want) {
        assert!((a - b).abs() < 1e-12, "{z:?}");
    }
}

#[test]
fn interp_validates_times() {
    let x = [0.0; 10];
    assert!(matches!(
        interp_to_times(&x, 1, 0.0, 1.0, &[1.0, 0.5], 1, 1, &opts()),
        Err(ResampleError::BadTimes(_))
    ));
    assert!(matches!(
        interp_to_times(&x, 1, 0.0, 1.0, &[f64::NAN], 1, 1, &opts()),
        Err(ResampleError::BadTimes(_))
    ));
    assert!(matches!(
        interp_to_times(&x, 1, 0.0, -1.0, &[0.0], 1, 1, &opts()),
        Err(ResampleError::InvalidOption(_))
    ));
    assert!(matches!(
        interp_to_times::<f64>(&[], 1, 0.0, 1.0, &[0.0], 1, 1, &opts()),
        Err(ResampleError::Empty)
    ));
    assert_eq!(
        interp_to_times::<f64>(&[], 1, 0.0, 1.0, &[], 1, 1, &opts()).unwrap(),
        Vec::<f64>::new()
    );
}
