//! Box-constrained convex QP: `min 1/2 x'Px + q'x` subject to `lb <= x <= ub`.
//!
//! Two solvers of the same problem:
//! - [`BoxQp`]: projected Newton, after Tassa, Mansard and Todorov, "Control-Limited
//!   Differential Dynamic Programming" (ICRA 2014), Algorithm 1. Each iteration splits
//!   the variables into a *clamped* set (at a bound with the gradient pushing outward)
//!   and a *free* set, and takes a Newton step on the free subspace with the clamped
//!   variables held. The step length comes from a projected search: where the paper
//!   backtracks (Armijo) along `clamp(x + t d)`, this solver minimises the objective
//!   exactly along that piecewise-linear arc (a piecewise quadratic in `t`, walked
//!   breakpoint by breakpoint at O(n) each), which avoids the long runs of tiny
//!   backtracked steps that the kinks of the arc cause on the tendon QPs. If the
//!   Newton direction does not descend along its arc, the projected gradient is
//!   searched instead. Warm-startable and allocation-free after construction (one
//!   workspace for a given `n`, reused across solves).
//! - [`solve_clarabel`]: the interior-point solver Clarabel on the same problem
//!   (`A = [I; -I]`, `b = [ub; -lb]`, nonnegative cone). Slower, no warm start, but
//!   independent: it is the oracle of the tests and can be selected instead.
//!
//! # Singular `P`
//! `P` must be symmetric positive *semi*-definite. The free block (singular whenever
//! more variables are free than the rank: the tendon QP's `P` is 39x39 of rank <= 23)
//! is always factorised as `P_ff + delta I`, `delta = reg * max(diag P_ff)`
//! (`reg = 1e-13` by default: just above the rounding error of a Cholesky
//! factorisation of this size; raised a hundredfold at a time, at most 5 times, if
//! the factorisation still fails). The regularisation enters only the *direction*
//! `d = -(P_ff + delta I)^{-1} g_f`, computed from the true gradient `g = Px + q`; the
//! step length (exact minimisation along the projected arc with the true `P`), the
//! objective and the convergence test use the unmodified problem. The fixed points
//! are therefore the KKT points of the original problem (the step acts as an
//! iterative refinement of the regularised solve), and where the gradient has a
//! component along a null direction of `P_ff` (objective linear along it) the long
//! step runs into the bounds, as it should. For singular `P` the minimiser is not
//! unique: any KKT point is a minimiser, and which one is returned depends on the
//! warm start.
//!
//! Two additions to the paper's algorithm: a free variable at a bound whose Newton
//! component points out of the box is clamped as well and the direction recomputed
//! (up to 4 rounds per iteration), and the step length is the exact minimiser along
//! the projected arc rather than a backtracking one. Together they bring the mean
//! iteration count on warm-started MyoHand frames from about 9 to about 1.5.
//!
//! # Convergence and statuses
//! The solver stops with [`Status::Converged`] when every variable is clamped or the
//! largest free-gradient entry is below `grad_tol * max(|q|_inf, |Px|_inf)` (a scaled
//! KKT test). It never returns an unflagged non-solution: a stop for any other reason
//! has its own [`Status`], and `x` is then the best feasible point found.

// dense numeric kernels: index loops over several arrays read best as such
#![allow(clippy::needless_range_loop)]

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

/// Why a solve stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Status {
    /// KKT conditions met to tolerance (or all variables clamped at a vertex).
    Converged,
    /// No further decrease was possible in floating point, and the KKT test holds
    /// only to a looser tolerance (`loose_factor * grad_tol`): a near-optimum.
    Stalled,
    /// The iteration limit was reached before convergence.
    MaxIterations,
    /// Neither the Newton nor the projected-gradient direction gave a decrease while
    /// the KKT test fails, even loosely (e.g. `P` not positive semi-definite).
    NoDescent,
    /// The free block could not be factorised even with the largest regularisation
    /// (`P` far from positive semi-definite).
    FactorizationFailed,
    /// The iterates left the finite numbers: the problem is unbounded below (singular
    /// `P`, infinite bounds).
    Unbounded,
    /// `P`, `q` or the warm start had a NaN or infinite entry, or a bound was NaN.
    NonFiniteInput,
    /// Some `lb[i] > ub[i]`.
    InvalidBounds,
    /// Slice lengths do not fit `n`.
    DimensionMismatch,
    /// The Clarabel solver did not report a solution (its status is not
    /// `Solved` / `AlmostSolved`), or could not be set up.
    SolverFailed,
}

impl Status {
    /// True when `x` is a (near-)optimum: [`Status::Converged`] or [`Status::Stalled`].
    pub fn is_ok(self) -> bool {
        matches!(self, Status::Converged | Status::Stalled)
    }

    /// A short snake_case name, e.g. for Python.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Converged => "converged",
            Status::Stalled => "stalled",
            Status::MaxIterations => "max_iterations",
            Status::NoDescent => "no_descent",
            Status::FactorizationFailed => "factorization_failed",
            Status::Unbounded => "unbounded",
            Status::NonFiniteInput => "non_finite_input",
            Status::InvalidBounds => "invalid_bounds",
            Status::DimensionMismatch => "dimension_mismatch",
            Status::SolverFailed => "solver_failed",
        }
    }
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The outcome of a solve (the solution itself is written into the caller's `x`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Info {
    pub status: Status,
    /// Newton iterations (projected Newton) or interior-point iterations (Clarabel).
    pub iterations: usize,
    /// `1/2 x'Px + q'x` at the returned `x` (NaN if the input was rejected).
    pub objective: f64,
}

impl Info {
    fn rejected(status: Status) -> Self {
        Info {
            status,
            iterations: 0,
            objective: f64::NAN,
        }
    }
}

/// Which solver to use for the box QP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Solver {
    /// [`BoxQp`], warm-started.
    #[default]
    Newton,
    /// [`solve_clarabel`].
    Clarabel,
}

impl std::str::FromStr for Solver {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "newton" => Ok(Solver::Newton),
            "clarabel" => Ok(Solver::Clarabel),
            other => Err(format!(
                "unknown solver {other:?}: expected \"newton\" or \"clarabel\""
            )),
        }
    }
}

/// Rounds of clamping free variables that the Newton step would push out of the box.
const MAX_BLOCK_ROUNDS: usize = 4;

/// Tuning of [`BoxQp`]. The defaults suit problems of tens of variables in double
/// precision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Iteration limit.
    pub max_iter: usize,
    /// KKT tolerance, relative to `max(|q|_inf, |Px|_inf)`.
    pub grad_tol: f64,
    /// A step whose decrease is below `improve_tol` times the objective's magnitude
    /// counts as no progress (then [`Status::Stalled`] if the loose KKT test holds).
    pub improve_tol: f64,
    /// Factor on `grad_tol` of the KKT test accepted when progress has stopped.
    pub loose_factor: f64,
    /// Regularisation of the free-block factorisation, relative to its largest
    /// diagonal entry (see the module documentation).
    pub reg: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            max_iter: 100,
            grad_tol: 1e-10,
            improve_tol: 1e-15,
            loose_factor: 1e4,
            reg: 1e-13,
        }
    }
}

/// Projected-Newton workspace for problems of one size `n` (see the module docs).
#[derive(Debug, Clone)]
pub struct BoxQp {
    n: usize,
    settings: Settings,
    /// `P x` at the current iterate.
    px: Vec<f64>,
    grad: Vec<f64>,
    /// Search direction (zero on clamped variables).
    dir: Vec<f64>,
    /// Trial point of the line search and `P` times it.
    xt: Vec<f64>,
    pxt: Vec<f64>,
    clamped: Vec<bool>,
    /// Clamped set of the current factorisation (valid if `factor_ok`).
    factor_clamped: Vec<bool>,
    factor_ok: bool,
    /// Regularisation of the current factorisation (0 if none was needed).
    delta: f64,
    /// Indices of the free variables, `nfree` of them.
    free_idx: Vec<usize>,
    nfree: usize,
    /// Cholesky factor of the free block, row-major `nfree x nfree` (lower triangle).
    chol: Vec<f64>,
    /// Reciprocals of the factor's diagonal.
    inv_diag: Vec<f64>,
    /// Right-hand side / solution of the free-block solve.
    rhs: Vec<f64>,
    // arc search: breakpoints, their order, the moving part of the direction, P times
    // it, and the gradient along the arc
    tbreak: Vec<f64>,
    order: Vec<usize>,
    /// The Newton trial point and `P` times it, kept while the gradient is tried.
    xn: Vec<f64>,
    pxn: Vec<f64>,
    dm: Vec<f64>,
    pdm: Vec<f64>,
    gz: Vec<f64>,
}

impl BoxQp {
    /// A workspace for `n` variables with default [`Settings`].
    pub fn new(n: usize) -> Self {
        Self::with_settings(n, Settings::default())
    }

    pub fn with_settings(n: usize, settings: Settings) -> Self {
        BoxQp {
            n,
            settings,
            px: vec![0.0; n],
            grad: vec![0.0; n],
            dir: vec![0.0; n],
            xt: vec![0.0; n],
            pxt: vec![0.0; n],
            clamped: vec![false; n],
            factor_clamped: vec![false; n],
            factor_ok: false,
            delta: 0.0,
            free_idx: vec![0; n],
            nfree: 0,
            chol: vec![0.0; n * n],
            inv_diag: vec![0.0; n],
            rhs: vec![0.0; n],
            tbreak: vec![0.0; n],
            order: vec![0; n],
            xn: vec![0.0; n],
            pxn: vec![0.0; n],
            dm: vec![0.0; n],
            pdm: vec![0.0; n],
            gz: vec![0.0; n],
        }
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    pub fn settings_mut(&mut self) -> &mut Settings {
        &mut self.settings
    }

    /// Solves the box QP. `p` is `n x n` row-major and symmetric (both triangles are
    /// read), `q`, `lb`, `ub` have `n` entries (bounds may be infinite). `x` holds the
    /// warm start on entry (clamped into the bounds first) and the solution on exit.
    /// On a rejected input (`NonFiniteInput`, `InvalidBounds`, `DimensionMismatch`)
    /// `x` is left untouched.
    pub fn solve(&mut self, p: &[f64], q: &[f64], lb: &[f64], ub: &[f64], x: &mut [f64]) -> Info {
        let n = self.n;
        if p.len() != n * n || q.len() != n || lb.len() != n || ub.len() != n || x.len() != n {
            return Info::rejected(Status::DimensionMismatch);
        }
        if let Some(status) = check_problem(p, q, lb, ub) {
            return Info::rejected(status);
        }
        if x.iter().any(|v| v.is_nan()) {
            return Info::rejected(Status::NonFiniteInput);
        }
        for i in 0..n {
            x[i] = x[i].clamp(lb[i], ub[i]);
        }
        if x.iter().any(|v| !v.is_finite()) {
            return Info::rejected(Status::NonFiniteInput);
        }
        self.factor_ok = false;
        let s = self.settings;
        let q_scale = inf_norm(q);
        let p_max = inf_norm(p);
        let x0_scale = inf_norm(x);

        matvec(p, x, &mut self.px);
        let mut no_progress = false;
        let mut iter = 0;
        let status = loop {
            // gradient, clamped set, KKT test
            let mut px_scale: f64 = 0.0;
            for i in 0..n {
                self.grad[i] = q[i] + self.px[i];
                px_scale = px_scale.max(self.px[i].abs());
            }
            let g_scale = q_scale
                .max(px_scale)
                .max(p_max * x0_scale)
                .max(f64::MIN_POSITIVE);
            let mut gmax: f64 = 0.0;
            let mut nfree = 0;
            for i in 0..n {
                let g = self.grad[i];
                let c = (x[i] == lb[i] && g > 0.0) || (x[i] == ub[i] && g < 0.0);
                self.clamped[i] = c;
                if !c {
                    gmax = gmax.max(g.abs());
                    self.free_idx[nfree] = i;
                    nfree += 1;
                }
            }
            self.nfree = nfree;
            if nfree == 0 || gmax <= s.grad_tol * g_scale {
                break Status::Converged;
            }
            if no_progress {
                break if gmax <= s.loose_factor * s.grad_tol * g_scale {
                    Status::Stalled
                } else {
                    Status::NoDescent
                };
            }
            if iter >= s.max_iter {
                break Status::MaxIterations;
            }
            iter += 1;

            // Newton direction on the free subspace, d_f = -(P_ff + delta I)^{-1} g_f.
            // A free variable at a bound (its gradient points inwards) whose Newton
            // component points out of the box would stop the step at once: it is
            // clamped too and the direction recomputed on the rest (a few rounds).
            let mut rounds = 0;
            let mut factor_failed = false;
            loop {
                if !self.factor_ok || self.clamped != self.factor_clamped {
                    if !self.factorize(p) {
                        factor_failed = true;
                        break;
                    }
                    self.factor_clamped.copy_from_slice(&self.clamped);
                    self.factor_ok = true;
                }
                let nf = self.nfree;
                for k in 0..nf {
                    self.rhs[k] = -self.grad[self.free_idx[k]];
                }
                chol_solve(
                    &self.chol[..nf * nf],
                    nf,
                    &self.inv_diag[..nf],
                    &mut self.rhs[..nf],
                );
                self.dir.fill(0.0);
                for k in 0..nf {
                    self.dir[self.free_idx[k]] = self.rhs[k];
                }
                if rounds >= MAX_BLOCK_ROUNDS {
                    break;
                }
                let mut blocked = false;
                for k in 0..nf {
                    let i = self.free_idx[k];
                    let d = self.dir[i];
                    if (x[i] == lb[i] && d < 0.0) || (x[i] == ub[i] && d > 0.0) {
                        self.clamped[i] = true;
                        blocked = true;
                    }
                }
                if !blocked {
                    break;
                }
                rounds += 1;
                let mut nf = 0;
                for i in 0..n {
                    if !self.clamped[i] {
                        self.free_idx[nf] = i;
                        nf += 1;
                    }
                }
                self.nfree = nf;
                if nf == 0 {
                    self.dir.fill(0.0);
                    break;
                }
            }
            if factor_failed || !self.dir.iter().all(|d| d.is_finite()) {
                break Status::FactorizationFailed;
            }
            if self.unbounded_ray(p, lb, ub) {
                break Status::Unbounded;
            }
            // exact search along the projected arc clamp(x + t d); if the Newton
            // direction does not make progress, the projected gradient (steepest
            // descent on the gradient-free variables: a descent direction, since free
            // variables at a bound have an inward gradient)
            let mut progress = match self.arc_search(p, lb, ub, x) {
                Arc::Step => self.decrease(q, x),
                Arc::NoDescent => None,
                Arc::Unbounded => break Status::Unbounded,
            };
            if !progress.is_some_and(|(dec, scale)| dec > s.improve_tol * scale) {
                if progress.is_some() {
                    // keep the Newton point in case the gradient does no better
                    self.xn.copy_from_slice(&self.xt);
                    self.pxn.copy_from_slice(&self.pxt);
                }
                for i in 0..n {
                    let g = self.grad[i];
                    let c = (x[i] == lb[i] && g > 0.0) || (x[i] == ub[i] && g < 0.0);
                    self.dir[i] = if c { 0.0 } else { -g };
                }
                let by_gradient = match self.arc_search(p, lb, ub, x) {
                    Arc::Step => self.decrease(q, x),
                    Arc::NoDescent => None,
                    Arc::Unbounded => break Status::Unbounded,
                };
                match (by_gradient, progress) {
                    (Some((dg, _)), Some((dn, _))) if dg <= dn => {
                        std::mem::swap(&mut self.xt, &mut self.xn);
                        std::mem::swap(&mut self.pxt, &mut self.pxn);
                    }
                    (None, Some(_)) => {
                        std::mem::swap(&mut self.xt, &mut self.xn);
                        std::mem::swap(&mut self.pxt, &mut self.pxn);
                    }
                    _ => progress = by_gradient,
                }
                // neither direction makes real progress: stop after this step
                no_progress = !progress.is_some_and(|(dec, scale)| dec > s.improve_tol * scale);
            }
            let Some(_) = progress else {
                no_progress = true;
                continue;
            };
            if self.xt.iter().any(|v| !v.is_finite()) {
                break Status::Unbounded;
            }
            x.copy_from_slice(&self.xt);
            std::mem::swap(&mut self.px, &mut self.pxt);
        };
        Info {
            status,
            iterations: iter,
            objective: objective_with_px(q, x, &self.px),
        }
    }

    /// Cholesky factorisation of the free block into `self.chol`, of
    /// `P_ff + delta I` with `delta = reg * max(diag P_ff)` (raised a hundredfold at
    /// a time, at most 5 times, if that fails). Sets `self.delta`.
    fn factorize(&mut self, p: &[f64]) -> bool {
        let n = self.n;
        let nf = self.nfree;
        let mut maxdiag: f64 = 0.0;
        for a in 0..nf {
            let i = self.free_idx[a];
            maxdiag = maxdiag.max(p[i * n + i].abs());
        }
        // a zero free block (linear objective on it): any positive delta makes the
        // step long enough to reach the bounds
        let base = if maxdiag > 0.0 { maxdiag } else { 1.0 };
        let mut delta = self.settings.reg * base;
        for _ in 0..6 {
            for a in 0..nf {
                let i = self.free_idx[a];
                let row = &p[i * n..(i + 1) * n];
                for b in 0..=a {
                    self.chol[a * nf + b] = row[self.free_idx[b]];
                }
                self.chol[a * nf + a] += delta;
            }
            if chol_factor(&mut self.chol[..nf * nf], nf, &mut self.inv_diag[..nf], 0.0).is_some() {
                self.delta = delta;
                return true;
            }
            delta *= 100.0;
        }
        false
    }

    /// True if the part `u` of the Newton direction that moves towards infinite
    /// bounds is a descent direction (`g'u < 0`) with no curvature beyond the
    /// regularisation (`u'Pu <= 1e3 delta |u|^2`): the objective decreases without
    /// bound along that ray. Costs a product with `P` only if some variable moves
    /// towards an infinite bound, never for a problem with finite bounds.
    fn unbounded_ray(&mut self, p: &[f64], lb: &[f64], ub: &[f64]) -> bool {
        if self.delta == 0.0 {
            return false; // a positive definite free block: the step is bounded
        }
        let n = self.n;
        let mut any = false;
        for i in 0..n {
            let d = self.dir[i];
            let to_inf =
                (d > 0.0 && ub[i] == f64::INFINITY) || (d < 0.0 && lb[i] == f64::NEG_INFINITY);
            self.xt[i] = if to_inf { d } else { 0.0 };
            any |= to_inf;
        }
        if !any {
            return false;
        }
        matvec(p, &self.xt, &mut self.pxt);
        let mut curv = 0.0;
        let mut gu = 0.0;
        let mut uu = 0.0;
        for i in 0..n {
            curv += self.xt[i] * self.pxt[i];
            gu += self.xt[i] * self.grad[i];
            uu += self.xt[i] * self.xt[i];
        }
        gu < 0.0 && curv <= 1e3 * self.delta * uu
    }

    /// Decrease of the objective from `x` to `self.xt` (with `P xt` in `self.pxt`),
    /// computed as `-(g'dx + 1/2 dx'P dx)` without cancellation between objective
    /// values, and the magnitude of the objective's terms at `xt`; `None` if the
    /// objective does not decrease.
    fn decrease(&self, q: &[f64], x: &[f64]) -> Option<(f64, f64)> {
        let mut dec = 0.0;
        let mut scale = 0.0;
        for i in 0..self.n {
            let dx = self.xt[i] - x[i];
            dec -= dx * (self.grad[i] + 0.5 * (self.pxt[i] - self.px[i]));
            scale += (q[i] * self.xt[i]).abs() + 0.5 * (self.xt[i] * self.pxt[i]).abs();
        }
        (dec > 0.0 && dec.is_finite() && scale.is_finite()).then_some((dec, scale))
    }

    /// Minimises the objective along the projected arc `x(t) = clamp(x + t d)`,
    /// `t >= 0`, `d = self.dir`: the arc is a chain of straight segments between the
    /// breakpoints at which coordinates reach their bounds, on each of which the
    /// objective is a quadratic in `t`. Walks the segments in order, keeping the
    /// gradient and `P d_moving` up to date in O(n) per breakpoint, and stops at the
    /// first local minimiser. Writes it to `self.xt` and `P xt` to `self.pxt`.
    fn arc_search(&mut self, p: &[f64], lb: &[f64], ub: &[f64], x: &[f64]) -> Arc {
        let n = self.n;
        let mut nb = 0;
        for i in 0..n {
            let d = self.dir[i];
            let tb = if d > 0.0 {
                (ub[i] - x[i]) / d
            } else if d < 0.0 {
                (lb[i] - x[i]) / d
            } else {
                f64::INFINITY
            };
            self.tbreak[i] = tb;
            if d != 0.0 && tb > 0.0 {
                self.dm[i] = d;
                if tb < f64::INFINITY {
                    self.order[nb] = i;
                    nb += 1;
                }
            } else {
                self.dm[i] = 0.0;
            }
        }
        let tbreak = &self.tbreak;
        self.order[..nb].sort_unstable_by(|&a, &b| tbreak[a].total_cmp(&tbreak[b]));
        matvec(p, &self.dm, &mut self.pdm);
        self.gz.copy_from_slice(&self.grad);
        let mut t = 0.0;
        let mut next = 0;
        let tstar = loop {
            let slope = dot(&self.gz, &self.dm);
            let curv = dot(&self.dm, &self.pdm);
            let t_next = if next < nb {
                self.tbreak[self.order[next]]
            } else {
                f64::INFINITY
            };
            if slope >= 0.0 || slope.is_nan() {
                break t;
            }
            if curv > 0.0 {
                let step = -slope / curv;
                if t + step <= t_next {
                    break t + step;
                }
            } else if t_next == f64::INFINITY {
                return Arc::Unbounded;
            }
            // on to the next breakpoint, where the coordinates reaching it stop
            let ds = t_next - t;
            for i in 0..n {
                self.gz[i] += ds * self.pdm[i];
            }
            t = t_next;
            while next < nb && self.tbreak[self.order[next]] <= t {
                let i = self.order[next];
                let di = self.dm[i];
                self.dm[i] = 0.0;
                // P is symmetric: its column i is its row i
                let row = &p[i * n..(i + 1) * n];
                for (pd, r) in self.pdm.iter_mut().zip(row) {
                    *pd -= di * r;
                }
                next += 1;
            }
        };
        if tstar <= 0.0 || !tstar.is_finite() {
            return Arc::NoDescent;
        }
        for i in 0..n {
            self.xt[i] = (x[i] + tstar * self.dir[i]).clamp(lb[i], ub[i]);
        }
        matvec(p, &self.xt, &mut self.pxt);
        Arc::Step
    }
}

/// Outcome of [`BoxQp::arc_search`].
enum Arc {
    /// A point with a lower model objective is in `xt`.
    Step,
    /// The direction does not descend along the arc.
    NoDescent,
    /// The objective decreases without bound along the arc.
    Unbounded,
}

/// Shared input checks: NaN / infinite data, NaN or crossed bounds.
fn check_problem(p: &[f64], q: &[f64], lb: &[f64], ub: &[f64]) -> Option<Status> {
    if !all_finite(p) || !all_finite(q) {
        return Some(Status::NonFiniteInput);
    }
    if lb.iter().chain(ub).any(|v| v.is_nan()) {
        return Some(Status::NonFiniteInput);
    }
    if lb
        .iter()
        .zip(ub)
        .any(|(l, u)| l > u || *l == f64::INFINITY || *u == f64::NEG_INFINITY)
    {
        return Some(Status::InvalidBounds);
    }
    None
}

/// True if no entry is infinite or NaN (`x * 0` is 0 exactly for finite `x`, NaN
/// otherwise; summed in four lanes so that the loop vectorises).
fn all_finite(v: &[f64]) -> bool {
    let mut acc = [0.0f64; 4];
    let mut c = v.chunks_exact(4);
    for x in &mut c {
        for k in 0..4 {
            acc[k] += x[k] * 0.0;
        }
    }
    let tail: f64 = c.remainder().iter().map(|x| x * 0.0).sum();
    (acc[0] + acc[1] + acc[2] + acc[3] + tail) == 0.0
}

/// Largest absolute entry (of finite data), in four lanes.
fn inf_norm(v: &[f64]) -> f64 {
    let mut m = [0.0f64; 4];
    let mut c = v.chunks_exact(4);
    for x in &mut c {
        for k in 0..4 {
            let a = x[k].abs();
            m[k] = if a > m[k] { a } else { m[k] };
        }
    }
    let tail = c.remainder().iter().fold(0.0f64, |a, x| a.max(x.abs()));
    m[0].max(m[1]).max(m[2]).max(m[3]).max(tail)
}

/// Dot product with four independent partial sums (the additions of one running
/// sum would wait on each other: this is the hot kernel of the solver).
#[inline]
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 4];
    let mut ca = a.chunks_exact(4);
    let mut cb = b.chunks_exact(4);
    for (x, y) in (&mut ca).zip(&mut cb) {
        acc[0] += x[0] * y[0];
        acc[1] += x[1] * y[1];
        acc[2] += x[2] * y[2];
        acc[3] += x[3] * y[3];
    }
    let mut tail = 0.0;
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        tail += x * y;
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// `y = A x` for a row-major square `A`.
fn matvec(a: &[f64], x: &[f64], y: &mut [f64]) {
    let n = x.len();
    for (i, yi) in y.iter_mut().enumerate() {
        let row = &a[i * n..(i + 1) * n];
        *yi = dot(row, x);
    }
}

fn objective_with_px(q: &[f64], x: &[f64], px: &[f64]) -> f64 {
    x.iter()
        .zip(q)
        .zip(px)
        .map(|((xi, qi), pxi)| xi * (qi + 0.5 * pxi))
        .sum()
}

/// `1/2 x'Px + q'x` for a row-major `n x n` `P`.
pub fn objective(p: &[f64], q: &[f64], x: &[f64]) -> f64 {
    let n = x.len();
    let mut f = 0.0;
    for i in 0..n {
        let row = &p[i * n..(i + 1) * n];
        let pxi = dot(row, x);
        f += x[i] * (q[i] + 0.5 * pxi);
    }
    f
}

/// In-place Cholesky `A + E = L L'` of a row-major `n x n` matrix whose lower
/// triangle is set; `L` overwrites the lower triangle, and `inv_diag` (n entries)
/// receives the reciprocals `1 / L_jj` (multiplications instead of divisions in the
/// hot loops). A pivot (Schur complement diagonal, `L_jj^2`) not above `min_pivot`
/// is replaced by `min_pivot` (`E` is diagonal, zero elsewhere); a zero `min_pivot`
/// makes that a failure instead. Returns the number of replaced pivots, or `None` on
/// failure or non-finite data.
fn chol_factor(a: &mut [f64], n: usize, inv_diag: &mut [f64], min_pivot: f64) -> Option<usize> {
    let mut replaced = 0;
    for j in 0..n {
        let (head, tail) = a.split_at_mut(j * n);
        let rowj = &mut tail[..n];
        // finish row j of L (entries k < j), using rows of L above it
        for k in 0..j {
            let rowk = &head[k * n..k * n + k];
            let s = dot(rowk, &rowj[..k]);
            rowj[k] = (rowj[k] - s) * inv_diag[k];
        }
        let mut d = rowj[j] - dot(&rowj[..j], &rowj[..j]);
        if !d.is_finite() {
            return None;
        }
        if d <= min_pivot {
            if min_pivot <= 0.0 {
                return None;
            }
            d = min_pivot;
            replaced += 1;
        }
        rowj[j] = d.sqrt();
        inv_diag[j] = 1.0 / rowj[j];
    }
    Some(replaced)
}

/// Solves `L L' y = b` in place, `L` and `inv_diag` from [`chol_factor`].
fn chol_solve(l: &[f64], n: usize, inv_diag: &[f64], b: &mut [f64]) {
    for i in 0..n {
        let row = &l[i * n..i * n + i];
        let s = dot(row, &b[..i]);
        b[i] = (b[i] - s) * inv_diag[i];
    }
    for i in (0..n).rev() {
        let bi = b[i] * inv_diag[i];
        b[i] = bi;
        // eliminate column i of L' from the rows above
        let row = &l[i * n..i * n + i];
        for (bk, lik) in b[..i].iter_mut().zip(row) {
            *bk -= lik * bi;
        }
    }
}

/// Solves the same box QP with Clarabel (`verbose = false`, tolerances tightened to
/// 1e-10, the objective scaled by `1 / max(|P|_max, |q|_inf)` so that they act as
/// relative ones). The rows of infinite bounds are left out. The solution is clamped into the
/// bounds (the interior-point iterate can miss them by its tolerance) and written into
/// `x`; the iteration count is Clarabel's. `x` is not read (no warm start).
pub fn solve_clarabel(p: &[f64], q: &[f64], lb: &[f64], ub: &[f64], x: &mut [f64]) -> Info {
    let n = q.len();
    if p.len() != n * n || lb.len() != n || ub.len() != n || x.len() != n {
        return Info::rejected(Status::DimensionMismatch);
    }
    if let Some(status) = check_problem(p, q, lb, ub) {
        return Info::rejected(status);
    }
    // P: upper triangle in CSC (column by column, rows 0..=j), symmetrised
    let mut colptr = Vec::with_capacity(n + 1);
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    colptr.push(0);
    for j in 0..n {
        for i in 0..=j {
            let v = 0.5 * (p[i * n + j] + p[j * n + i]);
            if v != 0.0 {
                rowval.push(i);
                nzval.push(v);
            }
        }
        colptr.push(rowval.len());
    }
    // scale the objective to O(1) data: Clarabel's gap tolerances are partly absolute,
    // and the tendon QPs have objectives of order 1e-6
    let scale = inf_norm(p).max(inf_norm(q));
    let scale = if scale > 0.0 && scale.is_finite() {
        1.0 / scale
    } else {
        1.0
    };
    nzval.iter_mut().for_each(|v| *v *= scale);
    let qs: Vec<f64> = q.iter().map(|v| v * scale).collect();
    let pm = CscMatrix::new(n, n, colptr, rowval, nzval);
    // A: one row +x_i <= ub_i per finite ub, one row -x_i <= -lb_i per finite lb
    let mut rows_ub = Vec::new();
    let mut rows_lb = Vec::new();
    let mut b = Vec::new();
    for i in 0..n {
        if ub[i].is_finite() {
            rows_ub.push(i);
            b.push(ub[i]);
        }
    }
    for i in 0..n {
        if lb[i].is_finite() {
            rows_lb.push(i);
            b.push(-lb[i]);
        }
    }
    let m = b.len();
    let mut ai = Vec::with_capacity(m);
    let mut aj = Vec::with_capacity(m);
    let mut av = Vec::with_capacity(m);
    for (r, &i) in rows_ub.iter().enumerate() {
        ai.push(r);
        aj.push(i);
        av.push(1.0);
    }
    for (r, &i) in rows_lb.iter().enumerate() {
        ai.push(rows_ub.len() + r);
        aj.push(i);
        av.push(-1.0);
    }
    let am = CscMatrix::new_from_triplets(m, n, ai, aj, av);
    let cones = [SupportedConeT::NonnegativeConeT(m)];
    let settings = DefaultSettings {
        verbose: false,
        tol_gap_abs: 1e-10,
        tol_gap_rel: 1e-10,
        tol_feas: 1e-10,
        ..DefaultSettings::default()
    };
    let mut solver = match DefaultSolver::new(&pm, &qs, &am, &b, &cones, settings) {
        Ok(s) => s,
        Err(_) => return Info::rejected(Status::SolverFailed),
    };
    solver.solve();
    let sol = &solver.solution;
    let status = match sol.status {
        SolverStatus::Solved => Status::Converged,
        SolverStatus::AlmostSolved => Status::Stalled,
        SolverStatus::DualInfeasible | SolverStatus::AlmostDualInfeasible => Status::Unbounded,
        _ => Status::SolverFailed,
    };
    let iterations = sol.iterations as usize;
    if !status.is_ok() || sol.x.iter().any(|v| !v.is_finite()) {
        return Info {
            status: if status.is_ok() {
                Status::SolverFailed
            } else {
                status
            },
            iterations,
            objective: f64::NAN,
        };
    }
    for i in 0..n {
        x[i] = sol.x[i].clamp(lb[i], ub[i]);
    }
    Info {
        status,
        iterations,
        objective: objective(p, q, x),
    }
}

/// KKT residual of `x` for the box QP, scaled as in [`BoxQp`]'s convergence test:
/// the largest of the bound violations and of the "wrong-signed" gradient entries
/// (any sign inside the box, outward-pointing at a bound), divided by
/// `max(|q|_inf, |Px|_inf)`. Zero at an exact optimum. Entries within `bound_tol` of a
/// bound count as at the bound (for interior-point solutions).
pub fn kkt_residual(
    p: &[f64],
    q: &[f64],
    lb: &[f64],
    ub: &[f64],
    x: &[f64],
    bound_tol: f64,
) -> f64 {
    let n = x.len();
    let mut g = vec![0.0; n];
    matvec(p, x, &mut g);
    let scale = inf_norm(q).max(inf_norm(&g)).max(f64::MIN_POSITIVE);
    let mut r: f64 = 0.0;
    for i in 0..n {
        g[i] += q[i];
        r = r.max(lb[i] - x[i]).max(x[i] - ub[i]);
        let at_lb = x[i] - lb[i] <= bound_tol;
        let at_ub = ub[i] - x[i] <= bound_tol;
        let e = match (at_lb, at_ub) {
            (true, true) => 0.0,
            (true, false) => (-g[i]).max(0.0),
            (false, true) => g[i].max(0.0),
            (false, false) => g[i].abs(),
        };
        r = r.max(e / scale);
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SplitMix64: a small deterministic generator for the randomised tests.
    struct Rng(u64);
    impl Rng {
        fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        fn uniform(&mut self) -> f64 {
            (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
        }
        fn normal(&mut self) -> f64 {
            let u1 = self.uniform().max(1e-300);
            let u2 = self.uniform();
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        }
    }

    /// `P = B'B (+ mu I)` for a random `r x n` `B`, row-major.
    fn gram(rng: &mut Rng, n: usize, r: usize, mu: f64) -> (Vec<f64>, Vec<f64>) {
        let b: Vec<f64> = (0..r * n).map(|_| rng.normal()).collect();
        let mut p = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                let mut s = 0.0;
                for k in 0..r {
                    s += b[k * n + i] * b[k * n + j];
                }
                p[i * n + j] = s;
            }
            p[i * n + i] += mu;
        }
        (p, b)
    }

    fn random_box(rng: &mut Rng, n: usize, width: f64) -> (Vec<f64>, Vec<f64>) {
        let lb: Vec<f64> = (0..n).map(|_| -width * rng.uniform()).collect();
        let ub: Vec<f64> = lb.iter().map(|l| l + width * rng.uniform()).collect();
        (lb, ub)
    }

    /// Solves with both solvers and checks: statuses, objective agreement (1e-8
    /// relative), KKT of our solution, feasibility.
    fn check_against_clarabel(
        p: &[f64],
        q: &[f64],
        lb: &[f64],
        ub: &[f64],
        x0: &[f64],
    ) -> (Info, Info) {
        let n = q.len();
        let mut qp = BoxQp::new(n);
        let mut x = x0.to_vec();
        let info = qp.solve(p, q, lb, ub, &mut x);
        let mut xc = vec![0.0; n];
        let cinfo = solve_clarabel(p, q, lb, ub, &mut xc);
        assert_eq!(info.status, Status::Converged, "newton: {info:?}");
        assert!(cinfo.status.is_ok(), "clarabel: {cinfo:?}");
        for i in 0..n {
            assert!(x[i] >= lb[i] && x[i] <= ub[i]);
        }
        assert!(
            (info.objective - objective(p, q, &x)).abs() <= 1e-12 * info.objective.abs().max(1.0)
        );
        let scale = info.objective.abs().max(cinfo.objective.abs()).max(1e-300);
        // ours can only be worse than the true optimum; Clarabel's clamped point is
        // feasible so it bounds the optimum from above
        assert!(
            info.objective <= cinfo.objective + 1e-8 * scale,
            "newton {} vs clarabel {}",
            info.objective,
            cinfo.objective
        );
        assert!(
            (info.objective - cinfo.objective).abs() <= 1e-8 * scale,
            "newton {} vs clarabel {}",
            info.objective,
            cinfo.objective
        );
        let r = kkt_residual(p, q, lb, ub, &x, 0.0);
        assert!(r <= 1e-9, "kkt residual {r}");
        (info, cinfo)
    }

    #[test]
    fn unconstrained_pd_is_one_newton_step() {
        let mut rng = Rng(1);
        let n = 8;
        let (p, _) = gram(&mut rng, n, n, 0.5);
        let q: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let lb = vec![f64::NEG_INFINITY; n];
        let ub = vec![f64::INFINITY; n];
        let mut x = vec![0.0; n];
        let info = BoxQp::new(n).solve(&p, &q, &lb, &ub, &mut x);
        assert_eq!(info.status, Status::Converged);
        assert_eq!(info.iterations, 1);
        let mut g = vec![0.0; n];
        matvec(&p, &x, &mut g);
        for i in 0..n {
            assert!((g[i] + q[i]).abs() < 1e-10);
        }
    }

    #[test]
    fn random_pd_problems_match_clarabel() {
        let mut rng = Rng(2);
        for trial in 0..60 {
            let n = 1 + (trial % 40);
            let (p, _) = gram(&mut rng, n, n + 3, 1e-3);
            let q: Vec<f64> = (0..n).map(|_| 3.0 * rng.normal()).collect();
            let (lb, ub) = random_box(&mut rng, n, 2.0);
            let x0: Vec<f64> = (0..n).map(|_| 4.0 * rng.normal()).collect();
            check_against_clarabel(&p, &q, &lb, &ub, &x0);
        }
    }

    #[test]
    fn rank_deficient_39_by_23_matches_clarabel() {
        // the tendon QP's shape: P = 2 A'A (39x39, rank 23), q = 2 A'k in its range
        let mut rng = Rng(3);
        let (n, r) = (39, 23);
        let mut max_interior = 0;
        for trial in 0..40 {
            let (mut p, a) = gram(&mut rng, n, r, 0.0);
            p.iter_mut().for_each(|v| *v *= 2.0);
            let lb: Vec<f64> = (0..n).map(|_| -1.0 - rng.uniform()).collect();
            let ub = vec![0.0; n];
            // odd trials: k = -A x_true with x_true inside the box, so that the
            // residual can vanish and the optimum is an interior face of dimension > 0
            let k: Vec<f64> = if trial % 2 == 1 {
                let xt: Vec<f64> = lb.iter().map(|l| l * (0.1 + 0.8 * rng.uniform())).collect();
                (0..r)
                    .map(|i| -(0..n).map(|j| a[i * n + j] * xt[j]).sum::<f64>())
                    .collect()
            } else {
                (0..r).map(|_| 5.0 * rng.normal()).collect()
            };
            let q: Vec<f64> = (0..n)
                .map(|j| 2.0 * (0..r).map(|i| a[i * n + j] * k[i]).sum::<f64>())
                .collect();
            let (info, _) = check_against_clarabel(&p, &q, &lb, &ub, &vec![0.0; n]);
            assert!(info.iterations < 50);
            if trial % 2 == 1 {
                // min ||Ax + k||^2 - ||k||^2 = -||k||^2
                let kk: f64 = k.iter().map(|v| v * v).sum();
                assert!(
                    (info.objective + kk).abs() <= 1e-9 * kk,
                    "{} {}",
                    info.objective,
                    -kk
                );
            }
            max_interior = max_interior.max(BoxQp::free_count_at(&p, &q, &lb, &ub));
        }
        // some solutions have more free variables than the rank: a singular free block
        assert!(max_interior > r, "{max_interior}");
    }

    #[test]
    fn singular_with_linear_null_component_matches_clarabel() {
        // q not in range(P): the objective is linear along null directions and the
        // solution sits on bounds there
        let mut rng = Rng(4);
        let (n, r) = (39, 23);
        for _ in 0..20 {
            let (p, _) = gram(&mut rng, n, r, 0.0);
            let q: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
            let (lb, ub) = random_box(&mut rng, n, 3.0);
            check_against_clarabel(&p, &q, &lb, &ub, &vec![0.0; n]);
        }
    }

    #[test]
    fn degenerate_problems() {
        let mut rng = Rng(5);
        let n = 12;
        // P = 0: a linear program on a box, solved at a vertex
        let p = vec![0.0; n * n];
        let q: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let (lb, ub) = random_box(&mut rng, n, 1.0);
        let mut x = vec![0.0; n];
        let info = BoxQp::new(n).solve(&p, &q, &lb, &ub, &mut x);
        assert_eq!(info.status, Status::Converged);
        for i in 0..n {
            assert_eq!(x[i], if q[i] > 0.0 { lb[i] } else { ub[i] });
        }
        // fixed variables (lb == ub), q = 0, zero rows in P, x0 far outside
        let (mut p, _) = gram(&mut rng, n, 5, 0.0);
        for j in 0..n {
            p[3 * n + j] = 0.0;
            p[j * n + 3] = 0.0;
        }
        let q = vec![0.0; n];
        let (mut lb, mut ub) = random_box(&mut rng, n, 1.0);
        lb[0] = 0.25;
        ub[0] = 0.25;
        lb[5] = -0.5;
        ub[5] = -0.5;
        let x0 = vec![100.0; n];
        check_against_clarabel(&p, &q, &lb, &ub, &x0);
        // q in range and optimum at 0 inside the box
        let q: Vec<f64> = vec![0.0; n];
        let lb2 = vec![-1.0; n];
        let ub2 = vec![1.0; n];
        let mut x = vec![0.3; n];
        let info = BoxQp::new(n).solve(&p, &q, &lb2, &ub2, &mut x);
        assert_eq!(info.status, Status::Converged);
        assert!(info.objective.abs() < 1e-12);
        // a 1-variable problem at each bound and inside
        for (qq, want) in [(-5.0, 1.0), (5.0, -1.0), (0.5, -0.25)] {
            let mut x = [0.0];
            let info = BoxQp::new(1).solve(&[2.0], &[qq], &[-1.0], &[1.0], &mut x);
            assert_eq!(info.status, Status::Converged);
            assert!((x[0] - want).abs() < 1e-15, "{x:?}");
        }
    }

    #[test]
    fn warm_start_converges_faster() {
        let mut rng = Rng(6);
        let (n, r) = (39, 23);
        let (mut p, a) = gram(&mut rng, n, r, 0.0);
        p.iter_mut().for_each(|v| *v *= 2.0);
        let k: Vec<f64> = (0..r).map(|_| rng.normal()).collect();
        let q_of = |kk: &[f64]| -> Vec<f64> {
            (0..n)
                .map(|j| 2.0 * (0..r).map(|i| a[i * n + j] * kk[i]).sum::<f64>())
                .collect()
        };
        let lb = vec![-1.0; n];
        let ub = vec![0.0; n];
        let mut qp = BoxQp::new(n);
        let mut x = vec![0.0; n];
        let cold = qp.solve(&p, &q_of(&k), &lb, &ub, &mut x);
        assert_eq!(cold.status, Status::Converged);
        // a slightly perturbed problem
        let k2: Vec<f64> = k.iter().map(|v| v + 1e-3 * rng.normal()).collect();
        let q2 = q_of(&k2);
        let warm = qp.solve(&p, &q2, &lb, &ub, &mut x);
        assert_eq!(warm.status, Status::Converged);
        let mut xc = vec![0.0; n];
        let cold2 = BoxQp::new(n).solve(&p, &q2, &lb, &ub, &mut xc);
        assert!(warm.iterations <= cold2.iterations, "{warm:?} {cold2:?}");
        assert!((warm.objective - cold2.objective).abs() <= 1e-8 * cold2.objective.abs());
    }

    #[test]
    fn rejects_bad_input_and_reports_unbounded() {
        let mut qp = BoxQp::new(2);
        let p = [1.0, 0.0, 0.0, 1.0];
        let mut x = [0.0, 0.0];
        let r = qp.solve(&p, &[f64::NAN, 0.0], &[-1.0; 2], &[1.0; 2], &mut x);
        assert_eq!(r.status, Status::NonFiniteInput);
        let r = qp.solve(&p, &[0.0, 0.0], &[1.0, -1.0], &[0.0, 1.0], &mut x);
        assert_eq!(r.status, Status::InvalidBounds);
        let r = qp.solve(&p[..3], &[0.0, 0.0], &[-1.0; 2], &[1.0; 2], &mut x);
        assert_eq!(r.status, Status::DimensionMismatch);
        let mut x = [f64::NAN, 0.0];
        let r = qp.solve(&p, &[0.0, 0.0], &[-1.0; 2], &[1.0; 2], &mut x);
        assert_eq!(r.status, Status::NonFiniteInput);
        // singular P with infinite bounds along the null direction: unbounded below
        let p = [1.0, 0.0, 0.0, 0.0];
        let mut x = [0.0, 0.0];
        let lb = [-1.0, f64::NEG_INFINITY];
        let ub = [1.0, f64::INFINITY];
        let r = qp.solve(&p, &[0.5, 1.0], &lb, &ub, &mut x);
        assert_eq!(r.status, Status::Unbounded, "{r:?}");
        assert!(!r.status.is_ok());
        let r = solve_clarabel(&p, &[0.5, 1.0], &lb, &ub, &mut x);
        assert!(!r.status.is_ok(), "{r:?}");
        // an indefinite P is not silently "solved" at a non-KKT point
        let p = [-1.0, 0.0, 0.0, 1.0];
        let mut x = [0.0, 0.5];
        let r = qp.solve(&p, &[0.0, 0.0], &[-1.0; 2], &[1.0; 2], &mut x);
        if r.status == Status::Converged {
            assert!(kkt_residual(&p, &[0.0, 0.0], &[-1.0; 2], &[1.0; 2], &x, 0.0) <= 1e-9);
        }
    }

    #[test]
    fn cholesky_solves() {
        let mut rng = Rng(7);
        let n = 6;
        let (p, _) = gram(&mut rng, n, n, 1.0);
        let mut l = p.clone();
        let mut inv = vec![0.0; n];
        assert_eq!(chol_factor(&mut l, n, &mut inv, 0.0), Some(0));
        let b: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let mut y = b.clone();
        chol_solve(&l, n, &inv, &mut y);
        let mut py = vec![0.0; n];
        matvec(&p, &y, &mut py);
        for i in 0..n {
            assert!((py[i] - b[i]).abs() < 1e-10);
        }
        let mut bad = vec![1.0, 2.0, 2.0, 1.0];
        assert_eq!(chol_factor(&mut bad.clone(), 2, &mut inv, 0.0), None);
        // an indefinite or singular pivot is replaced when a floor is given
        assert_eq!(chol_factor(&mut bad, 2, &mut inv, 1e-13), Some(1));
        let mut tiny = vec![1.0, 0.0, 0.0, 1e-14];
        assert_eq!(chol_factor(&mut tiny, 2, &mut inv, 1e-13), Some(1));
        assert_eq!(tiny[3], 1e-13f64.sqrt());
        let mut nan = vec![f64::NAN, 0.0, 0.0, 1.0];
        assert_eq!(chol_factor(&mut nan, 2, &mut inv, 1e-13), None);
    }

    impl BoxQp {
        /// Number of free variables at the solution of a cold solve (test helper).
        fn free_count_at(p: &[f64], q: &[f64], lb: &[f64], ub: &[f64]) -> usize {
            let n = q.len();
            let mut qp = BoxQp::new(n);
            let mut x = vec![0.0; n];
            qp.solve(p, q, lb, ub, &mut x);
            (0..n).filter(|&i| x[i] > lb[i] && x[i] < ub[i]).count()
        }
    }
}
