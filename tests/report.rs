//! The report stage: the PDF parses (poppler), has the pages and the recommended ports in its text, the figures
//! have their sizes, rendering is deterministic, `--anonymise` removes the patient, a run on the shared series
//! writes every file, and batch mode carries on past a broken study.
//!
//! Text and page counts come from poppler's `pdftotext`/`pdfinfo` (Debian `poppler-utils`, installed by
//! `.ci/run`): an independent reader, not the writer's own idea of its output. Without poppler the PDF checks say
//! SKIPPED, except under CI where its absence is an error.

mod common;

use std::path::Path;
use std::process::Command;

use ndarray::Array3;
use portplan::fit::{Anatomy, BodySurface};
use portplan::ingest::StudyMeta;
use portplan::labels::{self, Side};
use portplan::procedure::ProcedureKind;
use portplan::report::pdf::{figure_over_blank_half, PageUse, PdfDate};
use portplan::report::{self, PlanStatus, PlanView, ReportInput, ReportOptions, StageWarnings};
use portplan::segment::{RibInfo, RibsReport};
use portplan::volume::{Geometry, Volume};

/// Run a poppler tool on a PDF file; None (with SKIPPED) when poppler is not installed outside CI.
fn poppler(tool: &str, args: &[&str], pdf: &Path) -> Option<String> {
    match Command::new(tool).args(args).arg(pdf).arg("-").output() {
        Ok(o) => {
            assert!(o.status.success(), "{tool} failed on {}: {}", pdf.display(), String::from_utf8_lossy(&o.stderr));
            Some(String::from_utf8_lossy(&o.stdout).to_string())
        }
        Err(e) => {
            if std::env::var_os("CI").is_some() {
                panic!("{tool} is needed under CI (apt-get install poppler-utils): {e}");
            }
            eprintln!("SKIPPED: {tool} not found (apt-get install poppler-utils); PDF text checks not run");
            None
        }
    }
}

fn pdf_text(pdf: &Path) -> Option<String> {
    poppler("pdftotext", &["-layout"], pdf)
}

fn pdf_pages(pdf: &Path) -> Option<usize> {
    let out = match Command::new("pdfinfo").arg(pdf).output() {
        Ok(o) => String::from_utf8_lossy(&o.stdout).to_string(),
        Err(_) => return poppler("pdfinfo", &[], pdf).map(|_| 0),
    };
    out.lines().find_map(|l| l.strip_prefix("Pages:").map(|n| n.trim().parse().expect("a page count")))
}

/// A small synthetic chest: a body cylinder, a sternum and two pairs of "ribs" (arcs of bone), with labels.
fn synthetic() -> (Volume, Array3<u8>, RibsReport, StudyMeta) {
    let g = Geometry {
        dims: [160, 140, 60],
        spacing: [2.0, 2.0, 3.0],
        origin: [-160.0, -150.0, -90.0],
        axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    };
    let mut hu = Array3::<i16>::from_elem(g.shape(), -1000);
    let mut lab = Array3::<u8>::zeros(g.shape());
    let mut ribs = Vec::new();
    for (n, zc) in [(4u8, 0.0f64), (5, -30.0)] {
        for side in Side::BOTH {
            let mut centreline = Vec::new();
            for t in 0..40 {
                let a = t as f64 / 39.0 * 2.6;
                centreline.push([side.sign() * 110.0 * a.sin(), -100.0 * a.cos() + 20.0, zc - 10.0 * a]);
            }
            ribs.push(RibInfo {
                side,
                number: Some(n),
                label: if side == Side::Left { 91 + n } else { 103 + n },
                voxel_count: 0,
                centreline,
                bbox: [[0.0; 3]; 2],
                confidence: 0.9,
                reason: format!("synthetic rib {n}"),
                head_z: None,
            });
        }
    }
    for ((k, j, i), h) in hu.indexed_iter_mut() {
        let p = g.index_to_lps([i as f64, j as f64, k as f64]);
        if (p[0] / 140.0).powi(2) + ((p[1] - 10.0) / 120.0).powi(2) < 1.0 {
            *h = 40;
            lab[[k, j, i]] = labels::BODY;
        }
        if p[0].abs() < 12.0 && (p[1] + 95.0).abs() < 6.0 {
            *h = 700;
            lab[[k, j, i]] = labels::STERNUM;
        }
        for r in &ribs {
            if r.centreline.iter().any(|c| (c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2) + (c[2] - p[2]).powi(2) < 36.0)
            {
                *h = 900;
                lab[[k, j, i]] = r.label;
            }
        }
    }
    let meta = StudyMeta {
        patient_name: "Testperson^Erika".into(),
        patient_id: "PID-4711".into(),
        patient_sex: "F".into(),
        patient_age: "070Y".into(),
        study_date: "20210304".into(),
        study_description: "synthetic chest".into(),
        modality: "CT".into(),
        ..Default::default()
    };
    let report = RibsReport {
        numbering: None,
        format_version: 1,
        ribs,
        ics: vec![],
        vertebral_levels: None,
        warnings: vec!["right rib 12 not found".into()],
    };
    (Volume { geometry: g, hu }, lab, report, meta)
}

fn anatomy() -> Anatomy {
    Anatomy {
        format_version: 1,
        ics: vec![],
        reference_lines: vec![],
        lima: None,
        lad: None,
        heart: None,
        coronary_calcium: vec![],
        coronary_calcium_threshold_hu: portplan::fit::coronary::CALCIUM_HU,
        body: BodySurface::default(),
        abdomen: None,
        warnings: vec!["LIMA not estimated: synthetic".into()],
    }
}

fn options(anonymise: bool) -> ReportOptions {
    ReportOptions {
        anonymise,
        date: PdfDate::from_dicom("20210304").unwrap(),
        procedure_name: "cabg".into(),
        procedure_kind: ProcedureKind::Cabg,
        procedure_description: "test".into(),
        config_key: "0123456789abcdef".into(),
        tool_version: "test".into(),
    }
}

fn build(plan: &PlanStatus, anonymise: bool) -> report::Report {
    let (v, lab, ribs, meta) = synthetic();
    let a = anatomy();
    let o = options(anonymise);
    let warnings = vec![
        StageWarnings { stage: "segment".into(), warnings: ribs.warnings.clone() },
        StageWarnings { stage: "fit".into(), warnings: a.warnings.clone() },
    ];
    let input = ReportInput {
        volume: &v,
        meta: &meta,
        labels: &lab,
        ribs: &ribs,
        anatomy: &a,
        plan,
        warnings: &warnings,
        options: &o,
    };
    report::build(&input).expect("the report builds")
}

fn write_pdf(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn report_with_a_plan_has_ports_warnings_charts_and_is_deterministic() {
    let plan = PlanStatus::Present(Box::new(PlanView::example_cabg([0.0, -60.0, -20.0])));
    let r = build(&plan, false);
    let again = build(&plan, false);
    assert_eq!(r.pdf, again.pdf, "two renders of the same inputs are byte-identical");
    let names: Vec<&str> = r.figures.iter().map(|(n, _)| n.as_str()).collect();
    for want in [
        "pairs_index",
        "pairs_clearance",
        "pairs_angles",
        "pairs_cgci",
        "coronal",
        "rib_cage_3d",
        "axial_port1",
        "axial_port3",
    ] {
        assert!(names.contains(&want), "figure {want} missing from {names:?}");
    }
    for (n, img) in &r.figures {
        assert!(img.width() >= 1200, "{n} is {} px wide", img.width());
        assert!(img.height() >= 400, "{n} is {} px tall", img.height());
    }
    let dir = tempfile::tempdir().unwrap();
    let pdf = write_pdf(dir.path(), "r.pdf", &r.pdf);
    // To look at it: REPORT_TEST_OUT=/some/folder cargo test --release --test report
    if let Some(keep) = std::env::var_os("REPORT_TEST_OUT") {
        std::fs::create_dir_all(&keep).unwrap();
        std::fs::write(Path::new(&keep).join("example_plan.pdf"), &r.pdf).unwrap();
        for (n, img) in &r.figures {
            img.save(Path::new(&keep).join(format!("{n}.png"))).unwrap();
        }
    }
    let Some(text) = pdf_text(&pdf) else { return };
    let flat = text.split_whitespace().collect::<Vec<_>>().join(" ");
    for needle in [
        "left 3rd ICS, 1.5 cm medial to the anterior axillary line",
        "left 6th ICS, on the anterior axillary line",
        "Verification: PASSED",
        "segment: right rib 12 not found",
        "fit: LIMA not estimated: synthetic",
        "Erika Testperson",
        "PID-4711",
        "2021-03-04",
        "0123456789abcdef",
    ] {
        assert!(flat.contains(needle), "PDF text lacks {needle:?}:\n{flat}");
    }
    let pages = pdf_pages(&pdf).unwrap();
    assert_eq!(pages, r.summary["pages"].as_u64().unwrap() as usize);
    assert!(pages >= 4, "{pages} pages");
}

#[test]
fn anonymised_report_has_no_patient_name_or_id_anywhere() {
    let r = build(&PlanStatus::Absent("the plan stage failed: no feasible pair".into()), true);
    let raw = String::from_utf8_lossy(&r.pdf);
    for secret in ["Testperson", "Erika", "PID-4711", "070Y"] {
        assert!(!raw.contains(secret), "{secret} in the PDF bytes");
        assert!(!r.text.iter().flatten().any(|t| t.contains(secret)), "{secret} in the PDF text");
        assert!(!r.summary.to_string().contains(secret), "{secret} in summary.json");
    }
    let dir = tempfile::tempdir().unwrap();
    let pdf = write_pdf(dir.path(), "a.pdf", &r.pdf);
    let Some(text) = pdf_text(&pdf) else { return };
    assert!(!text.contains("Testperson") && !text.contains("PID-4711"));
    let flat = text.split_whitespace().collect::<Vec<_>>().join(" ");
    assert!(flat.contains("No plan is available: the plan stage failed: no feasible pair"), "{flat}");
    assert!(flat.contains("anonymised"));
    let info = Command::new("pdfinfo").arg(&pdf).output().unwrap();
    assert!(!String::from_utf8_lossy(&info.stdout).contains("Testperson"), "the PDF title carries no name");
}

#[test]
fn pinned_date_is_the_only_difference() {
    let plan = PlanStatus::Absent("none".into());
    let (v, lab, ribs, meta) = synthetic();
    let a = anatomy();
    let mut o = options(false);
    let render = |o: &ReportOptions| {
        report::build(&ReportInput {
            volume: &v,
            meta: &meta,
            labels: &lab,
            ribs: &ribs,
            anatomy: &a,
            plan: &plan,
            warnings: &[],
            options: o,
        })
        .unwrap()
        .pdf
    };
    let one = render(&o);
    o.date = PdfDate::from_dicom("20250101").unwrap();
    let two = render(&o);
    assert_ne!(one, two, "the date is written into the PDF");
    assert_eq!(two, render(&o), "and with the date pinned the bytes repeat");
    let dir = tempfile::tempdir().unwrap();
    let (p1, p2) = (write_pdf(dir.path(), "1.pdf", &one), write_pdf(dir.path(), "2.pdf", &two));
    let (Some(t1), Some(t2)) = (pdf_text(&p1), pdf_text(&p2)) else { return };
    assert_eq!(t1.replace("2021-03-04", "DATE"), t2.replace("2025-01-01", "DATE").replace("2021-03-04", "DATE"));
    let info = Command::new("pdfinfo").args(["-isodates"]).arg(&p2).output().unwrap();
    let info = String::from_utf8_lossy(&info.stdout);
    assert!(info.lines().any(|l| l.starts_with("CreationDate:") && l.contains("2025-01-01")), "{info}");
}

/// The run on the shared chest series through batch mode: one broken study beside it; every file is written for
/// the good one, the broken one is listed with why, and the good report names the patient (not anonymised).
#[test]
fn batch_run_on_the_shared_chest_series_carries_on_past_a_broken_study() {
    let Some(chest) = common::shared_ct("chest-midrc-419639-000082") else { return };
    let dir = tempfile::tempdir().unwrap();
    let studies = dir.path().join("studies");
    std::fs::create_dir_all(studies.join("broken")).unwrap();
    // A file that claims to be DICOM and is not.
    let mut junk = vec![0u8; 128];
    junk.extend_from_slice(b"DICM");
    junk.extend_from_slice(&[0xFF; 64]);
    std::fs::write(studies.join("broken/slice1.dcm"), &junk).unwrap();
    std::os::unix::fs::symlink(&chest, studies.join("chest")).unwrap();
    let out = dir.path().join("out");
    let t = std::time::Instant::now();
    let o = common::portplan(&[
        "run",
        studies.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--procedure",
        concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/cabg.toml"),
    ]);
    let secs = t.elapsed().as_secs_f64();
    let log = common::text(&o);
    assert!(!o.status.success(), "a failed study makes the batch exit non-zero:\n{log}");
    let csv = std::fs::read_to_string(out.join("summary.csv")).expect("summary.csv");
    let md = std::fs::read_to_string(out.join("summary.md")).expect("summary.md");
    assert!(csv.lines().any(|l| l.starts_with("broken,failed,")), "{csv}");
    assert!(csv.lines().any(|l| l.starts_with("chest,ok,")), "{csv}\n{log}");
    // Issue 18.9: one column per fact, the skin incisions in LPS mm and named so.
    let header = csv.lines().next().unwrap();
    assert!(
        header.starts_with(
            "study,status,seconds,pages,pair,verified,objective,clearance_mm,port1_role,port1_skin_lps_x_mm"
        ),
        "{header}"
    );
    let chest: Vec<&str> = csv.lines().find(|l| l.starts_with("chest,")).unwrap().split(',').collect();
    assert_eq!(chest.len(), header.split(',').count(), "{csv}");
    assert!(chest[4].contains(" / ") && chest[5] == "true", "pair and verified: {chest:?}");
    assert!(chest[6].parse::<f64>().is_ok() && chest[7].parse::<f64>().is_ok(), "objective, clearance: {chest:?}");
    assert_eq!(chest[8], "robot's right instrument");
    assert!(chest[9].parse::<f64>().is_ok(), "skin x: {chest:?}");
    assert!(
        !log.contains("fit: up to date, nothing to do (key") || log.matches("fit: up to date").count() <= 1,
        "{log}"
    );
    assert!(md.contains("| broken | failed |"), "{md}");
    let rep = out.join("chest/report");
    for f in ["report.pdf", "summary.json", "manifest.json", "coronal.png", "rib_cage_3d.png"] {
        let p = rep.join(f);
        assert!(p.is_file() && std::fs::metadata(&p).unwrap().len() > 100, "{} missing", p.display());
    }
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(rep.join("summary.json")).unwrap()).unwrap();
    for f in summary["figures"].as_array().unwrap() {
        let name = f["name"].as_str().unwrap();
        let img = image::open(rep.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(img.width() as u64, f["width"].as_u64().unwrap());
        assert!(img.width() >= 1200, "{name}");
    }
    eprintln!("batch run (2 studies, every stage) took {secs:.1} s");
    assert_no_figure_over_a_blank_half(&summary, "chest-midrc-419639-000082");
    let Some(text) = pdf_text(&rep.join("report.pdf")) else { return };
    assert!(text.contains("MIDRC-RICORD-1A-419639-000082"), "the patient is named");
    assert!(text.contains("2002-08-02"), "the scan date");
    assert_eq!(pdf_pages(&rep.join("report.pdf")).unwrap(), summary["pages"].as_u64().unwrap() as usize);
}

/// Build with a procedure kind and an anatomy of the caller's.
fn build_as(plan: &PlanStatus, kind: ProcedureKind, a: &Anatomy) -> report::Report {
    let (v, lab, ribs, meta) = synthetic();
    let mut o = options(false);
    o.procedure_kind = kind;
    let input = ReportInput {
        volume: &v,
        meta: &meta,
        labels: &lab,
        ribs: &ribs,
        anatomy: a,
        plan,
        warnings: &[StageWarnings { stage: "fit".into(), warnings: vec!["LAD: groove traced over 3 levels".into()] }],
        options: &o,
    };
    report::build(&input).expect("the report builds")
}

fn flat_text(r: &report::Report, name: &str) -> Option<String> {
    let dir = tempfile::tempdir().unwrap();
    let pdf = write_pdf(dir.path(), name, &r.pdf);
    pdf_text(&pdf).map(|t| t.split_whitespace().collect::<Vec<_>>().join(" "))
}

/// Issue 18.1: every side word says whose side it is: the robot's instrument or the patient's side; no bare
/// "right ICS" or "R3 / L6" that reads as the patient's right.
#[test]
fn side_words_name_the_robot_and_the_patient() {
    let plan = PlanStatus::Present(Box::new(PlanView::example_cabg([0.0, -60.0, -20.0])));
    let r = build(&plan, false);
    let drawn = r.text.iter().flatten().cloned().collect::<Vec<_>>().join(" ");
    assert!(drawn.contains("robot's right instrument: patient's left 3rd ICS"), "{drawn}");
    assert!(drawn.contains("robot's left instrument: patient's left 6th ICS"), "{drawn}");
    for bare in [" right ICS", " left ICS ", "R3 / L6", "right instrument port (left"] {
        assert!(!drawn.contains(bare), "bare side word {bare:?} in the PDF:\n{drawn}");
    }
    let ports = r.summary["plan"]["ports"].as_array().unwrap();
    assert_eq!(ports[0]["role"], "robot's right instrument");
    assert!(ports[0]["description"].as_str().unwrap().starts_with("patient's left 3rd ICS"));
    // summary.json names its positions with unit and frame, skin incision included.
    assert!(ports[0]["skin_incision_lps_mm"].is_array() && ports[0]["deep_point_lps_mm"].is_array(), "{ports:?}");
    assert_eq!(r.summary["plan"]["frame"], "DICOM LPS, mm");
    if let Some(flat) = flat_text(&r, "sides.pdf") {
        assert!(flat.contains("P1 robot's right instrument: patient's left 3rd ICS"), "{flat}");
        assert!(flat.contains("Skin incision") && flat.contains("Deep point"), "{flat}");
        assert!(flat.contains("the 3rd ICS: from the sternal angle"), "the ICS counted from the angle: {flat}");
    }
}

/// Issue 18.2: a plan that fails its verification is not recommended, says which check failed with its values
/// and what to do; summary.json says so (the runner turns it into exit code 5).
#[test]
fn failed_verification_is_not_recommended() {
    let mut view = PlanView::example_cabg([0.0, -60.0, -20.0]);
    let v = view.verification.as_mut().unwrap();
    v.passed = false;
    v.failed = vec!["robot's right arm at the gallbladder centre: theta6 -98.5 deg, outside the joint limits".into()];
    v.advice = vec!["Do not place ports from this plan.".into()];
    let plan = PlanStatus::Present(Box::new(view));
    let r = build(&plan, false);
    assert_eq!(r.summary["plan"]["recommended"], false);
    let why = r.summary["plan"]["not_recommended_because"].as_str().unwrap();
    assert!(why.contains("theta6 -98.5 deg"), "{why}");
    let drawn = r.text[0].join(" ");
    assert!(drawn.contains("PORTS NOT RECOMMENDED"), "{drawn}");
    assert!(!drawn.contains("Recommended ports"), "a failed plan is never headed as recommended: {drawn}");
    let err = report::NotRecommended::from_summary(&r.summary, Path::new("r.pdf")).expect("not recommended");
    assert_eq!(portplan::error::exit_code(&anyhow::Error::new(err)), portplan::error::EXIT_NOT_RECOMMENDED);
    if let Some(flat) = flat_text(&r, "failed.pdf") {
        assert!(flat.contains("Not recommended: verification failed: robot's right arm at the gallbladder"), "{flat}");
        assert!(flat.contains("What to do: Do not place ports from this plan."), "{flat}");
    }
    let ok = build(&PlanStatus::Present(Box::new(PlanView::example_cabg([0.0, -60.0, -20.0]))), false);
    assert_eq!(ok.summary["plan"]["recommended"], true);
    assert!(report::NotRecommended::from_summary(&ok.summary, Path::new("r.pdf")).is_none());
}

/// Issue 18.4: the angles chart's axis holds the negative angles (LAD elevations of -4 to -28 degrees in the
/// example) and the preferred values.
#[test]
fn angles_chart_axis_holds_negative_angles() {
    let p = PlanView::example_cabg([0.0, -60.0, -20.0]);
    let lowest = p.pairs.iter().flat_map(|q| q.angles.iter()).map(|a| a.value_rad.to_degrees()).fold(0.0, f64::min);
    assert!(lowest < -20.0, "the example has negative angles: {lowest}");
    let (y0, y1) = report::charts::angle_axis_deg(&p);
    assert!(y0 <= lowest - 5.0 + 1e-9 && y1 >= 75.0, "axis {y0}..{y1} against lowest {lowest}");
}

/// Issue 18.6: the abdominal report shows no LIMA, LAD, heart or coronary calcium, and its Pareto legend one
/// "chosen".
#[test]
fn abdominal_report_shows_only_its_procedure() {
    use portplan::report::view::{AbdominalView, SchemeView};
    let mut view = PlanView::example_cabg([0.0, -60.0, -20.0]);
    view.pairs.clear();
    view.chosen_pair = None;
    for p in &mut view.ports {
        p.ics = None;
    }
    let scheme = |name: &str, gdi: f64| SchemeView {
        name: name.into(),
        values: vec![("GDI".into(), gdi), ("CI (deg)".into(), 40.0)],
        ports: vec![],
    };
    view.abdominal = Some(AbdominalView {
        objectives: ["GDI".into(), "CI (deg)".into()],
        minimise: [true, true],
        front: vec![[-8.0, 41.0], [-7.5, 39.0]],
        chosen: Some([-8.0, 41.0]),
        schemes: vec![scheme("chosen set-up", -8.0), scheme("Scheme I", -6.0)],
    });
    let mut a = anatomy();
    let lad = portplan::fit::TargetCurve {
        name: "LAD".into(),
        curve: vec![[10.0, -40.0, -20.0], [20.0, -30.0, -40.0]],
        targets: vec![[15.0, -35.0, -30.0]],
        provenance: portplan::fit::Provenance::Automatic("test".into()),
    };
    a.lima = Some(portplan::fit::TargetCurve { name: "LIMA".into(), ..lad.clone() });
    a.lad = Some(lad);
    let r = build_as(&PlanStatus::Present(Box::new(view)), ProcedureKind::Abdominal, &a);
    let drawn = r.text.iter().flatten().cloned().collect::<Vec<_>>().join(" ");
    for word in ["LIMA", "LAD", "heart", "Heart", "coronary"] {
        assert!(!drawn.contains(word), "{word:?} in the abdominal report:\n{drawn}");
    }
    assert!(drawn.contains("CABG targets"), "the left-out fit warning is counted: {drawn}");
    assert!(r.figures.iter().any(|(n, _)| n == "pareto"));
}

/// Issue 18.7: plan, report and run refuse to guess the procedure, and every option of every command has help.
#[test]
fn procedure_is_required_and_every_option_has_help() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    for cmd in ["plan", "report", "run"] {
        let o = common::portplan(&[cmd, d, "--out", d]);
        assert_eq!(o.status.code(), Some(2), "{cmd} without --procedure: {}", common::text(&o));
        assert!(common::text(&o).contains("--procedure"), "{}", common::text(&o));
    }
    for cmd in ["info", "ingest", "segment", "fit", "phantom", "demo", "plan", "report", "run"] {
        let o = common::portplan(&["help", cmd]);
        assert!(o.status.success());
        let help = String::from_utf8_lossy(&o.stdout).to_string();
        for line in help.lines() {
            let t = line.trim();
            let is_item = t.starts_with('-') || (t.starts_with('<') && line.starts_with("  "));
            if !is_item {
                continue;
            }
            // "--out <OUT>  Output folder ..." : a flag (and its value name), then two spaces and the help.
            let has_text = t.split("  ").filter(|s| !s.trim().is_empty()).count() >= 2;
            assert!(has_text, "`portplan {cmd}`: {t:?} has no help text:\n{help}");
        }
    }
}

/// The 5 mm chest's ribs are numbered right, but the vertebral cross-check (discs: no foramen pattern stands out at
/// 5 mm) disagrees at ribs 1-2, which lowers the left ribs' confidence below 0.7: the plan and page 1 say to count the
/// ribs on the CT before marking the ports.
#[test]
fn ports_on_unsure_rib_numbers_are_flagged_in_plan_json_and_on_page_1() {
    let Some(dir) = common::shared_ct("chest-lungdx-a0001") else { return };
    let out = tempfile::tempdir().unwrap();
    let o = common::portplan(&[
        "run",
        dir.to_str().unwrap(),
        "--out",
        out.path().to_str().unwrap(),
        "--procedure",
        concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/cabg.toml"),
    ]);
    let text = common::text(&o);
    let plan: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.path().join("plan/plan.json")).expect(&text)).unwrap();
    let flag = &plan["rib_numbering"];
    assert_eq!(flag["sure"], false, "{flag}");
    assert!(flag["confidence"].as_f64().unwrap() < 0.7, "{flag}");
    assert!(flag["message"].as_str().unwrap().contains("count the ribs on the CT"), "{flag}");
    // The robustness of the best pairs (issue 17): in plan.json, on page 1, and as a section with its table.
    let rob = plan["robustness"].as_array().unwrap();
    assert!(!rob.is_empty() && rob.iter().all(|r| r["outcomes"].as_array().unwrap().len() == 18), "{rob:?}");
    if let Some(p1) = poppler("pdftotext", &["-layout", "-f", "1", "-l", "1"], &out.path().join("report/report.pdf")) {
        assert!(p1.contains("RIB NUMBERING NOT SURE"), "page 1: {p1}");
        // Said once, as the box's title, not again as the start of its text.
        assert_eq!(p1.matches("RIB NUMBERING NOT SURE").count(), 1, "page 1: {p1}");
        assert!(p1.contains("Robustness"), "page 1: {p1}");
        // Page 1 holds both ports in full, down to each one's deep point (the warning box notwithstanding).
        assert_eq!(p1.matches("Deep point").count(), 2, "page 1: {p1}");
        assert_eq!(p1.contains("FRAGILE"), rob[0]["fragile"].as_bool().unwrap(), "page 1: {p1}");
    }
    if let Some(all) = pdf_text(&out.path().join("report/report.pdf")) {
        assert!(all.contains("Robustness of the best pairs") && all.contains("LAD 10 mm anteriorly"), "{all}");
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.path().join("report/summary.json")).unwrap()).unwrap();
    assert_no_figure_over_a_blank_half(&summary, "chest-lungdx-a0001");
}

/// Issue 17: no page but the last holds a figure above a blank half page, by the layout that `summary.json`
/// records (each page's blocks and the fraction of its printable height used, measured from what was drawn); every
/// figure is on exactly one page, and the layout has the PDF's page count.
fn assert_no_figure_over_a_blank_half(summary: &serde_json::Value, what: &str) {
    let pages: Vec<PageUse> = serde_json::from_value(summary["layout"].clone()).expect("summary.json has the layout");
    assert_eq!(pages.len() as u64, summary["pages"].as_u64().unwrap(), "{what}");
    let table: Vec<String> = pages
        .iter()
        .enumerate()
        .map(|(i, p)| format!("page {:2}: {:3.0}% used, figures {:?}", i + 1, 100.0 * p.used, p.figures()))
        .collect();
    let table = table.join("\n");
    eprintln!("{what}:\n{table}");
    let bad = figure_over_blank_half(&pages);
    assert!(bad.is_empty(), "{what}: page(s) {bad:?} hold a figure above a blank half page:\n{table}");
    let mut drawn: Vec<&str> = pages.iter().flat_map(|p| p.figures()).collect();
    let mut listed: Vec<&str> = summary["figures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["name"].as_str().unwrap().trim_end_matches(".png"))
        .collect();
    drawn.sort();
    listed.sort();
    assert_eq!(drawn, listed, "{what}: each figure on one page");
}

/// Issue 17, on the synthetic chest: a plan, a plan that failed its verification, no plan, and the abdominal plan.
#[test]
fn no_page_holds_a_figure_over_a_blank_half_in_any_variant() {
    let mut failed = PlanView::example_cabg([0.0, -60.0, -20.0]);
    failed.verification.as_mut().unwrap().passed = false;
    failed.verification.as_mut().unwrap().failed = vec!["port_sites: 1.2 mm from rib_left_4 (at least 4.0 mm)".into()];
    let mut none_feasible = PlanView::example_cabg([0.0, -60.0, -20.0]);
    none_feasible.ports.clear();
    none_feasible.chosen_pair = None;
    for q in &mut none_feasible.pairs {
        q.feasible = false;
        q.reason = "clearance 12 mm below 20 mm".into();
    }
    let variants = [
        ("plan", PlanStatus::Present(Box::new(PlanView::example_cabg([0.0, -60.0, -20.0])))),
        ("failed verification", PlanStatus::Present(Box::new(failed))),
        ("no feasible pair", PlanStatus::Present(Box::new(none_feasible))),
        ("no plan", PlanStatus::Absent("the plan stage failed".into())),
    ];
    for (what, plan) in &variants {
        let r = build(plan, false);
        assert_eq!(serde_json::to_value(&r.layout).unwrap(), r.summary["layout"]);
        assert_no_figure_over_a_blank_half(&r.summary, what);
    }
}

/// Issue 17, on the phantom: `portplan demo` (every stage) writes a report with no figure above a blank half page.
#[test]
fn the_demo_report_has_no_figure_over_a_blank_half_page() {
    let out = tempfile::tempdir().unwrap();
    let o = common::portplan(&["demo", "--out", out.path().to_str().unwrap()]);
    assert!(o.status.success(), "{}", common::text(&o));
    let rep = out.path().join("report");
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(rep.join("summary.json")).unwrap()).unwrap();
    assert_no_figure_over_a_blank_half(&summary, "demo (phantom)");
    if let Some(pages) = pdf_pages(&rep.join("report.pdf")) {
        assert_eq!(pages as u64, summary["pages"].as_u64().unwrap());
    }
}
