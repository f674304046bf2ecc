//! Least-squares cubic B-splines in 3D, parametrised by normalised arc length.
//!
//! No maintained crate fits (rather than interpolates) B-splines, so this is a small, tested implementation:
//! a clamped uniform cubic B-spline with `n` control points is fitted to ordered points by linear least squares
//! (with a small second-difference penalty so that sparse or noisy input stays smooth), then re-fitted against the
//! arc-length parameter of the first fit so that `u in [0, 1]` is (to within a fraction of a percent) normalised
//! arc length. It does not handle closed curves or weights.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::volume::Vec3;

/// A clamped uniform cubic B-spline curve, `u in [0, 1]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Spline {
    pub control_points: Vec<Vec3>,
}

/// Errors fitting a spline.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SplineError {
    #[error("a spline needs at least 2 distinct points, got {0}")]
    TooFewPoints(usize),
}

/// Knot vector of a clamped uniform cubic B-spline with `n >= 4` control points.
fn knots(n: usize) -> Vec<f64> {
    let inner = n - 3; // number of spans
    let mut k = vec![0.0; 4];
    for s in 1..inner {
        k.push(s as f64 / inner as f64);
    }
    k.extend([1.0; 4]);
    k
}

/// The four non-zero basis values and their first derivatives at `u`, and the index of the first.
fn basis(n: usize, u: f64) -> (usize, [f64; 4], [f64; 4]) {
    let spans = n - 3;
    let u = u.clamp(0.0, 1.0);
    let s = ((u * spans as f64).floor() as usize).min(spans - 1);
    let kn = knots(n);
    // Cox-de Boor for degree 3 at span index s + 3 in the knot vector.
    let span = s + 3;
    let mut left = [0.0; 4];
    let mut right = [0.0; 4];
    let mut ndu = [[0.0f64; 4]; 4];
    ndu[0][0] = 1.0;
    for j in 1..=3 {
        left[j] = u - kn[span + 1 - j];
        right[j] = kn[span + j] - u;
        let mut saved = 0.0;
        for r in 0..j {
            ndu[j][r] = right[r + 1] + left[j - r];
            let temp = if ndu[j][r] != 0.0 { ndu[r][j - 1] / ndu[j][r] } else { 0.0 };
            ndu[r][j] = saved + right[r + 1] * temp;
            saved = left[j - r] * temp;
        }
        ndu[j][j] = saved;
    }
    let mut b = [0.0; 4];
    for r in 0..4 {
        b[r] = ndu[r][3];
    }
    // First derivatives: N'_{i,3} = 3 (N_{i,2} / (u_{i+3} - u_i) - N_{i+1,2} / (u_{i+4} - u_{i+1})).
    let mut d = [0.0; 4];
    for r in 0..4 {
        let i = span - 3 + r;
        let n2 = |idx: usize| -> f64 {
            // degree-2 basis value of function idx at u, from the triangular table
            if idx + 3 < span + 1 - 2 || idx > span {
                return 0.0;
            }
            let rr = idx as isize - (span as isize - 2);
            if (0..3).contains(&rr) {
                ndu[rr as usize][2]
            } else {
                0.0
            }
        };
        let a = kn[i + 3] - kn[i];
        let c = kn[i + 4] - kn[i + 1];
        let t1 = if a > 0.0 { n2(i) / a } else { 0.0 };
        let t2 = if c > 0.0 { n2(i + 1) / c } else { 0.0 };
        d[r] = 3.0 * (t1 - t2);
    }
    (span - 3, b, d)
}

impl Spline {
    /// Point at `u in [0, 1]` (clamped).
    pub fn point(&self, u: f64) -> Vec3 {
        let (i0, b, _) = basis(self.control_points.len(), u);
        let mut p = [0.0; 3];
        for r in 0..4 {
            for c in 0..3 {
                p[c] += b[r] * self.control_points[i0 + r][c];
            }
        }
        p
    }

    /// Derivative dC/du at `u`.
    pub fn derivative(&self, u: f64) -> Vec3 {
        let (i0, _, d) = basis(self.control_points.len(), u);
        let mut p = [0.0; 3];
        for r in 0..4 {
            for c in 0..3 {
                p[c] += d[r] * self.control_points[i0 + r][c];
            }
        }
        p
    }

    /// Unit tangent at `u`.
    pub fn tangent(&self, u: f64) -> Vec3 {
        let d = self.derivative(u);
        crate::volume::unit(d)
    }

    /// Arc length, by dense sampling.
    pub fn length(&self) -> f64 {
        let n = 400;
        (0..n).map(|s| dist(self.point(s as f64 / n as f64), self.point((s + 1) as f64 / n as f64))).sum()
    }

    /// `n` points evenly spaced in `u` from 0 to 1 inclusive.
    pub fn sample(&self, n: usize) -> Vec<Vec3> {
        (0..n).map(|s| self.point(if n > 1 { s as f64 / (n - 1) as f64 } else { 0.0 })).collect()
    }

    /// Least-squares fit to ordered points with `n_ctrl` control points (at least 4; fewer points than that are
    /// handled by lowering it), parametrised by normalised arc length.
    pub fn fit(points: &[Vec3], n_ctrl: usize) -> Result<Spline, SplineError> {
        let pts: Vec<Vec3> = dedup(points);
        if pts.len() < 2 {
            return Err(SplineError::TooFewPoints(pts.len()));
        }
        // Never more control points than data points (beyond the cubic minimum of 4).
        let n = n_ctrl.min(pts.len()).max(4);
        let mut params = chord_params(&pts);
        let mut s = solve(&pts, &params, n);
        // Re-fit against the arc-length parameter of the fitted curve (twice is plenty).
        for _ in 0..2 {
            let table = ArcTable::new(&s, 512);
            params = pts.iter().zip(&params).map(|(p, &t)| table.u_of_t(project(&s, *p, t))).collect();
            s = solve(&pts, &params, n);
        }
        Ok(s)
    }
}

fn dist(a: Vec3, b: Vec3) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn dedup(points: &[Vec3]) -> Vec<Vec3> {
    let mut out: Vec<Vec3> = Vec::with_capacity(points.len());
    for p in points {
        if out.last().is_none_or(|q| dist(*q, *p) > 1e-6) {
            out.push(*p);
        }
    }
    out
}

fn chord_params(p: &[Vec3]) -> Vec<f64> {
    let mut t = vec![0.0];
    for w in p.windows(2) {
        t.push(t.last().expect("non-empty") + dist(w[0], w[1]));
    }
    let total = *t.last().expect("non-empty");
    t.iter().map(|v| v / total).collect()
}

/// Least squares with a light second-difference penalty on the control points.
fn solve(p: &[Vec3], t: &[f64], n: usize) -> Spline {
    let m = p.len();
    let mut a = DMatrix::<f64>::zeros(m, n);
    for (row, &u) in t.iter().enumerate() {
        let (i0, b, _) = basis(n, u);
        for r in 0..4 {
            a[(row, i0 + r)] = b[r];
        }
    }
    let mut ata = a.transpose() * &a;
    // Penalty lambda * ||D2 c||^2, scaled to the data so that it only matters where data are sparse.
    let lambda = 1e-4 * m as f64;
    for i in 0..n.saturating_sub(2) {
        let d = [(i, 1.0), (i + 1, -2.0), (i + 2, 1.0)];
        for &(r, vr) in &d {
            for &(c, vc) in &d {
                ata[(r, c)] += lambda * vr * vc;
            }
        }
    }
    let chol = ata.clone().cholesky();
    let mut ctrl = vec![[0.0; 3]; n];
    for c in 0..3 {
        let b = DVector::from_iterator(m, p.iter().map(|q| q[c]));
        let atb = a.transpose() * b;
        let x = match &chol {
            Some(ch) => ch.solve(&atb),
            None => ata.clone().svd(true, true).solve(&atb, 1e-12).unwrap_or_else(|_| DVector::zeros(n)),
        };
        for i in 0..n {
            ctrl[i][c] = x[i];
        }
    }
    Spline { control_points: ctrl }
}

/// Closest parameter to `p` near `t0` (Newton on the squared distance, from a coarse search).
fn project(s: &Spline, p: Vec3, t0: f64) -> f64 {
    let mut best = (f64::INFINITY, t0);
    for k in 0..=64 {
        let t = k as f64 / 64.0;
        let d = dist(s.point(t), p);
        if d < best.0 {
            best = (d, t);
        }
    }
    let mut t = best.1;
    for _ in 0..8 {
        let c = s.point(t);
        let d1 = s.derivative(t);
        let r = crate::volume::sub(c, p);
        let g = crate::volume::dot(r, d1);
        let h = crate::volume::dot(d1, d1);
        if h <= 0.0 {
            break;
        }
        t = (t - g / h).clamp(0.0, 1.0);
    }
    t
}

/// Arc length as a function of the spline parameter, tabulated.
struct ArcTable {
    t: Vec<f64>,
    s: Vec<f64>,
}

impl ArcTable {
    fn new(sp: &Spline, n: usize) -> Self {
        let t: Vec<f64> = (0..=n).map(|k| k as f64 / n as f64).collect();
        let mut s = vec![0.0];
        for w in t.windows(2) {
            s.push(s.last().expect("non-empty") + dist(sp.point(w[0]), sp.point(w[1])));
        }
        let total = s.last().copied().unwrap_or(1.0).max(1e-12);
        for v in &mut s {
            *v /= total;
        }
        ArcTable { t, s }
    }

    fn u_of_t(&self, t: f64) -> f64 {
        let n = self.t.len() - 1;
        let f = (t.clamp(0.0, 1.0) * n as f64).min(n as f64 - 1e-12);
        let i = f.floor() as usize;
        let a = f - i as f64;
        self.s[i] * (1.0 - a) + self.s[i + 1] * a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arc(n: usize) -> Vec<Vec3> {
        // A quarter circle of radius 100 mm rising 30 mm: arc length known in closed form.
        (0..n)
            .map(|k| {
                let a = std::f64::consts::FRAC_PI_2 * k as f64 / (n - 1) as f64;
                [100.0 * a.cos(), 100.0 * a.sin(), 30.0 * k as f64 / (n - 1) as f64]
            })
            .collect()
    }

    #[test]
    fn basis_is_a_partition_of_unity_and_derivatives_match_finite_differences() {
        for n in [4usize, 5, 8, 12] {
            for k in 0..=50 {
                let u = k as f64 / 50.0;
                let (_, b, _) = basis(n, u);
                assert!((b.iter().sum::<f64>() - 1.0).abs() < 1e-12, "n {n} u {u}");
            }
        }
        let s = Spline::fit(&arc(40), 8).unwrap();
        for k in 1..20 {
            let u = k as f64 / 20.0 + 0.013;
            let h = 1e-6;
            let (a, b) = (s.point(u + h), s.point(u - h));
            let d = s.derivative(u);
            for c in 0..3 {
                let fd = (a[c] - b[c]) / (2.0 * h);
                assert!((fd - d[c]).abs() < 1e-4 * (1.0 + fd.abs()), "u {u} c {c}: {fd} vs {}", d[c]);
            }
        }
    }

    #[test]
    fn fit_reproduces_a_helix_arc_and_its_length() {
        let pts = arc(60);
        let s = Spline::fit(&pts, 8).unwrap();
        let want = ((100.0 * std::f64::consts::FRAC_PI_2).powi(2) + 30.0f64.powi(2)).sqrt();
        assert!((s.length() - want).abs() < 0.5, "length {} vs {want}", s.length());
        for p in &pts {
            let t = project(&s, *p, 0.5);
            assert!(dist(s.point(t), *p) < 0.05, "fit error {}", dist(s.point(t), *p));
        }
        // u is normalised arc length: the point at u = 0.5 is half-way along.
        let mid = s.point(0.5);
        let a = std::f64::consts::FRAC_PI_4;
        assert!(dist(mid, [100.0 * a.cos(), 100.0 * a.sin(), 15.0]) < 0.3);
        let (e0, e1) = (dist(s.point(0.0), pts[0]), dist(s.point(1.0), pts[59]));
        assert!(e0 < 0.3 && e1 < 0.3, "end points off by {e0} and {e1} mm");
    }

    #[test]
    fn noisy_points_are_smoothed_and_two_points_give_a_line() {
        let mut pts = arc(80);
        for (k, p) in pts.iter_mut().enumerate() {
            p[2] += if k % 2 == 0 { 0.8 } else { -0.8 };
        }
        let s = Spline::fit(&pts, 8).unwrap();
        let clean = arc(80);
        let worst = clean.iter().map(|p| dist(s.point(project(&s, *p, 0.5)), *p)).fold(0.0, f64::max);
        assert!(worst < 0.5, "smoothing should average the zig-zag, worst {worst}");
        let line = Spline::fit(&[[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]], 6).unwrap();
        assert!(dist(line.point(0.3), [3.0, 0.0, 0.0]) < 1e-6);
        assert_eq!(Spline::fit(&[[1.0, 1.0, 1.0]], 6), Err(SplineError::TooFewPoints(1)));
    }
}
