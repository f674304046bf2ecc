//! Dense SQP (sequential quadratic programming) for small smooth NLPs.
//!
//! Solves `min f(x)` subject to `g_i(x) = 0`, `h_j(x) <= 0` and `lo <= x <= hi` for problems of roughly
//! n <= 20 variables and m <= 100 constraints. Each iteration solves a strictly convex QP (damped-BFGS Hessian
//! approximation, linearised constraints, the bounds on the step) with the dense dual active-set solver
//! [`super::qp`]; when the linearised constraints are inconsistent the QP is re-solved in elastic mode
//! (l1-penalised slacks on every general constraint, which always has a solution) with clarabel, whose
//! interior-point method does not need the slacks' curvature. clarabel also takes a regular QP that the dense
//! solver gives up on (a numerically indefinite Hessian, its step limit). Steps are globalised with the l1
//! exact-penalty merit function `f + nu (sum |g_i| + sum max(0, h_j))`, a backtracking Armijo line search and
//! one second-order correction against the Maratos effect, optionally with an l-infinity trust region on the step
//! whose radius follows the line search ([`SqpOptions::trust_radius`]). Iterates stay inside the bounds (the
//! functions are only evaluated there, except for finite-difference probes which are made one-sided at a bound).
//! Gradients come from the problem ([`Nlp::gradient`], [`Nlp::jacobian`]) or from central differences with step
//! `fd_relative_step * max(1, |x_k|)` (default `cbrt(eps) ~ 6.1e-6`).
//!
//! Termination is by the KKT residual evaluated at the iterate with the multipliers of its QP; every number
//! is reported. It deliberately does NOT do: sparse linear algebra, exact Hessians, global optimisation
//! (use [`multistart`]), or certify infeasibility: [`SqpStatus::Infeasible`] means SQP stalled at a point of
//! nonzero violation in elastic mode, i.e. (locally) a minimiser of the constraint violation.

use super::qp;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, SupportedConeT, ZeroConeT,
};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Sizes of an [`Nlp`]: variables, equality constraints, inequality constraints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct NlpDims {
    pub n: usize,
    pub n_eq: usize,
    pub n_in: usize,
}

/// A smooth nonlinear program: `min f(x)` s.t. `eq(x) = 0`, `ineq(x) <= 0`, `lo <= x <= hi`.
///
/// Constraint convention: inequalities are **`h_j(x) <= 0`**. Jacobians are dense, row-major
/// (`jac[i * n + k] = d c_i / d x_k`).
pub trait Nlp {
    fn dims(&self) -> NlpDims;
    /// Variable bounds; entries may be infinite. Default: unbounded.
    fn bounds(&self, lo: &mut [f64], hi: &mut [f64]) {
        lo.fill(f64::NEG_INFINITY);
        hi.fill(f64::INFINITY);
    }
    fn objective(&self, x: &[f64]) -> f64;
    /// Fill the equality residuals `eq` (length `n_eq`) and inequality values `ineq` (length `n_in`, feasible
    /// when `<= 0`).
    fn constraints(&self, x: &[f64], eq: &mut [f64], ineq: &mut [f64]);
    /// Analytic gradient of `f` into `grad`; return `false` (the default) to let the solver use central
    /// finite differences.
    fn gradient(&self, _x: &[f64], _grad: &mut [f64]) -> bool {
        false
    }
    /// Analytic constraint Jacobians (row-major, `n_eq x n` and `n_in x n`); return `false` (the default) to
    /// use central finite differences.
    fn jacobian(&self, _x: &[f64], _jac_eq: &mut [f64], _jac_in: &mut [f64]) -> bool {
        false
    }
}

/// Tunables of [`solve`]. The defaults suit well-scaled problems with O(1) variables.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SqpOptions {
    pub max_iterations: usize,
    /// Stationarity tolerance, relative: `|grad L|_inf / max(1, |grad f|_inf)`.
    pub tol_stationarity: f64,
    /// Absolute tolerance on the largest constraint violation.
    pub tol_feasibility: f64,
    /// Complementarity tolerance, relative like stationarity: `max |mu_j h_j| / max(1, |grad f|_inf)`.
    pub tol_complementarity: f64,
    /// Relative finite-difference step: `h_k = fd_relative_step * max(1, |x_k|)`.
    pub fd_relative_step: f64,
    /// Armijo sufficient-decrease constant.
    pub armijo: f64,
    /// Smallest line-search step before giving up.
    pub min_step: f64,
    /// Initial weight of the elastic slacks when the linearised constraints are inconsistent; it grows to at
    /// least 10x the largest multiplier seen and, when SQP stalls in elastic mode, tenfold per stall.
    pub elastic_penalty: f64,
    /// Largest elastic weight; a stall at a violated point with this weight is reported as infeasible.
    pub max_elastic_penalty: f64,
    /// Initial radius of an l-infinity trust region on the QP step (the box `|d_k| <= radius` joins the
    /// subproblem's bounds), or `None` for the line search alone. `Some(f64::INFINITY)` starts without a box and
    /// sets one at the first cut-back. The line search still decides acceptance; the radius then follows it: a step
    /// taken whole that reaches half the radius doubles it, a step cut back to `alpha` sets it to `alpha |d|_inf`
    /// (never below [`MIN_TRUST_RADIUS`]). Where the linearisation holds only nearby, the next step then starts
    /// inside the region where the last one worked instead of backtracking to it from a full step again. A box that
    /// makes the linearised constraints inconsistent gives way: that step is solved without it.
    pub trust_radius: Option<f64>,
}

/// The smallest trust radius (see [`SqpOptions::trust_radius`]).
pub const MIN_TRUST_RADIUS: f64 = 1e-6;

impl Default for SqpOptions {
    fn default() -> Self {
        Self {
            max_iterations: 200,
            tol_stationarity: 1e-6,
            tol_feasibility: 1e-7,
            tol_complementarity: 1e-6,
            fd_relative_step: f64::EPSILON.cbrt(),
            armijo: 1e-4,
            min_step: 1e-10,
            elastic_penalty: 1e3,
            max_elastic_penalty: 1e7,
            trust_radius: None,
        }
    }
}

/// How [`solve`] stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SqpStatus {
    /// KKT conditions met to the tolerances.
    Converged,
    MaxIterations,
    /// No step along the search direction decreased the merit function enough.
    LineSearchFailed,
    /// Stalled in elastic mode at a point with violation above `tol_feasibility`: locally infeasible.
    Infeasible,
    /// Neither the regular QP (dense solver, then clarabel) nor the elastic QP (clarabel) could be solved.
    SubproblemFailed,
}

/// Lagrange multipliers, with `grad f + J_eq' eq + J_in' ineq - lower + upper = 0` at a KKT point,
/// `ineq >= 0`, `lower >= 0`, `upper >= 0`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Multipliers {
    pub eq: Vec<f64>,
    pub ineq: Vec<f64>,
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
}

/// Function-evaluation counts (finite differences included).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Evaluations {
    pub objective: usize,
    pub constraints: usize,
    pub gradient: usize,
    pub jacobian: usize,
    pub qp_solves: usize,
}

/// Outcome of [`solve`]. `x` is the last accepted iterate and all measures refer to it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SqpResult {
    pub x: Vec<f64>,
    pub f: f64,
    /// `max(max |g_i|, max h_j^+)` (bounds are always satisfied).
    pub max_violation: f64,
    /// Relative stationarity residual (see [`SqpOptions::tol_stationarity`]).
    pub stationarity: f64,
    /// Relative complementarity residual.
    pub complementarity: f64,
    /// `max(stationarity, max_violation, complementarity)`.
    pub kkt_residual: f64,
    pub iterations: usize,
    pub evaluations: Evaluations,
    pub status: SqpStatus,
    /// Multipliers of the last QP subproblem (the estimate at `x`); after an elastic QP they are bounded by
    /// the elastic weight and do not satisfy KKT for the original problem.
    pub multipliers: Multipliers,
    /// Final l1 merit penalty weight.
    pub penalty: f64,
}

/// Errors that stop [`solve`] before it iterates.
#[derive(Debug, Error, Clone, PartialEq, Serialize, Deserialize)]
pub enum SqpError {
    #[error("start point has {got} entries, problem has {expected} variables")]
    DimensionMismatch { expected: usize, got: usize },
    #[error("bound {index}: lower {lo} > upper {hi}")]
    InvalidBounds { index: usize, lo: f64, hi: f64 },
    /// `index` counts equalities first, then inequalities.
    #[error("objective or constraints not finite at the start point (f = {f}, first bad constraint index {index:?})")]
    NonFiniteAtStart { f: f64, index: Option<usize> },
    #[error("start box has {got} intervals, problem has {expected} variables")]
    StartBoxMismatch { expected: usize, got: usize },
    #[error("start box interval {index} [{lo}, {hi}] is empty or not finite")]
    InvalidStartBox { index: usize, lo: f64, hi: f64 },
}

/// Function values and derivatives at one point.
#[derive(Debug, Clone)]
struct Point {
    x: Vec<f64>,
    f: f64,
    ceq: Vec<f64>,
    cin: Vec<f64>,
    grad: Vec<f64>,
    jeq: Vec<f64>,
    jin: Vec<f64>,
}

impl Point {
    fn new(d: NlpDims) -> Self {
        Self {
            x: vec![0.0; d.n],
            f: 0.0,
            ceq: vec![0.0; d.n_eq],
            cin: vec![0.0; d.n_in],
            grad: vec![0.0; d.n],
            jeq: vec![0.0; d.n_eq * d.n],
            jin: vec![0.0; d.n_in * d.n],
        }
    }

    /// l1 violation `sum |g| + sum h^+`.
    fn l1_violation(&self) -> f64 {
        self.ceq.iter().map(|c| c.abs()).sum::<f64>() + self.cin.iter().map(|c| c.max(0.0)).sum::<f64>()
    }

    fn max_violation(&self) -> f64 {
        let e = self.ceq.iter().fold(0.0f64, |a, c| a.max(c.abs()));
        self.cin.iter().fold(e, |a, c| a.max(*c))
    }

    fn values_finite(&self) -> bool {
        self.f.is_finite() && self.ceq.iter().chain(&self.cin).all(|c| c.is_finite())
    }
}

/// A solved QP subproblem.
#[derive(Debug, Clone)]
struct QpStep {
    d: Vec<f64>,
    mult: Multipliers,
    elastic: bool,
}

/// The solver's working state: the problem, bounds, counters and scratch space.
struct Solver<'a, P: Nlp + ?Sized> {
    p: &'a P,
    dims: NlpDims,
    lo: Vec<f64>,
    hi: Vec<f64>,
    opts: &'a SqpOptions,
    ev: Evaluations,
    /// The trust radius (infinite: no box), and whether it follows the line search.
    radius: f64,
    trust: bool,
    scratch_x: Vec<f64>,
    scratch_eq: Vec<f64>,
    scratch_in: Vec<f64>,
    scratch_eq2: Vec<f64>,
    scratch_in2: Vec<f64>,
}

impl<'a, P: Nlp + ?Sized> Solver<'a, P> {
    fn eval_values(&mut self, pt: &mut Point) {
        pt.f = self.p.objective(&pt.x);
        self.p.constraints(&pt.x, &mut pt.ceq, &mut pt.cin);
        self.ev.objective += 1;
        self.ev.constraints += 1;
    }

    /// Finite-difference step and stencil for variable `k` at `x`: central unless a bound is within reach,
    /// then a second-order one-sided stencil pointing into the box.
    fn fd_stencil(&self, x: &[f64], k: usize) -> (f64, Stencil) {
        let h = self.opts.fd_relative_step * x[k].abs().max(1.0);
        if x[k] - h < self.lo[k] && x[k] + 2.0 * h <= self.hi[k] {
            (h, Stencil::Forward)
        } else if x[k] + h > self.hi[k] && x[k] - 2.0 * h >= self.lo[k] {
            (h, Stencil::Backward)
        } else {
            (h, Stencil::Central)
        }
    }

    fn eval_derivatives(&mut self, pt: &mut Point) {
        let n = self.dims.n;
        if self.p.gradient(&pt.x, &mut pt.grad) {
            self.ev.gradient += 1;
        } else {
            self.scratch_x.copy_from_slice(&pt.x);
            for k in 0..n {
                let (h, st) = self.fd_stencil(&pt.x, k);
                let (s1, s2) = st.offsets(h);
                self.scratch_x[k] = pt.x[k] + s1;
                let f1 = self.p.objective(&self.scratch_x);
                self.scratch_x[k] = pt.x[k] + s2;
                let f2 = self.p.objective(&self.scratch_x);
                self.scratch_x[k] = pt.x[k];
                self.ev.objective += 2;
                pt.grad[k] = st.combine(pt.f, f1, f2, h);
            }
        }
        if self.dims.n_eq + self.dims.n_in == 0 {
            return;
        }
        if self.p.jacobian(&pt.x, &mut pt.jeq, &mut pt.jin) {
            self.ev.jacobian += 1;
        } else {
            self.scratch_x.copy_from_slice(&pt.x);
            for k in 0..n {
                let (h, st) = self.fd_stencil(&pt.x, k);
                let (s1, s2) = st.offsets(h);
                self.scratch_x[k] = pt.x[k] + s1;
                self.p.constraints(&self.scratch_x, &mut self.scratch_eq, &mut self.scratch_in);
                self.scratch_x[k] = pt.x[k] + s2;
                self.p.constraints(&self.scratch_x, &mut self.scratch_eq2, &mut self.scratch_in2);
                self.scratch_x[k] = pt.x[k];
                self.ev.constraints += 2;
                for i in 0..self.dims.n_eq {
                    pt.jeq[i * n + k] = st.combine(pt.ceq[i], self.scratch_eq[i], self.scratch_eq2[i], h);
                }
                for j in 0..self.dims.n_in {
                    pt.jin[j * n + k] = st.combine(pt.cin[j], self.scratch_in[j], self.scratch_in2[j], h);
                }
            }
        }
    }

    /// Solve the QP at `pt` with constraint values `ceq`, `cin` (the point's own, or shifted ones for the
    /// second-order correction). `elastic_rho = None` is the regular QP.
    fn solve_qp(
        &mut self,
        b_mat: &DMatrix<f64>,
        pt: &Point,
        ceq: &[f64],
        cin: &[f64],
        elastic_rho: Option<f64>,
    ) -> Option<QpStep> {
        let NlpDims { n, n_eq, n_in } = self.dims;
        self.ev.qp_solves += 1;
        let boxed = self.radius.is_finite();
        let upper: Vec<usize> = (0..n).filter(|&k| boxed || self.hi[k].is_finite()).collect();
        let lower: Vec<usize> = (0..n).filter(|&k| boxed || self.lo[k].is_finite()).collect();
        let n_el = if elastic_rho.is_some() { 2 * n_eq + n_in } else { 0 };
        let nv = n + n_el;
        // Rows: eq (zero cone), then ineq, upper bounds, lower bounds, elastic nonnegativity (nonneg cone).
        let m = n_eq + n_in + upper.len() + lower.len() + n_el;
        if m == 0 {
            // Unconstrained: B d = -grad.
            let chol = b_mat.clone().cholesky()?;
            let d = chol.solve(&-DVector::from_column_slice(&pt.grad));
            return Some(QpStep {
                d: d.as_slice().to_vec(),
                mult: Multipliers { eq: vec![], ineq: vec![], lower: vec![0.0; n], upper: vec![0.0; n] },
                elastic: false,
            });
        }
        let mut a = vec![0.0; m * nv]; // row-major dense
        let mut bvec = vec![0.0; m];
        let mut row = 0;
        for i in 0..n_eq {
            a[row * nv..row * nv + n].copy_from_slice(&pt.jeq[i * n..(i + 1) * n]);
            if elastic_rho.is_some() {
                a[row * nv + n + i] = -1.0; // v_i
                a[row * nv + n + n_eq + i] = 1.0; // w_i
            }
            bvec[row] = -ceq[i];
            row += 1;
        }
        for j in 0..n_in {
            a[row * nv..row * nv + n].copy_from_slice(&pt.jin[j * n..(j + 1) * n]);
            if elastic_rho.is_some() {
                a[row * nv + n + 2 * n_eq + j] = -1.0; // t_j
            }
            bvec[row] = -cin[j];
            row += 1;
        }
        for &k in &upper {
            a[row * nv + k] = 1.0;
            bvec[row] = (self.hi[k] - pt.x[k]).max(0.0).min(self.radius);
            row += 1;
        }
        for &k in &lower {
            a[row * nv + k] = -1.0;
            bvec[row] = (pt.x[k] - self.lo[k]).max(0.0).min(self.radius);
            row += 1;
        }
        for e in 0..n_el {
            a[row * nv + n + e] = -1.0;
            row += 1;
        }
        debug_assert_eq!(row, m);

        // The regular QP (B positive definite) goes to the dense dual active-set solver; clarabel takes the
        // elastic QP (zero curvature in its slacks) and any regular QP the dense solver cannot handle.
        if elastic_rho.is_none() {
            match qp::solve(n, b_mat.as_slice(), &pt.grad, &a, &bvec, n_eq) {
                qp::QpOutcome::Solved { x, z } => {
                    return Some(QpStep {
                        d: x,
                        mult: self.multipliers_from(&z, &upper, &lower, &pt.x),
                        elastic: false,
                    });
                }
                qp::QpOutcome::Infeasible => return None,
                qp::QpOutcome::Failed => {}
            }
        }

        // P: upper triangle of B, column by column.
        let mut colptr = Vec::with_capacity(nv + 1);
        let mut rowval = Vec::with_capacity(n * (n + 1) / 2);
        let mut nzval = Vec::with_capacity(n * (n + 1) / 2);
        colptr.push(0);
        for c in 0..nv {
            if c < n {
                for r in 0..=c {
                    rowval.push(r);
                    nzval.push(b_mat[(r, c)]);
                }
            }
            colptr.push(rowval.len());
        }
        let p_csc = CscMatrix::new(nv, nv, colptr, rowval, nzval);
        let mut q = vec![0.0; nv];
        q[..n].copy_from_slice(&pt.grad);
        if let Some(rho) = elastic_rho {
            q[n..].fill(rho);
        }
        let a_csc = dense_to_csc(m, nv, &a);
        let mut cones: Vec<SupportedConeT<f64>> = Vec::with_capacity(2);
        if n_eq > 0 {
            cones.push(ZeroConeT(n_eq));
        }
        if m > n_eq {
            cones.push(NonnegativeConeT(m - n_eq));
        }
        let settings = DefaultSettings { verbose: false, max_iter: 200, ..DefaultSettings::default() };
        let mut solver = DefaultSolver::new(&p_csc, &q, &a_csc, &bvec, &cones, settings).ok()?;
        solver.solve();
        let sol = &solver.solution;
        if !matches!(sol.status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
            return None;
        }
        if !sol.x.iter().chain(&sol.z).all(|v| v.is_finite()) {
            return None;
        }
        Some(QpStep {
            d: sol.x[..n].to_vec(),
            mult: self.multipliers_from(&sol.z, &upper, &lower, &pt.x),
            elastic: elastic_rho.is_some(),
        })
    }

    /// The multipliers of the QP's rows (equalities, inequalities, upper bounds, lower bounds, in that order; a
    /// variable has bound rows where its bound is finite, or always under a trust region; any elastic rows after
    /// them are ignored).
    fn multipliers_from(&self, z: &[f64], upper: &[usize], lower: &[usize], x: &[f64]) -> Multipliers {
        let NlpDims { n, n_eq, n_in } = self.dims;
        let mut mult = Multipliers {
            eq: z[..n_eq].to_vec(),
            ineq: z[n_eq..n_eq + n_in].iter().map(|v| v.max(0.0)).collect(),
            lower: vec![0.0; n],
            upper: vec![0.0; n],
        };
        // A row that is the trust region's edge, not the variable's bound, gives no bound multiplier: the point is
        // not stationary because the box stops the step, and the KKT test must see that.
        let mut r = n_eq + n_in;
        for &k in upper {
            if self.hi[k] - x[k] <= self.radius {
                mult.upper[k] = z[r].max(0.0);
            }
            r += 1;
        }
        for &k in lower {
            if x[k] - self.lo[k] <= self.radius {
                mult.lower[k] = z[r].max(0.0);
            }
            r += 1;
        }
        mult
    }

    /// Relative stationarity and complementarity at `pt` with multipliers `mult`.
    fn kkt(&self, pt: &Point, mult: &Multipliers) -> (f64, f64) {
        let NlpDims { n, n_eq, n_in } = self.dims;
        let scale = pt.grad.iter().fold(1.0f64, |a, g| a.max(g.abs()));
        let mut stat = 0.0f64;
        for k in 0..n {
            let mut r = pt.grad[k] - mult.lower[k] + mult.upper[k];
            for i in 0..n_eq {
                r += pt.jeq[i * n + k] * mult.eq[i];
            }
            for j in 0..n_in {
                r += pt.jin[j * n + k] * mult.ineq[j];
            }
            stat = stat.max(r.abs());
        }
        let mut comp = 0.0f64;
        for j in 0..n_in {
            comp = comp.max((mult.ineq[j] * pt.cin[j]).abs());
        }
        for k in 0..n {
            if self.hi[k].is_finite() {
                comp = comp.max(mult.upper[k] * (self.hi[k] - pt.x[k]).abs());
            }
            if self.lo[k].is_finite() {
                comp = comp.max(mult.lower[k] * (pt.x[k] - self.lo[k]).abs());
            }
        }
        (stat / scale, comp / scale)
    }

    /// l1 violation of the linearised constraints after step `d`.
    fn linear_violation(&self, pt: &Point, d: &[f64]) -> f64 {
        let n = self.dims.n;
        let mut v = 0.0;
        for i in 0..self.dims.n_eq {
            v += (pt.ceq[i] + dot(&pt.jeq[i * n..(i + 1) * n], d)).abs();
        }
        for j in 0..self.dims.n_in {
            v += (pt.cin[j] + dot(&pt.jin[j * n..(j + 1) * n], d)).max(0.0);
        }
        v
    }

    fn project(&self, x: &mut [f64]) {
        for k in 0..x.len() {
            x[k] = x[k].clamp(self.lo[k], self.hi[k]);
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Stencil {
    Central,
    Forward,
    Backward,
}

impl Stencil {
    fn offsets(self, h: f64) -> (f64, f64) {
        match self {
            Stencil::Central => (h, -h),
            Stencil::Forward => (h, 2.0 * h),
            Stencil::Backward => (-h, -2.0 * h),
        }
    }
    /// Derivative from the value at x (`f0`) and at the two offsets.
    fn combine(self, f0: f64, f1: f64, f2: f64, h: f64) -> f64 {
        match self {
            Stencil::Central => (f1 - f2) / (2.0 * h),
            Stencil::Forward => (-3.0 * f0 + 4.0 * f1 - f2) / (2.0 * h),
            Stencil::Backward => (3.0 * f0 - 4.0 * f1 + f2) / (2.0 * h),
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// A row-major dense `m x n` matrix as clarabel's CSC, exact zeros left out.
pub(super) fn dense_to_csc(m: usize, n: usize, a: &[f64]) -> CscMatrix<f64> {
    let mut colptr = Vec::with_capacity(n + 1);
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    colptr.push(0);
    for c in 0..n {
        for r in 0..m {
            let v = a[r * n + c];
            if v != 0.0 {
                rowval.push(r);
                nzval.push(v);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(m, n, colptr, rowval, nzval)
}

/// Bounds of `problem` as `(lo, hi)` vectors.
pub fn problem_bounds<P: Nlp + ?Sized>(problem: &P) -> (Vec<f64>, Vec<f64>) {
    let n = problem.dims().n;
    let mut lo = vec![f64::NEG_INFINITY; n];
    let mut hi = vec![f64::INFINITY; n];
    problem.bounds(&mut lo, &mut hi);
    (lo, hi)
}

/// Minimise `problem` from `x0` (projected into the bounds first).
pub fn solve<P: Nlp + ?Sized>(problem: &P, x0: &[f64], opts: &SqpOptions) -> Result<SqpResult, SqpError> {
    let dims = problem.dims();
    let NlpDims { n, n_eq, n_in } = dims;
    if x0.len() != n {
        return Err(SqpError::DimensionMismatch { expected: n, got: x0.len() });
    }
    let (lo, hi) = problem_bounds(problem);
    for k in 0..n {
        if lo[k].is_nan() || hi[k].is_nan() || lo[k] > hi[k] {
            return Err(SqpError::InvalidBounds { index: k, lo: lo[k], hi: hi[k] });
        }
    }
    let mut s = Solver {
        p: problem,
        dims,
        lo,
        hi,
        opts,
        ev: Evaluations::default(),
        radius: opts.trust_radius.map_or(f64::INFINITY, |r| r.max(MIN_TRUST_RADIUS)),
        trust: opts.trust_radius.is_some(),
        scratch_x: vec![0.0; n],
        scratch_eq: vec![0.0; n_eq],
        scratch_in: vec![0.0; n_in],
        scratch_eq2: vec![0.0; n_eq],
        scratch_in2: vec![0.0; n_in],
    };
    let mut pt = Point::new(dims);
    pt.x.copy_from_slice(x0);
    s.project(&mut pt.x);
    s.eval_values(&mut pt);
    if !pt.values_finite() {
        let index = pt.ceq.iter().chain(&pt.cin).position(|c| !c.is_finite());
        return Err(SqpError::NonFiniteAtStart { f: pt.f, index });
    }
    s.eval_derivatives(&mut pt);

    let mut b_mat = DMatrix::<f64>::identity(n, n);
    let mut first_update = true;
    let mut nu = 0.0f64; // merit penalty
    let mut rho = opts.elastic_penalty;
    let mut max_regular_mult = 0.0f64;
    let mut elastic_window = 0usize;
    let mut elastic_window_viol = 0.0f64;
    let mut trial = Point::new(dims);
    let mut soc_trial = Point::new(dims);
    let mut last_mult =
        Multipliers { eq: vec![0.0; n_eq], ineq: vec![0.0; n_in], lower: vec![0.0; n], upper: vec![0.0; n] };
    let mut last_elastic = false;
    let mut status = SqpStatus::MaxIterations;
    let mut iterations = 0;

    let finish = |s: &Solver<P>, pt: &Point, mult: Multipliers, status, iterations, nu| {
        let (stationarity, complementarity) = s.kkt(pt, &mult);
        let max_violation = pt.max_violation();
        SqpResult {
            x: pt.x.clone(),
            f: pt.f,
            max_violation,
            stationarity,
            complementarity,
            kkt_residual: stationarity.max(max_violation).max(complementarity),
            iterations,
            evaluations: s.ev,
            status,
            multipliers: mult,
            penalty: nu,
        }
    };

    for k in 0..opts.max_iterations {
        iterations = k;
        // 1. QP subproblem (regular, else elastic, else with a reset Hessian).
        // A trust box can make consistent linearised constraints inconsistent: the box then gives way (this step
        // is solved without it) before the elastic mode is tried.
        let boxed = s.solve_qp(&b_mat, &pt, &pt.ceq, &pt.cin, None);
        let boxed = boxed.or_else(|| {
            if !s.radius.is_finite() {
                return None;
            }
            let radius = std::mem::replace(&mut s.radius, f64::INFINITY);
            let step = s.solve_qp(&b_mat, &pt, &pt.ceq, &pt.cin, None);
            s.radius = radius;
            step
        });
        let step = match boxed {
            Some(st) => Some(st),
            None => {
                rho = rho.max(10.0 * max_regular_mult).min(opts.max_elastic_penalty.max(opts.elastic_penalty));
                let (ce, ci) = (pt.ceq.clone(), pt.cin.clone());
                s.solve_qp(&b_mat, &pt, &ce, &ci, Some(rho)).or_else(|| {
                    b_mat = DMatrix::identity(n, n);
                    first_update = true;
                    s.solve_qp(&b_mat, &pt, &ce, &ci, Some(rho))
                })
            }
        };
        let Some(step) = step else {
            status = SqpStatus::SubproblemFailed;
            break;
        };
        last_mult = step.mult.clone();
        last_elastic = step.elastic;
        let d = &step.d;
        let maxm = step.mult.eq.iter().chain(&step.mult.ineq).fold(0.0f64, |a, v| a.max(v.abs()));
        if !step.elastic {
            max_regular_mult = max_regular_mult.max(maxm);
        }

        // 2. Convergence test at the current iterate with this QP's multipliers.
        let (stat, comp) = s.kkt(&pt, &step.mult);
        let viol_max = pt.max_violation();
        if stat <= opts.tol_stationarity && comp <= opts.tol_complementarity && viol_max <= opts.tol_feasibility {
            status = SqpStatus::Converged;
            break;
        }
        let dnorm = d.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        let xnorm = pt.x.iter().fold(1.0f64, |a, v| a.max(v.abs()));
        // Stall detection in elastic mode: a vanishing step, or five elastic iterations that together reduced
        // the l1 violation by less than a millionth.
        let mut stalled = dnorm <= 1e-9 * xnorm;
        if step.elastic {
            if elastic_window == 0 {
                elastic_window_viol = pt.l1_violation();
            }
            elastic_window += 1;
            if elastic_window >= 5 {
                stalled |= pt.l1_violation() > (1.0 - 1e-6) * elastic_window_viol;
                elastic_window = 0;
            }
        } else {
            elastic_window = 0;
        }
        if step.elastic && viol_max > opts.tol_feasibility && stalled {
            // Stalled at a violated point: a larger weight may still find feasibility, else give up.
            if rho < opts.max_elastic_penalty {
                rho = (10.0 * rho).min(opts.max_elastic_penalty);
                continue;
            }
            status = SqpStatus::Infeasible;
            break;
        }

        // 3. Merit penalty: at least the multipliers, and large enough for a descent direction.
        let viol1 = pt.l1_violation();
        let lin_viol = s.linear_violation(&pt, d);
        let gd = dot(&pt.grad, d);
        let dbd = {
            let dv = DVector::from_column_slice(d);
            dv.dot(&(&b_mat * &dv))
        };
        if nu < 1.1 * maxm {
            nu = (1.5 * maxm).max(nu);
        }
        let reduction = viol1 - lin_viol;
        if step.elastic {
            // The elastic QP model gives grad f'd + d'Bd/2 <= rho * reduction: nu >= rho is a descent weight.
            nu = nu.max(rho);
        } else if reduction > 1e-14 * (1.0 + viol1) {
            let need = (gd + 0.5 * dbd) / (0.9 * reduction);
            if need > nu {
                nu = need * 1.01;
            }
        }
        let dderiv = gd - nu * reduction;
        let merit0 = pt.f + nu * viol1;

        // 4. Line search with one second-order correction at the full step.
        let mut alpha = 1.0;
        let mut accepted = false;
        let mut tried_soc = false;
        while alpha >= opts.min_step {
            for kk in 0..n {
                trial.x[kk] = pt.x[kk] + alpha * d[kk];
            }
            s.project(&mut trial.x);
            s.eval_values(&mut trial);
            let ok = trial.values_finite();
            let armijo_rhs = merit0 + opts.armijo * alpha * dderiv.min(0.0);
            if ok && trial.f + nu * trial.l1_violation() <= armijo_rhs {
                accepted = true;
                break;
            }
            if ok && alpha == 1.0 && !tried_soc && !step.elastic && n_eq + n_in > 0 {
                tried_soc = true;
                // Shifted constraint values c(x + d) - J d keep the linearisation consistent at x + d.
                let mut ce = trial.ceq.clone();
                let mut ci = trial.cin.clone();
                for i in 0..n_eq {
                    ce[i] -= dot(&pt.jeq[i * n..(i + 1) * n], d);
                }
                for j in 0..n_in {
                    ci[j] -= dot(&pt.jin[j * n..(j + 1) * n], d);
                }
                if let Some(soc) = s.solve_qp(&b_mat, &pt, &ce, &ci, None) {
                    for kk in 0..n {
                        soc_trial.x[kk] = pt.x[kk] + soc.d[kk];
                    }
                    s.project(&mut soc_trial.x);
                    s.eval_values(&mut soc_trial);
                    if soc_trial.values_finite()
                        && soc_trial.f + nu * soc_trial.l1_violation() <= merit0 + opts.armijo * dderiv.min(0.0)
                    {
                        std::mem::swap(&mut trial, &mut soc_trial);
                        accepted = true;
                        break;
                    }
                }
            }
            alpha *= 0.5;
        }
        if !accepted {
            if step.elastic && viol_max > opts.tol_feasibility {
                if rho < opts.max_elastic_penalty {
                    rho = (10.0 * rho).min(opts.max_elastic_penalty);
                    continue;
                }
                status = SqpStatus::Infeasible;
            } else {
                status = SqpStatus::LineSearchFailed;
            }
            break;
        }

        // The trust radius follows the line search (see `SqpOptions::trust_radius`).
        if s.trust {
            if alpha < 1.0 {
                s.radius = (alpha * dnorm).max(MIN_TRUST_RADIUS);
            } else if dnorm >= 0.5 * s.radius {
                s.radius *= 2.0;
            }
        }

        // 5. New derivatives and damped BFGS update with the new multipliers.
        s.eval_derivatives(&mut trial);
        let sv: Vec<f64> = trial.x.iter().zip(&pt.x).map(|(a, b)| a - b).collect();
        let mut yv = vec![0.0; n];
        for kk in 0..n {
            let mut y = trial.grad[kk] - pt.grad[kk];
            for i in 0..n_eq {
                y += (trial.jeq[i * n + kk] - pt.jeq[i * n + kk]) * step.mult.eq[i];
            }
            for j in 0..n_in {
                y += (trial.jin[j * n + kk] - pt.jin[j * n + kk]) * step.mult.ineq[j];
            }
            yv[kk] = y;
        }
        bfgs_update(&mut b_mat, &sv, &yv, &mut first_update);
        std::mem::swap(&mut pt, &mut trial);
        iterations = k + 1;
    }
    if status == SqpStatus::MaxIterations && last_elastic && pt.max_violation() > opts.tol_feasibility {
        status = SqpStatus::Infeasible;
    }
    Ok(finish(&s, &pt, last_mult, status, iterations, nu))
}

/// Powell-damped BFGS update of `b` with step `s` and gradient change `y`; keeps `b` positive definite.
/// The first update rescales the identity by `y'y / s'y` (Shanno-Phua) when `s'y > 0`.
fn bfgs_update(b: &mut DMatrix<f64>, s: &[f64], y: &[f64], first: &mut bool) {
    let n = s.len();
    let sv = DVector::from_column_slice(s);
    let mut yv = DVector::from_column_slice(y);
    let ss = sv.dot(&sv);
    if ss < 1e-300 || !yv.iter().all(|v| v.is_finite()) {
        return;
    }
    if *first {
        let sy = sv.dot(&yv);
        if sy > 1e-12 * ss.sqrt() * yv.norm() {
            let scale = yv.dot(&yv) / sy;
            *b = DMatrix::identity(n, n) * scale.clamp(1e-6, 1e6);
            *first = false;
        }
    }
    let bs = &*b * &sv;
    let sbs = sv.dot(&bs);
    if sbs <= 0.0 {
        *b = DMatrix::identity(n, n);
        return;
    }
    let sy = sv.dot(&yv);
    if sy < 0.2 * sbs {
        let theta = 0.8 * sbs / (sbs - sy);
        yv = &yv * theta + &bs * (1.0 - theta);
    }
    let sr = sv.dot(&yv);
    if sr <= 1e-16 * sbs {
        return;
    }
    *b += &yv * yv.transpose() / sr - &bs * bs.transpose() / sbs;
    // Symmetrise against round-off.
    let bt = b.transpose();
    *b = (&*b + bt) * 0.5;
}

/// One run of [`multistart`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MultistartRun {
    /// Index of the start; with `seed` it reproduces `x0` via [`start_point`].
    pub index: usize,
    pub seed: u64,
    pub x0: Vec<f64>,
    pub result: Result<SqpResult, SqpError>,
}

/// Start `index` of a multistart with `seed`: uniform in `start_box`, from a ChaCha8 stream
/// `(seed, stream = index)`, so each start is reproducible on its own.
pub fn start_point(start_box: &[(f64, f64)], seed: u64, index: usize) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index as u64);
    start_box.iter().map(|&(a, b)| if a == b { a } else { rng.random_range(a..b) }).collect()
}

/// Run [`solve`] from `n_starts` seeded uniform starts in `start_box` (finite, one interval per variable),
/// in parallel with rayon. Results are in start order and do not depend on the number of threads.
pub fn multistart<P: Nlp + Sync + ?Sized>(
    problem: &P,
    start_box: &[(f64, f64)],
    n_starts: usize,
    seed: u64,
    opts: &SqpOptions,
) -> Result<Vec<MultistartRun>, SqpError> {
    let n = problem.dims().n;
    if start_box.len() != n {
        return Err(SqpError::StartBoxMismatch { expected: n, got: start_box.len() });
    }
    for (index, &(lo, hi)) in start_box.iter().enumerate() {
        if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
            return Err(SqpError::InvalidStartBox { index, lo, hi });
        }
    }
    Ok((0..n_starts)
        .into_par_iter()
        .map(|index| {
            let x0 = start_point(start_box, seed, index);
            let result = solve(problem, &x0, opts);
            MultistartRun { index, seed, x0, result }
        })
        .collect())
}

/// Run [`solve`] from each of `starts` in parallel (rayon); results in the order of `starts`.
pub fn solve_many<P: Nlp + Sync + ?Sized>(
    problem: &P,
    starts: &[Vec<f64>],
    opts: &SqpOptions,
) -> Vec<Result<SqpResult, SqpError>> {
    starts.par_iter().map(|x0| solve(problem, x0, opts)).collect()
}

/// The best run: the converged one with the lowest objective, else the one with the lowest violation.
pub fn best_run(runs: &[MultistartRun]) -> Option<&MultistartRun> {
    let ok = runs.iter().filter_map(|r| r.result.as_ref().ok().map(|res| (r, res)));
    let converged = ok.clone().filter(|(_, res)| res.status == SqpStatus::Converged);
    converged
        .min_by(|a, b| a.1.f.total_cmp(&b.1.f))
        .or_else(|| ok.min_by(|a, b| a.1.max_violation.total_cmp(&b.1.max_violation)))
        .map(|(r, _)| r)
}

#[cfg(test)]
#[path = "sqp_tests.rs"]
mod tests;
