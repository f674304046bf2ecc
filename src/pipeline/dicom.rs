//! The DICOM stage's wiring (`OUT/dicom/report.dcm`, `seg.dcm` and `sc/NN-<figure>.dcm`, after the report): its
//! key (the report's and the segmentation's keys and `anonymise`), and the computation, which reads the source
//! CT's headers and writes the objects [`crate::dicom_out`] builds.
//!
//! The DICOM objects themselves are [`crate::dicom_out`]'s pure functions; when the stage runs is
//! [`super::runner`]'s.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};

use super::cache::{Manifest, Stage};
use super::fit::FitOptions;
use super::report::{report_ingest_config, ReportArtifact, ReportConfig};
use super::runner::{Computed, Runner, StageSpec};
use crate::dicom_out::{self, OutputOptions, PortLocus, DICOM_FORMAT_VERSION};
use crate::ingest::IngestConfig;
use crate::procedure::Procedure;
use crate::provenance::TOOL_VERSION;
use crate::report::PlanStatus;

/// What the DICOM stage wrote.
#[derive(Debug, Clone)]
pub struct DicomArtifact {
    pub dir: PathBuf,
    /// File names relative to `dir` (`report.dcm`, `seg.dcm`, `sc/...`).
    pub files: Vec<String>,
    pub study_uid: String,
}

/// The report figures that are drawn on the CT (the overlays), as opposed to charts.
pub fn is_overlay_figure(name: &str) -> bool {
    name.starts_with("coronal") || name.starts_with("rib_cage") || name.starts_with("axial")
}

impl Runner {
    /// Run (or reuse) the DICOM outputs, computing every stage before them (the report included) if needed.
    pub fn dicom(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
        fit_options: &FitOptions,
        config: &ReportConfig,
        rep: &Stage<ReportArtifact>,
    ) -> Result<Arc<Stage<DicomArtifact>>> {
        // As the report did: `--anonymise` reaches back to ingest (and the stages before are this run's).
        let ingest_cfg = &report_ingest_config(ingest_cfg, config);
        let ing = self.ingest(dir, ingest_cfg)?;
        let seg = self.segment(dir, ingest_cfg, procedure)?;
        let upstream = vec![rep.manifest.key.clone(), seg.manifest.key.clone()];
        let spec = StageSpec {
            stage: "dicom",
            label: "dicom",
            format_version: DICOM_FORMAT_VERSION,
            config: serde_json::json!({ "anonymise": config.anonymise }),
            upstream,
            deferred: &[],
        };
        let out_dir = self.out.join("dicom");
        let load = |_: &Path, m: &Manifest| {
            let files = m.files.iter().map(|f| f.name.clone()).filter(|n| n.ends_with(".dcm")).collect();
            let study_uid = m.metadata["study_uid"].as_str().unwrap_or_default().to_string();
            Ok(DicomArtifact { dir: out_dir.clone(), files, study_uid })
        };
        self.step(spec, load, |w| {
            let geometry = &ing.value.volume.geometry;
            let src = match dicom_out::read_source(dir, ingest_cfg, geometry) {
                Ok(mut s) => {
                    if config.anonymise {
                        dicom_out::replace_uids(&mut s);
                    }
                    s
                }
                // A source stripped of its UIDs (some public examples are) cannot be referenced: no DICOM outputs,
                // a warning, and the run goes on.
                Err(e)
                    if matches!(
                        e.downcast_ref::<dicom_out::DicomOutError>(),
                        Some(dicom_out::DicomOutError::NoUids { .. })
                    ) =>
                {
                    let warning = format!("{e:#}: no DICOM outputs written");
                    return Ok(Computed {
                        warnings: vec![warning],
                        metadata: serde_json::json!({ "study_uid": null }),
                        ..Computed::new(
                            DicomArtifact { dir: out_dir.clone(), files: vec![], study_uid: String::new() },
                            "no DICOM outputs".to_string(),
                        )
                    });
                }
                Err(e) => {
                    return Err(
                        e.context(format!("{}: reading the source CT's headers for the DICOM outputs", dir.display()))
                    )
                }
            };
            let (plan_status, _, _) = self.plan_for_report(dir, ingest_cfg, procedure, fit_options);
            let ports: Vec<PortLocus> = match &plan_status {
                PlanStatus::Present(view) => view
                    .ports
                    .iter()
                    .map(|p| PortLocus {
                        role: p.role.clone(),
                        description: p.description.clone(),
                        position: p.position,
                    })
                    .collect(),
                PlanStatus::Absent(_) => vec![],
            };
            let opts =
                OutputOptions { anonymise: config.anonymise, software_version: format!("portplan {TOOL_VERSION}") };
            let mut files = Vec::new();
            // The PDF, byte for byte.
            let pdf_path = rep.value.dir.join("report.pdf");
            let pdf = fs::read(&pdf_path).with_context(|| format!("{}: cannot read", pdf_path.display()))?;
            let title = if config.anonymise {
                format!("portplan {} report (anonymised)", procedure.name)
            } else {
                format!("portplan {} report", procedure.name)
            };
            let obj = dicom_out::encapsulated_pdf(&src, &pdf, &title, &opts)?;
            w.write("report.dcm", &dicom_out::to_bytes(&obj)?)?;
            files.push("report.dcm".to_string());
            // The segmentation (left out, with a warning, when no segment has a voxel: a SEG needs one).
            let specs = dicom_out::segment_specs(&seg.value.labels, &ports);
            let mut warnings = Vec::new();
            let mut n_frames = None;
            if specs.is_empty() {
                warnings
                    .push("no numbered rib, sternum, costal cartilage or port locus: seg.dcm not written".to_string());
            } else {
                let obj = dicom_out::segmentation(&src, &seg.value.labels, geometry, &specs, &opts)?;
                n_frames =
                    obj.element(dicom_dictionary_std::tags::NUMBER_OF_FRAMES).ok().and_then(|e| e.to_int::<u32>().ok());
                let bytes = dicom_out::to_bytes(&obj)?;
                drop(obj);
                w.write("seg.dcm", &bytes)?;
                files.push("seg.dcm".to_string());
            }
            // The overlays, in the report's order.
            let names: Vec<String> = rep.value.summary["figures"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|f| f["name"].as_str().map(|s| s.trim_end_matches(".png").to_string()))
                        .collect()
                })
                .unwrap_or_default();
            let overlays: Vec<(String, image::RgbImage)> = names
                .iter()
                .filter(|n| is_overlay_figure(n))
                .map(|n| {
                    let p = rep.value.dir.join(format!("{n}.png"));
                    let img =
                        image::open(&p).with_context(|| format!("{}: cannot read the figure", p.display()))?.to_rgb8();
                    Ok((n.clone(), img))
                })
                .collect::<Result<_>>()?;
            let series_digest = dicom_out::digest(
                overlays
                    .iter()
                    .map(|(n, i)| format!("{n}:{}", dicom_out::digest(i.as_raw())))
                    .collect::<Vec<_>>()
                    .join(",")
                    .as_bytes(),
            );
            for (i, (name, img)) in overlays.iter().enumerate() {
                let obj = dicom_out::secondary_capture(&src, name, i as u32 + 1, img, &series_digest, &opts)?;
                let file = format!("sc/{:02}-{name}.dcm", i + 1);
                w.write(&file, &dicom_out::to_bytes(&obj)?)?;
                files.push(file);
            }
            let segments: Vec<&str> = specs.iter().map(|s| s.label.as_str()).collect();
            let summary = format!(
                "report.dcm, seg.dcm ({} segments, {} frames), {} secondary capture(s) in {}",
                specs.len(),
                n_frames.unwrap_or(0),
                overlays.len(),
                out_dir.display()
            );
            Ok(Computed {
                timings_s: BTreeMap::new(),
                warnings,
                metadata: serde_json::json!({
                    "study_uid": src.study_uid,
                    "source_series_uid": src.series_uid,
                    "segments": segments,
                    "seg_frames": n_frames,
                    "secondary_captures": overlays.len(),
                }),
                manifest_config: None,
                ..Computed::new(
                    DicomArtifact { dir: out_dir.clone(), files, study_uid: src.study_uid.clone() },
                    summary,
                )
            })
        })
    }
}
