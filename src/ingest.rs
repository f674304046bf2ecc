//! ingest: a folder of DICOM files into one Hounsfield-unit volume in LPS millimetres.
//!
//! Three steps, each usable alone: [`scan`] reads only the headers of every file under a folder (found by
//! content, not by name; anything that is not DICOM is skipped with a warning) and groups slices into series;
//! [`choose`] picks the axial CT series with the most slices (or the one asked for) and says why; [`assemble`]
//! sorts the chosen slices along the slice normal (never by file name or InstanceNumber), checks the geometry
//! (duplicates, gaps, uneven spacing, gantry tilt, matrix size), decodes the pixel data in parallel and applies
//! RescaleSlope/Intercept into a signed 16-bit HU volume.
//!
//! Damage is named, never papered over: a file that holds DICOM but whose header cannot be read is an error naming
//! it ("file X: header unreadable: ..."), not a gap between its neighbours; a file that has lost its DICOM marker
//! but still holds the chosen series' UID is a damaged slice too; a lone slice that fits one spacing beyond either
//! end of the chosen series but carries another SeriesInstanceUID (a damaged UID) is an error rather than a
//! silently shorter volume. [`IngestConfig::skip_damaged`] accepts all three with a loud warning naming each file.
//! Duplicates are judged by content (the same bytes, or the same pixel data and rescale), whatever their UIDs; the
//! reference for a series' matrix, pixel spacing and modality is what most of its slices say, so the error names
//! the odd file out.
//!
//! It deliberately does not resample: a tilted gantry is refused (the error says "tilt") rather than silently
//! mis-placed, and non-uniform spacing beyond 1 % is an error, not an interpolation. It writes nothing; the
//! pipeline runner serialises the result.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use dicom_dictionary_std::tags;
use dicom_encoding::TransferSyntaxIndex;
use dicom_object::{DefaultDicomObject, OpenFileOptions};
use dicom_pixeldata::PixelDecoder;
use dicom_transfer_syntax_registry::TransferSyntaxRegistry;
use ndarray::Array3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::volume::{cross, dot, Geometry, Vec3, Volume};

/// Relative tolerance on slice spacing (1 %).
pub const SPACING_TOLERANCE: f64 = 0.01;

/// Errors that stop an ingest. Each names the file or slice and carries the numbers.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("{0}: no such file or directory")]
    PathNotFound(PathBuf),
    #[error("{0}: the folder is empty")]
    EmptyFolder(PathBuf),
    #[error("{dir}: no DICOM file found among {files} file(s)")]
    NoDicom { dir: PathBuf, files: usize },
    #[error("{dir}: no CT series found (series seen: {seen})")]
    NoCtSeries { dir: PathBuf, seen: String },
    #[error("series {uid} not found under {dir} (series seen: {seen})")]
    SeriesNotFound { uid: String, dir: PathBuf, seen: String },
    #[error("series {uid}: only {count} slice(s); a volume needs at least 3")]
    TooFewSlices { uid: String, count: usize },
    #[error("{path}: unreadable DICOM slice: {reason}")]
    UnreadableSlice { path: PathBuf, reason: String },
    #[error("file {path}: {reason} (--skip-damaged skips such files with a warning)")]
    DamagedFile { path: PathBuf, reason: String },
    #[error(
        "file {path}: a slice one spacing beyond the {end} slice of series {uid} ({position_mm:.2} mm along the \
         normal, the same matrix), but with SeriesInstanceUID {other_uid:?}: damaged? Without it the volume would \
         not cover the series (--skip-damaged accepts the shorter volume with a warning)"
    )]
    LostEndSlice { path: PathBuf, end: &'static str, uid: String, other_uid: String, position_mm: f64 },
    #[error(
        "{path}: {rows}x{cols} pixels, but the series is {want_rows}x{want_cols} (as {reference} and most slices)"
    )]
    MatrixMismatch { path: PathBuf, rows: u32, cols: u32, want_rows: u32, want_cols: u32, reference: PathBuf },
    #[error("{path}: PixelSpacing {got:?} differs from the series' {want:?} (as {reference} and most slices)")]
    PixelSpacingMismatch { path: PathBuf, got: [f64; 2], want: [f64; 2], reference: PathBuf },
    #[error("{path}: pixel data has {got} bytes, Rows x Columns x BitsAllocated need {expected}")]
    PixelDataShort { path: PathBuf, got: usize, expected: usize },
    #[error("{path}: transfer syntax {uid} ({name}) is not supported{hint}")]
    UnsupportedTransferSyntax { path: PathBuf, uid: String, name: String, hint: String },
    #[error("{path}: {what} is not supported (only single-frame greyscale CT slices are)")]
    UnsupportedPixelFormat { path: PathBuf, what: String },
    #[error("{a} and {b}: two different slices at the same position ({position_mm:.3} mm along the normal)")]
    DuplicatePosition { a: PathBuf, b: PathBuf, position_mm: f64 },
    #[error(
        "slice gap between {before} and {after} (slices {index} and {next}, at {at_mm:.2} mm): gap {gap_mm:.3} mm, \
         expected {expected_mm:.3} mm: about {missing} slice(s) missing{strays}"
    )]
    Gap {
        /// Files that may be the missing slices (damaged, or in a stray one- or two-slice series), in words.
        strays: Box<str>,
        before: PathBuf,
        after: PathBuf,
        index: usize,
        next: usize,
        at_mm: f64,
        gap_mm: f64,
        expected_mm: f64,
        missing: usize,
    },
    #[error(
        "uneven slice spacing between {before} and {after} (slices {index} and {next}): {gap_mm:.3} mm against a \
         median of {expected_mm:.3} mm ({deviation_pct:.1} % off, tolerance 1 %){more}"
    )]
    UnevenSpacing {
        /// Other anomalies and stray files, in words (empty when none).
        more: Box<str>,
        before: PathBuf,
        after: PathBuf,
        index: usize,
        next: usize,
        gap_mm: f64,
        expected_mm: f64,
        deviation_pct: f64,
    },
    #[error(
        "gantry tilt: slice positions are sheared {shear_mm:.2} mm across the series against the orientation \
         (tilt about {tilt_deg:.2} deg, last slice {path}); tilted series are refused, resample them first"
    )]
    Tilt { path: PathBuf, shear_mm: f64, tilt_deg: f64 },
    #[error("{path}: {field} is missing or malformed")]
    MissingField { path: PathBuf, field: &'static str },
}

/// What the stage is asked to do (hashed into the cache key).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct IngestConfig {
    /// SeriesInstanceUID to load instead of the automatic choice.
    pub series: Option<String>,
    /// Skip damaged files (an unreadable header, a slice of the series without its DICOM marker, a slice beyond
    /// either end with a damaged SeriesInstanceUID) with a loud warning naming each, instead of failing. A gap
    /// inside the series is still an error.
    #[serde(default)]
    pub skip_damaged: bool,
    /// Record the study metadata without identifiers (see `pipeline`: set by `--anonymise`).
    #[serde(default)]
    pub anonymise: bool,
}

/// The header of one DICOM slice, as much as ingest needs.
#[derive(Debug, Clone)]
pub struct SliceHeader {
    pub path: PathBuf,
    pub sop_uid: String,
    pub series_uid: String,
    pub modality: String,
    pub image_type: String,
    pub rows: u32,
    pub cols: u32,
    /// DICOM PixelSpacing: [row spacing, column spacing] mm.
    pub pixel_spacing: Option<[f64; 2]>,
    pub orientation: Option<[f64; 6]>,
    pub position: Option<Vec3>,
    pub transfer_syntax: String,
    pub instance_number: Option<i64>,
    pub series_description: String,
    pub frames: u32,
}

/// A group of slices sharing a SeriesInstanceUID and an orientation.
#[derive(Debug, Clone)]
pub struct SeriesGroup {
    pub uid: String,
    pub modality: String,
    pub description: String,
    pub slices: Vec<SliceHeader>,
    /// Why this group would not be picked automatically (localizer, not axial, not CT), if any.
    pub excluded: Option<String>,
}

impl SeriesGroup {
    /// Summary for `portplan info` and the manifest.
    pub fn info(&self) -> SeriesInfo {
        let first = &self.slices[0];
        let orientation = first.orientation;
        let normal = orientation.map(|o| cross([o[0], o[1], o[2]], [o[3], o[4], o[5]]));
        let mut positions: Vec<f64> = match normal {
            Some(n) => self.slices.iter().filter_map(|s| s.position.map(|p| dot(n, p))).collect(),
            None => vec![],
        };
        positions.sort_by(f64::total_cmp);
        positions.dedup_by(|a, b| (*a - *b).abs() < 1e-4);
        let slice_spacing = median(&positions.windows(2).map(|w| w[1] - w[0]).collect::<Vec<_>>());
        SeriesInfo {
            uid: self.uid.clone(),
            modality: self.modality.clone(),
            description: self.description.clone(),
            slices: self.slices.len(),
            rows: first.rows,
            cols: first.cols,
            pixel_spacing_mm: first.pixel_spacing,
            slice_spacing_mm: slice_spacing,
            orientation: orientation.map(|o| o.to_vec()),
            orientation_name: orientation.map(orientation_name).unwrap_or_else(|| "unknown".into()),
            transfer_syntax: first.transfer_syntax.clone(),
            transfer_syntax_name: transfer_syntax_name(&first.transfer_syntax),
            excluded: self.excluded.clone(),
        }
    }
}

/// A series summary (serialised into the manifest and printed by `info`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SeriesInfo {
    pub uid: String,
    pub modality: String,
    pub description: String,
    pub slices: usize,
    pub rows: u32,
    pub cols: u32,
    pub pixel_spacing_mm: Option<[f64; 2]>,
    pub slice_spacing_mm: Option<f64>,
    pub orientation: Option<Vec<f64>>,
    pub orientation_name: String,
    pub transfer_syntax: String,
    pub transfer_syntax_name: String,
    pub excluded: Option<String>,
}

/// The result of [`scan`].
#[derive(Debug, Clone)]
pub struct Scan {
    pub dir: PathBuf,
    pub files_seen: usize,
    pub series: Vec<SeriesGroup>,
    /// Files skipped, with the reason (not DICOM, empty, unreadable header).
    pub skipped: Vec<(PathBuf, String)>,
    /// The damaged ones among them: DICOM files (with the marker) whose header cannot be read, and files that
    /// cannot be read at all.
    pub damaged: Vec<(PathBuf, String)>,
}

/// Which series [`choose`] picked and why.
#[derive(Debug, Clone)]
pub struct Choice {
    pub index: usize,
    pub reason: String,
}

/// Study and series metadata that goes into the manifest.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StudyMeta {
    pub patient_name: String,
    pub patient_id: String,
    pub patient_sex: String,
    pub patient_age: String,
    pub patient_position: String,
    pub study_date: String,
    pub study_description: String,
    pub study_uid: String,
    pub series_uid: String,
    pub series_description: String,
    pub modality: String,
    pub manufacturer: String,
    pub model: String,
    pub kvp: String,
    pub convolution_kernel: String,
    pub slice_thickness_mm: Option<f64>,
    pub transfer_syntax: String,
    pub transfer_syntax_name: String,
    pub slices: usize,
}

/// The ingest stage's output.
#[derive(Debug, Clone)]
pub struct Ingested {
    pub volume: Volume,
    pub meta: StudyMeta,
    /// Every series seen, the chosen one first.
    pub series_seen: Vec<SeriesInfo>,
    pub choice_reason: String,
    pub warnings: Vec<String>,
}

fn median(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    Some(s[s.len() / 2])
}

/// "axial", "coronal", "sagittal" or "oblique" from ImageOrientationPatient.
pub fn orientation_name(o: [f64; 6]) -> String {
    let n = cross([o[0], o[1], o[2]], [o[3], o[4], o[5]]);
    let a = [n[0].abs(), n[1].abs(), n[2].abs()];
    let (axis, v) = a.iter().enumerate().fold((0, 0.0), |m, (i, &v)| if v > m.1 { (i, v) } else { m });
    if v < 0.9 {
        return "oblique".into();
    }
    ["sagittal", "coronal", "axial"][axis].into()
}

/// A readable name for a transfer syntax UID.
pub fn transfer_syntax_name(uid: &str) -> String {
    match TransferSyntaxRegistry.get(uid) {
        Some(ts) => ts.name().to_string(),
        None => match uid {
            "1.2.840.10008.1.2.4.80" | "1.2.840.10008.1.2.4.81" => "JPEG-LS".into(),
            _ => "unknown transfer syntax".into(),
        },
    }
}

/// Whether this build can decode pixel data in `uid`, and if not, a hint.
fn decodable(uid: &str) -> Result<(), String> {
    let hint_jpegls = if uid == "1.2.840.10008.1.2.4.80" || uid == "1.2.840.10008.1.2.4.81" {
        "; build portplan with `--features jpegls` (needs cmake and a C++ compiler) to read JPEG-LS".to_string()
    } else {
        String::new()
    };
    match TransferSyntaxRegistry.get(uid) {
        None => Err(hint_jpegls),
        Some(ts) if ts.is_unsupported() || ts.is_unsupported_pixel_encapsulation() => Err(hint_jpegls),
        Some(ts) if ts.is_encapsulated_pixel_data() && ts.pixel_data_reader().is_none() => Err(hint_jpegls),
        Some(_) => Ok(()),
    }
}

/// True when `path` is a DICOM Part-10 file ("DICM" after the 128-byte preamble): the one sniff, for the scan
/// here and for batch discovery.
pub fn is_dicom_file(path: &Path) -> bool {
    matches!(looks_like_dicom(path), Ok(None))
}

/// None when the file starts like DICOM Part 10 ("DICM" after a 128-byte preamble), else why it does not.
fn looks_like_dicom(path: &Path) -> std::io::Result<Option<String>> {
    let mut f = std::fs::File::open(path)?;
    let mut buf = [0u8; 132];
    let mut n = 0;
    while n < buf.len() {
        let r = f.read(&mut buf[n..])?;
        if r == 0 {
            break;
        }
        n += r;
    }
    if n == 0 {
        return Ok(Some("empty file (0 bytes)".into()));
    }
    if n < 132 || &buf[128..132] != b"DICM" {
        return Ok(Some("not a DICOM Part-10 file (no DICM marker)".into()));
    }
    Ok(None)
}

/// All regular files under `dir`, recursively, sorted by path (hidden files and folders included).
pub fn list_files(dir: &Path) -> Result<Vec<PathBuf>, IngestError> {
    if !dir.exists() {
        return Err(IngestError::PathNotFound(dir.to_path_buf()));
    }
    let mut out = Vec::new();
    if dir.is_file() {
        out.push(dir.to_path_buf());
        return Ok(out);
    }
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries = std::fs::read_dir(&d).map_err(|e| IngestError::UnreadableSlice {
            path: d.clone(),
            reason: format!("cannot list folder: {e}"),
        })?;
        for e in entries.flatten() {
            let p = e.path();
            match e.file_type() {
                Ok(t) if t.is_dir() => stack.push(p),
                Ok(t) if t.is_file() => out.push(p),
                Ok(t) if t.is_symlink() => {
                    if p.is_file() {
                        out.push(p)
                    } else if p.is_dir() {
                        stack.push(p)
                    }
                }
                _ => {}
            }
        }
    }
    out.sort();
    Ok(out)
}

fn text(obj: &DefaultDicomObject, tag: dicom_core::Tag) -> String {
    obj.element_opt(tag)
        .ok()
        .flatten()
        .and_then(|e| e.to_str().ok())
        .map(|s| s.trim_end_matches(['\0', ' ']).trim().to_string())
        .unwrap_or_default()
}

fn floats(obj: &DefaultDicomObject, tag: dicom_core::Tag) -> Option<Vec<f64>> {
    obj.element_opt(tag).ok().flatten().and_then(|e| e.to_multi_float64().ok())
}

fn int(obj: &DefaultDicomObject, tag: dicom_core::Tag) -> Option<i64> {
    obj.element_opt(tag).ok().flatten().and_then(|e| e.to_int::<i64>().ok())
}

fn read_header(path: &Path) -> Result<SliceHeader, String> {
    let obj = OpenFileOptions::new().read_until(tags::PIXEL_DATA).open_file(path).map_err(|e| e.to_string())?;
    let ts = obj.meta().transfer_syntax().trim_end_matches(['\0', ' ']).to_string();
    let orientation = floats(&obj, tags::IMAGE_ORIENTATION_PATIENT).and_then(|v| <[f64; 6]>::try_from(v).ok());
    let position = floats(&obj, tags::IMAGE_POSITION_PATIENT).and_then(|v| <[f64; 3]>::try_from(v).ok());
    let pixel_spacing = floats(&obj, tags::PIXEL_SPACING).and_then(|v| <[f64; 2]>::try_from(v).ok());
    Ok(SliceHeader {
        path: path.to_path_buf(),
        sop_uid: text(&obj, tags::SOP_INSTANCE_UID),
        series_uid: text(&obj, tags::SERIES_INSTANCE_UID),
        modality: text(&obj, tags::MODALITY),
        image_type: text(&obj, tags::IMAGE_TYPE),
        rows: int(&obj, tags::ROWS).unwrap_or(0) as u32,
        cols: int(&obj, tags::COLUMNS).unwrap_or(0) as u32,
        pixel_spacing,
        orientation,
        position,
        transfer_syntax: ts,
        instance_number: int(&obj, tags::INSTANCE_NUMBER),
        series_description: text(&obj, tags::SERIES_DESCRIPTION),
        frames: int(&obj, tags::NUMBER_OF_FRAMES).unwrap_or(1).max(1) as u32,
    })
}

/// Orientation rounded for grouping (to about 0.001).
fn orientation_key(o: Option<[f64; 6]>) -> String {
    match o {
        Some(o) => o.iter().map(|v| format!("{:.3}", v + 0.0)).collect::<Vec<_>>().join("\\"),
        None => "none".into(),
    }
}

/// Read the headers of every file under `dir` (in parallel) and group DICOM slices into series.
pub fn scan(dir: &Path) -> Result<Scan, IngestError> {
    let files = list_files(dir)?;
    if files.is_empty() {
        return Err(IngestError::EmptyFolder(dir.to_path_buf()));
    }
    // (path, reason, damaged)
    let results: Vec<Result<SliceHeader, (PathBuf, String, bool)>> = files
        .par_iter()
        .map(|p| match looks_like_dicom(p) {
            Err(e) => Err((p.clone(), format!("cannot be read: {e}"), true)),
            Ok(Some(why)) => Err((p.clone(), why, false)),
            Ok(None) => read_header(p).map_err(|e| (p.clone(), format!("header unreadable: {e}"), true)),
        })
        .collect();
    let mut skipped = Vec::new();
    let mut damaged = Vec::new();
    let mut by_series: BTreeMap<(String, String), Vec<SliceHeader>> = BTreeMap::new();
    for r in results {
        match r {
            Ok(h) => {
                by_series.entry((h.series_uid.clone(), orientation_key(h.orientation))).or_default().push(h);
            }
            Err((p, why, bad)) => {
                if bad {
                    damaged.push((p.clone(), why.clone()));
                }
                skipped.push((p, why));
            }
        }
    }
    if by_series.is_empty() {
        return Err(IngestError::NoDicom { dir: dir.to_path_buf(), files: files.len() });
    }
    // Within one SeriesInstanceUID, the orientation group with most slices is the series; others are excluded.
    let mut largest: BTreeMap<String, usize> = BTreeMap::new();
    for ((uid, _), v) in &by_series {
        let e = largest.entry(uid.clone()).or_default();
        *e = (*e).max(v.len());
    }
    let mut series = Vec::new();
    for ((uid, _), slices) in by_series {
        // What most slices say (one damaged slice must not relabel its series).
        let modality = majority(slices.iter().map(|s| s.modality.clone()));
        let image_type = majority(slices.iter().map(|s| s.image_type.clone()));
        let series_description = majority(slices.iter().map(|s| s.series_description.clone()));
        let first = &slices[0];
        let mut excluded = None;
        if slices.len() < largest[&uid] {
            excluded = Some(format!("other orientation within series ({} slices)", slices.len()));
        }
        if image_type.to_uppercase().contains("LOCALIZER")
            || series_description.to_lowercase().contains("scout")
            || series_description.to_lowercase().contains("topogram")
        {
            excluded = Some("localizer/scout".into());
        }
        if modality != "CT" && excluded.is_none() {
            excluded = Some(format!("modality {modality}, not CT"));
        }
        if excluded.is_none() {
            if let Some(o) = first.orientation {
                let name = orientation_name(o);
                if name != "axial" {
                    excluded = Some(format!("{name}, not axial"));
                }
            }
        }
        series.push(SeriesGroup { uid, modality, description: series_description, slices, excluded });
    }
    Ok(Scan { dir: dir.to_path_buf(), files_seen: files.len(), series, skipped, damaged })
}

/// The most common value (the smallest of the most common on a tie); the default of `T` for none.
fn majority<T: Ord + Clone + Default>(values: impl Iterator<Item = T>) -> T {
    let mut counts: BTreeMap<T, usize> = BTreeMap::new();
    for v in values {
        *counts.entry(v).or_default() += 1;
    }
    let best = counts.values().copied().max().unwrap_or(0);
    counts.into_iter().find(|(_, n)| *n == best).map(|(v, _)| v).unwrap_or_default()
}

fn seen_list(scan: &Scan) -> String {
    scan.series
        .iter()
        .map(|s| {
            format!(
                "{} {} ({} slices{})",
                s.modality,
                s.uid,
                s.slices.len(),
                match &s.excluded {
                    Some(e) => format!(", {e}"),
                    None => String::new(),
                }
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// Pick the series to load: `wanted` if given, else the axial CT series with the most slices.
pub fn choose(scan: &Scan, wanted: Option<&str>) -> Result<Choice, IngestError> {
    if let Some(uid) = wanted {
        let candidates: Vec<usize> = (0..scan.series.len()).filter(|&i| scan.series[i].uid == uid).collect();
        let best = candidates.iter().copied().max_by_key(|&i| scan.series[i].slices.len()).ok_or_else(|| {
            IngestError::SeriesNotFound { uid: uid.to_string(), dir: scan.dir.clone(), seen: seen_list(scan) }
        })?;
        return Ok(Choice { index: best, reason: format!("series {uid} was asked for with --series") });
    }
    let eligible: Vec<usize> = (0..scan.series.len()).filter(|&i| scan.series[i].excluded.is_none()).collect();
    let Some(&best) = eligible.iter().max_by_key(|&&i| (scan.series[i].slices.len(), std::cmp::Reverse(i))) else {
        return Err(IngestError::NoCtSeries { dir: scan.dir.clone(), seen: seen_list(scan) });
    };
    let others = scan.series.len() - 1;
    let reason = if others == 0 {
        "the only series found".to_string()
    } else {
        format!(
            "the axial CT series with the most slices ({}) of {} series found",
            scan.series[best].slices.len(),
            scan.series.len()
        )
    };
    Ok(Choice { index: best, reason })
}

struct Sorted {
    slices: Vec<SliceHeader>,
    geometry: Geometry,
    warnings: Vec<String>,
    /// The slice normal and the median slice spacing.
    normal: Vec3,
    spacing: f64,
}

/// Two slice files hold the same slice: the same bytes, or the same pixel data, rescale and position (whatever
/// their UIDs). A file that cannot be read is not a copy of anything.
fn same_content(a: &Path, b: &Path) -> bool {
    if let (Ok(x), Ok(y)) = (std::fs::read(a), std::fs::read(b)) {
        if x == y {
            return true;
        }
    }
    let (Ok(x), Ok(y)) = (dicom_object::open_file(a), dicom_object::open_file(b)) else { return false };
    let pixels = |o: &DefaultDicomObject| o.element_opt(tags::PIXEL_DATA).ok().flatten().map(|e| e.value().clone());
    let px = pixels(&x);
    px.is_some()
        && px == pixels(&y)
        && [tags::RESCALE_SLOPE, tags::RESCALE_INTERCEPT, tags::ROWS, tags::COLUMNS, tags::BITS_ALLOCATED]
            .iter()
            .all(|&t| text(&x, t) == text(&y, t))
}

/// Sort and check the geometry of a series' slices.
fn sort_and_check(group: &SeriesGroup, strays: &str) -> Result<Sorted, IngestError> {
    let mut warnings = Vec::new();
    // The reference slice: one whose matrix and pixel spacing are what most slices have.
    let matrix = majority(group.slices.iter().map(|s| (s.rows, s.cols)));
    let spacing_key = |s: &SliceHeader| s.pixel_spacing.map(|p| [p[0].to_bits(), p[1].to_bits()]);
    let spacing = majority(group.slices.iter().filter(|s| (s.rows, s.cols) == matrix).map(spacing_key));
    let first = group
        .slices
        .iter()
        .find(|s| (s.rows, s.cols) == matrix && spacing_key(s) == spacing)
        .unwrap_or(&group.slices[0]);
    let o = first
        .orientation
        .ok_or(IngestError::MissingField { path: first.path.clone(), field: "ImageOrientationPatient" })?;
    let ps =
        first.pixel_spacing.ok_or(IngestError::MissingField { path: first.path.clone(), field: "PixelSpacing" })?;
    let r = [o[0], o[1], o[2]];
    let c = [o[3], o[4], o[5]];
    let n = cross(r, c);
    let mut slices: Vec<SliceHeader> = group.slices.clone();
    for s in &slices {
        if s.frames > 1 {
            return Err(IngestError::UnsupportedPixelFormat {
                path: s.path.clone(),
                what: format!("a multi-frame image ({} frames)", s.frames),
            });
        }
        if s.rows != first.rows || s.cols != first.cols {
            return Err(IngestError::MatrixMismatch {
                path: s.path.clone(),
                rows: s.rows,
                cols: s.cols,
                want_rows: first.rows,
                want_cols: first.cols,
                reference: first.path.clone(),
            });
        }
        let sp = s.pixel_spacing.ok_or(IngestError::MissingField { path: s.path.clone(), field: "PixelSpacing" })?;
        if !((sp[0] - ps[0]).abs() <= 1e-3 * ps[0] && (sp[1] - ps[1]).abs() <= 1e-3 * ps[1]) {
            return Err(IngestError::PixelSpacingMismatch {
                path: s.path.clone(),
                got: sp,
                want: ps,
                reference: first.path.clone(),
            });
        }
        match s.position {
            Some(p) if p.iter().all(|v| v.is_finite()) => {}
            _ => return Err(IngestError::MissingField { path: s.path.clone(), field: "ImagePositionPatient" }),
        }
    }
    if !(n.iter().all(|v| v.is_finite()) && (dot(n, n) - 1.0).abs() < 0.01) {
        return Err(IngestError::MissingField { path: first.path.clone(), field: "ImageOrientationPatient" });
    }
    let pos = |s: &SliceHeader| dot(n, s.position.expect("checked above"));
    slices.sort_by(|a, b| pos(a).total_cmp(&pos(b)).then_with(|| a.path.cmp(&b.path)));
    // Copies of one slice (judged by content, whatever their UIDs) count once; two different slices at one
    // position are an error.
    let mut kept: Vec<SliceHeader> = Vec::with_capacity(slices.len());
    let mut dup = Vec::new();
    for s in slices {
        if let Some(prev) = kept.last() {
            if (pos(&s) - pos(prev)).abs() < 1e-3 {
                if same_content(&prev.path, &s.path) {
                    dup.push(s.path.display().to_string());
                    continue;
                }
                return Err(IngestError::DuplicatePosition {
                    a: prev.path.clone(),
                    b: s.path.clone(),
                    position_mm: pos(&s),
                });
            }
        }
        kept.push(s);
    }
    let slices = kept;
    if !dup.is_empty() {
        warnings.push(format!(
            "{} duplicate cop(ies) of slices (the same content) ignored: {}",
            dup.len(),
            dup.join(", ")
        ));
    }
    if slices.len() < 3 {
        return Err(IngestError::TooFewSlices { uid: group.uid.clone(), count: slices.len() });
    }
    let d: Vec<f64> = slices.iter().map(pos).collect();
    let gaps: Vec<f64> = d.windows(2).map(|w| w[1] - w[0]).collect();
    let expected = median(&gaps).expect("at least 2 gaps");
    let off = |g: f64| {
        let dev = (g - expected).abs() / expected;
        dev.is_nan() || dev > SPACING_TOLERANCE
    };
    let anomalies: Vec<usize> = (0..gaps.len()).filter(|&k| off(gaps[k])).collect();
    // The first anomaly is the error; any others are named in it too (a slice moved away leaves a hole and a
    // gap, and only the second names it).
    let mut more = strays.to_string();
    if anomalies.len() > 1 {
        let others: Vec<String> = anomalies[1..]
            .iter()
            .take(8)
            .map(|&k| {
                format!("between {} and {} ({:.3} mm)", slices[k].path.display(), slices[k + 1].path.display(), gaps[k])
            })
            .collect();
        more.push_str(&format!("; other spacing anomalies: {}", others.join(", ")));
    }
    if let Some(&k) = anomalies.first() {
        let g = gaps[k];
        let dev = (g - expected).abs() / expected;
        {
            let missing = (g / expected).round() as usize;
            if missing >= 2 && (g / expected - missing as f64).abs() < 0.1 {
                return Err(IngestError::Gap {
                    strays: more.into(),
                    before: slices[k].path.clone(),
                    after: slices[k + 1].path.clone(),
                    index: k,
                    next: k + 1,
                    at_mm: d[k],
                    gap_mm: g,
                    expected_mm: expected,
                    missing: missing - 1,
                });
            }
            return Err(IngestError::UnevenSpacing {
                more: more.into(),
                before: slices[k].path.clone(),
                after: slices[k + 1].path.clone(),
                index: k,
                next: k + 1,
                gap_mm: g,
                expected_mm: expected,
                deviation_pct: 100.0 * dev,
            });
        }
    }
    // Tilt: positions must lie on the line through the first slice along the normal.
    let p0 = slices[0].position.expect("checked");
    let mut worst = (0.0f64, 0usize);
    for (k, s) in slices.iter().enumerate() {
        let p = s.position.expect("checked");
        let v = [p[0] - p0[0], p[1] - p0[1], p[2] - p0[2]];
        let along = dot(v, n);
        let perp = [v[0] - along * n[0], v[1] - along * n[1], v[2] - along * n[2]];
        let shear = dot(perp, perp).sqrt();
        if shear > worst.0 {
            worst = (shear, k);
        }
    }
    let min_pixel = ps[0].min(ps[1]);
    if worst.0 > 0.25 * min_pixel {
        let along = d[worst.1] - d[0];
        return Err(IngestError::Tilt {
            path: slices[worst.1].path.clone(),
            shear_mm: worst.0,
            tilt_deg: (worst.0 / along.abs().max(1e-9)).atan().to_degrees(),
        });
    }
    let mean_spacing = (d[d.len() - 1] - d[0]) / (d.len() - 1) as f64;
    let geometry = Geometry {
        dims: [first.cols as usize, first.rows as usize, slices.len()],
        spacing: [ps[1], ps[0], mean_spacing],
        origin: p0,
        axes: [r, c, n],
    };
    Ok(Sorted { slices, geometry, warnings, normal: n, spacing: expected })
}

/// Decode one slice into `out` (rows x cols HU). Returns the number of values clamped to the i16 range.
fn decode_slice(h: &SliceHeader, out: &mut [i16]) -> Result<usize, IngestError> {
    let unreadable = |reason: String| IngestError::UnreadableSlice { path: h.path.clone(), reason };
    if let Err(hint) = decodable(&h.transfer_syntax) {
        return Err(IngestError::UnsupportedTransferSyntax {
            path: h.path.clone(),
            uid: h.transfer_syntax.clone(),
            name: transfer_syntax_name(&h.transfer_syntax),
            hint,
        });
    }
    let obj = dicom_object::open_file(&h.path).map_err(|e| unreadable(e.to_string()))?;
    let rows = int(&obj, tags::ROWS).unwrap_or(0) as usize;
    let cols = int(&obj, tags::COLUMNS).unwrap_or(0) as usize;
    let bits = int(&obj, tags::BITS_ALLOCATED).unwrap_or(16) as usize;
    let spp = int(&obj, tags::SAMPLES_PER_PIXEL).unwrap_or(1);
    if spp != 1 {
        return Err(IngestError::UnsupportedPixelFormat {
            path: h.path.clone(),
            what: format!("{spp} samples per pixel (colour)"),
        });
    }
    if bits != 16 && bits != 8 {
        return Err(IngestError::UnsupportedPixelFormat {
            path: h.path.clone(),
            what: format!("BitsAllocated {bits}"),
        });
    }
    let expected = rows * cols * bits / 8;
    // Native pixel data: check the element's own length before decoding.
    if let Ok(Some(e)) = obj.element_opt(tags::PIXEL_DATA) {
        if let Ok(bytes) = e.to_bytes() {
            let native =
                !TransferSyntaxRegistry.get(&h.transfer_syntax).is_some_and(|t| t.is_encapsulated_pixel_data());
            if native && bytes.len() < expected {
                return Err(IngestError::PixelDataShort { path: h.path.clone(), got: bytes.len(), expected });
            }
        }
    } else {
        return Err(unreadable("no PixelData element".into()));
    }
    let decoded = obj.decode_pixel_data().map_err(|e| unreadable(format!("pixel data cannot be decoded: {e}")))?;
    let data = decoded.data();
    if data.len() < expected {
        return Err(IngestError::PixelDataShort { path: h.path.clone(), got: data.len(), expected });
    }
    if out.len() != rows * cols {
        return Err(IngestError::MatrixMismatch {
            path: h.path.clone(),
            rows: rows as u32,
            cols: cols as u32,
            want_rows: h.rows,
            want_cols: h.cols,
            reference: h.path.clone(),
        });
    }
    let signed = decoded.pixel_representation() == dicom_pixeldata::PixelRepresentation::Signed;
    let stored = decoded.bits_stored() as u32;
    let slope = floats(&obj, tags::RESCALE_SLOPE).and_then(|v| v.first().copied()).unwrap_or(1.0);
    let intercept = floats(&obj, tags::RESCALE_INTERCEPT).and_then(|v| v.first().copied()).unwrap_or(0.0);
    let mut clamped = 0usize;
    let to_hu = |raw: f64, clamped: &mut usize| -> i16 {
        let hu = (slope * raw + intercept).round();
        if hu < i16::MIN as f64 || hu > i16::MAX as f64 {
            *clamped += 1;
        }
        hu.clamp(i16::MIN as f64, i16::MAX as f64) as i16
    };
    if bits == 16 {
        let shift = 16 - stored.clamp(1, 16);
        for (o, c) in out.iter_mut().zip(data.chunks_exact(2)) {
            let u = u16::from_le_bytes([c[0], c[1]]);
            let raw = if signed { (((u << shift) as i16) >> shift) as f64 } else { (u & (u16::MAX >> shift)) as f64 };
            *o = to_hu(raw, &mut clamped);
        }
    } else {
        for (o, &b) in out.iter_mut().zip(data) {
            let raw = if signed { b as i8 as f64 } else { b as f64 };
            *o = to_hu(raw, &mut clamped);
        }
    }
    Ok(clamped)
}

fn study_meta(h: &SliceHeader, slices: usize) -> StudyMeta {
    let Ok(obj) = OpenFileOptions::new().read_until(tags::PIXEL_DATA).open_file(&h.path) else {
        return StudyMeta::default();
    };
    StudyMeta {
        patient_name: text(&obj, tags::PATIENT_NAME),
        patient_id: text(&obj, tags::PATIENT_ID),
        patient_sex: text(&obj, tags::PATIENT_SEX),
        patient_age: text(&obj, tags::PATIENT_AGE),
        patient_position: text(&obj, tags::PATIENT_POSITION),
        study_date: text(&obj, tags::STUDY_DATE),
        study_description: text(&obj, tags::STUDY_DESCRIPTION),
        study_uid: text(&obj, tags::STUDY_INSTANCE_UID),
        series_uid: h.series_uid.clone(),
        series_description: h.series_description.clone(),
        modality: h.modality.clone(),
        manufacturer: text(&obj, tags::MANUFACTURER),
        model: text(&obj, tags::MANUFACTURER_MODEL_NAME),
        kvp: text(&obj, tags::KVP),
        convolution_kernel: text(&obj, tags::CONVOLUTION_KERNEL),
        slice_thickness_mm: floats(&obj, tags::SLICE_THICKNESS).and_then(|v| v.first().copied()),
        transfer_syntax: h.transfer_syntax.clone(),
        transfer_syntax_name: transfer_syntax_name(&h.transfer_syntax),
        slices,
    }
}

/// The chosen series, sorted and checked, ready to decode (see [`check_series`]).
#[derive(Debug, Clone)]
pub struct CheckedSeries {
    /// The slices in position order.
    pub slices: Vec<SliceHeader>,
    pub geometry: Geometry,
    pub warnings: Vec<String>,
}

/// Everything [`assemble_with`] checks before decoding: damaged files, the series' geometry, slices lost at
/// either end. Every refusal names the file it refuses.
pub fn check_series(scan: &Scan, choice: &Choice, config: &IngestConfig) -> Result<CheckedSeries, IngestError> {
    let group = &scan.series[choice.index];
    let mut loud = Vec::new();
    // Damaged files: DICOM whose header cannot be read, or files that cannot be read at all.
    for (p, why) in &scan.damaged {
        if !config.skip_damaged {
            return Err(IngestError::DamagedFile { path: p.clone(), reason: why.clone() });
        }
        loud.push(format!("DAMAGED FILE SKIPPED (--skip-damaged): {}: {why}", p.display()));
    }
    // Files without the DICOM marker that still hold the series' UID: slices that lost their preamble.
    let uid = group.uid.as_bytes();
    for (p, why) in &scan.skipped {
        if uid.len() < 8 || scan.damaged.iter().any(|(d, _)| d == p) {
            continue;
        }
        // A text file that names the series (a pull record, a list of UIDs) is no slice: DICOM's binary tags and
        // lengths always hold NUL bytes, text never does.
        let holds_uid = std::fs::metadata(p).is_ok_and(|m| m.len() <= 1 << 26)
            && std::fs::read(p).is_ok_and(|b| b.contains(&0) && b.windows(uid.len()).any(|w| w == uid));
        if holds_uid {
            let reason = format!("{why}, yet it holds series {}'s SeriesInstanceUID: a damaged slice", group.uid);
            if !config.skip_damaged {
                return Err(IngestError::DamagedFile { path: p.clone(), reason });
            }
            loud.push(format!("DAMAGED FILE SKIPPED (--skip-damaged): {}: {reason}", p.display()));
        }
    }
    // Files that may be missing slices, named in a gap error: every file skipped, and every file of a stray one-
    // or two-slice series (a damaged UID or orientation puts a slice into a series of its own).
    let tiny: Vec<&SliceHeader> = scan
        .series
        .iter()
        .enumerate()
        .filter(|(i, s)| *i != choice.index && s.slices.len() <= 2)
        .flat_map(|(_, s)| s.slices.iter())
        .collect();
    let mut note: Vec<String> = scan.skipped.iter().map(|(p, w)| format!("{} ({w})", p.display())).collect();
    note.extend(tiny.iter().map(|h| format!("{} (in series {:?})", h.path.display(), h.series_uid)));
    let note = if note.is_empty() {
        String::new()
    } else {
        format!("; files that may be the missing slices: {}", note.join(", "))
    };
    // Of those, the ones with the series' matrix are candidates for a slice lost beyond either end.
    let matrix = majority(group.slices.iter().map(|h| (h.rows, h.cols)));
    let strays: Vec<&SliceHeader> = tiny.into_iter().filter(|h| (h.rows, h.cols) == matrix).collect();
    let Sorted { slices, geometry, mut warnings, normal, spacing } = sort_and_check(group, &note)?;
    // A stray slice one spacing beyond either end: the series lost its first or last slice to damage.
    let d0 = dot(normal, slices[0].position.expect("checked"));
    let d1 = dot(normal, slices[slices.len() - 1].position.expect("checked"));
    for h in &strays {
        let Some(p) = h.position else { continue };
        let d = dot(normal, p);
        let end = if (d - (d0 - spacing)).abs() < 0.05 * spacing {
            "first"
        } else if (d - (d1 + spacing)).abs() < 0.05 * spacing {
            "last"
        } else {
            continue;
        };
        if !config.skip_damaged {
            return Err(IngestError::LostEndSlice {
                path: h.path.clone(),
                end,
                uid: group.uid.clone(),
                other_uid: h.series_uid.clone(),
                position_mm: d,
            });
        }
        loud.push(format!(
            "DAMAGED FILE SKIPPED (--skip-damaged): {} lies one spacing beyond the {end} slice of the series but \
             has SeriesInstanceUID {:?}: the volume does not cover it",
            h.path.display(),
            h.series_uid
        ));
    }
    warnings.extend(skipped_summary(scan));
    loud.extend(warnings);
    Ok(CheckedSeries { slices, geometry, warnings: loud })
}

/// Most file names a [`skipped_summary`] line lists.
const SKIPPED_NAMES_LISTED: usize = 6;

/// The skipped files that are not damaged, one line per reason: how many, and their names relative to the scanned
/// folder (the first [`SKIPPED_NAMES_LISTED`], then how many more), e.g. "skipped 3 files in DIR: not a DICOM
/// Part-10 file (no DICM marker): reference/ribs.json, reference/ribs.nii.gz, reference/ribs.png". Reasons in order
/// of first appearance. (One line per file buried a study's real warnings under notes about the files beside it.)
fn skipped_summary(scan: &Scan) -> Vec<String> {
    let mut by_reason: Vec<(&str, Vec<String>)> = Vec::new();
    for (p, why) in &scan.skipped {
        if scan.damaged.iter().any(|(d, _)| d == p) {
            continue;
        }
        let name = p.strip_prefix(&scan.dir).unwrap_or(p).display().to_string();
        match by_reason.iter_mut().find(|(w, _)| *w == why.as_str()) {
            Some((_, names)) => names.push(name),
            None => by_reason.push((why.as_str(), vec![name])),
        }
    }
    by_reason
        .into_iter()
        .map(|(why, names)| {
            let n = names.len();
            let mut list = names[..n.min(SKIPPED_NAMES_LISTED)].join(", ");
            if n > SKIPPED_NAMES_LISTED {
                list.push_str(&format!(" and {} more", n - SKIPPED_NAMES_LISTED));
            }
            let files = if n == 1 { "1 file".to_string() } else { format!("{n} files") };
            format!("skipped {files} in {}: {why}: {list}", scan.dir.display())
        })
        .collect()
}

/// Decode one slice file of a checked series into HU (rows x cols); for tools and tests.
pub fn decode_file(h: &SliceHeader) -> Result<Vec<i16>, IngestError> {
    let mut out = vec![0i16; h.rows as usize * h.cols as usize];
    decode_slice(h, &mut out)?;
    Ok(out)
}

/// [`assemble_with`] with the default configuration.
pub fn assemble(scan: &Scan, choice: &Choice, progress: &indicatif::ProgressBar) -> Result<Ingested, IngestError> {
    assemble_with(scan, choice, &IngestConfig::default(), progress)
}

/// Sort, check and decode the chosen series into a volume.
pub fn assemble_with(
    scan: &Scan,
    choice: &Choice,
    config: &IngestConfig,
    progress: &indicatif::ProgressBar,
) -> Result<Ingested, IngestError> {
    let group = &scan.series[choice.index];
    let CheckedSeries { slices, geometry, mut warnings } = check_series(scan, choice, config)?;
    let [ni, nj, nk] = geometry.dims;
    let mut hu = Array3::<i16>::zeros((nk, nj, ni));
    progress.set_length(nk as u64);
    progress.set_message("decoding slices");
    let clamped: Result<Vec<usize>, IngestError> = hu
        .as_slice_mut()
        .expect("a fresh array is contiguous")
        .par_chunks_mut(ni * nj)
        .zip(slices.par_iter())
        .map(|(out, h)| {
            let c = decode_slice(h, out);
            progress.inc(1);
            c
        })
        .collect();
    let clamped: usize = clamped?.iter().sum();
    if clamped > 0 {
        warnings.push(format!("{clamped} voxel(s) outside the int16 range were clamped"));
    }
    let st = slices.iter().any(|s| s.instance_number.is_some());
    if st {
        // Note disagreement between InstanceNumber order and position order (informational only).
        let inst: Vec<i64> = slices.iter().filter_map(|s| s.instance_number).collect();
        let increasing = inst.windows(2).all(|w| w[0] < w[1]);
        let decreasing = inst.windows(2).all(|w| w[0] > w[1]);
        if !increasing && !decreasing {
            warnings.push("InstanceNumber order does not follow slice position; slices were sorted by position".into());
        }
    }
    let mut series_seen = vec![group.info()];
    for (i, s) in scan.series.iter().enumerate() {
        if i != choice.index {
            series_seen.push(s.info());
            // A small series is named by its files too (a damaged slice may have made it).
            let files = if s.slices.len() <= 3 {
                let names: Vec<String> = s.slices.iter().map(|h| h.path.display().to_string()).collect();
                format!(": {}", names.join(", "))
            } else {
                String::new()
            };
            warnings.push(format!(
                "also found series {:?} ({:?} {:?}, {} slices{}), not used{files}",
                s.uid,
                s.modality,
                s.description,
                s.slices.len(),
                s.excluded.as_ref().map(|e| format!(", {e}")).unwrap_or_default()
            ));
        }
    }
    let meta = study_meta(&slices[0], slices.len());
    Ok(Ingested { volume: Volume { geometry, hu }, meta, series_seen, choice_reason: choice.reason.clone(), warnings })
}

/// Scan, choose and assemble in one call (for tests and tools; the pipeline runner caches the result).
pub fn ingest_dir(
    dir: &Path,
    config: &IngestConfig,
    progress: &indicatif::ProgressBar,
) -> Result<Ingested, IngestError> {
    let scan = scan(dir)?;
    let choice = choose(&scan, config.series.as_deref())?;
    assemble_with(&scan, &choice, config, progress)
}

/// Load the automatically chosen series under `dir` as a volume, quietly.
pub fn load_dir(dir: &Path) -> Result<Volume, IngestError> {
    Ok(ingest_dir(dir, &IngestConfig::default(), &indicatif::ProgressBar::hidden())?.volume)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skipped_files_are_summarised_per_reason_with_names_relative_to_the_folder() {
        let dir = PathBuf::from("/data/study");
        let not_dicom = "not a DICOM Part-10 file (no DICM marker)".to_string();
        let mut skipped: Vec<(PathBuf, String)> =
            (0..8).map(|i| (dir.join(format!("reference/f{i}.png")), not_dicom.clone())).collect();
        skipped.insert(1, (dir.join("empty.dcm"), "empty file".into()));
        skipped.push((dir.join("broken.dcm"), "unreadable header".into()));
        let damaged = vec![(dir.join("broken.dcm"), "unreadable header".into())];
        let scan = Scan { dir: dir.clone(), files_seen: 10, series: vec![], skipped, damaged };
        let lines = skipped_summary(&scan);
        assert_eq!(
            lines,
            vec![
                "skipped 8 files in /data/study: not a DICOM Part-10 file (no DICM marker): reference/f0.png, \
                 reference/f1.png, reference/f2.png, reference/f3.png, reference/f4.png, reference/f5.png and 2 more"
                    .to_string(),
                "skipped 1 file in /data/study: empty file: empty.dcm".to_string(),
            ],
            "damaged files are reported loudly elsewhere, not here"
        );
    }

    #[test]
    fn orientation_names() {
        assert_eq!(orientation_name([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]), "axial");
        assert_eq!(orientation_name([1.0, 0.0, 0.0, 0.0, 0.0, -1.0]), "coronal");
        assert_eq!(orientation_name([0.0, 1.0, 0.0, 0.0, 0.0, -1.0]), "sagittal");
        let s = std::f64::consts::FRAC_1_SQRT_2;
        assert_eq!(orientation_name([1.0, 0.0, 0.0, 0.0, s, s]), "oblique");
    }

    #[test]
    fn transfer_syntax_support() {
        assert!(decodable("1.2.840.10008.1.2.1").is_ok());
        assert!(decodable("1.2.840.10008.1.2.4.70").is_ok());
        assert!(decodable("1.2.840.10008.1.2.4.90").is_ok());
        assert!(decodable("1.2.840.10008.1.2.5").is_ok());
        assert!(decodable("1.2.3.4.5.6.7").is_err());
    }
}
