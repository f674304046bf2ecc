//! A signed distance field of the patient's skin, for the planner's arm-to-body constraint.
//!
//! The fit stage describes the skin as rings (one star-shaped polygon every few millimetres along z). The CABG
//! optimiser asks for the distance from hundreds of points on the arms to the skin in every evaluation, tens of
//! thousands of times per plan, and the answer must be a 3-D distance: the nearest skin is often at another height
//! (the breast below a port, the shoulder above it, the thighs below the abdomen). This module voxelises the body
//! (the polygon at each height interpolated between the two rings around it, the end rings continued as prisms
//! `extend_mm` beyond the scan), runs an exact Euclidean distance transform (Felzenszwalb and Huttenlocher's
//! separable lower-envelope algorithm) inside and outside, and answers queries by trilinear interpolation.
//!
//! Accuracy: the field is the distance to the voxelised surface, which lies within half a cell diagonal of the
//! polygons, and interpolation adds at most a cell diagonal in the worst case (typically well under a millimetre);
//! [`SkinField::error_bound_mm`] states the bound, the procedure's `body_buffer_mm` absorbs it, and the plan's
//! independent verification measures the real distances by brute force. Beyond the grid (more than `margin_mm`
//! from the body's bounding box), the distance to that box is returned: a lower bound.
//!
//! Along z, queries are answered up to `reach_mm` beyond the extended body's end caps (the thickest arm part plus
//! the margins the planner keeps): an arm part whose axis lies beyond a cap can still touch it, and the
//! verification's skin points include the caps' rings.
//!
//! Deliberately not done: a mesh of the skin (parry3d's TriMesh queries would be exact but two orders of magnitude
//! slower per query), or anything further above and below (queries there return `None`: unknown, nothing of the
//! body within reach).

use nalgebra::Point3;
use rayon::prelude::*;

use crate::edt::edt_sq;
use crate::fit::BodySurface;

/// Signed distance to the skin on a regular grid (> 0 outside), mm.
#[derive(Debug, Clone)]
pub struct SkinField {
    /// The full-margin lattice's first cell centre.
    origin: [f64; 3],
    /// Slabs of that lattice left out below the grid (none above the checked range are needed either).
    k0: usize,
    h: f64,
    n: [usize; 3],
    /// Signed distance at the cell centres, x fastest.
    data: Vec<f32>,
    /// The body's bounding box (the extended body's z range in z).
    bbox: ([f64; 3], [f64; 3]),
    /// Queries are answered this far beyond `bbox` along z.
    reach: f64,
}

impl SkinField {
    /// Voxelises `body` with cells of `spacing_mm`, `margin_mm` around its bounding box, the end rings continued
    /// `extend_mm` beyond the scan; distances are answered up to `reach_mm` beyond those ends (at most `margin_mm`
    /// less a cell). `None` without rings.
    pub fn new(
        body: &BodySurface,
        extend_mm: f64,
        spacing_mm: f64,
        margin_mm: f64,
        reach_mm: f64,
    ) -> Option<SkinField> {
        Self::build(body, extend_mm, spacing_mm, margin_mm, reach_mm, true)
    }

    /// [`Self::new`]; `crop_z` false keeps the full margin along z too (the tests compare the two).
    fn build(
        body: &BodySurface,
        extend_mm: f64,
        spacing_mm: f64,
        margin_mm: f64,
        reach_mm: f64,
        crop_z: bool,
    ) -> Option<SkinField> {
        let (z0, z1) = body.z_range()?;
        let n_rays = body.rings.first()?.radius_mm.len();
        if n_rays < 3 || body.rings.iter().any(|r| r.radius_mm.len() != n_rays) {
            return None;
        }
        let dirs: Vec<(f64, f64)> = (0..n_rays)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / n_rays as f64;
                (a.cos(), a.sin())
            })
            .collect();
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for r in &body.rings {
            for (k, &(c, s)) in dirs.iter().enumerate() {
                let (x, y) = (r.centre[0] + r.radius_mm[k] * c, r.centre[1] + r.radius_mm[k] * s);
                lo = [lo[0].min(x), lo[1].min(y)];
                hi = [hi[0].max(x), hi[1].max(y)];
            }
        }
        let bbox = ([lo[0], lo[1], z0 - extend_mm], [hi[0], hi[1], z1 + extend_mm]);
        let h = spacing_mm;
        // Along z the grid needs only the answered range (the extended body and `reach` beyond its caps; queries
        // further away return `None`) and a cell more at each end for the interpolation. The grid is the
        // full-margin lattice without its first `k0` slabs (and as many at the top): every value in the answered
        // range is as it would be with the full margin (all the inside cells are in the grid), from fewer cells.
        let reach = reach_mm.clamp(0.0, (margin_mm - h).max(0.0));
        let origin = [0, 1, 2].map(|a| bbox.0[a] - margin_mm);
        let n_full = [0, 1, 2].map(|a| (((bbox.1[a] - bbox.0[a]) + 2.0 * margin_mm) / h).ceil() as usize + 1);
        let k0 = if crop_z { ((margin_mm - reach - h) / h).floor().max(0.0) as usize } else { 0 };
        let n = [n_full[0], n_full[1], n_full[2].saturating_sub(2 * k0).max(2)];
        let plane = n[0] * n[1];
        // Inside mask, slice by slice (scanline fill of the interpolated polygon).
        let mut inside = vec![false; plane * n[2]];
        inside.par_chunks_mut(plane).enumerate().for_each(|(k, sl)| {
            let z = origin[2] + (k0 + k) as f64 * h;
            if z < bbox.0[2] || z > bbox.1[2] {
                return;
            }
            let zc = z.clamp(z0, z1);
            let rings = &body.rings;
            let i = rings.partition_point(|r| r.z <= zc).clamp(1, rings.len().max(2) - 1).min(rings.len() - 1);
            let (r0, r1) = if rings.len() == 1 { (&rings[0], &rings[0]) } else { (&rings[i - 1], &rings[i]) };
            let t = if r1.z > r0.z { ((zc - r0.z) / (r1.z - r0.z)).clamp(0.0, 1.0) } else { 0.0 };
            let c = [r0.centre[0] * (1.0 - t) + r1.centre[0] * t, r0.centre[1] * (1.0 - t) + r1.centre[1] * t];
            let poly: Vec<(f64, f64)> = (0..n_rays)
                .map(|k| {
                    let r = r0.radius_mm[k] * (1.0 - t) + r1.radius_mm[k] * t;
                    (c[0] + r * dirs[k].0, c[1] + r * dirs[k].1)
                })
                .collect();
            let mut xs = Vec::new();
            for j in 0..n[1] {
                let y = origin[1] + j as f64 * h;
                xs.clear();
                for e in 0..n_rays {
                    let (a, b) = (poly[e], poly[(e + 1) % n_rays]);
                    if (a.1 <= y) != (b.1 <= y) {
                        xs.push(a.0 + (y - a.1) / (b.1 - a.1) * (b.0 - a.0));
                    }
                }
                xs.sort_by(f64::total_cmp);
                for pair in xs.chunks_exact(2) {
                    let i0 = ((pair[0] - origin[0]) / h).ceil().max(0.0) as usize;
                    let i1 = (((pair[1] - origin[0]) / h).floor() as isize).min(n[0] as isize - 1);
                    for ii in i0 as isize..=i1 {
                        sl[j * n[0] + ii as usize] = true;
                    }
                }
            }
        });
        // Squared distances (cells) to the nearest inside cell and to the nearest outside cell.
        let d_in = edt_sq(&inside, n, true, [1.0; 3]);
        let d_out = edt_sq(&inside, n, false, [1.0; 3]);
        // Half a cell moves the boundary from the cell centres to between them.
        let data = d_in
            .par_iter()
            .zip(&d_out)
            .zip(&inside)
            .map(|((&a, &b), &ins)| if ins { -((b.sqrt() - 0.5) * h as f32) } else { (a.sqrt() - 0.5) * h as f32 })
            .collect();
        Some(SkinField { origin, k0, h, n, data, bbox, reach })
    }

    /// Worst-case difference between [`Self::distance`] and the distance to the skin polygons, mm: half a cell
    /// diagonal (voxelisation) plus a cell diagonal (interpolation of a 1-Lipschitz function).
    pub fn error_bound_mm(&self) -> f64 {
        1.5 * self.h * 3f64.sqrt()
    }

    /// Cell size, mm.
    pub fn spacing_mm(&self) -> f64 {
        self.h
    }

    /// Signed distance from `p` to the skin (> 0 outside), mm; `None` more than `reach_mm` above or below the
    /// extended body.
    pub fn distance(&self, p: &Point3<f64>) -> Option<f64> {
        let (lo, hi) = self.bbox;
        if p.z < lo[2] - self.reach || p.z > hi[2] + self.reach {
            return None;
        }
        // Exact: `k0` is an integer no larger than the z cell coordinate, so the subtraction rounds nothing.
        let g = [
            (p.x - self.origin[0]) / self.h,
            (p.y - self.origin[1]) / self.h,
            (p.z - self.origin[2]) / self.h - self.k0 as f64,
        ];
        if (0..3).any(|a| g[a] < 0.0 || g[a] > (self.n[a] - 1) as f64) {
            // Beyond the grid: the distance to the body's bounding box, a lower bound.
            let d: f64 = (0..2).map(|a| (lo[a] - [p.x, p.y][a]).max([p.x, p.y][a] - hi[a]).max(0.0).powi(2)).sum();
            return Some(d.sqrt());
        }
        let i = [0, 1, 2].map(|a| (g[a].floor() as usize).min(self.n[a] - 2));
        let f = [0, 1, 2].map(|a| g[a] - i[a] as f64);
        let at = |dx: usize, dy: usize, dz: usize| {
            self.data[((i[2] + dz) * self.n[1] + i[1] + dy) * self.n[0] + i[0] + dx] as f64
        };
        let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
        let c00 = lerp(at(0, 0, 0), at(1, 0, 0), f[0]);
        let c10 = lerp(at(0, 1, 0), at(1, 1, 0), f[0]);
        let c01 = lerp(at(0, 0, 1), at(1, 0, 1), f[0]);
        let c11 = lerp(at(0, 1, 1), at(1, 1, 1), f[0]);
        Some(lerp(lerp(c00, c10, f[1]), lerp(c01, c11, f[1]), f[2]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::surface::SkinRing;

    /// An elliptical body whose section changes with z, so that caps and neighbouring levels matter.
    fn body() -> BodySurface {
        let n = 72;
        let rings = (0..=12)
            .map(|k| {
                let z = -100.0 + 10.0 * k as f64;
                let radius_mm = (0..n)
                    .map(|i| {
                        let a = std::f64::consts::TAU * i as f64 / n as f64;
                        let (ax, ay) = (140.0 + 2.0 * k as f64, 100.0 - 1.5 * k as f64);
                        1.0 / ((a.cos() / ax).powi(2) + (a.sin() / ay).powi(2)).sqrt()
                    })
                    .collect();
                SkinRing { z, centre: [5.0, -3.0], radius_mm }
            })
            .collect();
        BodySurface { rings, posterior_y_mm: 100.0, anterior_y_mm: -100.0 }
    }

    #[test]
    fn cropping_the_grid_along_z_changes_no_distance_in_the_checked_range() {
        let b = body();
        let full = SkinField::build(&b, 20.0, 3.0, 40.0, 25.0, false).unwrap();
        let cropped = SkinField::build(&b, 20.0, 3.0, 40.0, 25.0, true).unwrap();
        assert!(cropped.n[2] < full.n[2], "{:?} vs {:?}", cropped.n, full.n);
        assert_eq!(cropped.bbox, full.bbox);
        let mut checked = 0;
        for i in 0..=40 {
            for j in 0..=30 {
                for k in 0..=50 {
                    // Inside, near the caps, beyond them (answered up to 25 mm: z in [-145, 65]), and out to
                    // beyond the grid in x and y.
                    let p = Point3::new(-260.0 + 13.0 * i as f64, -190.0 + 12.7 * j as f64, -151.0 + 4.3 * k as f64);
                    let (a, c) = (full.distance(&p), cropped.distance(&p));
                    assert_eq!(a, c, "{p:?}");
                    checked += a.is_some() as usize;
                }
            }
        }
        assert!(checked > 50_000, "{checked} points in the answered range");
        // Inside near the upper cap (z1 + extend = 40 mm) the cap is the nearest skin.
        let d = cropped.distance(&Point3::new(5.0, -3.0, 38.0)).unwrap();
        assert!((d + 2.0).abs() <= cropped.error_bound_mm(), "{d}");
    }

    /// Beyond an end cap, within the reach, the distance is the distance to the cap (an arm part whose axis is
    /// there can touch it); further away, unknown.
    #[test]
    fn beyond_the_caps_the_field_sees_the_cap_within_its_reach() {
        let b = body();
        let f = SkinField::new(&b, 20.0, 3.0, 40.0, 25.0).unwrap();
        // Upper cap at z = 20 + 20 = 40; lower at -100 - 20 = -120; the section's centre is (5, -3).
        for (z, want) in [(50.0, 10.0), (64.0, 24.0), (-130.0, 10.0), (-144.0, 24.0)] {
            let d = f.distance(&Point3::new(5.0, -3.0, z)).unwrap();
            assert!((d - want).abs() <= f.error_bound_mm(), "z {z}: {d} against {want}");
        }
        assert_eq!(f.distance(&Point3::new(5.0, -3.0, 66.0)), None);
        assert_eq!(f.distance(&Point3::new(5.0, -3.0, -146.0)), None);
        // The reach is bounded by the grid's margin less a cell.
        let g = SkinField::new(&b, 20.0, 3.0, 40.0, 100.0).unwrap();
        assert!(g.distance(&Point3::new(5.0, -3.0, 76.0)).is_some());
        assert_eq!(g.distance(&Point3::new(5.0, -3.0, 78.0)), None);
    }
}
