//! segment: body, lungs, bone, every rib labelled left/right 1-12, sternum, spine, and the intercostal spaces.
//!
//! The stage runs classical image processing only (see the submodules): [`tissue`] (body, lungs, bone masks),
//! [`spine`] (the vertebral column traced per slice), [`ribs`] (rib objects split from the spine, sternum, scapulae
//! and clavicles), [`numbering`] (the ribs numbered by their level along the spine with explicit anchors; a piece
//! standing for two fused ribs split in [`fused`]; a 12th rib too short to look like a rib taken only on the
//! evidence of [`rib12::accept_rib12`]), [`levels`] (intervertebral foramina or discs along the spine, for an
//! independent cross-check of the rib numbers that warns and lowers the confidence but never renumbers),
//! [`cartilage`] (uncalcified costal cartilage grown from the rib ends), [`ics`] (intercostal mid-curves, continued
//! between the costal cartilages, and chest-wall regions), [`morph`] (the morphology they share) and [`qc`] (the
//! quick-look picture). It does no file I/O: the pipeline runner writes the stage folder (`labels.nii.gz`,
//! `ribs.json`, `qc.png`, ...) from the returned [`Segmentation`].
//!
//! [`run`] is a short sequence of steps, each a private function of this module (in the file in the order they run):
//! the grid's frame; the tissue classes; the spine and the rib zone beside it; the chest axis, spinal canal and
//! spine's curve the later steps measure with; the bone objects, classified, with the scapulae set right; the ladder
//! of rib levels (a piece standing for two ribs split); the numbers chosen from its anchors and given to the pieces;
//! rib 12; the left/right and vertebral checks of the numbers; each numbered rib's centreline and costochondral
//! junction; calcifications told from cartilage; the label map with the ribs' marrow filled; the costal cartilage
//! grown from the rib ends; the report's ribs, intercostal spaces and numbering; the QC picture. With `--trace` the
//! steps print their findings and timings ([`SegmentConfig::trace`]).
//!
//! Small bright groups that no seed reached are called costal cartilage or spine by their position; those in the
//! mediastinum (inside the lungs' per-slice convex hull: coronary and aortic calcium) or below the rib cage (vascular
//! calcium) are labelled body instead (see `not_bone_calcifications`).
//!
//! Deliberately not done: organs other than the lungs, per-vertebra labels, oblique (non axis-aligned) grids.

use ndarray::Array3;
use serde::{Deserialize, Serialize};

use crate::labels::Side;
use crate::volume::Vec3;

/// Format version of `ribs.json` (and the segment stage's cache key); bump when its schema or content changes (2: ICS
/// mid-curves continued between the costal cartilages; 3: each rib's head height and the vertebral levels of the
/// cross-check; 4: rib labels and centrelines include the neck and head, to the vertebral end; 5: the numbering of
/// the whole rib cage, [`NumberingReport`]; 6: the stage folder also holds labels.ctbl, labels.json,
/// ics_labels.nii.gz and ics_labels.ctbl).
pub const RIBS_FORMAT_VERSION: u32 = 6;

/// Tunable settings of the stage (hashed into the cache key).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct SegmentConfig {
    /// Bone hysteresis: strong core threshold, HU.
    pub bone_strong_hu: i16,
    /// Bone hysteresis: weak threshold the core is grown into, HU.
    pub bone_weak_hu: i16,
    /// Rib voxels below this HU are dropped from the rib labels (after the objects are found with the weaker
    /// threshold, which keeps thin low-dose bone connected); the marrow fill puts the enclosed ones back.
    pub rib_trim_hu: i16,
    /// When neither rib 1 nor rib 12 can be proven in the field of view, still number the ribs (from the lowest rib
    /// as 12, with a warning and low confidence) rather than leaving them unnumbered.
    pub number_unanchored: bool,
    /// Print the stage's intermediate findings (step timings, rib candidates and levels, the vertebral levels, rib-12
    /// pieces weighed, ICS continuations) to stderr, for whoever tunes the stage: `portplan segment --trace`. It
    /// changes no output, so it is neither read from the procedure file nor part of the cache key.
    #[serde(skip)]
    pub trace: bool,
}

impl Default for SegmentConfig {
    fn default() -> Self {
        SegmentConfig {
            bone_strong_hu: 200,
            bone_weak_hu: 130,
            rib_trim_hu: 160,
            number_unanchored: false,
            trace: false,
        }
    }
}

/// One rib as found.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RibInfo {
    pub side: Side,
    /// 1-12, or `None` when the number cannot be proven (then it has no rib label in the map).
    pub number: Option<u8>,
    /// The label value in `labels.nii.gz` (92-115, or `labels::OTHER_BONE` when unnumbered).
    pub label: u8,
    pub voxel_count: usize,
    /// Ordered polyline in LPS mm, sternal end to vertebral end.
    pub centreline: Vec<Vec3>,
    /// LPS bounding box [min, max], mm.
    pub bbox: [Vec3; 2],
    /// 0..1.
    pub confidence: f64,
    /// Why it got its number, in words.
    pub reason: String,
    /// Height (LPS z, mm) of the rib's head as the vertebral cross-check measured it ([`ribs::head_height`]);
    /// `None` when the rib does not reach the spine, is unnumbered, or reaches the top slice.
    pub head_z: Option<f64>,
}

/// The vertebral levels the cross-check counted rib heads against (see [`levels`]).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct VertebralLevels {
    /// The landmark: "intervertebral foramina" or "discs".
    pub marker: String,
    /// LPS z of each level, mm, top to bottom.
    pub z: Vec<f64>,
    /// Per level: inferred from the spacing of its neighbours rather than seen.
    pub inferred: Vec<bool>,
}

/// One intercostal space as found.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IcsInfo {
    pub side: Side,
    /// ICS k lies between rib k and rib k+1.
    pub number: u8,
    /// Mid-curve between the two rib centrelines, sternal end to the posterior angle, LPS mm. In front of a rib's
    /// costochondral junction it runs between the costal cartilages instead, calcified or grown from the rib's end (see
    /// [`ics::mid_curves`], [`cartilage`]).
    pub mid_curve: Vec<Vec3>,
    /// How sure the space's number is: the lower confidence of its two ribs (see [`NUMBERING_SURE_CONFIDENCE`]).
    #[serde(default = "one")]
    pub numbering_confidence: f64,
    /// Why the number is not sure (the cue that failed or conflicts), empty when it is.
    #[serde(default)]
    pub numbering_note: String,
}

fn one() -> f64 {
    1.0
}

/// Rib numbers below this confidence are not sure enough to cut a port by: the report tells the surgeon to count the
/// ribs on the CT first. Numbers counted down from rib 1 with every cue agreeing carry 0.8-0.9; anything less has
/// a reason to doubt it: numbered only from rib 12 (0.6, which assumes 12 pairs), a vertebral cross-check that
/// disagrees (x 0.6), anchors that conflict (at most 0.45).
pub const NUMBERING_SURE_CONFIDENCE: f64 = 0.7;

/// The content of `ribs.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RibsReport {
    pub format_version: u32,
    pub ribs: Vec<RibInfo>,
    pub ics: Vec<IcsInfo>,
    /// The levels of the vertebral cross-check, when one was found.
    pub vertebral_levels: Option<VertebralLevels>,
    /// How the ribs were numbered: the ladder of levels, the cues that agreed and those that did not.
    #[serde(default)]
    pub numbering: Option<NumberingReport>,
    pub warnings: Vec<String>,
}

/// How the rib cage was numbered (see [`numbering`]): one ladder of vertebral levels for both sides, and the anchors.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct NumberingReport {
    /// The cues that fixed the numbers and any that conflict, in words.
    pub summary: String,
    /// Confidence of the numbers (below 0.5 when cues conflict: count the ribs on the CT).
    pub confidence: f64,
    /// Rib number of the ladder's top level; `None` when no cue fixes the count.
    pub first_number: Option<i32>,
    /// Median spacing of the levels along the spine, mm.
    pub spacing_mm: f64,
    /// Every anchor found, with whether the chosen numbering agrees with it.
    pub cues: Vec<numbering::Cue>,
    /// Anchors looked for and not found, with why.
    pub not_found: Vec<String>,
    /// What the ladder repaired (pieces of one rib, levels both sides miss).
    pub repairs: Vec<String>,
    /// The levels, top to bottom.
    pub levels: Vec<LevelReport>,
    /// Per side: which cues fixed its numbers, and the numbers it carries.
    pub sides: Vec<SideNumbering>,
}

/// One level of the ladder.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LevelReport {
    pub number: Option<u8>,
    /// Arc length along the spine's curve from the top of the field, mm.
    pub s_mm: f64,
    /// Head heights (LPS z, mm) of the level's left and right ribs, where present.
    pub left_head_z: Option<f64>,
    pub right_head_z: Option<f64>,
    /// A level that neither side shows, inserted from the spacing.
    pub inserted: bool,
}

/// One side's share of the numbering.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SideNumbering {
    pub side: Side,
    /// The cues that fixed this side's numbers (any cue numbers both sides: the levels are shared).
    pub fixed_by: Vec<String>,
    /// The numbers this side's ribs carry.
    pub numbers: Vec<u8>,
}

/// Everything the stage produces; the pipeline runner writes it to disk.
#[derive(Debug, Clone)]
pub struct Segmentation {
    /// Label map on the ingest volume's geometry.
    pub labels: Array3<u8>,
    pub report: RibsReport,
    /// The quick-look picture (`qc.png`).
    pub qc: image::RgbImage,
}

pub mod cartilage;
pub mod fused;
pub mod ics;
pub mod levels;
pub mod morph;
pub mod numbering;
pub mod qc;
pub mod rib12;
pub mod ribs;
pub mod spine;
pub mod tissue;

use rayon::prelude::*;

use crate::labels;
use crate::volume::Volume;
use morph::Dims;
use ribs::{Kind, SPINE_ID};
use spine::SpineTrace;
use tissue::{BODY, BONE, LUNG};

/// Errors of the segment stage.
#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    #[error("volume too small to segment: {0}")]
    TooSmall(String),
    #[error("the grid is not axis-aligned (axes {0:?}); resample to an axial grid first")]
    Oblique([[f64; 3]; 3]),
    #[error("no spine found: {0}")]
    NoSpine(String),
}

/// Run the stage: label map, rib/ICS report and QC picture for `volume` (the steps are listed in the module doc).
pub fn run(
    volume: &Volume,
    config: &SegmentConfig,
    progress: &indicatif::ProgressBar,
) -> Result<Segmentation, SegmentError> {
    let f = frame(volume)?;
    let hu = volume.hu.as_slice().expect("standard layout");
    progress.set_length(8);
    let steps = Steps { progress, trace: config.trace, t0: std::time::Instant::now() };
    let mut warnings = Vec::new();
    // Tissue classes, the spine, and what the later steps measure with.
    let mut cls = tissue_classes(hu, &f, config, &steps, &mut warnings);
    let rp = ribs::RibParams::default();
    let sp = spine_and_rib_zone(&mut cls, &f, &rp, &steps)?;
    let sc = Scene::new(hu, f, sp, rp, &cls, config);
    let mut bones = bone_objects(&sc, &cls, &steps);
    // The ribs' numbers, and their checks.
    let rungs = rib_ladder(&sc, &cls, &mut bones);
    let count = choose_numbers(&sc, rungs, bones.objs.sternum_top, &mut warnings);
    let mut nums = number_ribs(&sc, &count, &bones.info, &mut warnings);
    add_rib_12(&sc, &count, &cls, &mut bones, &mut nums, &mut warnings);
    let lr_bad = left_right_disagree(&nums.side_levels, count.rungs.lad.spacing, &mut warnings);
    let (vlevels, vcheck) = cross_check_vertebrae(&sc, &nums, &mut warnings);
    steps.inc();
    // The label map.
    let groups = rib_groups(&bones.info, &nums.assigned, config.trace);
    mark_calcifications(&sc, &cls, &mut bones, &nums.assigned);
    let mut lab = label_map(&sc, &cls, &bones, &nums.assigned, &groups);
    drop(cls);
    fill_rib_marrow(&mut lab, sc.f.d);
    steps.tick("drop");
    let grown = grow_cartilage(&sc, &mut lab, &groups, &mut warnings);
    steps.tick("cartilage::grow");
    // The report and the QC picture.
    let counts = rib_voxel_counts(&lab, sc.f.d);
    let ribs_out = rib_infos(&bones.info, &nums, &groups, &counts, &vcheck, lr_bad);
    let Dims { ni, nj, nk } = sc.f.d;
    let mut labels_arr = Array3::from_shape_vec((nk, nj, ni), lab).expect("shape");
    let ics_out = intercostal_spaces(&ribs_out, &groups, &grown, &mut labels_arr, &sc.f.geom, config.trace);
    let report = RibsReport {
        format_version: RIBS_FORMAT_VERSION,
        numbering: Some(numbering_report(&count, &ribs_out)),
        ribs: ribs_out,
        ics: ics_out,
        vertebral_levels: vlevels.map(|l| VertebralLevels {
            marker: l.marker.name().to_string(),
            z: l.disc_z,
            inferred: l.filled,
        }),
        warnings,
    };
    let qc = qc::render(volume, &labels_arr, &report);
    steps.tick("qc::render");
    steps.inc();
    Ok(Segmentation { labels: labels_arr, report, qc })
}

/// The stage's progress bar (eight steps) and its `--trace` timings, read from the clock started with the stage.
struct Steps<'a> {
    progress: &'a indicatif::ProgressBar,
    trace: bool,
    t0: std::time::Instant,
}

impl Steps<'_> {
    /// With `--trace`, print the time since the stage began, after the step `what`.
    fn tick(&self, what: &str) {
        if self.trace {
            eprintln!("  {what}: {:.2?}", self.t0.elapsed());
        }
    }

    /// One more of the progress bar's steps is done.
    fn inc(&self) {
        self.progress.inc(1);
    }
}

/// The frame every step measures in (see [`ribs::Frame`]): the grid's dimensions, spacings and axis directions. A
/// grid smaller than 32 x 32 x 3 voxels is refused, and so is an oblique one: the steps work along its rows, columns
/// and slices, taken as the patient's left-right, front-back and head-foot directions.
fn frame(volume: &Volume) -> Result<ribs::Frame, SegmentError> {
    let g = &volume.geometry;
    let [ni, nj, nk] = g.dims;
    if ni < 32 || nj < 32 || nk < 3 {
        return Err(SegmentError::TooSmall(format!("{ni}x{nj}x{nk}")));
    }
    for a in 0..3 {
        let dom = g.axes[a][a].abs();
        if dom < 0.999 {
            return Err(SegmentError::Oblique(g.axes));
        }
    }
    Ok(ribs::Frame {
        d: Dims { ni, nj, nk },
        di: g.spacing[0],
        dj: g.spacing[1],
        dk: g.spacing[2],
        sx: g.axes[0][0].signum(),
        sy: g.axes[1][1].signum(),
        geom: g.clone(),
    })
}

/// The tissue class of every voxel (see [`tissue`]): body, lungs (a warning when the field holds none) and bone, by
/// hysteresis between the configured thresholds.
fn tissue_classes(
    hu: &[i16],
    f: &ribs::Frame,
    config: &SegmentConfig,
    steps: &Steps,
    warnings: &mut Vec<String>,
) -> Vec<u8> {
    let d = f.d;
    let mut cls = vec![0u8; d.len()];
    tissue::body(hu, d, f.di, &mut cls);
    steps.tick("tissue::body");
    steps.inc();
    let voxel_ml = f.geom.voxel_volume_mm3() / 1000.0;
    let n_lung = tissue::lungs(hu, d, voxel_ml, &mut cls);
    steps.tick("tissue::lungs");
    if n_lung == 0 {
        warnings.push("no lungs found in the field of view".to_string());
    }
    steps.inc();
    tissue::bone(hu, d, f.di, f.dj, config.bone_strong_hu, config.bone_weak_hu, &mut cls);
    steps.tick("tissue::bone");
    steps.inc();
    cls
}

/// The spine, traced slice by slice in the bone class (see [`spine`]); every later step measures from it, so without
/// it the stage fails. Then the spine zone, where the ribs are parted from the vertebrae ([`ribs::mark_zone`]), and
/// the band near the lungs where ribs grow ([`tissue::near_lung`]) are marked in `cls`.
fn spine_and_rib_zone(
    cls: &mut [u8],
    f: &ribs::Frame,
    rp: &ribs::RibParams,
    steps: &Steps,
) -> Result<SpineTrace, SegmentError> {
    let d = f.d;
    let sp = spine::trace(cls, d, f.di, f.dj, f.dk, f.sy)
        .ok_or_else(|| SegmentError::NoSpine("no midline bone behind the body centre in 3 slices".into()))?;
    ribs::mark_zone(cls, f, &sp, rp);
    steps.tick("ribs::mark_zone");
    tissue::near_lung(cls, d, f.di, f.dj, 18.0, 8.0, 0.4);
    steps.tick("tissue::near_lung");
    steps.inc();
    Ok(sp)
}

/// What the steps after the spine trace measure with: the HU, the frame and spine, the chest axis the ribs' angles
/// are taken round, the spinal canal, the spine's curve the ribs' levels are taken along, the field of view's height
/// and the settings. No step changes it.
struct Scene<'a> {
    hu: &'a [i16],
    f: ribs::Frame,
    sp: SpineTrace,
    axis: ribs::Axis,
    rp: ribs::RibParams,
    config: &'a SegmentConfig,
    /// Voxel volume, mm^3.
    vox: f64,
    /// LPS z of the field's top and bottom slices, mm.
    fov: numbering::Field,
    /// The spinal canal per slice, where found ([`levels::canal`]) ...
    canal: Vec<Option<(f64, f64)>>,
    /// ... and its front edge in every slice ([`canal_front`]).
    canal_front: Vec<f64>,
    /// The spine's curve in the sagittal plane ([`spine_curve`]).
    curve: numbering::SpineCurve,
}

impl<'a> Scene<'a> {
    /// The scene of the spine `sp` traced in `cls` (see [`chest_axis`], [`canal_front`], [`spine_curve`]).
    fn new(
        hu: &'a [i16],
        f: ribs::Frame,
        sp: SpineTrace,
        rp: ribs::RibParams,
        cls: &[u8],
        config: &'a SegmentConfig,
    ) -> Scene<'a> {
        let axis = chest_axis(cls, &f, &sp);
        let canal = levels::canal(hu, &f, &sp);
        let canal_front = canal_front(&canal, f.d.nk);
        let fov = {
            let z_of = |k: f64| f.lps(0.0, 0.0, k)[2];
            let (a, b) = (z_of(0.0), z_of((f.d.nk - 1) as f64));
            numbering::Field { z_top: a.max(b), z_bottom: a.min(b) }
        };
        let curve = spine_curve(&f, &sp, &canal_front, &fov);
        let vox = f.geom.voxel_volume_mm3();
        Scene { hu, f, sp, axis, rp, config, vox, fov, canal, canal_front, curve }
    }

    /// LPS z of slice `k`, mm.
    fn z_of(&self, k: f64) -> f64 {
        self.f.lps(0.0, 0.0, k)[2]
    }

    /// The descriptions of the objects ([`ribs::describe`]): of all of them, or of those flagged in `only`.
    fn describe(&self, objs: &ribs::Objects, cls: &[u8], only: Option<&[bool]>) -> Vec<ribs::ObjInfo> {
        let c = self.config;
        ribs::describe(objs, cls, self.hu, c.rib_trim_hu, &self.f, &self.sp, &self.axis, self.rp.zone_half_width, only)
    }
}

/// The chest axis the ribs' angles are measured round ([`ribs::theta`]): a vertical line in front of the vertebral
/// bodies, at the lungs' mean depth (80 mm without lungs).
fn chest_axis(cls: &[u8], f: &ribs::Frame, sp: &SpineTrace) -> ribs::Axis {
    let (n, ni) = (f.d.slice_len(), f.d.ni);
    let (sj, cnt) = cls
        .par_chunks(n)
        .enumerate()
        .map(|(k, c)| {
            let (mut s, mut m) = (0.0f64, 0usize);
            for (p, &v) in c.iter().enumerate() {
                if v & LUNG != 0 {
                    s += sp.ya[k] - (p / ni) as f64;
                    m += 1;
                }
            }
            (s, m)
        })
        .reduce(|| (0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    let off = if cnt > 1000 { sj / cnt as f64 } else { 80.0 / f.dj * f.sy };
    ribs::Axis { off }
}

/// The spinal canal's front edge per slice (mm behind the vertebral front), for the bounds of the ribs' growth into
/// the spine zone and for the spine's curve: the nearest slice's where none was found, 25 mm (a thoracic body's
/// depth) without any.
fn canal_front(canal: &[Option<(f64, f64)>], nk: usize) -> Vec<f64> {
    let known: Vec<(usize, f64)> = canal.iter().enumerate().filter_map(|(k, c)| c.map(|c| (k, c.0))).collect();
    (0..nk).map(|k| known.iter().min_by_key(|(q, _)| q.abs_diff(k)).map_or(25.0, |&(_, v)| v)).collect()
}

/// The spine's curve, along which the ribs' levels are measured (see [`numbering::SpineCurve`]): the spinal canal's
/// front edge, slice by slice, in the sagittal plane; a vertical line through the field where it cannot be fitted.
fn spine_curve(f: &ribs::Frame, sp: &SpineTrace, canal_front: &[f64], fov: &numbering::Field) -> numbering::SpineCurve {
    let samples: Vec<(f64, f64)> = (0..f.d.nk)
        .map(|k| {
            let p = f.lps(sp.xs[k], sp.ya[k] + canal_front[k] / f.dj * f.sy, k as f64);
            (p[2], p[1])
        })
        .collect();
    numbering::SpineCurve::new(&samples, 15.0)
        .unwrap_or_else(|| numbering::SpineCurve::vertical(fov.z_top, fov.z_bottom))
}

/// The bone objects and their descriptions, as the steps refine them.
struct Bones {
    objs: ribs::Objects,
    info: Vec<ribs::ObjInfo>,
    /// How the ribs fall from back to front ([`ribs::rib_slope`]).
    slope: f64,
}

/// The bone objects (see [`ribs::find_objects`]), described and classified by shape and position ([`classify`]),
/// with the scapulae set right ([`no_low_scapulae`], [`give_back_scapula_voxels`]), and the ribs' slope.
fn bone_objects(sc: &Scene, cls: &[u8], steps: &Steps) -> Bones {
    let mut objs = ribs::find_objects(cls, sc.hu, sc.config.bone_weak_hu, &sc.canal_front, &sc.f, &sc.sp, &sc.rp);
    steps.tick("ribs::find_objects");
    steps.inc();
    let mut info = sc.describe(&objs, cls, None);
    classify(&mut info, &objs, sc.vox);
    no_low_scapulae(&mut info);
    give_back_scapula_voxels(sc, cls, &mut objs, &mut info);
    let slope = ribs::rib_slope(&info);
    if sc.config.trace {
        trace_objects(&info, sc.vox);
    }
    steps.tick("ribs::rib_slope");
    steps.inc();
    Bones { objs, info, slope }
}

/// Decide what each object is from its shape and position.
fn classify(info: &mut [ribs::ObjInfo], objs: &ribs::Objects, vox: f64) {
    for o in info.iter_mut() {
        let ml = o.count as f64 * vox / 1000.0;
        let ext = [
            o.bbox_lps[1][0] - o.bbox_lps[0][0],
            o.bbox_lps[1][1] - o.bbox_lps[0][1],
            o.bbox_lps[1][2] - o.bbox_lps[0][2],
        ];
        o.kind = if Some(o.id) == objs.sternum {
            Kind::Sternum
        } else if objs.clavicles.contains(&o.id) {
            Kind::Clavicle
        } else if objs.scapulae.contains(&o.id) {
            Kind::Scapula
        } else if ribs::rib_like(o, vox) {
            Kind::Rib
        } else if ml >= 15.0 && o.mean_dx.abs() >= 50.0 && o.mean_dp >= -20.0 {
            Kind::Scapula
        } else if ml >= 3.0 && ext[0] >= 60.0 && ext[2] <= 0.8 * ext[0] && o.mean_dp < -20.0 {
            Kind::Clavicle
        } else if o.mean_dp < -40.0 && ml < 20.0 {
            Kind::Cartilage
        } else if o.min_abs_dx < 45.0 && ml < 10.0 {
            Kind::Spine
        } else {
            Kind::Other
        };
    }
}

/// Scapulae lie beside the upper ribs: nothing a hand's breadth (220 mm) below the top of the highest rib is a
/// scapula (the iliac wings look alike to the shape test); such an object is other bone.
fn no_low_scapulae(info: &mut [ribs::ObjInfo]) {
    let rib_tops: Vec<f64> = info.iter().filter(|o| o.kind == Kind::Rib).map(|o| o.bbox_lps[1][2]).collect();
    if let Some(top) = rib_tops.iter().copied().reduce(f64::max) {
        for o in info.iter_mut() {
            if o.kind == Kind::Scapula && o.centroid_z < top - 220.0 {
                o.kind = Kind::Other;
            }
        }
    }
}

/// Scapula voxels a rib took beside its own path go back to the scapula (see [`ribs::return_scapula_beside_ribs`]),
/// in up to three passes: a piece of scapula the size of the rib's cross-section pulls the medians of its bins
/// towards it, so that part of it lies within the distance of the first path; with the piece given back, the next
/// path is clean. The objects that changed are then described again, keeping their kinds.
fn give_back_scapula_voxels(sc: &Scene, cls: &[u8], objs: &mut ribs::Objects, info: &mut Vec<ribs::ObjInfo>) {
    let mut rib_ids = vec![false; objs.n + 1];
    let mut scapula_ids = vec![false; objs.n + 1];
    for o in info.iter() {
        rib_ids[o.id as usize] = o.kind == Kind::Rib;
        scapula_ids[o.id as usize] = o.kind == Kind::Scapula;
    }
    let mut moved = 0;
    let mut changed = vec![false; objs.n + 1];
    for _ in 0..3 {
        let m = ribs::return_scapula_beside_ribs(objs, &rib_ids, &scapula_ids, &sc.f, &sc.sp, &sc.axis, &mut changed);
        if sc.config.trace {
            eprintln!("scapula voxels given back from the ribs: {m}");
        }
        moved += m;
        if m == 0 {
            break;
        }
    }
    if moved == 0 {
        return;
    }
    let kinds: std::collections::BTreeMap<u16, Kind> = info.iter().map(|o| (o.id, o.kind)).collect();
    let again = sc.describe(objs, cls, Some(&changed));
    // The others are as they were: merge by id (an object left without voxels drops out, as a full description
    // would leave it out).
    let mut fresh = again.into_iter().peekable();
    let mut merged = Vec::with_capacity(info.len());
    for o in std::mem::take(info).into_iter().filter(|o| !changed[o.id as usize]) {
        while let Some(n) = fresh.next_if(|n| n.id < o.id) {
            merged.push(n);
        }
        merged.push(o);
    }
    merged.extend(fresh);
    *info = merged;
    for o in info.iter_mut() {
        o.kind = kinds.get(&o.id).copied().unwrap_or(Kind::Other);
    }
}

/// `--trace`: the objects other than ribs, large (over 2 ml) and small (0.3-2 ml), with what their kind was judged
/// by.
fn trace_objects(info: &[ribs::ObjInfo], vox: f64) {
    for o in info.iter().filter(|o| o.kind != Kind::Rib && o.count as f64 * vox > 2000.0) {
        eprintln!(
            "obj {} {:?} {:?} ml {:.1} dx {:.0} dp {:.0} bbox {:?}",
            o.id,
            o.kind,
            o.side,
            o.count as f64 * vox / 1000.0,
            o.mean_dx,
            o.mean_dp,
            o.bbox_lps
        );
    }
    for o in
        info.iter().filter(|o| o.kind != Kind::Rib && o.count as f64 * vox > 300.0 && o.count as f64 * vox <= 2000.0)
    {
        let span = o.centreline.first().map(|a| a.0).unwrap_or(0.0) - o.centreline.last().map(|a| a.0).unwrap_or(0.0);
        eprintln!(
            "small {} {:?} {:?} ml {:.2} dx {:.0} mindx {:.0} dp {:.0} arc {:.0} span {:.0} area {:.0} medz {:.0} bbox {:.0?} cl {:.0?}",
            o.id, o.kind, o.side, o.count as f64 * vox / 1000.0, o.mean_dx, o.min_abs_dx, o.mean_dp, o.arc_mm, span,
            o.count as f64 * vox / o.arc_mm.max(1.0), o.medial_z, o.bbox_lps, o.centreline
        );
    }
}

/// Each side's rib candidates ([`ribs::candidates`]), within 12 mm outside the spine zone of the midline.
fn rib_candidates(sc: &Scene, info: &[ribs::ObjInfo], slope: f64) -> Vec<Vec<ribs::Cand>> {
    let (dx_spine, nk) = (sc.rp.zone_half_width + 12.0, sc.f.d.nk);
    Side::BOTH.iter().map(|&s| ribs::candidates(info, s, slope, dx_spine, nk, sc.config.trace)).collect()
}

/// Bone beside the spine (45-62 mm from the midline, 0-65 mm behind the vertebral front: where every rib runs from
/// its neck to its angle) per slice and side (left, right), ml, of the objects that are no rib candidate's: what lies
/// there above the highest rib may be a rib merged into another object (the shoulder girdle).
fn bone_beside_spine(sc: &Scene, cls: &[u8], bones: &Bones, cands: &[Vec<ribs::Cand>]) -> Vec<[f64; 2]> {
    let (f, sp, objs) = (&sc.f, &sc.sp, &bones.objs);
    let d = f.d;
    let mut is_rib_obj = vec![false; objs.n + 1];
    for c in cands.iter().flatten() {
        for &m in &c.members {
            is_rib_obj[bones.info[m].id as usize] = true;
        }
    }
    (0..d.nk)
        .into_par_iter()
        .map(|k| {
            let mut out = [0.0f64; 2];
            for j in 0..d.nj {
                let dp = f.dp(sp, j, k);
                if !(0.0..=65.0).contains(&dp) {
                    continue;
                }
                let (lo, hi) = (
                    (sp.xs[k] - 62.0 / f.di).floor().max(0.0) as usize,
                    ((sp.xs[k] + 62.0 / f.di).ceil().max(0.0) as usize).min(d.ni - 1),
                );
                for i in lo..=hi {
                    let dx = f.dx(sp, i, k);
                    if !(45.0..=62.0).contains(&dx.abs()) {
                        continue;
                    }
                    let q = d.idx(i, j, k);
                    let o = objs.obj[q];
                    if cls[q] & BONE != 0 && o != 0 && o != SPINE_ID && !is_rib_obj[o as usize] {
                        out[(dx < 0.0) as usize] += sc.vox / 1000.0;
                    }
                }
            }
            out
        })
        .collect()
}

/// What turns rib candidates into the numbering's pieces and their ladder (see [`numbering`]).
struct PieceMaker<'a> {
    sc: &'a Scene<'a>,
    slope: f64,
    /// Bone beside the spine that belongs to no rib candidate, per slice and side ([`bone_beside_spine`]).
    band_bone: Vec<[f64; 2]>,
    /// LPS z of the jugular notch, mm ([`ribs::Objects::sternum_top`]).
    sternum_top: Option<f64>,
}

impl PieceMaker<'_> {
    /// A candidate as the numbering sees it: its level along the spine's curve, whether its anterior end lies at
    /// the manubrium's height (8 mm or more below the top of the field), and the bone above its head that is no
    /// rib's.
    fn piece(&self, c: &ribs::Cand, side: Side) -> numbering::Piece {
        let (sc, curve) = (self.sc, &self.sc.curve);
        let at_manubrium = self
            .sternum_top
            .is_some_and(|st| sc.fov.z_top - st >= 8.0 && c.z_anterior >= st - 25.0 && c.z_anterior <= st + 15.0);
        let head_z = if c.head_z.is_finite() { c.head_z } else { c.level };
        // Two spacings of a typical upper thoracic spine (22 mm) above the head, from half a spacing up.
        let bone_above_ml: f64 = (0..sc.f.d.nk)
            .filter(|&k| {
                let z = sc.z_of(k as f64);
                z > head_z + 11.0 && z <= head_z + 44.0
            })
            .map(|k| self.band_bone[k][(side == Side::Right) as usize])
            .sum();
        numbering::Piece {
            side,
            s: if c.reaches_spine { curve.s_of(c.head_y, c.level) } else { curve.s_at_z(c.level) },
            head_z,
            reaches_spine: c.reaches_spine,
            z_top: c.z_top,
            z_bottom: c.z_bottom,
            theta_span: c.theta_max - c.theta_min,
            theta_max: c.theta_max,
            voxels: c.voxels,
            truncated: c.truncated,
            at_manubrium,
            bone_above_ml,
        }
    }

    /// The rib pieces of both sides (with their side and candidate index) and the ladder they make.
    fn number(&self, info: &[ribs::ObjInfo]) -> fused::Numbered {
        let all_cands = rib_candidates(self.sc, info, self.slope);
        let mut pieces: Vec<numbering::Piece> = Vec::new();
        let mut piece_cand: Vec<(usize, usize)> = Vec::new();
        for (si, side) in Side::BOTH.into_iter().enumerate() {
            for (ci, c) in all_cands[si].iter().enumerate() {
                pieces.push(self.piece(c, side));
                piece_cand.push((si, ci));
            }
        }
        let lad = numbering::ladder(&pieces);
        fused::Numbered { all_cands, pieces, piece_cand, lad }
    }
}

/// The ladder of rib levels, both sides and the spine together (see [`numbering::ladder`]); a piece standing for two
/// ribs is split into them where it cleanly can be (see [`fused`]), which changes the objects.
fn rib_ladder(sc: &Scene, cls: &[u8], bones: &mut Bones) -> fused::Numbered {
    let cands = rib_candidates(sc, &bones.info, bones.slope);
    let band_bone = bone_beside_spine(sc, cls, bones, &cands);
    let pm = PieceMaker { sc, slope: bones.slope, band_bone, sternum_top: bones.objs.sternum_top };
    let mut rungs = pm.number(&bones.info);
    if !rungs.lad.two_ribs.is_empty() {
        let describe_some = |objs: &ribs::Objects, only: &[bool]| sc.describe(objs, cls, Some(only));
        let number = |info: &[ribs::ObjInfo]| pm.number(info);
        let (objs, info) = (&mut bones.objs, &mut bones.info);
        let notes = fused::repair(objs, info, &mut rungs, &sc.f, &sc.sp, &sc.curve, sc.vox, describe_some, number);
        rungs.lad.notes.extend(notes);
    }
    rungs
}

/// The numbering of the ladder (see [`numbering`]): its pieces, the anchors found and the numbers chosen from them.
struct Count {
    rungs: fused::Numbered,
    search: numbering::AnchorSearch,
    choice: numbering::Choice,
    /// No anchor fixes the count, and the ladder is numbered up from its lowest level as 12 on request.
    unverified: bool,
    /// The number of the ladder's top level.
    first: Option<i32>,
    /// The confidence of every number the ladder gives.
    base_conf: f64,
}

impl Count {
    /// The number of ladder level `k`, when the ladder is numbered (it may lie outside 1-12).
    fn number_of(&self, k: usize) -> Option<i32> {
        self.first.map(|f| f + k as i32)
    }

    /// The rib candidate of piece `n`.
    fn cand(&self, n: usize) -> &ribs::Cand {
        let (si, ci) = self.rungs.piece_cand[n];
        &self.rungs.all_cands[si][ci]
    }

    /// Whether an agreeing cue names rib `number`.
    fn anchored_at(&self, number: u8) -> bool {
        self.choice.cues.iter().any(|c| c.agrees && c.number == number)
    }

    /// How the numbers were counted, in words.
    fn counted(&self) -> &'static str {
        if self.anchored_at(1) {
            "counted down from rib 1"
        } else if self.anchored_at(12) {
            "counted up from rib 12"
        } else {
            "UNVERIFIED: counted up from the lowest rib seen, assumed 12"
        }
    }
}

/// The numbers of the ladder's levels: the anchors found on the ladder ([`numbering::anchors`]) and the numbering
/// most of their weight agrees with ([`numbering::choose`]). Without an anchor the ladder is numbered up from its
/// lowest level as 12 only on request ([`SegmentConfig::number_unanchored`]; UNVERIFIED, confidence 0.25). Warns of
/// a side without ribs, of what the ladder repaired, and of numbers not proven or not reliable.
fn choose_numbers(sc: &Scene, rungs: fused::Numbered, sternum_top: Option<f64>, warnings: &mut Vec<String>) -> Count {
    for (si, side) in Side::BOTH.into_iter().enumerate() {
        if rungs.all_cands[si].is_empty() {
            warnings.push(format!("no {} ribs found", side.name()));
        }
    }
    let search = numbering::anchors(&rungs.pieces, &rungs.lad, &sc.fov);
    let choice = numbering::choose(search.cues.clone());
    warnings.extend(rungs.lad.notes.iter().cloned());
    let unverified = choice.first.is_none() && sc.config.number_unanchored;
    let first = match choice.first {
        Some(f) => Some(f),
        None if unverified => Some(12 - (rungs.lad.levels.len() as i32 - 1)),
        None => None,
    };
    if choice.first.is_none() {
        warnings.push(format!(
            "rib numbers not proven: {}{}",
            choice.summary,
            if unverified {
                "; numbered from the lowest rib seen as 12, UNVERIFIED"
            } else {
                "; ribs left unnumbered (neither rib 1 nor rib 12 is provably in the field of view)"
            }
        ));
    } else if choice.confidence < numbering::CONFLICT_CONFIDENCE + 1e-9 {
        warnings.push(format!("rib numbering is NOT reliable: {}", choice.summary));
    }
    let base_conf = if unverified { 0.25 } else { choice.confidence };
    let count = Count { rungs, search, choice, unverified, first, base_conf };
    if sc.config.trace {
        trace_numbering(&count, sternum_top);
    }
    count
}

/// `--trace`: each piece with its level, head, anterior end, bone above and role on the ladder; the numbering chosen
/// and the anchors not found.
fn trace_numbering(count: &Count, sternum_top: Option<f64>) {
    let (lad, choice) = (&count.rungs.lad, &count.choice);
    for (n, p) in count.rungs.pieces.iter().enumerate() {
        let c = count.cand(n);
        eprintln!(
            "piece {n} {:?} s {:.0} head z {:.0} ant z {:.0} bone above {:.2} ml {:?} {:?}",
            p.side, p.s, p.head_z, c.z_anterior, p.bone_above_ml, lad.roles[n], c.members
        );
    }
    eprintln!(
        "numbering: {} (first {:?}, confidence {:.2}) sternum top {:?}",
        choice.summary, choice.first, choice.confidence, sternum_top
    );
    eprintln!("not found: {:?}", count.search.not_found);
}

/// One rib object's number (`None`: unnumbered), with the confidence and the reason for it.
struct Assigned {
    /// Index into the objects' descriptions.
    obj: usize,
    side: Side,
    number: Option<u8>,
    confidence: f64,
    reason: String,
}

/// The numbers given to the rib objects, and what the checks of the numbers need.
struct RibNumbers {
    assigned: Vec<Assigned>,
    /// Head height (LPS z, mm) of each numbered rib that reaches the spine ...
    heads: Vec<(Side, u8, f64)>,
    /// ... and the same heads as (negated) arc lengths along the spine's curve.
    heads_s: Vec<(Side, u8, f64)>,
    /// Ribs reaching the spine whose head may lie above the field of view (not cross-checked).
    cut_heads: Vec<(Side, u8)>,
    /// Per side (left, right): each numbered rib's level along the spine's curve.
    side_levels: [Vec<(u8, f64)>; 2],
}

/// Every piece's objects get the piece's number ([`piece_number`]); each numbered rib that is a level's main piece
/// gives its level and, when it reaches the spine, its head height for the checks.
fn number_ribs(sc: &Scene, count: &Count, info: &[ribs::ObjInfo], warnings: &mut Vec<String>) -> RibNumbers {
    let mut nums = RibNumbers {
        assigned: Vec::new(),
        heads: Vec::new(),
        heads_s: Vec::new(),
        cut_heads: Vec::new(),
        side_levels: [Vec::new(), Vec::new()],
    };
    for (n, role) in count.rungs.lad.roles.iter().enumerate() {
        let si = count.rungs.piece_cand[n].0;
        let side = Side::BOTH[si];
        let c = count.cand(n);
        let (number, confidence, reason) = piece_number(count, info, n, warnings);
        if let (Some(nn), numbering::Role::Main(_)) = (number, *role) {
            nums.side_levels[si].push((nn, count.rungs.pieces[n].s));
            // A rib that reaches the top slice may have its head above the field: its height is not known.
            if c.reaches_spine && c.head_z.is_finite() {
                if c.z_top >= sc.fov.z_top - 1.5 * sc.f.dk.abs() {
                    nums.cut_heads.push((side, nn));
                } else {
                    nums.heads.push((side, nn, c.head_z));
                    nums.heads_s.push((side, nn, -sc.curve.s_of(c.head_y, c.head_z)));
                }
            }
        }
        for &m in &c.members {
            nums.assigned.push(Assigned { obj: m, side, number, confidence, reason: reason.clone() });
        }
    }
    nums
}

/// The number of ladder piece `n`, with its confidence and the reason: its level's number when that is 1-12 and the
/// piece is its side's main piece there or continues it ([`ribs::continues`]); unnumbered otherwise, with a warning
/// when the level's number falls outside 1-12.
fn piece_number(
    count: &Count,
    info: &[ribs::ObjInfo],
    n: usize,
    warnings: &mut Vec<String>,
) -> (Option<u8>, f64, String) {
    let (lad, choice) = (&count.rungs.lad, &count.choice);
    let side = Side::BOTH[count.rungs.piece_cand[n].0];
    let role = lad.roles[n];
    let k = match role {
        numbering::Role::Main(k) | numbering::Role::Extra(k) => k,
        numbering::Role::Above => {
            return (None, 0.0, "a rib-like piece above the highest rib level: unnumbered".to_string());
        }
        numbering::Role::Stray => return (None, 0.0, "a rib-like piece at no rib level: unnumbered".to_string()),
    };
    let extra = matches!(role, numbering::Role::Extra(_));
    let main = if side == Side::Left { lad.levels[k].left } else { lad.levels[k].right };
    let joins = !extra || main.is_some_and(|m| ribs::continues(info, &count.cand(n).members, &count.cand(m).members));
    let pair = match (lad.levels[k].left, lad.levels[k].right) {
        (Some(_), Some(_)) => "paired with the other side's rib at the same vertebra",
        _ => "the other side has no rib at this level",
    };
    match count.number_of(k) {
        Some(num) if (1..=12).contains(&num) && joins => (
            Some(num as u8),
            count.base_conf,
            format!(
                "level {} of the rib ladder {} ({pair}, {:.0} mm along the spine); {}{}",
                k + 1,
                count.counted(),
                lad.levels[k].s_mm,
                if count.unverified { "no anchor" } else { choice.summary.as_str() },
                if extra { "; a second piece of this rib at its level, continuing it" } else { "" }
            ),
        ),
        Some(num) if joins => {
            warnings.push(format!(
                "{} rib at ladder level {} would be number {num}: left unnumbered",
                side.name(),
                k + 1
            ));
            (None, 0.0, format!("ladder level {} would be number {num}: unnumbered", k + 1))
        }
        Some(num) => (
            None,
            0.0,
            format!("a second {} piece at the level of rib {num} that does not continue it: unnumbered", side.name()),
        ),
        None => (None, 0.0, format!("level {} of the rib ladder; {}", k + 1, choice.summary)),
    }
}

/// Below rib 11 of a side counted from rib 1, a short piece may be rib 12 (see [`rib12`]): each one found becomes a
/// rib, numbered 12, with its level and head for the checks.
fn add_rib_12(
    sc: &Scene,
    count: &Count,
    cls: &[u8],
    bones: &mut Bones,
    nums: &mut RibNumbers,
    warnings: &mut Vec<String>,
) {
    let (rungs, zone) = (&count.rungs, sc.rp.zone_half_width);
    let sides: [rib12::SideRibs; 2] = [0, 1].map(|si| rib12::SideRibs {
        side: Side::BOTH[si],
        mains: rungs
            .lad
            .roles
            .iter()
            .enumerate()
            .filter(|(n, r)| rungs.piece_cand[*n].0 == si && matches!(r, numbering::Role::Main(_)))
            .filter_map(|(n, r)| {
                let numbering::Role::Main(k) = *r else { return None };
                let num = count.number_of(k)?;
                (1..=12).contains(&num).then(|| (num as u8, count.cand(n).level))
            })
            .collect(),
        lowest_candidate_level: rungs.all_cands[si].iter().map(|c| c.level).fold(f64::INFINITY, f64::min),
    });
    let found12 = rib12::find(
        &rib12::Input {
            info: &bones.info,
            sides: &sides,
            slope: bones.slope,
            zone_half_width: zone,
            vox_mm3: sc.vox,
            fov_bottom: sc.fov.z_bottom,
            from_rib1: !count.unverified && count.anchored_at(1),
            summary: &count.choice.summary,
            base_confidence: count.base_conf,
        },
        |o| ribs::joined_to_vertebra_in_plane(&bones.objs, o, cls, &sc.f, &sc.sp, zone),
    );
    if sc.config.trace {
        for c in &found12.considered {
            eprintln!("{} rib 12? obj {} {:?}: {:?}", c.side.name(), bones.info[c.obj].id, c.evidence, c.verdict);
        }
    }
    for r in found12.ribs {
        let si = Side::BOTH.iter().position(|&s| s == r.side).expect("a side");
        nums.side_levels[si].push((12, sc.curve.s_at_z(r.level)));
        if let Some(hz) = r.head_z {
            nums.heads.push((r.side, 12, hz));
            nums.heads_s.push((r.side, 12, -sc.curve.s_at_z(hz)));
        }
        bones.info[r.obj].kind = Kind::Rib;
        nums.assigned.push(Assigned {
            obj: r.obj,
            side: r.side,
            number: Some(12),
            confidence: r.confidence,
            reason: r.reason,
        });
    }
    warnings.extend(found12.warnings);
}

/// Left/right agreement: rib k of both sides should lie at the same level along the spine. When the median offset
/// is more than half the rib spacing, warns and returns true (the numbers are not reliable).
fn left_right_disagree(side_levels: &[Vec<(u8, f64)>; 2], spacing: f64, warnings: &mut Vec<String>) -> bool {
    let (l, r) = (&side_levels[0], &side_levels[1]);
    let gap = spacing;
    let mut diffs: Vec<f64> = Vec::new();
    for (nl, zl) in l {
        if let Some((_, zr)) = r.iter().find(|(nr, _)| nr == nl) {
            diffs.push(zl - zr);
        }
    }
    diffs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let Some(&md) = diffs.get(diffs.len() / 2) else { return false };
    if md.abs() <= 0.5 * gap {
        return false;
    }
    warnings.push(format!(
        "left and right rib numbers disagree: left rib k sits {md:.0} mm from right rib k (rib spacing {gap:.0} mm); \
         numbering is NOT reliable"
    ));
    true
}

/// The vertebral levels along the spine and the cross-check of the rib heads against them
/// ([`vertebral_cross_check`]): the intervertebral foramina first (they survive thick slices), the discs when no
/// foramen pattern stands out, looked for where the rib heads are (+-40 mm: the spacing of the thoracic levels, not
/// the taller lumbar or shorter cervical ones, sets the suppression and gap-filling distances). The check counts
/// along the spine's curve. Returns the levels (by LPS z, for the report) and, per (side, number), the cross-check's
/// note and confidence factor.
fn cross_check_vertebrae(
    sc: &Scene,
    nums: &RibNumbers,
    warnings: &mut Vec<String>,
) -> (Option<levels::Levels>, CrossCheck) {
    let (hu, f, sp, trace) = (sc.hu, &sc.f, &sc.sp, sc.config.trace);
    let heads = &nums.heads;
    let zr = heads.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, h| (a.0.min(h.2), a.1.max(h.2)));
    let vlevels = if heads.is_empty() {
        None
    } else {
        let zr = (zr.0 - 40.0, zr.1 + 40.0);
        levels::find_foramina(hu, f, sp, &sc.canal, zr, trace).or_else(|| levels::find(hu, f, sp, zr, trace))
    };
    // Heads and levels as (negated) arc lengths along the spine's curve.
    let vlevels_s = vlevels.as_ref().map(|l| {
        let disc_z: Vec<f64> = l.disc_z.iter().map(|&z| -sc.curve.s_at_z(z)).collect();
        let mut gaps: Vec<f64> = disc_z.windows(2).map(|w| w[0] - w[1]).collect();
        gaps.sort_by(|a, b| a.total_cmp(b));
        let spacing = gaps.get(gaps.len() / 2).copied().unwrap_or(l.spacing);
        levels::Levels { disc_z, filled: l.filled.clone(), spacing, marker: l.marker }
    });
    let mut vcheck = vertebral_cross_check(vlevels_s.as_ref(), &nums.heads_s, warnings);
    for &key in &nums.cut_heads {
        vcheck.insert(
            key,
            (
                "; vertebral cross-check: the rib reaches the top of the field, its head may lie above it: not checked"
                    .to_string(),
                1.0,
            ),
        );
    }
    (vlevels, vcheck)
}

/// The vertebral cross-check's verdict per (side, number): the note for the rib's `reason` and its confidence factor.
type CrossCheck = std::collections::BTreeMap<(Side, u8), (String, f64)>;

/// Cross-check the rib numbers against the vertebral levels found along the spine (see [`levels`]): consecutive
/// rib numbers on a side must have their heads one vertebra apart (0.5-1.6 levels), and left and right rib k within
/// half a level of each other. The head heights are those of [`ribs::head_height`], followed into the spine label;
/// a rib reaching the top slice is left out (its head may be above the field). Returns, per (side, number), the text
/// for its `reason` and a confidence factor (0.6 for every rib of a side where the check disagrees); disagreements are
/// also warnings. Numbers are never changed.
fn vertebral_cross_check(
    lv: Option<&levels::Levels>,
    heads: &[(Side, u8, f64)],
    warnings: &mut Vec<String>,
) -> CrossCheck {
    let mut out = std::collections::BTreeMap::new();
    let Some(lv) = lv else {
        if !heads.is_empty() {
            warnings.push(
                "vertebral cross-check not done: no regular pattern of intervertebral discs found along the spine"
                    .to_string(),
            );
        }
        for &(side, n, _) in heads {
            out.insert((side, n), ("; vertebral cross-check: not done (no disc pattern along the spine)".into(), 1.0));
        }
        return out;
    };
    let at: std::collections::BTreeMap<(Side, u8), Option<f64>> =
        heads.iter().map(|&(s, n, z)| ((s, n), lv.coord(z))).collect();
    let mut issues: Vec<(Vec<Side>, String)> = Vec::new();
    for side in Side::BOTH {
        for n in 1..12u8 {
            if let (Some(Some(a)), Some(Some(b))) = (at.get(&(side, n)), at.get(&(side, n + 1))) {
                let d = b - a;
                if !(0.5..=1.6).contains(&d) {
                    issues.push((
                        vec![side],
                        format!(
                            "{} ribs {n} and {}: heads {d:.1} vertebral levels apart (vertebrae {} and {} from the top \
                             of the traced spine), 1 expected",
                            side.name(),
                            n + 1,
                            levels::vertebra_of(*a),
                            levels::vertebra_of(*b)
                        ),
                    ));
                }
            }
        }
    }
    for n in 1..=12u8 {
        if let (Some(Some(l)), Some(Some(r))) = (at.get(&(Side::Left, n)), at.get(&(Side::Right, n))) {
            if (l - r).abs() > 0.5 {
                issues.push((
                    Side::BOTH.to_vec(),
                    format!(
                        "rib {n}: left head at vertebral level {l:.1} (vertebra {}), right at {r:.1} (vertebra {})",
                        levels::vertebra_of(*l),
                        levels::vertebra_of(*r)
                    ),
                ));
            }
        }
    }
    for (_, msg) in &issues {
        warnings.push(format!("vertebral cross-check conflicts with the rib numbers: {msg} (numbers not changed)"));
    }
    let n_inferred = lv.filled.iter().filter(|&&f| f).count();
    for (&(side, n), c) in &at {
        let bad: Vec<&str> = issues.iter().filter(|(s, _)| s.contains(&side)).map(|(_, m)| m.as_str()).collect();
        let text = match c {
            None => "; vertebral cross-check: head outside the levels found, not checked".to_string(),
            Some(c) => format!(
                "; vertebral cross-check: head at level {c:.2}, vertebra {} from the top of the traced spine ({} \
                 {}, {n_inferred} inferred, {:.0} mm apart): {}",
                levels::vertebra_of(*c),
                lv.disc_z.len(),
                lv.marker.name(),
                lv.spacing,
                if bad.is_empty() { "agrees".to_string() } else { format!("CONFLICTS ({})", bad.join("; ")) }
            ),
        };
        out.insert((side, n), (text, if bad.is_empty() { 1.0 } else { 0.6 }));
    }
    out
}

/// One numbered rib: its objects, its bony centreline and its costochondral junction, where the bony rib ends and its
/// (calcified) cartilage begins.
struct RibGroup {
    side: Side,
    number: u8,
    /// Indices into the objects' descriptions.
    members: Vec<usize>,
    /// The bony part's centreline (angle round the chest axis, deg; LPS point), sternal end first.
    centreline: Vec<(f64, Vec3)>,
    /// The junction's angle round the chest axis, deg.
    ccj: Option<f64>,
    /// The (calcified) costal cartilage in front of the junction: the same objects' angular centroids.
    cartilage: Vec<(f64, Vec3)>,
}

/// The numbered ribs, by side and number: the members' centrelines merged (fragments included), kept to the longest
/// connected run ([`longest_run`]) and cut at the costochondral junction ([`ribs::costochondral_junction`]).
fn rib_groups(info: &[ribs::ObjInfo], assigned: &[Assigned], trace: bool) -> Vec<RibGroup> {
    let mut by_key: std::collections::BTreeMap<(Side, u8), Vec<usize>> = Default::default();
    for a in assigned {
        if let Some(nn) = a.number {
            by_key.entry((a.side, nn)).or_default().push(a.obj);
        }
    }
    by_key
        .into_iter()
        .map(|((side, number), members)| {
            let mut cl: Vec<(f64, Vec3, [f64; 3])> =
                members.iter().flat_map(|&m| info[m].reported.iter().copied()).collect();
            cl.sort_by(|a, b| b.0.total_cmp(&a.0));
            let cl = longest_run(&cl, |c| c.1, 16.0);
            let ccj = ribs::costochondral_junction(&cl);
            if trace {
                eprintln!("rib {side:?} {number}: junction {ccj:?}");
                for (t, p, h) in &cl {
                    eprintln!(
                        "    {t:.0}: ({:.0},{:.0},{:.0}) vol {:.0} hu {:.0} dense {:.2}",
                        p[0], p[1], p[2], h[0], h[1], h[2]
                    );
                }
            }
            let centreline = cl.iter().filter(|c| ccj.is_none_or(|j| c.0 < j)).map(|c| (c.0, c.1)).collect();
            let cartilage = cl.iter().filter(|c| ccj.is_some_and(|j| c.0 >= j)).map(|c| (c.0, c.1)).collect();
            RibGroup { side, number, members, centreline, ccj, cartilage }
        })
        .collect()
}

/// The longest run of consecutive centreline points (position by `pos`) no more than `gap` mm apart: a stray
/// fragment merged into a rib (a calcification at the same level) must not bend its centreline.
fn longest_run<T: Clone>(cl: &[T], pos: impl Fn(&T) -> Vec3, gap: f64) -> Vec<T> {
    let mut best = (0usize, 0usize);
    let mut start = 0;
    for n in 1..=cl.len() {
        let brk = n == cl.len() || crate::volume::norm(crate::volume::sub(pos(&cl[n]), pos(&cl[n - 1]))) > gap;
        if brk {
            if n - start > best.1 - best.0 {
                best = (start, n);
            }
            start = n;
        }
    }
    cl[best.0..best.1].to_vec()
}

/// Small bright groups taken for costal cartilage or spine by their position alone are set right
/// ([`not_bone_calcifications`]): cartilage lies in the anterior chest wall, not in the mediastinum and not more than
/// 30 mm below the lowest numbered rib (its lowest calcified cartilage at the costal margin); a spine fragment
/// touches the spine.
fn mark_calcifications(sc: &Scene, cls: &[u8], bones: &mut Bones, assigned: &[Assigned]) {
    let info = &mut bones.info;
    let rib_bottom =
        assigned.iter().filter(|x| x.number.is_some()).map(|x| info[x.obj].bbox_lps[0][2]).reduce(f64::min);
    not_bone_calcifications(info, &bones.objs, cls, &sc.f, rib_bottom.map(|z| z - 30.0), sc.config.trace);
}

/// Bright groups that [`classify`] called costal cartilage or spine by their position alone, but which are
/// calcifications: a "cartilage" group with most of its voxels inside the lungs' per-slice convex hull (the
/// mediastinum: coronary and aortic calcium; the costal cartilages lie in the anterior chest wall, in front of the
/// lungs) or centred below the lowest rib (vascular calcium in the abdomen and pelvis), and a "spine" group mostly
/// inside the hull that touches no spine voxel (aortic calcium beside the vertebral body). They become
/// [`Kind::Calcification`] (labelled body). Seeded objects (ribs, sternum, scapulae, clavicles) are not touched.
fn not_bone_calcifications(
    info: &mut [ribs::ObjInfo],
    objs: &ribs::Objects,
    cls: &[u8],
    f: &ribs::Frame,
    rib_bottom: Option<f64>,
    dbg: bool,
) {
    let d = f.d;
    let n = d.slice_len();
    let mut cand = vec![false; objs.n + 1];
    for o in info.iter() {
        cand[o.id as usize] = matches!(o.kind, Kind::Cartilage | Kind::Spine);
    }
    // Per candidate id: voxels, voxels inside the lung hull, voxels touching the spine (26-neighbourhood).
    let offs = morph::neighbour_offsets(true);
    let obj = &objs.obj;
    let stats: Vec<(u16, usize, usize, usize)> = (0..d.nk)
        .into_par_iter()
        .flat_map_iter(|k| {
            let c = &cls[k * n..(k + 1) * n];
            let mut m: std::collections::BTreeMap<u16, (usize, usize, usize)> = Default::default();
            let mut hull: Option<Vec<[f64; 2]>> = None;
            for p in 0..n {
                let o = obj[k * n + p];
                if o == 0 || o == SPINE_ID || !cand[o as usize] {
                    continue;
                }
                let (i, j) = (p % d.ni, p / d.ni);
                let h = hull.get_or_insert_with(|| lung_hull(c, d.ni));
                let e = m.entry(o).or_insert((0, 0, 0));
                e.0 += 1;
                e.1 += in_hull(h, i as f64, j as f64) as usize;
                let touches = offs.iter().any(|&(a, b, cc)| {
                    let (x, y, z) = (i as isize + a, j as isize + b, k as isize + cc);
                    x >= 0
                        && y >= 0
                        && z >= 0
                        && (x as usize) < d.ni
                        && (y as usize) < d.nj
                        && (z as usize) < d.nk
                        && obj[d.idx(x as usize, y as usize, z as usize)] == SPINE_ID
                });
                e.2 += touches as usize;
            }
            m.into_iter().map(|(o, (a, b, c))| (o, a, b, c)).collect::<Vec<_>>()
        })
        .collect();
    let mut tot = vec![(0usize, 0usize, 0usize); objs.n + 1];
    for (o, a, b, c) in stats {
        let t = &mut tot[o as usize];
        t.0 += a;
        t.1 += b;
        t.2 += c;
    }
    for o in info.iter_mut() {
        let (count, inside, touch) = tot[o.id as usize];
        if count == 0 {
            continue;
        }
        let mediastinal = 2 * inside > count;
        let below = rib_bottom.is_some_and(|z| o.centroid_z < z);
        let calc = match o.kind {
            Kind::Cartilage => mediastinal || below,
            Kind::Spine => mediastinal && touch == 0,
            _ => false,
        };
        if dbg && calc {
            eprintln!(
                "calcification: obj {} was {:?}, {count} voxels ({inside} inside the lung hull, {touch} touching the \
                 spine), bbox {:.0?}",
                o.id, o.kind, o.bbox_lps
            );
        }
        if calc {
            o.kind = Kind::Calcification;
        }
    }
}

/// Convex hull (counter-clockwise, in (i, j) pixel coordinates) of the lung pixels of one slice, from the first and
/// last lung pixel of each row; empty without lung.
fn lung_hull(c: &[u8], ni: usize) -> Vec<[f64; 2]> {
    crate::hull::row_extent_hull(c, ni, |v| v & LUNG != 0)
}

/// Whether pixel (x, y) lies inside (or on) the convex polygon `h` (counter-clockwise).
fn in_hull(h: &[[f64; 2]], x: f64, y: f64) -> bool {
    crate::hull::inside_hull(h, [x, y])
}

/// What the label map needs to know of each object id.
struct ObjectLabels {
    kind: Vec<Kind>,
    side: Vec<Side>,
    /// The rib label of the object's number; other bone for objects not numbered (a rib-shaped fragment at no rib's
    /// level is other bone, not background).
    rib: Vec<u8>,
    /// The angle round the chest axis of the costochondral junction of the object's rib (infinite when none).
    ccj: Vec<f64>,
}

impl ObjectLabels {
    fn new(bones: &Bones, assigned: &[Assigned], groups: &[RibGroup]) -> ObjectLabels {
        let (info, n) = (&bones.info, bones.objs.n + 1);
        let mut ol = ObjectLabels {
            kind: vec![Kind::Other; n],
            side: vec![Side::Left; n],
            rib: vec![labels::OTHER_BONE; n],
            ccj: vec![f64::INFINITY; n],
        };
        for g in groups {
            for &m in &g.members {
                ol.ccj[info[m].id as usize] = g.ccj.unwrap_or(f64::INFINITY);
            }
        }
        for o in info {
            ol.kind[o.id as usize] = o.kind;
        }
        for a in assigned {
            let id = info[a.obj].id as usize;
            ol.rib[id] = a.number.map(|n| labels::rib(a.side, n)).unwrap_or(labels::OTHER_BONE);
        }
        for o in info {
            ol.side[o.id as usize] = o.side;
        }
        ol
    }

    /// The label of bone voxel (i, j, k) (index `q`) of object `oi` (not the spine): by the object's kind; rib
    /// voxels below the trim threshold are body, and in front of the rib's costochondral junction (or past 120 deg
    /// within 35 mm of the midline) costal cartilage; the sternum's sides beyond 22 mm from the midline are costal
    /// cartilage.
    fn object_bone(&self, sc: &Scene, oi: usize, (i, j, k): (usize, usize, usize), q: usize) -> u8 {
        let (f, sp) = (&sc.f, &sc.sp);
        match self.kind[oi] {
            Kind::Rib if sc.hu[q] < sc.config.rib_trim_hu => labels::BODY,
            Kind::Rib => {
                let l = self.rib[oi];
                let t = ribs::theta(f, sp, &sc.axis, i, j, k);
                if l != labels::OTHER_BONE && (t > self.ccj[oi] || (t > 120.0 && f.dx(sp, i, k).abs() < 35.0)) {
                    labels::COSTAL_CARTILAGE
                } else {
                    l
                }
            }
            Kind::Sternum => {
                if f.dx(sp, i, k).abs() > 22.0 {
                    labels::COSTAL_CARTILAGE
                } else {
                    labels::STERNUM
                }
            }
            Kind::Cartilage => labels::COSTAL_CARTILAGE,
            // The clavicle's growth can run on through the acromioclavicular joint: what lies behind the vertebral
            // front is acromion and scapula.
            Kind::Clavicle if f.dp(sp, j, k) > 10.0 => match self.side[oi] {
                Side::Left => labels::SCAPULA_LEFT,
                Side::Right => labels::SCAPULA_RIGHT,
            },
            Kind::Clavicle => match self.side[oi] {
                Side::Left => labels::CLAVICLE_LEFT,
                Side::Right => labels::CLAVICLE_RIGHT,
            },
            Kind::Scapula => match self.side[oi] {
                Side::Left => labels::SCAPULA_LEFT,
                Side::Right => labels::SCAPULA_RIGHT,
            },
            Kind::Spine => labels::SPINE,
            Kind::Calcification => labels::BODY,
            Kind::Other => labels::OTHER_BONE,
        }
    }
}

/// The label map from the tissue classes and the objects: bone by its object ([`ObjectLabels::object_bone`]; the
/// spine, and other bone where no object reached), lungs split left and right at the spine's midline, body, and
/// background.
fn label_map(sc: &Scene, cls: &[u8], bones: &Bones, assigned: &[Assigned], groups: &[RibGroup]) -> Vec<u8> {
    let ol = ObjectLabels::new(bones, assigned, groups);
    let (f, sp, obj) = (&sc.f, &sc.sp, &bones.objs.obj);
    let Dims { ni, nj, .. } = f.d;
    let n = f.d.slice_len();
    let mut lab = vec![0u8; f.d.len()];
    lab.par_chunks_mut(n).enumerate().for_each(|(k, lrow)| {
        for (j, i) in (0..nj).flat_map(|j| (0..ni).map(move |i| (j, i))) {
            let p = j * ni + i;
            let q = k * n + p;
            let c = cls[q];
            lrow[p] = if c & BONE != 0 {
                match obj[q] {
                    SPINE_ID => labels::SPINE,
                    0 => labels::OTHER_BONE,
                    o => ol.object_bone(sc, o as usize, (i, j, k), q),
                }
            } else if c & LUNG != 0 {
                if f.dx(sp, i, k) >= 0.0 {
                    labels::LUNG_LEFT
                } else {
                    labels::LUNG_RIGHT
                }
            } else if c & BODY != 0 {
                labels::BODY
            } else {
                labels::BACKGROUND
            };
        }
    });
    lab
}

/// Fill the marrow of every rib, slice by slice: holes enclosed by one rib label in an axial slice (a rib cut
/// obliquely shows as a ring whose fatty marrow no bone threshold keeps) take that label. The rib is first closed by
/// the 3x3 cross ([`morph::close_cross_2d`]): a thin rib cut obliquely shows its marrow as a narrow cleft whose
/// cortex does not meet on one side, so the cleft opens to the outside through a slot a pixel or two wide and a plain hole
/// fill leaves it out (on the abdominal slab TotalSegmentator's left rib 9 lost a stripe of marrow in slices 13-19
/// that way: Dice 0.79, 0.85 with the slot closed). Only body, lung or background pixels are relabelled. Works in each rib's small
/// in-slice bounding box.
fn fill_rib_marrow(lab: &mut [u8], d: Dims) {
    let n = d.slice_len();
    lab.par_chunks_mut(n).for_each(|s| {
        let mut bb: std::collections::BTreeMap<u8, [usize; 4]> = Default::default();
        for (p, &v) in s.iter().enumerate() {
            if labels::rib_of_label(v).is_some() {
                let (i, j) = (p % d.ni, p / d.ni);
                let e = bb.entry(v).or_insert([i, i, j, j]);
                e[0] = e[0].min(i);
                e[1] = e[1].max(i);
                e[2] = e[2].min(j);
                e[3] = e[3].max(j);
            }
        }
        for (v, [i0, i1, j0, j1]) in bb {
            // A margin of 2 pixels: the closing's dilation must not reach the edge of the box.
            let (w, h) = (i1 - i0 + 5, j1 - j0 + 5);
            let mut before = vec![false; w * h];
            for y in 0..h - 4 {
                for x in 0..w - 4 {
                    before[(y + 2) * w + x + 2] = s[(j0 + y) * d.ni + i0 + x] == v;
                }
            }
            let mut m = morph::close_cross_2d(&before, w, h);
            morph::fill_holes_2d(&mut m, w, h, usize::MAX);
            for y in 0..h - 4 {
                for x in 0..w - 4 {
                    let q = (j0 + y) * d.ni + i0 + x;
                    let p = (y + 2) * w + x + 2;
                    if m[p]
                        && !before[p]
                        && matches!(s[q], labels::BODY | labels::BACKGROUND | labels::LUNG_LEFT | labels::LUNG_RIGHT)
                    {
                        s[q] = v;
                    }
                }
            }
        }
    });
}

/// Uncalcified costal cartilage, grown in the label map from each numbered rib's anterior end (see [`cartilage`]);
/// a growth that leaked is dropped, with a warning.
fn grow_cartilage(
    sc: &Scene,
    lab: &mut [u8],
    groups: &[RibGroup],
    warnings: &mut Vec<String>,
) -> Vec<cartilage::Grown> {
    let ends: Vec<cartilage::RibEnd> = groups
        .iter()
        .filter_map(|g| {
            g.centreline.first().map(|p| cartilage::RibEnd {
                side: g.side,
                number: g.number,
                label: labels::rib(g.side, g.number),
                end: p.1,
            })
        })
        .collect();
    let grown = cartilage::grow(sc.hu, lab, &sc.f, &sc.sp, &sc.axis, &ends);
    for g in &grown {
        if sc.config.trace {
            eprintln!(
                "cartilage {} rib {}: {} voxels ({:.1} ml), {} angle bins{}",
                g.side.name(),
                g.number,
                g.voxels,
                g.ml,
                g.centreline.len(),
                if g.leaked { ", LEAKED" } else { "" }
            );
        }
        if g.leaked {
            warnings.push(format!(
                "{} rib {}: its costal cartilage was not labelled: the soft-tissue growth from its anterior end passed \
                 {:.0} ml (leaked beyond the cartilage)",
                g.side.name(),
                g.number,
                cartilage::MAX_ML
            ));
        }
    }
    grown
}

/// Voxels per rib label in the label map (counted per slice in parallel).
fn rib_voxel_counts(lab: &[u8], d: Dims) -> std::collections::HashMap<u8, usize> {
    lab.par_chunks(d.slice_len())
        .fold(
            || vec![0usize; 256],
            |mut h, s| {
                for &x in s {
                    h[x as usize] += 1;
                }
                h
            },
        )
        .reduce(
            || vec![0usize; 256],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                a
            },
        )
        .into_iter()
        .enumerate()
        .filter(|&(l, c)| c > 0 && labels::rib_of_label(l as u8).is_some())
        .map(|(l, c)| (l as u8, c))
        .collect()
}

/// The ribs of the report, by side and number: one per numbered rib (its voxels in the label map, its bony
/// centreline, the bounding box of its objects, the reason for its number with its junction and the vertebral
/// cross-check's note, its confidence lowered by a left/right disagreement and by the cross-check), and one per
/// unnumbered rib object.
fn rib_infos(
    info: &[ribs::ObjInfo],
    nums: &RibNumbers,
    groups: &[RibGroup],
    counts: &std::collections::HashMap<u8, usize>,
    vcheck: &CrossCheck,
    lr_bad: bool,
) -> Vec<RibInfo> {
    let mut ribs_out: Vec<RibInfo> = Vec::new();
    for x in nums.assigned.iter().filter(|x| x.number.is_none()) {
        let o = &info[x.obj];
        ribs_out.push(RibInfo {
            side: x.side,
            number: None,
            label: labels::OTHER_BONE,
            voxel_count: o.count,
            centreline: o.centreline.iter().map(|p| p.1).collect(),
            bbox: o.bbox_lps,
            confidence: x.confidence,
            reason: x.reason.clone(),
            head_z: None,
        });
    }
    for g in groups {
        let (side, nn, members) = (g.side, g.number, &g.members);
        let Assigned { confidence: conf, reason, .. } = nums.assigned.iter().find(|x| x.obj == members[0]).unwrap();
        let mut bb = info[members[0]].bbox_lps;
        for &m in members {
            for a in 0..3 {
                bb[0][a] = bb[0][a].min(info[m].bbox_lps[0][a]);
                bb[1][a] = bb[1][a].max(info[m].bbox_lps[1][a]);
            }
        }
        let label = labels::rib(side, nn);
        let junction = match g.ccj {
            Some(j) => format!(
                "; bony part ends at the costochondral junction, {j:.0} deg round the chest axis (calcified \
                 cartilage in front of it is costal cartilage)"
            ),
            None => String::new(),
        };
        let (vnote, vfactor) = vcheck
            .get(&(side, nn))
            .cloned()
            .unwrap_or_else(|| ("; vertebral cross-check: head not at the spine, not checked".to_string(), 1.0));
        ribs_out.push(RibInfo {
            side,
            number: Some(nn),
            label,
            voxel_count: counts.get(&label).copied().unwrap_or(0),
            centreline: g.centreline.iter().map(|p| p.1).collect(),
            bbox: bb,
            confidence: if lr_bad { conf * 0.4 } else { *conf } * vfactor,
            reason: format!("{reason}{junction}{vnote}"),
            head_z: nums.heads.iter().find(|h| h.0 == side && h.1 == nn).map(|h| h.2),
        });
    }
    ribs_out.sort_by_key(|r| (r.side, r.number.unwrap_or(99)));
    ribs_out
}

/// The intercostal spaces (see [`ics`]): mid-curves between the numbered ribs' bony centrelines, continued between
/// their costal cartilages (the calcified cartilage's own centroids, and the grown cartilage's at the angles they do
/// not cover), each space as sure as the less sure of its two ribs; their chest-wall regions are painted into
/// `labels`.
fn intercostal_spaces(
    ribs_out: &[RibInfo],
    groups: &[RibGroup],
    grown: &[cartilage::Grown],
    labels: &mut Array3<u8>,
    g: &crate::volume::Geometry,
    trace: bool,
) -> Vec<IcsInfo> {
    let mut tagged: Vec<ics::TaggedRib> = Vec::new();
    let mut cartilages: Vec<ics::TaggedRib> = Vec::new();
    for rg in groups {
        let (side, nn) = (rg.side, rg.number);
        tagged.push((side, nn, rg.centreline.clone()));
        let mut cart = rg.cartilage.clone();
        if let Some(gc) = grown.iter().find(|gc| gc.side == side && gc.number == nn) {
            let seen: Vec<f64> = cart.iter().map(|c| c.0).collect();
            cart.extend(gc.centreline.iter().filter(|c| !seen.iter().any(|&t| (t - c.0).abs() < 1.0)).cloned());
            cart.sort_by(|a, b| b.0.total_cmp(&a.0));
        }
        if !cart.is_empty() {
            cartilages.push((side, nn, cart));
        }
    }
    let (mut ics_out, pairs) = ics::mid_curves(&tagged, &cartilages, labels, g, trace);
    for c in ics_out.iter_mut() {
        let rib = |n: u8| ribs_out.iter().find(|r| r.side == c.side && r.number == Some(n));
        let (a, b) = (rib(c.number), rib(c.number + 1));
        c.numbering_confidence = a.map_or(0.0, |r| r.confidence).min(b.map_or(0.0, |r| r.confidence));
        if c.numbering_confidence < NUMBERING_SURE_CONFIDENCE {
            let low = [a, b].into_iter().flatten().min_by(|x, y| x.confidence.total_cmp(&y.confidence));
            c.numbering_note = low.map_or_else(String::new, |r| {
                format!(
                    "{} rib {} has confidence {:.2}: {}",
                    r.side.name(),
                    r.number.unwrap_or(0),
                    r.confidence,
                    r.reason
                )
            });
        }
    }
    ics::paint_regions(labels, g, &pairs);
    ics_out
}

/// How the rib cage was numbered, for `ribs.json` (see [`NumberingReport`]).
fn numbering_report(count: &Count, ribs_out: &[RibInfo]) -> NumberingReport {
    let (lad, choice, unverified) = (&count.rungs.lad, &count.choice, count.unverified);
    let head_z = |p: Option<usize>| {
        p.map(|n| {
            let c = count.cand(n);
            if c.head_z.is_finite() {
                c.head_z
            } else {
                c.level
            }
        })
    };
    NumberingReport {
        summary: if unverified { format!("UNVERIFIED: {}", choice.summary) } else { choice.summary.clone() },
        confidence: count.base_conf,
        first_number: count.first,
        spacing_mm: lad.spacing,
        cues: choice.cues.clone(),
        not_found: count.search.not_found.clone(),
        repairs: lad.notes.clone(),
        levels: lad
            .levels
            .iter()
            .enumerate()
            .map(|(k, l)| LevelReport {
                number: count.number_of(k).filter(|n| (1..=12).contains(n)).map(|n| n as u8),
                s_mm: l.s_mm,
                left_head_z: head_z(l.left),
                right_head_z: head_z(l.right),
                inserted: l.inserted,
            })
            .collect(),
        sides: Side::BOTH
            .iter()
            .map(|&side| SideNumbering {
                side,
                fixed_by: choice.cues.iter().filter(|c| c.agrees && !unverified).map(|c| c.name.clone()).collect(),
                numbers: ribs_out.iter().filter(|r| r.side == side).filter_map(|r| r.number).collect(),
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lung_hull_covers_the_mediastinum_between_the_lungs_but_not_the_chest_wall_in_front() {
        // Two lungs (columns 10-39 and 60-89, rows 20-79) with the mediastinum (columns 40-59) between them.
        let ni = 100;
        let mut c = vec![0u8; ni * 100];
        for j in 20..80 {
            for i in (10..40).chain(60..90) {
                c[j * ni + i] = LUNG;
            }
        }
        let h = lung_hull(&c, ni);
        assert!(h.len() >= 4, "{h:?}");
        assert!(in_hull(&h, 50.0, 50.0), "the mediastinum is inside the hull");
        assert!(in_hull(&h, 10.0, 20.0) && in_hull(&h, 89.0, 79.0), "the lungs' corners are on the hull");
        assert!(!in_hull(&h, 50.0, 10.0), "the chest wall in front of the lungs is outside");
        assert!(!in_hull(&h, 5.0, 50.0) && !in_hull(&h, 95.0, 50.0), "beside the lungs is outside");
        assert!(lung_hull(&vec![0u8; ni * 100], ni).is_empty());
        assert!(!in_hull(&[], 50.0, 50.0));
    }

    fn discs() -> levels::Levels {
        // Discs every 20 mm from z = 0 down.
        levels::Levels {
            disc_z: (0..14).map(|n| -20.0 * n as f64).collect(),
            filled: vec![false; 14],
            spacing: 20.0,
            marker: levels::Marker::Discs,
        }
    }

    #[test]
    fn vertebral_cross_check_agrees_on_consistent_heads_and_flags_what_conflicts() {
        // Rib k's head a little below disc k, both sides alike: agrees, confidence kept, no warning.
        let heads: Vec<(Side, u8, f64)> =
            Side::BOTH.iter().flat_map(|&s| (1..=12u8).map(move |k| (s, k, -20.0 * k as f64 - 3.0))).collect();
        let mut w = Vec::new();
        let out = vertebral_cross_check(Some(&discs()), &heads, &mut w);
        assert!(w.is_empty(), "{w:?}");
        assert_eq!(out.len(), 24);
        for (text, f) in out.values() {
            assert!(text.ends_with("agrees") && *f == 1.0, "{text}");
        }
        assert!(out[&(Side::Left, 5)].0.contains("vertebra 5 from the top"));

        // Left ribs 7-12 one level lower (a rib missed above them, or an extra vertebra): the left side conflicts at
        // ribs 6/7, the right is fine except for the left/right comparison of ribs 7-12.
        let shifted: Vec<(Side, u8, f64)> = heads
            .iter()
            .map(|&(s, k, z)| if s == Side::Left && k >= 7 { (s, k, z - 20.0) } else { (s, k, z) })
            .collect();
        let mut w = Vec::new();
        let out = vertebral_cross_check(Some(&discs()), &shifted, &mut w);
        assert!(w.iter().any(|m| m.contains("left ribs 6 and 7: heads 2.0 vertebral levels apart")), "{w:?}");
        assert!(w.iter().any(|m| m.contains("rib 7: left head at vertebral level 8.2")), "{w:?}");
        assert!(w.iter().all(|m| m.contains("numbers not changed")));
        assert_eq!(out[&(Side::Left, 3)].1, 0.6);
        assert!(out[&(Side::Left, 9)].0.contains("CONFLICTS"));

        // No disc pattern: a warning, nothing checked, confidence kept.
        let mut w = Vec::new();
        let out = vertebral_cross_check(None, &heads, &mut w);
        assert_eq!(w.len(), 1);
        assert!(out.values().all(|(t, f)| t.contains("not done") && *f == 1.0));
    }
}
