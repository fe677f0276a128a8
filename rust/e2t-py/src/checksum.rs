//! Bindings of `e2t_core::checksum`: the CRC32C of Zarr v3 chunks and shard indexes.

use e2t_core::checksum;
use pyo3::buffer::PyBuffer;
use pyo3::prelude::*;

use crate::errors::value_error;

/// CRC32C (Castagnoli) of a bytes-like object (bytes, memoryview of an mmap, ndarray),
/// computed with the CPU's CRC instructions where it has them; the GIL is released.
#[pyfunction]
fn crc32c(py: Python<'_>, data: &Bound<'_, PyAny>) -> PyResult<u32> {
    let buf = PyBuffer::<u8>::get(data)
        .map_err(|e| value_error(format!("not a bytes-like object ({e})")))?;
    if !buf.is_c_contiguous() {
        return Err(value_error("buffer is not contiguous"));
    }
    let (p, n) = (buf.buf_ptr() as usize, buf.len_bytes());
    // SAFETY: `buf` keeps the exporter's memory alive for this call; it is only read.
    let crc =
        py.detach(|| checksum::crc32c(unsafe { std::slice::from_raw_parts(p as *const u8, n) }));
    drop(buf);
    Ok(crc)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(crc32c, m)?)?;
    Ok(())
}
