//! Serial chains in Craig's *modified* Denavit-Hartenberg convention: forward kinematics and the geometric Jacobian.
//!
//! Row `i` of a table holds `(alpha_{i-1}, a_{i-1}, theta_i, d_i)` and the link transform is
//! `T_{i-1,i} = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i)`, so joint `i` turns about / slides along
//! the `z` axis of frame `i`, whose origin lies on that axis. Joint values enter as `theta_i = theta + offset + q`
//! (revolute) or `d_i = d + offset + q` (prismatic). Lengths are millimetres, angles radians.
//!
//! Everything here is fixed-size (at most [`MAX_JOINTS`] joints; unused Jacobian columns are zero) and allocation free,
//! because the plan optimiser calls it in its inner loop.

use nalgebra::{IsometryMatrix3, Matrix3, Point3, Rotation3, SMatrix, SVector, Translation3, Vector3};
use serde::{Deserialize, Serialize};

/// Largest number of joints in one chain (Song et al.'s arm has 7).
pub const MAX_JOINTS: usize = 7;

/// Geometric Jacobian `[Jv; Jw]` (rows 0-2: tip linear velocity in mm per joint unit; rows 3-5: angular velocity).
/// Columns beyond the chain's joint count are zero.
pub type Jacobian = SMatrix<f64, 6, MAX_JOINTS>;
/// Joint vector (rad for revolute joints, mm for prismatic ones); entries beyond the joint count are zero.
pub type JointVector = SVector<f64, MAX_JOINTS>;
/// A rigid transform stored as a rotation matrix plus translation (cheaper to compose than quaternions).
pub type Pose = IsometryMatrix3<f64>;

/// Revolute or prismatic.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointKind {
    Revolute,
    Prismatic,
}

/// One modified-DH row. Lengths in mm, angles in rad.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DhRow {
    /// `alpha_{i-1}`: twist about `x_{i-1}`.
    pub alpha: f64,
    /// `a_{i-1}`: length along `x_{i-1}`.
    pub a: f64,
    /// Constant part of `theta_i`.
    pub theta: f64,
    /// Constant part of `d_i`.
    pub d: f64,
    /// Joint offset added to the joint value (rad or mm).
    pub offset: f64,
    pub kind: JointKind,
}

impl DhRow {
    /// A fixed (joint-less) row, e.g. a tool frame; `kind` is irrelevant and `q` must be 0.
    pub const fn fixed(alpha: f64, a: f64, theta: f64, d: f64) -> Self {
        DhRow { alpha, a, theta, d, offset: 0.0, kind: JointKind::Revolute }
    }

    /// The link transform `T_{i-1,i}(q)`.
    #[inline]
    pub fn transform(&self, q: f64) -> Pose {
        let (theta, d) = match self.kind {
            JointKind::Revolute => (self.theta + self.offset + q, self.d),
            JointKind::Prismatic => (self.theta, self.d + self.offset + q),
        };
        let (sa, ca) = self.alpha.sin_cos();
        let (st, ct) = theta.sin_cos();
        #[rustfmt::skip]
        let r = Matrix3::new(
            ct,      -st,      0.0,
            st * ca, ct * ca,  -sa,
            st * sa, ct * sa,  ca,
        );
        Pose::from_parts(Translation3::new(self.a, -sa * d, ca * d), Rotation3::from_matrix_unchecked(r))
    }
}

/// A serial chain: `base * T_1(q_1) * ... * T_n(q_n) * tool`.
#[derive(Clone, Copy, Debug)]
pub struct Chain {
    rows: [DhRow; MAX_JOINTS],
    n: usize,
    /// Transform applied before the first row (e.g. re-basing onto the RCM).
    pub base: Pose,
    /// Fixed transform from the last joint frame to the tool tip.
    pub tool: Pose,
}

/// Joint frames and tip of one configuration. `frames[i]` is the frame of joint `i` (0-based), whose `z` axis is
/// that joint's axis.
#[derive(Clone, Copy, Debug)]
pub struct ChainState {
    pub frames: [Pose; MAX_JOINTS],
    pub tip: Pose,
}

impl Chain {
    /// Builds a chain; `rows.len()` must be at most [`MAX_JOINTS`] (checked by the model loader; extra rows are
    /// ignored here).
    pub fn new(rows: &[DhRow], base: Pose, tool: Pose) -> Self {
        let n = rows.len().min(MAX_JOINTS);
        let mut arr = [DhRow::fixed(0.0, 0.0, 0.0, 0.0); MAX_JOINTS];
        arr[..n].copy_from_slice(&rows[..n]);
        Chain { rows: arr, n, base, tool }
    }

    /// Number of joints.
    #[inline]
    pub fn len(&self) -> usize {
        self.n
    }

    /// True when the chain has no joints.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The DH rows.
    pub fn rows(&self) -> &[DhRow] {
        &self.rows[..self.n]
    }

    /// Forward kinematics: all joint frames and the tip.
    #[inline]
    pub fn state(&self, q: &JointVector) -> ChainState {
        let mut frames = [Pose::identity(); MAX_JOINTS];
        let mut t = self.base;
        for i in 0..self.n {
            t *= self.rows[i].transform(q[i]);
            frames[i] = t;
        }
        ChainState { frames, tip: t * self.tool }
    }

    /// Tip pose only.
    #[inline]
    pub fn tip(&self, q: &JointVector) -> Pose {
        self.state(q).tip
    }

    /// Geometric Jacobian at the tip point, expressed in the chain's base frame, from a computed state.
    #[inline]
    pub fn jacobian_from_state(&self, s: &ChainState) -> Jacobian {
        let mut j = Jacobian::zeros();
        let p = s.tip.translation.vector;
        for i in 0..self.n {
            let z: Vector3<f64> = s.frames[i].rotation.matrix().column(2).into_owned();
            match self.rows[i].kind {
                JointKind::Revolute => {
                    let o = s.frames[i].translation.vector;
                    let v = z.cross(&(p - o));
                    j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
                    j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
                }
                JointKind::Prismatic => {
                    j.fixed_view_mut::<3, 1>(0, i).copy_from(&z);
                }
            }
        }
        j
    }

    /// Tip pose and geometric Jacobian.
    #[inline]
    pub fn jacobian(&self, q: &JointVector) -> (Pose, Jacobian) {
        let s = self.state(q);
        (s.tip, self.jacobian_from_state(&s))
    }

    /// Axis of joint `i` at configuration `q`: a point on it and its unit direction (base frame).
    pub fn axis(&self, q: &JointVector, i: usize) -> (Point3<f64>, Vector3<f64>) {
        let s = self.state(q);
        let f = &s.frames[i];
        (Point3::from(f.translation.vector), f.rotation.matrix().column(2).into_owned())
    }
}

/// Rotation by `angle` about the unit axis `w` (Rodrigues), as a matrix.
#[inline]
pub fn rot_axis(w: &Vector3<f64>, angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    let k = w.cross_matrix();
    Matrix3::identity() + k * s + k * k * (1.0 - c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn row_transform_matches_elementary_product() {
        let row = DhRow { alpha: 0.7, a: 12.0, theta: 0.1, d: 5.0, offset: -0.3, kind: JointKind::Revolute };
        let q = 0.45;
        let expect = Pose::from_parts(Translation3::identity(), Rotation3::from_axis_angle(&Vector3::x_axis(), 0.7))
            * Pose::from_parts(Translation3::new(12.0, 0.0, 0.0), Rotation3::identity())
            * Pose::from_parts(
                Translation3::identity(),
                Rotation3::from_axis_angle(&Vector3::z_axis(), 0.1 - 0.3 + 0.45),
            )
            * Pose::from_parts(Translation3::new(0.0, 0.0, 5.0), Rotation3::identity());
        let got = row.transform(q);
        assert!((got.to_homogeneous() - expect.to_homogeneous()).abs().max() < 1e-12);
    }

    #[test]
    fn prismatic_row_moves_along_its_axis() {
        let row = DhRow { alpha: FRAC_PI_2, a: 0.0, theta: 0.0, d: 0.0, offset: -10.0, kind: JointKind::Prismatic };
        let t0 = row.transform(0.0);
        let t1 = row.transform(25.0);
        let dz = t1.translation.vector - t0.translation.vector;
        let z = t0.rotation.matrix().column(2).into_owned();
        assert!((dz - z * 25.0).norm() < 1e-12);
    }

    #[test]
    fn rodrigues_matches_nalgebra() {
        let w = Vector3::new(0.3, -0.5, 0.8).normalize();
        let r = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(w), 1.234);
        assert!((rot_axis(&w, 1.234) - r.matrix()).abs().max() < 1e-12);
    }
}
