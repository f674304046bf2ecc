//! Evaluations per second of the full CABG objective: two da Vinci arms (Azimian et al. Table I), 15 targets
//! (10 LIMA, 5 LAD), each with IK for both arms, kfp and kfo for both, manipulation/elevation/deflection angles, and
//! the inter-arm capsule clearance. Run: `cargo bench --bench robot`.

use std::f64::consts::FRAC_PI_2;
use std::hint::black_box;
use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use nalgebra::{Point3, Vector3};
use portplan::robot::{EvalSettings, PairEvaluator, PortPose, RobotModel, Target, TargetKind};

fn scene(m: &RobotModel) -> (PortPose, PortPose, Vec<Target>) {
    // Approach: from between the two ports towards the target, tilted anteriorly (LIMA, on the chest wall) or
    // posteriorly (LAD, on the heart).
    let pl = Point3::new(150.0, -40.0, 20.0);
    let pr = Point3::new(140.0, -50.0, 130.0);
    let mid = nalgebra::center(&pl, &pr);
    let mut targets = Vec::new();
    for k in 0..10 {
        let p = Point3::new(40.0, -60.0, 120.0 - 20.0 * k as f64);
        let approach = ((p - mid).normalize() + Vector3::new(0.0, -0.3, 0.0)).normalize();
        targets.push(Target { position_mm: p, approach, kind: TargetKind::Lima });
    }
    for k in 0..5 {
        let p = Point3::new(30.0 + 2.0 * k as f64, 0.0, 20.0 - 10.0 * k as f64);
        let approach = ((p - mid).normalize() + Vector3::new(0.0, 0.4, 0.0)).normalize();
        targets.push(Target { position_mm: p, approach, kind: TargetKind::Lad });
    }
    let centre = Point3::new(35.0, -35.0, 60.0);
    (
        PortPose::aimed_at(m, pl, centre, centre - pl, FRAC_PI_2),
        PortPose::aimed_at(m, pr, centre, centre - pr, -FRAC_PI_2),
        targets,
    )
}

fn bench(c: &mut Criterion) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("pipelines/robots/azimian_davinci.toml");
    let m = RobotModel::from_toml_file(&path).expect("robot file");
    let (left, right, targets) = scene(&m);
    let mut ev = PairEvaluator::new(m.clone(), m, EvalSettings::default(), targets.len());
    let s = ev.evaluate(&left, &right, &targets).summary;
    eprintln!(
        "scene: CGCI {:.3}, clearance {:.1} mm, failed {}/{} targets",
        s.cgci, s.clearance_mm, s.n_failed_left, s.n_failed_right
    );
    let mut g = c.benchmark_group("cabg_objective");
    g.throughput(Throughput::Elements(1));
    g.bench_function("pair_15_targets", |b| {
        b.iter(|| {
            let out = ev.evaluate(black_box(&left), black_box(&right), black_box(&targets));
            black_box(out.summary.cgci + out.summary.clearance_mm)
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
