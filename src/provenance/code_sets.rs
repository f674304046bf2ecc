//! Which source files each stage's code hash covers: the one table ([`SETS`]) that `build.rs` hashes from (it
//! includes this file with `#[path]`) and the tests check (`tests/layers.rs`).
//!
//! A stage's set is the code that runs between reading its configuration and writing its artifacts: its own
//! modules, the stage wiring in `pipeline/`, and every module those import, with the sets before it (a change
//! upstream reruns a stage through its upstream key anyway). Files that no stage's artifacts depend on (the command
//! line, DICOMweb, the phantom, the batch summary) are in [`OUTSIDE`]; so is `procedure.rs`, the procedure-file
//! parser, because every value it yields that a stage uses is hashed into that stage's key. `Cargo.toml`,
//! `Cargo.lock` and `build.rs` ([`ALWAYS`]) count for every stage.
//!
//! Pure functions of the file tree, with no dependency beyond `std` (build scripts have none); the FNV-1a hash is a
//! change detector, not a security measure.

use std::path::Path;

/// Files outside `src/` that every stage's hash covers (paths relative to the package root).
pub const ALWAYS: &[&str] = &["Cargo.toml", "Cargo.lock", "build.rs"];

/// The stages with a code hash, in pipeline order (each set's name is its stage's).
pub const STAGES: &[&str] = &["ingest", "segment", "fit", "plan", "report", "dicom"];

/// The set of the files no stage depends on.
pub const OUTSIDE: &str = "outside";

/// The pseudo-set of every file under `src/` (the hash of a name that is no stage).
pub const ALL: &str = "all";

/// Each set: its name, the sets it includes, and the paths under `src/` it adds (a path ending in `/` is the whole
/// folder). A new file under `src/` goes into the set of the stage whose output it changes, else into `outside`;
/// `tests/layers.rs` fails until it is in one, and when a set's file imports a module outside the set.
pub const SETS: &[(&str, &[&str], &[&str])] = &[
    (
        "common",
        &[],
        &["provenance/", "volume.rs", "labels.rs", "pipeline/runner.rs", "pipeline/cache.rs", "pipeline/lock.rs"],
    ),
    ("ingest", &["common"], &["ingest.rs", "nifti.rs", "pipeline/volume_bin.rs", "pipeline/ingest.rs"]),
    ("segment", &["ingest"], &["segment/", "hull.rs", "render.rs", "pipeline/segment.rs"]),
    ("fit", &["segment"], &["fit/", "edt.rs", "pipeline/fit.rs"]),
    ("plan", &["fit"], &["plan/", "robot/", "optim/", "pipeline/plan.rs"]),
    ("report", &["plan"], &["report/", "pipeline/report.rs", "pipeline/dates.rs"]),
    ("dicom", &["report"], &["dicom_out/", "pipeline/dicom.rs"]),
    (
        OUTSIDE,
        &[],
        &[
            "lib.rs",
            "main.rs",
            "cli.rs",
            "error.rs",
            "dicomweb.rs",
            "phantom/",
            "procedure.rs",
            "pipeline/mod.rs",
            "pipeline/batch.rs",
        ],
    ),
];

/// Whether `file` (relative to `src/`, `/`-separated) is covered by `path` (a file, or a folder ending in `/`).
pub fn covers(path: &str, file: &str) -> bool {
    if path.ends_with('/') {
        file.starts_with(path)
    } else {
        file == path
    }
}

/// The paths of `set`, with those of the sets it includes.
pub fn set_paths(set: &str) -> Vec<&'static str> {
    let mut out = Vec::new();
    if let Some((_, includes, paths)) = SETS.iter().find(|(name, _, _)| *name == set) {
        for inc in includes.iter() {
            out.extend(set_paths(inc));
        }
        out.extend(paths.iter().copied());
    }
    out
}

/// Every file under `root/src`, relative to `src/`, `/`-separated, sorted.
pub fn source_files(root: &Path) -> Vec<String> {
    fn walk(dir: &Path, rel: &str, out: &mut Vec<String>) {
        let Ok(rd) = std::fs::read_dir(dir) else { return };
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            let r = if rel.is_empty() { name } else { format!("{rel}/{name}") };
            if e.path().is_dir() {
                walk(&e.path(), &r, out);
            } else {
                out.push(r);
            }
        }
    }
    let mut out = Vec::new();
    walk(&root.join("src"), "", &mut out);
    out.sort();
    out
}

/// The files of `set` (relative to `src/`) among `files`; [`ALL`] is every file.
pub fn set_files(set: &str, files: &[String]) -> Vec<String> {
    if set == ALL {
        return files.to_vec();
    }
    let paths = set_paths(set);
    files.iter().filter(|f| paths.iter().any(|p| covers(p, f))).cloned().collect()
}

/// The code hash of `stage` (or [`ALL`]): FNV-1a, 64 bits, over each file's path and content, [`ALWAYS`] first,
/// then the set's files in order. `read` gives a file's content (None: absent, left out).
pub fn stage_hash(root: &Path, stage: &str, read: &dyn Fn(&Path) -> Option<Vec<u8>>) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h ^= *b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    let src = set_files(stage, &source_files(root));
    let names = ALWAYS.iter().map(|a| a.to_string()).chain(src.iter().map(|f| format!("src/{f}")));
    for name in names {
        if let Some(bytes) = read(&root.join(&name)) {
            eat(name.as_bytes());
            eat(&[0]);
            eat(&bytes);
        }
    }
    format!("{h:016x}")
}
