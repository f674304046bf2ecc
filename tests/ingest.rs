//! Integration tests of `portplan ingest` and `portplan info`: the real binary on fixtures the tests build, and on
//! the shared real CT series when they are present.

mod common;

use std::path::Path;

use common::*;
use portplan::pipeline::read_volume_bin;

fn out_is_clean(out: &Path) {
    assert!(!out.join("ingest").exists(), "no ingest folder may be left after a failure");
    let leftovers: Vec<String> =
        entries(out).into_iter().filter(|n| n.contains(".tmp-") || n.contains(".old-")).collect();
    assert!(leftovers.is_empty(), "temporary folders left behind: {leftovers:?}");
}

/// Run ingest on `dir`, expect failure with exit code 3 and a message containing every `needle`.
fn expect_input_error(dir: &Path, needles: &[&str]) {
    let out = tempfile::tempdir().unwrap();
    let o = portplan(&["ingest", dir.to_str().unwrap(), "--out", out.path().to_str().unwrap()]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(3), "exit code for bad input; output:\n{t}");
    assert!(!t.contains("panicked"), "must not panic:\n{t}");
    for n in needles {
        assert!(t.contains(n), "message should contain {n:?}:\n{t}");
    }
    out_is_clean(out.path());
}

#[test]
fn good_fixture_is_sorted_by_position_rescaled_and_written_as_aligned_nifti() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("dicom");
    let specs = series(6, 1.25, 12, 10);
    write_series(&dir, &specs);
    std::fs::write(dir.join("notes.txt"), "not dicom").unwrap();
    std::fs::write(dir.join("empty.dcm"), b"").unwrap();
    let out = tmp.path().join("out");
    let o = portplan(&["ingest", dir.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("notes.txt") && t.contains("empty.dcm"), "skipped files are named in warnings:\n{t}");
    let v = read_volume_bin(&out.join("ingest/volume.bin")).unwrap();
    assert_eq!(v.geometry.dims, [10, 12, 6]);
    assert_eq!(v.geometry.spacing[0], 0.7);
    assert_eq!(v.geometry.spacing[1], 0.8);
    assert!((v.geometry.spacing[2] - 1.25).abs() < 1e-9);
    // k = 0 is the lowest position (the last spec slice): sorting is by position, never by file or instance.
    assert_eq!(v.geometry.origin, specs[5].position);
    for k in 0..6 {
        let spec_k = 5 - k;
        for (r, c) in [(0, 0), (3, 7), (11, 9)] {
            let want = (2.0 * pattern(r, c, spec_k) as f64 - 1024.0) as i16;
            assert_eq!(v.hu[[k, r, c]], want, "voxel ({c},{r},{k})");
        }
    }
    let img = portplan::nifti::read(&out.join("ingest/volume.nii.gz")).unwrap();
    let g = img.geometry().unwrap();
    assert_eq!(img.dims, v.geometry.dims);
    for a in 0..3 {
        assert!((g.origin[a] - v.geometry.origin[a]).abs() < 1e-3);
        assert!((g.spacing[a] - v.geometry.spacing[a]).abs() < 1e-5);
    }
    // The NIfTI sform maps voxel (i,j,k) to RAS = (-x, -y, z) of the LPS position.
    let s = img.sform.unwrap();
    let p = v.geometry.index_to_lps([3.0, 5.0, 2.0]);
    let ras = [
        s[0][0] * 3.0 + s[0][1] * 5.0 + s[0][2] * 2.0 + s[0][3],
        s[1][0] * 3.0 + s[1][1] * 5.0 + s[1][2] * 2.0 + s[1][3],
        s[2][0] * 3.0 + s[2][1] * 5.0 + s[2][2] * 2.0 + s[2][3],
    ];
    assert!((ras[0] + p[0]).abs() < 1e-3 && (ras[1] + p[1]).abs() < 1e-3 && (ras[2] - p[2]).abs() < 1e-3);
    assert!(img.data.iter().zip(v.hu.iter()).all(|(a, b)| *a == *b as f32));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("ingest/manifest.json")).unwrap()).unwrap();
    assert_eq!(m["format_version"], 1);
    assert_eq!(m["metadata"]["study"]["patient_name"], "TEST^FIXTURE");
    assert_eq!(m["warnings"].as_array().unwrap().len(), 2);

    // Nothing changed: no work, and it says so.
    let o = portplan(&["ingest", dir.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(text(&o).contains("up to date"), "{}", text(&o));
    // --force recomputes.
    let o = portplan(&["ingest", dir.to_str().unwrap(), "--out", out.to_str().unwrap(), "--force"]);
    assert!(text(&o).contains("computed"), "{}", text(&o));
    // A changed input recomputes.
    std::fs::remove_file(dir.join("notes.txt")).unwrap();
    let o = portplan(&["ingest", dir.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(text(&o).contains("computed"), "{}", text(&o));
}

#[test]
fn duplicate_copies_of_a_slice_are_ignored() {
    let tmp = tempfile::tempdir().unwrap();
    let specs = series(4, 2.0, 8, 8);
    write_series(tmp.path(), &specs);
    write_slice(&tmp.path().join("copy-of-2.dcm"), &specs[2]);
    let out = tempfile::tempdir().unwrap();
    let o = portplan(&["ingest", tmp.path().to_str().unwrap(), "--out", out.path().to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("duplicate"));
    assert_eq!(read_volume_bin(&out.path().join("ingest/volume.bin")).unwrap().geometry.dims[2], 4);
}

#[test]
fn path_that_does_not_exist() {
    expect_input_error(Path::new("/nonexistent/portplan-test"), &["/nonexistent/portplan-test", "no such file"]);
}

#[test]
fn empty_folder() {
    let tmp = tempfile::tempdir().unwrap();
    expect_input_error(tmp.path(), &["empty"]);
}

#[test]
fn folder_without_dicom() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("a.txt"), "hello").unwrap();
    std::fs::write(tmp.path().join("b.dcm"), vec![7u8; 300]).unwrap();
    expect_input_error(tmp.path(), &["no DICOM file found among 2 file(s)"]);
}

#[test]
fn only_mr() {
    let tmp = tempfile::tempdir().unwrap();
    let mut specs = series(4, 2.0, 8, 8);
    for s in &mut specs {
        s.modality = "MR".into();
    }
    write_series(tmp.path(), &specs);
    expect_input_error(tmp.path(), &["no CT series", "MR"]);
}

#[test]
fn fewer_than_three_slices() {
    let tmp = tempfile::tempdir().unwrap();
    write_series(tmp.path(), &series(2, 2.0, 8, 8));
    expect_input_error(tmp.path(), &["only 2 slice(s)", "at least 3"]);
}

#[test]
fn truncated_slice_inside_the_series() {
    let tmp = tempfile::tempdir().unwrap();
    write_series(tmp.path(), &series(5, 2.0, 16, 16));
    let victim = tmp.path().join("s002");
    let len = std::fs::metadata(&victim).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&victim).unwrap().set_len(len - 100).unwrap();
    expect_input_error(tmp.path(), &["s002"]);
}

#[test]
fn missing_slice_is_a_gap() {
    let tmp = tempfile::tempdir().unwrap();
    let mut specs = series(6, 1.25, 8, 8);
    specs.remove(3);
    write_series(tmp.path(), &specs);
    expect_input_error(tmp.path(), &["gap 2.500 mm", "expected 1.250 mm", "1 slice(s) missing"]);
}

#[test]
fn uneven_spacing_beyond_one_percent() {
    let tmp = tempfile::tempdir().unwrap();
    let mut specs = series(6, 2.0, 8, 8);
    specs[4].position[2] -= 0.1; // 2.1 mm then 1.9 mm: 5 % off
    write_series(tmp.path(), &specs);
    expect_input_error(tmp.path(), &["uneven slice spacing", "5.0 %"]);
}

#[test]
fn spacing_within_one_percent_is_accepted() {
    let tmp = tempfile::tempdir().unwrap();
    let mut specs = series(6, 2.0, 8, 8);
    specs[4].position[2] -= 0.01; // 0.5 %
    write_series(tmp.path(), &specs);
    let out = tempfile::tempdir().unwrap();
    let o = portplan(&["ingest", tmp.path().to_str().unwrap(), "--out", out.path().to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
}

#[test]
fn two_different_slices_at_one_position() {
    let tmp = tempfile::tempdir().unwrap();
    let mut specs = series(5, 2.0, 8, 8);
    specs[3].position = specs[2].position;
    write_series(tmp.path(), &specs);
    expect_input_error(tmp.path(), &["two different slices at the same position", "s002", "s003"]);
}

#[test]
fn slices_of_different_matrix_size() {
    let tmp = tempfile::tempdir().unwrap();
    let mut specs = series(5, 2.0, 8, 8);
    specs[2].rows = 10;
    specs[2].pixels = vec![0; 80];
    write_series(tmp.path(), &specs);
    expect_input_error(tmp.path(), &["s002", "10", "8x8"]);
}

#[test]
fn pixel_data_shorter_than_rows_times_columns() {
    let tmp = tempfile::tempdir().unwrap();
    let mut specs = series(5, 2.0, 8, 8);
    specs[1].pixel_bytes = Some(vec![0u8; 100]);
    write_series(tmp.path(), &specs);
    expect_input_error(tmp.path(), &["s001", "100 bytes", "need 128"]);
}

#[test]
fn unsupported_transfer_syntax_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let mut specs = series(4, 2.0, 8, 8);
    for s in &mut specs {
        s.encapsulated_ts = Some("1.2.840.10008.1.2.4.80".into());
    }
    write_series(tmp.path(), &specs);
    expect_input_error(tmp.path(), &["1.2.840.10008.1.2.4.80", "JPEG-LS", "not supported"]);
}

#[test]
fn gantry_tilt_is_refused_with_the_word_tilt() {
    let tmp = tempfile::tempdir().unwrap();
    let mut specs = series(6, 2.0, 8, 8);
    for (k, s) in specs.iter_mut().enumerate() {
        s.position[1] += 0.35 * k as f64; // sheared in y: about 10 degrees
    }
    write_series(tmp.path(), &specs);
    expect_input_error(tmp.path(), &["tilt"]);
}

#[test]
fn localizer_and_other_orientation_are_dropped_and_named() {
    let tmp = tempfile::tempdir().unwrap();
    write_series(&tmp.path().join("axial"), &series(5, 2.0, 8, 8));
    let mut scout = series(3, 2.0, 8, 8);
    for (k, s) in scout.iter_mut().enumerate() {
        s.series_uid = "1.2.826.0.1.3680043.8.498.2".into();
        s.sop_uid = format!("1.2.826.0.1.3680043.8.498.2.{k}");
        s.image_type = "ORIGINAL\\PRIMARY\\LOCALIZER".into();
    }
    write_series(&tmp.path().join("scout"), &scout);
    let mut coronal = series(7, 2.0, 8, 8);
    for (k, s) in coronal.iter_mut().enumerate() {
        s.series_uid = "1.2.826.0.1.3680043.8.498.3".into();
        s.sop_uid = format!("1.2.826.0.1.3680043.8.498.3.{k}");
        s.orientation = [1.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        s.position = [-50.0, 10.0 + 2.0 * k as f64, 100.0];
    }
    write_series(&tmp.path().join("coronal"), &coronal);
    let o = portplan(&["info", tmp.path().to_str().unwrap()]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("localizer") && t.contains("coronal, not axial"), "{t}");
    assert!(t.contains("ingest would pick 1.2.826.0.1.3680043.8.498.1"), "{t}");
    let out = tempfile::tempdir().unwrap();
    let o = portplan(&["ingest", tmp.path().to_str().unwrap(), "--out", out.path().to_str().unwrap()]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(
        t.contains("1.2.826.0.1.3680043.8.498.2") && t.contains("1.2.826.0.1.3680043.8.498.3"),
        "others named: {t}"
    );
    // --series picks another one explicitly; an unknown UID is an error naming what exists.
    let o =
        portplan(&["ingest", tmp.path().to_str().unwrap(), "--out", out.path().to_str().unwrap(), "--series", "9.9.9"]);
    assert_eq!(o.status.code(), Some(3));
    assert!(text(&o).contains("series 9.9.9 not found"), "{}", text(&o));
}

#[test]
fn a_killed_ingest_is_never_trusted() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("dicom");
    write_series(&dir, &series(120, 1.0, 256, 256));
    let out = tmp.path().join("out");
    let bin = env!("CARGO_BIN_EXE_portplan");
    // Kill at several points of a run; whatever is left must never be reported as up to date unless complete.
    for delay_ms in [5u64, 40, 120, 250] {
        let mut child = std::process::Command::new(bin)
            .args(["ingest", dir.to_str().unwrap(), "--out", out.to_str().unwrap(), "--force"])
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        child.kill().ok();
        child.wait().unwrap();
        let o = portplan(&["ingest", dir.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        assert!(o.status.success(), "{}", text(&o));
        let v = read_volume_bin(&out.join("ingest/volume.bin")).expect("a complete artifact after the next run");
        assert_eq!(v.geometry.dims, [256, 256, 120]);
        // Only the lock file (which stays) may be left, no temporary folder.
        let leftovers: Vec<String> =
            entries(&out).into_iter().filter(|n| n.starts_with('.') && n != portplan::pipeline::LOCK_FILE).collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
    }
    // A partial artifact (truncated as by a crash mid-write) is recomputed, not trusted.
    let bin_path = out.join("ingest/volume.bin");
    let len = std::fs::metadata(&bin_path).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&bin_path).unwrap().set_len(len / 2).unwrap();
    let o = portplan(&["ingest", dir.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let t = text(&o);
    assert!(t.contains("computed") && !t.contains("up to date"), "{t}");
    assert_eq!(std::fs::metadata(&bin_path).unwrap().len(), len);
}

/// Independent read of a shared series' headers with dicom-object, for the geometry check.
fn header_geometry(dir: &Path) -> (usize, [f64; 2], f64, f64, (u32, u32)) {
    let mut zs = vec![];
    let mut ps = [0.0; 2];
    let mut rc = (0, 0);
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let Ok(obj) =
            dicom_object::OpenFileOptions::new().read_until(dicom_dictionary_std::tags::PIXEL_DATA).open_file(e.path())
        else {
            continue;
        };
        let ipp = obj.element(dicom_dictionary_std::tags::IMAGE_POSITION_PATIENT).unwrap().to_multi_float64().unwrap();
        let sp = obj.element(dicom_dictionary_std::tags::PIXEL_SPACING).unwrap().to_multi_float64().unwrap();
        ps = [sp[0], sp[1]];
        rc = (
            obj.element(dicom_dictionary_std::tags::ROWS).unwrap().to_int::<u32>().unwrap(),
            obj.element(dicom_dictionary_std::tags::COLUMNS).unwrap().to_int::<u32>().unwrap(),
        );
        zs.push(ipp[2]);
    }
    zs.sort_by(f64::total_cmp);
    (zs.len(), ps, zs[0], zs[zs.len() - 1], rc)
}

fn check_shared(name: &str, transfer_syntax: &str) {
    let Some(dir) = shared_ct(name) else { return };
    let out = tempfile::tempdir().unwrap();
    let o = portplan(&["ingest", dir.to_str().unwrap(), "--out", out.path().to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let v = read_volume_bin(&out.path().join("ingest/volume.bin")).unwrap();
    let (n, ps, zmin, zmax, (rows, cols)) = header_geometry(&dir);
    let g = &v.geometry;
    assert_eq!(g.dims, [cols as usize, rows as usize, n]);
    assert_eq!([g.spacing[1], g.spacing[0]], ps);
    assert!((g.origin[2] - zmin).abs() < 1e-6);
    assert!((g.index_to_lps([0.0, 0.0, (n - 1) as f64])[2] - zmax).abs() < 1e-3);
    assert!((g.spacing[2] - (zmax - zmin) / (n - 1) as f64).abs() < 1e-9);
    // HU plausibility: an air peak near -1000, a fat peak near -100, cortical bone above 300.
    let hu = v.hu.as_slice().unwrap();
    let total = hu.len() as f64;
    let air = hu.iter().filter(|&&h| (-1050..=-950).contains(&h)).count() as f64 / total;
    assert!(air > 0.03, "air fraction {air}");
    // Fat: the most common value between lung and water (organs and muscle, above -20 HU, are left out).
    let mut hist = vec![0usize; 231];
    for &h in hu {
        if (-250..=-20).contains(&h) {
            hist[(h + 250) as usize] += 1;
        }
    }
    let mode = hist.iter().enumerate().max_by_key(|(_, c)| **c).unwrap().0 as i32 - 250;
    assert!((-140..=-60).contains(&mode), "histogram mode in [-250, -20] at {mode} HU, fat expected near -100");
    let bone = hu.iter().filter(|&&h| h > 300).count();
    assert!(bone as f64 / total > 0.002, "too little bone above 300 HU: {bone}");
    // An independent decode of the middle slice (dicom-pixeldata with its modality LUT) agrees voxel for voxel.
    let mid_z = g.index_to_lps([0.0, 0.0, (n / 2) as f64])[2];
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let Ok(obj) = dicom_object::open_file(e.path()) else { continue };
        let z = obj.element(dicom_dictionary_std::tags::IMAGE_POSITION_PATIENT).unwrap().to_multi_float64().unwrap()[2];
        if (z - mid_z).abs() > 1e-3 {
            continue;
        }
        assert_eq!(obj.meta().transfer_syntax().trim_end_matches('\0'), transfer_syntax);
        use dicom_pixeldata::PixelDecoder;
        let arr = obj.decode_pixel_data().unwrap().to_ndarray::<f32>().unwrap();
        let mut diffs = 0;
        for j in (0..rows as usize).step_by(7) {
            for i in (0..cols as usize).step_by(5) {
                if (arr[[0, j, i, 0]].round() as i32 - v.hu[[n / 2, j, i]] as i32).abs() > 0 {
                    diffs += 1;
                }
            }
        }
        assert_eq!(diffs, 0, "middle slice differs from dicom-pixeldata's own decode");
        return;
    }
    panic!("middle slice not found");
}

#[test]
fn shared_chest_jpeg_lossless() {
    check_shared("chest-midrc-419639-000082", "1.2.840.10008.1.2.4.70");
}

#[test]
fn shared_wholebody_explicit_little_endian() {
    check_shared("wholebody-tcga-de-a4ma", "1.2.840.10008.1.2.1");
}

#[test]
fn shared_abdomen_jpeg2000() {
    check_shared("abdomen-totalseg-example", "1.2.840.10008.1.2.4.90");
}

#[test]
fn a_slice_with_an_unreadable_header_is_an_error_naming_it_not_a_gap() {
    let tmp = tempfile::tempdir().unwrap();
    write_series(tmp.path(), &series(6, 2.0, 16, 16));
    let victim = tmp.path().join("s003");
    let mut b = std::fs::read(&victim).unwrap();
    b[132..180].fill(0xff);
    std::fs::write(&victim, b).unwrap();
    expect_input_error(tmp.path(), &["file", "s003", "header unreadable"]);
}

#[test]
fn a_series_that_loses_its_last_slice_to_damage_is_an_error_unless_asked() {
    // The DICOM marker of the last slice damaged: it still holds the series' UID.
    let tmp = tempfile::tempdir().unwrap();
    let specs = series(6, 2.0, 16, 16);
    write_series(tmp.path(), &specs);
    let victim = tmp.path().join("s005");
    let mut b = std::fs::read(&victim).unwrap();
    b[128..132].copy_from_slice(b"DICN");
    std::fs::write(&victim, b).unwrap();
    expect_input_error(tmp.path(), &["file", "s005", "damaged slice"]);
    // Its SeriesInstanceUID damaged instead: a one-slice series one spacing beyond the end.
    let tmp = tempfile::tempdir().unwrap();
    let mut specs = series(6, 2.0, 16, 16);
    specs[0].series_uid = "1.2.826.0.1.3680043.8.498.7".into();
    write_series(tmp.path(), &specs);
    expect_input_error(tmp.path(), &["file", "s000", "one spacing beyond the"]);
    // Accepted when asked, with a loud warning naming the file.
    let out = tempfile::tempdir().unwrap();
    let o =
        portplan(&["ingest", tmp.path().to_str().unwrap(), "--out", out.path().to_str().unwrap(), "--skip-damaged"]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("DAMAGED FILE SKIPPED") && t.contains("s000"), "{t}");
    assert_eq!(read_volume_bin(&out.path().join("ingest/volume.bin")).unwrap().geometry.dims[2], 5);
}

#[test]
fn duplicates_are_judged_by_content_whatever_their_uids() {
    let tmp = tempfile::tempdir().unwrap();
    let mut specs = series(4, 2.0, 8, 8);
    for s in &mut specs {
        s.sop_uid = String::new();
    }
    write_series(tmp.path(), &specs);
    // A byte-identical copy (empty SOPInstanceUIDs), and a re-export with a new SOPInstanceUID.
    std::fs::copy(tmp.path().join("s002"), tmp.path().join("copy-of-2")).unwrap();
    let mut other = specs[1].clone();
    other.sop_uid = "1.2.826.0.1.3680043.8.498.77".into();
    write_slice(&tmp.path().join("re-export-of-1"), &other);
    let out = tempfile::tempdir().unwrap();
    let o = portplan(&["ingest", tmp.path().to_str().unwrap(), "--out", out.path().to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("duplicate"), "{}", text(&o));
    assert_eq!(read_volume_bin(&out.path().join("ingest/volume.bin")).unwrap().geometry.dims[2], 4);
    // Different pixels at one position are still two different slices.
    let mut changed = specs[1].clone();
    changed.pixels[0] += 1;
    write_slice(&tmp.path().join("different-1"), &changed);
    expect_input_error(tmp.path(), &["different-1", "same position"]);
}

/// The fuzz run: seeded mutants of one slice file each (bytes overwritten, bits flipped, a run zeroed, or the
/// file truncated after its first KiB; 70 % of the edits fall in the first 4 KiB, where the header is), read
/// in-process exactly as ingest reads them (scan, choose, check, and the mutated slice decoded; the untouched
/// slices decode as before). Each mutant is either read whole, with every slice, or refused with an error that
/// names the mutated file; none panics.
#[test]
fn fuzzed_copies_are_read_whole_or_refused_naming_the_file() {
    use rand::{Rng, SeedableRng};
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("series");
    std::fs::create_dir_all(&dir).unwrap();
    match shared_ct("abdomen-totalseg-example") {
        Some(src) => {
            for f in portplan::ingest::list_files(&src).unwrap() {
                std::fs::copy(&f, dir.join(f.file_name().unwrap())).unwrap();
            }
        }
        None => {
            eprintln!("fuzz: a synthetic series instead of the abdominal one");
            write_series(&dir, &series(20, 2.5, 64, 64));
        }
    }
    let files = portplan::ingest::list_files(&dir).unwrap();
    let read = |dir: &Path| -> Result<usize, portplan::ingest::IngestError> {
        let scan = portplan::ingest::scan(dir)?;
        let choice = portplan::ingest::choose(&scan, None)?;
        Ok(portplan::ingest::check_series(&scan, &choice, &Default::default())?.slices.len())
    };
    let n_slices = read(&dir).expect("the unmodified series reads");
    let originals: Vec<Vec<u8>> = files.iter().map(|f| std::fs::read(f).unwrap()).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(15);
    let (mut accepted, mut refused) = (0, 0);
    let cfg = portplan::ingest::IngestConfig::default();
    for m in 0..320 {
        let k = rng.random_range(0..files.len());
        let mut b = originals[k].clone();
        let at = |rng: &mut rand_chacha::ChaCha8Rng, len: usize| {
            if rng.random_bool(0.7) {
                rng.random_range(0..len.min(4096))
            } else {
                rng.random_range(0..len)
            }
        };
        let what = match rng.random_range(0..4) {
            0 => {
                for _ in 0..rng.random_range(1..=8) {
                    let i = at(&mut rng, b.len());
                    b[i] = rng.random();
                }
                "bytes overwritten"
            }
            1 => {
                let i = at(&mut rng, b.len());
                b[i] ^= 1 << rng.random_range(0..8);
                "a bit flipped"
            }
            2 => {
                let i = at(&mut rng, b.len());
                let e = (i + rng.random_range(1..64)).min(b.len());
                b[i..e].fill(0);
                "a run zeroed"
            }
            _ => {
                let cut = rng.random_range(1024..b.len());
                b.truncate(cut);
                "truncated"
            }
        };
        std::fs::write(&files[k], &b).unwrap();
        let name = files[k].file_name().unwrap().to_string_lossy().to_string();
        let result = std::panic::catch_unwind(|| -> Result<usize, portplan::ingest::IngestError> {
            let scan = portplan::ingest::scan(&dir)?;
            let choice = portplan::ingest::choose(&scan, None)?;
            let checked = portplan::ingest::check_series(&scan, &choice, &cfg)?;
            if let Some(h) = checked.slices.iter().find(|h| h.path == files[k]) {
                portplan::ingest::decode_file(h)?;
            }
            Ok(checked.slices.len())
        });
        match result {
            Err(_) => panic!("mutant {m} ({what} in {name}) panicked"),
            Ok(Ok(slices)) => {
                assert_eq!(slices, n_slices, "mutant {m} ({what} in {name}) was read with a slice missing");
                accepted += 1;
            }
            Ok(Err(e)) => {
                let msg = e.to_string();
                assert!(msg.contains(&name), "mutant {m} ({what} in {name}): the refusal does not name it: {msg}");
                refused += 1;
            }
        }
        std::fs::write(&files[k], &originals[k]).unwrap();
    }
    eprintln!("fuzz: {accepted} mutants read whole, {refused} refused naming the file");
    assert!(accepted + refused >= 300);
}

mod header_scan_fuzz {
    //! A bounded proptest harness for the DICOM header scan: a damaged slice (bytes overwritten, mostly in the
    //! header, or truncation) never panics `scan`, and `scan` either reads it or lists it as skipped; a damaged
    //! slice that is read and checked is decoded or refused, naming it. 192 cases per run.
    use super::common::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 192, max_shrink_iters: 256, ..ProptestConfig::default() })]
        #[test]
        fn a_damaged_slice_never_panics_the_scan(
            edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>(), any::<bool>()), 1..10),
            cut in prop::option::of(any::<prop::sample::Index>()),
        ) {
            let dir = tempfile::tempdir().unwrap();
            let specs = series(4, 2.0, 8, 8);
            write_series(dir.path(), &specs);
            let victim = dir.path().join("s001");
            let mut b = std::fs::read(&victim).unwrap();
            for (at, v, in_header) in &edits {
                let i = if *in_header { at.index(b.len().min(600)) } else { at.index(b.len()) };
                b[i] = *v;
            }
            if let Some(c) = cut {
                b.truncate(c.index(b.len()));
            }
            std::fs::write(&victim, &b).unwrap();
            let scan = portplan::ingest::scan(dir.path()).unwrap();
            let read = scan.series.iter().any(|s| s.slices.iter().any(|h| h.path == victim));
            let skipped = scan.skipped.iter().any(|(p, _)| *p == victim);
            prop_assert!(read != skipped, "s001 must be either read or skipped");
            if let Ok(choice) = portplan::ingest::choose(&scan, None) {
                match portplan::ingest::check_series(&scan, &choice, &Default::default()) {
                    Ok(c) => {
                        if let Some(h) = c.slices.iter().find(|h| h.path == victim) {
                            if let Err(e) = portplan::ingest::decode_file(h) {
                                prop_assert!(e.to_string().contains("s001"), "{}", e);
                            }
                        }
                    }
                    Err(e) => prop_assert!(e.to_string().contains("s001"), "{}", e),
                }
            }
        }
    }
}
