//! Batch mode: the study folders of a batch ([`batch_studies`]: sub-folders holding DICOM when the folder itself
//! holds none), every stage on each study into `OUT/<study>/` carrying on past a study that fails, and the summary
//! (`OUT/summary.csv`, `OUT/summary.md`; one [`BatchRow`] per study, written atomically).
//!
//! It only runs the studies and summarises them: each study is an ordinary run ([`Runner::report`]) of its own.

use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use serde::Serialize;

use super::fit::FitOptions;
use super::lock::OutLock;
use super::report::{ReportConfig, StageFailed};
use super::runner::Runner;
use crate::ingest::{self, IngestConfig};
use crate::procedure::Procedure;

/// The study folders of a batch: when `dir` holds no DICOM file itself but some of its sub-folders do (anywhere
/// below them), those sub-folders, sorted by name; otherwise None (a single study).
pub fn batch_studies(dir: &Path) -> Option<Vec<PathBuf>> {
    let entries: Vec<PathBuf> = fs::read_dir(dir).ok()?.flatten().map(|e| e.path()).collect();
    if entries.iter().any(|p| p.is_file() && ingest::is_dicom_file(p)) {
        return None;
    }
    let mut studies: Vec<PathBuf> = entries
        .into_iter()
        .filter(|p| p.is_dir())
        .filter(|p| ingest::list_files(p).map(|fs_| fs_.iter().any(|f| ingest::is_dicom_file(f))).unwrap_or(false))
        .collect();
    studies.sort();
    (!studies.is_empty()).then_some(studies)
}

/// One row of the batch summary.
#[derive(Debug, Clone, Serialize)]
pub struct BatchRow {
    pub study: String,
    /// The study ran and its ports are recommended (false also when the plan failed its verification).
    pub ok: bool,
    pub seconds: f64,
    pub pages: Option<u64>,
    /// The recommended ports in words, or why there is no plan.
    pub plan: String,
    /// The chosen pair ("2 / 7": ICS of the robot's right / left instrument), empty for the abdominal plan.
    pub pair: String,
    /// Whether the independent verification passed (None: no plan).
    pub verified: Option<bool>,
    pub objective: Option<f64>,
    pub clearance_mm: Option<f64>,
    /// Each port's role and skin incision (LPS mm).
    pub ports: Vec<(String, Option<[f64; 3]>)>,
    pub warnings: usize,
    pub report: Option<String>,
    /// Why the study failed (the error chain), or why its ports are not recommended.
    pub error: Option<String>,
}

/// Port slots in `summary.csv` (the abdominal plan has three ports, the CABG two).
pub const BATCH_PORT_COLUMNS: usize = 3;

impl BatchRow {
    /// The row of a study that has not (yet) succeeded: no plan, no report.
    fn new(study: String, seconds: f64) -> BatchRow {
        BatchRow {
            study,
            ok: false,
            seconds,
            pages: None,
            plan: String::new(),
            pair: String::new(),
            verified: None,
            objective: None,
            clearance_mm: None,
            ports: vec![],
            warnings: 0,
            report: None,
            error: None,
        }
    }

    /// The row of a study that failed with `error`; `reported` when its report was written all the same.
    fn failed(study: String, seconds: f64, error: String, reported: bool) -> BatchRow {
        let report = reported.then(|| format!("{study}/report/report.pdf"));
        BatchRow { report, error: Some(error), ..BatchRow::new(study, seconds) }
    }

    /// The row of a study whose report was written, from the report's `summary.json`.
    fn reported(study: String, seconds: f64, s: &serde_json::Value) -> BatchRow {
        let plan = match s["plan"]["ports"].as_array() {
            Some(ports) if !ports.is_empty() => ports
                .iter()
                .map(|p| format!("{}: {}", p["role"].as_str().unwrap_or(""), p["description"].as_str().unwrap_or("")))
                .collect::<Vec<_>>()
                .join("; "),
            _ => format!("no plan: {}", s["plan"]["absent"].as_str().unwrap_or("no feasible set-up")),
        };
        let warnings = s["warnings"]
            .as_array()
            .map(|a| a.iter().map(|w| w["warnings"].as_array().map(|x| x.len()).unwrap_or(0)).sum())
            .unwrap_or(0);
        let recommended = s["plan"]["recommended"].as_bool().unwrap_or(false);
        let point = |v: &serde_json::Value| -> Option<[f64; 3]> {
            let a = v.as_array()?;
            Some([a.first()?.as_f64()?, a.get(1)?.as_f64()?, a.get(2)?.as_f64()?])
        };
        let ports = s["plan"]["ports"]
            .as_array()
            .map(|a| {
                a.iter()
                    .map(|p| (p["role"].as_str().unwrap_or("").to_string(), point(&p["skin_incision_lps_mm"])))
                    .collect()
            })
            .unwrap_or_default();
        let error = (!recommended).then(|| {
            format!(
                "ports not recommended: {}",
                s["plan"]["not_recommended_because"].as_str().or(s["plan"]["absent"].as_str()).unwrap_or("no plan")
            )
        });
        let report = Some(format!("{study}/report/report.pdf"));
        BatchRow {
            ok: recommended,
            pages: s["pages"].as_u64(),
            plan,
            pair: s["plan"]["chosen_pair"].as_str().unwrap_or("").to_string(),
            verified: s["plan"]["verification"]["passed"].as_bool(),
            objective: s["plan"]["objective"].as_f64(),
            clearance_mm: s["plan"]["clearance_mm"].as_f64(),
            ports,
            warnings,
            report,
            error,
            ..BatchRow::new(study, seconds)
        }
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Run every stage on each study of a batch into `OUT/<study>/`, carrying on past a study that fails, and write
/// `OUT/summary.csv` and `OUT/summary.md`. Returns the rows (the caller decides the exit code).
pub fn run_batch(
    runner: &Runner,
    studies: &[PathBuf],
    ingest_cfg: &IngestConfig,
    procedure: &Procedure,
    fit_options: &FitOptions,
    config: &ReportConfig,
) -> Result<Vec<BatchRow>> {
    let _lock = OutLock::acquire(&runner.out)?;
    let mut rows = Vec::new();
    for dir in studies {
        let name =
            dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| dir.display().to_string());
        runner.say(&format!("== study {name}"));
        // A run of its own: its own memo (freed after the study) and its own lock on OUT/<study>.
        let sub = Runner::new(runner.out.join(&name), runner.force, runner.verbosity);
        let t0 = Instant::now();
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            sub.report(dir, ingest_cfg, procedure, fit_options, config)
        }));
        let seconds = t0.elapsed().as_secs_f64();
        let row = match result {
            Ok(Ok(stage)) => BatchRow::reported(name.clone(), seconds, &stage.value.summary),
            Ok(Err(e)) => {
                runner.say(&format!("study {name} failed: {e:#}"));
                // A stage that failed after which the report was still written: the row links it.
                let reported = e.downcast_ref::<StageFailed>().is_some();
                BatchRow::failed(name.clone(), seconds, format!("{e:#}"), reported)
            }
            Err(panic) => {
                let msg = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "unknown panic".into());
                runner.say(&format!("study {name} failed (internal error): {msg}"));
                BatchRow::failed(name.clone(), seconds, format!("internal error: {msg}"), false)
            }
        };
        rows.push(row);
    }
    fs::create_dir_all(&runner.out).with_context(|| format!("{}: cannot create", runner.out.display()))?;
    // summary.csv: one column per fact; the ports' skin incisions in DICOM LPS millimetres, named so.
    let mut csv = String::from("study,status,seconds,pages,pair,verified,objective,clearance_mm");
    for n in 1..=BATCH_PORT_COLUMNS {
        csv.push_str(&format!(",port{n}_role,port{n}_skin_lps_x_mm,port{n}_skin_lps_y_mm,port{n}_skin_lps_z_mm"));
    }
    csv.push_str(",warnings,report,error\n");
    let mut md = format!(
        "# portplan batch summary\n\n{} of {} studies reported with recommended ports; procedure {}. A pair \"2 / 7\" is the ICS of the robot's right / left instrument (both in the patient's left chest); skin points are DICOM LPS mm.\n\n| study | status | s | pages | plan | warnings | report | why it failed |\n|---|---|---|---|---|---|---|---|\n",
        rows.iter().filter(|r| r.ok).count(),
        rows.len(),
        procedure.name
    );
    for r in &rows {
        let status = if r.ok { "ok" } else { "failed" };
        let pages = r.pages.map(|p| p.to_string()).unwrap_or_default();
        let report = r.report.clone().unwrap_or_default();
        let error = r.error.clone().unwrap_or_default();
        let num = |v: Option<f64>, d: usize| v.map(|x| format!("{x:.d$}")).unwrap_or_default();
        csv.push_str(&format!(
            "{},{status},{:.1},{pages},{},{},{},{}",
            csv_field(&r.study),
            r.seconds,
            csv_field(&r.pair),
            r.verified.map(|v| v.to_string()).unwrap_or_default(),
            num(r.objective, 4),
            num(r.clearance_mm, 1),
        ));
        for n in 0..BATCH_PORT_COLUMNS {
            match r.ports.get(n) {
                Some((role, p)) => {
                    csv.push_str(&format!(",{}", csv_field(role)));
                    for a in 0..3 {
                        csv.push_str(&format!(",{}", num(p.map(|p| p[a]), 1)));
                    }
                }
                None => csv.push_str(",,,,"),
            }
        }
        csv.push_str(&format!(",{},{},{}\n", r.warnings, csv_field(&report), csv_field(&error)));
        let cell = |s: &str| s.replace('|', "\\|").replace('\n', " ");
        md.push_str(&format!(
            "| {} | {status} | {:.1} | {pages} | {} | {} | {} | {} |\n",
            cell(&r.study),
            r.seconds,
            cell(&r.plan),
            r.warnings,
            cell(&report),
            cell(&error)
        ));
    }
    let write = |name: &str, text: &str| -> Result<()> {
        let p = runner.out.join(name);
        let tmp = runner.out.join(format!(".{name}.tmp-{}", std::process::id()));
        fs::write(&tmp, text).with_context(|| format!("{}: cannot write", tmp.display()))?;
        fs::rename(&tmp, &p).with_context(|| format!("{}: cannot move into place", p.display()))?;
        Ok(())
    };
    write("summary.csv", &csv)?;
    write("summary.md", &md)?;
    runner.say(&format!(
        "batch: {} of {} studies reported; summary in {}",
        rows.iter().filter(|r| r.ok).count(),
        rows.len(),
        runner.out.join("summary.md").display()
    ));
    Ok(rows)
}
