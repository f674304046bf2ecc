//! The synthetic phantom: a procedural adult thorax and upper abdomen with exact ground truth.
//!
//! (Interface pinned on main; the generator is being written on the `phantom` branch.)

use ndarray::Array3;
use serde::{Deserialize, Serialize};

use crate::labels::Side;
use crate::volume::{Vec3, Volume};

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
}

impl Default for PhantomSpec {
    fn default() -> Self {
        PhantomSpec { seed: 1, table: true, pixel_mm: 1.5, slice_mm: 2.0, matrix: 256 }
    }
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
    /// Heart ellipsoid: centre and semi-axes (LPS-aligned), mm.
    pub heart_centre: Vec3,
    pub heart_semi_axes: Vec3,
    /// z (LPS, mm) of the centre of each thoracic vertebra T1..T12.
    pub vertebra_z: Vec<f64>,
}

/// A generated phantom: the HU volume that the DICOM series stores, its label map, and the ground truth.
#[derive(Debug, Clone)]
pub struct Phantom {
    pub volume: Volume,
    /// Label map on `volume.geometry`, project label values (`crate::labels`).
    pub labels: Array3<u8>,
    pub truth: GroundTruth,
}
