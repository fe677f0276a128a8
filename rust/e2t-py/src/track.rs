//! Bindings of `e2t_core::track`: the `track` preset's per-frame step.

use e2t_core::boxqp::Info;
use e2t_core::track::TrackStepper;
use numpy::{
    IntoPyArray, PyArray1, PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray1,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::arrays::{check_len, data, In1, In2};
use crate::boxqp::solver_of;
use crate::errors::{raise, value_error};
use crate::stepper::{check_frame, muscle_params};

/// The tracking step (see `e2t_core::track`), with its warm start.
#[pyclass(name = "TrackStepper", module = "e2t._core")]
struct PyTrackStepper {
    inner: TrackStepper,
}

#[pymethods]
impl PyTrackStepper {
    #[new]
    #[pyo3(signature = (lengthrange, acc0, gainprm, biasprm, dynprm, dt, solver="newton", effort=0.0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        lengthrange: In2<'_>,
        acc0: In1<'_>,
        gainprm: In2<'_>,
        biasprm: In2<'_>,
        dynprm: In2<'_>,
        dt: f64,
        solver: &str,
        effort: f64,
    ) -> PyResult<Self> {
        let solver = solver_of(solver)?;
        let params = muscle_params(lengthrange, acc0, gainprm, biasprm, dynprm)?;
        let inner = TrackStepper::new(params, dt, solver, effort).map_err(raise)?;
        Ok(PyTrackStepper { inner })
    }

    /// The initial activation of a run: returns `(act, status, iterations)`.
    fn initial<'py>(
        &mut self,
        py: Python<'py>,
        qfrc: In1<'py>,
        moment: In2<'py>,
        length: In1<'py>,
        velocity: In1<'py>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, &'static str, usize)> {
        let nu = self.inner.nu();
        check_frame(&moment, qfrc.len(), length.len(), velocity.len(), nu)?;
        let mut act = vec![0.0; nu];
        let info: Info = self
            .inner
            .initial(
                &data(&qfrc),
                &data(&moment),
                &data(&length),
                &data(&velocity),
                &mut act,
            )
            .map_err(raise)?;
        Ok((act.into_pyarray(py), info.status.as_str(), info.iterations))
    }

    /// One frame: returns `(ctrl, act_next, status, iterations)`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        qfrc: In1<'py>,
        moment: In2<'py>,
        length: In1<'py>,
        velocity: In1<'py>,
        act: In1<'py>,
    ) -> PyResult<(
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
        &'static str,
        usize,
    )> {
        let nu = self.inner.nu();
        check_frame(&moment, qfrc.len(), length.len(), velocity.len(), nu)?;
        check_len("act", act.len(), nu)?;
        let mut ctrl = vec![0.0; nu];
        let mut act_next = vec![0.0; nu];
        let info = self
            .inner
            .step(
                &data(&qfrc),
                &data(&moment),
                &data(&length),
                &data(&velocity),
                &data(&act),
                &mut ctrl,
                &mut act_next,
            )
            .map_err(raise)?;
        Ok((
            ctrl.into_pyarray(py),
            act_next.into_pyarray(py),
            info.status.as_str(),
            info.iterations,
        ))
    }

    /// One frame from MuJoCo's raw arrays (see `e2t_core::track::TrackStepper::frame`):
    /// writes `ctrl` and `act_next` in place, returns `(status, iterations)`. All arrays
    /// must be C-contiguous float64 (int32 for the sparse indices), as MjData's are.
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (c, kp, kd, qpos, qvel, mass, damping, qfrc_bias, qfrc_passive, moment, rownnz, rowadr, colind, length, velocity, act, ctrl, act_next))]
    fn frame(
        &mut self,
        c: PyReadonlyArray1<'_, f64>,
        kp: f64,
        kd: f64,
        qpos: PyReadonlyArray1<'_, f64>,
        qvel: PyReadonlyArray1<'_, f64>,
        mass: PyReadonlyArray2<'_, f64>,
        damping: PyReadonlyArray1<'_, f64>,
        qfrc_bias: PyReadonlyArray1<'_, f64>,
        qfrc_passive: PyReadonlyArray1<'_, f64>,
        moment: PyReadonlyArray1<'_, f64>,
        rownnz: PyReadonlyArray1<'_, i32>,
        rowadr: PyReadonlyArray1<'_, i32>,
        colind: PyReadonlyArray1<'_, i32>,
        length: PyReadonlyArray1<'_, f64>,
        velocity: PyReadonlyArray1<'_, f64>,
        act: PyReadonlyArray1<'_, f64>,
        mut ctrl: PyReadwriteArray1<'_, f64>,
        mut act_next: PyReadwriteArray1<'_, f64>,
    ) -> PyResult<(&'static str, usize)> {
        fn sl<'a, T: numpy::Element>(
            name: &str,
            a: &'a PyReadonlyArray1<'_, T>,
        ) -> PyResult<&'a [T]> {
            a.as_slice()
                .map_err(|_| value_error(format!("{name} must be C-contiguous")))
        }
        if !mass.as_array().is_standard_layout() {
            return Err(value_error("mass must be C-contiguous"));
        }
        let mass_s = mass
            .as_slice()
            .map_err(|_| value_error("mass must be C-contiguous"))?;
        let ctrl_s = ctrl
            .as_slice_mut()
            .map_err(|_| value_error("ctrl must be C-contiguous"))?;
        let act_next_s = act_next
            .as_slice_mut()
            .map_err(|_| value_error("act_next must be C-contiguous"))?;
        let info = self
            .inner
            .frame(
                sl("c", &c)?,
                kp,
                kd,
                (sl("qpos", &qpos)?, sl("qvel", &qvel)?),
                mass_s,
                sl("damping", &damping)?,
                sl("qfrc_bias", &qfrc_bias)?,
                sl("qfrc_passive", &qfrc_passive)?,
                (
                    sl("moment", &moment)?,
                    sl("rownnz", &rownnz)?,
                    sl("rowadr", &rowadr)?,
                    sl("colind", &colind)?,
                ),
                sl("length", &length)?,
                sl("velocity", &velocity)?,
                sl("act", &act)?,
                ctrl_s,
                act_next_s,
            )
            .map_err(raise)?;
        Ok((info.status.as_str(), info.iterations))
    }

    /// Drops the warm start.
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// Per-joint weights of the force fit (nv values, finite, >= 0; empty: all 1).
    fn set_weights(&mut self, weights: Vec<f64>) -> PyResult<()> {
        self.inner.set_weights(&weights).map_err(raise)
    }

    #[getter]
    fn weights(&self) -> Vec<f64> {
        self.inner.weights().to_vec()
    }

    #[getter]
    fn nu(&self) -> usize {
        self.inner.nu()
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyTrackStepper>()?;
    Ok(())
}
