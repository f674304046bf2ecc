//! Robot descriptions as data: the TOML schema, its loader and validation, and the compiled [`RobotModel`].
//!
//! # File format (`pipelines/robots/*.toml`)
//! ```toml
//! name = "dvrk_psm_lnd"
//! convention = "modified_dh"      # Craig's modified DH; the only convention accepted
//! length_unit = "m"               # "mm" (default) or "m": every length in the file except [collision] is in this unit
//! characteristic_length = 0.1     # optional, Jacobian normalisation for Song's tcv (default 100 mm)
//!
//! [[joints]]                      # the active section, base frame = the port (RCM) frame
//! name = "outer yaw"
//! role = "outer_yaw"              # outer_yaw, outer_pitch, insertion, [roll, [wrist_pitch, wrist_yaw]]
//! type = "revolute"               # or "prismatic"
//! alpha_rad = 1.5707963267948966  # alpha_{i-1}
//! a = 0.0                         # a_{i-1}
//! theta_rad = 0.0                 # constant part of theta_i
//! d = 0.0                         # constant part of d_i
//! offset = 1.5707963267948966     # rad (revolute) or length unit (prismatic), added to the joint value
//! min = -4.712                    # joint limits on the joint value (rad or length unit)
//! max = 4.712
//!
//! [tool]                          # fixed modified-DH row from the last joint frame to the tool tip
//! alpha_rad = -1.5707963267948966
//! theta_rad = 1.5707963267948966
//! d = 0.0102
//! approach_axis = "z"             # tool-frame axis that is the instrument's approach direction
//!
//! [[collision.capsules]]          # always millimetres; frames: "rcm", "yaw", "shaft", "instrument" (see CollisionFrame)
//! name = "instrument holder"
//! frame = "shaft"
//! a_mm = [0.0, 0.0, -50.0]
//! b_mm = [0.0, 0.0, -370.0]
//! radius_mm = 50.0
//! ```
//! Optional `[[passive]]` rows (same fields plus `value`, the default setting) place the active section's base for
//! arms like Song et al.'s whose table starts at the robot base; the port frame is then the frame before the first
//! active joint, moved to the RCM.
//!
//! # Geometry checks at load
//! The remote centre of motion (RCM) is computed, not declared: it is the intersection of the outer-yaw and
//! outer-pitch axes, and the insertion axis must pass through it. The joint offsets must make `q = 0` the straight
//! instrument (approach direction = shaft direction) with the wrist-pitch axis on the shaft and the wrist-yaw axis
//! perpendicular to it: the closed-form inverse kinematics in [`super::ik`] relies on these facts. A file that breaks
//! them is rejected with an error naming the file and the failed condition.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Point3, Translation3, Vector3};
use serde::{Deserialize, Serialize};

use super::dh::{rot_axis, Chain, DhRow, JointKind, JointVector, Pose, MAX_JOINTS};

/// Errors loading or validating a robot description.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: cannot read: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: field `{field}`: {reason}")]
    Invalid { path: String, field: String, reason: String },
}

/// Length unit of a robot file.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LengthUnit {
    #[default]
    Mm,
    M,
}

impl LengthUnit {
    /// Factor to millimetres.
    pub fn to_mm(self) -> f64 {
        match self {
            LengthUnit::Mm => 1.0,
            LengthUnit::M => 1000.0,
        }
    }
}

/// What a joint does in the RCM mechanism.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointRole {
    OuterYaw,
    OuterPitch,
    Insertion,
    Roll,
    WristPitch,
    WristYaw,
    /// Set-up joint (only in `[[passive]]`).
    Passive,
}

impl JointRole {
    /// Human-readable name used in error messages.
    pub fn name(self) -> &'static str {
        match self {
            JointRole::OuterYaw => "outer yaw",
            JointRole::OuterPitch => "outer pitch",
            JointRole::Insertion => "insertion",
            JointRole::Roll => "instrument roll",
            JointRole::WristPitch => "wrist pitch",
            JointRole::WristYaw => "wrist yaw",
            JointRole::Passive => "passive",
        }
    }
}

const ROLE_ORDER: [JointRole; 6] = [
    JointRole::OuterYaw,
    JointRole::OuterPitch,
    JointRole::Insertion,
    JointRole::Roll,
    JointRole::WristPitch,
    JointRole::WristYaw,
];

fn default_passive() -> JointRole {
    JointRole::Passive
}

/// One DH row of a robot file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointSpec {
    pub name: String,
    #[serde(default = "default_passive")]
    pub role: JointRole,
    #[serde(rename = "type")]
    pub kind: JointKind,
    #[serde(default)]
    pub alpha_rad: f64,
    #[serde(default)]
    pub a: f64,
    #[serde(default)]
    pub theta_rad: f64,
    #[serde(default)]
    pub d: f64,
    #[serde(default)]
    pub offset: f64,
    pub min: f64,
    pub max: f64,
    /// Default joint value (passive joints).
    #[serde(default)]
    pub value: f64,
}

/// Tool-frame axis.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    X,
    Y,
    #[default]
    Z,
}

impl Axis {
    fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }
}

/// The fixed tool row (modified DH, in the file's length unit).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToolSpec {
    #[serde(default)]
    pub alpha_rad: f64,
    #[serde(default)]
    pub a: f64,
    #[serde(default)]
    pub theta_rad: f64,
    #[serde(default)]
    pub d: f64,
    #[serde(default)]
    pub approach_axis: Axis,
}

/// The moving frame a collision primitive is rigidly attached to. `rcm`, `yaw` and `shaft` have their origin at the
/// RCM; `instrument` travels with the insertion joint.
///
/// * `rcm`: the port frame itself (does not move).
/// * `yaw`: turns with the outer yaw only. Axes: `z` = shaft direction (into the body) at `q = 0`, `x` = the
///   outer-pitch axis, `y = z x x`. Use it for the parts that do not pitch (yaw housing, proximal parallelogram link).
/// * `shaft`: turns with outer yaw and outer pitch, does not translate with insertion. It coincides with `yaw` at
///   `q = 0`, so `z` is always the shaft direction; "behind the RCM" (outside the body) is `z < 0`.
/// * `instrument`: the `shaft` frame moved along the shaft with the insertion joint, its origin at the wrist-pitch
///   axis (the instrument's distal end of the straight shaft, at depth `q_insertion + depth0_mm` beyond the RCM). The
///   instrument's housing and the carriage holding it sit at a fixed distance behind the wrist (`z = -L`, `L` the
///   instrument's length), so they come closer to the patient as the instrument goes deeper, as on a real arm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionFrame {
    Rcm,
    Yaw,
    Shaft,
    Instrument,
}

/// A capsule (cylinder with hemispherical caps, Azimian's "cylisphere"): segment `a`-`b` and radius, mm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CapsuleSpec {
    pub name: String,
    pub frame: CollisionFrame,
    pub a_mm: [f64; 3],
    pub b_mm: [f64; 3],
    pub radius_mm: f64,
}

/// A sphere, mm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SphereSpec {
    pub name: String,
    pub frame: CollisionFrame,
    pub center_mm: [f64; 3],
    pub radius_mm: f64,
}

/// Collision geometry of the part of the arm outside the body.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollisionSpec {
    #[serde(default)]
    pub capsules: Vec<CapsuleSpec>,
    #[serde(default)]
    pub spheres: Vec<SphereSpec>,
}

/// Most primitives of each kind per arm (fixed so posed geometry is allocation free).
pub const MAX_CAPSULES: usize = 8;
/// See [`MAX_CAPSULES`].
pub const MAX_SPHERES: usize = 4;

/// Changes a procedure file may make to an arm's collision geometry. All fields optional:
/// `replace` swaps the whole set, then `patch` edits named primitives, then `radius_margin_mm` inflates every
/// radius (a safety margin).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollisionOverride {
    #[serde(default)]
    pub replace: Option<CollisionSpec>,
    #[serde(default)]
    pub patch: Vec<PrimitivePatch>,
    #[serde(default)]
    pub radius_margin_mm: Option<f64>,
}

/// Edits one named primitive (capsule or sphere); unset fields keep their value.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrimitivePatch {
    pub name: String,
    #[serde(default)]
    pub frame: Option<CollisionFrame>,
    #[serde(default)]
    pub a_mm: Option<[f64; 3]>,
    #[serde(default)]
    pub b_mm: Option<[f64; 3]>,
    #[serde(default)]
    pub center_mm: Option<[f64; 3]>,
    #[serde(default)]
    pub radius_mm: Option<f64>,
}

/// A robot file as written.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotFile {
    pub name: String,
    #[serde(default)]
    pub description: String,
    #[serde(default)]
    pub source: String,
    pub convention: String,
    #[serde(default)]
    pub length_unit: LengthUnit,
    #[serde(default)]
    pub characteristic_length: Option<f64>,
    #[serde(default)]
    pub passive: Vec<JointSpec>,
    pub joints: Vec<JointSpec>,
    #[serde(default)]
    pub tool: ToolSpec,
    #[serde(default)]
    pub collision: CollisionSpec,
}

/// How a procedure file names an arm: a robot file (relative paths against the procedure file's directory) or an
/// inline description, plus optional collision overrides.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotRef {
    #[serde(default)]
    pub file: Option<PathBuf>,
    #[serde(default)]
    pub inline: Option<RobotFile>,
    #[serde(default)]
    pub collision: Option<CollisionOverride>,
}

impl RobotRef {
    /// Loads the referenced model and applies the overrides. `origin` names the procedure file in errors.
    pub fn resolve(&self, base_dir: &Path, origin: &str) -> Result<RobotModel, ModelError> {
        let model = match (&self.file, &self.inline) {
            (Some(f), None) => RobotModel::from_toml_file(&base_dir.join(f))?,
            (None, Some(inline)) => RobotModel::from_file_struct(inline.clone(), origin)?,
            _ => {
                return Err(ModelError::Invalid {
                    path: origin.to_string(),
                    field: "robot".into(),
                    reason: "give exactly one of `file` and `inline`".into(),
                })
            }
        };
        match &self.collision {
            Some(o) => model.apply_override(o, origin),
            None => Ok(model),
        }
    }
}

/// Limits and kind of one joint, in mm / rad.
#[derive(Clone, Debug, PartialEq)]
pub struct JointInfo {
    pub name: String,
    pub role: JointRole,
    pub kind: JointKind,
    pub min: f64,
    pub max: f64,
}

impl JointInfo {
    /// Distance of `q` from the nearer limit (negative outside), in the joint's unit.
    #[inline]
    pub fn margin(&self, q: f64) -> f64 {
        (q - self.min).min(self.max - q)
    }

    /// [`Self::margin`] divided by the joint's range.
    #[inline]
    pub fn margin_normalised(&self, q: f64) -> f64 {
        self.margin(q) / (self.max - self.min).max(1e-12)
    }
}

/// Geometry of the mechanism at `q = 0`, in the port (RCM) frame; derived and checked at load, used by the IK.
#[derive(Clone, Copy, Debug)]
pub struct HomeGeometry {
    /// Outer-yaw axis direction (through the RCM).
    pub yaw_axis: Vector3<f64>,
    /// Outer-pitch axis direction (through the RCM).
    pub pitch_axis: Vector3<f64>,
    /// Shaft (insertion) direction, pointing into the body.
    pub shaft: Vector3<f64>,
    /// Depth along the shaft of the wrist-pitch axis (or of the tip, without a wrist) at `q = 0`.
    pub depth0_mm: f64,
    /// Distance from wrist-pitch axis to wrist-yaw axis along the straight instrument (0 when they intersect).
    pub wrist_link_mm: f64,
    /// Distance from wrist-yaw axis to the tip along the approach direction.
    pub jaw_mm: f64,
    /// Wrist-pitch axis direction at `q = 0`.
    pub wrist_pitch_axis: Vector3<f64>,
    /// Wrist-yaw axis direction at `q = 0`.
    pub wrist_yaw_axis: Vector3<f64>,
    /// Which joints exist: 3 (no roll), 4 (roll), 6 (roll + wrist).
    pub n_active: usize,
}

/// A loaded, validated robot (all lengths mm).
#[derive(Clone, Debug)]
pub struct RobotModel {
    pub name: String,
    pub description: String,
    pub source: String,
    /// Active joints in chain order.
    pub joints: Vec<JointInfo>,
    /// Set-up joints before the port frame (may be empty) with their default values.
    pub passive: Vec<(JointInfo, f64)>,
    pub(crate) passive_rows: Vec<DhRow>,
    /// Active rows as written (before re-basing onto the RCM).
    pub(crate) active_rows: Vec<DhRow>,
    /// The active chain with its base at the RCM (port frame).
    pub(crate) chain: Chain,
    /// RCM position in the frame before the first active joint (zero when the table starts at the RCM).
    pub rcm_in_active_base_mm: Vector3<f64>,
    pub approach_axis: usize,
    /// Jacobian normalisation length for Song's tcv (mm).
    pub characteristic_length_mm: f64,
    pub collision: CollisionSpec,
    pub home: HomeGeometry,
    pub(crate) tool_pose: Pose,
    /// Where the model came from (for error messages).
    pub origin: String,
}

fn invalid(path: &str, field: impl Into<String>, reason: impl Into<String>) -> ModelError {
    ModelError::Invalid { path: path.to_string(), field: field.into(), reason: reason.into() }
}

fn finite(path: &str, field: &str, v: f64) -> Result<f64, ModelError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(path, field, format!("not a finite number ({v})")))
    }
}

fn compile_row(path: &str, table: &str, i: usize, j: &JointSpec, k: f64) -> Result<(DhRow, JointInfo), ModelError> {
    let f = |name: &str, v: f64| finite(path, &format!("{table}[{i}].{name}"), v);
    let len_or_rad = match j.kind {
        JointKind::Revolute => 1.0,
        JointKind::Prismatic => k,
    };
    let row = DhRow {
        alpha: f("alpha_rad", j.alpha_rad)?,
        a: f("a", j.a)? * k,
        theta: f("theta_rad", j.theta_rad)?,
        d: f("d", j.d)? * k,
        offset: f("offset", j.offset)? * len_or_rad,
        kind: j.kind,
    };
    let (min, max) = (f("min", j.min)? * len_or_rad, f("max", j.max)? * len_or_rad);
    if min > max {
        return Err(invalid(path, format!("{table}[{i}].min"), format!("min {} > max {}", j.min, j.max)));
    }
    Ok((row, JointInfo { name: j.name.clone(), role: j.role, kind: j.kind, min, max }))
}

/// Closest points of two lines `p + s u`, `q + t v`; `None` when (nearly) parallel.
fn line_line(
    p: &Point3<f64>,
    u: &Vector3<f64>,
    q: &Point3<f64>,
    v: &Vector3<f64>,
) -> Option<(Point3<f64>, Point3<f64>)> {
    let w = p - q;
    let (a, b, c, d, e) = (u.dot(u), u.dot(v), v.dot(v), u.dot(&w), v.dot(&w));
    let den = a * c - b * b;
    if den.abs() < 1e-12 {
        return None;
    }
    let s = (b * e - c * d) / den;
    let t = (a * e - b * d) / den;
    Some((p + u * s, q + v * t))
}

fn dist_to_line(x: &Point3<f64>, p: &Point3<f64>, u: &Vector3<f64>) -> f64 {
    let w = x - p;
    (w - u * w.dot(u)).norm()
}

impl RobotModel {
    /// Loads and validates a robot TOML file.
    pub fn from_toml_file(path: &Path) -> Result<Self, ModelError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io { path: p.clone(), source })?;
        Self::from_toml_str(&text, &p)
    }

    /// Parses and validates robot TOML; `origin` names the source in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ModelError> {
        let file: RobotFile =
            toml::from_str(text).map_err(|e| ModelError::Parse { path: origin.to_string(), message: e.to_string() })?;
        Self::from_file_struct(file, origin)
    }

    /// Validates a parsed description.
    pub fn from_file_struct(file: RobotFile, origin: &str) -> Result<Self, ModelError> {
        let path = origin;
        if file.convention != "modified_dh" {
            return Err(invalid(
                path,
                "convention",
                format!("`{}`: only \"modified_dh\" is supported", file.convention),
            ));
        }
        let k = file.length_unit.to_mm();
        let n = file.joints.len();
        if !(n == 3 || n == 4 || n == 6) {
            return Err(invalid(path, "joints", format!("{n} active joints; expected 3, 4 or 6 (see JointRole)")));
        }
        if file.passive.len() + n > MAX_JOINTS {
            return Err(invalid(path, "passive", format!("more than {MAX_JOINTS} joints in all")));
        }
        let mut active_rows = Vec::with_capacity(n);
        let mut joints = Vec::with_capacity(n);
        for (i, j) in file.joints.iter().enumerate() {
            if j.role != ROLE_ORDER[i] {
                return Err(invalid(
                    path,
                    format!("joints[{i}].role"),
                    format!("{:?}: active joints must be, in order, {:?}", j.role, &ROLE_ORDER[..n]),
                ));
            }
            let want = if j.role == JointRole::Insertion { JointKind::Prismatic } else { JointKind::Revolute };
            if j.kind != want {
                return Err(invalid(
                    path,
                    format!("joints[{i}].type"),
                    format!("{} must be {:?}", j.role.name(), want),
                ));
            }
            let (row, info) = compile_row(path, "joints", i, j, k)?;
            active_rows.push(row);
            joints.push(info);
        }
        let mut passive_rows = Vec::new();
        let mut passive = Vec::new();
        for (i, j) in file.passive.iter().enumerate() {
            if j.role != JointRole::Passive {
                return Err(invalid(path, format!("passive[{i}].role"), "passive rows take no role"));
            }
            let (row, info) = compile_row(path, "passive", i, j, k)?;
            let v = finite(path, &format!("passive[{i}].value"), j.value)?
                * if j.kind == JointKind::Prismatic { k } else { 1.0 };
            passive_rows.push(row);
            passive.push((info, v));
        }
        let t = &file.tool;
        let tool_row = DhRow::fixed(
            finite(path, "tool.alpha_rad", t.alpha_rad)?,
            finite(path, "tool.a", t.a)? * k,
            finite(path, "tool.theta_rad", t.theta_rad)?,
            finite(path, "tool.d", t.d)? * k,
        );
        let tool_pose = tool_row.transform(0.0);
        let approach_axis = t.approach_axis.index();
        let characteristic_length_mm = match file.characteristic_length {
            Some(l) if l.is_finite() && l > 0.0 => l * k,
            Some(l) => return Err(invalid(path, "characteristic_length", format!("{l} must be > 0"))),
            None => 100.0,
        };
        validate_collision(path, &file.collision)?;

        // Geometry at q = 0 in the active base frame.
        let raw = Chain::new(&active_rows, Pose::identity(), tool_pose);
        let q0 = JointVector::zeros();
        let st = raw.state(&q0);
        let axis = |i: usize| {
            (Point3::from(st.frames[i].translation.vector), st.frames[i].rotation.matrix().column(2).into_owned())
        };
        let (p1, w1) = axis(0);
        let (p2, w2) = axis(1);
        let (c1, c2) = line_line(&p1, &w1, &p2, &w2)
            .ok_or_else(|| invalid(path, "joints[1].alpha_rad", "outer yaw and outer pitch axes are parallel"))?;
        if (c1 - c2).norm() > 1e-6 {
            return Err(invalid(
                path,
                "joints[1]",
                format!("outer yaw and pitch axes miss each other by {:.3e} mm: no RCM", (c1 - c2).norm()),
            ));
        }
        if w1.dot(&w2).abs() > 1e-9 {
            return Err(invalid(path, "joints[1].alpha_rad", "outer yaw and pitch axes must be perpendicular"));
        }
        let rcm = nalgebra::center(&c1, &c2);
        let (p3, w3) = axis(2);
        if dist_to_line(&rcm, &p3, &w3) > 1e-6 {
            return Err(invalid(path, "joints[2]", "the insertion axis does not pass through the RCM"));
        }
        if w3.dot(&w2).abs() > 1e-9 {
            return Err(invalid(path, "joints[2].alpha_rad", "the shaft must be perpendicular to the pitch axis"));
        }
        let base = Pose::from_parts(Translation3::from(-rcm.coords), nalgebra::Rotation3::identity());
        let chain = Chain::new(&active_rows, base, tool_pose);
        let st = chain.state(&q0);
        let ax = |i: usize| {
            (Point3::from(st.frames[i].translation.vector), st.frames[i].rotation.matrix().column(2).into_owned())
        };
        let shaft: Vector3<f64> = w3;
        let tip = Point3::from(st.tip.translation.vector);
        let approach: Vector3<f64> = st.tip.rotation.matrix().column(approach_axis).into_owned();
        if approach.dot(&shaft) < 1.0 - 1e-9 {
            return Err(invalid(
                path,
                "tool.approach_axis",
                "at q = 0 the approach direction must equal the shaft direction (straight instrument); fix the offsets",
            ));
        }
        let o = Point3::origin();
        let mut home = HomeGeometry {
            yaw_axis: w1,
            pitch_axis: w2,
            shaft,
            depth0_mm: 0.0,
            wrist_link_mm: 0.0,
            jaw_mm: 0.0,
            wrist_pitch_axis: Vector3::zeros(),
            wrist_yaw_axis: Vector3::zeros(),
            n_active: n,
        };
        if n >= 4 {
            let (_, w4) = ax(3);
            if w4.dot(&shaft).abs() < 1.0 - 1e-9 {
                return Err(invalid(path, "joints[3]", "the roll axis must be the shaft axis"));
            }
        }
        if n == 6 {
            let (p5, w5) = ax(4);
            let (p6, w6) = ax(5);
            if dist_to_line(&p5, &o, &shaft) > 1e-6 || w5.dot(&shaft).abs() > 1e-9 {
                return Err(invalid(path, "joints[4]", "the wrist-pitch axis must cross the shaft at a right angle"));
            }
            if dist_to_line(&p6, &o, &shaft) > 1e-6 || w6.dot(&shaft).abs() > 1e-9 || w6.dot(&w5).abs() > 1e-9 {
                return Err(invalid(
                    path,
                    "joints[5]",
                    "at q = 0 the wrist-yaw axis must cross the shaft, perpendicular to it and to the wrist pitch",
                ));
            }
            // Tip on the approach line through the yaw axis.
            if dist_to_line(&tip, &o, &shaft) > 1e-6 {
                return Err(invalid(path, "tool", "at q = 0 the tip must lie on the shaft axis"));
            }
            home.depth0_mm = p5.coords.dot(&shaft);
            home.wrist_link_mm = (p6 - p5).dot(&shaft);
            home.jaw_mm = (tip - p6).dot(&shaft);
            home.wrist_pitch_axis = w5;
            home.wrist_yaw_axis = w6;
            if home.wrist_link_mm < -1e-9 || home.jaw_mm <= 0.0 {
                return Err(invalid(path, "tool", "the wrist-yaw axis and the tip must lie distal of the wrist pitch"));
            }
        } else {
            if dist_to_line(&tip, &o, &shaft) > 1e-6 {
                return Err(invalid(path, "tool", "at q = 0 the tip must lie on the shaft axis"));
            }
            home.depth0_mm = tip.coords.dot(&shaft);
        }
        Ok(RobotModel {
            name: file.name.clone(),
            description: file.description.clone(),
            source: file.source.clone(),
            joints,
            passive,
            passive_rows,
            active_rows,
            chain,
            rcm_in_active_base_mm: rcm.coords,
            approach_axis,
            characteristic_length_mm,
            collision: file.collision.clone(),
            home,
            tool_pose,
            origin: origin.to_string(),
        })
    }

    /// Number of active joints.
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// The active chain, based at the port (RCM) frame.
    pub fn chain(&self) -> &Chain {
        &self.chain
    }

    /// Joint-limit arrays (min, max), mm / rad; entries past [`Self::dof`] are zero.
    pub fn limits(&self) -> (JointVector, JointVector) {
        let mut lo = JointVector::zeros();
        let mut hi = JointVector::zeros();
        for (i, j) in self.joints.iter().enumerate() {
            lo[i] = j.min;
            hi[i] = j.max;
        }
        (lo, hi)
    }

    /// The whole table (passive rows then active rows, as written) at the given passive values, based at the robot
    /// base. Its tip equals `passive_to_port(qp) * chain().tip(qa)`.
    pub fn full_chain(&self) -> Chain {
        let mut rows = self.passive_rows.clone();
        rows.extend_from_slice(&self.active_rows);
        Chain::new(&rows, Pose::identity(), self.tool_pose)
    }

    /// Default passive joint values.
    pub fn passive_defaults(&self) -> Vec<f64> {
        self.passive.iter().map(|(_, v)| *v).collect()
    }

    /// Pose of the port (RCM) frame in the robot base frame for the given passive joint values.
    pub fn passive_to_port(&self, qp: &[f64]) -> Pose {
        let mut t = Pose::identity();
        for (i, r) in self.passive_rows.iter().enumerate() {
            t *= r.transform(qp.get(i).copied().unwrap_or(0.0));
        }
        t * Pose::from_parts(Translation3::from(self.rcm_in_active_base_mm), nalgebra::Rotation3::identity())
    }

    /// Rotation of a collision frame at joint values `q` (port frame coordinates).
    #[inline]
    pub fn collision_frame(&self, frame: CollisionFrame, q: &JointVector) -> Matrix3<f64> {
        let h = &self.home;
        let y0 = Matrix3::from_columns(&[h.pitch_axis, h.shaft.cross(&h.pitch_axis), h.shaft]);
        match frame {
            CollisionFrame::Rcm => Matrix3::identity(),
            CollisionFrame::Yaw => rot_axis(&h.yaw_axis, q[0]) * y0,
            CollisionFrame::Shaft | CollisionFrame::Instrument => {
                rot_axis(&h.yaw_axis, q[0]) * rot_axis(&h.pitch_axis, q[1]) * y0
            }
        }
    }

    /// Origin of a collision frame along its own `z` axis, mm: the wrist-pitch depth `q_insertion + depth0_mm` for
    /// `instrument`, 0 (the RCM) for the others.
    #[inline]
    pub fn collision_frame_depth(&self, frame: CollisionFrame, q: &JointVector) -> f64 {
        match frame {
            CollisionFrame::Instrument => q[2] + self.home.depth0_mm,
            _ => 0.0,
        }
    }

    /// Rotations of the `[rcm, yaw, shaft, instrument]` collision frames at `q` (same as [`Self::collision_frame`],
    /// fewer trig calls).
    #[inline]
    pub fn collision_frames(&self, q: &JointVector) -> [Matrix3<f64>; 4] {
        let h = &self.home;
        let y0 = Matrix3::from_columns(&[h.pitch_axis, h.shaft.cross(&h.pitch_axis), h.shaft]);
        let ry = rot_axis(&h.yaw_axis, q[0]);
        let yaw = ry * y0;
        let shaft = ry * rot_axis(&h.pitch_axis, q[1]) * y0;
        [Matrix3::identity(), yaw, shaft, shaft]
    }

    /// A copy with the collision geometry overridden (errors name this model's file).
    pub fn with_collision_override(&self, o: &CollisionOverride) -> Result<RobotModel, ModelError> {
        self.apply_override(o, &self.origin)
    }

    /// [`Self::with_collision_override`] with errors naming `origin` (the procedure file).
    pub fn apply_override(&self, o: &CollisionOverride, origin: &str) -> Result<RobotModel, ModelError> {
        let mut c = o.replace.clone().unwrap_or_else(|| self.collision.clone());
        for (i, p) in o.patch.iter().enumerate() {
            let field = format!("collision.patch[{i}]");
            if let Some(cap) = c.capsules.iter_mut().find(|x| x.name == p.name) {
                if p.center_mm.is_some() {
                    return Err(invalid(origin, field, format!("`{}` is a capsule: no center_mm", p.name)));
                }
                cap.frame = p.frame.unwrap_or(cap.frame);
                cap.a_mm = p.a_mm.unwrap_or(cap.a_mm);
                cap.b_mm = p.b_mm.unwrap_or(cap.b_mm);
                cap.radius_mm = p.radius_mm.unwrap_or(cap.radius_mm);
            } else if let Some(s) = c.spheres.iter_mut().find(|x| x.name == p.name) {
                if p.a_mm.is_some() || p.b_mm.is_some() {
                    return Err(invalid(origin, field, format!("`{}` is a sphere: no a_mm/b_mm", p.name)));
                }
                s.frame = p.frame.unwrap_or(s.frame);
                s.center_mm = p.center_mm.unwrap_or(s.center_mm);
                s.radius_mm = p.radius_mm.unwrap_or(s.radius_mm);
            } else {
                return Err(invalid(origin, field, format!("no primitive named `{}`", p.name)));
            }
        }
        if let Some(m) = o.radius_margin_mm {
            if !m.is_finite() {
                return Err(invalid(origin, "collision.radius_margin_mm", "not finite"));
            }
            c.capsules.iter_mut().for_each(|x| x.radius_mm += m);
            c.spheres.iter_mut().for_each(|x| x.radius_mm += m);
        }
        validate_collision(origin, &c)?;
        let mut out = self.clone();
        out.collision = c;
        Ok(out)
    }
}

fn validate_collision(path: &str, c: &CollisionSpec) -> Result<(), ModelError> {
    if c.capsules.len() > MAX_CAPSULES {
        return Err(invalid(path, "collision.capsules", format!("at most {MAX_CAPSULES}")));
    }
    if c.spheres.len() > MAX_SPHERES {
        return Err(invalid(path, "collision.spheres", format!("at most {MAX_SPHERES}")));
    }
    for (i, x) in c.capsules.iter().enumerate() {
        let ok = x.a_mm.iter().chain(x.b_mm.iter()).all(|v| v.is_finite());
        if !(ok && x.radius_mm.is_finite() && x.radius_mm >= 0.0) {
            return Err(invalid(path, format!("collision.capsules[{i}]"), "non-finite point or negative radius"));
        }
    }
    for (i, x) in c.spheres.iter().enumerate() {
        if !(x.center_mm.iter().all(|v| v.is_finite()) && x.radius_mm.is_finite() && x.radius_mm >= 0.0) {
            return Err(invalid(path, format!("collision.spheres[{i}]"), "non-finite centre or negative radius"));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINI: &str = r#"
name = "mini"
convention = "modified_dh"
[[joints]]
name = "y"
role = "outer_yaw"
type = "revolute"
alpha_rad = 0.0
min = -1.0
max = 1.0
[[joints]]
name = "p"
role = "outer_pitch"
type = "revolute"
alpha_rad = -1.5707963267948966
offset = 1.5707963267948966
min = -1.0
max = 1.0
[[joints]]
name = "i"
role = "insertion"
type = "prismatic"
alpha_rad = 1.5707963267948966
min = 0.0
max = 200.0
"#;

    #[test]
    fn minimal_rcm_arm_loads() {
        let m = RobotModel::from_toml_str(MINI, "mini.toml").unwrap();
        assert_eq!(m.dof(), 3);
        assert!(m.rcm_in_active_base_mm.norm() < 1e-12);
        assert!((m.home.shaft.dot(&m.home.yaw_axis)).abs() < 1e-12);
    }

    #[test]
    fn bad_field_names_file_and_field() {
        let bad = MINI.replacen("alpha_rad = 0.0", "alpha = 0.0", 1);
        let e = RobotModel::from_toml_str(&bad, "mini.toml").unwrap_err().to_string();
        assert!(e.contains("mini.toml") && e.contains("alpha"), "{e}");
        let bad = MINI.replacen("max = 200.0", "max = -5.0", 1);
        let e = RobotModel::from_toml_str(&bad, "mini.toml").unwrap_err().to_string();
        assert!(e.contains("joints[2].min"), "{e}");
    }

    #[test]
    fn non_intersecting_axes_rejected() {
        let bad = MINI.replacen("offset = 1.5707963267948966\n", "offset = 1.5707963267948966\na = 5.0\n", 1);
        let e = RobotModel::from_toml_str(&bad, "x.toml").unwrap_err().to_string();
        assert!(e.contains("RCM"), "{e}");
    }

    #[test]
    fn collision_override_patches_and_inflates() {
        let text = format!(
            "{MINI}\n[[collision.capsules]]\nname = \"c\"\nframe = \"shaft\"\na_mm = [0.0, 0.0, -10.0]\nb_mm = [0.0, 0.0, -300.0]\nradius_mm = 50.0\n"
        );
        let m = RobotModel::from_toml_str(&text, "m.toml").unwrap();
        let o: CollisionOverride =
            toml::from_str("radius_margin_mm = 5.0\n[[patch]]\nname = \"c\"\nradius_mm = 40.0\n").unwrap();
        let m2 = m.with_collision_override(&o).unwrap();
        assert_eq!(m2.collision.capsules[0].radius_mm, 45.0);
        let o: CollisionOverride = toml::from_str("[[patch]]\nname = \"nope\"\n").unwrap();
        assert!(m.with_collision_override(&o).unwrap_err().to_string().contains("nope"));
    }
}
