//! Tests of NSGA-II on ZDT1-3 and TNK, and of the front helpers against brute force.

use super::*;

/// Zitzler–Deb–Thiele test problems 1-3, 30 variables in [0, 1].
struct Zdt {
    which: u8,
    n: usize,
}

fn zdt_h(which: u8, f1: f64, g: f64) -> f64 {
    let r = f1 / g;
    match which {
        1 => 1.0 - r.sqrt(),
        2 => 1.0 - r * r,
        3 => 1.0 - r.sqrt() - r * (10.0 * std::f64::consts::PI * f1).sin(),
        _ => unreachable!(),
    }
}

impl MultiObjectiveProblem for Zdt {
    fn n_var(&self) -> usize {
        self.n
    }
    fn n_obj(&self) -> usize {
        2
    }
    fn bounds(&self, _k: usize) -> (f64, f64) {
        (0.0, 1.0)
    }
    fn evaluate(&self, x: &[f64], f: &mut [f64], _g: &mut [f64]) {
        let g = 1.0 + 9.0 * x[1..].iter().sum::<f64>() / (self.n - 1) as f64;
        f[0] = x[0];
        f[1] = g * zdt_h(self.which, x[0], g);
    }
}

/// Tanaka's TNK (Deb's book): the Pareto front lies on the boundary of g1, in pieces.
struct Tnk;

impl MultiObjectiveProblem for Tnk {
    fn n_var(&self) -> usize {
        2
    }
    fn n_obj(&self) -> usize {
        2
    }
    fn n_constr(&self) -> usize {
        2
    }
    fn bounds(&self, _k: usize) -> (f64, f64) {
        (1e-30, std::f64::consts::PI)
    }
    fn evaluate(&self, x: &[f64], f: &mut [f64], g: &mut [f64]) {
        f[0] = x[0];
        f[1] = x[1];
        g.copy_from_slice(&tnk_g(x));
    }
}

fn tnk_g(x: &[f64]) -> [f64; 2] {
    [
        -(x[0] * x[0]) - x[1] * x[1] + 1.0 + 0.1 * (16.0 * (x[0] / x[1]).atan()).cos(),
        (x[0] - 0.5).powi(2) + (x[1] - 0.5).powi(2) - 0.5,
    ]
}

/// Analytic hypervolume of a ZDT front w.r.t. `r`: the integral over f1 in [0, r0] of `r1 - m(a)` with
/// `m(a)` the running minimum of the front curve `h(t)` over `t <= min(a, 1)` (midpoint rule, `steps` cells).
fn zdt_true_hv(which: u8, r: [f64; 2], steps: usize) -> f64 {
    let da = r[0] / steps as f64;
    let mut m = f64::INFINITY;
    let mut hv = 0.0;
    for i in 0..steps {
        let a = (i as f64 + 0.5) * da;
        if a <= 1.0 {
            m = m.min(zdt_h(which, a, 1.0));
        }
        hv += (r[1] - m).max(0.0) * da;
    }
    hv
}

/// Dense sample of the true (non-dominated part of the) ZDT front.
fn zdt_true_front(which: u8, samples: usize) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    let mut best = f64::INFINITY;
    for i in 0..=samples {
        let t = i as f64 / samples as f64;
        let v = zdt_h(which, t, 1.0);
        if v < best {
            best = v;
            out.push([t, v]);
        }
    }
    out
}

/// Generational distance: mean Euclidean distance of the front to the nearest sample of the true front.
fn generational_distance(front: &[[f64; 2]], truth: &[[f64; 2]]) -> f64 {
    front
        .iter()
        .map(|p| {
            truth.iter().map(|q| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()).fold(f64::INFINITY, f64::min)
        })
        .sum::<f64>()
        / front.len() as f64
}

fn run_zdt(which: u8) {
    let problem = Zdt { which, n: 30 };
    let opts = Nsga2Options { pop_size: 100, generations: 250, seed: 1, ..Nsga2Options::default() };
    let res = nsga2(&problem, &opts).unwrap();
    assert_eq!(res.evaluations, 100 * 251);
    assert_eq!(res.population.len(), 100);
    assert_eq!(res.stats.len(), 250);
    assert!(res.population.iter().all(|p| p.x.iter().all(|v| (0.0..=1.0).contains(v))));
    let pts = front_points_2d(&res.front).unwrap();
    let r = [1.1, 1.1];
    let hv = hypervolume_2d(&pts, r);
    let hv_true = zdt_true_hv(which, r, 2_000_000);
    let gd = generational_distance(&pts, &zdt_true_front(which, 200_000));
    eprintln!(
        "ZDT{which}: front {} points, HV {hv:.5} / true {hv_true:.5} = {:.4}, GD {gd:.2e}",
        pts.len(),
        hv / hv_true
    );
    assert!(pts.len() >= 90, "front has {} points", pts.len());
    assert!(hv <= hv_true + 1e-9, "HV {hv} above the true front's {hv_true}");
    assert!(hv >= 0.975 * hv_true, "HV {hv} < 97.5% of {hv_true}");
    assert!(gd < 4e-3, "GD {gd}");
    // The thresholds discriminate: an unconverged run (10 generations) misses both.
    let early = nsga2(&problem, &Nsga2Options { generations: 10, ..opts }).unwrap();
    let early_pts = front_points_2d(&early.front).unwrap();
    let early_hv = hypervolume_2d(&early_pts, r);
    let early_gd = generational_distance(&early_pts, &zdt_true_front(which, 20_000));
    eprintln!("ZDT{which} after 10 generations: HV {early_hv:.4}, GD {early_gd:.2e}");
    assert!(early_hv < 0.975 * hv_true && early_gd > 4e-3);
}

#[test]
fn optim_nsga2_zdt_reference_hypervolume_matches_closed_form() {
    // ZDT1: int_0^1 (0.1 + sqrt a) da + 0.1 * 1.1 = 0.1 + 2/3 + 0.11; ZDT2: 0.1 + 1/3 + 0.11.
    assert!((zdt_true_hv(1, [1.1, 1.1], 2_000_000) - (0.1 + 2.0 / 3.0 + 0.11)).abs() < 1e-6);
    assert!((zdt_true_hv(2, [1.1, 1.1], 2_000_000) - (0.1 + 1.0 / 3.0 + 0.11)).abs() < 1e-6);
    // And the exact hypervolume of a dense sample of the front converges to it from below.
    let hv1 = hypervolume_2d(&zdt_true_front(3, 100_000), [1.1, 1.1]);
    let t3 = zdt_true_hv(3, [1.1, 1.1], 2_000_000);
    assert!(hv1 <= t3 + 1e-9 && hv1 > t3 - 1e-4, "{hv1} vs {t3}");
}

#[test]
fn optim_nsga2_zdt1() {
    run_zdt(1);
}

#[test]
fn optim_nsga2_zdt2() {
    run_zdt(2);
}

#[test]
fn optim_nsga2_zdt3() {
    run_zdt(3);
}

#[test]
fn optim_nsga2_tnk_constrained_front_is_feasible_and_on_the_boundary() {
    let opts = Nsga2Options { pop_size: 100, generations: 250, seed: 3, ..Nsga2Options::default() };
    let res = nsga2(&Tnk, &opts).unwrap();
    // The random start is mostly infeasible; constraint-domination must still deliver a feasible front.
    assert!(res.stats[0].n_feasible < 100);
    assert!(res.front.len() >= 50, "front of {}", res.front.len());
    for p in &res.front {
        let g = tnk_g(&p.x);
        assert!(g[0] <= 0.0 && g[1] <= 0.0, "infeasible front member {p:?}");
        assert_eq!(p.violation, 0.0);
    }
    let near = res.front.iter().filter(|p| tnk_g(&p.x)[0] > -0.02).count();
    eprintln!(
        "TNK: front {}, {near} within 0.02 of g1 = 0, first-gen feasible {}",
        res.front.len(),
        res.stats[0].n_feasible
    );
    assert!(near as f64 >= 0.9 * res.front.len() as f64, "{near} of {} near the boundary", res.front.len());
    // Extremes of the TNK front: f1 ~ 1.04 at f2 ~ 0.05 region and vice versa; coverage of both ends.
    let f1min = res.front.iter().map(|p| p.f[0]).fold(f64::INFINITY, f64::min);
    let f2min = res.front.iter().map(|p| p.f[1]).fold(f64::INFINITY, f64::min);
    assert!(f1min < 0.1 && f2min < 0.1, "extremes {f1min} {f2min}");
}

#[test]
fn optim_nsga2_is_deterministic_and_independent_of_threads() {
    let problem = Zdt { which: 1, n: 10 };
    let run = |threads: usize, seed: u64, parallel: bool| {
        let opts = Nsga2Options { pop_size: 20, generations: 30, seed, parallel, ..Nsga2Options::default() };
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| nsga2(&problem, &opts).unwrap())
    };
    let a = run(1, 42, true);
    let b = run(2, 42, true);
    let c = run(2, 42, false);
    assert_eq!(a.population, b.population);
    assert_eq!(a.population, c.population);
    assert_eq!(a.front, b.front);
    assert_eq!(a.seed, 42);
    assert_ne!(run(2, 43, true).population, a.population);
}

#[test]
fn optim_nsga2_rejects_bad_options() {
    let p = Zdt { which: 1, n: 5 };
    let bad = |o: Nsga2Options| nsga2(&p, &o).unwrap_err();
    assert_eq!(bad(Nsga2Options { pop_size: 7, ..Default::default() }), Nsga2Error::PopulationSize(7));
    assert!(matches!(
        bad(Nsga2Options { crossover_prob: 1.5, ..Default::default() }),
        Nsga2Error::Probability { name: "crossover_prob", .. }
    ));
}

/// Small deterministic generator for test data.
fn lcg_points(seed: u64, n: usize, dims: usize) -> Vec<Vec<f64>> {
    let mut s = seed;
    let mut next = || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n).map(|_| (0..dims).map(|_| next()).collect()).collect()
}

#[test]
fn optim_nsga2_hypervolume_by_hand() {
    assert_eq!(hypervolume_2d(&[[0.5, 0.5]], [1.0, 1.0]), 0.25);
    assert!((hypervolume_2d(&[[0.0, 0.5], [0.5, 0.0]], [1.0, 1.0]) - 0.75).abs() < 1e-15);
    // Dominated, duplicate and out-of-reference points change nothing.
    let base = hypervolume_2d(&[[0.0, 0.5], [0.5, 0.0]], [1.0, 1.0]);
    let more = hypervolume_2d(&[[0.0, 0.5], [0.6, 0.6], [0.5, 0.0], [0.5, 0.0], [2.0, -1.0], [1.0, 0.0]], [1.0, 1.0]);
    assert_eq!(base, more);
    assert_eq!(hypervolume_2d(&[], [1.0, 1.0]), 0.0);
}

#[test]
fn optim_nsga2_hypervolume_matches_grid_count() {
    for seed in 0..5 {
        let pts: Vec<[f64; 2]> = lcg_points(seed, 25, 2).iter().map(|p| [1.2 * p[0], 1.2 * p[1]]).collect();
        let r = [1.1, 1.0];
        let exact = hypervolume_2d(&pts, r);
        let k = 1000;
        let mut count = 0usize;
        for i in 0..k {
            for j in 0..k {
                let c = [(i as f64 + 0.5) * r[0] / k as f64, (j as f64 + 0.5) * r[1] / k as f64];
                if pts.iter().any(|p| p[0] <= c[0] && p[1] <= c[1]) {
                    count += 1;
                }
            }
        }
        let grid = count as f64 * r[0] * r[1] / (k * k) as f64;
        assert!((exact - grid).abs() < 3e-3, "seed {seed}: exact {exact} grid {grid}");
    }
}

#[test]
fn optim_nsga2_non_dominated_sort_agrees_with_brute_force() {
    for seed in 0..4 {
        let objs = lcg_points(seed, 60, 3);
        let viol: Vec<f64> = lcg_points(seed + 100, 60, 1).iter().map(|v| (v[0] - 0.7).max(0.0)).collect();
        let fronts = non_dominated_sort(&objs, &viol);
        let total: usize = fronts.iter().map(|f| f.len()).sum();
        assert_eq!(total, 60);
        let dom = |a: usize, b: usize| constrained_dominates(&objs[a], viol[a], &objs[b], viol[b]);
        for (k, front) in fronts.iter().enumerate() {
            for &p in front {
                // Nobody in this or a later front dominates p.
                for later in &fronts[k..] {
                    assert!(later.iter().all(|&q| !dom(q, p)));
                }
                // Someone in the previous front does.
                if k > 0 {
                    assert!(fronts[k - 1].iter().any(|&q| dom(q, p)));
                }
            }
        }
    }
    // Feasible beats infeasible regardless of objectives; smaller violation wins among infeasible.
    assert!(constrained_dominates(&[9.0, 9.0], 0.0, &[0.0, 0.0], 0.1));
    assert!(constrained_dominates(&[9.0, 9.0], 0.1, &[0.0, 0.0], 0.2));
    assert!(!constrained_dominates(&[0.0, 1.0], 0.0, &[1.0, 0.0], 0.0));
}

#[test]
fn optim_nsga2_crowding_distance_by_hand() {
    let d = crowding_distance(&[vec![0.0, 3.0], vec![1.0, 2.0], vec![2.0, 1.0], vec![3.0, 0.0]]);
    assert!(d[0].is_infinite() && d[3].is_infinite());
    assert!((d[1] - 4.0 / 3.0).abs() < 1e-12 && (d[2] - 4.0 / 3.0).abs() < 1e-12, "{d:?}");
    let d = crowding_distance(&[vec![0.0, 3.0], vec![0.5, 2.5], vec![2.0, 1.0], vec![3.0, 0.0]]);
    assert!(d[2] > d[1], "{d:?}");
}

#[test]
fn optim_nsga2_knee_and_weighted_choice() {
    let front = vec![vec![0.0, 1.0], vec![0.3, 0.6], vec![0.1, 0.1], vec![0.6, 0.05], vec![1.0, 0.0]];
    assert_eq!(knee_point(&front).unwrap(), 2);
    // On a convex analytic front the knee of 1 - sqrt(f1) is at f1 = 1/4 (slope -1 after normalisation).
    let curve: Vec<Vec<f64>> = (0..=1000).map(|i| i as f64 / 1000.0).map(|t| vec![t, 1.0 - t.sqrt()]).collect();
    let k = knee_point(&curve).unwrap();
    assert!((curve[k][0] - 0.25).abs() < 2e-3, "knee at {:?}", curve[k]);
    assert_eq!(weighted_choice(&front, &[1.0, 0.0]).unwrap(), 0);
    assert_eq!(weighted_choice(&front, &[0.0, 1.0]).unwrap(), 4);
    assert_eq!(weighted_choice(&front, &[0.5, 0.5]).unwrap(), 2);
    assert_eq!(knee_point(&[]).unwrap_err(), Nsga2Error::EmptyFront);
    assert!(matches!(knee_point(&[vec![1.0, 2.0, 3.0]]), Err(Nsga2Error::ObjectiveCount { .. })));
}

#[test]
fn optim_nsga2_reported_ranks_and_front_match_a_fresh_sort() {
    let opts = Nsga2Options { pop_size: 40, generations: 40, seed: 9, ..Nsga2Options::default() };
    let res = nsga2(&Tnk, &opts).unwrap();
    let objs: Vec<Vec<f64>> = res.population.iter().map(|p| p.f.clone()).collect();
    let viol: Vec<f64> = res.population.iter().map(|p| p.violation).collect();
    let fronts = non_dominated_sort(&objs, &viol);
    for (k, front) in fronts.iter().enumerate() {
        for &i in front {
            assert_eq!(res.population[i].rank, k, "member {i}");
        }
    }
    assert_eq!(res.front.len(), fronts[0].len());
    assert!(res.front.windows(2).all(|w| w[0].f[0] <= w[1].f[0]));
}

#[test]
fn optim_nsga2_seeded_initial_population_and_hypervolume_history() {
    let problem = Zdt { which: 1, n: 30 };
    // A true Pareto-optimal solution (x2.. = 0) seeded into generation 0 survives: elitism.
    let mut opt = vec![0.0; 30];
    opt[0] = 0.25;
    let opts = Nsga2Options {
        pop_size: 20,
        generations: 5,
        seed: 4,
        hv_reference: Some([1.1, 1.1]),
        initial_population: vec![opt.clone(), vec![7.0; 30]],
        ..Nsga2Options::default()
    };
    let res = nsga2(&problem, &opts).unwrap();
    assert!(res.population.iter().any(|p| p.x == opt), "seeded optimum lost");
    let hv: Vec<f64> = res.stats.iter().map(|s| s.hypervolume.unwrap()).collect();
    assert_eq!(hv.len(), 5);
    // Elitism: while the first front fits in the population nothing non-dominated is dropped, so its
    // hypervolume never decreases; and it is at least the seed's own box.
    assert!(res.stats.iter().all(|s| s.first_front_size < 20));
    assert!(hv.windows(2).all(|w| w[1] >= w[0] - 1e-12), "{hv:?}");
    assert!(hv[0] >= (1.1 - 0.25) * (1.1 - 0.5) - 1e-12);
    let bad = Nsga2Options { initial_population: vec![vec![0.0; 3]], ..Nsga2Options::default() };
    assert_eq!(nsga2(&problem, &bad).unwrap_err(), Nsga2Error::InitialLength { index: 0, expected: 30, got: 3 });
}
