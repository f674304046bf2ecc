//! Dexterity and coordination indices and surgical angles.
//!
//! # Azimian et al. 2010 (eqs. 1-7)
//! With `J = [Jv; Jw]` the geometric Jacobian at the tool tip, the fixed-position and fixed-orientation Jacobians are
//! `Jfp = Jw (I - Jv+ Jv)` and `Jfo = Jv (I - Jw+ Jw)` (eqs. 3-4), and their Frobenius condition numbers
//! `k = sqrt(tr(M M^T) tr((M M^T)^-1))` (eqs. 1-2). For a 3-row `M` this is `sqrt(sum s_i^2 * sum 1/s_i^2) >= 3`,
//! with equality exactly when the three singular values are equal (isotropy); lower is better, a singular `M` gives
//! `+inf`. The fast path ([`kappa_fp_fo`]) never forms the projectors: with `A = J J^T` split into 3x3 blocks,
//! `Jfp Jfp^T = Aww - Awv Avv+ Avw` and `Jfo Jfo^T = Avv - Avw Aww+ Awv` (Schur complements), all fixed-size 3x3
//! work. Both indices are invariant under a rotation of the base frame. They do depend on the joint-space metric:
//! joint rates are taken in rad/s and mm/s (the crate's units), as the paper's formulas leave it; scale the insertion
//! column first for another unit (see `eval::EvalSettings::insertion_unit_mm`). With fewer than 6 joints neither
//! restricted Jacobian can have rank 3 and both indices are `+inf` (Song's 3-joint arm: use tcv/GDI instead).
//!
//! The global indices (eqs. 5-6) are the **mean of k over the target points** (the volume form `dPi` becomes
//! uniform weights on the sampled LIMA/LAD points), and `CGCI = g1 FPGCI + g2 FOGCI` (eq. 7). Note that unlike
//! Gosselin's GCI (mean of `1/k`), these are minimised.
//!
//! # Song et al. 2020 (eqs. 8-9)
//! `tcv = (mu + s_min) / sigma` over the singular values of the *normalised* Jacobian (`mu` their mean, `sigma` their
//! population standard deviation, `s_min` the smallest); `tcv = 0` when `s_min = 0`, `+inf` when all are equal.
//! Normalisation (made explicit, eq. 8 only cites it): with a characteristic length `L` (mm), linear rows are divided by
//! `L` and prismatic columns multiplied by `L`, i.e. `Jn = diag(I/L, I) J diag(L for prismatic, 1 for revolute)`,
//! which makes every entry dimensionless. `GDI = -mean(tcv)` over the targets (lower is better).
//! The coordination index is `CI = l1 * h-e + l2 * ic` with `h-e = mean |phi_r - phi_l|`, `ic = mean |phi_m - psi_m|`
//! over the target centres (eq. 9 with its `1/2 sum` over two centres generalised to a mean), `psi_m = 60 deg`,
//! `l1 = l2 = 0.5`.

use nalgebra::{DMatrix, Matrix3, SMatrix, Vector3};

use super::dh::{Jacobian, JointKind};

/// Frobenius condition number `sqrt(tr(S) tr(S^-1))` of a symmetric positive semi-definite `S = M M^T`;
/// `+inf` when `S` is not (numerically) positive definite.
#[inline]
pub fn frobenius_kappa_from_gram(s: &Matrix3<f64>) -> f64 {
    frobenius_kappa_scaled(s, 0.0)
}

/// As [`frobenius_kappa_from_gram`], also `+inf` when `tr(S) <= 1e-12 * scale` (S is round-off of a zero matrix).
/// Positive definiteness by Sylvester's criterion (the leading principal minors, the test a Cholesky factorisation
/// makes); `tr(S^-1) = tr(adj S) / det S`, the sum of the three principal 2x2 minors over the determinant.
#[inline]
fn frobenius_kappa_scaled(s: &Matrix3<f64>, scale: f64) -> f64 {
    let tr = s.trace();
    if tr.is_nan() || tr <= 1e-12 * scale || !tr.is_finite() {
        return f64::INFINITY;
    }
    // Relative singularity test on the determinant (scale-free: det/tr^3).
    let det = s.determinant();
    if det.is_nan() || det <= 1e-14 * tr * tr * tr {
        return f64::INFINITY;
    }
    let m01 = s[(0, 0)] * s[(1, 1)] - s[(0, 1)] * s[(1, 0)];
    let m02 = s[(0, 0)] * s[(2, 2)] - s[(0, 2)] * s[(2, 0)];
    let m12 = s[(1, 1)] * s[(2, 2)] - s[(1, 2)] * s[(2, 1)];
    // (NaN entries make the determinant NaN, refused above.)
    if s[(0, 0)] <= 0.0 || m01 <= 0.0 {
        return f64::INFINITY;
    }
    (tr * (m01 + m02 + m12) / det).sqrt()
}

/// Moore-Penrose pseudo-inverse of a symmetric PSD 3x3 matrix (inverse when well conditioned).
#[inline]
fn pinv_sym3(a: &Matrix3<f64>) -> Matrix3<f64> {
    let tr = a.trace().abs();
    if a.determinant() > 1e-12 * tr * tr * tr {
        if let Some(inv) = a.try_inverse() {
            return inv;
        }
    }
    let e = a.symmetric_eigen();
    let tol = 1e-12 * e.eigenvalues.amax().max(f64::MIN_POSITIVE);
    let mut d = Matrix3::zeros();
    for i in 0..3 {
        let l = e.eigenvalues[i];
        if l > tol {
            d[(i, i)] = 1.0 / l;
        }
    }
    e.eigenvectors * d * e.eigenvectors.transpose()
}

/// `(kfp, kfo)` of a 6xC Jacobian `[Jv; Jw]` whose first `n_joints` columns are joints (the rest zero padding).
/// Allocation free. With fewer than 6 joints `Jfp` (rank <= n - rank Jv) and `Jfo` (rank <= n - rank Jw) cannot have
/// rank 3, so both are `+inf` by construction rather than by a round-off test.
#[inline]
pub fn kappa_fp_fo<const C: usize>(j: &SMatrix<f64, 6, C>, n_joints: usize) -> (f64, f64) {
    if n_joints.min(C) < 6 {
        return (f64::INFINITY, f64::INFINITY);
    }
    let a = j * j.transpose();
    let avv: Matrix3<f64> = a.fixed_view::<3, 3>(0, 0).into_owned();
    let avw: Matrix3<f64> = a.fixed_view::<3, 3>(0, 3).into_owned();
    let aww: Matrix3<f64> = a.fixed_view::<3, 3>(3, 3).into_owned();
    let awv = avw.transpose();
    let s_fp = aww - awv * pinv_sym3(&avv) * avw;
    let s_fo = avv - avw * pinv_sym3(&aww) * awv;
    (frobenius_kappa_scaled(&sym(&s_fp), aww.trace()), frobenius_kappa_scaled(&sym(&s_fo), avv.trace()))
}

#[inline]
fn sym(m: &Matrix3<f64>) -> Matrix3<f64> {
    (m + m.transpose()) * 0.5
}

/// Reference (slow, allocating) computation straight from eqs. 1-4: SVD pseudo-inverses, explicit projectors, and the
/// condition number from the singular values of `Jfp`/`Jfo`. For tests and checks.
pub fn kappa_fp_fo_reference(j: &DMatrix<f64>) -> (f64, f64) {
    let n = j.ncols();
    let jv = j.rows(0, 3).into_owned();
    let jw = j.rows(3, 3).into_owned();
    let eye = DMatrix::<f64>::identity(n, n);
    let pinv = |m: &DMatrix<f64>| m.clone().pseudo_inverse(1e-10).expect("svd");
    let jfp = &jw * (&eye - pinv(&jv) * &jv);
    let jfo = &jv * (&eye - pinv(&jw) * &jw);
    let kappa = |m: &DMatrix<f64>| {
        let sv = m.clone().svd(false, false).singular_values;
        let mut sv: Vec<f64> = sv.iter().copied().collect();
        sv.sort_by(|a, b| b.partial_cmp(a).unwrap());
        let top = &sv[..3.min(sv.len())];
        if top.len() < 3 || top[2] <= 1e-9 * top[0] {
            return f64::INFINITY;
        }
        let s2: f64 = top.iter().map(|s| s * s).sum();
        let i2: f64 = top.iter().map(|s| 1.0 / (s * s)).sum();
        (s2 * i2).sqrt()
    };
    (kappa(&jfp), kappa(&jfo))
}

/// Mean of finite values (eqs. 5-6 with uniform weights); `+inf` if any value is infinite or the slice is empty.
pub fn global_index(values: &[f64]) -> f64 {
    if values.is_empty() {
        return f64::INFINITY;
    }
    values.iter().sum::<f64>() / values.len() as f64
}

/// Azimian's collective index, eq. 7: `g1 * FPGCI + g2 * FOGCI` (both weights must be positive).
pub fn cgci(fpgci: f64, fogci: f64, g1: f64, g2: f64) -> f64 {
    g1 * fpgci + g2 * fogci
}

/// Song's normalised Jacobian (see the module docs) of the first `n` columns.
pub fn normalised_jacobian(j: &Jacobian, kinds: &[JointKind], length_mm: f64) -> DMatrix<f64> {
    let n = kinds.len();
    let mut out = DMatrix::zeros(6, n);
    for c in 0..n {
        let col_scale = if kinds[c] == JointKind::Prismatic { length_mm } else { 1.0 };
        for r in 0..6 {
            let row_scale = if r < 3 { 1.0 / length_mm } else { 1.0 };
            out[(r, c)] = j[(r, c)] * row_scale * col_scale;
        }
    }
    out
}

/// Song's transition index `tcv = (mu + s_min) / sigma` of a (normalised) Jacobian; population standard deviation.
pub fn tcv(jn: &DMatrix<f64>) -> f64 {
    let sv = jn.clone().svd(false, false).singular_values;
    tcv_from_singular_values(sv.as_slice())
}

/// [`tcv`] from the singular values.
pub fn tcv_from_singular_values(sv: &[f64]) -> f64 {
    if sv.is_empty() {
        return 0.0;
    }
    let n = sv.len() as f64;
    let smax = sv.iter().copied().fold(0.0, f64::max);
    let smin = sv.iter().copied().fold(f64::INFINITY, f64::min);
    if smin <= 1e-12 * smax.max(f64::MIN_POSITIVE) {
        return 0.0;
    }
    let mu = sv.iter().sum::<f64>() / n;
    let var = sv.iter().map(|s| (s - mu) * (s - mu)).sum::<f64>() / n;
    let sigma = var.sqrt();
    if sigma <= 1e-12 * mu {
        return f64::INFINITY;
    }
    (mu + smin) / sigma
}

/// Song's tcv of a model at joint values `q` (its active Jacobian normalised with the model's characteristic length).
pub fn tcv_at(model: &super::model::RobotModel, q: &super::dh::JointVector) -> f64 {
    let (_, j) = model.chain().jacobian(q);
    let kinds: Vec<JointKind> = model.joints.iter().map(|j| j.kind).collect();
    tcv(&normalised_jacobian(&j, &kinds, model.characteristic_length_mm))
}

/// Song's global dexterity index: `-mean(tcv)`.
pub fn gdi(tcvs: &[f64]) -> f64 {
    -global_index(tcvs)
}

/// Angle between two directions, rad.
#[inline]
pub fn angle_between(u: &Vector3<f64>, v: &Vector3<f64>) -> f64 {
    // atan2 form: accurate near 0 and pi.
    u.cross(v).norm().atan2(u.dot(v))
}

/// Manipulation angle between two instruments: the angle between their shaft directions (each RCM -> tip).
#[inline]
pub fn manipulation_angle(shaft_a: &Vector3<f64>, shaft_b: &Vector3<f64>) -> f64 {
    angle_between(shaft_a, shaft_b)
}

/// Elevation of an instrument against the horizontal (table) plane, rad, signed: positive when the instrument
/// (RCM -> tip) points down towards the table, i.e. `asin(-shaft . up)`. `up` is the unit vector away from the table
/// (`-y` in LPS for a supine patient). Azimian's recommendations: +45 deg at the anastomosis, -20 deg for LIMA harvest.
#[inline]
pub fn elevation_angle(shaft: &Vector3<f64>, up: &Vector3<f64>) -> f64 {
    let s = shaft.normalize();
    (-s.dot(up)).clamp(-1.0, 1.0).asin()
}

/// Azimian eq. 18: deflection of the shaft from the inward port normal, `acos(shaft . n_in)`, rad.
#[inline]
pub fn port_deflection(shaft: &Vector3<f64>, inward_normal: &Vector3<f64>) -> f64 {
    angle_between(shaft, inward_normal)
}

/// Song's instrument-plane angles at one target (Fig. 5), rad.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InstrumentPlaneAngles {
    /// Angle between the two instruments.
    pub phi_m: f64,
    /// Angle between the endoscope's projection on the instrument plane and the left instrument.
    pub phi_l: f64,
    /// The same for the right instrument.
    pub phi_r: f64,
}

/// Instrument-plane angles from the three directions pointing from the target back along each instrument / the
/// endoscope (target -> port). `None` when the instruments are parallel (no plane) or the endoscope is normal to it.
pub fn instrument_plane_angles(
    to_left: &Vector3<f64>,
    to_right: &Vector3<f64>,
    to_endo: &Vector3<f64>,
) -> Option<InstrumentPlaneAngles> {
    let l = to_left.normalize();
    let r = to_right.normalize();
    let e = to_endo.normalize();
    let n = l.cross(&r);
    let nn = n.norm();
    if nn < 1e-12 {
        return None;
    }
    let n = n / nn;
    let ep = e - n * n.dot(&e);
    if ep.norm() < 1e-12 {
        return None;
    }
    Some(InstrumentPlaneAngles {
        phi_m: angle_between(&l, &r),
        phi_l: angle_between(&ep, &l),
        phi_r: angle_between(&ep, &r),
    })
}

/// Song's coordination terms over target centres: `(h-e, ic, CI)` in rad, eq. 9 with means over the targets.
pub fn coordination_index(angles: &[InstrumentPlaneAngles], psi_m: f64, lambda1: f64, lambda2: f64) -> (f64, f64, f64) {
    if angles.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let k = angles.len() as f64;
    let he = angles.iter().map(|a| (a.phi_r - a.phi_l).abs()).sum::<f64>() / k;
    let ic = angles.iter().map(|a| (a.phi_m - psi_m).abs()).sum::<f64>() / k;
    (he, ic, lambda1 * he + lambda2 * ic)
}

/// Song's ideal manipulation angle, 60 degrees.
pub const SONG_PSI_M_DEG: f64 = 60.0;

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix6;

    #[test]
    fn identity_jacobian_is_isotropic() {
        let j = Matrix6::<f64>::identity();
        let (a, b) = kappa_fp_fo(&j, 6);
        assert!((a - 3.0).abs() < 1e-12 && (b - 3.0).abs() < 1e-12);
    }

    #[test]
    fn scaled_axis_breaks_isotropy() {
        let mut j = Matrix6::<f64>::identity();
        j[(4, 4)] = 2.0;
        let (a, b) = kappa_fp_fo(&j, 6);
        assert!(a > 3.0 + 1e-3);
        assert!((b - 3.0).abs() < 1e-12);
        // sqrt((1+4+1)(1+1/4+1)) by hand
        assert!((a - (6.0f64 * 2.25).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn tcv_cases() {
        assert_eq!(tcv_from_singular_values(&[1.0, 2.0, 0.0]), 0.0);
        assert_eq!(tcv_from_singular_values(&[2.0, 2.0, 2.0]), f64::INFINITY);
        // mu = 2, sigma = sqrt(2/3), smin = 1
        let t = tcv_from_singular_values(&[1.0, 2.0, 3.0]);
        assert!((t - 3.0 / (2.0f64 / 3.0).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn elevation_sign_convention() {
        let up = Vector3::new(0.0, -1.0, 0.0);
        // Pointing straight down (posterior, +y) = +90 deg.
        assert!((elevation_angle(&Vector3::y(), &up) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!(elevation_angle(&Vector3::x(), &up).abs() < 1e-12);
        let d = Vector3::new(1.0, -0.2f64.tan(), 0.0);
        assert!((elevation_angle(&d, &up) + 0.2).abs() < 1e-12);
    }

    #[test]
    fn instrument_plane_symmetric_endoscope() {
        let l = Vector3::new(-0.5, 0.0, 1.0);
        let r = Vector3::new(0.5, 0.0, 1.0);
        let e = Vector3::new(0.0, 0.7, 1.0);
        let a = instrument_plane_angles(&l, &r, &e).unwrap();
        assert!((a.phi_l - a.phi_r).abs() < 1e-12);
        assert!((a.phi_m - 2.0 * 0.5f64.atan()).abs() < 1e-12);
        let (he, ic, ci) = coordination_index(&[a], a.phi_m, 0.5, 0.5);
        assert!(he.abs() < 1e-12 && ic.abs() < 1e-12 && ci.abs() < 1e-12);
    }
}
