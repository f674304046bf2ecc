//! The runner and its one stage step: [`Runner::step`] takes a stage's key, returns the artifact already made in
//! this run if there is one (the per-run memo), else the cached folder if [`check_cache`] accepts it and its loader
//! reads it, else computes the stage, writes it atomically with its manifest ([`StageWriter`]) and says "computed";
//! every stage goes through it, so each stage is computed or loaded at most once per [`Runner`] and the messages,
//! the lock on OUT and `--force` mean the same for all of them.
//!
//! It knows no stage: what a stage's key hashes, how its artifact is read back and how it is computed are the stage
//! wiring's (`pipeline/ingest.rs` ... `pipeline/dicom.rs`), passed in as a [`StageSpec`] and two closures.

use std::any::Any;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use anyhow::Result;

use super::cache::{check_cache_deferring, stage_key, CacheMiss, Manifest, Stage, StageWriter};
use super::lock::OutLock;

/// How the runner reports to the user.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verbosity {
    Quiet,
    Normal,
}

/// The artifacts made (computed or loaded) in this run, by stage and key.
#[derive(Default)]
struct Memo(Mutex<HashMap<(String, String), Arc<dyn Any + Send + Sync>>>);

impl std::fmt::Debug for Memo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.0.lock().map(|m| m.len()).unwrap_or(0);
        write!(f, "Memo({n} artifacts)")
    }
}

/// The runner: an output folder, how to treat its cache, and the artifacts made so far in this run. A runner is
/// one run: make a new one ([`Runner::new`]) for another run or another OUT. It locks OUT at its first stage and
/// holds the lock until it is dropped.
#[derive(Debug)]
pub struct Runner {
    pub out: PathBuf,
    /// Recompute every stage asked for, ignoring the cache (each stage once: within the run it is then reused).
    pub force: bool,
    pub verbosity: Verbosity,
    memo: Memo,
    lock: OnceLock<OutLock>,
}

/// What the step needs to know of a stage before computing it.
#[derive(Debug)]
pub(crate) struct StageSpec<'a> {
    /// The stage folder's name (`OUT/<stage>/`), also its name in the key and the code hash.
    pub stage: &'static str,
    /// The stage as messages name it ("plan (abdominal)").
    pub label: &'a str,
    pub format_version: u32,
    /// The configuration hashed into the key (and recorded in the manifest unless [`Computed::manifest_config`]).
    pub config: serde_json::Value,
    pub upstream: Vec<String>,
    /// Files whose content hash the loader checks as it reads them ([`check_cache_deferring`]).
    pub deferred: &'a [&'a str],
}

/// What a stage's computation hands back to the step, its files already written into the [`StageWriter`].
#[derive(Debug)]
pub(crate) struct Computed<T> {
    pub value: T,
    /// Seconds per step; the step adds `total`.
    pub timings_s: BTreeMap<String, f64>,
    pub warnings: Vec<String>,
    pub metadata: serde_json::Value,
    /// The configuration as the manifest records it, when not the hashed one (ingest's, with identifiers removed).
    pub manifest_config: Option<serde_json::Value>,
    /// What was made, in words: the rest of the "<stage>: computed in N s: ..." line.
    pub summary: String,
}

impl<T> Computed<T> {
    pub fn new(value: T, summary: String) -> Self {
        Computed {
            value,
            timings_s: BTreeMap::new(),
            warnings: vec![],
            metadata: serde_json::Value::Null,
            manifest_config: None,
            summary,
        }
    }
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
    /// A run on `out`, with nothing made yet.
    pub fn new(out: impl Into<PathBuf>, force: bool, verbosity: Verbosity) -> Runner {
        Runner { out: out.into(), force, verbosity, memo: Memo::default(), lock: OnceLock::new() }
    }

    /// Echo a stage's warnings (unless quiet).
    pub(crate) fn say_warnings(&self, warnings: &[String]) {
        for w in warnings {
            self.say(&format!("warning: {w}"));
        }
    }

    pub(crate) fn say(&self, msg: &str) {
        if self.verbosity == Verbosity::Normal {
            eprintln!("{msg}");
        }
    }

    /// Lock OUT for the rest of this run (once; [`OutLock`] fails at once when another run holds it).
    pub(crate) fn hold_lock(&self) -> Result<()> {
        if self.lock.get().is_none() {
            let lock = OutLock::acquire(&self.out)?;
            // A second lock of this process on OUT only counts up; dropping either leaves it held.
            let _ = self.lock.set(lock);
        }
        Ok(())
    }

    fn remembered<T: Any + Send + Sync>(&self, stage: &str, key: &str) -> Option<Arc<Stage<T>>> {
        let memo = self.memo.0.lock().unwrap_or_else(|e| e.into_inner());
        memo.get(&(stage.to_string(), key.to_string())).cloned()?.downcast::<Stage<T>>().ok()
    }

    fn remember<T: Any + Send + Sync>(&self, stage: &str, key: &str, s: Stage<T>) -> Arc<Stage<T>> {
        let s = Arc::new(s);
        let mut memo = self.memo.0.lock().unwrap_or_else(|e| e.into_inner());
        memo.insert((stage.to_string(), key.to_string()), s.clone());
        s
    }

    /// The one stage step: the artifact made earlier in this run, else the cached one (unless `--force`), else
    /// `compute`d, written atomically with its manifest and remembered. OUT is locked first ([`Runner::hold_lock`]).
    pub(crate) fn step<T: Any + Send + Sync>(
        &self,
        spec: StageSpec<'_>,
        load: impl FnOnce(&Path, &Manifest) -> Result<T>,
        compute: impl FnOnce(&mut StageWriter) -> Result<Computed<T>>,
    ) -> Result<Arc<Stage<T>>> {
        self.hold_lock()?;
        let key = stage_key(spec.stage, spec.format_version, &spec.config, &spec.upstream);
        if let Some(s) = self.remembered::<T>(spec.stage, &key) {
            return Ok(s);
        }
        if !self.force {
            if let Some(s) = self.load_cached(spec.stage, spec.format_version, &key, spec.deferred, load) {
                return Ok(self.remember(spec.stage, &key, s));
            }
        }
        let t0 = Instant::now();
        let mut w = StageWriter::create(&self.out, spec.stage)?;
        let c = compute(&mut w)?;
        let mut timings = c.timings_s;
        timings.insert("total".into(), t0.elapsed().as_secs_f64());
        let config = c.manifest_config.unwrap_or(spec.config);
        let manifest = w.commit(
            Manifest::new(spec.stage, spec.format_version, key.clone(), spec.upstream, config)
                .with_timings(timings)
                .with_warnings(c.warnings.clone())
                .with_metadata(c.metadata),
        )?;
        self.say_warnings(&c.warnings);
        self.say(&format!("{}: computed in {:.2} s: {}", spec.label, t0.elapsed().as_secs_f64(), c.summary));
        Ok(self.remember(spec.stage, &key, Stage { value: c.value, manifest, reused: false }))
    }

    /// The stage from the cache, if [`check_cache_deferring`] accepts it and `load` can read it; otherwise None
    /// (after saying why, when the folder was damaged or unreadable), and the caller recomputes the stage.
    fn load_cached<T>(
        &self,
        stage: &str,
        version: u32,
        key: &str,
        deferred: &[&str],
        load: impl FnOnce(&Path, &Manifest) -> Result<T>,
    ) -> Option<Stage<T>> {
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
}
