//! MuJoCo's muscle model (3.x), vectorised over all muscles of a model.
//!
//! These are re-implementations, from the muscle section of MuJoCo's modelling guide,
//! of the scalar engine functions `mju_muscleGain`, `mju_muscleBias` and
//! `mju_muscleDynamics`, plus the Euler update of the activation that `mj_step`
//! performs for a muscle actuator. The Python test-suite checks them against the
//! originals (`mujoco.mju_muscleGain` etc.) on randomised inputs covering every branch.
//!
//! Parameter layout, per muscle (as in `actuator_gainprm` / `actuator_biasprm`, the
//! first 9 entries): `(range0, range1, force, scale, lmin, lmax, vmax, fpmax, fvmax)`.
//! `actuator_dynprm` (first 3): `(tau_act, tau_deact, tausmooth)`.
//!
//! Model, with `L0 = (lengthrange1 - lengthrange0) / (range1 - range0)`:
//! - normalised length `L = range0 + (len - lengthrange0) / L0`,
//!   normalised velocity `V = vel / (L0 * vmax)`;
//! - peak force `F0 = force`, or `scale / acc0` when `force < 0`;
//! - `gain = -F0 * FL(L) * FV(V)`, `bias = -F0 * FP(L)` (the curves are described at
//!   their functions below);
//! - activation dynamics `actdot = (ctrl - act) / tau`, `ctrl` clamped to [0, 1],
//!   `tau` from the activation and deactivation time constants scaled by the
//!   (clamped) activation, switched hard on the sign of `ctrl - act`
//!   (`tausmooth = 0`) or blended with the quintic smooth step (`tausmooth > 0`).

use crate::error::{bad_shape, Error};

/// MuJoCo's `mjMINVAL`: the floor of every denominator in the muscle functions.
pub const MINVAL: f64 = 1e-15;

/// Number of gain / bias parameters the muscle functions read.
pub const NPRM: usize = 9;
/// Number of dynamics parameters the muscle dynamics reads.
pub const NDYN: usize = 3;

/// The quintic smooth step `s(x) = 6x^5 - 15x^4 + 10x^3` on (0, 1), 0 below, 1 above
/// (MuJoCo's `mju_sigmoid`).
#[inline]
pub fn smooth_step(x: f64) -> f64 {
    if x <= 0.0 {
        0.0
    } else if x >= 1.0 {
        1.0
    } else {
        x * x * x * (3.0 * x * (2.0 * x - 5.0) + 10.0)
    }
}

/// Active force-length curve: two pieces of parabola rising from `lmin` to 1 at `L = 1`
/// and two falling to 0 at `lmax`, with inflexion points at the middles of the ranges.
#[inline]
fn active_length(l: f64, lmin: f64, lmax: f64) -> f64 {
    if l < lmin || l > lmax {
        return 0.0;
    }
    let a = 0.5 * (lmin + 1.0);
    let b = 0.5 * (1.0 + lmax);
    if l <= a {
        let x = (l - lmin) / (a - lmin).max(MINVAL);
        0.5 * x * x
    } else if l <= 1.0 {
        let x = (1.0 - l) / (1.0 - a).max(MINVAL);
        1.0 - 0.5 * x * x
    } else if l <= b {
        let x = (l - 1.0) / (b - 1.0).max(MINVAL);
        1.0 - 0.5 * x * x
    } else {
        let x = (lmax - l) / (lmax - b).max(MINVAL);
        0.5 * x * x
    }
}

/// Force-velocity curve: 0 for `V <= -1`, a parabola up to 1 at `V = 0`, another up
/// to `fvmax` at `V = fvmax - 1`, flat after.
#[inline]
fn velocity_curve(v: f64, fvmax: f64) -> f64 {
    let y = fvmax - 1.0;
    if v <= -1.0 {
        0.0
    } else if v <= 0.0 {
        (v + 1.0) * (v + 1.0)
    } else if v <= y {
        fvmax - (y - v) * (y - v) / y.max(MINVAL)
    } else {
        fvmax
    }
}

/// Passive force-length curve: 0 up to `L = 1`, a parabola up to `fpmax/2` at the
/// middle `b` of `[1, lmax]`, then linear with the parabola's slope at `b` (so that
/// `FP(lmax) = 1.5 fpmax`). This is the curve of MuJoCo 3.x's engine (checked against
/// `mju_muscleBias` of mujoco 3.17 by the tests); some older plots of the model show a
/// cubic first piece instead.
#[inline]
fn passive_length(l: f64, lmax: f64, fpmax: f64) -> f64 {
    let b = 0.5 * (1.0 + lmax);
    if l <= 1.0 {
        0.0
    } else if l <= b {
        let x = (l - 1.0) / (b - 1.0).max(MINVAL);
        fpmax * 0.5 * x * x
    } else {
        let x = (l - b) / (b - 1.0).max(MINVAL);
        fpmax * (0.5 + x)
    }
}

/// Peak force `F0` and the length scale `L0` (the muscle length change per unit of
/// normalised length).
#[inline]
fn force_and_l0(lengthrange: [f64; 2], acc0: f64, prm: &[f64]) -> (f64, f64) {
    let force = if prm[2] < 0.0 {
        prm[3] / acc0.max(MINVAL)
    } else {
        prm[2]
    };
    let l0 = (lengthrange[1] - lengthrange[0]) / (prm[1] - prm[0]).max(MINVAL);
    (force, l0)
}

#[inline]
fn normalised_length(len: f64, lengthrange: [f64; 2], l0: f64, range0: f64) -> f64 {
    range0 + (len - lengthrange[0]) / l0.max(MINVAL)
}

/// Scalar muscle gain, as `mju_muscleGain(len, vel, lengthrange, acc0, prm)`.
/// `prm` needs at least [`NPRM`] entries.
#[inline]
pub fn gain_scalar(len: f64, vel: f64, lengthrange: [f64; 2], acc0: f64, prm: &[f64]) -> f64 {
    let (force, l0) = force_and_l0(lengthrange, acc0, prm);
    let l = normalised_length(len, lengthrange, l0, prm[0]);
    let v = vel / (l0 * prm[6]).max(MINVAL);
    let fl = active_length(l, prm[4], prm[5]);
    let fv = velocity_curve(v, prm[8]);
    -force * fl * fv
}

/// Scalar muscle bias (passive force), as `mju_muscleBias(len, lengthrange, acc0, prm)`.
#[inline]
pub fn bias_scalar(len: f64, lengthrange: [f64; 2], acc0: f64, prm: &[f64]) -> f64 {
    let (force, l0) = force_and_l0(lengthrange, acc0, prm);
    let l = normalised_length(len, lengthrange, l0, prm[0]);
    -force * passive_length(l, prm[5], prm[7])
}

/// The activation time constant `tau(ctrl, act)` of the muscle dynamics: `ctrl` and
/// `act` enter clamped to [0, 1]; `dctrl = clamp(ctrl) - act` picks (or blends) the
/// activation and deactivation constants.
#[inline]
fn time_constant(dctrl: f64, act_clamped: f64, prm: &[f64]) -> f64 {
    let tau_act = prm[0] * (0.5 + 1.5 * act_clamped);
    let tau_deact = prm[1] / (0.5 + 1.5 * act_clamped);
    let width = prm[2];
    if width < MINVAL {
        if dctrl > 0.0 {
            tau_act
        } else {
            tau_deact
        }
    } else {
        tau_deact + (tau_act - tau_deact) * smooth_step(dctrl / width + 0.5)
    }
}

/// Scalar activation rate, as `mju_muscleDynamics(ctrl, act, prm)`:
/// `(clamp(ctrl, 0, 1) - act) / tau`. `prm` needs at least [`NDYN`] entries.
#[inline]
pub fn dynamics_scalar(ctrl: f64, act: f64, prm: &[f64]) -> f64 {
    let c = ctrl.clamp(0.0, 1.0);
    let a = act.clamp(0.0, 1.0);
    let dctrl = c - act;
    dctrl / time_constant(dctrl, a, prm).max(MINVAL)
}

/// Scalar Euler step of the activation, as `mj_step` does it for a muscle with the
/// default (Euler) integrator: `act + dt * actdot`, then clamped to `actrange` if the
/// actuator is `actlimited` (pass `None` otherwise). MyoHand's muscles are not
/// `actlimited`; with its time constants and `dt = 0.002` the step from `act` in
/// [0, 1] stays in [0, 1] anyway (`dt / tau < 1`, a convex combination).
#[inline]
pub fn next_activation_scalar(
    ctrl: f64,
    act: f64,
    prm: &[f64],
    dt: f64,
    actrange: Option<[f64; 2]>,
) -> f64 {
    let a = act + dt * dynamics_scalar(ctrl, act, prm);
    match actrange {
        Some([lo, hi]) => a.clamp(lo, hi),
        None => a,
    }
}

/// Shapes of the per-muscle arrays must agree.
fn check_len(name: &str, got: usize, want: usize) -> Result<(), Error> {
    if got == want {
        Ok(())
    } else {
        bad_shape(format!("{name}: length {got}, expected {want}"))
    }
}

fn check_stride(name: &str, got: usize, min: usize) -> Result<(), Error> {
    if got >= min {
        Ok(())
    } else {
        bad_shape(format!("{name}: row stride {got}, at least {min} expected"))
    }
}

/// Muscle gain of every muscle. `prm` is row-major with `stride >= 9` columns
/// (MuJoCo's `actuator_gainprm` has 10), `lengthrange` has 2 entries per muscle.
/// Writes `out[i] = mju_muscleGain(len[i], vel[i], lengthrange[i], acc0[i], prm[i])`.
pub fn muscle_gain(
    len: &[f64],
    vel: &[f64],
    lengthrange: &[[f64; 2]],
    acc0: &[f64],
    prm: &[f64],
    stride: usize,
    out: &mut [f64],
) -> Result<(), Error> {
    let n = len.len();
    check_len("velocity", vel.len(), n)?;
    check_len("lengthrange", lengthrange.len(), n)?;
    check_len("acc0", acc0.len(), n)?;
    check_stride("gainprm", stride, NPRM)?;
    check_len("gainprm", prm.len(), n * stride)?;
    check_len("out", out.len(), n)?;
    for i in 0..n {
        out[i] = gain_scalar(
            len[i],
            vel[i],
            lengthrange[i],
            acc0[i],
            &prm[i * stride..i * stride + NPRM],
        );
    }
    Ok(())
}

/// Muscle bias (passive force) of every muscle; layout as [`muscle_gain`].
pub fn muscle_bias(
    len: &[f64],
    lengthrange: &[[f64; 2]],
    acc0: &[f64],
    prm: &[f64],
    stride: usize,
    out: &mut [f64],
) -> Result<(), Error> {
    let n = len.len();
    check_len("lengthrange", lengthrange.len(), n)?;
    check_len("acc0", acc0.len(), n)?;
    check_stride("biasprm", stride, NPRM)?;
    check_len("biasprm", prm.len(), n * stride)?;
    check_len("out", out.len(), n)?;
    for i in 0..n {
        out[i] = bias_scalar(
            len[i],
            lengthrange[i],
            acc0[i],
            &prm[i * stride..i * stride + NPRM],
        );
    }
    Ok(())
}

/// Activation rate of every muscle; `prm` row-major with `stride >= 3` columns
/// (MuJoCo's `actuator_dynprm` has 10).
pub fn muscle_dynamics(
    ctrl: &[f64],
    act: &[f64],
    prm: &[f64],
    stride: usize,
    out: &mut [f64],
) -> Result<(), Error> {
    let n = ctrl.len();
    check_len("act", act.len(), n)?;
    check_stride("dynprm", stride, NDYN)?;
    check_len("dynprm", prm.len(), n * stride)?;
    check_len("out", out.len(), n)?;
    for i in 0..n {
        out[i] = dynamics_scalar(ctrl[i], act[i], &prm[i * stride..i * stride + NDYN]);
    }
    Ok(())
}

/// Activation after one Euler step of length `dt` for every muscle (see
/// [`next_activation_scalar`]); `actrange`, when given, has one range per muscle.
pub fn next_activation(
    ctrl: &[f64],
    act: &[f64],
    prm: &[f64],
    stride: usize,
    dt: f64,
    actrange: Option<&[[f64; 2]]>,
    out: &mut [f64],
) -> Result<(), Error> {
    let n = ctrl.len();
    check_len("act", act.len(), n)?;
    check_stride("dynprm", stride, NDYN)?;
    check_len("dynprm", prm.len(), n * stride)?;
    check_len("out", out.len(), n)?;
    if let Some(r) = actrange {
        check_len("actrange", r.len(), n)?;
    }
    for i in 0..n {
        out[i] = next_activation_scalar(
            ctrl[i],
            act[i],
            &prm[i * stride..i * stride + NDYN],
            dt,
            actrange.map(|r| r[i]),
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MYO: [f64; 9] = [0.75, 1.05, 200.0, 200.0, 0.5, 1.6, 1.5, 1.3, 1.2];

    /// Length that maps to normalised length `l` with lengthrange (0, 1) and MYO.
    fn len_for(l: f64) -> f64 {
        (l - 0.75) * (1.0 / 0.3)
    }

    #[test]
    fn active_length_is_a_unit_bump() {
        let lr = [0.0, 1.0];
        let g = |l: f64| -gain_scalar(len_for(l), 0.0, lr, 1.0, &MYO) / 200.0;
        assert!((g(1.0) - 1.0).abs() < 1e-12);
        assert_eq!(g(0.45), 0.0);
        assert_eq!(g(1.65), 0.0);
        assert!((g(0.75) - 0.5).abs() < 1e-12);
        assert!((g(1.3) - 0.5).abs() < 1e-12);
        // continuous at the joints of the pieces
        for &p in &[0.75, 1.0, 1.3] {
            assert!((g(p - 1e-9) - g(p + 1e-9)).abs() < 1e-7);
        }
    }

    #[test]
    fn velocity_curve_pieces() {
        assert_eq!(velocity_curve(-1.5, 1.2), 0.0);
        assert!((velocity_curve(-0.5, 1.2) - 0.25).abs() < 1e-15);
        assert_eq!(velocity_curve(0.0, 1.2), 1.0);
        assert!((velocity_curve(0.2, 1.2) - 1.2).abs() < 1e-15);
        assert_eq!(velocity_curve(0.7, 1.2), 1.2);
    }

    #[test]
    fn passive_curve_and_acc0_scaling() {
        let lr = [0.0, 1.0];
        // force < 0: F0 = scale / acc0
        let mut prm = MYO;
        prm[2] = -1.0;
        // at the middle b = 1.3 of [1, lmax]: FP = fpmax / 2; at lmax: 1.5 fpmax
        let b = bias_scalar(len_for(1.3), lr, 4.0, &prm);
        assert!((b - (-(200.0 / 4.0) * 0.5 * 1.3)).abs() < 1e-12);
        let b = bias_scalar(len_for(1.6), lr, 4.0, &prm);
        assert!((b - (-(200.0 / 4.0) * 1.5 * 1.3)).abs() < 1e-12);
        // continuous and C1 at b
        let f = |l: f64| bias_scalar(len_for(l), lr, 4.0, &prm);
        assert!((f(1.3 - 1e-9) - f(1.3 + 1e-9)).abs() < 1e-6);
        let slope = |l: f64| (f(l + 1e-7) - f(l - 1e-7)) / 2e-7;
        assert!((slope(1.3 - 1e-5) - slope(1.3 + 1e-5)).abs() < 1e-2 * slope(1.3 + 1e-5).abs());
        assert_eq!(bias_scalar(len_for(0.9), lr, 4.0, &prm), 0.0);
    }

    #[test]
    fn dynamics_branches() {
        let hard = [0.01, 0.04, 0.0];
        // activation: tau = 0.01 * (0.5 + 1.5 * 0.2)
        let r = dynamics_scalar(0.8, 0.2, &hard);
        assert!((r - 0.6 / (0.01 * 0.8)).abs() < 1e-9);
        // deactivation: tau = 0.04 / 0.8
        let r = dynamics_scalar(0.0, 0.2, &hard);
        assert!((r + 0.2 / 0.05).abs() < 1e-9);
        // smooth at dctrl = 0 blends half-half
        let smooth = [0.01, 0.04, 5.0];
        assert_eq!(dynamics_scalar(0.2, 0.2, &smooth), 0.0);
        let r = dynamics_scalar(0.2 + 1e-6, 0.2, &smooth);
        assert!((r - 1e-6 / (0.5 * (0.008 + 0.05))).abs() < 1e-6);
        // ctrl clamped to [0, 1], act clamped only inside tau
        assert_eq!(dynamics_scalar(2.0, 1.0, &hard), 0.0);
        let r = dynamics_scalar(0.5, 1.5, &hard);
        assert!((r + 1.0 / 0.02).abs() < 1e-9);
    }

    #[test]
    fn smooth_step_values() {
        assert_eq!(smooth_step(-0.1), 0.0);
        assert_eq!(smooth_step(1.1), 1.0);
        assert!((smooth_step(0.5) - 0.5).abs() < 1e-15);
        let x: f64 = 0.3;
        let want = 6.0 * x.powi(5) - 15.0 * x.powi(4) + 10.0 * x.powi(3);
        assert!((smooth_step(x) - want).abs() < 1e-15);
    }

    #[test]
    fn vector_forms_check_shapes_and_agree() {
        let len = [0.3, 0.5];
        let vel = [0.1, -0.2];
        let lr = [[0.0, 1.0], [0.2, 0.9]];
        let acc0 = [10.0, 20.0];
        let mut prm = vec![0.0; 20];
        prm[..9].copy_from_slice(&MYO);
        prm[10..19].copy_from_slice(&MYO);
        let mut out = [0.0; 2];
        muscle_gain(&len, &vel, &lr, &acc0, &prm, 10, &mut out).unwrap();
        assert_eq!(out[1], gain_scalar(0.5, -0.2, lr[1], 20.0, &MYO));
        assert!(muscle_gain(&len, &vel, &lr, &acc0, &prm, 8, &mut out).is_err());
        assert!(muscle_bias(&len, &lr, &acc0[..1], &prm, 10, &mut out).is_err());
        let dyn_prm = [0.01, 0.04, 5.0, 0.01, 0.04, 0.0];
        let mut act = [0.0; 2];
        next_activation(&[1.0, 0.0], &[0.5, 0.5], &dyn_prm, 3, 0.002, None, &mut act).unwrap();
        assert!(act[0] > 0.5 && act[1] < 0.5);
        let clamp = [[0.0, 0.501], [0.499, 1.0]];
        next_activation(
            &[1.0, 0.0],
            &[0.5, 0.5],
            &dyn_prm,
            3,
            0.002,
            Some(&clamp),
            &mut act,
        )
        .unwrap();
        assert_eq!(act, [0.501, 0.499]);
    }
}
