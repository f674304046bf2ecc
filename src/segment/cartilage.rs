//! Uncalcified costal cartilage: the soft continuation of each numbered rib from its anterior (sternal) end to the
//! sternum or to the cartilage above, which no bone threshold sees.
//!
//! Hyaline cartilage is denser than the muscle and fat around it: on the whole-body series it reads 90-150 HU
//! against 30-70 HU for the pectoral and intercostal muscles, once the HU is averaged over a 3x3 patch in the slice
//! (low-dose noise). So each numbered rib's cartilage is grown, by shortest path (Dijkstra in mm), from the rib's
//! anterior end into soft tissue whose 3x3 mean lies in [`CARTILAGE_HU`], passing through the calcified cartilage
//! already labelled (label 117) but never into bone, lung, or the mediastinum (the lungs' per-slice convex hull). The
//! growth is held to where costal cartilage can be: no more than [`MAX_PATH_MM`] from the rib's end along the
//! path, not more than 10 mm lateral of the end or behind it, from 25 mm below to 70 mm above it (the lower
//! cartilages climb to the one above). The ribs grow together, so where two cartilages meet each voxel goes to the
//! nearer rib. A rib whose growth exceeds [`MAX_ML`] has leaked (into the liver under the costal margin, or along an
//! enhanced vessel on a contrast scan): none of it is kept, and the stage warns.
//!
//! Deliberately not done: cartilage not connected to a numbered rib's end (a fractured or resected rib), and telling
//! the cartilage from a contrast-enhanced internal mammary artery that touches it (that is left to the size cap).

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};

use rayon::prelude::*;

use super::morph::Dims;
use super::ribs::{self, Axis, Frame};
use super::spine::SpineTrace;
use crate::labels::{self, Side};
use crate::volume::Vec3;

/// Accepted range of the 3x3 in-slice mean HU of uncalcified cartilage.
pub const CARTILAGE_HU: (f64, f64) = (90.0, 400.0);
/// Lowest HU of a cartilage voxel itself: the 3x3 mean of a muscle voxel beside the cartilage can pass
/// [`CARTILAGE_HU`], its own value does not.
pub const MIN_VOXEL_HU: f64 = 60.0;
/// Longest path from the rib's end, mm (the 7th costal cartilage is about 12 cm long).
pub const MAX_PATH_MM: f64 = 140.0;
/// Largest cartilage volume per rib, ml.
pub const MAX_ML: f64 = 15.0;

/// One numbered rib's anterior end, where its cartilage starts.
#[derive(Debug, Clone)]
pub struct RibEnd {
    pub side: Side,
    pub number: u8,
    /// The rib's label value in the map.
    pub label: u8,
    /// The anterior-most point of the bony centreline, LPS mm.
    pub end: Vec3,
}

/// What was grown for one rib.
#[derive(Debug, Clone)]
pub struct Grown {
    pub side: Side,
    pub number: u8,
    /// Voxels newly labelled costal cartilage.
    pub voxels: usize,
    /// Volume of those voxels, ml.
    pub ml: f64,
    /// Angle-tagged centroids of the cartilage reached (new and already labelled), anterior to posterior, for the ICS
    /// mid-curves (see [`ribs::theta`]).
    pub centreline: Vec<(f64, Vec3)>,
    /// The growth exceeded [`MAX_ML`] and was dropped.
    pub leaked: bool,
}

/// The lungs' per-slice convex hull in (i, j), from the label map.
fn lung_hulls(lab: &[u8], d: Dims) -> Vec<Vec<[f64; 2]>> {
    let n = d.slice_len();
    lab.par_chunks(n).map(|s| crate::hull::row_extent_hull(s, d.ni, labels::is_lung)).collect()
}

/// A cheap hash of voxel indices for the growth's sparse map (SipHash's resistance to chosen keys buys nothing here;
/// the map's iteration order is never used: what it holds is sorted before use).
#[derive(Debug, Default, Clone, Copy)]
struct VoxelHasher(u64);

impl std::hash::Hasher for VoxelHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(8) ^ b as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }
    fn write_u32(&mut self, x: u32) {
        let h = (x as u64 ^ self.0).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        self.0 = h ^ (h >> 29);
    }
}

type VoxelMap<V> = HashMap<u32, V, std::hash::BuildHasherDefault<VoxelHasher>>;

/// Grow the uncalcified cartilage of every rib in `ends` and label it [`labels::COSTAL_CARTILAGE`] in `lab`.
pub fn grow(hu: &[i16], lab: &mut [u8], f: &Frame, sp: &SpineTrace, axis: &Axis, ends: &[RibEnd]) -> Vec<Grown> {
    let d = f.d;
    let hulls = lung_hulls(lab, d);
    let z_of = |k: usize| f.lps(0.0, 0.0, k as f64)[2];
    let mean3 = |i: usize, j: usize, k: usize| -> f64 {
        let (mut s, mut c) = (0.0, 0.0);
        for b in j.saturating_sub(1)..=(j + 1).min(d.nj - 1) {
            for a in i.saturating_sub(1)..=(i + 1).min(d.ni - 1) {
                s += hu[d.idx(a, b, k)] as f64;
                c += 1.0;
            }
        }
        s / c
    };
    // Per rib: the end's lateral offset, posterior offset and height; the seeds are its rib voxels within 8 mm of
    // the end.
    struct Src {
        dx: f64,
        dp: f64,
        z: f64,
    }
    let mut src: Vec<Src> = Vec::new();
    // Per reached voxel: (path length in mm, 1 + index into `ends`). Sparse: the growth reaches a few hundred
    // thousand voxels of a volume of tens of millions (dense arrays would add 5 bytes per voxel to the stage's peak).
    let mut reached: VoxelMap<(f32, u8)> = VoxelMap::default();
    let mut heap: BinaryHeap<(Reverse<u32>, u32)> = BinaryHeap::new();
    let step = [f.di, f.dj, f.dk.abs()];
    for (e_i, e) in ends.iter().enumerate() {
        let c = f.geom.lps_to_index(e.end);
        let (ci, cj, ck) = (c[0].round(), c[1].round(), c[2].round());
        let k_c = ck.clamp(0.0, (d.nk - 1) as f64) as usize;
        let i_c = ci.clamp(0.0, (d.ni - 1) as f64) as usize;
        let j_c = cj.clamp(0.0, (d.nj - 1) as f64) as usize;
        src.push(Src { dx: f.dx(sp, i_c, k_c).abs(), dp: f.dp(sp, j_c, k_c), z: z_of(k_c) });
        let r = [8.0 / f.di, 8.0 / f.dj, 8.0 / f.dk.abs()];
        let lo = |x: f64, r: f64| (x - r).floor().max(0.0) as usize;
        let hi = |x: f64, r: f64, n: usize| ((x + r).ceil() as usize).min(n - 1);
        for k in lo(ck, r[2])..=hi(ck, r[2], d.nk) {
            for j in lo(cj, r[1])..=hi(cj, r[1], d.nj) {
                for i in lo(ci, r[0])..=hi(ci, r[0], d.ni) {
                    let q = d.idx(i, j, k);
                    if lab[q] != e.label {
                        continue;
                    }
                    let p = f.lps(i as f64, j as f64, k as f64);
                    if crate::volume::norm(crate::volume::sub(p, e.end)) <= 8.0 && !reached.contains_key(&(q as u32)) {
                        reached.insert(q as u32, (0.0, (e_i + 1) as u8));
                        heap.push((Reverse(0), q as u32));
                    }
                }
            }
        }
    }
    let vox_ml = f.di * f.dj * f.dk.abs() / 1000.0;
    let cap = (MAX_ML / vox_ml) as usize;
    let mut new_count = vec![0usize; ends.len()];
    let mut leaked = vec![false; ends.len()];
    while let Some((Reverse(dq), q)) = heap.pop() {
        let dqf = dq as f32 / 100.0;
        let (dcur, own) = reached[&q];
        if dqf > dcur {
            continue;
        }
        let o = own as usize - 1;
        if leaked[o] {
            continue;
        }
        let (i, j, k) = d.ijk(q as usize);
        let nb = [
            (i.wrapping_sub(1), j, k, 0),
            (i + 1, j, k, 0),
            (i, j.wrapping_sub(1), k, 1),
            (i, j + 1, k, 1),
            (i, j, k.wrapping_sub(1), 2),
            (i, j, k + 1, 2),
        ];
        for (a, b, c, ax) in nb {
            if a >= d.ni || b >= d.nj || c >= d.nk {
                continue;
            }
            let r = d.idx(a, b, c);
            let nd = dqf + step[ax] as f32;
            let prev = reached.get(&(r as u32)).copied();
            if prev.is_some_and(|p| nd >= p.0) || nd as f64 > MAX_PATH_MM {
                continue;
            }
            let l = lab[r];
            let soft = l == labels::BODY;
            if !(soft || l == labels::COSTAL_CARTILAGE) {
                continue;
            }
            let s = &src[o];
            let z = z_of(c);
            if f.dx(sp, a, c).abs() > s.dx + 10.0 || f.dp(sp, b, c) > s.dp + 10.0 || z < s.z - 25.0 || z > s.z + 70.0 {
                continue;
            }
            if soft {
                let m = mean3(a, b, c);
                if (hu[r] as f64) < MIN_VOXEL_HU || m < CARTILAGE_HU.0 || m > CARTILAGE_HU.1 {
                    continue;
                }
            }
            if crate::hull::inside_hull(&hulls[c], [a as f64, b as f64]) {
                continue;
            }
            if soft {
                match prev {
                    None => {
                        new_count[o] += 1;
                        if new_count[o] > cap {
                            leaked[o] = true;
                        }
                    }
                    // Taken over from a farther rib.
                    Some((_, p)) if p as usize - 1 != o => {
                        let p = p as usize - 1;
                        new_count[p] = new_count[p].saturating_sub(1);
                        new_count[o] += 1;
                    }
                    _ => {}
                }
            }
            reached.insert(r as u32, (nd, (o + 1) as u8));
            heap.push((Reverse((nd * 100.0) as u32), r as u32));
        }
    }
    // Label and describe what each rib kept.
    let nb = 60;
    let mut bins = vec![vec![(0usize, [0.0f64; 3]); nb + 1]; ends.len()];
    let mut kept = vec![0usize; ends.len()];
    let mut order: Vec<(u32, u8)> = reached.iter().filter(|(_, v)| v.0 > 0.0).map(|(&q, v)| (q, v.1)).collect();
    order.sort_unstable();
    for (q, own) in order {
        let q = q as usize;
        let o = own as usize - 1;
        if leaked[o] {
            continue;
        }
        if lab[q] == labels::BODY {
            lab[q] = labels::COSTAL_CARTILAGE;
            kept[o] += 1;
        }
        let (i, j, k) = d.ijk(q);
        let t = ribs::theta(f, sp, axis, i, j, k);
        let b = &mut bins[o][((t / 3.0) as usize).min(nb)];
        b.0 += 1;
        b.1[0] += i as f64;
        b.1[1] += j as f64;
        b.1[2] += k as f64;
    }
    let min_bin = (8.0 / (vox_ml * 1000.0)).ceil() as usize;
    ends.iter()
        .enumerate()
        .map(|(o, e)| {
            let centreline: Vec<(f64, Vec3)> = if leaked[o] {
                Vec::new()
            } else {
                (0..=nb)
                    .rev()
                    .filter(|&b| bins[o][b].0 >= min_bin)
                    .map(|b| {
                        let (c, s) = bins[o][b];
                        let c = c as f64;
                        ((b as f64 + 0.5) * 3.0, f.lps(s[0] / c, s[1] / c, s[2] / c))
                    })
                    .collect()
            };
            Grown {
                side: e.side,
                number: e.number,
                voxels: kept[o],
                ml: kept[o] as f64 * vox_ml,
                centreline,
                leaked: leaked[o],
            }
        })
        .collect()
}
