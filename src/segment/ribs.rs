//! Ribs: cut the bone mask at the spine zone, seed one object per rib where ribs leave the spine (a paravertebral
//! band), grow the seeds (and a sternum seed) through the bone by competing breadth-first fronts so that ribs joined
//! by cartilage or touching the vertebrae are split where the fronts meet, then flood the spine zone from the ribs and
//! the spine's core in order of brightness (`flood_by_brightness`), so that each rib keeps its neck and head and
//! parts from its vertebra at the costovertebral and costotransverse joints' dark lines (see [`RibParams`] for the
//! bounds that keep a fused joint or an osteophyte from leading a rib into the vertebra). Objects are described by a
//! centreline (centroids of angular bins around the chest axis, and inside the spine zone of bins of distance from
//! the midline, see [`ObjInfo::reported`]), kept as ribs when long and thin, and numbered per side by their level
//! along the spine. Far in front
//! of the vertebrae ribs grow without the near-lung test (the cardiac notch), and a rib's bony part ends at its
//! costochondral junction ([`costochondral_junction`]: where calcified cartilage starts); what lies beyond is
//! costal cartilage.
//!
//! Numbering: [`candidates`] groups each side's rib objects into rib pieces with a level key (the height of the
//! head, or the height the rib would have at the spine, `z + s * theta`, with the rib slope `s` measured on the
//! scan); [`super::numbering`] numbers both sides together from them.
//!
//! Short 12th ribs. A 12th rib can be too short for [`rib_like`]: on the chest series (elderly patient) both are
//! 4-5 cm stubs with free, rounded ends 16-25 mm above the bottom of the field. Before the zone's brightness flood
//! the spine took their necks and heads, which left 0.6 and 0.9 ml pieces, 13 and 25 mm of arc, outside it; with
//! neck and head they are ribs like the others there, and the rules below stay for a stub whose neck the flood
//! cannot give back (a fused joint). Loosening [`rib_like`]
//! would take in the lumbar transverse processes, so such a piece is rib 12 only by the evidence of
//! [`short_rib_shape`] (thin, starting at the zone's edge behind the vertebral front, running laterally and downwards
//! like the ribs above; a transverse process is horizontal), [`joined_to_vertebra_in_plane`] (its medial end is not
//! one piece with the vertebra in the axial plane, as a transverse process is) and [`super::rib12::accept_rib12`]
//! (0.6-1.5 rib spacings below rib 11 of a side counted from rib 1, with a partner on the other side within half a
//! spacing), weighed by [`super::rib12::find`]. It gets the lower confidence
//! [`super::rib12::RIB12_SHORT_CONFIDENCE`] and a reason saying whether the field truncates it or it ends
//! inside the field; two such pieces on a side, or a piece at that level failing a test, leave rib 12 unnumbered
//! with a warning naming the piece. Its head is followed into the spine label like every rib's ([`head_height`]),
//! for the vertebral cross-check; the neck and head stay labelled spine. Such a stub bounds no intercostal space
//! (the ICS mid-curve pairs the two ribs at equal angles from their posterior angles forward, and the stub, whose
//! most posterior point is its lateral end, pairs with rib 11 at one angle at most), so ICS 11 is left out on the
//! chest series.
//!
//! Deliberately not done: per-vertebra labels, rib-fracture handling, cervical/lumbar rib variants (a warning only).

use rayon::prelude::*;

use super::morph::{self, Dims};
use super::spine::SpineTrace;
use super::tissue::{BONE, CLOSE, MEASURED, NEAR, ZONE};
use crate::labels::Side;
use crate::volume::{dot, norm, sub, Geometry, Vec3};

/// A rib whose most medial voxel lies nearer the midline than this (mm) has its head in its own label, and the head's
/// height is that of its most medial voxels; a rib that ends further out (cut at the spine zone without reaching its
/// head) has its head followed into the spine's voxels by [`head_height`].
pub const HEAD_REACHED_DX: f64 = 25.0;

/// A fragment joins a rib only when one of its centreline's ends lies this near (mm) one of the rib's.
pub const FRAGMENT_GAP_MM: f64 = 25.0;

/// Width (mm, from the midline) of the centreline's bins inside the spine zone (see [`describe`]).
const NECK_BIN_MM: f64 = 3.0;

/// Object id of the spine in the object map.
pub const SPINE_ID: u16 = u16::MAX;

/// Axis-aligned frame helper: lateral/posterior offsets from the spine in mm.
#[derive(Debug, Clone)]
pub struct Frame {
    pub d: Dims,
    pub di: f64,
    pub dj: f64,
    pub dk: f64,
    /// +1 when i increases towards patient left.
    pub sx: f64,
    /// +1 when j increases posteriorly.
    pub sy: f64,
    pub geom: Geometry,
}

impl Frame {
    /// Lateral offset (mm, + = patient left) of column `i` in slice `k` from the spine midline.
    #[inline]
    pub fn dx(&self, sp: &SpineTrace, i: usize, k: usize) -> f64 {
        (i as f64 - sp.xs[k]) * self.di * self.sx
    }
    /// Posterior offset (mm, + = posterior) of row `j` in slice `k` from the vertebral body's anterior edge.
    #[inline]
    pub fn dp(&self, sp: &SpineTrace, j: usize, k: usize) -> f64 {
        (j as f64 - sp.ya[k]) * self.dj * self.sy
    }
    pub fn lps(&self, i: f64, j: f64, k: f64) -> Vec3 {
        self.geom.index_to_lps([i, j, k])
    }
}

/// Parameters of the rib search, mm.
#[derive(Debug, Clone)]
pub struct RibParams {
    pub zone_half_width: f64,
    pub zone_front: f64,
    pub zone_back: f64,
    pub seed_band: f64,
    pub seed_back: f64,
    pub core_half_width: f64,
    /// Bounds of a rib's growth into the spine zone (its neck and head; the brightness flood parts it from the
    /// vertebra at the joints, these keep a fused joint or an osteophyte from leading it further): no more than this
    /// far behind the vertebral front, mm (the transverse processes end 60-70 mm behind it) ...
    pub rib_head_back: f64,
    /// ... nor more than this far in front of the spinal canal's front edge, mm (the heads' most medial voxels lie 8
    /// mm in front of it to 21 mm behind it on the chest series; an osteophyte on the vertebral body's side lies further
    /// forward) ...
    pub head_front_of_canal: f64,
    /// ... nor nearer the midline than this, mm (the heads end 11-24 mm from it) ...
    pub head_min_dx: f64,
    /// ... nor further in height than this from the slices where the rib meets the zone's edge, mm (the neck and head
    /// lie at the rib's own height; a bridging osteophyte runs up and down the spine).
    pub head_z_margin: f64,
    /// Width (mm) of the band outside the zone, behind the vertebral body, where rib bone is released to the zone's
    /// flood (a transverse process's tip reaches 45 mm from the midline).
    pub release_band: f64,
    /// Ribs grow without the near-lung test this far in front of the vertebral front (negative: anterior), mm.
    pub free_front: f64,
}

impl Default for RibParams {
    fn default() -> Self {
        RibParams {
            zone_half_width: 38.0,
            zone_front: -8.0,
            zone_back: 110.0,
            seed_band: 16.0,
            seed_back: 70.0,
            core_half_width: 8.0,
            rib_head_back: 75.0,
            head_front_of_canal: 12.0,
            head_min_dx: 10.0,
            head_z_margin: 6.0,
            release_band: 10.0,
            free_front: -50.0,
        }
    }
}

/// Mark the spine zone (`ZONE`) in `cls`.
pub fn mark_zone(cls: &mut [u8], f: &Frame, sp: &SpineTrace, p: &RibParams) {
    let n = f.d.slice_len();
    cls.par_chunks_mut(n).enumerate().for_each(|(k, c)| {
        // Columns with |dx| < half width.
        let hw = p.zone_half_width / f.di;
        let i0 = (sp.xs[k] - hw).ceil().max(0.0) as usize;
        let i1 = ((sp.xs[k] + hw).floor() as isize).min(f.d.ni as isize - 1);
        if i1 < i0 as isize {
            return;
        }
        for j in 0..f.d.nj {
            let dp = f.dp(sp, j, k);
            if dp < p.zone_front || dp > p.zone_back {
                continue;
            }
            for v in &mut c[j * f.d.ni + i0..=j * f.d.ni + i1 as usize] {
                *v |= ZONE;
            }
        }
    });
}

/// Multi-source breadth-first growth over voxels where `allowed(idx)` and `obj == 0`, from every voxel already
/// labelled in `front` (26-connected): competing fronts, each voxel goes to the first to reach it.
fn grow(obj: &mut [u16], d: Dims, mut front: Vec<u32>, allowed: impl Fn(usize, u16) -> bool + Sync) {
    let offs = morph::neighbour_offsets(true);
    // The same neighbours as flat-index steps, for voxels off the grid's faces (no bounds to check).
    let steps: Vec<isize> = offs.iter().map(|&(a, b, c)| (c * d.nj as isize + b) * d.ni as isize + a).collect();
    let mut next = Vec::new();
    while !front.is_empty() {
        next.clear();
        for &p in &front {
            let id = obj[p as usize];
            let (i, j, k) = d.ijk(p as usize);
            if i > 0 && j > 0 && k > 0 && i + 1 < d.ni && j + 1 < d.nj && k + 1 < d.nk {
                for &s in &steps {
                    let q = (p as isize + s) as usize;
                    if obj[q] == 0 && allowed(q, id) {
                        obj[q] = id;
                        next.push(q as u32);
                    }
                }
                continue;
            }
            for &(a, b, c) in &offs {
                let (x, y, z) = (i as isize + a, j as isize + b, k as isize + c);
                if x < 0 || y < 0 || z < 0 || x >= d.ni as isize || y >= d.nj as isize || z >= d.nk as isize {
                    continue;
                }
                let q = d.idx(x as usize, y as usize, z as usize);
                if obj[q] == 0 && allowed(q, id) {
                    obj[q] = id;
                    next.push(q as u32);
                }
            }
        }
        std::mem::swap(&mut front, &mut next);
    }
}

/// Seeded flood in order of brightness: every voxel where `allowed` goes to the front that reaches it along the
/// brightest path, the path whose darkest voxel is brightest (a marker-controlled watershed of the inverted HU);
/// among equally bright paths, the shortest wins (first in, first out within a brightness step). Two bones that
/// touch across a joint are split at the joint's dark line rather than half-way between their seeds.
fn flood_by_brightness(
    obj: &mut [u16],
    d: Dims,
    seeds: Vec<u32>,
    hu: &[i16],
    floor_hu: i16,
    allowed: &impl Fn(usize, u16) -> bool,
) {
    const LO: i32 = 100;
    const STEP: i32 = 10;
    const NB: usize = 160;
    let level = |q: usize| (((hu[q] as i32 - LO) / STEP).clamp(0, NB as i32 - 2)) as usize;
    let offs = morph::neighbour_offsets(true);
    // The same neighbours as flat-index steps, for voxels off the grid's faces (no bounds to check).
    let steps: Vec<isize> = offs.iter().map(|&(a, b, c)| (c * d.nj as isize + b) * d.ni as isize + a).collect();
    let mut buckets: Vec<std::collections::VecDeque<u32>> = (0..NB).map(|_| Default::default()).collect();
    buckets[NB - 1] = seeds.into();
    let mut cur = NB - 1;
    loop {
        let Some(p) = buckets[cur].pop_front() else {
            if cur == 0 {
                break;
            }
            cur -= 1;
            continue;
        };
        let id = obj[p as usize];
        let (i, j, k) = d.ijk(p as usize);
        if i > 0 && j > 0 && k > 0 && i + 1 < d.ni && j + 1 < d.nj && k + 1 < d.nk {
            for &s in &steps {
                let q = (p as isize + s) as usize;
                if obj[q] == 0 && hu[q] >= floor_hu && allowed(q, id) {
                    obj[q] = id;
                    buckets[level(q).min(cur)].push_back(q as u32);
                }
            }
            continue;
        }
        for &(a, b, c) in &offs {
            let (x, y, z) = (i as isize + a, j as isize + b, k as isize + c);
            if x < 0 || y < 0 || z < 0 || x >= d.ni as isize || y >= d.nj as isize || z >= d.nk as isize {
                continue;
            }
            let q = d.idx(x as usize, y as usize, z as usize);
            if obj[q] == 0 && hu[q] >= floor_hu && allowed(q, id) {
                obj[q] = id;
                buckets[level(q).min(cur)].push_back(q as u32);
            }
        }
    }
}

/// Result of the object search.
#[derive(Debug)]
pub struct Objects {
    /// Object id per voxel (0 = none, `SPINE_ID` = spine).
    pub obj: Vec<u16>,
    /// Number of object ids used (ids 1..=n).
    pub n: usize,
    /// Id of the sternum object, if found.
    pub sternum: Option<u16>,
    /// Ids of the clavicle objects.
    pub clavicles: Vec<u16>,
    /// Ids of the scapula objects.
    pub scapulae: Vec<u16>,
    /// Highest LPS z of the sternum's midline core (the jugular notch), mm.
    pub sternum_top: Option<f64>,
}

/// Seed, grow and collect bone objects.
#[allow(clippy::too_many_arguments)]
pub fn find_objects(
    cls: &[u8],
    hu: &[i16],
    floor_hu: i16,
    canal_front: &[f64],
    f: &Frame,
    sp: &SpineTrace,
    p: &RibParams,
) -> Objects {
    let d = f.d;
    let n = d.slice_len();
    // Seed band and sternum band.
    const SEED: u8 = 1;
    const STERN: u8 = 2;
    let mut tmp = vec![0u8; d.len()];
    tmp.par_chunks_mut(n).enumerate().for_each(|(k, t)| {
        for j in 0..d.nj {
            let dp = f.dp(sp, j, k);
            for i in 0..d.ni {
                let c = cls[k * n + j * d.ni + i];
                if c & BONE == 0 || c & ZONE != 0 {
                    continue;
                }
                let ax = f.dx(sp, i, k).abs();
                if c & NEAR != 0
                    && ax >= p.zone_half_width
                    && ax < p.zone_half_width + p.seed_band
                    && dp > -5.0
                    && dp < p.seed_back
                {
                    t[j * d.ni + i] = SEED;
                } else if ax < 12.0 && dp < -45.0 {
                    t[j * d.ni + i] = STERN;
                }
            }
        }
    });
    let vox_mm3 = f.di * f.dj * f.dk;
    let mut obj = vec![0u16; d.len()];
    let mut id: u16 = 0;
    let mut front = Vec::new();
    for c in morph::components_3d(&tmp, d, |t| t == SEED, true) {
        if (c.len() as f64) * vox_mm3 < 15.0 || id as usize >= 60000 {
            break;
        }
        id += 1;
        for &q in &c {
            obj[q as usize] = id;
        }
        front.extend_from_slice(&c);
    }
    let mut sternum = None;
    let mut sternum_top = None;
    let mut stern_front = Vec::new();
    if let Some(c) = morph::components_3d(&tmp, d, |t| t == STERN, true).into_iter().next() {
        if (c.len() as f64) * vox_mm3 > 1500.0 {
            id += 1;
            sternum = Some(id);
            let mut top = f64::NEG_INFINITY;
            for &q in &c {
                obj[q as usize] = id;
                let (_, _, k) = d.ijk(q as usize);
                top = top.max(f.lps(0.0, 0.0, k as f64)[2]);
            }
            sternum_top = Some(top);
            stern_front = c;
        }
    }
    drop(tmp);
    // Clavicle seeds: anterior lateral bone above the jugular notch (rib 1 meets the manubrium below it).
    let mut clavicles = Vec::new();
    if let Some(top) = sternum_top {
        let mut cm = vec![0u8; d.len()];
        cm.par_chunks_mut(n).enumerate().for_each(|(k, t)| {
            if f.lps(0.0, 0.0, k as f64)[2] < top - 3.0 {
                return;
            }
            for j in 0..d.nj {
                let dp = f.dp(sp, j, k);
                if dp > -20.0 {
                    continue;
                }
                for i in 0..d.ni {
                    let q = k * n + j * d.ni + i;
                    let ax = f.dx(sp, i, k).abs();
                    if cls[q] & BONE != 0 && cls[q] & ZONE == 0 && obj[q] == 0 && ax > 15.0 && ax < 90.0 {
                        t[j * d.ni + i] = 1;
                    }
                }
            }
        });
        for c in morph::components_3d(&cm, d, |t| t == 1, true).into_iter().take(2) {
            if (c.len() as f64) * vox_mm3 < 500.0 {
                break;
            }
            id += 1;
            clavicles.push(id);
            for &q in &c {
                obj[q as usize] = id;
            }
            front.extend_from_slice(&c);
        }
    }
    // Scapula seeds: large bone far from the lungs, behind and beside the chest (only where the lungs are large
    // enough for the distance to mean something, see `tissue::near_lung`).
    let mut scapulae = Vec::new();
    {
        let mut sm = vec![0u8; d.len()];
        sm.par_chunks_mut(n).enumerate().for_each(|(k, t)| {
            for j in 0..d.nj {
                if f.dp(sp, j, k) < -30.0 {
                    continue;
                }
                for i in 0..d.ni {
                    let q = k * n + j * d.ni + i;
                    let c = cls[q];
                    if c & BONE != 0 && c & (NEAR | ZONE) == 0 && obj[q] == 0 && f.dx(sp, i, k).abs() > 40.0 {
                        t[j * d.ni + i] = 1;
                    }
                }
            }
        });
        for c in morph::components_3d(&sm, d, |t| t == 1, true).into_iter().take(2) {
            if (c.len() as f64) * vox_mm3 < 10_000.0 {
                break;
            }
            id += 1;
            scapulae.push(id);
            for &q in &c {
                obj[q as usize] = id;
            }
            front.extend_from_slice(&c);
        }
    }
    // Ribs, clavicles and scapulae grow together (ribs only near the lungs, the others anywhere), with the sternum
    // and the sternocostal joints as an obstacle, so that a rib keeps its length up to the sternum and no rib runs
    // along the sternal edge into its neighbours' cartilages; then the sternum takes what is left of the anterior
    // midline bone.
    let allowed_rib = |q: usize, oid: u16| {
        let c = cls[q];
        if c & BONE == 0 || c & ZONE != 0 {
            return false;
        }
        let (i, j, k) = d.ijk(q);
        if f.dx(sp, i, k).abs() < 25.0 && f.dp(sp, j, k) < -45.0 {
            return false;
        }
        if clavicles.contains(&oid) {
            return true;
        }
        if scapulae.contains(&oid) {
            // Scapulae own the bone far from the lungs; where the distance was not measured (apex, bases) they
            // compete with the ribs on equal terms, except on the pleura (a rib's posterolateral arc at the apex).
            return c & CLOSE == 0 && (c & NEAR == 0 || c & MEASURED == 0);
        }
        // Far in front of the vertebrae (the cardiac notch, where the lingula leaves the anterior ribs 4-7 far from
        // any lung) ribs grow on regardless of the lung: the scapulae never reach this far forward, and a rib cut
        // there would lose its anterior bony part to an unseeded fragment.
        c & NEAR != 0 || f.dp(sp, j, k) < p.free_front
    };
    let allowed_st = |q: usize, _: u16| {
        let c = cls[q];
        if c & BONE == 0 || c & ZONE != 0 {
            return false;
        }
        let (i, j, k) = d.ijk(q);
        c & NEAR != 0 || (f.dx(sp, i, k).abs() < 30.0 && f.dp(sp, j, k) < -45.0)
    };
    grow(&mut obj, d, front, allowed_rib);
    grow(&mut obj, d, stern_front, allowed_st);
    // Phase B: into the spine zone, where each rib meets its vertebra at two joints (the head on the vertebral body,
    // the tubercle on the transverse process). Ribs and the spine's core flood the zone in order of brightness
    // ([`flood_by_brightness`]), so that they part at the joints' dark lines, however far from the midline those lie;
    // see [`RibParams`] for the bounds that keep a rib to its neck and head. Rib bone just outside the zone and behind
    // the vertebral body (where a transverse process's tip can touch a rib) is released to the same flood, so that
    // the tip goes back to its vertebra when only a joint joined it to the rib.
    let band = p.zone_half_width + p.release_band;
    let mut entry = vec![(usize::MAX, 0usize); id as usize + 1];
    // Released voxels with their owner: only the owner or the spine may take one back.
    let mut released: Vec<(u32, u16)> = Vec::new();
    let mut front: Vec<u32> = Vec::new();
    {
        // Per slice (in parallel): the objects with an entry voxel there, the released voxels and the front, each in
        // index order; joined in slice order they are what one scan in index order gives.
        type SlicePass = (Vec<u16>, Vec<(u32, u16)>, Vec<u32>);
        let per_slice: Vec<SlicePass> = obj
            .par_chunks_mut(n)
            .enumerate()
            .map(|(k, os)| {
                let (mut ent, mut rel, mut fr) = (Vec::new(), Vec::new(), Vec::new());
                for j in 0..d.nj {
                    let row = k * n + j * d.ni;
                    let mut dp = None;
                    for i in 0..d.ni {
                        let q = row + i;
                        let c = cls[q];
                        if c & BONE == 0 {
                            continue;
                        }
                        let ax = f.dx(sp, i, k).abs();
                        let o = &mut os[j * d.ni + i];
                        if *o != 0 {
                            let dp = *dp.get_or_insert_with(|| f.dp(sp, j, k));
                            if ax >= p.zone_half_width
                                && ax < p.zone_half_width + 4.0
                                && dp >= p.zone_front
                                && dp <= p.zone_back
                                && ent.last() != Some(&*o)
                            {
                                ent.push(*o);
                            }
                            if c & ZONE == 0 && ax < band && dp > canal_front[k] {
                                rel.push((q as u32, *o));
                                *o = 0;
                            } else if ax < band + 2.0 {
                                // Voxels further out reach the zone only through these.
                                fr.push(q as u32);
                            }
                        } else if c & ZONE != 0 && ax < p.core_half_width {
                            *o = SPINE_ID;
                            fr.push(q as u32);
                        }
                    }
                }
                (ent, rel, fr)
            })
            .collect();
        for (k, (ent, rel, fr)) in per_slice.into_iter().enumerate() {
            for o in ent {
                let e = &mut entry[o as usize];
                e.0 = e.0.min(k);
                e.1 = e.1.max(k);
            }
            released.extend(rel);
            front.extend(fr);
        }
    }
    let owner = |q: usize| released.binary_search_by_key(&(q as u32), |r| r.0).ok().map(|n| released[n].1);
    let mk = (p.head_z_margin / f.dk.abs()).round() as usize;
    let allowed_b = |q: usize, oid: u16| {
        let c = cls[q];
        if c & BONE == 0 {
            return false;
        }
        if c & ZONE == 0 {
            return owner(q).is_some_and(|o| oid == o || oid == SPINE_ID);
        }
        if oid == SPINE_ID {
            return true;
        }
        let (i, j, k) = d.ijk(q);
        let dp = f.dp(sp, j, k);
        let (k0, k1) = entry[oid as usize];
        dp < p.rib_head_back
            && dp >= canal_front[k] - p.head_front_of_canal
            && f.dx(sp, i, k).abs() >= p.head_min_dx
            && k + mk >= k0
            && k <= k1 + mk
    };
    flood_by_brightness(&mut obj, d, front, hu, floor_hu, &allowed_b);
    // What the flood left (bone darker than `floor_hu`: marrow, and joint spaces the bone mask's fill closed) goes to
    // the nearest object within the same bounds, so that a rib keeps the marrow inside its own cortex.
    let n = d.slice_len();
    let front: Vec<u32> = (0..d.nk)
        .into_par_iter()
        .flat_map_iter(|k| {
            let hw = (band + 2.0) / f.di;
            let i0 = (sp.xs[k] - hw).ceil().max(0.0) as usize;
            let i1 = ((sp.xs[k] + hw).floor().max(-1.0) as isize + 1).clamp(0, d.ni as isize) as usize;
            let obj = &obj;
            (0..d.nj)
                .flat_map(move |j| (i0..i1.max(i0)).map(move |i| k * n + j * d.ni + i))
                .filter(move |&q| obj[q] != 0 && cls[q] & BONE != 0)
                .map(|q| q as u32)
        })
        .collect();
    grow(&mut obj, d, front, allowed_b);
    // Unreached zone bone is spine; unreached bone elsewhere gets new ids per component.
    let mut rest = vec![0u8; d.len()];
    rest.par_iter_mut().zip(obj.par_iter_mut()).zip(cls.par_iter()).for_each(|((r, o), &c)| {
        if *o == 0 && c & BONE != 0 && c & ZONE != 0 {
            *o = SPINE_ID;
        }
        *r = (*o == 0 && c & BONE != 0) as u8;
    });
    for c in morph::components_3d(&rest, d, |t| t == 1, true) {
        if id as usize >= 65000 {
            break;
        }
        id += 1;
        for &q in &c {
            obj[q as usize] = id;
        }
    }
    Objects { obj, n: id as usize, sternum, sternum_top, clavicles, scapulae }
}

/// What an object is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Rib,
    Sternum,
    Cartilage,
    Clavicle,
    Scapula,
    Spine,
    /// A bright group in the mediastinum (coronary or aortic calcium) or below the rib cage (vascular calcium in the
    /// abdomen and pelvis): not bone, labelled body.
    Calcification,
    Other,
}

/// Description of one bone object.
#[derive(Debug, Clone)]
pub struct ObjInfo {
    pub id: u16,
    pub count: usize,
    /// Mean lateral offset from the spine, mm (+ left).
    pub mean_dx: f64,
    /// Mean posterior offset from the vertebral front, mm.
    pub mean_dp: f64,
    pub min_abs_dx: f64,
    pub bbox_lps: [Vec3; 2],
    /// Voxel-index bounding box [min, max] as (i, j, k).
    pub bbox_idx: [[usize; 3]; 2],
    pub centroid_z: f64,
    /// Mean z (LPS, mm) of the voxels within 5 mm of the object's most medial point: the rib head's height when the
    /// rib reaches the spine.
    pub medial_z: f64,
    /// Mean LPS y (mm) of the same voxels: with `medial_z`, the head's place in the sagittal plane, which the
    /// numbering measures along the spine's curve ([`super::numbering::SpineCurve`]).
    pub medial_y: f64,
    /// Height (LPS z, mm) of the rib's head, followed from its most medial voxels into the spine label (see
    /// [`head_height`]); `medial_z` when nothing of the spine continues it.
    pub head_z: f64,
    /// Centreline points with their angle (deg, 0 = posterior, 180 = anterior), ordered anterior to posterior.
    pub centreline: Vec<(f64, Vec3)>,
    /// Per centreline point: [bone volume in its 3-degree bin (mm3), mean HU, fraction of voxels >= 900 HU (calcified cartilage)].
    pub profile: Vec<[f64; 3]>,
    /// The centreline as reported (angle, point, profile): the angle bins' points outside the spine zone, then, inside
    /// it, bins of distance from the midline (the neck and head, lateral to medial; angle bins there mix the neck with
    /// the shaft at its posterior angle). The shape tests and the numbering use `centreline`, as they were measured.
    pub reported: Vec<(f64, Vec3, [f64; 3])>,
    pub arc_mm: f64,
    pub kind: Kind,
    pub side: Side,
}

/// Chest axis for the angular parametrisation: spine midline per slice and a fixed row.
#[derive(Debug, Clone)]
pub struct Axis {
    /// Distance (rows, along +j) from the vertebral front to the axis: the axis row in slice k is `ya[k] - off`.
    pub off: f64,
}

/// Angle (deg) of voxel (i, j, k) around the chest axis: 0 posterior, 90 lateral, 180 anterior.
#[inline]
pub fn theta(f: &Frame, sp: &SpineTrace, ax: &Axis, i: usize, j: usize, k: usize) -> f64 {
    let dx = f.dx(sp, i, k).abs();
    let dy = (j as f64 - (sp.ya[k] - ax.off)) * f.dj * f.sy;
    dx.atan2(dy).to_degrees()
}

/// Collect the voxels of each object (bone only) and describe them; with `only`, just the objects it flags (by id,
/// `objs.n` + 1 entries: after [`return_scapula_beside_ribs`], the others are as they were).
/// The centreline uses only the voxels at or above `trim_hu` (those that keep a rib label): faint cartilage at the
/// anterior end is part of the object but not of the rib. `neck_dx` is the spine zone's half width, which sizes the
/// bins of distance from the midline that the reported centreline uses inside the zone.
#[allow(clippy::too_many_arguments)]
pub fn describe(
    objs: &Objects,
    cls: &[u8],
    hu: &[i16],
    trim_hu: i16,
    f: &Frame,
    sp: &SpineTrace,
    ax: &Axis,
    neck_dx: f64,
    only: Option<&[bool]>,
) -> Vec<ObjInfo> {
    let d = f.d;
    let lists = object_lists(&objs.obj, objs.n, |q, o| cls[q] & BONE != 0 && only.is_none_or(|w| w[o as usize]));
    let vox = f.di * f.dj * f.dk;
    lists
        .par_iter()
        .enumerate()
        .skip(1)
        .filter(|(_, l)| !l.is_empty())
        .map(|(id, l)| {
            let (mut sdx, mut sdp, mut sz, mut mindx) = (0.0, 0.0, 0.0, f64::INFINITY);
            let mut bmin = [usize::MAX; 3];
            let mut bmax = [0usize; 3];
            // Angular bins of 3 degrees.
            let nb = 60;
            let mut bins = vec![(0usize, 0.0f64, 0.0f64, 0.0f64); nb + 1];
            // Per bin: voxels at or above the trim, their summed HU, those at or above 900 HU.
            let mut hstat = vec![(0usize, 0.0f64, 0usize); nb + 1];
            // The same from the voxels outside the spine zone only, for the reported centreline.
            let (mut bins_out, mut hstat_out) = (bins.clone(), hstat.clone());
            // Inside the spine zone (the neck and head), bins of distance from the midline instead: the neck runs
            // medially, so that angle bins there would mix it with the shaft at its posterior angle. Per bin: voxels,
            // sums of i, j, k, angle and HU, and voxels >= 900 HU.
            let mut neck =
                vec![(0usize, 0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64, 0usize); (neck_dx / NECK_BIN_MM) as usize + 1];
            for &q in l {
                let (i, j, k) = d.ijk(q as usize);
                let dx = f.dx(sp, i, k);
                sdx += dx;
                sdp += f.dp(sp, j, k);
                sz += k as f64;
                mindx = mindx.min(dx.abs());
                for (a, v) in [i, j, k].iter().enumerate() {
                    bmin[a] = bmin[a].min(*v);
                    bmax[a] = bmax[a].max(*v);
                }
                if hu[q as usize] < trim_hu {
                    continue;
                }
                let t = theta(f, sp, ax, i, j, k);
                let in_zone = cls[q as usize] & ZONE != 0;
                if in_zone {
                    let last = neck.len() - 1;
                    let n = &mut neck[((dx.abs() / NECK_BIN_MM) as usize).min(last)];
                    n.0 += 1;
                    n.1 += i as f64;
                    n.2 += j as f64;
                    n.3 += k as f64;
                    n.4 += t;
                    n.5 += hu[q as usize] as f64;
                    n.6 += (hu[q as usize] >= 900) as usize;
                }
                let b = ((t / 3.0) as usize).min(nb);
                for (bins, hstat, take) in [(&mut bins, &mut hstat, true), (&mut bins_out, &mut hstat_out, !in_zone)] {
                    if !take {
                        continue;
                    }
                    let h = &mut hstat[b];
                    h.0 += 1;
                    h.1 += hu[q as usize] as f64;
                    h.2 += (hu[q as usize] >= 900) as usize;
                    let e = &mut bins[b];
                    e.0 += 1;
                    e.1 += i as f64;
                    e.2 += j as f64;
                    e.3 += k as f64;
                }
            }
            let c = l.len() as f64;
            // The head: the most medial voxels among the posterior ones (the anterior end is medial too).
            let mut pmin = f64::INFINITY;
            for &q in l {
                let (i, j, k) = d.ijk(q as usize);
                if f.dp(sp, j, k) > -15.0 {
                    pmin = pmin.min(f.dx(sp, i, k).abs());
                }
            }
            let (mut mz, mut my, mut mn) = (0.0, 0.0, 0usize);
            for &q in l {
                let (i, j, k) = d.ijk(q as usize);
                if f.dp(sp, j, k) > -15.0 && f.dx(sp, i, k).abs() < pmin + 5.0 {
                    mz += k as f64;
                    my += j as f64;
                    mn += 1;
                }
            }
            let (medial_z, medial_y) = if mn > 0 {
                let p = f.lps(0.0, my / mn as f64, mz / mn as f64);
                (p[2], p[1])
            } else {
                (f64::NAN, f64::NAN)
            };
            let head_z = if pmin < HEAD_REACHED_DX {
                medial_z
            } else if pmin < 60.0 {
                let seeds: Vec<u32> = l
                    .iter()
                    .copied()
                    .filter(|&q| {
                        let (i, j, k) = d.ijk(q as usize);
                        f.dp(sp, j, k) > -15.0 && f.dx(sp, i, k).abs() < pmin + 3.0
                    })
                    .collect();
                head_height(&objs.obj, f, sp, &seeds).unwrap_or(medial_z)
            } else {
                medial_z
            };
            // Centreline points of the angle bins holding at least 8 mm3, anterior to posterior: angle, centroid and
            // profile.
            let angle_points = |bins: &[(usize, f64, f64, f64)], hstat: &[(usize, f64, usize)]| {
                (0..=nb)
                    .rev()
                    .filter(|&b| (bins[b].0 as f64) * vox >= 8.0)
                    .map(|b| {
                        let (e, h) = (bins[b], hstat[b]);
                        let c = e.0 as f64;
                        let prof = [h.0 as f64 * vox, h.1 / h.0.max(1) as f64, h.2 as f64 / h.0.max(1) as f64];
                        ((b as f64 + 0.5) * 3.0, f.lps(e.1 / c, e.2 / c, e.3 / c), prof)
                    })
                    .collect::<Vec<(f64, Vec3, [f64; 3])>>()
            };
            let (cl, profile): (Vec<(f64, Vec3)>, Vec<[f64; 3]>) =
                angle_points(&bins, &hstat).into_iter().map(|(t, p, h)| ((t, p), h)).unzip();
            // The reported centreline: the angle bins outside the zone, then the neck and head, from the zone's edge
            // to the midline; each of those points' angle is its voxels' mean angle, kept below the point before it
            // so that the centreline stays ordered by angle.
            let mut reported = angle_points(&bins_out, &hstat_out);
            for n in neck.iter().rev() {
                if (n.0 as f64) * vox >= 8.0 {
                    let c = n.0 as f64;
                    let before = reported.last().map_or(f64::INFINITY, |p| p.0);
                    let t = (n.4 / c).min(before - 0.01);
                    reported.push((t, f.lps(n.1 / c, n.2 / c, n.3 / c), [c * vox, n.5 / c, n.6 as f64 / c]));
                }
            }
            let arc: f64 = cl.windows(2).map(|w| crate::volume::norm(sub(w[1].1, w[0].1))).sum();
            let a = f.lps(bmin[0] as f64, bmin[1] as f64, bmin[2] as f64);
            let b = f.lps(bmax[0] as f64, bmax[1] as f64, bmax[2] as f64);
            let bb =
                [[a[0].min(b[0]), a[1].min(b[1]), a[2].min(b[2])], [a[0].max(b[0]), a[1].max(b[1]), a[2].max(b[2])]];
            let mean_dx = sdx / c;
            ObjInfo {
                id: id as u16,
                count: l.len(),
                mean_dx,
                mean_dp: sdp / c,
                min_abs_dx: mindx,
                bbox_lps: bb,
                bbox_idx: [bmin, bmax],
                centroid_z: f.lps(0.0, 0.0, sz / c)[2],
                medial_z,
                medial_y,
                head_z,
                centreline: cl,
                profile,
                reported,
                arc_mm: arc,
                kind: Kind::Other,
                side: if mean_dx >= 0.0 { Side::Left } else { Side::Right },
            }
        })
        .collect()
}

/// The voxels of each object id (0 and the spine left out) where `keep(index, id)`, in index order: `n + 1` lists.
/// Slabs of slices are scanned in parallel and their lists appended in slice order, so that each list is in the
/// order a single scan finds it.
pub fn object_lists(obj: &[u16], n: usize, keep: impl Fn(usize, u16) -> bool + Sync) -> Vec<Vec<u32>> {
    const SLAB: usize = 1 << 20;
    let parts: Vec<Vec<(u16, u32)>> = obj
        .par_chunks(SLAB)
        .enumerate()
        .map(|(c, ch)| {
            // In blocks, skipping those of background alone (most of the volume) by a quick test.
            const BLOCK: usize = 64;
            let mut out = Vec::new();
            for (b, blk) in ch.chunks(BLOCK).enumerate() {
                if blk.iter().fold(0u16, |a, &o| a | o) == 0 {
                    continue;
                }
                let base = c * SLAB + b * BLOCK;
                out.extend(
                    blk.iter()
                        .enumerate()
                        .filter(|&(p, &o)| o != 0 && o != SPINE_ID && keep(base + p, o))
                        .map(|(p, &o)| (o, (base + p) as u32)),
                );
            }
            out
        })
        .collect();
    let mut lists: Vec<Vec<u32>> = vec![Vec::new(); n + 1];
    for part in parts {
        for (o, q) in part {
            lists[o as usize].push(q);
        }
    }
    lists
}

/// Distance (mm) from `p` to the polyline `l`, and whether the nearest point lies beyond one of its two ends.
pub fn polyline_distance(p: Vec3, l: &[Vec3]) -> (f64, bool) {
    let (mut best, mut beyond) = (f64::INFINITY, false);
    let last = l.len().saturating_sub(2);
    for (s, w) in l.windows(2).enumerate() {
        let (a, b) = (w[0], w[1]);
        let ab = sub(b, a);
        let ap = sub(p, a);
        let l2 = dot(ab, ab);
        let t_raw = if l2 > 0.0 { dot(ap, ab) / l2 } else { 0.0 };
        let t = t_raw.clamp(0.0, 1.0);
        let q = [a[0] + t * ab[0] - p[0], a[1] + t * ab[1] - p[1], a[2] + t * ab[2] - p[2]];
        let d = norm(q);
        if d < best {
            best = d;
            beyond = (s == 0 && t_raw <= 0.0) || (s == last && t_raw >= 1.0);
        }
    }
    (best, beyond)
}

/// A polyline's segments, prepared for [`PathSegments::far_beside`]: each segment's start, direction and squared
/// length (computed as [`polyline_distance`] computes them, so that the distances agree to the last bit), and the
/// centre and radius of the ball holding it, to skip segments that cannot be nearest.
#[derive(Debug, Clone)]
pub struct PathSegments {
    /// (a, b - a, |b - a|^2, centre, radius).
    segs: Vec<(Vec3, Vec3, f64, Vec3, f64)>,
}

impl PathSegments {
    pub fn new(l: &[Vec3]) -> PathSegments {
        let segs = l
            .windows(2)
            .map(|w| {
                let (a, b) = (w[0], w[1]);
                let ab = sub(b, a);
                let l2 = dot(ab, ab);
                let c = [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), 0.5 * (a[2] + b[2])];
                (a, ab, l2, c, 0.5 * l2.sqrt())
            })
            .collect();
        PathSegments { segs }
    }

    /// Distance from `p` to segment `s` and the segment parameter before clamping, as in [`polyline_distance`].
    #[inline]
    fn seg_distance(&self, p: Vec3, s: usize) -> (f64, f64) {
        let (a, ab, l2, _, _) = self.segs[s];
        let ap = sub(p, a);
        let t_raw = if l2 > 0.0 { dot(ap, ab) / l2 } else { 0.0 };
        let t = t_raw.clamp(0.0, 1.0);
        let q = [a[0] + t * ab[0] - p[0], a[1] + t * ab[1] - p[1], a[2] + t * ab[2] - p[2]];
        (norm(q), t_raw)
    }

    /// Whether [`polyline_distance`] of `p` would say `dist > limit && !beyond`, with the same result, evaluating
    /// few segments: `hint` (the segment nearest to the previous point asked, updated here) gives an upper bound on
    /// the distance first; a bound at or below `limit` answers at once (the nearest distance is no larger), and
    /// otherwise only segments whose ball comes within the bound are measured, in order, so that the nearest one
    /// (the first of equals) is the one `polyline_distance` finds.
    pub fn far_beside(&self, p: Vec3, limit: f64, hint: &mut usize) -> bool {
        let n = self.segs.len();
        if n == 0 {
            return false;
        }
        let h = (*hint).min(n - 1);
        let (bound, _) = self.seg_distance(p, h);
        if bound <= limit {
            return false;
        }
        // A segment whose ball lies further than the bound (with a margin far above rounding) is not the nearest.
        let (mut best, mut beyond, mut at) = (f64::INFINITY, false, h);
        let last = n - 1;
        for s in 0..n {
            let (_, _, _, c, r) = self.segs[s];
            let reach = bound + r + 1e-6;
            let dc = sub(p, c);
            if dot(dc, dc) > reach * reach {
                continue;
            }
            let (d, t_raw) = self.seg_distance(p, s);
            if d < best {
                best = d;
                beyond = (s == 0 && t_raw <= 0.0) || (s == last && t_raw >= 1.0);
                at = s;
            }
        }
        *hint = at;
        best > limit && !beyond
    }
}

/// Rib voxels farther than this (mm) from the rib's own path may go back to a scapula they touch: a rib is at most
/// about 15 mm across, so its own voxels lie within 8-10 mm of a centreline through it.
pub const BESIDE_PATH_MM: f64 = 12.0;

/// Give back to the scapulae what the rib growth took from them. Where a scapula lies within the near-lung distance
/// of the pleura (a thin patient's blade and inferior angle, in slices where the lung is large), only ribs may grow
/// there, so a rib that touches the blade floods it. Each rib's path is its robust centreline (per 3-degree bin
/// round the chest axis, the component-wise median of its voxels, which the minority of scapula voxels in a bin
/// cannot pull); rib voxels more than [`BESIDE_PATH_MM`] from that path (and not beyond its ends: the head, the
/// sternal end) form connected pieces, and a piece that touches a scapula object becomes part of it. Pieces beside
/// the path that touch no scapula stay with the rib. `rib_ids` and `scapula_ids` flag object ids (`objs.n + 1`
/// entries); `changed` gets the ids of the ribs that gave voxels and the scapulae that took them. Returns the number
/// of voxels moved.
pub fn return_scapula_beside_ribs(
    objs: &mut Objects,
    rib_ids: &[bool],
    scapula_ids: &[bool],
    f: &Frame,
    sp: &SpineTrace,
    ax: &Axis,
    changed: &mut [bool],
) -> usize {
    let d = f.d;
    let lists = object_lists(&objs.obj, objs.n, |_, o| rib_ids[o as usize]);
    let vox = f.di * f.dj * f.dk;
    let obj = &objs.obj;
    let offs = morph::neighbour_offsets(true);
    let moves: Vec<(Vec<u32>, u16, u16)> = lists
        .par_iter()
        .enumerate()
        .filter(|(_, l)| !l.is_empty())
        .flat_map_iter(|(from, l)| {
            let nb = 60;
            let mut bins: Vec<Vec<Vec3>> = vec![Vec::new(); nb + 1];
            let pts: Vec<Vec3> = l
                .iter()
                .map(|&q| {
                    let (i, j, k) = d.ijk(q as usize);
                    let p = f.lps(i as f64, j as f64, k as f64);
                    let b = ((theta(f, sp, ax, i, j, k) / 3.0) as usize).min(nb);
                    bins[b].push(p);
                    p
                })
                .collect();
            // Anterior to posterior, as the reported centrelines.
            let mut path: Vec<Vec3> = Vec::new();
            for b in bins.iter_mut().rev() {
                if (b.len() as f64) * vox < 8.0 {
                    continue;
                }
                let mut m = [0.0; 3];
                for (a, v) in m.iter_mut().enumerate() {
                    let mut c: Vec<f64> = b.iter().map(|p| p[a]).collect();
                    c.sort_by(|x, y| x.total_cmp(y));
                    *v = c[c.len() / 2];
                }
                path.push(m);
            }
            if path.len() < 2 {
                return Vec::new();
            }
            let segs = PathSegments::new(&path);
            let mut hint = 0;
            let mut far: Vec<u32> = l
                .iter()
                .zip(&pts)
                .filter(|(_, p)| segs.far_beside(**p, BESIDE_PATH_MM, &mut hint))
                .map(|(&q, _)| q)
                .collect();
            far.sort_unstable();
            // Connected pieces of the far voxels (26-connected), each given to the scapula it touches most.
            let mut seen = vec![false; far.len()];
            let mut out = Vec::new();
            for s in 0..far.len() {
                if seen[s] {
                    continue;
                }
                seen[s] = true;
                let mut piece = vec![far[s]];
                let mut touch: std::collections::BTreeMap<u16, usize> = Default::default();
                let mut n = 0;
                while n < piece.len() {
                    let (i, j, k) = d.ijk(piece[n] as usize);
                    n += 1;
                    for &(a, b, c) in &offs {
                        let (x, y, z) = (i as isize + a, j as isize + b, k as isize + c);
                        if x < 0 || y < 0 || z < 0 || x >= d.ni as isize || y >= d.nj as isize || z >= d.nk as isize {
                            continue;
                        }
                        let q = d.idx(x as usize, y as usize, z as usize);
                        let o = obj[q];
                        if o != 0 && o != SPINE_ID && scapula_ids[o as usize] {
                            *touch.entry(o).or_insert(0) += 1;
                        } else if let Ok(t) = far.binary_search(&(q as u32)) {
                            if !seen[t] {
                                seen[t] = true;
                                piece.push(q as u32);
                            }
                        }
                    }
                }
                if let Some((&to, _)) = touch.iter().max_by_key(|(id, c)| (**c, std::cmp::Reverse(**id))) {
                    out.push((piece, from as u16, to));
                }
            }
            out
        })
        .collect();
    let mut moved = 0;
    for (piece, from, to) in moves {
        moved += piece.len();
        changed[from as usize] = true;
        changed[to as usize] = true;
        for q in piece {
            objs.obj[q as usize] = to;
        }
    }
    moved
}

/// The height (LPS z, mm) of a rib's head, from `seeds`, the rib's most medial voxels.
///
/// The spine's growth takes the neck and head of a rib where they touch the transverse process and the vertebral
/// body, so a rib object usually ends 30-40 mm from the midline, at the tubercle, and its most medial voxels sit lower
/// than the head by the rib's descent over the neck: on the whole-body series 8-11 mm for the 12th ribs, whose shafts
/// fall steeply from the spine. The neck is followed into the spine's voxels (`obj == SPINE_ID`) by a 6-connected
/// growth that only moves medially and forwards (never more than half a voxel lateral or backward of the voxel it
/// comes from, so it cannot run out along the transverse process or back into the lamina), stays within 10 mm of the
/// seeds' height, and stops 15 mm medial of the seeds and 12 mm from the midline, short of the pedicles. The head is
/// the mean height of the grown voxels within 4 mm of the most medial grown one. `None` when nothing is grown.
///
/// Used only for a rib that does not reach within [`HEAD_REACHED_DX`] of the midline: the zone's brightness flood
/// (see [`find_objects`]) now gives most ribs their necks and heads. The grown voxels are not given to the rib in the
/// label map. History: before that flood the spine took every neck and the rib labels stopped 30-40 mm from the
/// midline, at the tubercle; three growths from the rib's end were tried to give the neck back. Tried: as they are, near rib 1 (whose end lies 22 mm from
/// the midline) they spread over the vertebra's side, 5 % of the rib's voxels more than 20 mm off its path on the
/// chest series; held to 18 mm from the midline, 6 mm of height and 15 mm forward, they also take the transverse
/// process, which runs medially and forwards to its pedicle as the neck does (phantom seed 2: 166 voxels of T12
/// labelled rib 12, whose Dice fell to 0.91; every other rib gained). A third try kept, of the grown voxels away
/// from the rib's end, only the axial-slice components at least 7 mm in front of the end (the transverse process
/// lies behind the neck): it gave back only 2330 voxels on the whole-body series, about 100 per rib, and left the
/// necks of ribs 9-11 there to the spine. Telling the neck from the transverse process needed more than this growth: the brightness flood does it, as the
/// two part at the costotransverse joint's dark line.
pub fn head_height(obj: &[u16], f: &Frame, sp: &SpineTrace, seeds: &[u32]) -> Option<f64> {
    if seeds.is_empty() {
        return None;
    }
    let d = f.d;
    let z_of = |k: usize| f.lps(0.0, 0.0, k as f64)[2];
    let z0 = seeds.iter().map(|&q| z_of(d.ijk(q as usize).2)).sum::<f64>() / seeds.len() as f64;
    let dmin = seeds.iter().map(|&q| {
        let (i, _, k) = d.ijk(q as usize);
        f.dx(sp, i, k).abs()
    });
    let floor = (dmin.fold(f64::INFINITY, f64::min) - 15.0).max(12.0);
    let mut seen: std::collections::HashSet<u32> = seeds.iter().copied().collect();
    let mut front: Vec<u32> = seeds.to_vec();
    let mut grown: Vec<(f64, f64)> = Vec::new();
    while let Some(q) = front.pop() {
        let (i, j, k) = d.ijk(q as usize);
        let (dc, pc) = (f.dx(sp, i, k).abs(), f.dp(sp, j, k));
        let nb = [
            (i.wrapping_sub(1), j, k),
            (i + 1, j, k),
            (i, j.wrapping_sub(1), k),
            (i, j + 1, k),
            (i, j, k.wrapping_sub(1)),
            (i, j, k + 1),
        ];
        for (a, b, c) in nb {
            if a >= d.ni || b >= d.nj || c >= d.nk {
                continue;
            }
            let r = d.idx(a, b, c);
            if obj[r] != SPINE_ID || seen.contains(&(r as u32)) {
                continue;
            }
            let (dn, pn) = (f.dx(sp, a, c).abs(), f.dp(sp, b, c));
            if dn > dc + 0.5 * f.di || pn > pc + 0.5 * f.dj || dn < floor || (z_of(c) - z0).abs() > 10.0 {
                continue;
            }
            seen.insert(r as u32);
            front.push(r as u32);
            grown.push((dn, z_of(c)));
        }
    }
    let gmin = grown.iter().map(|g| g.0).fold(f64::INFINITY, f64::min);
    let head: Vec<f64> = grown.iter().filter(|g| g.0 <= gmin + 4.0).map(|g| g.1).collect();
    if head.is_empty() {
        return None;
    }
    Some(head.iter().sum::<f64>() / head.len() as f64)
}

/// Is this object shaped like a rib (long, thin, curving round the chest away from the midline)?
pub fn rib_like(o: &ObjInfo, vox_mm3: f64) -> bool {
    if o.centreline.len() < 3 || o.mean_dx.abs() < 25.0 {
        return false;
    }
    let span = o.centreline.first().unwrap().0 - o.centreline.last().unwrap().0;
    let area = o.count as f64 * vox_mm3 / o.arc_mm.max(1.0);
    o.arc_mm >= 30.0 && span >= 12.0 && area <= 320.0
}

/// Shape test for a short piece of a lowest rib (see [`super::rib12::accept_rib12`]): the lateral part of a rib whose
/// neck and head lie in the spine zone, where they went to the spine. `Ok` when the piece is 0.3-8 ml of bone, has at
/// least three centreline points, is thin (cross-section <= 320 mm^2, as [`rib_like`]), starts at the zone's edge
/// (`min_abs_dx` within 3 mm of `zone_half_width`: it was cut there, so it goes on towards the vertebra), lies behind
/// the chest axis (vertebral end at <= 40 deg, mean 20 mm or more behind the vertebral front), runs at least 8 mm
/// laterally from its medial end and descends while doing so, by at least 4 mm and 0.3 mm per mm of lateral run (a
/// rib leaves its vertebra downwards; a transverse process is horizontal). `Err` says which test failed.
pub fn short_rib_shape(o: &ObjInfo, zone_half_width: f64, vox_mm3: f64) -> Result<(), String> {
    let ml = o.count as f64 * vox_mm3 / 1000.0;
    if !(0.3..=8.0).contains(&ml) {
        return Err(format!("{ml:.2} ml (0.3-8 ml wanted)"));
    }
    if o.centreline.len() < 3 {
        return Err(format!("{} centreline points (3 wanted)", o.centreline.len()));
    }
    let area = o.count as f64 * vox_mm3 / o.arc_mm.max(1.0);
    if area > 320.0 {
        return Err(format!("cross-section {area:.0} mm^2 (<= 320 wanted)"));
    }
    if (o.min_abs_dx - zone_half_width).abs() > 3.0 {
        return Err(format!("medial end {:.0} mm from the midline, not at the spine zone's edge", o.min_abs_dx));
    }
    let (lat, med) = (o.centreline.first().unwrap(), o.centreline.last().unwrap());
    if med.0 > 40.0 || o.mean_dp < 20.0 {
        return Err(format!(
            "not posterior (vertebral end at {:.0} deg, {:.0} mm behind the vertebral front)",
            med.0, o.mean_dp
        ));
    }
    let run = (lat.1[0] - med.1[0]) * o.side.sign();
    let drop = med.1[2] - lat.1[2];
    if run < 8.0 {
        return Err(format!("runs {run:.0} mm laterally (8 wanted)"));
    }
    if drop < 4.0 || drop < 0.3 * run {
        return Err(format!(
            "descends {drop:.0} mm over {run:.0} mm laterally (a rib descends as it leaves the spine)"
        ));
    }
    Ok(())
}

/// In how many of the slices that hold the medial end of object `o` (its voxels within 1.5 mm of the zone's edge) that
/// end is joined, inside the slice, through bone of the spine zone to the vertebra (bone less than 15 mm from the
/// midline): a transverse process is one piece with its vertebra in the axial plane, a rib's neck is not (it meets
/// its vertebra only at the costovertebral and costotransverse joints, above and behind). Returns (joined slices,
/// slices with a medial end).
pub fn joined_to_vertebra_in_plane(
    objs: &Objects,
    o: &ObjInfo,
    cls: &[u8],
    f: &Frame,
    sp: &SpineTrace,
    zone_half_width: f64,
) -> (usize, usize) {
    let d = f.d;
    let n = d.slice_len();
    let [lo, hi] = o.bbox_idx;
    let (mut joined, mut slices) = (0, 0);
    for k in lo[2]..=hi[2] {
        let mut seen = vec![false; n];
        let mut stack: Vec<(usize, usize)> = Vec::new();
        for j in lo[1]..=hi[1] {
            for i in lo[0]..=hi[0] {
                let q = k * n + j * d.ni + i;
                if objs.obj[q] == o.id && f.dx(sp, i, k).abs() <= zone_half_width + 1.5 {
                    seen[j * d.ni + i] = true;
                    stack.push((i, j));
                }
            }
        }
        if stack.is_empty() {
            continue;
        }
        slices += 1;
        let mut hit = false;
        while let Some((i, j)) = stack.pop() {
            if f.dx(sp, i, k).abs() < 15.0 {
                hit = true;
                break;
            }
            for (a, b) in [(-1isize, -1isize), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)] {
                let (x, y) = (i as isize + a, j as isize + b);
                if x < 0 || y < 0 || x >= d.ni as isize || y >= d.nj as isize {
                    continue;
                }
                let (x, y) = (x as usize, y as usize);
                let c = cls[k * n + y * d.ni + x];
                if !seen[y * d.ni + x] && c & BONE != 0 && c & ZONE != 0 {
                    seen[y * d.ni + x] = true;
                    stack.push((x, y));
                }
            }
        }
        joined += hit as usize;
    }
    (joined, slices)
}

/// A rib candidate on one side for numbering.
#[derive(Debug, Clone)]
pub struct Cand {
    /// Indices into the object list (several fragments of one rib are merged).
    pub members: Vec<usize>,
    /// Level key, mm (higher = more cranial).
    pub level: f64,
    pub z_top: f64,
    pub z_bottom: f64,
    pub reaches_spine: bool,
    pub theta_min: f64,
    pub theta_max: f64,
    /// z of the most anterior centreline point, mm.
    pub z_anterior: f64,
    /// Height of the head (see [`head_height`]) when the rib reaches the spine, mm.
    pub head_z: f64,
    /// LPS y of the head's voxels (see [`ObjInfo::medial_y`]), mm; `NaN` when the rib does not reach the spine.
    pub head_y: f64,
    /// Voxels of all members.
    pub voxels: usize,
    /// The most anterior centreline point of the members, LPS mm.
    pub anterior: Vec3,
    /// Touches the first or last slice of the field.
    pub truncated: bool,
}

/// Slope (mm of descent per degree of angle) of the ribs, measured on the rib-like objects; default 0.55.
pub fn rib_slope(objs: &[ObjInfo]) -> f64 {
    let mut s: Vec<f64> = Vec::new();
    for o in objs.iter().filter(|o| o.kind == Kind::Rib) {
        let pts: Vec<(f64, f64)> =
            o.centreline.iter().filter(|(t, _)| *t >= 20.0 && *t <= 130.0).map(|(t, p)| (*t, p[2])).collect();
        if pts.len() < 6 {
            continue;
        }
        let n = pts.len() as f64;
        let (mt, mz) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
        let (mut sxy, mut sxx) = (0.0, 0.0);
        for (t, z) in &pts {
            sxy += (t - mt) * (z - mz);
            sxx += (t - mt) * (t - mt);
        }
        if sxx > 0.0 {
            s.push(-sxy / sxx);
        }
    }
    if s.len() < 3 {
        return 0.55;
    }
    s.sort_by(|a, b| a.partial_cmp(b).unwrap());
    s[s.len() / 2].clamp(0.15, 1.2)
}

/// Level key of an object: the height of its head (its most medial voxels) when it reaches the spine; otherwise the
/// height of its vertebral end brought to a common angle of 20 degrees with the measured rib slope (an
/// extrapolation, for a rib whose posterior part is out of the field).
pub fn level_of(o: &ObjInfo, slope: f64, reaches_spine: bool) -> f64 {
    if reaches_spine && o.medial_z.is_finite() {
        return o.medial_z;
    }
    let tmin = o.centreline.last().map(|p| p.0).unwrap_or(0.0);
    let v: Vec<f64> =
        o.centreline.iter().filter(|(t, _)| *t <= tmin + 9.0).map(|(t, p)| p[2] + slope * (t - 20.0)).collect();
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Whether two rib pieces (object indices into `objs`) continue each other: an end of one's centreline lies within
/// [`FRAGMENT_GAP_MM`] of an end of the other's (a piece of the neighbouring rib's anterior end can sit at a rib's
/// level key, but 25-50 mm above its anterior end).
pub fn continues(objs: &[ObjInfo], a: &[usize], b: &[usize]) -> bool {
    let ends = |mm: &[usize]| -> Vec<Vec3> {
        mm.iter()
            .flat_map(|&i| [objs[i].centreline.first(), objs[i].centreline.last()])
            .flatten()
            .map(|p| p.1)
            .collect()
    };
    let (ea, eb) = (ends(a), ends(b));
    ea.iter().any(|x| eb.iter().any(|y| crate::volume::norm(sub(*x, *y)) < FRAGMENT_GAP_MM))
}

/// Group the rib objects of one side into candidates (fragments at the same level with disjoint angle ranges are
/// one rib) and sort them cranial to caudal.
pub fn candidates(objs: &[ObjInfo], side: Side, slope: f64, fov_dx_spine: f64, nk: usize, trace: bool) -> Vec<Cand> {
    let mut c: Vec<Cand> = objs
        .iter()
        .enumerate()
        .filter(|(_, o)| o.kind == Kind::Rib && o.side == side)
        .map(|(n, o)| {
            let reach = o.min_abs_dx < fov_dx_spine && o.centreline.last().map(|p| p.0 < 40.0).unwrap_or(false);
            (n, o, reach)
        })
        .map(|(n, o, reach)| Cand {
            members: vec![n],
            level: level_of(o, slope, reach),
            z_top: o.bbox_lps[1][2],
            z_bottom: o.bbox_lps[0][2],
            reaches_spine: reach,
            theta_min: o.centreline.last().unwrap().0,
            theta_max: o.centreline.first().unwrap().0,
            z_anterior: o.centreline.first().unwrap().1[2],
            head_z: if reach { o.head_z } else { f64::NAN },
            head_y: if reach { o.medial_y } else { f64::NAN },
            voxels: o.count,
            anterior: o.centreline.first().unwrap().1,
            truncated: o.bbox_idx[0][2] == 0 || o.bbox_idx[1][2] + 1 >= nk,
        })
        .collect();
    c.sort_by(|a, b| b.level.partial_cmp(&a.level).unwrap());
    // With enough ribs reaching the spine, those are the backbone of the count and the other pieces are attached to
    // the backbone rib at their level (or dropped from the count); without (a thin slab), every piece counts.
    let backbone = c.iter().filter(|x| x.reaches_spine).count() >= 3;
    let (mut merged, rest): (Vec<Cand>, Vec<Cand>) =
        if backbone { c.into_iter().partition(|x| x.reaches_spine) } else { (Vec::new(), c) };
    for x in rest {
        let tol = if backbone { 11.0 } else { 7.0 };
        // A fragment continues its rib: one of its ends lies near one of the rib's (a piece of the neighbouring rib's
        // anterior end can sit at this rib's level key, but 25-50 mm above its anterior end).
        let near = |m: &Cand| continues(objs, &m.members, &x.members);
        let best = merged
            .iter_mut()
            .filter(|m| (m.theta_max.min(x.theta_max) - m.theta_min.max(x.theta_min)) < 8.0)
            .filter(|m| !backbone || near(m))
            .min_by(|a, b| (a.level - x.level).abs().partial_cmp(&(b.level - x.level).abs()).unwrap());
        match best {
            Some(m) if (m.level - x.level).abs() < tol => {
                m.members.extend(x.members);
                m.z_top = m.z_top.max(x.z_top);
                m.z_bottom = m.z_bottom.min(x.z_bottom);
                m.theta_min = m.theta_min.min(x.theta_min);
                m.voxels += x.voxels;
                m.truncated |= x.truncated;
                if x.theta_max > m.theta_max {
                    m.theta_max = x.theta_max;
                    m.z_anterior = x.z_anterior;
                    m.anterior = x.anterior;
                }
            }
            _ if !backbone => merged.push(x),
            _ => {}
        }
    }
    merged.sort_by(|a, b| b.level.partial_cmp(&a.level).unwrap());
    // A "rib" isolated more than three rib spacings below (or above) the rest is a transverse process or an iliac
    // fragment, not a rib.
    if merged.len() >= 4 {
        let mut gaps: Vec<f64> = merged.windows(2).map(|w| w[0].level - w[1].level).collect();
        gaps.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let g = gaps[gaps.len() / 2].max(12.0);
        while merged.len() >= 4 && merged[merged.len() - 2].level - merged[merged.len() - 1].level > 3.0 * g {
            merged.pop();
        }
        while merged.len() >= 4 && merged[0].level - merged[1].level > 3.0 * g {
            merged.remove(0);
        }
    }
    if trace {
        for m in &merged {
            eprintln!(
                "cand {:?} level {:.0} z [{:.0},{:.0}] theta [{:.0},{:.0}] spine {} ant {:?} members {:?}",
                side,
                m.level,
                m.z_bottom,
                m.z_top,
                m.theta_min,
                m.theta_max,
                m.reaches_spine,
                m.members.iter().map(|&i| objs[i].centreline[0]).max_by(|a, b| a.0.partial_cmp(&b.0).unwrap()),
                m.members.iter().map(|&i| (objs[i].id, objs[i].count)).collect::<Vec<_>>()
            );
        }
    }
    merged
}

/// Angle (deg) of the costochondral junction on a rib's centreline, or `None` when no calcified cartilage is seen.
///
/// `cl` holds (angle, point, profile) ordered anterior to posterior (see [`ObjInfo::profile`]). Bony rib is cortex
/// round fatty marrow, and barely any of its voxels reach 900 HU; calcified costal cartilage is dense granules, and a
/// tenth to a third of its voxels do. Going forward from the lateral wall (angle >= 95 deg), the junction is the first
/// point whose dense fraction exceeds the rib's own posterior level (`3 x` its median over 30-95 deg, plus 0.03, and
/// at least 0.05) with one of the next two anterior points also over it; the junction lies half-way between that
/// point and the bony one behind it. A rib without calcified cartilage (young patients, the phantom) is not cut.
pub fn costochondral_junction(cl: &[(f64, Vec3, [f64; 3])]) -> Option<f64> {
    let mut base: Vec<f64> = cl.iter().filter(|c| c.0 >= 30.0 && c.0 <= 95.0).map(|c| c.2[2]).collect();
    if base.len() < 3 {
        return None;
    }
    base.sort_by(|a, b| a.total_cmp(b));
    let thr = (3.0 * base[base.len() / 2] + 0.03).max(0.05);
    // Posterior to anterior: indices from the end.
    let n = cl.len();
    for r in 1..n {
        let i = n - 1 - r; // point i, its posterior neighbour i + 1
        if cl[i].0 < 95.0 || cl[i].2[2] < thr {
            continue;
        }
        let next = (1..=2).filter_map(|s| i.checked_sub(s)).any(|a| cl[a].2[2] >= thr);
        if next {
            return Some(0.5 * (cl[i].0 + cl[i + 1].0));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn far_beside_agrees_with_polyline_distance_everywhere() {
        // A rib-like arc (with a repeated vertex, a zero-length segment) and points on a grid round it, in an order
        // that jumps about, so that the hint is often wrong.
        let mut path: Vec<Vec3> = (0..40)
            .map(|s| {
                let a = s as f64 * 0.08;
                [120.0 * a.cos(), 90.0 * a.sin(), -0.6 * s as f64]
            })
            .collect();
        path.insert(10, path[10]);
        let segs = PathSegments::new(&path);
        let mut hint = 0;
        let mut x: u64 = 0x9e3779b97f4a7c15;
        let (mut far, mut near) = (0, 0);
        for _ in 0..20000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let r = |k: u32| ((x >> k) & 0xffff) as f64 / 65535.0;
            let p = [-160.0 + 320.0 * r(0), -40.0 + 180.0 * r(16), -40.0 + 30.0 * r(32)];
            let (dist, beyond) = polyline_distance(p, &path);
            let want = dist > BESIDE_PATH_MM && !beyond;
            assert_eq!(segs.far_beside(p, BESIDE_PATH_MM, &mut hint), want, "{p:?}: {dist} {beyond}");
            if want {
                far += 1;
            } else {
                near += 1;
            }
        }
        assert!(far > 1000 && near > 1000, "{far} {near}");
    }

    /// Widest-path bottleneck (the brightest path's darkest voxel) from `seed` to every voxel, by Bellman-Ford
    /// relaxation over the 26-neighbourhood: independent of the flood's bucket queue.
    fn bottleneck(hu: &[i16], d: Dims, seed: usize) -> Vec<i32> {
        let mut b = vec![i32::MIN; d.len()];
        b[seed] = i32::MAX;
        let offs = morph::neighbour_offsets(true);
        loop {
            let mut changed = false;
            for q in 0..d.len() {
                let (i, j, k) = d.ijk(q);
                for &(a, bb, c) in &offs {
                    let (x, y, z) = (i as isize + a, j as isize + bb, k as isize + c);
                    if x < 0 || y < 0 || z < 0 || x >= d.ni as isize || y >= d.nj as isize || z >= d.nk as isize {
                        continue;
                    }
                    let p = d.idx(x as usize, y as usize, z as usize);
                    if b[p] == i32::MIN {
                        continue;
                    }
                    let v = b[p].min(hu[q] as i32);
                    if q != seed && v > b[q] {
                        b[q] = v;
                        changed = true;
                    }
                }
            }
            if !changed {
                return b;
            }
        }
    }

    #[test]
    fn flood_by_brightness_gives_each_voxel_to_the_brightest_path() {
        let d = Dims { ni: 9, nj: 7, nk: 4 };
        // HU on the flood's 10 HU steps, 100-1500, so that its buckets are exact.
        let mut state = 12345u64;
        let hu: Vec<i16> = (0..d.len())
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (100 + 10 * ((state >> 33) % 141)) as i16
            })
            .collect();
        let (sa, sb) = (d.idx(0, 0, 0), d.idx(8, 6, 3));
        let mut obj = vec![0u16; d.len()];
        obj[sa] = 1;
        obj[sb] = SPINE_ID;
        flood_by_brightness(&mut obj, d, vec![sa as u32, sb as u32], &hu, i16::MIN, &|_, _| true);
        let (ba, bb) = (bottleneck(&hu, d, sa), bottleneck(&hu, d, sb));
        for q in 0..d.len() {
            assert!(obj[q] != 0, "voxel {q} not reached");
            if obj[q] == 1 {
                assert!(ba[q] >= bb[q], "voxel {q}: to seed A by {} but seed B's path is brighter ({})", ba[q], bb[q]);
            } else {
                assert!(bb[q] >= ba[q], "voxel {q}: to seed B by {} but seed A's path is brighter ({})", bb[q], ba[q]);
            }
        }
        // A dark joint between two bright bones: each bone goes whole to its own seed, wherever the seeds lie.
        let d = Dims { ni: 20, nj: 3, nk: 3 };
        let hu: Vec<i16> = (0..d.len()).map(|q| if d.ijk(q).0 == 14 { 150 } else { 700 }).collect();
        let mut obj = vec![0u16; d.len()];
        let (sa, sb) = (d.idx(0, 1, 1), d.idx(19, 1, 1));
        obj[sa] = 1;
        obj[sb] = SPINE_ID;
        flood_by_brightness(&mut obj, d, vec![sa as u32, sb as u32], &hu, i16::MIN, &|_, _| true);
        for q in 0..d.len() {
            let i = d.ijk(q).0;
            if i < 14 {
                assert_eq!(obj[q], 1, "column {i}");
            } else if i > 14 {
                assert_eq!(obj[q], SPINE_ID, "column {i}");
            }
        }
        // Below the floor nothing is taken.
        let mut obj = vec![0u16; d.len()];
        obj[sa] = 1;
        flood_by_brightness(&mut obj, d, vec![sa as u32], &hu, 200, &|_, _| true);
        assert!((0..d.len()).all(|q| (obj[q] != 0) == (d.ijk(q).0 < 14)));
    }

    /// A grid of 1 mm voxels with identity axes at the origin, and a straight spine at column `xs`, vertebral front
    /// at row 10.
    fn unit_frame(dims: [usize; 3], xs: f64) -> (Dims, Frame, SpineTrace) {
        let d = Dims { ni: dims[0], nj: dims[1], nk: dims[2] };
        let geom = crate::volume::Geometry {
            dims,
            spacing: [1.0; 3],
            origin: [0.0; 3],
            axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        };
        let f = Frame { d, di: 1.0, dj: 1.0, dk: 1.0, sx: 1.0, sy: 1.0, geom };
        let sp = SpineTrace { xs: vec![xs; dims[2]], ya: vec![10.0; dims[2]], found: vec![true; dims[2]] };
        (d, f, sp)
    }

    #[test]
    fn a_head_is_followed_up_the_neck_into_the_spine_and_not_into_the_body_or_the_transverse_process() {
        // 1 mm voxels, spine midline at i = 20, vertebral front at j = 10, z = k (origin 0).
        let (d, f, sp) = unit_frame([80, 60, 60], 20.0);
        let mut obj = vec![0u16; d.len()];
        let mut put = |i: usize, kc: usize, id: u16| {
            for j in 29..=31 {
                for k in kc - 1..=kc + 1 {
                    obj[d.idx(i, j, k)] = id;
                }
            }
        };
        // The neck, in the spine label: level at z = 30 from dx 14 to 28, bending down to z = 24 at dx 34.
        for i in 34..=54 {
            put(i, if i <= 48 { 30 } else { 30 - (i - 48) }, SPINE_ID);
        }
        // The rib object, from dx 35 outwards, falling 1 mm per 2 mm.
        for i in 55..75 {
            put(i, 24 - (i - 55) / 2, 1);
        }
        // The vertebral body (|dx| < 14), touching the neck.
        for k in 0..60 {
            for j in 10..40 {
                for i in 7..34 {
                    obj[d.idx(i, j, k)] = SPINE_ID;
                }
            }
        }
        // Behind the neck, bone running down the back (a lamina): growing backwards would take it, at z 15-31.
        for i in 40..45 {
            for j in 32..45 {
                for k in 15..32 {
                    obj[d.idx(i, j, k)] = SPINE_ID;
                }
            }
        }
        let seeds: Vec<u32> = (0..d.len()).filter(|&q| obj[q] == 1 && d.ijk(q).0 < 58).map(|q| q as u32).collect();
        let medial = seeds.iter().map(|&q| d.ijk(q as usize).2 as f64).sum::<f64>() / seeds.len() as f64;
        let head = head_height(&obj, &f, &sp, &seeds).expect("grown");
        assert!((medial - 24.0).abs() < 1.0, "medial end at {medial}");
        assert!((head - 30.0).abs() < 0.5, "head at {head}, 30 expected");
        // A rib end that touches no spine voxel has no head of its own.
        let mut lone = vec![0u16; d.len()];
        for &q in &seeds {
            lone[q as usize] = 1;
        }
        assert!(head_height(&lone, &f, &sp, &seeds).is_none());
        assert!(head_height(&obj, &f, &sp, &[]).is_none());
    }

    #[test]
    fn costochondral_junction_is_where_calcified_cartilage_starts() {
        // Bony from 30 to 120 deg (no dense voxels), calcified from 126 deg on; one dense outlier at 105 deg alone.
        let mut cl: Vec<(f64, Vec3, [f64; 3])> = (10..=50)
            .rev()
            .map(|b| {
                let t = b as f64 * 3.0;
                let calc = if t >= 126.0 {
                    0.2
                } else if t == 105.0 {
                    0.3
                } else {
                    0.0
                };
                (t, [0.0; 3], [300.0, 400.0, calc])
            })
            .collect();
        assert_eq!(costochondral_junction(&cl), Some(124.5));
        // No calcification: no cut.
        for c in cl.iter_mut() {
            c.2[2] = 0.0;
        }
        assert_eq!(costochondral_junction(&cl), None);
        // Uniformly dense bone (the phantom's cortex, a high-dose scan): the rib's own level, no cut.
        for c in cl.iter_mut() {
            c.2[2] = 0.3;
        }
        assert_eq!(costochondral_junction(&cl), None);
    }

    #[test]
    fn level_is_head_height_when_the_rib_reaches_the_spine() {
        let o = ObjInfo {
            id: 1,
            count: 100,
            mean_dx: 60.0,
            mean_dp: 0.0,
            min_abs_dx: 30.0,
            bbox_lps: [[0.0; 3]; 2],
            bbox_idx: [[0; 3]; 2],
            centroid_z: -50.0,
            medial_z: -12.0,
            medial_y: 0.0,
            head_z: -12.0,
            centreline: vec![(150.0, [0.0, 0.0, -100.0]), (90.0, [0.0, 0.0, -60.0]), (30.0, [0.0, 0.0, -20.0])],
            profile: vec![[100.0, 500.0, 0.5]; 3],
            reported: vec![],
            arc_mm: 100.0,
            kind: Kind::Rib,
            side: Side::Left,
        };
        assert_eq!(level_of(&o, 0.5, true), -12.0);
        // Extrapolated from the vertebral end (theta 30 -> 20 with 0.5 mm/deg): -20 + 0.5 * 10.
        assert!((level_of(&o, 0.5, false) - (-15.0)).abs() < 1e-9);
    }

    /// The chest series' right 12th rib piece (0.9 ml, 1 mm^3 voxels here): medial end at the zone's edge (38 mm),
    /// 56 mm behind the vertebral front, running 19 mm laterally while it descends 15 mm.
    fn rib12_piece() -> ObjInfo {
        ObjInfo {
            id: 23,
            count: 900,
            mean_dx: -50.0,
            mean_dp: 56.0,
            min_abs_dx: 38.2,
            bbox_lps: [[-78.0, 56.0, -333.0], [-53.0, 70.0, -308.0]],
            bbox_idx: [[0; 3]; 2],
            centroid_z: -320.0,
            medial_z: -313.0,
            medial_y: 60.0,
            head_z: -305.0,
            centreline: vec![
                (37.5, [-74.0, 67.0, -328.0]),
                (34.5, [-67.0, 64.0, -322.0]),
                (31.5, [-60.0, 62.0, -315.0]),
                (28.5, [-55.0, 61.0, -313.0]),
            ],
            profile: vec![[100.0, 400.0, 0.0]; 4],
            reported: vec![],
            arc_mm: 25.0,
            kind: Kind::Spine,
            side: Side::Right,
        }
    }

    #[test]
    fn a_short_rib_piece_leaves_the_zone_edge_downwards_and_a_transverse_process_does_not() {
        let o = rib12_piece();
        assert_eq!(short_rib_shape(&o, 38.0, 1.0), Ok(()));
        // Horizontal (a transverse process' tip cut at the zone's edge): no descent.
        let mut tp = rib12_piece();
        for p in tp.centreline.iter_mut() {
            p.1[2] = -313.0;
        }
        assert!(short_rib_shape(&tp, 38.0, 1.0).unwrap_err().contains("descends"));
        // Rising laterally.
        let mut up = rib12_piece();
        for p in up.centreline.iter_mut() {
            p.1[2] = -313.0 - 0.5 * (-313.0 - p.1[2]);
        }
        up.centreline[0].1[2] = -300.0;
        assert!(short_rib_shape(&up, 38.0, 1.0).is_err());
        // Barely lateral: runs 5 mm.
        let mut stub = rib12_piece();
        stub.centreline[0].1[0] = -60.0;
        assert!(short_rib_shape(&stub, 38.0, 1.0).unwrap_err().contains("laterally"));
        // Not at the zone's edge (a free fragment farther out), in front of the spine, too big or too small.
        let mut far = rib12_piece();
        far.min_abs_dx = 55.0;
        assert!(short_rib_shape(&far, 38.0, 1.0).unwrap_err().contains("zone"));
        let mut front = rib12_piece();
        front.mean_dp = -10.0;
        assert!(short_rib_shape(&front, 38.0, 1.0).unwrap_err().contains("posterior"));
        assert!(short_rib_shape(&o, 38.0, 10.0).unwrap_err().contains("ml"));
        assert!(short_rib_shape(&o, 38.0, 0.2).unwrap_err().contains("ml"));
        // Thick for its length (a vertebral fragment).
        let mut blob = rib12_piece();
        blob.arc_mm = 2.5;
        assert!(short_rib_shape(&blob, 38.0, 1.0).unwrap_err().contains("cross-section"));
    }

    #[test]
    fn a_medial_end_is_joined_to_its_vertebra_in_plane_only_through_bone_of_the_zone() {
        // 1 mm voxels, midline at i = 40, vertebral front at j = 10; zone half width 20 mm.
        let (d, f, sp) = unit_frame([80, 40, 6], 40.0);
        let mut cls = vec![0u8; d.len()];
        let mut obj = vec![0u16; d.len()];
        for k in 0..6 {
            for j in 10..30 {
                for i in 20..=60 {
                    cls[d.idx(i, j, k)] |= ZONE;
                }
                for i in 31..=49 {
                    cls[d.idx(i, j, k)] |= BONE;
                }
            }
            // The piece outside the zone, 21-30 mm left of the midline, row 15.
            for i in 61..=70 {
                cls[d.idx(i, 15, k)] |= BONE;
                obj[d.idx(i, 15, k)] = 5;
            }
            // Its neck inside the zone, 16-20 mm out, joined to the vertebra (edge at 9 mm) in slices 0-1 only.
            let from = if k < 2 { 50 } else { 56 };
            for i in from..=60 {
                cls[d.idx(i, 15, k)] |= BONE;
            }
        }
        let objs = Objects { obj, n: 5, sternum: None, clavicles: vec![], scapulae: vec![], sternum_top: None };
        let mut o = rib12_piece();
        o.id = 5;
        o.bbox_idx = [[61, 15, 0], [70, 15, 5]];
        assert_eq!(joined_to_vertebra_in_plane(&objs, &o, &cls, &f, &sp, 20.0), (2, 6));
        // The same bone outside the spine zone does not join it (the flood stays in the zone).
        let mut c2 = cls.clone();
        for k in 0..2 {
            for i in 50..=55 {
                c2[d.idx(i, 15, k)] &= !ZONE;
            }
        }
        assert_eq!(joined_to_vertebra_in_plane(&objs, &o, &c2, &f, &sp, 20.0), (0, 6));
    }
}
