//! The pipeline runner: the only code that touches the output folder.
//!
//! Each stage writes `OUT/<stage>/` holding its artifacts and a `manifest.json` (artifact format version, a cache
//! key, timings, warnings, metadata). The key hashes the upstream keys, the stage's configuration, the tool version
//! and the artifact format version, so changing one stage's configuration reruns that stage and those after it and
//! never those before; a format bump makes stale caches rebuild instead of being misread.
//!
//! Atomicity: a stage is written into `OUT/.<stage>.tmp-<pid>/`, its manifest last, and the folder is renamed into
//! place only when complete. A killed run therefore leaves at most a temporary folder (removed by the next run), and
//! a stage folder is trusted only if its manifest parses, its format version and key match, and every file it lists
//! is there with the recorded size.
//!
//! Stages themselves (`ingest`, `segment`, ...) are pure functions of typed artifacts; this module loads their inputs,
//! calls them, and serialises their outputs.

use std::collections::BTreeMap;
use std::fs;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::fit::{self, Anatomy};
use crate::ingest::{self, IngestConfig, StudyMeta};
use crate::plan::{self, Plan, PlanError};
use crate::procedure::{Procedure, ProcedureKind};
use crate::report;
use crate::segment::{self, RibsReport};
use crate::volume::{Geometry, Volume};

/// The tool version that goes into every cache key.
pub const TOOL_VERSION: &str = env!("CARGO_PKG_VERSION");

/// Hash of the library's source code and Cargo.lock (see build.rs): part of every cache key, so that a stage
/// cached by other code is recomputed.
pub const CODE_HASH: &str = env!("PORTPLAN_CODE_HASH");

/// Format version of the ingest artifacts (`volume.bin`, `volume.nii.gz`, the manifest's metadata).
pub const INGEST_FORMAT_VERSION: u32 = 1;

/// One file a stage wrote.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FileRecord {
    pub name: String,
    pub bytes: u64,
}

/// `OUT/<stage>/manifest.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub stage: String,
    pub format_version: u32,
    pub tool_version: String,
    /// Hex SHA-256 over the upstream keys, configuration, tool version and format version.
    pub key: String,
    pub upstream_keys: Vec<String>,
    pub config: serde_json::Value,
    pub files: Vec<FileRecord>,
    /// Wall-clock seconds per step.
    pub timings_s: BTreeMap<String, f64>,
    pub warnings: Vec<String>,
    pub metadata: serde_json::Value,
}

impl Manifest {
    /// The manifest of a stage computed by this build: no files yet (the writer lists them when it commits), no
    /// timings, warnings or metadata until they are added.
    pub fn new(
        stage: &str,
        format_version: u32,
        key: String,
        upstream_keys: Vec<String>,
        config: serde_json::Value,
    ) -> Self {
        Manifest {
            stage: stage.into(),
            format_version,
            tool_version: TOOL_VERSION.into(),
            key,
            upstream_keys,
            config,
            files: vec![],
            timings_s: BTreeMap::new(),
            warnings: vec![],
            metadata: serde_json::Value::Null,
        }
    }

    pub fn with_timings(mut self, timings_s: BTreeMap<String, f64>) -> Self {
        self.timings_s = timings_s;
        self
    }

    pub fn with_warnings(mut self, warnings: Vec<String>) -> Self {
        self.warnings = warnings;
        self
    }

    pub fn with_metadata(mut self, metadata: serde_json::Value) -> Self {
        self.metadata = metadata;
        self
    }
}

/// A stage's artifact together with the key and manifest it came with.
#[derive(Debug)]
pub struct Stage<T> {
    pub value: T,
    pub manifest: Manifest,
    /// True when it was loaded from the cache rather than computed.
    pub reused: bool,
}

/// SHA-256 of the concatenated parts, as hex.
pub fn hash_parts(parts: &[&[u8]]) -> String {
    let mut h = Sha256::new();
    for p in parts {
        h.update((p.len() as u64).to_le_bytes());
        h.update(p);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The cache key of a stage.
pub fn stage_key(stage: &str, format_version: u32, config: &serde_json::Value, upstream: &[String]) -> String {
    let cfg = serde_json::to_vec(config).expect("a JSON value serialises");
    let mut parts: Vec<&[u8]> = vec![stage.as_bytes(), TOOL_VERSION.as_bytes(), CODE_HASH.as_bytes()];
    let fv = format_version.to_le_bytes();
    parts.push(&fv);
    parts.push(&cfg);
    for u in upstream {
        parts.push(u.as_bytes());
    }
    hash_parts(&parts)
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

/// A stage folder being written.
#[derive(Debug)]
pub struct StageWriter {
    tmp: PathBuf,
    dest: PathBuf,
    files: Vec<FileRecord>,
}

impl StageWriter {
    /// Start writing `OUT/<stage>/` (into a temporary folder beside it).
    pub fn create(out: &Path, stage: &str) -> Result<Self> {
        fs::create_dir_all(out).with_context(|| format!("{}: cannot create the output folder", out.display()))?;
        let tmp = out.join(format!(".{stage}.tmp-{}", std::process::id()));
        if tmp.exists() {
            fs::remove_dir_all(&tmp).with_context(|| format!("{}: cannot remove", tmp.display()))?;
        }
        fs::create_dir(&tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
        Ok(StageWriter { tmp, dest: out.join(stage), files: Vec::new() })
    }

    /// Write a whole file from bytes.
    pub fn write(&mut self, name: &str, bytes: &[u8]) -> Result<()> {
        self.write_with(name, |w| w.write_all(bytes))
    }

    /// Write a file through a buffered writer.
    pub fn write_with(
        &mut self,
        name: &str,
        f: impl FnOnce(&mut BufWriter<fs::File>) -> std::io::Result<()>,
    ) -> Result<()> {
        let path = self.tmp.join(name);
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent).with_context(|| format!("{}: cannot create", parent.display()))?;
        }
        let file = fs::File::create(&path).with_context(|| format!("{}: cannot create", path.display()))?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        f(&mut w).with_context(|| format!("{}: write failed", path.display()))?;
        let file =
            w.into_inner().map_err(|e| e.into_error()).with_context(|| format!("{}: write failed", path.display()))?;
        file.sync_all().ok();
        let bytes = file.metadata().map(|m| m.len()).unwrap_or(0);
        self.files.push(FileRecord { name: name.to_string(), bytes });
        Ok(())
    }

    /// Write the manifest and move the folder into place.
    pub fn commit(self, mut manifest: Manifest) -> Result<Manifest> {
        manifest.files = self.files.clone();
        let json = serde_json::to_vec_pretty(&manifest)?;
        let mpath = self.tmp.join("manifest.json");
        fs::write(&mpath, json).with_context(|| format!("{}: cannot write", mpath.display()))?;
        if self.dest.exists() {
            let old = self.dest.with_file_name(format!(
                ".{}.old-{}",
                self.dest.file_name().and_then(|s| s.to_str()).unwrap_or("stage"),
                std::process::id()
            ));
            fs::rename(&self.dest, &old).with_context(|| format!("{}: cannot move aside", self.dest.display()))?;
            fs::rename(&self.tmp, &self.dest)
                .with_context(|| format!("{}: cannot move into place", self.dest.display()))?;
            fs::remove_dir_all(&old).ok();
        } else {
            fs::rename(&self.tmp, &self.dest)
                .with_context(|| format!("{}: cannot move into place", self.dest.display()))?;
        }
        Ok(manifest)
    }
}

impl Drop for StageWriter {
    fn drop(&mut self) {
        // An abandoned (failed) stage leaves nothing behind.
        if self.tmp.exists() {
            fs::remove_dir_all(&self.tmp).ok();
        }
    }
}

/// Remove temporary folders left by killed runs.
fn clean_stale(out: &Path) {
    let Ok(entries) = fs::read_dir(out) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with('.') && (name.contains(".tmp-") || name.contains(".old-")) {
            fs::remove_dir_all(e.path()).ok();
        }
    }
}

/// The cached manifest of a stage, if it is complete and matches `key` and `format_version`.
pub fn cached_manifest(out: &Path, stage: &str, format_version: u32, key: &str) -> Option<Manifest> {
    let dir = out.join(stage);
    let m: Manifest = serde_json::from_slice(&fs::read(dir.join("manifest.json")).ok()?).ok()?;
    if m.stage != stage || m.format_version != format_version || m.key != key {
        return None;
    }
    for f in &m.files {
        if fs::metadata(dir.join(&f.name)).map(|md| md.len()).ok()? != f.bytes {
            return None;
        }
    }
    Some(m)
}

/// How the runner reports to the user.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verbosity {
    Quiet,
    Normal,
}

/// The runner: an output folder and how to treat its cache.
#[derive(Debug, Clone)]
pub struct Runner {
    pub out: PathBuf,
    /// Recompute every stage asked for, ignoring the cache.
    pub force: bool,
    pub verbosity: Verbosity,
}

/// Magic of `volume.bin`.
const VOLUME_MAGIC: &[u8; 8] = b"PPVOL\0\0\x01";

/// The JSON header of `volume.bin`.
#[derive(Debug, Serialize, Deserialize)]
struct VolumeHeader {
    format_version: u32,
    geometry: Geometry,
    dtype: String,
}

/// Write a volume as `magic | u32 header length | JSON header | int16 little-endian samples`.
pub fn write_volume_bin(w: &mut impl Write, v: &Volume) -> std::io::Result<()> {
    let header = serde_json::to_vec(&VolumeHeader {
        format_version: INGEST_FORMAT_VERSION,
        geometry: v.geometry.clone(),
        dtype: "int16-le".into(),
    })?;
    w.write_all(VOLUME_MAGIC)?;
    w.write_all(&(header.len() as u32).to_le_bytes())?;
    w.write_all(&header)?;
    let data = v.hu.as_slice().expect("volumes are contiguous");
    let mut buf = Vec::with_capacity(1 << 20);
    for chunk in data.chunks(1 << 19) {
        buf.clear();
        for s in chunk {
            buf.extend_from_slice(&s.to_le_bytes());
        }
        w.write_all(&buf)?;
    }
    Ok(())
}

/// Read a volume written by [`write_volume_bin`].
pub fn read_volume_bin(path: &Path) -> Result<Volume> {
    let f = fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let mut r = BufReader::with_capacity(1 << 20, f);
    let mut magic = [0u8; 8];
    r.read_exact(&mut magic).with_context(|| format!("{}: truncated", path.display()))?;
    if &magic != VOLUME_MAGIC {
        bail!("{}: not a portplan volume file", path.display());
    }
    let mut len = [0u8; 4];
    r.read_exact(&mut len)?;
    let mut header = vec![0u8; u32::from_le_bytes(len) as usize];
    r.read_exact(&mut header)?;
    let h: VolumeHeader = serde_json::from_slice(&header).with_context(|| format!("{}: bad header", path.display()))?;
    if h.format_version != INGEST_FORMAT_VERSION || h.dtype != "int16-le" {
        bail!("{}: volume format {} ({}) is not {}", path.display(), h.format_version, h.dtype, INGEST_FORMAT_VERSION);
    }
    let g = h.geometry;
    let mut data = vec![0i16; g.len()];
    let mut buf = vec![0u8; 1 << 20];
    for chunk in data.chunks_mut(1 << 19) {
        let b = &mut buf[..chunk.len() * 2];
        r.read_exact(b).with_context(|| format!("{}: truncated volume data", path.display()))?;
        for (s, c) in chunk.iter_mut().zip(b.chunks_exact(2)) {
            *s = i16::from_le_bytes([c[0], c[1]]);
        }
    }
    let hu = ndarray::Array3::from_shape_vec(g.shape(), data)?;
    Ok(Volume { geometry: g, hu })
}

/// The ingest artifact as later stages see it.
#[derive(Debug, Clone)]
pub struct IngestArtifact {
    pub volume: Volume,
    pub meta: StudyMeta,
}

/// Build a progress bar that draws only on an interactive terminal (never in pipes or CI).
pub fn progress_bar(verbosity: Verbosity, prefix: &str) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    let interactive =
        verbosity == Verbosity::Normal && std::io::stderr().is_terminal() && std::env::var_os("CI").is_none();
    if !interactive {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new(0);
    if let Ok(style) = indicatif::ProgressStyle::with_template("{prefix:>8} [{bar:30}] {pos}/{len} {msg} ({elapsed})") {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_prefix(prefix.to_string());
    pb
}

impl Runner {
    /// Echo a stage's warnings (unless quiet).
    fn say_warnings(&self, warnings: &[String]) {
        for w in warnings {
            self.say(&format!("warning: {w}"));
        }
    }

    pub(crate) fn say(&self, msg: &str) {
        if self.verbosity == Verbosity::Normal {
            eprintln!("{msg}");
        }
    }

    /// Run (or reuse) the ingest stage on `dir`.
    pub fn ingest(&self, dir: &Path, config: &IngestConfig) -> Result<Stage<IngestArtifact>> {
        if !dir.exists() {
            return Err(ingest::IngestError::PathNotFound(dir.to_path_buf()).into());
        }
        clean_stale(&self.out);
        let fingerprint = folder_fingerprint(dir)?;
        let cfg = serde_json::to_value(config)?;
        let key = stage_key("ingest", INGEST_FORMAT_VERSION, &cfg, std::slice::from_ref(&fingerprint));
        if !self.force {
            if let Some(m) = cached_manifest(&self.out, "ingest", INGEST_FORMAT_VERSION, &key) {
                let t = Instant::now();
                let volume = read_volume_bin(&self.out.join("ingest/volume.bin"))?;
                let meta: StudyMeta = serde_json::from_value(m.metadata["study"].clone()).unwrap_or_default();
                self.say(&format!(
                    "ingest: up to date, nothing to do (key {}, loaded in {:.2} s)",
                    &key[..12],
                    t.elapsed().as_secs_f64()
                ));
                return Ok(Stage { value: IngestArtifact { volume, meta }, manifest: m, reused: true });
            }
        }
        let t0 = Instant::now();
        let pb = progress_bar(self.verbosity, "ingest");
        let scan = ingest::scan(dir)?;
        let t_scan = t0.elapsed().as_secs_f64();
        let choice = ingest::choose(&scan, config.series.as_deref())?;
        let ingested = ingest::assemble(&scan, &choice, &pb)?;
        pb.finish_and_clear();
        let t_decode = t0.elapsed().as_secs_f64() - t_scan;
        let mut w = StageWriter::create(&self.out, "ingest")?;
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
        let metadata = serde_json::json!({
            "input": dir.display().to_string(),
            "input_fingerprint": fingerprint,
            "study": ingested.meta,
            "geometry": g,
            "chosen_series": ingested.series_seen.first(),
            "choice_reason": ingested.choice_reason,
            "series_seen": ingested.series_seen,
            "files_seen": scan.files_seen,
            "files_skipped": scan.skipped.len(),
        });
        let mut timings = BTreeMap::new();
        timings.insert("scan_headers".into(), t_scan);
        timings.insert("decode".into(), t_decode);
        timings.insert("write_volume_bin".into(), t_bin);
        timings.insert("write_nifti".into(), t_nii);
        timings.insert("total".into(), t0.elapsed().as_secs_f64());
        let manifest = w.commit(
            Manifest::new("ingest", INGEST_FORMAT_VERSION, key, vec![fingerprint], cfg)
                .with_timings(timings)
                .with_warnings(ingested.warnings.clone())
                .with_metadata(metadata),
        )?;
        self.say_warnings(&ingested.warnings);
        self.say(&format!(
            "ingest: computed in {:.2} s: {} slices {}x{}, spacing {:.3} x {:.3} x {:.3} mm ({})",
            t0.elapsed().as_secs_f64(),
            g.dims[2],
            g.dims[0],
            g.dims[1],
            g.spacing[0],
            g.spacing[1],
            g.spacing[2],
            ingested.choice_reason
        ));
        Ok(Stage { value: IngestArtifact { volume: ingested.volume, meta: ingested.meta }, manifest, reused: false })
    }
}

/// The segment artifact as later stages see it.
#[derive(Debug, Clone)]
pub struct SegmentArtifact {
    pub labels: ndarray::Array3<u8>,
    pub report: RibsReport,
}

/// Options of the fit stage that come from the command line rather than the procedure.
#[derive(Debug, Clone, Default)]
pub struct FitOptions {
    /// A 3D Slicer markups file with corrected LIMA / LAD curves.
    pub targets: Option<PathBuf>,
}

fn json_value<T: Serialize>(v: &T) -> Result<serde_json::Value> {
    Ok(serde_json::to_value(v)?)
}

impl Runner {
    fn load_cached<T>(
        &self,
        stage: &str,
        version: u32,
        key: &str,
        load: impl FnOnce(&Path) -> Result<T>,
    ) -> Option<Stage<T>> {
        if self.force {
            return None;
        }
        let m = cached_manifest(&self.out, stage, version, key)?;
        let t = Instant::now();
        match load(&self.out.join(stage)) {
            Ok(value) => {
                self.say(&format!(
                    "{stage}: up to date, nothing to do (key {}, loaded in {:.2} s)",
                    &key[..12],
                    t.elapsed().as_secs_f64()
                ));
                Some(Stage { value, manifest: m, reused: true })
            }
            Err(e) => {
                self.say(&format!("{stage}: cached artifact unreadable ({e:#}); recomputing"));
                None
            }
        }
    }

    /// Run (or reuse) segment, computing ingest first if needed.
    pub fn segment(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
    ) -> Result<(Stage<IngestArtifact>, Stage<SegmentArtifact>)> {
        let ing = self.ingest(dir, ingest_cfg)?;
        let cfg = json_value(&procedure.segment)?;
        let key = stage_key("segment", segment::RIBS_FORMAT_VERSION, &cfg, std::slice::from_ref(&ing.manifest.key));
        if let Some(s) = self.load_cached("segment", segment::RIBS_FORMAT_VERSION, &key, |d| {
            let (_, labels) = crate::nifti::read_labels(&d.join("labels.nii.gz"))?;
            let report: RibsReport = serde_json::from_slice(&fs::read(d.join("ribs.json"))?)?;
            if labels.dim() != ing.value.volume.hu.dim() {
                bail!("labels.nii.gz does not match the volume's grid");
            }
            Ok(SegmentArtifact { labels, report })
        }) {
            return Ok((ing, s));
        }
        let t0 = Instant::now();
        let pb = progress_bar(self.verbosity, "segment");
        let seg = segment::run(&ing.value.volume, &procedure.segment, &pb)?;
        pb.finish_and_clear();
        let t_run = t0.elapsed().as_secs_f64();
        let mut w = StageWriter::create(&self.out, "segment")?;
        let gz = crate::nifti::encode_nii_gz(
            &ing.value.volume.geometry,
            seg.labels.as_slice().expect("contiguous"),
            &format!("portplan {TOOL_VERSION} labels"),
        );
        w.write("labels.nii.gz", &gz)?;
        drop(gz);
        w.write("ribs.json", &serde_json::to_vec_pretty(&seg.report)?)?;
        w.write("qc.png", &crate::render::png_bytes(&seg.qc))?;
        let numbered = seg.report.ribs.iter().filter(|r| r.number.is_some()).count();
        let mut timings = BTreeMap::new();
        timings.insert("segment".into(), t_run);
        timings.insert("total".into(), t0.elapsed().as_secs_f64());
        let manifest = w.commit(
            Manifest::new("segment", segment::RIBS_FORMAT_VERSION, key, vec![ing.manifest.key.clone()], cfg)
                .with_timings(timings)
                .with_warnings(seg.report.warnings.clone())
                .with_metadata(serde_json::json!({ "ribs_found": seg.report.ribs.len(), "ribs_numbered": numbered, "ics": seg.report.ics.len() })),
        )?;
        self.say_warnings(&seg.report.warnings);
        self.say(&format!(
            "segment: computed in {:.2} s: {} ribs found, {numbered} numbered, {} intercostal spaces",
            t0.elapsed().as_secs_f64(),
            seg.report.ribs.len(),
            seg.report.ics.len()
        ));
        Ok((ing, Stage { value: SegmentArtifact { labels: seg.labels, report: seg.report }, manifest, reused: false }))
    }

    /// Run (or reuse) fit, computing segment and ingest first if needed.
    pub fn fit(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
        options: &FitOptions,
    ) -> Result<(Stage<IngestArtifact>, Stage<SegmentArtifact>, Stage<Anatomy>)> {
        let (ing, seg) = self.segment(dir, ingest_cfg, procedure)?;
        let targets = match &options.targets {
            Some(p) => {
                let text =
                    fs::read_to_string(p).with_context(|| format!("{}: cannot read the targets file", p.display()))?;
                let items = fit::markups::parse(&p.display().to_string(), &text)?;
                Some((p.display().to_string(), items, text))
            }
            None => None,
        };
        let abdomen = (procedure.kind == ProcedureKind::Abdominal).then(|| procedure.abdomen.clone()).flatten();
        let cfg = serde_json::json!({
            "fit": procedure.fit,
            "abdomen": abdomen,
            "targets_sha256": targets.as_ref().map(|t| hash_parts(&[t.2.as_bytes()])),
        });
        let key = stage_key("fit", fit::ANATOMY_FORMAT_VERSION, &cfg, std::slice::from_ref(&seg.manifest.key));
        if let Some(s) = self.load_cached("fit", fit::ANATOMY_FORMAT_VERSION, &key, |d| {
            Ok(serde_json::from_slice::<Anatomy>(&fs::read(d.join("anatomy.json"))?)?)
        }) {
            return Ok((ing, seg, s));
        }
        let t0 = Instant::now();
        let pb = progress_bar(self.verbosity, "fit");
        let input = fit::FitInput {
            volume: &ing.value.volume,
            labels: &seg.value.labels,
            ribs: &seg.value.report,
            targets: targets.as_ref().map(|t| (t.0.clone(), t.1.clone())),
            abdomen,
        };
        let anatomy = fit::run(&input, &procedure.fit, &pb)?;
        pb.finish_and_clear();
        let t_run = t0.elapsed().as_secs_f64();
        let mut w = StageWriter::create(&self.out, "fit")?;
        w.write("anatomy.json", &serde_json::to_vec_pretty(&anatomy)?)?;
        w.write(
            "anatomy.mrk.json",
            &serde_json::to_vec_pretty(&fit::markups::to_markups(&fit::export_items(&anatomy)))?,
        )?;
        w.write("qc.png", &crate::render::png_bytes(&fit::qc::picture(&ing.value.volume, &anatomy)))?;
        let mut timings = BTreeMap::new();
        timings.insert("fit".into(), t_run);
        timings.insert("total".into(), t0.elapsed().as_secs_f64());
        let manifest = w.commit(
            Manifest::new("fit", fit::ANATOMY_FORMAT_VERSION, key, vec![seg.manifest.key.clone()], cfg)
                .with_timings(timings)
                .with_warnings(anatomy.warnings.clone())
                .with_metadata(serde_json::json!({
                    "ics_curves": anatomy.ics.len(),
                    "lima": anatomy.lima.as_ref().map(|t| &t.provenance),
                    "lad": anatomy.lad.as_ref().map(|t| &t.provenance),
                    "heart_ml": anatomy.heart.as_ref().map(|h| h.volume_ml),
                })),
        )?;
        self.say_warnings(&anatomy.warnings);
        self.say(&format!(
            "fit: computed in {:.2} s: {} ICS curves, LIMA {}, LAD {}",
            t0.elapsed().as_secs_f64(),
            anatomy.ics.len(),
            if anatomy.lima.is_some() { "yes" } else { "no" },
            if anatomy.lad.is_some() { "yes" } else { "no" }
        ));
        Ok((ing, seg, Stage { value: anatomy, manifest, reused: false }))
    }
}

/// Resolves the procedure's robot: the model and the TOML text it came from (hashed into the plan's cache key).
pub fn plan_robot(procedure: &Procedure, cfg: &plan::PlanConfig) -> Result<plan::cabg::RobotInput> {
    let base = procedure.base_dir.clone().unwrap_or_else(|| PathBuf::from("."));
    let origin = format!("procedure {}", procedure.name);
    let model = cfg.robot.resolve(&base, &origin).map_err(PlanError::Robot)?;
    let (origin, toml) = match (&cfg.robot.file, &cfg.robot.inline) {
        (Some(f), _) => {
            let p = base.join(f);
            (p.display().to_string(), fs::read_to_string(&p).with_context(|| format!("{}: cannot read", p.display()))?)
        }
        (None, Some(inline)) => (origin, toml::to_string(inline)?),
        (None, None) => (origin, String::new()),
    };
    // The collision override is part of the model too.
    let toml = match &cfg.robot.collision {
        Some(o) => format!("{toml}\n# override\n{}", serde_json::to_string(o)?),
        None => toml,
    };
    Ok(plan::cabg::RobotInput { model, origin, toml })
}

/// Every stage up to plan, as [`Runner::plan`] returns them.
pub type PlanStages = (Stage<IngestArtifact>, Stage<SegmentArtifact>, Stage<Anatomy>, Stage<Plan>);

impl Runner {
    /// Run (or reuse) plan, computing fit (and everything before it) first if needed.
    pub fn plan(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
        options: &FitOptions,
    ) -> Result<PlanStages> {
        if procedure.kind == ProcedureKind::Abdominal {
            return Err(PlanError::AbdominalNotHere.into());
        }
        let cfg = procedure.plan.clone().ok_or(PlanError::NoPlanSection)?;
        let (ing, seg, fit) = self.fit(dir, ingest_cfg, procedure, options)?;
        let robot = plan_robot(procedure, &cfg)?;
        let key_cfg = serde_json::json!({
            "plan": cfg,
            "procedure": procedure.name,
            "robot_sha256": hash_parts(&[robot.toml.as_bytes()]),
        });
        let key = stage_key("plan", plan::PLAN_FORMAT_VERSION, &key_cfg, std::slice::from_ref(&fit.manifest.key));
        if let Some(s) = self.load_cached("plan", plan::PLAN_FORMAT_VERSION, &key, |d| {
            Ok(serde_json::from_slice::<Plan>(&fs::read(d.join("plan.json"))?)?)
        }) {
            return Ok((ing, seg, fit, s));
        }
        let t0 = Instant::now();
        let result = plan::cabg::plan(&fit.value, &robot, &cfg, &procedure.name)?;
        let t_run = t0.elapsed().as_secs_f64();
        let mut w = StageWriter::create(&self.out, "plan")?;
        w.write("plan.json", &serde_json::to_vec_pretty(&result)?)?;
        w.write(
            "ports.mrk.json",
            &serde_json::to_vec_pretty(&fit::markups::to_markups(&plan::cabg::port_markups(&result)))?,
        )?;
        let mut timings = BTreeMap::new();
        timings.insert("optimise_and_verify".into(), t_run);
        timings.insert("total".into(), t0.elapsed().as_secs_f64());
        let best = result.best.map(|b| &result.pairs[b]);
        let manifest = w.commit(
            Manifest::new("plan", plan::PLAN_FORMAT_VERSION, key, vec![fit.manifest.key.clone()], key_cfg)
                .with_timings(timings)
                .with_warnings(result.warnings.clone())
                .with_metadata(serde_json::json!({
                    "pairs": result.pairs.len(),
                    "feasible_pairs": result.pairs.iter().filter(|p| p.feasible).count(),
                    "best": best.map(|b| format!("right ICS {}, left ICS {}", b.right_ics, b.left_ics)),
                    "verified": result.verification.as_ref().map(|v| v.passed),
                    "starts": result.solver.n_starts,
                    "feasible_starts": result.solver.n_feasible_starts,
                })),
        )?;
        self.say_warnings(&result.warnings);
        let summary = match best {
            Some(b) => format!(
                "best pair right ICS {} / left ICS {} (U = {:.4}, clearance {:.1} mm), verification {}",
                b.right_ics,
                b.left_ics,
                b.solution.as_ref().map(|s| s.objective).unwrap_or(f64::NAN),
                b.solution.as_ref().map(|s| s.terms.clearance_mm).unwrap_or(f64::NAN),
                if result.verification.as_ref().is_some_and(|v| v.passed) { "passed" } else { "FAILED" }
            ),
            None => "no feasible pair".into(),
        };
        self.say(&format!(
            "plan: computed in {:.2} s: {} pairs, {}/{} starts feasible; {summary}",
            t_run,
            result.pairs.len(),
            result.solver.n_feasible_starts,
            result.solver.n_starts
        ));
        Ok((ing, seg, fit, Stage { value: result, manifest, reused: false }))
    }
}

/// Every stage up to the abdominal plan.
pub type AbdominalPlanStages =
    (Stage<IngestArtifact>, Stage<SegmentArtifact>, Stage<Anatomy>, Stage<plan::abdominal::AbdominalPlan>);

impl Runner {
    /// Run (or reuse) the abdominal plan (Song et al.: NSGA-II over the passive joints), computing fit first if
    /// needed; writes `OUT/plan/plan.json` (the Pareto front, the chosen set-up, Schemes I-III) and `ports.mrk.json`.
    pub fn plan_abdominal(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
        options: &FitOptions,
    ) -> Result<AbdominalPlanStages> {
        let (ing, seg, fit) = self.fit(dir, ingest_cfg, procedure, options)?;
        let cfg = plan::abdominal::AbdominalConfig::from_procedure(procedure)?;
        let base = procedure.base_dir.clone().unwrap_or_else(|| PathBuf::from("."));
        let robot = cfg.load_robot(&base)?;
        let key_cfg = serde_json::json!({ "config": cfg, "procedure": procedure.name, "robot": format!("{robot:?}") });
        let key = stage_key("plan", plan::PLAN_FORMAT_VERSION, &key_cfg, std::slice::from_ref(&fit.manifest.key));
        if let Some(s) = self.load_cached("plan", plan::PLAN_FORMAT_VERSION, &key, |d| {
            Ok(serde_json::from_slice::<plan::abdominal::AbdominalPlan>(&fs::read(d.join("plan.json"))?)?)
        }) {
            return Ok((ing, seg, fit, s));
        }
        let model = fit.value.abdomen.as_ref().context("the fit stage built no abdominal model")?;
        let t0 = Instant::now();
        let result = plan::abdominal::plan(model, &robot, &cfg)?;
        let mut w = StageWriter::create(&self.out, "plan")?;
        w.write("plan.json", &serde_json::to_vec_pretty(&result)?)?;
        w.write(
            "ports.mrk.json",
            &serde_json::to_vec_pretty(&fit::markups::to_markups(&plan::abdominal::port_markups(&result)))?,
        )?;
        let mut timings = BTreeMap::new();
        timings.insert("nsga2".into(), result.nsga2_seconds);
        timings.insert("total".into(), t0.elapsed().as_secs_f64());
        let manifest = w.commit(
            Manifest::new("plan", plan::PLAN_FORMAT_VERSION, key, vec![fit.manifest.key.clone()], key_cfg)
                .with_timings(timings)
                .with_warnings(result.warnings.clone())
                .with_metadata(serde_json::json!({
                    "front": result.front.len(),
                    "hypervolume": result.hypervolume,
                    "chosen": result.chosen.name,
                    "chosen_feasible": result.chosen.feasible,
                })),
        )?;
        self.say_warnings(&result.warnings);
        self.say(&format!(
            "plan (abdominal): computed in {:.2} s: {} set-ups on the Pareto front, chosen: {}",
            t0.elapsed().as_secs_f64(),
            result.front.len(),
            result.chosen.name
        ));
        Ok((ing, seg, fit, Stage { value: result, manifest, reused: false }))
    }
}

/// Options of the report stage (from the command line).
#[derive(Debug, Clone, Default, Serialize)]
pub struct ReportConfig {
    /// Leave out the patient's name, ID, age and sex.
    pub anonymise: bool,
    /// The PDF's creation date (`YYYY-MM-DD`); None: `SOURCE_DATE_EPOCH`, else the scan date.
    pub date: Option<String>,
}

/// The report date: `--date`, else `SOURCE_DATE_EPOCH`, else the scan date, else 1970-01-01 (with a warning).
pub fn report_date(
    config: &ReportConfig,
    study_date: &str,
    warnings: &mut Vec<String>,
) -> Result<report::pdf::PdfDate> {
    use report::pdf::PdfDate;
    if let Some(d) = &config.date {
        return PdfDate::parse(d).ok_or_else(|| report::ReportError::Date(d.clone()).into());
    }
    if let Some(e) = std::env::var_os("SOURCE_DATE_EPOCH") {
        let s = e.to_string_lossy().to_string();
        let secs: i64 =
            s.trim().parse().with_context(|| format!("SOURCE_DATE_EPOCH={s:?} is not a number of seconds"))?;
        return Ok(PdfDate::from_unix(secs));
    }
    Ok(PdfDate::from_dicom(study_date).unwrap_or_else(|| {
        warnings.push(format!("the study date {study_date:?} does not parse; the report is dated 1970-01-01"));
        PdfDate::from_unix(0)
    }))
}

/// The report stage's summary as the runner returns it.
#[derive(Debug, Clone)]
pub struct ReportArtifact {
    pub summary: serde_json::Value,
    pub dir: PathBuf,
}

impl Runner {
    /// Run (or reuse) the report, computing every stage before it if needed. A plan that is missing or failed does
    /// not stop the report: it says so on page 1.
    pub fn report(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
        fit_options: &FitOptions,
        config: &ReportConfig,
    ) -> Result<Stage<ReportArtifact>> {
        let (ing, seg, fit) = self.fit(dir, ingest_cfg, procedure, fit_options)?;
        let (plan_status, plan_record) = self.plan_for_report(dir, ingest_cfg, procedure, fit_options);
        let mut warnings = Vec::new();
        let date = report_date(config, &ing.value.meta.study_date, &mut warnings)?;
        let upstream: Vec<String> =
            std::iter::once(fit.manifest.key.clone()).chain(plan_record.as_ref().map(|m| m.0.clone())).collect();
        let cfg = serde_json::json!({
            "anonymise": config.anonymise,
            "date": date,
            "procedure": procedure.name,
            "plan_absent": match &plan_status { report::PlanStatus::Absent(w) => Some(w.clone()), _ => None },
        });
        let key = stage_key("report", report::REPORT_FORMAT_VERSION, &cfg, &upstream);
        if let Some(s) = self.load_cached("report", report::REPORT_FORMAT_VERSION, &key, |d| {
            Ok(ReportArtifact {
                summary: serde_json::from_slice(&fs::read(d.join("summary.json"))?)?,
                dir: d.to_path_buf(),
            })
        }) {
            return Ok(s);
        }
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
            procedure_kind: procedure.kind,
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
        let mut w = StageWriter::create(&self.out, "report")?;
        w.write("report.pdf", &rep.pdf)?;
        for (name, img) in &rep.figures {
            w.write(&format!("{name}.png"), &crate::render::png_bytes(img))?;
        }
        w.write("summary.json", &serde_json::to_vec_pretty(&rep.summary)?)?;
        let mut timings: BTreeMap<String, f64> =
            rep.timings_s.iter().map(|(k, v)| (format!("build.{k}"), *v)).collect();
        timings.insert("build".into(), t_build);
        timings.insert("write".into(), t0.elapsed().as_secs_f64() - t_build);
        timings.insert("total".into(), t0.elapsed().as_secs_f64());
        let manifest = w.commit(
            Manifest::new("report", report::REPORT_FORMAT_VERSION, key, upstream, cfg)
                .with_timings(timings)
                .with_warnings(warnings)
                .with_metadata(serde_json::json!({ "pages": rep.summary["pages"], "figures": rep.figures.len() })),
        )?;
        self.say(&format!(
            "report: computed in {:.2} s: {} page(s), {} figure(s) in {}",
            t0.elapsed().as_secs_f64(),
            rep.summary["pages"],
            rep.figures.len(),
            self.out.join("report").display()
        ));
        Ok(Stage {
            value: ReportArtifact { summary: rep.summary, dir: self.out.join("report") },
            manifest,
            reused: false,
        })
    }

    /// The plan as the report sees it: present (with its key and warnings) or absent with the reason in words. A
    /// failed plan stage is not an error here: the report says why there is no plan.
    pub(crate) fn plan_for_report(
        &self,
        dir: &Path,
        ingest_cfg: &IngestConfig,
        procedure: &Procedure,
        fit_options: &FitOptions,
    ) -> (report::PlanStatus, Option<(String, Vec<String>)>) {
        use report::PlanStatus;
        match procedure.kind {
            ProcedureKind::Cabg => match self.plan(dir, ingest_cfg, procedure, fit_options) {
                Ok((_, _, _, stage)) => {
                    let robot =
                        procedure.plan.as_ref().and_then(|cfg| plan_robot(procedure, cfg).ok()).map(|r| r.model);
                    let view = report::adapt::from_cabg(&stage.value, &stage.manifest.key, robot.as_ref());
                    (PlanStatus::Present(Box::new(view)), Some((stage.manifest.key, stage.manifest.warnings)))
                }
                Err(e) => {
                    self.say(&format!("plan failed ({e:#}); the report says so"));
                    (PlanStatus::Absent(format!("the plan stage failed: {e:#}")), None)
                }
            },
            ProcedureKind::Abdominal => match self.plan_abdominal(dir, ingest_cfg, procedure, fit_options) {
                Ok((_, _, _, stage)) => {
                    let view = report::adapt::from_abdominal(&stage.value, &stage.manifest.key);
                    (PlanStatus::Present(Box::new(view)), Some((stage.manifest.key, stage.manifest.warnings)))
                }
                Err(e) => {
                    self.say(&format!("abdominal plan failed ({e:#}); the report says so"));
                    (PlanStatus::Absent(format!("the abdominal plan failed: {e:#}")), None)
                }
            },
        }
    }
}

/// True when `path` is a DICOM Part-10 file ("DICM" after the 128-byte preamble).
fn is_dicom_file(path: &Path) -> bool {
    let mut buf = [0u8; 132];
    fs::File::open(path).and_then(|mut f| f.read_exact(&mut buf)).is_ok() && &buf[128..132] == b"DICM"
}

/// The study folders of a batch: when `dir` holds no DICOM file itself but some of its sub-folders do (anywhere
/// below them), those sub-folders, sorted by name; otherwise None (a single study).
pub fn batch_studies(dir: &Path) -> Option<Vec<PathBuf>> {
    let entries: Vec<PathBuf> = fs::read_dir(dir).ok()?.flatten().map(|e| e.path()).collect();
    if entries.iter().any(|p| p.is_file() && is_dicom_file(p)) {
        return None;
    }
    let mut studies: Vec<PathBuf> = entries
        .into_iter()
        .filter(|p| p.is_dir())
        .filter(|p| ingest::list_files(p).map(|fs_| fs_.iter().any(|f| is_dicom_file(f))).unwrap_or(false))
        .collect();
    studies.sort();
    (!studies.is_empty()).then_some(studies)
}

/// One row of the batch summary.
#[derive(Debug, Clone, Serialize)]
pub struct BatchRow {
    pub study: String,
    pub ok: bool,
    pub seconds: f64,
    pub pages: Option<u64>,
    /// The recommended ports in words, or why there is no plan.
    pub plan: String,
    pub warnings: usize,
    pub report: Option<String>,
    /// Why the study failed (the error chain).
    pub error: Option<String>,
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
    let mut rows = Vec::new();
    for dir in studies {
        let name =
            dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| dir.display().to_string());
        runner.say(&format!("== study {name}"));
        let sub = Runner { out: runner.out.join(&name), ..runner.clone() };
        let t0 = Instant::now();
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            sub.report(dir, ingest_cfg, procedure, fit_options, config)
        }));
        let seconds = t0.elapsed().as_secs_f64();
        let row = match result {
            Ok(Ok(stage)) => {
                let s = &stage.value.summary;
                let plan = match s["plan"]["ports"].as_array() {
                    Some(ports) if !ports.is_empty() => ports
                        .iter()
                        .map(|p| {
                            format!("{}: {}", p["role"].as_str().unwrap_or(""), p["description"].as_str().unwrap_or(""))
                        })
                        .collect::<Vec<_>>()
                        .join("; "),
                    _ => format!("no plan: {}", s["plan"]["absent"].as_str().unwrap_or("no feasible set-up")),
                };
                let warnings = s["warnings"]
                    .as_array()
                    .map(|a| a.iter().map(|w| w["warnings"].as_array().map(|x| x.len()).unwrap_or(0)).sum())
                    .unwrap_or(0);
                BatchRow {
                    study: name.clone(),
                    ok: true,
                    seconds,
                    pages: s["pages"].as_u64(),
                    plan,
                    warnings,
                    report: Some(format!("{name}/report/report.pdf")),
                    error: None,
                }
            }
            Ok(Err(e)) => {
                runner.say(&format!("study {name} failed: {e:#}"));
                BatchRow {
                    study: name.clone(),
                    ok: false,
                    seconds,
                    pages: None,
                    plan: String::new(),
                    warnings: 0,
                    report: None,
                    error: Some(format!("{e:#}")),
                }
            }
            Err(panic) => {
                let msg = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "unknown panic".into());
                runner.say(&format!("study {name} failed (internal error): {msg}"));
                BatchRow {
                    study: name.clone(),
                    ok: false,
                    seconds,
                    pages: None,
                    plan: String::new(),
                    warnings: 0,
                    report: None,
                    error: Some(format!("internal error: {msg}")),
                }
            }
        };
        rows.push(row);
    }
    fs::create_dir_all(&runner.out).with_context(|| format!("{}: cannot create", runner.out.display()))?;
    let mut csv = String::from("study,status,seconds,pages,plan,warnings,report,error\n");
    let mut md = format!(
        "# portplan batch summary\n\n{} of {} studies reported; procedure {}.\n\n| study | status | s | pages | plan | warnings | report | why it failed |\n|---|---|---|---|---|---|---|---|\n",
        rows.iter().filter(|r| r.ok).count(),
        rows.len(),
        procedure.name
    );
    for r in &rows {
        let status = if r.ok { "ok" } else { "failed" };
        let pages = r.pages.map(|p| p.to_string()).unwrap_or_default();
        let report = r.report.clone().unwrap_or_default();
        let error = r.error.clone().unwrap_or_default();
        csv.push_str(&format!(
            "{},{status},{:.1},{pages},{},{},{},{}\n",
            csv_field(&r.study),
            r.seconds,
            csv_field(&r.plan),
            r.warnings,
            csv_field(&report),
            csv_field(&error)
        ));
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_change_with_config_and_upstream() {
        let a = stage_key("segment", 1, &serde_json::json!({"x": 1}), &["up".into()]);
        assert_eq!(a, stage_key("segment", 1, &serde_json::json!({"x": 1}), &["up".into()]));
        assert_ne!(a, stage_key("segment", 1, &serde_json::json!({"x": 2}), &["up".into()]));
        assert_ne!(a, stage_key("segment", 2, &serde_json::json!({"x": 1}), &["up".into()]));
        assert_ne!(a, stage_key("segment", 1, &serde_json::json!({"x": 1}), &["other".into()]));
        assert_ne!(a, stage_key("fit", 1, &serde_json::json!({"x": 1}), &["up".into()]));
    }

    #[test]
    fn volume_bin_round_trip_and_truncation_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let g = Geometry {
            dims: [3, 2, 4],
            spacing: [0.5, 0.5, 2.0],
            origin: [1.0, 2.0, 3.0],
            axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        };
        let hu = ndarray::Array3::from_shape_fn(g.shape(), |(k, j, i)| (k * 100 + j * 10 + i) as i16 - 1000);
        let v = Volume { geometry: g, hu };
        let p = dir.path().join("v.bin");
        let mut f = fs::File::create(&p).unwrap();
        write_volume_bin(&mut f, &v).unwrap();
        drop(f);
        let back = read_volume_bin(&p).unwrap();
        assert_eq!(back.hu, v.hu);
        assert_eq!(back.geometry, v.geometry);
        let len = fs::metadata(&p).unwrap().len();
        fs::OpenOptions::new().write(true).open(&p).unwrap().set_len(len - 3).unwrap();
        assert!(read_volume_bin(&p).is_err());
    }

    #[test]
    fn stage_writer_commits_atomically_and_cleans_up_on_drop() {
        let dir = tempfile::tempdir().unwrap();
        {
            let mut w = StageWriter::create(dir.path(), "x").unwrap();
            w.write("a.txt", b"hello").unwrap();
            // dropped without commit
        }
        assert!(!dir.path().join("x").exists());
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 0);
        let mut w = StageWriter::create(dir.path(), "x").unwrap();
        w.write("a.txt", b"hello").unwrap();
        let m = Manifest {
            stage: "x".into(),
            format_version: 3,
            tool_version: TOOL_VERSION.into(),
            key: "k".into(),
            upstream_keys: vec![],
            config: serde_json::Value::Null,
            files: vec![],
            timings_s: BTreeMap::new(),
            warnings: vec![],
            metadata: serde_json::Value::Null,
        };
        w.commit(m).unwrap();
        assert!(cached_manifest(dir.path(), "x", 3, "k").is_some());
        assert!(cached_manifest(dir.path(), "x", 4, "k").is_none(), "a format bump invalidates");
        assert!(cached_manifest(dir.path(), "x", 3, "other").is_none());
        fs::write(dir.path().join("x/a.txt"), b"hell").unwrap();
        assert!(cached_manifest(dir.path(), "x", 3, "k").is_none(), "a file of the wrong size invalidates");
    }
}
