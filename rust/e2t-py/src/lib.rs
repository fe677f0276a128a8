//! The private compiled module `e2t._core`: thin wrappers around `e2t-core`.
use pyo3::prelude::*;

mod blosc;
mod checksum;
mod condition;
mod qp;
mod resample;
mod track;
mod window;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    resample::register(m)?;
    blosc::register(m)?;
    checksum::register(m)?;
    condition::register(m)?;
    qp::register(m)?;
    track::register(m)?;
    window::register(m)?;
    Ok(())
}
