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
/// The slice has enough lung for `NEAR` to be a distance test.
pub const MEASURED: u8 = 64;
/// Within a few mm of the lung in a slice with too little lung for `NEAR` to be measured (the apex, the bases): the
/// bone there lies on the pleura and is rib, never scapula. Shares its bit with the lung search's scratch flag,
/// which [`lungs`] clears before it returns.
pub const CLOSE: u8 = 128;

/// Set `NEAR` on voxels within `radius` mm (in-plane) of the lung in slices whose lung area is at least `frac` of
/// the largest; in the other slices (lung bases, abdomen, neck) every voxel is `NEAR`. This keeps rib growth off the
/// scapulae, which lie on the ribs where the lungs are large, without cutting the low ribs that lie on the liver.
/// In those other slices, voxels within `close` mm of whatever lung the slice has are also `CLOSE` (the scapulae
/// must not take a rib lying on the pleura there, see `ribs::find_objects`).
pub fn near_lung(cls: &mut [u8], d: Dims, di: f64, dj: f64, radius: f64, close: f64, frac: f64) {
    let n = d.slice_len();
    let areas: Vec<usize> = cls.par_chunks(n).map(|c| c.iter().filter(|&&v| v & LUNG != 0).count()).collect();
    let max = areas.iter().copied().max().unwrap_or(0);
    cls.par_chunks_mut(n).zip(areas.par_iter()).for_each(|(c, &a)| {
        let measured = max > 0 && (a as f64) >= frac * max as f64;
        if !measured {
            c.iter_mut().for_each(|v| *v |= NEAR);
            if a == 0 {
                return;
            }
        }
        let radius = if measured { radius } else { close };
        let flag = if measured { NEAR } else { CLOSE };
        // Crop to the lung's bounding box padded by the radius.
        let (mut i0, mut i1, mut j0, mut j1) = (d.ni, 0, d.nj, 0);
        for (p, &v) in c.iter().enumerate() {
            if v & LUNG != 0 {
                let (i, j) = (p % d.ni, p / d.ni);
                i0 = i0.min(i);
                i1 = i1.max(i);
                j0 = j0.min(j);
                j1 = j1.max(j);
            }
        }
        let (pi, pj) = ((radius / di).ceil() as usize + 1, (radius / dj).ceil() as usize + 1);
        let (i0, i1, j0, j1) =
            (i0.saturating_sub(pi), (i1 + pi).min(d.ni - 1), j0.saturating_sub(pj), (j1 + pj).min(d.nj - 1));
        let (w, hgt) = (i1 - i0 + 1, j1 - j0 + 1);
        let mut m = vec![false; w * hgt];
        for y in 0..hgt {
            for x in 0..w {
                m[y * w + x] = c[(j0 + y) * d.ni + i0 + x] & LUNG != 0;
            }
        }
        if measured {
            c.iter_mut().for_each(|v| *v |= MEASURED);
        }
        let dist = morph::edt_2d(&m, w, hgt, di as f32, dj as f32);
        for y in 0..hgt {
            for x in 0..w {
                if (dist[y * w + x] as f64) <= radius {
                    c[(j0 + y) * d.ni + i0 + x] |= flag;
                }
            }
        }
    });
}

/// Body mask per slice into `cls` (sets `BODY`). Computed on a 2x2-subsampled slice when the pixels are finer
/// than 1.2 mm (the outline needs no more than ~2 mm) and written back to every pixel of each block.
pub fn body(hu: &[i16], d: Dims, di: f64, cls: &mut [u8]) {
    let n = d.slice_len();
    let fct = if di < 1.2 { 2 } else { 1 };
    let (ci, cj) = (d.ni.div_ceil(fct), d.nj.div_ceil(fct));
    let r = ((4.0 / (fct as f64 * di)).round() as usize).max(1);
    cls.par_chunks_mut(n).zip(hu.par_chunks(n)).for_each(|(c, h)| {
        // A coarse pixel is "dense" when most of its block is above -400 HU.
        let mut t = vec![false; ci * cj];
        let mut cnt = vec![0usize; ci];
        for (y, trow) in t.chunks_exact_mut(ci).enumerate() {
            // The block's rows inside the slice; each row's pixels counted per block of `fct` columns.
            let rows = fct * y..(fct * y + fct).min(d.nj);
            let nrows = rows.len();
            cnt.fill(0);
            for j in rows {
                for (c, px) in cnt.iter_mut().zip(h[j * d.ni..(j + 1) * d.ni].chunks(fct)) {
                    *c += px.iter().filter(|&&v| v > -400).count();
                }
            }
            for (x, (tv, &c)) in trow.iter_mut().zip(&cnt).enumerate() {
                let tot = nrows * (fct * x + fct).min(d.ni).saturating_sub(fct * x);
                *tv = c * 2 >= tot;
            }
        }
        let opened = morph::square_morph_2d(&morph::square_morph_2d(&t, ci, cj, r, true), ci, cj, r, false);
        let (lab, sizes) = morph::label_2d(&opened, ci, cj, true);
        // A table (or mattress) is wide and flat; in neck slices it can outsize the neck, so it is never the body.
        let mut bb = vec![[usize::MAX, 0, usize::MAX, 0]; sizes.len()];
        for (p, &l) in lab.iter().enumerate() {
            if l != 0 {
                let (x, y) = (p % ci, p / ci);
                let b = &mut bb[l as usize];
                b[0] = b[0].min(x);
                b[1] = b[1].max(x);
                b[2] = b[2].min(y);
                b[3] = b[3].max(y);
            }
        }
        let flat = |l: usize| {
            let (w, h) = (bb[l][1] + 1 - bb[l][0], bb[l][3] + 1 - bb[l][2]);
            w * 2 > ci && h * 10 < w * 3
        };
        let Some((best, &bs)) = sizes.iter().enumerate().skip(1).filter(|(l, _)| !flat(*l)).max_by_key(|(_, &s)| s)
        else {
            return;
        };
        if bs < 50 {
            return;
        }
        let keep: Vec<bool> = lab.iter().map(|&l| l as usize == best).collect();
        let mut m = morph::square_morph_2d(&keep, ci, cj, r, false);
        for (p, v) in m.iter_mut().enumerate() {
            *v = (*v && t[p]) || keep[p];
        }
        // The restoring dilation may reach across a one-pixel gap onto the table top: keep the body's component.
        let (lab2, sizes2) = morph::label_2d(&m, ci, cj, true);
        if let Some((b2, _)) = sizes2.iter().enumerate().skip(1).max_by_key(|(_, &s)| s) {
            for (v, &l) in m.iter_mut().zip(&lab2) {
                *v = l as usize == b2;
            }
        }
        morph::fill_holes_2d(&mut m, ci, cj, usize::MAX);
        for (j, row) in c.chunks_exact_mut(d.ni).enumerate() {
            let mrow = &m[(j / fct) * ci..(j / fct + 1) * ci];
            for (x, px) in row.chunks_mut(fct).enumerate() {
                if mrow[x] {
                    px.iter_mut().for_each(|v| *v |= BODY);
                }
            }
        }
    });
}

/// Lungs: air inside the body in large 3D components (sets `LUNG`). Returns the number of lung voxels.
pub fn lungs(hu: &[i16], d: Dims, voxel_ml: f64, cls: &mut [u8]) -> usize {
    const AIR: u8 = CLOSE;
    cls.par_iter_mut().zip(hu.par_iter()).for_each(|(c, &h)| {
        if *c & BODY != 0 && h < -400 && h > -1500 {
            *c |= AIR;
        }
    });
    let comps = morph::components_3d(cls, d, |c| c & AIR != 0, false);
    // Lungs are litres; bowel gas and small airways are not. Keep the largest and anything a fifth of it.
    let big = comps.first().map_or(0, |c| c.len());
    let kept: Vec<&Vec<u32>> =
        comps.iter().take_while(|c| (c.len() as f64) * voxel_ml >= 30.0 && c.len() * 5 >= big).collect();
    let n: usize = kept.iter().map(|c| c.len()).sum();
    // Each component's voxels are in ascending order: a slice's share is a contiguous stretch of them.
    let sl = d.slice_len();
    cls.par_chunks_mut(sl).enumerate().for_each(|(k, s)| {
        let (lo, hi) = ((k * sl) as u32, ((k + 1) * sl) as u32);
        for c in &kept {
            let (a, b) = (c.partition_point(|&p| p < lo), c.partition_point(|&p| p < hi));
            for &p in &c[a..b] {
                s[(p - lo) as usize] |= LUNG;
            }
        }
    });
    cls.par_iter_mut().for_each(|c| *c &= !AIR);
    n
}

/// Bone by hysteresis inside the body, with marrow filled (sets `BONE`, and `CORE` on the strong voxels). The
/// fill is local: a non-bone pixel with bone within `fill_mm` on all four in-plane axis directions is bone (rib and
/// vertebral marrow of the elderly is fatty and falls below any bone threshold).
pub fn bone(hu: &[i16], d: Dims, di: f64, dj: f64, strong: i16, weak: i16, cls: &mut [u8]) {
    let allowed: Vec<bool> = cls.par_iter().map(|&c| c & BODY != 0).collect();
    let b = morph::hysteresis(hu, d, strong, weak, &allowed);
    drop(allowed);
    let n = d.slice_len();
    let (li, lj) = ((4.0 / di).round() as usize, (4.0 / dj).round() as usize);
    cls.par_chunks_mut(n).zip(b.par_chunks(n)).zip(hu.par_chunks(n)).for_each(|((c, bs), h)| {
        let m: Vec<bool> = bs.iter().map(|&v| v == 1).collect();
        let filled = morph::enclosed_fill_2d(&m, d.ni, d.nj, li, lj);
        for p in 0..n {
            if filled[p] {
                c[p] |= BONE;
                if h[p] >= strong {
                    c[p] |= CORE;
                }
            }
        }
    });
}
