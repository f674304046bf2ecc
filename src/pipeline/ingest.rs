//! The ingest stage's wiring: its key (the folder's fingerprint and the ingest configuration), reading a cached
//! `volume.bin` back (hashed as it is read), and the computation (scan, choose, decode; `--anonymise` removes the
//! identifiers from everything recorded) with its files, `volume.bin` and `volume.nii.gz`.
//!
//! The DICOM reading itself is [`crate::ingest`]; the `volume.bin` format is [`super::volume_bin`]; when the
//! stage runs is [`super::runner`]'s.

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use sha2::{Digest, Sha256};

use super::cache::{Manifest, Stage};
use super::runner::{progress_bar, Computed, Runner, StageSpec};
use super::volume_bin::{read_volume_bin_hashed, write_volume_bin, INGEST_FORMAT_VERSION};
use crate::ingest::{self, IngestConfig, StudyMeta};
use crate::provenance::TOOL_VERSION;
use crate::volume::{Geometry, Volume};

/// The ingest artifact as later stages see it.
#[derive(Debug, Clone)]
pub struct IngestArtifact {
    pub volume: Volume,
    pub meta: StudyMeta,
}

/// A fingerprint of a DICOM folder: every file's relative path, size and modification time.
pub fn folder_fingerprint(dir: &Path) -> Result<String> {
    let files = ingest::list_files(dir)?;
    let mut h = Sha256::new();
    for f in &files {
        let md = fs::metadata(f).with_context(|| format!("{}: cannot stat", f.display()))?;
        let rel = f.strip_prefix(dir).unwrap_or(f);
        h.update(rel.to_string_lossy().as_bytes());
        h.update(md.len().to_le_bytes());
        let mtime = md.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
        h.update(mtime.map(|d| d.as_nanos()).unwrap_or(0).to_le_bytes());
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// The ingest stage's summary in words: the grid, the spacing and why this series was chosen.
pub fn ingest_summary(g: &Geometry, choice_reason: &str) -> String {
    format!(
        "{} slices {}x{}, spacing {:.3} x {:.3} x {:.3} mm ({choice_reason})",
        g.dims[2], g.dims[0], g.dims[1], g.spacing[0], g.spacing[1], g.spacing[2],
    )
}

impl Runner {
    /// Run (or reuse) the ingest stage on `dir`.
    pub fn ingest(&self, dir: &Path, config: &IngestConfig) -> Result<Arc<Stage<IngestArtifact>>> {
        if !dir.exists() {
            return Err(ingest::IngestError::PathNotFound(dir.to_path_buf()).into());
        }
        self.hold_lock()?;
        let fingerprint = folder_fingerprint(dir)?;
        let cfg = serde_json::to_value(config)?;
        let spec = StageSpec {
            stage: "ingest",
            label: "ingest",
            format_version: INGEST_FORMAT_VERSION,
            config: cfg.clone(),
            upstream: vec![fingerprint.clone()],
            deferred: &["volume.bin"],
        };
        let load = |d: &Path, m: &Manifest| {
            let (volume, hash) = read_volume_bin_hashed(&d.join("volume.bin"))?;
            if !m.files.iter().any(|f| f.name == "volume.bin" && f.xxh3 == hash) {
                bail!("ingest/volume.bin differs from its recorded content hash (edited or damaged)");
            }
            let meta: StudyMeta = serde_json::from_value(m.metadata["study"].clone())
                .context("ingest/manifest.json: the study metadata do not parse")?;
            Ok(IngestArtifact { volume, meta })
        };
        self.step(spec, load, |w| {
            let t0 = Instant::now();
            let pb = progress_bar(self.verbosity, "ingest");
            let scan = ingest::scan(dir)?;
            let t_scan = t0.elapsed().as_secs_f64();
            let choice = ingest::choose(&scan, config.series.as_deref())?;
            let mut ingested = ingest::assemble_with(&scan, &choice, config, &pb)?;
            pb.finish_and_clear();
            let scrub = Scrubber::new(config.anonymise, &ingested.meta, &scan);
            if config.anonymise {
                ingested.meta = anonymised(&ingested.meta);
                ingested.choice_reason = scrub.text(&ingested.choice_reason);
                ingested.warnings = ingested.warnings.iter().map(|w| scrub.text(w)).collect();
            }
            let t_decode = t0.elapsed().as_secs_f64() - t_scan;
            let t1 = Instant::now();
            w.write_with("volume.bin", |f| write_volume_bin(f, &ingested.volume))?;
            let t_bin = t1.elapsed().as_secs_f64();
            let t2 = Instant::now();
            let desc = format!("portplan {TOOL_VERSION} HU");
            let gz = crate::nifti::encode_nii_gz(
                &ingested.volume.geometry,
                ingested.volume.hu.as_slice().expect("contiguous"),
                &desc,
            );
            w.write("volume.nii.gz", &gz)?;
            drop(gz);
            let t_nii = t2.elapsed().as_secs_f64();
            let g = &ingested.volume.geometry;
            let mut metadata = serde_json::json!({
                "input": dir.display().to_string(),
                "input_fingerprint": fingerprint,
                "study": ingested.meta,
                "geometry": g,
                "chosen_series": ingested.series_seen.first(),
                "choice_reason": ingested.choice_reason,
                "series_seen": ingested.series_seen,
                "files_seen": scan.files_seen,
                "files_skipped": scan.skipped.len(),
                "anonymised": config.anonymise,
            });
            scrub.json(&mut metadata);
            let mut manifest_cfg = cfg.clone();
            scrub.json(&mut manifest_cfg);
            let timings = BTreeMap::from([
                ("scan_headers".to_string(), t_scan),
                ("decode".to_string(), t_decode),
                ("write_volume_bin".to_string(), t_bin),
                ("write_nifti".to_string(), t_nii),
            ]);
            let summary = ingest_summary(g, &ingested.choice_reason);
            Ok(Computed {
                timings_s: timings,
                warnings: ingested.warnings,
                metadata,
                manifest_config: Some(manifest_cfg),
                ..Computed::new(IngestArtifact { volume: ingested.volume, meta: ingested.meta }, summary)
            })
        })
    }
}

/// The study metadata with every identifier left out (`--anonymise`): the patient's name, ID, age and sex, and
/// the study and series UIDs are empty; what the plan and the report need (dates, scanner, slices) stays.
pub fn anonymised(meta: &StudyMeta) -> StudyMeta {
    StudyMeta {
        patient_name: String::new(),
        patient_id: String::new(),
        patient_sex: String::new(),
        patient_age: String::new(),
        study_uid: String::new(),
        series_uid: String::new(),
        ..meta.clone()
    }
}

/// Removes a study's identifiers from the text the ingest stage records (`--anonymise`): the patient's name (and
/// its parts of three letters or more), ID, the study UID and every series and SOP instance UID seen (file
/// names are often UIDs), wherever they occur, are replaced by `[anonymised]`.
#[derive(Debug)]
struct Scrubber {
    needles: Vec<String>,
}

impl Scrubber {
    fn new(active: bool, meta: &StudyMeta, scan: &ingest::Scan) -> Scrubber {
        if !active {
            return Scrubber { needles: vec![] };
        }
        let mut needles: Vec<String> =
            vec![meta.patient_name.clone(), meta.patient_id.clone(), meta.study_uid.clone(), meta.series_uid.clone()];
        needles.extend(meta.patient_name.split(['^', ' ']).filter(|p| p.len() >= 3).map(str::to_string));
        for g in &scan.series {
            needles.push(g.uid.clone());
            needles.extend(g.slices.iter().map(|h| h.sop_uid.clone()));
        }
        needles.retain(|n| n.trim().len() >= 3);
        // Longest first, so that a UID is replaced whole before any UID it starts with.
        needles.sort_by_key(|n| std::cmp::Reverse(n.len()));
        needles.dedup();
        Scrubber { needles }
    }

    fn text(&self, s: &str) -> String {
        let mut s = s.to_string();
        for n in &self.needles {
            if s.contains(n.as_str()) {
                s = s.replace(n.as_str(), "[anonymised]");
            }
        }
        s
    }

    fn json(&self, v: &mut serde_json::Value) {
        if self.needles.is_empty() {
            return;
        }
        match v {
            serde_json::Value::String(s) => *s = self.text(s),
            serde_json::Value::Array(a) => a.iter_mut().for_each(|x| self.json(x)),
            serde_json::Value::Object(o) => o.values_mut().for_each(|x| self.json(x)),
            _ => {}
        }
    }
}
