//! Bindings of `e2t_core::muscle`: MuJoCo's muscle functions, vectorised over muscles.
//!
//! Arrays are float64 (anything numpy can convert to float64 is accepted); shapes are
//! validated and a mismatch raises `ValueError`.

use e2t_core::muscle::{self, NDYN, NPRM};
use numpy::{IntoPyArray, PyArray1, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{check_len, data, flat_rows, rows, In1, In2};
use crate::errors::raise;

/// `n` values, one per muscle, written by `f`.
fn per_muscle(
    py: Python<'_>,
    n: usize,
    f: impl FnOnce(&mut [f64]) -> Result<(), e2t_core::Error>,
) -> PyResult<Bound<'_, PyArray1<f64>>> {
    let mut out = vec![0.0; n];
    f(&mut out).map_err(raise)?;
    Ok(out.into_pyarray(py))
}

/// Muscle gain of every muscle, as MuJoCo's `mju_muscleGain` per muscle.
#[pyfunction]
fn muscle_gain<'py>(
    py: Python<'py>,
    length: In1<'py>,
    velocity: In1<'py>,
    lengthrange: In2<'py>,
    acc0: In1<'py>,
    gainprm: In2<'py>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let n = length.len();
    check_len("velocity", velocity.len(), n)?;
    check_len("acc0", acc0.len(), n)?;
    let lr = rows::<2>("lengthrange", &lengthrange, n)?;
    let prm = flat_rows::<NPRM>("gainprm", &gainprm, n)?;
    let (le, ve, acc0) = (data(&length), data(&velocity), data(&acc0));
    per_muscle(py, n, |out| {
        muscle::muscle_gain(&le, &ve, &lr, &acc0, &prm, NPRM, out)
    })
}

/// Muscle bias (passive force) of every muscle, as MuJoCo's `mju_muscleBias`.
#[pyfunction]
fn muscle_bias<'py>(
    py: Python<'py>,
    length: In1<'py>,
    lengthrange: In2<'py>,
    acc0: In1<'py>,
    biasprm: In2<'py>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let n = length.len();
    check_len("acc0", acc0.len(), n)?;
    let lr = rows::<2>("lengthrange", &lengthrange, n)?;
    let prm = flat_rows::<NPRM>("biasprm", &biasprm, n)?;
    let (le, acc0) = (data(&length), data(&acc0));
    per_muscle(py, n, |out| {
        muscle::muscle_bias(&le, &lr, &acc0, &prm, NPRM, out)
    })
}

/// Activation rate of every muscle, as MuJoCo's `mju_muscleDynamics`.
#[pyfunction]
fn muscle_dynamics<'py>(
    py: Python<'py>,
    ctrl: In1<'py>,
    act: In1<'py>,
    dynprm: In2<'py>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let n = ctrl.len();
    check_len("act", act.len(), n)?;
    let prm = flat_rows::<NDYN>("dynprm", &dynprm, n)?;
    let (ctrl, act) = (data(&ctrl), data(&act));
    per_muscle(py, n, |out| {
        muscle::muscle_dynamics(&ctrl, &act, &prm, NDYN, out)
    })
}

/// Activation after one Euler step `act + dt * actdot`, clamped to `actrange` (n, 2)
/// when given (as `mj_step` does for `actlimited` actuators).
#[pyfunction]
#[pyo3(signature = (ctrl, act, dynprm, dt, actrange=None))]
fn next_activation<'py>(
    py: Python<'py>,
    ctrl: In1<'py>,
    act: In1<'py>,
    dynprm: In2<'py>,
    dt: f64,
    actrange: Option<In2<'py>>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let n = ctrl.len();
    check_len("act", act.len(), n)?;
    let prm = flat_rows::<NDYN>("dynprm", &dynprm, n)?;
    let ar = match &actrange {
        Some(a) => Some(rows::<2>("actrange", a, n)?),
        None => None,
    };
    let (ctrl, act) = (data(&ctrl), data(&act));
    per_muscle(py, n, |out| {
        muscle::next_activation(&ctrl, &act, &prm, NDYN, dt, ar.as_deref(), out)
    })
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(muscle_gain, m)?)?;
    m.add_function(wrap_pyfunction!(muscle_bias, m)?)?;
    m.add_function(wrap_pyfunction!(muscle_dynamics, m)?)?;
    m.add_function(wrap_pyfunction!(next_activation, m)?)?;
    Ok(())
}
