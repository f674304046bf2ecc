//! The fit stage's wiring: its key (the `[fit]` section, the abdominal models' settings for an abdominal
//! procedure, the targets file's hash, the segment key), reading `anatomy.json` back, and the computation with its
//! files (`anatomy.json`, `anatomy.mrk.json`, `qc.png`).
//!
//! The geometry itself is [`crate::fit`]; when the stage runs is [`super::runner`]'s.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};

use super::cache::Stage;
use super::runner::{progress_bar, Computed, Runner, StageSpec};
use crate::fit::{self, Anatomy};
use crate::ingest::IngestConfig;
use crate::procedure::Procedure;
use crate::provenance::hash_parts;

/// Options of the fit stage that come from the command line rather than the procedure.
#[derive(Debug, Clone, Default)]
pub struct FitOptions {
    /// A 3D Slicer markups file with corrected LIMA / LAD curves.
    pub targets: Option<PathBuf>,
}

impl Runner {
    /// Run (or reuse) fit, computing segment and ingest first if needed.
    pub fn fit(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
        options: &FitOptions,
    ) -> Result<Arc<Stage<Anatomy>>> {
        let ing = self.ingest(dir, ingest_cfg)?;
        let seg = self.segment(dir, ingest_cfg, procedure)?;
        let targets = match &options.targets {
            Some(p) => {
                let text =
                    fs::read_to_string(p).with_context(|| format!("{}: cannot read the targets file", p.display()))?;
                let (items, skipped) = fit::markups::parse_with_warnings(&p.display().to_string(), &text)?;
                Some((p.display().to_string(), items, text, skipped))
            }
            None => None,
        };
        let abdomen = procedure.abdomen.clone();
        let spec = StageSpec {
            stage: "fit",
            label: "fit",
            format_version: fit::ANATOMY_FORMAT_VERSION,
            config: serde_json::json!({
                "fit": procedure.fit,
                "abdomen": abdomen,
                "targets_sha256": targets.as_ref().map(|t| hash_parts(&[t.2.as_bytes()])),
            }),
            upstream: vec![seg.manifest.key.clone()],
            deferred: &[],
        };
        let load = |d: &Path, _: &_| Ok(serde_json::from_slice::<Anatomy>(&fs::read(d.join("anatomy.json"))?)?);
        self.step(spec, load, |w| {
            let t0 = Instant::now();
            let pb = progress_bar(self.verbosity, "fit");
            let input = fit::FitInput {
                volume: &ing.value.volume,
                labels: &seg.value.labels,
                ribs: &seg.value.report,
                targets: targets.as_ref().map(|t| (t.0.clone(), t.1.clone())),
                abdomen,
            };
            let mut anatomy = fit::run(&input, &procedure.fit, &pb)?;
            // The targets file's skipped (unplaced) points are the fit stage's warnings too.
            anatomy.warnings.extend(targets.iter().flat_map(|t| t.3.iter().cloned()));
            pb.finish_and_clear();
            let t_run = t0.elapsed().as_secs_f64();
            w.write("anatomy.json", &serde_json::to_vec_pretty(&anatomy)?)?;
            w.write(
                "anatomy.mrk.json",
                &serde_json::to_vec_pretty(&fit::markups::to_markups(&fit::export_items(&anatomy)))?,
            )?;
            w.write("qc.png", &crate::render::png_bytes(&fit::qc::picture(&ing.value.volume, &anatomy)))?;
            let summary = format!(
                "{} ICS curves, LIMA {}, LAD {}",
                anatomy.ics.len(),
                if anatomy.lima.is_some() { "yes" } else { "no" },
                if anatomy.lad.is_some() { "yes" } else { "no" }
            );
            Ok(Computed {
                timings_s: BTreeMap::from([("fit".to_string(), t_run)]),
                warnings: anatomy.warnings.clone(),
                metadata: serde_json::json!({
                    "ics_curves": anatomy.ics.len(),
                    "lima": anatomy.lima.as_ref().map(|t| &t.provenance),
                    "lad": anatomy.lad.as_ref().map(|t| &t.provenance),
                    "heart_ml": anatomy.heart.as_ref().map(|h| h.volume_ml),
                }),
                ..Computed::new(anatomy, summary)
            })
        })
    }
}
