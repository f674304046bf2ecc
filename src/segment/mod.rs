//! segment: body, lungs, bone, every rib labelled left/right 1-12, sternum, spine, and the intercostal spaces.
//!
//! (Interface pinned on main; the implementation is being written on the `segment` branch.)

use ndarray::Array3;
use serde::{Deserialize, Serialize};

use crate::labels::Side;
use crate::volume::Vec3;

/// Format version of `ribs.json`; bump when its schema changes.
pub const RIBS_FORMAT_VERSION: u32 = 1;

/// Tunable settings of the stage (hashed into the cache key).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct SegmentConfig {}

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
}

/// One intercostal space as found.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IcsInfo {
    pub side: Side,
    /// ICS k lies between rib k and rib k+1.
    pub number: u8,
    /// Mid-curve between the two rib centrelines, sternal end to the posterior angle, LPS mm.
    pub mid_curve: Vec<Vec3>,
}

/// The content of `ribs.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RibsReport {
    pub format_version: u32,
    pub ribs: Vec<RibInfo>,
    pub ics: Vec<IcsInfo>,
    pub warnings: Vec<String>,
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
