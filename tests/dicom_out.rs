//! The DICOM outputs (`OUT/dicom/`): report.dcm (Encapsulated PDF), seg.dcm (Segmentation), sc/*.dcm (Secondary
//! Capture), checked by independent readers:
//! - dciodvfy (Debian `dicom3tools`) reports no error on any object;
//! - dcmtk's `dcm2pdf` (Debian `dcmtk`) gives back report.pdf byte for byte;
//! - highdicom (PyPI, in a venv the test makes under target/) reads seg.dcm back equal to labels.nii.gz voxel for
//!   voxel, segment by segment, with the rib numbers in the segment labels;
//! - `--anonymise` leaves neither the patient's name nor ID nor the CT's UIDs in any byte of any output.
//!
//! Each tool missing outside CI makes its check say SKIPPED; under CI (which installs them) a missing tool fails.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use dicom_dictionary_std::tags;
use dicom_object::open_file;

/// The CABG procedure file (`run` needs one).
const CABG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/cabg.toml");

fn missing(tool: &str, what: &str) -> bool {
    if Command::new("sh")
        .arg("-c")
        .arg(format!("command -v {tool}"))
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
    {
        return false;
    }
    if std::env::var_os("CI").is_some() {
        panic!("{tool} is needed under CI ({what})");
    }
    eprintln!("SKIPPED: {tool} not found ({what})");
    true
}

/// The .dcm files under OUT/dicom.
fn outputs(out: &Path) -> Vec<PathBuf> {
    let d = out.join("dicom");
    let mut v = vec![d.join("report.dcm"), d.join("seg.dcm")];
    let mut sc: Vec<PathBuf> = std::fs::read_dir(d.join("sc")).unwrap().flatten().map(|e| e.path()).collect();
    sc.sort();
    v.extend(sc);
    v
}

fn s(obj: &dicom_object::DefaultDicomObject, tag: dicom_core::Tag) -> String {
    obj.element(tag).unwrap().to_str().unwrap().trim_end_matches(['\0', ' ']).to_string()
}

/// dciodvfy on every output: no line with "Error".
fn validate(files: &[PathBuf]) {
    if missing("dciodvfy", "apt-get install dicom3tools") {
        return;
    }
    for f in files {
        let o = Command::new("dciodvfy").arg(f).output().unwrap();
        let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        let errors: Vec<&str> = text.lines().filter(|l| l.starts_with("Error")).collect();
        assert!(errors.is_empty(), "dciodvfy {}: {} error(s):\n{text}", f.display(), errors.len());
        eprintln!(
            "dciodvfy {}: no errors ({} warning(s))",
            f.display(),
            text.lines().filter(|l| l.starts_with("Warning")).count()
        );
    }
}

/// dcm2pdf recovers the PDF byte for byte.
fn pdf_round_trip(out: &Path, tmp: &Path) {
    if missing("dcm2pdf", "apt-get install dcmtk") {
        return;
    }
    let back = tmp.join("back.pdf");
    let o = Command::new("dcm2pdf").arg(out.join("dicom/report.dcm")).arg(&back).output().unwrap();
    assert!(o.status.success(), "dcm2pdf: {}", String::from_utf8_lossy(&o.stderr));
    let a = std::fs::read(out.join("report/report.pdf")).unwrap();
    let b = std::fs::read(&back).unwrap();
    assert_eq!(a.len(), b.len(), "dcm2pdf gave {} bytes, report.pdf has {}", b.len(), a.len());
    assert!(a == b, "dcm2pdf's PDF differs from report.pdf");
}

/// Study, series, SOP classes, references: the structure every output shares.
fn check_structure(src: &Path, out: &Path, files: &[PathBuf]) {
    let ct_file = std::fs::read_dir(src).unwrap().flatten().map(|e| e.path()).find(|p| p.is_file()).unwrap();
    let ct = open_file(&ct_file).unwrap();
    let study = s(&ct, tags::STUDY_INSTANCE_UID);
    let ct_series = s(&ct, tags::SERIES_INSTANCE_UID);
    let ct_sops: std::collections::BTreeSet<String> = std::fs::read_dir(src)
        .unwrap()
        .flatten()
        .filter_map(|e| dicom_object::OpenFileOptions::new().read_until(tags::PIXEL_DATA).open_file(e.path()).ok())
        .map(|o| s(&o, tags::SOP_INSTANCE_UID))
        .collect();
    let mut series = std::collections::BTreeSet::new();
    let mut sc_series = std::collections::BTreeSet::new();
    for f in files {
        let o = open_file(f).unwrap();
        assert_eq!(s(&o, tags::STUDY_INSTANCE_UID), study, "{}", f.display());
        let class = s(&o, tags::SOP_CLASS_UID);
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        let se = s(&o, tags::SERIES_INSTANCE_UID);
        assert_ne!(se, ct_series);
        match name.as_str() {
            "report.dcm" => {
                assert_eq!(class, "1.2.840.10008.5.1.4.1.1.104.1");
                assert_eq!(s(&o, tags::MODALITY), "DOC");
                series.insert(se);
            }
            "seg.dcm" => {
                assert_eq!(class, "1.2.840.10008.5.1.4.1.1.66.4");
                assert_eq!(s(&o, tags::SEGMENTATION_TYPE), "BINARY");
                let frames = o.element(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE).unwrap().items().unwrap();
                assert_eq!(frames.len() as u32, o.element(tags::NUMBER_OF_FRAMES).unwrap().to_int::<u32>().unwrap());
                for fr in frames {
                    let der = &fr.element(tags::DERIVATION_IMAGE_SEQUENCE).unwrap().items().unwrap()[0];
                    let srcimg = &der.element(tags::SOURCE_IMAGE_SEQUENCE).unwrap().items().unwrap()[0];
                    let sop = srcimg.element(tags::REFERENCED_SOP_INSTANCE_UID).unwrap().to_str().unwrap();
                    assert!(ct_sops.contains(sop.trim_end_matches('\0')), "frame references {sop}, not a CT slice");
                    assert!(fr.element(tags::PLANE_POSITION_SEQUENCE).is_ok());
                }
                series.insert(se);
            }
            _ => {
                assert_eq!(class, "1.2.840.10008.5.1.4.1.1.7");
                sc_series.insert(se);
            }
        }
    }
    assert!(!sc_series.is_empty(), "no secondary capture written in {}", out.display());
    assert_eq!(sc_series.len(), 1, "the SC images share one series");
    series.extend(sc_series);
    assert_eq!(series.len(), 3, "PDF, SEG and SC each in a series of their own");
}

/// The synthetic phantom (200 slices with UIDs, a patient name and ID; the small abdominal example has had its UIDs
/// stripped, so nothing could reference it).
fn phantom(tmp: &Path) -> PathBuf {
    let dir = tmp.join("phantom");
    let o = common::portplan(&["phantom", "--out", dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", common::text(&o));
    dir.join("dicom")
}

#[test]
fn dicom_outputs_of_the_phantom_validate_are_deterministic_and_anonymise() {
    let tmp = tempfile::tempdir().unwrap();
    let src = phantom(tmp.path());
    let out = tmp.path().join("out");
    let o = common::portplan(&["run", src.to_str().unwrap(), "--out", out.to_str().unwrap(), "--procedure", CABG]);
    assert!(o.status.success(), "{}", common::text(&o));
    assert!(common::text(&o).contains("dicom: computed"), "{}", common::text(&o));
    let files = outputs(&out);
    check_structure(&src, &out, &files);
    validate(&files);
    pdf_round_trip(&out, tmp.path());

    // Cached: a rerun does nothing; the same inputs give the same UIDs.
    let uids = |out: &Path| -> Vec<String> {
        outputs(out).iter().map(|f| s(&open_file(f).unwrap(), tags::SOP_INSTANCE_UID)).collect()
    };
    let first = uids(&out);
    let o = common::portplan(&["run", src.to_str().unwrap(), "--out", out.to_str().unwrap(), "--procedure", CABG]);
    assert!(o.status.success() && common::text(&o).contains("dicom: up to date"), "{}", common::text(&o));
    std::fs::remove_dir_all(out.join("dicom")).unwrap();
    let o = common::portplan(&["run", src.to_str().unwrap(), "--out", out.to_str().unwrap(), "--procedure", CABG]);
    assert!(o.status.success() && common::text(&o).contains("dicom: computed"), "{}", common::text(&o));
    assert_eq!(uids(&out), first, "the same inputs must give the same UIDs");

    // --anonymise: no name or ID anywhere, other UIDs, still valid.
    let ct_file = std::fs::read_dir(&src).unwrap().flatten().map(|e| e.path()).find(|p| p.is_file()).unwrap();
    let ct = open_file(&ct_file).unwrap();
    let ids: Vec<String> =
        [s(&ct, tags::PATIENT_NAME), s(&ct, tags::PATIENT_ID)].into_iter().filter(|x| x.len() >= 3).collect();
    assert!(!ids.is_empty());
    let anon = tmp.path().join("anon");
    let o = common::portplan(&[
        "run",
        src.to_str().unwrap(),
        "--out",
        anon.to_str().unwrap(),
        "--anonymise",
        "--procedure",
        CABG,
    ]);
    assert!(o.status.success(), "{}", common::text(&o));
    let files = outputs(&anon);
    for f in &files {
        let bytes = std::fs::read(f).unwrap();
        for id in &ids {
            assert!(!bytes.windows(id.len()).any(|w| w == id.as_bytes()), "{} still holds {id:?}", f.display());
        }
        assert_eq!(s(&open_file(f).unwrap(), tags::PATIENT_IDENTITY_REMOVED), "YES");
        // The CT's UIDs are replaced (one replacement everywhere: the outputs stay one study of their own).
        assert_ne!(s(&open_file(f).unwrap(), tags::STUDY_INSTANCE_UID), s(&ct, tags::STUDY_INSTANCE_UID));
        let ct_uid = s(&ct, tags::STUDY_INSTANCE_UID);
        assert!(
            !bytes.windows(ct_uid.len()).any(|w| w == ct_uid.as_bytes()),
            "{} holds the CT's study UID",
            f.display()
        );
    }
    let anon_uids = uids(&anon);
    assert!(anon_uids.iter().all(|u| !first.contains(u)));
    validate(&files);
}

/// The highdicom venv under target/ (made once; None with SKIPPED where pip cannot run).
fn highdicom_python() -> Option<PathBuf> {
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/pyvenv-highdicom");
    let py = venv.join("bin/python");
    let ok = |py: &Path| {
        Command::new(py).args(["-c", "import highdicom, nibabel"]).output().map(|o| o.status.success()).unwrap_or(false)
    };
    if py.exists() && ok(&py) {
        return Some(py);
    }
    let made = Command::new("python3").args(["-m", "venv"]).arg(&venv).output().map(|o| o.status.success());
    if !matches!(made, Ok(true)) {
        eprintln!("SKIPPED: python3 -m venv failed: the highdicom read-back is not run");
        return None;
    }
    let pip = Command::new(&py).args(["-m", "pip", "install", "-q", "highdicom", "nibabel"]).output();
    match pip {
        Ok(o) if o.status.success() && ok(&py) => Some(py),
        Ok(o) => {
            eprintln!("SKIPPED: pip could not install highdicom: {}", String::from_utf8_lossy(&o.stderr));
            None
        }
        Err(e) => {
            eprintln!("SKIPPED: pip could not run ({e}): the highdicom read-back is not run");
            None
        }
    }
}

const READ_BACK: &str = r#"
import sys, re, json
import numpy as np, nibabel as nib, pydicom, highdicom as hd
seg_path, labels_path, ct_dir = sys.argv[1], sys.argv[2], sys.argv[3]
seg = hd.seg.segread(seg_path)
lab = np.asanyarray(nib.load(labels_path).dataobj)  # [i, j, k]
# The CT slices in volume order (k): sorted along the slice normal, as portplan's ingest does.
import os
cts = [pydicom.dcmread(os.path.join(ct_dir, f), stop_before_pixels=True) for f in sorted(os.listdir(ct_dir))]
o = np.array(cts[0].ImageOrientationPatient, dtype=float)
n = np.cross(o[:3], o[3:])
cts.sort(key=lambda d: float(np.dot(n, np.array(d.ImagePositionPatient, dtype=float))))
uids = [d.SOPInstanceUID for d in cts]
assert lab.shape[2] == len(uids), (lab.shape, len(uids))
left = {i: 91 + i for i in range(1, 13)}
right = {i: 103 + i for i in range(1, 13)}
checked = []
referenced = set(u for u in uids if u in set(x[2] for x in seg.get_source_image_uids()))
for s in seg.SegmentSequence:
    num, name = s.SegmentNumber, s.SegmentLabel
    m = re.match(r"rib (left|right) (\d+)$", name)
    if m:
        value = (left if m.group(1) == "left" else right)[int(m.group(2))]
        code = s.SegmentedPropertyTypeCodeSequence[0]
        assert code.CodingSchemeDesignator == "SCT", name
        lat = code.SegmentedPropertyTypeModifierCodeSequence[0].CodeMeaning.lower()
        assert lat == m.group(1), (name, lat)
    elif name == "sternum":
        value = 116
    elif name == "costal cartilage":
        value = 117
    else:
        continue
    want = (lab == value)  # [i, j, k]
    ks = [k for k in range(len(uids)) if want[:, :, k].any()]
    assert all(uids[k] in referenced for k in ks), name
    got = np.zeros_like(want)
    use = [k for k in range(len(uids)) if uids[k] in referenced]
    px = seg.get_pixels_by_source_instance(
        source_sop_instance_uids=[uids[k] for k in use], segment_numbers=[num], combine_segments=False,
        assert_missing_frames_are_empty=True)
    for idx, k in enumerate(use):
        got[:, :, k] = px[idx, :, :, 0].T.astype(bool)  # px is [frame, row j, col i]
    diff = int((got != want).sum())
    assert diff == 0, f"{name}: {diff} voxel(s) differ"
    checked.append((name, int(want.sum())))
print(json.dumps(checked))
"#;

/// A source stripped of its UIDs: the run goes on, with a warning and no DICOM outputs.
#[test]
fn a_source_without_uids_gets_a_warning_and_no_dicom_outputs() {
    let Some(src) = common::shared_ct("abdomen-totalseg-example") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let procedure = concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/cholecystectomy-appendectomy.toml");
    let o = common::portplan(&["run", src.to_str().unwrap(), "--out", out.to_str().unwrap(), "--procedure", procedure]);
    // This slab's abdominal set-up fails its verification (the placeholder joint limits): every file is written, the
    // DICOM stage included, and the run exits 5 (ports not recommended).
    assert_eq!(o.status.code(), Some(5), "{}", common::text(&o));
    assert!(common::text(&o).contains("has no StudyInstanceUID"), "{}", common::text(&o));
    assert!(out.join("dicom/manifest.json").exists() && !out.join("dicom/seg.dcm").exists());
    let o = common::portplan(&["push", "http://127.0.0.1:9/dicom-web", out.to_str().unwrap()]);
    assert!(!o.status.success() && common::text(&o).contains("no .dcm file to push"), "{}", common::text(&o));
}

#[test]
fn highdicom_reads_the_chest_seg_back_equal_to_the_label_map() {
    let Some(src) = common::shared_ct("chest-midrc-419639-000082") else { return };
    let Some(py) = highdicom_python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let o = common::portplan(&[
        "run",
        src.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--procedure",
        concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/cabg.toml"),
    ]);
    assert!(o.status.success(), "{}", common::text(&o));
    let script = tmp.path().join("read_back.py");
    std::fs::write(&script, READ_BACK).unwrap();
    let o = Command::new(&py)
        .arg(&script)
        .arg(out.join("dicom/seg.dcm"))
        .arg(out.join("segment/labels.nii.gz"))
        .arg(&src)
        .output()
        .unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "highdicom read-back failed:\n{text}");
    let checked: Vec<(String, u64)> = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    let ribs = checked.iter().filter(|c| c.0.starts_with("rib ")).count();
    assert!(ribs >= 20, "only {ribs} rib segments checked: {checked:?}");
    assert!(checked.iter().any(|c| c.0 == "sternum"));
    eprintln!("highdicom: {} segments equal to labels.nii.gz voxel for voxel: {checked:?}", checked.len());
    let files = outputs(&out);
    check_structure(&src, &out, &files);
    validate(&files);
}
