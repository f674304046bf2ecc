//! Coronary calcification on the heart, and its use to guide the LAD estimate.
//!
//! A **deposit** is a 26-connected group of voxels of at least [`CALCIUM_HU`] (the Agatston threshold; on a
//! contrast-enhanced scan [`CONTRAST_MARGIN_HU`] above the brightest blood instead, [`calcium_threshold`]), of
//! [`MIN_DEPOSIT_MM3`] to [`MAX_DEPOSIT_MM3`], that carries no rib or sternum label, stays within [`BOX_MM`] of the
//! heart, and whose centroid lies within [`SHELL_MM`] of the heart (the coronary arteries run in the epicardial fat
//! of the grooves, outside the myocardium) and inside the convex hull of its slice's lungs (the mediastinum, not the
//! costal cartilages in front of it), more than [`SPINE_CLEARANCE_MM`] from a vertebra and with at most [`MAX_AIR_FRACTION`] of
//! lung or air in the [`AIR_SHELL_MM`] around it (not a calcified hilar lymph node or bronchial cartilage). Bigger groups, or groups running on out of the box, are bone (the vertebral
//! column, a calcified cartilage). Calcium of the aortic or mitral valve may count as a deposit; it lies at the
//! heart's base, away from the LAD, and is reported with the others. The label map is not trusted beyond that: a deposit may carry the
//! segmentation's cartilage, spine or bone label, because a classical segmentation calls every bright group
//! something (on the chest series the right coronary deposits were labelled costal cartilage).
//!
//! **Use**: an automatic LAD curve is pulled through every deposit within [`LAD_CAPTURE_MM`] of it on the heart's
//! front and left of the midline (a smooth local deformation, [`guide_lad`]); the other deposits
//! are reported, with their distance to the LAD, as the other coronary arteries (the right coronary artery and the
//! circumflex in the atrioventricular grooves). A surgeon's curve (`--targets`) is never moved.
//!
//! Deliberately not done: an Agatston score (it needs the scan's slice thickness and kVp rules), telling the
//! arteries apart by name, or tracing vessels between deposits.

use serde::{Deserialize, Serialize};

use super::targets::{Heart, HeartModel, TargetCurve};
use super::v::*;
use super::{Grid, Provenance};
use crate::edt::edt_sq;
use crate::labels;
use crate::volume::{dot, Vec3};

/// Calcium threshold (HU), as in Agatston scoring.
pub const CALCIUM_HU: i16 = 130;
/// Margin of the calcium threshold over the brightest blood (99.5th percentile of the heart), HU.
pub const CONTRAST_MARGIN_HU: i16 = 50;
/// Smallest deposit, mm3 (about three voxels of a thin-slice CT: single bright voxels are noise or partial volume).
pub const MIN_DEPOSIT_MM3: f64 = 3.0;
/// How far outside the heart estimate a deposit's centroid may lie, mm (the right atrioventricular groove, where
/// the right coronary artery runs, lies 10-15 mm from the estimate on the chest series).
pub const SHELL_MM: f64 = 15.0;
/// A deposit's centroid this close to a vertebra is bone, mm.
pub const SPINE_CLEARANCE_MM: f64 = 10.0;
/// Deposits nearest the first BASE_END of the automatic LAD (from the base) do not guide it: the estimate's base end
/// lies beside the aortic root, where the calcium of the root and of the right coronary ostium sits (on the chest
/// series, 4-6 mm from it).
pub const BASE_END: f64 = 0.2;
/// A deposit on the LAD lies this close to the heart's anterior surface, mm.
pub const ANTERIOR_MM: f64 = 10.0;
/// Width of the pull towards a deposit, as a fraction of the LAD curve's length.
pub const PULL_WIDTH: f64 = 0.15;
/// The shell around a deposit whose air fraction is measured, mm.
pub const AIR_SHELL_MM: f64 = 3.0;
/// A deposit whose shell holds more lung or air than this is in the lung hilum or on an airway.
pub const MAX_AIR_FRACTION: f64 = 0.05;
/// Largest deposit, mm3: bigger bright groups are bone (the vertebral column, a cartilage run).
pub const MAX_DEPOSIT_MM3: f64 = 2000.0;
/// The search box reaches this far beyond the heart, mm; a bright group running out of it is not a deposit.
pub const BOX_MM: f64 = 30.0;
/// A deposit this close to the automatic LAD curve is on the LAD, mm.
pub const LAD_CAPTURE_MM: f64 = 12.0;

/// One calcified deposit.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CalciumDeposit {
    /// Centroid, LPS mm.
    pub centroid: Vec3,
    pub volume_mm3: f64,
    pub peak_hu: i16,
    /// Distance from the centroid to the LAD curve, mm (when there is one).
    pub distance_to_lad_mm: Option<f64>,
    /// The automatic LAD curve was pulled through it.
    pub on_lad: bool,
}

fn is_rib_or_sternum(l: u8) -> bool {
    labels::rib_of_label(l).is_some() || l == labels::STERNUM
}

/// The deposits on a heart estimate, largest first, at `threshold` HU (see [`calcium_threshold`]).
pub fn deposits(grid: &Grid, heart: &Heart, threshold: i16) -> Vec<CalciumDeposit> {
    let g = grid.g;
    let [ni, nj, nk] = g.dims;
    if heart.mask.is_empty() {
        return vec![];
    }
    // A box around the heart, BOX_MM wider.
    let pad: [usize; 3] = std::array::from_fn(|a| (BOX_MM / g.spacing[a]).ceil() as usize + 1);
    let mut lo = [usize::MAX; 3];
    let mut hi = [0usize; 3];
    for v in &heart.mask {
        for a in 0..3 {
            lo[a] = lo[a].min(v[a]);
            hi[a] = hi[a].max(v[a]);
        }
    }
    let dims = [ni, nj, nk];
    let lo: [usize; 3] = std::array::from_fn(|a| lo[a].saturating_sub(pad[a]));
    let hi: [usize; 3] = std::array::from_fn(|a| (hi[a] + pad[a]).min(dims[a] - 1));
    let n: [usize; 3] = std::array::from_fn(|a| hi[a] - lo[a] + 1);
    let at = |i: usize, j: usize, k: usize| ((k - lo[2]) * n[1] + (j - lo[1])) * n[0] + (i - lo[0]);
    let mut in_heart = vec![false; n[0] * n[1] * n[2]];
    for &[i, j, k] in &heart.mask {
        in_heart[at(i, j, k)] = true;
    }
    let sp = g.spacing.map(|s| s as f32);
    let d2 = edt_sq(&in_heart, n, true, sp);
    let shell2 = (SHELL_MM * SHELL_MM) as f32;
    let bright = |i: usize, j: usize, k: usize| grid.hu[[k, j, i]] >= threshold;
    let mut seen = vec![false; in_heart.len()];
    let mut out = Vec::new();
    let voxel_mm3 = g.voxel_volume_mm3();
    for k in lo[2]..=hi[2] {
        for j in lo[1]..=hi[1] {
            for i in lo[0]..=hi[0] {
                let q = at(i, j, k);
                if seen[q] || !bright(i, j, k) {
                    continue;
                }
                // Flood the bright group (within the box); it is a deposit if it stays inside the shell and touches
                // no rib or sternum.
                let mut stack = vec![[i, j, k]];
                seen[q] = true;
                let mut vox: Vec<[usize; 3]> = Vec::new();
                let mut ok = true;
                while let Some([x, y, z]) = stack.pop() {
                    vox.push([x, y, z]);
                    if is_rib_or_sternum(grid.labels[[z, y, x]]) {
                        ok = false;
                    }
                    for dz in -1isize..=1 {
                        for dy in -1isize..=1 {
                            for dx in -1isize..=1 {
                                let (a, b, c) = (x as isize + dx, y as isize + dy, z as isize + dz);
                                if a < 0 || b < 0 || c < 0 || a >= ni as isize || b >= nj as isize || c >= nk as isize {
                                    continue;
                                }
                                let (a, b, c) = (a as usize, b as usize, c as usize);
                                if !bright(a, b, c) {
                                    continue;
                                }
                                if a < lo[0] || b < lo[1] || c < lo[2] || a > hi[0] || b > hi[1] || c > hi[2] {
                                    ok = false; // runs on out of the box
                                    continue;
                                }
                                let r = at(a, b, c);
                                if !seen[r] {
                                    seen[r] = true;
                                    stack.push([a, b, c]);
                                }
                            }
                        }
                    }
                }
                let volume = vox.len() as f64 * voxel_mm3;
                if !ok || !(MIN_DEPOSIT_MM3..=MAX_DEPOSIT_MM3).contains(&volume) {
                    continue;
                }
                let mut m = [0.0; 3];
                for v in &vox {
                    for a in 0..3 {
                        m[a] += v[a] as f64 / vox.len() as f64;
                    }
                }
                let mi: [usize; 3] = std::array::from_fn(|a| m[a].round() as usize);
                if d2[at(mi[0], mi[1], mi[2])] > shell2
                    || !in_lung_hull(grid, mi)
                    || near_spine(grid, mi, &vox)
                    || air_fraction(grid, &vox) > MAX_AIR_FRACTION
                {
                    continue;
                }
                let mut c = [0.0; 3];
                let mut peak = i16::MIN;
                for &[x, y, z] in &vox {
                    let p = g.index_to_lps([x as f64, y as f64, z as f64]);
                    c = add(c, scale(p, 1.0 / vox.len() as f64));
                    peak = peak.max(grid.hu[[z, y, x]]);
                }
                out.push(CalciumDeposit {
                    centroid: c,
                    volume_mm3: volume,
                    peak_hu: peak,
                    distance_to_lad_mm: None,
                    on_lad: false,
                });
            }
        }
    }
    out.sort_by(|a, b| b.volume_mm3.total_cmp(&a.volume_mm3));
    out
}

/// The calcium threshold on this scan: [`CALCIUM_HU`], or above the blood when contrast brightens it (the 99.5th
/// percentile of the heart's HU plus [`CONTRAST_MARGIN_HU`]).
pub fn calcium_threshold(grid: &Grid, heart: &Heart) -> i16 {
    let mut hu: Vec<i16> = heart.mask.iter().map(|&[i, j, k]| grid.hu[[k, j, i]]).collect();
    if hu.is_empty() {
        return CALCIUM_HU;
    }
    let n = ((hu.len() - 1) as f64 * 0.995).round() as usize;
    let (_, p, _) = hu.select_nth_unstable(n);
    CALCIUM_HU.max(p.saturating_add(CONTRAST_MARGIN_HU))
}

/// Whether voxel `v` lies inside the convex hull of the lung voxels of its slice (the mediastinum, not the chest
/// wall in front of it).
fn in_lung_hull(grid: &Grid, v: [usize; 3]) -> bool {
    let [ni, nj, _] = grid.g.dims;
    let k = v[2];
    let pts: Vec<[f64; 2]> = (0..nj)
        .step_by(2)
        .flat_map(|j| (0..ni).step_by(2).map(move |i| (i, j)))
        .filter(|&(i, j)| labels::is_lung(grid.labels[[k, j, i]]))
        .map(|(i, j)| [i as f64, j as f64])
        .collect();
    let hull = crate::hull::convex_hull(&pts);
    crate::hull::inside_hull(&hull, [v[0] as f64, v[1] as f64])
}

/// Whether a vertebra-labelled voxel other than the deposit's own (`own`: the segmentation may call a deposit
/// spine) lies within [`SPINE_CLEARANCE_MM`] of voxel `v` (islands of dense cancellous bone inside a vertebral body,
/// the aortic wall beside it: never a coronary artery).
fn near_spine(grid: &Grid, v: [usize; 3], own: &[[usize; 3]]) -> bool {
    let own: std::collections::HashSet<[usize; 3]> = own.iter().copied().collect();
    let g = grid.g;
    let r: [isize; 3] = std::array::from_fn(|a| (SPINE_CLEARANCE_MM / g.spacing[a]).ceil() as isize);
    let dims = g.dims;
    for dk in -r[2]..=r[2] {
        for dj in -r[1]..=r[1] {
            for di in -r[0]..=r[0] {
                let d = [di as f64 * g.spacing[0], dj as f64 * g.spacing[1], dk as f64 * g.spacing[2]];
                if dot(d, d) > SPINE_CLEARANCE_MM * SPINE_CLEARANCE_MM {
                    continue;
                }
                let (i, j, k) = (v[0] as isize + di, v[1] as isize + dj, v[2] as isize + dk);
                if i < 0 || j < 0 || k < 0 || i >= dims[0] as isize || j >= dims[1] as isize || k >= dims[2] as isize {
                    continue;
                }
                let (i, j, k) = (i as usize, j as usize, k as usize);
                if labels::is_spine(grid.labels[[k, j, i]]) && !own.contains(&[i, j, k]) {
                    return true;
                }
            }
        }
    }
    false
}

/// The arc-length fraction of every vertex of a polyline.
fn arc_fractions(line: &[Vec3]) -> Vec<f64> {
    let mut len = vec![0.0];
    for w in line.windows(2) {
        len.push(len.last().unwrap() + norm(sub(w[1], w[0])));
    }
    let total = len.last().copied().unwrap_or(0.0).max(1e-9);
    len.iter().map(|l| l / total).collect()
}

/// The fraction of the voxels within [`AIR_SHELL_MM`] around a deposit (outside it) that are lung or air (below
/// -400 HU). Calcified hilar lymph nodes and bronchial cartilage lie against the lung or an airway (11-35 % on the
/// whole-body series); the coronary arteries lie in the epicardial fat of the grooves (0 % on the chest series).
fn air_fraction(grid: &Grid, vox: &[[usize; 3]]) -> f64 {
    let g = grid.g;
    let r: [usize; 3] = std::array::from_fn(|a| (AIR_SHELL_MM / g.spacing[a]).ceil() as usize);
    let mut lo = [usize::MAX; 3];
    let mut hi = [0usize; 3];
    for v in vox {
        for a in 0..3 {
            lo[a] = lo[a].min(v[a].saturating_sub(r[a]));
            hi[a] = hi[a].max((v[a] + r[a]).min(g.dims[a] - 1));
        }
    }
    let own: std::collections::HashSet<[usize; 3]> = vox.iter().copied().collect();
    let (mut shell, mut air) = (0usize, 0usize);
    for k in lo[2]..=hi[2] {
        for j in lo[1]..=hi[1] {
            for i in lo[0]..=hi[0] {
                if own.contains(&[i, j, k]) {
                    continue;
                }
                let near = vox.iter().any(|v| {
                    let d = [
                        (i as f64 - v[0] as f64) * g.spacing[0],
                        (j as f64 - v[1] as f64) * g.spacing[1],
                        (k as f64 - v[2] as f64) * g.spacing[2],
                    ];
                    dot(d, d) <= AIR_SHELL_MM * AIR_SHELL_MM
                });
                if near {
                    shell += 1;
                    if grid.hu[[k, j, i]] < -400 || labels::is_lung(grid.labels[[k, j, i]]) {
                        air += 1;
                    }
                }
            }
        }
    }
    air as f64 / shell.max(1) as f64
}

/// Distance from `p` to a polyline, the arc-length fraction of the nearest point, and that point.
fn to_polyline(p: Vec3, line: &[Vec3]) -> (f64, f64, Vec3) {
    let frac = arc_fractions(line);
    let mut best = (f64::INFINITY, 0.0, line.first().copied().unwrap_or(p));
    for (n, w) in line.windows(2).enumerate() {
        let d = sub(w[1], w[0]);
        let l2 = dot(d, d);
        let t = if l2 > 0.0 { (dot(sub(p, w[0]), d) / l2).clamp(0.0, 1.0) } else { 0.0 };
        let q = add(w[0], scale(d, t));
        let dist = norm(sub(p, q));
        if dist < best.0 {
            best = (dist, frac[n] + t * (frac[n + 1] - frac[n]), q);
        }
    }
    best
}

/// Measure every deposit's distance to the LAD; when the LAD is automatic, pull it through those within
/// [`LAD_CAPTURE_MM`] of it that lie within [`ANTERIOR_MM`] of the heart's anterior surface and no more than
/// [`super::targets::LAD_MIDLINE_MARGIN_MM`] right of the midline (the right coronary artery and the aortic root lie
/// right of it or deeper), beyond the curve's first [`BASE_END`]: the curve moves by the offset from its nearest point to the deposit, fully there and fading
/// along the curve as a Gaussian of [`PULL_WIDTH`] of its length. Returns how many deposits guided the curve.
pub fn guide_lad(
    lad: &mut TargetCurve,
    deposits: &mut [CalciumDeposit],
    heart: &HeartModel,
    midline_x: Option<f64>,
) -> usize {
    for d in deposits.iter_mut() {
        d.distance_to_lad_mm = Some(to_polyline(d.centroid, &lad.curve).0);
    }
    let Provenance::Automatic(how) = &lad.provenance else { return 0 };
    let how = how.clone();
    let mut used = 0;
    for d in deposits.iter_mut() {
        let (dist, t, q) = to_polyline(d.centroid, &lad.curve);
        // On the LAD's course: near the curve, on the heart's front (not the aortic root or an atrioventricular
        // groove behind it), left of the midline (not the right coronary artery), and not at the curve's base end,
        // which the estimate puts at the top of the heart, beside the aortic root and the coronary ostia.
        let front = heart.anterior_surface.iter().map(|a| norm(sub(*a, d.centroid))).fold(f64::INFINITY, f64::min);
        let left = midline_x.is_none_or(|m| d.centroid[0] >= m - super::targets::LAD_MIDLINE_MARGIN_MM);
        if dist > LAD_CAPTURE_MM || front > ANTERIOR_MM || !left || t < BASE_END {
            continue;
        }
        let delta = sub(d.centroid, q);
        let cum = arc_fractions(&lad.curve);
        for (p, s) in lad.curve.iter_mut().zip(cum) {
            let w = (-((s - t) / PULL_WIDTH).powi(2)).exp();
            *p = add(*p, scale(delta, w));
        }
        d.on_lad = true;
        used += 1;
    }
    if used == 0 {
        return 0;
    }
    lad.provenance = Provenance::Automatic(format!("{how}; pulled through {used} coronary calcium deposit(s)"));
    for d in deposits.iter_mut() {
        d.distance_to_lad_mm = Some(to_polyline(d.centroid, &lad.curve).0);
    }
    used
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polyline_distance_and_fraction_by_hand() {
        let line = vec![[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 10.0, 0.0]];
        let (d, t, q) = to_polyline([5.0, 3.0, 0.0], &line);
        assert!((d - 3.0).abs() < 1e-12 && (t - 0.25).abs() < 1e-12 && q == [5.0, 0.0, 0.0]);
        let (d, t, _) = to_polyline([14.0, 10.0, 0.0], &line);
        assert!((d - 4.0).abs() < 1e-12 && (t - 1.0).abs() < 1e-12);
    }

    #[test]
    fn lad_is_pulled_through_a_near_deposit_only() {
        let curve: Vec<Vec3> = (0..20).map(|i| [0.0, 0.0, -(i as f64) * 5.0]).collect();
        let mut lad = TargetCurve {
            name: "LAD".into(),
            curve: curve.clone(),
            targets: vec![],
            provenance: Provenance::Automatic("test".into()),
        };
        let dep = |c: Vec3| CalciumDeposit {
            centroid: c,
            volume_mm3: 5.0,
            peak_hu: 400,
            distance_to_lad_mm: None,
            on_lad: false,
        };
        let mut ds = vec![dep([6.0, 0.0, -50.0]), dep([40.0, 0.0, -50.0])];
        let heart = HeartModel {
            centroid: [20.0, 0.0, -50.0],
            volume_ml: 100.0,
            long_axis: [0.0, 0.0, -1.0],
            apex: [0.0, 0.0, -100.0],
            bbox: [[0.0; 3], [1.0; 3]],
            anterior_surface: curve.clone(),
            source: "test".into(),
        };
        // Right of the midline (x = 20): not the LAD, though near the curve.
        let mut right = vec![dep([6.0, 0.0, -50.0])];
        assert_eq!(guide_lad(&mut lad.clone(), &mut right, &heart, Some(20.0)), 0);
        assert!(!right[0].on_lad);
        assert_eq!(guide_lad(&mut lad, &mut ds, &heart, None), 1);
        assert!(ds[0].on_lad && !ds[1].on_lad);
        assert!(ds[0].distance_to_lad_mm.unwrap() < 1.5, "the curve passes by the deposit: {:?}", ds[0]);
        assert!(ds[1].distance_to_lad_mm.unwrap() > 30.0);
        // A surgeon's curve is not moved.
        let mut m = TargetCurve { provenance: Provenance::Markups("f.mrk.json".into()), curve: curve.clone(), ..lad };
        let mut ds = vec![dep([6.0, 0.0, -50.0])];
        assert_eq!(guide_lad(&mut m, &mut ds, &heart, None), 0);
        assert_eq!(m.curve, curve);
        assert!((ds[0].distance_to_lad_mm.unwrap() - 6.0).abs() < 1e-9);
    }
}
