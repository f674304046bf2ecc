//! Intercostal spaces: ICS k between rib k and rib k+1 on each side. The mid-curve pairs the two rib centrelines at
//! equal angle around the chest axis and takes the midpoints, from the sternal (anterior) end of the shorter rib to
//! the posterior angle of the ribs (the most posterior point of each centreline). Where a rib's bony part ends at
//! its costochondral junction, its costal cartilage's centreline stands in for it, so the mid-curve runs
//! on between the cartilages towards the sternum or the costal margin; that continuation stops at the first angle
//! where the two are less than 6 mm apart (the cartilages of the lower ribs meet), where the midpoint is in or next to
//! bone (a rib, cartilage, the sternum) or after a gap of more than 9 degrees. The chest-wall region is the
//! soft tissue on the straight segments between the paired points, thickened by a few mm.
//!
//! Deliberately not done: following the pleura exactly or the muscle layers; the region is a guide, not anatomy.
//! The cartilage centreline is the calcified cartilage's, completed by the uncalcified cartilage grown from the rib's
//! end ([`super::cartilage`]) at the angles the calcification does not cover.

use ndarray::Array3;

use super::IcsInfo;
use crate::labels::{self, Side};
use crate::volume::{Geometry, Vec3};

/// Paired rib points of one ICS: (upper rib point, lower rib point), anterior to posterior.
#[derive(Debug, Clone)]
pub struct IcsPairs {
    pub side: Side,
    pub number: u8,
    pub pairs: Vec<(Vec3, Vec3)>,
}

/// A numbered rib's centreline with the angle (deg) of each point: (side, number, points anterior to posterior).
pub type TaggedRib = (Side, u8, Vec<(f64, Vec3)>);

/// The angle (deg) of the most posterior point of an angle-tagged centreline.
fn posterior_angle(cl: &[(f64, Vec3)]) -> f64 {
    cl.iter().max_by(|a, b| a.1[1].partial_cmp(&b.1[1]).unwrap()).map(|p| p.0).unwrap_or(0.0)
}

/// Is the midpoint `m` inside the body and clear of ribs, cartilage, sternum and other bone by 1 mm in every axis
/// direction? (Lung is allowed: between widely spaced ribs the chord's midpoint lies behind the curved wall; the fit
/// centres the curve in the space.)
fn clear_of_bone(lab: &Array3<u8>, g: &Geometry, m: Vec3) -> bool {
    let (nk, nj, ni) = lab.dim();
    let offs = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
    ];
    offs.iter().all(|o| {
        let idx = g.lps_to_index([m[0] + o[0], m[1] + o[1], m[2] + o[2]]);
        let (i, j, k) = (idx[0].round(), idx[1].round(), idx[2].round());
        if i < 0.0 || j < 0.0 || k < 0.0 || i >= ni as f64 || j >= nj as f64 || k >= nk as f64 {
            return false;
        }
        let l = lab[[k as usize, j as usize, i as usize]];
        matches!(l, labels::BODY | labels::ICS_REGION | labels::LUNG_LEFT | labels::LUNG_RIGHT)
    })
}

/// The centre of the soft-tissue gap between the paired points `p` and `q`: along the segment between them (0.5 mm
/// steps), the clear stretch (no bone label) whose centre lies nearest the midpoint, if at least 4 mm long. The
/// angular centroids of calcified cartilage are rougher than a bony rib's, so the plain midpoint can touch one.
fn gap_centre(lab: &Array3<u8>, g: &Geometry, p: Vec3, q: Vec3) -> Option<Vec3> {
    let len = crate::volume::norm(crate::volume::sub(q, p));
    let n = (len / 0.5).ceil().max(1.0) as usize;
    let at = |s: usize| {
        let f = s as f64 / n as f64;
        [p[0] + f * (q[0] - p[0]), p[1] + f * (q[1] - p[1]), p[2] + f * (q[2] - p[2])]
    };
    let (nk, nj, ni) = lab.dim();
    let clear = |x: Vec3| {
        let idx = g.lps_to_index(x);
        let (i, j, k) = (idx[0].round(), idx[1].round(), idx[2].round());
        i >= 0.0
            && j >= 0.0
            && k >= 0.0
            && i < ni as f64
            && j < nj as f64
            && k < nk as f64
            && matches!(
                lab[[k as usize, j as usize, i as usize]],
                labels::BODY | labels::ICS_REGION | labels::LUNG_LEFT | labels::LUNG_RIGHT
            )
    };
    let mut best: Option<(f64, f64, f64)> = None; // (distance of the run's centre from the midpoint, start, end) in steps
    let mut start = None;
    for s in 0..=n + 1 {
        let c = s <= n && clear(at(s));
        match (c, start) {
            (true, None) => start = Some(s),
            (false, Some(s0)) => {
                let (a, b) = (s0 as f64, (s - 1) as f64);
                let d = (0.5 * (a + b) - 0.5 * n as f64).abs();
                if (b - a) * len / n as f64 >= 4.0 && best.is_none_or(|x| d < x.0) {
                    best = Some((d, a, b));
                }
                start = None;
            }
            _ => {}
        }
    }
    best.map(|(_, a, b)| {
        let f = 0.5 * (a + b) / n as f64;
        [p[0] + f * (q[0] - p[0]), p[1] + f * (q[1] - p[1]), p[2] + f * (q[2] - p[2])]
    })
}

/// Mid-curves of every ICS whose two ribs are both numbered. `ribs` holds (side, number, bony centreline tagged
/// with angle, ordered anterior to posterior); `cartilage` the same for the costal cartilage in front of a rib's
/// costochondral junction (ribs without one are absent). `lab` (the label map on `g`) is used to keep the
/// continuation between the cartilages in soft tissue.
pub fn mid_curves(
    ribs: &[TaggedRib],
    cartilage: &[TaggedRib],
    lab: &Array3<u8>,
    g: &Geometry,
    trace: bool,
) -> (Vec<IcsInfo>, Vec<IcsPairs>) {
    let mut out = Vec::new();
    let mut pairs_out = Vec::new();
    let cart = |side: Side, n: u8| cartilage.iter().find(|r| r.0 == side && r.1 == n).map(|r| &r.2[..]).unwrap_or(&[]);
    let at = |cl: &[(f64, Vec3)], t: f64| cl.iter().find(|(u, _)| (u - t).abs() < 1.0).map(|p| p.1);
    for side in Side::BOTH {
        for k in 1..=11u8 {
            let a = ribs.iter().find(|r| r.0 == side && r.1 == k);
            let b = ribs.iter().find(|r| r.0 == side && r.1 == k + 1);
            let (Some(a), Some(b)) = (a, b) else { continue };
            let lo = posterior_angle(&a.2).max(posterior_angle(&b.2));
            let mut mid = Vec::new();
            let mut pairs = Vec::new();
            for (t, p) in &a.2 {
                if *t < lo {
                    continue;
                }
                if let Some(q) = at(&b.2, *t) {
                    mid.push([(p[0] + q[0]) / 2.0, (p[1] + q[1]) / 2.0, (p[2] + q[2]) / 2.0]);
                    pairs.push((*p, q));
                }
            }
            // Continue in front of the bony pairs where either rib goes on as cartilage (the other bony or cartilage).
            if let Some(&front) = pairs.first() {
                let (ca, cb) = (cart(side, k), cart(side, k + 1));
                let t0 = a.2.iter().find(|(_, p)| *p == front.0).map(|x| x.0).unwrap_or(f64::INFINITY);
                let mut angles: Vec<f64> =
                    ca.iter().chain(cb).chain(a.2.iter()).chain(b.2.iter()).map(|x| x.0).filter(|&t| t > t0).collect();
                angles.sort_by(|x, y| x.total_cmp(y));
                angles.dedup_by(|x, y| (*x - *y).abs() < 1.0);
                let (mut ext, mut ext_pairs, mut last) = (Vec::new(), Vec::new(), t0);
                for t in angles {
                    let p = at(&a.2, t).or_else(|| at(ca, t));
                    let q = at(&b.2, t).or_else(|| at(cb, t));
                    let (Some(p), Some(q)) = (p, q) else { continue };
                    let m = gap_centre(lab, g, p, q);
                    if t - last > 9.0
                        || crate::volume::norm(crate::volume::sub(p, q)) < 6.0
                        || !m.is_some_and(|m| clear_of_bone(lab, g, m))
                    {
                        if trace {
                            eprintln!(
                                "{} ICS {k}: continuation stops at {t:.1} deg (last {last:.1}): gap {:.1} mm, centre {m:.0?}, p {p:.0?} q {q:.0?}",
                                side.name(),
                                crate::volume::norm(crate::volume::sub(p, q)),
                            );
                        }
                        break;
                    }
                    ext.extend(m);
                    ext_pairs.push((p, q));
                    last = t;
                }
                ext.reverse();
                ext_pairs.reverse();
                ext.append(&mut mid);
                ext_pairs.append(&mut pairs);
                mid = ext;
                pairs = ext_pairs;
            }
            if mid.len() >= 2 {
                out.push(IcsInfo {
                    side,
                    number: k,
                    mid_curve: mid,
                    numbering_confidence: 1.0,
                    numbering_note: String::new(),
                });
                pairs_out.push(IcsPairs { side, number: k, pairs });
            }
        }
    }
    (out, pairs_out)
}

/// Paint `labels::ICS_REGION` on soft-tissue (`labels::BODY`) voxels between each pair of rib points, leaving 4 mm
/// at each rib, thickened by +-2 mm.
pub fn paint_regions(lab: &mut Array3<u8>, g: &Geometry, ics: &[IcsPairs]) {
    let (nk, nj, ni) = lab.dim();
    let step = g.spacing[0].min(g.spacing[1]).min(g.spacing[2]) * 0.7;
    for s in ics {
        for (p, q) in &s.pairs {
            let d = crate::volume::sub(*q, *p);
            let len = crate::volume::norm(d);
            if len < 10.0 {
                continue;
            }
            let n = (len / step).ceil() as usize;
            for t in 0..=n {
                let s_mm = len * t as f64 / n as f64;
                if s_mm < 4.0 || s_mm > len - 4.0 {
                    continue;
                }
                let c = [p[0] + d[0] * s_mm / len, p[1] + d[1] * s_mm / len, p[2] + d[2] * s_mm / len];
                for dx in [-2.0, 0.0, 2.0] {
                    for dy in [-2.0, 0.0, 2.0] {
                        let idx = g.lps_to_index([c[0] + dx, c[1] + dy, c[2]]);
                        let (i, j, k) = (idx[0].round(), idx[1].round(), idx[2].round());
                        if i < 0.0 || j < 0.0 || k < 0.0 || i >= ni as f64 || j >= nj as f64 || k >= nk as f64 {
                            continue;
                        }
                        let v = &mut lab[[k as usize, j as usize, i as usize]];
                        if *v == labels::BODY {
                            *v = labels::ICS_REGION;
                        }
                    }
                }
            }
        }
    }
}
