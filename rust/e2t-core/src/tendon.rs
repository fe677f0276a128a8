//! The per-frame tendon step of the emg2tendon paper (section "Computation of control
//! signals"), which follows MyoSuite's inverse-dynamics tutorial.
//!
//! Given, for one model step, the joint force `qfrc` to produce (nv), the dense
//! moment matrix `moment` (nu x nv row-major, actuator-major as
//! `mujoco.mju_sparse2dense` gives it; `AM = moment'` is nv x nu), the muscle lengths,
//! velocities and current activations (nu), the step computes:
//!
//! 1. `gain = min(-1, muscleGain(len, vel))`, `bias = muscleBias(len)`;
//! 2. from the activation `act`: `tA = tau_act (0.5 + 1.5 act)`,
//!    `tD = tau_deact / (0.5 + 1.5 act)`, `tau1 = (tA - tD) 1.875 / tausmooth`,
//!    `tau2 = (tA + tD) / 2` (the tangent of MuJoCo's smooth step at 0.5 makes the
//!    time constant affine in `ctrl - act`: `tau ~ tau2 + (ctrl - act) tau1`);
//! 3. `k = AM (gain * act) + AM bias - qfrc`, `P = 2 AM'AM (+ effort I)`,
//!    `q = 2 AM'k`, `lb = dt gain (1 - act) / ((1 - act) tau1 + tau2)` (ctrl = 1),
//!    `ub = -dt gain act / (tau2 - act tau1)` (ctrl = 0), and the box QP
//!    `min 1/2 x'Px + q'x, lb <= x <= ub`, i.e. the least-squares fit of
//!    `AM x + k = 0` with `x = dt gain (ctrl - act) / ((ctrl - act) tau1 + tau2)`;
//! 4. `ctrl = clip(act + x tau2 / (dt gain - x tau1), 0, 1)` (the inverse of that map)
//!    and the next activation by MuJoCo's own (non-linearised) muscle dynamics,
//!    [`crate::muscle::next_activation_scalar`].
//!
//! `P` has rank at most nv (23 < nu = 39 for MyoHand), so without regularisation the
//! minimiser is not unique and the controls depend on the solver and the warm start.
//! The optional `effort >= 0` adds `effort I` to `P`, i.e. the Tikhonov term
//! `effort/2 |x|^2` to the objective: it makes the minimiser unique (the smallest
//! activation changes among the near-equivalent fits) at the cost of a fit that is
//! off by `O(effort)`. `effort = 0` (default) is the paper's problem.
//!
//! The stepper keeps every workspace, and the previous frame's `x` as the warm start of
//! the next solve.

// dense numeric kernels: index loops over several arrays read best as such
#![allow(clippy::needless_range_loop)]

use crate::boxqp::{self, BoxQp, Info, Solver, Status};
use crate::error::{bad_shape, invalid, Error};
use crate::muscle::{self, NDYN, NPRM};

/// Checks the model time step (positive, finite) and the effort weight (>= 0, finite)
/// that every stepper takes.
pub(crate) fn check_step_params(dt: f64, effort: f64) -> Result<(), Error> {
    if !(dt > 0.0 && dt.is_finite()) {
        return invalid(format!("dt must be positive and finite, got {dt}"));
    }
    if !(effort >= 0.0 && effort.is_finite()) {
        return invalid(format!("effort must be >= 0 and finite, got {effort}"));
    }
    Ok(())
}

/// Per-muscle model parameters, as in MuJoCo's `actuator_lengthrange`,
/// `actuator_acc0`, `actuator_gainprm[:, :9]`, `actuator_biasprm[:, :9]` and
/// `actuator_dynprm[:, :3]` (`tau_act, tau_deact, tausmooth`).
#[derive(Debug, Clone, PartialEq)]
pub struct MuscleParams {
    pub lengthrange: Vec<[f64; 2]>,
    pub acc0: Vec<f64>,
    pub gainprm: Vec<[f64; NPRM]>,
    pub biasprm: Vec<[f64; NPRM]>,
    pub dynprm: Vec<[f64; NDYN]>,
}

impl MuscleParams {
    /// Checks that all arrays have one entry per muscle and are finite, and that
    /// `tausmooth > 0` for every muscle (the linearisation of the smooth step divides
    /// by it: with MuJoCo's hard switch, `tausmooth = 0`, the QP is not defined; the
    /// paper and the tutorial set 5).
    pub fn new(
        lengthrange: Vec<[f64; 2]>,
        acc0: Vec<f64>,
        gainprm: Vec<[f64; NPRM]>,
        biasprm: Vec<[f64; NPRM]>,
        dynprm: Vec<[f64; NDYN]>,
    ) -> Result<Self, Error> {
        let nu = acc0.len();
        for (name, len) in [
            ("lengthrange", lengthrange.len()),
            ("gainprm", gainprm.len()),
            ("biasprm", biasprm.len()),
            ("dynprm", dynprm.len()),
        ] {
            if len != nu {
                return bad_shape(format!("{name} has {len} rows, acc0 has {nu} muscles"));
            }
        }
        let finite = lengthrange.iter().flatten().all(|v| v.is_finite())
            && acc0.iter().all(|v| v.is_finite())
            && gainprm.iter().flatten().all(|v| v.is_finite())
            && biasprm.iter().flatten().all(|v| v.is_finite())
            && dynprm.iter().flatten().all(|v| v.is_finite());
        if !finite {
            return invalid("muscle parameters must be finite");
        }
        if let Some(i) = dynprm.iter().position(|d| d[2].is_nan() || d[2] <= 0.0) {
            return invalid(format!(
                "dynprm[{i}, 2] (tausmooth) = {} must be > 0: the tendon QP linearises \
                 MuJoCo's smooth activation switch (the paper sets 5)",
                dynprm[i][2]
            ));
        }
        if let Some(i) = dynprm.iter().position(|d| !(d[0] > 0.0 && d[1] > 0.0)) {
            return invalid(format!(
                "dynprm[{i}, :2] (tau_act, tau_deact) must be > 0, got {:?}",
                &dynprm[i][..2]
            ));
        }
        Ok(MuscleParams {
            lengthrange,
            acc0,
            gainprm,
            biasprm,
            dynprm,
        })
    }

    /// Number of muscles.
    pub fn nu(&self) -> usize {
        self.acc0.len()
    }
}

/// The QP of the last frame: `P` (nu x nu row-major), `q`, `lb`, `ub`, and the
/// solution `x` (the next frame's warm start).
#[derive(Debug, Clone, Copy)]
pub struct LastQp<'a> {
    pub p: &'a [f64],
    pub q: &'a [f64],
    pub lb: &'a [f64],
    pub ub: &'a [f64],
    pub x: &'a [f64],
}

/// What one step reports besides its outputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// Status of the QP solve (or [`Status::InvalidBounds`] / `NonFiniteInput` if the
    /// frame's QP could not be formed).
    pub status: Status,
    pub iterations: usize,
    /// QP objective at the solution (`|AM x + k|^2 - |k|^2 + effort/2 |x|^2`).
    pub objective: f64,
}

/// The per-frame tendon step with its workspaces and warm start (see module docs).
#[derive(Debug, Clone)]
pub struct TendonStepper {
    params: MuscleParams,
    dt: f64,
    effort: f64,
    solver: Solver,
    qp: BoxQp,
    /// Solution of the previous frame (the warm start), valid if `warm`.
    x: Vec<f64>,
    warm: bool,
    // per-frame workspaces
    gain: Vec<f64>,
    bias: Vec<f64>,
    tau1: Vec<f64>,
    tau2: Vec<f64>,
    force: Vec<f64>,
    k: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
    lb: Vec<f64>,
    ub: Vec<f64>,
    /// The moment matrix by joint (compressed columns), sized for the last nv.
    col_ptr: Vec<usize>,
    col_idx: Vec<usize>,
    col_val: Vec<f64>,
}

impl TendonStepper {
    /// `dt` is the model time step (> 0); `effort >= 0` the Tikhonov weight.
    pub fn new(params: MuscleParams, dt: f64, solver: Solver, effort: f64) -> Result<Self, Error> {
        check_step_params(dt, effort)?;
        let nu = params.nu();
        Ok(TendonStepper {
            params,
            dt,
            effort,
            solver,
            qp: BoxQp::new(nu),
            x: vec![0.0; nu],
            warm: false,
            gain: vec![0.0; nu],
            bias: vec![0.0; nu],
            tau1: vec![0.0; nu],
            tau2: vec![0.0; nu],
            force: vec![0.0; nu],
            k: Vec::new(),
            p: vec![0.0; nu * nu],
            q: vec![0.0; nu],
            lb: vec![0.0; nu],
            ub: vec![0.0; nu],
            col_ptr: Vec::new(),
            col_idx: Vec::new(),
            col_val: Vec::new(),
        })
    }

    pub fn nu(&self) -> usize {
        self.params.nu()
    }

    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn effort(&self) -> f64 {
        self.effort
    }

    pub fn solver(&self) -> Solver {
        self.solver
    }

    pub fn params(&self) -> &MuscleParams {
        &self.params
    }

    /// The projected-Newton solver's settings (used when the solver is Newton).
    pub fn qp_settings_mut(&mut self) -> &mut boxqp::Settings {
        self.qp.settings_mut()
    }

    /// Drops the warm start: the next solve starts from `x = 0` (`ctrl = act`).
    pub fn reset(&mut self) {
        self.warm = false;
        self.x.fill(0.0);
    }

    /// The last frame's QP and its solution (for inspection and tests).
    pub fn last_qp(&self) -> LastQp<'_> {
        LastQp {
            p: &self.p,
            q: &self.q,
            lb: &self.lb,
            ub: &self.ub,
            x: &self.x,
        }
    }

    /// One frame. `qfrc` has nv entries, `moment` nu x nv (row-major), the others nu.
    /// Writes the controls into `ctrl` and the activation after the step into
    /// `act_next`. Shape errors are `Err`; a QP that cannot be formed (non-finite
    /// inputs, crossed bounds) or solved is reported in [`StepInfo::status`], and then
    /// `ctrl` and `act_next` are NaN for a QP that could not be formed, or come from
    /// the best feasible point the solver found (in [0, 1]) otherwise.
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        qfrc: &[f64],
        moment: &[f64],
        length: &[f64],
        velocity: &[f64],
        act: &[f64],
        ctrl: &mut [f64],
        act_next: &mut [f64],
    ) -> Result<StepInfo, Error> {
        let nu = self.nu();
        let nv = qfrc.len();
        if moment.len() != nu * nv {
            return bad_shape(format!(
                "moment has {} entries, expected nu * nv = {nu} * {nv}",
                moment.len()
            ));
        }
        for (name, len) in [
            ("length", length.len()),
            ("velocity", velocity.len()),
            ("act", act.len()),
            ("ctrl", ctrl.len()),
            ("act_next", act_next.len()),
        ] {
            if len != nu {
                return bad_shape(format!("{name} has {len} entries, expected nu = {nu}"));
            }
        }
        if self.k.len() != nv {
            self.k.resize(nv, 0.0);
            self.col_ptr.resize(nv + 1, 0);
            self.col_idx.resize(nu * nv, 0);
            self.col_val.resize(nu * nv, 0.0);
        }
        let finite = qfrc
            .iter()
            .chain(moment)
            .chain(length)
            .chain(velocity)
            .chain(act)
            .all(|v| v.is_finite());
        if !finite {
            return Ok(self.reject(Status::NonFiniteInput, ctrl, act_next));
        }
        self.form_qp(qfrc, moment, length, velocity, act);
        if !self
            .lb
            .iter()
            .zip(&self.ub)
            .all(|(l, u)| l.is_finite() && u.is_finite() && l <= u)
        {
            return Ok(self.reject(Status::InvalidBounds, ctrl, act_next));
        }

        if !self.warm {
            self.x.fill(0.0);
        }
        let info: Info = match self.solver {
            Solver::Newton => self
                .qp
                .solve(&self.p, &self.q, &self.lb, &self.ub, &mut self.x),
            Solver::Clarabel => {
                boxqp::solve_clarabel(&self.p, &self.q, &self.lb, &self.ub, &mut self.x)
            }
        };
        if matches!(
            info.status,
            Status::NonFiniteInput
                | Status::InvalidBounds
                | Status::DimensionMismatch
                | Status::SolverFailed
        ) {
            return Ok(self.reject(info.status, ctrl, act_next));
        }
        self.warm = true;
        let dt = self.dt;
        for i in 0..nu {
            let (x, g) = (self.x[i], self.gain[i]);
            let c = act[i] + x * self.tau2[i] / (dt * g - x * self.tau1[i]);
            ctrl[i] = c.clamp(0.0, 1.0);
            act_next[i] =
                muscle::next_activation_scalar(ctrl[i], act[i], &self.params.dynprm[i], dt, None);
        }
        Ok(StepInfo {
            status: info.status,
            iterations: info.iterations,
            objective: info.objective,
        })
    }

    fn reject(&mut self, status: Status, ctrl: &mut [f64], act_next: &mut [f64]) -> StepInfo {
        ctrl.fill(f64::NAN);
        act_next.fill(f64::NAN);
        self.reset();
        StepInfo {
            status,
            iterations: 0,
            objective: f64::NAN,
        }
    }

    /// Steps 1-3 of the module docs: fills gain, bias, tau1, tau2, k, P, q, lb, ub.
    fn form_qp(
        &mut self,
        qfrc: &[f64],
        moment: &[f64],
        length: &[f64],
        velocity: &[f64],
        act: &[f64],
    ) {
        let nu = self.nu();
        let nv = qfrc.len();
        let dt = self.dt;
        let pr = &self.params;
        for i in 0..nu {
            let g = muscle::gain_scalar(
                length[i],
                velocity[i],
                pr.lengthrange[i],
                pr.acc0[i],
                &pr.gainprm[i],
            );
            self.gain[i] = g.min(-1.0);
            self.bias[i] =
                muscle::bias_scalar(length[i], pr.lengthrange[i], pr.acc0[i], &pr.biasprm[i]);
            let [tau_act, tau_deact, tausmooth] = pr.dynprm[i];
            let a = act[i];
            let ta = tau_act * (0.5 + 1.5 * a);
            let td = tau_deact / (0.5 + 1.5 * a);
            self.tau1[i] = (ta - td) * 1.875 / tausmooth;
            self.tau2[i] = 0.5 * (ta + td);
            self.force[i] = self.gain[i] * a + self.bias[i];
            let (t1, t2, gi) = (self.tau1[i], self.tau2[i], self.gain[i]);
            // ctrl = 1 and ctrl = 0; a bound with a non-positive denominator (a
            // tausmooth so small that the affine time constant turns negative) is
            // reported as invalid by the caller
            let den_lb = (1.0 - a) * t1 + t2;
            let den_ub = t2 - a * t1;
            self.lb[i] = if den_lb > 0.0 {
                dt * gi * (1.0 - a) / den_lb
            } else {
                f64::NAN
            };
            self.ub[i] = if den_ub > 0.0 {
                -dt * gi * a / den_ub
            } else {
                f64::NAN
            };
        }
        // k = AM force - qfrc, AM = moment'
        for j in 0..nv {
            self.k[j] = -qfrc[j];
        }
        for i in 0..nu {
            let f = self.force[i];
            let row = &moment[i * nv..(i + 1) * nv];
            for (kj, m) in self.k.iter_mut().zip(row) {
                *kj += m * f;
            }
        }
        // q = 2 moment k
        for i in 0..nu {
            let ri = &moment[i * nv..(i + 1) * nv];
            self.q[i] = 2.0 * boxqp::dot(ri, &self.k);
        }
        // P = 2 moment moment' + effort I, summed joint by joint over the muscles
        // that span the joint (a muscle crosses few joints: the moment matrix is
        // mostly zeros)
        self.col_ptr[0] = 0;
        let mut nnz = 0;
        for j in 0..nv {
            for i in 0..nu {
                let v = moment[i * nv + j];
                if v != 0.0 {
                    self.col_idx[nnz] = i;
                    self.col_val[nnz] = v;
                    nnz += 1;
                }
            }
            self.col_ptr[j + 1] = nnz;
        }
        self.p.fill(0.0);
        for j in 0..nv {
            let (start, end) = (self.col_ptr[j], self.col_ptr[j + 1]);
            for a in start..end {
                let (i, vi) = (self.col_idx[a], 2.0 * self.col_val[a]);
                let row = &mut self.p[i * nu..(i + 1) * nu];
                for b in start..=a {
                    // col_idx ascending within a joint: the lower triangle (i >= l)
                    row[self.col_idx[b]] += vi * self.col_val[b];
                }
            }
        }
        for i in 0..nu {
            for l in 0..i {
                self.p[l * nu + i] = self.p[i * nu + l];
            }
            self.p[i * nu + i] += self.effort;
        }
    }

    /// Runs [`TendonStepper::step`] over `T` frames with the activation chained
    /// internally: frame `t` uses `act_t` (`act0` for `t = 0`) and produces
    /// `act_{t+1}`. Inputs are stacked frame-major: `qfrc` T x nv, `moment`
    /// T x nu x nv, `length` and `velocity` T x nu; outputs `ctrl` and `act` (the
    /// activation after each step) T x nu, and one [`StepInfo`] per frame pushed onto
    /// `infos`. A frame that fails to form its QP yields NaN controls and stops the
    /// chain there (later frames are NaN too, with the same status).
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &mut self,
        nv: usize,
        qfrc: &[f64],
        moment: &[f64],
        length: &[f64],
        velocity: &[f64],
        act0: &[f64],
        ctrl: &mut [f64],
        act: &mut [f64],
        infos: &mut Vec<StepInfo>,
    ) -> Result<(), Error> {
        let nu = self.nu();
        if nv == 0 || qfrc.len() % nv != 0 {
            return bad_shape(format!(
                "qfrc has {} entries, not a multiple of nv = {nv}",
                qfrc.len()
            ));
        }
        let t = qfrc.len() / nv;
        for (name, len, want) in [
            ("moment", moment.len(), t * nu * nv),
            ("length", length.len(), t * nu),
            ("velocity", velocity.len(), t * nu),
            ("act0", act0.len(), nu),
            ("ctrl", ctrl.len(), t * nu),
            ("act", act.len(), t * nu),
        ] {
            if len != want {
                return bad_shape(format!(
                    "{name} has {len} entries, expected {want} ({t} frames)"
                ));
            }
        }
        let mut cur = act0.to_vec();
        infos.reserve(t);
        for f in 0..t {
            let r = f * nu..(f + 1) * nu;
            let info = self.step(
                &qfrc[f * nv..(f + 1) * nv],
                &moment[f * nu * nv..(f + 1) * nu * nv],
                &length[r.clone()],
                &velocity[r.clone()],
                &cur,
                &mut ctrl[r.clone()],
                &mut act[r.clone()],
            )?;
            cur.copy_from_slice(&act[r]);
            infos.push(info);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
