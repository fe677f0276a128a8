//! What the two steppers (`TendonStepper`, `TrackStepper`) take alike: the muscle
//! parameters and the per-frame inputs.

use e2t_core::muscle::{NDYN, NPRM};
use e2t_core::tendon::MuscleParams;
use numpy::PyUntypedArrayMethods;
use pyo3::prelude::*;

use crate::arrays::{check_len, data, rows, In1, In2};
use crate::errors::{raise, value_error};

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
    .map_err(raise)
}
