//! Port sites: what surrounds a candidate remote centre of motion in the label map.
//!
//! A port is cut through the intercostal muscle between the two ribs its space is named for, clear of bone and
//! cartilage, away from the sternal border (the internal thoracic vessels run 1-2 cm lateral to it), and its trocar
//! enters through skin that the CT actually shows. [`probe`] measures each of these at one point:
//! - **bone clearance**: the distance from the point to the nearest voxel (its box, not its centre: with 5 mm
//!   slices the centre can be 2.5 mm further than the bone) labelled bone or cartilage of any kind;
//! - **the ribs above and below**: rays in a fan about the chest wall's superior direction (and about the inferior
//!   one) report the first bone they meet; a rib's own voxels give its number, costal cartilage is traced through
//!   the cartilage to the rib it grows from (breadth first, so the nearest rib along the cartilage);
//! - **the sternum**: the distance to its nearest voxel;
//! - **the skin entry**: the first point along the outward normal where the body ends. It is imaged skin when the
//!   body ends in air inside the field of view; not where the field of view cuts the body (the point is within
//!   [`FOV_EDGE_MM`] of the image's edge, or beyond it lies padding below [`PADDING_HU`], outside the reconstruction
//!   circle), nor where it meets the table.
//!
//! The fit stage probes every ICS sample (the planner keeps its ports to the stretch that passes); the planner's
//! verification probes the final remote centres again on the label map. The thresholds are the planner's
//! (`[plan]` in the procedure file): this module measures, [`PortSite::failures`] judges.
//!
//! Deliberately not done: telling intercostal muscle from fat, or locating the internal thoracic vessels, the
//! intercostal neurovascular bundle or the pleura; a non-contrast CT does not show them reliably, and the margins
//! stand in for them.

use std::collections::{HashMap, VecDeque};

use ndarray::Array3;
use serde::{Deserialize, Serialize};

use super::v::{add, dist, scale, sub, unit};
use crate::labels::{self, Side};
use crate::volume::{cross, dot, Geometry, Vec3};

/// Bone is searched for this far from the point, mm; a clearance of this value means "none nearer".
pub const BONE_SEARCH_MM: f64 = 15.0;
/// The fan rays look for the ribs above and below this far, mm (ICS are 10-25 mm wide).
pub const RIB_SEARCH_MM: f64 = 40.0;
/// The skin entry is looked for this far along the outward normal, mm (the chest wall is at most 8-10 cm thick).
pub const SKIN_SEARCH_MM: f64 = 150.0;
/// A skin point closer than this to the image's in-plane edge is where the field of view cuts the body, mm.
pub const FOV_EDGE_MM: f64 = 5.0;
/// HU below which a voxel is padding (outside the reconstruction circle), not air (about -1000 HU).
pub const PADDING_HU: i16 = -1100;

/// Bone or cartilage of any kind: a port's cannula cannot pass through it.
pub fn is_hard(label: u8) -> bool {
    labels::rib_of_label(label).is_some()
        || labels::is_spine(label)
        || matches!(
            label,
            labels::STERNUM
                | labels::COSTAL_CARTILAGE
                | labels::OTHER_BONE
                | labels::SCAPULA_LEFT
                | labels::SCAPULA_RIGHT
                | labels::CLAVICLE_LEFT
                | labels::CLAVICLE_RIGHT
        )
}

/// The label map a probe reads, with what every probe needs computed once: the sternum's surface voxels and the
/// rib each costal cartilage voxel grows from.
#[derive(Debug, Clone)]
pub struct SiteGrid<'a> {
    pub g: &'a Geometry,
    pub labels: &'a Array3<u8>,
    pub hu: &'a Array3<i16>,
    /// Centres of the sternum's voxels that have a non-sternum 6-neighbour (the nearest point of a solid is on its
    /// surface), LPS mm.
    sternum: Vec<Vec3>,
    /// Costal cartilage voxel (flat index) -> the rib label it grows from: breadth first through the cartilage (6
    /// neighbours) from the cartilage voxels touching a rib, so each voxel gets the nearest rib along the cartilage.
    cartilage_owner: HashMap<usize, u8>,
}

impl<'a> SiteGrid<'a> {
    /// One pass over the map for the sternum and the cartilage, then the cartilage's breadth-first ownership.
    pub fn new(g: &'a Geometry, labels: &'a Array3<u8>, hu: &'a Array3<i16>) -> Self {
        let (nk, nj, ni) = labels.dim();
        let flat = labels.as_slice().expect("contiguous label map");
        let neighbours = |v: usize| {
            let (k, j, i) = (v / (nj * ni), (v / ni) % nj, v % ni);
            [
                (i > 0).then(|| v - 1),
                (i + 1 < ni).then(|| v + 1),
                (j > 0).then(|| v - ni),
                (j + 1 < nj).then(|| v + ni),
                (k > 0).then(|| v - ni * nj),
                (k + 1 < nk).then(|| v + ni * nj),
            ]
        };
        let mut sternum = Vec::new();
        let mut owner = HashMap::new();
        let mut queue = VecDeque::new();
        for (v, &l) in flat.iter().enumerate() {
            if l == labels::STERNUM {
                if neighbours(v).iter().any(|w| w.is_none_or(|w| flat[w] != labels::STERNUM)) {
                    let (k, j, i) = (v / (nj * ni), (v / ni) % nj, v % ni);
                    sternum.push(g.index_to_lps([i as f64, j as f64, k as f64]));
                }
            } else if l == labels::COSTAL_CARTILAGE {
                if let Some(r) =
                    neighbours(v).iter().flatten().map(|&w| flat[w]).find(|&m| labels::rib_of_label(m).is_some())
                {
                    owner.insert(v, r);
                    queue.push_back(v);
                }
            }
        }
        while let Some(v) = queue.pop_front() {
            let r = owner[&v];
            for w in neighbours(v).into_iter().flatten() {
                if flat[w] == labels::COSTAL_CARTILAGE && !owner.contains_key(&w) {
                    owner.insert(w, r);
                    queue.push_back(w);
                }
            }
        }
        SiteGrid { g, labels, hu, sternum, cartilage_owner: owner }
    }

    fn index(&self, p: Vec3) -> Option<[usize; 3]> {
        self.g.nearest_index(p)
    }

    fn label_at(&self, [i, j, k]: [usize; 3]) -> u8 {
        self.labels[[k, j, i]]
    }

    /// The number of the rib of `side` that the cartilage voxel at `idx` grows from.
    fn cartilage_rib(&self, side: Side, [i, j, k]: [usize; 3]) -> Option<u8> {
        let [ni, nj, _] = self.g.dims;
        let r = *self.cartilage_owner.get(&((k * nj + j) * ni + i))?;
        labels::rib_of_label(r).filter(|(s, _)| *s == side).map(|(_, n)| n)
    }
}

/// What surrounds one point (see the module doc).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PortSite {
    /// Distance to the nearest bone or cartilage voxel, mm ([`BONE_SEARCH_MM`] when none is nearer).
    pub bone_clearance_mm: f64,
    /// That voxel's label name ("rib_left_5", "costal_cartilages"), `None` when none is within the search.
    pub nearest_bone: Option<String>,
    /// Number of the rib met first above (towards rib k of ICS k) on the port's side; `None` when no bone is met
    /// or it is not a numbered rib of that side (see `above`).
    pub rib_above: Option<u8>,
    /// Number of the rib met first below.
    pub rib_below: Option<u8>,
    /// What was met above, in words ("rib 5 at 7.2 mm", "costal cartilage of rib 5 at 4.0 mm", "nothing within 40 mm").
    pub above: String,
    /// What was met below, in words.
    pub below: String,
    /// Distance to the nearest sternum voxel, mm (`None`: no sternum in the label map).
    pub sternum_distance_mm: Option<f64>,
    /// Where the outward normal leaves the body, LPS mm.
    pub skin_entry: Option<Vec3>,
    /// The skin entry is skin the CT shows (see the module doc).
    pub skin_imaged: bool,
    /// Why it is not, empty when it is.
    pub skin_note: String,
}

/// The planner's thresholds on a site.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SiteRules {
    /// Least distance from the remote centre to bone or cartilage, mm.
    pub bone_clearance_mm: f64,
    /// Least distance from the remote centre to the sternum, mm.
    pub sternal_margin_mm: f64,
}

impl PortSite {
    /// Why a port of ICS `number` (between rib `number` and rib `number + 1`) cannot be cut here; empty when it can.
    pub fn failures(&self, number: u8, rules: &SiteRules) -> Vec<String> {
        let mut out = Vec::new();
        if self.bone_clearance_mm < rules.bone_clearance_mm {
            out.push(format!(
                "{:.1} mm from {} (at least {:.1} mm)",
                self.bone_clearance_mm,
                self.nearest_bone.as_deref().unwrap_or("bone"),
                rules.bone_clearance_mm
            ));
        }
        if self.rib_above != Some(number) {
            out.push(format!("above it lies {}, not rib {number}", self.above));
        }
        if self.rib_below != Some(number + 1) {
            out.push(format!("below it lies {}, not rib {}", self.below, number + 1));
        }
        if let Some(d) = self.sternum_distance_mm.filter(|d| *d < rules.sternal_margin_mm) {
            out.push(format!("{d:.0} mm from the sternum (at least {:.0} mm)", rules.sternal_margin_mm));
        }
        if !self.skin_imaged {
            out.push(format!("skin entry not on imaged skin: {}", self.skin_note));
        }
        out
    }
}

/// Probes the point `p` of a port on `side`; `up` points along the chest wall towards the rib above (rib k of ICS
/// k), `outward` out of the chest wall. Both are made orthonormal here.
pub fn probe(grid: &SiteGrid, side: Side, p: Vec3, up: Vec3, outward: Vec3) -> PortSite {
    let n = unit(outward);
    let s = unit(sub(up, scale(n, dot(up, n))));
    let t = cross(s, n);
    let (bone_clearance_mm, nearest_bone) = bone_clearance(grid, p);
    let (rib_above, above) = rib_towards(grid, side, p, s, n, t);
    let (rib_below, below) = rib_towards(grid, side, p, scale(s, -1.0), n, t);
    let sternum_distance_mm = grid.sternum.iter().map(|q| dist(*q, p)).min_by(f64::total_cmp);
    let (skin_entry, skin_imaged, skin_note) = skin_entry(grid, p, n);
    PortSite {
        bone_clearance_mm,
        nearest_bone,
        rib_above,
        rib_below,
        above,
        below,
        sternum_distance_mm,
        skin_entry,
        skin_imaged,
        skin_note,
    }
}

/// Distance from `p` to the nearest hard voxel's box within [`BONE_SEARCH_MM`], and its label's name.
fn bone_clearance(grid: &SiteGrid, p: Vec3) -> (f64, Option<String>) {
    let g = grid.g;
    let f = g.lps_to_index(p);
    let mut best = (BONE_SEARCH_MM, None);
    let mut lo = [0usize; 3];
    let mut hi = [0usize; 3];
    for a in 0..3 {
        let r = BONE_SEARCH_MM / g.spacing[a];
        lo[a] = (f[a] - r).floor().max(0.0) as usize;
        hi[a] = ((f[a] + r).ceil().max(-1.0) as i64 + 1).clamp(0, g.dims[a] as i64) as usize;
    }
    for k in lo[2]..hi[2] {
        for j in lo[1]..hi[1] {
            for i in lo[0]..hi[0] {
                let l = grid.labels[[k, j, i]];
                if !is_hard(l) {
                    continue;
                }
                // Distance to the voxel's box: per axis, beyond half a voxel.
                let idx = [i as f64, j as f64, k as f64];
                let d2: f64 = (0..3).map(|a| (((f[a] - idx[a]).abs() - 0.5).max(0.0) * g.spacing[a]).powi(2)).sum();
                let d = d2.sqrt();
                if d < best.0 {
                    best = (d, Some(l));
                }
            }
        }
    }
    (best.0, best.1.map(|l| labels::name(l).unwrap_or_else(|| format!("label {l}"))))
}

/// The first bone met by a fan of rays about `dir` (up to 30 deg towards the outward normal `n`, 20 deg along the
/// tangent `t`): the rib's number on `side` when it is one (or cartilage traced to one), and what was met in words.
fn rib_towards(grid: &SiteGrid, side: Side, p: Vec3, dir: Vec3, n: Vec3, t: Vec3) -> (Option<u8>, String) {
    let step = 0.25 * grid.g.spacing[0].min(grid.g.spacing[1]);
    let mut nearest: Option<(f64, [usize; 3])> = None;
    for a_deg in [-30.0f64, -15.0, 0.0, 15.0, 30.0] {
        for b_deg in [-20.0f64, 0.0, 20.0] {
            let (a, b) = (a_deg.to_radians(), b_deg.to_radians());
            let d = unit(add(add(scale(dir, a.cos() * b.cos()), scale(n, a.sin() * b.cos())), scale(t, b.sin())));
            let mut r = step;
            while r <= RIB_SEARCH_MM && nearest.is_none_or(|(best, _)| r < best) {
                if let Some(idx) = grid.index(add(p, scale(d, r))) {
                    if is_hard(grid.label_at(idx)) {
                        nearest = Some((r, idx));
                        break;
                    }
                }
                r += step;
            }
        }
    }
    let Some((r, idx)) = nearest else {
        return (None, format!("no bone within {RIB_SEARCH_MM:.0} mm"));
    };
    let l = grid.label_at(idx);
    match labels::rib_of_label(l) {
        Some((s, k)) if s == side => (Some(k), format!("rib {k} at {r:.1} mm")),
        Some((s, k)) => (None, format!("the {} rib {k} at {r:.1} mm", s.name())),
        None if l == labels::COSTAL_CARTILAGE => match grid.cartilage_rib(side, idx) {
            Some(k) => (Some(k), format!("costal cartilage of rib {k} at {r:.1} mm")),
            None => (None, format!("costal cartilage joined to no numbered {} rib at {r:.1} mm", side.name())),
        },
        None => (None, format!("{} at {r:.1} mm", labels::name(l).unwrap_or_else(|| format!("label {l}")))),
    }
}

/// The first point along `n` from `p` where the body ends, whether it is imaged skin, and why not.
fn skin_entry(grid: &SiteGrid, p: Vec3, n: Vec3) -> (Option<Vec3>, bool, String) {
    let g = grid.g;
    let step = 0.25 * g.spacing[0].min(g.spacing[1]);
    let mut last: Option<Vec3> = None;
    let mut r = 0.0;
    while r <= SKIN_SEARCH_MM {
        let q = add(p, scale(n, r));
        let Some(idx) = grid.index(q) else {
            return (last, false, "the field of view ends inside the body".into());
        };
        let l = grid.label_at(idx);
        if l == labels::BACKGROUND || l == labels::TABLE {
            let Some(entry) = last else {
                return (None, false, "the point is outside the body".into());
            };
            if l == labels::TABLE {
                return (Some(entry), false, "the body meets the table there".into());
            }
            let f = g.lps_to_index(entry);
            let edge =
                (0..2).map(|a| f[a].min(g.dims[a] as f64 - 1.0 - f[a]) * g.spacing[a]).fold(f64::INFINITY, f64::min);
            if edge < FOV_EDGE_MM {
                return (
                    Some(entry),
                    false,
                    format!("{edge:.1} mm from the edge of the image: the field of view cuts the body"),
                );
            }
            let beyond = add(entry, scale(n, 2.0));
            let hu = grid.index(beyond).map(|[i, j, k]| grid.hu[[k, j, i]]);
            if let Some(h) = hu.filter(|h| *h < PADDING_HU) {
                return (
                    Some(entry),
                    false,
                    format!("beyond it lies padding ({h} HU), outside the reconstructed field of view"),
                );
            }
            return (Some(entry), true, String::new());
        }
        last = Some(q);
        r += step;
    }
    (None, false, format!("the body does not end within {SKIN_SEARCH_MM:.0} mm along the normal"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 1 mm grid, 60 x 60 x 60 mm, origin at 0, axes L, P, S: air outside x in [0, 40) (the body, soft tissue),
    /// left rib 5 at z in [30, 36), left rib 6 at z in [12, 18) (slabs across the body at y in [20, 30)), costal
    /// cartilage continuing rib 5 at x >= 30 and y in [20, 30), z in [30, 36).
    fn scene() -> (Geometry, Array3<u8>, Array3<i16>) {
        let g = Geometry {
            dims: [60, 60, 60],
            spacing: [1.0; 3],
            origin: [0.0; 3],
            axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        };
        let mut lab = Array3::<u8>::zeros((60, 60, 60));
        let mut hu = Array3::<i16>::from_elem((60, 60, 60), -1000);
        for ((k, j, i), l) in lab.indexed_iter_mut() {
            if i < 40 {
                *l = labels::BODY;
                hu[[k, j, i]] = 40;
                if (20..30).contains(&j) {
                    if (30..36).contains(&k) {
                        *l = if i >= 30 { labels::COSTAL_CARTILAGE } else { labels::rib(Side::Left, 5) };
                    } else if (12..18).contains(&k) {
                        *l = labels::rib(Side::Left, 6);
                    }
                }
            }
        }
        (g, lab, hu)
    }

    #[test]
    fn a_point_between_two_ribs_names_them_and_measures_its_clearance() {
        let (g, lab, hu) = scene();
        let grid = SiteGrid::new(&g, &lab, &hu);
        // Half-way between the ribs: rib 6's top face at z = 17.5, rib 5's bottom face at z = 29.5.
        let s = probe(&grid, Side::Left, [10.0, 25.0, 23.5], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]);
        assert_eq!((s.rib_above, s.rib_below), (Some(5), Some(6)), "{s:?}");
        assert!((s.bone_clearance_mm - 6.0).abs() < 1e-9, "{s:?}");
        assert_eq!(s.nearest_bone.as_deref(), Some("rib_left_6"), "ties go to the first voxel met: {s:?}");
        assert!(s.skin_imaged, "{s:?}");
        assert_eq!(s.sternum_distance_mm, None);
        // Towards -x the body runs to the image's edge (voxel 0 is body): the field of view cuts it.
        let cut = probe(&grid, Side::Left, [10.0, 25.0, 23.5], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]);
        assert!(!cut.skin_imaged && cut.skin_note.contains("field of view"), "{cut:?}");
        let rules = SiteRules { bone_clearance_mm: 6.0, sternal_margin_mm: 25.0 };
        assert!(s.failures(5, &rules).is_empty(), "{:?}", s.failures(5, &rules));
        assert_eq!(s.failures(4, &rules).len(), 2, "named for the wrong ribs: {:?}", s.failures(4, &rules));
        let strict = SiteRules { bone_clearance_mm: 6.5, ..rules };
        assert_eq!(s.failures(5, &strict).len(), 1);
    }

    #[test]
    fn cartilage_is_traced_to_its_rib_and_the_skin_is_imaged_in_air() {
        let (g, lab, hu) = scene();
        let grid = SiteGrid::new(&g, &lab, &hu);
        // Under the cartilage of rib 5; the outward normal +x leaves the body at x = 39.5 into air 20 mm from the edge.
        let s = probe(&grid, Side::Left, [35.0, 25.0, 23.5], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]);
        assert_eq!(s.rib_above, Some(5), "{s:?}");
        assert!(s.above.contains("cartilage"), "{s:?}");
        assert!(s.skin_imaged, "{s:?}");
        let e = s.skin_entry.unwrap();
        assert!((e[0] - 39.5).abs() <= 0.25 + 1e-9, "{e:?}");
        // Padding beyond the skin: not imaged.
        let mut hu2 = hu.clone();
        hu2.mapv_inplace(|h| if h == -1000 { -2048 } else { h });
        let grid2 = SiteGrid::new(&g, &lab, &hu2);
        let s2 = probe(&grid2, Side::Left, [35.0, 25.0, 23.5], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]);
        assert!(!s2.skin_imaged && s2.skin_note.contains("padding"), "{s2:?}");
    }
}
