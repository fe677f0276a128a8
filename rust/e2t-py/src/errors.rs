//! The one mapping from e2t-core's errors to Python exceptions: each raises
//! `ValueError` carrying the error's message (its `Display`), and so does every check
//! the bindings make themselves.

use e2t_core::blosc::BatchError;
use e2t_core::resample::ResampleError;
use pyo3::exceptions::PyValueError;
use pyo3::PyErr;

/// `ValueError(msg)`.
pub(crate) fn value_error(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// The errors of e2t-core that reach Python (the others are wrapped in these).
pub(crate) trait CoreError: std::fmt::Display {}

impl CoreError for e2t_core::Error {}
impl CoreError for ResampleError {}
impl CoreError for BatchError {}

/// An e2t-core error as the Python exception it raises: `result.map_err(raise)?`.
pub(crate) fn raise(e: impl CoreError) -> PyErr {
    value_error(e.to_string())
}
