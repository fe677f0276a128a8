//! Bindings of `e2t_core::track`: the `track` preset's per-frame step. The numeric work
//! runs with the GIL released.

use e2t_core::track::TrackStepper;
use numpy::{
    IntoPyArray, PyArray1, PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray1,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::arrays::{data, In1, In2};
use crate::errors::{raise, value_error};
use crate::stepper::{check_frame, stepper_class, Held};

/// The tracking step (see `e2t_core::track`), with its warm start.
#[pyclass(name = "TrackStepper", module = "e2t._core")]
struct PyTrackStepper {
    held: Held<TrackStepper>,
}

/// A 1-D array's values, which must be C-contiguous (as MjData's are).
fn contiguous<'a, T: numpy::Element>(
    name: &str,
    a: &'a PyReadonlyArray1<'_, T>,
) -> PyResult<&'a [T]> {
    a.as_slice()
        .map_err(|_| value_error(format!("{name} must be C-contiguous")))
}

stepper_class! {
    PyTrackStepper(TrackStepper),
    reset = "Drops the warm start.",
    {
        /// The initial activation of a run: returns `(act, status, iterations)`.
        fn initial<'py>(
            &mut self,
            py: Python<'py>,
            qfrc: In1<'py>,
            moment: In2<'py>,
            length: In1<'py>,
            velocity: In1<'py>,
        ) -> PyResult<(Bound<'py, PyArray1<f64>>, &'static str, usize)> {
            let nu = self.held.stepper.nu();
            check_frame(&moment, qfrc.len(), length.len(), velocity.len(), nu)?;
            let (qf, mo, le, ve) = (data(&qfrc), data(&moment), data(&length), data(&velocity));
            let mut act = vec![0.0; nu];
            let inner = &mut self.held.stepper;
            let info = py
                .detach(|| inner.initial(&qf, &mo, &le, &ve, &mut act))
                .map_err(raise)?;
            Ok((act.into_pyarray(py), info.status.as_str(), info.iterations))
        }

        /// One frame from MuJoCo's raw arrays (see `e2t_core::track::TrackStepper::frame`):
        /// writes `ctrl` and `act_next` in place, returns `(status, iterations)`. All arrays
        /// must be C-contiguous float64 (int32 for the sparse indices), as MjData's are.
        #[allow(clippy::too_many_arguments)]
        #[pyo3(signature = (c, kp, kd, qpos, qvel, mass, damping, qfrc_bias, qfrc_passive, moment, rownnz, rowadr, colind, length, velocity, act, ctrl, act_next))]
        fn frame(
            &mut self,
            py: Python<'_>,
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
            let c = contiguous("c", &c)?;
            let dyn_state = (contiguous("qpos", &qpos)?, contiguous("qvel", &qvel)?);
            let damping = contiguous("damping", &damping)?;
            let qfrc_bias = contiguous("qfrc_bias", &qfrc_bias)?;
            let qfrc_passive = contiguous("qfrc_passive", &qfrc_passive)?;
            let sparse_moment = (
                contiguous("moment", &moment)?,
                contiguous("rownnz", &rownnz)?,
                contiguous("rowadr", &rowadr)?,
                contiguous("colind", &colind)?,
            );
            let length = contiguous("length", &length)?;
            let velocity = contiguous("velocity", &velocity)?;
            let act = contiguous("act", &act)?;
            let inner = &mut self.held.stepper;
            let info = py
                .detach(|| {
                    inner.frame(
                        c,
                        kp,
                        kd,
                        dyn_state,
                        mass_s,
                        damping,
                        qfrc_bias,
                        qfrc_passive,
                        sparse_moment,
                        length,
                        velocity,
                        act,
                        ctrl_s,
                        act_next_s,
                    )
                })
                .map_err(raise)?;
            Ok((info.status.as_str(), info.iterations))
        }

        /// Per-joint weights of the force fit (nv values, finite, >= 0; empty: all 1).
        fn set_weights(&mut self, weights: Vec<f64>) -> PyResult<()> {
            self.held.stepper.set_weights(&weights).map_err(raise)
        }

        #[getter]
        fn weights(&self) -> Vec<f64> {
            self.held.stepper.weights().to_vec()
        }
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyTrackStepper>()?;
    Ok(())
}
