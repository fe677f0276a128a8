//! Bindings of `e2t_core::{muscle, boxqp, tendon}`: MuJoCo's muscle functions
//! vectorised, the box-QP solvers, and the per-frame tendon step.
//!
//! Arrays are float64 (anything numpy can convert to float64 is accepted); shapes are
//! validated and a mismatch raises `ValueError`. The numeric work of the solvers runs
//! with the GIL released.

use std::borrow::Cow;
use std::str::FromStr;

use e2t_core::boxqp::{self, BoxQp, Solver};
use e2t_core::muscle::{self, NDYN, NPRM};
use e2t_core::tendon::{MuscleParams, StepInfo, TendonStepper};
use numpy::ndarray::{Dimension, Ix2};
use numpy::{
    AllowTypeChange, IntoPyArray, PyArray1, PyArray2, PyArrayLike1, PyArrayLike2, PyArrayLike3,
    PyReadonlyArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

pub(crate) type In1<'py> = PyArrayLike1<'py, f64, AllowTypeChange>;
pub(crate) type In2<'py> = PyArrayLike2<'py, f64, AllowTypeChange>;
type In3<'py> = PyArrayLike3<'py, f64, AllowTypeChange>;

pub(crate) fn value_error(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// The data of an array as a slice in C order (borrowed when it is contiguous).
pub(crate) fn data<'a, D: Dimension>(a: &'a PyReadonlyArray<'_, f64, D>) -> Cow<'a, [f64]> {
    match a.as_slice() {
        Ok(s) => Cow::Borrowed(s),
        Err(_) => Cow::Owned(a.as_array().iter().copied().collect()),
    }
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

/// The per-frame inputs of a stepper: `moment` (nu, nv) with nv the length of `qfrc`,
/// and `length`, `velocity` of nu entries.
pub(crate) fn check_frame(
    moment: &In2<'_>,
    nv: usize,
    length: usize,
    velocity: usize,
    nu: usize,
) -> PyResult<()> {
    let shape = moment.shape();
    if shape != [nu, nv] {
        return Err(value_error(format!(
            "moment: expected shape (nu, nv) = ({nu}, {nv}), got ({}, {})",
            shape[0], shape[1]
        )));
    }
    check_len("length", length, nu)?;
    check_len("velocity", velocity, nu)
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

fn flat<const K: usize>(r: &[[f64; K]]) -> Vec<f64> {
    r.iter().flatten().copied().collect()
}

/// The per-muscle parameters of MuJoCo's arrays (`actuator_lengthrange`, `acc0`,
/// `gainprm[:, :9]`, `biasprm[:, :9]`, `dynprm[:, :3]`), checked.
pub(crate) fn muscle_params(
    lengthrange: In2<'_>,
    acc0: In1<'_>,
    gainprm: In2<'_>,
    biasprm: In2<'_>,
    dynprm: In2<'_>,
) -> PyResult<MuscleParams> {
    let n = acc0.len();
    MuscleParams::new(
        rows::<2>("lengthrange", &lengthrange, n)?,
        data(&acc0).into_owned(),
        rows::<NPRM>("gainprm", &gainprm, n)?,
        rows::<NPRM>("biasprm", &biasprm, n)?,
        rows::<NDYN>("dynprm", &dynprm, n)?,
    )
    .map_err(|e| value_error(e.to_string()))
}

pub(crate) fn solver_of(name: &str) -> PyResult<Solver> {
    Solver::from_str(name).map_err(value_error)
}

fn solver_name(s: Solver) -> &'static str {
    match s {
        Solver::Newton => "newton",
        Solver::Clarabel => "clarabel",
    }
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
    let prm = flat(&rows::<NPRM>("gainprm", &gainprm, n)?);
    let mut out = vec![0.0; n];
    muscle::muscle_gain(
        &data(&length),
        &data(&velocity),
        &lr,
        &data(&acc0),
        &prm,
        NPRM,
        &mut out,
    )
    .map_err(|e| value_error(e.to_string()))?;
    Ok(out.into_pyarray(py))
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
    let prm = flat(&rows::<NPRM>("biasprm", &biasprm, n)?);
    let mut out = vec![0.0; n];
    muscle::muscle_bias(&data(&length), &lr, &data(&acc0), &prm, NPRM, &mut out)
        .map_err(|e| value_error(e.to_string()))?;
    Ok(out.into_pyarray(py))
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
    let prm = flat(&rows::<NDYN>("dynprm", &dynprm, n)?);
    let mut out = vec![0.0; n];
    muscle::muscle_dynamics(&data(&ctrl), &data(&act), &prm, NDYN, &mut out)
        .map_err(|e| value_error(e.to_string()))?;
    Ok(out.into_pyarray(py))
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
    let prm = flat(&rows::<NDYN>("dynprm", &dynprm, n)?);
    let ar = match &actrange {
        Some(a) => Some(rows::<2>("actrange", a, n)?),
        None => None,
    };
    let mut out = vec![0.0; n];
    muscle::next_activation(
        &data(&ctrl),
        &data(&act),
        &prm,
        NDYN,
        dt,
        ar.as_deref(),
        &mut out,
    )
    .map_err(|e| value_error(e.to_string()))?;
    Ok(out.into_pyarray(py))
}

/// Solves `min 1/2 x'Px + q'x, lb <= x <= ub`; returns `(x, status, iterations)`.
#[pyfunction]
#[pyo3(name = "boxqp_solve", signature = (p, q, lb, ub, x0=None, solver="newton"))]
#[allow(clippy::too_many_arguments)]
fn boxqp_solve<'py>(
    py: Python<'py>,
    p: In2<'py>,
    q: In1<'py>,
    lb: In1<'py>,
    ub: In1<'py>,
    x0: Option<In1<'py>>,
    solver: &str,
) -> PyResult<(Bound<'py, PyArray1<f64>>, &'static str, usize)> {
    let solver = solver_of(solver)?;
    let n = q.len();
    let shape = p.shape();
    if shape != [n, n] {
        return Err(value_error(format!(
            "P: expected shape ({n}, {n}) to match q, got ({}, {})",
            shape[0], shape[1]
        )));
    }
    check_len("lb", lb.len(), n)?;
    check_len("ub", ub.len(), n)?;
    let mut x = match &x0 {
        Some(x0) => {
            check_len("x0", x0.len(), n)?;
            data(x0).into_owned()
        }
        None => vec![0.0; n],
    };
    let (pd, qd, lbd, ubd) = (data(&p), data(&q), data(&lb), data(&ub));
    let info = py.detach(|| match solver {
        Solver::Newton => BoxQp::new(n).solve(&pd, &qd, &lbd, &ubd, &mut x),
        Solver::Clarabel => boxqp::solve_clarabel(&pd, &qd, &lbd, &ubd, &mut x),
    });
    Ok((x.into_pyarray(py), info.status.as_str(), info.iterations))
}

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
        let solver = solver_of(solver)?;
        let params = muscle_params(lengthrange, acc0, gainprm, biasprm, dynprm)?;
        let inner = TendonStepper::new(params, dt, solver, effort)
            .map_err(|e| value_error(e.to_string()))?;
        Ok(PyTendonStepper { inner, last: None })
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
        let (qf, mo, le, ve, ac) = (
            data(&qfrc),
            data(&moment),
            data(&length),
            data(&velocity),
            data(&act),
        );
        let mut ctrl = vec![0.0; nu];
        let mut act_next = vec![0.0; nu];
        let inner = &mut self.inner;
        let info = py
            .detach(|| inner.step(&qf, &mo, &le, &ve, &ac, &mut ctrl, &mut act_next))
            .map_err(|e| value_error(e.to_string()))?;
        self.last = Some(info);
        Ok((
            ctrl.into_pyarray(py),
            act_next.into_pyarray(py),
            info.status.as_str(),
            info.iterations,
        ))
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
            .map_err(|e| value_error(e.to_string()))?;
        self.last = infos.last().copied();
        let statuses = infos.iter().map(|i| i.status.as_str()).collect();
        let iters: Vec<i64> = infos.iter().map(|i| i.iterations as i64).collect();
        let ctrl = numpy::ndarray::Array2::from_shape_vec((t, nu), ctrl)
            .map_err(|e| value_error(e.to_string()))?;
        let act = numpy::ndarray::Array2::from_shape_vec((t, nu), act)
            .map_err(|e| value_error(e.to_string()))?;
        Ok((
            ctrl.into_pyarray(py),
            act.into_pyarray(py),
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
        format!(
            "TendonStepper(nu={}, dt={}, solver={:?}, effort={})",
            self.inner.nu(),
            self.inner.dt(),
            solver_name(self.inner.solver()),
            self.inner.effort()
        )
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(muscle_gain, m)?)?;
    m.add_function(wrap_pyfunction!(muscle_bias, m)?)?;
    m.add_function(wrap_pyfunction!(muscle_dynamics, m)?)?;
    m.add_function(wrap_pyfunction!(next_activation, m)?)?;
    m.add_function(wrap_pyfunction!(boxqp_solve, m)?)?;
    m.add_class::<PyTendonStepper>()?;
    Ok(())
}
