//! numpy arrays in and out: the float64 inputs (anything numpy converts to float64),
//! their data in C order, the length and shape checks, and results back as arrays.

use std::borrow::Cow;

use numpy::ndarray::{Array2, Dimension, Ix2};
use numpy::{
    AllowTypeChange, Element, IntoPyArray, PyArray2, PyArrayLike1, PyArrayLike2, PyArrayLike3,
    PyReadonlyArray, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::errors::value_error;

pub(crate) type In1<'py> = PyArrayLike1<'py, f64, AllowTypeChange>;
pub(crate) type In2<'py> = PyArrayLike2<'py, f64, AllowTypeChange>;
pub(crate) type In3<'py> = PyArrayLike3<'py, f64, AllowTypeChange>;

/// The data of an array in C order, borrowed when the array is C-contiguous.
pub(crate) fn data<'a, T: Element + Copy, D: Dimension>(
    a: &'a PyReadonlyArray<'_, T, D>,
) -> Cow<'a, [T]> {
    // `as_slice` also accepts Fortran-contiguous arrays: check the order first.
    if a.is_c_contiguous() {
        if let Ok(s) = a.as_slice() {
            return Cow::Borrowed(s);
        }
    }
    Cow::Owned(a.as_array().iter().copied().collect())
}

pub(crate) fn check_len(name: &str, got: usize, want: usize) -> PyResult<()> {
    if got == want {
        Ok(())
    } else {
        Err(value_error(format!(
            "{name}: expected {want} entries (one per muscle / variable), got {got}"
        )))
    }
}

/// Rows of a `(n, >= K)` array, keeping the first `K` columns.
pub(crate) fn rows<const K: usize>(
    name: &str,
    a: &PyReadonlyArray<'_, f64, Ix2>,
    n: usize,
) -> PyResult<Vec<[f64; K]>> {
    let shape = a.shape();
    if shape[0] != n || shape[1] < K {
        return Err(value_error(format!(
            "{name}: expected shape ({n}, >={K}), got ({}, {})",
            shape[0], shape[1]
        )));
    }
    let v = a.as_array();
    Ok((0..n).map(|i| std::array::from_fn(|j| v[[i, j]])).collect())
}

/// The first `K` columns of a `(n, >= K)` array, row-major.
pub(crate) fn flat_rows<const K: usize>(
    name: &str,
    a: &PyReadonlyArray<'_, f64, Ix2>,
    n: usize,
) -> PyResult<Vec<f64>> {
    Ok(rows::<K>(name, a, n)?.into_iter().flatten().collect())
}

/// Row-major values back as an `(n, c)` array.
pub(crate) fn array2(
    py: Python<'_>,
    v: Vec<f64>,
    n: usize,
    c: usize,
) -> PyResult<Bound<'_, PyArray2<f64>>> {
    let out = Array2::from_shape_vec((n, c), v).map_err(|e| value_error(e.to_string()))?;
    Ok(out.into_pyarray(py))
}
