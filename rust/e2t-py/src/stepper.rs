//! What the two stepper classes (`TendonStepper`, `TrackStepper`) share: one trait over
//! the core's steppers, the state both classes hold ([`Held`]: the stepper and its last
//! frame's report), and [`stepper_class!`], which writes the methods they have alike
//! (the constructor, `step` with the GIL released, `reset`, `nu`, `__repr__`) into the
//! class's `#[pymethods]` next to its own.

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

/// One frame's inputs, in C order.
pub(crate) struct FrameIn<'a> {
    qfrc: &'a [f64],
    moment: &'a [f64],
    length: &'a [f64],
    velocity: &'a [f64],
    act: &'a [f64],
}

/// A stepper of e2t-core, as the bindings use it.
pub(crate) trait Stepper: Sized + Send {
    /// The Python class's name.
    const NAME: &'static str;
    /// What one frame reports.
    type Info: Copy + Send;

    fn new(params: MuscleParams, dt: f64, solver: Solver, effort: f64) -> Result<Self, Error>;
    fn nu(&self) -> usize;
    /// `(dt, solver, effort)`.
    fn settings(&self) -> (f64, Solver, f64);
    fn reset(&mut self);
    fn step(
        &mut self,
        x: FrameIn<'_>,
        ctrl: &mut [f64],
        next: &mut [f64],
    ) -> Result<Self::Info, Error>;
    /// `(status, iterations)` of a frame.
    fn outcome(info: &Self::Info) -> (&'static str, usize);
}

macro_rules! delegate {
    ($core:ident, $info:ty) => {
        impl Stepper for $core {
            const NAME: &'static str = stringify!($core);
            type Info = $info;

            fn new(p: MuscleParams, dt: f64, solver: Solver, effort: f64) -> Result<Self, Error> {
                $core::new(p, dt, solver, effort)
            }
            fn nu(&self) -> usize {
                $core::nu(self)
            }
            fn settings(&self) -> (f64, Solver, f64) {
                (self.dt(), self.solver(), self.effort())
            }
            fn reset(&mut self) {
                $core::reset(self)
            }
            fn step(
                &mut self,
                x: FrameIn<'_>,
                ctrl: &mut [f64],
                next: &mut [f64],
            ) -> Result<$info, Error> {
                $core::step(
                    self, x.qfrc, x.moment, x.length, x.velocity, x.act, ctrl, next,
                )
            }
            fn outcome(info: &$info) -> (&'static str, usize) {
                (info.status.as_str(), info.iterations)
            }
        }
    };
}

delegate!(TendonStepper, StepInfo);
delegate!(TrackStepper, Info);

/// What `step` returns to Python: `(ctrl, act_next, status, iterations)`.
pub(crate) type Frame<'py> = (
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    &'static str,
    usize,
);

/// What `step` takes from Python: `(qfrc, moment, length, velocity, act)`.
pub(crate) type FrameArgs<'py> = (In1<'py>, In2<'py>, In1<'py>, In1<'py>, In1<'py>);

/// A stepper and the report of its last frame (`None` before the first, after `reset`).
pub(crate) struct Held<S: Stepper> {
    pub(crate) stepper: S,
    pub(crate) last: Option<S::Info>,
}

impl<S: Stepper> Held<S> {
    /// The constructor of both classes: MuJoCo's per-muscle arrays (checked), the model
    /// time step, the solver's name and the effort weight.
    pub(crate) fn new(
        muscles: [In2<'_>; 4],
        acc0: In1<'_>,
        dt: f64,
        solver: &str,
        effort: f64,
    ) -> PyResult<Self> {
        let solver = solver_of(solver)?;
        let params = muscle_params(muscles, acc0)?;
        let stepper = S::new(params, dt, solver, effort).map_err(raise)?;
        Ok(Held {
            stepper,
            last: None,
        })
    }

    /// One frame, its inputs checked, the step run with the GIL released.
    pub(crate) fn step<'py>(&mut self, py: Python<'py>, x: FrameArgs<'py>) -> PyResult<Frame<'py>> {
        let (qfrc, moment, length, velocity, act) = x;
        let nu = self.stepper.nu();
        check_frame(&moment, qfrc.len(), length.len(), velocity.len(), nu)?;
        check_len("act", act.len(), nu)?;
        let (qfrc, moment, length) = (data(&qfrc), data(&moment), data(&length));
        let (velocity, act) = (data(&velocity), data(&act));
        let x = FrameIn {
            qfrc: &qfrc,
            moment: &moment,
            length: &length,
            velocity: &velocity,
            act: &act,
        };
        let (mut ctrl, mut next) = (vec![0.0; nu], vec![0.0; nu]);
        let stepper = &mut self.stepper;
        let info = py
            .detach(|| stepper.step(x, &mut ctrl, &mut next))
            .map_err(raise)?;
        self.last = Some(info);
        let (status, iterations) = S::outcome(&info);
        Ok((
            ctrl.into_pyarray(py),
            next.into_pyarray(py),
            status,
            iterations,
        ))
    }

    pub(crate) fn reset(&mut self) {
        self.stepper.reset();
        self.last = None;
    }

    /// `Name(nu=.., dt=.., solver="..", effort=..)`.
    pub(crate) fn repr(&self) -> String {
        let (dt, solver, effort) = self.stepper.settings();
        let (name, nu, solver) = (S::NAME, self.stepper.nu(), solver_name(solver));
        format!("{name}(nu={nu}, dt={dt}, solver={solver:?}, effort={effort})")
    }
}

/// `#[pymethods] impl $class { ... }` with the methods every stepper class has (`reset`
/// documented by `$reset`), then the class's own (`$own`). The class holds its stepper
/// as `held: Held<$core>`.
macro_rules! stepper_class {
    ($class:ident($core:ty), reset = $reset:literal, { $($own:tt)* }) => {
        #[pymethods]
        impl $class {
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
                let muscles = [lengthrange, gainprm, biasprm, dynprm];
                let held = $crate::stepper::Held::<$core>::new(muscles, acc0, dt, solver, effort)?;
                Ok($class { held })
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
            ) -> PyResult<$crate::stepper::Frame<'py>> {
                self.held.step(py, (qfrc, moment, length, velocity, act))
            }

            #[doc = $reset]
            fn reset(&mut self) {
                self.held.reset();
            }

            #[getter]
            fn nu(&self) -> usize {
                self.held.stepper.nu()
            }

            fn __repr__(&self) -> String {
                self.held.repr()
            }

            $($own)*
        }
    };
}

pub(crate) use stepper_class;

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

/// The per-muscle parameters of MuJoCo's arrays (`actuator_lengthrange`, `gainprm[:,
/// :9]`, `biasprm[:, :9]`, `dynprm[:, :3]`, and `acc0`), checked.
fn muscle_params(muscles: [In2<'_>; 4], acc0: In1<'_>) -> PyResult<MuscleParams> {
    let n = acc0.len();
    let [lengthrange, gainprm, biasprm, dynprm] = muscles;
    MuscleParams::new(
        rows::<2>("lengthrange", &lengthrange, n)?,
        data(&acc0).into_owned(),
        rows::<NPRM>("gainprm", &gainprm, n)?,
        rows::<NPRM>("biasprm", &biasprm, n)?,
        rows::<NDYN>("dynprm", &dynprm, n)?,
    )
    .map_err(raise)
}
