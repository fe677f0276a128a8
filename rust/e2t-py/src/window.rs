//! Bindings of `e2t_core::window`: the loaders' window index.

use e2t_core::window::{self, Run, WindowSpec};
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1};
use pyo3::prelude::*;

use crate::errors::{raise, value_error};

type Pair<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>);

/// Windows of a set of sessions: returns `(session, start)` int64 arrays.
///
/// `lengths[s]`: samples of session `s`; `run_session`, `run_start`, `run_len`: the
/// valid runs. See `e2t_core::window` for the rules.
#[pyfunction]
#[pyo3(signature = (lengths, run_session, run_start, run_len, window, stride, *, pad_left=0, pad_right=0, jitter=false, require_valid=true, seed=0, epoch=0))]
#[allow(clippy::too_many_arguments)]
fn window_index<'py>(
    py: Python<'py>,
    lengths: PyReadonlyArray1<'py, i64>,
    run_session: PyReadonlyArray1<'py, i64>,
    run_start: PyReadonlyArray1<'py, i64>,
    run_len: PyReadonlyArray1<'py, i64>,
    window: u64,
    stride: u64,
    pad_left: u64,
    pad_right: u64,
    jitter: bool,
    require_valid: bool,
    seed: u64,
    epoch: u64,
) -> PyResult<Pair<'py>> {
    let lengths = lengths.as_array();
    let (rs, rst, rl) = (
        run_session.as_array(),
        run_start.as_array(),
        run_len.as_array(),
    );
    if rs.len() != rst.len() || rs.len() != rl.len() {
        return Err(value_error(
            "run_session, run_start and run_len must have the same length",
        ));
    }
    if lengths.iter().any(|&v| v < 0)
        || rst.iter().any(|&v| v < 0)
        || rl.iter().any(|&v| v < 0)
        || rs.iter().any(|&v| v < 0 || v > u32::MAX as i64)
    {
        return Err(value_error(
            "lengths, sessions, starts and run lengths must be >= 0",
        ));
    }
    let lengths: Vec<u64> = lengths.iter().map(|&v| v as u64).collect();
    let runs: Vec<Run> = (0..rs.len())
        .map(|k| Run {
            session: rs[k] as u32,
            start: rst[k] as u64,
            len: rl[k] as u64,
        })
        .collect();
    let spec = WindowSpec {
        window,
        stride,
        pad_left,
        pad_right,
        jitter,
        require_valid,
        seed,
        epoch,
    };
    let w = py
        .detach(|| window::window_index(&lengths, &runs, &spec))
        .map_err(raise)?;
    let (s, t): (Vec<i64>, Vec<i64>) = w.into_iter().map(|(s, t)| (s as i64, t as i64)).unzip();
    Ok((s.into_pyarray(py), t.into_pyarray(py)))
}

/// Valid runs of a boolean mask: `(start, len)` int64 arrays.
#[pyfunction]
fn runs_of<'py>(py: Python<'py>, mask: PyReadonlyArray1<'py, bool>) -> PyResult<Pair<'py>> {
    let m = mask.as_array();
    let v: Vec<bool> = m.iter().copied().collect();
    let (s, l): (Vec<i64>, Vec<i64>) = window::runs_of(&v)
        .into_iter()
        .map(|(s, l)| (s as i64, l as i64))
        .unzip();
    Ok((s.into_pyarray(py), l.into_pyarray(py)))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(window_index, m)?)?;
    m.add_function(wrap_pyfunction!(runs_of, m)?)?;
    Ok(())
}
