//! optim: two general-purpose optimisers for the plan stage, independent of the rest of the crate.
//!
//! [`sqp`] is a dense SQP solver (damped BFGS, QP subproblems by [`qp`]'s dense dual active-set method and by
//! clarabel for the elastic ones, l1 merit with backtracking and a second-order correction, elastic mode for
//! inconsistent linearisations, seeded rayon multistart) for small smooth constrained problems; [`nsga2`] is Deb et al.'s NSGA-II with constraint-domination, plus exact 2-D
//! hypervolume and knee/weighted choice on a front. Both use the convention that an inequality constraint is
//! feasible when `h(x) <= 0`, and both are deterministic for a given seed whatever the number of threads.
//! Neither knows anything about surgery, CT or ports: the plan stage implements [`sqp::Nlp`] or
//! [`nsga2::MultiObjectiveProblem`] for its own models. Deliberately absent: sparse or large-scale solvers,
//! exact Hessians, global-optimality guarantees, many-objective (> 3) machinery.
//!
//! ```
//! use portplan::optim::sqp::{solve, Nlp, NlpDims, SqpOptions, SqpStatus};
//!
//! /// min (x - 2)^2 + (y - 1)^2  s.t.  x + y <= 2  (h(x) <= 0 convention).
//! struct Demo;
//! impl Nlp for Demo {
//!     fn dims(&self) -> NlpDims {
//!         NlpDims { n: 2, n_eq: 0, n_in: 1 }
//!     }
//!     fn objective(&self, x: &[f64]) -> f64 {
//!         (x[0] - 2.0).powi(2) + (x[1] - 1.0).powi(2)
//!     }
//!     fn constraints(&self, x: &[f64], _eq: &mut [f64], ineq: &mut [f64]) {
//!         ineq[0] = x[0] + x[1] - 2.0;
//!     }
//! }
//! let r = solve(&Demo, &[0.0, 0.0], &SqpOptions::default()).unwrap();
//! assert_eq!(r.status, SqpStatus::Converged);
//! assert!((r.x[0] - 1.5).abs() < 1e-6 && (r.x[1] - 0.5).abs() < 1e-6);
//! assert!((r.multipliers.ineq[0] - 1.0).abs() < 1e-5);
//! ```

pub mod nsga2;
pub mod qp;
pub mod sqp;
