//! The cache's on-disk half: each stage's folder `OUT/<stage>/` with its `manifest.json` ([`Manifest`]: format
//! version, key, upstream keys, configuration, every file's size and XXH3-128 content hash, timings, warnings,
//! metadata), the key itself ([`stage_key`]), the atomic writer ([`StageWriter`]) and the check of a cached folder
//! ([`check_cache`]).
//!
//! Atomicity: a stage is written into `OUT/.<stage>.tmp-<pid>/`, its manifest last, and the folder is renamed into
//! place only when complete; a writer dropped without committing removes its folder. A stage folder is trusted only
//! if its manifest parses, its format version and key match, and every file it lists is there with the recorded
//! size and content hash.
//!
//! It knows no stage: what goes into a key, how an artifact is read back and when a stage runs is the stage
//! wiring's and [`super::runner`]'s; the lock on OUT is [`super::lock`].

use std::collections::BTreeMap;
use std::fs;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::provenance::{code_hash, hash_parts, TOOL_VERSION};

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

/// The cache key of a stage: SHA-256 over the stage's name, the tool version, the stage's code hash
/// ([`code_hash`]), its format version, its configuration and its upstream keys.
pub fn stage_key(stage: &str, format_version: u32, config: &serde_json::Value, upstream: &[String]) -> String {
    let cfg = serde_json::to_vec(config).expect("a JSON value serialises");
    let mut parts: Vec<&[u8]> = vec![stage.as_bytes(), TOOL_VERSION.as_bytes(), code_hash(stage).as_bytes()];
    let fv = format_version.to_le_bytes();
    parts.push(&fv);
    parts.push(&cfg);
    for u in upstream {
        parts.push(u.as_bytes());
    }
    hash_parts(&parts)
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
