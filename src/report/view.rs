//! What the report shows of a plan, independent of how the plan stage stores it: ports in words and LPS mm, the
//! ranked candidate pairs with their indices, the chosen set-up's arms posed at a target, and (abdominal) the Pareto
//! front and the schemes compared. The plan stages' own types are converted into this in [`super::adapt`], so
//! the drawing code does not change when their schemas do.

use serde::Serialize;

use crate::volume::Vec3;

/// One port of the recommended set-up.
#[derive(Debug, Clone, Serialize)]
pub struct PortView {
    /// Whose port, sides named unambiguously: "robot's right instrument", "endoscope", ...
    pub role: String,
    /// In words, with the patient's side: "patient's left 3rd ICS, 1.5 cm medial to the anterior axillary line".
    pub description: String,
    /// The deep point (the remote centre of motion in the intercostal space; for the abdominal plan the port on
    /// the abdominal wall), LPS mm.
    pub position: Vec3,
    /// The skin incision: where the port's line leaves the skin, LPS mm (None when not known).
    pub skin: Option<Vec3>,
    /// The intercostal space of the port (patient's side in `description`), when it is in one.
    pub ics: Option<u8>,
    /// Inward unit direction of the port (into the body), if known.
    pub inward: Option<Vec3>,
}

/// An angle against its preferred value or range.
#[derive(Debug, Clone, Serialize)]
pub struct AngleView {
    pub name: String,
    pub value_rad: f64,
    /// Preferred range [lo, hi], rad (lo == hi for a single preferred value).
    pub preferred_rad: [f64; 2],
}

/// One candidate pair of ports (one ICS per arm) as the planner ranked it.
#[derive(Debug, Clone, Serialize)]
pub struct PairView {
    /// "L3 / L6" style label.
    pub label: String,
    pub feasible: bool,
    /// Why it is infeasible, in words (empty when feasible).
    pub reason: String,
    /// Normalised overall index (higher is better), its mean over restarts, and the spread [min, max].
    pub index: Option<f64>,
    pub index_spread: Option<[f64; 2]>,
    /// Minimum arm-arm / arm-body clearance over the targets, mm.
    pub clearance_mm: Option<f64>,
    pub cgci: Option<f64>,
    /// The planner's objective at the pair's best start (lower is better), if it has one.
    pub objective: Option<f64>,
    pub angles: Vec<AngleView>,
}

/// A capsule of an arm's collision model, posed (LPS mm).
#[derive(Debug, Clone, Serialize)]
pub struct CapsuleView {
    /// Which arm ("left", "right", "endoscope").
    pub arm: String,
    pub a: Vec3,
    pub b: Vec3,
    pub radius_mm: f64,
}

/// An instrument path: from a port to a target.
#[derive(Debug, Clone, Serialize)]
pub struct PathView {
    /// Index into [`PlanView::ports`].
    pub port: usize,
    pub target: Vec3,
}

/// The verification of the chosen set-up (an independent re-check of reach, clearance and limits).
#[derive(Debug, Clone, Serialize)]
pub struct VerificationView {
    pub passed: bool,
    /// In words, one line per check.
    pub details: Vec<String>,
    /// The failed checks only, each with its values ("right arm at the gallbladder: theta6 95.0 deg, outside
    /// its limits [-90, 90] deg"); empty when passed.
    pub failed: Vec<String>,
    /// What to do when the verification failed, in words (one item each).
    pub advice: Vec<String>,
}

/// One scheme of the abdominal comparison (Song Table 5).
#[derive(Debug, Clone, Serialize)]
pub struct SchemeView {
    pub name: String,
    /// (metric name, value) in the order of the table's columns.
    pub values: Vec<(String, f64)>,
    /// Port positions of the scheme, LPS mm.
    pub ports: Vec<(String, Vec3)>,
}

/// The abdominal procedure's multi-objective result.
#[derive(Debug, Clone, Serialize)]
pub struct AbdominalView {
    /// Names of the two objectives plotted (x, y) and whether each is minimised.
    pub objectives: [String; 2],
    pub minimise: [bool; 2],
    /// The final front, (f_x, f_y).
    pub front: Vec<[f64; 2]>,
    /// The chosen point on the front.
    pub chosen: Option<[f64; 2]>,
    /// The chosen scheme first, then schemes I and II (or whatever the plan compared).
    pub schemes: Vec<SchemeView>,
}

/// How one pair's plan holds up (plan.json `robustness`).
#[derive(Debug, Clone, Serialize)]
pub struct RobustnessView {
    /// "2 / 5".
    pub label: String,
    pub summary: String,
    pub fragile: bool,
    pub rows: Vec<RobustRow>,
}

/// One perturbation of a pair's plan.
#[derive(Debug, Clone, Serialize)]
pub struct RobustRow {
    pub perturbation: String,
    /// Its axis label ("R -5", "L ICS 6", "LAD ant.").
    pub short: String,
    /// Feasible with the arms re-posed at the moved ports; and with the plan's set-up kept.
    pub feasible: bool,
    pub kept_setup_feasible: bool,
    pub clearance_mm: Option<f64>,
    /// CGCI after minus the plan's (+ = less dexterous).
    pub cgci_change: Option<f64>,
    /// The first reason it is not feasible (a constraint or check name), empty when feasible.
    pub why: String,
}

/// Everything the report shows of a plan.
#[derive(Debug, Clone, Serialize)]
pub struct PlanView {
    /// The plan stage's cache key (the configuration hash of the report header).
    pub key: String,
    pub seed: Option<u64>,
    pub ports: Vec<PortView>,
    pub pairs: Vec<PairView>,
    /// Index into `pairs` of the chosen pair.
    pub chosen_pair: Option<usize>,
    /// The acceptable minimum clearance, mm (Azimian: 20 mm).
    pub min_clearance_mm: f64,
    pub capsules: Vec<CapsuleView>,
    pub paths: Vec<PathView>,
    /// Which target the capsules are posed at, in words.
    pub posed_at: String,
    pub verification: Option<VerificationView>,
    pub abdominal: Option<AbdominalView>,
    /// The plan's rib-numbering flag when the ports' rib numbers are not sure (plan.json `rib_numbering`): what to
    /// do and why, for a box on page 1.
    pub numbering_alert: Option<String>,
    /// The plan's tie in words (plan.json `tie`): pairs as good as the chosen one, also recommended.
    pub tie: Option<String>,
    /// The best pairs re-checked after the perturbations of plan.json `robustness`, best first.
    pub robustness: Vec<RobustnessView>,
    pub warnings: Vec<String>,
}

impl PlanView {
    /// Whether the report recommends the ports: there are ports and the independent verification passed.
    pub fn recommended(&self) -> bool {
        !self.ports.is_empty() && self.verification.as_ref().is_some_and(|v| v.passed)
    }

    /// Why the ports are not recommended (None when they are): the failed checks, with their values.
    pub fn not_recommended_because(&self) -> Option<String> {
        if self.recommended() {
            return None;
        }
        Some(match &self.verification {
            _ if self.ports.is_empty() => "no feasible set-up was found".to_string(),
            None => "the plan was not verified".to_string(),
            Some(v) if v.failed.is_empty() => "the verification failed".to_string(),
            Some(v) => format!("verification failed: {}", v.failed.join("; ")),
        })
    }
}

/// Whether there is a plan to show.
#[derive(Debug, Clone)]
pub enum PlanStatus {
    Present(Box<PlanView>),
    /// No plan: why (the stage is absent, failed, or found nothing feasible), in words.
    Absent(String),
}

impl PlanView {
    /// A made-up but self-consistent CABG plan for tests and for developing the figures before a real plan exists.
    pub fn example_cabg(anchor: Vec3) -> PlanView {
        let ports = vec![
            PortView {
                role: "robot's right instrument".into(),
                description: "patient's left 3rd ICS, 1.5 cm medial to the anterior axillary line".into(),
                position: [anchor[0] + 60.0, anchor[1] - 60.0, anchor[2] + 40.0],
                skin: Some([anchor[0] + 62.0, anchor[1] - 85.0, anchor[2] + 40.0]),
                ics: Some(3),
                inward: Some([-0.5, 0.85, -0.1]),
            },
            PortView {
                role: "robot's left instrument".into(),
                description: "patient's left 6th ICS, on the anterior axillary line".into(),
                position: [anchor[0] + 80.0, anchor[1] - 50.0, anchor[2] - 40.0],
                skin: Some([anchor[0] + 90.0, anchor[1] - 70.0, anchor[2] - 40.0]),
                ics: Some(6),
                inward: Some([-0.6, 0.8, 0.1]),
            },
            PortView {
                role: "endoscope".into(),
                description: "patient's left 5th ICS, 2.0 cm medial to the anterior axillary line".into(),
                position: [anchor[0] + 65.0, anchor[1] - 62.0, anchor[2] - 10.0],
                skin: None,
                ics: Some(5),
                inward: Some([-0.55, 0.83, 0.0]),
            },
        ];
        let mut pairs = Vec::new();
        for (n, (a, b)) in [(3, 6), (3, 5), (4, 6), (2, 5), (4, 7), (2, 6), (5, 7), (3, 4)].iter().enumerate() {
            let feasible = n < 6;
            let idx = 0.92 - 0.09 * n as f64;
            pairs.push(PairView {
                label: format!("{a} / {b}"),
                feasible,
                reason: if feasible { String::new() } else { "arms collide at the LAD targets".into() },
                index: feasible.then_some(idx),
                index_spread: feasible.then_some([idx - 0.02 - 0.005 * n as f64, idx + 0.015]),
                clearance_mm: Some(48.0 - 6.0 * n as f64),
                cgci: Some(0.42 - 0.03 * n as f64),
                objective: feasible.then_some(-0.5 + 0.05 * n as f64),
                angles: vec![
                    AngleView {
                        name: "manipulation".into(),
                        value_rad: (55.0 + 4.0 * n as f64).to_radians(),
                        preferred_rad: [45f64.to_radians(), 75f64.to_radians()],
                    },
                    AngleView {
                        name: "elevation".into(),
                        value_rad: (-4.0 - 3.0 * n as f64).to_radians(),
                        preferred_rad: [30f64.to_radians(), 60f64.to_radians()],
                    },
                ],
            });
        }
        let target = [anchor[0] + 10.0, anchor[1] + 10.0, anchor[2] - 20.0];
        let capsules = ports
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let out = p.inward.map(|d| [-d[0], -d[1], -d[2]]).unwrap_or([0.0, -1.0, 0.0]);
                CapsuleView {
                    arm: ["right", "left", "endoscope"][i].into(),
                    a: p.position,
                    b: [p.position[0] + 250.0 * out[0], p.position[1] + 250.0 * out[1], p.position[2] + 250.0 * out[2]],
                    radius_mm: 40.0,
                }
            })
            .collect();
        PlanView {
            key: "example".into(),
            seed: Some(7),
            ports,
            pairs,
            chosen_pair: Some(0),
            min_clearance_mm: 20.0,
            capsules,
            paths: (0..3).map(|port| PathView { port, target }).collect(),
            posed_at: "the middle LAD target".into(),
            verification: Some(VerificationView {
                passed: true,
                details: vec!["every target reached by both arms within joint limits".into()],
                failed: vec![],
                advice: vec![],
            }),
            abdominal: None,
            numbering_alert: None,
            tie: None,
            robustness: vec![],
            warnings: vec![],
        }
    }
}
