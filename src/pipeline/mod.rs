//! The pipeline runner: the only code that touches the output folder. Each stage writes `OUT/<stage>/` holding its
//! artifacts and a `manifest.json`; a stage is computed or loaded at most once per run, through one step
//! (`Runner::step`, in [`runner`]), and its cache key hashes its configuration, its upstream keys and the code it runs
//! ([`crate::provenance`]).
//!
//! One file per job:
//! - [`runner`]: the [`Runner`], its per-run memo and the one stage step (key, memo, cache, compute, write, say);
//! - [`cache`]: manifests, keys, the atomic [`StageWriter`], the check of a cached folder;
//! - [`lock`]: the lock on OUT and the clean-up of killed runs' temporary folders;
//! - [`volume_bin`]: the `volume.bin` format;
//! - [`ingest`], [`segment`], [`fit`], [`plan`], [`report`], [`dicom`]: each stage's wiring (its key, how its artifact
//!   is read back, its computation and files), with [`dates`] for the report date;
//! - [`batch`]: batch discovery and the CSV/Markdown summary.
//!
//! The stages themselves (`crate::ingest`, `crate::segment`, ...) are pure functions of typed artifacts that know
//! nothing of this module; no module imports it but the command line (`cli.rs`, `main.rs`, `error.rs`).

pub mod batch;
pub mod cache;
pub mod dates;
pub mod dicom;
pub mod fit;
pub mod ingest;
pub mod lock;
pub mod plan;
pub mod report;
pub mod runner;
pub mod segment;
pub mod volume_bin;

pub use batch::{batch_studies, run_batch, BatchRow, BATCH_PORT_COLUMNS};
pub use cache::{
    cached_manifest, check_cache, check_cache_deferring, file_hash, stage_key, CacheMiss, FileRecord, HashingWriter,
    Manifest, Stage, StageWriter,
};
pub use dates::report_date;
pub use dicom::{is_overlay_figure, DicomArtifact};
pub use fit::FitOptions;
pub use ingest::{anonymised, folder_fingerprint, ingest_summary, IngestArtifact};
pub use lock::{LockError, OutLock, LOCK_FILE};
pub use plan::plan_robot;
pub use report::{ReportArtifact, ReportConfig, StageFailed};
pub use runner::{progress_bar, Runner, Verbosity};
pub use segment::SegmentArtifact;
pub use volume_bin::{read_volume_bin, read_volume_bin_hashed, write_volume_bin, INGEST_FORMAT_VERSION};
