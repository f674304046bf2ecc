//! Plan-stage benchmarks: one pair evaluation (15 targets, both arms, all constraints) and one pair's search, SQP
//! starts and exchange rounds, on a synthetic cylinder-body anatomy (the same as tests/plan.rs); and the whole CABG
//! plan stage (port sites from the label map, 9 pairs, verification, robustness) on the phantom and on each shared
//! chest series, beside a fixed reference workload measured in the same run: the plan's time as a ratio to it says
//! what the plan costs on another machine. The reference is the ingest of chest-midrc (decoding 255 JPEG Lossless
//! slices: CPU-bound, unlike the ingest of an uncompressed series, which is a read from the page cache), or without
//! the shared data generating the phantom. `cargo bench --bench plan -- cabg` for those alone.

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
    let mut cfg = p.cabg_plan().cloned().unwrap();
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
    let x = portplan::plan::search::pair_starts(&pr, &rt, &lt, 1)[0].x.to_vec();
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
    whole_plans(c);
}

/// The series the whole-plan benchmark runs on: the phantom always, the shared chests when `../shared` is there.
fn series() -> Vec<(String, Option<std::path::PathBuf>)> {
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ct");
    let mut v = vec![("phantom".to_string(), None)];
    for name in ["chest-midrc-419639-000082", "wholebody-tcga-de-a4ma", "chest-lungdx-a0001", "chest-rtplan-itkelastix"]
    {
        if shared.join(name).is_dir() {
            v.push((name.to_string(), Some(shared.join(name))));
        } else {
            eprintln!("SKIPPED {name}: ../shared/data/ct/{name} not found");
        }
    }
    v
}

fn whole_plans(c: &mut Criterion) {
    use portplan::fit::{self, site::SiteGrid, FitInput};
    use portplan::segment;
    let p = Procedure::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/cabg.toml")).unwrap();
    let cfg = p.cabg_plan().cloned().unwrap();
    let robot = portplan::pipeline::plan_robot(&p, &cfg).unwrap();
    let pb = indicatif::ProgressBar::hidden();
    let mut g = c.benchmark_group("cabg");
    g.sample_size(10);
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let time = |f: &dyn Fn()| {
        let t0 = std::time::Instant::now();
        f();
        t0.elapsed().as_secs_f64()
    };
    let all = series();
    let midrc = all.iter().find(|(n, _)| n == "chest-midrc-419639-000082").and_then(|(_, d)| d.clone());
    let (ref_name, reference): (&str, Box<dyn Fn()>) = match midrc {
        Some(d) => ("the ingest of chest-midrc", Box::new(move || drop(portplan::ingest::load_dir(&d).unwrap()))),
        None => ("generating the phantom", Box::new(|| drop(portplan::phantom::generate(&Default::default())))),
    };
    let t_ref = median((0..3).map(|_| time(&|| reference())).collect());
    let mut ratios = Vec::new();
    for (name, dir) in all {
        let volume = match &dir {
            Some(d) => portplan::ingest::load_dir(d).unwrap(),
            None => portplan::phantom::generate(&Default::default()).volume,
        };
        let seg = segment::run(&volume, &p.segment, &pb).unwrap();
        let input = FitInput { volume: &volume, labels: &seg.labels, ribs: &seg.report, targets: None, abdomen: None };
        let anatomy = fit::run(&input, &p.fit, &pb).unwrap();
        let plan = || {
            let sites = SiteGrid::new(&volume.geometry, &seg.labels, &volume.hu);
            cabg::plan_with_progress(&anatomy, Some(&sites), &robot, &cfg, "bench", &pb).unwrap()
        };
        let t_plan = median((0..3).map(|_| time(&|| drop(std::hint::black_box(plan())))).collect());
        eprintln!("cabg/{name}: plan {t_plan:.2} s = {:.2} x the reference ({ref_name}, {t_ref:.2} s)", t_plan / t_ref);
        ratios.push((name.clone(), t_plan));
        g.bench_function(format!("plan/{name}"), |b| b.iter(|| plan().pairs.len()));
    }
    g.finish();
    for (name, t_plan) in ratios {
        eprintln!("{name}: plan {t_plan:.2} s = {:.2} x {ref_name} ({t_ref:.2} s), medians of 3", t_plan / t_ref);
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
