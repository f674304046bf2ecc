//! The segment stage's wiring: its key (the `[segment]` section and the ingest key), reading `labels.nii.gz` and
//! `ribs.json` back, and the computation with its files (the label maps with their names and colours, `ribs.json`,
//! `qc.png`).
//!
//! The segmentation itself is [`crate::segment`]; when the stage runs is [`super::runner`]'s.

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Result};

use super::cache::Stage;
use super::runner::{progress_bar, Computed, Runner, StageSpec};
use crate::ingest::IngestConfig;
use crate::procedure::Procedure;
use crate::provenance::TOOL_VERSION;
use crate::segment::{self, RibsReport};

/// The segment artifact as later stages see it.
#[derive(Debug, Clone)]
pub struct SegmentArtifact {
    pub labels: ndarray::Array3<u8>,
    pub report: RibsReport,
}

impl Runner {
    /// Run (or reuse) segment, computing ingest first if needed.
    pub fn segment(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
    ) -> Result<Arc<Stage<SegmentArtifact>>> {
        let ing = self.ingest(dir, ingest_cfg)?;
        let spec = StageSpec {
            stage: "segment",
            label: "segment",
            format_version: segment::RIBS_FORMAT_VERSION,
            config: serde_json::to_value(&procedure.segment)?,
            upstream: vec![ing.manifest.key.clone()],
            deferred: &[],
        };
        let volume = &ing.value.volume;
        let load = |d: &Path, _: &_| {
            let (_, labels) = crate::nifti::read_labels(&d.join("labels.nii.gz"))?;
            let report: RibsReport = serde_json::from_slice(&fs::read(d.join("ribs.json"))?)?;
            if labels.dim() != volume.hu.dim() {
                bail!("labels.nii.gz does not match the volume's grid");
            }
            Ok(SegmentArtifact { labels, report })
        };
        self.step(spec, load, |w| {
            let t0 = Instant::now();
            let pb = progress_bar(self.verbosity, "segment");
            let seg = segment::run(volume, &procedure.segment, &pb)?;
            pb.finish_and_clear();
            let t_run = t0.elapsed().as_secs_f64();
            let gz = crate::nifti::encode_nii_gz(
                &volume.geometry,
                seg.labels.as_slice().expect("contiguous"),
                &format!("portplan {TOOL_VERSION} labels"),
            );
            w.write("labels.nii.gz", &gz)?;
            drop(gz);
            // Names and colours beside the label map (3D Slicer's colour table, TotalSegmentator's class map), and
            // one label per intercostal space in a second map.
            let values = crate::labels::known();
            w.write("labels.ctbl", crate::labels::slicer_colour_table(&values, "portplan labels.nii.gz").as_bytes())?;
            w.write("labels.json", &serde_json::to_vec_pretty(&crate::labels::class_map_json(&values))?)?;
            let curves: Vec<_> = seg.report.ics.iter().map(|c| (c.side, c.number, c.mid_curve.clone())).collect();
            let ics = crate::labels::split_ics(&seg.labels, &volume.geometry, &curves);
            w.write(
                "ics_labels.nii.gz",
                &crate::nifti::encode_nii_gz(
                    &volume.geometry,
                    ics.as_slice().expect("contiguous"),
                    &format!("portplan {TOOL_VERSION} ICS labels"),
                ),
            )?;
            w.write("ics_labels.ctbl", crate::labels::ics_colour_table().as_bytes())?;
            w.write("ribs.json", &serde_json::to_vec_pretty(&seg.report)?)?;
            w.write("qc.png", &crate::render::png_bytes(&seg.qc))?;
            let numbered = seg.report.ribs.iter().filter(|r| r.number.is_some()).count();
            let summary = format!(
                "{} ribs found, {numbered} numbered, {} intercostal spaces",
                seg.report.ribs.len(),
                seg.report.ics.len()
            );
            Ok(Computed {
                timings_s: BTreeMap::from([("segment".to_string(), t_run)]),
                warnings: seg.report.warnings.clone(),
                metadata: serde_json::json!({
                    "ribs_found": seg.report.ribs.len(),
                    "ribs_numbered": numbered,
                    "ics": seg.report.ics.len(),
                }),
                ..Computed::new(SegmentArtifact { labels: seg.labels, report: seg.report }, summary)
            })
        })
    }
}
