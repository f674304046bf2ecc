//! Test support: tiny DICOM fixtures built by the tests themselves, the shared real data, and running the binary.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use dicom_core::value::{PixelFragmentSequence, Value};
use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};

/// The shared real CT folder, or `None` (with a SKIPPED line on stderr) when this clone has no `../shared`.
pub fn shared_ct(name: &str) -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ct").join(name);
    if p.is_dir() {
        Some(p)
    } else {
        eprintln!(
            "SKIPPED: ../shared/data/ct/{name} not found (a fresh clone without the shared data); CI runs this test"
        );
        None
    }
}

/// Run the `portplan` binary.
pub fn portplan(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_portplan")).args(args).env_remove("CI").output().expect("run portplan")
}

/// stdout + stderr as text.
pub fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// One synthetic CT slice.
#[derive(Debug, Clone)]
pub struct SliceSpec {
    pub series_uid: String,
    pub sop_uid: String,
    pub modality: String,
    pub rows: u16,
    pub cols: u16,
    /// [row spacing, column spacing].
    pub pixel_spacing: [f64; 2],
    pub orientation: [f64; 6],
    pub position: [f64; 3],
    pub instance: i32,
    /// Stored values (signed), rows x cols, row-major.
    pub pixels: Vec<i16>,
    pub slope: f64,
    pub intercept: f64,
    pub image_type: String,
    /// Override the PixelData bytes (for short data).
    pub pixel_bytes: Option<Vec<u8>>,
    /// Write as encapsulated with this transfer syntax (the fragment is junk).
    pub encapsulated_ts: Option<String>,
}

/// Stored value at (row, col, slice) used by [`series`]: a pattern that identifies every voxel.
pub fn pattern(r: usize, c: usize, k: usize) -> i16 {
    ((r * 7 + c * 3 + k * 11) % 400) as i16 - 100
}

/// A regular axial series of `n` slices, `spacing` mm apart, shuffled instance numbers.
pub fn series(n: usize, spacing: f64, rows: u16, cols: u16) -> Vec<SliceSpec> {
    (0..n)
        .map(|k| SliceSpec {
            series_uid: "1.2.826.0.1.3680043.8.498.1".into(),
            sop_uid: format!("1.2.826.0.1.3680043.8.498.1.{k}"),
            modality: "CT".into(),
            rows,
            cols,
            pixel_spacing: [0.8, 0.7],
            orientation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            position: [-50.0, -40.0, 100.0 - spacing * k as f64],
            instance: (k * 7 % n) as i32 + 1,
            pixels: (0..rows as usize * cols as usize)
                .map(|p| pattern(p / cols as usize, p % cols as usize, k))
                .collect(),
            slope: 2.0,
            intercept: -1024.0,
            image_type: "ORIGINAL\\PRIMARY\\AXIAL".into(),
            pixel_bytes: None,
            encapsulated_ts: None,
        })
        .collect()
}

fn ds(v: f64) -> String {
    format!("{v}")
}

/// Write one slice as a DICOM Part-10 file.
pub fn write_slice(path: &Path, s: &SliceSpec) {
    let mut obj = InMemDicomObject::new_empty();
    let put_str = |obj: &mut InMemDicomObject, tag, vr, v: &str| {
        obj.put(DataElement::new(tag, vr, PrimitiveValue::from(v)));
    };
    put_str(&mut obj, tags::SOP_CLASS_UID, VR::UI, uids::CT_IMAGE_STORAGE);
    put_str(&mut obj, tags::SOP_INSTANCE_UID, VR::UI, &s.sop_uid);
    put_str(&mut obj, tags::STUDY_INSTANCE_UID, VR::UI, "1.2.826.0.1.3680043.8.498.9");
    put_str(&mut obj, tags::SERIES_INSTANCE_UID, VR::UI, &s.series_uid);
    put_str(&mut obj, tags::MODALITY, VR::CS, &s.modality);
    put_str(&mut obj, tags::IMAGE_TYPE, VR::CS, &s.image_type);
    put_str(&mut obj, tags::PATIENT_NAME, VR::PN, "TEST^FIXTURE");
    put_str(&mut obj, tags::SERIES_DESCRIPTION, VR::LO, "fixture");
    put_str(&mut obj, tags::INSTANCE_NUMBER, VR::IS, &s.instance.to_string());
    put_str(&mut obj, tags::PIXEL_SPACING, VR::DS, &format!("{}\\{}", ds(s.pixel_spacing[0]), ds(s.pixel_spacing[1])));
    put_str(&mut obj, tags::IMAGE_ORIENTATION_PATIENT, VR::DS, &s.orientation.map(ds).join("\\"));
    put_str(&mut obj, tags::IMAGE_POSITION_PATIENT, VR::DS, &s.position.map(ds).join("\\"));
    put_str(&mut obj, tags::RESCALE_SLOPE, VR::DS, &ds(s.slope));
    put_str(&mut obj, tags::RESCALE_INTERCEPT, VR::DS, &ds(s.intercept));
    put_str(&mut obj, tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2");
    obj.put(DataElement::new(tags::ROWS, VR::US, PrimitiveValue::from(s.rows)));
    obj.put(DataElement::new(tags::COLUMNS, VR::US, PrimitiveValue::from(s.cols)));
    obj.put(DataElement::new(tags::SAMPLES_PER_PIXEL, VR::US, PrimitiveValue::from(1u16)));
    obj.put(DataElement::new(tags::BITS_ALLOCATED, VR::US, PrimitiveValue::from(16u16)));
    obj.put(DataElement::new(tags::BITS_STORED, VR::US, PrimitiveValue::from(16u16)));
    obj.put(DataElement::new(tags::HIGH_BIT, VR::US, PrimitiveValue::from(15u16)));
    obj.put(DataElement::new(tags::PIXEL_REPRESENTATION, VR::US, PrimitiveValue::from(1u16)));
    let ts = s.encapsulated_ts.clone().unwrap_or_else(|| uids::EXPLICIT_VR_LITTLE_ENDIAN.to_string());
    if s.encapsulated_ts.is_some() {
        let seq = PixelFragmentSequence::new(Vec::<u32>::new(), vec![vec![0u8; 64]]);
        obj.put(DataElement::new(tags::PIXEL_DATA, VR::OB, Value::from(seq)));
    } else {
        let bytes = s.pixel_bytes.clone().unwrap_or_else(|| s.pixels.iter().flat_map(|v| v.to_le_bytes()).collect());
        obj.put(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::from(bytes)));
    }
    let file = obj
        .with_meta(
            FileMetaTableBuilder::new()
                .transfer_syntax(ts)
                .media_storage_sop_class_uid(uids::CT_IMAGE_STORAGE)
                .media_storage_sop_instance_uid(s.sop_uid.clone()),
        )
        .expect("meta");
    file.write_to_file(path).expect("write fixture slice");
}

/// Write every slice of `specs` into `dir` as `s<k>` files (no extension).
pub fn write_series(dir: &Path, specs: &[SliceSpec]) {
    std::fs::create_dir_all(dir).unwrap();
    for (k, s) in specs.iter().enumerate() {
        write_slice(&dir.join(format!("s{k:03}")), s);
    }
}

/// Names in `dir` (empty when it does not exist).
pub fn entries(dir: &Path) -> Vec<String> {
    match std::fs::read_dir(dir) {
        Ok(r) => r.flatten().map(|e| e.file_name().to_string_lossy().to_string()).collect(),
        Err(_) => vec![],
    }
}
