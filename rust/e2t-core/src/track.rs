//! e2t's tracking step (the `track` preset): the muscle activations of the next model
//! step as the QP's variable, with MuJoCo's activation dynamics inverted exactly.
//!
//! In MuJoCo (stock `actearly = false`, Euler integrator) the muscle force of a step is
//! `gain(len, vel) * act + bias(len)` with the activation `act` at the start of the step,
//! and `ctrl` only moves the activation of the next step:
//! `act' = act + dt * actdot(ctrl, act)`. So the control of frame `t` decides the force
//! of the step from `t+1` to `t+2`, at the state of frame `t+1` (which it does not
//! influence). Given, at that state, the joint force `qfrc` (nv) that brings frame
//! `t+2` onto the reference, the moment matrix (nu x nv, row-major), muscle lengths and
//! velocities, and the activation `act` of frame `t`, the step solves
//!
//! ```text
//! min_a |AM (gain * a + bias) - qfrc|^2 + effort |a|^2,   a_lo <= a <= a_hi
//! ```
//!
//! with `a_lo = act'(ctrl = 0)` and `a_hi = act'(ctrl = 1)`: exactly the activations
//! reachable in one step. The control is then the solution `c` in [0, 1] of
//! `act'(c) = a` (MuJoCo's own dynamics, including the smooth switch of `tausmooth`,
//! which is monotone in `ctrl`), found by safeguarded Newton iterations. Nothing is
//! linearised: if the fit is exact, the next step lands on the reference.
//!
//! `effort > 0` makes the minimiser unique (39 muscles, 23 joints): among the fits, the
//! least total squared activation.
//!
//! Per-joint weights (`set_weights`, default all 1) turn the fit into
//! `sum_j w_j (AM (gain * a + bias) - qfrc)_j^2`: a joint whose reference cannot be
//! followed (held at its range limit by MuJoCo's constraint) is given a small weight so
//! that the muscles shared with other joints are not spent fighting the constraint.

#![allow(clippy::needless_range_loop)] // index arithmetic over muscles and joints reads best as indices

use crate::boxqp::{self, BoxQp, Info, Solver, Status};
use crate::error::{bad_shape, invalid, Error};
use crate::muscle;
use crate::tendon::{check_step_params, MuscleParams};

/// The tracking step with its workspaces and warm start.
#[derive(Debug, Clone)]
pub struct TrackStepper {
    params: MuscleParams,
    dt: f64,
    effort: f64,
    solver: Solver,
    qp: BoxQp,
    /// The solution (activations).
    a: Vec<f64>,
    /// The previous solution's relative place in its box, the warm start.
    s: Vec<f64>,
    /// Per joint, the muscles with a non-zero moment (the moment matrix is sparse).
    nz: Vec<Vec<usize>>,
    warm: bool,
    gain: Vec<f64>,
    bias: Vec<f64>,
    /// Scratch of [`TrackStepper::frame`]: desired acceleration, joint force, dense moments.
    qacc: Vec<f64>,
    qfrc: Vec<f64>,
    moment: Vec<f64>,
    /// `B = AM diag(gain)`, nv x nu row-major.
    b: Vec<f64>,
    r: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
    lb: Vec<f64>,
    ub: Vec<f64>,
    /// Per-joint weights of the force fit (empty: all 1).
    weights: Vec<f64>,
}

/// Tolerance of the activation inversion, absolute on the activation.
const INVERT_TOL: f64 = 1e-14;

impl TrackStepper {
    pub fn new(params: MuscleParams, dt: f64, solver: Solver, effort: f64) -> Result<Self, Error> {
        check_step_params(dt, effort)?;
        let nu = params.nu();
        Ok(TrackStepper {
            params,
            dt,
            effort,
            solver,
            qp: BoxQp::new(nu),
            a: vec![0.0; nu],
            s: vec![0.5; nu],
            nz: Vec::new(),
            qacc: Vec::new(),
            qfrc: Vec::new(),
            moment: Vec::new(),
            warm: false,
            gain: vec![0.0; nu],
            bias: vec![0.0; nu],
            b: Vec::new(),
            r: Vec::new(),
            p: vec![0.0; nu * nu],
            q: vec![0.0; nu],
            lb: vec![0.0; nu],
            ub: vec![0.0; nu],
            weights: Vec::new(),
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

    /// Per-joint weights of the force fit, each finite and >= 0 (an empty slice: all 1).
    /// They stay until set again; the length must be nv at the next solve.
    pub fn set_weights(&mut self, weights: &[f64]) -> Result<(), Error> {
        if let Some(w) = weights.iter().find(|w| !(w.is_finite() && **w >= 0.0)) {
            return invalid(format!("weights must be finite and >= 0, got {w}"));
        }
        self.weights.clear();
        self.weights.extend_from_slice(weights);
        Ok(())
    }

    /// The per-joint weights (empty: all 1).
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// Drops the warm start.
    pub fn reset(&mut self) {
        self.warm = false;
    }

    fn check(
        &self,
        qfrc: &[f64],
        moment: &[f64],
        length: &[f64],
        velocity: &[f64],
    ) -> Result<(), Error> {
        let nu = self.nu();
        let nv = qfrc.len();
        if !self.weights.is_empty() && self.weights.len() != nv {
            return bad_shape(format!(
                "weights have {} entries, expected nv = {nv}",
                self.weights.len()
            ));
        }
        if moment.len() != nu * nv {
            return bad_shape(format!(
                "moment has {} entries, expected nu * nv = {nu} * {nv}",
                moment.len()
            ));
        }
        for (name, len) in [("length", length.len()), ("velocity", velocity.len())] {
            if len != nu {
                return bad_shape(format!("{name} has {len} entries, expected nu = {nu}"));
            }
        }
        Ok(())
    }

    /// Forms `P = 2 (B'B + effort I)`, `q = -2 B'r` for the current lengths/velocities.
    fn form(&mut self, qfrc: &[f64], moment: &[f64], length: &[f64], velocity: &[f64]) {
        let nu = self.nu();
        let nv = qfrc.len();
        let prm = &self.params;
        for i in 0..nu {
            self.gain[i] = muscle::gain_scalar(
                length[i],
                velocity[i],
                prm.lengthrange[i],
                prm.acc0[i],
                &prm.gainprm[i],
            );
            self.bias[i] =
                muscle::bias_scalar(length[i], prm.lengthrange[i], prm.acc0[i], &prm.biasprm[i]);
        }
        self.b.resize(nv * nu, 0.0);
        self.r.resize(nv, 0.0);
        self.nz.resize_with(nv, Vec::new);
        for j in 0..nv {
            let mut passive = 0.0;
            self.nz[j].clear();
            for i in 0..nu {
                let m = moment[i * nv + j];
                self.b[j * nu + i] = m * self.gain[i];
                passive += m * self.bias[i];
                if m != 0.0 {
                    self.nz[j].push(i);
                }
            }
            self.r[j] = qfrc[j] - passive;
        }
        // P = 2 B'B (+ 2 effort I), q = -2 B'r; B is nv x nu, sparse by rows.
        self.p.fill(0.0);
        self.q.fill(0.0);
        for j in 0..nv {
            let row = &self.b[j * nu..(j + 1) * nu];
            let wj = if self.weights.is_empty() {
                1.0
            } else {
                self.weights[j]
            };
            if wj == 0.0 {
                continue;
            }
            let rj = self.r[j];
            for &i1 in &self.nz[j] {
                let b1 = 2.0 * wj * row[i1];
                self.q[i1] -= b1 * rj;
                for &i2 in &self.nz[j] {
                    self.p[i1 * nu + i2] += b1 * row[i2];
                }
            }
        }
        for i in 0..nu {
            self.p[i * nu + i] += 2.0 * self.effort;
        }
    }

    fn solve(&mut self) -> Info {
        let nu = self.nu();
        // warm start: the previous solution's place in its box, carried into the new
        // box (a muscle at its rate limit last frame most likely is again)
        for i in 0..nu {
            let s = if self.warm { self.s[i] } else { 0.5 };
            self.a[i] = self.lb[i] + s * (self.ub[i] - self.lb[i]);
        }
        let info = match self.solver {
            Solver::Newton => self
                .qp
                .solve(&self.p, &self.q, &self.lb, &self.ub, &mut self.a),
            Solver::Clarabel => {
                boxqp::solve_clarabel(&self.p, &self.q, &self.lb, &self.ub, &mut self.a)
            }
        };
        for i in 0..nu {
            let w = self.ub[i] - self.lb[i];
            self.s[i] = if w > 0.0 {
                ((self.a[i] - self.lb[i]) / w).clamp(0.0, 1.0)
            } else {
                0.5
            };
        }
        info
    }

    /// The activations in [0, 1] whose force best gives `qfrc` (no dynamics bound): the
    /// initial activation of a run. Writes them into `act` and starts the warm start.
    pub fn initial(
        &mut self,
        qfrc: &[f64],
        moment: &[f64],
        length: &[f64],
        velocity: &[f64],
        act: &mut [f64],
    ) -> Result<Info, Error> {
        self.check(qfrc, moment, length, velocity)?;
        if act.len() != self.nu() {
            return bad_shape(format!(
                "act has {} entries, expected nu = {}",
                act.len(),
                self.nu()
            ));
        }
        self.form(qfrc, moment, length, velocity);
        self.lb.fill(0.0);
        self.ub.fill(1.0);
        self.warm = false;
        let info = self.solve();
        for (o, &a) in act.iter_mut().zip(&self.a) {
            *o = a.clamp(0.0, 1.0);
        }
        self.warm = info.status.is_ok();
        Ok(info)
    }

    /// One frame (see the module docs). Writes `ctrl` and the activation it gives,
    /// `act_next` (MuJoCo's Euler step of the activation). A QP that cannot be formed or
    /// solved is reported in the status; `ctrl` is then NaN if the QP had non-finite
    /// input, else it comes from the best feasible point found.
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
    ) -> Result<Info, Error> {
        self.check(qfrc, moment, length, velocity)?;
        let nu = self.nu();
        for (name, len) in [
            ("act", act.len()),
            ("ctrl", ctrl.len()),
            ("act_next", act_next.len()),
        ] {
            if len != nu {
                return bad_shape(format!("{name} has {len} entries, expected nu = {nu}"));
            }
        }
        let finite = qfrc
            .iter()
            .chain(moment)
            .chain(length)
            .chain(velocity)
            .chain(act)
            .all(|v| v.is_finite());
        if !finite {
            ctrl.fill(f64::NAN);
            act_next.fill(f64::NAN);
            self.warm = false;
            return Ok(Info {
                status: Status::NonFiniteInput,
                iterations: 0,
                objective: f64::NAN,
            });
        }
        self.form(qfrc, moment, length, velocity);
        for i in 0..nu {
            let prm = &self.params.dynprm[i];
            self.lb[i] = muscle::next_activation_scalar(0.0, act[i], prm, self.dt, None);
            self.ub[i] = muscle::next_activation_scalar(1.0, act[i], prm, self.dt, None);
        }
        let info = self.solve();
        for i in 0..nu {
            let prm = &self.params.dynprm[i];
            let c = invert_activation(self.a[i], act[i], prm, self.dt, self.lb[i], self.ub[i]);
            ctrl[i] = c;
            act_next[i] = muscle::next_activation_scalar(c, act[i], prm, self.dt, None);
        }
        self.warm = info.status.is_ok();
        Ok(info)
    }

    /// One frame of the `track` loop from MuJoCo's raw arrays, without intermediate
    /// allocations: the desired acceleration `qacc = c - kp qpos - kd qvel` (`c` holds the
    /// reference's feed-forward and feedback terms), the joint force of the discrete
    /// step `qfrc = M qacc + dt damping qacc + qfrc_bias - qfrc_passive` (`mass` is the
    /// dense nv x nv inertia, `damping` the per-dof damping), the moment matrix densified
    /// from MuJoCo's sparse rows (`moment`, `rownnz`, `rowadr`, `colind`), then [`step`].
    ///
    /// [`step`]: TrackStepper::step
    #[allow(clippy::too_many_arguments)]
    pub fn frame(
        &mut self,
        c: &[f64],
        kp: f64,
        kd: f64,
        dyn_state: (&[f64], &[f64]),
        mass: &[f64],
        damping: &[f64],
        qfrc_bias: &[f64],
        qfrc_passive: &[f64],
        sparse_moment: (&[f64], &[i32], &[i32], &[i32]),
        length: &[f64],
        velocity: &[f64],
        act: &[f64],
        ctrl: &mut [f64],
        act_next: &mut [f64],
    ) -> Result<Info, Error> {
        let (qpos, qvel) = dyn_state;
        let nv = c.len();
        let nu = self.nu();
        for (name, len) in [
            ("qpos", qpos.len()),
            ("qvel", qvel.len()),
            ("damping", damping.len()),
            ("qfrc_bias", qfrc_bias.len()),
            ("qfrc_passive", qfrc_passive.len()),
        ] {
            if len != nv {
                return bad_shape(format!("{name} has {len} entries, expected nv = {nv}"));
            }
        }
        if mass.len() != nv * nv {
            return bad_shape(format!(
                "mass has {} entries, expected nv * nv = {}",
                mass.len(),
                nv * nv
            ));
        }
        let (values, rownnz, rowadr, colind) = sparse_moment;
        if rownnz.len() != nu || rowadr.len() != nu || colind.len() != values.len() {
            return bad_shape(
                "sparse moment: rownnz and rowadr need nu entries, colind as many as values",
            );
        }
        self.qacc.resize(nv, 0.0);
        self.qfrc.resize(nv, 0.0);
        for j in 0..nv {
            self.qacc[j] = c[j] - kp * qpos[j] - kd * qvel[j];
        }
        for j in 0..nv {
            let row = &mass[j * nv..(j + 1) * nv];
            let mut f = 0.0;
            for (mj, aj) in row.iter().zip(&self.qacc) {
                f += mj * aj;
            }
            self.qfrc[j] = f + self.dt * damping[j] * self.qacc[j] + qfrc_bias[j] - qfrc_passive[j];
        }
        self.moment.clear();
        self.moment.resize(nu * nv, 0.0);
        for i in 0..nu {
            let (adr, nnz) = (rowadr[i] as usize, rownnz[i] as usize);
            if adr + nnz > values.len() {
                return invalid(format!("sparse moment: row {i} runs past the values"));
            }
            for k in adr..adr + nnz {
                let col = colind[k] as usize;
                if col >= nv {
                    return invalid(format!("sparse moment: column {col} out of range"));
                }
                self.moment[i * nv + col] = values[k];
            }
        }
        let qfrc = std::mem::take(&mut self.qfrc);
        let moment = std::mem::take(&mut self.moment);
        let info = self.step(&qfrc, &moment, length, velocity, act, ctrl, act_next);
        self.qfrc = qfrc;
        self.moment = moment;
        info
    }
}

/// The control `c` in [0, 1] with `act + dt * actdot(c, act) = target`, given the values
/// `lo`, `hi` of the left side at `c = 0` and `c = 1` (it is increasing in `c`).
/// Safeguarded Newton with a numerical slope, bracketed by bisection.
pub fn invert_activation(target: f64, act: f64, prm: &[f64], dt: f64, lo: f64, hi: f64) -> f64 {
    if hi.is_nan() || lo.is_nan() || hi <= lo || target <= lo {
        return 0.0;
    }
    if target >= hi {
        return 1.0;
    }
    let f = |c: f64| muscle::next_activation_scalar(c, act, prm, dt, None) - target;
    let (mut a, mut b) = (0.0_f64, 1.0_f64);
    let (mut fa, mut fb) = (lo - target, hi - target);
    // start from the secant of the bracket
    let mut c = a - fa * (b - a) / (fb - fa);
    for _ in 0..60 {
        let fc = f(c);
        if fc.abs() <= INVERT_TOL {
            return c;
        }
        if fc < 0.0 {
            a = c;
            fa = fc;
        } else {
            b = c;
            fb = fc;
        }
        // Newton with a central-difference slope; fall back to bisection outside the bracket
        let h = 1e-7;
        let slope =
            (f((c + h).min(1.0)) - f((c - h).max(0.0))) / ((c + h).min(1.0) - (c - h).max(0.0));
        let mut next = if slope > 0.0 {
            c - fc / slope
        } else {
            f64::NAN
        };
        if !(next > a && next < b) {
            next = if fb - fa > 0.0 { 0.5 * (a + b) } else { c };
        }
        if (next - c).abs() < 1e-16 {
            return next;
        }
        c = next;
    }
    c
}

#[cfg(test)]
mod tests;
