//! What the two stepper classes (`TendonStepper`, `TrackStepper`) share: one trait over
//! the core's steppers and the generic pieces of their methods (the constructor, one
//! frame with the GIL released, `__repr__`), so each class only adds its own methods.

use e2t_core::boxqp::{Info, Solver};
use e2t_core::muscle::{NDYN, NPRM};
use e2t_core::tendon::{MuscleParams, StepInfo, TendonStepper};
use e2t_core::track::TrackStepper;
use e2t_core::Error;
use numpy::{IntoPyArray, PyArray1, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{check_len, data, rows, In1, In2};
use crate::boxqp::{solver_name, solver_of};
use crate::errors::{raise, value_error};

/// A stepper of e2t-core, as the bindings use it.
pub(crate) trait Stepper: Sized + Send {
    /// The Python class's name.
    const NAME: &'static str;
    /// What one frame reports.
    type Info: Copy + Send;

    fn new(params: MuscleParams, dt: f64, solver: Solver, effort: f64) -> Result<Self, Error>;
    fn nu(&self) -> usize;
    fn dt(&self) -> f64;
    fn effort(&self) -> f64;
    fn solver(&self) -> Solver;
    #[allow(clippy::too_many_arguments)]
    fn step(
        &mut self,
        qfrc: &[f64],
        moment: &[f64],
        length: &[f64],
        velocity: &[f64],
        act: &[f64],
        ctrl: &mut [f64],
        act_next: &mut [f64],
    ) -> Result<Self::Info, Error>;
    /// `(status, iterations)` of a frame.
    fn outcome(info: &Self::Info) -> (&'static str, usize);
}

macro_rules! delegate {
    ($core:ty, $name:literal, $info:ty) => {
        impl Stepper for $core {
            const NAME: &'static str = $name;
            type Info = $info;

            fn new(p: MuscleParams, dt: f64, solver: Solver, effort: f64) -> Result<Self, Error> {
                <$core>::new(p, dt, solver, effort)
            }
            fn nu(&self) -> usize {
                <$core>::nu(self)
            }
            fn dt(&self) -> f64 {
                <$core>::dt(self)
            }
            fn effort(&self) -> f64 {
                <$core>::effort(self)
            }
            fn solver(&self) -> Solver {
                <$core>::solver(self)
            }
            fn step(
                &mut self,
                qfrc: &[f64],
                moment: &[f64],
                length: &[f64],
                velocity: &[f64],
                act: &[f64],
                ctrl: &mut [f64],
                act_next: &mut [f64],
            ) -> Result<$info, Error> {
                <$core>::step(self, qfrc, moment, length, velocity, act, ctrl, act_next)
            }
            fn outcome(info: &$info) -> (&'static str, usize) {
                (info.status.as_str(), info.iterations)
            }
        }
    };
}

delegate!(TendonStepper, "TendonStepper", StepInfo);
delegate!(TrackStepper, "TrackStepper", Info);

/// The constructor of both classes: MuJoCo's per-muscle arrays, checked, the model time
/// step, the solver's name and the effort weight.
#[allow(clippy::too_many_arguments)]
pub(crate) fn build<S: Stepper>(
    lengthrange: In2<'_>,
    acc0: In1<'_>,
    gainprm: In2<'_>,
    biasprm: In2<'_>,
    dynprm: In2<'_>,
    dt: f64,
    solver: &str,
    effort: f64,
) -> PyResult<S> {
    let solver = solver_of(solver)?;
    let params = muscle_params(lengthrange, acc0, gainprm, biasprm, dynprm)?;
    S::new(params, dt, solver, effort).map_err(raise)
}

/// What `step` returns to Python: `(ctrl, act_next, status, iterations)`.
pub(crate) type Frame<'py> = (
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    &'static str,
    usize,
);

/// One frame of `stepper`, its inputs checked, the step run with the GIL released;
/// also the frame's report.
pub(crate) fn step<'py, S: Stepper>(
    py: Python<'py>,
    stepper: &mut S,
    qfrc: In1<'py>,
    moment: In2<'py>,
    length: In1<'py>,
    velocity: In1<'py>,
    act: In1<'py>,
) -> PyResult<(Frame<'py>, S::Info)> {
    let nu = stepper.nu();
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
    let info = py
        .detach(|| stepper.step(&qf, &mo, &le, &ve, &ac, &mut ctrl, &mut act_next))
        .map_err(raise)?;
    let (status, iterations) = S::outcome(&info);
    let frame = (
        ctrl.into_pyarray(py),
        act_next.into_pyarray(py),
        status,
        iterations,
    );
    Ok((frame, info))
}

/// `Name(nu=.., dt=.., solver="..", effort=..)`.
pub(crate) fn repr<S: Stepper>(stepper: &S) -> String {
    format!(
        "{}(nu={}, dt={}, solver={:?}, effort={})",
        S::NAME,
        stepper.nu(),
        stepper.dt(),
        solver_name(stepper.solver()),
        stepper.effort()
    )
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

/// The per-muscle parameters of MuJoCo's arrays (`actuator_lengthrange`, `acc0`,
/// `gainprm[:, :9]`, `biasprm[:, :9]`, `dynprm[:, :3]`), checked.
fn muscle_params(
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
    .map_err(raise)
}
