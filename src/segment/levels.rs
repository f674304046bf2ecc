//! Vertebral levels along the traced spine, for an independent check of the rib numbers. Two landmarks mark the
//! levels: the intervertebral foramina ([`find_foramina`], used first), where the bone beside the spinal canal's front
//! half (the pedicles) drops out between two vertebrae, and the intervertebral discs ([`find`], the fallback when no
//! foramen pattern stands out), the dips or end-plate excursions of the mean HU in a small box inside the vertebral
//! body. Levels a spacing apart are kept, a missing one (a gap of 1.6 spacings or more) is filled in, and every
//! height gets a continuous level coordinate: level `n` (counted from the top of the levels found) at `n`, linear in
//! between. A rib head then sits at a level; rib k attaches to vertebra `floor(level + 0.4)`, the vertebra under the
//! disc at (or just above) its head (ribs 2-9 articulate across a disc, ribs 1, 10-12 high on their own body).
//!
//! The foramina come first because they are 10-15 mm tall: on the whole-body series (5 mm slices every 2.5 mm) the
//! disc profile lost two upper thoracic discs, so the rib heads there sat 0.6-0.75 levels apart, while every
//! foramen from T2/T3 to T12/L1 stands out (found spacings 15-32.5 mm, growing down the spine as they should).
//!
//! Deliberately not done: naming vertebrae (T1, L1: the top of the field is not known to be C7/T1), sacral or
//! cervical level detection, fused or collapsed vertebrae (a missing level is filled in from the spacing, a collapsed
//! body is not recognised).

use rayon::prelude::*;

use super::ribs::Frame;
use super::spine::SpineTrace;

/// Which landmark of the intervertebral level was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Marker {
    /// The intervertebral foramina (gaps between consecutive pedicles), see [`find_foramina`].
    Foramina,
    /// The intervertebral discs in the vertebral bodies' HU profile, see [`find`].
    Discs,
}

impl Marker {
    pub fn name(self) -> &'static str {
        match self {
            Marker::Foramina => "intervertebral foramina",
            Marker::Discs => "discs",
        }
    }
}

/// The intervertebral levels found along the spine (discs, or the foramina beside them).
#[derive(Debug, Clone)]
pub struct Levels {
    /// LPS z of each level, mm, top to bottom; `filled[n]` when level n was not seen but inferred from the spacing.
    pub disc_z: Vec<f64>,
    pub filled: Vec<bool>,
    /// Median level-to-level spacing, mm.
    pub spacing: f64,
    pub marker: Marker,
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
    let lv = discs_from_profile(&z, &det, dz);
    if debug {
        if let Some(l) = &lv {
            eprintln!("levels: discs {:?} filled {:?} spacing {:.1}", l.disc_z, l.filled, l.spacing);
        }
    }
    lv
}

/// Row (fractional j) `dp` mm behind the vertebral body's front edge in slice `k`.
fn row(f: &Frame, sp: &SpineTrace, k: usize, dp: f64) -> f64 {
    sp.ya[k] + dp / f.dj * f.sy
}

/// Columns from `a` to `b` mm (lateral, either order) of the midline in slice `k`: the first column and the last
/// (below the first when the range holds none).
fn cols(f: &Frame, sp: &SpineTrace, k: usize, a: f64, b: f64) -> (usize, isize) {
    let (c0, c1) = (sp.xs[k] + a / f.di, sp.xs[k] + b / f.di);
    (c0.min(c1).ceil().max(0.0) as usize, (c0.max(c1).floor() as isize).min(f.d.ni as isize - 1))
}

/// The spinal canal per slice: its front and back (mm behind the vertebral body's front edge, as [`Frame::dp`]),
/// `None` where none is found. The canal is the first run of at least 6 mm with mean HU below 120 along the midline
/// (|dx| <= 3 mm), starting 12-80 mm behind the vertebral body's front edge; its front and back are median-filtered
/// over +-10 mm of z (a disc in front of the canal, or a lamina gap behind it, must not move it), which also gives a
/// canal to the slices where none is seen (between two laminae the midline is soft for more than 80 mm).
pub fn canal(hu: &[i16], f: &Frame, sp: &SpineTrace) -> Vec<Option<(f64, f64)>> {
    let d = f.d;
    let nk = d.nk;
    let canal: Vec<Option<(f64, f64)>> = (0..nk)
        .into_par_iter()
        .map(|k| {
            if !sp.found[k] {
                return None;
            }
            let (lo, hi) = cols(f, sp, k, -3.0, 3.0);
            if hi < lo as isize {
                return None;
            }
            let need = (6.0 / f.dj).ceil() as usize;
            let (mut run, mut start) = (0usize, None);
            let steps = (80.0 / f.dj) as usize;
            for s in (12.0 / f.dj) as usize..steps {
                let j = row(f, sp, k, s as f64 * f.dj).round();
                if j < 0.0 || j >= d.nj as f64 {
                    break;
                }
                let j = j as usize;
                let m =
                    (lo..=hi as usize).map(|i| hu[d.idx(i, j, k)] as f64).sum::<f64>() / (hi as usize + 1 - lo) as f64;
                if m < 120.0 {
                    run += 1;
                } else {
                    if let Some(st) = start {
                        return Some((st as f64 * f.dj, s as f64 * f.dj));
                    }
                    run = 0;
                }
                if run >= need && start.is_none() {
                    start = Some(s + 1 - run);
                }
            }
            None
        })
        .collect();
    // Median filter of the canal's front and back over +-10 mm.
    let w = (10.0 / f.dk.abs().max(0.1)).round() as usize;
    let med = |k: usize, pick: fn(&(f64, f64)) -> f64| -> Option<f64> {
        let mut v: Vec<f64> = canal[k.saturating_sub(w)..(k + w + 1).min(nk)].iter().flatten().map(pick).collect();
        if v.len() < 3 {
            return None;
        }
        v.sort_by(|a, b| a.total_cmp(b));
        Some(v[v.len() / 2])
    };
    (0..nk).map(|k| Some((med(k, |c| c.0)?, med(k, |c| c.1)?)).filter(|c| c.1 > c.0)).collect()
}

/// Bone fraction beside the spinal canal ([`canal`]) per slice, for [`find_foramina`]: `NaN` where no canal is found.
/// The pedicles lie beside the canal's front half: the profile is the fraction of voxels >= 180 HU in the boxes 7-15
/// mm either side of the midline, from 15 % to 60 % of the canal's depth.
pub fn pedicle_profile(hu: &[i16], f: &Frame, sp: &SpineTrace, canal: &[Option<(f64, f64)>]) -> Vec<f64> {
    let d = f.d;
    let nk = d.nk;
    (0..nk)
        .into_par_iter()
        .map(|k| {
            let Some((front, back)) = canal[k] else { return f64::NAN };
            let (r0, r1) = (row(f, sp, k, front + 0.15 * (back - front)), row(f, sp, k, front + 0.6 * (back - front)));
            let (j0, j1) = (r0.min(r1).ceil().max(0.0) as usize, (r0.max(r1).floor() as usize).min(d.nj - 1));
            let (mut bone, mut all) = (0usize, 0usize);
            for (a, b) in [(-15.0, -7.0), (7.0, 15.0)] {
                let (lo, hi) = cols(f, sp, k, a, b);
                for j in j0..=j1 {
                    for i in lo..=hi.max(0) as usize {
                        if (i as isize) <= hi {
                            all += 1;
                            bone += (hu[d.idx(i, j, k)] >= 180) as usize;
                        }
                    }
                }
            }
            if all < 10 {
                f64::NAN
            } else {
                bone as f64 / all as f64
            }
        })
        .collect()
}

/// The intervertebral foramina between the heights `zr` (LPS z, mm, low to high); `None` when fewer than four stand
/// out.
///
/// A vertebra's pedicles flank the canal over the upper part of its height; between two vertebrae, behind the disc,
/// the intervertebral foramen leaves the canal's side open. The pedicles are 10-15 mm tall and the foramina as tall,
/// so the signal survives thick slices that blur a 4 mm disc away: on the whole-body series (5 mm slices every 2.5
/// mm) the disc profile of [`find`] missed two upper thoracic discs and put three ribs' heads less than a level apart,
/// while the pedicle profile falls from 0.6-0.8 to 0.03-0.2 at every foramen from T1/T2 to L1/L2. The rib heads of
/// ribs 2-9 sit on the disc, a few mm below the foramen's middle; ribs 1 and 10-12 on their own body, below.
pub fn find_foramina(
    hu: &[i16],
    f: &Frame,
    sp: &SpineTrace,
    canal: &[Option<(f64, f64)>],
    zr: (f64, f64),
    debug: bool,
) -> Option<Levels> {
    let prof = pedicle_profile(hu, f, sp, canal);
    let mut order: Vec<(f64, usize)> =
        (0..f.d.nk).map(|k| (f.lps(0.0, 0.0, k as f64)[2], k)).filter(|(z, _)| *z >= zr.0 && *z <= zr.1).collect();
    order.sort_by(|a, b| b.0.total_cmp(&a.0));
    let z: Vec<f64> = order.iter().map(|o| o.0).collect();
    let p: Vec<f64> = order.iter().map(|o| prof[o.1]).collect();
    if debug {
        for (zz, pp) in z.iter().zip(&p) {
            eprintln!("levels: z {zz:.1} pedicle bone {pp:.2}");
        }
    }
    let lv = foramina_from_profile(&z, &p, f.dk.abs().max(0.1));
    if debug {
        if let Some(l) = &lv {
            eprintln!("levels: foramina {:?} filled {:?} spacing {:.1}", l.disc_z, l.filled, l.spacing);
        }
    }
    lv
}

/// The foramina from a pedicle profile `p` (bone fraction, top to bottom, at heights `z`, `dz` mm apart).
///
/// The profile is smoothed over +-2.5 mm (triangular weights). A foramen is a local minimum (over +-3 mm) whose
/// flanking maxima, each the highest value before the profile falls below the minimum again or 25 mm away, both
/// stand at least 0.2 above it, and which is at most half the lower of them (a dip inside a pedicle, where a rib's
/// neck or a thin cortex lowers the fraction, is neither). Of two foramina closer than 10 mm the deeper is kept. A gap
/// of at least 1.6 times the local spacing (the median of up to two gaps either side) gets evenly spaced inferred
/// levels: the vertebrae grow from about 15 mm at T1 to 30 mm at L1, so one spacing for the whole spine will not do.
pub fn foramina_from_profile(z: &[f64], p: &[f64], dz: f64) -> Option<Levels> {
    let n = z.len();
    let e = triangular_mean(p, (2.5 / dz).round() as usize, |x| x);
    let r = ((3.0 / dz).round() as usize).max(1);
    let reach = (25.0 / dz).round() as usize;
    // (height, smoothed value) of each foramen; a flat-bottomed minimum is taken at the middle of its flat run.
    let mut mins: Vec<(f64, f64)> = Vec::new();
    let mut k = 0;
    while k < n {
        if !e[k].is_finite() || (k..(k + r + 1).min(n)).chain(k.saturating_sub(r)..k).any(|q| e[q] < e[k]) {
            k += 1;
            continue;
        }
        let mut b = k;
        while b + 1 < n && (e[b + 1] - e[k]).abs() < 1e-9 {
            b += 1;
        }
        // Flanking maxima: walk out until the profile falls below the minimum, a gap, or 25 mm.
        let flank = |from: usize, dir: isize| -> f64 {
            let mut m = f64::NEG_INFINITY;
            for s in 1..=reach as isize {
                let q = from as isize + dir * s;
                if q < 0 || q >= n as isize || !e[q as usize].is_finite() || e[q as usize] < e[k] {
                    break;
                }
                m = m.max(e[q as usize]);
            }
            m
        };
        let low = flank(k, -1).min(flank(b, 1));
        if low - e[k] >= 0.2 && e[k] <= 0.5 * low {
            mins.push((0.5 * (z[k] + z[b]), e[k]));
        }
        k = b + 1;
    }
    // Two dips close together are one foramen: keep the deeper.
    let mut kept: Vec<(f64, f64)> = Vec::new();
    for m in mins {
        match kept.last_mut() {
            Some(l) if (l.0 - m.0).abs() < 10.0 => {
                if m.1 < l.1 {
                    *l = m;
                }
            }
            _ => kept.push(m),
        }
    }
    if kept.len() < 4 {
        return None;
    }
    let zs: Vec<f64> = kept.iter().map(|m| m.0).collect();
    let gaps: Vec<f64> = zs.windows(2).map(|w| w[0] - w[1]).collect();
    let median = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    let spacing = median(&mut gaps.clone());
    let (disc_z, filled) = fill_gaps(&zs, |g_i| {
        let mut near: Vec<f64> =
            (g_i.saturating_sub(2)..(g_i + 3).min(gaps.len())).filter(|&x| x != g_i).map(|x| gaps[x]).collect();
        if near.is_empty() {
            spacing
        } else {
            median(&mut near)
        }
    });
    Some(Levels { disc_z, filled, spacing, marker: Marker::Foramina })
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
    // Triangular weights, so that a flat-topped excursion peaks at its centre.
    let e = triangular_mean(det, (2.5 / dz).round() as usize, |x| x.max(0.0));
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
    let (disc_z, filled) = fill_gaps(&zs, |_| spacing);
    Some(Levels { disc_z, filled, spacing, marker: Marker::Discs })
}

/// Mean of `f(v)` over +-`h` samples with triangular weights, skipping non-finite samples (`NaN` where `v` is).
fn triangular_mean(v: &[f64], h: usize, f: impl Fn(f64) -> f64) -> Vec<f64> {
    let n = v.len();
    (0..n)
        .map(|k| {
            if !v[k].is_finite() {
                return f64::NAN;
            }
            let (mut s, mut w) = (0.0, 0.0);
            for q in k.saturating_sub(h)..(k + h + 1).min(n) {
                if v[q].is_finite() {
                    let wq = (h + 1 - q.abs_diff(k)) as f64;
                    s += wq * f(v[q]);
                    w += wq;
                }
            }
            s / w
        })
        .collect()
}

/// The levels `zs` (top to bottom) with evenly spaced inferred ones in every gap of at least 1.6 times the spacing
/// `local(gap index)` there; returns the heights and, per height, whether it was inferred.
fn fill_gaps(zs: &[f64], local: impl Fn(usize) -> f64) -> (Vec<f64>, Vec<bool>) {
    let mut disc_z = vec![zs[0]];
    let mut filled = vec![false];
    for (g_i, w) in zs.windows(2).enumerate() {
        let (g, sp) = (w[0] - w[1], local(g_i));
        let m = if g >= 1.6 * sp { (g / sp).round().max(2.0) as usize } else { 1 };
        for s in 1..m {
            disc_z.push(w[0] - g * s as f64 / m as f64);
            filled.push(true);
        }
        disc_z.push(w[1]);
        filled.push(false);
    }
    (disc_z, filled)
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

    #[test]
    fn foramina_are_the_deep_gaps_between_pedicles_and_a_missing_one_is_filled_in() {
        // 1 mm slices from z = 0 down; vertebrae growing from 16 to 30 mm (as from T1 to L1), each with pedicles
        // (bone fraction 0.7) over its upper 60 % and a foramen (0.05) below; one foramen is hidden (the pedicles
        // run on through it), and each pedicle has a shallow dip (0.45: a rib's neck) that is no foramen.
        let mut tops = vec![-5.0];
        for n in 0..12 {
            let h = 16.0 + 14.0 * n as f64 / 11.0;
            tops.push(tops[n] - h);
        }
        let z: Vec<f64> = (0..240).map(|k| -(k as f64)).collect();
        let hidden = 6;
        let p: Vec<f64> = z
            .iter()
            .map(|&zz| {
                let Some(n) = (0..12).find(|&n| zz <= tops[n] && zz > tops[n + 1]) else { return 0.7 };
                let h = tops[n] - tops[n + 1];
                let r = (tops[n] - zz) / h;
                if r < 0.6 {
                    if (r - 0.3).abs() < 0.05 {
                        0.45
                    } else {
                        0.7
                    }
                } else if n == hidden {
                    0.7
                } else {
                    0.05
                }
            })
            .collect();
        let l = foramina_from_profile(&z, &p, 1.0).expect("levels");
        assert_eq!(l.marker, Marker::Foramina);
        // Foramen of vertebra n at 80 % of its height.
        let truth: Vec<f64> =
            (0..12).filter(|&n| tops[n + 1] > -239.0).map(|n| tops[n] - 0.8 * (tops[n] - tops[n + 1])).collect();
        assert_eq!(l.disc_z.len(), truth.len(), "{:?} vs {truth:?}", l.disc_z);
        for (n, (a, b)) in l.disc_z.iter().zip(&truth).enumerate() {
            let tol = if l.filled[n] { 4.0 } else { 1.5 };
            assert!((a - b).abs() <= tol, "foramen {n}: {a} vs {b}");
            assert_eq!(l.filled[n], n == hidden, "foramen {n} filled {}", l.filled[n]);
        }
        // A flat profile has none; pedicles everywhere with shallow dips have none.
        assert!(foramina_from_profile(&z, &vec![0.7; z.len()], 1.0).is_none());
        let shallow: Vec<f64> = p.iter().map(|&v| if v < 0.1 { 0.5 } else { v }).collect();
        assert!(foramina_from_profile(&z, &shallow, 1.0).is_none());
    }
}
