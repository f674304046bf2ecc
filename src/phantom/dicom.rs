//! Writing a [`Phantom`] to disk: a CT Image Storage series (one Explicit VR Little Endian Part-10 file per slice)
//! plus the ground truth (`truth/ground_truth.json`) and the label map (`truth/labels.nii.gz`).
//!
//! Pixels are stored unsigned (`stored = HU + 1024`, RescaleIntercept -1024, RescaleSlope 1), so a reader that
//! forgets the modality LUT sees air at about 24, not -1000. InstanceNumber counts from the head down, so instance
//! order is the reverse of the position order (k = 0 is the most inferior slice). UIDs are `2.25.<decimal>` built
//! from a SHA-256 of the seed, so the same seed always gives the same UIDs. Every file is written to a temporary
//! name and renamed.

use std::path::{Path, PathBuf};

use dicom_core::value::{PrimitiveValue, C};
use dicom_core::{DataElement, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use super::Phantom;

/// Failure writing a phantom; each names the path involved.
#[derive(Debug, thiserror::Error)]
pub enum PhantomError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: cannot encode DICOM: {message}")]
    Dicom { path: PathBuf, message: String },
    #[error("{path}: cannot serialise the ground truth: {source}")]
    Json { path: PathBuf, source: serde_json::Error },
}

/// What [`write_series`] wrote.
#[derive(Debug, Clone)]
pub struct WrittenPhantom {
    /// `dir/dicom`.
    pub dicom_dir: PathBuf,
    /// The slice files in instance order (IMG0001.dcm is the most superior slice).
    pub files: Vec<PathBuf>,
    /// `dir/truth/ground_truth.json`.
    pub truth_json: PathBuf,
    /// `dir/truth/labels.nii.gz`.
    pub labels_nii: PathBuf,
    pub study_instance_uid: String,
    pub series_instance_uid: String,
}

/// A deterministic `2.25.<decimal>` UID from a seed and a purpose string.
pub fn uid(seed: u64, what: &str) -> String {
    let d = Sha256::digest(format!("portplan phantom/{seed}/{what}").as_bytes());
    let mut b = [0u8; 16];
    b.copy_from_slice(&d[..16]);
    // Clear the top bit so the value stays well inside the 39 digits a 2.25 UID allows, and avoid 0.
    let v = (u128::from_be_bytes(b) >> 1).max(1);
    format!("2.25.{v}")
}

/// A DICOM decimal string (at most 16 characters for the values we write).
fn ds(v: f64) -> String {
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_string()
    } else {
        s.to_string()
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> PhantomError + '_ {
    move |source| PhantomError::Io { path: path.to_path_buf(), source }
}

/// Write `bytes` to `path` through a temporary file in the same directory.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), PhantomError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

/// Write the phantom under `dir`: `dicom/IMG0001.dcm`..., `truth/ground_truth.json`, `truth/labels.nii.gz`.
pub fn write_series(phantom: &Phantom, dir: &Path) -> Result<WrittenPhantom, PhantomError> {
    let g = &phantom.volume.geometry;
    let [ni, nj, nk] = g.dims;
    let seed = phantom.truth.spec.seed;
    let dicom_dir = dir.join("dicom");
    let truth_dir = dir.join("truth");
    std::fs::create_dir_all(&dicom_dir).map_err(io_err(&dicom_dir))?;
    std::fs::create_dir_all(&truth_dir).map_err(io_err(&truth_dir))?;

    let study = uid(seed, "study");
    let series = uid(seed, "series");
    let frame = uid(seed, "frame-of-reference");
    let patient_name = format!("PHANTOM^SEED{seed}");
    let patient_id = format!("PORTPLAN-PHANTOM-{seed}");
    let description = format!("portplan synthetic thorax phantom, seed {seed}");
    let hu = phantom.volume.hu.as_slice().expect("volume arrays are in standard C order");
    let plane = ni * nj;

    let files: Vec<PathBuf> = (1..=nk).map(|inst| dicom_dir.join(format!("IMG{inst:04}.dcm"))).collect();
    // Slices of an earlier, longer series in the same directory would join this one in any reader: remove them.
    for entry in std::fs::read_dir(&dicom_dir).map_err(io_err(&dicom_dir))? {
        let path = entry.map_err(io_err(&dicom_dir))?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.starts_with("IMG") && name.ends_with(".dcm") && !files.contains(&path) {
            std::fs::remove_file(&path).map_err(io_err(&path))?;
        }
    }
    files.par_iter().enumerate().try_for_each(|(n, path)| -> Result<(), PhantomError> {
        let instance = n + 1;
        let k = nk - instance; // instance 1 is the most superior slice
        let pos = g.index_to_lps([0.0, 0.0, k as f64]);
        let sop = uid(seed, &format!("image/{instance}"));
        let pixels: Vec<u16> =
            hu[k * plane..(k + 1) * plane].iter().map(|&v| (v.clamp(-1024, 3071) as i32 + 1024) as u16).collect();
        let s = |v: &str| PrimitiveValue::from(v);
        let obj = InMemDicomObject::from_element_iter([
            DataElement::new(tags::SPECIFIC_CHARACTER_SET, VR::CS, s("ISO_IR 100")),
            DataElement::new(
                tags::IMAGE_TYPE,
                VR::CS,
                PrimitiveValue::Strs(C::from_vec(vec!["DERIVED".into(), "SECONDARY".into(), "AXIAL".into()])),
            ),
            DataElement::new(tags::SOP_CLASS_UID, VR::UI, s(uids::CT_IMAGE_STORAGE)),
            DataElement::new(tags::SOP_INSTANCE_UID, VR::UI, s(&sop)),
            DataElement::new(tags::STUDY_DATE, VR::DA, s("20260101")),
            DataElement::new(tags::SERIES_DATE, VR::DA, s("20260101")),
            DataElement::new(tags::CONTENT_DATE, VR::DA, s("20260101")),
            DataElement::new(tags::STUDY_TIME, VR::TM, s("080000")),
            DataElement::new(tags::SERIES_TIME, VR::TM, s("080000")),
            DataElement::new(tags::CONTENT_TIME, VR::TM, s("080000")),
            DataElement::new(tags::ACCESSION_NUMBER, VR::SH, PrimitiveValue::Empty),
            DataElement::new(tags::MODALITY, VR::CS, s("CT")),
            DataElement::new(tags::MANUFACTURER, VR::LO, s("portplan")),
            DataElement::new(tags::REFERRING_PHYSICIAN_NAME, VR::PN, PrimitiveValue::Empty),
            DataElement::new(tags::STUDY_DESCRIPTION, VR::LO, s("portplan phantom")),
            DataElement::new(tags::SERIES_DESCRIPTION, VR::LO, s(&description)),
            DataElement::new(tags::PATIENT_NAME, VR::PN, s(&patient_name)),
            DataElement::new(tags::PATIENT_ID, VR::LO, s(&patient_id)),
            DataElement::new(tags::PATIENT_BIRTH_DATE, VR::DA, PrimitiveValue::Empty),
            DataElement::new(tags::PATIENT_SEX, VR::CS, s("O")),
            DataElement::new(tags::BODY_PART_EXAMINED, VR::CS, s("CHEST")),
            DataElement::new(tags::SLICE_THICKNESS, VR::DS, s(&ds(g.spacing[2]))),
            DataElement::new(tags::KVP, VR::DS, s("120")),
            DataElement::new(tags::PATIENT_POSITION, VR::CS, s("HFS")),
            DataElement::new(tags::STUDY_INSTANCE_UID, VR::UI, s(&study)),
            DataElement::new(tags::SERIES_INSTANCE_UID, VR::UI, s(&series)),
            DataElement::new(tags::STUDY_ID, VR::SH, s("1")),
            DataElement::new(tags::SERIES_NUMBER, VR::IS, s("1")),
            DataElement::new(tags::INSTANCE_NUMBER, VR::IS, s(&instance.to_string())),
            DataElement::new(
                tags::IMAGE_POSITION_PATIENT,
                VR::DS,
                PrimitiveValue::Strs(C::from_vec(pos.iter().map(|&v| ds(v)).collect())),
            ),
            DataElement::new(
                tags::IMAGE_ORIENTATION_PATIENT,
                VR::DS,
                PrimitiveValue::Strs(C::from_vec(
                    [g.axes[0], g.axes[1]].iter().flat_map(|a| a.iter().map(|&v| ds(v))).collect(),
                )),
            ),
            DataElement::new(tags::FRAME_OF_REFERENCE_UID, VR::UI, s(&frame)),
            DataElement::new(tags::POSITION_REFERENCE_INDICATOR, VR::LO, PrimitiveValue::Empty),
            DataElement::new(tags::SLICE_LOCATION, VR::DS, s(&ds(pos[2]))),
            DataElement::new(tags::SAMPLES_PER_PIXEL, VR::US, PrimitiveValue::from(1u16)),
            DataElement::new(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, s("MONOCHROME2")),
            DataElement::new(tags::ROWS, VR::US, PrimitiveValue::from(nj as u16)),
            DataElement::new(tags::COLUMNS, VR::US, PrimitiveValue::from(ni as u16)),
            DataElement::new(
                tags::PIXEL_SPACING,
                VR::DS,
                PrimitiveValue::Strs(C::from_vec(vec![ds(g.spacing[1]), ds(g.spacing[0])])),
            ),
            DataElement::new(tags::BITS_ALLOCATED, VR::US, PrimitiveValue::from(16u16)),
            DataElement::new(tags::BITS_STORED, VR::US, PrimitiveValue::from(16u16)),
            DataElement::new(tags::HIGH_BIT, VR::US, PrimitiveValue::from(15u16)),
            DataElement::new(tags::PIXEL_REPRESENTATION, VR::US, PrimitiveValue::from(0u16)),
            DataElement::new(tags::WINDOW_CENTER, VR::DS, s("40")),
            DataElement::new(tags::WINDOW_WIDTH, VR::DS, s("400")),
            DataElement::new(tags::RESCALE_INTERCEPT, VR::DS, s("-1024")),
            DataElement::new(tags::RESCALE_SLOPE, VR::DS, s("1")),
            DataElement::new(tags::RESCALE_TYPE, VR::LO, s("HU")),
            DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::U16(C::from_vec(pixels))),
        ]);
        let dicom_err = |message: String| PhantomError::Dicom { path: path.clone(), message };
        let file = obj
            .with_meta(
                FileMetaTableBuilder::new()
                    .transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN)
                    .media_storage_sop_class_uid(uids::CT_IMAGE_STORAGE)
                    .media_storage_sop_instance_uid(sop.as_str()),
            )
            .map_err(|e| dicom_err(e.to_string()))?;
        let mut bytes = Vec::with_capacity(plane * 2 + 4096);
        file.write_all(&mut bytes).map_err(|e| dicom_err(e.to_string()))?;
        write_atomic(path, &bytes)
    })?;

    let truth_json = truth_dir.join("ground_truth.json");
    let json = serde_json::to_vec_pretty(&phantom.truth)
        .map_err(|source| PhantomError::Json { path: truth_json.clone(), source })?;
    write_atomic(&truth_json, &json)?;

    let labels_nii = truth_dir.join("labels.nii.gz");
    let lab = phantom.labels.as_slice().expect("label arrays are in standard C order");
    let nii = crate::nifti::encode_nii_gz(g, lab, "portplan phantom labels");
    write_atomic(&labels_nii, &nii)?;

    Ok(WrittenPhantom {
        dicom_dir,
        files,
        truth_json,
        labels_nii,
        study_instance_uid: study,
        series_instance_uid: series,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phantom_uids_are_valid_and_deterministic() {
        let a = uid(1, "series");
        assert_eq!(a, uid(1, "series"));
        assert_ne!(a, uid(2, "series"));
        assert_ne!(a, uid(1, "study"));
        assert!(a.len() <= 64);
        let digits = a.strip_prefix("2.25.").unwrap();
        assert!(digits.chars().all(|c| c.is_ascii_digit()) && !digits.starts_with('0'));
    }

    #[test]
    fn phantom_decimal_strings() {
        assert_eq!(ds(1.5), "1.5");
        assert_eq!(ds(2.0), "2");
        assert_eq!(ds(-191.25), "-191.25");
        assert_eq!(ds(-0.0), "0");
        assert_eq!(ds(0.0), "0");
        assert!(ds(-1234.5678).len() <= 16);
    }
}
