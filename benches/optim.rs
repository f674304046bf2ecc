//! Timing of the two optimisers: NSGA-II on ZDT1 (30 variables, population 100, 250 generations, pymoo's
//! operator defaults; compare with `bench/pymoo_nsga2.py`) and SQP on Hock–Schittkowski 71 from its standard
//! start (finite-difference gradients). Run with `cargo bench --bench optim`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use portplan::optim::nsga2::{hypervolume_2d, nsga2, MultiObjectiveProblem, Nsga2Options};
use portplan::optim::sqp::{solve, Nlp, NlpDims, SqpOptions, SqpStatus};

struct Zdt1;

impl MultiObjectiveProblem for Zdt1 {
    fn n_var(&self) -> usize {
        30
    }
    fn n_obj(&self) -> usize {
        2
    }
    fn bounds(&self, _k: usize) -> (f64, f64) {
        (0.0, 1.0)
    }
    fn evaluate(&self, x: &[f64], f: &mut [f64], _g: &mut [f64]) {
        let g = 1.0 + 9.0 * x[1..].iter().sum::<f64>() / 29.0;
        f[0] = x[0];
        f[1] = g * (1.0 - (x[0] / g).sqrt());
    }
}

struct Hs071;

impl Nlp for Hs071 {
    fn dims(&self) -> NlpDims {
        NlpDims { n: 4, n_eq: 1, n_in: 1 }
    }
    fn bounds(&self, lo: &mut [f64], hi: &mut [f64]) {
        lo.fill(1.0);
        hi.fill(5.0);
    }
    fn objective(&self, x: &[f64]) -> f64 {
        x[0] * x[3] * (x[0] + x[1] + x[2]) + x[2]
    }
    fn constraints(&self, x: &[f64], eq: &mut [f64], ineq: &mut [f64]) {
        eq[0] = x.iter().map(|v| v * v).sum::<f64>() - 40.0;
        ineq[0] = 25.0 - x[0] * x[1] * x[2] * x[3];
    }
}

fn bench_nsga2(c: &mut Criterion) {
    let mut group = c.benchmark_group("nsga2");
    group.sample_size(10);
    for parallel in [true, false] {
        let opts = Nsga2Options { pop_size: 100, generations: 250, seed: 1, parallel, ..Nsga2Options::default() };
        let res = nsga2(&Zdt1, &opts).unwrap();
        let pts: Vec<[f64; 2]> = res.front.iter().map(|p| [p.f[0], p.f[1]]).collect();
        eprintln!("ZDT1 pop 100 x 250 (parallel {parallel}): HV(1.1, 1.1) = {:.5}", hypervolume_2d(&pts, [1.1, 1.1]));
        let name = if parallel { "zdt1_pop100_gen250_rayon" } else { "zdt1_pop100_gen250_serial" };
        group.bench_function(name, |b| b.iter(|| nsga2(black_box(&Zdt1), black_box(&opts)).unwrap()));
    }
    group.finish();
}

fn bench_sqp(c: &mut Criterion) {
    let opts = SqpOptions::default();
    let x0 = [1.0, 5.0, 5.0, 1.0];
    let r = solve(&Hs071, &x0, &opts).unwrap();
    assert_eq!(r.status, SqpStatus::Converged);
    eprintln!("HS071: f = {:.7}, {} iterations, {:?}", r.f, r.iterations, r.evaluations);
    c.bench_function("sqp_hs071", |b| b.iter(|| solve(black_box(&Hs071), black_box(&x0), &opts).unwrap()));
}

criterion_group!(benches, bench_nsga2, bench_sqp);
criterion_main!(benches);
