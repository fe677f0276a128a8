//! Bindings of `e2t_core::tendon`: the per-frame tendon step of the emg2tendon paper.
//! The numeric work runs with the GIL released.

use e2t_core::tendon::TendonStepper;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{array2, check_len, data, In1, In2, In3};
use crate::boxqp::solver_name;
use crate::errors::{raise, value_error};
use crate::stepper::{stepper_class, Held};

/// The per-frame tendon step (see `e2t_core::tendon`), with its warm start.
#[pyclass(name = "TendonStepper", module = "e2t._core")]
struct PyTendonStepper {
    held: Held<TendonStepper>,
}

stepper_class! {
    PyTendonStepper(TendonStepper),
    reset = "Drops the warm start (the next solve starts from `ctrl = act`).",
    {
        /// Frames `T` in a row with the activation chained internally: `qfrc` (T, nv),
        /// `moment` (T, nu, nv), `length` and `velocity` (T, nu), `act0` (nu,). Returns
        /// `(ctrl (T, nu), act (T, nu) after each step, statuses list[str],
        /// iterations (T,) int64)`.
        #[allow(clippy::type_complexity)]
        fn run<'py>(
            &mut self,
            py: Python<'py>,
            qfrc: In2<'py>,
            moment: In3<'py>,
            length: In2<'py>,
            velocity: In2<'py>,
            act0: In1<'py>,
        ) -> PyResult<(
            Bound<'py, PyArray2<f64>>,
            Bound<'py, PyArray2<f64>>,
            Vec<&'static str>,
            Bound<'py, PyArray1<i64>>,
        )> {
            let nu = self.held.stepper.nu();
            let [t, nv] = [qfrc.shape()[0], qfrc.shape()[1]];
            if moment.shape() != [t, nu, nv] {
                let s = moment.shape();
                return Err(value_error(format!(
                    "moment: expected shape (T, nu, nv) = ({t}, {nu}, {nv}), got ({}, {}, {})",
                    s[0], s[1], s[2]
                )));
            }
            for (name, s) in [("length", length.shape()), ("velocity", velocity.shape())] {
                if s != [t, nu] {
                    return Err(value_error(format!(
                        "{name}: expected shape (T, nu) = ({t}, {nu}), got ({}, {})",
                        s[0], s[1]
                    )));
                }
            }
            check_len("act0", act0.len(), nu)?;
            if nv == 0 {
                return Err(value_error("qfrc: nv must be > 0"));
            }
            let (qf, mo, le, ve, a0) = (
                data(&qfrc),
                data(&moment),
                data(&length),
                data(&velocity),
                data(&act0),
            );
            let mut ctrl = vec![0.0; t * nu];
            let mut act = vec![0.0; t * nu];
            let mut infos = Vec::with_capacity(t);
            let inner = &mut self.held.stepper;
            py.detach(|| inner.run(nv, &qf, &mo, &le, &ve, &a0, &mut ctrl, &mut act, &mut infos))
                .map_err(raise)?;
            self.held.last = infos.last().copied();
            let statuses = infos.iter().map(|i| i.status.as_str()).collect();
            let iters: Vec<i64> = infos.iter().map(|i| i.iterations as i64).collect();
            Ok((
                array2(py, ctrl, t, nu)?,
                array2(py, act, t, nu)?,
                statuses,
                iters.into_pyarray(py),
            ))
        }

        /// QP objective of the last step (None before the first step or after `reset`).
        #[getter]
        fn last_objective(&self) -> Option<f64> {
            self.held.last.map(|i| i.objective)
        }

        #[getter]
        fn dt(&self) -> f64 {
            self.held.stepper.dt()
        }

        #[getter]
        fn effort(&self) -> f64 {
            self.held.stepper.effort()
        }

        #[getter]
        fn solver(&self) -> &'static str {
            solver_name(self.held.stepper.solver())
        }
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyTendonStepper>()?;
    Ok(())
}
