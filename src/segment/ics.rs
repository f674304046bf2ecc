//! Intercostal spaces: ICS k between rib k and rib k+1 on each side. The mid-curve pairs the two rib centrelines at
//! equal angle around the chest axis and takes the midpoints, from the sternal (anterior) end of the shorter rib to
//! the posterior angle of the ribs (the most posterior point of each centreline). The chest-wall region is the soft
//! tissue on the straight segments between the paired rib points, thickened by a few mm.
//!
//! Deliberately not done: following the pleura exactly or the muscle layers; the region is a guide, not anatomy.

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

/// Mid-curves of every ICS whose two ribs are both numbered. `ribs` holds (side, number, centreline tagged with
/// angle, ordered anterior to posterior).
pub fn mid_curves(ribs: &[TaggedRib]) -> (Vec<IcsInfo>, Vec<IcsPairs>) {
    let mut out = Vec::new();
    let mut pairs_out = Vec::new();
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
                if let Some((_, q)) = b.2.iter().find(|(u, _)| (u - t).abs() < 1.0) {
                    mid.push([(p[0] + q[0]) / 2.0, (p[1] + q[1]) / 2.0, (p[2] + q[2]) / 2.0]);
                    pairs.push((*p, *q));
                }
            }
            if mid.len() >= 2 {
                out.push(IcsInfo { side, number: k, mid_curve: mid });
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
            let d = [q[0] - p[0], q[1] - p[1], q[2] - p[2]];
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
