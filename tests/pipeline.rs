//! The pipeline runner end to end on the phantom: ingest reproduces the phantom's volume exactly, and a change to
//! one stage's configuration reruns that stage and the ones after it, never those before.

mod common;

use common::*;
use portplan::phantom::{generate, write_series, PhantomSpec};

#[test]
fn ingest_of_the_phantom_equals_the_volume_it_wrote() {
    let tmp = tempfile::tempdir().unwrap();
    let ph = generate(&PhantomSpec { seed: 2, ..Default::default() });
    write_series(&ph, &tmp.path().join("ph")).unwrap();
    let out = tmp.path().join("out");
    let o = portplan(&["ingest", tmp.path().join("ph/dicom").to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let v = portplan::pipeline::read_volume_bin(&out.join("ingest/volume.bin")).unwrap();
    assert_eq!(v.hu, ph.volume.hu, "HU differ from the phantom's");
    let (g, w) = (&v.geometry, &ph.volume.geometry);
    assert_eq!(g.dims, w.dims);
    for a in 0..3 {
        assert!((g.spacing[a] - w.spacing[a]).abs() < 1e-6, "spacing {a}");
        assert!((g.origin[a] - w.origin[a]).abs() < 1e-4, "origin {a}");
        for c in 0..3 {
            assert!((g.axes[a][c] - w.axes[a][c]).abs() < 1e-9);
        }
    }
    // The label map the phantom wrote opens on the same grid as the volume NIfTI.
    let (lg, labels) = portplan::nifti::read_labels(&tmp.path().join("ph/truth/labels.nii.gz")).unwrap();
    let vol = portplan::nifti::read(&out.join("ingest/volume.nii.gz")).unwrap().geometry().unwrap();
    assert_eq!(labels, ph.labels);
    for a in 0..3 {
        assert!((lg.origin[a] - vol.origin[a]).abs() < 1e-3 && (lg.spacing[a] - vol.spacing[a]).abs() < 1e-5);
    }
}

#[test]
fn a_stage_config_change_reruns_that_stage_and_later_ones_only() {
    let tmp = tempfile::tempdir().unwrap();
    let ph = generate(&PhantomSpec { seed: 3, ..Default::default() });
    write_series(&ph, &tmp.path().join("ph")).unwrap();
    let dicom = tmp.path().join("ph/dicom");
    let out = tmp.path().join("out");
    let proc_a = tmp.path().join("a.toml");
    std::fs::write(&proc_a, portplan::procedure::DEFAULT_CABG).unwrap();
    let fit = |p: &std::path::Path| {
        let o = portplan(&[
            "fit",
            dicom.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--procedure",
            p.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", text(&o));
        text(&o)
    };
    let first = fit(&proc_a);
    assert!(
        first.contains("ingest: computed") && first.contains("segment: computed") && first.contains("fit: computed"),
        "{first}"
    );
    let again = fit(&proc_a);
    for s in ["ingest", "segment", "fit"] {
        assert!(again.contains(&format!("{s}: up to date")), "{s} should be reused:\n{again}");
    }
    // Change only the [fit] section: ingest and segment are reused, fit is recomputed.
    let proc_b = tmp.path().join("b.toml");
    std::fs::write(
        &proc_b,
        portplan::procedure::DEFAULT_CABG.replace("lima_offset_mm = 15.0", "lima_offset_mm = 12.0"),
    )
    .unwrap();
    let changed = fit(&proc_b);
    assert!(changed.contains("ingest: up to date") && changed.contains("segment: up to date"), "{changed}");
    assert!(changed.contains("fit: computed"), "{changed}");
}

/// The phantom's DICOM folder for `seed`, written under `tmp`.
fn phantom_dicom(tmp: &std::path::Path, seed: u64) -> std::path::PathBuf {
    let ph = generate(&PhantomSpec { seed, ..Default::default() });
    write_series(&ph, &tmp.join("ph")).unwrap();
    tmp.join("ph/dicom")
}

fn run_ok(args: &[&str]) -> String {
    let o = portplan(args);
    assert!(o.status.success(), "{}", text(&o));
    text(&o)
}

/// How many lines of `text` start with `<stage>: <what>`.
fn count(text: &str, stage: &str, what: &str) -> usize {
    text.lines().filter(|l| l.starts_with(&format!("{stage}: {what}"))).count()
}

#[test]
fn run_force_computes_each_stage_once_and_a_cached_run_loads_each_once() {
    let tmp = tempfile::tempdir().unwrap();
    let dicom = phantom_dicom(tmp.path(), 4);
    let out = tmp.path().join("out");
    let args = |force: bool| {
        let mut a = vec![
            "run".to_string(),
            dicom.display().to_string(),
            "--out".into(),
            out.display().to_string(),
            "--procedure".into(),
            concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/cabg.toml").into(),
        ];
        if force {
            a.push("--force".into());
        }
        a
    };
    let run = |force: bool| {
        let a = args(force);
        run_ok(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let stages = ["ingest", "segment", "fit", "plan", "report", "dicom"];
    let forced = run(true);
    for s in stages {
        assert_eq!(count(&forced, s, "computed"), 1, "{s} in run --force:\n{forced}");
        assert_eq!(count(&forced, s, "up to date"), 0, "{s} in run --force:\n{forced}");
    }
    let cached = run(false);
    for s in stages {
        assert_eq!(count(&cached, s, "up to date"), 1, "{s} in a cached run:\n{cached}");
        assert_eq!(count(&cached, s, "computed"), 0, "{s} in a cached run:\n{cached}");
    }
}

#[test]
fn an_edit_that_keeps_the_size_is_noticed_and_the_stage_recomputed() {
    let tmp = tempfile::tempdir().unwrap();
    let dicom = phantom_dicom(tmp.path(), 6);
    let out = tmp.path().join("out");
    let (d, o) = (dicom.to_str().unwrap(), out.to_str().unwrap());
    run_ok(&["fit", d, "--out", o]);
    // One changed digit of the LAD in anatomy.json, same size.
    let anatomy = out.join("fit/anatomy.json");
    let original = std::fs::read(&anatomy).unwrap();
    let lad = String::from_utf8_lossy(&original).find("\"lad\"").expect("a LAD in anatomy.json");
    let at = lad + original[lad..].iter().position(|b| b.is_ascii_digit()).unwrap();
    let mut edited = original.clone();
    edited[at] = if edited[at] == b'9' { b'1' } else { edited[at] + 1 };
    std::fs::write(&anatomy, &edited).unwrap();
    let t = run_ok(&["fit", d, "--out", o]);
    assert!(t.contains("fit: cached artifact damaged") && t.contains("anatomy.json"), "{t}");
    assert!(t.contains("fit: computed") && !t.contains("fit: up to date"), "{t}");
    assert_eq!(std::fs::read(&anatomy).unwrap(), original, "the recomputed anatomy is the original one");
    // Garbage of the same size in volume.bin's samples.
    let bin = out.join("ingest/volume.bin");
    let good = std::fs::read(&bin).unwrap();
    let mut bad = good.clone();
    let n = bad.len();
    bad[n - 4000..].fill(0x55);
    std::fs::write(&bin, &bad).unwrap();
    let t = run_ok(&["fit", d, "--out", o]);
    assert!(t.contains("ingest: cached artifact damaged") && t.contains("volume.bin"), "{t}");
    assert!(t.contains("ingest: computed"), "{t}");
    assert_eq!(std::fs::read(&bin).unwrap(), good);
}

#[test]
fn a_damaged_volume_bin_header_is_recomputed_like_any_other_damage() {
    let tmp = tempfile::tempdir().unwrap();
    let dicom = phantom_dicom(tmp.path(), 7);
    let out = tmp.path().join("out");
    let (d, o) = (dicom.to_str().unwrap(), out.to_str().unwrap());
    run_ok(&["ingest", d, "--out", o]);
    let bin = out.join("ingest/volume.bin");
    let good = std::fs::read(&bin).unwrap();
    for damage in [0usize, 9, 20] {
        // Damage the header and make the manifest agree with the damaged file, as if it had been written so: the
        // reader itself must refuse it, and the stage is recomputed rather than the run failing.
        let mut bad = good.clone();
        bad[damage] ^= 0xff;
        std::fs::write(&bin, &bad).unwrap();
        let mpath = out.join("ingest/manifest.json");
        let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(&mpath).unwrap()).unwrap();
        for f in m["files"].as_array_mut().unwrap() {
            if f["name"] == "volume.bin" {
                f["xxh3"] = portplan::pipeline::file_hash(&bin).unwrap().into();
            }
        }
        std::fs::write(&mpath, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
        let t = run_ok(&["ingest", d, "--out", o]);
        assert!(t.contains("recomputing") && t.contains("ingest: computed"), "byte {damage}: {t}");
        assert_eq!(std::fs::read(&bin).unwrap(), good);
    }
}

#[test]
fn a_second_run_on_a_locked_out_fails_at_once_naming_the_holder() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("dicom");
    write_fixture(&dir);
    let out = tmp.path().join("out");
    let lock = portplan::pipeline::OutLock::acquire(&out).unwrap();
    let t0 = std::time::Instant::now();
    let o = portplan(&["ingest", dir.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(6), "{t}");
    assert!(t.contains("in use by another portplan run") && t.contains(&std::process::id().to_string()), "{t}");
    assert!(t0.elapsed().as_secs_f64() < 10.0, "it must not wait");
    assert!(!out.join("ingest").exists());
    drop(lock);
    run_ok(&["ingest", dir.to_str().unwrap(), "--out", out.to_str().unwrap()]);
}

#[test]
fn stale_folder_clean_up_removes_only_folders_whose_process_is_gone() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("dicom");
    write_fixture(&dir);
    let out = tmp.path().join("out");
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let dead = child.id();
    child.wait().unwrap();
    let live = std::process::id();
    for name in [format!(".fit.tmp-{live}"), format!(".fit.tmp-{dead}"), format!(".segment.old-{dead}")] {
        std::fs::create_dir_all(out.join(name).join("x")).unwrap();
    }
    run_ok(&["ingest", dir.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(out.join(format!(".fit.tmp-{live}")).exists(), "a live run's folder was removed");
    assert!(!out.join(format!(".fit.tmp-{dead}")).exists() && !out.join(format!(".segment.old-{dead}")).exists());
}

/// A small valid series (for the tests that do not need the phantom's anatomy).
fn write_fixture(dir: &std::path::Path) {
    common::write_series(dir, &common::series(5, 2.0, 16, 16));
}

#[test]
fn a_failed_plan_fails_the_run_and_the_batch_and_the_report_says_why() {
    let tmp = tempfile::tempdir().unwrap();
    let dicom = phantom_dicom(tmp.path(), 8);
    let bad = tmp.path().join("bad.toml");
    let text_ = portplan::procedure::DEFAULT_CABG.replace("robots/azimian_davinci.toml", "robots/no-such-robot.toml");
    assert_ne!(text_, portplan::procedure::DEFAULT_CABG);
    std::fs::write(&bad, text_).unwrap();
    let out = tmp.path().join("out");
    let study_out = out.join("dicom");
    let o = portplan(&[
        "run",
        dicom.to_str().unwrap(),
        "--out",
        study_out.to_str().unwrap(),
        "--procedure",
        bad.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert!(!o.status.success() && o.status.code() != Some(0), "a failed plan must fail the run:\n{t}");
    assert!(t.contains("plan stage failed") && t.contains("no-such-robot"), "{t}");
    assert!(study_out.join("report/report.pdf").exists(), "the report is still written");
    let summary = std::fs::read_to_string(study_out.join("report/summary.json")).unwrap();
    assert!(summary.contains("plan stage failed") && summary.contains("no-such-robot"), "{summary}");
    // The same study as a batch (its stages reused): listed as failed, and the exit code says so.
    let o = portplan(&[
        "run",
        tmp.path().join("ph").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--procedure",
        bad.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert!(!o.status.success(), "{t}");
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    let row = csv.lines().find(|l| l.starts_with("dicom,")).unwrap_or_else(|| panic!("{csv}"));
    assert!(
        row.contains("failed") && row.contains("no-such-robot") && row.contains("dicom/report/report.pdf"),
        "{row}"
    );
}

/// Every text an output file holds: its bytes, and decompressed or extracted text for gzip (NIfTI), PDF (poppler's
/// text and metadata) and PNG (text chunks, zTXt/iTXt inflated).
fn texts_of(path: &std::path::Path) -> Vec<String> {
    use std::io::Read;
    let bytes = std::fs::read(path).unwrap();
    let mut out = vec![String::from_utf8_lossy(&bytes).to_string()];
    let name = path.to_string_lossy().to_string();
    if name.ends_with(".gz") {
        let mut s = Vec::new();
        flate2::read::GzDecoder::new(&bytes[..]).read_to_end(&mut s).unwrap();
        out.push(String::from_utf8_lossy(&s).to_string());
    }
    if name.ends_with(".pdf") {
        for (tool, args) in [("pdftotext", vec![name.as_str(), "-"]), ("pdfinfo", vec!["-meta", name.as_str()])] {
            match std::process::Command::new(tool).args(&args).output() {
                Ok(o) => out.push(String::from_utf8_lossy(&o.stdout).to_string()),
                Err(e) => panic!("{tool} (poppler-utils) is needed to read the PDF: {e}"),
            }
        }
        let o = std::process::Command::new("pdfinfo").arg(&name).output().unwrap();
        out.push(String::from_utf8_lossy(&o.stdout).to_string());
    }
    if name.ends_with(".png") {
        let mut at = 8;
        while at + 8 <= bytes.len() {
            let len = u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
            let kind = &bytes[at + 4..at + 8];
            let data = &bytes[at + 8..(at + 8 + len).min(bytes.len())];
            if kind == b"zTXt" || kind == b"iTXt" {
                out.push(String::from_utf8_lossy(data).to_string());
                for start in 0..data.len() {
                    let mut s = Vec::new();
                    if flate2::read::ZlibDecoder::new(&data[start..]).read_to_end(&mut s).is_ok() && !s.is_empty() {
                        out.push(String::from_utf8_lossy(&s).to_string());
                    }
                }
            }
            at += 12 + len;
        }
    }
    out
}

fn files_under(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            v.extend(files_under(&p));
        } else {
            v.push(p);
        }
    }
    v
}

#[test]
fn anonymise_leaves_no_identifier_in_any_output_manifests_included() {
    let tmp = tempfile::tempdir().unwrap();
    let dicom = phantom_dicom(tmp.path(), 5);
    // The identifiers, read back from the series itself.
    let mut needles: Vec<String> = Vec::new();
    for f in std::fs::read_dir(&dicom).unwrap().flatten() {
        let obj = dicom_object::open_file(f.path()).unwrap();
        for tag in [
            dicom_dictionary_std::tags::PATIENT_NAME,
            dicom_dictionary_std::tags::PATIENT_ID,
            dicom_dictionary_std::tags::PATIENT_BIRTH_DATE,
            dicom_dictionary_std::tags::STUDY_INSTANCE_UID,
            dicom_dictionary_std::tags::SERIES_INSTANCE_UID,
            dicom_dictionary_std::tags::SOP_INSTANCE_UID,
            dicom_dictionary_std::tags::FRAME_OF_REFERENCE_UID,
        ] {
            if let Ok(e) = obj.element(tag) {
                let v = e.to_str().unwrap().trim_end_matches(['\0', ' ']).to_string();
                if v.len() >= 3 {
                    needles.push(v);
                }
            }
        }
    }
    needles.sort();
    needles.dedup();
    assert!(needles.iter().any(|n| n.contains("PHANTOM^SEED5")), "{needles:?}");
    needles.push("SEED5 PHANTOM".into()); // the name as the report would print it
    let out = tmp.path().join("out");
    let o = portplan(&[
        "run",
        dicom.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--anonymise",
        "--procedure",
        concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/cabg.toml"),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let files = files_under(&out);
    assert!(
        files.iter().any(|f| f.ends_with("ingest/manifest.json")) && files.iter().any(|f| f.ends_with("report.pdf"))
    );
    for f in &files {
        for t in texts_of(f) {
            for n in &needles {
                assert!(!t.contains(n.as_str()), "{} holds the identifier {n:?}", f.display());
            }
        }
    }
}

mod readers_fuzz {
    //! A bounded proptest harness for the artifact readers: damaged `volume.bin`, `.nii` and `.nii.gz` files (bytes
    //! overwritten, mostly in the header, and truncation) are errors, never panics or huge allocations. 256 cases
    //! per run, each a few KiB.
    use portplan::volume::{Geometry, Volume};
    use proptest::prelude::*;

    fn base() -> (Vec<u8>, Vec<u8>, Vec<u8>) {
        let g = Geometry {
            dims: [6, 5, 4],
            spacing: [0.7, 0.8, 2.5],
            origin: [-10.0, 20.0, 30.0],
            axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        };
        let hu = ndarray::Array3::from_shape_fn(g.shape(), |(k, j, i)| (k * 100 + j * 10 + i) as i16 - 500);
        let mut bin = Vec::new();
        portplan::pipeline::write_volume_bin(&mut bin, &Volume { geometry: g.clone(), hu: hu.clone() }).unwrap();
        let labels: Vec<u8> = hu.iter().map(|&v| (v.rem_euclid(7)) as u8).collect();
        let gz = portplan::nifti::encode_nii_gz(&g, &labels, "fuzz");
        let mut nii = Vec::new();
        std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(&gz[..]), &mut nii).unwrap();
        (bin, nii, gz)
    }

    fn damage(mut b: Vec<u8>, edits: &[(prop::sample::Index, u8, bool)], cut: Option<prop::sample::Index>) -> Vec<u8> {
        for (at, v, in_header) in edits {
            let i = if *in_header { at.index(b.len().min(400)) } else { at.index(b.len()) };
            b[i] = *v;
        }
        if let Some(c) = cut {
            b.truncate(c.index(b.len()));
        }
        b
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, max_shrink_iters: 256, ..ProptestConfig::default() })]
        #[test]
        fn damaged_artifacts_are_errors_not_panics(
            edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>(), any::<bool>()), 1..12),
            cut in prop::option::of(any::<prop::sample::Index>()),
        ) {
            let (bin, nii, gz) = base();
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("volume.bin");
            std::fs::write(&p, damage(bin, &edits, cut)).unwrap();
            if let Ok(v) = portplan::pipeline::read_volume_bin(&p) {
                prop_assert_eq!(v.hu.len(), v.geometry.len());
            }
            for (name, bytes) in [("l.nii", nii), ("l.nii.gz", gz)] {
                let p = dir.path().join(name);
                std::fs::write(&p, damage(bytes, &edits, cut)).unwrap();
                let _ = portplan::nifti::read(&p);
                if let Ok((g, a)) = portplan::nifti::read_labels(&p) {
                    prop_assert_eq!(a.len(), g.len());
                }
            }
        }
    }
}

/// `segment --trace` prints the stage's intermediate findings to stderr and changes nothing else: the same labels,
/// ribs.json and cache key as without it (issue 19: a config option, not an environment variable the stage reads).
#[test]
fn segment_trace_prints_findings_and_changes_no_output() {
    let tmp = tempfile::tempdir().unwrap();
    let dicom = phantom_dicom(tmp.path(), 9);
    let out = tmp.path().join("out");
    let (d, o) = (dicom.to_str().unwrap(), out.to_str().unwrap());
    let quiet = run_ok(&["segment", d, "--out", o]);
    assert!(!quiet.contains("cand "), "no trace without --trace: {quiet}");
    let read = |f: &str| std::fs::read(out.join("segment").join(f)).unwrap();
    let key = |m: Vec<u8>| serde_json::from_slice::<serde_json::Value>(&m).unwrap()["key"].clone();
    let (labels, ribs, k0) = (read("labels.nii.gz"), read("ribs.json"), key(read("manifest.json")));
    let traced = run_ok(&["segment", d, "--out", o, "--force", "--trace"]);
    assert!(traced.contains("cand ") && traced.contains("segment: computed"), "{traced}");
    assert_eq!(read("labels.nii.gz"), labels);
    assert_eq!(read("ribs.json"), ribs);
    assert_eq!(key(read("manifest.json")), k0, "the trace is not part of the key");
}
