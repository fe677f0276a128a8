//! Bindings of `e2t_core::blosc`: the loaders' decode of window rows from Blosc chunks.
//! The batches and their threads are `e2t_core::blosc::{gather_windows,
//! decompress_into}`; this takes the chunks' bytes and the outputs from Python and runs
//! them with the GIL released.

use e2t_core::blosc::{self, BatchError, GatherTask};
use numpy::{PyArray1, PyArray3, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::buffer::PyBuffer;
use pyo3::prelude::*;

use crate::errors::{raise, value_error};

/// A chunk's bytes, exported by its Python object for as long as this lives.
struct Bytes(PyBuffer<u8>);

impl AsRef<[u8]> for Bytes {
    fn as_ref(&self) -> &[u8] {
        let n = self.0.len_bytes();
        if n == 0 {
            return &[];
        }
        // SAFETY: the export keeps the exporter's memory alive until the PyBuffer is
        // released (when `self` drops) and `bytes_of` checked it is contiguous; it is
        // only read, and the loaders' exporters (bytes, read-only mmaps) never change.
        unsafe { std::slice::from_raw_parts(self.0.buf_ptr() as *const u8, n) }
    }
}

/// Task `k`'s chunk: a contiguous bytes-like object.
fn bytes_of(k: usize, src: &Bound<'_, PyAny>) -> PyResult<Bytes> {
    let buf = PyBuffer::<u8>::get(src)
        .map_err(|e| value_error(format!("task {k}: chunk is not a bytes-like object ({e})")))?;
    if !buf.is_c_contiguous() {
        return Err(value_error(format!(
            "task {k}: chunk buffer is not contiguous"
        )));
    }
    Ok(Bytes(buf))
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
    let s = out.shape();
    let shape = [s[0], s[1], s[2]];
    let mut plan = Vec::with_capacity(tasks.len());
    for (k, (src, rows, r0, r1, window, offset)) in tasks.into_iter().enumerate() {
        let task = GatherTask {
            src: bytes_of(k, &src)?,
            rows,
            r0,
            r1,
            window,
            offset,
        };
        task.check(shape)
            .map_err(|error| raise(BatchError::Task { task: k, error }))?;
        plan.push(task);
    }
    // `as_slice_mut` also takes a Fortran-ordered array, whose windows would be
    // filled in the wrong order.
    let c_order = out.is_c_contiguous();
    let mut rw = out.try_readwrite()?;
    let out = match rw.as_slice_mut() {
        Ok(s) if c_order => s,
        _ => return Err(value_error("out must be a C-contiguous float32 array")),
    };
    py.detach(|| blosc::gather_windows(&plan, out, shape, threads))
        .map_err(raise)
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
    let mut srcs = Vec::with_capacity(tasks.len());
    let mut outs = Vec::with_capacity(tasks.len());
    for (k, (src, out)) in tasks.iter().enumerate() {
        srcs.push(bytes_of(k, src)?);
        outs.push(out.try_readwrite()?);
    }
    let mut jobs = Vec::with_capacity(outs.len());
    for (k, (src, out)) in srcs.into_iter().zip(outs.iter_mut()).enumerate() {
        let out = out.as_slice_mut().map_err(|_| {
            value_error(format!(
                "task {k}: out must be a C-contiguous float32 array"
            ))
        })?;
        jobs.push((src, out));
    }
    py.detach(|| blosc::decompress_into(jobs, threads))
        .map_err(raise)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(blosc_gather, m)?)?;
    m.add_function(wrap_pyfunction!(blosc_decompress_into, m)?)?;
    Ok(())
}
