//! Bindings of `e2t_core::tendon`: the per-frame tendon step of the emg2tendon paper.
//! The numeric work runs with the GIL released.

use e2t_core::tendon::{StepInfo, TendonStepper};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{array2, check_len, data, In1, In2, In3};
use crate::boxqp::solver_name;
use crate::errors::{raise, value_error};
use crate::stepper::{self, Frame};

/// The per-frame tendon step (see `e2t_core::tendon`), with its warm start.
#[pyclass(name = "TendonStepper", module = "e2t._core")]
struct PyTendonStepper {
    inner: TendonStepper,
    last: Option<StepInfo>,
}

#[pymethods]
impl PyTendonStepper {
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
        let inner = stepper::build(
            lengthrange,
            acc0,
            gainprm,
            biasprm,
            dynprm,
            dt,
            solver,
            effort,
        )?;
        Ok(PyTendonStepper { inner, last: None })
    }

    /// One frame: returns `(ctrl, act_next, status, iterations)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        qfrc: In1<'py>,
        moment: In2<'py>,
        length: In1<'py>,
        velocity: In1<'py>,
        act: In1<'py>,
    ) -> PyResult<Frame<'py>> {
        let (frame, info) =
            stepper::step(py, &mut self.inner, qfrc, moment, length, velocity, act)?;
        self.last = Some(info);
        Ok(frame)
    }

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
        let nu = self.inner.nu();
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
        let inner = &mut self.inner;
        py.detach(|| inner.run(nv, &qf, &mo, &le, &ve, &a0, &mut ctrl, &mut act, &mut infos))
            .map_err(raise)?;
        self.last = infos.last().copied();
        let statuses = infos.iter().map(|i| i.status.as_str()).collect();
        let iters: Vec<i64> = infos.iter().map(|i| i.iterations as i64).collect();
        Ok((
            array2(py, ctrl, t, nu)?,
            array2(py, act, t, nu)?,
            statuses,
            iters.into_pyarray(py),
        ))
    }

    /// Drops the warm start (the next solve starts from `ctrl = act`).
    fn reset(&mut self) {
        self.inner.reset();
        self.last = None;
    }

    /// QP objective of the last step (None before the first step or after `reset`).
    #[getter]
    fn last_objective(&self) -> Option<f64> {
        self.last.map(|i| i.objective)
    }

    #[getter]
    fn nu(&self) -> usize {
        self.inner.nu()
    }

    #[getter]
    fn dt(&self) -> f64 {
        self.inner.dt()
    }

    #[getter]
    fn effort(&self) -> f64 {
        self.inner.effort()
    }

    #[getter]
    fn solver(&self) -> &'static str {
        solver_name(self.inner.solver())
    }

    fn __repr__(&self) -> String {
        stepper::repr(&self.inner)
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyTendonStepper>()?;
    Ok(())
}
