//! The body surface as the planner sees it: skin rings (star-shaped radial profiles around each level's centroid)
//! every few millimetres in z, and the table height.
//!
//! A ring is the outermost body voxel along each of `N` rays from the level's centroid, so internal air (lungs,
//! bowel gas) never counts as outside. Star-shapedness is an approximation: deep folds between an arm and the chest
//! are filled in, which is the conservative side for keeping a robot arm outside the patient.

use serde::{Deserialize, Serialize};

use super::Grid;
use crate::volume::Vec3;

/// Rays per ring (5 degree steps).
pub const RAYS: usize = 72;

/// One level of the body surface.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SkinRing {
    pub z: f64,
    /// Body centroid (x, y) at this level.
    pub centre: [f64; 2],
    /// Distance from the centre to the skin along direction (cos a, sin a), a = 2 pi n / RAYS, mm.
    pub radius_mm: Vec<f64>,
}

/// The skin surface, lowest z first.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct BodySurface {
    pub rings: Vec<SkinRing>,
    /// Largest y (most posterior) of the body: the table top lies at or beyond it, mm.
    pub posterior_y_mm: f64,
    /// Smallest y (most anterior) of the body, mm.
    pub anterior_y_mm: f64,
}

impl SkinRing {
    /// Skin radius along angle `a` (radians), interpolated.
    pub fn radius(&self, a: f64) -> f64 {
        let n = self.radius_mm.len();
        let f = (a.rem_euclid(std::f64::consts::TAU) / std::f64::consts::TAU) * n as f64;
        let i = f.floor() as usize % n;
        let t = f - f.floor();
        self.radius_mm[i] * (1.0 - t) + self.radius_mm[(i + 1) % n] * t
    }
}

impl BodySurface {
    /// The ring pair around `z` and the interpolation weight, or `None` outside the scanned range.
    fn bracket(&self, z: f64) -> Option<(&SkinRing, &SkinRing, f64)> {
        let r = &self.rings;
        if r.is_empty() || z < r[0].z - 1e-9 || z > r[r.len() - 1].z + 1e-9 {
            return None;
        }
        let i = r.partition_point(|x| x.z <= z).clamp(1, r.len().max(2) - 1).min(r.len() - 1);
        if r.len() == 1 {
            return Some((&r[0], &r[0], 0.0));
        }
        let (a, b) = (&r[i - 1], &r[i]);
        let t = if b.z > a.z { ((z - a.z) / (b.z - a.z)).clamp(0.0, 1.0) } else { 0.0 };
        Some((a, b, t))
    }

    /// Signed radial distance of `p` from the skin at its level (> 0 outside), mm; `None` outside the z range.
    /// Radial, not Euclidean: exact for a circle, an over-estimate of the true distance elsewhere by at most the
    /// secant of the angle between the ray and the surface normal.
    pub fn radial_clearance(&self, p: Vec3) -> Option<f64> {
        let (a, b, t) = self.bracket(p[2])?;
        let c = [a.centre[0] * (1.0 - t) + b.centre[0] * t, a.centre[1] * (1.0 - t) + b.centre[1] * t];
        let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
        let ang = dy.atan2(dx);
        let r = a.radius(ang) * (1.0 - t) + b.radius(ang) * t;
        Some((dx * dx + dy * dy).sqrt() - r)
    }

    /// True when `p` lies inside the body (within the scanned z range).
    pub fn inside(&self, p: Vec3) -> bool {
        self.radial_clearance(p).is_some_and(|d| d < 0.0)
    }

    /// z range covered.
    pub fn z_range(&self) -> Option<(f64, f64)> {
        Some((self.rings.first()?.z, self.rings.last()?.z))
    }
}

/// Build the surface from the label map.
pub fn body_surface(grid: &Grid, step_mm: f64) -> BodySurface {
    let g = grid.g;
    let [ni, nj, nk] = g.dims;
    let stride = ((step_mm / g.spacing[2]).round() as usize).max(1);
    let mut rings = Vec::new();
    let mut post = f64::NEG_INFINITY;
    let mut ant = f64::INFINITY;
    let mut ks: Vec<usize> = (0..nk).step_by(stride).collect();
    if ks.last() != Some(&(nk - 1)) {
        ks.push(nk - 1);
    }
    for k in ks {
        let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
        for j in 0..nj {
            for i in 0..ni {
                let p = g.index_to_lps([i as f64, j as f64, k as f64]);
                if grid.inside_body(p) {
                    sx += p[0];
                    sy += p[1];
                    n += 1;
                    post = post.max(p[1]);
                    ant = ant.min(p[1]);
                }
            }
        }
        if n < 50 {
            continue;
        }
        let z = g.index_to_lps([0.0, 0.0, k as f64])[2];
        let centre = [sx / n as f64, sy / n as f64];
        let step = 0.5 * g.spacing[0].min(g.spacing[1]);
        let max_r = (g.extent_mm()[0].powi(2) + g.extent_mm()[1].powi(2)).sqrt();
        let radius_mm = (0..RAYS)
            .map(|a| {
                let ang = std::f64::consts::TAU * a as f64 / RAYS as f64;
                let (c, s) = (ang.cos(), ang.sin());
                let mut last = 0.0;
                let mut r = 0.0;
                while r < max_r {
                    let p = [centre[0] + r * c, centre[1] + r * s, z];
                    if grid.inside_body(p) {
                        last = r;
                    }
                    r += step;
                }
                last
            })
            .collect();
        rings.push(SkinRing { z, centre, radius_mm });
    }
    BodySurface { rings, posterior_y_mm: post, anterior_y_mm: ant }
}
