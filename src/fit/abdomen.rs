//! The abdominal models of Song et al. 2020 (Section II-B): the pneumoperitoneum ellipsoid (eq. 3) about the
//! umbilicus (eq. 2), the gallbladder ellipsoid (eq. 4) and the appendix cylinder (eq. 5).
//!
//! Frames. The paper works in the robot base frame o-xyz: x from the head towards the feet, y to the patient's
//! left, z up (anterior), with the head top at x = P and the coronal plane z = 0 at the patient's back. We map it to
//! LPS with the robot base at the origin: x_LPS = y, y_LPS = -z, z_LPS = -x (right-handed both). Every model is
//! stored in LPS.
//!
//! From a CT ([`model`]), landmarks replace the tape measure where the scan shows them: the 12th ribs (their lowest
//! point), the iliac crests and anterior superior iliac spines (the highest and the most anterior lateral pelvic
//! bone), the umbilicus (the dimple of the anterior midline skin between the 12th ribs and the crests, or the
//! crest level when no dimple is found, with a warning), the body width at the umbilicus, and the back (the
//! posterior-most skin). The coronal plane z = 0 is then the back, the gallbladder centre lies 80 mm above it at
//! the level of the right 12th rib and W/4 right of the midline, and McBurney's point 2/3 of the way from the
//! umbilicus to the right ASIS in the coronal plane. Each measurement says whether it came from the CT or from the
//! procedure file.

use serde::{Deserialize, Serialize};

use super::surface::BodySurface;
use super::Grid;
use crate::labels::{self, Side};
use crate::segment::RibsReport;
use crate::volume::Vec3;

/// The body measurements of Song et al., mm (procedure file `[abdomen]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BodyMeasurements {
    /// Height H.
    pub h_mm: f64,
    /// Width W.
    pub w_mm: f64,
    /// Head top to the 12th rib, N.
    pub n_mm: f64,
    /// Head top to the robot base, P.
    pub p_mm: f64,
    /// Half the pubis-xiphoid distance, a.
    pub a_mm: f64,
    /// Half the width across the umbilicus, b.
    pub b_mm: f64,
    /// Umbilicus above the coronal plane, c.
    pub c_mm: f64,
    /// Umbilicus to the iliac joint, S.
    pub s_mm: f64,
    /// Between the iliac bones, Q.
    pub q_mm: f64,
}

impl BodyMeasurements {
    /// The paper's typical patient (Section III).
    pub fn song_typical() -> Self {
        BodyMeasurements {
            h_mm: 1700.0,
            w_mm: 360.0,
            n_mm: 540.0,
            p_mm: 558.0,
            a_mm: 165.0,
            b_mm: 150.0,
            c_mm: 200.0,
            s_mm: 60.0,
            q_mm: 320.0,
        }
    }
}

/// An axis-aligned ellipsoid (LPS axes).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Ellipsoid {
    pub centre: Vec3,
    pub semi_axes: Vec3,
}

impl Ellipsoid {
    /// (x-c)^T diag(1/s^2) (x-c): < 1 inside, 1 on the surface.
    pub fn level(&self, p: Vec3) -> f64 {
        (0..3).map(|a| ((p[a] - self.centre[a]) / self.semi_axes[a]).powi(2)).sum()
    }
}

/// A cylinder with its axis along LPS -y (anterior), from `base_centre` over `height`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Cylinder {
    pub base_centre: Vec3,
    pub radius_mm: f64,
    pub height_mm: f64,
}

impl Cylinder {
    /// True inside.
    pub fn contains(&self, p: Vec3) -> bool {
        let h = self.base_centre[1] - p[1];
        let r2 = (p[0] - self.base_centre[0]).powi(2) + (p[2] - self.base_centre[2]).powi(2);
        (0.0..=self.height_mm).contains(&h) && r2 <= self.radius_mm.powi(2)
    }
}

/// A measurement with its source.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Measurement {
    pub name: String,
    pub value_mm: f64,
    /// "CT" or "procedure file".
    pub source: String,
}

/// The abdominal model.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct AbdomenModel {
    /// "robot base (Song et al.), in LPS axes" or "CT patient LPS".
    pub frame: String,
    pub umbilicus: Vec3,
    pub pneumoperitoneum: Ellipsoid,
    pub gallbladder: Ellipsoid,
    pub appendix: Cylinder,
    /// Gallbladder centre T and McBurney point AP (the surgical area centres).
    pub gallbladder_centre: Vec3,
    pub mcburney: Vec3,
    /// Rectangles of Table 3 (port areas), in the LPS axes: [x_min, x_max] x [z_min, z_max] on the coronal plane.
    pub port_area_left: [[f64; 2]; 2],
    pub port_area_right: [[f64; 2]; 2],
    pub measurements: Vec<Measurement>,
}

/// Paper frame (x feet-ward, y left, z up) to LPS with the robot base at the origin.
pub fn paper_to_lps(p: [f64; 3]) -> Vec3 {
    [p[1], -p[2], -p[0]]
}

/// Song's model for the measurements, in the robot base frame mapped to LPS.
pub fn song_model(m: &BodyMeasurements) -> AbdomenModel {
    let u = [m.p_mm + 0.382 * m.h_mm, 0.0, m.c_mm];
    let t = [m.p_mm + m.n_mm, -m.w_mm / 4.0, 80.0];
    // Eq. 5 prints AP_x = T_x + 2S/3; the text defines McBurney's point as 2/3 of the way from the umbilicus to the
    // right ASIS (which AP_y = -Q/3 = 2/3 of -Q/2 follows), i.e. AP_x = U_x + 2S/3, in the right *lower* abdomen.
    // T_x would put it 69 mm cephalad of the umbilicus, and only U_x puts Table 4's ten Pareto solutions inside
    // Table 3's port areas (plan::abdominal, "Link lengths"). We use U_x.
    let ap = [u[0] + 2.0 * m.s_mm / 3.0, -m.q_mm / 3.0, 0.0];
    let to = paper_to_lps;
    let file = |name: &str, v: f64| Measurement { name: name.into(), value_mm: v, source: "procedure file".into() };
    // Table 3: left arm x in [Tx, APx], y in [0, W/3]; right arm x in [Tx, APx], y in [-W/2, -W/4].
    // In LPS: x_LPS = y_paper, z_LPS = -x_paper.
    AbdomenModel {
        frame: "robot base (Song et al.), in LPS axes".into(),
        umbilicus: to(u),
        pneumoperitoneum: Ellipsoid { centre: to([u[0], 0.0, 0.0]), semi_axes: [m.b_mm, m.c_mm, m.a_mm] },
        gallbladder: Ellipsoid { centre: to(t), semi_axes: [50.0, 25.0, 25.0] },
        appendix: Cylinder { base_centre: to(ap), radius_mm: 50.0, height_mm: 25.0 },
        gallbladder_centre: to(t),
        mcburney: to(ap),
        port_area_left: [[0.0, m.w_mm / 3.0], [-ap[0], -t[0]]],
        port_area_right: [[-m.w_mm / 2.0, -m.w_mm / 4.0], [-ap[0], -t[0]]],
        measurements: vec![
            file("H", m.h_mm),
            file("W", m.w_mm),
            file("N", m.n_mm),
            file("P", m.p_mm),
            file("a", m.a_mm),
            file("b", m.b_mm),
            file("c", m.c_mm),
            file("S", m.s_mm),
            file("Q", m.q_mm),
        ],
    }
}

/// Lowest point of rib 12 on `side`.
fn rib12_low(ribs: &RibsReport, side: Side) -> Option<Vec3> {
    let r = ribs.ribs.iter().find(|r| r.side == side && r.number == Some(12))?;
    r.centreline.iter().copied().min_by(|a, b| a[2].total_cmp(&b[2]))
}

/// Iliac crest top and ASIS on `side`: lateral bone (> 200 HU, > 80 mm from the midline, beyond the lumbar
/// transverse processes) below `z_below`.
fn pelvis(grid: &Grid, side: Side, mid_x: f64, z_below: f64) -> Option<(Vec3, Vec3)> {
    let g = grid.g;
    let mut crest: Option<Vec3> = None;
    for ((k, j, i), &hu) in grid.hu.indexed_iter() {
        if hu < 200 {
            continue;
        }
        let l = grid.labels[[k, j, i]];
        if labels::rib_of_label(l).is_some()
            || labels::is_spine(l)
            || !grid.inside_body(g.index_to_lps([i as f64, j as f64, k as f64]))
        {
            continue;
        }
        let p = g.index_to_lps([i as f64, j as f64, k as f64]);
        if p[2] >= z_below || (p[0] - mid_x) * side.sign() < 80.0 {
            continue;
        }
        if crest.is_none_or(|c| p[2] > c[2]) {
            crest = Some(p);
        }
    }
    let crest = crest?;
    let mut asis: Option<Vec3> = None;
    for ((k, j, i), &hu) in grid.hu.indexed_iter() {
        if hu < 200 {
            continue;
        }
        let p = g.index_to_lps([i as f64, j as f64, k as f64]);
        if p[2] > crest[2] || p[2] < crest[2] - 80.0 || (p[0] - mid_x) * side.sign() < 80.0 {
            continue;
        }
        let l = grid.labels[[k, j, i]];
        if labels::is_spine(l) || !grid.inside_body(p) {
            continue;
        }
        if asis.is_none_or(|a| p[1] < a[1]) {
            asis = Some(p);
        }
    }
    Some((crest, asis?))
}

/// The anterior midline skin y at height z (first body voxel from the front).
fn anterior_skin_y(grid: &Grid, x: f64, z: f64, y_front: f64) -> Option<f64> {
    let mut y = y_front;
    let step = 0.5 * grid.g.spacing[1];
    while y < y_front + 400.0 {
        if grid.inside_body([x, y, z]) {
            return Some(y);
        }
        y += step;
    }
    None
}

/// The model for a CT: landmarks from the scan where it shows them, the rest from the procedure file.
pub fn model(
    grid: &Grid,
    ribs: &RibsReport,
    body: &BodySurface,
    m: &BodyMeasurements,
    warnings: &mut Vec<String>,
) -> AbdomenModel {
    let ct = |name: &str, v: f64| Measurement { name: name.into(), value_mm: v, source: "CT".into() };
    let file = |name: &str, v: f64| Measurement { name: name.into(), value_mm: v, source: "procedure file".into() };
    let r12r = rib12_low(ribs, Side::Right);
    let r12l = rib12_low(ribs, Side::Left);
    let mid_x = {
        let xs: Vec<f64> = body.rings.iter().map(|r| r.centre[0]).collect();
        if xs.is_empty() {
            0.0
        } else {
            xs.iter().sum::<f64>() / xs.len() as f64
        }
    };
    let z_r12 = match (r12r, r12l) {
        (Some(a), Some(b)) => Some(0.5 * (a[2] + b[2])),
        (Some(a), None) | (None, Some(a)) => Some(a[2]),
        _ => None,
    };
    let Some(z_r12) = z_r12 else {
        warnings.push(
            "abdomen: no 12th rib in the scan; Song's model built from the procedure file's measurements only".into(),
        );
        return song_model(m);
    };
    let pr = pelvis(grid, Side::Right, mid_x, z_r12 - 40.0);
    let pl = pelvis(grid, Side::Left, mid_x, z_r12 - 40.0);
    let (Some((crest_r, asis_r)), Some((crest_l, _asis_l))) = (pr, pl) else {
        warnings.push(
            "abdomen: iliac crests not found in the scan; Song's model built from the procedure file only".into(),
        );
        return song_model(m);
    };
    let z_crest = 0.5 * (crest_r[2] + crest_l[2]);
    // Umbilicus: the deepest dimple (largest y) of the smoothed anterior midline profile between crest and rib 12.
    let mut prof = Vec::new();
    let mut z = z_crest - 20.0;
    while z <= z_r12 {
        if let Some(y) = anterior_skin_y(grid, mid_x, z, body.anterior_y_mm - 10.0) {
            prof.push((z, y));
        }
        z += 2.0;
    }
    let mut umb: Option<(f64, f64, f64)> = None; // (z, y, depth)
    for i in 0..prof.len() {
        let around: Vec<f64> = prof
            .iter()
            .filter(|(z, _)| (z - prof[i].0).abs() > 10.0 && (z - prof[i].0).abs() < 30.0)
            .map(|p| p.1)
            .collect();
        if around.len() < 4 {
            continue;
        }
        let depth = prof[i].1 - around.iter().sum::<f64>() / around.len() as f64;
        if depth > 3.0 && umb.is_none_or(|u| depth > u.2) {
            umb = Some((prof[i].0, prof[i].1, depth));
        }
    }
    let umbilicus = match umb {
        Some((z, y, _)) => [mid_x, y, z],
        None => {
            warnings.push(
                "abdomen: no umbilical dimple found on the anterior skin; umbilicus placed at the iliac-crest level"
                    .into(),
            );
            let y = anterior_skin_y(grid, mid_x, z_crest, body.anterior_y_mm - 10.0).unwrap_or(body.anterior_y_mm);
            [mid_x, y, z_crest]
        }
    };
    let back_y = body.posterior_y_mm;
    let w = body
        .rings
        .iter()
        .min_by(|a, b| (a.z - umbilicus[2]).abs().total_cmp(&(b.z - umbilicus[2]).abs()))
        .map(|r| r.radius(0.0) + r.radius(std::f64::consts::PI))
        .unwrap_or(m.w_mm);
    let c = back_y - umbilicus[1];
    // The paper's z = 0 plane is the back; heights above it are distances in -y from back_y.
    let t = [mid_x - w / 4.0, back_y - 80.0, r12r.map(|p| p[2]).unwrap_or(z_r12)];
    let ap_xz =
        [umbilicus[0] + 2.0 / 3.0 * (asis_r[0] - umbilicus[0]), umbilicus[2] + 2.0 / 3.0 * (asis_r[2] - umbilicus[2])];
    let ap = [ap_xz[0], back_y, ap_xz[1]];
    let s_ct = ((asis_r[0] - umbilicus[0]).powi(2) + (asis_r[2] - umbilicus[2]).powi(2)).sqrt();
    let q_ct = (crest_l[0] - crest_r[0]).abs();
    AbdomenModel {
        frame: "CT patient LPS".into(),
        umbilicus,
        pneumoperitoneum: Ellipsoid { centre: [umbilicus[0], back_y, umbilicus[2]], semi_axes: [m.b_mm, c, m.a_mm] },
        gallbladder: Ellipsoid { centre: t, semi_axes: [50.0, 25.0, 25.0] },
        appendix: Cylinder { base_centre: ap, radius_mm: 50.0, height_mm: 25.0 },
        gallbladder_centre: t,
        mcburney: ap,
        port_area_left: [[mid_x, mid_x + w / 3.0], [ap[2], t[2]]],
        port_area_right: [[mid_x - w / 2.0, mid_x - w / 4.0], [ap[2], t[2]]],
        measurements: vec![
            ct("W (body width at the umbilicus)", w),
            ct("c (umbilicus above the back)", c),
            ct("z of the right 12th rib", t[2]),
            ct("z of the iliac crests", z_crest),
            ct("S (umbilicus to right ASIS, coronal)", s_ct),
            ct("Q (between the iliac crests)", q_ct),
            file("a", m.a_mm),
            file("b", m.b_mm),
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn song_typical_patient_by_hand() {
        let m = song_model(&BodyMeasurements::song_typical());
        // U = (P + 0.382 H, 0, c) = (1207.4, 0, 200) in the paper frame -> LPS (0, -200, -1207.4).
        assert!((m.umbilicus[2] + 1207.4).abs() < 1e-9 && (m.umbilicus[1] + 200.0).abs() < 1e-9);
        // T = (P + N, -W/4, 80) = (1098, -90, 80) -> LPS (-90, -80, -1098): on the patient's right.
        assert_eq!(m.gallbladder_centre, [-90.0, -80.0, -1098.0]);
        // AP = (Ux + 2S/3, -Q/3, 0) = (1247.4, -106.67, 0): 2/3 of the way from the umbilicus (x = 1207.4, y = 0)
        // towards the right ASIS (x = Ux + S, y = -Q/2), below the umbilicus (eq. 5 misprints Tx, see song_model).
        assert!((m.mcburney[2] + 1247.4).abs() < 1e-9 && (m.mcburney[0] + 320.0 / 3.0).abs() < 1e-9);
        let asis = [m.umbilicus[0] - 160.0, m.umbilicus[2] - 60.0];
        let two_thirds = [
            m.umbilicus[0] + 2.0 / 3.0 * (asis[0] - m.umbilicus[0]),
            m.umbilicus[2] + 2.0 / 3.0 * (asis[1] - m.umbilicus[2]),
        ];
        assert!((m.mcburney[0] - two_thirds[0]).abs() < 1e-9 && (m.mcburney[2] - two_thirds[1]).abs() < 1e-9);
        assert!(m.mcburney[2] < m.umbilicus[2], "McBurney's point lies caudal of the umbilicus");
        // Table 3's port areas then span x in [Tx, APx] = [1098, 1247.4] (LPS z in [-1247.4, -1098]).
        assert!((m.port_area_right[1][0] + 1247.4).abs() < 1e-9 && (m.port_area_right[1][1] + 1098.0).abs() < 1e-9);
        // The umbilicus lies on the pneumoperitoneum ellipsoid (eq. 3 with x = Ux, y = 0, z = c).
        assert!((m.pneumoperitoneum.level(m.umbilicus) - 1.0).abs() < 1e-12);
        // The gallbladder centre is inside its own ellipsoid; a point 26 mm along its 25 mm axis is outside.
        assert!(m.gallbladder.level(m.gallbladder_centre) < 1e-12);
        assert!(m.gallbladder.level([-90.0, -80.0, -1098.0 + 26.0]) > 1.0);
        // The appendix cylinder: 25 mm high from the coronal plane.
        assert!(m.appendix.contains([m.mcburney[0], -10.0, m.mcburney[2]]));
        assert!(!m.appendix.contains([m.mcburney[0], -30.0, m.mcburney[2]]));
    }

    #[test]
    fn frame_map_is_a_rotation() {
        let (ex, ey, ez) =
            (paper_to_lps([1.0, 0.0, 0.0]), paper_to_lps([0.0, 1.0, 0.0]), paper_to_lps([0.0, 0.0, 1.0]));
        assert_eq!(crate::volume::cross(ex, ey), ez);
    }
}
