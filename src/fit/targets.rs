//! CABG targets: the LIMA harvest path, the heart, and the LAD (Azimian et al. Section VI).
//!
//! - **LIMA**: not visible on a non-contrast CT, so it is placed where the anatomy puts it: `lima_offset_mm`
//!   lateral of the left sternal border, `lima_depth_mm` behind the inner (posterior) face of the costal cartilages
//!   or ribs (where the column passes between two ribs, just in front of the lung), from the level of the 1st to the
//!   6th left ICS; sampled at `lima_points` evenly spaced points including both ends. Its provenance says so.
//! - **Heart**: the segment stage's heart label when present; otherwise estimated by [`super::heart::estimate`]
//!   (the soft tissue between the lungs above the diaphragm, ball-opened, its largest part, the great vessels cut).
//! - **LAD**: along the anterior interventricular groove: per axial level, the deepest concavity of the heart's
//!   anterior outline (between the right ventricle in front and the left ventricle on the left), traced from the
//!   apex up from the geometric estimate; smoothed from base to apex (coronary calcium then pulls it through the
//!   deposits on it: [`super::coronary`]); its middle third is sampled at `lad_points` points. Where no groove shows on at least 5 levels (a smooth heart), the groove is placed geometrically: 30
//!   degrees left of anterior about the heart's long axis, on its surface.
//!
//! A surgeon's corrected curves (`--targets`, 3D Slicer markups named LIMA / LAD) replace either estimate. LAD
//! target points, from either source, are put on the heart's anterior surface when a heart was found.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};

use super::ics::IcsCurve;
use super::markups::NamedPoints;
use super::v::*;
use super::{FitConfig, FitError, Grid, Provenance, Spline};
use crate::labels::{self, Side};
use crate::volume::{dot, Vec3};

/// A target curve and the target points sampled on it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TargetCurve {
    pub name: String,
    /// The whole curve (ordered polyline, LPS mm), as exported to markups.
    pub curve: Vec<Vec3>,
    /// The target points the planner uses.
    pub targets: Vec<Vec3>,
    pub provenance: Provenance,
}

/// The heart as a solid.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HeartModel {
    pub centroid: Vec3,
    pub volume_ml: f64,
    /// Unit long axis, base to apex.
    pub long_axis: Vec3,
    pub apex: Vec3,
    pub bbox: [Vec3; 2],
    /// Anterior surface points (for the report and checks), LPS mm.
    pub anterior_surface: Vec<Vec3>,
    pub source: String,
}

/// The heart as the fit stage works with it: the model that anatomy.json holds, and the voxels [i, j, k] it was
/// measured from (not stored: they are the label map's, or the estimate's from it).
#[derive(Debug, Clone)]
pub struct Heart {
    pub model: HeartModel,
    pub mask: Vec<[usize; 3]>,
}

fn resample(curve: &[Vec3], n: usize, from: f64, to: f64) -> Option<Vec<Vec3>> {
    let s = Spline::fit(curve, 6.min(curve.len().max(4))).ok()?;
    Some((0..n).map(|i| s.point(from + (to - from) * i as f64 / (n.max(2) - 1) as f64)).collect())
}

/// LIMA / LAD curves from a markups file.
pub fn from_markups(
    path: &str,
    items: &[NamedPoints],
    config: &FitConfig,
) -> Result<(Option<TargetCurve>, Option<TargetCurve>), FitError> {
    let mut lima = None;
    let mut lad = None;
    for it in items {
        // Exact names (case and surrounding space aside): "LIMA-LAD anastomosis" is neither.
        let name = it.name.trim().to_ascii_uppercase();
        let which = match name.as_str() {
            "LIMA" => 1,
            "LAD" => 2,
            _ => continue,
        };
        if it.points_lps.len() < 2 {
            return Err(FitError::Targets {
                path: path.into(),
                reason: format!("curve \"{}\" has {} point(s), at least 2 are needed", it.name, it.points_lps.len()),
            });
        }
        let prov = Provenance::Markups(path.into());
        if which == 1 {
            let targets = resample(&it.points_lps, config.lima_points, 0.0, 1.0).unwrap_or_default();
            // (Automatic curves derive their targets the same way, so an exported curve re-imports exactly.)
            lima = Some(TargetCurve { name: "LIMA".into(), curve: it.points_lps.clone(), targets, provenance: prov });
        } else {
            let targets = resample(&it.points_lps, config.lad_points, 1.0 / 3.0, 2.0 / 3.0).unwrap_or_default();
            lad = Some(TargetCurve { name: "LAD".into(), curve: it.points_lps.clone(), targets, provenance: prov });
        }
    }
    if lima.is_none() && lad.is_none() {
        let names: Vec<String> = items.iter().map(|it| format!("\"{}\"", it.name)).collect();
        return Err(FitError::Targets {
            path: path.into(),
            reason: format!(
                "no curve named exactly LIMA or LAD (found {}); name the markup (or the file, LAD.mrk.json) LIMA or \
                 LAD",
                if names.is_empty() { "no markup".to_string() } else { names.join(", ") }
            ),
        });
    }
    Ok((lima, lad))
}

/// Farthest a surgeon's target point may lie outside the skin, mm (the skin model's radial error aside).
pub const TARGET_OUTSIDE_BODY_MM: f64 = 10.0;
/// Farthest an LAD point may lie from the heart's bounding box, mm.
pub const LAD_FROM_HEART_MM: f64 = 30.0;

/// Refuse a surgeon's curve whose points are far from the anatomy: outside the body (or the scanned range) by
/// more than [`TARGET_OUTSIDE_BODY_MM`], or, for the LAD, farther than [`LAD_FROM_HEART_MM`] from the heart.
pub fn check_near_anatomy(
    path: &str,
    curve: &TargetCurve,
    body: &super::BodySurface,
    heart: Option<&HeartModel>,
) -> Result<(), FitError> {
    let hint = "check the file's coordinate system (LPS or RAS) and units, and that it belongs to this CT";
    let refuse = |n: usize, p: Vec3, what: String| FitError::Targets {
        path: path.into(),
        reason: format!(
            "curve \"{}\" point {} at LPS ({:.1}, {:.1}, {:.1}) mm {what}; {hint}",
            curve.name,
            n + 1,
            p[0],
            p[1],
            p[2]
        ),
    };
    let (z0, z1) = body.z_range().unwrap_or((f64::NEG_INFINITY, f64::INFINITY));
    for (n, p) in curve.curve.iter().enumerate() {
        let dz = (z0 - p[2]).max(p[2] - z1);
        if dz > TARGET_OUTSIDE_BODY_MM {
            return Err(refuse(n, *p, format!("lies {dz:.0} mm beyond the scanned range (z {z0:.0} to {z1:.0} mm)")));
        }
        if let Some(d) = body.radial_clearance(*p) {
            if d > TARGET_OUTSIDE_BODY_MM {
                return Err(refuse(n, *p, format!("lies {d:.0} mm outside the body surface")));
            }
        }
        if let (Some(h), true) = (heart, curve.name == "LAD") {
            let d = (0..3)
                .map(|a| (h.bbox[0][a] - p[a]).max(p[a] - h.bbox[1][a]).max(0.0))
                .map(|x| x * x)
                .sum::<f64>()
                .sqrt();
            if d > LAD_FROM_HEART_MM {
                return Err(refuse(n, *p, format!("lies {d:.0} mm from the heart (limit {LAD_FROM_HEART_MM:.0} mm)")));
            }
        }
    }
    Ok(())
}

fn is_wall_bone(l: u8) -> bool {
    labels::rib_of_label(l).is_some() || l == labels::COSTAL_CARTILAGE || l == labels::STERNUM
}

/// The LIMA estimate.
pub fn lima(grid: &Grid, ics: &[IcsCurve], config: &FitConfig, warnings: &mut Vec<String>) -> Option<TargetCurve> {
    let left: Vec<&IcsCurve> = ics.iter().filter(|c| c.side == Side::Left && (1..=6).contains(&c.number)).collect();
    let top = left.iter().min_by_key(|c| c.number)?;
    let bottom = left.iter().max_by_key(|c| c.number)?;
    if top.number != 1 || bottom.number != 6 {
        warnings.push(format!(
            "LIMA: left ICS 1 and 6 are needed for its ends; using ICS {} to {}",
            top.number, bottom.number
        ));
    }
    if top.number == bottom.number {
        return None;
    }
    let (z_hi, z_lo) = (top.point(0.0)[2], bottom.point(0.0)[2]);
    let steps = ((z_hi - z_lo) / 5.0).ceil().max(2.0) as usize;
    let mut pts = Vec::new();
    let mut last_border: Option<f64> = None;
    let sternum = super::ics::sternum_extents(grid);
    for s in 0..=steps {
        let z = z_hi - (z_hi - z_lo) * s as f64 / steps as f64;
        let border = super::ics::sternal_border(grid, &sternum, z, Side::Left).or(last_border);
        let Some(border) = border else { continue };
        last_border = Some(border);
        let x = border + config.lima_offset_mm;
        // Walk posteriorly from in front of the body.
        let step = 0.5 * grid.g.spacing[1];
        let y0 = grid.g.index_to_lps([0.0, 0.0, 0.0])[1]
            .min(grid.g.index_to_lps([0.0, (grid.g.dims[1] - 1) as f64, 0.0])[1]);
        let mut y = y0;
        let mut skin: Option<f64> = None;
        let mut bone_end: Option<f64> = None;
        let mut in_bone = false;
        let mut lung: Option<f64> = None;
        while y < y0 + grid.g.extent_mm()[1] {
            let l = grid.label([x, y, z]);
            if skin.is_none() && grid.inside_body([x, y, z]) {
                skin = Some(y);
            }
            if let Some(sy) = skin {
                if y - sy > 60.0 {
                    break;
                }
                if is_wall_bone(l) {
                    in_bone = true;
                } else if in_bone {
                    bone_end = Some(y);
                    break;
                }
                if labels::is_lung(l) {
                    lung = Some(y);
                    break;
                }
            }
            y += step;
        }
        let inner = match (bone_end, lung) {
            (Some(b), _) => Some(b + config.lima_depth_mm),
            (None, Some(l)) => Some(l - 3.0),
            _ => None,
        };
        // Never in the lung: the vessel runs on the endothoracic fascia, in front of the pleura.
        if let Some(yi) = inner.filter(|&yi| !labels::is_lung(grid.label([x, yi, z]))) {
            pts.push([x, yi, z]);
        }
    }
    if pts.len() < 3 {
        warnings.push("LIMA: the inner chest wall was not found beside the sternum".into());
        return None;
    }
    // The targets are taken from the exported curve, exactly as they are from a re-imported one.
    let curve = resample(&pts, 20, 0.0, 1.0)?;
    let targets = resample(&curve, config.lima_points, 0.0, 1.0)?;
    Some(TargetCurve {
        name: "LIMA".into(),
        curve,
        targets,
        provenance: Provenance::Automatic(format!(
            "anatomical estimate: {:.0} mm lateral of the left sternal border, {:.0} mm behind the inner face of the \
             costal cartilages, left ICS {} to {} (the vessel itself is not visible on CT)",
            config.lima_offset_mm, config.lima_depth_mm, top.number, bottom.number
        )),
    })
}

/// Segment the heart (or take the segment stage's label).
pub fn heart(grid: &Grid, warnings: &mut Vec<String>) -> Option<Heart> {
    let g = grid.g;
    let mut mask: Vec<[usize; 3]> = Vec::new();
    for ((k, j, i), &l) in grid.labels.indexed_iter() {
        if l == labels::HEART {
            mask.push([i, j, k]);
        }
    }
    let mut source = "segment stage's heart label".to_string();
    let min_voxels = (100_000.0 / g.voxel_volume_mm3()) as usize; // 100 ml
    if mask.len() < min_voxels {
        source = "estimated: soft tissue between the lungs above the diaphragm, ball-opened (15 mm), largest part, great vessels cut".into();
        mask = super::heart::estimate(grid);
    }
    if mask.len() < min_voxels {
        warnings.push(format!(
            "heart not found ({:.0} ml of candidate tissue, at least 100 ml expected)",
            mask.len() as f64 * g.voxel_volume_mm3() / 1000.0
        ));
        return None;
    }
    let pts: Vec<Vec3> = mask.iter().map(|&[i, j, k]| g.index_to_lps([i as f64, j as f64, k as f64])).collect();
    let n = pts.len() as f64;
    let mut c = [0.0; 3];
    for p in &pts {
        for a in 0..3 {
            c[a] += p[a] / n;
        }
    }
    let mut cov = Matrix3::<f64>::zeros();
    for p in &pts {
        let d = Vector3::new(p[0] - c[0], p[1] - c[1], p[2] - c[2]);
        cov += d * d.transpose() / n;
    }
    let eig = SymmetricEigen::new(cov);
    let mut imax = 0;
    for a in 1..3 {
        if eig.eigenvalues[a] > eig.eigenvalues[imax] {
            imax = a;
        }
    }
    let e = eig.eigenvectors.column(imax);
    let mut axis = unit([e[0], e[1], e[2]]);
    // Apex points left, anterior, inferior: +x, -y, -z in LPS.
    if dot(axis, TYPICAL_LONG_AXIS) < 0.0 {
        axis = scale(axis, -1.0);
    }
    // A wide heart (a large right atrium, a horizontal heart) has its principal axis from right to left, not from
    // the base to the apex: then the axis runs from the centroid to the apex, the heart's extreme point in the
    // typical apex direction.
    let mut axis_source = "principal axis";
    if dot(axis, TYPICAL_LONG_AXIS) < MAX_AXIS_DEVIATION_DEG.to_radians().cos() {
        let apex = extreme_mean(&pts, TYPICAL_LONG_AXIS);
        axis = unit(sub(apex, c));
        axis_source = "centroid to apex (the principal axis is more than 35 deg from the typical long axis)";
    }
    let apex = extreme_mean(&pts, axis);
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &pts {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let mut model = HeartModel {
        centroid: c,
        volume_ml: n * g.voxel_volume_mm3() / 1000.0,
        long_axis: axis,
        apex,
        bbox: [lo, hi],
        anterior_surface: vec![],
        source: format!("{source}; long axis: {axis_source}"),
    };
    model.anterior_surface = anterior_surface(grid, &model, &mask);
    Some(Heart { model, mask })
}

/// The groove is looked for this far (in x) either side of the geometric estimate at each level, mm.
const GROOVE_WINDOW_MM: f64 = 25.0;
/// Once found, the groove is followed up level by level within this distance (in x) of the level below, mm.
const GROOVE_STEP_MM: f64 = 8.0;
/// Largest half-width of the chord the outline's concavity is measured against, mm.
const GROOVE_CHORD_MM: f64 = 15.0;
/// A level's groove is at least this far behind the chord, mm.
const GROOVE_MIN_DEPTH_MM: f64 = 1.0;

/// The LAD (its groove points, the calcium that guides it) lies no further right of the midline than this, mm.
pub const LAD_MIDLINE_MARGIN_MM: f64 = 5.0;

/// The patient's midline at the heart: the mean x of the vertebral bodies' voxels over the heart's height (`None`
/// without spine labels there).
pub fn midline_x(grid: &Grid, h: &HeartModel) -> Option<f64> {
    let g = grid.g;
    let k0 = g.lps_to_index(h.bbox[0])[2].round();
    let k1 = g.lps_to_index(h.bbox[1])[2].round();
    let (k0, k1) = (k0.min(k1).max(0.0) as usize, (k0.max(k1) as usize).min(g.dims[2] - 1));
    let (mut sum, mut n) = (0.0, 0usize);
    for k in k0..=k1 {
        for j in 0..g.dims[1] {
            for i in 0..g.dims[0] {
                if labels::is_spine(grid.labels[[k, j, i]]) {
                    sum += g.index_to_lps([i as f64, j as f64, k as f64])[0];
                    n += 1;
                }
            }
        }
    }
    (n > 100).then(|| sum / n as f64)
}

/// The typical long axis of the heart (base to apex) in LPS: 50 deg left of anterior, 30 deg below the axial plane.
const TYPICAL_LONG_AXIS: Vec3 = [0.663_414, -0.556_670, -0.5];
/// Beyond this angle from [`TYPICAL_LONG_AXIS`] the principal axis is not taken as the long axis.
const MAX_AXIS_DEVIATION_DEG: f64 = 35.0;

/// The mean of the 0.5 % of the points furthest along `d`.
fn extreme_mean(pts: &[Vec3], d: Vec3) -> Vec3 {
    let mut proj: Vec<(f64, usize)> = pts.iter().enumerate().map(|(n, p)| (dot(*p, d), n)).collect();
    proj.sort_by(|a, b| b.0.total_cmp(&a.0));
    let top = (proj.len() / 200).max(1);
    let mut m = [0.0; 3];
    for &(_, idx) in &proj[..top] {
        for a in 0..3 {
            m[a] += pts[idx][a] / top as f64;
        }
    }
    m
}

fn in_mask(set: &std::collections::HashSet<[usize; 3]>, g: &crate::volume::Geometry, p: Vec3) -> bool {
    let f = g.lps_to_index(p);
    let idx = [f[0].round(), f[1].round(), f[2].round()];
    if idx.iter().zip(g.dims).any(|(v, d)| *v < 0.0 || *v >= d as f64) {
        return false;
    }
    set.contains(&[idx[0] as usize, idx[1] as usize, idx[2] as usize])
}

fn anterior_surface(grid: &Grid, h: &HeartModel, mask: &[[usize; 3]]) -> Vec<Vec3> {
    let set: std::collections::HashSet<[usize; 3]> = mask.iter().copied().collect();
    let g = grid.g;
    let mut out = Vec::new();
    let step_z = 2.5;
    let mut z = h.bbox[0][2];
    while z <= h.bbox[1][2] {
        let mut x = h.bbox[0][0];
        while x <= h.bbox[1][0] {
            let mut y = h.bbox[0][1] - 2.0;
            while y <= h.bbox[1][1] {
                if in_mask(&set, g, [x, y, z]) {
                    out.push([x, y, z]);
                    break;
                }
                y += 0.5 * g.spacing[1];
            }
            x += 2.5;
        }
        z += step_z;
    }
    out
}

/// The LAD estimate on a heart: per axial level, the anterior interventricular groove is the deepest concavity of the
/// heart's anterior outline (between the right ventricle in front and the left ventricle on the left), traced from
/// the apex up: the first level's within [`GROOVE_WINDOW_MM`] of the geometric estimate ([`lad_on_axis`], the
/// prior), every next one's within [`GROOVE_STEP_MM`] of the last found (so that the trace does not jump to the
/// atrioventricular groove at the base), measured against chords of 3 to
/// [`GROOVE_CHORD_MM`] half-width and at least [`GROOVE_MIN_DEPTH_MM`] deep, so that a notch in a sloping outline
/// counts too; the LAD point lies 1 mm in front of the outline there. The points from the top of the mask to the
/// apex are smoothed by a spline; with fewer than 5 levels the geometric estimate is used.
pub fn lad(grid: &Grid, heart: &Heart, config: &FitConfig, warnings: &mut Vec<String>) -> Option<TargetCurve> {
    let h = &heart.model;
    let g = grid.g;
    let [ni, _, nk] = g.dims;
    let mut by_k: Vec<Vec<(usize, usize)>> = vec![Vec::new(); nk];
    for &[i, j, k] in &heart.mask {
        by_k[k].push((i, j));
    }
    let ks: Vec<usize> = (0..nk).filter(|&k| by_k[k].len() > 50).collect();
    let (&k_lo, &k_hi) = (ks.first()?, ks.last()?);
    let span = (k_hi - k_lo) as f64;
    // The geometric estimate is the prior: the groove is looked for within GROOVE_WINDOW_MM of it in x, level by
    // level.
    let prior = geometric_lad_points(grid, heart);
    let prior_x = |z: f64| -> Option<f64> {
        prior
            .iter()
            .min_by(|a, b| (a[2] - z).abs().total_cmp(&(b[2] - z).abs()))
            .filter(|p| (p[2] - z).abs() <= 10.0)
            .map(|p| p[0])
    };
    let chords: Vec<isize> = (1..=((GROOVE_CHORD_MM / g.spacing[0]).round() as isize).max(1))
        .filter(|w| *w as f64 * g.spacing[0] >= 3.0)
        .collect();
    let half = ((1.5 / g.spacing[0]).round() as usize).max(1);
    let mut last_x: Option<f64> = None;
    let mut pts: Vec<Vec3> = Vec::new();
    for &k in &ks {
        // Skip the top 10 % (atria, roots) and the bottom 5 % (diaphragmatic surface).
        let f = (k - k_lo) as f64 / span.max(1.0);
        if !(0.05..=0.9).contains(&f) {
            continue;
        }
        let mut front = vec![usize::MAX; ni];
        for &(i, j) in &by_k[k] {
            front[i] = front[i].min(j);
        }
        // Anteriority a(i) = -j, smoothed over about 3 mm (a groove is 4-10 mm wide).
        let a: Vec<Option<f64>> = (0..ni)
            .map(|i| {
                let vals: Vec<f64> = (i.saturating_sub(half)..=(i + half).min(ni - 1))
                    .filter(|&c| front[c] != usize::MAX)
                    .map(|c| -(front[c] as f64) * g.spacing[1])
                    .collect();
                (vals.len() > half && front[i] != usize::MAX).then(|| vals.iter().sum::<f64>() / vals.len() as f64)
            })
            .collect();
        let z = g.index_to_lps([0.0, 0.0, k as f64])[2];
        let Some(prior_x0) = prior_x(z) else { continue };
        // From the apex up, the groove is traced: each level's search is centred on the last level's groove
        // (GROOVE_STEP_MM either side), the first one on the prior (GROOVE_WINDOW_MM).
        let (x0, window) = match last_x {
            Some(x) => (x, GROOVE_STEP_MM),
            None => (prior_x0, GROOVE_WINDOW_MM),
        };
        let mut best: Option<(f64, usize)> = None;
        for i in 0..ni {
            let Some(ai) = a[i] else { continue };
            let x = g.index_to_lps([i as f64, front[i] as f64, k as f64])[0];
            if (x - x0).abs() > window {
                continue;
            }
            // Concavity: how far the outline lies behind the chord between the points w either side, the largest
            // over the chord half-widths.
            let depth = chords
                .iter()
                .filter_map(|&w| {
                    let (l, r) = (i as isize - w, i as isize + w);
                    if l < 0 || r >= ni as isize {
                        return None;
                    }
                    Some(0.5 * (a[l as usize]? + a[r as usize]?) - ai)
                })
                .fold(f64::NEG_INFINITY, f64::max);
            if depth >= GROOVE_MIN_DEPTH_MM && best.is_none_or(|b| depth > b.0) {
                best = Some((depth, i));
            }
        }
        let Some((_, i)) = best else { continue };
        let surf = g.index_to_lps([i as f64, front[i] as f64, k as f64]);
        last_x = Some(surf[0]);
        let p = add(surf, [0.0, -1.0, 0.0]);
        pts.push(p);
    }
    if pts.len() < 5 {
        return lad_on_axis(grid, heart, config, warnings);
    }
    // Base (superior) to apex (inferior); drop levels whose groove jumps more than 12 mm in x from the median of
    // their neighbours (a dent of another structure), the groove being continuous.
    // The LAD runs left of the midline (levocardia): a notch right of it belongs to the right atrium or the aortic
    // root.
    if let Some(mx) = midline_x(grid, h) {
        pts.retain(|p| p[0] >= mx - LAD_MIDLINE_MARGIN_MM);
    }
    if pts.len() < 5 {
        return lad_on_axis(grid, heart, config, warnings);
    }
    pts.sort_by(|a, b| b[2].total_cmp(&a[2]));
    let xs: Vec<f64> = pts.iter().map(|p| p[0]).collect();
    let keep: Vec<bool> = (0..pts.len())
        .map(|i| {
            let mut nb: Vec<f64> = xs[i.saturating_sub(4)..(i + 5).min(xs.len())].to_vec();
            nb.sort_by(f64::total_cmp);
            (xs[i] - nb[nb.len() / 2]).abs() <= 12.0
        })
        .collect();
    let pts: Vec<Vec3> = pts.iter().zip(&keep).filter(|(_, k)| **k).map(|(p, _)| *p).collect();
    if pts.len() < 5 {
        // A smooth heart (no fat in the groove, or a model): place the groove geometrically.
        return lad_on_axis(grid, heart, config, warnings);
    }
    let how = format!(
        "anterior interventricular groove (deepest concavity of the heart's anterior outline per level, {} levels) on \
         the heart ({})",
        pts.len(),
        h.source
    );
    lad_curve(&pts, config, how)
}

/// The LAD curve through `pts` (base to apex), 20 samples, and its target points on the middle third.
fn lad_curve(pts: &[Vec3], config: &FitConfig, how: String) -> Option<TargetCurve> {
    let curve = resample(pts, 20, 0.0, 1.0)?;
    let targets = resample(&curve, config.lad_points, 1.0 / 3.0, 2.0 / 3.0)?;
    Some(TargetCurve { name: "LAD".into(), curve, targets, provenance: Provenance::Automatic(how) })
}

/// `n` target points on the part [from, to] of a curve (the same rule for automatic and imported curves).
pub fn resample_targets(curve: &[Vec3], n: usize, from: f64, to: f64) -> Option<Vec<Vec3>> {
    resample(curve, n, from, to)
}

/// Move automatic LAD targets onto the heart's anterior surface (1 mm in front of the nearest surface sample at
/// the same height), undoing what smoothing across levels moved off it.
pub fn snap_to_anterior_surface(targets: &mut [Vec3], h: &HeartModel) {
    for t in targets.iter_mut() {
        let best = h
            .anterior_surface
            .iter()
            .filter(|q| (q[2] - t[2]).abs() <= 2.5)
            .min_by(|a, b| ((a[0] - t[0]).abs()).total_cmp(&(b[0] - t[0]).abs()));
        if let Some(q) = best {
            *t = [q[0], q[1] - 1.0, q[2]];
        }
    }
}

/// The LAD where no groove shows: along the heart's long axis (principal axis, turned towards the apex), on the
/// epicardial surface in the anterior direction turned 30 degrees to the patient's left (where the groove lies
/// between the right ventricle in front and the left ventricle), from 20 % to 98 % of the axis.
fn lad_on_axis(grid: &Grid, heart: &Heart, config: &FitConfig, warnings: &mut Vec<String>) -> Option<TargetCurve> {
    let h = &heart.model;
    let pts = geometric_lad_points(grid, heart);
    if pts.len() < 4 {
        warnings.push("LAD: the anterior surface of the heart was not found".into());
        return None;
    }
    warnings
        .push("LAD: no interventricular groove visible; placed geometrically on the heart's anterior surface".into());
    let how = format!(
        "geometric estimate: 30 degrees left of anterior about the heart's long axis ({}); no groove was visible",
        h.source
    );
    lad_curve(&pts, config, how)
}

/// The geometric LAD's points, base to apex (see [`lad_on_axis`]).
fn geometric_lad_points(grid: &Grid, heart: &Heart) -> Vec<Vec3> {
    let h = &heart.model;
    let set: std::collections::HashSet<[usize; 3]> = heart.mask.iter().copied().collect();
    let g = grid.g;
    let a = h.long_axis;
    let (mut tmin, mut tmax) = (f64::INFINITY, f64::NEG_INFINITY);
    for &[i, j, k] in &heart.mask {
        let t = dot(sub(g.index_to_lps([i as f64, j as f64, k as f64]), h.centroid), a);
        tmin = tmin.min(t);
        tmax = tmax.max(t);
    }
    let ant = unit(sub([0.0, -1.0, 0.0], scale(a, dot([0.0, -1.0, 0.0], a))));
    let mut left = crate::volume::cross(a, ant);
    if dot(left, [1.0, 0.0, 0.0]) < 0.0 {
        left = scale(left, -1.0);
    }
    let ang = 30f64.to_radians();
    let dir = unit(add(scale(ant, ang.cos()), scale(left, ang.sin())));
    let mut pts = Vec::new();
    for s in 0..=24 {
        let t = tmin + (tmax - tmin) * (0.2 + 0.78 * s as f64 / 24.0);
        let o = add(h.centroid, scale(a, t));
        let mut r = 0.0;
        let mut last = None;
        while r < 120.0 {
            let p = add(o, scale(dir, r));
            if in_mask(&set, g, p) {
                last = Some(p);
            }
            r += 0.5 * g.spacing[0];
        }
        if let Some(p) = last {
            pts.push(add(p, scale(dir, 1.0)));
        }
    }
    pts
}

#[cfg(test)]
mod markups_tests {
    use super::*;
    use crate::fit::surface::{BodySurface, SkinRing, RAYS};

    fn named(name: &str, pts: Vec<Vec3>) -> NamedPoints {
        NamedPoints { name: name.into(), kind: "Curve".into(), points_lps: pts }
    }

    #[test]
    fn names_match_exactly() {
        let pts = vec![[0.0, -50.0, 0.0], [5.0, -50.0, -20.0], [10.0, -45.0, -40.0]];
        let cfg = FitConfig::default();
        let e = from_markups("f.mrk.json", &[named("LIMA-LAD anastomosis", pts.clone())], &cfg).unwrap_err();
        assert!(e.to_string().contains("\"LIMA-LAD anastomosis\""), "{e}");
        let (lima, lad) = from_markups("f.mrk.json", &[named(" lad ", pts)], &cfg).unwrap();
        assert!(lima.is_none() && lad.is_some(), "case and surrounding space aside, LAD is the LAD");
    }

    #[test]
    fn targets_far_from_the_anatomy_are_refused_with_the_distance() {
        let rings = (0..=20).map(|k| SkinRing {
            z: -200.0 + 10.0 * k as f64,
            centre: [0.0, 0.0],
            radius_mm: vec![150.0; RAYS],
        });
        let body = BodySurface { rings: rings.collect(), posterior_y_mm: 150.0, anterior_y_mm: -150.0 };
        let curve = |pts: Vec<Vec3>| TargetCurve {
            name: "LAD".into(),
            curve: pts,
            targets: vec![],
            provenance: Provenance::Markups("f".into()),
        };
        let inside = curve(vec![[10.0, -60.0, -50.0], [20.0, -50.0, -80.0]]);
        assert!(check_near_anatomy("f", &inside, &body, None).is_ok());
        // Moved 400 mm to the patient's left: 260 mm outside the skin.
        let moved = curve(vec![[10.0, -60.0, -50.0], [410.0, 0.0, -80.0]]);
        let e = check_near_anatomy("f", &moved, &body, None).unwrap_err().to_string();
        assert!(e.contains("point 2") && e.contains("260 mm outside the body surface"), "{e}");
        let above = curve(vec![[0.0, 0.0, 100.0]]);
        let e = check_near_anatomy("f", &above, &body, None).unwrap_err().to_string();
        assert!(e.contains("100 mm beyond the scanned range"), "{e}");
    }
}
