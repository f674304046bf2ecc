//! Conversion of the plan stages' artifacts into the report's [`PlanView`]: the CABG [`Plan`] (`plan.json`) and
//! the abdominal [`AbdominalPlan`]. This is the only place where their schemas meet the report.

use nalgebra::{Point3, Quaternion, Translation3, UnitQuaternion};

use super::view::*;
use crate::plan::abdominal::{AbdominalPlan, Setup};
use crate::plan::{PairResult, Plan};
use crate::robot::collision::PosedGeometry;
use crate::robot::dh::{JointVector, Pose};
use crate::robot::{RobotModel, TargetKind};
use crate::volume::Vec3;

fn role_of(arm: &str) -> String {
    format!("robot's {arm} instrument")
}

/// "2 / 7": the ICS of the robot's right instrument, then of its left (both in the patient's left chest; the
/// charts' axes and the table's header say so).
fn pair_label(p: &PairResult) -> String {
    format!("{} / {}", p.right_ics, p.left_ics)
}

/// "left 3rd ICS, ..." (the ICS curve's own words, the side being the patient's) as "patient's left 3rd ICS, ...".
pub fn patient_side(description: &str) -> String {
    if description.starts_with("left ") || description.starts_with("right ") {
        format!("patient's {description}")
    } else {
        description.to_string()
    }
}

/// The port frame of a recorded port.
fn port_pose(position: [f64; 3], wxyz: [f64; 4]) -> Pose {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]));
    Pose::from_parts(Translation3::new(position[0], position[1], position[2]), q.to_rotation_matrix())
}

/// The CABG plan. With the robot model, the arms' collision capsules are posed at the middle LAD target.
pub fn from_cabg(plan: &Plan, key: &str, robot: Option<&RobotModel>) -> PlanView {
    let best = plan.best.and_then(|b| plan.pairs.get(b));
    let sol = best.and_then(|b| b.solution.as_ref());
    let mut ports = Vec::new();
    let mut paths = Vec::new();
    let mut capsules = Vec::new();
    let mut posed_at = String::new();
    if let Some(s) = sol {
        for p in &s.ports {
            ports.push(PortView {
                role: role_of(&p.arm),
                description: format!("{} ({})", patient_side(&p.description), p.guideline),
                position: p.position_mm,
                skin: p.skin_point_mm,
                ics: Some(p.ics),
                inward: Some(p.inward_normal),
            });
        }
        for (pi, _) in s.ports.iter().enumerate() {
            for t in &plan.targets {
                paths.push(PathView { port: pi, target: t.position_mm });
            }
        }
        // Pose the arms at the middle LAD target (the anastomosis), else the first target.
        let lads: Vec<usize> =
            plan.targets.iter().enumerate().filter(|(_, t)| t.kind == TargetKind::Lad).map(|(i, _)| i).collect();
        let ti = lads.get(lads.len() / 2).copied().unwrap_or(0);
        if let (Some(model), Some(tr)) = (robot, s.targets.get(ti)) {
            let n_lad = lads.iter().position(|&i| i == ti).map(|k| k + 1);
            posed_at = match n_lad {
                Some(k) => format!("LAD target {k} of {}", lads.len()),
                None => format!("target {}", ti + 1),
            };
            for p in &s.ports {
                let arm = if p.arm == "right" { &tr.right } else { &tr.left };
                if !arm.solved {
                    continue;
                }
                let mut q = JointVector::zeros();
                for (k, v) in arm.q.iter().take(q.len()).enumerate() {
                    q[k] = *v;
                }
                let g = PosedGeometry::pose(model, &port_pose(p.position_mm, p.orientation_wxyz), &q);
                for c in g.capsules() {
                    capsules.push(CapsuleView { arm: p.arm.clone(), a: pt(&c.a), b: pt(&c.b), radius_mm: c.radius });
                }
                for sp in g.spheres() {
                    let c = pt(&sp.center);
                    capsules.push(CapsuleView { arm: p.arm.clone(), a: c, b: c, radius_mm: sp.radius });
                }
            }
        }
    }
    // The spread over restarts on the normalised index's scale: idx(U) = (U_worst - U) / (U_worst - U_best).
    let feasible_u: Vec<f64> =
        plan.pairs.iter().filter(|p| p.feasible).filter_map(|p| p.solution.as_ref().map(|s| s.objective)).collect();
    let u_best = feasible_u.iter().copied().fold(f64::INFINITY, f64::min);
    let u_worst = feasible_u.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let idx = |u: f64| if u_worst > u_best { (u_worst - u) / (u_worst - u_best) } else { 1.0 };
    let alpha0 = plan.config.manipulation_angle_deg.to_radians();
    let pairs = plan
        .pairs
        .iter()
        .map(|p| {
            let s = p.solution.as_ref();
            let mut angles = Vec::new();
            if let Some(s) = s {
                let n = s.targets.len().max(1) as f64;
                let mean_manip = s.targets.iter().map(|t| t.manipulation_angle_rad).sum::<f64>() / n;
                angles.push(AngleView {
                    name: "manipulation angle (mean)".into(),
                    value_rad: mean_manip,
                    preferred_rad: [alpha0, alpha0],
                });
                for kind in [TargetKind::Lad, TargetKind::Lima] {
                    let sel: Vec<(&crate::plan::TargetResult, f64)> = s
                        .targets
                        .iter()
                        .zip(&plan.targets)
                        .filter(|(_, r)| r.kind == kind)
                        .map(|(t, r)| (t, r.elevation_preferred_rad))
                        .collect();
                    if sel.is_empty() {
                        continue;
                    }
                    // Per arm, not the mean of both: the two ports sit at different depths, so one instrument
                    // often points down to a target while the other points up, and their mean reads near 0 for
                    // every pair although neither arm is level.
                    let pref = sel[0].1;
                    let target = match kind {
                        TargetKind::Lad => "LAD",
                        TargetKind::Lima => "LIMA",
                    };
                    for (arm, pick) in [
                        ("right", (|t: &crate::plan::TargetResult| t.right.elevation_rad) as fn(&_) -> f64),
                        ("left", |t: &crate::plan::TargetResult| t.left.elevation_rad),
                    ] {
                        let m = sel.iter().map(|(t, _)| pick(t)).sum::<f64>() / sel.len() as f64;
                        angles.push(AngleView {
                            name: format!("elevation at the {target}, robot's {arm} instrument (mean)"),
                            value_rad: m,
                            preferred_rad: [pref, pref],
                        });
                    }
                }
                let defl =
                    s.targets.iter().flat_map(|t| [t.right.deflection_rad, t.left.deflection_rad]).fold(0.0, f64::max);
                let omega = plan.config.max_deflection_deg.to_radians();
                angles.push(AngleView {
                    name: "port deflection (max)".into(),
                    value_rad: defl,
                    preferred_rad: [0.0, omega],
                });
            }
            PairView {
                label: pair_label(p),
                feasible: p.feasible,
                reason: p.violated.clone().unwrap_or_default(),
                index: p.overall_index,
                index_spread: p
                    .spread
                    .as_ref()
                    .filter(|_| p.feasible)
                    .map(|sp| [idx(sp.objective_max), idx(sp.objective_min)]),
                clearance_mm: s.map(|s| s.indices.clearance_mm),
                cgci: s.map(|s| s.indices.cgci),
                objective: s.filter(|_| p.feasible).map(|s| s.objective),
                angles,
            }
        })
        .collect();
    let verification = plan.verification.as_ref().map(|v| VerificationView {
        passed: v.passed,
        failed: v
            .checks
            .iter()
            .filter(|c| !c.passed)
            .map(|c| format!("{}: worst {:.3} against the limit {:.3} ({})", c.name, c.worst, c.limit, c.detail))
            .collect(),
        advice: if v.passed {
            vec![]
        } else {
            vec![
                "Do not place ports from this plan.".into(),
                "Check the LIMA and LAD targets on the CT (3D Slicer, fit/anatomy.mrk.json); correct them and \
                 rerun with --targets FILE.mrk.json."
                    .into(),
                "Or widen the candidate spaces (right_ics, left_ics) or the robot's collision margins in the \
                 procedure file and rerun; the table of candidate pairs shows what limits each pair."
                    .into(),
            ]
        },
        details: v
            .checks
            .iter()
            .map(|c| {
                format!(
                    "{} {}: worst {:.3} against {:.3} ({})",
                    if c.passed { "ok" } else { "FAILED" },
                    c.name,
                    c.worst,
                    c.limit,
                    c.detail
                )
            })
            .collect(),
    });
    PlanView {
        key: key.to_string(),
        seed: Some(plan.seed),
        ports,
        pairs,
        chosen_pair: plan.best,
        min_clearance_mm: plan.config.min_clearance_mm,
        capsules,
        paths,
        posed_at,
        verification,
        abdominal: None,
        numbering_alert: plan.rib_numbering.as_ref().filter(|f| !f.sure).map(|f| f.message.clone()),
        tie: plan.tie.clone(),
        robustness: plan
            .robustness
            .iter()
            .map(|r| RobustnessView {
                label: format!("{} / {}", r.right_ics, r.left_ics),
                summary: r.summary.clone(),
                fragile: r.fragile,
                rows: r
                    .outcomes
                    .iter()
                    .map(|o| RobustRow {
                        perturbation: o.perturbation.clone(),
                        short: o.short.clone(),
                        feasible: o.feasible,
                        kept_setup_feasible: o.kept_setup_feasible,
                        clearance_mm: o.min_clearance_mm,
                        cgci_change: o.cgci_change,
                        // The name of the first violated constraint or failed check ("table_right", "port_sites"),
                        // or the sentence when it is not one.
                        why: o
                            .failed
                            .first()
                            .map(|f| f.split([' ', ':']).next().filter(|w| w.contains('_')).unwrap_or(f).to_string())
                            .unwrap_or_default(),
                    })
                    .collect(),
            })
            .collect(),
        warnings: plan.warnings.clone(),
    }
}

fn pt(p: &Point3<f64>) -> Vec3 {
    [p.x, p.y, p.z]
}

/// "45 mm to the patient's left of and 30 mm caudal to the umbilicus".
fn relative_to_umbilicus(p: Vec3, u: Vec3) -> String {
    let dx = p[0] - u[0];
    let dz = p[2] - u[2];
    let side = if dx >= 0.0 { "left" } else { "right" };
    let vert = if dz >= 0.0 { "cranial" } else { "caudal" };
    format!("{:.0} mm to the patient's {side} and {:.0} mm {vert} of the umbilicus", dx.abs(), dz.abs())
}

fn scheme(s: &Setup) -> SchemeView {
    let e = &s.evaluation;
    SchemeView {
        name: s.name.clone(),
        values: vec![
            ("GDI".into(), e.gdi),
            ("CI (deg)".into(), e.ci_deg),
            ("hand-eye (deg)".into(), e.hand_eye_deg),
            ("instrument (deg)".into(), e.instrument_deg),
        ],
        ports: vec![
            ("left".into(), s.left.port_lps_mm),
            ("right".into(), s.right.port_lps_mm),
            ("endoscope".into(), s.endoscope_port_lps_mm),
        ],
    }
}

/// The abdominal plan (Song et al.): ports of the chosen set-up, the Pareto front, schemes I-III.
pub fn from_abdominal(p: &AbdominalPlan, key: &str) -> PlanView {
    let c = &p.chosen;
    let u = c.endoscope_port_lps_mm;
    let mut ports = Vec::new();
    for (arm, a) in [("left", &c.left), ("right", &c.right)] {
        ports.push(PortView {
            role: format!("robot's {arm} instrument arm"),
            description: relative_to_umbilicus(a.port_lps_mm, u),
            position: a.port_lps_mm,
            skin: Some(a.port_lps_mm),
            ics: None,
            inward: None,
        });
    }
    ports.push(PortView {
        role: "endoscope".into(),
        description: "at the umbilicus".into(),
        position: u,
        skin: Some(u),
        ics: None,
        inward: None,
    });
    let mut paths = Vec::new();
    let mut capsules = Vec::new();
    for (pi, a) in [&c.left, &c.right].iter().enumerate() {
        for j in &a.active {
            paths.push(PathView { port: pi, target: j.target_lps_mm });
        }
        // Link 4 (joint 4 to the RCM) drawn as a capsule of nominal radius: the paper gives no link radii.
        capsules.push(CapsuleView { arm: a.arm.clone(), a: a.joint4_lps_mm, b: a.port_lps_mm, radius_mm: 25.0 });
    }
    if let Some(j) = c.left.active.first() {
        paths.push(PathView { port: 2, target: j.target_lps_mm });
    }
    let mut schemes = vec![SchemeView { name: "chosen set-up".into(), ..scheme(c) }];
    if let Some(sc) = &p.schemes {
        schemes.push(scheme(&sc.scheme_i));
        schemes.push(scheme(&sc.scheme_ii));
        schemes.push(scheme(&sc.scheme_iii));
        for (name, (gdi, ci)) in ["Song Table 5: Scheme I", "Song Table 5: Scheme II", "Song Table 5: Scheme III"]
            .iter()
            .zip(sc.paper_table5)
        {
            schemes.push(SchemeView {
                name: name.to_string(),
                values: vec![
                    ("GDI".into(), gdi),
                    ("CI (deg)".into(), ci),
                    ("hand-eye (deg)".into(), f64::NAN),
                    ("instrument (deg)".into(), f64::NAN),
                ],
                ports: vec![],
            });
        }
    }
    let mut details = vec![format!(
        "chosen set-up ({}) {}: largest constraint value {:.1} mm (<= 0 is satisfied)",
        c.description,
        if c.feasible { "satisfies every constraint" } else { "VIOLATES a constraint" },
        c.evaluation.constraints.iter().copied().fold(f64::NEG_INFINITY, f64::max)
    )];
    let mut all_within = true;
    let mut failed = Vec::new();
    if !c.feasible {
        failed.push(format!(
            "the chosen set-up violates a constraint (largest constraint value {:.1} mm, <= 0 is satisfied)",
            c.evaluation.constraints.iter().copied().fold(f64::NEG_INFINITY, f64::max)
        ));
    }
    for a in [&c.left, &c.right] {
        for j in &a.active {
            all_within &= j.within_limits;
            if !j.within_limits {
                failed.push(format!(
                    "robot's {} arm at the {}: theta5 {:.1} deg, theta6 {:.1} deg, d7 {:.0} mm, outside the joint \
                     limits",
                    a.arm, j.target, j.theta5_deg, j.theta6_deg, j.d7_mm
                ));
            }
            details.push(format!(
                "{} arm at the {}: theta5 {:.1} deg, theta6 {:.1} deg, d7 {:.0} mm, {}",
                a.arm,
                j.target,
                j.theta5_deg,
                j.theta6_deg,
                j.d7_mm,
                if j.within_limits { "within the joint limits" } else { "OUTSIDE the joint limits" }
            ));
        }
    }
    PlanView {
        key: key.to_string(),
        seed: Some(p.seed),
        ports,
        pairs: vec![],
        chosen_pair: None,
        min_clearance_mm: 0.0,
        capsules,
        paths,
        posed_at: "the set-up (link 4 of each arm, nominal 25 mm radius)".into(),
        verification: Some(VerificationView {
            passed: c.feasible && all_within,
            details,
            advice: if failed.is_empty() {
                vec![]
            } else {
                vec![
                    "Do not place ports from this plan.".into(),
                    "The joint limits of the procedure's robot are placeholders (Song et al. give none): check \
                     them against the robot's manual, correct them in the robot file, and rerun."
                        .into(),
                    "Or place the ports by the standard scheme (Schemes I-III in the table below) and check the \
                     reach at the gallbladder and the appendix on the patient."
                        .into(),
                ]
            },
            failed,
        }),
        abdominal: Some(AbdominalView {
            objectives: ["GDI".into(), "CI (deg)".into()],
            minimise: [true, true],
            front: p.front.iter().map(|m| m.objectives).collect(),
            chosen: p.front.get(p.chosen_index).map(|m| m.objectives),
            schemes,
        }),
        numbering_alert: None,
        tie: None,
        robustness: vec![],
        warnings: p.warnings.clone(),
    }
}
