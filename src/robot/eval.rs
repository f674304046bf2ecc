//! The plan stage's inner loop: evaluate a pair of instrument arms at their ports over a set of surgical targets.
//!
//! For each target and each arm: inverse kinematics ([`ik::solve_unchecked`], limits reported not clamped), the
//! tip Jacobian and Azimian's `kfp`, `kfo`; per target: the manipulation angle, both elevation angles, both port
//! deflections and the inter-arm minimum distance (eq. 8). Aggregates: FPGCI/FOGCI/CGCI per arm (eqs. 5-7, means
//! over the targets the arm reaches geometrically), their mean over the two arms, and the clearance `C` (eq. 9).
//!
//! [`PairEvaluator::evaluate`] does not allocate once constructed (for up to the capacity given to
//! [`PairEvaluator::new`]); everything is fixed-size nalgebra.

use nalgebra::{Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use super::collision::{min_distance, PosedGeometry};
use super::dh::{JointVector, Pose};
use super::ik::{self, IkError, IkTarget, LimitReport};
use super::indices::{cgci, elevation_angle, kappa_fp_fo, manipulation_angle, port_deflection};
use super::model::RobotModel;

/// What a target point belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetKind {
    /// Left internal mammary artery (harvest).
    Lima,
    /// Left anterior descending artery (anastomosis).
    Lad,
}

/// A surgical target in world (LPS) coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Target {
    pub position_mm: Point3<f64>,
    /// Requested approach direction of the instrument jaws at the target (unit).
    pub approach: Vector3<f64>,
    pub kind: TargetKind,
}

/// Where an arm's RCM sits and how its port frame is oriented (Azimian's `p_b` and `Q`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PortPose {
    pub position_mm: Point3<f64>,
    /// Orientation of the arm's port (RCM) frame in the world.
    pub orientation: UnitQuaternion<f64>,
    /// Unit normal of the body wall at the port, pointing into the body.
    pub inward_normal: Vector3<f64>,
}

impl PortPose {
    /// The port frame as a transform.
    pub fn pose(&self) -> Pose {
        Pose::from_parts(Translation3::from(self.position_mm.coords), self.orientation.to_rotation_matrix())
    }

    /// A port frame whose home shaft direction (`q = 0`) points at `aim`, turned by `roll` about that direction.
    /// A convenient starting orientation for the optimiser.
    pub fn aimed_at(
        model: &RobotModel,
        position_mm: Point3<f64>,
        aim: Point3<f64>,
        inward_normal: Vector3<f64>,
        roll: f64,
    ) -> Self {
        let dir = (aim - position_mm).normalize();
        let base = UnitQuaternion::rotation_between(&model.home.shaft, &dir)
            .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI));
        let spin = UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(dir), roll);
        PortPose { position_mm, orientation: spin * base, inward_normal: inward_normal.normalize() }
    }
}

/// Settings of the evaluation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvalSettings {
    /// World "up" (away from the table); `-y` (anterior) in LPS for a supine patient.
    pub up: Vector3<f64>,
    /// Weights of eq. 7.
    pub gamma_fp: f64,
    pub gamma_fo: f64,
    /// Unit in which the insertion joint's rate enters `kfp`/`kfo`, mm (the insertion column of `J` is multiplied by
    /// it). Azimian's formulas are not invariant to this choice (the projectors `I - J+ J` depend on the joint-space
    /// metric). Default 1 mm, the crate's unit, i.e. the formulas taken literally. Measured on the benchmark CABG scene
    /// (Azimian arm, ~100 mm insertion): with 1 mm, kfp ~ 10-15 and kfo ~ 95-125 (kfo dominated by mm/rad versus
    /// mm/mm columns); with 100 mm both are ~3.0-3.2 (near isotropic, little contrast between configurations).
    pub insertion_unit_mm: f64,
}

impl Default for EvalSettings {
    fn default() -> Self {
        EvalSettings { up: Vector3::new(0.0, -1.0, 0.0), gamma_fp: 1.0, gamma_fo: 1.0, insertion_unit_mm: 1.0 }
    }
}

/// One arm at one target.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmTargetEval {
    /// `None`: reached within limits; otherwise why not (limits are reported, never clamped).
    pub error: Option<IkError>,
    /// False when no joint values exist at all (then the fields below are meaningless: q = 0, k = inf).
    pub solved: bool,
    pub q: JointVector,
    pub limits: LimitReport,
    pub kfp: f64,
    pub kfo: f64,
    /// Shaft direction (RCM -> tip), world.
    pub shaft: Vector3<f64>,
    pub elevation_rad: f64,
    /// Angle between the shaft and the inward port normal (eq. 18).
    pub deflection_rad: f64,
    /// |FK(IK(p)) - p|, mm (a health check; ~1e-12).
    pub tip_error_mm: f64,
}

/// Both arms at one target.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TargetEval {
    pub kind: TargetKind,
    pub left: ArmTargetEval,
    pub right: ArmTargetEval,
    pub manipulation_angle_rad: f64,
    /// Eq. 8, signed (negative = overlap); NaN if an arm has no solution.
    pub min_distance_mm: f64,
}

/// Aggregates over the targets.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct PairSummary {
    pub n_targets: usize,
    /// Targets an arm could not reach within its limits (or at all).
    pub n_failed_left: usize,
    pub n_failed_right: usize,
    pub fpgci_left: f64,
    pub fogci_left: f64,
    pub fpgci_right: f64,
    pub fogci_right: f64,
    pub cgci_left: f64,
    pub cgci_right: f64,
    /// Mean of the two arms' CGCI.
    pub cgci: f64,
    /// Eq. 9, mm.
    pub clearance_mm: f64,
    /// Smallest normalised limit margin over both arms and all targets (< 0: some limit violated).
    pub worst_limit_margin_normalised: f64,
    pub max_deflection_rad: f64,
}

/// Result buffer of [`PairEvaluator::evaluate`].
#[derive(Clone, Debug, Default)]
pub struct PairEvaluation {
    pub targets: Vec<TargetEval>,
    pub summary: PairSummary,
}

/// Preallocated evaluator for a pair of arms.
#[derive(Debug, Clone)]
pub struct PairEvaluator {
    left: RobotModel,
    right: RobotModel,
    pub settings: EvalSettings,
    out: PairEvaluation,
}

struct ArmAcc {
    fp: f64,
    fo: f64,
    n: usize,
    failed: usize,
}

impl PairEvaluator {
    /// `capacity`: the number of targets to preallocate for.
    pub fn new(left: RobotModel, right: RobotModel, settings: EvalSettings, capacity: usize) -> Self {
        PairEvaluator {
            left,
            right,
            settings,
            out: PairEvaluation { targets: Vec::with_capacity(capacity), summary: PairSummary::default() },
        }
    }

    pub fn left(&self) -> &RobotModel {
        &self.left
    }

    pub fn right(&self) -> &RobotModel {
        &self.right
    }

    /// Evaluates one arm at one target; `geom` receives its posed collision geometry.
    #[inline]
    pub fn evaluate_arm(
        model: &RobotModel,
        port: &PortPose,
        port_pose: &Pose,
        target: &Target,
        settings: &EvalSettings,
        geom: &mut PosedGeometry,
    ) -> ArmTargetEval {
        let p_local = port_pose.inverse_transform_point(&target.position_mm);
        let a_local = port_pose.inverse_transform_vector(&target.approach);
        let it = IkTarget { position: p_local, approach: Some(a_local) };
        match ik::solve_unchecked(model, &it) {
            Ok(sol) => {
                let error = ik::check_limits(model, &sol, p_local.coords.norm()).err();
                let (tip, mut j) = model.chain().jacobian(&sol.q);
                if settings.insertion_unit_mm != 1.0 {
                    j.column_mut(2).scale_mut(settings.insertion_unit_mm);
                }
                let (kfp, kfo) = kappa_fp_fo(&j, model.dof());
                let rot: &Rotation3<f64> = &port_pose.rotation;
                let shaft = rot * sol.shaft;
                geom.update(model, port_pose, &sol.q);
                ArmTargetEval {
                    error,
                    solved: true,
                    q: sol.q,
                    limits: sol.limits,
                    kfp,
                    kfo,
                    shaft,
                    elevation_rad: elevation_angle(&shaft, &settings.up),
                    deflection_rad: port_deflection(&shaft, &port.inward_normal),
                    tip_error_mm: (tip.translation.vector - p_local.coords).norm(),
                }
            }
            Err(e) => ArmTargetEval {
                error: Some(e),
                solved: false,
                q: JointVector::zeros(),
                limits: LimitReport {
                    worst_joint: 0,
                    worst_role: super::model::JointRole::Insertion,
                    worst_margin: f64::NEG_INFINITY,
                    worst_margin_normalised: f64::NEG_INFINITY,
                    min_revolute_margin_rad: f64::NEG_INFINITY,
                    insertion_margin_mm: f64::NEG_INFINITY,
                },
                kfp: f64::INFINITY,
                kfo: f64::INFINITY,
                shaft: Vector3::zeros(),
                elevation_rad: f64::NAN,
                deflection_rad: f64::NAN,
                tip_error_mm: f64::NAN,
            },
        }
    }

    /// Evaluates both arms at every target. No heap allocation when `targets.len()` is within the capacity.
    pub fn evaluate(&mut self, left: &PortPose, right: &PortPose, targets: &[Target]) -> &PairEvaluation {
        let lp = left.pose();
        let rp = right.pose();
        let settings = self.settings;
        self.out.targets.clear();
        let mut gl = PosedGeometry::default();
        let mut gr = PosedGeometry::default();
        let mut acc_l = ArmAcc { fp: 0.0, fo: 0.0, n: 0, failed: 0 };
        let mut acc_r = ArmAcc { fp: 0.0, fo: 0.0, n: 0, failed: 0 };
        let mut clearance = f64::INFINITY;
        let mut worst_margin = f64::INFINITY;
        let mut max_defl: f64 = 0.0;
        for t in targets {
            let el = Self::evaluate_arm(&self.left, left, &lp, t, &settings, &mut gl);
            let er = Self::evaluate_arm(&self.right, right, &rp, t, &settings, &mut gr);
            let (dmin, manip) = if el.solved && er.solved {
                (min_distance(&gl, &gr), manipulation_angle(&el.shaft, &er.shaft))
            } else {
                (f64::NAN, f64::NAN)
            };
            for (e, acc) in [(&el, &mut acc_l), (&er, &mut acc_r)] {
                if e.error.is_some() {
                    acc.failed += 1;
                }
                if e.solved {
                    acc.fp += e.kfp;
                    acc.fo += e.kfo;
                    acc.n += 1;
                    max_defl = max_defl.max(e.deflection_rad);
                }
                worst_margin = worst_margin.min(e.limits.worst_margin_normalised);
            }
            if dmin < clearance {
                clearance = dmin;
            }
            self.out.targets.push(TargetEval {
                kind: t.kind,
                left: el,
                right: er,
                manipulation_angle_rad: manip,
                min_distance_mm: dmin,
            });
        }
        let mean = |s: f64, n: usize| if n > 0 { s / n as f64 } else { f64::INFINITY };
        let (g1, g2) = (self.settings.gamma_fp, self.settings.gamma_fo);
        let s = &mut self.out.summary;
        s.n_targets = targets.len();
        s.n_failed_left = acc_l.failed;
        s.n_failed_right = acc_r.failed;
        s.fpgci_left = mean(acc_l.fp, acc_l.n);
        s.fogci_left = mean(acc_l.fo, acc_l.n);
        s.fpgci_right = mean(acc_r.fp, acc_r.n);
        s.fogci_right = mean(acc_r.fo, acc_r.n);
        s.cgci_left = cgci(s.fpgci_left, s.fogci_left, g1, g2);
        s.cgci_right = cgci(s.fpgci_right, s.fogci_right, g1, g2);
        s.cgci = 0.5 * (s.cgci_left + s.cgci_right);
        s.clearance_mm = clearance;
        s.worst_limit_margin_normalised = worst_margin;
        s.max_deflection_rad = max_defl;
        &self.out
    }

    /// The last result.
    pub fn last(&self) -> &PairEvaluation {
        &self.out
    }
}
