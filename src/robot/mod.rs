//! robot: kinematic models of remote-centre-of-motion (RCM) surgical arms, dexterity indices, collision clearance
//! and surgical angles, for the plan stage.
//!
//! Robots are data (`pipelines/robots/*.toml`, see [`model`]): modified-DH tables of the active section with joint
//! limits, a tool frame and the collision geometry outside the body, loaded with [`RobotModel::from_toml_file`] and
//! overridable from a procedure file ([`model::CollisionOverride`], [`model::RobotRef`]). On top of a model:
//! forward kinematics and the geometric Jacobian ([`dh`]), closed-form inverse kinematics for a tip target and
//! approach direction with limits reported, never clamped ([`ik`]), Azimian's fixed-position/fixed-orientation
//! condition numbers and CGCI, Song's tcv/GDI and coordination index, manipulation/elevation/instrument-plane angles
//! ([`indices`]), capsule/sphere distances and the clearance ([`collision`]), and the allocation-free pair evaluation
//! the optimiser calls ([`eval::PairEvaluator`]).
//!
//! Deliberately **not** here: anything about images, segmentation or the body model (callers pass target points,
//! port positions, normals and body-surface points in LPS millimetres), the choice of ports or arm orientations (the
//! plan stage optimises them), the set-up (passive) joints' own reachability, dynamics, and the endoscope's view.
//!
//! Units: millimetres and radians inside; files in metres are converted at load (`length_unit = "m"`).
//! Coordinates: the port (RCM) frame of each arm, placed in DICOM LPS patient space by a [`eval::PortPose`].
//!
//! # Decisions on the papers
//! * **Azimian et al. 2010, Table I** is read in Craig's modified DH convention (their ref. [7]; with standard DH the
//!   first row's `alpha = 0` would make the yaw and pitch axes parallel). Its printed last row
//!   `6 | theta_6 | 0 | a_6 | -pi/2 -pi/2` merges two rows: joint 6 (`alpha_5 = -pi/2`, `a_5 = 0`, `theta_6`) and the
//!   tool frame (`alpha_6 = -pi/2`, `a_6`), which is where an `a_6` belongs in that convention. So wrist pitch and
//!   wrist yaw axes intersect and the tip lies `a_6` along `x_6`. With offsets added so that `q = 0` is the straight
//!   instrument with the shaft perpendicular to the yaw axis (pitch `+pi/2`, wrist pitch `-pi/2`, yaw `+pi/2`), this
//!   is exactly the dVRK PSM with its 9.1 mm wrist offset set to zero (checked in `tests/robot.rs`:
//!   `q_az = (-q1, q2, q3 - 15.6 mm, q4, q5, q6)` and a fixed base rotation `RotX(-pi/2)`). `a_6 = 19.3 mm`
//!   (= the dVRK's 9.1 + 10.2 mm pitch-to-tip length); the paper gives no value and no limits: the dVRK's are used.
//! * **Song et al. 2020**: Table 1 (`alpha_4 = -3 pi/4`) is kept; it agrees with eq. 7 (RCM offset `+L4` along
//!   `y_4`). Eq. 1 as printed is the active Jacobian for `alpha_4 = +3 pi/4`, i.e. the Table-1 Jacobian expressed in
//!   frame 4 turned by `+pi/2` about `x_4` (`J_table = diag(R, R) J_eq1`, `R = RotX(pi/2)`), and it has three
//!   misprints, corrected in [`song_eq1_jacobian`]: `J[0][2] = c5 s6` (not `c5 c6`; the column must be a unit
//!   vector), `J[1][0] = -sqrt2/2 d7 c5 s6` (sign; it must equal `z5 x p`), `J[5][2] = 0` (a prismatic joint has no
//!   angular column). The paper gives no link lengths: `a2`, `a3`, `d5` in the TOML are placeholders.
//! * Song's tcv normalisation length: an explicit per-model `characteristic_length` (default 100 mm, the order of the
//!   RCM-to-tip distance in the workspace); see [`indices`].

pub mod collision;
pub mod dh;
pub mod eval;
pub mod ik;
pub mod indices;
pub mod model;

pub use dh::{Chain, Jacobian, JointKind, JointVector, Pose, MAX_JOINTS};
pub use eval::{EvalSettings, PairEvaluation, PairEvaluator, PairSummary, PortPose, Target, TargetKind};
pub use ik::{IkError, IkSolution, IkTarget};
pub use model::{ModelError, RobotModel};

use nalgebra::SMatrix;

/// Song et al.'s eq. 1 with its misprints corrected (see the module docs): the 6x3 Jacobian of joints 5-7
/// (`theta5`, `theta6` in rad, `d7` in mm) in the frame in which the paper wrote it (frame 4 turned by `+pi/2` about
/// `x_4`, equivalently frame 4 of the table with `alpha_4 = +3 pi/4`).
pub fn song_eq1_jacobian(theta5: f64, theta6: f64, d7: f64) -> SMatrix<f64, 6, 3> {
    let (s5, c5) = theta5.sin_cos();
    let (s6, c6) = theta6.sin_cos();
    let h = std::f64::consts::FRAC_1_SQRT_2;
    #[rustfmt::skip]
    let j = SMatrix::<f64, 6, 3>::new(
        -d7 * s5 * s6,        d7 * c5 * c6,              c5 * s6,
        -h * d7 * c5 * s6,    h * d7 * (s6 - s5 * c6),   -h * (s5 * s6 + c6),
        h * d7 * c5 * s6,     h * d7 * (s6 + s5 * c6),   h * (s5 * s6 - c6),
        0.0,                  -s5,                       0.0,
        -h,                   -h * c5,                   0.0,
        -h,                   h * c5,                    0.0,
    );
    j
}
