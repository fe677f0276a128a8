//! Bindings of `e2t_core::boxqp`: the box-QP solvers, and the solver names the
//! steppers take. The numeric work runs with the GIL released.

use std::str::FromStr;

use e2t_core::boxqp::{self, BoxQp, Solver};
use numpy::{IntoPyArray, PyArray1, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{check_len, data, In1, In2};
use crate::errors::value_error;

/// The solver named `name` ("newton" or "clarabel").
pub(crate) fn solver_of(name: &str) -> PyResult<Solver> {
    Solver::from_str(name).map_err(value_error)
}

/// The name `solver_of` takes.
pub(crate) fn solver_name(s: Solver) -> &'static str {
    match s {
        Solver::Newton => "newton",
        Solver::Clarabel => "clarabel",
    }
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

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(boxqp_solve, m)?)?;
    Ok(())
}
