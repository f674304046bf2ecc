//! The report stage's wiring: the plan as the report sees it (present, or absent with the reason in words when the
//! plan stage failed, which then fails the run after the report is written: [`StageFailed`]), the report's key (its
//! options, the date, the fit and plan keys), reading `summary.json` back, and the computation with its files
//! (`report.pdf`, one PNG per figure, `summary.json`).
//!
//! The report itself is [`crate::report`]; the date rules are [`super::dates`]; when the stage runs is
//! [`super::runner`]'s.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use serde::Serialize;

use super::cache::Stage;
use super::dates::report_date;
use super::fit::FitOptions;
use super::plan::plan_robot;
use super::runner::{Computed, Runner, StageSpec};
use crate::ingest::IngestConfig;
use crate::procedure::{Procedure, ProcedureKind};
use crate::provenance::TOOL_VERSION;
use crate::report;

/// Options of the report stage (from the command line).
#[derive(Debug, Clone, Default, Serialize)]
pub struct ReportConfig {
    /// Leave out the patient's name, ID, age and sex.
    pub anonymise: bool,
    /// The PDF's creation date (`YYYY-MM-DD`); None: `SOURCE_DATE_EPOCH`, else the scan date.
    pub date: Option<String>,
}

/// A stage failed, and the run carried on to write the report, which says why: the run still fails, with the
/// failure's own exit code (`error::exit_code` classifies [`StageFailed::cause`]).
#[derive(Debug, thiserror::Error)]
#[error("the {stage} stage failed: {reason} (the report in {report} says so)")]
pub struct StageFailed {
    pub stage: String,
    /// The failure's error chain, `{:#}`.
    pub reason: String,
    /// The report folder written despite the failure.
    pub report: PathBuf,
    /// The failure itself.
    pub cause: anyhow::Error,
}

/// The report stage's summary as the runner returns it.
#[derive(Debug, Clone)]
pub struct ReportArtifact {
    pub summary: serde_json::Value,
    pub dir: PathBuf,
}

/// What [`Runner::report`] learns of the plan: its status for the report, its key and warnings when present, and
/// the failure when the plan stage failed.
pub(crate) type PlanForReport = (report::PlanStatus, Option<(String, Vec<String>)>, Option<anyhow::Error>);

/// `--anonymise` of the report reaches back to ingest, so that no manifest holds an identifier either.
pub(crate) fn report_ingest_config(ingest_cfg: &IngestConfig, config: &ReportConfig) -> IngestConfig {
    IngestConfig { anonymise: ingest_cfg.anonymise || config.anonymise, ..ingest_cfg.clone() }
}

impl Runner {
    /// Run (or reuse) the report, computing every stage before it if needed. A plan stage that fails does not stop
    /// the report, which says why on page 1; the run then fails all the same, with [`StageFailed`] (after the report
    /// is written). A plan that finds no feasible set-up is not a failure.
    pub fn report(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
        fit_options: &FitOptions,
        config: &ReportConfig,
    ) -> Result<Arc<Stage<ReportArtifact>>> {
        let ingest_cfg = &report_ingest_config(ingest_cfg, config);
        // The plan first (it computes or loads every stage before it and says so once); the stages before it are
        // then this run's (when the plan failed before fit, fit says what it does).
        let (plan_status, plan_record, plan_failure) = self.plan_for_report(dir, ingest_cfg, procedure, fit_options);
        let ing = self.ingest(dir, ingest_cfg)?;
        let seg = self.segment(dir, ingest_cfg, procedure)?;
        let fit = self.fit(dir, ingest_cfg, procedure, fit_options)?;
        let report_dir = self.out.join("report");
        let mut warnings = Vec::new();
        let date = report_date(config, &ing.value.meta.study_date, &mut warnings)?;
        let upstream: Vec<String> =
            std::iter::once(fit.manifest.key.clone()).chain(plan_record.as_ref().map(|m| m.0.clone())).collect();
        let spec = StageSpec {
            stage: "report",
            label: "report",
            format_version: report::REPORT_FORMAT_VERSION,
            config: serde_json::json!({
                "anonymise": config.anonymise,
                "date": date,
                "procedure": procedure.name,
                "plan_absent": match &plan_status { report::PlanStatus::Absent(w) => Some(w.clone()), _ => None },
            }),
            upstream: upstream.clone(),
            deferred: &[],
        };
        let load = |d: &Path, _: &_| {
            Ok(ReportArtifact {
                summary: serde_json::from_slice(&fs::read(d.join("summary.json"))?)?,
                dir: d.to_path_buf(),
            })
        };
        let stage = self.step(spec, load, |w| {
            let t0 = Instant::now();
            let mut stage_warnings = vec![
                report::StageWarnings { stage: "ingest".into(), warnings: ing.manifest.warnings.clone() },
                report::StageWarnings { stage: "segment".into(), warnings: seg.manifest.warnings.clone() },
                report::StageWarnings { stage: "fit".into(), warnings: fit.manifest.warnings.clone() },
            ];
            if let Some((_, w)) = &plan_record {
                stage_warnings.push(report::StageWarnings { stage: "plan".into(), warnings: w.clone() });
            }
            if !warnings.is_empty() {
                stage_warnings.push(report::StageWarnings { stage: "report".into(), warnings: warnings.clone() });
            }
            let options = report::ReportOptions {
                anonymise: config.anonymise,
                date,
                procedure_name: procedure.name.clone(),
                procedure_kind: procedure.kind(),
                procedure_description: procedure.description.clone(),
                config_key: upstream.last().cloned().unwrap_or_default(),
                tool_version: TOOL_VERSION.into(),
            };
            let input = report::ReportInput {
                volume: &ing.value.volume,
                meta: &ing.value.meta,
                labels: &seg.value.labels,
                ribs: &seg.value.report,
                anatomy: &fit.value,
                plan: &plan_status,
                warnings: &stage_warnings,
                options: &options,
            };
            let rep = report::build(&input)?;
            let t_build = t0.elapsed().as_secs_f64();
            w.write("report.pdf", &rep.pdf)?;
            for (name, img) in &rep.figures {
                w.write(&format!("{name}.png"), &crate::render::png_bytes(img))?;
            }
            w.write("summary.json", &serde_json::to_vec_pretty(&rep.summary)?)?;
            let mut timings: BTreeMap<String, f64> =
                rep.timings_s.iter().map(|(k, v)| (format!("build.{k}"), *v)).collect();
            timings.insert("build".into(), t_build);
            timings.insert("write".into(), t0.elapsed().as_secs_f64() - t_build);
            let summary = format!(
                "{} page(s), {} figure(s) in {}",
                rep.summary["pages"],
                rep.figures.len(),
                report_dir.display()
            );
            Ok(Computed {
                timings_s: timings,
                warnings: warnings.clone(),
                metadata: serde_json::json!({ "pages": rep.summary["pages"], "figures": rep.figures.len() }),
                ..Computed::new(ReportArtifact { summary: rep.summary, dir: report_dir.clone() }, summary)
            })
        })?;
        match plan_failure {
            None => Ok(stage),
            Some(cause) => {
                Err(StageFailed { stage: "plan".into(), reason: format!("{cause:#}"), report: report_dir, cause }
                    .into())
            }
        }
    }

    /// The plan as the report sees it: present (with its key and warnings) or absent with the reason in words, and
    /// the failure when the plan stage failed. A failed plan stage is not an error here: the report says why there
    /// is no plan, and [`Runner::report`] fails the run after writing it.
    pub(crate) fn plan_for_report(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
        fit_options: &FitOptions,
    ) -> PlanForReport {
        use report::PlanStatus;
        let failure = |e: anyhow::Error, what: &str| {
            self.say(&format!("{what} failed ({e:#}); the report says so"));
            (PlanStatus::Absent(format!("the {what} stage failed: {e:#}")), None, Some(e))
        };
        match procedure.kind() {
            ProcedureKind::Cabg => match self.plan(dir, ingest_cfg, procedure, fit_options) {
                Ok(stage) => {
                    let robot = procedure.cabg_plan().and_then(|cfg| plan_robot(procedure, cfg).ok()).map(|r| r.model);
                    let view = report::adapt::from_cabg(&stage.value, &stage.manifest.key, robot.as_ref());
                    let record = (stage.manifest.key.clone(), stage.manifest.warnings.clone());
                    (PlanStatus::Present(Box::new(view)), Some(record), None)
                }
                Err(e) => failure(e, "plan"),
            },
            ProcedureKind::Abdominal => match self.plan_abdominal(dir, ingest_cfg, procedure, fit_options) {
                Ok(stage) => {
                    let view = report::adapt::from_abdominal(&stage.value, &stage.manifest.key);
                    let record = (stage.manifest.key.clone(), stage.manifest.warnings.clone());
                    (PlanStatus::Present(Box::new(view)), Some(record), None)
                }
                Err(e) => failure(e, "abdominal plan"),
            },
        }
    }
}
