//! Plan-stage benchmarks: one pair evaluation (15 targets, both arms, all constraints) and one pair's search, SQP
//! starts and exchange rounds, on a synthetic cylinder-body anatomy (the same as tests/plan.rs).

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use portplan::labels::Side;
use portplan::plan::cabg::{self, PairScene, Problem};
use portplan::procedure::Procedure;

#[path = "../tests/support/cylinder_scene.rs"]
mod scene;
use scene::phantom_anatomy;

fn bench(c: &mut Criterion) {
    let a = phantom_anatomy();
    let p = Procedure::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/cabg.toml")).unwrap();
    let mut cfg = p.plan.clone().unwrap();
    let robot = portplan::pipeline::plan_robot(&p, &cfg).unwrap();
    let pr = Problem::new(&a, robot.model.clone(), &cfg).unwrap();
    let scene = PairScene { problem: &pr, right: a.ics(Side::Left, 3).unwrap(), left: a.ics(Side::Left, 6).unwrap() };
    let grid = portplan::plan::search::SearchGrid {
        u_samples: cfg.search_u_samples,
        roll_samples: cfg.search_roll_samples,
        orientations: cfg.search_orientations,
    };
    let (r, l) = (scene.right, scene.left);
    let rt = portplan::plan::search::port_table(&pr, 3, r, &grid, cfg.seed);
    let lt = portplan::plan::search::port_table(&pr, 6, l, &grid, cfg.seed);
    let x = portplan::plan::search::pair_starts(&pr, &rt, &lt, &grid, 1)[0].x.to_vec();
    let mut work = Vec::with_capacity(16);
    c.bench_function("plan/evaluate_pair_15_targets", |b| {
        b.iter(|| scene.evaluate(std::hint::black_box(&x), &mut work).f)
    });
    cfg.right_ics = vec![3];
    cfg.left_ics = vec![6];
    let mut g = c.benchmark_group("plan");
    g.sample_size(10);
    g.bench_function("one_pair_search_and_exchange", |b| {
        b.iter(|| cabg::plan(&a, &robot, &cfg, "bench").unwrap().solver.n_feasible_starts)
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
