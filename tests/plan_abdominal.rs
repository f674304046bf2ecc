//! Song et al.'s abdominal plan: formulas against independent computations, constraints, determinism, Schemes I-III,
//! and the CT-derived model.

use std::f64::consts::{FRAC_1_SQRT_2, PI};
use std::path::{Path, PathBuf};

use nalgebra::{Point3, Vector3};
use portplan::fit::abdomen::{song_model, AbdomenModel, BodyMeasurements};
use portplan::plan::abdominal::{self, AbdominalConfig, Geometry, CONSTRAINT_NAMES, TABLE2_BOUNDS_RAD};
use portplan::robot::{ik, indices, JointVector, RobotModel};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn robot() -> RobotModel {
    RobotModel::from_toml_file(&root().join("pipelines/robots/song_7dof.toml")).unwrap()
}

fn typical() -> AbdomenModel {
    song_model(&BodyMeasurements::song_typical())
}

/// Table 4 of the paper.
const TABLE4: [[f64; 6]; 10] = [
    [0.6984, -0.5625, -2.7658, -0.8669, 0.9235, -0.7179],
    [0.6956, -0.5532, -2.7547, -0.8658, 0.9222, -0.7163],
    [0.6959, -0.5521, -2.7471, -0.8673, 0.9241, -0.7163],
    [0.6973, -0.5468, -2.7479, -0.8673, 0.9221, -0.7162],
    [0.6924, -0.5393, -2.7429, -0.8658, 0.9224, -0.7182],
    [0.7004, -0.5661, -2.6914, -0.8658, 0.9224, -0.7167],
    [0.6955, -0.5641, -2.6647, -0.8658, 0.9224, -0.7169],
    [0.6977, -0.5863, -2.6069, -0.8706, 0.9284, -0.7183],
    [0.6868, -0.5681, -2.6067, -0.8706, 0.9281, -0.7167],
    [0.6766, -0.5495, -2.6113, -0.8737, 0.932, -0.7179],
];

#[test]
fn typical_patient_plan_smoke() {
    let cfg = AbdominalConfig::default();
    let t = std::time::Instant::now();
    let p = abdominal::plan(&typical(), &robot(), &cfg).unwrap();
    println!(
        "time {:?} nsga2 {:.3}s evals {} front {} hv {:.4}",
        t.elapsed(),
        p.nsga2_seconds,
        p.evaluations,
        p.front.len(),
        p.hypervolume
    );
    for m in &p.front {
        println!("{:?} {:?}", m.x_rad.map(|v| (v * 1e4).round() / 1e4), m.objectives);
    }
    println!("chosen {:?}", p.chosen.evaluation);
    println!("ports {:?} {:?}", p.chosen.left.port_lps_mm, p.chosen.right.port_lps_mm);
    if let Some(s) = &p.schemes {
        for x in [&s.scheme_i, &s.scheme_ii, &s.scheme_iii] {
            println!(
                "{} {:?} gdi {:.4} ({:.4} {:.4}) ci {:.3} he {:.3} ic {:.3} viol {}",
                x.name,
                x.x_rad,
                x.evaluation.gdi,
                x.evaluation.gdi_left,
                x.evaluation.gdi_right,
                x.evaluation.ci_deg,
                x.evaluation.hand_eye_deg,
                x.evaluation.instrument_deg,
                x.evaluation.violation
            );
        }
        println!("{:#?}", s.ours);
        for e in &s.explanation {
            println!("{e}");
        }
    }
    let geo = Geometry::new(&typical(), &robot(), &cfg).unwrap();
    for x in TABLE4 {
        let e = geo.evaluate(&x);
        println!(
            "T4 gdi {:.3} ({:.3} {:.3}) ci {:.3} viol {:.2}",
            e.gdi, e.gdi_left, e.gdi_right, e.ci_deg, e.violation
        );
    }
    println!("warnings {:?}", p.warnings);
}
