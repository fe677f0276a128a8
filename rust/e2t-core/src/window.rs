//! The window index of the training loaders: which `(session, start)` windows a split
//! yields, from each session's length and its valid (non-IK-failure) runs.
//!
//! A window is `window` samples starting at `start`; with padding it reads
//! `[start - pad_left, start + window + pad_right)`. Windows step by `stride`. With
//! `require_valid`, a window's core `[start, start + window)` lies inside one valid run
//! (as emg2pose's loader does: windows that touch an IK failure are skipped); otherwise
//! windows tile the whole session and the loader returns the mask. The padding always
//! lies inside the session.
//!
//! With `jitter`, each run's (or session's) first window is offset by a random amount in
//! `[0, min(stride, slack + 1))`, drawn from a SplitMix64 stream seeded by `(seed, epoch,
//! session, run)`: the index is deterministic for a given seed and epoch, different per
//! epoch, and independent of how many sessions or runs come before.

use crate::error::{invalid, Error};

/// How to cut windows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowSpec {
    pub window: u64,
    pub stride: u64,
    pub pad_left: u64,
    pub pad_right: u64,
    pub jitter: bool,
    pub require_valid: bool,
    pub seed: u64,
    pub epoch: u64,
}

/// A valid run of one session: `[start, start + len)` in samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Run {
    pub session: u32,
    pub start: u64,
    pub len: u64,
}

/// SplitMix64 (Steele, Lea and Flood, 2014): a tiny, well-mixed generator whose stream
/// is fixed by its definition, so indices stay the same across library versions.
#[inline]
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn offset(spec: &WindowSpec, session: u32, run: u64, slack: u64) -> u64 {
    if !spec.jitter {
        return 0;
    }
    let span = spec.stride.min(slack + 1);
    if span <= 1 {
        return 0;
    }
    let mut s = spec.seed ^ splitmix64(&mut (spec.epoch.wrapping_mul(0xD1B5_4A32_D192_ED03)));
    s ^= (session as u64).wrapping_mul(0xA24B_AED4_963E_E407)
        ^ run.wrapping_mul(0x9FB2_1C65_1E98_DF25);
    // unbiased enough for span << 2^64: take the high bits of a 128-bit product
    ((splitmix64(&mut s) as u128 * span as u128) >> 64) as u64
}

/// Most windows an index may hold (16 bytes each: 4 GiB): a larger request is an
/// error, not an allocation that aborts the process.
pub const MAX_WINDOWS: usize = 1 << 28;

/// Appends the windows of one span `[lo, hi)` (a valid run, or the whole session).
fn cut(
    spec: &WindowSpec,
    session: u32,
    run: u64,
    lo: u64,
    hi: u64,
    total: u64,
    out: &mut Vec<(u32, u64)>,
) -> Result<(), Error> {
    // the core must lie in [lo, hi), the padded window in [0, total)
    let first = lo.max(spec.pad_left);
    let last_end = hi.min(total.saturating_sub(spec.pad_right));
    if last_end < first.saturating_add(spec.window) {
        return Ok(());
    }
    let slack = last_end - first - spec.window;
    let start = first + offset(spec, session, run, slack);
    let n = (last_end - start - spec.window) / spec.stride + 1;
    if n > (MAX_WINDOWS - out.len()) as u64 {
        return invalid(format!(
            "the window index would hold more than {MAX_WINDOWS} windows (session {session} alone has {n}): \
             a larger stride, fewer sessions, or a session length that is wrong"
        ));
    }
    out.try_reserve(n as usize)
        .map_err(|e| Error::Invalid(format!("no memory for {n} windows: {e}")))?;
    out.extend((0..n).map(|k| (session, start + k * spec.stride)));
    Ok(())
}

/// The windows, as `(session, start)` in session order, then time order.
///
/// `lengths[s]` is session `s`'s number of samples; `runs` its valid runs (any order).
pub fn window_index(
    lengths: &[u64],
    runs: &[Run],
    spec: &WindowSpec,
) -> Result<Vec<(u32, u64)>, Error> {
    if spec.window == 0 {
        return invalid("window must be at least 1 sample");
    }
    if spec.stride == 0 {
        return invalid("stride must be at least 1 sample");
    }
    let mut out = Vec::new();
    if spec.require_valid {
        let mut sorted: Vec<Run> = runs.to_vec();
        sorted.sort_by_key(|r| (r.session, r.start));
        let mut k = 0u64;
        let mut prev = u32::MAX;
        for r in &sorted {
            let total = *lengths.get(r.session as usize).ok_or_else(|| {
                Error::Invalid(format!(
                    "run of session {} but only {} sessions",
                    r.session,
                    lengths.len()
                ))
            })?;
            if r.start.checked_add(r.len).is_none_or(|end| end > total) {
                return invalid(format!(
                    "run [{}, {}) of session {} is past its {} samples",
                    r.start,
                    r.start.saturating_add(r.len),
                    r.session,
                    total
                ));
            }
            if r.session != prev {
                k = 0;
                prev = r.session;
            }
            cut(
                spec,
                r.session,
                k,
                r.start,
                r.start + r.len,
                total,
                &mut out,
            )?;
            k += 1;
        }
    } else {
        for (s, &total) in lengths.iter().enumerate() {
            cut(spec, s as u32, 0, 0, total, total, &mut out)?;
        }
    }
    Ok(out)
}

/// Valid runs `(start, len)` of a mask.
pub fn runs_of(mask: &[bool]) -> Vec<(u64, u64)> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < mask.len() {
        if mask[i] {
            let s = i;
            while i < mask.len() && mask[i] {
                i += 1;
            }
            out.push((s as u64, (i - s) as u64));
        } else {
            i += 1;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(window: u64, stride: u64) -> WindowSpec {
        WindowSpec {
            window,
            stride,
            pad_left: 0,
            pad_right: 0,
            jitter: false,
            require_valid: true,
            seed: 0,
            epoch: 0,
        }
    }

    /// A plain enumeration of all valid windows, the oracle.
    fn brute(lengths: &[u64], masks: &[Vec<bool>], sp: &WindowSpec) -> Vec<(u32, u64)> {
        let mut out = Vec::new();
        for (s, &n) in lengths.iter().enumerate() {
            for (start, len) in runs_of(&masks[s]) {
                let lo = start.max(sp.pad_left);
                let hi = (start + len).min(n.saturating_sub(sp.pad_right));
                let mut t = lo;
                while t + sp.window <= hi {
                    assert!(masks[s][t as usize..(t + sp.window) as usize]
                        .iter()
                        .all(|&v| v));
                    out.push((s as u32, t));
                    t += sp.stride;
                }
            }
        }
        out
    }

    fn lcg(x: &mut u64) -> u64 {
        *x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        *x >> 33
    }

    #[test]
    fn matches_brute_force_on_random_masks() {
        let mut r = 7u64;
        for trial in 0..200 {
            let ns = 1 + (lcg(&mut r) % 4) as usize;
            let lengths: Vec<u64> = (0..ns).map(|_| 50 + lcg(&mut r) % 400).collect();
            let masks: Vec<Vec<bool>> = lengths
                .iter()
                .map(|&n| {
                    let mut m = vec![true; n as usize];
                    for _ in 0..(lcg(&mut r) % 5) {
                        let a = (lcg(&mut r) % n) as usize;
                        let b = (a + (lcg(&mut r) % 40) as usize).min(n as usize);
                        m[a..b].iter_mut().for_each(|v| *v = false);
                    }
                    m
                })
                .collect();
            let runs: Vec<Run> = masks
                .iter()
                .enumerate()
                .flat_map(|(s, m)| {
                    runs_of(m).into_iter().map(move |(start, len)| Run {
                        session: s as u32,
                        start,
                        len,
                    })
                })
                .collect();
            let mut sp = spec(1 + lcg(&mut r) % 60, 1 + lcg(&mut r) % 60);
            sp.pad_left = lcg(&mut r) % 10;
            sp.pad_right = lcg(&mut r) % 10;
            let got = window_index(&lengths, &runs, &sp).unwrap();
            assert_eq!(got, brute(&lengths, &masks, &sp), "trial {trial}");
        }
    }

    #[test]
    fn jitter_is_deterministic_bounded_and_varies_by_epoch() {
        let lengths = vec![10_000u64, 7_000];
        let runs = vec![
            Run {
                session: 0,
                start: 0,
                len: 10_000,
            },
            Run {
                session: 1,
                start: 100,
                len: 3_000,
            },
            Run {
                session: 1,
                start: 4_000,
                len: 3_000,
            },
        ];
        let mut sp = spec(500, 400);
        sp.jitter = true;
        sp.seed = 42;
        let a = window_index(&lengths, &runs, &sp).unwrap();
        let b = window_index(&lengths, &runs, &sp).unwrap();
        assert_eq!(a, b);
        sp.epoch = 1;
        let c = window_index(&lengths, &runs, &sp).unwrap();
        assert_ne!(a, c);
        for &(s, t) in a.iter().chain(&c) {
            let inside = runs
                .iter()
                .any(|r| r.session == s && t >= r.start && t + 500 <= r.start + r.len);
            assert!(inside, "window ({s}, {t}) leaves its run");
        }
        // offsets stay below the stride: the first window of each run starts within one stride
        for r in &runs {
            let first = a
                .iter()
                .filter(|w| w.0 == r.session && w.1 >= r.start && w.1 < r.start + r.len)
                .map(|w| w.1)
                .min()
                .unwrap();
            assert!(first - r.start < 400);
        }
    }

    #[test]
    fn tiling_without_validity_covers_the_session_and_respects_padding() {
        let mut sp = spec(100, 100);
        sp.require_valid = false;
        sp.pad_left = 10;
        sp.pad_right = 5;
        let w = window_index(&[1_000], &[], &sp).unwrap();
        assert_eq!(w.first(), Some(&(0, 10)));
        assert!(w.iter().all(|&(_, t)| t >= 10 && t + 100 + 5 <= 1_000));
        assert_eq!(w.len(), 9); // starts 10, 110, ..., 810 (810 + 105 <= 1000; 910 + 105 > 1000)
    }

    #[test]
    fn a_huge_index_is_an_error_not_an_abort() {
        let mut sp = spec(2000, 2000);
        sp.require_valid = false;
        let e = window_index(&[1u64 << 40], &[], &sp).unwrap_err();
        assert!(e.message().contains("more than"), "{e}");
        sp.require_valid = true;
        let runs = [Run {
            session: 0,
            start: 0,
            len: 1 << 40,
        }];
        assert!(window_index(&[1u64 << 40], &runs, &sp).is_err());
        let runs = [Run {
            session: 0,
            start: u64::MAX - 1,
            len: 5,
        }];
        assert!(window_index(&[10], &runs, &sp).is_err());
    }

    #[test]
    fn bad_arguments_are_errors() {
        assert!(window_index(&[10], &[], &spec(0, 1)).is_err());
        assert!(window_index(&[10], &[], &spec(1, 0)).is_err());
        assert!(window_index(
            &[10],
            &[Run {
                session: 0,
                start: 5,
                len: 10
            }],
            &spec(2, 1)
        )
        .is_err());
        assert!(window_index(
            &[10],
            &[Run {
                session: 3,
                start: 0,
                len: 1
            }],
            &spec(2, 1)
        )
        .is_err());
    }
}
