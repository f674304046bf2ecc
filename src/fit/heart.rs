//! The heart from a CT without a heart label (non-contrast scans included): the soft-tissue mass between the lungs,
//! above the diaphragm, with the great vessels and the oesophagus cut off.
//!
//! The estimate works on a grid of about [`CELL_MM`] cells (whole voxels per cell, so the cells stay aligned with
//! the volume), where each cell holds the mean HU of its non-lung, non-bone voxels (noise falls by the square root
//! of the 10-20 voxels a cell holds):
//!
//! 1. **Candidates**: cells of soft tissue (mean -20..400 HU; fat and air excluded, contrast-filled blood included)
//!    that are neither lung nor bone, inside the convex hull of the lung cells of their slice and in front of the
//!    vertebral bodies.
//! 2. **Split from the organs under the diaphragm**: the heart rests on the diaphragm, and on a non-contrast CT
//!    nothing but a thin fat line (often not even that) tells it from the liver, the stomach or the spleen. Each of
//!    them is a thick blob and the contact between them is a neck, so the candidates are split by the depth of each
//!    cell (its distance to the nearest non-candidate): a persistence-based watershed of the depth
//!    ([`PERSISTENCE_MM`]). The heart is the part with the most cells between the two lungs (lung on both sides in
//!    their row) and without lung above them in their column; the liver and the spleen lie under the lung bases.
//!    (A diaphragm height taken from the lowest lung cell of each column fails: the upper lobes lie over the rim of
//!    the heart, and that floor cut the heart in two on the phantom and on the chest series.)
//! 3. **Ball opening** of radius [`BALL_MM`] (the union of all balls of that radius inside the candidates, computed
//!    exactly with two distance transforms): removes the oesophagus, the descending aorta, the superior vena cava,
//!    the pulmonary arteries and thin bridges to the chest wall or the upper abdomen, and keeps the chambers, which are
//!    wider than the ball.
//! 4. **Largest 6-connected part**, then the **great-vessel cut**: walking up from its largest cross-section, the
//!    heart ends below the first slice whose cross-section falls under [`VESSEL_CUT`] of the largest (what remains
//!    above it is the ascending aorta and the pulmonary trunk, which the ball can pass through).
//! 5. **Back to voxels**: the voxels of the heart cells that are soft tissue themselves (-30..400 HU, not lung or
//!    bone), so the fat in the grooves (where the coronary arteries run) stays outside the heart. (Taking one cell
//!    more around the heart added the pericardium over the epicardial fat: 410 instead of 332 ml on the chest
//!    series, and a smoother anterior outline.)
//!
//! Deliberately not done: chambers, valves, the pericardium, or any atlas or learned shape; the result is a rough
//! solid for placing the LAD, and the fit stage says where it came from. Slices are taken in the volume's order
//! (k from inferior to superior, j from anterior to posterior), as the ingest stage writes them.

use rayon::prelude::*;

use super::Grid;
use crate::edt::edt_sq;
use crate::hull::{convex_hull, inside_hull};
use crate::labels;

/// Target cell size, mm.
pub const CELL_MM: f64 = 2.0;
/// Ball radius of the opening, mm.
pub const BALL_MM: f64 = 15.0;
/// Persistence threshold of the split, mm: a blob stays apart from its neighbour when its depth rises at least this
/// much above the neck between them.
pub const PERSISTENCE_MM: f64 = 8.0;
/// The great-vessel cut: fraction of the largest cross-section.
pub const VESSEL_CUT: f64 = 0.25;

fn is_bone(l: u8) -> bool {
    labels::rib_of_label(l).is_some()
        || l == labels::COSTAL_CARTILAGE
        || l == labels::STERNUM
        || labels::is_spine(l)
        || l == labels::CLAVICLE_LEFT
        || l == labels::CLAVICLE_RIGHT
        || l == labels::SCAPULA_LEFT
        || l == labels::SCAPULA_RIGHT
}

/// One slab of cells: lung, bone and spine flags and mean HU.
type Slab = (Vec<bool>, Vec<bool>, Vec<bool>, Vec<f32>);

/// The coarse grid: per cell, lung, bone and spine flags and the mean HU of the other voxels.
struct Cells {
    /// Cells per axis; in z only those from `k0` on (see [`Cells::new`]).
    n: [usize; 3],
    /// The first cell slice held: the grid is cut in z to the lungs' extent plus one cell slice either side.
    k0: usize,
    f: [usize; 3],
    size: [f64; 3],
    lung: Vec<bool>,
    bone: Vec<bool>,
    spine: Vec<bool>,
    hu: Vec<f32>,
}

impl Cells {
    fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.n[1] + j) * self.n[0] + i
    }

    fn new(grid: &Grid) -> Cells {
        let g = grid.g;
        let [ni, nj, nk] = g.dims;
        let f: [usize; 3] = std::array::from_fn(|a| ((CELL_MM / g.spacing[a]).round() as usize).max(1));
        // Only the cell slices that hold lung, and one either side, can matter: every candidate lies inside a slice's
        // lung hull, and one slice of non-candidate cells on each side keeps the distance transforms exact. On the
        // whole-body series (shoulders to thighs, 2x2x1 voxels per cell) this is 113 of 269 slices.
        let has_lung: Vec<bool> = (0..nk)
            .into_par_iter()
            .map(|k| (0..nj).any(|j| (0..ni).any(|i| labels::is_lung(grid.labels[[k, j, i]]))))
            .collect();
        let nz_all = nk.div_ceil(f[2]);
        let (k_lo, k_hi) = match (has_lung.iter().position(|&x| x), has_lung.iter().rposition(|&x| x)) {
            (Some(a), Some(b)) => ((a / f[2]).saturating_sub(1), (b / f[2] + 2).min(nz_all)),
            _ => (0, nz_all),
        };
        let n = [ni.div_ceil(f[0]), nj.div_ceil(f[1]), k_hi - k_lo];
        let size = std::array::from_fn(|a| f[a] as f64 * g.spacing[a]);
        let plane = n[0] * n[1];
        let slabs: Vec<Slab> = (k_lo..k_hi)
            .into_par_iter()
            .map(|ck| {
                let mut lung_n = vec![0u32; plane];
                let mut bone_n = vec![0u32; plane];
                let mut spine_n = vec![0u32; plane];
                let mut all_n = vec![0u32; plane];
                let mut sum = vec![0f64; plane];
                let mut soft_n = vec![0u32; plane];
                for k in ck * f[2]..((ck + 1) * f[2]).min(nk) {
                    for j in 0..nj {
                        let row = (j / f[1]) * n[0];
                        for i in 0..ni {
                            let c = row + i / f[0];
                            let l = grid.labels[[k, j, i]];
                            all_n[c] += 1;
                            if labels::is_lung(l) {
                                lung_n[c] += 1;
                            } else if is_bone(l) {
                                bone_n[c] += 1;
                                if labels::is_spine(l) {
                                    spine_n[c] += 1;
                                }
                            } else {
                                sum[c] += grid.hu[[k, j, i]] as f64;
                                soft_n[c] += 1;
                            }
                        }
                    }
                }
                let lung = (0..plane).map(|c| 2 * lung_n[c] > all_n[c]).collect();
                let bone = (0..plane).map(|c| 4 * bone_n[c] > all_n[c]).collect();
                let spine = (0..plane).map(|c| 4 * spine_n[c] > all_n[c]).collect();
                let hu = (0..plane)
                    .map(|c| if soft_n[c] > 0 { (sum[c] / soft_n[c] as f64) as f32 } else { -1000.0 })
                    .collect();
                (lung, bone, spine, hu)
            })
            .collect();
        let mut cells = Cells { n, k0: k_lo, f, size, lung: vec![], bone: vec![], spine: vec![], hu: vec![] };
        for (l, b, s, h) in slabs {
            cells.lung.extend(l);
            cells.bone.extend(b);
            cells.spine.extend(s);
            cells.hu.extend(h);
        }
        cells
    }
}

/// Per slice, the cells inside the hull of its lung cells, as a row-wise span test.
fn hull_mask(c: &Cells, ck: usize) -> Option<Vec<bool>> {
    let [nx, ny, _] = c.n;
    let pts: Vec<[f64; 2]> = (0..ny)
        .flat_map(|j| (0..nx).map(move |i| (i, j)))
        .filter(|&(i, j)| c.lung[c.idx(i, j, ck)])
        .map(|(i, j)| [i as f64, j as f64])
        .collect();
    if pts.len() < 20 {
        return None;
    }
    let h = convex_hull(&pts);
    Some((0..nx * ny).map(|q| inside_hull(&h, [(q % nx) as f64, (q / nx) as f64])).collect())
}

/// Persistence-based split of a mask by its depth (distance to the outside, mm): cells are taken from the deepest
/// down and joined to the part of their deepest neighbour (6-connected); where two parts meet, the one whose peak
/// rises less than `h` above the meeting depth is merged into the other (topological persistence, as in ToMATo, or a
/// watershed of the distance map whose markers are its `h`-maxima). Touching blobs whose neck is narrower than
/// both of them by at least `h` stay apart. Returns the part (a root cell index) of every cell, `usize::MAX`
/// outside the mask.
fn persistence_split(mask: &[bool], depth: &[f32], n: [usize; 3], h: f32) -> Vec<usize> {
    let [nx, ny, nz] = n;
    let mut order: Vec<usize> = (0..mask.len()).filter(|&q| mask[q]).collect();
    order.sort_by(|&a, &b| depth[b].total_cmp(&depth[a]).then(a.cmp(&b)));
    let mut parent: Vec<usize> = vec![usize::MAX; mask.len()];
    let mut peak: Vec<f32> = vec![0.0; mask.len()];
    fn find(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }
    for &q in &order {
        let (i, j, k) = (q % nx, (q / nx) % ny, q / (nx * ny));
        let mut nb = [usize::MAX; 6];
        if i > 0 {
            nb[0] = q - 1;
        }
        if i + 1 < nx {
            nb[1] = q + 1;
        }
        if j > 0 {
            nb[2] = q - nx;
        }
        if j + 1 < ny {
            nb[3] = q + nx;
        }
        if k > 0 {
            nb[4] = q - nx * ny;
        }
        if k + 1 < nz {
            nb[5] = q + nx * ny;
        }
        let mut roots: Vec<usize> = Vec::with_capacity(6);
        for r in nb {
            if r != usize::MAX && parent[r] != usize::MAX {
                let root = find(&mut parent, r);
                if !roots.contains(&root) {
                    roots.push(root);
                }
            }
        }
        let v = depth[q];
        let Some(&best) = roots.iter().max_by(|&&a, &&b| peak[a].total_cmp(&peak[b]).then(b.cmp(&a))) else {
            parent[q] = q;
            peak[q] = v;
            continue;
        };
        parent[q] = best;
        for &r in &roots {
            if r != best && peak[r] - v < h {
                parent[r] = best;
            }
        }
    }
    (0..mask.len()).map(|q| if mask[q] { find(&mut parent, q) } else { usize::MAX }).collect()
}

/// The part that is the heart: the one with the most cells that lie between the two lungs (lung cells on both sides
/// in their row of their slice) and have no lung above them in their column (the mediastinum, not the rim of an
/// organ under a lung base). Parts under 50 ml are not considered.
fn choose_heart_part(c: &Cells, parts: &[usize]) -> Option<usize> {
    let [nx, ny, nz] = c.n;
    let plane = nx * ny;
    let mut lung_above = vec![false; c.lung.len()];
    for q in 0..plane {
        let mut seen = false;
        for k in (0..nz).rev() {
            lung_above[k * plane + q] = seen;
            seen |= c.lung[k * plane + q];
        }
    }
    let mut score: std::collections::HashMap<usize, (usize, usize)> = std::collections::HashMap::new();
    for k in 0..nz {
        for j in 0..ny {
            let row = (k * ny + j) * nx;
            let first = (0..nx).find(|&i| c.lung[row + i]);
            let last = (0..nx).rev().find(|&i| c.lung[row + i]);
            for i in 0..nx {
                let q = row + i;
                if parts[q] == usize::MAX {
                    continue;
                }
                let e = score.entry(parts[q]).or_insert((0, 0));
                e.1 += 1;
                let between = matches!((first, last), (Some(a), Some(b)) if a < i && i < b);
                if between && !lung_above[q] {
                    e.0 += 1;
                }
            }
        }
    }
    let cell_ml = c.size.iter().product::<f64>() / 1000.0;
    score
        .into_iter()
        .filter(|(_, (_, all))| *all as f64 * cell_ml >= 50.0)
        .max_by_key(|(r, (good, _))| (*good, std::cmp::Reverse(*r)))
        .filter(|(_, (good, _))| *good > 0)
        .map(|(r, _)| r)
}

/// 6-connected components of a cell mask; the largest one's cells.
fn largest_component(mask: &[bool], n: [usize; 3]) -> Vec<usize> {
    let [nx, ny, nz] = n;
    let mut seen = vec![false; mask.len()];
    let mut best: Vec<usize> = Vec::new();
    for start in 0..mask.len() {
        if !mask[start] || seen[start] {
            continue;
        }
        let mut comp = vec![start];
        seen[start] = true;
        let mut head = 0;
        while head < comp.len() {
            let q = comp[head];
            head += 1;
            let (i, j, k) = (q % nx, (q / nx) % ny, q / (nx * ny));
            let mut push = |r: usize| {
                if mask[r] && !seen[r] {
                    seen[r] = true;
                    comp.push(r);
                }
            };
            if i > 0 {
                push(q - 1);
            }
            if i + 1 < nx {
                push(q + 1);
            }
            if j > 0 {
                push(q - nx);
            }
            if j + 1 < ny {
                push(q + nx);
            }
            if k > 0 {
                push(q - nx * ny);
            }
            if k + 1 < nz {
                push(q + nx * ny);
            }
        }
        if comp.len() > best.len() {
            best = comp;
        }
    }
    best
}

/// Opening of a cell mask by a ball of `radius` mm (exact, with two distance transforms).
pub(crate) fn ball_opening(mask: &[bool], n: [usize; 3], size: [f64; 3], radius: f64) -> Vec<bool> {
    let sp = size.map(|s| s as f32);
    let r2 = (radius * radius) as f32;
    let d_out = edt_sq(mask, n, false, sp);
    let centres: Vec<bool> = d_out.iter().map(|&d| d >= r2).collect();
    let d_c = edt_sq(&centres, n, true, sp);
    d_c.iter().zip(mask).map(|(&d, &m)| m && d <= r2).collect()
}

/// The heart voxels ([i, j, k]) estimated from the labels and HU; empty when nothing heart-like is found.
pub fn estimate(grid: &Grid) -> Vec<[usize; 3]> {
    let c = Cells::new(grid);
    let [nx, ny, nz] = c.n;
    let plane = nx * ny;
    // 1. Candidates.
    let slices: Vec<Vec<bool>> = (0..nz)
        .into_par_iter()
        .map(|ck| {
            let mut out = vec![false; plane];
            let Some(hull) = hull_mask(&c, ck) else { return out };
            let spine_front = (0..ny).find(|&j| (0..nx).any(|i| c.spine[c.idx(i, j, ck)])).unwrap_or(ny);
            for j in 0..spine_front {
                for i in 0..nx {
                    let q = c.idx(i, j, ck);
                    out[j * nx + i] =
                        hull[j * nx + i] && !c.lung[q] && !c.bone[q] && (-20.0..=400.0).contains(&c.hu[q]);
                }
            }
            out
        })
        .collect();
    let cand: Vec<bool> = slices.concat();
    let cand_n = cand.iter().filter(|x| **x).count();
    if cand_n == 0 {
        return vec![];
    }
    // 2. Split touching organs: the heart from the liver, the stomach and the spleen under the diaphragm.
    let sp = c.size.map(|s| s as f32);
    let depth: Vec<f32> = edt_sq(&cand, c.n, false, sp).into_iter().map(f32::sqrt).collect();
    let parts = persistence_split(&cand, &depth, c.n, PERSISTENCE_MM as f32);
    let chosen = choose_heart_part(&c, &parts);
    let Some(root) = chosen else { return vec![] };
    let part: Vec<bool> = parts.iter().map(|&r| r == root).collect();
    // 3. Ball opening, 4. largest part and the great-vessel cut.
    let opened = ball_opening(&part, c.n, c.size, BALL_MM);
    let comp = largest_component(&opened, c.n);
    if comp.is_empty() {
        return vec![];
    }
    let mut area = vec![0usize; nz];
    for &q in &comp {
        area[q / plane] += 1;
    }
    let (kmax, amax) = area.iter().enumerate().max_by_key(|(_, a)| **a).map(|(k, a)| (k, *a)).unwrap_or((0, 0));
    let mut hi = kmax;
    while hi + 1 < nz && area[hi + 1] as f64 >= VESSEL_CUT * amax as f64 {
        hi += 1;
    }
    let mut heart = vec![false; c.lung.len()];
    for &q in &comp {
        if q / plane <= hi {
            heart[q] = true;
        }
    }
    // 5. Back to voxels: the soft-tissue voxels of the heart cells.
    let g = grid.g;
    let [ni, nj, nk] = g.dims;
    let f = c.f;
    let per_k: Vec<Vec<[usize; 3]>> = (0..nk)
        .into_par_iter()
        .map(|k| {
            let mut v = Vec::new();
            let ck = k / f[2];
            if ck < c.k0 || ck >= c.k0 + nz {
                return v;
            }
            for j in 0..nj {
                for i in 0..ni {
                    if !heart[c.idx(i / f[0], j / f[1], ck - c.k0)] {
                        continue;
                    }
                    let l = grid.labels[[k, j, i]];
                    let hu = grid.hu[[k, j, i]];
                    if !labels::is_lung(l) && !is_bone(l) && (-30..=400).contains(&hu) {
                        v.push([i, j, k]);
                    }
                }
            }
            v
        })
        .collect();
    per_k.concat()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The opening against its definition, by brute force: a cell stays when some ball of the radius that lies
    /// wholly inside the mask covers it.
    #[test]
    fn ball_opening_matches_brute_force() {
        let n = [14usize, 12, 9];
        let size = [1.0, 1.5, 2.0];
        let idx = |i: usize, j: usize, k: usize| (k * n[1] + j) * n[0] + i;
        let mut mask = vec![false; n[0] * n[1] * n[2]];
        // A block with a thin tube sticking out of it.
        for k in 1..8 {
            for j in 2..10 {
                for i in 1..8 {
                    mask[idx(i, j, k)] = true;
                }
            }
        }
        for i in 8..13 {
            mask[idx(i, 5, 4)] = true;
        }
        let r = 2.6;
        let got = ball_opening(&mask, n, size, r);
        let pos = |q: usize| {
            let (i, j, k) = (q % n[0], (q / n[0]) % n[1], q / (n[0] * n[1]));
            [i as f64 * size[0], j as f64 * size[1], k as f64 * size[2]]
        };
        let d2 = |a: [f64; 3], b: [f64; 3]| (0..3).map(|x| (a[x] - b[x]).powi(2)).sum::<f64>();
        let centres: Vec<usize> = (0..mask.len())
            .filter(|&q| {
                // The ball around q holds no cell outside the mask (cells beyond the grid count as inside).
                (0..mask.len()).all(|p| mask[p] || d2(pos(p), pos(q)) >= r * r)
            })
            .collect();
        for q in 0..mask.len() {
            let want = mask[q] && centres.iter().any(|&p| d2(pos(p), pos(q)) <= r * r);
            assert_eq!(got[q], want, "cell {:?}", pos(q));
        }
        assert!(!got[idx(11, 5, 4)], "the tube is opened away");
        assert!(got[idx(4, 6, 4)], "the block's middle stays");
    }

    /// Two balls (radii 8 and 6 cells) joined by a neck of radius 2: two parts at h = 2, one at h = 5 (the smaller
    /// ball rises only 4 above the neck); every mask cell gets the part of the ball it belongs to.
    #[test]
    fn persistence_split_separates_blobs_joined_by_a_neck() {
        let n = [40usize, 20, 20];
        let idx = |i: usize, j: usize, k: usize| (k * n[1] + j) * n[0] + i;
        let mut mask = vec![false; n[0] * n[1] * n[2]];
        let d2 = |i: usize, j: usize, k: usize, c: [f64; 3]| {
            (i as f64 - c[0]).powi(2) + (j as f64 - c[1]).powi(2) + (k as f64 - c[2]).powi(2)
        };
        let (a, b) = ([10.0, 10.0, 10.0], [27.0, 10.0, 10.0]);
        for k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    let neck = (10..=27).contains(&i) && (j as f64 - 10.0).powi(2) + (k as f64 - 10.0).powi(2) <= 4.0;
                    mask[idx(i, j, k)] = d2(i, j, k, a) <= 64.0 || d2(i, j, k, b) <= 36.0 || neck;
                }
            }
        }
        let depth: Vec<f32> = edt_sq(&mask, n, false, [1.0; 3]).into_iter().map(f32::sqrt).collect();
        let parts = persistence_split(&mask, &depth, n, 2.0);
        let (pa, pb) = (parts[idx(10, 10, 10)], parts[idx(27, 10, 10)]);
        assert_ne!(pa, pb, "the two balls are two parts");
        assert_eq!(parts[idx(4, 10, 10)], pa);
        assert_eq!(parts[idx(31, 10, 10)], pb);
        let merged = persistence_split(&mask, &depth, n, 5.0);
        assert_eq!(merged[idx(10, 10, 10)], merged[idx(27, 10, 10)], "a low peak is merged");
        assert!((0..mask.len()).all(|q| (parts[q] == usize::MAX) != mask[q]));
    }

    #[test]
    fn largest_component_is_found() {
        let n = [6usize, 5, 4];
        let mut m = vec![false; 120];
        for q in [0usize, 1, 2, 7, 50, 51, 80] {
            m[q] = true;
        }
        let comp = largest_component(&m, n);
        let mut comp = comp;
        comp.sort();
        assert_eq!(comp, vec![0, 1, 2, 7]);
    }
}
