//! The synthetic phantom: a procedural adult thorax and upper abdomen with exact ground truth.
//!
//! [`generate`] builds, from a seed, a head-first supine chest CT from the neck to about L2: an elliptical body with
//! skin, subcutaneous fat and muscle; lungs, diaphragm domes, a tilted ellipsoidal heart, aorta, trachea and main
//! bronchi, oesophagus, liver, gallbladder, spleen, stomach (with an air cap) and kidneys; vertebrae C6-L2
//! (cortical shell, trabecular core, discs, canal and cord, pedicles, laminae, transverse and spinous processes);
//! twelve pairs of ribs with cortical shells, each articulating at its own vertebra across a joint space (3 mm of
//! soft tissue where head or tubercle meets the vertebra, as a CT shows the joints' dark lines) and sweeping down and
//! forward;
//! costal cartilages (1-7 to the sternum, 8-10 to the cartilage above); sternum, clavicles, scapulae; an optional
//! table; Gaussian noise. The label map is exact (HU are point samples at voxel centres, labels are the same
//! tests), and [`GroundTruth`] holds the rib, cartilage and intercostal-space curves, the LIMA and LAD paths, the
//! heart ellipsoid and the vertebral levels the model was built from. [`write_series`] stores it as a CT DICOM
//! series plus `truth/ground_truth.json` and `truth/labels.nii.gz`.
//!
//! What it deliberately is not: a substitute for real CTs. Shapes are smooth closed forms (no lung vessels, no
//! partial-volume blur, no beam hardening or streaks, no arms, pancreas or bowel); the seed only varies body size,
//! level spacing, rib slope, fat thickness and noise. It exists so that every later stage has a case with exactly
//! known answers; agreement on it is necessary, never sufficient.

use ndarray::Array3;
use serde::{Deserialize, Serialize};

use crate::labels::Side;
use crate::volume::{Geometry, Vec3, Volume};

mod anatomy;
mod dicom;
mod raster;

pub use dicom::{write_series, PhantomError, WrittenPhantom};

/// Labels this module writes that `crate::labels` has no constant for yet (TotalSegmentator `total` numbers).
pub const SPLEEN: u8 = 1;
pub const KIDNEY_RIGHT: u8 = 2;
pub const KIDNEY_LEFT: u8 = 3;
pub const STOMACH: u8 = 6;

/// Format version of `truth/ground_truth.json`.
pub const TRUTH_FORMAT_VERSION: u32 = 1;

/// What to generate. `seed` varies body size, rib spacing, noise.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PhantomSpec {
    pub seed: u64,
    /// Add a patient table under the body.
    pub table: bool,
    /// In-plane pixel size, mm.
    pub pixel_mm: f64,
    /// Slice spacing, mm.
    pub slice_mm: f64,
    /// Matrix size (rows = columns).
    pub matrix: usize,
    /// Anatomical variants of the rib cage (none by default).
    #[serde(default)]
    pub variant: Variant,
}

impl Default for PhantomSpec {
    fn default() -> Self {
        PhantomSpec { seed: 1, table: true, pixel_mm: 1.5, slice_mm: 2.0, matrix: 256, variant: Variant::default() }
    }
}

/// Rib-cage variants that rib numbering must cope with, each with exact truth: the truth's ribs are the numbered
/// ribs 1-12 that exist; a cervical rib and a fusion bridge are bone without a rib number.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Variant {
    /// Eleven pairs of ribs: no 12th ribs (about 5 % of people).
    pub eleven_pairs: bool,
    /// A cervical rib on C7 on this side: a short rib (about 45 mm) from C7's transverse process, with a free end.
    pub cervical_rib: Option<Side>,
    /// This rib in two pieces: a 6 mm gap in its shaft at its lateral wall (a fracture, or a thin rib losing contrast).
    pub split_rib: Option<(Side, u8)>,
    /// Ribs k and k+1 on this side bridged by bone beside the spine, 45-55 mm from the midline (a posterior fusion).
    pub fused_ribs: Option<(Side, u8)>,
}

/// One rib's ground truth.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TruthRib {
    pub side: Side,
    pub number: u8,
    /// Ordered polyline in LPS mm, sternal (anterior) end to vertebral end.
    pub centreline: Vec<Vec3>,
}

/// One intercostal space's ground truth: ICS k lies between rib k and rib k+1.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TruthIcs {
    pub side: Side,
    pub number: u8,
    /// Mid-curve between the two rib centrelines, anterior to posterior, LPS mm.
    pub mid_curve: Vec<Vec3>,
    /// Index of the first `mid_curve` point where both bounding ribs are bone. Before it (the sternal end) one or
    /// both bounds are costal cartilage: ICS 1-6 start 3 mm from the sternal border, between the cartilages;
    /// ICS 7-11 start 10 mm behind the more lateral bony rib end (`bony_from` = 0). All end at the nearer posterior rib angle.
    #[serde(default)]
    pub bony_from: usize,
}

/// Everything the phantom knows exactly.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GroundTruth {
    pub format_version: u32,
    pub spec: PhantomSpec,
    pub ribs: Vec<TruthRib>,
    pub ics: Vec<TruthIcs>,
    /// LIMA harvest path on the inner anterior chest wall, ICS 1 to ICS 6, LPS mm.
    pub lima: Vec<Vec3>,
    /// LAD along the anterior interventricular groove, base to apex, LPS mm.
    pub lad: Vec<Vec3>,
    /// Heart ellipsoid: centre and semi-axes, mm (along `heart_axes`).
    pub heart_centre: Vec3,
    pub heart_semi_axes: Vec3,
    /// z (LPS, mm) of the centre of each thoracic vertebra T1..T12.
    pub vertebra_z: Vec<f64>,
    /// Unit directions of `heart_semi_axes` (long axis base-to-apex first). The heart is tilted, so these are
    /// not the LPS axes; `heart_semi_axes[a]` is the semi-axis along `heart_axes[a]`.
    #[serde(default)]
    pub heart_axes: [Vec3; 3],
    /// Costal cartilage centrelines, rib end to sternal (1-7) or to the cartilage above (8-10), LPS mm.
    #[serde(default)]
    pub cartilages: Vec<TruthRib>,
}

/// A generated phantom: the HU volume that the DICOM series stores, its label map, and the ground truth.
#[derive(Debug, Clone)]
pub struct Phantom {
    pub volume: Volume,
    /// Label map on `volume.geometry`, project label values (`crate::labels`).
    pub labels: Array3<u8>,
    pub truth: GroundTruth,
}

/// Grid of the phantom: axial slices, identity axes, k = 0 the most inferior slice, about 400 mm from the neck down.
fn phantom_geometry(spec: &PhantomSpec, z_top: f64) -> Geometry {
    let n = spec.matrix.max(1);
    let nk = ((400.0 / spec.slice_mm).round() as usize).max(1);
    let half = (n as f64 - 1.0) * 0.5 * spec.pixel_mm;
    Geometry {
        dims: [n, n, nk],
        spacing: [spec.pixel_mm, spec.pixel_mm, spec.slice_mm],
        origin: [-half, 10.0 - half, z_top - (nk as f64 - 1.0) * spec.slice_mm],
        axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    }
}

/// Generate the phantom for `spec`. Deterministic: the same spec gives the same volume, labels and truth.
///
/// Out-of-range grid values are clamped (pixels 0.2-10 mm, slices 0.2-20 mm, matrix 16-2048; NaN takes the
/// default); `truth.spec` records the spec actually used.
pub fn generate(spec: &PhantomSpec) -> Phantom {
    let d = PhantomSpec::default();
    let clamp = |v: f64, lo: f64, hi: f64, dflt: f64| if v.is_nan() { dflt } else { v.clamp(lo, hi) };
    let spec = &PhantomSpec {
        seed: spec.seed,
        table: spec.table,
        pixel_mm: clamp(spec.pixel_mm, 0.2, 10.0, d.pixel_mm),
        slice_mm: clamp(spec.slice_mm, 0.2, 20.0, d.slice_mm),
        matrix: spec.matrix.clamp(16, 2048),
        variant: spec.variant.clone(),
    };
    let model = anatomy::Model::new(spec);
    let geometry = phantom_geometry(spec, model.z_top);
    let (hu, labels) = raster::rasterise(&model, &geometry, spec.seed);
    let shape = geometry.shape();
    let hu = Array3::from_shape_vec(shape, hu).expect("raster size matches the geometry");
    let labels = Array3::from_shape_vec(shape, labels).expect("raster size matches the geometry");
    let truth = ground_truth(spec, &model);
    Phantom { volume: Volume { geometry, hu }, labels, truth }
}

fn ground_truth(spec: &PhantomSpec, m: &anatomy::Model) -> GroundTruth {
    let exists = |r: &&anatomy::Rib| !(spec.variant.eleven_pairs && r.number == 12);
    let ribs = m
        .ribs
        .iter()
        .filter(exists)
        .map(|r| {
            let rev: Vec<Vec3> = r.dense.iter().rev().copied().collect();
            TruthRib { side: r.side, number: r.number, centreline: anatomy::resample(&rev, 2.0) }
        })
        .collect();
    let mut ics = vec![];
    for side in Side::BOTH {
        let last_ics = if spec.variant.eleven_pairs { 10 } else { 11 };
        for k in 1..=last_ics {
            let find = |n: u8| m.ribs.iter().find(|r| r.side == side && r.number == n).expect("all ribs built");
            let (r1, r2) = (find(k), find(k + 1));
            // Corresponding points are those at the same cage angle phi; the curve runs from where both costal
            // curves (rib + cartilage) exist, kept 3 mm clear of the sternum, to the nearer posterior angle.
            let mid = |phi: f64| anatomy::lerp3(m.costal_point(r1, phi), m.costal_point(r2, phi), 0.5);
            // ICS 1-6 run medially between the cartilages to 3 mm from the sternal border. Below, the lower
            // cartilages converge on the one above and the space closes, so ICS 7-11 start where both ribs are
            // bone, 10 mm behind the more lateral rib end (the lower cartilage rises steeply from it).
            let mut lo = if k <= 6 {
                r1.phi_s.max(r2.phi_s)
            } else {
                let e = r1.phi_e.max(r2.phi_e);
                e + 10.0 / m.cage(m.rib_point(r2, e)[2]).0
            };
            while lo < 1.5 && mid(lo)[0].abs() < m.sternum_half_width(mid(lo)[2]) + 3.0 {
                lo += 0.002;
            }
            let bony = r1.phi_e.max(r2.phi_e);
            let hi = r1.phi_a.min(r2.phi_a);
            let probe: Vec<Vec3> = (0..=400).map(|i| mid(lo + (hi - lo) * i as f64 / 400.0)).collect();
            let n = ((anatomy::polyline_length(&probe) / 2.0).round() as usize).max(2);
            let phis: Vec<f64> = (0..=n).map(|i| lo + (hi - lo) * i as f64 / n as f64).collect();
            let bony_from = phis.iter().position(|&p| p >= bony).unwrap_or(0);
            let mid_curve = phis.iter().map(|&p| mid(p)).collect();
            ics.push(TruthIcs { side, number: k, mid_curve, bony_from });
        }
    }
    let cartilages = m
        .cartilages
        .iter()
        .map(|(side, k, p)| TruthRib { side: *side, number: *k, centreline: anatomy::resample(p, 2.0) })
        .collect();
    GroundTruth {
        format_version: TRUTH_FORMAT_VERSION,
        spec: spec.clone(),
        ribs,
        ics,
        lima: m.lima.clone(),
        lad: m.lad.clone(),
        heart_centre: m.heart.c,
        heart_semi_axes: m.heart.semi,
        vertebra_z: m.verts[2..14].iter().map(|v| v.z).collect(),
        heart_axes: m.heart.axes,
        cartilages,
    }
}
