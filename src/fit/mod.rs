//! fit: parametric curves and models from the segmentation, in LPS mm. The planner's optimisation only sees what
//! this stage writes (curves, surfaces, ellipsoids, and each ICS sample's port site, [`site`]); only its final
//! verification probes the label map again, at the ports it chose.
//!
//! What it fits:
//! - the port loci (Azimian Section V): for each side and ICS k, a cubic B-spline `c_k(u)`, `u in [0, 1]` by
//!   normalised arc length, from the sternal border (u = 0) to the mid-axillary line (u = 1), along the middle of the
//!   space at the depth of the rib centrelines; with the outward chest-wall normal, the width of the space (rib
//!   edge to rib edge), the skin entry point with the soft-tissue depth, and what surrounds each sample (bone
//!   clearance, the ribs above and below, the sternum, whether the skin entry is imaged; [`site`]);
//! - the reference lines a surgeon names ports by (midclavicular, anterior and mid-axillary lines);
//! - the CABG targets: the LIMA harvest path and the LAD, either estimated from the CT or taken from a 3D Slicer
//!   markups file the surgeon corrected (`--targets`);
//! - the body surface (skin rings) and the table height the planner keeps the arms clear of;
//! - for the abdominal procedure, Song et al.'s pneumoperitoneum and target models (see [`abdomen`]).
//!
//! What it deliberately does not do: segment (it reads the label map), choose ports (the planner does), or
//! pretend to see what a non-contrast CT does not show: the LIMA is an anatomical estimate and says so in its
//! provenance.

pub mod abdomen;
pub mod coronary;
pub mod heart;
pub mod ics;
pub mod markups;
pub mod qc;
pub mod site;
pub mod spline;
pub mod surface;
pub mod targets;

use ndarray::Array3;
use serde::{Deserialize, Serialize};

use crate::labels::Side;
use crate::segment::RibsReport;
use crate::volume::{Geometry, Vec3, Volume};

pub use ics::{IcsCurve, IcsSample, LineCrossing, ReferenceLine};
pub use spline::Spline;
pub use surface::BodySurface;
pub use targets::{HeartModel, TargetCurve};

/// Format version of `anatomy.json`; bump when the schema changes, so that a cache written before is rebuilt, not
/// misread (the stage's code is hashed into its key as well, [`crate::provenance`]).
pub const ANATOMY_FORMAT_VERSION: u32 = 4;

/// Settings of the fit stage (hashed into the cache key; the procedure file may override them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FitConfig {
    /// Control points of each ICS spline.
    pub ics_control_points: usize,
    /// Samples stored per ICS curve (u evenly spaced, both ends included).
    pub ics_samples: usize,
    /// The port locus starts this far lateral of the sternal border, mm.
    pub sternal_margin_mm: f64,
    /// LIMA distance lateral of the left sternal border, mm (anatomy: 10-20 mm).
    pub lima_offset_mm: f64,
    /// LIMA depth behind the inner face of the costal cartilages / ribs, mm.
    pub lima_depth_mm: f64,
    /// Number of LIMA target points (Azimian Section VI: 10, both ends included).
    pub lima_points: usize,
    /// Number of LAD target points on its middle third (Azimian: 5).
    pub lad_points: usize,
    /// Body-surface rings every this many mm in z.
    pub surface_step_mm: f64,
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig {
            ics_control_points: 8,
            ics_samples: 51,
            sternal_margin_mm: 5.0,
            lima_offset_mm: 15.0,
            lima_depth_mm: 3.0,
            lima_points: 10,
            lad_points: 5,
            surface_step_mm: 10.0,
        }
    }
}

/// Where a target curve came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Provenance {
    /// Estimated from the CT by this stage; the string says how.
    Automatic(String),
    /// Taken from a markups file (its path).
    Markups(String),
}

/// The content of `anatomy.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Anatomy {
    pub format_version: u32,
    pub ics: Vec<IcsCurve>,
    pub reference_lines: Vec<ReferenceLine>,
    pub lima: Option<TargetCurve>,
    pub lad: Option<TargetCurve>,
    pub heart: Option<HeartModel>,
    /// Coronary calcium deposits on the heart (empty without a heart or calcium), largest first.
    pub coronary_calcium: Vec<coronary::CalciumDeposit>,
    /// The HU threshold the deposits were found at (130, or above the blood on a contrast-enhanced scan).
    pub coronary_calcium_threshold_hu: i16,
    pub body: BodySurface,
    pub abdomen: Option<abdomen::AbdomenModel>,
    pub warnings: Vec<String>,
}

impl Anatomy {
    /// The ICS curve of `side` number `k`, if fitted.
    pub fn ics(&self, side: Side, k: u8) -> Option<&IcsCurve> {
        self.ics.iter().find(|c| c.side == side && c.number == k)
    }
}

/// Errors of the fit stage.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("no intercostal space could be fitted: {0}")]
    NoIcs(String),
    #[error("{0}")]
    Markups(#[from] markups::MarkupsError),
    #[error("markups file {path}: {reason}")]
    Targets { path: String, reason: String },
}

/// Everything the stage reads.
#[derive(Debug)]
pub struct FitInput<'a> {
    pub volume: &'a Volume,
    pub labels: &'a Array3<u8>,
    pub ribs: &'a RibsReport,
    /// Curves from `--targets` (name LIMA / LAD, case-insensitive), with the file's path.
    pub targets: Option<(String, Vec<markups::NamedPoints>)>,
    /// Body measurements for the abdominal model (from the procedure file), if that procedure is planned.
    pub abdomen: Option<abdomen::BodyMeasurements>,
}

/// Voxel queries in LPS.
#[derive(Debug, Clone, Copy)]
pub struct Grid<'a> {
    pub g: &'a Geometry,
    pub labels: &'a Array3<u8>,
    pub hu: &'a Array3<i16>,
    /// The filled body (1 inside the skin, internal air included), when computed; else the labels decide.
    pub body: Option<&'a Array3<u8>>,
}

/// The filled body: per axial slice, everything not reachable from the slice border through background or table
/// voxels. Internal air (trachea, bowel gas) that the label map leaves at 0 is inside.
pub fn filled_body(labels: &Array3<u8>) -> Array3<u8> {
    use rayon::prelude::*;
    let (nk, nj, ni) = labels.dim();
    let mut out = Array3::<u8>::from_elem((nk, nj, ni), 1);
    let src = labels.as_slice().expect("contiguous");
    out.as_slice_mut().expect("contiguous").par_chunks_mut(nj * ni).enumerate().for_each(|(k, dst)| {
        let sl = &src[k * nj * ni..(k + 1) * nj * ni];
        let open = |l: u8| l == crate::labels::BACKGROUND || l == crate::labels::TABLE;
        let mut stack = Vec::new();
        for j in 0..nj {
            for i in [0, ni - 1] {
                stack.push(j * ni + i);
            }
        }
        for i in 0..ni {
            for j in [0, nj - 1] {
                stack.push(j * ni + i);
            }
        }
        while let Some(p) = stack.pop() {
            if dst[p] == 0 || !open(sl[p]) {
                continue;
            }
            dst[p] = 0;
            let (j, i) = (p / ni, p % ni);
            if i > 0 {
                stack.push(p - 1);
            }
            if i + 1 < ni {
                stack.push(p + 1);
            }
            if j > 0 {
                stack.push(p - ni);
            }
            if j + 1 < nj {
                stack.push(p + ni);
            }
        }
    });
    out
}

impl Grid<'_> {
    fn index(&self, p: Vec3) -> Option<[usize; 3]> {
        self.g.nearest_index(p)
    }

    /// Label at the voxel nearest `p` (0 outside the grid).
    pub fn label(&self, p: Vec3) -> u8 {
        self.index(p).map(|[i, j, k]| self.labels[[k, j, i]]).unwrap_or(0)
    }

    /// HU at the voxel nearest `p` (-1024 outside the grid).
    pub fn hu(&self, p: Vec3) -> i16 {
        self.index(p).map(|[i, j, k]| self.hu[[k, j, i]]).unwrap_or(-1024)
    }

    /// Inside the patient: in the filled body when it was computed, else any label but background and table.
    pub fn inside_body(&self, p: Vec3) -> bool {
        match (self.body, self.index(p)) {
            (Some(b), Some([i, j, k])) => b[[k, j, i]] != 0,
            (Some(_), None) => false,
            (None, _) => {
                let l = self.label(p);
                l != crate::labels::BACKGROUND && l != crate::labels::TABLE
            }
        }
    }
}

/// Run the stage.
pub fn run(input: &FitInput, config: &FitConfig, progress: &indicatif::ProgressBar) -> Result<Anatomy, FitError> {
    let body_mask = filled_body(input.labels);
    let grid = Grid { g: &input.volume.geometry, labels: input.labels, hu: &input.volume.hu, body: Some(&body_mask) };
    let mut warnings = Vec::new();
    progress.set_length(5);
    progress.set_message("body surface");
    let body = surface::body_surface(&grid, config.surface_step_mm);
    progress.inc(1);
    progress.set_message("reference lines");
    let reference_lines = ics::reference_lines(&grid, input.ribs, &body, &mut warnings);
    progress.inc(1);
    progress.set_message("intercostal spaces");
    let sites = site::SiteGrid::new(grid.g, grid.labels, grid.hu);
    let ics = ics::fit_all(&grid, &sites, input.ribs, &reference_lines, &body, config, &mut warnings);
    if ics.is_empty() && input.abdomen.is_none() {
        return Err(FitError::NoIcs(format!(
            "{} ICS mid-curve(s) from segment, none usable ({})",
            input.ribs.ics.len(),
            warnings.join("; ")
        )));
    }
    progress.inc(1);
    progress.set_message("targets");
    let mut from_markups: (Option<TargetCurve>, Option<TargetCurve>) = (None, None);
    if let Some((path, items)) = &input.targets {
        from_markups = targets::from_markups(path, items, config)?;
    }
    let lima = match from_markups.0.clone() {
        Some(c) => Some(c),
        None => targets::lima(&grid, &ics, config, &mut warnings),
    };
    let heart = targets::heart(&grid, &mut warnings);
    let model = heart.as_ref().map(|h| &h.model);
    if let Some((path, _)) = &input.targets {
        for c in [&from_markups.0, &from_markups.1].into_iter().flatten() {
            targets::check_near_anatomy(path, c, &body, model)?;
        }
    }
    let mut lad = match from_markups.1 {
        Some(c) => Some(c),
        None => heart.as_ref().and_then(|h| {
            let mut c = targets::lad(&grid, h, config, &mut warnings)?;
            targets::snap_to_anterior_surface(&mut c.curve, &h.model);
            Some(c)
        }),
    };
    // Coronary calcium guides an automatic LAD through the deposits on it; the others are reported.
    let coronary_calcium_threshold_hu =
        heart.as_ref().map(|h| coronary::calcium_threshold(&grid, h)).unwrap_or(coronary::CALCIUM_HU);
    let mut coronary_calcium =
        heart.as_ref().map(|h| coronary::deposits(&grid, h, coronary_calcium_threshold_hu)).unwrap_or_default();
    if let (Some(c), Some(h)) = (lad.as_mut(), model) {
        coronary::guide_lad(c, &mut coronary_calcium, h, targets::midline_x(&grid, h));
    }
    if !coronary_calcium.is_empty() {
        let on = coronary_calcium.iter().filter(|d| d.on_lad).count();
        let vol: f64 = coronary_calcium.iter().map(|d| d.volume_mm3).sum();
        if on == 0 {
            warnings.push(format!(
                "coronary calcium (>= {coronary_calcium_threshold_hu} HU): {} deposit(s), {vol:.0} mm3 in all, none within {:.0} mm of the LAD estimate \
                 (nearest {:.0} mm): the other coronary arteries; the LAD is not guided by calcium",
                coronary_calcium.len(),
                coronary::LAD_CAPTURE_MM,
                coronary_calcium.iter().filter_map(|d| d.distance_to_lad_mm).fold(f64::INFINITY, f64::min)
            ));
        }
    }
    // The LAD lies on the heart: its target points (from the estimate or from a surgeon's curve alike) are put on
    // the heart's anterior surface, the same rule for both so that an exported curve re-imports exactly.
    if let (Some(c), Some(h)) = (lad.as_mut(), model) {
        if let Some(mut t) = targets::resample_targets(&c.curve, config.lad_points, 1.0 / 3.0, 2.0 / 3.0) {
            targets::snap_to_anterior_surface(&mut t, h);
            c.targets = t;
        }
    }
    progress.inc(1);
    progress.set_message("abdomen");
    let abdomen = input.abdomen.as_ref().map(|m| abdomen::model(&grid, input.ribs, &body, m, &mut warnings));
    progress.inc(1);
    Ok(Anatomy {
        format_version: ANATOMY_FORMAT_VERSION,
        ics,
        reference_lines,
        lima,
        lad,
        heart: heart.map(|h| h.model),
        coronary_calcium,
        coronary_calcium_threshold_hu,
        body,
        abdomen,
        warnings,
    })
}

/// The curves a surgeon may want to see and correct in 3D Slicer: LIMA, LAD (by those names, which `--targets`
/// reads back), every ICS curve and the reference lines.
pub fn export_items(a: &Anatomy) -> Vec<markups::NamedPoints> {
    let mut out = Vec::new();
    for t in [&a.lima, &a.lad].into_iter().flatten() {
        out.push(markups::NamedPoints { name: t.name.clone(), kind: "Curve".into(), points_lps: t.curve.clone() });
    }
    for c in &a.ics {
        out.push(markups::NamedPoints {
            name: format!("{} ICS {}", c.side.name(), c.number),
            kind: "Curve".into(),
            points_lps: c.spline.sample(21),
        });
    }
    for l in &a.reference_lines {
        out.push(markups::NamedPoints {
            name: format!("{} {}", l.side.name(), l.name),
            kind: "Curve".into(),
            points_lps: l.points.clone(),
        });
    }
    out
}

/// Vector helpers used across the fit modules: the [`crate::volume`] ones, and the closest point on a polyline.
pub(crate) mod v {
    use crate::volume::Vec3;
    pub use crate::volume::{add, dist, lerp, norm, scale, sub, unit};

    /// Closest point on a polyline to `p`, with the segment index and fraction.
    pub fn closest_on_polyline(line: &[Vec3], p: Vec3) -> Option<(Vec3, f64)> {
        let mut best: Option<(Vec3, f64)> = None;
        for w in line.windows(2) {
            let d = sub(w[1], w[0]);
            let l2 = crate::volume::dot(d, d);
            let t = if l2 > 0.0 { (crate::volume::dot(sub(p, w[0]), d) / l2).clamp(0.0, 1.0) } else { 0.0 };
            let q = lerp(w[0], w[1], t);
            let dd = dist(q, p);
            if best.is_none_or(|b| dd < b.1) {
                best = Some((q, dd));
            }
        }
        if line.len() == 1 {
            return Some((line[0], dist(line[0], p)));
        }
        best
    }
}
