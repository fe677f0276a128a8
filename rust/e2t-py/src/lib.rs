//! The private compiled module `e2t._core`: thin wrappers around `e2t-core`.
use pyo3::prelude::*;

mod arrays;
mod blosc;
mod boxqp;
mod checksum;
mod condition;
mod errors;
mod muscle;
mod resample;
mod stepper;
mod tendon;
mod track;
mod window;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    resample::register(m)?;
    blosc::register(m)?;
    checksum::register(m)?;
    condition::register(m)?;
    muscle::register(m)?;
    boxqp::register(m)?;
    tendon::register(m)?;
    track::register(m)?;
    window::register(m)?;
    Ok(())
}
