//! The `dicom` stage: `OUT/dicom/report.dcm`, `seg.dcm` and `sc/NN-<figure>.dcm`, cached like the other stages
//! (its key hashes the report's and the segmentation's keys and `anonymise`).

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};

use super::{OutputOptions, PortLocus, DICOM_FORMAT_VERSION};
use crate::ingest::IngestConfig;
use crate::pipeline::{
    stage_key, FitOptions, Manifest, ReportArtifact, ReportConfig, Runner, Stage, StageWriter, TOOL_VERSION,
};
use crate::procedure::Procedure;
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
    ) -> Result<Stage<DicomArtifact>> {
        let _lock = crate::pipeline::OutLock::acquire(&self.out)?;
        // As the report did: `--anonymise` reaches back to ingest.
        let ingest_cfg = &IngestConfig { anonymise: ingest_cfg.anonymise || config.anonymise, ..ingest_cfg.clone() };
        // The stages before it were just computed or loaded by the report: load them silently.
        let quiet = Runner { verbosity: crate::pipeline::Verbosity::Quiet, force: false, ..self.clone() };
        let (ing, seg, _fit) = quiet.fit(dir, ingest_cfg, procedure, fit_options)?;
        let upstream = vec![rep.manifest.key.clone(), seg.manifest.key.clone()];
        let cfg = serde_json::json!({ "anonymise": config.anonymise });
        let key = stage_key("dicom", DICOM_FORMAT_VERSION, &cfg, &upstream);
        if !self.force {
            if let Some(m) = crate::pipeline::cached_manifest(&self.out, "dicom", DICOM_FORMAT_VERSION, &key) {
                self.say(&format!("dicom: up to date, nothing to do (key {})", &key[..12]));
                let files = m.files.iter().map(|f| f.name.clone()).filter(|n| n.ends_with(".dcm")).collect();
                let study_uid = m.metadata["study_uid"].as_str().unwrap_or_default().to_string();
                return Ok(Stage {
                    value: DicomArtifact { dir: self.out.join("dicom"), files, study_uid },
                    manifest: m,
                    reused: true,
                });
            }
        }
        let t0 = Instant::now();
        let geometry = &ing.value.volume.geometry;
        let src = match super::read_source(dir, ingest_cfg, geometry) {
            Ok(mut s) => {
                if config.anonymise {
                    super::replace_uids(&mut s);
                }
                s
            }
            // A source stripped of its UIDs (some public examples are) cannot be referenced: no DICOM outputs, a
            // warning, and the run goes on.
            Err(e) if matches!(e.downcast_ref::<super::DicomOutError>(), Some(super::DicomOutError::NoUids { .. })) => {
                let warning = format!("{e:#}: no DICOM outputs written");
                self.say(&format!("warning: {warning}"));
                let w = StageWriter::create(&self.out, "dicom")?;
                let manifest = w.commit(
                    Manifest::new("dicom", DICOM_FORMAT_VERSION, key, upstream, cfg)
                        .with_warnings(vec![warning])
                        .with_metadata(serde_json::json!({ "study_uid": null })),
                )?;
                return Ok(Stage {
                    value: DicomArtifact { dir: self.out.join("dicom"), files: vec![], study_uid: String::new() },
                    manifest,
                    reused: false,
                });
            }
            Err(e) => {
                return Err(
                    e.context(format!("{}: reading the source CT's headers for the DICOM outputs", dir.display()))
                )
            }
        };
        let (plan_status, _, _) = quiet.plan_for_report(dir, ingest_cfg, procedure, fit_options);
        let ports: Vec<PortLocus> = match &plan_status {
            PlanStatus::Present(view) => view
                .ports
                .iter()
                .map(|p| PortLocus { role: p.role.clone(), description: p.description.clone(), position: p.position })
                .collect(),
            PlanStatus::Absent(_) => vec![],
        };
        let opts = OutputOptions { anonymise: config.anonymise, software_version: format!("portplan {TOOL_VERSION}") };
        let mut w = StageWriter::create(&self.out, "dicom")?;
        let mut files = Vec::new();
        // The PDF, byte for byte.
        let pdf_path = rep.value.dir.join("report.pdf");
        let pdf = fs::read(&pdf_path).with_context(|| format!("{}: cannot read", pdf_path.display()))?;
        let title = if config.anonymise {
            format!("portplan {} report (anonymised)", procedure.name)
        } else {
            format!("portplan {} report", procedure.name)
        };
        let obj = super::encapsulated_pdf(&src, &pdf, &title, &opts)?;
        w.write("report.dcm", &super::to_bytes(&obj)?)?;
        files.push("report.dcm".to_string());
        // The segmentation (left out, with a warning, when no segment has a voxel: a SEG needs one).
        let specs = super::segment_specs(&seg.value.labels, &ports);
        let mut warnings = Vec::new();
        let mut n_frames = None;
        if specs.is_empty() {
            warnings.push("no numbered rib, sternum, costal cartilage or port locus: seg.dcm not written".to_string());
        } else {
            let obj = super::segmentation(&src, &seg.value.labels, geometry, &specs, &opts)?;
            n_frames =
                obj.element(dicom_dictionary_std::tags::NUMBER_OF_FRAMES).ok().and_then(|e| e.to_int::<u32>().ok());
            let bytes = super::to_bytes(&obj)?;
            drop(obj);
            w.write("seg.dcm", &bytes)?;
            files.push("seg.dcm".to_string());
        }
        // The overlays, in the report's order.
        let names: Vec<String> = rep.value.summary["figures"]
            .as_array()
            .map(|a| {
                a.iter().filter_map(|f| f["name"].as_str().map(|s| s.trim_end_matches(".png").to_string())).collect()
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
        let series_digest = super::digest(
            overlays
                .iter()
                .map(|(n, i)| format!("{n}:{}", super::digest(i.as_raw())))
                .collect::<Vec<_>>()
                .join(",")
                .as_bytes(),
        );
        for (i, (name, img)) in overlays.iter().enumerate() {
            let obj = super::secondary_capture(&src, name, i as u32 + 1, img, &series_digest, &opts)?;
            let file = format!("sc/{:02}-{name}.dcm", i + 1);
            w.write(&file, &super::to_bytes(&obj)?)?;
            files.push(file);
        }
        let mut timings = BTreeMap::new();
        timings.insert("total".into(), t0.elapsed().as_secs_f64());
        let segments: Vec<&str> = specs.iter().map(|s| s.label.as_str()).collect();
        let manifest = w.commit(
            Manifest::new("dicom", DICOM_FORMAT_VERSION, key, upstream, cfg)
                .with_timings(timings)
                .with_warnings(warnings.clone())
                .with_metadata(serde_json::json!({
                    "study_uid": src.study_uid,
                    "source_series_uid": src.series_uid,
                    "segments": segments,
                    "seg_frames": n_frames,
                    "secondary_captures": overlays.len(),
                })),
        )?;
        for w in &warnings {
            self.say(&format!("warning: {w}"));
        }
        self.say(&format!(
            "dicom: computed in {:.2} s: report.dcm, seg.dcm ({} segments, {} frames), {} secondary capture(s) in {}",
            t0.elapsed().as_secs_f64(),
            specs.len(),
            n_frames.unwrap_or(0),
            overlays.len(),
            self.out.join("dicom").display()
        ));
        Ok(Stage {
            value: DicomArtifact { dir: self.out.join("dicom"), files, study_uid: src.study_uid },
            manifest,
            reused: false,
        })
    }
}
