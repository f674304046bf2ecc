//! Closed-form inverse kinematics of an RCM arm for a tool-tip target in the port (RCM) frame.
//!
//! The joint values come from the product-of-exponentials form at `q = 0` (whose geometry [`RobotModel`] checks at
//! load) and the Paden-Kahan sub-problems:
//!
//! 1. **Wrist** (6-joint arms). A requested approach direction `a` fixes 2 of the wrist's 3 degrees of freedom; the
//!    third is chosen as the *planar bend*: the wrist-pitch joint stays straight (`q5 = 0`), the instrument roll turns
//!    the wrist-yaw axis normal to the plane of shaft and approach, and the wrist yaw bends the jaw by the angle
//!    between them. Then the wrist-yaw axis sits at `o6 = p - jaw * a`, the shaft runs from the RCM through `o6`, and
//!    the wrist-pitch axis lies `wrist_link` before `o6`. Of the two roll solutions (yaw axis `+n` or `-n`, 180
//!    degrees apart) the one with the larger joint-limit margin is returned. A straight request (`a` along the shaft)
//!    gives roll 0.
//! 2. **Yaw and pitch**: Paden-Kahan sub-problem 2 turns the home shaft direction onto the required one (up to two
//!    solutions; both tried).
//! 3. **Insertion**: the depth of the wrist-pitch axis (or the tip, without a wrist) along the shaft.
//!
//! Arms without a wrist (Song et al.'s 3 active joints) ignore the approach request; the solution reports the angle
//! between the requested and achieved approach. Revolute values are tried modulo `2 pi` to fit their limits.
//!
//! Joint limits are **never clamped**: [`solve_unchecked`] returns the joint values with signed margins (negative =
//! violated) for optimisers that want a smooth penalty; [`solve`] turns a violation into an [`IkError`] carrying the
//! numbers.

use nalgebra::{Matrix3, Point3, Vector3};

use super::dh::{JointKind, JointVector};
use super::model::{JointRole, RobotModel};

/// A tool-tip target in the port (RCM) frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IkTarget {
    /// Tip position, mm.
    pub position: Point3<f64>,
    /// Requested approach direction of the jaw (unit or not; normalised here). `None` = straight along the shaft.
    pub approach: Option<Vector3<f64>>,
}

/// Signed joint-limit margins of a solution.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LimitReport {
    /// Index of the joint with the smallest margin relative to its range.
    pub worst_joint: usize,
    pub worst_role: JointRole,
    /// That joint's margin in its own unit (rad or mm); negative when outside its limits.
    pub worst_margin: f64,
    /// Smallest margin divided by the joint's range (0.5 = mid-range, < 0 = violated).
    pub worst_margin_normalised: f64,
    /// Smallest margin over the revolute joints, rad.
    pub min_revolute_margin_rad: f64,
    /// Insertion margin, mm.
    pub insertion_margin_mm: f64,
}

impl LimitReport {
    /// True when every joint is within its limits.
    pub fn within_limits(&self) -> bool {
        self.worst_margin >= 0.0
    }
}

/// An IK result.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IkSolution {
    pub q: JointVector,
    pub limits: LimitReport,
    /// Angle between the requested and the achieved approach direction (0 for arms with a wrist).
    pub approach_error_rad: f64,
    /// Unit shaft direction (RCM towards the tip), port frame.
    pub shaft: Vector3<f64>,
}

/// Why a target cannot be reached. Angles in degrees, lengths in mm.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum IkError {
    #[error("{joint} would be {value_deg:.2} deg, outside its limits [{min_deg:.2}, {max_deg:.2}] deg")]
    JointLimit { joint: &'static str, value_deg: f64, min_deg: f64, max_deg: f64 },
    #[error("insertion would be {value_mm:.2} mm, outside its limits [{min_mm:.2}, {max_mm:.2}] mm")]
    InsertionLimit { value_mm: f64, min_mm: f64, max_mm: f64 },
    #[error("target is {distance_mm:.1} mm from the RCM; the instrument reaches at most {max_mm:.1} mm")]
    Unreachable { distance_mm: f64, max_mm: f64 },
    #[error("target is {distance_mm:.2} mm from the RCM, closer than the wrist needs ({min_mm:.2} mm)")]
    TooClose { distance_mm: f64, min_mm: f64 },
    #[error("target or approach direction is not finite or the approach is zero")]
    BadTarget,
}

/// Paden-Kahan sub-problem 1: the angle turning `u` onto `v` about unit axis `w` (components along `w` ignored).
#[inline]
pub fn pk1(w: &Vector3<f64>, u: &Vector3<f64>, v: &Vector3<f64>) -> f64 {
    let up = u - w * w.dot(u);
    let vp = v - w * w.dot(v);
    w.dot(&up.cross(&vp)).atan2(up.dot(&vp))
}

/// [`pk1`] also returning the sine and cosine of the angle (without trigonometric calls).
#[inline]
pub fn pk1_sc(w: &Vector3<f64>, u: &Vector3<f64>, v: &Vector3<f64>) -> (f64, f64, f64) {
    let up = u - w * w.dot(u);
    let vp = v - w * w.dot(v);
    let y = w.dot(&up.cross(&vp));
    let x = up.dot(&vp);
    let r = (x * x + y * y).sqrt();
    if r > 0.0 {
        (y.atan2(x), y / r, x / r)
    } else {
        (0.0, 0.0, 1.0)
    }
}

/// Rotation about unit `w` by the angle with sine `s` and cosine `c`.
#[inline]
fn rot_axis_sc(w: &Vector3<f64>, s: f64, c: f64) -> Matrix3<f64> {
    let k = w.cross_matrix();
    Matrix3::identity() + k * s + k * k * (1.0 - c)
}

/// Paden-Kahan sub-problem 2 for axes through the origin: `(t1, t2)` with `R(w1, t1) R(w2, t2) u = v`.
/// Returns the number of solutions (0, 1 or 2) written into `out`. `u`, `v` unit, `w1`, `w2` unit, not parallel.
#[inline]
pub fn pk2(
    w1: &Vector3<f64>,
    w2: &Vector3<f64>,
    u: &Vector3<f64>,
    v: &Vector3<f64>,
    out: &mut [(f64, f64); 2],
) -> usize {
    let mut full = [(0.0, 0.0, 0.0, 1.0, 0.0, 1.0); 2];
    let n = pk2_sc(w1, w2, u, v, &mut full);
    for i in 0..n {
        out[i] = (full[i].0, full[i].1);
    }
    n
}

/// [`pk2`] also returning `(t1, t2, sin t1, cos t1, sin t2, cos t2)`.
#[inline]
fn pk2_sc(
    w1: &Vector3<f64>,
    w2: &Vector3<f64>,
    u: &Vector3<f64>,
    v: &Vector3<f64>,
    out: &mut [(f64, f64, f64, f64, f64, f64); 2],
) -> usize {
    let c = w1.dot(w2);
    let den = c * c - 1.0;
    let alpha = (c * w2.dot(u) - w1.dot(v)) / den;
    let beta = (c * w1.dot(v) - w2.dot(u)) / den;
    let x = w1.cross(w2);
    let g2 = (u.norm_squared() - alpha * alpha - beta * beta - 2.0 * alpha * beta * c) / x.norm_squared();
    if g2 < -1e-12 {
        return 0;
    }
    let g = g2.max(0.0).sqrt();
    let mut k = 0;
    for sign in [1.0, -1.0] {
        let z = w1 * alpha + w2 * beta + x * (sign * g);
        let (t2, s2, c2) = pk1_sc(w2, u, &z);
        let (t1, s1, c1) = pk1_sc(w1, &z, v);
        out[k] = (t1, t2, s1, c1, s2, c2);
        k += 1;
        if g == 0.0 {
            break;
        }
    }
    k
}

#[inline]
fn margin(q: f64, lo: f64, hi: f64) -> f64 {
    (q - lo).min(hi - q)
}

/// Picks `v + 2 pi k` (k in -1..=1) with the best margin.
#[inline]
fn wrap_into(v: f64, lo: f64, hi: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let mut best = v;
    let mut bm = margin(v, lo, hi);
    for c in [v - tau, v + tau] {
        let m = margin(c, lo, hi);
        if m > bm {
            bm = m;
            best = c;
        }
    }
    best
}

/// Joint-limit margins of `q` for `model`.
pub fn limit_report(model: &RobotModel, q: &JointVector) -> LimitReport {
    let mut rep = LimitReport {
        worst_joint: 0,
        worst_role: JointRole::OuterYaw,
        worst_margin: f64::INFINITY,
        worst_margin_normalised: f64::INFINITY,
        min_revolute_margin_rad: f64::INFINITY,
        insertion_margin_mm: f64::INFINITY,
    };
    for (i, j) in model.joints.iter().enumerate() {
        let m = j.margin(q[i]);
        let mn = j.margin_normalised(q[i]);
        if mn < rep.worst_margin_normalised {
            rep.worst_margin_normalised = mn;
            rep.worst_margin = m;
            rep.worst_joint = i;
            rep.worst_role = j.role;
        }
        match j.kind {
            JointKind::Revolute => rep.min_revolute_margin_rad = rep.min_revolute_margin_rad.min(m),
            JointKind::Prismatic => rep.insertion_margin_mm = m,
        }
    }
    rep
}

/// Solves without enforcing limits (see the module docs); errors only when no joint values exist at all.
pub fn solve_unchecked(model: &RobotModel, target: &IkTarget) -> Result<IkSolution, IkError> {
    let h = &model.home;
    let p = target.position.coords;
    if !p.iter().all(|v| v.is_finite()) {
        return Err(IkError::BadTarget);
    }
    let a = match target.approach {
        Some(a) => {
            let n = a.norm();
            if !(n.is_finite() && n > 1e-12) {
                return Err(IkError::BadTarget);
            }
            Some(a / n)
        }
        None => None,
    };
    let (lo, hi) = model.limits();
    let has_wrist = h.n_active == 6;
    // Shaft direction and insertion.
    let (s, q3, a_eff) = if has_wrist {
        let a = a.unwrap_or_else(|| {
            let n = p.norm();
            if n > 0.0 {
                p / n
            } else {
                h.shaft
            }
        });
        let o6 = p - a * h.jaw_mm;
        let r = o6.norm();
        if r <= h.wrist_link_mm + 1e-6 || !r.is_finite() {
            return Err(IkError::TooClose { distance_mm: p.norm(), min_mm: h.wrist_link_mm + h.jaw_mm });
        }
        (o6 / r, r - h.wrist_link_mm - h.depth0_mm, a)
    } else {
        let r = p.norm();
        if r <= 1e-6 {
            return Err(IkError::TooClose { distance_mm: r, min_mm: 1e-6 });
        }
        let s = p / r;
        (s, r - h.depth0_mm, s)
    };
    let mut yp = [(0.0, 0.0, 0.0, 1.0, 0.0, 1.0); 2];
    let n_yp = pk2_sc(&h.yaw_axis, &h.pitch_axis, &h.shaft, &s, &mut yp);
    if n_yp == 0 {
        return Err(IkError::Unreachable { distance_mm: p.norm(), max_mm: max_reach(model) });
    }
    let mut best: Option<(JointVector, LimitReport)> = None;
    for &(t1, t2, s1, c1, s2, c2) in &yp[..n_yp] {
        let r12: Matrix3<f64> = rot_axis_sc(&h.yaw_axis, s1, c1) * rot_axis_sc(&h.pitch_axis, s2, c2);
        let mut cands = [JointVector::zeros(); 2];
        let mut nc = 0;
        let mut base = JointVector::zeros();
        base[0] = wrap_into(t1, lo[0], hi[0]);
        base[1] = wrap_into(t2, lo[1], hi[1]);
        base[2] = q3;
        if has_wrist {
            let nvec = s.cross(&a_eff);
            let nn = nvec.norm();
            if nn < 1e-12 {
                let mut q = base;
                q[3] = wrap_into(0.0, lo[3], hi[3]);
                cands[0] = q;
                nc = 1;
            } else {
                let n_hat = nvec / nn;
                // Yaw axis along +n; the other solution (yaw axis along -n) is roll + pi with the yaw negated,
                // since a turn by -b about -n equals a turn by b about n (checked in the tests).
                let w6_home = r12.transpose() * n_hat;
                let (q4, s4, c4) = pk1_sc(&h.shaft, &h.wrist_yaw_axis, &w6_home);
                let r124 = r12 * rot_axis_sc(&h.shaft, s4, c4);
                let a_home = r124.transpose() * a_eff;
                let q6 = pk1(&h.wrist_yaw_axis, &h.shaft, &a_home);
                let other = if q4 > 0.0 { q4 - std::f64::consts::PI } else { q4 + std::f64::consts::PI };
                for (r, y) in [(q4, q6), (other, -q6)] {
                    let mut q = base;
                    q[3] = wrap_into(r, lo[3], hi[3]);
                    q[4] = 0.0;
                    q[5] = wrap_into(y, lo[5], hi[5]);
                    cands[nc] = q;
                    nc += 1;
                }
            }
        } else {
            let mut q = base;
            if h.n_active == 4 {
                q[3] = wrap_into(0.0, lo[3], hi[3]);
            }
            cands[0] = q;
            nc = 1;
        }
        for q in &cands[..nc] {
            let rep = limit_report(model, q);
            let better = match &best {
                None => true,
                Some((_, b)) => rep.worst_margin_normalised > b.worst_margin_normalised,
            };
            if better {
                best = Some((*q, rep));
            }
        }
    }
    let (q, limits) = best.ok_or(IkError::Unreachable { distance_mm: p.norm(), max_mm: max_reach(model) })?;
    let approach_error_rad = match (has_wrist, a) {
        (false, Some(a)) => s.cross(&a).norm().atan2(s.dot(&a)),
        _ => 0.0,
    };
    Ok(IkSolution { q, limits, approach_error_rad, shaft: s })
}

/// Largest tip distance from the RCM with a straight instrument, mm.
pub fn max_reach(model: &RobotModel) -> f64 {
    let h = &model.home;
    h.depth0_mm + model.joints[2].max + h.wrist_link_mm + h.jaw_mm
}

/// Solves and enforces the joint limits, reporting the worst violation.
pub fn solve(model: &RobotModel, target: &IkTarget) -> Result<IkSolution, IkError> {
    let sol = solve_unchecked(model, target)?;
    check_limits(model, &sol, target.position.coords.norm())?;
    Ok(sol)
}

/// The error [`solve`] would report for a solution of [`solve_unchecked`] (`Ok` when within limits).
/// `distance_mm` is the target's distance from the RCM (for [`IkError::Unreachable`]).
pub fn check_limits(model: &RobotModel, sol: &IkSolution, distance_mm: f64) -> Result<(), IkError> {
    if sol.limits.within_limits() {
        return Ok(());
    }
    let i = sol.limits.worst_joint;
    let j = &model.joints[i];
    let v = sol.q[i];
    Err(match j.kind {
        JointKind::Prismatic if v > j.max => IkError::Unreachable { distance_mm, max_mm: max_reach(model) },
        JointKind::Prismatic => IkError::InsertionLimit { value_mm: v, min_mm: j.min, max_mm: j.max },
        JointKind::Revolute => IkError::JointLimit {
            joint: j.role.name(),
            value_deg: v.to_degrees(),
            min_deg: j.min.to_degrees(),
            max_deg: j.max.to_degrees(),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::super::dh::rot_axis;
    use super::*;

    #[test]
    fn pk1_recovers_angle() {
        let w = Vector3::new(0.2, 0.3, -0.9).normalize();
        let u = Vector3::new(1.0, 0.5, 0.1);
        for t in [-3.0, -1.0, 0.0, 0.4, 2.9] {
            let v = rot_axis(&w, t) * u;
            assert!((pk1(&w, &u, &v) - t).abs() < 1e-12);
        }
    }

    #[test]
    fn pk2_solutions_satisfy_equation() {
        let w1 = Vector3::z();
        let w2 = Vector3::new(0.3, 1.0, 0.0).normalize();
        let u = Vector3::new(0.0, 0.2, 1.0).normalize();
        let v = rot_axis(&w1, 0.7) * rot_axis(&w2, -0.4) * u;
        let mut out = [(0.0, 0.0); 2];
        let n = pk2(&w1, &w2, &u, &v, &mut out);
        assert_eq!(n, 2);
        for (t1, t2) in &out[..n] {
            assert!((rot_axis(&w1, *t1) * rot_axis(&w2, *t2) * u - v).norm() < 1e-12);
        }
        assert!(out.iter().any(|(a, b)| (a - 0.7).abs() < 1e-9 && (b + 0.4).abs() < 1e-9));
    }
}
