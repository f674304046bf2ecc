//! The pipeline runner: the only code that touches the output folder.
//!
//! Each stage writes `OUT/<stage>/` holding its artifacts and a `manifest.json` (artifact format version, a cache
//! key, timings, warnings, metadata). The key hashes the upstream keys, the stage's configuration, the tool version
//! and the artifact format version, so changing one stage's configuration reruns that stage and those after it and
//! never those before; a format bump makes stale caches rebuild instead of being misread.
//!
//! Atomicity: a stage is written into `OUT/.<stage>.tmp-<pid>/`, its manifest last, and the folder is renamed into
//! place only when complete. A killed run therefore leaves at most a temporary folder (removed by the next run that
//! locks OUT, once its writer's process is gone), and a stage folder is trusted only if its manifest parses, its
//! format version and key match, and every file it lists is there with the recorded size and XXH3-128 content hash
//! ([`check_cache`]); otherwise, or when its artifact does not read, the stage is recomputed with a message.
//!
//! Locking: every stage command holds [`OutLock`] on OUT; a second run on the same OUT fails at once, naming the
//! holder's PID. Failures: a failed plan stage still lets the report be written, then fails the run
//! ([`StageFailed`]).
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
    /// XXH3-128 of the file's content, as hex: checked when the stage is loaded from the cache, so that an edit
    /// or damage that keeps the size is noticed. A manifest without it (written before it was recorded) does not
    /// parse, and its stage is recomputed.
    pub xxh3: String,
}

/// XXH3-128 of `bytes`, as hex (the content hash of [`FileRecord::xxh3`]).
pub fn content_hash(bytes: &[u8]) -> String {
    format!("{:032x}", xxhash_rust::xxh3::xxh3_128(bytes))
}

/// XXH3-128 of a file's content, as hex, read in 1 MiB pieces.
pub fn file_hash(path: &Path) -> std::io::Result<String> {
    let mut f = fs::File::open(path)?;
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(format!("{:032x}", h.digest128()))
}

/// A writer that hashes what goes through it (XXH3-128), so a stage's files are hashed as they are written.
pub struct HashingWriter<W: Write> {
    inner: W,
    hasher: xxhash_rust::xxh3::Xxh3,
}

impl<W: Write> std::fmt::Debug for HashingWriter<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("HashingWriter")
    }
}

impl<W: Write> Write for HashingWriter<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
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

    /// Write a file through a buffered writer that hashes its content on the way.
    pub fn write_with(
        &mut self,
        name: &str,
        f: impl FnOnce(&mut HashingWriter<BufWriter<fs::File>>) -> std::io::Result<()>,
    ) -> Result<()> {
        let path = self.tmp.join(name);
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent).with_context(|| format!("{}: cannot create", parent.display()))?;
        }
        let file = fs::File::create(&path).with_context(|| format!("{}: cannot create", path.display()))?;
        let mut w =
            HashingWriter { inner: BufWriter::with_capacity(1 << 20, file), hasher: xxhash_rust::xxh3::Xxh3::new() };
        f(&mut w).with_context(|| format!("{}: write failed", path.display()))?;
        let xxh3 = format!("{:032x}", w.hasher.digest128());
        let file = w
            .inner
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("{}: write failed", path.display()))?;
        file.sync_all().with_context(|| format!("{}: write failed", path.display()))?;
        let bytes = file.metadata().with_context(|| format!("{}: cannot stat", path.display()))?.len();
        self.files.push(FileRecord { name: name.to_string(), bytes, xxh3 });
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

/// True unless process `pid` is known to be gone. On Linux `/proc/<pid>` tells; where there is no `/proc`, only
/// this process counts as alive (the lock on OUT keeps any other portplan out of the folder while it runs).
fn process_alive(pid: u32) -> bool {
    if pid == std::process::id() {
        return true;
    }
    let proc_ = Path::new("/proc");
    proc_.join("self").exists() && proc_.join(pid.to_string()).exists()
}

/// The writer's process of a temporary folder `.<stage>.tmp-<pid>` or `.<stage>.old-<pid>` (or of a batch
/// summary's `.<name>.tmp-<pid>` file), if `name` is one.
fn temporary_owner(name: &str) -> Option<u32> {
    if !name.starts_with('.') {
        return None;
    }
    let (_, pid) = name.rsplit_once(".tmp-").or_else(|| name.rsplit_once(".old-"))?;
    pid.parse().ok()
}

/// Remove the temporary folders (and files) left in OUT by runs that were killed: only those whose writing process
/// is gone, never a live run's. Called once per lock on OUT ([`OutLock::acquire`]).
fn clean_stale(out: &Path) {
    let Ok(entries) = fs::read_dir(out) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        match temporary_owner(&name) {
            Some(pid) if !process_alive(pid) => {
                let p = e.path();
                if p.is_dir() {
                    fs::remove_dir_all(&p).ok();
                } else {
                    fs::remove_file(&p).ok();
                }
            }
            _ => {}
        }
    }
}

/// The lock file in OUT (it stays there; removing a lock file would race with a run that is opening it).
pub const LOCK_FILE: &str = ".portplan.lock";

/// Errors taking the lock on an output folder.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error(
        "{out}: the output folder is in use by another portplan run (process {pid}); wait for it to finish, or \
         use another --out"
    )]
    Held { out: PathBuf, pid: String },
    #[error("{path}: cannot lock the output folder: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// Output folders this process holds locked, with their lock file and how many [`OutLock`]s share each.
static HELD: std::sync::Mutex<BTreeMap<PathBuf, (fs::File, usize)>> = std::sync::Mutex::new(BTreeMap::new());

/// An advisory lock on an output folder (`OUT/.portplan.lock`, `flock`-style through `std::fs::File::try_lock`),
/// held while a stage command runs. A second run on the same OUT does not wait: it fails at once with
/// [`LockError::Held`], naming the holder's PID (written into the lock file). The lock is re-entrant within one
/// process (`report` runs `fit`, which runs `segment`, ...), and the operating system releases it when the process
/// ends, however it ends. Taking it first removes stale temporary folders of killed runs ([`clean_stale`]).
#[derive(Debug)]
pub struct OutLock {
    key: PathBuf,
}

impl OutLock {
    /// Lock `out` (created if absent).
    pub fn acquire(out: &Path) -> Result<OutLock, LockError> {
        use std::io::Seek;
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| LockError::Io { path, source }
        };
        fs::create_dir_all(out).map_err(io(out))?;
        let key = fs::canonicalize(out).map_err(io(out))?;
        let mut held = HELD.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(entry) = held.get_mut(&key) {
            entry.1 += 1;
            return Ok(OutLock { key });
        }
        let path = key.join(LOCK_FILE);
        let mut file = fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io(&path))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(fs::TryLockError::WouldBlock) => {
                let mut pid = String::new();
                file.read_to_string(&mut pid).ok();
                let pid = pid.trim();
                let pid = if pid.is_empty() { "unknown".to_string() } else { pid.to_string() };
                return Err(LockError::Held { out: out.to_path_buf(), pid });
            }
            Err(fs::TryLockError::Error(e)) => return Err(io(&path)(e)),
        }
        file.set_len(0)
            .and_then(|_| file.rewind())
            .and_then(|_| writeln!(file, "{}", std::process::id()))
            .map_err(io(&path))?;
        clean_stale(&key);
        held.insert(key.clone(), (file, 1));
        Ok(OutLock { key })
    }
}

impl Drop for OutLock {
    fn drop(&mut self) {
        let mut held = HELD.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(entry) = held.get_mut(&self.key) {
            entry.1 -= 1;
            if entry.1 == 0 {
                // Closing the file releases the lock.
                held.remove(&self.key);
            }
        }
    }
}

/// Why a cached stage folder is not used.
#[derive(Debug, Clone, PartialEq)]
pub enum CacheMiss {
    /// No stage folder, or one computed with other code, settings, inputs or format (a normal recompute).
    Stale,
    /// The folder is the right one but damaged or edited: the reason, naming the file.
    Damaged(String),
}

/// The cached manifest of a stage, if it is complete, matches `key` and `format_version`, and every file it lists
/// is there with the recorded size and content hash (XXH3-128, read in parallel).
pub fn check_cache(out: &Path, stage: &str, format_version: u32, key: &str) -> Result<Manifest, CacheMiss> {
    check_cache_deferring(out, stage, format_version, key, &[])
}

/// [`check_cache`], with the content hash of the files named in `deferred` left to their loader, which reads them
/// whole anyway and checks the hash as it reads (`volume.bin`: [`read_volume_bin_hashed`]); their sizes are still
/// checked here.
pub fn check_cache_deferring(
    out: &Path,
    stage: &str,
    format_version: u32,
    key: &str,
    deferred: &[&str],
) -> Result<Manifest, CacheMiss> {
    use rayon::prelude::*;
    let dir = out.join(stage);
    let Ok(bytes) = fs::read(dir.join("manifest.json")) else { return Err(CacheMiss::Stale) };
    let Ok(v) = serde_json::from_slice::<serde_json::Value>(&bytes) else {
        return Err(CacheMiss::Damaged(format!("{stage}/manifest.json is not valid JSON")));
    };
    if v["stage"] != stage || v["format_version"] != format_version || v["key"] != key {
        return Err(CacheMiss::Stale);
    }
    // The right key but not a manifest of this layout (one written before content hashes were recorded).
    let m: Manifest = serde_json::from_value(v).map_err(|_| CacheMiss::Stale)?;
    let bad: Vec<String> = m
        .files
        .par_iter()
        .filter_map(|f| {
            let p = dir.join(&f.name);
            let len = match fs::metadata(&p) {
                Ok(md) => md.len(),
                Err(_) => return Some(format!("{stage}/{} is missing", f.name)),
            };
            if len != f.bytes {
                return Some(format!("{stage}/{} has {len} bytes, the manifest says {}", f.name, f.bytes));
            }
            if deferred.contains(&f.name.as_str()) {
                return None;
            }
            match file_hash(&p) {
                Ok(h) if h == f.xxh3 => None,
                Ok(_) => Some(format!("{stage}/{} differs from its recorded content hash (edited or damaged)", f.name)),
                Err(e) => Some(format!("{stage}/{}: cannot read: {e}", f.name)),
            }
        })
        .collect();
    match bad.into_iter().next() {
        Some(why) => Err(CacheMiss::Damaged(why)),
        None => Ok(m),
    }
}

/// [`check_cache`] without the reason.
pub fn cached_manifest(out: &Path, stage: &str, format_version: u32, key: &str) -> Option<Manifest> {
    check_cache(out, stage, format_version, key).ok()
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

/// Largest JSON header [`read_volume_bin`] accepts (a real one is a few hundred bytes).
const VOLUME_HEADER_MAX: u64 = 1 << 20;

/// Read a volume written by [`write_volume_bin`]. Every length is checked against the file's size before anything
/// is allocated: a damaged or foreign file is an error naming it, never a panic or a huge allocation.
pub fn read_volume_bin(path: &Path) -> Result<Volume> {
    Ok(read_volume_bin_hashed(path)?.0)
}

/// A reader that hashes what it reads (XXH3-128).
struct HashingReader<R: Read> {
    inner: R,
    hasher: xxhash_rust::xxh3::Xxh3,
}

impl<R: Read> Read for HashingReader<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.hasher.update(&buf[..n]);
        Ok(n)
    }
}

/// [`read_volume_bin`], also returning the file's content hash ([`content_hash`]'s form), computed while reading
/// (the whole file is read: its size is checked against the header's grid).
pub fn read_volume_bin_hashed(path: &Path) -> Result<(Volume, String)> {
    let f = fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let file_len = f.metadata().with_context(|| format!("{}: cannot stat", path.display()))?.len();
    let mut r = BufReader::with_capacity(1 << 20, HashingReader { inner: f, hasher: xxhash_rust::xxh3::Xxh3::new() });
    let mut magic = [0u8; 8];
    r.read_exact(&mut magic).with_context(|| format!("{}: truncated", path.display()))?;
    if &magic != VOLUME_MAGIC {
        bail!("{}: not a portplan volume file", path.display());
    }
    let mut len = [0u8; 4];
    r.read_exact(&mut len).with_context(|| format!("{}: truncated header", path.display()))?;
    let header_len = u32::from_le_bytes(len) as u64;
    if header_len > VOLUME_HEADER_MAX || 12 + header_len > file_len {
        bail!("{}: header length {header_len} does not fit the file ({file_len} bytes)", path.display());
    }
    let mut header = vec![0u8; header_len as usize];
    r.read_exact(&mut header).with_context(|| format!("{}: truncated header", path.display()))?;
    let h: VolumeHeader = serde_json::from_slice(&header).with_context(|| format!("{}: bad header", path.display()))?;
    if h.format_version != INGEST_FORMAT_VERSION || h.dtype != "int16-le" {
        bail!("{}: volume format {} ({}) is not {}", path.display(), h.format_version, h.dtype, INGEST_FORMAT_VERSION);
    }
    let g = h.geometry;
    let samples = g.dims.iter().try_fold(1u64, |n, &d| n.checked_mul(d as u64)).filter(|&n| n > 0);
    let data_len = file_len - 12 - header_len;
    if samples.and_then(|n| n.checked_mul(2)) != Some(data_len) {
        bail!(
            "{}: the header's grid {:?} does not match the {data_len} bytes of samples in the file",
            path.display(),
            g.dims
        );
    }
    if !(g.spacing.iter().chain(g.origin.iter()).chain(g.axes.iter().flatten()).all(|v| v.is_finite())
        && g.spacing.iter().all(|&v| v > 0.0))
    {
        bail!("{}: the header's geometry has a non-finite or non-positive value", path.display());
    }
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
    let mut rest = Vec::new();
    r.read_to_end(&mut rest)?;
    let hash = format!("{:032x}", r.get_ref().hasher.digest128());
    Ok((Volume { geometry: g, hu }, hash))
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
        let _lock = OutLock::acquire(&self.out)?;
        let fingerprint = folder_fingerprint(dir)?;
        let cfg = serde_json::to_value(config)?;
        let key = stage_key("ingest", INGEST_FORMAT_VERSION, &cfg, std::slice::from_ref(&fingerprint));
        let load = |d: &Path, m: &Manifest| {
            let (volume, hash) = read_volume_bin_hashed(&d.join("volume.bin"))?;
            if !m.files.iter().any(|f| f.name == "volume.bin" && f.xxh3 == hash) {
                bail!("ingest/volume.bin differs from its recorded content hash (edited or damaged)");
            }
            let meta: StudyMeta = serde_json::from_value(m.metadata["study"].clone())
                .context("ingest/manifest.json: the study metadata do not parse")?;
            Ok(IngestArtifact { volume, meta })
        };
        if let Some(s) = self.load_cached_deferring("ingest", INGEST_FORMAT_VERSION, &key, &["volume.bin"], load) {
            return Ok(s);
        }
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
        let mut timings = BTreeMap::new();
        timings.insert("scan_headers".into(), t_scan);
        timings.insert("decode".into(), t_decode);
        timings.insert("write_volume_bin".into(), t_bin);
        timings.insert("write_nifti".into(), t_nii);
        timings.insert("total".into(), t0.elapsed().as_secs_f64());
        let manifest = w.commit(
            Manifest::new("ingest", INGEST_FORMAT_VERSION, key, vec![fingerprint], manifest_cfg)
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
    /// The stage from the cache, if [`check_cache`] accepts it and `load` can read it; otherwise None (after
    /// saying why, when the folder was damaged or unreadable), and the caller recomputes the stage.
    fn load_cached<T>(
        &self,
        stage: &str,
        version: u32,
        key: &str,
        load: impl FnOnce(&Path, &Manifest) -> Result<T>,
    ) -> Option<Stage<T>> {
        self.load_cached_deferring(stage, version, key, &[], load)
    }

    /// [`Runner::load_cached`], leaving the content hashes of `deferred` files to `load`
    /// ([`check_cache_deferring`]).
    fn load_cached_deferring<T>(
        &self,
        stage: &str,
        version: u32,
        key: &str,
        deferred: &[&str],
        load: impl FnOnce(&Path, &Manifest) -> Result<T>,
    ) -> Option<Stage<T>> {
        if self.force {
            return None;
        }
        let t = Instant::now();
        let m = match check_cache_deferring(&self.out, stage, version, key, deferred) {
            Ok(m) => m,
            Err(CacheMiss::Stale) => return None,
            Err(CacheMiss::Damaged(why)) => {
                self.say(&format!("{stage}: cached artifact damaged ({why}); recomputing"));
                return None;
            }
        };
        let t_check = t.elapsed().as_secs_f64();
        match load(&self.out.join(stage), &m) {
            Ok(value) => {
                self.say(&format!(
                    "{stage}: up to date, nothing to do (key {}, content hashes checked in {t_check:.3} s, loaded in \
                     {:.2} s)",
                    &key[..12],
                    t.elapsed().as_secs_f64()
                ));
                Some(Stage { value, manifest: m, reused: true })
            }
            Err(e) => {
                self.say(&format!("{stage}: cached artifact damaged or unreadable ({e:#}); recomputing"));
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
        let _lock = OutLock::acquire(&self.out)?;
        let ing = self.ingest(dir, ingest_cfg)?;
        let cfg = json_value(&procedure.segment)?;
        let key = stage_key("segment", segment::RIBS_FORMAT_VERSION, &cfg, std::slice::from_ref(&ing.manifest.key));
        if let Some(s) = self.load_cached("segment", segment::RIBS_FORMAT_VERSION, &key, |d, _| {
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
        // Names and colours beside the label map (3D Slicer's colour table, TotalSegmentator's class map), and
        // one label per intercostal space in a second map.
        let values = crate::labels::known();
        w.write("labels.ctbl", crate::labels::slicer_colour_table(&values, "portplan labels.nii.gz").as_bytes())?;
        w.write("labels.json", &serde_json::to_vec_pretty(&crate::labels::class_map_json(&values))?)?;
        let curves: Vec<_> = seg.report.ics.iter().map(|c| (c.side, c.number, c.mid_curve.clone())).collect();
        let ics = crate::labels::split_ics(&seg.labels, &ing.value.volume.geometry, &curves);
        w.write(
            "ics_labels.nii.gz",
            &crate::nifti::encode_nii_gz(
                &ing.value.volume.geometry,
                ics.as_slice().expect("contiguous"),
                &format!("portplan {TOOL_VERSION} ICS labels"),
            ),
        )?;
        w.write("ics_labels.ctbl", crate::labels::ics_colour_table().as_bytes())?;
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
        let _lock = OutLock::acquire(&self.out)?;
        let (ing, seg) = self.segment(dir, ingest_cfg, procedure)?;
        let targets = match &options.targets {
            Some(p) => {
                let text =
                    fs::read_to_string(p).with_context(|| format!("{}: cannot read the targets file", p.display()))?;
                let (items, skipped) = fit::markups::parse_with_warnings(&p.display().to_string(), &text)?;
                Some((p.display().to_string(), items, text, skipped))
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
        if let Some(s) = self.load_cached("fit", fit::ANATOMY_FORMAT_VERSION, &key, |d, _| {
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
        let mut anatomy = fit::run(&input, &procedure.fit, &pb)?;
        // The targets file's skipped (unplaced) points are the fit stage's warnings too.
        anatomy.warnings.extend(targets.iter().flat_map(|t| t.3.iter().cloned()));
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
        let _lock = OutLock::acquire(&self.out)?;
        let (ing, seg, fit) = self.fit(dir, ingest_cfg, procedure, options)?;
        let robot = plan_robot(procedure, &cfg)?;
        let key_cfg = serde_json::json!({
            "plan": cfg,
            "procedure": procedure.name,
            "robot_sha256": hash_parts(&[robot.toml.as_bytes()]),
        });
        let key = stage_key("plan", plan::PLAN_FORMAT_VERSION, &key_cfg, std::slice::from_ref(&fit.manifest.key));
        if let Some(s) = self.load_cached("plan", plan::PLAN_FORMAT_VERSION, &key, |d, _| {
            Ok(serde_json::from_slice::<Plan>(&fs::read(d.join("plan.json"))?)?)
        }) {
            return Ok((ing, seg, fit, s));
        }
        let t0 = Instant::now();
        let pb = progress_bar(self.verbosity, "plan");
        let result = plan::cabg::plan_with_progress(&fit.value, &robot, &cfg, &procedure.name, &pb)?;
        pb.finish_and_clear();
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
                    "best": best.map(|b| format!(
                        "robot's right instrument: patient's left ICS {}; robot's left instrument: patient's left ICS {}",
                        b.right_ics, b.left_ics
                    )),
                    "verified": result.verification.as_ref().map(|v| v.passed),
                    "starts": result.solver.n_starts,
                    "feasible_starts": result.solver.n_feasible_starts,
                })),
        )?;
        self.say_warnings(&result.warnings);
        let summary = match best {
            Some(b) => format!(
                "best pair: robot's right instrument in the patient's left {} ICS, robot's left instrument in the \
                 patient's left {} ICS (U = {:.4}, clearance {:.1} mm), verification {}",
                crate::fit::ics::ordinal(b.right_ics),
                crate::fit::ics::ordinal(b.left_ics),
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
        let _lock = OutLock::acquire(&self.out)?;
        let (ing, seg, fit) = self.fit(dir, ingest_cfg, procedure, options)?;
        let cfg = plan::abdominal::AbdominalConfig::from_procedure(procedure)?;
        let base = procedure.base_dir.clone().unwrap_or_else(|| PathBuf::from("."));
        let robot = cfg.load_robot(&base)?;
        let key_cfg = serde_json::json!({ "config": cfg, "procedure": procedure.name, "robot": format!("{robot:?}") });
        let key = stage_key("plan", plan::PLAN_FORMAT_VERSION, &key_cfg, std::slice::from_ref(&fit.manifest.key));
        if let Some(s) = self.load_cached("plan", plan::PLAN_FORMAT_VERSION, &key, |d, _| {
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
            "plan (abdominal): computed in {:.2} s: {} set-ups on the Pareto front, chosen: {} ({})",
            t0.elapsed().as_secs_f64(),
            result.front.len(),
            result.chosen.description,
            if result.chosen.feasible { "satisfies its constraints" } else { "VIOLATES a constraint" }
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

/// A stage failed, and the run carried on to write the report, which says why: the run still fails, with the
/// failure's own exit code (see [`crate::error`]).
#[derive(Debug, thiserror::Error)]
#[error("the {stage} stage failed: {reason} (the report in {report} says so)")]
pub struct StageFailed {
    pub stage: String,
    /// The failure's error chain, `{:#}`.
    pub reason: String,
    /// The report folder written despite the failure.
    pub report: PathBuf,
    /// The exit code of the failure itself.
    pub exit_code: i32,
}

/// The report stage's summary as the runner returns it.
#[derive(Debug, Clone)]
pub struct ReportArtifact {
    pub summary: serde_json::Value,
    pub dir: PathBuf,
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
    ) -> Result<Stage<ReportArtifact>> {
        let _lock = OutLock::acquire(&self.out)?;
        // `--anonymise` reaches back to ingest, so that no manifest holds an identifier either.
        let ingest_cfg = &IngestConfig { anonymise: ingest_cfg.anonymise || config.anonymise, ..ingest_cfg.clone() };
        // The plan first (it computes or loads every stage before it and says so once); the stages before it are
        // loaded again quietly (when the plan failed, fit says what it does).
        let (plan_status, plan_record, plan_failure) = self.plan_for_report(dir, ingest_cfg, procedure, fit_options);
        let quiet = match plan_record {
            // Just computed or loaded by the plan: load them silently, never recompute (not even with --force).
            Some(_) => Runner { verbosity: Verbosity::Quiet, force: false, ..self.clone() },
            None => self.clone(),
        };
        let (ing, seg, fit) = quiet.fit(dir, ingest_cfg, procedure, fit_options)?;
        let report_dir = self.out.join("report");
        let failed = |stage: Stage<ReportArtifact>| -> Result<Stage<ReportArtifact>> {
            match &plan_failure {
                None => Ok(stage),
                Some((reason, exit_code)) => Err(StageFailed {
                    stage: "plan".into(),
                    reason: reason.clone(),
                    report: report_dir.clone(),
                    exit_code: *exit_code,
                }
                .into()),
            }
        };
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
        if let Some(s) = self.load_cached("report", report::REPORT_FORMAT_VERSION, &key, |d, _| {
            Ok(ReportArtifact {
                summary: serde_json::from_slice(&fs::read(d.join("summary.json"))?)?,
                dir: d.to_path_buf(),
            })
        }) {
            return failed(s);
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
        failed(Stage {
            value: ReportArtifact { summary: rep.summary, dir: self.out.join("report") },
            manifest,
            reused: false,
        })
    }

    /// The plan as the report sees it: present (with its key and warnings) or absent with the reason in words, and
    /// the failure (its error chain and exit code) when the plan stage failed. A failed plan stage is not an error
    /// here: the report says why there is no plan, and [`Runner::report`] fails the run after writing it.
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
            (
                PlanStatus::Absent(format!("the {what} stage failed: {e:#}")),
                None,
                Some((format!("{e:#}"), crate::error::exit_code(&e))),
            )
        };
        match procedure.kind {
            ProcedureKind::Cabg => match self.plan(dir, ingest_cfg, procedure, fit_options) {
                Ok((_, _, _, stage)) => {
                    let robot =
                        procedure.plan.as_ref().and_then(|cfg| plan_robot(procedure, cfg).ok()).map(|r| r.model);
                    let view = report::adapt::from_cabg(&stage.value, &stage.manifest.key, robot.as_ref());
                    (PlanStatus::Present(Box::new(view)), Some((stage.manifest.key, stage.manifest.warnings)), None)
                }
                Err(e) => failure(e, "plan"),
            },
            ProcedureKind::Abdominal => match self.plan_abdominal(dir, ingest_cfg, procedure, fit_options) {
                Ok((_, _, _, stage)) => {
                    let view = report::adapt::from_abdominal(&stage.value, &stage.manifest.key);
                    (PlanStatus::Present(Box::new(view)), Some((stage.manifest.key, stage.manifest.warnings)), None)
                }
                Err(e) => failure(e, "abdominal plan"),
            },
        }
    }
}

/// What [`Runner::report`] learns of the plan: its status for the report, its key and warnings when present, and
/// the failure (error chain, exit code) when the plan stage failed.
type PlanForReport = (report::PlanStatus, Option<(String, Vec<String>)>, Option<(String, i32)>);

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
    fn failed(study: String, seconds: f64, error: String) -> BatchRow {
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
            error: Some(error),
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
                let recommended = s["plan"]["recommended"].as_bool().unwrap_or(false);
                let point = |v: &serde_json::Value| -> Option<[f64; 3]> {
                    let a = v.as_array()?;
                    Some([a.first()?.as_f64()?, a.get(1)?.as_f64()?, a.get(2)?.as_f64()?])
                };
                BatchRow {
                    study: name.clone(),
                    ok: recommended,
                    seconds,
                    pages: s["pages"].as_u64(),
                    plan,
                    pair: s["plan"]["chosen_pair"].as_str().unwrap_or("").to_string(),
                    verified: s["plan"]["verification"]["passed"].as_bool(),
                    objective: s["plan"]["objective"].as_f64(),
                    clearance_mm: s["plan"]["clearance_mm"].as_f64(),
                    ports: s["plan"]["ports"]
                        .as_array()
                        .map(|a| {
                            a.iter()
                                .map(|p| {
                                    (p["role"].as_str().unwrap_or("").to_string(), point(&p["skin_incision_lps_mm"]))
                                })
                                .collect()
                        })
                        .unwrap_or_default(),
                    warnings,
                    report: Some(format!("{name}/report/report.pdf")),
                    error: (!recommended).then(|| {
                        format!(
                            "ports not recommended: {}",
                            s["plan"]["not_recommended_because"]
                                .as_str()
                                .or(s["plan"]["absent"].as_str())
                                .unwrap_or("no plan")
                        )
                    }),
                }
            }
            Ok(Err(e)) => {
                runner.say(&format!("study {name} failed: {e:#}"));
                // A stage that failed after which the report was still written: the row links it.
                let reported = e.downcast_ref::<StageFailed>().is_some();
                BatchRow {
                    report: reported.then(|| format!("{name}/report/report.pdf")),
                    ..BatchRow::failed(name.clone(), seconds, format!("{e:#}"))
                }
            }
            Err(panic) => {
                let msg = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "unknown panic".into());
                runner.say(&format!("study {name} failed (internal error): {msg}"));
                BatchRow::failed(name.clone(), seconds, format!("internal error: {msg}"))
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
