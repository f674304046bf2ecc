//! How robust a recommended CABG set-up is to what happens between the plan and the incision.
//!
//! For the best feasible pairs (`ROBUST_PAIRS`, the recommended one and the next two), the plan is re-checked after
//! each of:
//! - each port moved 5 and 10 mm along its ICS, medially and laterally (u moved by the distance over the curve's
//!   length), as when the incision is placed by palpation;
//! - each port moved one space up and one down at the same u, as when a surgeon miscounts the spaces;
//! - the LAD targets moved 10 mm along each patient axis (left/right, anterior/posterior, head/feet), the size of the
//!   estimate's error on a non-contrast CT.
//!
//! Each perturbation is checked two ways:
//! - **re-posed** (the outcome's main fields): the ports stay where they landed and the arms' base orientations are
//!   optimised again from the plan's (the SQP with both u held), as the team re-docks an arm to a port that is not
//!   where the plan put it. Feasible, the minimum clearance and the CGCI's change from the plan (+ = less
//!   dexterous) are those of that set-up;
//! - **as set up** (`kept_setup_*`): the plan's base orientations kept and only the joints re-solved, which shows
//!   how close to a constraint the plan itself sits (an optimum lies on its active constraints, so this often
//!   fails by a millimetre).
//!
//! A set-up is feasible when every hard constraint holds and the independent verification passes, port sites
//! included (a port moved into cartilage or to a space without imaged skin fails). A port moved beyond the end of
//! its fitted curve, or to a space that was not fitted, cannot be checked and counts as not feasible, saying why.
//!
//! A plan that is not feasible, even re-posed, after some 5 mm port shift is **fragile**: the summary says so, in
//! plan.json and on the report's first page.
//!
//! Deliberately not done: combined perturbations, or the LAD moved along the heart's surface rather than the axes.

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::cabg::{resolve_from, solution, verify_pair, PairScene, Problem};
use super::PairResult;
use crate::fit::{Anatomy, IcsCurve};
use crate::labels::Side;
use crate::robot::eval::TargetKind;

/// How many of the best feasible pairs are assessed.
pub const ROBUST_PAIRS: usize = 3;
/// Port shifts along the ICS, mm (+ = lateral, towards the mid-axillary line).
pub const PORT_SHIFTS_MM: [f64; 4] = [-10.0, -5.0, 5.0, 10.0];
/// The shift a plan must survive not to be fragile, mm.
pub const FRAGILE_SHIFT_MM: f64 = 5.0;
/// The LAD targets' shift, mm.
pub const LAD_SHIFT_MM: f64 = 10.0;

/// One perturbation's outcome.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Outcome {
    /// "port_shift", "ics_change" or "lad_shift".
    pub kind: String,
    /// In words: "right port 5 mm medial along ICS 2", "left port one space up (ICS 4)", "LAD 10 mm to the
    /// patient's left".
    pub perturbation: String,
    /// The same for a chart's axis: "R -5" (the right instrument's port 5 mm medial), "L ICS 6", "LAD ant.".
    pub short: String,
    /// The shift, mm (port shifts: + lateral; ICS changes: the change in space number; LAD: 10).
    pub amount: f64,
    pub feasible: bool,
    /// Why not, in words (the violated constraints and failed checks); empty when feasible.
    pub failed: Vec<String>,
    /// Exact smallest inter-arm distance over the targets, mm (`None` when it could not be evaluated).
    pub min_clearance_mm: Option<f64>,
    /// CGCI after the perturbation (lower is more dexterous) and its change from the plan's (+ = less dexterous).
    pub cgci: Option<f64>,
    pub cgci_change: Option<f64>,
    /// With the plan's base orientations kept (only the joints re-solved): feasible, and why not.
    pub kept_setup_feasible: bool,
    pub kept_setup_failed: Vec<String>,
}

/// The robustness of one pair's plan.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PairRobustness {
    pub right_ics: u8,
    pub left_ics: u8,
    /// The plan's own minimum clearance and CGCI, the reference of every outcome.
    pub clearance_mm: f64,
    pub cgci: f64,
    pub outcomes: Vec<Outcome>,
    /// Not feasible after some port shift of at most [`FRAGILE_SHIFT_MM`].
    pub fragile: bool,
    /// The result in words.
    pub summary: String,
}

/// A perturbation of one pair's plan.
enum Change {
    /// (arm index 0 right / 1 left, mm along the curve).
    Shift(usize, f64),
    /// (arm index, change of the space number).
    Space(usize, i8),
    /// LAD targets moved by this vector, mm.
    Lad(Vector3<f64>, (&'static str, &'static str)),
}

/// Assesses the best [`ROBUST_PAIRS`] feasible pairs of `pairs` (ranked, best first). The pairs' perturbations
/// are re-posed together in one parallel pass (each is independent), then summarised pair by pair.
pub fn assess(problem: &Problem, anatomy: &Anatomy, pairs: &[PairResult]) -> Vec<PairRobustness> {
    let chosen: Vec<(&PairResult, [&IcsCurve; 2])> = pairs
        .iter()
        .filter(|p| p.feasible && p.solution.is_some())
        .take(ROBUST_PAIRS)
        .filter_map(|p| Some((p, [anatomy.ics(Side::Left, p.right_ics)?, anatomy.ics(Side::Left, p.left_ics)?])))
        .collect();
    let changes = changes();
    let jobs: Vec<(usize, usize)> = (0..chosen.len()).flat_map(|i| (0..changes.len()).map(move |c| (i, c))).collect();
    let outcomes: Vec<Outcome> = jobs
        .par_iter()
        .map(|&(i, c)| {
            let (pair, curves) = &chosen[i];
            let sol = pair.solution.as_ref().expect("chosen pairs have a solution");
            outcome(problem, anatomy, *curves, &sol.x, &changes[c], sol.indices.cgci)
        })
        .collect();
    let mut outcomes = outcomes.into_iter();
    chosen.iter().map(|(pair, _)| summarise(pair, outcomes.by_ref().take(changes.len()).collect())).collect()
}

fn arm_letter(a: usize) -> &'static str {
    if a == 0 {
        "R"
    } else {
        "L"
    }
}

fn arm_name(a: usize) -> &'static str {
    if a == 0 {
        "right"
    } else {
        "left"
    }
}

/// The perturbations every assessed pair is re-checked under, in the table's order.
fn changes() -> Vec<Change> {
    let mut changes = Vec::new();
    for a in 0..2 {
        for d in PORT_SHIFTS_MM {
            changes.push(Change::Shift(a, d));
        }
        for dk in [-1i8, 1] {
            changes.push(Change::Space(a, dk));
        }
    }
    for (v, words) in [
        (Vector3::new(LAD_SHIFT_MM, 0.0, 0.0), ("to the patient's left", "left")),
        (Vector3::new(-LAD_SHIFT_MM, 0.0, 0.0), ("to the patient's right", "right")),
        (Vector3::new(0.0, -LAD_SHIFT_MM, 0.0), ("anteriorly", "ant.")),
        (Vector3::new(0.0, LAD_SHIFT_MM, 0.0), ("posteriorly", "post.")),
        (Vector3::new(0.0, 0.0, LAD_SHIFT_MM), ("towards the head", "head")),
        (Vector3::new(0.0, 0.0, -LAD_SHIFT_MM), ("towards the feet", "feet")),
    ] {
        changes.push(Change::Lad(v, words));
    }
    changes
}

/// One pair's robustness from its outcomes (in [`changes`]' order).
fn summarise(pair: &PairResult, outcomes: Vec<Outcome>) -> PairRobustness {
    let sol = pair.solution.as_ref().expect("assessed pairs have a solution");
    let cgci0 = sol.indices.cgci;
    let fragile = outcomes.iter().any(|o| o.kind == "port_shift" && o.amount.abs() <= FRAGILE_SHIFT_MM && !o.feasible);
    let n_ok = outcomes.iter().filter(|o| o.feasible).count();
    let failing: Vec<&str> = outcomes.iter().filter(|o| !o.feasible).map(|o| o.short.as_str()).collect();
    let summary = format!(
        "Left ICS {} + {}: feasible after {n_ok} of {} perturbations{}{}",
        pair.right_ics,
        pair.left_ics,
        outcomes.len(),
        if failing.is_empty() {
            String::new()
        } else {
            format!(" (R/L: the right/left instrument's port, -/+ mm medial/lateral; not after {})", failing.join(", "))
        },
        if fragile {
            format!(". FRAGILE: a port placed {FRAGILE_SHIFT_MM:.0} mm off the plan makes the set-up infeasible")
        } else {
            String::new()
        }
    );
    PairRobustness {
        right_ics: pair.right_ics,
        left_ics: pair.left_ics,
        clearance_mm: sol.indices.clearance_mm,
        cgci: cgci0,
        outcomes,
        fragile,
        summary,
    }
}

fn not_checked(kind: &str, (perturbation, short): (String, String), amount: f64, why: String) -> Outcome {
    Outcome {
        kind: kind.into(),
        perturbation,
        short,
        amount,
        feasible: false,
        failed: vec![why],
        min_clearance_mm: None,
        cgci: None,
        cgci_change: None,
        kept_setup_feasible: false,
        kept_setup_failed: vec![],
    }
}

fn outcome(problem: &Problem, anatomy: &Anatomy, curves: [&IcsCurve; 2], x: &[f64], c: &Change, cgci0: f64) -> Outcome {
    let mut x = x.to_vec();
    let mut curves = curves;
    let shifted;
    let (kind, words, amount, scene_problem) = match *c {
        Change::Shift(a, d) => {
            let words = (
                format!(
                    "{} port {:.0} mm {} along ICS {}",
                    arm_name(a),
                    d.abs(),
                    if d < 0.0 { "medial" } else { "lateral" },
                    curves[a].number
                ),
                format!("{} {d:+.0}", arm_letter(a)),
            );
            let u = x[a] + d / curves[a].length_mm;
            if !(0.0..=1.0).contains(&u) {
                let end = if u < 0.0 { "its sternal end" } else { "its mid-axillary end" };
                return not_checked("port_shift", words, d, format!("beyond {end}: the fitted ICS curve ends there"));
            }
            x[a] = u;
            ("port_shift", words, d, problem)
        }
        Change::Space(a, dk) => {
            let k = curves[a].number as i16 + dk as i16;
            let words = (
                format!(
                    "{} port one space {} (ICS {k}, same position along it)",
                    arm_name(a),
                    if dk < 0 { "up" } else { "down" }
                ),
                format!("{} ICS {k}", arm_letter(a)),
            );
            match (1..=11).contains(&k).then(|| anatomy.ics(Side::Left, k as u8)).flatten() {
                Some(curve) => curves[a] = curve,
                None => return not_checked("ics_change", words, dk as f64, format!("left ICS {k} is not fitted")),
            }
            ("ics_change", words, dk as f64, problem)
        }
        Change::Lad(v, (dir, short)) => {
            let mut p = problem.clone();
            for (t, kind) in p.targets.iter_mut() {
                if *kind == TargetKind::Lad {
                    *t = Point3::from(t.coords + v);
                }
            }
            shifted = p;
            ("lad_shift", (format!("LAD {LAD_SHIFT_MM:.0} mm {dir}"), format!("LAD {short}")), LAD_SHIFT_MM, &shifted)
        }
    };
    let check = |scene: &PairScene, x: &[f64]| {
        let tol = scene.problem.cfg.tol_feasibility;
        let s = solution(scene, x, tol);
        let mut failed: Vec<String> = s
            .constraints
            .iter()
            .filter(|r| r.hard > tol)
            .map(|r| format!("{} violated by {:.3} ({})", r.name, r.hard, r.unit))
            .collect();
        let v = verify_pair(scene, &s);
        failed.extend(v.checks.iter().filter(|c| !c.passed).map(|c| format!("{}: {}", c.name, c.detail)));
        (s.feasible && v.passed, failed, s)
    };
    let kept = PairScene { problem: scene_problem, right: curves[0], left: curves[1] };
    let (kept_ok, kept_failed, _) = check(&kept, &x);
    // Re-posed: the same problem with both ports held where they landed.
    let mut held = scene_problem.clone();
    held.fixed_u = Some([x[0], x[1]]);
    let scene = PairScene { problem: &held, right: curves[0], left: curves[1] };
    // As many iterations as an exchange run's: the start is the plan's own orientation, a step away.
    let xr = resolve_from(&scene, &x, scene_problem.cfg.exchange_iterations);
    let (ok, failed, s) = check(&scene, &xr);
    Outcome {
        kind: kind.into(),
        perturbation: words.0,
        short: words.1,
        amount,
        feasible: ok,
        failed,
        min_clearance_mm: Some(s.indices.clearance_mm),
        cgci: Some(s.indices.cgci),
        cgci_change: Some(s.indices.cgci - cgci0),
        kept_setup_feasible: kept_ok,
        kept_setup_failed: kept_failed,
    }
}
