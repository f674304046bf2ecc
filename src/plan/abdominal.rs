//! Abdominal plan: Song et al. 2020 (IEEE Access 8:173508, Sections II-C, II-D and III-A), preoperative planning of
//! robot-assisted combined cholecystectomy and appendectomy with NSGA-II.
//!
//! # What it does
//! * **Variables**: the six passive joint angles `x = (theta_l2, theta_l3, theta_l4, theta_r2, theta_r3, theta_r4)`
//!   of the left and right instrument arms, in Table 2's ranges ([`TABLE2_BOUNDS_RAD`]). Joint 1 (the prismatic
//!   column) is not a variable: it lifts the arm until the RCM lies on the pneumoperitoneum (eq. 3 gives the port
//!   height), `d1 = z_port + L4v` with `L4v` the drop of link 4.
//! * **Kinematics** (eqs. 6-7): joint 4 at `P4 = D + a2 (c2, s2) + a3 (c23, s23)`, the RCM at
//!   `P5 = P4 + L4 (-sin theta234, cos theta234)` on the coronal plane, `D` the arm's joint-2 axis. `a2`, `a3` and `L4`
//!   are read from the robot model (Table 1 rows 3-5: `L4 = d5 sqrt2/2`, the coronal projection of link 4, which
//!   is also the joint-5 axis, 45 degrees below the horizontal).
//! * **Constraints** (`g <= 0`, all in mm, [`CONSTRAINT_NAMES`]): each RCM inside its Table 3 rectangle and inside
//!   the pneumoperitoneum's outline (so that eq. 3 has a solution); left-middle and middle-right ports 80-160 mm
//!   apart on the coronal projection (the middle port, the endoscope's, at the umbilicus); the link-4 midpoints
//!   (3-D) at least 350 mm apart, 600 mm between left and right; and reachability ("the end of the instruments
//!   can reach any position in the surgical areas", Section II-C-3): at every sample point the insertion `d7` within
//!   the robot file's joint-7 limits. Without the `d7` minimum, tcv rewards a port right on top of the targets: the
//!   normalised Jacobian tends to the identity as `d7 -> 0` (tcv -> infinity), and Song's gallbladder pokes 15 mm
//!   out of the pneumoperitoneum (the first runs found exactly that). The joint-6 limit is *not* a constraint: the
//!   robot file's +-1.3 rad about the 45-degree joint-5 axis is a placeholder, and Table 4's right-arm set-ups (with
//!   our link lengths) need up to 2.5 rad; the largest angle is reported ([`ArmEval::gamma_max`]).
//! * **Objectives**: `GDI` (eq. 8) = mean of the two arms' `-mean(tcv)` over sample points filling the gallbladder
//!   ellipsoid and the appendix cylinder (a regular grid, [`AbdominalConfig::gdi_grid_step_mm`]); and `CI` (eq. 9,
//!   degrees) = `0.5 h-e + 0.5 ic` over the gallbladder centre and McBurney's point, from the instrument-plane
//!   angles of the directions target -> left port, target -> right port, target -> umbilicus.
//! * **Output** ([`AbdominalPlan`]): the Pareto front, its hypervolume w.r.t. a stated reference point, a chosen plan
//!   (knee or weighted), its ports in LPS on the pneumoperitoneum, the arm set-ups (passive values, joint-4 and
//!   link-4 midpoint positions, the active joints at both centres by the robot module's IK), every constraint's
//!   value, and the paper's comparison of Schemes I-III with our relative improvements beside Table 5's.
//!
//! # tcv in closed form
//! Song's active arm is a pure RCM mechanism (joints 5 and 6 turn about axes through the RCM, joint 7 slides along
//! the shaft). With `s` the unit shaft direction, `d` the RCM-to-tip distance, `gamma` the angle between the
//! joint-5 axis and the shaft and `L` the model's characteristic length, the columns of the normalised Jacobian are
//! mutually orthogonal, with norms `sqrt(1 + (d/L)^2 sin^2 gamma)`, `sqrt(1 + (d/L)^2)` and `1`: those are the
//! singular values. [`tcv_closed_form`] uses this (it is checked against the robot module's DH Jacobian in the
//! tests), so one objective evaluation costs a few hundred square roots.
//!
//! # Decisions (the paper leaves these open)
//! * **Link lengths**: the paper gives none. With the instrument arms' joint-2 axes on the base x-axis at
//!   `D_i = 188 mm` (Section III; the endoscope's at `D_e = 358 mm`), `a2 = 660`, `a3 = 280`, `L4 = 435 mm` put all ten
//!   Pareto solutions of Table 4 inside Table 3's port areas, 80-160 mm from the umbilicus, with their left/right
//!   link-4 midpoints >= 600 mm apart (smallest margin 1.2 mm; fitted by maximising that margin, then rounded).
//!   That fit is impossible with eq. 5's printed `AP_x = T_x + 2S/3` (a 40 mm wide port band: infeasible by >= 4 mm
//!   for every symmetric base layout), one more reason for reading it as `U_x + 2S/3` (see `fit::abdomen`).
//! * **Endoscope arm**: not a variable; its RCM is the umbilicus and its link 4 lies in the sagittal plane pointing
//!   back to the base, 45 degrees up, with coronal length `endoscope_link4_mm` (700 mm by default: with 435 mm, as
//!   the instrument arms, Table 4's solutions would violate the 350 mm rule by up to 61 mm; 700 mm satisfies it
//!   with 38 mm margin). Only its link-4 midpoint enters (the 350 mm rule).
//! * **Frames**: everything is computed in Song's robot base frame (x feet-ward, y to the patient's left, z up, the
//!   coronal plane z = 0 through the pneumoperitoneum's centre) and reported in LPS. For Song's model the base is the
//!   LPS origin; for a CT model it is put on the midline at the height of the pneumoperitoneum centre (the back),
//!   `base_to_umbilicus_mm` cephalad of the umbilicus (`P + 0.382 H` of the typical patient).
//! * **CI targets**: the gallbladder centre `T` and McBurney's point `AP` (the appendix cylinder's base centre), as
//!   in eq. 9 ("the center point of the gall bladder and the appendix"); the endoscope points from the umbilicus.
//! * **Scheme I** (the surgeon's set-up): the paper gives no numbers. Ports: each instrument port 120 mm (the middle
//!   of the 80-160 mm band) from the umbilicus, towards its port rectangle's centre. Arms: "radial from the surgical
//!   areas" (Section II-C-3): link 4 heads away from the midpoint of the two area centres through the port, or the
//!   feasible heading closest to that. **Scheme II**: the same ports, the headings (the one remaining degree of
//!   freedom per arm once the port is fixed) chosen to minimise GDI subject to every constraint (a fine scan).
//!   **Scheme III**: the chosen plan if it beats Schemes I and II in both objectives, else the knee of the part of the
//!   front that does (the paper, too, picked its Scheme III from the front by judgement). Schemes I and II also join
//!   NSGA-II's first generation ([`AbdominalConfig::seed_with_schemes`]): the feasible set is tiny (1 in 400 000
//!   uniform samples of Table 2's box), and without them the front misses its low-CI end.
//! * **Hypervolume**: exact 2-D, in (GDI, CI in degrees) units, w.r.t. [`AbdominalConfig::hv_reference`]
//!   (default `(-3, 20 deg)`, worse than every scheme in the paper). When some front point is not better than that
//!   reference in both objectives (a CT-derived patient), the front's nadir plus 10 % of its span is used instead,
//!   recorded in the plan's `hv_reference`, with a warning.
//!
//! # What we found against the paper (typical patient, defaults, seed 1)
//! * Table 4's ten solutions evaluated with our reconstruction satisfy the rectangles, spacings and link-4 rules, but
//!   put the right port 1-6 mm outside the pneumoperitoneum's outline and 46-49 mm from the nearest gallbladder
//!   sample; their CI is 62-72 degrees (paper: 2.4-7.2) and GDI -8.3 to -9.4 (paper: -4.4 to -4.7). So the link
//!   lengths reproduce the paper's feasibility, not its port positions: the paper's ports are not recoverable from
//!   its text.
//! * Schemes I / II / III: GDI -7.270 / -7.273 / -8.102, CI 10.83 / 10.83 / 4.36 deg: GDI -11.4 % against both,
//!   CI -59.8 % (paper: -7.96 %, -3.77 %, -69.39 %). Our II barely improves on I: with the port fixed each arm has
//!   one free heading, and Table 2's ranges leave only a narrow band of it.
//! * GDI is dominated by the right arm (about -12 vs -4 for the left): tcv grows as the port nears the targets, and
//!   Song's gallbladder sits right under the right port area.
//!
//! # Deliberately not here
//! Collision checks beyond the link-4 midpoint rule (the paper's non-collision constraint is exactly that rule), the
//! endoscope's field of view, active joint limits inside the optimisation (the paper has none; the chosen plan's
//! active joints at the two centres are reported with their limit margins), patient-specific wounds to avoid, the
//! CLI and `plan.json` writing (the plan stage's runner puts [`AbdominalPlan`] under `abdominal`).

use std::f64::consts::{FRAC_PI_2, PI};
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::fit::abdomen::AbdomenModel;
use crate::optim::nsga2::{self, MultiObjectiveProblem, Nsga2Error, Nsga2Options};
use crate::robot::{ik, indices, JointKind, JointVector, ModelError, RobotModel};
use crate::volume::{dot, norm, sub};

/// Table 2: bounds of `(theta_l2, theta_l3, theta_l4, theta_r2, theta_r3, theta_r4)`, rad.
pub const TABLE2_BOUNDS_RAD: [(f64, f64); 6] =
    [(0.0, FRAC_PI_2), (-FRAC_PI_2, 0.0), (-PI, -FRAC_PI_2), (-FRAC_PI_2, 0.0), (0.0, FRAC_PI_2), (-FRAC_PI_2, 0.0)];

/// Names of the constraint values `g` (all mm, feasible `<= 0`), in order.
pub const CONSTRAINT_NAMES: [&str; 21] = [
    "left RCM x >= T_x (port area, Table 3)",
    "left RCM x <= AP_x",
    "left RCM y >= 0",
    "left RCM y <= W/3",
    "right RCM x >= T_x",
    "right RCM x <= AP_x",
    "right RCM y >= -W/2",
    "right RCM y <= -W/4",
    "left RCM inside the pneumoperitoneum outline",
    "right RCM inside the pneumoperitoneum outline",
    "left-middle port distance >= min",
    "left-middle port distance <= max",
    "middle-right port distance >= min",
    "middle-right port distance <= max",
    "link-4 midpoints left-endoscope >= min",
    "link-4 midpoints right-endoscope >= min",
    "link-4 midpoints left-right >= min (left-right)",
    "left insertion d7 >= its minimum at every sample point",
    "left insertion d7 <= its maximum at every sample point",
    "right insertion d7 >= its minimum at every sample point",
    "right insertion d7 <= its maximum at every sample point",
];

/// Table 5 of the paper (comparative simulations): GDI and CI (degrees) of Schemes I, II, III.
pub const PAPER_TABLE5: [(f64, f64); 3] = [(-4.158, 9.339), (-4.326, 9.339), (-4.489, 2.859)];

/// How the plan is chosen from the front.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ChoiceRule {
    /// The knee: after min-max normalisation, the front point farthest from the line through the two extremes.
    #[default]
    Knee,
    /// The minimum of `w_gdi GDI~ + w_ci CI~` over the min-max normalised front.
    Weighted,
}

/// `[plan.abdominal]` of a procedure file. Every field has the documented default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AbdominalConfig {
    /// NSGA-II population size (even, >= 4). Default 100.
    pub population: usize,
    /// NSGA-II generations. Default 250.
    pub generations: usize,
    /// Random seed (the result is a function of it). Default 1.
    pub seed: u64,
    /// Adjacent ports (left-middle, middle-right) at least this far apart on the coronal projection. Default 80 mm.
    pub port_spacing_min_mm: f64,
    /// ... and at most this far. Default 160 mm.
    pub port_spacing_max_mm: f64,
    /// Link-4 midpoints (3-D) at least this far apart. Default 350 mm.
    pub link4_min_spacing_mm: f64,
    /// Link-4 midpoints of the left and right arms at least this far apart. Default 600 mm.
    pub link4_left_right_min_spacing_mm: f64,
    /// Robot model file, relative to the procedure file's directory. Default `robots/song_7dof.toml`.
    pub robot: PathBuf,
    /// D_i: the instrument arms' joint-2 axes lie this far along the base x-axis. Default 188 mm.
    pub instrument_base_offset_mm: f64,
    /// D_e: the endoscope arm's joint-2 axis. Default 358 mm.
    pub endoscope_base_offset_mm: f64,
    /// Coronal length of the endoscope arm's link 4 (its midpoint enters the 350 mm rule). Default 700 mm.
    pub endoscope_link4_mm: f64,
    /// Spacing of the regular grid of GDI sample points inside the two surgical areas. Default 10 mm.
    pub gdi_grid_step_mm: f64,
    /// Ideal manipulation angle psi_m. Default 60 degrees.
    pub psi_m_deg: f64,
    /// lambda_1 of eq. 9 (hand-eye). Default 0.5.
    pub lambda_hand_eye: f64,
    /// lambda_2 of eq. 9 (instrument). Default 0.5.
    pub lambda_instrument: f64,
    /// Which front point becomes the plan. Default knee.
    pub choice: ChoiceRule,
    /// Weights `[w_gdi, w_ci]` of the weighted choice (on min-max normalised objectives). Default [0.5, 0.5].
    pub weights: [f64; 2],
    /// Hypervolume reference point `[GDI, CI_deg]`. Default [-3.0, 20.0] (worse than every scheme of the paper).
    pub hv_reference: [f64; 2],
    /// For CT models: the robot base lies this far cephalad of the umbilicus (Song's `P + 0.382 H`). Default 1207.4 mm.
    pub base_to_umbilicus_mm: f64,
    /// Compute Schemes I-III. Default true.
    pub schemes: bool,
    /// Heading step of the Scheme I/II scans. Default 0.25 degrees.
    pub scheme_scan_step_deg: f64,
    /// Evaluate with rayon (identical results either way). Default true.
    pub parallel: bool,
    /// Put Schemes I and II into NSGA-II's first generation (the other members stay uniform random). Default true:
    /// the feasible set is tiny (1 in 400 000 uniform samples) and without them the front misses the low-CI end.
    pub seed_with_schemes: bool,
}

impl Default for AbdominalConfig {
    fn default() -> Self {
        AbdominalConfig {
            population: 100,
            generations: 250,
            seed: 1,
            port_spacing_min_mm: 80.0,
            port_spacing_max_mm: 160.0,
            link4_min_spacing_mm: 350.0,
            link4_left_right_min_spacing_mm: 600.0,
            robot: PathBuf::from("robots/song_7dof.toml"),
            instrument_base_offset_mm: 188.0,
            endoscope_base_offset_mm: 358.0,
            endoscope_link4_mm: 700.0,
            gdi_grid_step_mm: 10.0,
            psi_m_deg: indices::SONG_PSI_M_DEG,
            lambda_hand_eye: 0.5,
            lambda_instrument: 0.5,
            choice: ChoiceRule::Knee,
            weights: [0.5, 0.5],
            hv_reference: [-3.0, 20.0],
            base_to_umbilicus_mm: 558.0 + 0.382 * 1700.0,
            schemes: true,
            scheme_scan_step_deg: 0.25,
            parallel: true,
            seed_with_schemes: true,
        }
    }
}

impl AbdominalConfig {
    /// The `[plan.abdominal]` table of a parsed procedure (defaults when absent).
    pub fn from_procedure(p: &crate::procedure::Procedure) -> Result<Self, AbdominalError> {
        // `Procedure::parse` has read `[plan.abdominal]` (unknown keys are errors there); absent: the defaults.
        let cfg = p.abdominal_plan().ok_or(AbdominalError::NotAbdominal)?.clone();
        cfg.validate()?;
        Ok(cfg)
    }

    /// Loads the robot model named by [`Self::robot`], relative to `procedure_dir`.
    pub fn load_robot(&self, procedure_dir: &Path) -> Result<RobotModel, AbdominalError> {
        Ok(RobotModel::from_toml_file(&procedure_dir.join(&self.robot))?)
    }

    /// Checks the numbers.
    pub fn validate(&self) -> Result<(), AbdominalError> {
        let bad = |field: &str, reason: String| Err(AbdominalError::Config { field: field.into(), reason });
        if self.population < 4 || !self.population.is_multiple_of(2) {
            return bad("population", format!("{} must be even and >= 4", self.population));
        }
        if !(self.port_spacing_min_mm >= 0.0 && self.port_spacing_min_mm < self.port_spacing_max_mm) {
            return bad(
                "port_spacing_min_mm",
                format!("need 0 <= min ({}) < max ({})", self.port_spacing_min_mm, self.port_spacing_max_mm),
            );
        }
        for (f, v) in [
            ("gdi_grid_step_mm", self.gdi_grid_step_mm),
            ("scheme_scan_step_deg", self.scheme_scan_step_deg),
            ("endoscope_link4_mm", self.endoscope_link4_mm),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(f, format!("{v} must be > 0"));
            }
        }
        if self.weights.iter().any(|w| !(w.is_finite() && *w >= 0.0)) || self.weights.iter().sum::<f64>() <= 0.0 {
            return bad("weights", format!("{:?} must be non-negative, not both 0", self.weights));
        }
        Ok(())
    }
}

/// Errors of the abdominal plan.
#[derive(Debug, thiserror::Error)]
pub enum AbdominalError {
    #[error("robot model: {0}")]
    Robot(#[from] ModelError),
    #[error("robot model {name}: {reason}")]
    RobotShape { name: String, reason: String },
    #[error("[plan.abdominal] {field}: {reason}")]
    Config { field: String, reason: String },
    #[error("the procedure is not an abdominal one: it has no [plan.abdominal] settings")]
    NotAbdominal,
    #[error("abdomen model: {0}")]
    Model(String),
    #[error("NSGA-II: {0}")]
    Optimiser(#[from] Nsga2Error),
    #[error("no feasible set-up found in {evaluations} evaluations (smallest total violation {min_violation:.3} mm)")]
    NoFeasible { evaluations: usize, min_violation: f64 },
}

/// Song's robot base frame vs LPS: `r = (-(z - b_z), x - b_x, -(y - b_y))` with `b` the base in LPS.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BaseFrame {
    /// The robot base origin in LPS, mm.
    pub origin_lps_mm: [f64; 3],
}

impl BaseFrame {
    /// LPS -> robot base frame.
    pub fn to_robot(&self, p: [f64; 3]) -> [f64; 3] {
        let b = self.origin_lps_mm;
        [-(p[2] - b[2]), p[0] - b[0], -(p[1] - b[1])]
    }
    /// Robot base frame -> LPS.
    pub fn to_lps(&self, r: [f64; 3]) -> [f64; 3] {
        let b = self.origin_lps_mm;
        [b[0] + r[1], b[1] - r[2], b[2] - r[0]]
    }
}

/// Song's tcv of the RCM arm at one tip point: `d` the RCM-to-tip distance, `sin_gamma` the sine of the angle between
/// the joint-5 axis and the shaft, `l` the characteristic length (see the module docs).
#[inline]
pub fn tcv_closed_form(d: f64, sin_gamma: f64, l: f64) -> f64 {
    let r2 = (d / l).powi(2);
    let s = [1.0, (1.0 + r2 * sin_gamma * sin_gamma).sqrt(), (1.0 + r2).sqrt()];
    let mu = (s[0] + s[1] + s[2]) / 3.0;
    let var = s.iter().map(|v| (v - mu) * (v - mu)).sum::<f64>() / 3.0;
    let sigma = var.sqrt();
    if sigma <= 1e-12 * mu {
        return f64::INFINITY;
    }
    (mu + 1.0) / sigma
}

/// One instrument arm's passive set-up (robot base frame, mm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArmState {
    /// theta2, theta3, theta4, rad.
    pub theta_rad: [f64; 3],
    /// Joint-2 axis on the coronal plane.
    pub joint2_mm: [f64; 2],
    /// Joint 4 (3-D; its height is the port height plus the drop of link 4).
    pub joint4_mm: [f64; 3],
    /// The RCM (= the port): eq. 7 on the coronal plane, eq. 3 for the height.
    pub rcm_mm: [f64; 3],
    /// Midpoint of link 4 (joint 4 to the RCM).
    pub link4_midpoint_mm: [f64; 3],
    /// Unit joint-5 axis, from joint 4 through the RCM into the body.
    pub joint5_axis: [f64; 3],
    /// `((x - Ux)/a)^2 + (y/b)^2` of the RCM (<= 1: on the pneumoperitoneum's outline).
    pub outline_level: f64,
    /// Prismatic joint 1 that puts the RCM on the pneumoperitoneum, `rcm_z + drop`.
    pub d1_mm: f64,
}

/// One arm's GDI and reach over the sample points.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArmEval {
    pub gdi: f64,
    /// Smallest and largest RCM-to-sample distance (the insertion d7), mm.
    pub d_min: f64,
    pub d_max: f64,
    /// Largest angle between the joint-5 axis and the shaft (= |theta6|), rad.
    pub gamma_max: f64,
}

/// The precomputed problem (serialisable, so that other implementations can solve the very same problem:
/// `bench/pymoo_song.py` reads it).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Geometry {
    pub a2: f64,
    pub a3: f64,
    /// Coronal length of link 4 (eq. 7's L4).
    pub l4: f64,
    /// Drop of link 4 from joint 4 to the RCM.
    pub drop: f64,
    pub base_left: [f64; 2],
    pub base_right: [f64; 2],
    pub umbilicus: [f64; 3],
    pub endoscope_link4_midpoint: [f64; 3],
    pub ell_centre: [f64; 3],
    pub ell_semi: [f64; 3],
    /// `[[x_min, x_max], [y_min, y_max]]`, robot frame.
    pub rect_left: [[f64; 2]; 2],
    pub rect_right: [[f64; 2]; 2],
    /// GDI sample points (gallbladder first, then appendix), robot frame.
    pub samples: Vec<[f64; 3]>,
    pub n_gallbladder_samples: usize,
    /// Gallbladder centre, McBurney's point (robot frame).
    pub centres: [[f64; 3]; 2],
    pub characteristic_length: f64,
    pub frame: BaseFrame,
    pub spacing: [f64; 2],
    pub link4_min: f64,
    pub link4_lr_min: f64,
    pub psi_m: f64,
    pub lambda: [f64; 2],
    /// Joint-7 limits (mm) and the joint-6 limit (rad) from the robot file.
    pub d7_range: [f64; 2],
    pub theta6_max: f64,
}

fn dist2d(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Per-evaluation result (rad inside; `_deg` copies for the output).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// Objective 1: mean of the two arms' GDI.
    pub gdi: f64,
    pub gdi_left: f64,
    pub gdi_right: f64,
    /// Objective 2: CI, degrees.
    pub ci_deg: f64,
    pub hand_eye_deg: f64,
    pub instrument_deg: f64,
    /// Instrument-plane angles `[phi_m, phi_l, phi_r]` (degrees) at the gallbladder centre and McBurney's point.
    pub angles_deg: [[f64; 3]; 2],
    /// Constraint values `g` (mm, feasible `<= 0`), in [`CONSTRAINT_NAMES`] order.
    pub constraints: Vec<f64>,
    /// Total violation `sum max(0, g)`, mm.
    pub violation: f64,
    /// Reach of each arm over the sample points.
    pub reach_left: ArmEval,
    pub reach_right: ArmEval,
}

impl Geometry {
    /// Precomputes the problem for a model, a robot and a config.
    pub fn new(model: &AbdomenModel, robot: &RobotModel, cfg: &AbdominalConfig) -> Result<Self, AbdominalError> {
        cfg.validate()?;
        let shape = |reason: String| AbdominalError::RobotShape { name: robot.name.clone(), reason };
        let kinds: Vec<JointKind> = robot.passive.iter().map(|(j, _)| j.kind).collect();
        if kinds != [JointKind::Prismatic, JointKind::Revolute, JointKind::Revolute, JointKind::Revolute] {
            return Err(shape(format!("needs Song's passive joints (prismatic, 3 revolute), has {kinds:?}")));
        }
        let rows = &robot.passive_rows;
        if rows.iter().any(|r| r.alpha.abs() > 1e-12 || r.theta.abs() > 1e-12 || r.offset.abs() > 1e-12)
            || rows[0].a.abs() > 1e-12
            || rows[1].a.abs() > 1e-12
        {
            return Err(shape("passive rows must be Table 1's (alpha = 0, a0 = a1 = 0, no offsets)".into()));
        }
        let r = robot.rcm_in_active_base_mm;
        if r.x.abs() > 1e-9 || r.y <= 0.0 || r.z >= 0.0 {
            return Err(shape(format!("RCM in frame 4 must be (0, +L4, -drop), is {:?}", r.as_slice())));
        }
        if robot.dof() != 3 {
            return Err(shape(format!("needs 3 active joints, has {}", robot.dof())));
        }
        let frame = if model.frame.starts_with("robot base") {
            BaseFrame { origin_lps_mm: [0.0; 3] }
        } else {
            let u = model.umbilicus;
            BaseFrame { origin_lps_mm: [u[0], model.pneumoperitoneum.centre[1], u[2] + cfg.base_to_umbilicus_mm] }
        };
        let e = &model.pneumoperitoneum;
        let ell_centre = frame.to_robot(e.centre);
        let s = e.semi_axes;
        let ell_semi = [s[2], s[0], s[1]];
        if s.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(AbdominalError::Model(format!("pneumoperitoneum semi-axes {s:?} must be > 0")));
        }
        let rect = |r: [[f64; 2]; 2]| {
            // LPS x range -> robot y; LPS z range -> robot x (negated).
            let (x0, x1) = (-r[1][1] + frame.origin_lps_mm[2], -r[1][0] + frame.origin_lps_mm[2]);
            let (y0, y1) = (r[0][0] - frame.origin_lps_mm[0], r[0][1] - frame.origin_lps_mm[0]);
            [[x0.min(x1), x0.max(x1)], [y0.min(y1), y0.max(y1)]]
        };
        let umbilicus = frame.to_robot(model.umbilicus);
        let le = cfg.endoscope_link4_mm;
        let endoscope_link4_midpoint = [umbilicus[0] - 0.5 * le, umbilicus[1], umbilicus[2] + 0.5 * le];
        // GDI samples: a regular grid through each area's centre.
        let h = cfg.gdi_grid_step_mm;
        let mut samples = Vec::new();
        let g = &model.gallbladder;
        let n = |a: f64| (a / h).floor() as i64;
        for i in -n(g.semi_axes[0])..=n(g.semi_axes[0]) {
            for j in -n(g.semi_axes[1])..=n(g.semi_axes[1]) {
                for k in -n(g.semi_axes[2])..=n(g.semi_axes[2]) {
                    // Membership on the local offsets, so that boundary points do not depend on round-off.
                    let o = [i as f64 * h, j as f64 * h, k as f64 * h];
                    let level: f64 = (0..3).map(|a| (o[a] / g.semi_axes[a]).powi(2)).sum();
                    if level <= 1.0 + 1e-9 {
                        samples.push(frame.to_robot([g.centre[0] + o[0], g.centre[1] + o[1], g.centre[2] + o[2]]));
                    }
                }
            }
        }
        let n_gb = samples.len();
        let c = &model.appendix;
        let nh = (c.height_mm / h).floor() as i64;
        for i in -n(c.radius_mm)..=n(c.radius_mm) {
            for k in -n(c.radius_mm)..=n(c.radius_mm) {
                for j in 0..=nh {
                    // Layers at h/2, 3h/2, ... inside [0, height] (the base plane itself is the coronal plane).
                    let up = (j as f64 + 0.5) * h;
                    if up > c.height_mm {
                        continue;
                    }
                    let (ox, oz) = (i as f64 * h, k as f64 * h);
                    if ox * ox + oz * oz <= c.radius_mm * c.radius_mm * (1.0 + 1e-9) {
                        samples.push(frame.to_robot([
                            c.base_centre[0] + ox,
                            c.base_centre[1] - up,
                            c.base_centre[2] + oz,
                        ]));
                    }
                }
            }
        }
        if n_gb == 0 || samples.len() == n_gb {
            return Err(AbdominalError::Model(format!(
                "no GDI sample points at a {h} mm grid ({n_gb} in the gallbladder, {} in the appendix)",
                samples.len() - n_gb
            )));
        }
        Ok(Geometry {
            a2: rows[2].a,
            a3: rows[3].a,
            l4: r.y,
            drop: -r.z,
            base_left: [cfg.instrument_base_offset_mm, 0.0],
            base_right: [cfg.instrument_base_offset_mm, 0.0],
            umbilicus,
            endoscope_link4_midpoint,
            ell_centre,
            ell_semi,
            rect_left: rect(model.port_area_left),
            rect_right: rect(model.port_area_right),
            samples,
            n_gallbladder_samples: n_gb,
            centres: [frame.to_robot(model.gallbladder_centre), frame.to_robot(model.mcburney)],
            characteristic_length: robot.characteristic_length_mm,
            frame,
            spacing: [cfg.port_spacing_min_mm, cfg.port_spacing_max_mm],
            link4_min: cfg.link4_min_spacing_mm,
            link4_lr_min: cfg.link4_left_right_min_spacing_mm,
            psi_m: cfg.psi_m_deg.to_radians(),
            lambda: [cfg.lambda_hand_eye, cfg.lambda_instrument],
            d7_range: [robot.joints[2].min, robot.joints[2].max],
            theta6_max: robot.joints[1].min.abs().min(robot.joints[1].max.abs()),
        })
    }

    /// Height of the pneumoperitoneum (upper sheet) over `(x, y)` and the outline level; `z` is the centre's height
    /// outside the outline.
    pub fn surface(&self, x: f64, y: f64) -> (f64, f64) {
        let (c, s) = (self.ell_centre, self.ell_semi);
        let level = ((x - c[0]) / s[0]).powi(2) + ((y - c[1]) / s[1]).powi(2);
        (c[2] + s[2] * (1.0 - level).max(0.0).sqrt(), level)
    }

    /// Eqs. 6-7 and eq. 3 for one arm.
    pub fn arm(&self, base: [f64; 2], t: [f64; 3]) -> ArmState {
        let t23 = t[0] + t[1];
        let psi = t23 + t[2];
        let p4 = [
            base[0] + self.a2 * t[0].cos() + self.a3 * t23.cos(),
            base[1] + self.a2 * t[0].sin() + self.a3 * t23.sin(),
        ];
        let (sp, cp) = psi.sin_cos();
        let rcm = [p4[0] - self.l4 * sp, p4[1] + self.l4 * cp];
        let (z, level) = self.surface(rcm[0], rcm[1]);
        let j4 = [p4[0], p4[1], z + self.drop];
        let rc = [rcm[0], rcm[1], z];
        let len = (self.l4 * self.l4 + self.drop * self.drop).sqrt();
        ArmState {
            theta_rad: t,
            joint2_mm: base,
            joint4_mm: j4,
            rcm_mm: rc,
            link4_midpoint_mm: [0.5 * (j4[0] + rc[0]), 0.5 * (j4[1] + rc[1]), 0.5 * (j4[2] + rc[2])],
            joint5_axis: [-self.l4 * sp / len, self.l4 * cp / len, -self.drop / len],
            outline_level: level,
            d1_mm: z + self.drop,
        }
    }

    /// Both arms of a decision vector.
    pub fn arms(&self, x: &[f64]) -> (ArmState, ArmState) {
        (self.arm(self.base_left, [x[0], x[1], x[2]]), self.arm(self.base_right, [x[3], x[4], x[5]]))
    }

    /// One arm's GDI, `-mean(tcv)` over the sample points (eq. 8 with the integral as a grid sum).
    pub fn arm_gdi(&self, a: &ArmState) -> f64 {
        self.arm_eval(a).gdi
    }

    /// One arm's GDI and the reach extremes over the sample points.
    pub fn arm_eval(&self, a: &ArmState) -> ArmEval {
        let mut sum = 0.0;
        let (mut dmin, mut dmax, mut cmin) = (f64::INFINITY, 0.0f64, 1.0f64);
        for p in &self.samples {
            let v = sub(*p, a.rcm_mm);
            let d = norm(v);
            let c = (dot(v, a.joint5_axis) / d).clamp(-1.0, 1.0);
            dmin = dmin.min(d);
            dmax = dmax.max(d);
            cmin = cmin.min(c);
            sum += tcv_closed_form(d, (1.0 - c * c).max(0.0).sqrt(), self.characteristic_length);
        }
        ArmEval { gdi: -sum / self.samples.len() as f64, d_min: dmin, d_max: dmax, gamma_max: cmin.acos() }
    }

    /// `(h-e, ic, CI)` in rad and the angles at the two centres, from the ports.
    pub fn coordination(&self, left: [f64; 3], right: [f64; 3]) -> ((f64, f64, f64), [[f64; 3]; 2]) {
        let v = |a: [f64; 3], b: [f64; 3]| Vector3::new(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
        let mut angles = Vec::with_capacity(2);
        let mut out = [[f64::NAN; 3]; 2];
        for (j, c) in self.centres.iter().enumerate() {
            let a = indices::instrument_plane_angles(&v(left, *c), &v(right, *c), &v(self.umbilicus, *c))
                // Degenerate (instruments parallel / endoscope normal to their plane): worst case.
                .unwrap_or(indices::InstrumentPlaneAngles { phi_m: PI, phi_l: 0.0, phi_r: PI });
            out[j] = [a.phi_m, a.phi_l, a.phi_r];
            angles.push(a);
        }
        (indices::coordination_index(&angles, self.psi_m, self.lambda[0], self.lambda[1]), out)
    }

    /// Constraint values (mm, `<= 0` feasible) into `g` (length 21).
    pub fn constraints(&self, l: &ArmState, r: &ArmState, el: &ArmEval, er: &ArmEval, g: &mut [f64]) {
        let (pl, pr) = (l.rcm_mm, r.rcm_mm);
        let (rl, rr) = (self.rect_left, self.rect_right);
        g[0] = rl[0][0] - pl[0];
        g[1] = pl[0] - rl[0][1];
        g[2] = rl[1][0] - pl[1];
        g[3] = pl[1] - rl[1][1];
        g[4] = rr[0][0] - pr[0];
        g[5] = pr[0] - rr[0][1];
        g[6] = rr[1][0] - pr[1];
        g[7] = pr[1] - rr[1][1];
        // Outline: level - 1 scaled by the smaller coronal semi-axis (about mm near the rim).
        let k = self.ell_semi[0].min(self.ell_semi[1]);
        g[8] = (l.outline_level - 1.0) * k;
        g[9] = (r.outline_level - 1.0) * k;
        let dl = dist2d(pl, self.umbilicus);
        let dr = dist2d(pr, self.umbilicus);
        g[10] = self.spacing[0] - dl;
        g[11] = dl - self.spacing[1];
        g[12] = self.spacing[0] - dr;
        g[13] = dr - self.spacing[1];
        let me = self.endoscope_link4_midpoint;
        g[14] = self.link4_min - norm(sub(l.link4_midpoint_mm, me));
        g[15] = self.link4_min - norm(sub(r.link4_midpoint_mm, me));
        g[16] = self.link4_lr_min - norm(sub(l.link4_midpoint_mm, r.link4_midpoint_mm));
        for (k, e) in [(17, el), (19, er)] {
            g[k] = self.d7_range[0] - e.d_min;
            g[k + 1] = e.d_max - self.d7_range[1];
        }
    }

    /// Objectives `[GDI, CI_deg]` and constraints of a decision vector (allocation free).
    pub fn objectives(&self, x: &[f64], f: &mut [f64], g: &mut [f64]) {
        let (l, r) = self.arms(x);
        let (el, er) = (self.arm_eval(&l), self.arm_eval(&r));
        self.constraints(&l, &r, &el, &er, g);
        let ((_, _, ci), _) = self.coordination(l.rcm_mm, r.rcm_mm);
        f[0] = 0.5 * (el.gdi + er.gdi);
        f[1] = ci.to_degrees();
    }

    /// Everything about a decision vector.
    pub fn evaluate(&self, x: &[f64]) -> Evaluation {
        let (l, r) = self.arms(x);
        let mut g = vec![0.0; CONSTRAINT_NAMES.len()];
        let (el, er) = (self.arm_eval(&l), self.arm_eval(&r));
        self.constraints(&l, &r, &el, &er, &mut g);
        let ((he, ic, ci), ang) = self.coordination(l.rcm_mm, r.rcm_mm);
        let (gl, gr) = (el.gdi, er.gdi);
        let deg = |a: [f64; 3]| [a[0].to_degrees(), a[1].to_degrees(), a[2].to_degrees()];
        Evaluation {
            gdi: 0.5 * (gl + gr),
            gdi_left: gl,
            gdi_right: gr,
            ci_deg: ci.to_degrees(),
            hand_eye_deg: he.to_degrees(),
            instrument_deg: ic.to_degrees(),
            angles_deg: [deg(ang[0]), deg(ang[1])],
            violation: g.iter().map(|v| v.max(0.0)).sum(),
            constraints: g,
            reach_left: el,
            reach_right: er,
        }
    }

    /// Passive angles that put an arm's RCM at `port` (coronal `x, y`) with link-4 heading `psi = theta234`, within
    /// `bounds` (Table 2 for that arm); `None` when joint 4 is out of reach or no solution fits the bounds.
    pub fn inverse_passive(&self, base: [f64; 2], port: [f64; 2], psi: f64, bounds: &[(f64, f64)]) -> Option<[f64; 3]> {
        let (sp, cp) = psi.sin_cos();
        let p4 = [port[0] + self.l4 * sp - base[0], port[1] - self.l4 * cp - base[1]];
        let d2 = p4[0] * p4[0] + p4[1] * p4[1];
        let c3 = (d2 - self.a2 * self.a2 - self.a3 * self.a3) / (2.0 * self.a2 * self.a3);
        if !(-1.0..=1.0).contains(&c3) {
            return None;
        }
        let inb = |v: f64, (lo, hi): (f64, f64)| v >= lo - 1e-12 && v <= hi + 1e-12;
        for t3 in [c3.acos(), -c3.acos()] {
            let t2 = p4[1].atan2(p4[0]) - (self.a3 * t3.sin()).atan2(self.a2 + self.a3 * t3.cos());
            for k2 in [-1.0, 0.0, 1.0] {
                let t2 = t2 + k2 * 2.0 * PI;
                if !inb(t2, bounds[0]) || !inb(t3, bounds[1]) {
                    continue;
                }
                for k4 in [-2.0, -1.0, 0.0, 1.0, 2.0] {
                    let t4 = psi - t2 - t3 + k4 * 2.0 * PI;
                    if inb(t4, bounds[2]) {
                        return Some([t2, t3, t4]);
                    }
                }
            }
        }
        None
    }
}

struct Problem<'a> {
    geo: &'a Geometry,
}

impl MultiObjectiveProblem for Problem<'_> {
    fn n_var(&self) -> usize {
        6
    }
    fn n_obj(&self) -> usize {
        2
    }
    fn n_constr(&self) -> usize {
        CONSTRAINT_NAMES.len()
    }
    fn bounds(&self, k: usize) -> (f64, f64) {
        TABLE2_BOUNDS_RAD[k]
    }
    fn evaluate(&self, x: &[f64], f: &mut [f64], g: &mut [f64]) {
        self.geo.objectives(x, f, g)
    }
}

/// Active joints of one arm at one target, from the robot module's IK on the set-up's port frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActiveJoints {
    pub target: String,
    pub target_lps_mm: [f64; 3],
    pub theta5_rad: f64,
    pub theta6_rad: f64,
    pub d7_mm: f64,
    pub theta5_deg: f64,
    pub theta6_deg: f64,
    /// Within the robot file's active joint limits (placeholders, see the robot file).
    pub within_limits: bool,
    /// tcv from the DH Jacobian at these joints (`robot::indices::tcv_at`).
    pub tcv: f64,
}

/// One arm of a reported set-up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmReport {
    /// "left", "right".
    pub arm: String,
    pub state: ArmState,
    pub theta_deg: [f64; 3],
    /// The port (RCM) in LPS, mm.
    pub port_lps_mm: [f64; 3],
    pub joint4_lps_mm: [f64; 3],
    pub link4_midpoint_lps_mm: [f64; 3],
    pub gdi: f64,
    pub active: Vec<ActiveJoints>,
}

/// A full set-up: decision vector, both arms, evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Setup {
    pub name: String,
    pub description: String,
    /// `(theta_l2, theta_l3, theta_l4, theta_r2, theta_r3, theta_r4)`, rad.
    pub x_rad: [f64; 6],
    pub x_deg: [f64; 6],
    pub left: ArmReport,
    pub right: ArmReport,
    /// The endoscope port (umbilicus), LPS mm.
    pub endoscope_port_lps_mm: [f64; 3],
    pub evaluation: Evaluation,
    pub feasible: bool,
}

/// A member of the Pareto front.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrontMember {
    pub x_rad: [f64; 6],
    /// `[GDI, CI_deg]`.
    pub objectives: [f64; 2],
    /// Constraint values (mm) in [`CONSTRAINT_NAMES`] order.
    pub constraints: Vec<f64>,
    pub violation: f64,
}

/// Relative changes of Scheme III against I and II, percent: `100 (III - X) / |X|` (negative = III lower = better).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Improvements {
    pub gdi_vs_i_pct: f64,
    pub gdi_vs_ii_pct: f64,
    pub ci_vs_i_pct: f64,
    pub ci_vs_ii_pct: f64,
}

impl Improvements {
    fn from(i: (f64, f64), ii: (f64, f64), iii: (f64, f64)) -> Self {
        let rel = |new: f64, old: f64| 100.0 * (new - old) / old.abs();
        Improvements {
            gdi_vs_i_pct: rel(iii.0, i.0),
            gdi_vs_ii_pct: rel(iii.0, ii.0),
            ci_vs_i_pct: rel(iii.1, i.1),
            ci_vs_ii_pct: rel(iii.1, ii.1),
        }
    }
}

/// The paper's comparison (Section III-A, Table 5) redone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SchemeComparison {
    pub scheme_i: Setup,
    pub scheme_ii: Setup,
    pub scheme_iii: Setup,
    pub ours: Improvements,
    /// From Table 5: GDI -7.96 % and -3.77 %, CI -69.39 % and -69.39 %.
    pub paper: Improvements,
    /// Table 5's `(GDI, CI_deg)` of Schemes I-III.
    pub paper_table5: [(f64, f64); 3],
    /// Why ours differ from the paper's.
    pub explanation: Vec<String>,
}

/// Robot geometry used (everything needed to recompute eqs. 6-7).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotUsed {
    pub name: String,
    pub origin: String,
    pub a2_mm: f64,
    pub a3_mm: f64,
    /// Coronal length of link 4 (eq. 7's L4) and its drop (joint 4 above the RCM).
    pub l4_mm: f64,
    pub link4_drop_mm: f64,
    /// Joint-2 axes (robot base frame, coronal plane).
    pub joint2_left_mm: [f64; 2],
    pub joint2_right_mm: [f64; 2],
    pub joint2_endoscope_mm: [f64; 2],
    pub endoscope_link4_mm: f64,
    pub characteristic_length_mm: f64,
}

/// The abdominal plan (`plan.json` under `abdominal`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AbdominalPlan {
    pub method: String,
    /// Song's robot base frame in LPS (see [`BaseFrame`]); all `_mm` fields without `_lps` are in that frame.
    pub base_frame: BaseFrame,
    pub robot: RobotUsed,
    pub config: AbdominalConfig,
    pub model: AbdomenModel,
    pub constraint_names: Vec<String>,
    /// Table 2, rad.
    pub bounds_rad: Vec<(f64, f64)>,
    pub n_gdi_samples_gallbladder: usize,
    pub n_gdi_samples_appendix: usize,
    /// The feasible first front, sorted by GDI.
    pub front: Vec<FrontMember>,
    /// Exact 2-D hypervolume of the front (GDI x CI_deg units) w.r.t. `hv_reference`.
    pub hypervolume: f64,
    pub hv_reference: [f64; 2],
    pub chosen_index: usize,
    pub choice: ChoiceRule,
    pub chosen: Setup,
    pub schemes: Option<SchemeComparison>,
    pub seed: u64,
    pub evaluations: usize,
    pub generations: usize,
    pub population: usize,
    /// Per-generation hypervolume of the feasible first front.
    pub hypervolume_history: Vec<f64>,
    pub warnings: Vec<String>,
}

/// One run of the abdominal planner: the plan exactly as plan.json holds it, and the run's wall-clock times, which
/// are not part of the plan (the same input must give the same plan.json bytes) and go to the stage's manifest.
#[derive(Debug, Clone)]
pub struct AbdominalRun {
    pub plan: AbdominalPlan,
    /// Seconds in NSGA-II.
    pub nsga2_seconds: f64,
    /// Seconds in the whole planner (geometry, schemes, NSGA-II, choice).
    pub total_seconds: f64,
}

/// The chosen set-up's ports as named points for 3D Slicer: both instrument ports and the endoscope port, LPS mm.
pub fn port_markups(plan: &AbdominalPlan) -> Vec<crate::fit::markups::NamedPoints> {
    let c = &plan.chosen;
    [
        ("robot's left instrument port", c.left.port_lps_mm),
        ("robot's right instrument port", c.right.port_lps_mm),
        ("endoscope port (umbilicus)", c.endoscope_port_lps_mm),
    ]
    .into_iter()
    .map(|(name, p)| crate::fit::markups::NamedPoints {
        name: format!("{name} ({})", c.name),
        kind: "Fiducial".into(),
        points_lps: vec![p],
    })
    .collect()
}

fn deg6(x: &[f64; 6]) -> [f64; 6] {
    x.map(|v| v.to_degrees())
}

/// Builds the reported set-up of a decision vector (IK of the active joints at both centres).
pub fn setup(geo: &Geometry, robot: &RobotModel, x: [f64; 6], name: &str, description: &str) -> Setup {
    let (l, r) = geo.arms(&x);
    let evaluation = geo.evaluate(&x);
    let names = ["gallbladder centre", "McBurney's point"];
    let arm = |s: &ArmState, side: &str, gdi: f64| {
        let qp = [s.d1_mm, s.theta_rad[0], s.theta_rad[1], s.theta_rad[2]];
        let port = robot.passive_to_port(&qp);
        let active = geo
            .centres
            .iter()
            .zip(names)
            .filter_map(|(c, n)| {
                let p = Point3::new(c[0] - s.joint2_mm[0], c[1] - s.joint2_mm[1], c[2]);
                let target = ik::IkTarget { position: port.inverse_transform_point(&p), approach: None };
                let sol = ik::solve_unchecked(robot, &target).ok()?;
                let q: JointVector = sol.q;
                Some(ActiveJoints {
                    target: n.into(),
                    target_lps_mm: geo.frame.to_lps(*c),
                    theta5_rad: q[0],
                    theta6_rad: q[1],
                    d7_mm: q[2],
                    theta5_deg: q[0].to_degrees(),
                    theta6_deg: q[1].to_degrees(),
                    within_limits: sol.limits.within_limits(),
                    tcv: indices::tcv_at(robot, &q),
                })
            })
            .collect();
        ArmReport {
            arm: side.into(),
            state: *s,
            theta_deg: s.theta_rad.map(|v| v.to_degrees()),
            port_lps_mm: geo.frame.to_lps(s.rcm_mm),
            joint4_lps_mm: geo.frame.to_lps(s.joint4_mm),
            link4_midpoint_lps_mm: geo.frame.to_lps(s.link4_midpoint_mm),
            gdi,
            active,
        }
    };
    let feasible = evaluation.violation <= 0.0;
    Setup {
        name: name.into(),
        description: description.into(),
        x_rad: x,
        x_deg: deg6(&x),
        left: arm(&l, "left", evaluation.gdi_left),
        right: arm(&r, "right", evaluation.gdi_right),
        endoscope_port_lps_mm: geo.frame.to_lps(geo.umbilicus),
        feasible,
        evaluation,
    }
}

/// Scheme I's ports: each 120 mm (the middle of the spacing band) from the umbilicus towards its rectangle's centre.
pub fn surgeon_ports(geo: &Geometry) -> [[f64; 2]; 2] {
    let u = geo.umbilicus;
    let r = 0.5 * (geo.spacing[0] + geo.spacing[1]);
    [geo.rect_left, geo.rect_right].map(|rc| {
        let c = [0.5 * (rc[0][0] + rc[0][1]), 0.5 * (rc[1][0] + rc[1][1])];
        let (dx, dy) = (c[0] - u[0], c[1] - u[1]);
        let n = (dx * dx + dy * dy).sqrt();
        [u[0] + r * dx / n, u[1] + r * dy / n]
    })
}

/// Feasible headings of one arm for a fixed port: `(psi, theta, eval)`.
fn headings(geo: &Geometry, left: bool, port: [f64; 2], step: f64) -> Vec<(f64, [f64; 3], ArmEval)> {
    let (base, b) =
        if left { (geo.base_left, &TABLE2_BOUNDS_RAD[0..3]) } else { (geo.base_right, &TABLE2_BOUNDS_RAD[3..6]) };
    let n = (2.0 * PI / step).ceil() as usize;
    (0..n)
        .into_par_iter()
        .filter_map(|i| {
            let psi = -PI + i as f64 * step;
            let t = geo.inverse_passive(base, port, psi, b)?;
            let s = geo.arm(base, t);
            Some((psi, t, geo.arm_eval(&s)))
        })
        .collect()
}

fn wrap(a: f64) -> f64 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// Schemes I and II for the given ports (Scheme I: headings closest to radial; II: minimum GDI), both feasible if
/// possible. Returns `(x_I, x_II)`; `None` when no heading pair satisfies the constraints.
pub fn fixed_port_schemes(geo: &Geometry, ports: [[f64; 2]; 2], step_deg: f64) -> Option<([f64; 6], [f64; 6])> {
    let step = step_deg.to_radians();
    let hl = headings(geo, true, ports[0], step);
    let hr = headings(geo, false, ports[1], step);
    // Radial heading: link 4 runs from outside towards the port, along (port - C) with C the mid area centre.
    let c = [0.5 * (geo.centres[0][0] + geo.centres[1][0]), 0.5 * (geo.centres[0][1] + geo.centres[1][1])];
    let radial = |p: [f64; 2]| {
        // Direction joint 4 -> RCM is (-sin psi, cos psi) = -(p - C)/|p - C| (pointing inwards).
        let (dx, dy) = (c[0] - p[0], c[1] - p[1]);
        (-dx).atan2(dy)
    };
    let (rl, rr) = (radial(ports[0]), radial(ports[1]));
    let mut best_i: Option<(f64, [f64; 6])> = None;
    let mut best_ii: Option<(f64, [f64; 6])> = None;
    let mut g = [0.0; CONSTRAINT_NAMES.len()];
    for (pl, tl, gl) in &hl {
        let sl = geo.arm(geo.base_left, *tl);
        for (pr, tr, gr) in &hr {
            let sr = geo.arm(geo.base_right, *tr);
            geo.constraints(&sl, &sr, gl, gr, &mut g);
            if g.iter().any(|v| *v > 0.0) {
                continue;
            }
            let x = [tl[0], tl[1], tl[2], tr[0], tr[1], tr[2]];
            let dev = wrap(pl - rl).abs() + wrap(pr - rr).abs();
            if best_i.is_none_or(|b| dev < b.0) {
                best_i = Some((dev, x));
            }
            let gdi = 0.5 * (gl.gdi + gr.gdi);
            if best_ii.is_none_or(|b| gdi < b.0) {
                best_ii = Some((gdi, x));
            }
        }
    }
    Some((best_i?.1, best_ii?.1))
}

/// Runs the plan (see the module docs).
pub fn plan(model: &AbdomenModel, robot: &RobotModel, cfg: &AbdominalConfig) -> Result<AbdominalRun, AbdominalError> {
    let t0 = Instant::now();
    let geo = Geometry::new(model, robot, cfg)?;
    let problem = Problem { geo: &geo };
    let fixed = if cfg.schemes || cfg.seed_with_schemes {
        fixed_port_schemes(&geo, surgeon_ports(&geo), cfg.scheme_scan_step_deg)
    } else {
        None
    };
    let initial_population = match (&fixed, cfg.seed_with_schemes) {
        (Some((a, b)), true) => vec![a.to_vec(), b.to_vec()],
        _ => Vec::new(),
    };
    let opts = Nsga2Options {
        pop_size: cfg.population,
        generations: cfg.generations,
        seed: cfg.seed,
        parallel: cfg.parallel,
        record_stats: true,
        hv_reference: Some(cfg.hv_reference),
        initial_population,
        ..Nsga2Options::default()
    };
    let t1 = Instant::now();
    let res = nsga2::nsga2(&problem, &opts)?;
    let nsga2_seconds = t1.elapsed().as_secs_f64();
    let feasible: Vec<_> = res.front.iter().filter(|p| p.violation <= 0.0).collect();
    if feasible.is_empty() {
        let min_violation = res.population.iter().map(|p| p.violation).fold(f64::INFINITY, f64::min);
        return Err(AbdominalError::NoFeasible { evaluations: res.evaluations, min_violation });
    }
    let front: Vec<FrontMember> = feasible
        .iter()
        .map(|p| FrontMember {
            x_rad: [p.x[0], p.x[1], p.x[2], p.x[3], p.x[4], p.x[5]],
            objectives: [p.f[0], p.f[1]],
            constraints: p.g.clone(),
            violation: p.violation,
        })
        .collect();
    let objs: Vec<Vec<f64>> = front.iter().map(|m| m.objectives.to_vec()).collect();
    let chosen_index = match cfg.choice {
        ChoiceRule::Knee => nsga2::knee_point(&objs)?,
        ChoiceRule::Weighted => nsga2::weighted_choice(&objs, &cfg.weights)?,
    };
    let pts: Vec<[f64; 2]> = front.iter().map(|m| m.objectives).collect();
    // A front not entirely better than the configured reference (a CT-derived patient far from Song's typical one)
    // would get a hypervolume of 0 or one that ignores part of it: measure it against the front's own nadir plus
    // 10 % of its span instead, and say so.
    let mut hv_note = None;
    let hv_reference = if pts.iter().all(|p| p[0] < cfg.hv_reference[0] && p[1] < cfg.hv_reference[1]) {
        cfg.hv_reference
    } else {
        let (lo, hi) = pts.iter().fold(([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]), |(lo, hi), p| {
            ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
        });
        let r = [hi[0] + (0.1 * (hi[0] - lo[0])).max(0.1), hi[1] + (0.1 * (hi[1] - lo[1])).max(1.0)];
        hv_note = Some(format!(
            "the Pareto front lies beyond the configured hypervolume reference (GDI {:.2}, CI {:.1} deg): its \
             hypervolume is measured against the front's nadir plus 10 % (GDI {:.2}, CI {:.1} deg) and is comparable \
             only with plans measured against that point",
            cfg.hv_reference[0], cfg.hv_reference[1], r[0], r[1]
        ));
        r
    };
    let hypervolume = nsga2::hypervolume_2d(&pts, hv_reference);
    let chosen_x = front[chosen_index].x_rad;
    let choice_name = match cfg.choice {
        ChoiceRule::Knee => "knee of the Pareto front",
        ChoiceRule::Weighted => "weighted choice on the normalised Pareto front",
    };
    let chosen = setup(&geo, robot, chosen_x, "chosen", choice_name);
    let mut warnings: Vec<String> = hv_note.into_iter().collect();
    for a in [&chosen.left, &chosen.right] {
        for j in &a.active {
            if !j.within_limits {
                warnings.push(format!(
                    "{} arm at the {}: active joints ({:.1} deg, {:.1} deg, {:.1} mm) outside the robot file's limits",
                    a.arm, j.target, j.theta5_deg, j.theta6_deg, j.d7_mm
                ));
            }
        }
        let reach = if a.arm == "left" { &chosen.evaluation.reach_left } else { &chosen.evaluation.reach_right };
        if reach.gamma_max > geo.theta6_max {
            warnings.push(format!(
                "{} arm: the shaft turns up to {:.1} deg from the joint-5 axis, beyond the robot file's theta6 limit {:.1} deg (a placeholder; not a constraint)",
                a.arm,
                reach.gamma_max.to_degrees(),
                geo.theta6_max.to_degrees()
            ));
        }
        if robot.passive[0].0.min > a.state.d1_mm || a.state.d1_mm > robot.passive[0].0.max {
            warnings.push(format!("{} arm: d1 = {:.1} mm outside the robot file's limits", a.arm, a.state.d1_mm));
        }
    }
    let schemes = match (cfg.schemes, fixed) {
        (true, Some((xi, xii))) => {
            let s1 = setup(
                &geo,
                robot,
                xi,
                "Scheme I",
                "surgeon's set-up: ports 120 mm from the umbilicus towards the port-area centres, arms radial",
            );
            let s2 = setup(&geo, robot, xii, "Scheme II", "Scheme I's ports, arm headings minimising GDI");
            let o = |s: &Setup| (s.evaluation.gdi, s.evaluation.ci_deg);
            let (o1, o2) = (o(&s1), o(&s2));
            let dominates_both =
                |f: [f64; 2]| [o1, o2].iter().all(|b| f[0] <= b.0 && f[1] <= b.1 && (f[0] < b.0 || f[1] < b.1));
            // Scheme III: the chosen plan if it beats I and II in both objectives, else the knee of the part of the
            // front that does (the paper, too, picked its Scheme III from the front "after comprehensive
            // consideration").
            let better: Vec<usize> = (0..front.len()).filter(|&k| dominates_both(front[k].objectives)).collect();
            let (x3, how) = if better.contains(&chosen_index) {
                (chosen_x, "fully optimised: the chosen plan".to_string())
            } else if better.is_empty() {
                (chosen_x, "fully optimised: the chosen plan (no front member beats Schemes I and II in both)".into())
            } else {
                let sub: Vec<Vec<f64>> = better.iter().map(|&k| front[k].objectives.to_vec()).collect();
                let k = better[nsga2::knee_point(&sub)?];
                (
                    front[k].x_rad,
                    format!(
                        "fully optimised: front member {k}, the knee of the {} front members better than Schemes I \
                         and II in both objectives (the chosen plan, member {chosen_index}, is not)",
                        better.len()
                    ),
                )
            };
            let s3 = setup(&geo, robot, x3, "Scheme III", &how);
            let ours = Improvements::from(o1, o2, o(&s3));
            let paper = Improvements::from(PAPER_TABLE5[0], PAPER_TABLE5[1], PAPER_TABLE5[2]);
            let explanation = explain(&s1, &s2, &s3, &ours);
            Some(SchemeComparison {
                scheme_i: s1,
                scheme_ii: s2,
                scheme_iii: s3,
                ours,
                paper,
                paper_table5: PAPER_TABLE5,
                explanation,
            })
        }
        (true, None) => {
            warnings.push("Schemes I/II: no arm heading pair satisfies the constraints for the surgeon's ports".into());
            None
        }
        _ => None,
    };
    let plan = AbdominalPlan {
        method: "Song et al. 2020 (IEEE Access 8:173508) Sections II-C/D: NSGA-II over the six passive joint angles, \
                 objectives GDI (eq. 8) and CI (eq. 9)"
            .into(),
        base_frame: geo.frame,
        robot: RobotUsed {
            name: robot.name.clone(),
            origin: robot.origin.clone(),
            a2_mm: geo.a2,
            a3_mm: geo.a3,
            l4_mm: geo.l4,
            link4_drop_mm: geo.drop,
            joint2_left_mm: geo.base_left,
            joint2_right_mm: geo.base_right,
            joint2_endoscope_mm: [cfg.endoscope_base_offset_mm, 0.0],
            endoscope_link4_mm: cfg.endoscope_link4_mm,
            characteristic_length_mm: geo.characteristic_length,
        },
        config: cfg.clone(),
        model: model.clone(),
        constraint_names: CONSTRAINT_NAMES.iter().map(|s| s.to_string()).collect(),
        bounds_rad: TABLE2_BOUNDS_RAD.to_vec(),
        n_gdi_samples_gallbladder: geo.n_gallbladder_samples,
        n_gdi_samples_appendix: geo.samples.len() - geo.n_gallbladder_samples,
        front,
        hypervolume,
        hv_reference,
        chosen_index,
        choice: cfg.choice,
        chosen,
        schemes,
        seed: res.seed,
        evaluations: res.evaluations,
        generations: cfg.generations,
        population: cfg.population,
        hypervolume_history: res.stats.iter().map(|s| s.hypervolume.unwrap_or(0.0)).collect(),
        warnings,
    };
    Ok(AbdominalRun { plan, nsga2_seconds, total_seconds: t0.elapsed().as_secs_f64() })
}

fn explain(s1: &Setup, s2: &Setup, s3: &Setup, ours: &Improvements) -> Vec<String> {
    let mut v = vec![
        "Scheme I is ours, not the surgeon's: the paper gives no numbers for it (ports 120 mm from the umbilicus \
         towards the port-area centres, arms radial from the surgical areas), so its distance from Scheme III, and \
         with it every percentage, depends on that definition."
            .to_string(),
        "The link lengths (a2, a3, L4), the endoscope arm and the tcv normalisation length are our reconstructions \
         (the paper gives none); GDI depends on all of them, CI only on the ports."
            .to_string(),
        "GDI is sampled on a regular grid filling both areas; the paper traverses the areas in an unstated way."
            .to_string(),
        "We use McBurney's point at U_x + 2S/3 (the text's definition; eq. 5 prints T_x), which moves the appendix \
         and the port areas 109 mm caudal."
            .to_string(),
    ];
    v.push(format!(
        "Ours: GDI {:.3} / {:.3} / {:.3}, CI {:.2} / {:.2} / {:.2} deg (Schemes I / II / III): GDI {:+.2} % vs I, \
         {:+.2} % vs II; CI {:+.2} % vs I, {:+.2} % vs II. Paper: GDI -7.96 %, -3.77 %; CI -69.39 %.",
        s1.evaluation.gdi,
        s2.evaluation.gdi,
        s3.evaluation.gdi,
        s1.evaluation.ci_deg,
        s2.evaluation.ci_deg,
        s3.evaluation.ci_deg,
        ours.gdi_vs_i_pct,
        ours.gdi_vs_ii_pct,
        ours.ci_vs_i_pct,
        ours.ci_vs_ii_pct
    ));
    if s3.evaluation.gdi > s2.evaluation.gdi {
        v.push(
            "Scheme II has a lower GDI than Scheme III: III is the knee of the front, which trades dexterity for \
             coordination (the paper's Scheme III, Table 4 no. 8, is not the GDI-best front point either)."
                .into(),
        );
    }
    if s3.evaluation.ci_deg > s1.evaluation.ci_deg {
        v.push("Scheme III has a higher CI than Scheme I: no front member beats Scheme I in both objectives.".into());
    }
    v.push(
        "tcv grows without bound as the port approaches a target (the normalised Jacobian tends to the identity), \
         so GDI favours ports near the areas until the insertion minimum (d7 >= 50 mm) binds; the paper's GDI \
         values (about -4.5) correspond to ports about 200 mm from the targets."
            .into(),
    );
    v
}
