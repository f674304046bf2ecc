//! Timing of Song et al.'s abdominal plan on the paper's typical patient: NSGA-II with population 100 for 250
//! generations (the whole `plan::abdominal::plan`, Schemes I-III included, and NSGA-II alone) and one objective
//! evaluation. Writes the problem (`Geometry`), the Scheme I/II seeds and our front to
//! `target/plan_abdominal_problem.json` for `bench/pymoo_song.py`. Run with `cargo bench --bench plan_abdominal`.

use std::hint::black_box;
use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use portplan::fit::abdomen::{song_model, BodyMeasurements};
use portplan::plan::abdominal::{self, AbdominalConfig, Geometry, CONSTRAINT_NAMES};
use portplan::robot::RobotModel;

fn bench(c: &mut Criterion) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let robot = RobotModel::from_toml_file(&root.join("pipelines/robots/song_7dof.toml")).unwrap();
    let model = song_model(&BodyMeasurements::song_typical());
    let cfg = AbdominalConfig::default();
    let geo = Geometry::new(&model, &robot, &cfg).unwrap();
    let run = abdominal::plan(&model, &robot, &cfg).unwrap();
    let plan = &run.plan;
    let s = plan.schemes.as_ref().unwrap();
    let dump = serde_json::json!({
        "geometry": geo,
        "seeds": [s.scheme_i.x_rad, s.scheme_ii.x_rad],
        "bounds": abdominal::TABLE2_BOUNDS_RAD,
        "hv_reference": cfg.hv_reference,
        "rust_front": plan.front.iter().map(|m| (m.x_rad, m.objectives)).collect::<Vec<_>>(),
        "rust_hypervolume": plan.hypervolume,
        "rust_nsga2_seconds": run.nsga2_seconds,
        "constraint_names": CONSTRAINT_NAMES,
    });
    let out = root.join("target/plan_abdominal_problem.json");
    std::fs::write(&out, serde_json::to_string(&dump).unwrap()).unwrap();
    eprintln!(
        "wrote {}; hypervolume {:.4} w.r.t. {:?}, front {}",
        out.display(),
        plan.hypervolume,
        cfg.hv_reference,
        plan.front.len()
    );

    let mut g = c.benchmark_group("plan_abdominal");
    g.sample_size(10);
    g.bench_function("evaluate_one", |b| {
        let x = s.scheme_iii.x_rad;
        let (mut f, mut gg) = ([0.0; 2], [0.0; CONSTRAINT_NAMES.len()]);
        b.iter(|| geo.objectives(black_box(&x), &mut f, &mut gg))
    });
    let no_schemes = AbdominalConfig { schemes: false, seed_with_schemes: false, ..cfg.clone() };
    g.bench_function("nsga2_pop100_gen250", |b| {
        b.iter(|| black_box(abdominal::plan(&model, &robot, &no_schemes).unwrap().plan.hypervolume))
    });
    g.bench_function("plan_pop100_gen250_with_schemes", |b| {
        b.iter(|| black_box(abdominal::plan(&model, &robot, &cfg).unwrap().plan.hypervolume))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
