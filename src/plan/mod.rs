//! plan: choose the ports and arm set-up from the fitted anatomy.
//!
//! For CABG ([`cabg`], after Azimian et al., ICRA 2010, Sections V-VI): every candidate pair of left intercostal
//! spaces (the robot's right instrument in an upper space, its left instrument in a lower one) is optimised over
//! the two curve parameters and the two base quaternions (10 variables) with the crate's SQP
//! ([`crate::optim::sqp`], damped BFGS, dense QP subproblems, the paper's method) from the starts of a
//! structured search ([`search`]) and exchange rounds between pairs that share a space; pairs are ranked by a
//! normalised overall index, pairs within `tie_tolerance` of the best are tied and all recommended, and every
//! feasible pair is re-checked by code that does not use the optimiser's functions ([`cabg::verify`]). The abdominal planner (Song et al. 2020, NSGA-II over the six passive
//! joint angles, GDI and CI, Pareto front, Schemes I-III) is [`abdominal`].
//!
//! What it does not do: choose the endoscope port, plan the set-up (passive) joints, model the arms' motion between
//! targets (only the target configurations are checked), or check collisions outside the scanned body range (the
//! skin model ends there; such parts are reported, not assumed safe).
//!
//! The output, `OUT/plan/plan.json`, is a [`Plan`] (schema version [`PLAN_FORMAT_VERSION`]); its fields are
//! documented on the types below. Units: mm and radians; `_deg` fields are copies for people. Coordinates: LPS.

pub mod abdominal;
pub mod cabg;
pub mod locus;
pub mod robustness;
pub mod search;
pub mod skin;

use serde::{Deserialize, Serialize};

use crate::robot::model::{CollisionSpec, RobotRef};
use crate::robot::TargetKind;

/// Format version of `plan.json`; bump when the schema changes.
pub const PLAN_FORMAT_VERSION: u32 = 8;

/// The `[plan]` section of a CABG procedure file. Every field is documented in `pipelines/cabg.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanConfig {
    /// Seed of the search grid's shift (see [`search`]): the plan is reproducible, and must not depend on it.
    pub seed: u64,
    /// SQP starts per candidate pair: the search's best distinct combinations.
    pub restarts: usize,
    /// Candidate ICS of the robot's right instrument (upper spaces), left hemithorax.
    pub right_ics: Vec<u8>,
    /// Candidate ICS of the robot's left instrument (lower spaces).
    pub left_ics: Vec<u8>,
    /// The instrument arm (both arms use it).
    pub robot: RobotRef,
    /// Unit of the insertion joint in kfp/kfo, mm (the characteristic length; `None` = the model's
    /// `characteristic_length`).
    pub insertion_unit_mm: Option<f64>,
    /// Weights of eq. 7 (CGCI = gamma_fp FPGCI + gamma_fo FOGCI).
    pub gamma_fp: f64,
    pub gamma_fo: f64,
    /// Objective weights w1..w4 (eqs. 13-16), non-negative.
    pub w_cgci: f64,
    pub w_clearance: f64,
    pub w_manipulation: f64,
    pub w_elevation: f64,
    /// C is divided by this to make it dimensionless, mm.
    pub clearance_reference_mm: f64,
    /// Preferred manipulation angle alpha_0, deg.
    pub manipulation_angle_deg: f64,
    /// Preferred elevation beta_0 at the LAD (anastomosis) and LIMA (harvest) targets, deg.
    pub elevation_lad_deg: f64,
    pub elevation_lima_deg: f64,
    /// Omega of eq. 18, deg.
    pub max_deflection_deg: f64,
    /// Minimum inter-arm clearance at every target, mm.
    pub min_clearance_mm: f64,
    /// Arms must stay this far outside the skin, mm.
    pub body_margin_mm: f64,
    /// Extra margin the optimiser keeps from the skin on top of `body_margin_mm`, mm: it covers the gap between the
    /// skin distance field it uses (see [`skin::SkinField`]; capsule axes sampled) and the brute-force distance the
    /// verification measures.
    pub body_buffer_mm: f64,
    /// Least distance from a port's remote centre of motion to bone or cartilage of any kind, mm
    /// ([`crate::fit::site`]).
    pub port_bone_clearance_mm: f64,
    /// Least distance from a port's remote centre of motion to the sternum, mm.
    pub port_sternal_margin_mm: f64,
    /// Cell size of the skin distance field, mm.
    #[serde(default = "default_skin_grid_mm")]
    pub skin_grid_mm: f64,
    /// Beyond the scanned z range the end skin rings are extended as prisms this far (the neck and shoulders, the
    /// abdomen continue), mm; arm points further out (by more than their part's thickness) are not checked against
    /// the body.
    pub body_extend_mm: f64,
    /// ... and this far from the table, mm.
    pub table_margin_mm: f64,
    /// Half the table's width, mm (the table is centred on the body's midline).
    pub table_half_width_mm: f64,
    /// Points sampled along each capsule axis for the body constraint.
    pub body_samples_per_capsule: usize,
    /// Instrument approach at a target, per arm: from that arm's port to the target, tilted by this fraction towards
    /// the tissue (anterior chest wall for the LIMA, the heart for the LAD).
    pub approach_tilt_lima: f64,
    pub approach_tilt_lad: f64,
    /// Temperatures of the smooth max (log-sum-exp) aggregating targets: normalised joint margin, rad, mm.
    pub smooth_margin: f64,
    pub smooth_angle_rad: f64,
    pub smooth_mm: f64,
    /// The search grid (see [`search`]): positions per ICS curve (between the port locus's two ends, which are
    /// searched too), base rolls per position, and the best rolls per arm and position that are combined into pairs.
    pub search_u_samples: usize,
    pub search_roll_samples: usize,
    pub search_orientations: usize,
    /// Rounds of exchange between pairs that share an ICS (and of turning each arm a search step), 0 = none.
    pub exchange_rounds: usize,
    /// SQP iterations of an exchange run (it starts near an optimum).
    pub exchange_iterations: usize,
    /// Pairs whose best objectives differ by at most this are tied: both are named as recommended.
    pub tie_tolerance: f64,
    /// Screening of the search's starts: this many of a pair's best distinct combinations (at least `restarts`)
    /// each get `screen_iterations` SQP iterations, and the `restarts` best of them (the feasible by objective, then
    /// the others by violation) continue to `max_iterations` in all. 0 = no screening: the `restarts` best
    /// combinations run in full.
    #[serde(default)]
    pub screen_starts: usize,
    #[serde(default = "default_screen_iterations")]
    pub screen_iterations: usize,
    /// SQP iterations per start.
    pub max_iterations: usize,
    /// Further SQP iterations for the best feasible start of each of a pair's basins (its quasi-Newton matrix
    /// reset, the smoothing refined by `polish_smoothing`), 0 = none.
    #[serde(default = "default_polish_iterations")]
    pub polish_iterations: usize,
    /// The polish, and every value reported after it, uses the smooth-maximum temperatures (`smooth_margin`,
    /// `smooth_angle_rad`, `smooth_mm`) divided by this (1 = the global phase's).
    #[serde(default = "default_polish_smoothing")]
    pub polish_smoothing: f64,
    /// Fresh starts per basin at the ports of each of a pair's `polish_basins` best basins, the arms aimed anew
    /// ([`search::starts_at_ports`]), each run for `exchange_iterations` before the exchange rounds; 0 = none.
    #[serde(default)]
    pub reaim_starts: usize,
    /// Basins polished (and re-aimed) per pair: its best feasible starts whose ports differ by more than
    /// [`cabg::BASIN_U`] in u from every better one taken.
    #[serde(default = "default_polish_basins")]
    pub polish_basins: usize,
    /// SQP feasibility tolerance (constraint values are in the units above), and stationarity tolerance.
    pub tol_feasibility: f64,
    pub tol_stationarity: f64,
}

impl PlanConfig {
    /// This configuration with the smooth-maximum temperatures divided by `polish_smoothing`: the refined model
    /// the polish solves and every reported value comes from.
    pub fn refined(&self) -> PlanConfig {
        let f = self.polish_smoothing;
        PlanConfig {
            smooth_margin: self.smooth_margin / f,
            smooth_angle_rad: self.smooth_angle_rad / f,
            smooth_mm: self.smooth_mm / f,
            ..self.clone()
        }
    }
}

impl Default for PlanConfig {
    fn default() -> Self {
        PlanConfig {
            seed: 2010,
            restarts: 8,
            right_ics: vec![2, 3, 4],
            left_ics: vec![5, 6, 7],
            robot: RobotRef { file: Some("robots/azimian_davinci.toml".into()), inline: None, collision: None },
            insertion_unit_mm: None,
            gamma_fp: 1.0,
            gamma_fo: 1.0,
            w_cgci: 1.0,
            w_clearance: 1.0,
            w_manipulation: 1.0,
            w_elevation: 1.0,
            clearance_reference_mm: 100.0,
            manipulation_angle_deg: 60.0,
            elevation_lad_deg: 45.0,
            elevation_lima_deg: -20.0,
            max_deflection_deg: 60.0,
            min_clearance_mm: 20.0,
            body_margin_mm: 0.0,
            body_buffer_mm: 5.0,
            port_bone_clearance_mm: 4.0,
            port_sternal_margin_mm: 25.0,
            skin_grid_mm: default_skin_grid_mm(),
            body_extend_mm: 150.0,
            table_margin_mm: 0.0,
            table_half_width_mm: 260.0,
            body_samples_per_capsule: 6,
            approach_tilt_lima: 0.3,
            approach_tilt_lad: 0.4,
            smooth_margin: 0.002,
            smooth_angle_rad: 0.005,
            smooth_mm: 0.5,
            search_u_samples: 7,
            search_roll_samples: 24,
            search_orientations: 6,
            exchange_rounds: 3,
            exchange_iterations: 30,
            screen_starts: 15,
            screen_iterations: default_screen_iterations(),
            tie_tolerance: 0.01,
            max_iterations: 60,
            polish_iterations: default_polish_iterations(),
            polish_smoothing: default_polish_smoothing(),
            polish_basins: default_polish_basins(),
            reaim_starts: 3,
            tol_feasibility: 1e-6,
            tol_stationarity: 1e-4,
        }
    }
}

/// Errors of the plan stage.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("an abdominal procedure is planned by plan::abdominal (Runner::plan_abdominal), not the CABG planner")]
    AbdominalNotHere,
    #[error("the procedure has no [plan] section for a CABG plan")]
    NoPlanSection,
    #[error("the fit stage found no {0} target curve: a CABG plan needs the LIMA and the LAD")]
    MissingTargets(&'static str),
    #[error("no candidate pair: left ICS {missing:?} not fitted (fitted left ICS: {fitted:?})")]
    NoCandidates { missing: Vec<u8>, fitted: Vec<u8> },
    #[error("robot model: {0}")]
    Robot(#[from] crate::robot::ModelError),
    #[error("invalid [plan] setting {field} = {value}: {reason}")]
    Config { field: &'static str, value: String, reason: &'static str },
    #[error("SQP: {0}")]
    Sqp(#[from] crate::optim::sqp::SqpError),
}

/// `plan.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Plan {
    pub format_version: u32,
    pub procedure: String,
    /// The `[plan]` section used (everything needed to rerun it).
    pub config: PlanConfig,
    pub seed: u64,
    pub robot: RobotRecord,
    /// The targets, in the order of every per-target list below.
    pub targets: Vec<TargetRecord>,
    /// Every candidate pair: feasible pairs first, best (lowest objective) first, then infeasible ones.
    pub pairs: Vec<PairResult>,
    /// Index into `pairs` of the chosen pair (always 0 when present), `None` when no pair is feasible.
    pub best: Option<usize>,
    /// Indices into `pairs` of every recommended pair: the best and those tied with it (objective within
    /// `tie_tolerance`), best first. Empty when no pair is feasible.
    #[serde(default)]
    pub recommended: Vec<usize>,
    /// The tie in words, when more than one pair is recommended.
    #[serde(default)]
    pub tie: Option<String>,
    /// The independent re-check of the chosen plan.
    pub verification: Option<Verification>,
    pub solver: SolverRecord,
    /// Sign conventions and normalisations of the objective, in words.
    pub objective_definition: String,
    /// How sure the rib numbers under the chosen ports are; `sure == false` tells the surgeon to count the ribs on
    /// the CT before marking the ports.
    #[serde(default)]
    pub rib_numbering: Option<RibNumberingFlag>,
    /// The best pairs re-checked after the ports move along or across their spaces and the LAD moves
    /// ([`robustness`]), best first.
    #[serde(default)]
    pub robustness: Vec<robustness::PairRobustness>,
    pub warnings: Vec<String>,
}

/// The rib-numbering confidence of the chosen ports' intercostal spaces.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RibNumberingFlag {
    /// The lower confidence of the ribs bounding the two ports' spaces.
    pub confidence: f64,
    /// The threshold (`segment::NUMBERING_SURE_CONFIDENCE`).
    pub threshold: f64,
    pub sure: bool,
    /// What to do and why, in words a surgeon acts on (empty when sure).
    pub message: String,
}

impl RibNumberingFlag {
    /// The flag for ports in the spaces `ics` (each with its confidence and the reason it is low).
    pub fn of(ics: &[(String, f64, &str)]) -> RibNumberingFlag {
        let threshold = crate::segment::NUMBERING_SURE_CONFIDENCE;
        let worst = ics.iter().min_by(|a, b| a.1.total_cmp(&b.1));
        let confidence = worst.map_or(0.0, |w| w.1);
        let sure = confidence >= threshold;
        let message = match worst {
            Some((name, c, why)) if !sure => format!(
                "RIB NUMBERING NOT SURE: count the ribs on the CT before marking the ports. The {name} rests on rib numbers with confidence {c:.2} (below {threshold:.2}): {why}"
            ),
            None => "RIB NUMBERING NOT SURE: no port space to check".into(),
            _ => String::new(),
        };
        RibNumberingFlag { confidence, threshold, sure, message }
    }
}

/// The robot model used, with everything needed to rebuild it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RobotRecord {
    pub name: String,
    pub description: String,
    pub source: String,
    /// Where it was loaded from.
    pub origin: String,
    /// SHA-256 of the robot TOML file's bytes (what `sha256sum` prints for the file; also in the cache key).
    pub toml_sha256: String,
    /// The robot TOML as read.
    pub toml: String,
    /// The procedure's `[plan.robot.collision]` override as JSON, applied on top of the file (`collision` below is
    /// the result).
    #[serde(default)]
    pub collision_override: Option<String>,
    pub joints: Vec<JointRecord>,
    /// Collision geometry after the procedure's overrides.
    pub collision: CollisionSpec,
    /// The characteristic length used for kfp/kfo, mm.
    pub insertion_unit_mm: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JointRecord {
    pub name: String,
    pub role: String,
    pub prismatic: bool,
    /// Limits, rad or mm.
    pub min: f64,
    pub max: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TargetRecord {
    pub kind: TargetKind,
    pub position_mm: [f64; 3],
    /// Preferred elevation here, rad.
    pub elevation_preferred_rad: f64,
}

/// The solver and its settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SolverRecord {
    pub name: String,
    pub options: crate::optim::sqp::SqpOptions,
    pub n_starts: usize,
    pub n_feasible_starts: usize,
    pub total_iterations: usize,
    pub total_objective_evaluations: usize,
    pub total_constraint_evaluations: usize,
}

/// One candidate pair.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PairResult {
    /// ICS of the robot's right and left instruments (patient's left side).
    pub right_ics: u8,
    pub left_ics: u8,
    /// 1 = best; `None` for infeasible pairs.
    pub rank: Option<usize>,
    pub feasible: bool,
    /// Normalised overall index in [0, 1] over the feasible pairs: `(U_worst - U) / (U_worst - U_best)`
    /// (1 = best; 1 when only one pair is feasible); `None` when infeasible.
    pub overall_index: Option<f64>,
    /// For an infeasible pair: the most violated constraint of its least-violating start, with its value.
    pub violated: Option<String>,
    /// The best feasible start (or, when none is feasible, the least violating one).
    pub solution: Option<Solution>,
    pub restarts: Vec<Restart>,
    pub n_feasible_starts: usize,
    /// Whether this pair's best objective is within `tie_tolerance` of the best pair's (then it is recommended too).
    #[serde(default)]
    pub tied_with_best: bool,
    /// Over the feasible starts: objective min/max/std and the range of u_r, u_l (how repeatable the optimum is).
    pub spread: Option<Spread>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Spread {
    pub objective_min: f64,
    pub objective_max: f64,
    pub objective_std: f64,
    pub u_right_range: [f64; 2],
    pub u_left_range: [f64; 2],
    /// Feasible starts whose objective is within 1e-3 (absolute) of the best.
    pub n_at_best: usize,
}

/// One SQP start.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Restart {
    pub index: usize,
    /// The plan's seed (it shifts the search grid that `x0` comes from) and the run's stream, `pair << 32 | index`
    /// (the index counts the search's starts, then the exchange runs).
    pub seed: u64,
    pub stream: u64,
    pub x0: Vec<f64>,
    pub x: Vec<f64>,
    /// SQP status (`Converged`, `MaxIterations`, ...), or the error text; after polishing, the polishing run's.
    pub status: String,
    /// Iterations, polishing included.
    pub iterations: usize,
    /// Iterations of the polishing run (the best feasible start of one of the pair's basins continued with a fresh
    /// BFGS matrix and refined smoothing), 0 if this start was not polished.
    #[serde(default)]
    pub polish_iterations: usize,
    pub objective: f64,
    /// Largest violation of the hard (not smoothed) constraints at `x`, in each constraint's unit.
    pub max_violation: f64,
    pub feasible: bool,
}

/// A solution: variables, ports, joint values, indices and constraints.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Solution {
    /// `[u_r, u_l, Q_r (w, x, y, z), Q_l (w, x, y, z)]` as the optimiser left them (quaternions within the
    /// equality tolerance of unit norm; everything below uses them normalised).
    pub x: Vec<f64>,
    pub objective: f64,
    pub terms: ObjectiveTerms,
    /// Right instrument's port, then the left's.
    pub ports: Vec<PortRecord>,
    pub targets: Vec<TargetResult>,
    pub indices: Indices,
    pub constraints: Vec<ConstraintRecord>,
    pub feasible: bool,
}

/// The objective `U = w1 M' - w2 C' + w3 A + w4 B` and its parts.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ObjectiveTerms {
    /// CGCI (mean of both arms, eq. 7) and M' = CGCI / its isotropic value 3 (gamma_fp + gamma_fo).
    pub cgci: f64,
    pub m_normalised: f64,
    /// C (eq. 9): the exact minimum over the targets of the exact inter-arm distances; its smooth minimum (over the
    /// targets, of the smoothed distances) used in the objective; and C' = smooth C / reference.
    pub clearance_mm: f64,
    pub clearance_smooth_mm: f64,
    pub c_normalised: f64,
    /// A = mean over targets of (alpha - alpha_0)^2, rad^2.
    pub manipulation_sq_dev: f64,
    /// B = mean over targets and arms of (beta - beta_0)^2, rad^2.
    pub elevation_sq_dev: f64,
    /// w1 M', -w2 C', w3 A, w4 B (their sum is the objective).
    pub u1: f64,
    pub u2: f64,
    pub u3: f64,
    pub u4: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PortRecord {
    /// "right" or "left" (the robot's instrument).
    pub arm: String,
    pub ics: u8,
    pub u: f64,
    /// RCM (the ICS curve point at u), LPS mm.
    pub position_mm: [f64; 3],
    /// Base (port frame) orientation, unit quaternion (w, x, y, z), port frame to LPS.
    pub orientation_wxyz: [f64; 4],
    pub inward_normal: [f64; 3],
    /// Where the port's line leaves the skin, if known.
    pub skin_point_mm: Option<[f64; 3]>,
    /// What surrounds the remote centre in the label map ([`crate::fit::site`]), probed at the final position; `None`
    /// when the plan had no label map (a plan from a bare anatomy).
    #[serde(default)]
    pub site: Option<crate::fit::site::PortSite>,
    /// "left 3rd ICS, 1.5 cm medial to the anterior axillary line".
    pub description: String,
    /// Signed distance along the ICS from the guideline line (AAL), mm (+ = lateral); `None` when not crossed.
    pub from_aal_mm: Option<f64>,
    pub from_mcl_mm: Option<f64>,
    /// How the port relates to the surgical guideline (right port on the AAL; left port between the nipple line
    /// (MCL) and the AAL).
    pub guideline: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TargetResult {
    pub kind: TargetKind,
    pub right: ArmResult,
    pub left: ArmResult,
    pub manipulation_angle_rad: f64,
    pub manipulation_angle_deg: f64,
    /// Eq. 8, mm (signed): the exact minimum distance between the two arms' primitives.
    pub inter_arm_distance_mm: f64,
    /// The same, smoothed over the primitive pairs as the optimiser uses it (at most the exact value; up to
    /// `smooth_mm` ln(number of pairs) below it).
    #[serde(default)]
    pub inter_arm_distance_smooth_mm: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ArmResult {
    /// Whether IK found joint values at all.
    pub solved: bool,
    pub within_limits: bool,
    /// Joint values (rad, mm for the insertion).
    pub q: Vec<f64>,
    /// Requested approach (unit, LPS).
    pub approach: [f64; 3],
    pub worst_joint: String,
    pub worst_margin_normalised: f64,
    pub kfp: f64,
    pub kfo: f64,
    pub elevation_rad: f64,
    pub elevation_deg: f64,
    pub deflection_rad: f64,
    pub deflection_deg: f64,
    /// Smallest (radial) skin clearance of the arm's primitives, mm; `None` when no sample was in the scanned range.
    pub body_clearance_mm: Option<f64>,
    /// Samples outside the scanned z range (not checked against the body).
    pub unchecked_samples: usize,
    /// Table top minus the lowest point of the arm, mm.
    pub table_clearance_mm: f64,
    pub tip_error_mm: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Indices {
    pub fpgci_right: f64,
    pub fogci_right: f64,
    pub fpgci_left: f64,
    pub fogci_left: f64,
    pub cgci_right: f64,
    pub cgci_left: f64,
    pub cgci: f64,
    /// C (eq. 9), exact: the smallest inter-arm distance over the targets, mm.
    pub clearance_mm: f64,
}

/// One constraint `h <= 0`: the smoothed value the optimiser saw and the hard value (max over targets).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ConstraintRecord {
    pub name: String,
    /// What `h` measures and in which unit.
    pub unit: String,
    /// The optimiser's (smooth-max) value; >= `hard`.
    pub smooth: f64,
    /// The hard value (max over targets/samples); feasible when <= tolerance.
    pub hard: f64,
    /// `-hard`: how far inside the feasible region.
    pub margin: f64,
    pub satisfied: bool,
}

/// The independent re-check of a plan.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Verification {
    pub passed: bool,
    pub checks: Vec<Check>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Check {
    pub name: String,
    pub passed: bool,
    /// The worst value found and the limit it is compared with.
    pub worst: f64,
    pub limit: f64,
    pub detail: String,
}

fn default_skin_grid_mm() -> f64 {
    3.0
}

fn default_polish_iterations() -> usize {
    100
}

fn default_polish_smoothing() -> f64 {
    4.0
}

fn default_polish_basins() -> usize {
    3
}

fn default_screen_iterations() -> usize {
    10
}

#[cfg(test)]
mod numbering_flag_tests {
    use super::*;

    #[test]
    fn ports_on_unsure_rib_numbers_are_flagged_with_what_to_do() {
        let sure = RibNumberingFlag::of(&[("right port".into(), 0.9, ""), ("left port".into(), 0.8, "")]);
        assert!(sure.sure && sure.message.is_empty() && sure.confidence == 0.8);
        let why = "left rib 5 has confidence 0.45: CONFLICT: rib 12 at the lowest rib level would make level 11 rib 12";
        let f = RibNumberingFlag::of(&[("right port".into(), 0.9, ""), ("left port".into(), 0.45, why)]);
        assert!(!f.sure && f.confidence == 0.45);
        assert!(f.message.contains("count the ribs on the CT before marking the ports"), "{}", f.message);
        assert!(f.message.contains("left port") && f.message.contains(why), "{}", f.message);
        // The threshold is the segment stage's, and a clean count from rib 1 (0.8-0.9) passes it.
        assert_eq!(f.threshold, crate::segment::NUMBERING_SURE_CONFIDENCE);
        assert!(!RibNumberingFlag::of(&[]).sure);
    }
}
