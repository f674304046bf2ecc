//! The image grid every stage shares: a regular 3D grid placed in DICOM patient coordinates (LPS, mm), and the
//! Hounsfield-unit volume that lives on it.
//!
//! Conventions (the invariants the rest of the code relies on):
//! - Voxel `(i, j, k)` is column `i`, row `j`, slice `k`; arrays are `ndarray::Array3` of shape `[nk, nj, ni]`
//!   (C order, so `i` varies fastest in memory, as in NIfTI and in a DICOM frame).
//! - `axes[0]` is the direction of increasing `i` (the first triplet of ImageOrientationPatient), `axes[1]` of
//!   increasing `j` (the second triplet), `axes[2]` of increasing `k` = `axes[0] x axes[1]` (slices are sorted
//!   along the normal), so the grid is always right-handed.
//! - `spacing` is `[di, dj, dk]` in mm: DICOM PixelSpacing is `[row spacing (dj), column spacing (di)]`.
//! - `origin` is the LPS centre of voxel `(0, 0, 0)` (the ImagePositionPatient of the first sorted slice).
//!
//! This module does no I/O and knows nothing of DICOM or NIfTI.

use ndarray::Array3;
use serde::{Deserialize, Serialize};

/// A 3-vector in LPS millimetres.
pub type Vec3 = [f64; 3];

/// Placement of a regular voxel grid in LPS patient space.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Geometry {
    /// `[ni, nj, nk]`: columns, rows, slices.
    pub dims: [usize; 3],
    /// `[di, dj, dk]` in mm.
    pub spacing: Vec3,
    /// LPS centre of voxel (0, 0, 0), mm.
    pub origin: Vec3,
    /// Unit direction of increasing i, j, k (right-handed).
    pub axes: [Vec3; 3],
}

impl Geometry {
    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// True when the grid has no voxel.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Array shape `[nk, nj, ni]`.
    pub fn shape(&self) -> [usize; 3] {
        [self.dims[2], self.dims[1], self.dims[0]]
    }

    /// LPS position (mm) of a continuous voxel index `(i, j, k)`.
    pub fn index_to_lps(&self, idx: Vec3) -> Vec3 {
        let mut p = self.origin;
        for a in 0..3 {
            for c in 0..3 {
                p[c] += idx[a] * self.spacing[a] * self.axes[a][c];
            }
        }
        p
    }

    /// The `[i, j, k]` of the voxel nearest `p`, `None` outside the grid.
    pub fn nearest_index(&self, p: Vec3) -> Option<[usize; 3]> {
        let f = self.lps_to_index(p);
        let mut idx = [0usize; 3];
        for a in 0..3 {
            let r = f[a].round();
            if r < 0.0 || r >= self.dims[a] as f64 {
                return None;
            }
            idx[a] = r as usize;
        }
        Some(idx)
    }

    /// Continuous voxel index of an LPS position (the inverse of [`Geometry::index_to_lps`]; the axes are
    /// orthonormal, so the inverse is a transpose).
    pub fn lps_to_index(&self, p: Vec3) -> Vec3 {
        let d = [p[0] - self.origin[0], p[1] - self.origin[1], p[2] - self.origin[2]];
        let mut idx = [0.0; 3];
        for a in 0..3 {
            idx[a] = (d[0] * self.axes[a][0] + d[1] * self.axes[a][1] + d[2] * self.axes[a][2]) / self.spacing[a];
        }
        idx
    }

    /// The 4x4 voxel-to-LPS affine (row-major), columns scaled by the spacing.
    pub fn affine_lps(&self) -> [[f64; 4]; 4] {
        let mut m = [[0.0; 4]; 4];
        for r in 0..3 {
            for a in 0..3 {
                m[r][a] = self.axes[a][r] * self.spacing[a];
            }
            m[r][3] = self.origin[r];
        }
        m[3][3] = 1.0;
        m
    }

    /// The 4x4 voxel-to-RAS affine that NIfTI stores: LPS with x and y negated.
    pub fn affine_ras(&self) -> [[f64; 4]; 4] {
        let mut m = self.affine_lps();
        for c in 0..4 {
            m[0][c] = -m[0][c];
            m[1][c] = -m[1][c];
        }
        m
    }

    /// Physical extent along each axis in mm (centre of first to centre of last voxel).
    pub fn extent_mm(&self) -> Vec3 {
        [
            (self.dims[0].saturating_sub(1)) as f64 * self.spacing[0],
            (self.dims[1].saturating_sub(1)) as f64 * self.spacing[1],
            (self.dims[2].saturating_sub(1)) as f64 * self.spacing[2],
        ]
    }

    /// Volume of one voxel in mm^3.
    pub fn voxel_volume_mm3(&self) -> f64 {
        self.spacing[0] * self.spacing[1] * self.spacing[2]
    }
}

/// A Hounsfield-unit CT volume on a [`Geometry`].
#[derive(Debug, Clone)]
pub struct Volume {
    pub geometry: Geometry,
    /// HU, shape `[nk, nj, ni]`.
    pub hu: Array3<i16>,
}

impl Volume {
    /// HU at an integer voxel, or `None` outside the grid.
    pub fn get(&self, i: usize, j: usize, k: usize) -> Option<i16> {
        self.hu.get([k, j, i]).copied()
    }
}

/// Cross product.
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// Dot product.
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Euclidean norm.
pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

/// `a - b`.
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// `a + b`.
pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// `a * s`.
pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a / |a|` (the zero vector stays zero: the norm is floored at 1e-12).
pub fn unit(a: Vec3) -> Vec3 {
    let n = norm(a).max(1e-12);
    [a[0] / n, a[1] / n, a[2] / n]
}

/// Distance between two points.
pub fn dist(a: Vec3, b: Vec3) -> f64 {
    norm(sub(a, b))
}

/// The point a fraction `t` of the way from `a` to `b`.
pub fn lerp(a: Vec3, b: Vec3, t: f64) -> Vec3 {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn oblique() -> Geometry {
        // A rotated, anisotropic grid.
        let (c, s) = (0.8f64, 0.6f64);
        let a0 = [c, s, 0.0];
        let a1 = [-s, c, 0.0];
        Geometry {
            dims: [4, 5, 6],
            spacing: [0.7, 0.9, 2.5],
            origin: [10.0, -20.0, 30.0],
            axes: [a0, a1, cross(a0, a1)],
        }
    }

    #[test]
    fn index_round_trip() {
        let g = oblique();
        let idx = [1.25, 3.5, 4.0];
        let back = g.lps_to_index(g.index_to_lps(idx));
        for a in 0..3 {
            assert!((back[a] - idx[a]).abs() < 1e-12);
        }
    }

    #[test]
    fn affine_matches_index_to_lps() {
        let g = oblique();
        let m = g.affine_lps();
        let idx = [2.0, 1.0, 3.0];
        let p = g.index_to_lps(idx);
        for r in 0..3 {
            let q = m[r][0] * idx[0] + m[r][1] * idx[1] + m[r][2] * idx[2] + m[r][3];
            assert!((q - p[r]).abs() < 1e-12);
        }
        let ras = g.affine_ras();
        assert!((ras[0][3] + g.origin[0]).abs() < 1e-12 && (ras[2][3] - g.origin[2]).abs() < 1e-12);
    }
}
