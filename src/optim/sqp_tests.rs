//! Tests of the SQP solver on Hock–Schittkowski problems with published optima.

use super::*;

type GradFn = fn(&[f64], &mut [f64]);
type JacFn = fn(&[f64], &mut [f64], &mut [f64]);

/// A test problem from closures. Inequalities are `h(x) <= 0`.
struct Prob {
    dims: NlpDims,
    lo: Vec<f64>,
    hi: Vec<f64>,
    f: fn(&[f64]) -> f64,
    c: fn(&[f64], &mut [f64], &mut [f64]),
    grad: Option<GradFn>,
    jac: Option<JacFn>,
}

impl Nlp for Prob {
    fn dims(&self) -> NlpDims {
        self.dims
    }
    fn bounds(&self, lo: &mut [f64], hi: &mut [f64]) {
        lo.copy_from_slice(&self.lo);
        hi.copy_from_slice(&self.hi);
    }
    fn objective(&self, x: &[f64]) -> f64 {
        (self.f)(x)
    }
    fn constraints(&self, x: &[f64], eq: &mut [f64], ineq: &mut [f64]) {
        (self.c)(x, eq, ineq)
    }
    fn gradient(&self, x: &[f64], g: &mut [f64]) -> bool {
        match self.grad {
            Some(gr) => {
                gr(x, g);
                true
            }
            None => false,
        }
    }
    fn jacobian(&self, x: &[f64], je: &mut [f64], ji: &mut [f64]) -> bool {
        match self.jac {
            Some(j) => {
                j(x, je, ji);
                true
            }
            None => false,
        }
    }
}

const INF: f64 = f64::INFINITY;

fn hs071() -> Prob {
    Prob {
        dims: NlpDims { n: 4, n_eq: 1, n_in: 1 },
        lo: vec![1.0; 4],
        hi: vec![5.0; 4],
        f: |x| x[0] * x[3] * (x[0] + x[1] + x[2]) + x[2],
        c: |x, eq, ineq| {
            eq[0] = x.iter().map(|v| v * v).sum::<f64>() - 40.0;
            ineq[0] = 25.0 - x[0] * x[1] * x[2] * x[3];
        },
        grad: None,
        jac: None,
    }
}

fn hs035() -> Prob {
    Prob {
        dims: NlpDims { n: 3, n_eq: 0, n_in: 1 },
        lo: vec![0.0; 3],
        hi: vec![INF; 3],
        f: |x| {
            9.0 - 8.0 * x[0] - 6.0 * x[1] - 4.0 * x[2]
                + 2.0 * x[0] * x[0]
                + 2.0 * x[1] * x[1]
                + x[2] * x[2]
                + 2.0 * x[0] * x[1]
                + 2.0 * x[0] * x[2]
        },
        c: |x, _, ineq| ineq[0] = x[0] + x[1] + 2.0 * x[2] - 3.0,
        grad: None,
        jac: None,
    }
}

/// HS021: the general constraint is inactive at the optimum, the bound x1 >= 2 is active.
fn hs021() -> Prob {
    Prob {
        dims: NlpDims { n: 2, n_eq: 0, n_in: 1 },
        lo: vec![2.0, -50.0],
        hi: vec![50.0, 50.0],
        f: |x| 0.01 * x[0] * x[0] + x[1] * x[1] - 100.0,
        c: |x, _, ineq| ineq[0] = -(10.0 * x[0] - x[1] - 10.0),
        grad: None,
        jac: None,
    }
}

fn hs006() -> Prob {
    Prob {
        dims: NlpDims { n: 2, n_eq: 1, n_in: 0 },
        lo: vec![-INF; 2],
        hi: vec![INF; 2],
        f: |x| (1.0 - x[0]).powi(2),
        c: |x, eq, _| eq[0] = 10.0 * (x[1] - x[0] * x[0]),
        grad: None,
        jac: None,
    }
}

fn hs007() -> Prob {
    Prob {
        dims: NlpDims { n: 2, n_eq: 1, n_in: 0 },
        lo: vec![-INF; 2],
        hi: vec![INF; 2],
        f: |x| (1.0 + x[0] * x[0]).ln() - x[1],
        c: |x, eq, _| eq[0] = (1.0 + x[0] * x[0]).powi(2) + x[1] * x[1] - 4.0,
        grad: None,
        jac: None,
    }
}

fn rosenbrock(lo: Vec<f64>, hi: Vec<f64>) -> Prob {
    Prob {
        dims: NlpDims { n: 2, n_eq: 0, n_in: 0 },
        lo,
        hi,
        f: |x| 100.0 * (x[1] - x[0] * x[0]).powi(2) + (1.0 - x[0]).powi(2),
        c: |_, _, _| {},
        grad: None,
        jac: None,
    }
}

fn run<P: Nlp>(p: &P, x0: &[f64]) -> SqpResult {
    let r = solve(p, x0, &SqpOptions::default()).expect("valid problem");
    eprintln!(
        "status {:?} f {:.10} x {:?} viol {:.2e} kkt {:.2e} it {} ev {:?}",
        r.status, r.f, r.x, r.max_violation, r.kkt_residual, r.iterations, r.evaluations
    );
    r
}

fn assert_close(a: &[f64], b: &[f64], tol: f64) {
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= tol, "{a:?} vs {b:?} (tol {tol})");
    }
}

fn assert_converged(r: &SqpResult) {
    assert_eq!(r.status, SqpStatus::Converged, "{r:?}");
    assert!(r.kkt_residual <= 1e-6, "kkt {}", r.kkt_residual);
    assert!(r.max_violation <= 1e-7, "violation {}", r.max_violation);
}

#[test]
fn optim_sqp_hs071() {
    let r = run(&hs071(), &[1.0, 5.0, 5.0, 1.0]);
    assert_converged(&r);
    assert!((r.f - 17.014_017_3).abs() < 1e-6, "f = {}", r.f);
    assert_close(&r.x, &[1.0, 4.742_999_4, 3.821_150_3, 1.379_408_2], 1e-5);
}

#[test]
fn optim_sqp_hs071_analytic_gradient_matches_fd_with_fewer_objective_calls() {
    let fd = run(&hs071(), &[1.0, 5.0, 5.0, 1.0]);
    let mut p = hs071();
    p.grad = Some(|x, g| {
        g[0] = x[3] * (2.0 * x[0] + x[1] + x[2]);
        g[1] = x[0] * x[3];
        g[2] = x[0] * x[3] + 1.0;
        g[3] = x[0] * (x[0] + x[1] + x[2]);
    });
    p.jac = Some(|x, je, ji| {
        for k in 0..4 {
            je[k] = 2.0 * x[k];
            ji[k] = -x.iter().enumerate().filter(|&(i, _)| i != k).map(|(_, v)| v).product::<f64>();
        }
    });
    let an = run(&p, &[1.0, 5.0, 5.0, 1.0]);
    assert_converged(&an);
    assert!(an.evaluations.gradient > 0 && an.evaluations.jacobian > 0);
    assert_eq!((fd.evaluations.gradient, fd.evaluations.jacobian), (0, 0));
    assert!(an.evaluations.objective < fd.evaluations.objective);
    assert!(an.evaluations.constraints < fd.evaluations.constraints);
    assert_close(&an.x, &fd.x, 1e-6);
}

/// The returned multipliers satisfy KKT, checked with gradients computed here, not by the solver; and they
/// match HS071's published multipliers (Ipopt: constraint multipliers -0.552294, 0.161469; z_L1 = 1.087871).
#[test]
fn optim_sqp_hs071_multipliers_satisfy_kkt() {
    let p = hs071();
    let r = run(&p, &[1.0, 5.0, 5.0, 1.0]);
    assert_converged(&r);
    let x = &r.x;
    let h = 1e-6;
    let grad = |fun: &dyn Fn(&[f64]) -> f64| -> Vec<f64> {
        (0..4)
            .map(|k| {
                let (mut a, mut b) = (x.clone(), x.clone());
                a[k] += h;
                b[k] -= h;
                (fun(&a) - fun(&b)) / (2.0 * h)
            })
            .collect()
    };
    let gf = grad(&|y| (p.f)(y));
    let ge = grad(&|y| y.iter().map(|v| v * v).sum::<f64>() - 40.0);
    let gi = grad(&|y| 25.0 - y[0] * y[1] * y[2] * y[3]);
    let m = &r.multipliers;
    for k in 0..4 {
        let res = gf[k] + m.eq[0] * ge[k] + m.ineq[0] * gi[k] - m.lower[k] + m.upper[k];
        assert!(res.abs() < 1e-5, "stationarity component {k}: {res}");
    }
    assert!(m.ineq[0] >= 0.0 && m.lower.iter().chain(&m.upper).all(|v| *v >= 0.0));
    let hval = 25.0 - x[0] * x[1] * x[2] * x[3];
    assert!((m.ineq[0] * hval).abs() < 1e-6);
    for k in 0..4 {
        assert!((m.lower[k] * (x[k] - 1.0)).abs() < 1e-6 && (m.upper[k] * (5.0 - x[k])).abs() < 1e-6);
    }
    assert!((m.ineq[0] - 0.552_294).abs() < 1e-4, "mu = {}", m.ineq[0]);
    assert!((m.eq[0] - 0.161_469).abs() < 1e-4, "lambda = {}", m.eq[0]);
    assert!((m.lower[0] - 1.087_871).abs() < 1e-4, "z_L1 = {}", m.lower[0]);
}

#[test]
fn optim_sqp_hs035() {
    let r = run(&hs035(), &[0.5, 0.5, 0.5]);
    assert_converged(&r);
    assert!((r.f - 1.0 / 9.0).abs() < 1e-7, "f = {}", r.f);
    assert_close(&r.x, &[4.0 / 3.0, 7.0 / 9.0, 4.0 / 9.0], 1e-5);
    // Active constraint: multiplier 2/9 (from grad f = -mu grad h at the optimum).
    assert!((r.multipliers.ineq[0] - 2.0 / 9.0).abs() < 1e-5, "mu = {}", r.multipliers.ineq[0]);
}

#[test]
fn optim_sqp_hs021_inactive_constraint_and_active_bound() {
    // The published start (-1, -1) is outside the bound x1 >= 2 and gets projected.
    let r = run(&hs021(), &[-1.0, -1.0]);
    assert_converged(&r);
    assert!((r.f + 99.96).abs() < 1e-7, "f = {}", r.f);
    assert_close(&r.x, &[2.0, 0.0], 1e-6);
    assert!(r.multipliers.ineq[0].abs() < 1e-8, "inactive constraint multiplier {}", r.multipliers.ineq[0]);
    // grad f = (0.04, 0) is held by the lower bound on x1.
    assert!((r.multipliers.lower[0] - 0.04).abs() < 1e-6, "z_L1 = {}", r.multipliers.lower[0]);
}

#[test]
fn optim_sqp_hs006_equality() {
    let r = run(&hs006(), &[-1.2, 1.0]);
    assert_converged(&r);
    assert!(r.f.abs() < 1e-8, "f = {}", r.f);
    assert_close(&r.x, &[1.0, 1.0], 1e-4);
}

#[test]
fn optim_sqp_hs007_equality() {
    let r = run(&hs007(), &[2.0, 2.0]);
    assert_converged(&r);
    assert!((r.f + 3f64.sqrt()).abs() < 1e-7, "f = {}", r.f);
    assert_close(&r.x, &[0.0, 3f64.sqrt()], 1e-4);
}

#[test]
fn optim_sqp_rosenbrock_unconstrained() {
    let r = run(&rosenbrock(vec![-INF; 2], vec![INF; 2]), &[-1.2, 1.0]);
    assert_converged(&r);
    assert!(r.f < 1e-10, "f = {}", r.f);
    assert_close(&r.x, &[1.0, 1.0], 1e-4);
}

#[test]
fn optim_sqp_rosenbrock_with_active_upper_bound() {
    // With x <= 0.5 the minimum is (0.5, 0.25), f = 0.25, held by the bound with multiplier 1.
    let r = run(&rosenbrock(vec![-1.5, -1.5], vec![0.5, 2.0]), &[-1.2, 1.0]);
    assert_converged(&r);
    assert!((r.f - 0.25).abs() < 1e-8, "f = {}", r.f);
    assert_close(&r.x, &[0.5, 0.25], 1e-5);
    assert!((r.multipliers.upper[0] - 1.0).abs() < 1e-4, "z_U1 = {}", r.multipliers.upper[0]);
}

#[test]
fn optim_sqp_infeasible_problem_is_reported_infeasible() {
    // Unit disc and x + y >= 3 do not intersect.
    let p = Prob {
        dims: NlpDims { n: 2, n_eq: 0, n_in: 2 },
        lo: vec![-5.0; 2],
        hi: vec![5.0; 2],
        f: |x| (x[0] - x[1]).powi(2) + x[0],
        c: |x, _, ineq| {
            ineq[0] = x[0] * x[0] + x[1] * x[1] - 1.0;
            ineq[1] = 3.0 - x[0] - x[1];
        },
        grad: None,
        jac: None,
    };
    for x0 in [[0.0, 0.0], [2.0, -1.0], [-3.0, 4.0]] {
        let r = run(&p, &x0);
        assert_eq!(r.status, SqpStatus::Infeasible, "{r:?}");
        // Stalls at the minimiser of the l1 violation, (1, 1)/sqrt(2) with violation 3 - sqrt(2).
        assert!((r.max_violation - (3.0 - 2f64.sqrt())).abs() < 1e-4, "violation {}", r.max_violation);
        assert_close(&r.x, &[std::f64::consts::FRAC_1_SQRT_2; 2], 1e-3);
    }
}

#[test]
fn optim_sqp_elastic_mode_recovers_from_inconsistent_linearisation() {
    // At x = 0 the linearisation of x^2 - 1 = 0 reads 0 = 1: only the elastic QP has a solution.
    let p = Prob {
        dims: NlpDims { n: 2, n_eq: 1, n_in: 0 },
        lo: vec![-5.0; 2],
        hi: vec![5.0; 2],
        f: |x| (x[0] - 2.0).powi(2) + x[1] * x[1],
        c: |x, eq, _| eq[0] = x[0] * x[0] - 1.0,
        grad: None,
        jac: None,
    };
    let r = run(&p, &[0.0, 0.5]);
    assert_converged(&r);
    assert_close(&r.x, &[1.0, 0.0], 1e-6);
    assert!((r.f - 1.0).abs() < 1e-8);
}

#[test]
fn optim_sqp_one_sided_differences_at_a_bound() {
    // x^2.5 is NaN for x < 0: central differences at the bound x = 0 would poison the gradient.
    let p = Prob {
        dims: NlpDims { n: 2, n_eq: 0, n_in: 0 },
        lo: vec![0.0, -2.0],
        hi: vec![3.0, 2.0],
        f: |x| x[0].powf(2.5) + (x[1] - 1.0).powi(2) + x[0],
        c: |_, _, _| {},
        grad: None,
        jac: None,
    };
    let r = run(&p, &[2.0, 0.0]);
    assert_converged(&r);
    assert_close(&r.x, &[0.0, 1.0], 1e-6);
    assert!((r.multipliers.lower[0] - 1.0).abs() < 1e-4);
}

#[test]
fn optim_sqp_bad_input_is_a_typed_error() {
    assert_eq!(
        solve(&hs071(), &[1.0, 2.0], &SqpOptions::default()).unwrap_err(),
        SqpError::DimensionMismatch { expected: 4, got: 2 }
    );
    let mut p = hs035();
    p.lo[1] = 3.0;
    p.hi[1] = 1.0;
    assert!(matches!(solve(&p, &[0.5; 3], &SqpOptions::default()), Err(SqpError::InvalidBounds { index: 1, .. })));
    assert!(matches!(
        multistart(&hs071(), &[(1.0, 5.0); 3], 2, 0, &SqpOptions::default()),
        Err(SqpError::StartBoxMismatch { expected: 4, got: 3 })
    ));
}

#[test]
fn optim_sqp_multistart_is_deterministic_and_independent_of_threads() {
    let p = hs071();
    let bx = [(1.0, 5.0); 4];
    let opts = SqpOptions::default();
    let in_pool = |threads: usize, seed: u64| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| multistart(&p, &bx, 8, seed, &opts).unwrap())
    };
    let one = in_pool(1, 7);
    let two = in_pool(2, 7);
    assert_eq!(one.len(), 8);
    for (a, b) in one.iter().zip(&two) {
        assert_eq!((a.index, a.seed), (b.index, b.seed));
        assert_eq!(a.x0, b.x0);
        assert_eq!(a.x0, start_point(&bx, 7, a.index));
        let (ra, rb) = (a.result.as_ref().unwrap(), b.result.as_ref().unwrap());
        assert_eq!(ra.x, rb.x);
        assert_eq!(ra.f.to_bits(), rb.f.to_bits());
        assert_eq!(ra.iterations, rb.iterations);
    }
    // Different starts across indices and seeds.
    assert_ne!(one[0].x0, one[1].x0);
    assert_ne!(in_pool(2, 8)[0].x0, one[0].x0);
    let best = best_run(&one).unwrap().result.as_ref().unwrap();
    assert_eq!(best.status, SqpStatus::Converged);
    assert!((best.f - 17.014_017_3).abs() < 1e-6);
    let n_conv = one.iter().filter(|r| r.result.as_ref().unwrap().status == SqpStatus::Converged).count();
    eprintln!("multistart HS071: {n_conv}/8 converged");
}

/// Weighted projection of a point onto a random polytope with n = 20 variables and m = 100 inequalities
/// (the BFGS matrix has to learn the weights), against the same convex QP solved directly by clarabel.
#[test]
fn optim_sqp_polytope_projection_n20_m100_matches_direct_qp() {
    use clarabel::algebra::CscMatrix;
    use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT};
    use rand::{Rng, SeedableRng};
    const N: usize = 20;
    const M: usize = 100;
    struct Poly {
        a: Vec<f64>,
        b: Vec<f64>,
        c: Vec<f64>,
        w: Vec<f64>,
    }
    impl Nlp for Poly {
        fn dims(&self) -> NlpDims {
            NlpDims { n: N, n_eq: 0, n_in: M }
        }
        fn objective(&self, x: &[f64]) -> f64 {
            0.5 * (0..N).map(|k| self.w[k] * (x[k] - self.c[k]).powi(2)).sum::<f64>()
        }
        fn constraints(&self, x: &[f64], _: &mut [f64], ineq: &mut [f64]) {
            for j in 0..M {
                ineq[j] = dot(&self.a[j * N..(j + 1) * N], x) - self.b[j];
            }
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let a: Vec<f64> = (0..M * N).map(|_| rng.random_range(-1.0..1.0)).collect();
    let b: Vec<f64> = (0..M).map(|_| rng.random_range(1.0..2.0)).collect();
    let c: Vec<f64> = (0..N).map(|_| rng.random_range(-3.0..3.0)).collect();
    let w: Vec<f64> = (0..N).map(|_| rng.random_range(0.2..5.0)).collect();
    let p = Poly { a, b, c, w };
    let r = run(&p, &[0.0; N]);
    assert_converged(&r);

    let pm = CscMatrix::new(N, N, (0..=N).collect(), (0..N).collect(), p.w.clone());
    let q: Vec<f64> = (0..N).map(|k| -p.w[k] * p.c[k]).collect();
    let am = dense_to_csc(M, N, &p.a);
    let settings = DefaultSettings { verbose: false, ..DefaultSettings::default() };
    let mut direct = DefaultSolver::new(&pm, &q, &am, &p.b, &[NonnegativeConeT(M)], settings).unwrap();
    direct.solve();
    let active = r.multipliers.ineq.iter().filter(|&&m| m > 1e-6).count();
    eprintln!("polytope: {active} active constraints, {} iterations", r.iterations);
    assert!(active >= 2 && r.iterations > 3, "the test point should be outside the polytope");
    assert_close(&r.x, &direct.solution.x, 1e-5);
    assert_close(&r.multipliers.ineq, &direct.solution.z, 1e-4);
}

#[test]
fn optim_sqp_iteration_limit_is_reported_not_converged() {
    let p = rosenbrock(vec![-INF; 2], vec![INF; 2]);
    let r = solve(&p, &[-1.2, 1.0], &SqpOptions { max_iterations: 3, ..SqpOptions::default() }).unwrap();
    assert_eq!(r.status, SqpStatus::MaxIterations);
    assert_eq!(r.iterations, 3);
    assert!(r.kkt_residual > 1e-3);
    // solve_many gives the same as separate solves, in order.
    let starts = vec![vec![-1.2, 1.0], vec![2.0, 2.0]];
    let many = solve_many(&p, &starts, &SqpOptions::default());
    for (x0, m) in starts.iter().zip(&many) {
        assert_eq!(m.as_ref().unwrap().x, solve(&p, x0, &SqpOptions::default()).unwrap().x);
    }
}

/// More Hock–Schittkowski problems, table-driven: (name, problem, start, f*, x*).
#[test]
fn optim_sqp_more_hock_schittkowski() {
    let free = |n: usize| (vec![-INF; n], vec![INF; n]);
    /// (name, problem, start, f*, x*)
    type Case = (&'static str, Prob, Vec<f64>, f64, Vec<f64>);
    let cases: Vec<Case> = vec![
        (
            "HS010",
            Prob {
                dims: NlpDims { n: 2, n_eq: 0, n_in: 1 },
                lo: free(2).0,
                hi: free(2).1,
                f: |x| x[0] - x[1],
                c: |x, _, h| h[0] = -(-3.0 * x[0] * x[0] + 2.0 * x[0] * x[1] - x[1] * x[1] + 1.0),
                grad: None,
                jac: None,
            },
            vec![-10.0, 10.0],
            -1.0,
            vec![0.0, 1.0],
        ),
        (
            "HS012",
            Prob {
                dims: NlpDims { n: 2, n_eq: 0, n_in: 1 },
                lo: free(2).0,
                hi: free(2).1,
                f: |x| 0.5 * x[0] * x[0] + x[1] * x[1] - x[0] * x[1] - 7.0 * x[0] - 7.0 * x[1],
                c: |x, _, h| h[0] = -(25.0 - 4.0 * x[0] * x[0] - x[1] * x[1]),
                grad: None,
                jac: None,
            },
            vec![0.0, 0.0],
            -30.0,
            vec![2.0, 3.0],
        ),
        (
            "HS039",
            Prob {
                dims: NlpDims { n: 4, n_eq: 2, n_in: 0 },
                lo: free(4).0,
                hi: free(4).1,
                f: |x| -x[0],
                c: |x, e, _| {
                    e[0] = x[1] - x[0].powi(3) - x[2] * x[2];
                    e[1] = x[0] * x[0] - x[1] - x[3] * x[3];
                },
                grad: None,
                jac: None,
            },
            vec![2.0; 4],
            -1.0,
            vec![1.0, 1.0, 0.0, 0.0],
        ),
        (
            "HS043",
            Prob {
                dims: NlpDims { n: 4, n_eq: 0, n_in: 3 },
                lo: free(4).0,
                hi: free(4).1,
                f: |x| {
                    x[0] * x[0] + x[1] * x[1] + 2.0 * x[2] * x[2] + x[3] * x[3] - 5.0 * x[0] - 5.0 * x[1] - 21.0 * x[2]
                        + 7.0 * x[3]
                },
                c: |x, _, h| {
                    let sq = |v: f64| v * v;
                    h[0] = -(8.0 - sq(x[0]) - sq(x[1]) - sq(x[2]) - sq(x[3]) - x[0] + x[1] - x[2] + x[3]);
                    h[1] = -(10.0 - sq(x[0]) - 2.0 * sq(x[1]) - sq(x[2]) - 2.0 * sq(x[3]) + x[0] + x[3]);
                    h[2] = -(5.0 - 2.0 * sq(x[0]) - sq(x[1]) - sq(x[2]) - 2.0 * x[0] + x[1] + x[3]);
                },
                grad: None,
                jac: None,
            },
            vec![0.0; 4],
            -44.0,
            vec![0.0, 1.0, 2.0, -1.0],
        ),
        (
            "HS100",
            Prob {
                dims: NlpDims { n: 7, n_eq: 0, n_in: 4 },
                lo: free(7).0,
                hi: free(7).1,
                f: |x| {
                    (x[0] - 10.0).powi(2)
                        + 5.0 * (x[1] - 12.0).powi(2)
                        + x[2].powi(4)
                        + 3.0 * (x[3] - 11.0).powi(2)
                        + 10.0 * x[4].powi(6)
                        + 7.0 * x[5] * x[5]
                        + x[6].powi(4)
                        - 4.0 * x[5] * x[6]
                        - 10.0 * x[5]
                        - 8.0 * x[6]
                },
                c: |x, _, h| {
                    h[0] = -(127.0 - 2.0 * x[0] * x[0] - 3.0 * x[1].powi(4) - x[2] - 4.0 * x[3] * x[3] - 5.0 * x[4]);
                    h[1] = -(282.0 - 7.0 * x[0] - 3.0 * x[1] - 10.0 * x[2] * x[2] - x[3] + x[4]);
                    h[2] = -(196.0 - 23.0 * x[0] - x[1] * x[1] - 6.0 * x[5] * x[5] + 8.0 * x[6]);
                    h[3] = -(-4.0 * x[0] * x[0] - x[1] * x[1] + 3.0 * x[0] * x[1] - 2.0 * x[2] * x[2] - 5.0 * x[5]
                        + 11.0 * x[6]);
                },
                grad: None,
                jac: None,
            },
            vec![1.0, 2.0, 0.0, 4.0, 0.0, 1.0, 1.0],
            680.630_057_3,
            vec![2.330_499, 1.951_372, -0.477_541_4, 4.365_726, -0.624_487_0, 1.038_131, 1.594_227],
        ),
    ];
    for (name, p, x0, fstar, xstar) in cases {
        eprint!("{name}: ");
        let r = run(&p, &x0);
        assert_converged(&r);
        assert!((r.f - fstar).abs() <= 1e-6 * fstar.abs().max(1.0), "{name}: f = {} vs {fstar}", r.f);
        assert_close(&r.x, &xstar, 1e-4);
    }
}

/// The trust region (`SqpOptions::trust_radius`) reaches the published optima of HS071, HS035, HS007 and
/// Rosenbrock from their standard starts, with an initial radius of 0.1 and with none (the box from the first
/// cut-back on).
#[test]
fn optim_sqp_trust_region_reaches_the_same_optima() {
    let hs071_x = [1.0, 4.742_999_4, 3.821_150_3, 1.379_408_2];
    let cases: Vec<(&str, Prob, Vec<f64>, Vec<f64>)> = vec![
        ("HS071", hs071(), vec![1.0, 5.0, 5.0, 1.0], hs071_x.to_vec()),
        ("HS035", hs035(), vec![0.5, 0.5, 0.5], vec![4.0 / 3.0, 7.0 / 9.0, 4.0 / 9.0]),
        ("HS007", hs007(), vec![2.0, 2.0], vec![0.0, 3f64.sqrt()]),
        ("Rosenbrock", rosenbrock(vec![-INF; 2], vec![INF; 2]), vec![-1.2, 1.0], vec![1.0, 1.0]),
    ];
    for (name, p, x0, x_star) in &cases {
        for radius in [0.1, f64::INFINITY] {
            let opts = SqpOptions { trust_radius: Some(radius), ..SqpOptions::default() };
            let r = solve(p, x0, &opts).unwrap();
            eprintln!("{name} radius {radius}: {:?} it {} ev {:?} x {:?}", r.status, r.iterations, r.evaluations, r.x);
            assert_converged(&r);
            assert_close(&r.x, x_star, 1e-4);
        }
    }
}

/// A box far smaller than the step to the optimum is not mistaken for a KKT point: the multiplier of its edge is
/// not a bound multiplier, so the SQP keeps going, the radius doubling with each whole step, to x = 3.
#[test]
fn optim_sqp_trust_region_edge_is_not_a_kkt_point() {
    let p = Prob {
        dims: NlpDims { n: 1, n_eq: 0, n_in: 1 },
        lo: vec![-10.0],
        hi: vec![10.0],
        f: |x| (x[0] - 3.0).powi(2),
        c: |x, _, ineq| ineq[0] = x[0] - 5.0,
        grad: None,
        jac: None,
    };
    let opts = SqpOptions { trust_radius: Some(1e-3), ..SqpOptions::default() };
    let r = solve(&p, &[0.0], &opts).unwrap();
    assert_converged(&r);
    assert_close(&r.x, &[3.0], 1e-6);
    // 1e-3 doubled until it covers the distance of 3: at least 11 whole steps.
    assert!(r.iterations >= 11, "{} iterations", r.iterations);
}
