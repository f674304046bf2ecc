//! Body, lungs and bone masks. Body: HU > -400 per axial slice, a small opening to cut the table, blankets and
//! wires off, the largest component, holes filled. Lungs: air (< -400 HU) inside the body, large 3D components,
//! split left/right later by the spine midline. Bone: hysteresis (strong core grown into a weaker rim) inside the
//! body, with small in-slice holes (fatty marrow) filled.
//!
//! Deliberately not done here: organ segmentation, lobe split, airway removal (the trachea stays in the lung mask).

use rayon::prelude::*;

use super::morph::{self, Dims};

/// Bit flags of the working class mask.
pub const BODY: u8 = 1;
pub const LUNG: u8 = 2;
pub const BONE: u8 = 4;
/// Inside the spine zone (set by the spine module).
pub const ZONE: u8 = 8;
/// Strong bone core (>= the strong threshold).
pub const CORE: u8 = 16;
/// Close enough to the lung to be rib (or the slice has too little lung to tell).
pub const NEAR: u8 = 32;

/// Set `NEAR` on voxels within `radius` mm (in-plane) of the lung in slices whose lung area is at least `frac` of
/// the largest; in the other slices (lung bases, abdomen, neck) every voxel is `NEAR`. This keeps rib growth off the
/// scapulae, which lie on the ribs where the lungs are large, without cutting the low ribs that lie on the liver.
pub fn near_lung(cls: &mut [u8], d: Dims, di: f64, dj: f64, radius: f64, frac: f64) {
    let n = d.slice_len();
    let areas: Vec<usize> = cls.par_chunks(n).map(|c| c.iter().filter(|&&v| v & LUNG != 0).count()).collect();
    let max = areas.iter().copied().max().unwrap_or(0);
    cls.par_chunks_mut(n).zip(areas.par_iter()).for_each(|(c, &a)| {
        if max == 0 || (a as f64) < frac * max as f64 {
            c.iter_mut().for_each(|v| *v |= NEAR);
            return;
        }
        let m: Vec<bool> = c.iter().map(|&v| v & LUNG != 0).collect();
        let dist = morph::edt_2d(&m, d.ni, d.nj, di as f32, dj as f32);
        for (v, &dd) in c.iter_mut().zip(&dist) {
            if (dd as f64) <= radius {
                *v |= NEAR;
            }
        }
    });
}

/// Body mask per slice into `cls` (sets `BODY`).
pub fn body(hu: &[i16], d: Dims, di: f64, cls: &mut [u8]) {
    let n = d.slice_len();
    let r = ((3.0 / di).round() as usize).max(1);
    cls.par_chunks_mut(n).zip(hu.par_chunks(n)).for_each(|(c, h)| {
        let t: Vec<bool> = h.iter().map(|&v| v > -400).collect();
        let opened = morph::square_morph_2d(&morph::square_morph_2d(&t, d.ni, d.nj, r, true), d.ni, d.nj, r, false);
        let (lab, sizes) = morph::label_2d(&opened, d.ni, d.nj, true);
        let Some((best, &bs)) = sizes.iter().enumerate().skip(1).max_by_key(|(_, &s)| s) else { return };
        if bs < 200 {
            return;
        }
        let keep: Vec<bool> = lab.iter().map(|&l| l as usize == best).collect();
        let mut m = morph::square_morph_2d(&keep, d.ni, d.nj, r + 1, false);
        for (p, v) in m.iter_mut().enumerate() {
            *v = (*v && t[p]) || keep[p];
        }
        morph::fill_holes_2d(&mut m, d.ni, d.nj, usize::MAX);
        for (p, v) in m.iter().enumerate() {
            if *v {
                c[p] |= BODY;
            }
        }
    });
}

/// Lungs: air inside the body in large 3D components (sets `LUNG`). Returns the number of lung voxels.
pub fn lungs(hu: &[i16], d: Dims, voxel_ml: f64, cls: &mut [u8]) -> usize {
    const AIR: u8 = 128;
    cls.par_iter_mut().zip(hu.par_iter()).for_each(|(c, &h)| {
        if *c & BODY != 0 && h < -400 && h > -1500 {
            *c |= AIR;
        }
    });
    let comps = morph::components_3d(cls, d, |c| c & AIR != 0, false);
    let mut n = 0;
    if let Some(first) = comps.first() {
        let big = first.len();
        for c in &comps {
            // Lungs are litres; bowel gas and small airways are not. Keep the largest and anything a fifth of it.
            if (c.len() as f64) * voxel_ml < 30.0 || c.len() * 5 < big {
                break;
            }
            n += c.len();
            for &p in c {
                cls[p as usize] |= LUNG;
            }
        }
    }
    cls.par_iter_mut().for_each(|c| *c &= !AIR);
    n
}

/// Bone by hysteresis inside the body, small holes per slice filled (sets `BONE`, and `CORE` on the strong voxels).
pub fn bone(hu: &[i16], d: Dims, di: f64, dj: f64, strong: i16, weak: i16, cls: &mut [u8]) {
    let allowed: Vec<bool> = cls.par_iter().map(|&c| c & BODY != 0).collect();
    let b = morph::hysteresis(hu, d, strong, weak, &allowed);
    drop(allowed);
    let n = d.slice_len();
    let max_hole = (100.0 / (di * dj)).round() as usize;
    cls.par_chunks_mut(n).zip(b.par_chunks(n)).zip(hu.par_chunks(n)).for_each(|((c, bs), h)| {
        let mut m: Vec<bool> = bs.iter().map(|&v| v == 1).collect();
        morph::fill_holes_2d(&mut m, d.ni, d.nj, max_hole);
        for p in 0..n {
            if m[p] {
                c[p] |= BONE;
                if h[p] >= strong {
                    c[p] |= CORE;
                }
            }
        }
    });
}
