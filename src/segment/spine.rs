//! The vertebral column traced slice by slice: in each axial slice, the largest bone blob in a midline band
//! behind the body centre gives the spine's left-right position and the anterior edge of the vertebral body; both are
//! median-filtered along z (discs and gaps are bridged) and interpolated where a slice shows no spine.
//!
//! Deliberately not done: per-vertebra separation and level naming (the spine gets one label).

use rayon::prelude::*;

use super::morph::{self, Dims};
use super::tissue::{BODY, BONE};

/// Per-slice spine position in (fractional) voxel indices.
#[derive(Debug, Clone)]
pub struct SpineTrace {
    /// Column index of the spine midline.
    pub xs: Vec<f64>,
    /// Row index of the anterior edge of the vertebral body.
    pub ya: Vec<f64>,
    /// Whether the slice had a spine blob of its own (before interpolation).
    pub found: Vec<bool>,
}

/// Trace the spine. `sy` is +1 when row index increases posteriorly.
pub fn trace(cls: &[u8], d: Dims, di: f64, dj: f64, dk: f64, sy: f64) -> Option<SpineTrace> {
    let n = d.slice_len();
    let per: Vec<Option<(f64, f64)>> = cls
        .par_chunks(n)
        .map(|c| {
            // Body centroid.
            // Row by row (no division per voxel), in index order.
            let (mut sx, mut syy, mut cnt) = (0.0, 0.0, 0usize);
            for (j, row) in c.chunks_exact(d.ni).enumerate() {
                for (i, &v) in row.iter().enumerate() {
                    if v & BODY != 0 {
                        sx += i as f64;
                        syy += j as f64;
                        cnt += 1;
                    }
                }
            }
            if cnt < 100 {
                return None;
            }
            let (xc, yc) = (sx / cnt as f64, syy / cnt as f64);
            let mut band = vec![false; n];
            for (j, row) in c.chunks_exact(d.ni).enumerate() {
                if (j as f64 - yc) * dj * sy <= -30.0 {
                    continue;
                }
                // Only columns within 30 mm of the centroid can be in the band (with a column to spare).
                let r = (30.0 / di).ceil() + 1.0;
                let lo = (xc - r).floor().max(0.0) as usize;
                let hi = ((xc + r).ceil().max(0.0) as usize).min(d.ni - 1);
                for i in lo..=hi {
                    band[j * d.ni + i] = row[i] & BONE != 0 && ((i as f64 - xc) * di).abs() < 30.0;
                }
            }
            let (lab, sizes) = morph::label_2d(&band, d.ni, d.nj, true);
            let (best, &bs) = sizes.iter().enumerate().skip(1).max_by_key(|(_, &s)| s)?;
            if (bs as f64) * di * dj < 60.0 {
                return None;
            }
            let (mut sxx, mut ant) = (0.0, f64::INFINITY);
            for (p, &l) in lab.iter().enumerate() {
                if l as usize == best {
                    sxx += (p % d.ni) as f64;
                    let j = (p / d.ni) as f64;
                    ant = ant.min(j * sy);
                }
            }
            Some((sxx / bs as f64, ant * sy))
        })
        .collect();
    let found: Vec<bool> = per.iter().map(|p| p.is_some()).collect();
    if found.iter().filter(|&&f| f).count() < 3 {
        return None;
    }
    let w = ((12.0 / dk).round() as usize).max(1);
    let med = |vals: &[Option<f64>]| -> Vec<f64> {
        let mut out = vec![f64::NAN; vals.len()];
        for k in 0..vals.len() {
            let lo = k.saturating_sub(w);
            let hi = (k + w + 1).min(vals.len());
            let mut v: Vec<f64> = vals[lo..hi].iter().flatten().copied().collect();
            if v.len() * 3 >= hi - lo || (v.len() >= 2 && vals[k].is_some()) {
                v.sort_by(|a, b| a.partial_cmp(b).unwrap());
                out[k] = v[v.len() / 2];
            }
        }
        // Fill gaps by linear interpolation / nearest at the ends.
        let known: Vec<usize> = (0..out.len()).filter(|&k| out[k].is_finite()).collect();
        if known.is_empty() {
            return out;
        }
        for k in 0..out.len() {
            if out[k].is_finite() {
                continue;
            }
            let after = known.iter().copied().find(|&q| q > k);
            let before = known.iter().rev().copied().find(|&q| q < k);
            out[k] = match (before, after) {
                (Some(a), Some(b)) => out[a] + (out[b] - out[a]) * (k - a) as f64 / (b - a) as f64,
                (Some(a), None) => out[a],
                (None, Some(b)) => out[b],
                _ => unreachable!(),
            };
        }
        out
    };
    let xs = med(&per.iter().map(|p| p.map(|q| q.0)).collect::<Vec<_>>());
    // The anterior edge: a low percentile over the window would follow the vertebral bodies rather than the arches
    // seen at disc levels; the median of the window with +-12 mm covers about one body.
    let ya = med(&per.iter().map(|p| p.map(|q| q.1)).collect::<Vec<_>>());
    Some(SpineTrace { xs, ya, found })
}
