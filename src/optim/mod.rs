//! optim: two general-purpose optimisers for the plan stage, independent of the rest of the crate.
//!
//! [`sqp`] is a dense SQP solver (damped BFGS, clarabel QP subproblems, l1 merit, elastic mode, seeded
//! multistart) for small smooth constrained problems; [`nsga2`] is Deb et al.'s NSGA-II with
//! constraint-domination, plus 2-D hypervolume and knee/weighted choice on a front. Both use the convention
//! that an inequality constraint is feasible when `h(x) <= 0`. Neither knows anything about surgery, CT or
//! ports: the plan stage implements [`sqp::Nlp`] or [`nsga2::MultiObjectiveProblem`] for its own models.
//! Deliberately absent: sparse/large-scale solvers, exact Hessians, many-objective (> 3) machinery.

pub mod nsga2;
pub mod sqp;
