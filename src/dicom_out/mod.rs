//! DICOM outputs: the results as objects a PACS stores in the source CT's study.
//!
//! Pure functions from typed inputs to DICOM objects (the runner's `dicom` stage does the file I/O):
//! - [`encapsulated_pdf`]: Encapsulated PDF Storage holding `report.pdf` byte for byte;
//! - [`segmentation`]: Segmentation Storage, BINARY, one segment per numbered rib (SNOMED CT codes, laterality as a
//!   modifier), the sternum, the costal cartilage and one segment per ICS port locus; every frame references the CT
//!   slice it was derived from (DerivationImageSequence) and carries that slice's position;
//! - [`secondary_capture`]: Secondary Capture Image Storage of an overlay figure (RGB).
//!
//! Every object goes into the CT's study (StudyInstanceUID, the Patient and General Study modules copied from the
//! CT), each kind in a series of its own. UIDs are `2.25.<128-bit decimal>` from a SHA-256 over the source series,
//! the kind and a digest of the object's content, so the same inputs give the same UIDs and changed content gets new
//! ones. With `anonymise` the patient's name, ID, birth date, age and sex, the accession number, the study ID and the
//! referring physician are emptied (PS3.15 basic profile for those attributes, with the Retain UIDs option, so
//! that the objects still belong to the CT's study).

use std::path::{Path, PathBuf};

use dicom_core::value::{DataSetSequence, PrimitiveValue, Value, C};
use dicom_core::{DataElement, Tag, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::{FileDicomObject, FileMetaTableBuilder, InMemDicomObject, OpenFileOptions};
use sha2::{Digest, Sha256};

use crate::ingest::{self, IngestConfig};
use crate::labels::{self, Side};
use crate::volume::{Geometry, Vec3};

/// Format version of the DICOM stage's outputs.
pub const DICOM_FORMAT_VERSION: u32 = 1;

/// Encapsulated PDF Storage.
pub const ENCAPSULATED_PDF_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.104.1";
/// Segmentation Storage.
pub const SEGMENTATION_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.66.4";
/// Secondary Capture Image Storage.
pub const SECONDARY_CAPTURE_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.7";

/// Series numbers of the outputs (the CT's own are usually small).
pub const SERIES_NUMBER_PDF: i32 = 9901;
pub const SERIES_NUMBER_SEG: i32 = 9902;
pub const SERIES_NUMBER_SC: i32 = 9903;

/// Errors of the DICOM writers.
#[derive(Debug, thiserror::Error)]
pub enum DicomOutError {
    #[error("{path}: cannot read the source CT header: {message}")]
    Source { path: PathBuf, message: String },
    #[error("the source CT series has no slice at volume index {k} (the SEG must reference every frame's slice)")]
    MissingSlice { k: usize },
    #[error("{path}: the source CT has no {what}, which the DICOM outputs must reference")]
    NoUids { path: PathBuf, what: String },
    #[error("cannot encode {what} as DICOM: {message}")]
    Encode { what: String, message: String },
}

/// One slice of the source CT, in volume order.
#[derive(Debug, Clone)]
pub struct SourceSlice {
    pub sop_class_uid: String,
    pub sop_instance_uid: String,
    /// ImagePositionPatient, LPS mm.
    pub position: Vec3,
}

/// What the writers need from the source CT.
#[derive(Debug, Clone)]
pub struct SourceCt {
    pub series_uid: String,
    /// Patient and General Study module attributes, as read (copied into every output).
    pub patient_study: Vec<DataElement<InMemDicomObject>>,
    pub study_uid: String,
    pub study_date: String,
    pub study_time: String,
    pub frame_of_reference_uid: String,
    pub position_reference_indicator: String,
    pub orientation: [f64; 6],
    /// PixelSpacing (row spacing, column spacing), mm.
    pub pixel_spacing: [f64; 2],
    pub slice_thickness: Option<f64>,
    pub rows: u32,
    pub cols: u32,
    /// Slice k of the volume.
    pub slices: Vec<SourceSlice>,
    /// The strings that identify the patient (name, ID), for the anonymisation check.
    pub identifiers: Vec<String>,
}

/// The Patient and General Study module attributes copied from the CT.
const PATIENT_STUDY_TAGS: &[Tag] = &[
    tags::PATIENT_NAME,
    tags::PATIENT_ID,
    tags::ISSUER_OF_PATIENT_ID,
    tags::PATIENT_BIRTH_DATE,
    tags::PATIENT_SEX,
    tags::PATIENT_AGE,
    tags::STUDY_INSTANCE_UID,
    tags::STUDY_DATE,
    tags::STUDY_TIME,
    tags::REFERRING_PHYSICIAN_NAME,
    tags::STUDY_ID,
    tags::ACCESSION_NUMBER,
    tags::STUDY_DESCRIPTION,
];

/// Type 2 attributes emptied by `anonymise` (and Patient Age, type 3, removed).
const DEIDENTIFIED_TAGS: &[Tag] = &[
    tags::PATIENT_NAME,
    tags::PATIENT_ID,
    tags::PATIENT_BIRTH_DATE,
    tags::PATIENT_SEX,
    tags::REFERRING_PHYSICIAN_NAME,
    tags::STUDY_ID,
    tags::ACCESSION_NUMBER,
];

fn text(obj: &InMemDicomObject, tag: Tag) -> String {
    obj.element_opt(tag)
        .ok()
        .flatten()
        .and_then(|e| e.to_str().ok().map(|s| s.trim_end_matches(['\0', ' ']).to_string()))
        .unwrap_or_default()
}

fn floats(obj: &InMemDicomObject, tag: Tag) -> Option<Vec<f64>> {
    obj.element_opt(tag).ok().flatten().and_then(|e| e.to_multi_float64().ok())
}

/// Read the source CT's headers: the chosen series (as ingest chooses it), each volume slice's SOP instance, and the
/// Patient / General Study attributes of its first slice. `geometry` is the ingested volume's, so slice k of the
/// volume is matched to the file whose position lies at k along the normal.
pub fn read_source(dir: &Path, config: &IngestConfig, geometry: &Geometry) -> anyhow::Result<SourceCt> {
    let scan = ingest::scan(dir)?;
    let choice = ingest::choose(&scan, config.series.as_deref())?;
    let group = &scan.series[choice.index];
    let nk = geometry.dims[2];
    let mut by_k: Vec<Option<&ingest::SliceHeader>> = vec![None; nk];
    for h in &group.slices {
        let Some(p) = h.position else { continue };
        let idx = geometry.lps_to_index(p);
        let k = idx[2].round();
        if k >= 0.0 && (k as usize) < nk && (idx[2] - k).abs() < 0.25 {
            by_k[k as usize] = Some(h);
        }
    }
    let first = by_k.iter().flatten().next().copied().ok_or(DicomOutError::MissingSlice { k: 0 })?;
    let src_err = |path: &Path, message: String| DicomOutError::Source { path: path.to_path_buf(), message };
    let obj = OpenFileOptions::new()
        .read_until(tags::PIXEL_DATA)
        .open_file(&first.path)
        .map_err(|e| src_err(&first.path, e.to_string()))?;
    let sop_class = text(&obj, tags::SOP_CLASS_UID);
    let sop_class = if sop_class.is_empty() { uids::CT_IMAGE_STORAGE.to_string() } else { sop_class };
    let mut slices = Vec::with_capacity(nk);
    for (k, h) in by_k.iter().enumerate() {
        let h = h.ok_or(DicomOutError::MissingSlice { k })?;
        slices.push(SourceSlice {
            sop_class_uid: sop_class.clone(),
            sop_instance_uid: h.sop_uid.clone(),
            position: h.position.expect("filtered above"),
        });
    }
    let mut patient_study = Vec::new();
    for &t in PATIENT_STUDY_TAGS {
        if let Ok(Some(e)) = obj.element_opt(t) {
            patient_study.push(e.clone());
        }
    }
    let o = floats(&obj, tags::IMAGE_ORIENTATION_PATIENT).unwrap_or_default();
    let ps = floats(&obj, tags::PIXEL_SPACING).unwrap_or_default();
    if o.len() != 6 || ps.len() != 2 {
        return Err(src_err(&first.path, "no ImageOrientationPatient / PixelSpacing".into()).into());
    }
    let study_uid = text(&obj, tags::STUDY_INSTANCE_UID);
    let missing = if study_uid.is_empty() {
        Some("StudyInstanceUID")
    } else if group.uid.is_empty() {
        Some("SeriesInstanceUID")
    } else if slices.iter().any(|s| s.sop_instance_uid.is_empty()) {
        Some("SOPInstanceUID")
    } else {
        None
    };
    if let Some(what) = missing {
        return Err(DicomOutError::NoUids { path: first.path.clone(), what: what.into() }.into());
    }
    let identifiers: Vec<String> =
        [text(&obj, tags::PATIENT_NAME), text(&obj, tags::PATIENT_ID)].into_iter().filter(|s| s.len() >= 3).collect();
    Ok(SourceCt {
        series_uid: group.uid.clone(),
        patient_study,
        study_uid,
        study_date: text(&obj, tags::STUDY_DATE),
        study_time: text(&obj, tags::STUDY_TIME),
        frame_of_reference_uid: text(&obj, tags::FRAME_OF_REFERENCE_UID),
        position_reference_indicator: text(&obj, tags::POSITION_REFERENCE_INDICATOR),
        orientation: [o[0], o[1], o[2], o[3], o[4], o[5]],
        pixel_spacing: [ps[0], ps[1]],
        slice_thickness: floats(&obj, tags::SLICE_THICKNESS).and_then(|v| v.first().copied()),
        rows: first.rows,
        cols: first.cols,
        slices,
        identifiers,
    })
}

/// De-identification of the source's UIDs (PS3.15's basic profile, without its Retain UIDs option): the study,
/// series, frame of reference and every slice's SOP instance UID are replaced by [`uid`] of the original, the same
/// replacement everywhere, so that the outputs still form one study and reference their (equally replaced) CT
/// slices while no original UID appears in any output. An anonymised result therefore lands in a study of its own
/// on a PACS, not in the patient's; a run without `--anonymise` keeps the CT's UIDs.
pub fn replace_uids(src: &mut SourceCt) {
    let m = |u: &str| if u.is_empty() { String::new() } else { uid(&["portplan-anonymised", u]) };
    src.study_uid = m(&src.study_uid);
    src.series_uid = m(&src.series_uid);
    src.frame_of_reference_uid = m(&src.frame_of_reference_uid);
    for sl in src.slices.iter_mut() {
        sl.sop_instance_uid = m(&sl.sop_instance_uid);
    }
    let study = src.study_uid.clone();
    for e in src.patient_study.iter_mut() {
        if dicom_core::header::Header::tag(e) == tags::STUDY_INSTANCE_UID {
            *e = el_str(tags::STUDY_INSTANCE_UID, VR::UI, &study);
        }
    }
}

/// A UID under the 2.25 root (PS3.5 B.2): the decimal of 128 bits of SHA-256 over `parts`.
pub fn uid(parts: &[&str]) -> String {
    let mut h = Sha256::new();
    h.update(b"portplan dicom_out");
    for p in parts {
        h.update((p.len() as u64).to_le_bytes());
        h.update(p.as_bytes());
    }
    let d = h.finalize();
    let mut b = [0u8; 16];
    b.copy_from_slice(&d[..16]);
    format!("2.25.{}", (u128::from_be_bytes(b) >> 1).max(1))
}

/// Hex SHA-256 of bytes (the content digest UIDs are made from).
pub fn digest(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// Options every writer shares.
#[derive(Debug, Clone)]
pub struct OutputOptions {
    pub anonymise: bool,
    /// "portplan 0.1.0".
    pub software_version: String,
}

fn ds(v: f64) -> String {
    let s = format!("{v:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" || s.is_empty() {
        "0".into()
    } else {
        s.into()
    }
}

fn el_str(tag: Tag, vr: VR, v: &str) -> DataElement<InMemDicomObject> {
    if v.is_empty() {
        DataElement::new(tag, vr, PrimitiveValue::Empty)
    } else {
        DataElement::new(tag, vr, PrimitiveValue::from(v))
    }
}

fn el_strs(tag: Tag, vr: VR, v: &[String]) -> DataElement<InMemDicomObject> {
    DataElement::new(tag, vr, PrimitiveValue::Strs(C::from_vec(v.to_vec())))
}

fn el_ds(tag: Tag, v: &[f64]) -> DataElement<InMemDicomObject> {
    el_strs(tag, VR::DS, &v.iter().map(|&x| ds(x)).collect::<Vec<_>>())
}

fn el_us(tag: Tag, v: u16) -> DataElement<InMemDicomObject> {
    DataElement::new(tag, VR::US, PrimitiveValue::from(v))
}

fn el_seq(tag: Tag, items: Vec<InMemDicomObject>) -> DataElement<InMemDicomObject> {
    DataElement::new(tag, VR::SQ, Value::from(DataSetSequence::from(items)))
}

fn item(elements: Vec<DataElement<InMemDicomObject>>) -> InMemDicomObject {
    InMemDicomObject::from_element_iter(elements)
}

/// A code sequence item (value, scheme, meaning).
fn code(value: &str, scheme: &str, meaning: &str) -> InMemDicomObject {
    item(vec![
        el_str(tags::CODE_VALUE, VR::SH, value),
        el_str(tags::CODING_SCHEME_DESIGNATOR, VR::SH, scheme),
        el_str(tags::CODE_MEANING, VR::LO, meaning),
    ])
}

/// The elements every output shares: character set, SOP Common, Patient, General Study, series, equipment.
fn common(
    src: &SourceCt,
    opts: &OutputOptions,
    sop_class: &str,
    sop_instance: &str,
    modality: &str,
    series_uid: &str,
    series_number: i32,
    series_description: &str,
) -> InMemDicomObject {
    let mut obj = InMemDicomObject::new_empty();
    for e in &src.patient_study {
        obj.put(e.clone());
    }
    // Type 2 attributes of the Patient and General Study modules: present even when the CT lacks them.
    for (tag, vr) in [
        (tags::PATIENT_NAME, VR::PN),
        (tags::PATIENT_ID, VR::LO),
        (tags::PATIENT_BIRTH_DATE, VR::DA),
        (tags::PATIENT_SEX, VR::CS),
        (tags::STUDY_DATE, VR::DA),
        (tags::STUDY_TIME, VR::TM),
        (tags::REFERRING_PHYSICIAN_NAME, VR::PN),
        (tags::STUDY_ID, VR::SH),
        (tags::ACCESSION_NUMBER, VR::SH),
    ] {
        if obj.element_opt(tag).ok().flatten().is_none() {
            obj.put(DataElement::new(tag, vr, PrimitiveValue::Empty));
        }
    }
    if opts.anonymise {
        for &t in DEIDENTIFIED_TAGS {
            let vr = obj.element_opt(t).ok().flatten().map(|e| e.vr()).unwrap_or(VR::LO);
            obj.put(DataElement::new(t, vr, PrimitiveValue::Empty));
        }
        obj.remove_element(tags::PATIENT_AGE);
        obj.remove_element(tags::ISSUER_OF_PATIENT_ID);
        obj.put(el_str(tags::PATIENT_IDENTITY_REMOVED, VR::CS, "YES"));
        obj.put(el_str(
            tags::DEIDENTIFICATION_METHOD,
            VR::LO,
            "portplan --anonymise: patient identifiers removed, UIDs replaced",
        ));
    }
    obj.put(el_str(tags::STUDY_INSTANCE_UID, VR::UI, &src.study_uid));
    for e in [
        el_str(tags::SPECIFIC_CHARACTER_SET, VR::CS, "ISO_IR 192"),
        el_str(tags::SOP_CLASS_UID, VR::UI, sop_class),
        el_str(tags::SOP_INSTANCE_UID, VR::UI, sop_instance),
        el_str(tags::INSTANCE_CREATION_DATE, VR::DA, &src.study_date),
        el_str(tags::INSTANCE_CREATION_TIME, VR::TM, &src.study_time),
        el_str(tags::MODALITY, VR::CS, modality),
        el_str(tags::SERIES_INSTANCE_UID, VR::UI, series_uid),
        DataElement::new(tags::SERIES_NUMBER, VR::IS, PrimitiveValue::from(series_number.to_string())),
        el_str(tags::SERIES_DESCRIPTION, VR::LO, series_description),
        el_str(tags::SERIES_DATE, VR::DA, &src.study_date),
        el_str(tags::SERIES_TIME, VR::TM, &src.study_time),
        el_str(tags::CONTENT_DATE, VR::DA, &src.study_date),
        el_str(tags::CONTENT_TIME, VR::TM, &src.study_time),
        el_str(tags::MANUFACTURER, VR::LO, "portplan"),
        el_str(tags::INSTANCE_NUMBER, VR::IS, "1"),
    ] {
        obj.put(e);
    }
    obj
}

/// SC Equipment module (Encapsulated PDF and Secondary Capture): a workstation.
fn sc_equipment(obj: &mut InMemDicomObject, opts: &OutputOptions) {
    obj.put(el_str(tags::CONVERSION_TYPE, VR::CS, "WSD"));
    obj.put(el_str(tags::SECONDARY_CAPTURE_DEVICE_MANUFACTURER, VR::LO, "portplan"));
    obj.put(el_str(tags::SECONDARY_CAPTURE_DEVICE_SOFTWARE_VERSIONS, VR::LO, &opts.software_version));
}

/// A Part-10 file object (explicit VR little endian).
fn finish(obj: InMemDicomObject, what: &str) -> Result<FileDicomObject<InMemDicomObject>, DicomOutError> {
    obj.with_meta(
        FileMetaTableBuilder::new()
            .transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN)
            .implementation_class_uid("2.25.302611106458428426069843290785839430517")
            .implementation_version_name("PORTPLAN"),
    )
    .map_err(|e| DicomOutError::Encode { what: what.into(), message: e.to_string() })
}

/// The bytes of a Part-10 file.
pub fn to_bytes(obj: &FileDicomObject<InMemDicomObject>) -> Result<Vec<u8>, DicomOutError> {
    let mut out = Vec::new();
    obj.write_all(&mut out).map_err(|e| DicomOutError::Encode { what: "object".into(), message: e.to_string() })?;
    Ok(out)
}

/// `report.pdf` as Encapsulated PDF Storage (its own series, modality DOC). The PDF is carried byte for byte;
/// EncapsulatedDocumentLength gives its length before the pad byte an odd length needs.
pub fn encapsulated_pdf(
    src: &SourceCt,
    pdf: &[u8],
    title: &str,
    opts: &OutputOptions,
) -> Result<FileDicomObject<InMemDicomObject>, DicomOutError> {
    let d = digest(pdf);
    let anon = if opts.anonymise { "anonymised" } else { "identified" };
    let series = uid(&[&src.series_uid, "pdf-series", anon, &d]);
    let instance = uid(&[&src.series_uid, "pdf", anon, &d]);
    let mut obj = common(
        src,
        opts,
        ENCAPSULATED_PDF_STORAGE,
        &instance,
        "DOC",
        &series,
        SERIES_NUMBER_PDF,
        "portplan port plan report (PDF)",
    );
    sc_equipment(&mut obj, opts);
    let mut bytes = pdf.to_vec();
    if bytes.len() % 2 == 1 {
        bytes.push(0);
    }
    for e in [
        el_str(tags::ACQUISITION_DATE_TIME, VR::DT, &format!("{}{}", src.study_date, src.study_time)),
        el_str(tags::BURNED_IN_ANNOTATION, VR::CS, "YES"),
        el_str(tags::DOCUMENT_TITLE, VR::ST, title),
        el_seq(tags::CONCEPT_NAME_CODE_SEQUENCE, vec![]),
        el_str(tags::MIME_TYPE_OF_ENCAPSULATED_DOCUMENT, VR::LO, "application/pdf"),
        DataElement::new(tags::ENCAPSULATED_DOCUMENT_LENGTH, VR::UL, PrimitiveValue::from(pdf.len() as u32)),
        DataElement::new(tags::ENCAPSULATED_DOCUMENT, VR::OB, PrimitiveValue::from(bytes)),
    ] {
        obj.put(e);
    }
    finish(obj, "the encapsulated PDF")
}

/// An overlay figure as Secondary Capture (RGB, 8 bits), instance `number` of the SC series.
pub fn secondary_capture(
    src: &SourceCt,
    name: &str,
    number: u32,
    img: &image::RgbImage,
    series_digest: &str,
    opts: &OutputOptions,
) -> Result<FileDicomObject<InMemDicomObject>, DicomOutError> {
    let anon = if opts.anonymise { "anonymised" } else { "identified" };
    let series = uid(&[&src.series_uid, "sc-series", anon, series_digest]);
    let instance = uid(&[&src.series_uid, "sc", name, anon, &digest(img.as_raw())]);
    let mut obj = common(
        src,
        opts,
        SECONDARY_CAPTURE_STORAGE,
        &instance,
        "OT",
        &series,
        SERIES_NUMBER_SC,
        "portplan overlays (secondary capture)",
    );
    sc_equipment(&mut obj, opts);
    let mut pixels = img.as_raw().clone();
    if pixels.len() % 2 == 1 {
        pixels.push(0);
    }
    for e in [
        el_str(tags::INSTANCE_NUMBER, VR::IS, &number.to_string()),
        el_strs(tags::IMAGE_TYPE, VR::CS, &["DERIVED".into(), "SECONDARY".into()]),
        DataElement::new(tags::PATIENT_ORIENTATION, VR::CS, PrimitiveValue::Empty),
        DataElement::new(tags::LATERALITY, VR::CS, PrimitiveValue::Empty),
        el_str(tags::BURNED_IN_ANNOTATION, VR::CS, "YES"),
        el_str(tags::DERIVATION_DESCRIPTION, VR::ST, &format!("portplan report figure {name}")),
        el_us(tags::SAMPLES_PER_PIXEL, 3),
        el_str(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "RGB"),
        el_us(tags::PLANAR_CONFIGURATION, 0),
        el_us(tags::ROWS, img.height() as u16),
        el_us(tags::COLUMNS, img.width() as u16),
        el_us(tags::BITS_ALLOCATED, 8),
        el_us(tags::BITS_STORED, 8),
        el_us(tags::HIGH_BIT, 7),
        el_us(tags::PIXEL_REPRESENTATION, 0),
        el_str(tags::LOSSY_IMAGE_COMPRESSION, VR::CS, "00"),
        DataElement::new(tags::PIXEL_DATA, VR::OB, PrimitiveValue::from(pixels)),
    ] {
        obj.put(e);
    }
    finish(obj, &format!("the secondary capture {name}"))
}

/// Which voxels a segment holds.
#[derive(Debug, Clone, PartialEq)]
pub enum SegmentMask {
    /// Every voxel with this label.
    Label(u8),
    /// The voxels of `label` within `radius_mm` of `centre` (an ICS port locus: ICS region near a port).
    LabelNear { label: u8, centre: Vec3, radius_mm: f64 },
}

/// One segment of the SEG.
#[derive(Debug, Clone)]
pub struct SegmentSpec {
    pub label: String,
    pub description: String,
    /// (value, scheme, meaning).
    pub category: (String, String, String),
    pub kind: (String, String, String),
    pub modifier: Option<(String, String, String)>,
    pub mask: SegmentMask,
    /// Recommended display colour (sRGB).
    pub colour: [u8; 3],
}

/// SNOMED CT "Bone structure of <n> rib" for ribs 1-12.
pub const RIB_CODES: [(&str, &str); 12] = [
    ("48535007", "Bone structure of first rib"),
    ("78247007", "Bone structure of second rib"),
    ("25888004", "Bone structure of third rib"),
    ("25523003", "Bone structure of fourth rib"),
    ("15339008", "Bone structure of fifth rib"),
    ("59558009", "Bone structure of sixth rib"),
    ("24915002", "Bone structure of seventh rib"),
    ("5953002", "Bone structure of eighth rib"),
    ("22565002", "Bone structure of ninth rib"),
    ("77644006", "Bone structure of tenth rib"),
    ("58830002", "Bone structure of eleventh rib"),
    ("43993008", "Bone structure of twelfth rib"),
];

/// The private coding scheme for the concepts SNOMED CT has no code for here (costal cartilage as one structure,
/// an ICS port locus). Private schemes start with "99" (PS3.16 8.2).
pub const PRIVATE_SCHEME: &str = "99PORTPLAN";

fn sct(v: &str, m: &str) -> (String, String, String) {
    (v.into(), "SCT".into(), m.into())
}

/// A port the SEG marks the ICS locus of.
#[derive(Debug, Clone)]
pub struct PortLocus {
    /// "left instrument arm", ...
    pub role: String,
    pub description: String,
    pub position: Vec3,
}

/// Radius around a port's skin entry within which the ICS region is its locus, mm.
pub const PORT_LOCUS_RADIUS_MM: f64 = 30.0;

/// The segments: every numbered rib present in `labels` (left 1-12, then right 1-12), the sternum, the costal
/// cartilage, and one ICS port locus per port; segments with no voxel are left out.
pub fn segment_specs(labels: &ndarray::Array3<u8>, ports: &[PortLocus]) -> Vec<SegmentSpec> {
    let mut present = [false; 256];
    for &v in labels.iter() {
        present[v as usize] = true;
    }
    let anatomical = sct("123037004", "Anatomical Structure");
    let mut out = Vec::new();
    for side in Side::BOTH {
        for n in 1..=12u8 {
            let l = labels::rib(side, n);
            if !present[l as usize] {
                continue;
            }
            let (v, m) = RIB_CODES[n as usize - 1];
            let modifier = match side {
                Side::Left => sct("7771000", "Left"),
                Side::Right => sct("24028007", "Right"),
            };
            let hue = (n as f64 - 1.0) / 12.0;
            out.push(SegmentSpec {
                label: format!("rib {} {n}", side.name()),
                description: format!("{} rib {n} (label {l})", side.name()),
                category: anatomical.clone(),
                kind: sct(v, m),
                modifier: Some(modifier),
                mask: SegmentMask::Label(l),
                colour: hsv(hue, if side == Side::Left { 0.8 } else { 0.55 }),
            });
        }
    }
    if present[labels::STERNUM as usize] {
        out.push(SegmentSpec {
            label: "sternum".into(),
            description: format!("sternum (label {})", labels::STERNUM),
            category: anatomical.clone(),
            kind: sct("56873002", "Sternum"),
            modifier: None,
            mask: SegmentMask::Label(labels::STERNUM),
            colour: [230, 230, 200],
        });
    }
    if present[labels::COSTAL_CARTILAGE as usize] {
        out.push(SegmentSpec {
            label: "costal cartilage".into(),
            description: format!("costal cartilage, both sides (label {})", labels::COSTAL_CARTILAGE),
            category: anatomical.clone(),
            kind: ("COSTAL-CARTILAGE".into(), PRIVATE_SCHEME.into(), "Costal cartilage".into()),
            modifier: None,
            mask: SegmentMask::Label(labels::COSTAL_CARTILAGE),
            colour: [120, 200, 255],
        });
    }
    if present[labels::ICS_REGION as usize] {
        for (n, p) in ports.iter().enumerate() {
            out.push(SegmentSpec {
                label: format!("ICS port locus P{}", n + 1),
                description: format!(
                    "intercostal space within {PORT_LOCUS_RADIUS_MM} mm of port P{} ({}: {})",
                    n + 1,
                    p.role,
                    p.description
                ),
                category: anatomical.clone(),
                kind: ("ICS-PORT-LOCUS".into(), PRIVATE_SCHEME.into(), "Intercostal space port locus".into()),
                modifier: None,
                mask: SegmentMask::LabelNear {
                    label: labels::ICS_REGION,
                    centre: p.position,
                    radius_mm: PORT_LOCUS_RADIUS_MM,
                },
                colour: [255, 220, 0],
            });
        }
    }
    out
}

fn hsv(h: f64, s: f64) -> [u8; 3] {
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let (p, q, t) = (1.0 - s, 1.0 - s * f, 1.0 - s * (1.0 - f));
    let (r, g, b) = match i as i32 % 6 {
        0 => (1.0, t, p),
        1 => (q, 1.0, p),
        2 => (p, 1.0, t),
        3 => (p, q, 1.0),
        4 => (t, p, 1.0),
        _ => (1.0, p, q),
    };
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

/// sRGB to the CIELab PCS values DICOM stores (PS3.3 C.10.7.1.1), scaled to 0..65535.
fn srgb_to_dicom_lab(c: [u8; 3]) -> [u16; 3] {
    let lin = |v: u8| {
        let v = v as f64 / 255.0;
        if v <= 0.04045 {
            v / 12.92
        } else {
            ((v + 0.055) / 1.055).powf(2.4)
        }
    };
    let (r, g, b) = (lin(c[0]), lin(c[1]), lin(c[2]));
    let x = (0.4124 * r + 0.3576 * g + 0.1805 * b) / 0.95047;
    let y = 0.2126 * r + 0.7152 * g + 0.0722 * b;
    let z = (0.0193 * r + 0.1192 * g + 0.9505 * b) / 1.08883;
    let f = |t: f64| if t > 0.008856 { t.cbrt() } else { 7.787 * t + 16.0 / 116.0 };
    let l = 116.0 * f(y) - 16.0;
    let a = 500.0 * (f(x) - f(y));
    let bb = 200.0 * (f(y) - f(z));
    [
        (l / 100.0 * 65535.0).round().clamp(0.0, 65535.0) as u16,
        ((a + 128.0) / 255.0 * 65535.0).round().clamp(0.0, 65535.0) as u16,
        ((bb + 128.0) / 255.0 * 65535.0).round().clamp(0.0, 65535.0) as u16,
    ]
}

/// The mask of `seg` on slice k, row-major (rows x cols), and whether it has any voxel.
fn slice_mask(seg: &SegmentMask, labels: &ndarray::Array3<u8>, geometry: &Geometry, k: usize) -> (Vec<bool>, bool) {
    let [nk, nj, ni] = [labels.shape()[0], labels.shape()[1], labels.shape()[2]];
    debug_assert!(k < nk);
    let mut m = vec![false; nj * ni];
    let mut any = false;
    match seg {
        SegmentMask::Label(l) => {
            for j in 0..nj {
                for i in 0..ni {
                    if labels[[k, j, i]] == *l {
                        m[j * ni + i] = true;
                        any = true;
                    }
                }
            }
        }
        SegmentMask::LabelNear { label, centre, radius_mm } => {
            let c = geometry.lps_to_index(*centre);
            let s = geometry.spacing;
            let dz = (k as f64 - c[2]) * s[2];
            if dz.abs() > *radius_mm {
                return (m, false);
            }
            for j in 0..nj {
                let dy = (j as f64 - c[1]) * s[1];
                if dy.abs() > *radius_mm {
                    continue;
                }
                for i in 0..ni {
                    let dx = (i as f64 - c[0]) * s[0];
                    if labels[[k, j, i]] == *label && (dx * dx + dy * dy + dz * dz).sqrt() <= *radius_mm {
                        m[j * ni + i] = true;
                        any = true;
                    }
                }
            }
        }
    }
    (m, any)
}

/// The label map as a BINARY Segmentation: one frame per (segment, slice) where the segment has voxels, ordered by
/// segment then slice; each frame references its CT slice and carries its position.
pub fn segmentation(
    src: &SourceCt,
    labels: &ndarray::Array3<u8>,
    geometry: &Geometry,
    segments: &[SegmentSpec],
    opts: &OutputOptions,
) -> Result<FileDicomObject<InMemDicomObject>, DicomOutError> {
    let [nk, nj, ni] = [labels.shape()[0], labels.shape()[1], labels.shape()[2]];
    if nj != src.rows as usize || ni != src.cols as usize || nk != src.slices.len() {
        return Err(DicomOutError::Encode {
            what: "the segmentation".into(),
            message: format!(
                "labels {nk}x{nj}x{ni} do not match the CT ({} slices of {}x{})",
                src.slices.len(),
                src.rows,
                src.cols
            ),
        });
    }
    use rayon::prelude::*;
    // (segment number, k, packed bits) for every non-empty frame.
    let frames: Vec<(u16, usize, Vec<bool>)> = segments
        .par_iter()
        .enumerate()
        .flat_map_iter(|(s, seg)| {
            (0..nk).filter_map(move |k| {
                let (m, any) = slice_mask(&seg.mask, labels, geometry, k);
                any.then_some(((s + 1) as u16, k, m))
            })
        })
        .collect();
    let mut content = Sha256::new();
    for (s, k, m) in &frames {
        content.update(s.to_le_bytes());
        content.update((*k as u64).to_le_bytes());
        content.update(m.iter().map(|&b| b as u8).collect::<Vec<_>>());
    }
    for seg in segments {
        content.update(seg.label.as_bytes());
    }
    let d: String = content.finalize().iter().map(|b| format!("{b:02x}")).collect();
    let anon = if opts.anonymise { "anonymised" } else { "identified" };
    let series = uid(&[&src.series_uid, "seg-series", anon, &d]);
    let instance = uid(&[&src.series_uid, "seg", anon, &d]);
    let dim_org = uid(&[&src.series_uid, "seg-dimension-organisation", &d]);
    let mut obj = common(
        src,
        opts,
        SEGMENTATION_STORAGE,
        &instance,
        "SEG",
        &series,
        SERIES_NUMBER_SEG,
        "portplan ribs, sternum, cartilage, ICS port loci",
    );
    // Frame of Reference, Enhanced General Equipment.
    obj.put(el_str(tags::FRAME_OF_REFERENCE_UID, VR::UI, &src.frame_of_reference_uid));
    obj.put(el_str(tags::POSITION_REFERENCE_INDICATOR, VR::LO, &src.position_reference_indicator));
    obj.put(el_str(tags::MANUFACTURER_MODEL_NAME, VR::LO, "portplan"));
    obj.put(el_str(tags::DEVICE_SERIAL_NUMBER, VR::LO, "1"));
    obj.put(el_str(tags::SOFTWARE_VERSIONS, VR::LO, &opts.software_version));
    // Segmentation Image module.
    for e in [
        el_strs(tags::IMAGE_TYPE, VR::CS, &["DERIVED".into(), "PRIMARY".into()]),
        el_str(tags::CONTENT_LABEL, VR::CS, "PORTPLAN"),
        el_str(tags::CONTENT_DESCRIPTION, VR::LO, "ribs numbered 1-12, sternum, costal cartilage, ICS port loci"),
        DataElement::new(tags::CONTENT_CREATOR_NAME, VR::PN, PrimitiveValue::Empty),
        el_us(tags::SAMPLES_PER_PIXEL, 1),
        el_str(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2"),
        el_us(tags::PIXEL_REPRESENTATION, 0),
        el_us(tags::BITS_ALLOCATED, 1),
        el_us(tags::BITS_STORED, 1),
        el_us(tags::HIGH_BIT, 0),
        el_str(tags::LOSSY_IMAGE_COMPRESSION, VR::CS, "00"),
        el_str(tags::SEGMENTATION_TYPE, VR::CS, "BINARY"),
        el_us(tags::ROWS, nj as u16),
        el_us(tags::COLUMNS, ni as u16),
        el_str(tags::NUMBER_OF_FRAMES, VR::IS, &frames.len().to_string()),
    ] {
        obj.put(e);
    }
    let algorithm = format!("portplan {}", opts.software_version);
    let seg_items: Vec<InMemDicomObject> = segments
        .iter()
        .enumerate()
        .map(|(s, seg)| {
            let mut kind = code(&seg.kind.0, &seg.kind.1, &seg.kind.2);
            if let Some(m) = &seg.modifier {
                kind.put(el_seq(tags::SEGMENTED_PROPERTY_TYPE_MODIFIER_CODE_SEQUENCE, vec![code(&m.0, &m.1, &m.2)]));
            }
            let lab = srgb_to_dicom_lab(seg.colour);
            item(vec![
                el_us(tags::SEGMENT_NUMBER, (s + 1) as u16),
                el_str(tags::SEGMENT_LABEL, VR::LO, &seg.label),
                el_str(tags::SEGMENT_DESCRIPTION, VR::ST, &seg.description),
                el_str(tags::SEGMENT_ALGORITHM_TYPE, VR::CS, "AUTOMATIC"),
                el_str(tags::SEGMENT_ALGORITHM_NAME, VR::LO, &algorithm),
                el_seq(
                    tags::SEGMENTED_PROPERTY_CATEGORY_CODE_SEQUENCE,
                    vec![code(&seg.category.0, &seg.category.1, &seg.category.2)],
                ),
                el_seq(tags::SEGMENTED_PROPERTY_TYPE_CODE_SEQUENCE, vec![kind]),
                DataElement::new(
                    tags::RECOMMENDED_DISPLAY_CIE_LAB_VALUE,
                    VR::US,
                    PrimitiveValue::U16(C::from_vec(lab.to_vec())),
                ),
            ])
        })
        .collect();
    obj.put(el_seq(tags::SEGMENT_SEQUENCE, seg_items));
    // Multi-frame Dimension module: segment, then position.
    obj.put(el_seq(
        tags::DIMENSION_ORGANIZATION_SEQUENCE,
        vec![item(vec![el_str(tags::DIMENSION_ORGANIZATION_UID, VR::UI, &dim_org)])],
    ));
    let tag_value = |t: Tag| PrimitiveValue::Tags(C::from_vec(vec![t]));
    obj.put(el_seq(
        tags::DIMENSION_INDEX_SEQUENCE,
        vec![
            item(vec![
                el_str(tags::DIMENSION_ORGANIZATION_UID, VR::UI, &dim_org),
                DataElement::new(tags::DIMENSION_INDEX_POINTER, VR::AT, tag_value(tags::REFERENCED_SEGMENT_NUMBER)),
                DataElement::new(
                    tags::FUNCTIONAL_GROUP_POINTER,
                    VR::AT,
                    tag_value(tags::SEGMENT_IDENTIFICATION_SEQUENCE),
                ),
                el_str(tags::DIMENSION_DESCRIPTION_LABEL, VR::LO, "Segment Number"),
            ]),
            item(vec![
                el_str(tags::DIMENSION_ORGANIZATION_UID, VR::UI, &dim_org),
                DataElement::new(tags::DIMENSION_INDEX_POINTER, VR::AT, tag_value(tags::IMAGE_POSITION_PATIENT)),
                DataElement::new(tags::FUNCTIONAL_GROUP_POINTER, VR::AT, tag_value(tags::PLANE_POSITION_SEQUENCE)),
                el_str(tags::DIMENSION_DESCRIPTION_LABEL, VR::LO, "Image Position Patient"),
            ]),
        ],
    ));
    // Shared functional groups: pixel measures and orientation.
    let [rs, cs] = src.pixel_spacing;
    let mut measures = vec![el_ds(tags::PIXEL_SPACING, &[rs, cs])];
    measures.push(el_ds(tags::SLICE_THICKNESS, &[src.slice_thickness.unwrap_or(geometry.spacing[2])]));
    measures.push(el_ds(tags::SPACING_BETWEEN_SLICES, &[geometry.spacing[2]]));
    obj.put(el_seq(
        tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE,
        vec![item(vec![
            el_seq(tags::PIXEL_MEASURES_SEQUENCE, vec![item(measures)]),
            el_seq(
                tags::PLANE_ORIENTATION_SEQUENCE,
                vec![item(vec![el_ds(tags::IMAGE_ORIENTATION_PATIENT, &src.orientation)])],
            ),
        ])],
    ));
    // Per-frame functional groups.
    let per_frame: Vec<InMemDicomObject> = frames
        .iter()
        .map(|(s, k, _)| {
            let sl = &src.slices[*k];
            item(vec![
                el_seq(
                    tags::DERIVATION_IMAGE_SEQUENCE,
                    vec![item(vec![
                        el_seq(
                            tags::SOURCE_IMAGE_SEQUENCE,
                            vec![item(vec![
                                el_str(tags::REFERENCED_SOP_CLASS_UID, VR::UI, &sl.sop_class_uid),
                                el_str(tags::REFERENCED_SOP_INSTANCE_UID, VR::UI, &sl.sop_instance_uid),
                                el_seq(
                                    tags::PURPOSE_OF_REFERENCE_CODE_SEQUENCE,
                                    vec![code("121322", "DCM", "Source image for image processing operation")],
                                ),
                                // Same grid as the CT slice: a frame pixel is the slice's pixel.
                                el_str(tags::SPATIAL_LOCATIONS_PRESERVED, VR::CS, "YES"),
                            ])],
                        ),
                        el_seq(tags::DERIVATION_CODE_SEQUENCE, vec![code("113076", "DCM", "Segmentation")]),
                    ])],
                ),
                el_seq(
                    tags::FRAME_CONTENT_SEQUENCE,
                    vec![item(vec![DataElement::new(
                        tags::DIMENSION_INDEX_VALUES,
                        VR::UL,
                        PrimitiveValue::U32(C::from_vec(vec![*s as u32, *k as u32 + 1])),
                    )])],
                ),
                el_seq(
                    tags::PLANE_POSITION_SEQUENCE,
                    vec![item(vec![el_ds(tags::IMAGE_POSITION_PATIENT, &sl.position)])],
                ),
                el_seq(
                    tags::SEGMENT_IDENTIFICATION_SEQUENCE,
                    vec![item(vec![el_us(tags::REFERENCED_SEGMENT_NUMBER, *s)])],
                ),
            ])
        })
        .collect();
    obj.put(el_seq(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE, per_frame));
    // Common Instance Reference: every CT slice a frame references.
    let mut referenced: Vec<usize> = frames.iter().map(|f| f.1).collect();
    referenced.sort_unstable();
    referenced.dedup();
    obj.put(el_seq(
        tags::REFERENCED_SERIES_SEQUENCE,
        vec![item(vec![
            el_seq(
                tags::REFERENCED_INSTANCE_SEQUENCE,
                referenced
                    .iter()
                    .map(|&k| {
                        item(vec![
                            el_str(tags::REFERENCED_SOP_CLASS_UID, VR::UI, &src.slices[k].sop_class_uid),
                            el_str(tags::REFERENCED_SOP_INSTANCE_UID, VR::UI, &src.slices[k].sop_instance_uid),
                        ])
                    })
                    .collect(),
            ),
            el_str(tags::SERIES_INSTANCE_UID, VR::UI, &src.series_uid),
        ])],
    ));
    // Pixel data: the frames' bits back to back, first pixel in the lowest bit.
    let bits = frames.len() * nj * ni;
    let mut px = vec![0u8; bits.div_ceil(8)];
    let mut n = 0usize;
    for (_, _, m) in &frames {
        for &b in m {
            if b {
                px[n / 8] |= 1 << (n % 8);
            }
            n += 1;
        }
    }
    if px.len() % 2 == 1 {
        px.push(0);
    }
    obj.put(DataElement::new(tags::PIXEL_DATA, VR::OB, PrimitiveValue::from(px)));
    finish(obj, "the segmentation")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uids_are_valid_and_deterministic() {
        let a = uid(&["x", "y"]);
        assert_eq!(a, uid(&["x", "y"]));
        assert_ne!(a, uid(&["xy"]));
        assert!(a.len() <= 64 && a.starts_with("2.25."));
        assert!(a[5..].chars().all(|c| c.is_ascii_digit()) && !a[5..].starts_with('0'));
    }

    #[test]
    fn lab_of_white_is_full_lightness() {
        let w = srgb_to_dicom_lab([255, 255, 255]);
        assert!(w[0] > 65000 && (w[1] as i32 - 32896).abs() < 300 && (w[2] as i32 - 32896).abs() < 300);
    }
}
