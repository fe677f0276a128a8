//! Bindings of `e2t_core::condition`: outlier rejection, zero-phase low-pass and the
//! white-noise estimate of a measured reference, on one run `(frames, channels)`.
//! Inputs are converted to float64; results are new arrays. The work runs with the GIL
//! released.

use e2t_core::condition::{self as core, Butterworth};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{array2, data, In2};
use crate::errors::raise;

fn block(x: &In2<'_>) -> (Vec<f64>, usize, usize) {
    let s = x.shape();
    (data(x).into_owned(), s[0], s[1])
}

type Cleaned<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<u64>>);

/// Hampel outlier rejection of a `(frames, channels)` run: returns the cleaned copy and
/// the number of samples replaced per channel.
#[pyfunction]
#[pyo3(signature = (x, half, threshold, floor=0.0))]
fn hampel<'py>(
    py: Python<'py>,
    x: In2<'py>,
    half: usize,
    threshold: f64,
    floor: f64,
) -> PyResult<Cleaned<'py>> {
    let (mut v, n, c) = block(&x);
    let replaced = py
        .detach(|| core::hampel(&mut v, n, c, half, threshold, floor))
        .map_err(raise)?;
    let counts: Vec<u64> = replaced.into_iter().map(|r| r as u64).collect();
    Ok((array2(py, v, n, c)?, counts.into_pyarray(py)))
}

/// Zero-phase Butterworth low-pass (forwards and backwards, odd-reflected ends, steady
/// start) of a `(frames, channels)` run sampled at `rate_hz`.
#[pyfunction]
#[pyo3(signature = (x, cutoff_hz, rate_hz, order=4))]
fn lowpass_zero_phase<'py>(
    py: Python<'py>,
    x: In2<'py>,
    cutoff_hz: f64,
    rate_hz: f64,
    order: usize,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let filter = Butterworth::lowpass(order, cutoff_hz, rate_hz).map_err(raise)?;
    let (mut v, n, c) = block(&x);
    py.detach(|| core::filtfilt(&filter, &mut v, n, c))
        .map_err(raise)?;
    array2(py, v, n, c)
}

/// The zero-phase response `1 / (1 + (f_a / fc)^(2 order))` of `lowpass_zero_phase` at
/// each frequency of `freqs` (Hz).
#[pyfunction]
#[pyo3(signature = (freqs, cutoff_hz, rate_hz, order=4))]
fn lowpass_gain<'py>(
    py: Python<'py>,
    freqs: Vec<f64>,
    cutoff_hz: f64,
    rate_hz: f64,
    order: usize,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let filter = Butterworth::lowpass(order, cutoff_hz, rate_hz).map_err(raise)?;
    let g: Vec<f64> = freqs.iter().map(|&f| filter.zero_phase_gain(f)).collect();
    Ok(g.into_pyarray(py))
}

/// Per channel, the standard deviation of white noise on a `(frames, channels)` run,
/// from its second differences (robust to smooth motion); NaN under 3 frames.
#[pyfunction]
fn white_noise_std<'py>(py: Python<'py>, x: In2<'py>) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (v, n, c) = block(&x);
    let sd = py
        .detach(|| core::white_noise_std(&v, n, c))
        .map_err(raise)?;
    Ok(sd.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(hampel, m)?)?;
    m.add_function(wrap_pyfunction!(lowpass_zero_phase, m)?)?;
    m.add_function(wrap_pyfunction!(lowpass_gain, m)?)?;
    m.add_function(wrap_pyfunction!(white_noise_std, m)?)?;
    Ok(())
}
