//! The CABG planner (Azimian et al. 2010, Sections V-VI).
//!
//! # Problem, per candidate pair (right instrument in left ICS i, left instrument in left ICS j)
//! Variables `x = [u_r, u_l, Q_r, Q_l]` (10): the curve parameters of the two ports on their ICS curves (RCM =
//! `IcsCurve::point(u)`, at the depth of the rib centrelines; inward normal `-IcsCurve::normal(u)`) and the base
//! quaternions `(w, x, y, z)`, used normalised everywhere, with `|Q|^2 - 1 = 0` as the equality constraints (eq. 19).
//!
//! Objective (eqs. 12-16), minimised, all terms dimensionless and every weight non-negative:
//! `U = w1 M' - w2 C' + w3 A + w4 B` where
//! * `M' = CGCI / (3 (gamma_fp + gamma_fo))`: the mean over both arms of eq. 7 (FPGCI and FOGCI the means of the
//!   Frobenius condition numbers over the targets), divided by its isotropic (smallest possible) value, so `M' >= 1`
//!   and lower is better (hence `+w1`);
//! * `C' = C_s / C_ref`: the inter-arm clearance (eq. 9) as a smooth minimum over the targets
//!   (`C_s = -tau ln sum exp(-d_k / tau) <= min_k d_k`) divided by `clearance_reference_mm`; higher is better (hence
//!   `-w2`);
//! * `A = mean_k (alpha_k - alpha_0)^2` over the targets, `B = mean_{k, arm} (beta - beta_0(k))^2` with
//!   `beta_0 = 45 deg` at LAD targets and `-20 deg` at LIMA targets, in rad^2.
//!
//! Kinematic indices use the insertion joint in units of the characteristic length `L` (`insertion_unit_mm`,
//! default the robot model's `characteristic_length`, 100 mm for the da Vinci file: the RCM-to-tip distance in the
//! workspace). With `L = 1 mm` (the formulas taken literally in mm) kfo is ~100, dominated by the mm/rad mismatch of
//! the Jacobian's columns, so M' would measure the unit, not the arm; with `L` the size of the lever arm the revolute
//! and prismatic columns are commensurate and `M' = 1` means isotropy. Condition numbers are capped at 1000 in the
//! objective (a singular configuration then still gives a finite, bad value).
//!
//! Constraints `h <= 0` (each target-wise family aggregated by a smooth maximum, log-sum-exp with temperature
//! `tau`, `LSE >= max`, so a point feasible for the optimiser is feasible for the hard maximum; the bias is at most
//! `tau ln N`):
//! 0-1. joint limits, per arm: `LSE_{k,j}(-m_kj)` with `m_kj` joint j's margin at target k divided by its range
//!    (eq. 17; every joint enters, so the aggregate does not kink where the worst joint changes); when the target
//!    lies beyond the instrument's reach, `(distance - reach) / insertion range`;
//! 2-3. deflection, per arm: `LSE_k(delta_k - Omega)`, rad (eq. 18);
//! 4. inter-arm clearance: `LSE_k(C_min - d_k)`, mm, with `d_k` the smooth minimum over primitive pairs
//!    ([`collision::soft_min_distance`], at most the hard one) of the two arms' distance at target k;
//! 5-6. body, per arm: `LSE(body_margin + body_buffer - (radial skin clearance - radius))` over points sampled along
//!    every capsule axis and every sphere centre, all targets, mm (samples outside the scanned z range are counted,
//!    not constrained);
//! 7-8. table, per arm: `LSE(table_margin - (distance to the table slab - radius))` over the same samples, mm; the
//!    table is the slab `|x - x_mid| <= table_half_width_mm`, `y >= posterior_y_mm` (an arm may pass below the
//!    table top beyond the table's edge).
//!
//! Where a port may be cut ([`super::locus`]): each u is bounded to the stretch of its ICS whose fitted site
//! samples pass the `[plan]` rules (the remote centre at least `port_bone_clearance_mm` from bone and cartilage and
//! `port_sternal_margin_mm` from the sternum, between the two ribs the space is named for, the skin entry on imaged
//! skin); a space with no such stretch is not planned, and the pairs using it are listed infeasible with the reason.
//! The verification ([`verify_pair`]) probes each final remote centre on the label map again.
//!
//! The instrument's requested approach (jaw direction) at a target is, per arm, the direction from that arm's own
//! port to the target tilted towards the tissue (`-y`, the anterior chest wall, for the LIMA; `+y`, the heart, for
//! the LAD) by `approach_tilt_*`. The paper gives targets as points only; a jaw direction is needed for the 6-DoF
//! inverse kinematics and the fixed-orientation index. Decision: the wrist bends the jaws towards the tissue by
//! `atan(tilt)` (17-22 deg) from the line of the instrument, as a surgeon holds a grasper against a vessel. (An
//! earlier version used one direction for both arms, from the ports' midpoint; with ports 10 cm apart that asked
//! the wrist of the upper port to bend beyond its 80 deg limit at the top of the LIMA, and made every pair of the
//! shared chest series infeasible for a reason that is not the patient's.)

use std::cell::RefCell;
use std::f64::consts::{PI, TAU};

use nalgebra::{Point3, Quaternion, Unit, UnitQuaternion, Vector3};
use rayon::prelude::*;

use super::search;
use super::*;
use crate::fit::site::SiteGrid;
use crate::fit::{Anatomy, BodySurface, IcsCurve};
use crate::labels::Side;
use crate::optim::sqp::{self, Nlp, NlpDims, SqpOptions};
use crate::robot::collision::{self, PosedGeometry};
use crate::robot::dh::JointKind;
use crate::robot::eval::ArmTargetEval;
use crate::robot::ik::{self, IkError, IkTarget};
use crate::robot::indices::{cgci, manipulation_angle};
use crate::robot::{EvalSettings, PairEvaluator, PortPose, RobotModel, Target};

/// Variables, equality and inequality constraints per pair.
pub const N_VAR: usize = 10;
pub const N_EQ: usize = 2;
pub const N_IN: usize = 9;

/// Names of the inequality constraints, in order.
pub const CONSTRAINT_NAMES: [&str; N_IN] = [
    "joint_limits_right",
    "joint_limits_left",
    "deflection_right",
    "deflection_left",
    "inter_arm_clearance",
    "body_right",
    "body_left",
    "table_right",
    "table_left",
];

const CONSTRAINT_UNITS: [&str; N_IN] = [
    "-(worst joint margin / joint range)",
    "-(worst joint margin / joint range)",
    "deflection - Omega, rad",
    "deflection - Omega, rad",
    "C_min - inter-arm distance, mm",
    "body margin + buffer - skin clearance, mm",
    "body margin + buffer - skin clearance, mm",
    "table margin - distance to the table slab, mm",
    "table margin - distance to the table slab, mm",
];

/// The unit in which each constraint's violation is summed where violations are compared across families (the
/// search's merit): joint margins as fractions of the range and deflection in rad as they are, distances in cm.
pub const VIOLATION_SCALE: [f64; N_IN] = [1.0, 1.0, 1.0, 1.0, 10.0, 10.0, 10.0, 10.0, 10.0];

/// Half-width, in rays, of the window of skin-polygon edges [`Problem::skin_distance`] searches (8 rays = 40 deg).
pub const SKIN_WINDOW: usize = 8;

/// The skin distance field reaches this far beyond the body's bounding box, mm (the largest arm primitive, the
/// 140 mm yaw-housing sphere, plus margin; more for a robot with thicker parts); beyond it a lower bound is used.
pub const SKIN_FIELD_MARGIN_MM: f64 = 160.0;

/// [`Problem::skin_distance_exact`] is the exact 3-D distance to the skin rings up to this distance, mm; beyond it a value
/// at least this large (no arm primitive is thicker than 140 mm, and a far-away term does not move the smooth maximum).
pub const SKIN_EXACT_MM: f64 = 200.0;

/// Condition numbers are capped at this in the objective.
pub const KAPPA_CAP: f64 = 1000.0;

/// Streaming log-sum-exp smooth maximum with temperature `tau`: `m + tau ln sum exp((v - m) / tau)`.
#[derive(Debug, Clone, Copy)]
pub struct SmoothMax {
    pub tau: f64,
    max: f64,
    sum: f64,
}

impl SmoothMax {
    pub fn new(tau: f64) -> Self {
        SmoothMax { tau, max: f64::NEG_INFINITY, sum: 0.0 }
    }

    #[inline]
    pub fn push(&mut self, v: f64) {
        if v > self.max {
            self.sum = self.sum * ((self.max - v) / self.tau).exp() + 1.0;
            self.max = v;
        } else {
            // The sum is at least 1 (the maximum's own term), so a term below 2^-53 (exp(-37) = 8.5e-17) leaves it
            // unchanged in rounding: skipping its exp changes no bit.
            let z = (v - self.max) / self.tau;
            if z > collision::NEGLIGIBLE_EXPONENT || z.is_nan() {
                self.sum += z.exp();
            }
        }
    }

    /// The smooth maximum (`-inf` when empty).
    pub fn value(&self) -> f64 {
        if self.sum == 0.0 {
            return f64::NEG_INFINITY;
        }
        self.max + self.tau * self.sum.ln()
    }

    /// The hard maximum.
    pub fn hard(&self) -> f64 {
        self.max
    }
}

/// What is fixed for the whole plan: robot, targets, body, settings.
#[derive(Debug, Clone)]
pub struct Problem<'a> {
    pub model: RobotModel,
    pub settings: EvalSettings,
    pub targets: Vec<(Point3<f64>, TargetKind)>,
    pub centroid: Point3<f64>,
    pub body: &'a BodySurface,
    pub cfg: PlanConfig,
    omega: f64,
    alpha0: f64,
    beta_lad: f64,
    beta_lima: f64,
    cgci_iso: f64,
    /// Midline of the table (mean x of the skin rings' centres), mm.
    pub table_centre_x: f64,
    /// (sin, cos) of the skin rings' ray angles.
    ray_dirs: Vec<(f64, f64)>,
    /// The skin as a signed distance field (the optimiser's body constraint); `None` without skin rings.
    /// Shared, so that a perturbed copy of the problem ([`super::robustness`]) does not copy the field.
    pub skin: Option<std::sync::Arc<super::skin::SkinField>>,
    /// The skin's vertices ([`skin_points`]), chunked for the verification's exact arm-to-skin distance.
    pub skin_cloud: std::sync::Arc<collision::PointCloud>,
    reach_mm: f64,
    insertion_range_mm: f64,
    /// Where on each fitted ICS a port may be cut ([`super::locus`]); empty for a problem built from parts (no
    /// fitted sites: every u is allowed).
    pub loci: Vec<super::locus::PortLocus>,
    /// The label map the verification probes the final ports on; `None` without it (then not checked).
    pub sites: Option<&'a SiteGrid<'a>>,
    /// Both ports held at these u (right, left) instead of their loci: the set-up re-posed at given ports
    /// ([`super::robustness`]).
    pub fixed_u: Option<[f64; 2]>,
}

/// One candidate pair.
#[derive(Debug, Clone, Copy)]
pub struct PairScene<'a> {
    pub problem: &'a Problem<'a>,
    pub right: &'a IcsCurve,
    pub left: &'a IcsCurve,
}

/// Per-target scratch of one evaluation.
#[derive(Debug, Clone, Copy)]
pub struct TargetWork {
    pub right: ArmTargetEval,
    pub left: ArmTargetEval,
    pub approach_right: Vector3<f64>,
    pub approach_left: Vector3<f64>,
    /// Inter-arm distance at this target: smooth over the primitive pairs (the optimiser's, at most the exact one)
    /// and exact (the minimum over the primitive pairs).
    pub distance_mm: f64,
    pub distance_exact_mm: f64,
    pub manipulation_rad: f64,
    pub body_right: (f64, usize),
    pub body_left: (f64, usize),
    pub table_right: f64,
    pub table_left: f64,
}

/// The values of one evaluation.
#[derive(Debug, Clone, Copy, Default)]
pub struct Values {
    pub f: f64,
    pub eq: [f64; N_EQ],
    pub ineq: [f64; N_IN],
    pub hard: [f64; N_IN],
    pub cgci: f64,
    pub cgci_right: f64,
    pub cgci_left: f64,
    pub fp: [f64; 2],
    pub fo: [f64; 2],
    pub clearance_mm: f64,
    pub clearance_smooth_mm: f64,
    pub manip_sq: f64,
    pub elev_sq: f64,
}

fn v3(p: [f64; 3]) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

impl<'a> Problem<'a> {
    /// Builds the problem; the LIMA and LAD targets come from `anatomy`.
    pub fn new(anatomy: &'a Anatomy, model: RobotModel, cfg: &PlanConfig) -> Result<Self, PlanError> {
        let lima = anatomy.lima.as_ref().ok_or(PlanError::MissingTargets("LIMA"))?;
        let lad = anatomy.lad.as_ref().ok_or(PlanError::MissingTargets("LAD"))?;
        let mut targets = Vec::new();
        targets.extend(lima.targets.iter().map(|p| (Point3::from(v3(*p)), TargetKind::Lima)));
        targets.extend(lad.targets.iter().map(|p| (Point3::from(v3(*p)), TargetKind::Lad)));
        let mut problem = Self::from_parts(targets, &anatomy.body, model, cfg)?;
        let rules = super::locus::rules(cfg);
        problem.loci = anatomy.ics.iter().map(|c| super::locus::locus(c, &rules)).collect();
        Ok(problem)
    }

    /// The locus of `curve`'s ICS, when the problem has fitted sites.
    pub fn locus(&self, curve: &IcsCurve) -> Option<&super::locus::PortLocus> {
        self.loci.iter().find(|l| l.side == curve.side && l.number == curve.number)
    }

    /// The u interval a port of `curve` may take: its locus's range, all of [0, 1] without fitted sites, `None`
    /// when no stretch of the curve passes.
    pub fn u_range(&self, curve: &IcsCurve) -> Option<(f64, f64)> {
        match self.locus(curve) {
            Some(l) => l.range,
            None => Some((0.0, 1.0)),
        }
    }

    /// Builds the problem from explicit targets (tests, benchmarks).
    pub fn from_parts(
        targets: Vec<(Point3<f64>, TargetKind)>,
        body: &'a BodySurface,
        model: RobotModel,
        cfg: &PlanConfig,
    ) -> Result<Self, PlanError> {
        validate(cfg)?;
        if model.dof() < 6 {
            return Err(PlanError::Config {
                field: "robot",
                value: format!("{} ({} joints)", model.name, model.dof()),
                reason: "kfp/kfo need a 6-joint instrument arm",
            });
        }
        if targets.is_empty() {
            return Err(PlanError::MissingTargets("LIMA/LAD"));
        }
        let centroid = Point3::from(targets.iter().map(|t| t.0.coords).sum::<Vector3<f64>>() / targets.len() as f64);
        let unit = cfg.insertion_unit_mm.unwrap_or(model.characteristic_length_mm);
        let settings = EvalSettings {
            up: Vector3::new(0.0, -1.0, 0.0),
            gamma_fp: cfg.gamma_fp,
            gamma_fo: cfg.gamma_fo,
            insertion_unit_mm: unit,
        };
        let ins = model.joints.iter().find(|j| j.kind == JointKind::Prismatic);
        let insertion_range_mm = ins.map(|j| j.max - j.min).unwrap_or(1.0).max(1e-6);
        let reach_mm = ik::max_reach(&model);
        // The skin field answers this far beyond the extended body's end caps: an arm part whose axis lies beyond a
        // cap touches it from up to its radius away (plus the margins kept), and the verification's skin points
        // include the caps' rings.
        let c = &model.collision;
        let thickest = c.capsules.iter().map(|k| k.radius_mm).chain(c.spheres.iter().map(|k| k.radius_mm));
        let skin_reach_mm = thickest.fold(0.0, f64::max) + cfg.body_margin_mm.max(0.0) + cfg.body_buffer_mm.max(0.0);
        Ok(Problem {
            settings,
            targets,
            centroid,
            body,
            omega: cfg.max_deflection_deg.to_radians(),
            alpha0: cfg.manipulation_angle_deg.to_radians(),
            beta_lad: cfg.elevation_lad_deg.to_radians(),
            beta_lima: cfg.elevation_lima_deg.to_radians(),
            cgci_iso: 3.0 * (cfg.gamma_fp + cfg.gamma_fo),
            ray_dirs: {
                let n = body.rings.first().map(|r| r.radius_mm.len()).unwrap_or(0);
                (0..n).map(|k| (std::f64::consts::TAU * k as f64 / n as f64).sin_cos()).collect()
            },
            table_centre_x: if body.rings.is_empty() {
                0.0
            } else {
                body.rings.iter().map(|r| r.centre[0]).sum::<f64>() / body.rings.len() as f64
            },
            reach_mm,
            insertion_range_mm,
            skin: super::skin::SkinField::new(
                body,
                cfg.body_extend_mm,
                cfg.skin_grid_mm,
                SKIN_FIELD_MARGIN_MM.max(skin_reach_mm + cfg.skin_grid_mm),
                skin_reach_mm,
            )
            .map(std::sync::Arc::new),
            skin_cloud: std::sync::Arc::new(collision::PointCloud::new(skin_points(body, cfg.body_extend_mm))),
            model,
            cfg: cfg.clone(),
            loci: Vec::new(),
            sites: None,
            fixed_u: None,
        })
    }

    /// Signed distance from `p` to the table: the slab `|x - x_mid| <= table_half_width_mm`, `y >= y_table` (the
    /// table top and everything under it), in the axial plane; negative inside.
    pub fn table_distance(&self, p: &Point3<f64>) -> f64 {
        let dx = (p.x - self.table_centre_x).abs() - self.cfg.table_half_width_mm;
        let dy = self.body.posterior_y_mm - p.y;
        if dx <= 0.0 && dy <= 0.0 {
            dx.max(dy)
        } else {
            (dx.max(0.0).powi(2) + dy.max(0.0).powi(2)).sqrt()
        }
    }

    /// Exact signed distance from segment `a-b` to the table slab: outside, the minimum of a convex region's
    /// distance along a segment is at an end, at the point nearest a corner, or where the segment crosses a side's
    /// line; inside, where the two depth branches cross or at the midline fold.
    pub fn segment_table_distance(&self, a: &Point3<f64>, b: &Point3<f64>) -> f64 {
        let d = b - a;
        let (yt, hw, cx) = (self.body.posterior_y_mm, self.cfg.table_half_width_mm, self.table_centre_x);
        let mut best = self.table_distance(a).min(self.table_distance(b));
        let mut at = |t: f64| {
            if t.is_finite() && (0.0..=1.0).contains(&t) {
                best = best.min(self.table_distance(&(a + d * t)));
            }
        };
        let l2 = d.x * d.x + d.y * d.y;
        for corner_x in [cx - hw, cx + hw] {
            if l2 > 0.0 {
                at(((corner_x - a.x) * d.x + (yt - a.y) * d.y) / l2);
            }
            at((corner_x - a.x) / d.x);
        }
        at((yt - a.y) / d.y);
        // Inside, the signed distance is max(dx, dy) with dx folded at the midline: its minimum along the segment
        // is where the two branches cross or at the fold.
        for sg in [1.0, -1.0] {
            at((yt - a.y - sg * (a.x - cx) + hw) / (sg * d.x + d.y));
        }
        at((cx - a.x) / d.x);
        best
    }

    /// Signed distance from `p` to the skin (> 0 outside), mm, as the optimiser sees it: the skin distance field
    /// (within [`super::skin::SkinField::error_bound_mm`] of [`Self::skin_distance_exact`], typically within 1 mm);
    /// `None` more than `body_extend_mm` plus the field's reach (the thickest arm part and the margins kept) beyond
    /// the scanned z range.
    #[inline]
    pub fn skin_distance(&self, p: &Point3<f64>) -> Option<f64> {
        self.skin.as_ref()?.distance(p)
    }

    /// Signed distance from `p` to the skin (> 0 outside), mm. Outside: the exact 3-D distance to the skin rings'
    /// polygons (each ring at its own z: the rings the verification's skin points lie on), so a surface that bulges
    /// at another height (the breast, the shoulder, an arm at the side, the thighs) is seen, up to
    /// [`SKIN_EXACT_MM`]; a point further away gets a value at least that large. The search is bounded by the
    /// in-plane distance at `p.z` (the polygon interpolated between the two rings around `p.z`). Inside the skin:
    /// minus the in-plane distance. Radially more than 150 mm inside or `SKIN_EXACT_MM + 150` mm outside: the radial
    /// distance. `None` more than `body_extend_mm` beyond the scanned z range; beyond the scan the end rings continue
    /// as prisms (the point is moved to the end ring's height).
    pub fn skin_distance_exact(&self, p: &Point3<f64>) -> Option<f64> {
        let (z0, z1) = self.body.z_range()?;
        let ext = self.cfg.body_extend_mm;
        if p.z < z0 - ext || p.z > z1 + ext {
            return None;
        }
        let p = &Point3::new(p.x, p.y, p.z.clamp(z0, z1));
        let rc = self.body.radial_clearance([p.x, p.y, p.z])?;
        if !(-150.0..=SKIN_EXACT_MM + 150.0).contains(&rc) {
            return Some(rc);
        }
        let rings = &self.body.rings;
        let i = rings.partition_point(|r| r.z <= p.z).clamp(1, rings.len().max(2) - 1).min(rings.len() - 1);
        let (r0, r1) = if rings.len() == 1 { (&rings[0], &rings[0]) } else { (&rings[i - 1], &rings[i]) };
        let t = if r1.z > r0.z { ((p.z - r0.z) / (r1.z - r0.z)).clamp(0.0, 1.0) } else { 0.0 };
        // Inside the skin (rare at a feasible plan) every edge is searched.
        if rc < 0.0 {
            return Some(-self.ring_d2(r0, r1, t, p, usize::MAX).sqrt());
        }
        let own = self.ring_d2(r0, r1, t, p, SKIN_WINDOW);
        // Rings outwards from p.z in both directions, while their height difference alone is below the best (and
        // below SKIN_EXACT_MM: further away only "far" matters).
        let mut best = own.min(SKIN_EXACT_MM * SKIN_EXACT_MM);
        for dir in [-1isize, 1] {
            let mut j = if dir < 0 { i as isize - 1 } else { i as isize };
            while j >= 0 && (j as usize) < rings.len() {
                let r = &rings[j as usize];
                let dz2 = (r.z - p.z).powi(2);
                if dz2 >= best {
                    break;
                }
                best = best.min(dz2 + self.ring_d2(r, r, 0.0, p, SKIN_WINDOW));
                j += dir;
            }
        }
        Some(best.min(own).sqrt())
    }

    /// Squared in-plane distance from `p` to the skin polygon interpolated between rings `r0` and `r1` (weight `t`),
    /// searching the edges within `window` rays of `p`'s own direction (the nearest skin point of a point within
    /// 150 mm of a chest-sized ring lies there; tested against all edges in tests/plan.rs).
    fn ring_d2(
        &self,
        r0: &crate::fit::surface::SkinRing,
        r1: &crate::fit::surface::SkinRing,
        t: f64,
        p: &Point3<f64>,
        window: usize,
    ) -> f64 {
        let n = r0.radius_mm.len().min(r1.radius_mm.len());
        if n == 0 {
            return f64::INFINITY;
        }
        let c = [r0.centre[0] * (1.0 - t) + r1.centre[0] * t, r0.centre[1] * (1.0 - t) + r1.centre[1] * t];
        let vert = |k: usize| {
            let k = k % n;
            let (s, co) = self.ray_dirs[k];
            let r = r0.radius_mm[k] * (1.0 - t) + r1.radius_mm[k] * t;
            (c[0] + r * co, c[1] + r * s)
        };
        let ang = (p.y - c[1]).atan2(p.x - c[0]).rem_euclid(std::f64::consts::TAU);
        let k0 = (ang / std::f64::consts::TAU * n as f64).floor() as usize + n;
        let w = window.min(n / 2);
        let mut d2 = f64::INFINITY;
        let mut prev = vert(k0 - w);
        for k in (k0 - w + 1)..=(k0 + w + 1) {
            let cur = vert(k);
            let (ex, ey) = (cur.0 - prev.0, cur.1 - prev.1);
            let l2 = ex * ex + ey * ey;
            let u = if l2 > 0.0 { (((p.x - prev.0) * ex + (p.y - prev.1) * ey) / l2).clamp(0.0, 1.0) } else { 0.0 };
            let (qx, qy) = (prev.0 + ex * u - p.x, prev.1 + ey * u - p.y);
            d2 = d2.min(qx * qx + qy * qy);
            prev = cur;
        }
        d2
    }

    /// Preferred elevation at a target.
    pub fn beta0(&self, kind: TargetKind) -> f64 {
        match kind {
            TargetKind::Lad => self.beta_lad,
            TargetKind::Lima => self.beta_lima,
        }
    }

    /// Requested approach at target `p` for the arm whose port (RCM) is at `port`.
    pub fn approach(&self, p: &Point3<f64>, kind: TargetKind, port: &Point3<f64>) -> Vector3<f64> {
        let d = (p - port).normalize();
        let tissue = match kind {
            TargetKind::Lima => Vector3::new(0.0, -self.cfg.approach_tilt_lima, 0.0),
            TargetKind::Lad => Vector3::new(0.0, self.cfg.approach_tilt_lad, 0.0),
        };
        (d + tissue).normalize()
    }

    /// The port at parameter `u` (clamped to [0, 1]) of `curve`, with base quaternion `q` (used normalised).
    pub fn port(&self, curve: &IcsCurve, u: f64, q: &[f64]) -> PortPose {
        let u = u.clamp(0.0, 1.0);
        PortPose {
            position_mm: Point3::from(v3(curve.point(u))),
            orientation: quat(q),
            inward_normal: -v3(curve.normal(u)),
        }
    }

    /// Everything one arm contributes at its port, target by target: inverse kinematics, indices, its posed geometry,
    /// its skin and table margins, and its own constraint families. An arm's values do not depend on the other arm
    /// (its approach is from its own port), so a pair's evaluation is two passes and a [`Self::combine`] that adds
    /// what couples them (inter-arm distance, manipulation angle); the search and the finite differences reuse a pass.
    pub fn arm_pass(&self, curve: &IcsCurve, u: f64, q: &[f64]) -> ArmPass {
        let cfg = &self.cfg;
        let port = self.port(curve, u, q);
        let pose = port.pose();
        let mut pass = ArmPass {
            port,
            targets: Vec::with_capacity(self.targets.len()),
            lim: SmoothMax::new(cfg.smooth_margin),
            defl: SmoothMax::new(cfg.smooth_angle_rad),
            body: SmoothMax::new(cfg.smooth_mm),
            table: SmoothMax::new(cfg.smooth_mm),
            fp: 0.0,
            fo: 0.0,
            elev_sq: 0.0,
        };
        let mut geometry = PosedGeometry::default();
        for (pos, kind) in &self.targets {
            let approach = self.approach(pos, *kind, &port.position_mm);
            let target = Target { position_mm: *pos, approach, kind: *kind };
            let e = PairEvaluator::evaluate_arm(&self.model, &port, &pose, &target, &self.settings, &mut geometry);
            let mut at = ArmAtTarget { eval: e, approach, geometry, body: (f64::NAN, 0), table: f64::NAN };
            if e.solved {
                // Every joint's margin enters the smooth maximum (not only the worst one per target, whose
                // switching from joint to joint would kink the constraint).
                for (j, joint) in self.model.joints.iter().enumerate() {
                    pass.lim.push(-joint.margin_normalised(e.q[j]));
                }
                pass.defl.push(e.deflection_rad - self.omega);
                pass.fp += e.kfp.min(KAPPA_CAP);
                pass.fo += e.kfo.min(KAPPA_CAP);
                pass.elev_sq += (e.elevation_rad - self.beta0(*kind)).powi(2);
                let (bc, tm) = self.body_arm(&geometry, &mut pass.body, &mut pass.table);
                at.body = bc;
                at.table = tm;
            } else {
                let dist = (pos - port.position_mm).norm();
                let over = match e.error {
                    Some(IkError::Unreachable { .. }) => (dist - self.reach_mm) / self.insertion_range_mm,
                    _ => 0.0,
                };
                pass.lim.push(over.max(0.0) + 1e-3);
                pass.defl.push(PI - self.omega);
                pass.fp += KAPPA_CAP;
                pass.fo += KAPPA_CAP;
                pass.elev_sq += PI * PI;
            }
            pass.targets.push(at);
        }
        pass
    }

    /// Body and table margins of one posed arm: (smallest skin clearance, samples outside the scan, table margin).
    fn body_arm(&self, g: &PosedGeometry, body: &mut SmoothMax, table: &mut SmoothMax) -> ((f64, usize), f64) {
        let need = self.cfg.body_margin_mm + self.cfg.body_buffer_mm;
        let n = self.cfg.body_samples_per_capsule;
        let mut min_clear = f64::INFINITY;
        let mut unchecked = 0;
        let mut table_min = f64::INFINITY;
        let mut check =
            |pt: &Point3<f64>, r: f64, min_clear: &mut f64, unchecked: &mut usize| match self.skin_distance(pt) {
                Some(rc) => {
                    let m = rc - r;
                    *min_clear = min_clear.min(m);
                    body.push(need - m);
                }
                None => *unchecked += 1,
            };
        let mut tab = |d: f64, table_min: &mut f64| {
            *table_min = table_min.min(d);
            table.push(self.cfg.table_margin_mm - d);
        };
        for c in g.capsules() {
            for s in 0..n {
                let t = s as f64 / (n - 1) as f64;
                let pt = c.a + (c.b - c.a) * t;
                check(&pt, c.radius, &mut min_clear, &mut unchecked);
            }
            tab(self.segment_table_distance(&c.a, &c.b) - c.radius, &mut table_min);
        }
        for s in g.spheres() {
            check(&s.center, s.radius, &mut min_clear, &mut unchecked);
            tab(self.table_distance(&s.center) - s.radius, &mut table_min);
        }
        ((min_clear, unchecked), table_min)
    }

    /// A pair's values from its two arms' passes: the inter-arm distance (smooth over the primitive pairs, at most
    /// the hard minimum, so conservative for the constraint) and the manipulation angle at every target, the
    /// objective, and the constraint families. Fills `work` (one entry per target).
    pub fn combine(&self, r: &ArmPass, l: &ArmPass, x: &[f64], work: &mut Vec<TargetWork>) -> Values {
        let cfg = &self.cfg;
        let mut clear = SmoothMax::new(cfg.smooth_mm);
        let mut soft_c = SmoothMax::new(cfg.smooth_mm);
        let mut manip_sq = 0.0;
        let mut exact_min = f64::INFINITY;
        work.clear();
        let nt = self.targets.len() as f64;
        for (a, b) in r.targets.iter().zip(&l.targets) {
            let mut tw = TargetWork {
                right: a.eval,
                left: b.eval,
                approach_right: a.approach,
                approach_left: b.approach,
                distance_mm: f64::NAN,
                distance_exact_mm: f64::NAN,
                manipulation_rad: f64::NAN,
                body_right: a.body,
                body_left: b.body,
                table_right: a.table,
                table_left: b.table,
            };
            if a.eval.solved && b.eval.solved {
                let (d, exact) = collision::soft_min_distance(&a.geometry, &b.geometry, cfg.smooth_mm);
                let m = manipulation_angle(&a.eval.shaft, &b.eval.shaft);
                tw.distance_mm = d;
                tw.distance_exact_mm = exact;
                exact_min = exact_min.min(exact);
                tw.manipulation_rad = m;
                clear.push(cfg.min_clearance_mm - d);
                soft_c.push(-d);
                manip_sq += (m - self.alpha0).powi(2);
            } else {
                // An arm without joint values at a target: counted as 100 mm of overlap (as in the objective), so
                // the clearance can never look good there.
                clear.push(cfg.min_clearance_mm + 100.0);
                soft_c.push(100.0);
                exact_min = exact_min.min(-100.0);
                manip_sq += PI * PI;
            }
            work.push(tw);
        }
        let mut v = Values { fp: [r.fp / nt, l.fp / nt], fo: [r.fo / nt, l.fo / nt], ..Values::default() };
        v.cgci_right = cgci(v.fp[0], v.fo[0], cfg.gamma_fp, cfg.gamma_fo);
        v.cgci_left = cgci(v.fp[1], v.fo[1], cfg.gamma_fp, cfg.gamma_fo);
        v.cgci = 0.5 * (v.cgci_right + v.cgci_left);
        v.clearance_mm = exact_min;
        v.clearance_smooth_mm = -soft_c.value();
        v.manip_sq = manip_sq / nt;
        v.elev_sq = (r.elev_sq + l.elev_sq) / (2.0 * nt);
        v.f = cfg.w_cgci * v.cgci / self.cgci_iso
            - cfg.w_clearance * v.clearance_smooth_mm / cfg.clearance_reference_mm
            + cfg.w_manipulation * v.manip_sq
            + cfg.w_elevation * v.elev_sq;
        let qn = |s: &[f64]| s.iter().map(|c| c * c).sum::<f64>() - 1.0;
        v.eq = [qn(&x[2..6]), qn(&x[6..10])];
        let aggs = [&r.lim, &l.lim, &r.defl, &l.defl, &clear, &r.body, &l.body, &r.table, &l.table];
        for (i, a) in aggs.iter().enumerate() {
            // An empty family (e.g. every body sample outside the scan) constrains nothing.
            let (s, h) = if a.sum == 0.0 { (-1.0, -1.0) } else { (a.value(), a.hard()) };
            v.ineq[i] = s;
            v.hard[i] = h;
        }
        v
    }
}

/// Which arm of a pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arm {
    /// The robot's right instrument (the upper ICS, `x[0]`, `x[2..6]`).
    Right,
    /// The robot's left instrument (the lower ICS, `x[1]`, `x[6..10]`).
    Left,
}

impl Arm {
    /// The indices of this arm's variables in `x`.
    pub fn variables(self) -> [usize; 5] {
        match self {
            Arm::Right => [0, 2, 3, 4, 5],
            Arm::Left => [1, 6, 7, 8, 9],
        }
    }
}

/// One arm at one target, as [`Problem::arm_pass`] leaves it.
#[derive(Debug, Clone, Copy)]
pub struct ArmAtTarget {
    pub eval: ArmTargetEval,
    pub approach: Vector3<f64>,
    pub geometry: PosedGeometry,
    /// (smallest skin clearance of the arm's primitives, samples outside the scanned range); NaN when unsolved.
    pub body: (f64, usize),
    /// Smallest distance of the arm's primitives to the table slab, mm; NaN when unsolved.
    pub table: f64,
}

/// One arm's contribution to a pair's evaluation (see [`Problem::arm_pass`]).
#[derive(Debug, Clone)]
pub struct ArmPass {
    pub port: PortPose,
    pub targets: Vec<ArmAtTarget>,
    lim: SmoothMax,
    defl: SmoothMax,
    body: SmoothMax,
    table: SmoothMax,
    fp: f64,
    fo: f64,
    elev_sq: f64,
}

impl ArmPass {
    /// The sum of the hard violations of this arm's own constraint families, each divided by its
    /// [`VIOLATION_SCALE`].
    pub fn violation(&self) -> f64 {
        let fam = |m: &SmoothMax, i: usize| if m.sum == 0.0 { 0.0 } else { m.hard().max(0.0) / VIOLATION_SCALE[i] };
        // The right arm's indices; the left arm's families have the same units.
        fam(&self.lim, 0) + fam(&self.defl, 2) + fam(&self.body, 5) + fam(&self.table, 7)
    }

    /// This arm's CGCI (eq. 7) over the targets.
    pub fn cgci(&self, cfg: &PlanConfig) -> f64 {
        let n = self.targets.len().max(1) as f64;
        cgci(self.fp / n, self.fo / n, cfg.gamma_fp, cfg.gamma_fo)
    }
}

fn validate(cfg: &PlanConfig) -> Result<(), PlanError> {
    let bad = |field: &'static str, value: f64, reason: &'static str| {
        Err(PlanError::Config { field, value: value.to_string(), reason })
    };
    for (f, v) in [
        ("w_cgci", cfg.w_cgci),
        ("w_clearance", cfg.w_clearance),
        ("w_manipulation", cfg.w_manipulation),
        ("w_elevation", cfg.w_elevation),
    ] {
        if !(v >= 0.0 && v.is_finite()) {
            return bad(f, v, "weights must be finite and non-negative");
        }
    }
    for (f, v) in [
        ("gamma_fp", cfg.gamma_fp),
        ("gamma_fo", cfg.gamma_fo),
        ("clearance_reference_mm", cfg.clearance_reference_mm),
        ("smooth_margin", cfg.smooth_margin),
        ("smooth_angle_rad", cfg.smooth_angle_rad),
        ("smooth_mm", cfg.smooth_mm),
    ] {
        if !(v > 0.0 && v.is_finite()) {
            return bad(f, v, "must be positive");
        }
    }
    // Below 1 mm the field of a whole-body CT's surroundings would take gigabytes; above 10 mm it is too coarse.
    if !(cfg.skin_grid_mm >= 1.0 && cfg.skin_grid_mm <= 10.0) {
        return bad("skin_grid_mm", cfg.skin_grid_mm, "must be between 1 and 10 mm");
    }
    if !(cfg.max_deflection_deg > 0.0 && cfg.max_deflection_deg <= 90.0) {
        return bad("max_deflection_deg", cfg.max_deflection_deg, "Omega must be in (0, 90] deg");
    }
    if cfg.screen_starts > 0 && cfg.screen_starts < cfg.restarts {
        return bad("screen_starts", cfg.screen_starts as f64, "0 (no screening) or at least restarts");
    }
    if cfg.screen_starts > 0 && !(1..cfg.max_iterations).contains(&cfg.screen_iterations) {
        return bad("screen_iterations", cfg.screen_iterations as f64, "at least 1 and fewer than max_iterations");
    }
    if cfg.restarts == 0 {
        return bad("restarts", 0.0, "at least one start per pair");
    }
    if !(cfg.polish_smoothing >= 1.0 && cfg.polish_smoothing.is_finite()) {
        return bad("polish_smoothing", cfg.polish_smoothing, "at least 1 (1 = the global phase's temperatures)");
    }
    if cfg.polish_iterations > 0 && cfg.polish_basins == 0 {
        return bad("polish_basins", 0.0, "at least one basin per pair when polish_iterations > 0");
    }
    if cfg.search_u_samples < 2 || cfg.search_u_samples > 64 {
        return bad(
            "search_u_samples",
            cfg.search_u_samples as f64,
            "2 to 64 positions per ICS curve between its two ends",
        );
    }
    if cfg.search_roll_samples < 4 || cfg.search_roll_samples > 360 {
        return bad("search_roll_samples", cfg.search_roll_samples as f64, "4 to 360 rolls per position");
    }
    if cfg.exchange_iterations == 0 && cfg.exchange_rounds > 0 {
        return bad("exchange_iterations", 0.0, "at least one SQP iteration per exchange run");
    }
    if !(cfg.tie_tolerance >= 0.0 && cfg.tie_tolerance.is_finite()) {
        return bad("tie_tolerance", cfg.tie_tolerance, "must be a non-negative objective difference");
    }
    if cfg.search_orientations == 0 || cfg.search_orientations > cfg.search_roll_samples {
        return bad("search_orientations", cfg.search_orientations as f64, "1 to search_roll_samples rolls per arm");
    }
    if cfg.body_samples_per_capsule < 2 {
        return bad("body_samples_per_capsule", cfg.body_samples_per_capsule as f64, "at least the two ends");
    }
    if let Some(u) = cfg.insertion_unit_mm {
        if !(u > 0.0 && u.is_finite()) {
            return bad("insertion_unit_mm", u, "must be positive");
        }
    }
    Ok(())
}

/// Normalised quaternion from `x[i..i + 4]` (w, x, y, z); identity when the slice is (near) zero.
pub fn quat(x: &[f64]) -> UnitQuaternion<f64> {
    let q = Quaternion::new(x[0], x[1], x[2], x[3]);
    if q.norm() < 1e-12 {
        return UnitQuaternion::identity();
    }
    UnitQuaternion::from_quaternion(q)
}

impl<'a> PairScene<'a> {
    /// The two ports for `x` (right, left).
    pub fn ports(&self, x: &[f64]) -> (PortPose, PortPose) {
        (self.problem.port(self.right, x[0], &x[2..6]), self.problem.port(self.left, x[1], &x[6..10]))
    }

    /// Evaluates everything at `x`, filling `work` (one entry per target).
    pub fn evaluate(&self, x: &[f64], work: &mut Vec<TargetWork>) -> Values {
        let r = self.arm_pass(Arm::Right, x);
        let l = self.arm_pass(Arm::Left, x);
        self.problem.combine(&r, &l, x, work)
    }

    /// `x` with `arm`'s base orientation turned by `angle` about the line from its port to the targets' centroid
    /// (the search's roll).
    pub fn turned(&self, x: &[f64], arm: Arm, angle: f64) -> Vec<f64> {
        let (pr, pl) = self.ports(x);
        let port = if arm == Arm::Right { pr } else { pl };
        let mut y = x.to_vec();
        let Some(axis) = Unit::try_new(self.problem.centroid - port.position_mm, 1e-9) else { return y };
        let q = UnitQuaternion::from_axis_angle(&axis, angle) * port.orientation;
        let o = if arm == Arm::Right { 2 } else { 6 };
        let qc = q.quaternion();
        y[o..o + 4].copy_from_slice(&[qc.w, qc.i, qc.j, qc.k]);
        y
    }

    /// One arm's pass at `x` (its port on its own ICS curve, its own quaternion).
    pub fn arm_pass(&self, arm: Arm, x: &[f64]) -> ArmPass {
        match arm {
            Arm::Right => self.problem.arm_pass(self.right, x[0], &x[2..6]),
            Arm::Left => self.problem.arm_pass(self.left, x[1], &x[6..10]),
        }
    }
}

/// Cached state of [`PairNlp`]: one value evaluation and one derivative evaluation.
#[derive(Debug)]
struct Cache {
    work: Vec<TargetWork>,
    x: [f64; N_VAR],
    vals: Option<Values>,
    /// The two arms' passes at `x` (the derivative sweep combines each moved arm with the other's).
    passes: Option<[ArmPass; 2]>,
    jx: [f64; N_VAR],
    jvalid: bool,
    grad: [f64; N_VAR],
    jeq: [f64; N_EQ * N_VAR],
    jin: [f64; N_IN * N_VAR],
}

/// The NLP of one pair for [`sqp::solve`]: objective and constraints come from one evaluation (cached by `x`), and
/// the gradient and Jacobians from one forward-difference sweep (backward at the upper bound of u), one arm pass per
/// column except one quaternion column per arm, which follows from the values' homogeneity in q (see `derivatives`).
#[derive(Debug)]
pub struct PairNlp<'a> {
    pub scene: PairScene<'a>,
    cache: RefCell<Cache>,
}

const FD_STEP: f64 = 1.4901161193847656e-8; // sqrt(eps)

impl<'a> PairNlp<'a> {
    pub fn new(scene: PairScene<'a>) -> Self {
        let cap = scene.problem.targets.len();
        PairNlp {
            scene,
            cache: RefCell::new(Cache {
                work: Vec::with_capacity(cap),
                x: [f64::NAN; N_VAR],
                vals: None,
                passes: None,
                jx: [f64::NAN; N_VAR],
                jvalid: false,
                grad: [0.0; N_VAR],
                jeq: [0.0; N_EQ * N_VAR],
                jin: [0.0; N_IN * N_VAR],
            }),
        }
    }

    /// Values at `x` (cached).
    pub fn values(&self, x: &[f64]) -> Values {
        let mut c = self.cache.borrow_mut();
        if let Some(v) = c.vals {
            if c.x[..] == x[..] {
                return v;
            }
        }
        let passes = [self.scene.arm_pass(Arm::Right, x), self.scene.arm_pass(Arm::Left, x)];
        let v = self.scene.problem.combine(&passes[0], &passes[1], x, &mut c.work);
        c.x.copy_from_slice(x);
        c.vals = Some(v);
        c.passes = Some(passes);
        v
    }

    fn derivatives(&self, x: &[f64]) {
        {
            let c = self.cache.borrow();
            if c.jvalid && c.jx[..] == x[..] {
                return;
            }
        }
        let f0 = self.values(x);
        let mut grad = [0.0; N_VAR];
        let mut jeq = [0.0; N_EQ * N_VAR];
        let mut jin = [0.0; N_IN * N_VAR];
        let mut xs = [0.0; N_VAR];
        xs.copy_from_slice(x);
        let (_, hi) = self.scene.bounds();
        // A variable moves one arm only: its column re-evaluates that arm and combines it with the other's pass at x
        // (kept by `values`; the sweep does not touch the cache until it is done).
        let scene = &self.scene;
        let cache = self.cache.borrow();
        let base = cache.passes.as_ref().expect("values(x) keeps the passes at x");
        let mut work = Vec::with_capacity(scene.problem.targets.len());
        let mut at = |xs: &[f64], arm: Arm| {
            let moved = scene.arm_pass(arm, xs);
            match arm {
                Arm::Right => scene.problem.combine(&moved, &base[1], xs, &mut work),
                Arm::Left => scene.problem.combine(&base[0], &moved, xs, &mut work),
            }
        };
        // An arm's values depend on its quaternion only through the unit quaternion `quat(q)`: they are homogeneous
        // of degree 0 in q, so `sum_k q_k df/dq_k = 0` for the objective and every inequality. The column of each
        // arm's largest |q_k| is therefore derived from its other three instead of costing an arm pass (the other
        // three columns enter with weights |q_j / q_m| <= 1, so its error is at most three times theirs). The
        // equalities `|q|^2 - 1` have exact derivatives, `2 q_k`.
        let derived: [Option<usize>; 2] = [2, 6].map(|o| {
            let m = (o..o + 4).max_by(|&a, &b| x[a].abs().total_cmp(&x[b].abs())).expect("four components");
            (x[m].abs() > 1e-3).then_some(m)
        });
        for k in 0..N_VAR {
            if derived.contains(&Some(k)) {
                continue;
            }
            let arm = if Arm::Right.variables().contains(&k) { Arm::Right } else { Arm::Left };
            // Forward differences (backward at the upper bound of u): one arm pass per column. Their O(h) error,
            // about 1e-8 relative at the sqrt(eps) step, is far below the SQP's stationarity tolerance (1e-4).
            let h = FD_STEP * x[k].abs().max(1.0);
            let h = if x[k] + h > hi[k] { -h } else { h };
            xs[k] = x[k] + h;
            let v1 = at(&xs, arm);
            xs[k] = x[k];
            grad[k] = (v1.f - f0.f) / h;
            for i in 0..N_IN {
                jin[i * N_VAR + k] = (v1.ineq[i] - f0.ineq[i]) / h;
            }
        }
        for (i, (o, m)) in [2, 6].into_iter().zip(derived).enumerate() {
            for k in o..o + 4 {
                jeq[i * N_VAR + k] = 2.0 * x[k];
            }
            let Some(m) = m else { continue };
            let others = (o..o + 4).filter(|&k| k != m);
            grad[m] = -others.clone().map(|k| x[k] * grad[k]).sum::<f64>() / x[m];
            for r in 0..N_IN {
                jin[r * N_VAR + m] = -others.clone().map(|k| x[k] * jin[r * N_VAR + k]).sum::<f64>() / x[m];
            }
        }
        drop(cache);
        let mut c = self.cache.borrow_mut();
        c.jx.copy_from_slice(x);
        c.jvalid = true;
        c.grad = grad;
        c.jeq = jeq;
        c.jin = jin;
    }
}

impl PairScene<'_> {
    /// This pair's variable bounds: each u within its ICS's port locus ([`Problem::u_range`]), quaternion
    /// components in [-2, 2].
    pub fn bounds(&self) -> ([f64; N_VAR], [f64; N_VAR]) {
        let (mut lo, mut hi) = bounds();
        for (k, c) in [self.right, self.left].into_iter().enumerate() {
            let (a, b) = match self.problem.fixed_u {
                Some(u) => (u[k], u[k]),
                None => self.problem.u_range(c).unwrap_or((0.0, 1.0)),
            };
            lo[k] = a;
            hi[k] = b;
        }
        (lo, hi)
    }
}

/// Variable bounds without port loci: u in [0, 1], quaternion components in [-2, 2].
pub fn bounds() -> ([f64; N_VAR], [f64; N_VAR]) {
    let mut lo = [-2.0; N_VAR];
    let mut hi = [2.0; N_VAR];
    lo[0] = 0.0;
    lo[1] = 0.0;
    hi[0] = 1.0;
    hi[1] = 1.0;
    (lo, hi)
}

impl Nlp for PairNlp<'_> {
    fn dims(&self) -> NlpDims {
        NlpDims { n: N_VAR, n_eq: N_EQ, n_in: N_IN }
    }
    fn bounds(&self, lo: &mut [f64], hi: &mut [f64]) {
        let (l, h) = self.scene.bounds();
        lo.copy_from_slice(&l);
        hi.copy_from_slice(&h);
    }
    fn objective(&self, x: &[f64]) -> f64 {
        self.values(x).f
    }
    fn constraints(&self, x: &[f64], eq: &mut [f64], ineq: &mut [f64]) {
        let v = self.values(x);
        eq.copy_from_slice(&v.eq);
        ineq.copy_from_slice(&v.ineq);
    }
    fn gradient(&self, x: &[f64], grad: &mut [f64]) -> bool {
        self.derivatives(x);
        grad.copy_from_slice(&self.cache.borrow().grad);
        true
    }
    fn jacobian(&self, x: &[f64], jac_eq: &mut [f64], jac_in: &mut [f64]) -> bool {
        self.derivatives(x);
        let c = self.cache.borrow();
        jac_eq.copy_from_slice(&c.jeq);
        jac_in.copy_from_slice(&c.jin);
        true
    }
}

/// Tolerance on `| |Q| - 1 |` for a plan to count as feasible.
pub const QUAT_TOL: f64 = 1e-6;

/// Whether hard values and the quaternion norms are feasible; the worst violation and its constraint name.
pub fn hard_feasibility(v: &Values, x: &[f64], tol: f64) -> (bool, f64, String) {
    let mut worst = f64::NEG_INFINITY;
    let mut name = String::new();
    for (i, h) in v.hard.iter().enumerate() {
        if *h > worst {
            worst = *h;
            name = CONSTRAINT_NAMES[i].to_string();
        }
    }
    for (i, o) in [2usize, 6].iter().enumerate() {
        let n = x[*o..*o + 4].iter().map(|c| c * c).sum::<f64>().sqrt();
        if (n - 1.0).abs() - QUAT_TOL > worst {
            worst = (n - 1.0).abs() - QUAT_TOL;
            name = format!("unit_quaternion_{}", if i == 0 { "right" } else { "left" });
        }
    }
    let ok = worst <= tol && v.f.is_finite();
    (ok, worst.max(0.0), name)
}

fn sqp_options(cfg: &PlanConfig) -> SqpOptions {
    SqpOptions {
        max_iterations: cfg.max_iterations,
        tol_feasibility: cfg.tol_feasibility,
        tol_stationarity: cfg.tol_stationarity,
        tol_complementarity: cfg.tol_stationarity,
        // The line search alone made 6.9 evaluations per iteration here (most steps cut back, often to 1/64: the
        // smoothed maxima and the arms' distances bend sharply), more than the derivatives cost; with the trust region
        // that follows it, 2.5, and the plan's CPU about a third less. The initial radius is the widest bound's
        // width (the quaternion components' [-2, 2]): no box at first, the first cut-back sets one (a finite value,
        // unlike infinity, survives plan.json's record of the options).
        trust_radius: Some(4.0),
        ..SqpOptions::default()
    }
}

/// Scales the two quaternions of `x` (`x[2..6]`, `x[6..10]`) to unit length.
pub fn normalise_quaternions(x: &mut [f64]) {
    for o in [2usize, 6] {
        let n = x[o..o + 4].iter().map(|c| c * c).sum::<f64>().sqrt();
        if n > 0.0 && n.is_finite() {
            x[o..o + 4].iter_mut().for_each(|c| *c /= n);
        }
    }
}

/// The stream of start `start` of pair `pair`.
pub fn stream_of(pair: usize, start: usize) -> u64 {
    (pair as u64) << 32 | start as u64
}

/// Everything [`plan`] needs besides the anatomy.
#[derive(Debug, Clone)]
pub struct RobotInput {
    pub model: RobotModel,
    pub origin: String,
    /// The robot file's text exactly as read (empty for an inline robot without a file).
    pub toml: String,
    /// The procedure's collision override as JSON, if any.
    pub collision_override: Option<String>,
}

/// One start's raw result.
#[derive(Debug, Clone)]
struct RunOut {
    restart: Restart,
    evals: (usize, usize),
}

/// Two feasible starts of a pair lie in different basins for the polish when either port differs by more than this
/// in u (0.02 of an ICS curve: 3-5 mm on the shared chests).
pub const BASIN_U: f64 = 0.02;

/// Up to `k` of `restarts`' feasible entries, best objective first, each with ports more than [`BASIN_U`] from
/// every one taken before (indices into `restarts`).
pub fn basin_bests(restarts: &[&Restart], k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..restarts.len()).filter(|&i| restarts[i].feasible).collect();
    order.sort_by(|&a, &b| restarts[a].objective.total_cmp(&restarts[b].objective).then(a.cmp(&b)));
    let mut taken: Vec<usize> = Vec::new();
    for i in order {
        if taken.len() >= k {
            break;
        }
        let x = &restarts[i].x;
        let apart = |j: &usize| {
            let y = &restarts[*j].x;
            (x[0] - y[0]).abs() > BASIN_U || (x[1] - y[1]).abs() > BASIN_U
        };
        if taken.iter().all(apart) {
            taken.push(i);
        }
    }
    taken
}

/// An exchange round that lowers no pair's best objective by more than this ends the exchange.
pub const EXCHANGE_GAIN: f64 = 1e-3;
/// In the first exchange round, each pair also restarts from its optimum with one arm's base orientation replaced
/// by that arm's orientation at the end of another of its feasible runs, one whose port ended elsewhere: up to this
/// many per arm, the best runs first, each turned more than 16 degrees from the optimum's and from each other
/// (|q . q'| < 0.99). A run can find an arm's best orientation at a port where the rest of the set-up does not fit:
/// on chest-rtplan with seed 10, pair 3/5's best right-arm orientation was reached only by a run whose port slid to
/// u = 0.16, 0.2 of the curve from the best port, and the pair ended 0.52 worse than with the other nine seeds.
pub const TRANSPLANTS: usize = 2;

/// The orientation transplants of a pair's optimum `xp` (see [`TRANSPLANTS`]) from the pair's runs `own`: per arm,
/// `xp` with that arm's quaternion replaced by a feasible run's whose port ended elsewhere (more than 1e-3 in u),
/// best runs first, each more than 16 degrees from `xp`'s and from the ones taken before.
fn transplants(xp: &[f64], own: &[&Restart]) -> Vec<Vec<f64>> {
    let mut feasible: Vec<&Restart> = own.iter().copied().filter(|r| r.feasible).collect();
    feasible.sort_by(|a, b| a.objective.total_cmp(&b.objective));
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>().abs();
    let mut out = Vec::new();
    for arm in [Arm::Right, Arm::Left] {
        let [u, o, ..] = arm.variables();
        let mut taken: Vec<&[f64]> = vec![&xp[o..o + 4]];
        for r in &feasible {
            if taken.len() > TRANSPLANTS {
                break;
            }
            let q = &r.x[o..o + 4];
            if (r.x[u] - xp[u]).abs() < 1e-3 || taken.iter().any(|t| dot(t, q) > 0.99) {
                continue;
            }
            taken.push(q);
            let mut x = xp.to_vec();
            x[o..o + 4].copy_from_slice(q);
            out.push(x);
        }
    }
    out
}

/// The neighbour optima of pair `p` for an exchange round: the optimum of every pair whose two spaces are each the
/// same as `p`'s or the next one up or down (`pairs[q].0` within one of `pairs[p].0`, `.1` within one of `.1`) and
/// whose objective is lower than `p`'s (or `p` has no feasible run), taken over whole, both arms' ports and
/// orientations (the SQP projects the ports onto `p`'s loci; `u` is the fraction along each ICS from its sternal end,
/// so a port keeps its place relative to the sternum and the axilla). Only optima that changed since the last round
/// (`changed`) are passed on. Neighbouring spaces have similar geometry, so a set-up one pair reaches is often a
/// start into a basin that its neighbour's own starts miss. On chest-lungdx, pair 3/6 ended between 0.76 (ports at u
/// 0.28/0.88, three seeds of ten) and 1.42 (u 0.47/0.30) without them; from pair 3/7's optimum (u 0.28/1.0) it reaches
/// 0.70 for nine seeds of ten. Only better optima are passed (a worse pair's set-up rarely helps, and each is a run);
/// the single-arm exchange (in [`plan_with_progress`]) still takes every changed pair's arm on a shared space, since
/// restricting that one to better pairs lost chest-midrc's best pair its optimum for one seed of ten.
fn neighbour_optima<T>(
    pairs: &[(u8, u8, T, T)],
    best: &[Option<(f64, Vec<f64>)>],
    changed: &[bool],
    p: usize,
) -> Vec<Vec<f64>> {
    let (i, j) = (pairs[p].0, pairs[p].1);
    let fp = best[p].as_ref().map_or(f64::INFINITY, |b| b.0);
    pairs
        .iter()
        .enumerate()
        .filter(|&(q, &(i2, j2, ..))| q != p && changed[q] && i2.abs_diff(i) <= 1 && j2.abs_diff(j) <= 1)
        .filter_map(|(q, _)| best[q].as_ref().filter(|b| b.0 < fp).map(|b| b.1.clone()))
        .collect()
}

/// Index into `runs` of pair `p`'s best feasible run (`jobs[i].0` is run i's pair; the first of equals), if any.
fn best_run(runs: &[RunOut], jobs: &[(usize, usize)], p: usize) -> Option<usize> {
    (0..runs.len())
        .filter(|&i| jobs[i].0 == p && runs[i].restart.feasible)
        .min_by(|&a, &b| runs[a].restart.objective.total_cmp(&runs[b].restart.objective))
}

/// The SQP of `scene` from `x0` for at most `iterations`, its result with unit quaternions: the set-up re-posed
/// within the scene's bounds (the robustness check's, [`super::robustness`]).
pub fn resolve_from(scene: &PairScene, x0: &[f64], iterations: usize) -> Vec<f64> {
    let cfg = &scene.problem.cfg;
    let opts = SqpOptions { max_iterations: iterations, ..sqp_options(cfg) };
    run_start(scene, 0, 0, x0.to_vec(), &opts, cfg).restart.x
}

/// One SQP run of `scene` from `x0`, its result normalised and checked against the hard constraints.
fn run_start(
    scene: &PairScene,
    stream: u64,
    index: usize,
    x0: Vec<f64>,
    opts: &SqpOptions,
    cfg: &PlanConfig,
) -> RunOut {
    let nlp = PairNlp::new(*scene);
    let res = sqp::solve(&nlp, &x0, opts);
    let (x, status, iterations, evals) = match &res {
        Ok(r) => {
            (r.x.clone(), format!("{:?}", r.status), r.iterations, (r.evaluations.objective, r.evaluations.constraints))
        }
        Err(e) => (x0.clone(), format!("error: {e}"), 0, (0, 0)),
    };
    // The quaternions are used normalised everywhere, so projecting them onto |Q| = 1 changes no other value and
    // satisfies eq. 19 exactly (the SQP stops within its tolerance of it).
    let mut x = x;
    normalise_quaternions(&mut x);
    let v = scene.evaluate(&x, &mut Vec::with_capacity(scene.problem.targets.len()));
    let (feasible, max_violation, _) = hard_feasibility(&v, &x, cfg.tol_feasibility);
    RunOut {
        restart: Restart {
            index,
            seed: cfg.seed,
            stream,
            x0,
            x,
            status,
            iterations,
            objective: v.f,
            max_violation,
            feasible,
            polish_iterations: 0,
        },
        evals,
    }
}

/// Plans a CABG procedure on `anatomy`: every candidate pair, ranked, the winner verified.
/// Without a label map the final ports' sites are not probed again (the fitted loci still bound them).
pub fn plan(anatomy: &Anatomy, robot: &RobotInput, cfg: &PlanConfig, procedure: &str) -> Result<Plan, PlanError> {
    plan_with_progress(anatomy, None, robot, cfg, procedure, &indicatif::ProgressBar::hidden())
}

/// [`plan`], counting the SQP starts on `progress` (its length is set to the number of starts; the result does
/// not depend on it).
pub fn plan_with_progress(
    anatomy: &Anatomy,
    sites: Option<&SiteGrid>,
    robot: &RobotInput,
    cfg: &PlanConfig,
    procedure: &str,
    progress: &indicatif::ProgressBar,
) -> Result<Plan, PlanError> {
    let mut problem = Problem::new(anatomy, robot.model.clone(), cfg)?;
    problem.sites = sites;
    let mut warnings = Vec::new();
    let fitted: Vec<u8> = anatomy.ics.iter().filter(|c| c.side == Side::Left).map(|c| c.number).collect();
    let mut pairs_ics = Vec::new();
    let mut missing = Vec::new();
    let mut unsited: Vec<(u8, u8, String)> = Vec::new();
    for &i in &cfg.right_ics {
        for &j in &cfg.left_ics {
            match (anatomy.ics(Side::Left, i), anatomy.ics(Side::Left, j)) {
                (Some(r), Some(l)) if i < j => {
                    // A pair with a space where no port may be cut is not planned: it is listed infeasible below.
                    let empty: Vec<String> = [r, l]
                        .iter()
                        .filter_map(|c| problem.locus(c).filter(|k| k.range.is_none()).map(|k| k.describe_empty()))
                        .collect();
                    if empty.is_empty() {
                        pairs_ics.push((i, j, r, l));
                    } else {
                        unsited.push((i, j, empty.join("; ")));
                    }
                }
                (r, l) => {
                    for (k, c) in [(i, r.is_none()), (j, l.is_none())] {
                        if c && !missing.contains(&k) {
                            missing.push(k);
                        }
                    }
                }
            }
        }
    }
    if !missing.is_empty() {
        warnings.push(format!("left ICS {missing:?} not fitted: pairs using them are not planned"));
    }
    if pairs_ics.is_empty() && unsited.is_empty() {
        return Err(PlanError::NoCandidates { missing, fitted });
    }
    for l in problem.loci.iter().filter(|l| l.side == Side::Left && l.passing < l.samples) {
        match l.range {
            Some((a, b)) => warnings.push(format!(
                "left ICS {}: ports kept to u in [{a:.2}, {b:.2}], where a port may be cut ({} of {} samples pass; the others: {})",
                l.number,
                l.passing,
                l.samples,
                l.excluded.join("; ")
            )),
            None => warnings.push(l.describe_empty()),
        }
    }
    let scenes: Vec<PairScene> =
        pairs_ics.iter().map(|&(_, _, r, l)| PairScene { problem: &problem, right: r, left: l }).collect();
    let opts = sqp_options(cfg);
    // The global phase (see `search`): a table per ICS in use, then each pair's distinct best combinations.
    let grid = search::SearchGrid {
        u_samples: cfg.search_u_samples,
        roll_samples: cfg.search_roll_samples,
        orientations: cfg.search_orientations,
    };
    progress.set_message(format!(
        "searching {} ICS x {} positions x {} rolls",
        {
            let mut k: Vec<u8> = pairs_ics.iter().flat_map(|p| [p.0, p.1]).collect();
            k.sort_unstable();
            k.dedup();
            k.len()
        },
        grid.u_samples,
        grid.roll_samples
    ));
    let mut tables: Vec<search::PortTable> = Vec::new();
    for &(i, j, r, l) in &pairs_ics {
        for (k, c) in [(i, r), (j, l)] {
            if !tables.iter().any(|t| t.ics == k) {
                tables.push(search::port_table(&problem, k, c, &grid, cfg.seed));
            }
        }
    }
    let table = |k: u8| tables.iter().find(|t| t.ics == k).expect("a table per ICS in use");
    // Screening (`screen_starts`): more of each pair's combinations get a few SQP iterations, and the best of those
    // continue. A combination's merit at the start (the arms aimed at the targets' centroid) is a weak guide to the
    // basin its SQP ends in; where it stands after a few iterations is a better one.
    let screen = (cfg.screen_starts > 0).then_some((cfg.screen_starts.max(cfg.restarts), cfg.screen_iterations));
    let n_wide = screen.map_or(cfg.restarts, |(w, _)| w);
    let starts: Vec<Vec<search::Start>> =
        pairs_ics.iter().map(|&(i, j, _, _)| search::pair_starts(&problem, table(i), table(j), n_wide)).collect();
    let mut jobs: Vec<(usize, usize)> =
        starts.iter().enumerate().flat_map(|(p, st)| (0..st.len()).map(move |s| (p, s))).collect();
    progress.set_length(jobs.len() as u64);
    progress.set_message(format!("SQP from the search's starts ({} pairs x {n_wide})", scenes.len()));
    let run = |p: usize, s: usize, x0: Vec<f64>, opts: &SqpOptions| {
        let _tick = Tick(progress);
        run_start(&scenes[p], stream_of(p, s), s, x0, opts, cfg)
    };
    let mut runs: Vec<RunOut> = match screen {
        None => jobs.par_iter().map(|&(p, s)| run(p, s, starts[p][s].x.to_vec(), &opts)).collect(),
        Some((_, short)) => {
            let sopts = SqpOptions { max_iterations: short, ..opts.clone() };
            let mut wide: Vec<RunOut> =
                jobs.par_iter().map(|&(p, s)| run(p, s, starts[p][s].x.to_vec(), &sopts)).collect();
            // Feasible starts first, by objective; then the others, by violation (offset by 1e6, so violations
            // closer than about 1e-10 rank by start index).
            let merit = |r: &Restart| if r.feasible { r.objective } else { 1e6 + r.max_violation };
            let mut cont: Vec<usize> = Vec::new();
            for p in 0..scenes.len() {
                let mut idx: Vec<usize> = (0..jobs.len()).filter(|&i| jobs[i].0 == p).collect();
                idx.sort_by(|&a, &b| merit(&wide[a].restart).total_cmp(&merit(&wide[b].restart)).then(a.cmp(&b)));
                cont.extend(idx.into_iter().take(cfg.restarts));
            }
            for (i, w) in wide.iter_mut().enumerate() {
                if !cont.contains(&i) {
                    w.restart.status =
                        format!("{} after {short} screening iterations (not continued)", w.restart.status);
                }
            }
            progress.inc_length(cont.len() as u64);
            let rest = SqpOptions { max_iterations: cfg.max_iterations.saturating_sub(short).max(1), ..opts.clone() };
            let more: Vec<(usize, RunOut)> = cont
                .par_iter()
                .map(|&i| {
                    let (p, s) = jobs[i];
                    (i, run(p, s, wide[i].restart.x.clone(), &rest))
                })
                .collect();
            for (i, r) in more {
                let w = &mut wide[i];
                let (x0, its, ev) = (w.restart.x0.clone(), w.restart.iterations, w.evals);
                *w = r;
                w.restart.x0 = x0;
                w.restart.iterations += its;
                w.evals.0 += ev.0;
                w.evals.1 += ev.1;
            }
            wide
        }
    };
    // Re-aiming (`reaim_starts`): fresh starts at the ports of each of a pair's best basins, the arms aimed anew
    // (`search::starts_at_ports`), `exchange_iterations` each like the exchange's runs (the polish continues the
    // best of each basin): a basin found by its ports can hold a better orientation than the one its runs ended
    // in. Before the exchange, so that what it finds is passed on.
    let xopts = SqpOptions { max_iterations: cfg.exchange_iterations, ..opts.clone() };
    // Further runs (pair, start) of `exchange_iterations` each, numbered on from each pair's last in `jobs`.
    let run_more = |extra: &[(usize, Vec<f64>)], jobs: &[(usize, usize)]| -> (Vec<(usize, usize)>, Vec<RunOut>) {
        let mut count: Vec<usize> = (0..scenes.len()).map(|p| jobs.iter().filter(|j| j.0 == p).count()).collect();
        let new_jobs: Vec<(usize, usize)> = extra
            .iter()
            .map(|&(p, _)| {
                count[p] += 1;
                (p, count[p] - 1)
            })
            .collect();
        let new_runs =
            new_jobs.par_iter().zip(extra.par_iter()).map(|(&(p, s), (_, x0))| run(p, s, x0.clone(), &xopts)).collect();
        (new_jobs, new_runs)
    };
    if cfg.reaim_starts > 0 {
        let mut extra: Vec<(usize, Vec<f64>)> = Vec::new();
        for (p, scene) in scenes.iter().enumerate() {
            let idx: Vec<usize> = (0..runs.len()).filter(|&i| jobs[i].0 == p).collect();
            let own: Vec<&Restart> = idx.iter().map(|&i| &runs[i].restart).collect();
            for k in basin_bests(&own, cfg.polish_basins) {
                for st in search::starts_at_ports(&problem, scene.right, scene.left, &own[k].x, &grid, cfg.reaim_starts)
                {
                    extra.push((p, st.x.to_vec()));
                }
            }
        }
        progress.inc_length(extra.len() as u64);
        progress.set_message(format!("re-aiming at the best basins' ports: {} SQP runs", extra.len()));
        let (new_jobs, new_runs) = run_more(&extra, &jobs);
        jobs.extend(new_jobs);
        runs.extend(new_runs);
    }
    // Exchange: the optima of pairs that share an ICS (that arm taken over), the better optima of the pairs one space
    // away (`neighbour_optima`, both arms), the pair's own optimum with one arm turned one or two search steps about
    // its port, and (in the first round) with one arm's orientation from another of its runs (TRANSPLANTS), start
    // further SQP runs (a basin one run or pair found is tried by the others), until a round improves no pair by more
    // than EXCHANGE_GAIN or `exchange_rounds` have run.
    let roll_step = TAU / cfg.search_roll_samples.max(1) as f64;
    // Only what changed is passed on: in round 0 every pair's optimum is new; later, those that improved.
    let mut changed = vec![true; scenes.len()];
    for round in 0..cfg.exchange_rounds {
        let best: Vec<Option<(f64, Vec<f64>)>> = (0..scenes.len())
            .map(|p| best_run(&runs, &jobs, p).map(|i| (runs[i].restart.objective, runs[i].restart.x.clone())))
            .collect();
        let mut extra: Vec<(usize, Vec<f64>)> = Vec::new();
        for (p, &(i, j, _, _)) in pairs_ics.iter().enumerate() {
            let mut cands: Vec<Vec<f64>> = neighbour_optima(&pairs_ics, &best, &changed, p);
            // A pair without a feasible run has only its neighbours' optima to try.
            if let Some((_, xp)) = &best[p] {
                for (q, &(i2, j2, _, _)) in pairs_ics.iter().enumerate() {
                    let Some((_, xq)) = &best[q] else { continue };
                    if q == p || !changed[q] {
                        continue;
                    }
                    // An arm already in the other pair's basin (same port, orientation within about a degree) is not
                    // tried again.
                    let same = |u: usize, o: usize| {
                        (xp[u] - xq[u]).abs() < 1e-3
                            && xp[o..o + 4].iter().zip(&xq[o..o + 4]).map(|(a, b)| a * b).sum::<f64>().abs() > 0.9999
                    };
                    for (arm, shared) in [(Arm::Right, i2 == i), (Arm::Left, j2 == j)] {
                        let [u, o, ..] = arm.variables();
                        if shared && !same(u, o) {
                            let mut x = xp.clone();
                            x[u] = xq[u];
                            x[o..o + 4].copy_from_slice(&xq[o..o + 4]);
                            cands.push(x);
                        }
                    }
                }
                for arm in [Arm::Right, Arm::Left] {
                    if !changed[p] {
                        continue;
                    }
                    for dir in [-2.0, -1.0, 1.0, 2.0] {
                        cands.push(scenes[p].turned(xp, arm, dir * roll_step));
                    }
                }
                if round == 0 {
                    let own: Vec<&Restart> =
                        runs.iter().zip(&jobs).filter(|(_, jb)| jb.0 == p).map(|(r, _)| &r.restart).collect();
                    cands.extend(transplants(xp, &own));
                }
            }
            for x in cands {
                let tried = |y: &[f64]| y.iter().zip(&x).all(|(a, b)| (a - b).abs() < 1e-9);
                if runs.iter().zip(&jobs).any(|(r, jb)| jb.0 == p && (tried(&r.restart.x0) || tried(&r.restart.x)))
                    || extra.iter().any(|(q, y)| *q == p && tried(y))
                {
                    continue;
                }
                extra.push((p, x));
            }
        }
        if extra.is_empty() {
            break;
        }
        progress.inc_length(extra.len() as u64);
        progress.set_message(format!("exchange round {}: {} SQP runs", round + 1, extra.len()));
        let (new_jobs, new_runs) = run_more(&extra, &jobs);
        changed = (0..scenes.len())
            .map(|p| {
                new_runs.iter().zip(&new_jobs).any(|(r, &(q, _))| {
                    q == p
                        && r.restart.feasible
                        && best[p].as_ref().is_none_or(|(f, _)| r.restart.objective < f - EXCHANGE_GAIN)
                })
            })
            .collect();
        let improved = changed.iter().any(|c| *c);
        jobs.extend(new_jobs);
        runs.extend(new_runs);
        if !improved {
            break;
        }
    }
    // Polish: the best feasible start of each of a pair's basins (`basin_bests`) continues from where it stopped,
    // with a fresh BFGS matrix (starts that ran out of iterations are often still creeping along an active
    // constraint) and the smoothing refined by `polish_smoothing` (a start can stall where a constraint's smooth
    // maximum is violated while the hard one holds). From here on every value is the refined model's: each feasible
    // start's objective is evaluated with it, so that polished and unpolished starts compare on one scale (the hard
    // constraints, which decide feasibility, do not depend on the smoothing). A polished point replaces its start's
    // only if it is feasible and no worse.
    let fine = Problem { cfg: problem.cfg.refined(), ..problem.clone() };
    let scenes: Vec<PairScene> = scenes.iter().map(|s| PairScene { problem: &fine, ..*s }).collect();
    let mut work = Vec::with_capacity(fine.targets.len());
    for (run, &(p, _)) in runs.iter_mut().zip(&jobs).filter(|(r, _)| r.restart.feasible) {
        run.restart.objective = scenes[p].evaluate(&run.restart.x, &mut work).f;
    }
    progress.set_message("polishing the best start of each basin of each pair");
    if cfg.polish_iterations > 0 {
        let popts = SqpOptions { max_iterations: cfg.polish_iterations, ..opts.clone() };
        let chosen: Vec<usize> = (0..scenes.len())
            .flat_map(|p| {
                let idx: Vec<usize> = (0..runs.len()).filter(|&i| jobs[i].0 == p).collect();
                let own: Vec<&Restart> = idx.iter().map(|&i| &runs[i].restart).collect();
                basin_bests(&own, cfg.polish_basins).into_iter().map(move |k| idx[k])
            })
            .collect();
        progress.inc_length(chosen.len() as u64);
        let polished: Vec<(usize, Option<(sqp::SqpResult, Values)>)> = chosen
            .par_iter()
            .map(|&i| {
                let _tick = Tick(progress);
                let scene = scenes[jobs[i].0];
                let nlp = PairNlp::new(scene);
                let out = sqp::solve(&nlp, &runs[i].restart.x, &popts).ok().map(|mut r| {
                    normalise_quaternions(&mut r.x);
                    let v = scene.evaluate(&r.x, &mut Vec::new());
                    (r, v)
                });
                (i, out)
            })
            .collect();
        for (i, out) in polished {
            let Some((r, v)) = out else { continue };
            let (feasible, max_violation, _) = hard_feasibility(&v, &r.x, cfg.tol_feasibility);
            let run = &mut runs[i];
            run.evals.0 += r.evaluations.objective;
            run.evals.1 += r.evaluations.constraints;
            run.restart.iterations += r.iterations;
            run.restart.polish_iterations = r.iterations;
            if feasible && v.f <= run.restart.objective {
                run.restart.x = r.x.clone();
                run.restart.status = format!("{:?}", r.status);
                run.restart.objective = v.f;
                run.restart.max_violation = max_violation;
            }
        }
    }
    let mut pairs = Vec::new();
    let mut solver = SolverRecord {
        name: "portplan::optim::sqp (damped BFGS, dense dual active-set QP subproblems, clarabel in elastic mode, l1 merit, trust region following the line search)".into(),
        options: opts.clone(),
        n_starts: runs.len(),
        n_feasible_starts: 0,
        total_iterations: 0,
        total_objective_evaluations: 0,
        total_constraint_evaluations: 0,
    };
    for (pi, scene) in scenes.iter().enumerate() {
        let restarts: Vec<Restart> =
            runs.iter().filter(|r| r.restart.stream >> 32 == pi as u64).map(|r| r.restart.clone()).collect();
        for r in runs.iter().filter(|r| r.restart.stream >> 32 == pi as u64) {
            solver.total_iterations += r.restart.iterations;
            solver.total_objective_evaluations += r.evals.0;
            solver.total_constraint_evaluations += r.evals.1;
        }
        let feas: Vec<&Restart> = restarts.iter().filter(|r| r.feasible).collect();
        solver.n_feasible_starts += feas.len();
        let chosen = feas
            .iter()
            .copied()
            .min_by(|a, b| a.objective.total_cmp(&b.objective))
            .or_else(|| restarts.iter().min_by(|a, b| a.max_violation.total_cmp(&b.max_violation)));
        let solution = chosen.map(|r| solution(scene, &r.x, cfg.tol_feasibility));
        let spread = (!feas.is_empty()).then(|| {
            let objs: Vec<f64> = feas.iter().map(|r| r.objective).collect();
            let n = objs.len() as f64;
            let mean = objs.iter().sum::<f64>() / n;
            let best = objs.iter().copied().fold(f64::INFINITY, f64::min);
            let range = |i: usize| {
                let v = feas.iter().map(|r| r.x[i]);
                [v.clone().fold(f64::INFINITY, f64::min), v.fold(f64::NEG_INFINITY, f64::max)]
            };
            Spread {
                objective_min: best,
                objective_max: objs.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                objective_std: (objs.iter().map(|o| (o - mean).powi(2)).sum::<f64>() / n).sqrt(),
                u_right_range: range(0),
                u_left_range: range(1),
                n_at_best: objs.iter().filter(|o| **o - best <= 1e-3).count(),
            }
        });
        let violated = if feas.is_empty() {
            chosen.map(|r| {
                let v = scene.evaluate(&r.x, &mut Vec::new());
                let (_, worst, name) = hard_feasibility(&v, &r.x, cfg.tol_feasibility);
                let unit = CONSTRAINT_NAMES.iter().position(|n| *n == name).map(|i| CONSTRAINT_UNITS[i]).unwrap_or("");
                format!("{name} violated by {worst:.4} ({unit}) at the least-violating of {} starts", restarts.len())
            })
        } else {
            None
        };
        pairs.push(PairResult {
            right_ics: pairs_ics[pi].0,
            left_ics: pairs_ics[pi].1,
            rank: None,
            feasible: !feas.is_empty(),
            overall_index: None,
            violated,
            solution,
            n_feasible_starts: feas.len(),
            tied_with_best: false,
            restarts,
            spread,
        });
    }
    // A pair is feasible only if a solution of it also passes the independent verification (brute-force skin
    // distances, parry3d arm-arm distances, IK re-solved): the optimiser's fast constraint models are approximations
    // (the skin distance field, capsule axes sampled), and a plan that violates a constraint is never reported as
    // feasible. Each pair's feasible starts are verified best first; the first that passes is the pair's solution.
    // A pair none of whose starts passes is infeasible, with the best start's failed checks (values and limits).
    let tol = cfg.tol_feasibility;
    let checked: Vec<Option<(Option<Solution>, Verification)>> = pairs
        .par_iter()
        .enumerate()
        .map(|(pi, p)| {
            if !p.feasible {
                return None;
            }
            let mut order: Vec<&Restart> = p.restarts.iter().filter(|r| r.feasible).collect();
            order.sort_by(|a, b| a.objective.total_cmp(&b.objective));
            let mut first_failure = None;
            for (k, r) in order.iter().enumerate() {
                let sol = if k == 0 { p.solution.clone() } else { Some(solution(&scenes[pi], &r.x, tol)) };
                let v = verify_pair(&scenes[pi], sol.as_ref()?);
                if v.passed {
                    return Some((if k == 0 { None } else { sol }, v));
                }
                first_failure.get_or_insert((None, v));
            }
            first_failure
        })
        .collect();
    let checks: Vec<Option<Verification>> = pairs
        .iter_mut()
        .zip(checked)
        .map(|(p, c)| {
            let (replacement, v) = c?;
            if let Some(sol) = replacement {
                p.solution = Some(sol);
            }
            if !v.passed {
                let failed: Vec<String> = v
                    .checks
                    .iter()
                    .filter(|c| !c.passed)
                    .map(|c| format!("{}: worst {:.3} against {:.3}, {}", c.name, c.worst, c.limit, c.detail))
                    .collect();
                p.feasible = false;
                p.violated = Some(format!(
                    "none of its {} feasible start(s) passed the independent verification; the best failed {}",
                    p.n_feasible_starts,
                    failed.join("; ")
                ));
            }
            Some(v)
        })
        .collect();
    let mut verified: Vec<((u8, u8), Verification)> =
        pairs.iter().zip(checks).filter_map(|(p, v)| v.map(|v| ((p.right_ics, p.left_ics), v))).collect();
    // Rank: feasible pairs by objective, then infeasible ones by violation (stable order otherwise).
    pairs.sort_by(|a, b| match (a.feasible, b.feasible) {
        (true, false) => std::cmp::Ordering::Less,
        (false, true) => std::cmp::Ordering::Greater,
        (true, true) => objective_of(a).total_cmp(&objective_of(b)),
        (false, false) => std::cmp::Ordering::Equal,
    });
    let feasible_objs: Vec<f64> = pairs.iter().filter(|p| p.feasible).map(objective_of).collect();
    let (ubest, uworst) = (
        feasible_objs.iter().copied().fold(f64::INFINITY, f64::min),
        feasible_objs.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    );
    for (k, p) in pairs.iter_mut().enumerate() {
        if p.feasible {
            p.rank = Some(k + 1);
            let u = objective_of(p);
            p.overall_index = Some(if uworst > ubest { (uworst - u) / (uworst - ubest) } else { 1.0 });
        }
    }
    // Pairs with a space where no port may be cut are listed as infeasible, saying why.
    for (i, j, why) in unsited {
        pairs.push(not_planned(i, j, format!("not planned: {why}")));
    }
    // Pairs that could not be planned because a space was not fitted are listed too, as infeasible, saying why.
    for &i in &cfg.right_ics {
        for &j in &cfg.left_ics {
            if i >= j || pairs.iter().any(|p| p.right_ics == i && p.left_ics == j) {
                continue;
            }
            let absent: Vec<String> = [i, j]
                .iter()
                .filter(|k| anatomy.ics(Side::Left, **k).is_none())
                .map(|k| format!("left ICS {k}"))
                .collect();
            pairs.push(not_planned(
                i,
                j,
                format!("{} not fitted (see the fit stage's warnings): not planned", absent.join(" and ")),
            ));
        }
    }
    let best = pairs.first().filter(|p| p.feasible).map(|_| 0);
    let verification = best.and_then(|b| {
        let (r, l) = (pairs[b].right_ics, pairs[b].left_ics);
        verified.iter().position(|(k, _)| *k == (r, l)).map(|k| verified.swap_remove(k).1)
    });
    if best.is_none() {
        warnings.push("no candidate pair has a feasible solution".into());
    }
    // Ties: a pair whose objective is within `tie_tolerance` of the best is as good by this plan's measure (the
    // search reproduces a pair's objective to about 0.001), so it is recommended too and the tie said in words.
    let recommended: Vec<usize> = match best {
        Some(b) => {
            let u0 = objective_of(&pairs[b]);
            (0..pairs.len())
                .filter(|&k| pairs[k].feasible && objective_of(&pairs[k]) - u0 <= cfg.tie_tolerance)
                .collect()
        }
        None => Vec::new(),
    };
    for &k in recommended.iter().skip(1) {
        pairs[k].tied_with_best = true;
    }
    let tie = (recommended.len() > 1).then(|| {
        let u0 = objective_of(&pairs[recommended[0]]);
        let names: Vec<String> = recommended
            .iter()
            .map(|&k| {
                let p = &pairs[k];
                format!("left ICS {} + {} (U = {:.4})", p.right_ics, p.left_ics, objective_of(p))
            })
            .collect();
        format!(
            "{} pairs are tied within {} of the best objective ({:.4}): {}. Each is verified and recommended; the \
             difference is below what the optimisation resolves, so choose between them on the CT (the ports' \
             positions and the spaces' width), not by the rank.",
            recommended.len(),
            cfg.tie_tolerance,
            u0,
            names.join(", ")
        )
    });
    if let Some(s) = best.and_then(|b| pairs[b].solution.as_ref()) {
        let unchecked: usize = s.targets.iter().map(|t| t.right.unchecked_samples + t.left.unchecked_samples).sum();
        if unchecked > 0 {
            warnings.push(format!(
                "{unchecked} arm sample point(s) of the chosen plan lie beyond the skin model (the scanned range continued body_extend_mm = {:.0} mm, and an arm part's thickness past that) and were not checked against the skin: nothing of the patient there was imaged",
                cfg.body_extend_mm
            ));
        }
    }
    // How sure the chosen ports' rib numbers are (see `segment::NUMBERING_SURE_CONFIDENCE`).
    let rib_numbering = best.map(|b| {
        let spaces: Vec<(String, f64, &str)> = [pairs[b].right_ics, pairs[b].left_ics]
            .iter()
            .zip(["robot's right instrument", "robot's left instrument"])
            .filter_map(|(&k, arm)| {
                anatomy.ics(Side::Left, k).map(|c| {
                    (
                        format!("{arm}'s port (patient's left ICS {k})"),
                        c.numbering_confidence,
                        c.numbering_note.as_str(),
                    )
                })
            })
            .collect();
        super::RibNumberingFlag::of(&spaces)
    });
    if let Some(f) = rib_numbering.as_ref().filter(|f| !f.sure) {
        warnings.push(f.message.clone());
    }
    // How the best pairs hold up when a port lands elsewhere or the LAD estimate is off.
    progress.set_message("robustness of the best pairs");
    let robustness = super::robustness::assess(&fine, anatomy, &pairs);
    Ok(Plan {
        format_version: PLAN_FORMAT_VERSION,
        procedure: procedure.to_string(),
        config: cfg.clone(),
        seed: cfg.seed,
        robot: robot_record(&problem, robot),
        targets: problem
            .targets
            .iter()
            .map(|(p, k)| TargetRecord {
                kind: *k,
                position_mm: [p.x, p.y, p.z],
                elevation_preferred_rad: problem.beta0(*k),
            })
            .collect(),
        pairs,
        best,
        recommended,
        tie,
        verification,
        solver,
        objective_definition: OBJECTIVE_DEFINITION.into(),
        rib_numbering,
        robustness,
        warnings,
    })
}

/// A candidate pair that was not planned, with why.
fn not_planned(right_ics: u8, left_ics: u8, why: String) -> PairResult {
    PairResult {
        right_ics,
        left_ics,
        rank: None,
        feasible: false,
        overall_index: None,
        violated: Some(why),
        solution: None,
        n_feasible_starts: 0,
        tied_with_best: false,
        restarts: vec![],
        spread: None,
    }
}

/// The objective's definition as recorded in plan.json.
pub const OBJECTIVE_DEFINITION: &str = "U = w_cgci * CGCI / (3 (gamma_fp + gamma_fo)) - w_clearance * C_s / \
clearance_reference_mm + w_manipulation * mean_k (alpha_k - alpha_0)^2 + w_elevation * mean_{k,arm} (beta - \
beta_0(k))^2, minimised; CGCI = mean over both arms of gamma_fp FPGCI + gamma_fo FOGCI (means over the targets of \
the Frobenius condition numbers, insertion in units of insertion_unit_mm, capped at 1000); C_s = smooth minimum \
(-tau ln sum exp(-d_k / tau), tau = smooth_mm / polish_smoothing) of the inter-arm distances d_k (eq. 8), mm; \
angles in rad. Constraints h <= 0 aggregate targets by log-sum-exp smooth maxima (>= the hard maximum; the \
reported values with the temperatures divided by polish_smoothing).";

fn objective_of(p: &PairResult) -> f64 {
    p.solution.as_ref().map(|s| s.objective).unwrap_or(f64::INFINITY)
}

fn robot_record(p: &Problem, r: &RobotInput) -> RobotRecord {
    let m = &p.model;
    RobotRecord {
        name: m.name.clone(),
        description: m.description.clone(),
        source: m.source.clone(),
        origin: r.origin.clone(),
        toml_sha256: crate::provenance::sha256_hex(r.toml.as_bytes()),
        toml: r.toml.clone(),
        collision_override: r.collision_override.clone(),
        joints: m
            .joints
            .iter()
            .map(|j| JointRecord {
                name: j.name.clone(),
                role: format!("{:?}", j.role),
                prismatic: j.kind == JointKind::Prismatic,
                min: j.min,
                max: j.max,
            })
            .collect(),
        collision: m.collision.clone(),
        insertion_unit_mm: p.settings.insertion_unit_mm,
    }
}

fn arr(p: &Point3<f64>) -> [f64; 3] {
    [p.x, p.y, p.z]
}

fn arm_result(
    model: &RobotModel,
    e: &ArmTargetEval,
    approach: &Vector3<f64>,
    body: (f64, usize),
    table: f64,
) -> ArmResult {
    let n = model.dof();
    ArmResult {
        solved: e.solved,
        within_limits: e.solved && e.error.is_none(),
        q: e.q.as_slice()[..n].to_vec(),
        approach: [approach.x, approach.y, approach.z],
        worst_joint: model.joints.get(e.limits.worst_joint).map(|j| j.name.clone()).unwrap_or_default(),
        worst_margin_normalised: e.limits.worst_margin_normalised,
        kfp: e.kfp,
        kfo: e.kfo,
        elevation_rad: e.elevation_rad,
        elevation_deg: e.elevation_rad.to_degrees(),
        deflection_rad: e.deflection_rad,
        deflection_deg: e.deflection_rad.to_degrees(),
        body_clearance_mm: body.0.is_finite().then_some(body.0),
        unchecked_samples: body.1,
        table_clearance_mm: table,
        tip_error_mm: e.tip_error_mm,
    }
}

/// Signed distance along `c` from its crossing with `line` to `u`, mm (+ = lateral).
pub fn from_line(c: &IcsCurve, line: &str, u: f64) -> Option<f64> {
    c.crossings.iter().find(|x| x.line == line && x.miss_mm < 15.0).map(|x| (u - x.u) * c.length_mm)
}

fn guideline(arm: &str, from_aal: Option<f64>, from_mcl: Option<f64>, active: &str) -> String {
    let why = if active.is_empty() {
        "no constraint is active there: the objective's trade-off (dexterity, clearance, angles) puts it there"
            .to_string()
    } else {
        format!("constraints active at the optimum: {active}")
    };
    match (arm, from_aal, from_mcl) {
        ("right", Some(a), _) if a.abs() <= 10.0 => "on the anterior axillary line, as the guideline recommends".into(),
        ("right", Some(a), _) => format!(
            "{:.1} cm {} the anterior axillary line, where the guideline puts the right port; {why}",
            a.abs() / 10.0,
            if a < 0.0 { "medial to" } else { "lateral to" }
        ),
        ("left", Some(a), Some(m)) if a <= 10.0 && m >= -10.0 => {
            "between the nipple (midclavicular) line and the anterior axillary line, as the guideline recommends".into()
        }
        ("left", Some(a), _) if a > 10.0 => format!(
            "{:.1} cm lateral to the anterior axillary line, outside the guideline's nipple-line-to-AAL range; {why}",
            a / 10.0
        ),
        ("left", _, Some(m)) if m < -10.0 => format!(
            "{:.1} cm medial to the nipple line, outside the guideline's nipple-line-to-AAL range; {why}",
            -m / 10.0
        ),
        _ => format!("the ICS curve does not cross the guideline's reference lines here; {why}"),
    }
}

/// Counts one SQP start on the progress bar when dropped (whichever way the start ends).
struct Tick<'a>(&'a indicatif::ProgressBar);

impl Drop for Tick<'_> {
    fn drop(&mut self) {
        self.0.inc(1);
    }
}

/// The full record of a solution at `x`.
pub fn solution(scene: &PairScene, x: &[f64], tol: f64) -> Solution {
    let p = scene.problem;
    let cfg = &p.cfg;
    let mut work = Vec::with_capacity(p.targets.len());
    let v = scene.evaluate(x, &mut work);
    let (feasible, _, _) = hard_feasibility(&v, x, tol);
    let (pr, pl) = scene.ports(x);
    let constraints: Vec<ConstraintRecord> = (0..N_IN)
        .map(|i| ConstraintRecord {
            name: CONSTRAINT_NAMES[i].into(),
            unit: CONSTRAINT_UNITS[i].into(),
            smooth: v.ineq[i],
            hard: v.hard[i],
            margin: -v.hard[i],
            satisfied: v.hard[i] <= tol,
        })
        .chain((0..N_EQ).map(|i| {
            let o = 2 + 4 * i;
            let dev = (x[o..o + 4].iter().map(|c| c * c).sum::<f64>().sqrt() - 1.0).abs();
            ConstraintRecord {
                name: format!("unit_quaternion_{}", if i == 0 { "right" } else { "left" }),
                unit: "| |Q| - 1 | (equality)".into(),
                smooth: v.eq[i],
                hard: dev,
                margin: QUAT_TOL + tol - dev,
                satisfied: dev <= QUAT_TOL + tol,
            }
        }))
        .collect();
    let active: Vec<String> = constraints
        .iter()
        .take(N_IN)
        .filter(|c| c.margin < 0.02 * if c.unit.contains("mm") { 100.0 } else { 1.0 })
        .map(|c| format!("{} (margin {:.3})", c.name, c.margin))
        .collect();
    let active = active.join(", ");
    let ports = [("right", scene.right, &pr, x[0]), ("left", scene.left, &pl, x[1])]
        .into_iter()
        .map(|(arm, c, port, u)| {
            let u = u.clamp(0.0, 1.0);
            let q = port.orientation.quaternion();
            let aal = from_line(c, "AAL", u);
            let mcl = from_line(c, "MCL", u);
            PortRecord {
                arm: arm.into(),
                ics: c.number,
                u,
                position_mm: arr(&port.position_mm),
                orientation_wxyz: [q.w, q.i, q.j, q.k],
                inward_normal: [port.inward_normal.x, port.inward_normal.y, port.inward_normal.z],
                skin_point_mm: c.sample_near(u).skin_point,
                site: scene.problem.sites.map(|g| super::locus::probe_port(g, c, u, arr(&port.position_mm))),
                description: c.describe(u),
                from_aal_mm: aal,
                from_mcl_mm: mcl,
                guideline: guideline(arm, aal, mcl, &active),
            }
        })
        .collect();
    let targets = work
        .iter()
        .zip(&p.targets)
        .map(|(w, (_, kind))| TargetResult {
            kind: *kind,
            right: arm_result(&p.model, &w.right, &w.approach_right, w.body_right, w.table_right),
            left: arm_result(&p.model, &w.left, &w.approach_left, w.body_left, w.table_left),
            manipulation_angle_rad: w.manipulation_rad,
            manipulation_angle_deg: w.manipulation_rad.to_degrees(),
            inter_arm_distance_mm: w.distance_exact_mm,
            inter_arm_distance_smooth_mm: w.distance_mm,
        })
        .collect();
    let m_norm = v.cgci / p.cgci_iso;
    let c_norm = v.clearance_smooth_mm / cfg.clearance_reference_mm;
    Solution {
        x: x.to_vec(),
        objective: v.f,
        terms: ObjectiveTerms {
            cgci: v.cgci,
            m_normalised: m_norm,
            clearance_mm: v.clearance_mm,
            clearance_smooth_mm: v.clearance_smooth_mm,
            c_normalised: c_norm,
            manipulation_sq_dev: v.manip_sq,
            elevation_sq_dev: v.elev_sq,
            u1: cfg.w_cgci * m_norm,
            u2: -cfg.w_clearance * c_norm,
            u3: cfg.w_manipulation * v.manip_sq,
            u4: cfg.w_elevation * v.elev_sq,
        },
        ports,
        targets,
        indices: Indices {
            fpgci_right: v.fp[0],
            fogci_right: v.fo[0],
            fpgci_left: v.fp[1],
            fogci_left: v.fo[1],
            cgci_right: v.cgci_right,
            cgci_left: v.cgci_left,
            cgci: v.cgci,
            clearance_mm: v.clearance_mm,
        },
        constraints,
        feasible,
    }
}

/// Skin points of the body model, LPS mm: every ray of every ring, plus copies of the first and last rings every
/// 10 mm up to `extend_mm` beyond the scan (the prisms the planner assumes there).
pub fn skin_points(body: &BodySurface, extend_mm: f64) -> Vec<Point3<f64>> {
    let mut out = Vec::new();
    let mut ring = |r: &crate::fit::surface::SkinRing, z: f64| {
        let n = r.radius_mm.len();
        for (i, rad) in r.radius_mm.iter().enumerate() {
            let a = std::f64::consts::TAU * i as f64 / n as f64;
            out.push(Point3::new(r.centre[0] + rad * a.cos(), r.centre[1] + rad * a.sin(), z));
        }
    };
    for r in &body.rings {
        ring(r, r.z);
    }
    let steps = (extend_mm / 10.0).ceil() as usize;
    if let (Some(first), Some(last)) = (body.rings.first(), body.rings.last()) {
        for k in 1..=steps {
            let dz = (k as f64 * 10.0).min(extend_mm);
            ring(first, first.z - dz);
            ring(last, last.z + dz);
        }
    }
    out
}

/// Point-in-polygon (even-odd ray casting) against the ring nearest `p` in z; `None` more than `extend_mm` beyond
/// the rings' z range.
pub fn inside_body_polygon(body: &BodySurface, p: &Point3<f64>, extend_mm: f64) -> Option<bool> {
    let (z0, z1) = body.z_range()?;
    if p.z < z0 - extend_mm || p.z > z1 + extend_mm {
        return None;
    }
    let ring = body.rings.iter().min_by(|a, b| (a.z - p.z).abs().total_cmp(&(b.z - p.z).abs()))?;
    let n = ring.radius_mm.len();
    let pt = |i: usize| {
        let a = std::f64::consts::TAU * (i % n) as f64 / n as f64;
        (ring.centre[0] + ring.radius_mm[i % n] * a.cos(), ring.centre[1] + ring.radius_mm[i % n] * a.sin())
    };
    let mut inside = false;
    for i in 0..n {
        let (xi, yi) = pt(i);
        let (xj, yj) = pt(i + 1);
        if (yi > p.y) != (yj > p.y) && p.x < (xj - xi) * (p.y - yi) / (yj - yi) + xi {
            inside = !inside;
        }
    }
    Some(inside)
}

/// Exact distance from a segment to the table slab (see [`Problem::table_distance`]), by dense sampling refined
/// with golden-section search on the (convex) distance along the segment.
pub fn table_distance_capsule(problem: &Problem, a: &Point3<f64>, b: &Point3<f64>) -> f64 {
    let f = |t: f64| problem.table_distance(&(a + (b - a) * t));
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    let g = 0.5 * (5f64.sqrt() - 1.0);
    for _ in 0..60 {
        let (m1, m2) = (hi - g * (hi - lo), lo + g * (hi - lo));
        if f(m1) < f(m2) {
            hi = m2;
        } else {
            lo = m1;
        }
    }
    f(0.5 * (lo + hi)).min(f(0.0)).min(f(1.0))
}

/// [`verify`], and the ports' sites probed again on the label map when the problem has one ([`super::locus`]): the
/// remote centres clear of bone and cartilage, between the two ribs their space is named for, away from the
/// sternum, their skin entries on imaged skin.
pub fn verify_pair(scene: &PairScene, s: &Solution) -> Verification {
    let mut v = verify(scene.problem, s);
    if let Some(sites) = scene.problem.sites {
        let ports: Vec<(&IcsCurve, f64, [f64; 3])> = [(scene.right, 0), (scene.left, 1)]
            .into_iter()
            .filter_map(|(c, k)| s.ports.get(k).map(|p| (c, p.u, p.position_mm)))
            .collect();
        let rules = super::locus::rules(&scene.problem.cfg);
        let (passed, worst, detail) = super::locus::verify_sites(sites, &ports, &rules);
        v.checks.push(Check {
            name: "port_sites".into(),
            passed,
            worst,
            limit: rules.bone_clearance_mm,
            detail: format!("smallest distance from a remote centre to bone or cartilage, mm; {detail}"),
        });
        v.passed &= passed;
    }
    v
}

/// Re-checks a solution without the optimiser's functions: IK within limits ([`ik::solve`], which enforces
/// them) with every joint compared to its limits again, FK back to the target, the shaft direction from FK (wrist
/// centre minus RCM) against Omega, the inter-arm distance through parry3d, the skin clearance over every skin point
/// (the brute force's exact value; [`collision::distance_to_cloud`] skips the chunks of points that cannot be nearer)
/// plus a point-in-polygon test of points along every capsule axis, the table, unit quaternions.
pub fn verify(problem: &Problem, s: &Solution) -> Verification {
    let m = &problem.model;
    let cfg = &problem.cfg;
    let ports: Vec<PortPose> = s
        .ports
        .iter()
        .map(|p| {
            let [w, i, j, k] = p.orientation_wxyz;
            PortPose {
                position_mm: Point3::from(v3(p.position_mm)),
                orientation: UnitQuaternion::from_quaternion(Quaternion::new(w, i, j, k)),
                inward_normal: v3(p.inward_normal),
            }
        })
        .collect();
    let skin = &problem.skin_cloud;
    let mut checks = Vec::new();
    let mut worst_q = (f64::INFINITY, String::new());
    let mut worst_tip: f64 = 0.0;
    let mut worst_defl: f64 = f64::NEG_INFINITY;
    let mut worst_clear = (f64::INFINITY, String::new());
    let mut worst_body = (f64::INFINITY, String::new());
    let mut worst_table = f64::INFINITY;
    let mut inside_hits = 0usize;
    let mut ik_failures = Vec::new();
    let mut q_diff: f64 = 0.0;
    let omega = cfg.max_deflection_deg.to_radians();
    // The optimiser accepts constraint values up to `tol_feasibility` (in each constraint's unit); so does this.
    let tol = cfg.tol_feasibility;
    for (ti, ((pos, kind), tr)) in problem.targets.iter().zip(&s.targets).enumerate() {
        let mut geoms = Vec::new();
        for (a, port) in ports.iter().enumerate() {
            let arm = if a == 0 { "right" } else { "left" };
            let pose = port.pose();
            let approach = problem.approach(pos, *kind, &port.position_mm);
            let local = IkTarget {
                position: pose.inverse_transform_point(pos),
                approach: Some(pose.inverse_transform_vector(&approach)),
            };
            // ik::solve enforces the limits exactly; a plan within `tol` of a limit is re-solved unchecked and judged
            // on its margins below.
            let sol = match ik::solve(m, &local) {
                Ok(sol) => sol,
                Err(e) => match ik::solve_unchecked(m, &local) {
                    Ok(sol) => sol,
                    Err(_) => {
                        ik_failures.push(format!("{arm} arm, target {ti}: {e}"));
                        continue;
                    }
                },
            };
            let recorded = if a == 0 { &tr.right.q } else { &tr.left.q };
            for (i, j) in m.joints.iter().enumerate() {
                let qi = sol.q[i];
                let margin = (qi - j.min).min(j.max - qi) / (j.max - j.min);
                if margin < worst_q.0 {
                    worst_q = (margin, format!("{arm} arm {} at target {ti}", j.name));
                }
                if let Some(r) = recorded.get(i) {
                    q_diff = q_diff.max((r - qi).abs());
                }
            }
            let tip = pose * m.chain().tip(&sol.q);
            worst_tip = worst_tip.max((tip.translation.vector - pos.coords).norm());
            let rot = tip.rotation.matrix();
            let jaw = rot.column(m.approach_axis).into_owned();
            let wrist = tip.translation.vector - jaw * m.home.jaw_mm;
            let shaft = (wrist - port.position_mm.coords).normalize();
            let defl = shaft.dot(&port.inward_normal).clamp(-1.0, 1.0).acos();
            worst_defl = worst_defl.max(defl);
            let g = PosedGeometry::pose(m, &pose, &sol.q);
            let d = collision::distance_to_cloud(&g, skin);
            if d < worst_body.0 {
                worst_body = (d, format!("{arm} arm at target {ti}"));
            }
            for c in g.capsules() {
                for k in 0..=10 {
                    let pt = c.a + (c.b - c.a) * (k as f64 / 10.0);
                    if inside_body_polygon(problem.body, &pt, cfg.body_extend_mm) == Some(true) {
                        inside_hits += 1;
                    }
                }
                worst_table = worst_table.min(table_distance_capsule(problem, &c.a, &c.b) - c.radius);
            }
            for sp in g.spheres() {
                if inside_body_polygon(problem.body, &sp.center, cfg.body_extend_mm) == Some(true) {
                    inside_hits += 1;
                }
                worst_table = worst_table.min(table_distance_capsule(problem, &sp.center, &sp.center) - sp.radius);
            }
            geoms.push(g);
        }
        if geoms.len() == 2 {
            let d = collision::min_distance_parry(&geoms[0], &geoms[1]);
            if d < worst_clear.0 {
                worst_clear = (d, format!("target {ti}"));
            }
        }
    }
    let push = |checks: &mut Vec<Check>, name: &str, passed: bool, worst: f64, limit: f64, detail: String| {
        checks.push(Check { name: name.into(), passed, worst, limit, detail })
    };
    push(
        &mut checks,
        "ik_within_limits",
        ik_failures.is_empty() && worst_q.0 >= -tol,
        worst_q.0,
        0.0,
        if ik_failures.is_empty() {
            format!("smallest joint margin / range: {} ({})", worst_q.0, worst_q.1)
        } else {
            ik_failures.join("; ")
        },
    );
    push(&mut checks, "fk_reaches_targets", worst_tip < 1e-6, worst_tip, 1e-6, "largest |FK(q) - target|, mm".into());
    push(
        &mut checks,
        "joint_values_match_plan",
        q_diff < 1e-6,
        q_diff,
        1e-6,
        "largest difference between recomputed and recorded joint values".into(),
    );
    push(
        &mut checks,
        "deflection",
        worst_defl <= omega + tol,
        worst_defl,
        omega,
        format!("largest shaft deflection from the inward normal, rad ({:.2} deg)", worst_defl.to_degrees()),
    );
    push(
        &mut checks,
        "inter_arm_clearance_parry3d",
        worst_clear.0 >= cfg.min_clearance_mm - tol,
        worst_clear.0,
        cfg.min_clearance_mm,
        format!("smallest arm-arm distance (parry3d), mm, at {}", worst_clear.1),
    );
    push(
        &mut checks,
        "body_clearance_brute_force",
        worst_body.0 >= cfg.body_margin_mm - tol && inside_hits == 0,
        worst_body.0,
        cfg.body_margin_mm,
        format!(
            "smallest distance from the arms to {} skin points, mm ({}); {inside_hits} capsule axis point(s) inside the skin polygon",
            skin.len(),
            worst_body.1
        ),
    );
    push(
        &mut checks,
        "above_table",
        worst_table >= cfg.table_margin_mm - tol,
        worst_table,
        cfg.table_margin_mm,
        "smallest distance from the arms to the table slab (negative = into it), mm".into(),
    );
    let norm_dev = |q: &[f64]| (q.iter().map(|c| c * c).sum::<f64>().sqrt() - 1.0).abs();
    let qdev = norm_dev(&s.x[2..6]).max(norm_dev(&s.x[6..10]));
    // The same acceptance as the optimiser's (hard_feasibility): QUAT_TOL plus the feasibility tolerance. The
    // quaternions are normalised wherever they are used, so this deviation moves no arm.
    push(
        &mut checks,
        "unit_quaternions",
        qdev <= QUAT_TOL + tol,
        qdev,
        QUAT_TOL + tol,
        "| |Q| - 1 | of the optimiser's x".into(),
    );
    Verification { passed: checks.iter().all(|c| c.passed), checks }
}

/// The chosen ports as named points for 3D Slicer: one fiducial per instrument port (RCM) and, when known, its skin
/// entry point.
pub fn port_markups(plan: &Plan) -> Vec<crate::fit::markups::NamedPoints> {
    let mut out = Vec::new();
    let Some(sol) = plan.best.and_then(|b| plan.pairs[b].solution.as_ref()) else { return out };
    for p in &sol.ports {
        out.push(crate::fit::markups::NamedPoints {
            name: format!("robot's {} instrument port: patient's {}", p.arm, p.description),
            kind: "Fiducial".into(),
            points_lps: vec![p.position_mm],
        });
        if let Some(s) = p.skin_point_mm {
            out.push(crate::fit::markups::NamedPoints {
                name: format!("robot's {} instrument skin incision: patient's {}", p.arm, p.description),
                kind: "Fiducial".into(),
                points_lps: vec![s],
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn restart(x: [f64; N_VAR], objective: f64, feasible: bool) -> Restart {
        Restart {
            index: 0,
            seed: 0,
            stream: 0,
            x0: x.to_vec(),
            x: x.to_vec(),
            status: String::new(),
            iterations: 0,
            polish_iterations: 0,
            objective,
            max_violation: 0.0,
            feasible,
        }
    }

    /// A unit quaternion turned `deg` degrees about z from the identity (w, x, y, z).
    fn turned_deg(deg: f64) -> [f64; 4] {
        let h = deg.to_radians() / 2.0;
        [h.cos(), 0.0, 0.0, h.sin()]
    }

    fn x_of(ur: f64, qr: [f64; 4], ul: f64, ql: [f64; 4]) -> [f64; N_VAR] {
        let mut x = [0.0; N_VAR];
        x[0] = ur;
        x[1] = ul;
        x[2..6].copy_from_slice(&qr);
        x[6..10].copy_from_slice(&ql);
        x
    }

    /// Skipping the negligible terms' exp in [`SmoothMax::push`] changes no bit of the value: random streams with
    /// values from within one tau of the maximum to thousands of taus below it, new maxima arriving anywhere.
    #[test]
    fn smooth_max_skips_no_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut skipped = 0;
        for _ in 0..5000 {
            let tau = [0.002, 0.005, 0.5][rng.random_range(0..3)];
            let n = rng.random_range(1..80);
            let vals: Vec<f64> = (0..n)
                .map(|_| rng.random_range(-1.0..1.0) * tau * [1.0, 30.0, 3000.0][rng.random_range(0..3)])
                .collect();
            let mut m = SmoothMax::new(tau);
            let (mut max, mut sum) = (f64::NEG_INFINITY, 0.0);
            for &v in &vals {
                m.push(v);
                if v > max {
                    sum = sum * ((max - v) / tau).exp() + 1.0;
                    max = v;
                } else {
                    skipped += ((v - max) / tau < collision::NEGLIGIBLE_EXPONENT) as usize;
                    sum += ((v - max) / tau).exp();
                }
            }
            assert_eq!(m.value().to_bits(), (max + tau * sum.ln()).to_bits(), "tau {tau}: {vals:?}");
            assert_eq!(m.hard(), max);
        }
        assert!(skipped > 10_000, "only {skipped} negligible terms: the test does not exercise the skip");
    }

    #[test]
    fn basin_bests_are_the_best_feasible_start_of_each_basin_best_first() {
        let q = [1.0, 0.0, 0.0, 0.0];
        let at = |ur: f64, ul: f64| x_of(ur, q, ul, q);
        let runs = [
            restart(at(0.50, 0.50), 1.0, true),
            restart(at(0.51, 0.49), 0.8, true),  // the same basin as 0, better
            restart(at(0.20, 0.50), 0.1, false), // infeasible: never
            restart(at(0.20, 0.50), 1.5, true),  // right port elsewhere
            restart(at(0.50, 0.53), 1.2, true),  // left port 0.03 away: another basin
            restart(at(0.21, 0.51), 0.9, true),  // the basin of 3, better
            restart(at(0.90, 0.10), 2.0, true),
        ];
        let refs: Vec<&Restart> = runs.iter().collect();
        assert_eq!(basin_bests(&refs, 3), vec![1, 5, 4]);
        assert_eq!(basin_bests(&refs, 10), vec![1, 5, 4, 6]);
        assert_eq!(basin_bests(&refs, 1), vec![1]);
        assert!(basin_bests(&refs[2..3], 3).is_empty());
    }

    #[test]
    fn transplants_take_distinct_orientations_from_runs_whose_port_ended_elsewhere_best_first() {
        let xp = x_of(0.4, turned_deg(0.0), 0.6, turned_deg(0.0));
        let runs = [
            // Right arm: same port as the optimum (skipped), then two good ones, one too close to the first.
            restart(x_of(0.4, turned_deg(90.0), 0.6, turned_deg(0.0)), 0.1, true),
            restart(x_of(0.2, turned_deg(40.0), 0.6, turned_deg(0.0)), 0.3, true),
            restart(x_of(0.1, turned_deg(50.0), 0.6, turned_deg(0.0)), 0.4, true),
            restart(x_of(0.7, turned_deg(-60.0), 0.6, turned_deg(0.0)), 0.5, true),
            restart(x_of(0.8, turned_deg(120.0), 0.6, turned_deg(0.0)), 0.6, true),
            // Infeasible: never a source.
            restart(x_of(0.9, turned_deg(170.0), 0.2, turned_deg(100.0)), -5.0, false),
            // Left arm: one distinct orientation at another port, one within 16 degrees of the optimum's.
            restart(x_of(0.4, turned_deg(0.0), 0.3, turned_deg(10.0)), 0.2, true),
            restart(x_of(0.4, turned_deg(0.0), 0.9, turned_deg(-45.0)), 0.7, true),
        ];
        let own: Vec<&Restart> = runs.iter().collect();
        let got = transplants(&xp, &own);
        let want = [
            x_of(0.4, turned_deg(40.0), 0.6, turned_deg(0.0)),
            x_of(0.4, turned_deg(-60.0), 0.6, turned_deg(0.0)),
            x_of(0.4, turned_deg(0.0), 0.6, turned_deg(-45.0)),
        ];
        assert_eq!(got.len(), want.len(), "{got:?}");
        for (g, w) in got.iter().zip(&want) {
            assert!(g.iter().zip(w).all(|(a, b)| (a - b).abs() < 1e-12), "{g:?} vs {w:?}");
        }
        assert_eq!(TRANSPLANTS, 2, "the expectation above takes two per arm");
    }

    #[test]
    fn neighbour_optima_are_the_better_changed_optima_of_pairs_one_space_away() {
        // Pairs (right ICS, left ICS) with their best objective; x[0] tags the pair.
        let spec: [(u8, u8, Option<f64>, bool); 9] = [
            (2, 5, Some(0.1), true),  // 0: neighbour of 4 (diagonal), better: taken
            (2, 6, Some(0.9), true),  // 1: worse than 4: not taken
            (2, 7, None, true),       // 2: no feasible run: nothing to give
            (3, 5, Some(0.2), false), // 3: better but unchanged since the last round: not taken
            (3, 6, Some(0.5), true),  // 4: the pair asked about
            (3, 7, Some(0.3), true),  // 5: neighbour (same right space), better: taken
            (4, 5, Some(0.4), true),  // 6: diagonal, better: taken
            (4, 6, Some(0.5), true),  // 7: equal, not lower: not taken
            (4, 7, Some(0.0), true),  // 8: diagonal, better: taken
        ];
        let pairs: Vec<(u8, u8, (), ())> = spec.iter().map(|s| (s.0, s.1, (), ())).collect();
        let best: Vec<Option<(f64, Vec<f64>)>> =
            spec.iter().enumerate().map(|(k, s)| s.2.map(|f| (f, vec![k as f64; N_VAR]))).collect();
        let changed: Vec<bool> = spec.iter().map(|s| s.3).collect();
        let tags =
            |p: usize| -> Vec<f64> { neighbour_optima(&pairs, &best, &changed, p).iter().map(|x| x[0]).collect() };
        assert_eq!(tags(4), [0.0, 5.0, 6.0, 8.0]);
        // Two spaces away is not a neighbour: pair 2/5's neighbours are 2/6, 3/5 and 3/6, none better than 0.1.
        assert!(tags(0).is_empty());
        // A pair without a feasible run takes every changed neighbour's optimum: 2/7 from 2/6, 3/6 and 3/7.
        assert_eq!(tags(2), [1.0, 4.0, 5.0]);
        // Whole optima, both arms.
        assert!(neighbour_optima(&pairs, &best, &changed, 4).iter().all(|x| x.len() == N_VAR));
    }
}
