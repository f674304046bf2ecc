//! Vertebral levels along the traced spine, for an independent check of the rib numbers: the mean HU of a small
//! box inside the vertebral body (just behind its anterior edge, on the midline) is profiled slice by slice, and the
//! intervertebral discs are the clear dips of that profile (soft disc between the denser bodies and end plates).
//! Discs a spacing apart are kept, a missing one (a gap of two spacings) is filled in, and every height gets a
//! continuous level coordinate: disc `n` (counted from the top of the traced spine) at `n`, linear in between. A rib
//! head then sits at a level; rib k attaches to vertebra `floor(level + 0.4)`, the vertebra under the disc at (or
//! just above) its head (ribs 2-9 articulate across a disc, ribs 1, 10-12 high on their own body).
//!
//! Deliberately not done: naming vertebrae (T1, L1: the top of the field is not known to be C7/T1), sacral or
//! cervical level detection, fused or collapsed vertebrae (a missing dip is filled in from the spacing, a collapsed
//! body is not recognised).

use super::ribs::Frame;
use super::spine::SpineTrace;

/// The discs found along the spine.
#[derive(Debug, Clone)]
pub struct Levels {
    /// LPS z of each disc, mm, top to bottom; `filled[n]` when disc n was not seen but inferred from the spacing.
    pub disc_z: Vec<f64>,
    pub filled: Vec<bool>,
    /// Median disc-to-disc spacing, mm.
    pub spacing: f64,
}

impl Levels {
    /// Continuous level coordinate of height `z` (disc n at n), or `None` outside the discs found (more than half a
    /// spacing above the first or below the last).
    pub fn coord(&self, z: f64) -> Option<f64> {
        let d = &self.disc_z;
        let n = d.len();
        if n < 2 {
            return None;
        }
        if z >= d[0] {
            let c = -(z - d[0]) / (d[0] - d[1]);
            return (c >= -0.6).then_some(c);
        }
        for i in 0..n - 1 {
            if z <= d[i] && z >= d[i + 1] {
                return Some(i as f64 + (d[i] - z) / (d[i] - d[i + 1]));
            }
        }
        let c = (n - 1) as f64 + (d[n - 1] - z) / (d[n - 2] - d[n - 1]);
        (c <= (n - 1) as f64 + 1.0).then_some(c)
    }
}

/// The vertebra a rib head at level coordinate `c` attaches to (see the module doc).
pub fn vertebra_of(c: f64) -> i32 {
    (c + 0.4).floor() as i32
}

/// Profile the vertebral bodies between the heights `zr` (LPS z, mm, low to high) and find the discs; `None` when
/// fewer than four discs stand out.
pub fn find(hu: &[i16], f: &Frame, sp: &SpineTrace, zr: (f64, f64), debug: bool) -> Option<Levels> {
    let d = f.d;
    let nk = d.nk;
    // Mean HU in |dx| <= 6 mm, 4..14 mm behind the anterior edge of the body.
    let prof: Vec<f64> = (0..nk)
        .map(|k| {
            if !sp.found[k] {
                return f64::NAN;
            }
            let (mut s, mut n) = (0.0, 0usize);
            let i0 = (sp.xs[k] - 6.0 / f.di).ceil().max(0.0) as usize;
            let i1 = ((sp.xs[k] + 6.0 / f.di).floor() as isize).min(d.ni as isize - 1);
            for j in 0..d.nj {
                let dp = f.dp(sp, j, k);
                if !(4.0..=14.0).contains(&dp) {
                    continue;
                }
                for i in i0..=i1.max(0) as usize {
                    if i < d.ni {
                        s += hu[d.idx(i, j, k)] as f64;
                        n += 1;
                    }
                }
            }
            if n < 10 {
                f64::NAN
            } else {
                s / n as f64
            }
        })
        .collect();
    // Slices ordered top to bottom.
    let mut order: Vec<(f64, usize)> =
        (0..nk).map(|k| (f.lps(0.0, 0.0, k as f64)[2], k)).filter(|(z, _)| *z >= zr.0 && *z <= zr.1).collect();
    order.sort_by(|a, b| b.0.total_cmp(&a.0));
    let z: Vec<f64> = order.iter().map(|o| o.0).collect();
    let p: Vec<f64> = order.iter().map(|o| prof[o.1]).collect();
    let dz = f.dk.abs().max(0.1);
    // Detrend: subtract the running median over +-20 mm.
    let w = (20.0 / dz).round() as usize;
    let det: Vec<f64> = (0..p.len())
        .map(|k| {
            if !p[k].is_finite() {
                return f64::NAN;
            }
            let mut v: Vec<f64> =
                p[k.saturating_sub(w)..(k + w + 1).min(p.len())].iter().copied().filter(|x| x.is_finite()).collect();
            v.sort_by(|a, b| a.total_cmp(b));
            p[k] - v[v.len() / 2]
        })
        .collect();
    if debug {
        for k in 0..p.len() {
            eprintln!("levels: z {:.1} hu {:.0} det {:.0}", z[k], p[k], det[k]);
        }
    }
    discs_from_profile(&z, &det, dz)
}

/// The discs from a detrended vertebral-body profile `det` (HU, top to bottom, at heights `z`, `dz` mm apart).
///
/// On the real series the disc levels stand out as excursions above the body's own level (sclerotic end plates on
/// either side of a thin or calcified disc, blurred together by thick slices), while the cancellous bodies between
/// are flat, so the disc signal is the positive part of `det` averaged over +-2.5 mm (triangular weights). The
/// spacing is the lag (14-34 mm) that maximises the profile's autocorrelation; discs are the strongest maxima (>= 20
/// HU), each suppressing +-0.6 spacings; a gap of 1.6 spacings or more gets evenly spaced inferred discs. (The
/// phantom's discs are plain dips between uniform bodies: there the maxima are the body centres, half a level off,
/// which the cross-check does not mind: it compares level differences.)
pub fn discs_from_profile(z: &[f64], det: &[f64], dz: f64) -> Option<Levels> {
    let n = z.len();
    let h = (2.5 / dz).round() as usize;
    // Triangular weights, so that a flat-topped excursion peaks at its centre.
    let e: Vec<f64> = (0..n)
        .map(|k| {
            if !det[k].is_finite() {
                return f64::NAN;
            }
            let (mut s, mut w) = (0.0, 0.0);
            for q in k.saturating_sub(h)..(k + h + 1).min(n) {
                if det[q].is_finite() {
                    let wq = (h + 1 - q.abs_diff(k)) as f64;
                    s += wq * det[q].max(0.0);
                    w += wq;
                }
            }
            s / w
        })
        .collect();
    // Spacing from the autocorrelation of the detrended profile.
    let (lo, hi) = ((14.0 / dz).floor() as usize, (34.0 / dz).ceil() as usize);
    let mut best = (f64::NEG_INFINITY, 0usize);
    for lag in lo.max(1)..=hi.min(n.saturating_sub(1)) {
        let (mut s, mut m) = (0.0, 0usize);
        for k in 0..n - lag {
            if det[k].is_finite() && det[k + lag].is_finite() {
                s += det[k] * det[k + lag];
                m += 1;
            }
        }
        if m >= 10 && s / m as f64 > best.0 {
            best = (s / m as f64, lag);
        }
    }
    if best.1 == 0 {
        return None;
    }
    let spacing0 = best.1 as f64 * dz;
    let supp = ((0.6 * spacing0) / dz).round() as usize;
    let mut taken = vec![false; n];
    let mut peaks: Vec<usize> = Vec::new();
    let mut idx: Vec<usize> = (0..n).filter(|&k| e[k].is_finite() && e[k] >= 20.0).collect();
    idx.sort_by(|a, b| e[*b].total_cmp(&e[*a]).then(a.cmp(b)));
    for k in idx {
        if taken[k] {
            continue;
        }
        peaks.push(k);
        for t in taken.iter_mut().take((k + supp + 1).min(n)).skip(k.saturating_sub(supp)) {
            *t = true;
        }
    }
    peaks.sort_unstable();
    if peaks.len() < 4 {
        return None;
    }
    let zs: Vec<f64> = peaks.iter().map(|&k| z[k]).collect();
    let mut gaps: Vec<f64> = zs.windows(2).map(|w| w[0] - w[1]).collect();
    gaps.sort_by(|a, b| a.total_cmp(b));
    let spacing = gaps[gaps.len() / 2];
    let mut disc_z = vec![zs[0]];
    let mut filled = vec![false];
    for w in zs.windows(2) {
        let g = w[0] - w[1];
        let m = if g >= 1.6 * spacing { (g / spacing).round().max(2.0) as usize } else { 1 };
        for s in 1..m {
            disc_z.push(w[0] - g * s as f64 / m as f64);
            filled.push(true);
        }
        disc_z.push(w[1]);
        filled.push(false);
    }
    Some(Levels { disc_z, filled, spacing })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn discs_are_the_periodic_excursions_and_a_missing_one_is_filled_in() {
        // 1 mm slices from z = 0 down; bodies flat at 0, end-plate excursions of 80 HU every 22 mm from z = -10,
        // except the one at -98 (a missing dip: inferred from the spacing).
        let z: Vec<f64> = (0..260).map(|k| -(k as f64)).collect();
        let det: Vec<f64> = z
            .iter()
            .map(|&zz| {
                let r = (-10.0 - zz).rem_euclid(22.0);
                let near = !(2.0..=20.0).contains(&r);
                if near && (zz + 98.0).abs() > 4.0 && zz < -5.0 {
                    80.0
                } else {
                    -5.0
                }
            })
            .collect();
        let l = discs_from_profile(&z, &det, 1.0).expect("levels");
        assert!((l.spacing - 22.0).abs() < 1.5, "spacing {}", l.spacing);
        assert!((l.disc_z[0] + 10.0).abs() < 1.5, "first disc {}", l.disc_z[0]);
        let i = l.disc_z.iter().position(|&d| (d + 98.0).abs() < 3.0).expect("filled disc");
        assert!(l.filled[i]);
        assert_eq!(l.filled.iter().filter(|&&f| f).count(), 1);
        // A head on disc 2 and one a quarter level below disc 3.
        assert_eq!(vertebra_of(l.coord(-54.0).unwrap()), 2);
        assert_eq!(vertebra_of(l.coord(-81.5).unwrap()), 3);
        // A flat profile has no discs.
        assert!(discs_from_profile(&z, &vec![0.0; z.len()], 1.0).is_none());
    }
}
