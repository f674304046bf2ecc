//! Ports as a surgeon marks them on the patient: the skin incision, its distance from the midline and from the
//! sternal notch measured along the body surface (a tape laid on the skin), and the intercostal space counted
//! from the sternal angle.
//!
//! The body surface is the fit stage's skin rings ([`BodySurface`]: a star-shaped radial profile every few mm).
//! Distances along the skin are measured on it:
//! - **from the midline**: along the skin ring at the incision's height, from the anterior midline (the sternum's
//!   x at that height, else the whole sternum's, else the ring's centre) round to the incision;
//! - **from the sternal notch**: along the straight line from the notch's skin point to the incision, each of 64
//!   samples pushed radially onto the skin (the path a tape takes over a convex chest; slightly longer than the
//!   shortest path where the skin is concave).
//!
//! The sternal notch is the top of the sternum label (the manubrium's upper border) at the anterior midline, on
//! the skin. When the sternum reaches the top of the scanned field the notch is not in the CT and no distance from
//! it is given.

use ndarray::Array3;
use serde::Serialize;

use crate::fit::surface::{BodySurface, SkinRing};
use crate::labels;
use crate::volume::{Geometry, Vec3};

/// Where the notch and the midline are.
#[derive(Debug, Clone, Serialize)]
pub struct Landmarks {
    /// The sternal notch on the skin (LPS mm), None when the sternum is cut by the top of the field or absent.
    pub sternal_notch_skin_mm: Option<Vec3>,
    /// Why there is no notch, in words.
    pub sternal_notch_missing: Option<String>,
    /// The anterior midline's x (LPS mm): the sternum's mean x, else None.
    pub midline_x_mm: Option<f64>,
}

/// One port as it is marked on the skin.
#[derive(Debug, Clone, Serialize)]
pub struct PortMarks {
    /// The skin incision, LPS mm.
    pub skin_lps_mm: Vec3,
    /// Along the skin from the anterior midline at the same height, mm (None outside the skin model).
    pub from_midline_along_skin_mm: Option<f64>,
    /// Along the skin from the sternal notch, mm.
    pub from_sternal_notch_along_skin_mm: Option<f64>,
    /// Below the notch (cranio-caudal, LPS z difference), mm.
    pub below_sternal_notch_mm: Option<f64>,
}

fn ring_at(body: &BodySurface, z: f64) -> Option<SkinRing> {
    let r = &body.rings;
    let (first, last) = (r.first()?, r.last()?);
    if z < first.z - 1e-9 || z > last.z + 1e-9 {
        return None;
    }
    let i = r.partition_point(|x| x.z <= z).clamp(1, r.len().max(2) - 1).min(r.len() - 1);
    if r.len() == 1 {
        return Some(r[0].clone());
    }
    let (a, b) = (&r[i - 1], &r[i]);
    let t = if b.z > a.z { ((z - a.z) / (b.z - a.z)).clamp(0.0, 1.0) } else { 0.0 };
    Some(SkinRing {
        z,
        centre: [a.centre[0] * (1.0 - t) + b.centre[0] * t, a.centre[1] * (1.0 - t) + b.centre[1] * t],
        radius_mm: a.radius_mm.iter().zip(&b.radius_mm).map(|(x, y)| x * (1.0 - t) + y * t).collect(),
    })
}

fn on_ring(ring: &SkinRing, angle: f64) -> Vec3 {
    let r = ring.radius(angle);
    [ring.centre[0] + r * angle.cos(), ring.centre[1] + r * angle.sin(), ring.z]
}

/// `p` pushed radially (from its level's centre) onto the skin; None outside the skin model's z range.
pub fn onto_skin(body: &BodySurface, p: Vec3) -> Option<Vec3> {
    let ring = ring_at(body, p[2])?;
    Some(on_ring(&ring, (p[1] - ring.centre[1]).atan2(p[0] - ring.centre[0])))
}

fn dist(a: Vec3, b: Vec3) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The notch and the midline from the sternum label.
pub fn find(labels: &Array3<u8>, g: &Geometry, body: &BodySurface) -> Landmarks {
    // Sternum voxels: the mean x (the midline), and the highest slice's most anterior voxel (the notch).
    let (mut sx, mut n) = (0.0, 0usize);
    let mut top: Option<(f64, Vec3)> = None;
    for ((k, j, i), &l) in labels.indexed_iter() {
        if l != labels::STERNUM {
            continue;
        }
        let p = g.index_to_lps([i as f64, j as f64, k as f64]);
        sx += p[0];
        n += 1;
        // Highest z first, then most anterior (smallest y).
        let better = match top {
            None => true,
            Some((_, q)) => p[2] > q[2] + 1e-6 || ((p[2] - q[2]).abs() <= 1e-6 && p[1] < q[1]),
        };
        if better {
            top = Some((p[2], p));
        }
    }
    if n == 0 {
        return Landmarks {
            sternal_notch_skin_mm: None,
            sternal_notch_missing: Some("no sternum was segmented".into()),
            midline_x_mm: None,
        };
    }
    let mid = sx / n as f64;
    let top_slice = labels.shape()[0] - 1;
    // The top of the field along z: the sternum touching the first or last slice is cut by it.
    let top_z_of_field =
        [0usize, top_slice].iter().map(|&k| g.index_to_lps([0.0, 0.0, k as f64])[2]).fold(f64::NEG_INFINITY, f64::max);
    let (zt, p) = top.expect("n > 0");
    let cut = (zt - top_z_of_field).abs() < g.spacing[2] * 1.5;
    if cut {
        return Landmarks {
            sternal_notch_skin_mm: None,
            sternal_notch_missing: Some(
                "the sternum reaches the top of the scanned field: the sternal notch is not in the CT".into(),
            ),
            midline_x_mm: Some(mid),
        };
    }
    let notch = onto_skin(body, [mid, p[1] - 1.0, zt]).map(|s| [s[0], s[1], zt]);
    Landmarks {
        sternal_notch_missing: notch.is_none().then(|| "the notch lies outside the skin model".to_string()),
        sternal_notch_skin_mm: notch,
        midline_x_mm: Some(mid),
    }
}

/// Along the skin ring at `p`'s height from the anterior midline (x = `mid_x`) to `p`, mm.
pub fn from_midline(body: &BodySurface, p: Vec3, mid_x: f64) -> Option<f64> {
    let ring = ring_at(body, p[2])?;
    let ap = (p[1] - ring.centre[1]).atan2(p[0] - ring.centre[0]);
    // The anterior midline: the ray towards -y (anterior) whose skin point has x = mid_x, found by bisection on
    // the anterior half ring.
    let anterior = -std::f64::consts::FRAC_PI_2;
    let (mut lo, mut hi) = (anterior - 1.2, anterior + 1.2);
    let f = |a: f64| on_ring(&ring, a)[0] - mid_x;
    if f(lo) * f(hi) > 0.0 {
        return None;
    }
    for _ in 0..60 {
        let m = 0.5 * (lo + hi);
        if f(lo) * f(m) <= 0.0 {
            hi = m;
        } else {
            lo = m;
        }
    }
    let am = 0.5 * (lo + hi);
    // Walk the shorter way round from am to ap.
    let mut d = (ap - am).rem_euclid(std::f64::consts::TAU);
    if d > std::f64::consts::PI {
        d -= std::f64::consts::TAU;
    }
    let steps = 200;
    let mut len = 0.0;
    let mut prev = on_ring(&ring, am);
    for s in 1..=steps {
        let q = on_ring(&ring, am + d * s as f64 / steps as f64);
        len += dist(prev, q);
        prev = q;
    }
    Some(len)
}

/// Along the skin from `a` to `b` (both on or near the skin), mm.
pub fn along_skin(body: &BodySurface, a: Vec3, b: Vec3) -> Option<f64> {
    let n = 64;
    let mut prev = onto_skin(body, a)?;
    let mut len = 0.0;
    for s in 1..=n {
        let t = s as f64 / n as f64;
        let q = onto_skin(body, [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])])?;
        len += dist(prev, q);
        prev = q;
    }
    Some(len)
}

/// The marks of one skin point.
pub fn marks(body: &BodySurface, lm: &Landmarks, skin: Vec3) -> PortMarks {
    PortMarks {
        skin_lps_mm: skin,
        from_midline_along_skin_mm: lm.midline_x_mm.and_then(|x| from_midline(body, skin, x)),
        from_sternal_notch_along_skin_mm: lm.sternal_notch_skin_mm.and_then(|n| along_skin(body, n, skin)),
        below_sternal_notch_mm: lm.sternal_notch_skin_mm.map(|n| n[2] - skin[2]),
    }
}

/// How to find intercostal space `n` by touch: from the sternal angle (where the 2nd rib meets the sternum).
pub fn count_from_sternal_angle(n: u8) -> String {
    let ord = crate::fit::ics::ordinal(n);
    match n {
        1 => "the 1st ICS lies above the 2nd rib, which meets the sternum at the sternal angle (angle of Louis)".into(),
        2 => "the 2nd ICS is the space just below the 2nd rib, which meets the sternum at the sternal angle \
              (angle of Louis)"
            .into(),
        _ => format!(
            "the {ord} ICS: from the sternal angle (angle of Louis) find the 2nd rib, the space below it is the 2nd \
             ICS; count {} more space(s) down, following the spaces laterally",
            n - 2
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cylinder(r: f64) -> BodySurface {
        let rings = (0..=40)
            .map(|k| SkinRing {
                z: -200.0 + 10.0 * k as f64,
                centre: [0.0, 0.0],
                radius_mm: vec![r; crate::fit::surface::RAYS],
            })
            .collect();
        BodySurface { rings, posterior_y_mm: r, anterior_y_mm: -r }
    }

    #[test]
    fn distances_along_a_cylinder_are_arcs_and_lines() {
        let body = cylinder(150.0);
        // A quarter turn from the anterior midline to the patient's left side: pi r / 2.
        let p = [150.0, 0.0, 0.0];
        let d = from_midline(&body, p, 0.0).unwrap();
        assert!((d - std::f64::consts::FRAC_PI_2 * 150.0).abs() < 1.0, "{d}");
        // Straight down the front: the z difference.
        let a = [0.0, -150.0, 100.0];
        let b = [0.0, -150.0, -50.0];
        assert!((along_skin(&body, a, b).unwrap() - 150.0).abs() < 1e-6);
        assert!(onto_skin(&body, [0.0, 0.0, 500.0]).is_none(), "outside the z range");
        assert!(count_from_sternal_angle(7).contains("count 5 more"));
    }
}
