//! Song et al.'s abdominal plan: formulas against independent computations, constraints, determinism, Schemes I-III,
//! and the CT-derived model.

use std::f64::consts::{FRAC_PI_2, PI};
use std::path::PathBuf;

use nalgebra::Point3;
use portplan::fit::abdomen::{song_model, AbdomenModel, BodyMeasurements};
use portplan::optim::nsga2::dominates;
use portplan::plan::abdominal::{
    self, tcv_closed_form, AbdominalConfig, AbdominalPlan, Geometry, CONSTRAINT_NAMES, TABLE2_BOUNDS_RAD,
};
use portplan::robot::{ik, indices, JointVector, RobotModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn robot() -> RobotModel {
    RobotModel::from_toml_file(&root().join("pipelines/robots/song_7dof.toml")).unwrap()
}

fn typical() -> AbdomenModel {
    song_model(&BodyMeasurements::song_typical())
}

fn random_x(rng: &mut ChaCha8Rng) -> [f64; 6] {
    let mut x = [0.0; 6];
    for (k, (a, b)) in TABLE2_BOUNDS_RAD.iter().enumerate() {
        x[k] = rng.random_range(*a..*b);
    }
    x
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

fn default_run() -> &'static abdominal::AbdominalRun {
    use std::sync::OnceLock;
    static RUN: OnceLock<abdominal::AbdominalRun> = OnceLock::new();
    RUN.get_or_init(|| abdominal::plan(&typical(), &robot(), &AbdominalConfig::default()).unwrap())
}

fn default_plan() -> &'static AbdominalPlan {
    &default_run().plan
}

#[test]
fn eq7_rcm_matches_dh_forward_kinematics() {
    let m = robot();
    let geo = Geometry::new(&typical(), &m, &AbdominalConfig::default()).unwrap();
    assert_eq!((geo.a2, geo.a3), (660.0, 280.0));
    assert!((geo.l4 - 435.0).abs() < 1e-9 && (geo.drop - 435.0).abs() < 1e-9, "{} {}", geo.l4, geo.drop);
    let full = m.full_chain();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..200 {
        let x = random_x(&mut rng);
        let (l, r) = geo.arms(&x);
        for (s, t) in [(l, &x[0..3]), (r, &x[3..6])] {
            // Table 1 with d1 from the plan, then joints 5-7 at an arbitrary value (frames 4 and 5 do not move).
            let mut q = JointVector::zeros();
            q[0] = s.d1_mm;
            q.as_mut_slice()[1..4].copy_from_slice(t);
            q[4] = 0.3;
            q[5] = -0.2;
            q[6] = 100.0;
            let st = full.state(&q);
            let base = [s.joint2_mm[0], s.joint2_mm[1], 0.0];
            let j4 = st.frames[3].translation.vector;
            let rcm = st.frames[4].translation.vector; // frame 5's origin is the RCM
            let z5 = st.frames[4].rotation.matrix().column(2).into_owned();
            for k in 0..3 {
                assert!((s.joint4_mm[k] - (base[k] + j4[k])).abs() < 1e-9, "joint 4 {k}");
                assert!((s.rcm_mm[k] - (base[k] + rcm[k])).abs() < 1e-9, "RCM {k}: {:?} vs {:?}", s.rcm_mm, rcm);
                assert!((s.joint5_axis[k] - z5[k]).abs() < 1e-12, "joint-5 axis");
            }
            // The port frame of the robot module agrees too.
            let port = m.passive_to_port(&[s.d1_mm, t[0], t[1], t[2]]).translation.vector;
            assert!((port - rcm).norm() < 1e-9);
            // The RCM lies on the pneumoperitoneum when inside its outline (eq. 3).
            if s.outline_level <= 1.0 {
                let lps = geo.frame.to_lps(s.rcm_mm);
                assert!((typical().pneumoperitoneum.level(lps) - 1.0).abs() < 1e-9);
            }
        }
    }
}

#[test]
fn tcv_closed_form_matches_dh_jacobian() {
    let m = robot();
    let geo = Geometry::new(&typical(), &m, &AbdominalConfig::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut n = 0;
    for _ in 0..100 {
        let x = random_x(&mut rng);
        let (l, _) = geo.arms(&x);
        let port = m.passive_to_port(&[l.d1_mm, x[0], x[1], x[2]]);
        for _ in 0..5 {
            let p = geo.samples[rng.random_range(0..geo.samples.len())];
            let local = port.inverse_transform_point(&Point3::new(p[0] - l.joint2_mm[0], p[1] - l.joint2_mm[1], p[2]));
            let sol = ik::solve_unchecked(&m, &ik::IkTarget { position: local, approach: None }).unwrap();
            let tip = m.chain().tip(&sol.q).translation.vector;
            assert!((tip - local.coords).norm() < 1e-6, "IK reaches the sample");
            let want = indices::tcv_at(&m, &sol.q);
            let v = [p[0] - l.rcm_mm[0], p[1] - l.rcm_mm[1], p[2] - l.rcm_mm[2]];
            let d = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            let c = (v[0] * l.joint5_axis[0] + v[1] * l.joint5_axis[1] + v[2] * l.joint5_axis[2]) / d;
            let got = tcv_closed_form(d, (1.0 - c * c).sqrt(), m.characteristic_length_mm);
            assert!((got - want).abs() < 1e-6 * want, "{got} vs DH {want}");
            // |theta6| is the angle between the joint-5 axis and the shaft.
            assert!((sol.q[1].abs() - c.acos()).abs() < 1e-6 || (sol.q[1].abs() - (PI - c.acos())).abs() < 1e-6);
            n += 1;
        }
    }
    assert_eq!(n, 500);
}

#[test]
fn gdi_and_ci_by_hand() {
    let m = robot();
    let mut geo = Geometry::new(&typical(), &m, &AbdominalConfig::default()).unwrap();
    let (l, _) = geo.arms(&TABLE4[7]);
    // One sample 200 mm down the joint-5 axis: gamma = 0, d/L = 2, singular values (1, 1, sqrt 5).
    let a = l.joint5_axis;
    geo.samples = vec![[l.rcm_mm[0] + 200.0 * a[0], l.rcm_mm[1] + 200.0 * a[1], l.rcm_mm[2] + 200.0 * a[2]]];
    let mu = (2.0 + 5f64.sqrt()) / 3.0;
    let sigma = ((2.0 * (1.0 - mu).powi(2) + (5f64.sqrt() - mu).powi(2)) / 3.0).sqrt();
    assert!(((mu + 1.0) / sigma - 4.1394751980926525).abs() < 1e-12);
    assert!((geo.arm_gdi(&l) + 4.1394751980926525).abs() < 1e-9, "{}", geo.arm_gdi(&l));
    // The same from the robot module's singular-value formula.
    assert!((indices::tcv_from_singular_values(&[1.0, 1.0, 5f64.sqrt()]) - 4.1394751980926525).abs() < 1e-12);
    // Two samples: GDI is the mean.
    geo.samples.push([l.rcm_mm[0] + 100.0, l.rcm_mm[1], l.rcm_mm[2]]);
    let v = [100.0, 0.0, 0.0];
    let c: f64 = v.iter().zip(a).map(|(p, q)| p * q).sum::<f64>() / 100.0;
    let t2 = tcv_closed_form(100.0, (1.0 - c * c).sqrt(), 100.0);
    assert!((geo.arm_gdi(&l) + 0.5 * (4.1394751980926525 + t2)).abs() < 1e-9);

    // CI: both centres at the origin, instruments 30 deg either side of z, endoscope in the bisecting plane.
    geo.centres = [[0.0; 3]; 2];
    geo.umbilicus = [0.0, 50.0, 100.0];
    let (s30, c30) = (30f64.to_radians().sin(), 30f64.to_radians().cos());
    let left = [-100.0 * s30, 0.0, 100.0 * c30];
    let right = [100.0 * s30, 0.0, 100.0 * c30];
    let ((he, ic, ci), ang) = geo.coordination(left, right);
    assert!(he.abs() < 1e-12 && ic.abs() < 1e-12 && ci.abs() < 1e-12, "{he} {ic} {ci}");
    assert!((ang[0][0] - 60f64.to_radians()).abs() < 1e-12 && (ang[0][1] - 30f64.to_radians()).abs() < 1e-12);
    // Right instrument at 45 deg: phi_m = 75, phi_l = 30, phi_r = 45: h-e = 15, ic = 15, CI = 15 degrees.
    let right = [100.0 * 45f64.to_radians().sin(), 0.0, 100.0 * 45f64.to_radians().cos()];
    let ((he, ic, ci), _) = geo.coordination(left, right);
    for v in [he, ic, ci] {
        assert!((v.to_degrees() - 15.0).abs() < 1e-9, "{}", v.to_degrees());
    }
}

#[test]
fn constraints_on_hand_worked_configurations() {
    let geo = Geometry::new(&typical(), &robot(), &AbdominalConfig::default()).unwrap();
    // theta = (0, 0, -pi/2) for both arms: the links straight along x, link 4 along +x.
    // Joint 4 at 188 + 660 + 280 = 1128, the RCM at 1128 + 435 = 1563 on the x-axis (outside the outline: z = 0).
    let x = [0.0, 0.0, -FRAC_PI_2, 0.0, 0.0, -FRAC_PI_2];
    let e = geo.evaluate(&x);
    let g = &e.constraints;
    assert_eq!(g.len(), CONSTRAINT_NAMES.len());
    let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
    assert!(close(g[0], 1098.0 - 1563.0) && close(g[1], 1563.0 - 1247.4), "{:?}", &g[..2]);
    assert!(close(g[2], 0.0) && close(g[3], -120.0));
    assert!(close(g[6], -180.0 - 0.0) && close(g[7], 0.0 + 90.0));
    let level = ((1563.0f64 - 1207.4) / 165.0).powi(2);
    assert!(close(g[8], (level - 1.0) * 150.0) && close(g[9], g[8]));
    let d = 1563.0 - 1207.4;
    assert!(close(g[10], 80.0 - d) && close(g[11], d - 160.0) && close(g[12], 80.0 - d) && close(g[13], d - 160.0));
    // Link-4 midpoint (1345.5, 0, 217.5); the endoscope's (1207.4 - 350, 0, 200 + 350).
    let de = ((1345.5f64 - 857.4).powi(2) + (217.5f64 - 550.0).powi(2)).sqrt();
    assert!(close(g[14], 350.0 - de) && close(g[15], 350.0 - de));
    assert!(close(g[16], 600.0), "coincident arms: {}", g[16]);
    // Reach: the farthest sample point from (1563, 0, 0) is beyond 350 mm.
    assert!(g[18] > 0.0 && close(g[18], e.reach_left.d_max - 350.0));
    assert!(e.violation > 0.0);

    // Table 4 no. 8 (the paper's Scheme III): every constraint holds but the outline ones (both RCMs a few mm
    // outside the pneumoperitoneum's outline with our link lengths) and the reach ones.
    for (i, x) in TABLE4.iter().enumerate() {
        let g = geo.evaluate(x).constraints;
        for k in (0..8).chain(10..17) {
            assert!(g[k] <= 0.0, "Table 4 no. {}: {} = {:.2} mm", i + 1, CONSTRAINT_NAMES[k], g[k]);
        }
    }
}

#[test]
fn frame_map_round_trips() {
    let geo = Geometry::new(&typical(), &robot(), &AbdominalConfig::default()).unwrap();
    let p = [12.0, -34.0, -1100.0];
    let r = geo.frame.to_robot(p);
    assert_eq!(r, [1100.0, 12.0, 34.0]);
    assert_eq!(geo.frame.to_lps(r), p);
    // Song's T in the robot frame is (P + N, -W/4, 80).
    assert_eq!(geo.centres[0], [1098.0, -90.0, 80.0]);
}

#[test]
fn chosen_plan_satisfies_every_constraint_recomputed() {
    let p = default_plan();
    let m = &p.model;
    let c = &p.chosen;
    assert!(c.feasible && c.evaluation.violation == 0.0);
    assert!(c.evaluation.constraints.iter().all(|g| *g <= 0.0));
    // Independent recomputation in LPS from the reported positions.
    let u = m.umbilicus;
    for (port, area) in [(c.left.port_lps_mm, m.port_area_left), (c.right.port_lps_mm, m.port_area_right)] {
        assert!(port[0] >= area[0][0] && port[0] <= area[0][1], "x {port:?} {area:?}");
        assert!(port[2] >= area[1][0] && port[2] <= area[1][1], "z {port:?} {area:?}");
        assert!((m.pneumoperitoneum.level(port) - 1.0).abs() < 1e-9, "port on the pneumoperitoneum");
        let d = ((port[0] - u[0]).powi(2) + (port[2] - u[2]).powi(2)).sqrt();
        assert!((80.0..=160.0).contains(&d), "spacing {d}");
    }
    let dist =
        |a: [f64; 3], b: [f64; 3]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    // The endoscope's link 4: 700 mm towards the head (+z LPS) and 700 mm up (-y LPS) from the umbilicus.
    let me = [u[0], u[1] - 350.0, u[2] + 350.0];
    let (ml, mr) = (c.left.link4_midpoint_lps_mm, c.right.link4_midpoint_lps_mm);
    assert!(dist(ml, me) >= 350.0 && dist(mr, me) >= 350.0 && dist(ml, mr) >= 600.0);
    // Table 2 ranges.
    for (k, (a, b)) in TABLE2_BOUNDS_RAD.iter().enumerate() {
        assert!(c.x_rad[k] >= *a && c.x_rad[k] <= *b);
    }
    // The active joints at both centres: IK reached, insertion inside [50, 350] mm.
    for a in [&c.left, &c.right] {
        assert_eq!(a.active.len(), 2);
        for j in &a.active {
            assert!(j.d7_mm >= 50.0 && j.d7_mm <= 350.0, "{j:?}");
            assert!(j.tcv.is_finite() && j.tcv > 0.0);
        }
    }
}

#[test]
fn front_is_non_dominated_feasible_and_hypervolume_by_hand() {
    let p = default_plan();
    assert!(p.front.len() >= 10, "{}", p.front.len());
    for a in &p.front {
        assert_eq!(a.violation, 0.0);
        for b in &p.front {
            assert!(!dominates(&a.objectives, &b.objectives), "{:?} dominates {:?}", a.objectives, b.objectives);
        }
    }
    // Hypervolume: staircase area below the reference, by hand.
    let mut pts: Vec<[f64; 2]> = p.front.iter().map(|m| m.objectives).collect();
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]));
    let r = p.hv_reference;
    let mut hv = 0.0;
    let mut level = r[1];
    for q in pts {
        if q[1] < level && q[0] < r[0] {
            hv += (r[0] - q[0]) * (level - q[1]);
            level = q[1];
        }
    }
    assert!((hv - p.hypervolume).abs() < 1e-9 * hv.max(1.0), "{hv} {}", p.hypervolume);
    assert!(p.hypervolume > 0.0);
    // The search improves the front (crowding truncation may lose a little hypervolume between generations, so only
    // the first and last are compared).
    let h = &p.hypervolume_history;
    assert_eq!(h.len(), 250);
    assert!(h[249] > h[0], "{} {}", h[0], h[249]);
    assert_eq!(p.evaluations, 100 * 251);
}

#[test]
fn deterministic_for_a_seed_and_thread_count() {
    let small = AbdominalConfig { population: 40, generations: 60, seed: 7, ..AbdominalConfig::default() };
    let a = abdominal::plan(&typical(), &robot(), &small).unwrap().plan;
    let b = abdominal::plan(&typical(), &robot(), &small).unwrap().plan;
    let serial =
        abdominal::plan(&typical(), &robot(), &AbdominalConfig { parallel: false, ..small.clone() }).unwrap().plan;
    assert_eq!(a.front, b.front);
    assert_eq!(a.front, serial.front);
    assert_eq!(a.chosen, b.chosen);
    let other = abdominal::plan(&typical(), &robot(), &AbdominalConfig { seed: 8, ..small }).unwrap().plan;
    assert_ne!(a.front, other.front);
}

#[test]
fn schemes_i_to_iii_and_the_papers_comparison() {
    let p = default_plan();
    let s = p.schemes.as_ref().expect("schemes computed");
    let (i, ii, iii) = (&s.scheme_i.evaluation, &s.scheme_ii.evaluation, &s.scheme_iii.evaluation);
    for x in [&s.scheme_i, &s.scheme_ii, &s.scheme_iii] {
        assert!(x.feasible, "{} infeasible: {:?}", x.name, x.evaluation.constraints);
    }
    // I and II share the ports, hence CI.
    for (a, b) in [(&s.scheme_i.left, &s.scheme_ii.left), (&s.scheme_i.right, &s.scheme_ii.right)] {
        for k in 0..3 {
            assert!((a.port_lps_mm[k] - b.port_lps_mm[k]).abs() < 1e-6, "{:?} {:?}", a.port_lps_mm, b.port_lps_mm);
        }
    }
    assert!((i.ci_deg - ii.ci_deg).abs() < 1e-6);
    // Scheme I's ports are 120 mm from the umbilicus.
    let u = p.model.umbilicus;
    for port in [s.scheme_i.left.port_lps_mm, s.scheme_i.right.port_lps_mm] {
        let d = ((port[0] - u[0]).powi(2) + (port[2] - u[2]).powi(2)).sqrt();
        assert!((d - 120.0).abs() < 1e-6, "{d}");
    }
    // II optimises I's arms; III beats both in both objectives.
    assert!(ii.gdi <= i.gdi);
    assert!(iii.gdi < ii.gdi && iii.gdi < i.gdi, "GDI {} {} {}", i.gdi, ii.gdi, iii.gdi);
    assert!(iii.ci_deg < i.ci_deg, "CI {} {}", i.ci_deg, iii.ci_deg);
    assert!(s.ours.gdi_vs_i_pct < 0.0 && s.ours.gdi_vs_ii_pct < 0.0 && s.ours.ci_vs_i_pct < 0.0);
    // The paper's own figures from Table 5.
    assert!((s.paper.gdi_vs_i_pct + 7.96).abs() < 0.01, "{}", s.paper.gdi_vs_i_pct);
    assert!((s.paper.gdi_vs_ii_pct + 3.77).abs() < 0.01, "{}", s.paper.gdi_vs_ii_pct);
    assert!((s.paper.ci_vs_i_pct + 69.39).abs() < 0.01, "{}", s.paper.ci_vs_i_pct);
    assert!(!s.explanation.is_empty());
    // The plan round-trips through JSON (plan.json).
    let json = serde_json::to_string(p).unwrap();
    let back: AbdominalPlan = serde_json::from_str(&json).unwrap();
    assert_eq!(back.front, p.front);
    println!(
        "Scheme I GDI {:.4} CI {:.3}; II GDI {:.4} CI {:.3}; III GDI {:.4} CI {:.3}; ours {:?}; HV {:.4}; NSGA-II {:.3} s",
        i.gdi, i.ci_deg, ii.gdi, ii.ci_deg, iii.gdi, iii.ci_deg, s.ours, p.hypervolume, default_run().nsga2_seconds
    );
}

#[test]
fn nsga2_budget_runs_within_five_seconds() {
    let r = default_run();
    assert_eq!((r.plan.population, r.plan.generations), (100, 250));
    assert!(r.nsga2_seconds < 5.0, "{} s", r.nsga2_seconds);
}

#[test]
fn config_from_the_procedure_file() {
    let proc =
        portplan::procedure::Procedure::load(&root().join("pipelines/cholecystectomy-appendectomy.toml")).unwrap();
    let cfg = AbdominalConfig::from_procedure(&proc).unwrap();
    assert_eq!(cfg, AbdominalConfig::default(), "the file documents the defaults");
    let m = cfg.load_robot(&root().join("pipelines")).unwrap();
    assert_eq!(m.name, "song_7dof");
    let bad: Result<AbdominalConfig, _> = toml::from_str("populaton = 10");
    assert!(bad.is_err(), "unknown keys are rejected");
    let odd = AbdominalConfig { population: 7, ..AbdominalConfig::default() };
    let e = odd.validate().unwrap_err().to_string();
    assert!(e.contains("population") && e.contains('7'), "{e}");
    let spacing = AbdominalConfig { port_spacing_min_mm: 200.0, ..AbdominalConfig::default() };
    assert!(spacing.validate().unwrap_err().to_string().contains("200"));
}

#[test]
fn weighted_choice_follows_the_weights() {
    let base = AbdominalConfig { population: 40, generations: 80, schemes: false, ..AbdominalConfig::default() };
    let gdi = abdominal::plan(
        &typical(),
        &robot(),
        &AbdominalConfig { choice: abdominal::ChoiceRule::Weighted, weights: [1.0, 0.0], ..base.clone() },
    )
    .unwrap()
    .plan;
    let ci = abdominal::plan(
        &typical(),
        &robot(),
        &AbdominalConfig { choice: abdominal::ChoiceRule::Weighted, weights: [0.0, 1.0], ..base },
    )
    .unwrap()
    .plan;
    let min_gdi = gdi.front.iter().map(|m| m.objectives[0]).fold(f64::INFINITY, f64::min);
    let min_ci = ci.front.iter().map(|m| m.objectives[1]).fold(f64::INFINITY, f64::min);
    assert_eq!(gdi.chosen.evaluation.gdi, min_gdi);
    assert_eq!(ci.chosen.evaluation.ci_deg, min_ci);
}

/// The CT-derived model: `portplan fit` on the whole-body series, then plan on `anatomy.json`'s `abdomen`.
#[test]
fn plan_on_the_ct_derived_model() {
    let data = root().join("../shared/data/ct");
    if !data.is_dir() {
        println!("SKIPPED: ../shared/data/ct not found");
        return;
    }
    let series = data.join("wholebody-tcga-de-a4ma");
    let out = root().join("target/test-plan-abdominal-ct");
    let _ = std::fs::remove_dir_all(&out);
    let plan_cmd = || {
        std::process::Command::new(env!("CARGO_BIN_EXE_portplan"))
            .arg("plan")
            .arg(&series)
            .arg("--out")
            .arg(&out)
            .arg("--procedure")
            .arg(root().join("pipelines/cholecystectomy-appendectomy.toml"))
            .arg("-q")
            .status()
            .unwrap()
    };
    assert!(plan_cmd().success(), "portplan plan failed");
    // The abdominal plan is a cached stage of its own: OUT/plan/plan.json (front, chosen set-up, schemes) and the
    // ports as 3D Slicer markups; a second run reuses it byte for byte.
    let written = std::fs::read(out.join("plan/plan.json")).unwrap();
    let staged: AbdominalPlan = serde_json::from_slice(&written).expect("plan.json is an abdominal plan");
    assert!(staged.chosen.feasible && !staged.front.is_empty() && staged.hypervolume > 0.0);
    // The recorded reference is worse than every front point in both objectives (else the hypervolume ignores part
    // of the front).
    let r = staged.hv_reference;
    assert!(staged.front.iter().all(|m| m.objectives[0] < r[0] && m.objectives[1] < r[1]), "reference {r:?}");
    let mrk = std::fs::read_to_string(out.join("plan/ports.mrk.json")).unwrap();
    assert!(mrk.contains("left instrument port") && mrk.contains("endoscope port"), "{mrk}");
    let manifest = std::fs::read(out.join("plan/manifest.json")).unwrap();
    // The stage is keyed by the robot file's content (issue 19): its SHA-256, as sha256sum computes it.
    let m: serde_json::Value = serde_json::from_slice(&manifest).unwrap();
    let robot_file = root().join("pipelines/robots/song_7dof.toml");
    match std::process::Command::new("sha256sum").arg(&robot_file).output() {
        Ok(o) if o.status.success() => {
            let want = String::from_utf8_lossy(&o.stdout).split_whitespace().next().unwrap().to_string();
            assert_eq!(m["config"]["robot_sha256"].as_str(), Some(want.as_str()), "{m}");
        }
        _ => println!("SKIPPED the sha256sum comparison: sha256sum not available"),
    }
    assert!(plan_cmd().success());
    assert_eq!(std::fs::read(out.join("plan/plan.json")).unwrap(), written, "plan.json rewritten or changed");
    assert_eq!(std::fs::read(out.join("plan/manifest.json")).unwrap(), manifest, "the cached stage was recomputed");
    let text = std::fs::read_to_string(out.join("fit/anatomy.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let model: AbdomenModel = serde_json::from_value(v["abdomen"].clone()).expect("anatomy.json has an abdomen");
    if model.frame.starts_with("robot base") {
        // The fit stage fell back to Song's model (e.g. no 12th rib found); say so, the plan still runs.
        println!("note: the fit stage built Song's model from the procedure file (frame `{}`)", model.frame);
    }
    let p = abdominal::plan(&model, &robot(), &AbdominalConfig::default()).unwrap().plan;
    assert!(p.chosen.feasible);
    for (port, area) in
        [(p.chosen.left.port_lps_mm, model.port_area_left), (p.chosen.right.port_lps_mm, model.port_area_right)]
    {
        assert!(port[0] >= area[0][0] - 1e-9 && port[0] <= area[0][1] + 1e-9);
        assert!(port[2] >= area[1][0] - 1e-9 && port[2] <= area[1][1] + 1e-9);
        assert!((model.pneumoperitoneum.level(port) - 1.0).abs() < 1e-9);
    }
    // Left port on the patient's left (+x LPS) of the umbilicus, right port on the right.
    assert!(p.chosen.left.port_lps_mm[0] > model.umbilicus[0] && p.chosen.right.port_lps_mm[0] < model.umbilicus[0]);
    println!(
        "CT: frame {}, chosen GDI {:.4} CI {:.3}, ports L {:?} R {:?}, front {}, HV {:.3}, schemes {:?}",
        model.frame,
        p.chosen.evaluation.gdi,
        p.chosen.evaluation.ci_deg,
        p.chosen.left.port_lps_mm,
        p.chosen.right.port_lps_mm,
        p.front.len(),
        p.hypervolume,
        p.schemes.as_ref().map(|s| &s.ours)
    );
}

/// A model in CT patient coordinates (Song's typical patient moved by an offset): the robot base is placed from the
/// umbilicus and the back, so the plan is the same, moved by the offset.
#[test]
fn ct_frame_model_gives_the_translated_plan() {
    let o = [30.0, 50.0, 200.0];
    let mut m = typical();
    let add = |p: [f64; 3]| [p[0] + o[0], p[1] + o[1], p[2] + o[2]];
    m.frame = "CT patient LPS".into();
    m.umbilicus = add(m.umbilicus);
    m.pneumoperitoneum.centre = add(m.pneumoperitoneum.centre);
    m.gallbladder.centre = add(m.gallbladder.centre);
    m.gallbladder_centre = add(m.gallbladder_centre);
    m.appendix.base_centre = add(m.appendix.base_centre);
    m.mcburney = add(m.mcburney);
    for a in [&mut m.port_area_left, &mut m.port_area_right] {
        a[0] = [a[0][0] + o[0], a[0][1] + o[0]];
        a[1] = [a[1][0] + o[2], a[1][1] + o[2]];
    }
    // Same geometry up to round-off (NSGA-II itself is chaotic in the last bit, so compare evaluations).
    let cfg = AbdominalConfig::default();
    let (ga, gb) = (Geometry::new(&typical(), &robot(), &cfg).unwrap(), Geometry::new(&m, &robot(), &cfg).unwrap());
    for k in 0..3 {
        assert!((gb.frame.origin_lps_mm[k] - o[k]).abs() < 1e-9);
    }
    assert_eq!(ga.samples.len(), gb.samples.len());
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for _ in 0..50 {
        let x = random_x(&mut rng);
        let (ea, eb) = (ga.evaluate(&x), gb.evaluate(&x));
        assert!((ea.gdi - eb.gdi).abs() < 1e-9 * ea.gdi.abs() && (ea.ci_deg - eb.ci_deg).abs() < 1e-9);
        for (u, v) in ea.constraints.iter().zip(&eb.constraints) {
            assert!((u - v).abs() < 1e-6, "{u} {v}");
        }
    }
    let small = AbdominalConfig { population: 40, generations: 60, schemes: false, ..cfg };
    let b = abdominal::plan(&m, &robot(), &small).unwrap().plan;
    let pb = b.chosen.left.port_lps_mm;
    let back = [pb[0] - o[0], pb[1] - o[1], pb[2] - o[2]];
    assert!(
        (typical().pneumoperitoneum.level(back) - 1.0).abs() < 1e-9,
        "the CT-frame port, moved back, is on Song's wall"
    );
}
