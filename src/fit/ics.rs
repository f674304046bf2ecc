//! The port loci: one smooth curve per intercostal space and side, and the reference lines ports are named by.
//!
//! Definitions (decisions where anatomy texts are informal; each is tested):
//! - **Mid-axillary line (MAL)**: at each level, the vertical line through the most lateral point of the rib cage on
//!   that side (ribs, not skin: arms at the side would otherwise move it), projected onto the skin along x.
//! - **Midclavicular line (MCL)**: the vertical line through the midpoint of the clavicle (its x half-way between
//!   its medial and lateral ends) when the clavicle is labelled; otherwise half-way between the midline and the MAL.
//!   Its point at each level is on the anterior skin at that x.
//! - **Anterior axillary line (AAL)**: at each level, the skin point half-way in angle (seen from the body's
//!   centroid at that level) between the MCL and MAL points.
//! - **ICS curve**: the segment stage's mid-curve between rib k and rib k+1 centrelines, clipped medially at the
//!   sternal border plus a margin (u = 0) and laterally where it crosses the MAL (u = 1), fitted with a cubic B-spline
//!   by normalised arc length, then centred in the space (each point moved along the rib-to-rib direction to half-way
//!   between the rib edges, twice, refitting each time). The outward normal at u is `t x s` (tangent x the rib-k+1-to-rib-k direction), turned
//!   away from the lung (else to the side where the line through the point leaves the body sooner); the width is the distance from the curve along `+-s` to the first voxel
//!   of rib k and rib k+1; the skin point is where the ray along the normal leaves the body.
//! - A port's position along its ICS is described relative to the line crossings: "2.0 cm medial to the AAL".

use serde::{Deserialize, Serialize};

use super::site::SiteGrid;
use super::surface::BodySurface;
use super::v::*;
use super::{FitConfig, Grid, Spline};
use crate::labels::{self, Side};
use crate::segment::RibsReport;
use crate::volume::{cross, dot, Vec3};

/// One sample along an ICS curve.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IcsSample {
    pub u: f64,
    pub point: Vec3,
    pub tangent: Vec3,
    /// Outward unit normal of the chest wall.
    pub normal: Vec3,
    /// Unit direction along the chest wall towards rib k (perpendicular to the tangent).
    pub up: Vec3,
    /// Rib edge to rib edge, mm (None when a rib edge was not found within 40 mm).
    pub width_mm: Option<f64>,
    /// Distance from the curve to rib k above and rib k+1 below, mm.
    pub clearance_upper_mm: Option<f64>,
    pub clearance_lower_mm: Option<f64>,
    /// Where the line through the point along the normal leaves the skin.
    pub skin_point: Option<Vec3>,
    pub depth_mm: Option<f64>,
    /// What surrounds the point in the label map ([`super::site::probe`]): the planner keeps its ports where this
    /// passes its rules.
    pub site: super::site::PortSite,
}

/// Where an ICS curve crosses a reference line.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LineCrossing {
    /// "MCL", "AAL" or "MAL".
    pub line: String,
    pub u: f64,
    pub point: Vec3,
    /// In-plane distance between the curve and the line at the crossing, mm (small when it really crosses).
    pub miss_mm: f64,
}

/// One fitted intercostal space.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IcsCurve {
    pub side: Side,
    pub number: u8,
    /// How sure the space's number is, from segment (`IcsInfo::numbering_confidence`).
    #[serde(default = "one")]
    pub numbering_confidence: f64,
    /// Why it is not sure, empty when it is.
    #[serde(default)]
    pub numbering_note: String,
    pub spline: Spline,
    pub length_mm: f64,
    pub samples: Vec<IcsSample>,
    pub crossings: Vec<LineCrossing>,
}

fn one() -> f64 {
    1.0
}

/// A reference line: one skin point per level.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReferenceLine {
    pub side: Side,
    /// "MCL", "AAL" or "MAL".
    pub name: String,
    /// Skin points, lowest z first.
    pub points: Vec<Vec3>,
}

impl ReferenceLine {
    /// The line's point at height `z` (interpolated; clamped to its ends).
    pub fn at(&self, z: f64) -> Option<Vec3> {
        let p = &self.points;
        if p.is_empty() {
            return None;
        }
        if z <= p[0][2] {
            return Some(p[0]);
        }
        for w in p.windows(2) {
            if z <= w[1][2] {
                let t = if w[1][2] > w[0][2] { (z - w[0][2]) / (w[1][2] - w[0][2]) } else { 0.0 };
                return Some(lerp(w[0], w[1], t));
            }
        }
        p.last().copied()
    }
}

impl IcsCurve {
    /// Point at `u`.
    pub fn point(&self, u: f64) -> Vec3 {
        self.spline.point(u)
    }

    /// Sample nearest `u` (samples are evenly spaced in u).
    pub fn sample_near(&self, u: f64) -> &IcsSample {
        let n = self.samples.len();
        let i = ((u.clamp(0.0, 1.0) * (n - 1) as f64).round() as usize).min(n - 1);
        &self.samples[i]
    }

    /// Outward normal at `u` (interpolated between samples and renormalised).
    pub fn normal(&self, u: f64) -> Vec3 {
        let n = self.samples.len();
        let f = u.clamp(0.0, 1.0) * (n - 1) as f64;
        let i = (f.floor() as usize).min(n - 2);
        unit(lerp(self.samples[i].normal, self.samples[i + 1].normal, f - i as f64))
    }

    /// Direction towards rib k at `u` (interpolated between samples and renormalised).
    pub fn up(&self, u: f64) -> Vec3 {
        let n = self.samples.len();
        let f = u.clamp(0.0, 1.0) * (n - 1) as f64;
        let i = (f.floor() as usize).min(n - 2);
        unit(lerp(self.samples[i].up, self.samples[i + 1].up, f - i as f64))
    }

    /// "2.0 cm medial to the AAL"-style description of the point at `u`, relative to the nearest crossing.
    pub fn describe(&self, u: f64) -> String {
        let ordinal = ordinal(self.number);
        let base = format!("{} {} ICS", self.side.name(), ordinal);
        let best = self
            .crossings
            .iter()
            .filter(|c| c.miss_mm < 15.0)
            .min_by(|a, b| (a.u - u).abs().total_cmp(&(b.u - u).abs()));
        match best {
            None => format!("{base}, {:.0} % of the way from the sternal border to the mid-axillary line", 100.0 * u),
            Some(c) => {
                let d_mm = (u - c.u) * self.length_mm;
                if d_mm.abs() < 5.0 {
                    format!("{base}, on the {}", long_name(&c.line))
                } else {
                    let dir = if d_mm < 0.0 { "medial" } else { "lateral" };
                    format!("{base}, {:.1} cm {dir} to the {}", d_mm.abs() / 10.0, long_name(&c.line))
                }
            }
        }
    }
}

/// "3rd", "5th", ...
pub fn ordinal(n: u8) -> String {
    let suffix = match (n % 10, n % 100) {
        (1, x) if x != 11 => "st",
        (2, x) if x != 12 => "nd",
        (3, x) if x != 13 => "rd",
        _ => "th",
    };
    format!("{n}{suffix}")
}

fn long_name(line: &str) -> &'static str {
    match line {
        "MCL" => "midclavicular line",
        "AAL" => "anterior axillary line",
        _ => "mid-axillary line",
    }
}

/// Per-level facts the reference lines are built from.
struct Level {
    z: f64,
    k: usize,
    centre: [f64; 2],
}

fn lateral_rib_point(grid: &Grid, k: usize, side: Side) -> Option<Vec3> {
    let g = grid.g;
    let [ni, nj, _] = g.dims;
    let mut best: Option<(f64, Vec3)> = None;
    for j in 0..nj {
        for i in 0..ni {
            if let Some((s, _)) = labels::rib_of_label(grid.labels[[k, j, i]]) {
                if s == side {
                    let p = g.index_to_lps([i as f64, j as f64, k as f64]);
                    let lat = p[0] * side.sign();
                    if best.is_none_or(|b| lat > b.0) {
                        best = Some((lat, p));
                    }
                }
            }
        }
    }
    best.map(|b| b.1)
}

/// Walk from `from` along `dir` and return the last point inside the body within `max_mm`.
fn skin_along(grid: &Grid, from: Vec3, dir: Vec3, max_mm: f64) -> Option<Vec3> {
    let step = 0.5 * grid.g.spacing[0].min(grid.g.spacing[1]);
    let mut last = None;
    let mut t = 0.0;
    while t <= max_mm {
        let p = add(from, scale(dir, t));
        if grid.inside_body(p) {
            last = Some(p);
        }
        t += step;
    }
    last
}

fn clavicle_mid_x(grid: &Grid, side: Side) -> Option<f64> {
    let lab = if side == Side::Left { labels::CLAVICLE_LEFT } else { labels::CLAVICLE_RIGHT };
    let g = grid.g;
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut n = 0usize;
    for ((k, j, i), &l) in grid.labels.indexed_iter() {
        if l == lab {
            let x = g.index_to_lps([i as f64, j as f64, k as f64])[0];
            lo = lo.min(x);
            hi = hi.max(x);
            n += 1;
        }
    }
    (n > 100).then_some(0.5 * (lo + hi))
}

/// The MCL, AAL and MAL on each side, over the levels the ribs span.
pub fn reference_lines(
    grid: &Grid,
    ribs: &RibsReport,
    body: &BodySurface,
    warnings: &mut Vec<String>,
) -> Vec<ReferenceLine> {
    let g = grid.g;
    // The lines are drawn over the chest wall below rib 1 (above, the shoulders and clavicles make "lateral-most"
    // meaningless) where ribs 2 and lower are numbered, else over every numbered rib.
    let mid_ribs: Vec<f64> = ribs
        .ribs
        .iter()
        .filter(|r| r.number.is_some_and(|n| n >= 2))
        .flat_map(|r| [r.bbox[0][2], r.bbox[1][2]])
        .collect();
    let zs: Vec<f64> = if mid_ribs.len() >= 4 {
        mid_ribs
    } else {
        ribs.ribs.iter().filter(|r| r.number.is_some()).flat_map(|r| [r.bbox[0][2], r.bbox[1][2]]).collect()
    };
    if zs.is_empty() {
        warnings.push("no numbered rib: reference lines not computed".into());
        return vec![];
    }
    let (zlo, zhi) =
        (zs.iter().cloned().fold(f64::INFINITY, f64::min), zs.iter().cloned().fold(f64::NEG_INFINITY, f64::max));
    let mut levels = Vec::new();
    for ring in &body.rings {
        if ring.z < zlo || ring.z > zhi {
            continue;
        }
        let k = g.lps_to_index([0.0, 0.0, ring.z])[2].round().clamp(0.0, (g.dims[2] - 1) as f64) as usize;
        levels.push(Level { z: ring.z, k, centre: ring.centre });
    }
    let mut out = Vec::new();
    for side in Side::BOTH {
        let clav = clavicle_mid_x(grid, side);
        if clav.is_none() {
            warnings.push(format!(
                "{} clavicle not labelled: midclavicular line placed half-way between the midline and the mid-axillary line",
                side.name()
            ));
        }
        let (mut mcl, mut aal, mut mal) = (vec![], vec![], vec![]);
        for lv in &levels {
            let Some(rib) = lateral_rib_point(grid, lv.k, side) else { continue };
            // MAL: from the lateral-most rib point outward along x to the skin.
            let Some(mal_p) = skin_along(grid, rib, [side.sign(), 0.0, 0.0], 80.0) else { continue };
            let x_mcl = clav.unwrap_or(0.5 * (lv.centre[0] + mal_p[0]));
            // MCL: the anterior skin at x_mcl (walk posteriorly from the front of the grid to the first body voxel).
            let front = [x_mcl, body.anterior_y_mm - 20.0, lv.z];
            let Some(mcl_p) = first_inside(grid, front, [0.0, 1.0, 0.0], 400.0) else { continue };
            // AAL: half-way in angle between the MCL and MAL points, on the skin.
            let a1 = (mcl_p[1] - lv.centre[1]).atan2(mcl_p[0] - lv.centre[0]);
            let a2 = (mal_p[1] - lv.centre[1]).atan2(mal_p[0] - lv.centre[0]);
            let mut da = a2 - a1;
            while da > std::f64::consts::PI {
                da -= std::f64::consts::TAU;
            }
            while da < -std::f64::consts::PI {
                da += std::f64::consts::TAU;
            }
            let am = a1 + 0.5 * da;
            let c = [lv.centre[0], lv.centre[1], lv.z];
            let Some(aal_p) = skin_along(grid, c, [am.cos(), am.sin(), 0.0], 400.0) else { continue };
            mcl.push(mcl_p);
            aal.push(aal_p);
            mal.push(mal_p);
        }
        for (name, pts) in [("MCL", mcl), ("AAL", aal), ("MAL", mal)] {
            let pts = smooth_line(&pts);
            if pts.len() >= 2 {
                out.push(ReferenceLine { side, name: name.into(), points: pts });
            } else {
                warnings.push(format!("{} {name}: too few levels to draw it", side.name()));
            }
        }
    }
    out
}

/// Running median (5 levels) of x and y along a line: a reference line is straight and vertical on the skin, the
/// per-level estimates are not.
fn smooth_line(pts: &[Vec3]) -> Vec<Vec3> {
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    (0..pts.len())
        .map(|i| {
            let w = &pts[i.saturating_sub(2)..(i + 3).min(pts.len())];
            let mut xs: Vec<f64> = w.iter().map(|p| p[0]).collect();
            let mut ys: Vec<f64> = w.iter().map(|p| p[1]).collect();
            [med(&mut xs), med(&mut ys), pts[i][2]]
        })
        .collect()
}

fn first_inside(grid: &Grid, from: Vec3, dir: Vec3, max_mm: f64) -> Option<Vec3> {
    let step = 0.5 * grid.g.spacing[0].min(grid.g.spacing[1]);
    let mut t = 0.0;
    while t <= max_mm {
        let p = add(from, scale(dir, t));
        if grid.inside_body(p) {
            return Some(p);
        }
        t += step;
    }
    None
}

/// Per slice, the x range of the sternum (min, max), if labelled there.
pub fn sternum_extents(grid: &Grid) -> Vec<Option<(f64, f64)>> {
    let g = grid.g;
    let mut out = vec![None; g.dims[2]];
    for ((k, j, i), &l) in grid.labels.indexed_iter() {
        if l == labels::STERNUM {
            let x = g.index_to_lps([i as f64, j as f64, k as f64])[0];
            let e: &mut Option<(f64, f64)> = &mut out[k];
            *e = Some(e.map_or((x, x), |(a, b)| (a.min(x), b.max(x))));
        }
    }
    out
}

/// The sternal border on `side` at height z (from [`sternum_extents`]).
pub fn sternal_border(grid: &Grid, extents: &[Option<(f64, f64)>], z: f64, side: Side) -> Option<f64> {
    let k = grid.g.lps_to_index([0.0, 0.0, z])[2].round();
    if k < 0.0 || k >= extents.len() as f64 {
        return None;
    }
    extents[k as usize].map(|(lo, hi)| if side == Side::Left { hi } else { lo })
}

/// Distance from `p` along `dir` to the first voxel with one of the `wanted` labels, up to `max_mm`.
fn distance_to_label(grid: &Grid, p: Vec3, dir: Vec3, wanted: &[u8], max_mm: f64) -> Option<f64> {
    let step = 0.25 * grid.g.spacing[0].min(grid.g.spacing[1]);
    let mut t = 0.0;
    while t <= max_mm {
        if wanted.contains(&grid.label(add(p, scale(dir, t)))) {
            return Some(t);
        }
        t += step;
    }
    None
}

/// Half-way between the edges of the bounding ribs (or their cartilages) along `s_dir` (pointing to the upper rib);
/// a point inside a bounding rib is first walked out of it. Unchanged when an edge is not found within 40 mm.
fn centre_in_space(grid: &Grid, p: Vec3, s_dir: Vec3, upper: u8, lower: u8) -> Vec3 {
    let mut p = p;
    let step = 0.25 * grid.g.spacing[0].min(grid.g.spacing[1]);
    for _ in 0..80 {
        let l = grid.label(p);
        if l == upper {
            p = add(p, scale(s_dir, -step));
        } else if l == lower {
            p = add(p, scale(s_dir, step));
        } else {
            break;
        }
    }
    let up = distance_to_label(grid, p, s_dir, &[upper, labels::COSTAL_CARTILAGE], 40.0);
    let down = distance_to_label(grid, p, scale(s_dir, -1.0), &[lower, labels::COSTAL_CARTILAGE], 40.0);
    match (up, down) {
        (Some(a), Some(b)) => add(p, scale(s_dir, 0.5 * (a - b))),
        _ => p,
    }
}

/// Fit every ICS the segmentation provides.
pub fn fit_all(
    grid: &Grid,
    sites: &SiteGrid,
    ribs: &RibsReport,
    lines: &[ReferenceLine],
    body: &BodySurface,
    config: &FitConfig,
    warnings: &mut Vec<String>,
) -> Vec<IcsCurve> {
    let mut out = Vec::new();
    let sternum = sternum_extents(grid);
    for ics in &ribs.ics {
        let (side, k) = (ics.side, ics.number);
        let upper = ribs.ribs.iter().find(|r| r.side == side && r.number == Some(k));
        let lower = ribs.ribs.iter().find(|r| r.side == side && r.number == Some(k + 1));
        let (Some(upper), Some(lower)) = (upper, lower) else {
            warnings.push(format!("{} ICS {k}: rib {k} or {} missing", side.name(), k + 1));
            continue;
        };
        match fit_one(grid, sites, &sternum, ics, &upper.centreline, &lower.centreline, lines, body, config) {
            Ok(c) => out.push(c),
            Err(why) => warnings.push(format!("{} ICS {k}: {why}", side.name())),
        }
    }
    out
}

fn fit_one(
    grid: &Grid,
    sites: &SiteGrid,
    sternum: &[Option<(f64, f64)>],
    ics: &crate::segment::IcsInfo,
    upper: &[Vec3],
    lower: &[Vec3],
    lines: &[ReferenceLine],
    body: &BodySurface,
    config: &FitConfig,
) -> Result<IcsCurve, String> {
    let side = ics.side;
    let mal = lines.iter().find(|l| l.side == side && l.name == "MAL");
    // Clip: medially at the sternal border + margin, laterally where the curve passes the MAL (in y).
    let mut pts = Vec::new();
    let mut passed_lateral_max = false;
    let mut best_lat = f64::NEG_INFINITY;
    // Walk from the anterior (sternal) end, whichever way the segment stage ordered the curve.
    let mut mid = ics.mid_curve.clone();
    if mid.len() >= 2 && mid[0][1] > mid[mid.len() - 1][1] {
        mid.reverse();
    }
    for p in &mid {
        if let Some(b) = sternal_border(grid, sternum, p[2], side) {
            if (p[0] - b) * side.sign() < config.sternal_margin_mm {
                continue;
            }
        }
        if let Some(m) = mal.and_then(|m| m.at(p[2])) {
            if p[1] > m[1] {
                break;
            }
        } else {
            // No MAL at this level: stop at the curve's most lateral point.
            let lat = p[0] * side.sign();
            if lat < best_lat - 2.0 {
                passed_lateral_max = true;
            }
            best_lat = best_lat.max(lat);
            if passed_lateral_max {
                break;
            }
        }
        pts.push(*p);
    }
    if pts.len() < 4 {
        return Err(format!(
            "only {} mid-curve point(s) between the sternal border and the mid-axillary line",
            pts.len()
        ));
    }
    let upper_label = labels::rib(side, ics.number);
    let lower_label = labels::rib(side, ics.number + 1);
    let mut spline = Spline::fit(&pts, config.ics_control_points).map_err(|e| e.to_string())?;
    // Centre the curve in the space: move each point along the rib-to-rib direction to half-way between the rib
    // edges (out of a rib first, if the mid-curve between centrelines clipped one), then refit; twice.
    for _ in 0..2 {
        let centred: Vec<Vec3> = (0..=40)
            .map(|s| {
                let u = s as f64 / 40.0;
                let p = spline.point(u);
                let t = spline.tangent(u);
                match (closest_on_polyline(upper, p), closest_on_polyline(lower, p)) {
                    (Some((qu, _)), Some((ql, _))) => {
                        let sd = sub(qu, ql);
                        let sd = unit(sub(sd, scale(t, dot(sd, t))));
                        centre_in_space(grid, p, sd, upper_label, lower_label)
                    }
                    _ => p,
                }
            })
            .collect();
        spline = Spline::fit(&centred, config.ics_control_points).map_err(|e| e.to_string())?;
    }
    // Where smoothing still clips a bounding rib (typically at the sternal end, where the space narrows between
    // cartilages) or an end reaches the skin, keep the longest usable stretch and refit to it.
    // A usable locus point is clear of both ribs and at least 3 mm inside the body in every axis direction (a
    // point on the skin, e.g. in the fold between the arm and the chest wall, is no intercostal position).
    let usable = |p: Vec3| {
        let l = grid.label(p);
        l != upper_label
            && l != lower_label
            && [[3.0, 0.0, 0.0], [-3.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, -3.0, 0.0], [0.0, 0.0, 3.0], [0.0, 0.0, -3.0]]
                .iter()
                .all(|d| grid.inside_body(add(p, *d)))
    };
    let clear_of_ribs = |sp: &Spline| (0..=200).all(|s| usable(sp.point(s as f64 / 200.0)));
    for _ in 0..4 {
        let clear: Vec<bool> = (0..=200).map(|s| usable(spline.point(s as f64 / 200.0))).collect();
        if clear.iter().all(|c| *c) {
            break;
        }
        let (mut best, mut start) = ((0usize, 0usize), None);
        for (i, &c) in clear.iter().chain(std::iter::once(&false)).enumerate() {
            match (c, start) {
                (true, None) => start = Some(i),
                (false, Some(s0)) => {
                    if i - s0 > best.1 - best.0 {
                        best = (s0, i);
                    }
                    start = None;
                }
                _ => {}
            }
        }
        if best.1 - best.0 < 10 {
            return Err("the curve between the rib centrelines runs through the ribs".into());
        }
        let kept: Vec<Vec3> = (best.0..best.1).map(|s| spline.point(s as f64 / 200.0)).collect();
        spline = Spline::fit(&kept, config.ics_control_points).map_err(|e| e.to_string())?;
    }
    if !clear_of_ribs(&spline) {
        return Err("no smooth curve clear of both ribs and under the skin was found between them".into());
    }
    let length_mm = spline.length();
    if length_mm < 20.0 {
        return Err(format!(
            "only {length_mm:.0} mm between the sternal border and the mid-axillary line: no port locus"
        ));
    }
    let n = config.ics_samples.max(2);
    let mut samples = Vec::with_capacity(n);
    for s in 0..n {
        let u = s as f64 / (n - 1) as f64;
        let p = spline.point(u);
        let t = spline.tangent(u);
        let (qu, _) = closest_on_polyline(upper, p).ok_or("empty rib centreline")?;
        let (ql, _) = closest_on_polyline(lower, p).ok_or("empty rib centreline")?;
        let mut s_dir = sub(qu, ql);
        // Make the superior direction perpendicular to the tangent.
        s_dir = unit(sub(s_dir, scale(t, dot(s_dir, t))));
        let mut nrm = unit(cross(t, s_dir));
        // Outward is away from the lung: the line through the point meets lung within 60 mm on the inner side only.
        // Where neither or both sides meet lung (the costal margin, over the heart or liver), outward is the side
        // on which the line leaves the body sooner (the other way crosses the trunk); this also holds at the apex,
        // where the wall faces up rather than away from the body's axis.
        let lung_within = |d: Vec3| {
            (1..=240).any(|t| {
                let l = grid.label(add(p, scale(d, 0.25 * t as f64)));
                labels::is_lung(l)
            })
        };
        let (fwd_lung, back_lung) = (lung_within(nrm), lung_within(scale(nrm, -1.0)));
        let flip = if fwd_lung != back_lung {
            fwd_lung
        } else {
            let exit = |d: Vec3| skin_along(grid, p, d, 400.0).map(|q| dist(q, p)).unwrap_or(0.0);
            exit(scale(nrm, -1.0)) < exit(nrm)
        };
        if flip {
            nrm = scale(nrm, -1.0);
        }
        // The space is bounded by the ribs and, towards the sternum, by their costal cartilages.
        let up = distance_to_label(grid, p, s_dir, &[upper_label, labels::COSTAL_CARTILAGE], 40.0);
        let down = distance_to_label(grid, p, scale(s_dir, -1.0), &[lower_label, labels::COSTAL_CARTILAGE], 40.0);
        let width_mm = match (up, down) {
            (Some(a), Some(b)) => Some(a + b),
            _ => None,
        };
        let skin_point = skin_along(grid, p, nrm, 120.0);
        let depth_mm = skin_point.map(|q| dist(q, p));
        samples.push(IcsSample {
            u,
            point: p,
            tangent: t,
            normal: nrm,
            up: s_dir,
            site: Default::default(),
            width_mm,
            clearance_upper_mm: up,
            clearance_lower_mm: down,
            skin_point,
            depth_mm,
        });
    }
    // Each sample's site in the label map (probed in parallel; the result does not depend on the threads).
    {
        use rayon::prelude::*;
        samples.par_iter_mut().for_each(|s| s.site = super::site::probe(sites, side, s.point, s.up, s.normal));
    }
    let mut crossings = Vec::new();
    for l in lines.iter().filter(|l| l.side == side) {
        let mut best: Option<(f64, f64, Vec3)> = None;
        for s in 0..=200 {
            let u = s as f64 / 200.0;
            let p = spline.point(u);
            let Some(q) = l.at(p[2]) else { continue };
            // The line runs on the skin, the curve at rib depth: compare them by angle about the body's centre at
            // that level (the line projected radially onto the rib cage), as arc length at the curve's radius.
            let c = ring_centre(body, p[2]);
            let (ap, aq) = ((p[1] - c[1]).atan2(p[0] - c[0]), (q[1] - c[1]).atan2(q[0] - c[0]));
            let da = (ap - aq + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
            let d = da.abs() * ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt();
            if best.is_none_or(|b| d < b.0) {
                best = Some((d, u, p));
            }
        }
        if let Some((miss, u, p)) = best {
            crossings.push(LineCrossing { line: l.name.clone(), u, point: p, miss_mm: miss.max(0.0) });
        }
    }
    Ok(IcsCurve {
        side,
        number: ics.number,
        numbering_confidence: ics.numbering_confidence,
        numbering_note: ics.numbering_note.clone(),
        spline,
        length_mm,
        samples,
        crossings,
    })
}

/// The body's centroid (x, y) at the ring nearest `z`.
fn ring_centre(body: &BodySurface, z: f64) -> [f64; 2] {
    body.rings.iter().min_by(|a, b| (a.z - z).abs().total_cmp(&(b.z - z).abs())).map(|r| r.centre).unwrap_or([0.0, 0.0])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ordinals() {
        assert_eq!(ordinal(1), "1st");
        assert_eq!(ordinal(2), "2nd");
        assert_eq!(ordinal(3), "3rd");
        assert_eq!(ordinal(4), "4th");
        assert_eq!(ordinal(11), "11th");
        assert_eq!(ordinal(12), "12th");
    }

    #[test]
    fn reference_line_interpolates_in_z() {
        let l =
            ReferenceLine { side: Side::Left, name: "AAL".into(), points: vec![[0.0, 0.0, 0.0], [10.0, 0.0, 10.0]] };
        assert_eq!(l.at(5.0), Some([5.0, 0.0, 5.0]));
        assert_eq!(l.at(-3.0), Some([0.0, 0.0, 0.0]));
        assert_eq!(l.at(30.0), Some([10.0, 0.0, 10.0]));
    }

    #[test]
    fn port_descriptions() {
        let spline = Spline::fit(&[[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]], 4).unwrap();
        let c = IcsCurve {
            side: Side::Left,
            number: 5,
            numbering_confidence: 1.0,
            numbering_note: String::new(),
            spline,
            length_mm: 100.0,
            samples: vec![],
            crossings: vec![LineCrossing { line: "AAL".into(), u: 0.6, point: [60.0, 0.0, 0.0], miss_mm: 1.0 }],
        };
        assert_eq!(c.describe(0.4), "left 5th ICS, 2.0 cm medial to the anterior axillary line");
        assert_eq!(c.describe(0.75), "left 5th ICS, 1.5 cm lateral to the anterior axillary line");
        assert_eq!(c.describe(0.62), "left 5th ICS, on the anterior axillary line");
    }
}
