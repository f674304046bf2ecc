//! Plan stage (CABG): formulas against independent computations, determinism, local optimality, verification, and
//! the real chest series through the binary.

use std::path::Path;

use nalgebra::{Point3, UnitQuaternion, Vector3};
use portplan::fit::Anatomy;
use portplan::labels::Side;
use portplan::plan::cabg::{self, PairScene, Problem, SmoothMax};
use portplan::plan::{Plan, PlanConfig};
use portplan::procedure::Procedure;

#[path = "support/cylinder_scene.rs"]
mod scene;
use scene::{phantom_anatomy, R_SKIN};

fn procedure() -> Procedure {
    Procedure::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/cabg.toml")).unwrap()
}

/// The synthetic scene's anatomy and the robot that `cfg` plans with.
fn phantom_inputs(cfg: &PlanConfig) -> (Anatomy, cabg::RobotInput) {
    (phantom_anatomy(), portplan::pipeline::plan_robot(&procedure(), cfg).unwrap())
}

fn phantom_plan(cfg: &PlanConfig) -> (Anatomy, cabg::RobotInput, Plan) {
    let (a, robot) = phantom_inputs(cfg);
    let plan = cabg::plan(&a, &robot, cfg, "test").unwrap();
    (a, robot, plan)
}

/// Runs `portplan <command> DIR --out OUT --procedure pipelines/cabg.toml --quiet` and asserts it succeeds.
fn cabg_stage(command: &str, dir: &Path, out: &Path) {
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_portplan"))
        .arg(command)
        .arg(dir)
        .arg("--out")
        .arg(out)
        .arg("--procedure")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/cabg.toml"))
        .arg("--quiet")
        .status()
        .unwrap();
    assert!(status.success(), "portplan {command} {} failed", dir.display());
}

fn small_cfg() -> PlanConfig {
    let mut cfg = procedure().cabg_plan().cloned().unwrap();
    cfg.right_ics = vec![3];
    cfg.left_ics = vec![6];
    cfg
}

#[test]
fn smooth_max_is_an_upper_bound_within_tau_ln_n() {
    let vals = [0.3, -1.0, 0.29, 0.1, -5.0];
    for tau in [0.001, 0.05, 1.0] {
        let mut s = SmoothMax::new(tau);
        for v in vals {
            s.push(v);
        }
        let direct = tau * vals.iter().map(|v| (v / tau).exp()).sum::<f64>().ln();
        assert!((s.value() - direct).abs() < 1e-9 * direct.abs().max(1.0), "{} {}", s.value(), direct);
        assert!(s.value() >= 0.3 && s.value() <= 0.3 + tau * (vals.len() as f64).ln() + 1e-12);
        assert_eq!(s.hard(), 0.3);
    }
}

#[test]
fn table_and_skin_distances_match_brute_force() {
    let a = phantom_anatomy();
    let p = procedure();
    let cfg = p.cabg_plan().cloned().unwrap();
    let robot = portplan::pipeline::plan_robot(&p, &cfg).unwrap();
    let pr = Problem::new(&a, robot.model, &cfg).unwrap();
    // Skin of a circle: |r - R| (the 72-gon is within R (1 - cos 2.5 deg) = 0.15 mm of the circle).
    for (x, y, z) in [(0.0, -200.0, -200.0), (100.0, 100.0, -300.0), (20.0, 10.0, -100.0), (300.0, 0.0, -10.0)] {
        let d = pr.skin_distance_exact(&Point3::new(x, y, z)).unwrap();
        let exact = (x * x + y * y).sqrt() - R_SKIN;
        assert!((d - exact).abs() < 0.2, "{d} {exact}");
    }
    // Table segment distance vs dense sampling.
    let segs = [
        (Point3::new(-400.0, 300.0, 0.0), Point3::new(400.0, 170.0, 0.0)),
        (Point3::new(200.0, 0.0, 0.0), Point3::new(500.0, 400.0, 0.0)),
        (Point3::new(270.0, 150.0, 0.0), Point3::new(280.0, 150.0, 10.0)),
    ];
    for (s0, s1) in segs {
        let fast = pr.segment_table_distance(&s0, &s1);
        let brute = (0..=100_000)
            .map(|k| pr.table_distance(&(s0 + (s1 - s0) * (k as f64 / 100_000.0))))
            .fold(f64::INFINITY, f64::min);
        assert!((fast - brute).abs() < 1e-2, "{fast} {brute}");
        assert!((cabg::table_distance_capsule(&pr, &s0, &s1) - brute).abs() < 1e-2);
    }
}

#[test]
fn phantom_plan_is_feasible_verified_and_its_objective_adds_up() {
    let cfg = small_cfg();
    let (a, robot, plan) = phantom_plan(&cfg);
    assert_eq!(plan.pairs.len(), 1);
    let pair = &plan.pairs[0];
    assert!(pair.feasible, "{:?}", pair.violated);
    assert_eq!(plan.best, Some(0));
    let v = plan.verification.as_ref().unwrap();
    assert!(v.passed, "{:#?}", v.checks);
    let s = pair.solution.as_ref().unwrap();
    println!(
        "phantom: {}/{} starts feasible, U = {:.4} ({:?}), clearance {:.1} mm, ports {:?}",
        pair.n_feasible_starts,
        pair.restarts.len(),
        s.objective,
        s.terms,
        s.terms.clearance_mm,
        s.ports.iter().map(|p| (p.u, p.description.clone(), p.guideline.clone())).collect::<Vec<_>>()
    );
    // Terms by hand from the per-target records.
    let n = s.targets.len() as f64;
    let mean = |f: &dyn Fn(&portplan::plan::TargetResult) -> f64| s.targets.iter().map(f).sum::<f64>() / n;
    let fp_r = mean(&|t| t.right.kfp.min(cabg::KAPPA_CAP));
    let fo_r = mean(&|t| t.right.kfo.min(cabg::KAPPA_CAP));
    let fp_l = mean(&|t| t.left.kfp.min(cabg::KAPPA_CAP));
    let fo_l = mean(&|t| t.left.kfo.min(cabg::KAPPA_CAP));
    let cgci = 0.5 * ((fp_r + fo_r) + (fp_l + fo_l));
    assert!((cgci - s.terms.cgci).abs() < 1e-9);
    let alpha0 = 60f64.to_radians();
    let a_dev = mean(&|t| (t.manipulation_angle_rad - alpha0).powi(2));
    let b0 = |k| if k == portplan::robot::TargetKind::Lad { 45f64.to_radians() } else { (-20f64).to_radians() };
    let b_dev = s
        .targets
        .iter()
        .map(|t| (t.right.elevation_rad - b0(t.kind)).powi(2) + (t.left.elevation_rad - b0(t.kind)).powi(2))
        .sum::<f64>()
        / (2.0 * n);
    let c_min = s.targets.iter().map(|t| t.inter_arm_distance_mm).fold(f64::INFINITY, f64::min);
    assert!((c_min - s.terms.clearance_mm).abs() < 1e-9);
    // Smooth min within tau ln N below the hard min.
    assert!(s.terms.clearance_smooth_mm <= c_min && s.terms.clearance_smooth_mm >= c_min - cfg.smooth_mm * n.ln());
    let u = cfg.w_cgci * cgci / 6.0 - cfg.w_clearance * s.terms.clearance_smooth_mm / cfg.clearance_reference_mm
        + cfg.w_manipulation * a_dev
        + cfg.w_elevation * b_dev;
    assert!((u - s.objective).abs() < 1e-9, "{u} {}", s.objective);
    assert!((s.terms.u1 + s.terms.u2 + s.terms.u3 + s.terms.u4 - s.objective).abs() < 1e-9);
    // Manipulation angle and elevation from the recorded joint values, independently (FK of the shafts).
    for t in &s.targets {
        assert!(t.right.within_limits && t.left.within_limits);
        assert!(t.right.deflection_rad <= cfg.max_deflection_deg.to_radians() + 1e-6);
    }
    // Ports in the left hemithorax (x > 0 in LPS) between the sternum and the MAL.
    for p in &s.ports {
        assert!(p.position_mm[0] > 0.0 && (0.0..=1.0).contains(&p.u));
        let q = p.orientation_wxyz;
        assert!((q.iter().map(|c| c * c).sum::<f64>() - 1.0).abs() < 1e-9);
    }
    let _ = (a, robot);
}

#[test]
fn plan_is_deterministic_for_a_seed() {
    let cfg = small_cfg();
    let (_, _, p1) = phantom_plan(&cfg);
    let (_, _, p2) = phantom_plan(&cfg);
    assert_eq!(serde_json::to_vec(&p1).unwrap(), serde_json::to_vec(&p2).unwrap());
    let mut other = cfg.clone();
    other.seed += 1;
    let (_, _, p3) = phantom_plan(&other);
    assert_ne!(p1.pairs[0].restarts[0].x0, p3.pairs[0].restarts[0].x0);
}

#[test]
fn perturbing_the_optimum_never_improves_it_while_feasible() {
    use rand::{Rng, SeedableRng};
    let cfg = small_cfg();
    let (a, robot, plan) = phantom_plan(&cfg);
    let s = plan.pairs[0].solution.as_ref().unwrap();
    assert!(s.feasible);
    // The optimum reported is the refined model's (the polish's temperatures): probe that one.
    let pr = Problem::new(&a, robot.model, &cfg.refined()).unwrap();
    let scene = PairScene {
        problem: &pr,
        right: a.ics(Side::Left, plan.pairs[0].right_ics).unwrap(),
        left: a.ics(Side::Left, plan.pairs[0].left_ics).unwrap(),
    };
    let mut work = Vec::new();
    let f0 = scene.evaluate(&s.x, &mut work).f;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut feasible_probes = 0;
    for k in 0..400 {
        let scale = [1e-4, 1e-3, 1e-2][k % 3];
        let mut x = s.x.clone();
        x[0] = (x[0] + rng.random_range(-scale..scale)).clamp(0.0, 1.0);
        x[1] = (x[1] + rng.random_range(-scale..scale)).clamp(0.0, 1.0);
        for o in [2usize, 6] {
            let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(x[o], x[o + 1], x[o + 2], x[o + 3]));
            let axis =
                Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            let dq = UnitQuaternion::from_scaled_axis(axis.normalize() * rng.random_range(0.0..scale));
            let q = (dq * q).into_inner();
            x[o..o + 4].copy_from_slice(&[q.w, q.i, q.j, q.k]);
        }
        let v = scene.evaluate(&x, &mut work);
        // Feasible for the problem the optimiser solves: its smoothed constraints (log-sum-exp aggregates, which
        // lie above the hard maxima by up to tau ln N, so their boundary is slightly inside the hard one; a probe
        // into that gap may improve the objective and is not a failure to optimise) and the hard ones.
        let smooth_ok = v.ineq.iter().all(|h| *h <= cfg.tol_feasibility);
        if smooth_ok && cabg::hard_feasibility(&v, &x, 0.0).0 {
            feasible_probes += 1;
            // Within the SQP's tolerances (stationarity 1e-4 relative): no probe gains more than 1e-5.
            assert!(v.f >= f0 - 1e-5, "probe {k} (scale {scale}) improves: {} < {f0}", v.f);
        }
    }
    assert!(feasible_probes > 20, "only {feasible_probes} feasible probes");
}

/// The SQP's gradient and Jacobians (forward differences, with one quaternion column per arm derived from the
/// values' homogeneity in q, and the norm equalities exact) against central differences of the values, column by
/// column, at the phantom's optimum and at the same point with both quaternions scaled off the unit sphere.
#[test]
fn pair_derivatives_match_central_differences() {
    use portplan::optim::sqp::Nlp;
    let cfg = small_cfg();
    let (a, robot, plan) = phantom_plan(&cfg);
    let s = plan.pairs[0].solution.as_ref().unwrap();
    let pr = Problem::new(&a, robot.model, &cfg).unwrap();
    let scene = PairScene {
        problem: &pr,
        right: a.ics(Side::Left, plan.pairs[0].right_ics).unwrap(),
        left: a.ics(Side::Left, plan.pairs[0].left_ics).unwrap(),
    };
    let mut scaled = s.x.clone();
    scaled[2..6].iter_mut().for_each(|c| *c *= 1.1);
    scaled[6..10].iter_mut().for_each(|c| *c *= 0.9);
    // Away from the locus ends, so that the central step stays inside u's bounds.
    scaled[0] = scaled[0].clamp(0.05, 0.95);
    scaled[1] = scaled[1].clamp(0.05, 0.95);
    for x in [s.x.clone(), scaled] {
        let nlp = cabg::PairNlp::new(scene);
        let mut grad = [0.0; cabg::N_VAR];
        let mut jeq = [0.0; cabg::N_EQ * cabg::N_VAR];
        let mut jin = [0.0; cabg::N_IN * cabg::N_VAR];
        assert!(nlp.gradient(&x, &mut grad));
        assert!(nlp.jacobian(&x, &mut jeq, &mut jin));
        let mut work = Vec::new();
        for k in 0..cabg::N_VAR {
            let h = 1e-5;
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[k] += h;
            xm[k] -= h;
            let (vp, vm) = (scene.evaluate(&xp, &mut work), scene.evaluate(&xm, &mut work));
            let close = |got: f64, want: f64, what: &str| {
                // The u columns: at this optimum the inter-arm distance bends sharply in the left port's u (its
                // second derivative there, from one-sided differences at five steps, is about 3e5 per unit u
                // squared), so the forward difference's O(h) error is about 2e-3 of the slope.
                let rel = if k < 2 { 5e-3 } else { 1e-4 };
                let tol = rel * want.abs().max(1.0);
                assert!((got - want).abs() <= tol, "column {k}, {what}: {got} vs central {want} (x {x:?})");
            };
            close(grad[k], (vp.f - vm.f) / (2.0 * h), "objective");
            for i in 0..cabg::N_EQ {
                close(jeq[i * cabg::N_VAR + k], (vp.eq[i] - vm.eq[i]) / (2.0 * h), "equality");
            }
            for i in 0..cabg::N_IN {
                close(jin[i * cabg::N_VAR + k], (vp.ineq[i] - vm.ineq[i]) / (2.0 * h), cabg::CONSTRAINT_NAMES[i]);
            }
        }
    }
}

/// Screening (`screen_starts`, `screen_iterations`): settings that cannot work are refused with the field named, and
/// in a plan exactly `restarts` of a pair's screened starts continue; the others are recorded as screened out after at
/// most `screen_iterations` iterations.
#[test]
fn screening_settings_are_checked_and_only_the_best_screened_starts_continue() {
    let cfg = small_cfg();
    let (a, robot) = phantom_inputs(&cfg);
    for (bad, field) in [
        (PlanConfig { screen_starts: cfg.restarts - 1, ..cfg.clone() }, "screen_starts"),
        (PlanConfig { screen_iterations: cfg.max_iterations, ..cfg.clone() }, "screen_iterations"),
        (PlanConfig { screen_iterations: 0, ..cfg.clone() }, "screen_iterations"),
    ] {
        match cabg::plan(&a, &robot, &bad, "test") {
            Err(portplan::plan::PlanError::Config { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: expected a config error, got {:?}", other.map(|p| p.best)),
        }
    }
    assert!(cfg.screen_starts > cfg.restarts, "cabg.toml screens more starts than it continues");
    // Without exchange rounds, re-aiming and the polish (which can continue a screened-out start that is the best
    // of its basin), a pair's runs are its screened starts alone.
    let cfg = PlanConfig { exchange_rounds: 0, reaim_starts: 0, polish_iterations: 0, ..cfg };
    let plan = cabg::plan(&a, &robot, &cfg, "test").unwrap();
    let runs = &plan.pairs[0].restarts;
    assert!(runs.len() > cfg.restarts && runs.len() <= cfg.screen_starts, "{} screened starts", runs.len());
    let (out, continued): (Vec<_>, Vec<_>) = runs.iter().partition(|r| r.status.contains("not continued"));
    assert_eq!(continued.len(), cfg.restarts);
    assert!(out.iter().all(|r| r.iterations <= cfg.screen_iterations), "{out:?}");
    // A continued start ran past the screening, or stopped before its end for a reason other than the limit.
    let ran_on = |r: &&portplan::plan::Restart| r.iterations > cfg.screen_iterations || r.status != "MaxIterations";
    assert!(continued.iter().all(ran_on), "{continued:?}");
}

/// The polish (`polish_basins`, `polish_smoothing`) and re-aiming (`reaim_starts`): settings that cannot work are
/// refused with the field named; in a plan, the polished starts are at most `polish_basins` per pair with ports
/// more than `BASIN_U` apart, the re-aimed starts at most `reaim_starts` per basin, starting at a basin's ports,
/// and the reported objective is the refined model's (the temperatures divided by `polish_smoothing`), evaluated
/// here independently from a problem built with those temperatures.
#[test]
fn polish_settings_are_checked_and_the_basins_are_polished_with_refined_smoothing() {
    let cfg = small_cfg();
    let (a, robot) = phantom_inputs(&cfg);
    for (bad, field) in [
        (PlanConfig { polish_smoothing: 0.5, ..cfg.clone() }, "polish_smoothing"),
        (PlanConfig { polish_smoothing: f64::NAN, ..cfg.clone() }, "polish_smoothing"),
        (PlanConfig { polish_basins: 0, ..cfg.clone() }, "polish_basins"),
    ] {
        match cabg::plan(&a, &robot, &bad, "test") {
            Err(portplan::plan::PlanError::Config { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: expected a config error, got {:?}", other.map(|p| p.best)),
        }
    }
    assert!(cfg.polish_smoothing > 1.0 && cfg.polish_basins > 1 && cfg.reaim_starts > 0, "cabg.toml polishes");
    let cfg = PlanConfig { exchange_rounds: 0, ..cfg };
    let plan = cabg::plan(&a, &robot, &cfg, "test").unwrap();
    let runs = &plan.pairs[0].restarts;
    let screened = runs.iter().filter(|r| r.index < cfg.screen_starts).count();
    let reaimed = &runs[screened..];
    assert!(!reaimed.is_empty() && reaimed.len() <= cfg.polish_basins * cfg.reaim_starts, "{} re-aimed", reaimed.len());
    // Re-aimed starts begin at the ports of at most `polish_basins` basins, at most `reaim_starts` at each.
    let mut ports: Vec<(f64, f64)> = reaimed.iter().map(|r| (r.x0[0], r.x0[1])).collect();
    ports.dedup();
    assert!(ports.len() <= cfg.polish_basins, "{ports:?}");
    for p in &ports {
        let n = reaimed.iter().filter(|r| (r.x0[0], r.x0[1]) == *p).count();
        assert!(n <= cfg.reaim_starts, "{n} re-aimed starts at {p:?}");
    }
    let polished: Vec<_> = runs.iter().filter(|r| r.polish_iterations > 0).collect();
    assert!(!polished.is_empty() && polished.len() <= cfg.polish_basins, "{} polished", polished.len());
    for (i, p) in polished.iter().enumerate() {
        assert!(p.feasible);
        for q in &polished[..i] {
            let apart = (p.x[0] - q.x[0]).abs() > cabg::BASIN_U || (p.x[1] - q.x[1]).abs() > cabg::BASIN_U;
            // Two basins' polished points may end in one basin; they started apart.
            assert!(apart || p.x0 != q.x0, "polished starts {} and {} in one basin", p.index, q.index);
        }
    }
    // The reported objective: the refined model's, for the solution and for every feasible start.
    // Built here from the temperatures themselves, not through `PlanConfig::refined`.
    let f = cfg.polish_smoothing;
    let fine_cfg = PlanConfig {
        smooth_margin: cfg.smooth_margin / f,
        smooth_angle_rad: cfg.smooth_angle_rad / f,
        smooth_mm: cfg.smooth_mm / f,
        ..cfg.clone()
    };
    assert_eq!(cfg.refined(), fine_cfg);
    let fine = Problem::new(&a, robot.model.clone(), &fine_cfg).unwrap();
    let coarse = Problem::new(&a, robot.model.clone(), &cfg).unwrap();
    let scene = |pr| PairScene {
        problem: pr,
        right: a.ics(Side::Left, plan.pairs[0].right_ics).unwrap(),
        left: a.ics(Side::Left, plan.pairs[0].left_ics).unwrap(),
    };
    let (sf, sc) = (scene(&fine), scene(&coarse));
    let s = plan.pairs[0].solution.as_ref().unwrap();
    let mut work = Vec::new();
    assert!((sf.evaluate(&s.x, &mut work).f - s.objective).abs() < 1e-12);
    assert!((sc.evaluate(&s.x, &mut work).f - s.objective).abs() > 1e-6, "the smoothing makes a difference");
    for r in runs.iter().filter(|r| r.feasible) {
        assert!((sf.evaluate(&r.x, &mut work).f - r.objective).abs() < 1e-12, "start {}", r.index);
        assert!(r.objective >= s.objective);
    }
}

/// The optimiser's skin model answers beyond the skin's end caps (the scan continued `body_extend_mm`) as far as
/// the robot's thickest part plus the margins kept: an arm part whose axis lies beyond a cap can touch it, and the
/// verification's skin points include the caps. (The whole-body series' pair 3/5 had its optimiser's optima 13.8 mm
/// into the top cap, seen only by the verification.)
#[test]
fn the_skin_model_sees_the_end_caps_from_as_far_as_the_thickest_arm_part_reaches() {
    let cfg = small_cfg();
    let (a, robot) = phantom_inputs(&cfg);
    let c = &robot.model.collision;
    let thickest =
        c.capsules.iter().map(|k| k.radius_mm).chain(c.spheres.iter().map(|k| k.radius_mm)).fold(0.0, f64::max);
    let reach = thickest + cfg.body_margin_mm + cfg.body_buffer_mm;
    let pr = Problem::new(&a, robot.model, &cfg).unwrap();
    let (_, z1) = a.body.z_range().unwrap();
    let top = a.body.rings.last().unwrap();
    let cap = z1 + cfg.body_extend_mm;
    let (x, y) = (top.centre[0], top.centre[1]);
    for dz in [10.0, thickest, reach - 1.0] {
        let d = pr.skin_distance(&Point3::new(x, y, cap + dz)).expect("answered within the reach");
        let bound = pr.skin.as_ref().unwrap().error_bound_mm();
        assert!((d - dz).abs() <= bound, "{dz} mm above the cap: {d} (bound {bound})");
    }
    assert_eq!(pr.skin_distance(&Point3::new(x, y, cap + reach + 1.0)), None);
}

/// Re-aimed starts at a set-up's ports: at most `n`, at exactly its ports, unit quaternions, no roll of either arm
/// used twice, at least one arm turned more than 16 degrees from the set-up's, best merit first.
#[test]
fn starts_at_ports_keep_the_ports_and_turn_an_arm_with_distinct_rolls() {
    use portplan::plan::search;
    let cfg = small_cfg();
    let (a, robot, plan) = phantom_plan(&cfg);
    let x = plan.pairs[0].solution.as_ref().unwrap().x.clone();
    let pr = Problem::new(&a, robot.model, &cfg).unwrap();
    let (r, l) =
        (a.ics(Side::Left, plan.pairs[0].right_ics).unwrap(), a.ics(Side::Left, plan.pairs[0].left_ics).unwrap());
    let grid = search::SearchGrid {
        u_samples: cfg.search_u_samples,
        roll_samples: cfg.search_roll_samples,
        orientations: cfg.search_orientations,
    };
    let starts = search::starts_at_ports(&pr, r, l, &x, &grid, 4);
    assert!(!starts.is_empty() && starts.len() <= 4, "{} starts", starts.len());
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| p * q).sum::<f64>();
    for (i, st) in starts.iter().enumerate() {
        assert_eq!(&st.x[..2], &x[..2]);
        for o in [2, 6] {
            assert!((dot(&st.x[o..o + 4], &st.x[o..o + 4]) - 1.0).abs() < 1e-12);
        }
        assert!(dot(&st.x[2..6], &x[2..6]).abs() < 0.99 || dot(&st.x[6..10], &x[6..10]).abs() < 0.99);
        for prev in &starts[..i] {
            assert!(prev.cell[2] != st.cell[2] && prev.cell[3] != st.cell[3], "a roll used twice");
            assert!(prev.merit <= st.merit);
        }
    }
    assert!(search::starts_at_ports(&pr, r, l, &x, &grid, 0).is_empty());
}

#[test]
fn verification_catches_injected_violations() {
    let cfg = small_cfg();
    let (a, robot, plan) = phantom_plan(&cfg);
    let s = plan.pairs[0].solution.clone().unwrap();
    // Tighter clearance than achieved: the parry3d re-check must fail.
    let mut strict = cfg.clone();
    strict.min_clearance_mm = s.terms.clearance_mm + 10.0;
    let pr = Problem::new(&a, robot.model.clone(), &strict).unwrap();
    let v = cabg::verify(&pr, &s);
    assert!(!v.passed);
    assert!(v.checks.iter().any(|c| c.name == "inter_arm_clearance_parry3d" && !c.passed));
    // A right port turned by 90 degrees: IK limits, deflection or joint values no longer match.
    let pr = Problem::new(&a, robot.model, &cfg).unwrap();
    let mut bad = s.clone();
    let [w, i, j, k] = bad.ports[0].orientation_wxyz;
    let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2)
        * UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, i, j, k));
    bad.ports[0].orientation_wxyz = [q.w, q.i, q.j, q.k];
    let v = cabg::verify(&pr, &bad);
    assert!(!v.passed, "{:#?}", v.checks);
    assert!(v.checks.iter().any(|c| c.name == "joint_values_match_plan" && !c.passed));
    // A quaternion off the unit sphere.
    let mut bad = s;
    bad.x[2] *= 1.01;
    assert!(cabg::verify(&pr, &bad).checks.iter().any(|c| c.name == "unit_quaternions" && !c.passed));
}

#[test]
fn abdominal_procedures_are_not_planned_here() {
    let p = Procedure::parse("x", portplan::procedure::DEFAULT_ABDOMINAL).unwrap();
    let runner = portplan::pipeline::Runner::new(
        std::env::temp_dir().join("portplan-plan-abd"),
        false,
        portplan::pipeline::Verbosity::Quiet,
    );
    let e =
        runner.plan(Path::new("/nonexistent"), &Default::default(), &p, &Default::default()).unwrap_err().to_string();
    assert!(e.contains("plan::abdominal"), "{e}");
}

#[test]
fn built_in_plan_section_has_the_documented_values() {
    let cfg = procedure().cabg_plan().cloned().unwrap();
    assert_eq!((cfg.right_ics.clone(), cfg.left_ics.clone()), (vec![2, 3, 4], vec![5, 6, 7]));
    assert!(cfg.restarts == 4 && cfg.exchange_rounds >= 1);
    assert_eq!((cfg.screen_starts, cfg.screen_iterations), (15, 10));
    assert_eq!((cfg.polish_iterations, cfg.polish_smoothing, cfg.polish_basins, cfg.reaim_starts), (100, 4.0, 3, 3));
    assert_eq!((cfg.manipulation_angle_deg, cfg.elevation_lad_deg, cfg.elevation_lima_deg), (60.0, 45.0, -20.0));
    assert_eq!(cfg.min_clearance_mm, 20.0);
    assert_eq!(Procedure::default_cabg().cabg_plan().cloned().unwrap(), cfg);
}

#[test]
fn chest_series_plan_through_the_binary() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ct");
    if !data.exists() {
        println!("SKIPPED: ../shared/data/ct not found");
        return;
    }
    let out = tempfile::tempdir().unwrap();
    cabg_stage("run", &data.join("chest-midrc-419639-000082"), out.path());
    let plan: Plan = serde_json::from_slice(&std::fs::read(out.path().join("plan/plan.json")).unwrap()).unwrap();
    assert_eq!(plan.pairs.len(), 9, "every listed pair is in the ranked list");
    assert!(out.path().join("plan/ports.mrk.json").exists());
    for (k, p) in plan.pairs.iter().enumerate() {
        let not_fitted = p.violated.as_ref().is_some_and(|v| v.contains("not fitted") || v.contains("no stretch"));
        assert!(p.restarts.len() >= 5 || (not_fitted && !p.feasible), "{p:?}");
        if not_fitted {
            continue;
        }
        if p.feasible {
            assert_eq!(p.rank, Some(k + 1));
        } else {
            // Either the optimiser found no feasible start (the constraint is named), or its solution failed the
            // independent verification (the failed check is named).
            let checks = [
                "ik_within_limits",
                "fk_reaches",
                "joint_values",
                "deflection",
                "parry3d",
                "brute_force",
                "port_sites",
            ];
            let named = |v: &String| {
                v.contains("violated")
                    || (v.contains("independent verification") && checks.iter().any(|c| v.contains(c)))
                    || v.contains("above_table")
                    || v.contains("unit_quaternions")
            };
            assert!(p.violated.as_ref().is_some_and(named), "{:?}", p.violated);
            assert!(p.rank.is_none() && p.overall_index.is_none());
        }
    }
    // Since session 2 (per-arm jaw direction, the holder travelling with the insertion, the 3-D skin field) the
    // chest series has verified feasible pairs: losing them is a regression.
    let b = plan.best.unwrap_or_else(|| {
        panic!("no feasible pair: {:?}", plan.pairs.iter().map(|p| &p.violated).collect::<Vec<_>>())
    });
    assert!(plan.verification.as_ref().unwrap().passed);
    assert!(plan.pairs.iter().filter(|p| p.feasible).count() >= 3, "fewer than 3 feasible pairs");
    let s = plan.pairs[b].solution.as_ref().unwrap();
    for port in &s.ports {
        // Left hemithorax: x > the sternum's x; u within [0, 1] runs from the sternal border to the MAL.
        assert!(port.position_mm[0] > 0.0 && (0.0..=1.0).contains(&port.u));
    }
    check_port_sites("chest-midrc", out.path(), &plan);
}

/// Bone or cartilage of any kind, by label value (ribs 92-115, sternum, costal cartilage, vertebrae, other bone,
/// scapulae, clavicles): written out here rather than taken from the library, as the independent check.
fn hard(l: u8) -> bool {
    (92..=117).contains(&l) || (26..=50).contains(&l) || matches!(l, 203 | 204 | 71..=74)
}

/// Checks every port of every feasible pair against the label map by brute force, independently of
/// `fit::site`: no bone or cartilage voxel within `port_bone_clearance_mm` of the remote centre (distance to the
/// voxel's box), the segment stage's ICS regions (`ics_labels.nii.gz`, built from the rib pairs, not from the fitted
/// curve) within 3 mm of the remote centre that of its own space and no other, the sternum at least
/// `port_sternal_margin_mm` away, and the skin entry on imaged skin (inside the image by 5 mm, background just beyond
/// it). Returns the number of ports checked.
fn check_port_sites(name: &str, out: &Path, plan: &Plan) -> usize {
    let (g, lab) = portplan::nifti::read_labels(&out.join("segment/labels.nii.gz")).unwrap();
    let (_, ics) = portplan::nifti::read_labels(&out.join("segment/ics_labels.nii.gz")).unwrap();
    let cfg = &plan.config;
    let (nk, nj, ni) = lab.dim();
    let mut checked = 0;
    for p in plan.pairs.iter().filter(|p| p.feasible) {
        for port in &p.solution.as_ref().unwrap().ports {
            let at = format!(
                "{name}: pair {}/{} {} port, ICS {} u = {:.3}",
                p.right_ics, p.left_ics, port.arm, port.ics, port.u
            );
            let f = g.lps_to_index(port.position_mm);
            let r = |a: usize| (45.0 / g.spacing[a]).ceil() as i64;
            let (mut bone, mut sternum) = (f64::INFINITY, f64::INFINITY);
            let mut spaces: Vec<u8> = Vec::new();
            let c = [f[0].round() as i64, f[1].round() as i64, f[2].round() as i64];
            for k in (c[2] - r(2)).max(0)..=(c[2] + r(2)).min(nk as i64 - 1) {
                for j in (c[1] - r(1)).max(0)..=(c[1] + r(1)).min(nj as i64 - 1) {
                    for i in (c[0] - r(0)).max(0)..=(c[0] + r(0)).min(ni as i64 - 1) {
                        let l = lab[[k as usize, j as usize, i as usize]];
                        let idx = [i as f64, j as f64, k as f64];
                        let d = (0..3)
                            .map(|a| (((f[a] - idx[a]).abs() - 0.5).max(0.0) * g.spacing[a]).powi(2))
                            .sum::<f64>()
                            .sqrt();
                        let space = ics[[k as usize, j as usize, i as usize]];
                        if space != 0 && d <= 3.0 && !spaces.contains(&space) {
                            spaces.push(space);
                        }
                        if !hard(l) {
                            continue;
                        }
                        bone = bone.min(d);
                        if l == 116 {
                            sternum = sternum.min(d);
                        }
                    }
                }
            }
            assert!(
                bone >= cfg.port_bone_clearance_mm - 1e-9,
                "{at}: bone or cartilage {bone:.2} mm from the remote centre"
            );
            // The site probe measures to the sternum's voxel centres, this to their boxes: half a diagonal apart.
            let half_diagonal = 0.5 * g.spacing.iter().map(|s| s * s).sum::<f64>().sqrt();
            assert!(sternum >= cfg.port_sternal_margin_mm - half_diagonal, "{at}: the sternum {sternum:.1} mm away");
            // Left ICS k is k in the region map (the CABG ports are all on the left).
            assert_eq!(spaces, vec![port.ics], "{at}: ICS regions within 3 mm of the remote centre");
            let site = port.site.as_ref().expect("the plan probes its ports on the label map");
            let e = site.skin_entry.expect("a skin entry");
            let fe = g.lps_to_index(e);
            for a in 0..2 {
                assert!(
                    fe[a].min(g.dims[a] as f64 - 1.0 - fe[a]) * g.spacing[a] >= 5.0,
                    "{at}: skin entry {e:?} at the image's edge"
                );
            }
            let n = port.inward_normal;
            let beyond = g.lps_to_index([e[0] - 2.0 * n[0], e[1] - 2.0 * n[1], e[2] - 2.0 * n[2]]);
            let bl = lab[[beyond[2].round() as usize, beyond[1].round() as usize, beyond[0].round() as usize]];
            assert_eq!(bl, 0, "{at}: 2 mm beyond the skin entry the label is {bl}, not background");
            checked += 1;
        }
    }
    checked
}

#[test]
fn every_feasible_port_on_the_shared_chests_lies_between_its_named_ribs_clear_of_bone_with_imaged_skin() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ct");
    if !data.exists() {
        println!("SKIPPED: ../shared/data/ct not found");
        return;
    }
    for name in ["chest-lungdx-a0001", "chest-rtplan-itkelastix", "wholebody-tcga-de-a4ma"] {
        let out = tempfile::tempdir().unwrap();
        cabg_stage("plan", &data.join(name), out.path());
        let plan: Plan = serde_json::from_slice(&std::fs::read(out.path().join("plan/plan.json")).unwrap()).unwrap();
        assert!(plan.best.is_some(), "{name}: no feasible pair");
        let v = plan.verification.as_ref().unwrap();
        assert!(v.checks.iter().any(|c| c.name == "port_sites" && c.passed), "{name}: {v:?}");
        let n = check_port_sites(name, out.path(), &plan);
        println!("{name}: {n} ports of feasible pairs checked against the label map");
        assert!(n >= 6, "{name}: only {n} ports checked");
    }
}

#[test]
fn windowed_skin_distance_matches_all_edges_on_an_irregular_body() {
    use rand::{Rng, SeedableRng};
    // An ellipse 170 x 120 mm with +-8 mm bumps, the same at every level.
    let radius: Vec<f64> = (0..72)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / 72.0;
            let (ea, eb) = (170.0, 120.0);
            ea * eb / ((eb * a.cos()).powi(2) + (ea * a.sin()).powi(2)).sqrt() + 8.0 * (5.0 * a).sin()
        })
        .collect();
    let mut a = phantom_anatomy();
    for r in &mut a.body.rings {
        r.radius_mm = radius.clone();
    }
    let p = procedure();
    let cfg = p.cabg_plan().cloned().unwrap();
    let robot = portplan::pipeline::plan_robot(&p, &cfg).unwrap();
    let pr = Problem::new(&a, robot.model, &cfg).unwrap();
    let poly: Vec<(f64, f64)> = (0..72)
        .map(|k| {
            let t = std::f64::consts::TAU * k as f64 / 72.0;
            (radius[k] * t.cos(), radius[k] * t.sin())
        })
        .collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut checked = 0;
    for _ in 0..3000 {
        let pt = Point3::new(rng.random_range(-330.0..330.0), rng.random_range(-280.0..280.0), -200.0);
        let rc = a.body.radial_clearance([pt.x, pt.y, pt.z]).unwrap();
        if rc.abs() > 150.0 {
            continue;
        }
        let mut d2 = f64::INFINITY;
        for k in 0..72 {
            let (p0, p1) = (poly[k], poly[(k + 1) % 72]);
            let (ex, ey) = (p1.0 - p0.0, p1.1 - p0.1);
            let u = (((pt.x - p0.0) * ex + (pt.y - p0.1) * ey) / (ex * ex + ey * ey)).clamp(0.0, 1.0);
            d2 = d2.min((p0.0 + ex * u - pt.x).powi(2) + (p0.1 + ey * u - pt.y).powi(2));
        }
        let d = pr.skin_distance_exact(&pt).unwrap();
        assert!((d.abs() - d2.sqrt()).abs() < 1e-9, "{pt:?}: {d} vs {}", d2.sqrt());
        checked += 1;
    }
    assert!(checked > 500);
}

/// The optimiser's skin distance is 3-D: a bulge at another height (a breast below a port, the shoulder above it)
/// counts. On a body whose anterior radius swells by up to 40 mm over a few centimetres of height, the ring distance
/// matches brute force over every edge of every ring, is often well below the in-plane distance, and the distance
/// field the optimiser uses agrees with it within the field's stated bound (and to about a millimetre typically).
#[test]
fn skin_distance_is_three_dimensional_and_the_field_matches_it() {
    use rand::{Rng, SeedableRng};
    use std::f64::consts::TAU;
    let mut a = phantom_anatomy();
    let (z0, z1) = a.body.z_range().unwrap();
    let zc = 0.5 * (z0 + z1);
    for r in &mut a.body.rings {
        let n = r.radius_mm.len();
        for (k, rad) in r.radius_mm.iter_mut().enumerate() {
            let s = (TAU * k as f64 / n as f64).sin();
            if s < 0.0 {
                *rad += 40.0 * (-((r.z - zc) / 25.0).powi(2)).exp() * -s;
            }
        }
    }
    let p = procedure();
    let cfg = p.cabg_plan().cloned().unwrap();
    let robot = portplan::pipeline::plan_robot(&p, &cfg).unwrap();
    let pr = Problem::new(&a, robot.model, &cfg).unwrap();
    let field = pr.skin.as_ref().expect("a skin field");
    let polys: Vec<(f64, Vec<(f64, f64)>)> = a
        .body
        .rings
        .iter()
        .map(|r| {
            let n = r.radius_mm.len();
            let pts = (0..n)
                .map(|k| {
                    let t = TAU * k as f64 / n as f64;
                    (r.centre[0] + r.radius_mm[k] * t.cos(), r.centre[1] + r.radius_mm[k] * t.sin())
                })
                .collect();
            (r.z, pts)
        })
        .collect();
    let inplane2 = |poly: &[(f64, f64)], x: f64, y: f64| {
        let n = poly.len();
        (0..n)
            .map(|k| {
                let (p0, p1) = (poly[k], poly[(k + 1) % n]);
                let (ex, ey) = (p1.0 - p0.0, p1.1 - p0.1);
                let u = (((x - p0.0) * ex + (y - p0.1) * ey) / (ex * ex + ey * ey)).clamp(0.0, 1.0);
                (p0.0 + ex * u - x).powi(2) + (p0.1 + ey * u - y).powi(2)
            })
            .fold(f64::INFINITY, f64::min)
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (mut checked, mut lower_than_plane, mut diffs) = (0, 0, Vec::new());
    for _ in 0..4000 {
        let pt =
            Point3::new(rng.random_range(-300.0..300.0), rng.random_range(-330.0..300.0), rng.random_range(z0..z1));
        let rc = a.body.radial_clearance([pt.x, pt.y, pt.z]).unwrap();
        if !(0.0..150.0).contains(&rc) {
            continue;
        }
        // Every ring at its height, and the polygon interpolated between the two rings around pt.z at pt.z.
        let i = polys.partition_point(|(z, _)| *z <= pt.z).clamp(1, polys.len() - 1);
        let ((za, pa), (zb, pb)) = (&polys[i - 1], &polys[i]);
        let t = ((pt.z - za) / (zb - za)).clamp(0.0, 1.0);
        let interp: Vec<(f64, f64)> =
            pa.iter().zip(pb).map(|(a, b)| (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t)).collect();
        let brute = polys
            .iter()
            .map(|(z, poly)| (z - pt.z).powi(2) + inplane2(poly, pt.x, pt.y))
            .fold(inplane2(&interp, pt.x, pt.y), f64::min)
            .sqrt();
        let exact = pr.skin_distance_exact(&pt).unwrap();
        assert!((exact - brute).abs() < 1e-6, "{pt:?}: rings {exact} vs brute force {brute}");
        // The same-height polygon (the nearest ring) for comparison.
        let own = polys.iter().min_by(|p, q| (p.0 - pt.z).abs().total_cmp(&(q.0 - pt.z).abs())).unwrap();
        if inplane2(&own.1, pt.x, pt.y).sqrt() > exact + 5.0 {
            lower_than_plane += 1;
        }
        let f = field.distance(&pt).unwrap();
        assert!((f - exact).abs() <= field.error_bound_mm(), "{pt:?}: field {f} vs {exact}");
        diffs.push((f - exact).abs());
        checked += 1;
    }
    diffs.sort_by(f64::total_cmp);
    let median = diffs[diffs.len() / 2];
    assert!(checked > 500 && lower_than_plane > 50, "{checked} points, {lower_than_plane} below the in-plane distance");
    assert!(median < 1.0, "median |field - exact| = {median:.2} mm");
    eprintln!("{checked} points: median |field - exact| {median:.2} mm, worst {:.2} mm", diffs[diffs.len() - 1]);
}

/// Ten seeds (each shifts the search grid) on the synthetic scene: the same recommendation, and the top three pairs'
/// best objectives agree within the tie tolerance. (Every pair's spread is printed; on this scene the pair 4/5 has two
/// basins 0.023 apart that the search does not always tell apart, so "every pair" is not asserted: see the README.)
#[test]
fn ten_seeds_give_the_same_recommendation_and_top_optima() {
    let base = procedure().cabg_plan().cloned().unwrap();
    let mut runs = Vec::new();
    for seed in 0..10u64 {
        let mut cfg = base.clone();
        cfg.seed = 1000 + seed;
        let (_, _, plan) = phantom_plan(&cfg);
        assert_eq!(plan.seed, cfg.seed, "the seed is recorded");
        runs.push(plan);
    }
    let objective = |p: &Plan, r: u8, l: u8| {
        p.pairs
            .iter()
            .find(|q| q.right_ics == r && q.left_ics == l)
            .and_then(|q| q.solution.as_ref().filter(|_| q.feasible))
            .map(|s| s.objective)
    };
    let first = &runs[0];
    assert!(first.best.is_some(), "the scene has a feasible plan");
    let mut spans = Vec::new();
    for q in &first.pairs {
        let objs: Vec<Option<f64>> = runs.iter().map(|p| objective(p, q.right_ics, q.left_ics)).collect();
        assert!(
            objs.iter().all(|o| o.is_some() == objs[0].is_some()),
            "pair {}/{} feasible for some seeds only: {objs:?}",
            q.right_ics,
            q.left_ics
        );
        let v: Vec<f64> = objs.into_iter().flatten().collect();
        if let (Some(lo), Some(hi)) = (v.iter().copied().reduce(f64::min), v.iter().copied().reduce(f64::max)) {
            println!("pair {}/{}: {v:.4?}", q.right_ics, q.left_ics);
            if q.rank.is_some_and(|r| r <= 3) {
                assert!(
                    hi - lo <= base.tie_tolerance,
                    "pair {}/{}: best objective over 10 seeds spans {lo:.4}..{hi:.4}",
                    q.right_ics,
                    q.left_ics
                );
            }
            spans.push((q.right_ics, q.left_ics, hi - lo));
        }
    }
    println!("spans {spans:?}");
    let rec = |p: &Plan| {
        let mut v: Vec<(u8, u8)> = p.recommended.iter().map(|&k| (p.pairs[k].right_ics, p.pairs[k].left_ics)).collect();
        v.sort_unstable();
        v
    };
    let top: Vec<(u8, u8)> = runs.iter().map(|p| (p.pairs[0].right_ics, p.pairs[0].left_ics)).collect();
    for p in &runs {
        // The same top pair, or the seed's top pair tied with the first seed's (both recommended).
        let t = (p.pairs[0].right_ics, p.pairs[0].left_ics);
        assert!(
            t == top[0] || (rec(p).contains(&top[0]) && rec(first).contains(&t)),
            "top pairs over the seeds: {top:?}"
        );
    }
}

#[test]
fn pairs_within_the_tie_tolerance_are_all_recommended_and_the_tie_is_said() {
    let mut cfg = procedure().cabg_plan().cloned().unwrap();
    cfg.right_ics = vec![3];
    cfg.left_ics = vec![5, 6];
    cfg.tie_tolerance = 0.0;
    let (_, _, strict) = phantom_plan(&cfg);
    assert_eq!(strict.recommended, vec![0], "no tie at tolerance 0");
    assert!(strict.tie.is_none());
    cfg.tie_tolerance = 1e6;
    let (_, _, loose) = phantom_plan(&cfg);
    let feasible: Vec<usize> = (0..loose.pairs.len()).filter(|&k| loose.pairs[k].feasible).collect();
    assert!(feasible.len() >= 2, "both pairs are feasible on the scene");
    assert_eq!(loose.recommended, feasible);
    assert!(loose.pairs[1].tied_with_best && !loose.pairs[0].tied_with_best);
    let tie = loose.tie.as_deref().unwrap();
    assert!(tie.contains("tied") && tie.contains("left ICS 3 + 5") && tie.contains("left ICS 3 + 6"), "{tie}");
}

#[test]
fn clearance_fields_hold_the_exact_distance_and_the_robot_hash_is_the_files_sha256() {
    use portplan::robot::collision::{min_distance_parry, PosedGeometry};
    let cfg = small_cfg();
    let (a, robot, plan) = phantom_plan(&cfg);
    let s = plan.pairs[0].solution.as_ref().unwrap();
    let pr = Problem::new(&a, robot.model.clone(), &cfg).unwrap();
    let scene = PairScene { problem: &pr, right: a.ics(Side::Left, 3).unwrap(), left: a.ics(Side::Left, 6).unwrap() };
    let (portr, portl) = scene.ports(&s.x);
    let mut exact_min = f64::INFINITY;
    for t in &s.targets {
        let jv = |q: &[f64]| {
            let mut v = portplan::robot::dh::JointVector::zeros();
            q.iter().enumerate().for_each(|(i, x)| v[i] = *x);
            v
        };
        let gr = PosedGeometry::pose(&pr.model, &portr.pose(), &jv(&t.right.q));
        let gl = PosedGeometry::pose(&pr.model, &portl.pose(), &jv(&t.left.q));
        let d = min_distance_parry(&gr, &gl);
        // parry3d is unsigned; the arms never touch in a feasible plan.
        // Within parry3d's own tolerance (it iterates on capsule-capsule pairs to about 1e-6 mm).
        assert!((t.inter_arm_distance_mm - d).abs() < 1e-4, "{} vs parry3d {d}", t.inter_arm_distance_mm);
        assert!(t.inter_arm_distance_smooth_mm <= t.inter_arm_distance_mm + 1e-9);
        exact_min = exact_min.min(d);
    }
    assert!((s.terms.clearance_mm - exact_min).abs() < 1e-4 && (s.indices.clearance_mm - exact_min).abs() < 1e-4);
    assert!(s.terms.clearance_smooth_mm <= s.terms.clearance_mm + 1e-9);
    // sha256sum of the robot file.
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/robots/azimian_davinci.toml");
    let out = std::process::Command::new("sha256sum").arg(&file).output();
    match out {
        Ok(o) if o.status.success() => {
            let want = String::from_utf8_lossy(&o.stdout).split_whitespace().next().unwrap().to_string();
            assert_eq!(plan.robot.toml_sha256, want);
        }
        _ => println!("SKIPPED the sha256sum comparison: sha256sum not available"),
    }
    assert_eq!(plan.robot.toml.as_bytes(), std::fs::read(&file).unwrap().as_slice());
}

/// Ten seeds on a shared series: see [`ten_seeds_on`]; every pair's spread is printed, not asserted (on the real
/// series some pairs have basins further apart than the tie tolerance that not every seed's search finds: README).
fn ten_seeds_recommend_the_same_pair(series: &str, per_pair: Option<f64>) {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ct").join(series);
    if !data.exists() {
        println!("SKIPPED: ../shared/data/ct/{series} not found");
        return;
    }
    ten_seeds_on(series, &data, per_pair);
}

/// Ten seeds on the DICOM series in `data` (fit once through the binary, then the planner in-process): the same
/// recommended pair every time, or the first seed's pair tied with it (both recommended). With `per_pair`, also
/// every pair feasible for all seeds or none, and each pair's best objective within that over the seeds.
fn ten_seeds_on(series: &str, data: &Path, per_pair: Option<f64>) {
    let out = tempfile::tempdir().unwrap();
    cabg_stage("fit", data, out.path());
    let a: Anatomy = serde_json::from_slice(&std::fs::read(out.path().join("fit/anatomy.json")).unwrap()).unwrap();
    let p = procedure();
    let base = p.cabg_plan().cloned().unwrap();
    let robot = portplan::pipeline::plan_robot(&p, &base).unwrap();
    let mut tops = Vec::new();
    let mut objectives: std::collections::BTreeMap<(u8, u8), Vec<Option<f64>>> = Default::default();
    for seed in 1..=10u64 {
        let cfg = PlanConfig { seed, ..base.clone() };
        let plan = cabg::plan(&a, &robot, &cfg, "test").unwrap();
        assert_eq!(plan.seed, seed, "the seed is recorded");
        let b = plan.best.expect("a feasible plan");
        assert!(plan.verification.as_ref().is_some_and(|v| v.passed));
        let rec: Vec<(u8, u8)> =
            plan.recommended.iter().map(|&k| (plan.pairs[k].right_ics, plan.pairs[k].left_ics)).collect();
        tops.push(((plan.pairs[b].right_ics, plan.pairs[b].left_ics), rec));
        for q in &plan.pairs {
            let o = if q.feasible { q.solution.as_ref().map(|s| s.objective) } else { None };
            objectives.entry((q.right_ics, q.left_ics)).or_default().push(o);
        }
    }
    println!("{series}: top pair and recommended pairs per seed: {tops:?}");
    for (k, v) in &objectives {
        let f: Vec<f64> = v.iter().flatten().copied().collect();
        let (lo, hi) = f.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &o| (a.min(o), b.max(o)));
        println!(
            "{series}: pair {}/{} feasible for {} of 10 seeds, best objective {lo:.4}..{hi:.4}",
            k.0,
            k.1,
            f.len()
        );
        if let Some(tol) = per_pair {
            assert!(f.is_empty() || f.len() == v.len(), "{series}: pair {}/{} feasible for some seeds only", k.0, k.1);
            assert!(
                f.is_empty() || hi - lo <= tol,
                "{series}: pair {}/{} spans {lo:.4}..{hi:.4} over 10 seeds",
                k.0,
                k.1
            );
        }
    }
    let first = tops[0].0;
    for (t, rec) in &tops {
        assert!(*t == first || rec.contains(&first), "the recommendation changes with the seed: {tops:?}");
    }
}

/// The project's DICOM phantom (written by the binary, then segmented and fitted like a patient's CT): the issue's
/// full criterion, every pair's best objective within the tie tolerance over ten seeds, and the same recommendation.
#[test]
fn phantom_ten_seeds_give_every_pair_the_same_optimum() {
    let tmp = tempfile::tempdir().unwrap();
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_portplan"))
        .args(["phantom", "--quiet", "--out"])
        .arg(tmp.path().join("phantom"))
        .status()
        .unwrap();
    assert!(status.success(), "portplan phantom failed");
    let tol = procedure().cabg_plan().unwrap().tie_tolerance;
    ten_seeds_on("phantom", &tmp.path().join("phantom/dicom"), Some(tol));
}

/// The shared chest: the same recommendation, and (since the screened starts) every feasible pair's best objective
/// within the tie tolerance over the seeds, the full criterion.
#[test]
fn chest_series_ten_seeds_recommend_the_same_pair_and_agree_on_every_pair() {
    let tol = procedure().cabg_plan().unwrap().tie_tolerance;
    ten_seeds_recommend_the_same_pair("chest-midrc-419639-000082", Some(tol));
}

/// The whole-body series: the same recommendation, and every feasible pair's best objective within the tie tolerance
/// over the seeds (since the skin model's end caps, the refined polish of each basin and the re-aimed starts).
#[test]
fn wholebody_series_ten_seeds_recommend_the_same_pair_and_agree_on_every_pair() {
    let tol = procedure().cabg_plan().unwrap().tie_tolerance;
    ten_seeds_recommend_the_same_pair("wholebody-tcga-de-a4ma", Some(tol));
}

/// lungdx too: its pair 3/7 has a best basin (0.51) close to 4/5's optimum (0.54) that a change to the optimiser's
/// path can make the search miss for some seeds, which changes the recommendation (CHANGELOG: the line search).
#[test]
fn lungdx_series_ten_seeds_recommend_the_same_pair() {
    ten_seeds_recommend_the_same_pair("chest-lungdx-a0001", None);
}

/// rtplan too: pair 4/5 for every seed (3/5, recommended before the optimiser saw the skin's end caps, had its best
/// set-up 0.5 mm from the top cap), and every pair within the tie tolerance: 3/6's and 4/6's optima have the right
/// port at its locus's sternal end and the left near its lateral end, which the search reaches for every seed
/// because it always takes in the loci's ends.
#[test]
fn rtplan_series_ten_seeds_recommend_the_same_pair_and_agree_on_every_pair() {
    let tol = procedure().cabg_plan().unwrap().tie_tolerance;
    ten_seeds_recommend_the_same_pair("chest-rtplan-itkelastix", Some(tol));
}

#[test]
fn ports_stay_on_the_stretch_of_their_space_where_a_port_may_be_cut() {
    // In the synthetic scene the sternal end of every space (u below about 0.05) is nearer the sternum than the
    // 25 mm margin: the locus starts at the first sample beyond it, and the plan's ports stay on it.
    let cfg = small_cfg();
    let (a, robot) = phantom_inputs(&cfg);
    let problem = Problem::new(&a, robot.model.clone(), &cfg).unwrap();
    let curve = a.ics(Side::Left, 3).unwrap();
    let locus = problem.locus(curve).unwrap();
    let first_ok = curve.samples.iter().find(|s| s.site.sternum_distance_mm.unwrap() >= 25.0).unwrap().u;
    assert_eq!(locus.range, Some((first_ok, 1.0)), "{locus:?}");
    assert!(first_ok > 0.0 && first_ok < 0.1);
    assert!(locus.excluded.iter().any(|e| e.contains("from the sternum")), "{locus:?}");
    let plan = cabg::plan(&a, &robot, &cfg, "test").unwrap();
    for pair in plan.pairs.iter().filter(|p| p.feasible) {
        for port in &pair.solution.as_ref().unwrap().ports {
            assert!(port.u >= first_ok - 1e-12, "port at u = {} before the locus starts at {first_ok}", port.u);
        }
    }
    // A space no sample of which passes is not planned, and says why.
    let mut b = phantom_anatomy();
    for s in &mut b.ics.iter_mut().find(|c| c.number == 6).unwrap().samples {
        s.site.rib_below = Some(9);
        s.site.below = "rib 9 at 7.0 mm".into();
    }
    let plan = cabg::plan(&b, &robot, &cfg, "test").unwrap();
    let pair = &plan.pairs[0];
    assert!(!pair.feasible && pair.violated.as_ref().unwrap().contains("no stretch of left ICS 6"), "{pair:?}");
}

#[test]
fn robustness_of_the_best_pairs_is_recorded_and_fragile_means_a_5_mm_shift_fails() {
    let cfg = procedure().cabg_plan().cloned().unwrap();
    let (a, _, plan) = phantom_plan(&cfg);
    let feasible: Vec<&portplan::plan::PairResult> = plan.pairs.iter().filter(|p| p.feasible).collect();
    assert_eq!(plan.robustness.len(), feasible.len().min(3));
    for (r, p) in plan.robustness.iter().zip(&feasible) {
        assert_eq!((r.right_ics, r.left_ics), (p.right_ics, p.left_ics), "best pairs first");
        // 2 ports x (4 shifts + 2 spaces) + 6 LAD shifts.
        assert_eq!(r.outcomes.len(), 18);
        let sol = p.solution.as_ref().unwrap();
        for (arm, port) in sol.ports.iter().enumerate() {
            let len = a.ics(Side::Left, port.ics).unwrap().length_mm;
            // The scene's spaces are arcs of radius 135 mm over 75 degrees.
            assert!((len - 135.0 * 75f64.to_radians()).abs() < 1.0, "{len}");
            let letter = if arm == 0 { "R" } else { "L" };
            for d in [-10.0, -5.0, 5.0, 10.0] {
                let o = r.outcomes.iter().find(|o| o.short == format!("{letter} {d:+.0}")).unwrap();
                let off_curve = !(0.0..=1.0).contains(&(port.u + d / len));
                assert_eq!(o.min_clearance_mm.is_none(), off_curve, "{o:?} (port at u = {})", port.u);
            }
        }
        for o in &r.outcomes {
            if o.feasible {
                assert!(o.min_clearance_mm.unwrap() >= cfg.min_clearance_mm - 1e-6, "{o:?}");
                assert!(o.failed.is_empty(), "{o:?}");
            } else {
                assert!(!o.failed.is_empty(), "an infeasible outcome says why: {o:?}");
            }
        }
        let fragile = r.outcomes.iter().any(|o| o.kind == "port_shift" && o.amount.abs() <= 5.0 && !o.feasible);
        assert_eq!(r.fragile, fragile, "{r:?}");
        assert_eq!(r.summary.contains("FRAGILE"), fragile, "{}", r.summary);
    }
}
