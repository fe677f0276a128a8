//! Batches of decode tasks split between threads: [`gather_windows`] (rows of many
//! chunks into the windows of one output) and [`decompress_into`] (whole chunks into
//! outputs of their own). Each thread owns a disjoint part of the output, handed to it
//! as `&mut` slices: no two threads can write the same values.

use std::fmt;

use super::{bytes_mut, gather_rows, BloscError, Chunk};

/// What went wrong in a batch of decode tasks ([`gather_windows`], [`decompress_into`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BatchError {
    /// Task `task` (its index in the batch) does not fit the output or failed to decode.
    Task { task: usize, error: BloscError },
    /// A decoding thread panicked.
    Panicked,
}

impl fmt::Display for BatchError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BatchError::Task { task, error } => write!(f, "task {task}: {error}"),
            BatchError::Panicked => f.write_str("decode thread panicked"),
        }
    }
}

impl std::error::Error for BatchError {}

/// `work(t, part)` for every part, part `t` on a thread of its own (inline when there is
/// one part); the first error in the parts' order, if any.
fn on_threads<P, F>(parts: Vec<P>, work: F) -> Result<(), BatchError>
where
    P: Send,
    F: Fn(usize, P) -> Result<(), BatchError> + Sync,
{
    if parts.len() <= 1 {
        return parts.into_iter().try_for_each(|p| work(0, p));
    }
    std::thread::scope(|s| {
        let work = &work;
        let handles: Vec<_> = parts
            .into_iter()
            .enumerate()
            .map(|(t, p)| s.spawn(move || work(t, p)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or(Err(BatchError::Panicked)))
            .collect::<Result<Vec<()>, BatchError>>()
            .map(|_| ())
    })
}

/// One task of [`gather_windows`]: rows `r0..r1` of the channel-major chunk `src`, of
/// `rows` rows, go to window `window` of the output from sample `offset` on.
#[derive(Debug, Clone)]
pub struct GatherTask<S> {
    /// The compressed chunk (anything holding its bytes).
    pub src: S,
    pub rows: usize,
    pub r0: usize,
    pub r1: usize,
    pub window: usize,
    pub offset: usize,
}

impl<S> GatherTask<S> {
    /// Whether the task's rows fit an output of shape `(windows, channels, length)`.
    pub fn check(&self, shape: [usize; 3]) -> Result<(), BloscError> {
        let (r0, r1, window, offset) = (self.r0, self.r1, self.window, self.offset);
        if window >= shape[0] || r1 < r0 || offset.checked_add(r1 - r0).is_none_or(|e| e > shape[2])
        {
            return Err(BloscError::Shape(format!(
                "rows {r0}..{r1} at window {window}, offset {offset} do not fit an output of shape {shape:?}"
            )));
        }
        Ok(())
    }
}

/// Decodes `tasks` into `out`, a C-order float32 block of shape `(windows, channels,
/// length)`: task `k` puts channel `c`'s rows into `out[window, c, offset..]`. Only the
/// Blosc blocks holding those rows are decompressed. Runs on `threads` threads (clamped
/// to 1..=windows), window `w` and the tasks writing it on thread `w % threads`, each
/// thread's tasks in their order; each thread stops at its first error, and the error
/// returned is that of the lowest-numbered failing thread. Every task is checked
/// against the output before any is decoded.
///
/// # Panics
///
/// If `out` does not hold `windows * channels * length` values.
pub fn gather_windows<S: AsRef<[u8]> + Sync>(
    tasks: &[GatherTask<S>],
    out: &mut [f32],
    shape: [usize; 3],
    threads: usize,
) -> Result<(), BatchError> {
    let [n_win, cols, len] = shape;
    let per = cols * len;
    assert_eq!(out.len(), n_win * per, "output of shape {shape:?}");
    for (task, t) in tasks.iter().enumerate() {
        t.check(shape)
            .map_err(|error| BatchError::Task { task, error })?;
    }
    let threads = threads.clamp(1, n_win.max(1));
    // The windows dealt out: thread t owns windows t, t + threads, ... (its `i`-th block
    // is window `t + i * threads`), so no two threads share any part of `out`.
    let mut parts: Vec<Vec<&mut [f32]>> = (0..threads).map(|_| Vec::new()).collect();
    if per == 0 {
        (0..n_win).for_each(|w| parts[w % threads].push(&mut []));
    } else {
        for (w, block) in out.chunks_exact_mut(per).enumerate() {
            parts[w % threads].push(block);
        }
    }
    on_threads(parts, |t, mut blocks| {
        for (k, task) in tasks.iter().enumerate() {
            if task.window % threads != t {
                continue;
            }
            let dest = &mut *blocks[task.window / threads];
            Chunk::new(task.src.as_ref())
                .and_then(|c| {
                    gather_rows(
                        &c,
                        task.rows,
                        cols,
                        task.r0..task.r1,
                        dest,
                        len,
                        task.offset,
                    )
                })
                .map_err(|error| BatchError::Task { task: k, error })?;
        }
        Ok(())
    })
}

/// Decompresses whole chunks into float32 outputs: task `k` is `(src, out)` with `out`
/// exactly the chunk's decompressed size. Runs on `threads` threads (clamped to
/// 1..=tasks), task `k` on thread `k % threads`; errors as in [`gather_windows`].
pub fn decompress_into<S: AsRef<[u8]> + Send>(
    tasks: Vec<(S, &mut [f32])>,
    threads: usize,
) -> Result<(), BatchError> {
    let threads = threads.clamp(1, tasks.len().max(1));
    let mut parts: Vec<Vec<(usize, S, &mut [f32])>> = (0..threads).map(|_| Vec::new()).collect();
    for (k, (src, out)) in tasks.into_iter().enumerate() {
        parts[k % threads].push((k, src, out));
    }
    on_threads(parts, |_, part| {
        for (k, src, out) in part {
            let task = |error| BatchError::Task { task: k, error };
            let chunk = Chunk::new(src.as_ref()).map_err(task)?;
            let dest = bytes_mut(out);
            if chunk.nbytes() != dest.len() {
                return Err(task(BloscError::Shape(format!(
                    "chunk holds {} bytes, the output {}",
                    chunk.nbytes(),
                    dest.len()
                ))));
            }
            chunk
                .get_items(0, chunk.nbytes() / chunk.typesize(), dest)
                .map_err(task)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::super::compress;
    use super::super::tests::{bytes, signal};
    use super::*;

    /// A batch: `n_win` windows of `cols` x `len`, each filled from two chunks.
    fn batch(
        n_win: usize,
        cols: usize,
        len: usize,
    ) -> (Vec<Vec<u8>>, Vec<GatherTask<usize>>, Vec<f32>) {
        let rows = 40;
        let mut chunks = Vec::new();
        let mut tasks = Vec::new();
        let mut want = vec![-1.0f32; n_win * cols * len];
        for w in 0..n_win {
            for (half, offset) in [(0, 0), (1, len / 2)] {
                let k = chunks.len();
                let x: Vec<f32> = signal(rows, cols).iter().map(|v| v + k as f32).collect();
                chunks.push(compress(&bytes(&x), 4, "lz4", 5, 1, 64).unwrap());
                let (r0, n) = (3 + 5 * half, len / 2);
                for c in 0..cols {
                    let at = (w * cols + c) * len + offset;
                    want[at..at + n].copy_from_slice(&x[c * rows + r0..c * rows + r0 + n]);
                }
                tasks.push(GatherTask {
                    src: k,
                    rows,
                    r0,
                    r1: r0 + n,
                    window: w,
                    offset,
                });
            }
        }
        (chunks, tasks, want)
    }

    fn with_src<'a>(
        tasks: &[GatherTask<usize>],
        chunks: &'a [Vec<u8>],
    ) -> Vec<GatherTask<&'a [u8]>> {
        let task = |t: &GatherTask<usize>| GatherTask {
            src: &chunks[t.src][..],
            rows: t.rows,
            r0: t.r0,
            r1: t.r1,
            window: t.window,
            offset: t.offset,
        };
        tasks.iter().map(task).collect()
    }

    #[test]
    fn a_batch_gathers_the_same_on_any_number_of_threads() {
        let (n_win, cols, len) = (7, 3, 20);
        let (chunks, tasks, want) = batch(n_win, cols, len);
        let tasks = with_src(&tasks, &chunks);
        for threads in [0, 1, 2, 3, 7, 64] {
            let mut out = vec![-1.0f32; n_win * cols * len];
            gather_windows(&tasks, &mut out, [n_win, cols, len], threads).unwrap();
            assert_eq!(out, want, "{threads} threads");
        }
        // nothing to do: an empty batch, an empty output
        gather_windows::<&[u8]>(&[], &mut [], [0, 3, 20], 4).unwrap();
        gather_windows::<&[u8]>(&[], &mut [], [5, 0, 20], 4).unwrap();
    }

    #[test]
    fn a_batch_names_its_failing_task() {
        let (n_win, cols, len) = (4, 2, 10);
        let (mut chunks, tasks, _) = batch(n_win, cols, len);
        chunks[5][0] = 9; // not Blosc 1
        let src = with_src(&tasks, &chunks);
        for threads in [1, 3] {
            let mut out = vec![0.0f32; n_win * cols * len];
            let e = gather_windows(&src, &mut out, [n_win, cols, len], threads).unwrap_err();
            assert!(matches!(
                e,
                BatchError::Task {
                    task: 5,
                    error: BloscError::Invalid(_)
                }
            ));
            assert!(
                e.to_string()
                    .starts_with("task 5: not a valid Blosc buffer"),
                "{e}"
            );
        }
        let mut misfit = with_src(&tasks, &chunks);
        misfit[6].offset = len - 1;
        let mut out = vec![0.0f32; n_win * cols * len];
        let e = gather_windows(&misfit, &mut out, [n_win, cols, len], 2).unwrap_err();
        assert_eq!(
            e.to_string(),
            "task 6: rows 3..8 at window 3, offset 9 do not fit an output of shape [4, 2, 10]"
        );
        assert!(out.iter().all(|&v| v == 0.0), "checked before any decode");
    }

    #[test]
    fn whole_chunks_decompress_into_their_outputs() {
        let xs: Vec<Vec<f32>> = (1..6).map(|k| signal(30 * k, 2)).collect();
        let chunks: Vec<Vec<u8>> = xs
            .iter()
            .map(|x| compress(&bytes(x), 4, "zstd", 3, 2, 0).unwrap())
            .collect();
        for threads in [0, 1, 2, 5, 9] {
            let mut outs: Vec<Vec<f32>> = xs.iter().map(|x| vec![0.0; x.len()]).collect();
            let tasks = chunks
                .iter()
                .map(|c| &c[..])
                .zip(outs.iter_mut().map(|o| &mut o[..]));
            decompress_into(tasks.collect(), threads).unwrap();
            assert_eq!(outs, xs, "{threads} threads");
        }
        let mut short = [0.0f32; 10];
        let e = decompress_into(vec![(&chunks[0][..], &mut short[..])], 1).unwrap_err();
        assert_eq!(
            e.to_string(),
            "task 0: chunk holds 240 bytes, the output 40"
        );
        decompress_into::<&[u8]>(Vec::new(), 3).unwrap();
    }
}
