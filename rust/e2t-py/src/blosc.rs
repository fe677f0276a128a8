//! Bindings of `e2t_core::blosc`: the loaders' decode of window rows from Blosc chunks.

use e2t_core::blosc::{gather_rows, Chunk};
use numpy::{PyArray1, PyArray3, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::buffer::PyBuffer;
use pyo3::prelude::*;

use crate::qp::value_error;

/// One task: rows `r0..r1` of a chunk of `rows` rows into window `window` at `offset`.
struct Task {
    src: usize, // index into the buffers
    rows: usize,
    r0: usize,
    r1: usize,
    window: usize,
    offset: usize,
}

/// Raw output pointer, shared by threads that write disjoint windows.
#[derive(Clone, Copy)]
struct Out(*mut f32);
// SAFETY: each thread writes only the windows assigned to it (window % threads).
unsafe impl Send for Out {}
unsafe impl Sync for Out {}

/// `run(0)`, ..., `run(threads - 1)`, each on its own thread (inline for one); the
/// first error, if any.
fn on_threads<F>(threads: usize, run: F) -> Result<(), String>
where
    F: Fn(usize) -> Result<(), String> + Sync,
{
    if threads <= 1 {
        return run(0);
    }
    std::thread::scope(|s| {
        let run = &run;
        let handles: Vec<_> = (0..threads).map(|t| s.spawn(move || run(t))).collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err("decode thread panicked".into()))
            })
            .collect::<Result<Vec<()>, String>>()
            .map(|_| ())
    })
}

/// Decode window rows from Blosc chunks into `out` (float32, C-contiguous, shape
/// `(windows, channels, length)`), in place.
///
/// `tasks`: a list of `(chunk, rows, r0, r1, window, offset)`: rows `r0..r1` of a
/// channel-major chunk (any bytes-like object: bytes, a memoryview of an mmap) of
/// `rows` rows and `channels` channels go to `out[window, :, offset:offset + r1 - r0]`.
/// Only the Blosc blocks holding those rows are decompressed. Runs with the GIL
/// released, on `threads` threads (windows split between them). A bad chunk raises
/// `ValueError` naming the task.
#[pyfunction]
#[pyo3(signature = (tasks, out, *, threads=1))]
fn blosc_gather<'py>(
    py: Python<'py>,
    tasks: Vec<(Bound<'py, PyAny>, usize, usize, usize, usize, usize)>,
    out: &Bound<'py, PyArray3<f32>>,
    threads: usize,
) -> PyResult<()> {
    let shape = out.shape().to_vec();
    let (n_win, cols, len) = (shape[0], shape[1], shape[2]);
    let mut bufs: Vec<PyBuffer<u8>> = Vec::with_capacity(tasks.len());
    let mut plan = Vec::with_capacity(tasks.len());
    for (k, (src, rows, r0, r1, window, offset)) in tasks.into_iter().enumerate() {
        let buf = PyBuffer::<u8>::get(&src).map_err(|e| {
            value_error(format!("task {k}: chunk is not a bytes-like object ({e})"))
        })?;
        if !buf.is_c_contiguous() {
            return Err(value_error(format!(
                "task {k}: chunk buffer is not contiguous"
            )));
        }
        if window >= n_win || r1 < r0 || offset.checked_add(r1 - r0).is_none_or(|e| e > len) {
            return Err(value_error(format!(
                "task {k}: rows {r0}..{r1} at window {window}, offset {offset} do not fit an output of shape {shape:?}"
            )));
        }
        bufs.push(buf);
        plan.push(Task {
            src: k,
            rows,
            r0,
            r1,
            window,
            offset,
        });
    }
    let srcs: Vec<(usize, usize)> = bufs
        .iter()
        .map(|b| (b.buf_ptr() as usize, b.len_bytes()))
        .collect();
    let mut rw = out.try_readwrite()?;
    let slice = rw
        .as_slice_mut()
        .map_err(|_| value_error("out must be a C-contiguous float32 array"))?;
    let ptr = Out(slice.as_mut_ptr());
    let per = cols * len;
    let threads = threads.clamp(1, n_win.max(1));
    let run = |t: usize| -> Result<(), String> {
        for task in plan.iter().filter(|task| task.window % threads == t) {
            let (p, n) = srcs[task.src];
            // SAFETY: the PyBuffer in `bufs` keeps the exporter's memory alive and
            // unchanged for this call; it is read only.
            let src = unsafe { std::slice::from_raw_parts(p as *const u8, n) };
            // SAFETY: windows are disjoint blocks of `per` values inside `out`, and
            // only this thread touches window `task.window`.
            let dest =
                unsafe { std::slice::from_raw_parts_mut({ ptr }.0.add(task.window * per), per) };
            Chunk::new(src)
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
                .map_err(|e| format!("task {}: {e}", task.src))?;
        }
        Ok(())
    };
    let result = py.detach(|| on_threads(threads, run));
    drop(bufs);
    result.map_err(value_error)
}

/// Decompress whole Blosc buffers into float32 arrays, in place: `tasks` is a list of
/// `(chunk, out)` with `out` a C-contiguous float32 array of exactly the chunk's
/// decompressed size. Runs with the GIL released on `threads` threads (tasks split
/// between them). A bad chunk raises `ValueError` naming the task.
#[pyfunction]
#[pyo3(signature = (tasks, *, threads=1))]
fn blosc_decompress_into<'py>(
    py: Python<'py>,
    tasks: Vec<(Bound<'py, PyAny>, Bound<'py, PyArray1<f32>>)>,
    threads: usize,
) -> PyResult<()> {
    let mut bufs: Vec<PyBuffer<u8>> = Vec::with_capacity(tasks.len());
    let mut outs = Vec::with_capacity(tasks.len());
    for (k, (src, out)) in tasks.iter().enumerate() {
        let buf = PyBuffer::<u8>::get(src).map_err(|e| {
            value_error(format!("task {k}: chunk is not a bytes-like object ({e})"))
        })?;
        if !buf.is_c_contiguous() {
            return Err(value_error(format!(
                "task {k}: chunk buffer is not contiguous"
            )));
        }
        bufs.push(buf);
        outs.push(out.try_readwrite()?);
    }
    let mut jobs: Vec<(usize, usize, Out, usize)> = Vec::with_capacity(outs.len());
    for (k, o) in outs.iter_mut().enumerate() {
        let sl = o.as_slice_mut().map_err(|_| {
            value_error(format!(
                "task {k}: out must be a C-contiguous float32 array"
            ))
        })?;
        jobs.push((
            bufs[k].buf_ptr() as usize,
            bufs[k].len_bytes(),
            Out(sl.as_mut_ptr()),
            sl.len(),
        ));
    }
    let threads = threads.clamp(1, jobs.len().max(1));
    let run = |t: usize| -> Result<(), String> {
        for (k, &(p, n, out, len)) in jobs.iter().enumerate().filter(|(k, _)| k % threads == t) {
            // SAFETY: `bufs` keeps each source alive and unchanged; each output array
            // is borrowed mutably once (`outs`) and written by one thread only.
            let src = unsafe { std::slice::from_raw_parts(p as *const u8, n) };
            let dest = unsafe { std::slice::from_raw_parts_mut(out.0 as *mut u8, len * 4) };
            let chunk = Chunk::new(src).map_err(|e| format!("task {k}: {e}"))?;
            if chunk.nbytes() != len * 4 {
                return Err(format!(
                    "task {k}: chunk holds {} bytes, the output {}",
                    chunk.nbytes(),
                    len * 4
                ));
            }
            chunk
                .get_items(0, chunk.nbytes() / chunk.typesize(), dest)
                .map_err(|e| format!("task {k}: {e}"))?;
        }
        Ok(())
    };
    let result = py.detach(|| on_threads(threads, run));
    drop(outs);
    drop(bufs);
    result.map_err(value_error)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(blosc_gather, m)?)?;
    m.add_function(wrap_pyfunction!(blosc_decompress_into, m)?)?;
    Ok(())
}
