//! The layering and the per-stage code hashes, checked on the source tree itself:
//! - every file under `src/` is in some stage's code set or in `outside` (`provenance::code_sets::SETS`);
//! - each stage's set is closed under imports (`crate::...`, `super::...`, `mod x;`): a file of the set imports only
//!   files of the set, so the stage's code hash covers every module it runs;
//! - an edit to a report file changes the report's and the DICOM stage's code hashes only (so only they rerun),
//!   and the ingest's set holds no file of a later stage;
//! - no module imports the runner (`crate::pipeline`) but the command line (`cli.rs`, `main.rs`, `error.rs`), and
//!   `provenance` imports no other module.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use portplan::provenance::code_sets::{self, OUTSIDE, SETS, STAGES};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn rust_files() -> Vec<String> {
    code_sets::source_files(root()).into_iter().filter(|f| f.ends_with(".rs")).collect()
}

fn source(file: &str) -> String {
    std::fs::read_to_string(root().join("src").join(file)).unwrap()
}

/// The code of a Rust file without its comments, strings and character literals (so that doc links and messages
/// are not taken for imports).
fn code_only(text: &str) -> String {
    let c: Vec<char> = text.chars().collect();
    let mut out = String::new();
    let mut i = 0;
    while i < c.len() {
        if c[i] == '/' && c.get(i + 1) == Some(&'/') {
            while i < c.len() && c[i] != '\n' {
                i += 1;
            }
        } else if c[i] == '/' && c.get(i + 1) == Some(&'*') {
            while i + 1 < c.len() && !(c[i] == '*' && c[i + 1] == '/') {
                i += 1;
            }
            i += 2;
        } else if c[i] == '"' {
            i += 1;
            while i < c.len() && c[i] != '"' {
                i += if c[i] == '\\' { 2 } else { 1 };
            }
            i += 1;
            out.push_str("\"\"");
        } else if c[i] == '\'' && c.get(i + 1) == Some(&'\\') {
            i += 2;
            while i < c.len() && c[i] != '\'' {
                i += 1;
            }
            i += 1;
        } else if c[i] == '\'' && c.get(i + 2) == Some(&'\'') {
            i += 3;
        } else {
            out.push(c[i]);
            i += 1;
        }
    }
    out
}

/// Every path (as segments) of a `use` tree or an inline path starting at `c[i]` (just after `prefix::`).
fn paths_from(c: &[char], mut i: usize, prefix: Vec<String>, out: &mut Vec<Vec<String>>) -> usize {
    let mut path = prefix;
    loop {
        while i < c.len() && c[i].is_whitespace() {
            i += 1;
        }
        if i < c.len() && c[i] == '{' {
            i += 1;
            loop {
                i = paths_from(c, i, path.clone(), out);
                while i < c.len() && (c[i].is_whitespace() || c[i] == ',') {
                    i += 1;
                }
                if i >= c.len() || c[i] == '}' {
                    return i + 1;
                }
            }
        }
        let start = i;
        while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_') {
            i += 1;
        }
        if i > start {
            path.push(c[start..i].iter().collect());
        }
        if i + 1 < c.len() && c[i] == ':' && c[i + 1] == ':' {
            i += 2;
            continue;
        }
        out.push(path);
        return i;
    }
}

/// The module path of a file (`fit/ics.rs` -> `[fit, ics]`, `fit/mod.rs` -> `[fit]`, `lib.rs` -> `[]`).
fn module_of(file: &str) -> Vec<String> {
    let f = file.trim_end_matches(".rs");
    let mut m: Vec<String> = f.split('/').map(str::to_string).collect();
    if m.last().is_some_and(|l| l == "mod" || l == "lib" || l == "main") {
        m.pop();
    }
    m
}

/// The file of the longest prefix of a module path that is a file of the crate, if any.
fn file_of(path: &[String], files: &BTreeSet<String>) -> Option<String> {
    (1..=path.len()).rev().find_map(|n| {
        let p = path[..n].join("/");
        [format!("{p}.rs"), format!("{p}/mod.rs")].into_iter().find(|f| files.contains(f))
    })
}

/// The files `file` imports: `crate::` and `super::` paths (in `use` or inline), `self::` paths and `mod x;`
/// (`use super::*` excepted: in a test module it names the file itself).
fn imports(file: &str, files: &BTreeSet<String>) -> BTreeSet<String> {
    let code: Vec<char> = code_only(&source(file)).chars().collect();
    let me = module_of(file);
    let parent = me[..me.len().saturating_sub(1)].to_vec();
    let mut paths = Vec::new();
    let word_at = |i: usize, w: &str| {
        let n = w.chars().count();
        i + n <= code.len()
            && code[i..i + n].iter().copied().eq(w.chars())
            && (i == 0 || !(code[i - 1].is_alphanumeric() || code[i - 1] == '_' || code[i - 1] == ':'))
    };
    let mut i = 0;
    while i < code.len() {
        if word_at(i, "crate::") {
            i = paths_from(&code, i + 7, vec![], &mut paths);
        } else if word_at(i, "super::") {
            let mut base = parent.clone();
            let mut j = i + 7;
            while code[j..].starts_with(&['s', 'u', 'p', 'e', 'r', ':', ':']) {
                base.pop();
                j += 7;
            }
            // `use super::*` is (nearly always) a test module's import of its own file.
            if code.get(j) == Some(&'*') {
                i = j + 1;
                continue;
            }
            i = paths_from(&code, j, base, &mut paths);
        } else if word_at(i, "self::") {
            i = paths_from(&code, i + 6, me.clone(), &mut paths);
        } else if word_at(i, "mod ") {
            let mut j = i + 4;
            let start = j;
            while j < code.len() && (code[j].is_alphanumeric() || code[j] == '_') {
                j += 1;
            }
            if code.get(j) == Some(&';') {
                let mut p = me.clone();
                p.push(code[start..j].iter().collect());
                paths.push(p);
            }
            i = j;
        } else {
            i += 1;
        }
    }
    paths.iter().filter_map(|p| file_of(p, files)).filter(|f| f != file).collect()
}

/// The sets' files, by set name (stages and `outside`).
fn sets() -> BTreeMap<&'static str, BTreeSet<String>> {
    let all = code_sets::source_files(root());
    SETS.iter().map(|(name, _, _)| (*name, code_sets::set_files(name, &all).into_iter().collect())).collect()
}

#[test]
fn every_source_file_is_in_a_stage_s_code_set_or_outside() {
    let sets = sets();
    let assigned: BTreeSet<&String> =
        STAGES.iter().chain([&OUTSIDE]).flat_map(|s| sets[s].iter()).collect::<BTreeSet<_>>();
    let missing: Vec<String> = code_sets::source_files(root()).into_iter().filter(|f| !assigned.contains(f)).collect();
    assert!(
        missing.is_empty(),
        "not in any stage's code set nor in `outside` (src/provenance/code_sets.rs): {missing:?}"
    );
    for s in STAGES {
        assert!(sets[s].is_disjoint(&sets[OUTSIDE]), "{s} shares files with outside");
    }
}

#[test]
fn each_stage_s_code_set_holds_every_module_its_files_import() {
    let files: BTreeSet<String> = rust_files().into_iter().collect();
    let sets = sets();
    // The procedure files' parser: every value a stage takes from it is hashed into the stage's key.
    let config_only = ["procedure.rs"];
    let mut bad = Vec::new();
    for stage in STAGES {
        for f in sets[stage].iter().filter(|f| f.ends_with(".rs")) {
            for dep in imports(f, &files) {
                if !sets[stage].contains(&dep) && !config_only.contains(&dep.as_str()) {
                    bad.push(format!("{stage}: {f} imports {dep}"));
                }
            }
        }
    }
    assert!(bad.is_empty(), "add these to the stage's set in src/provenance/code_sets.rs:\n{}", bad.join("\n"));
    // The scanner sees imports at all.
    let fit_deps = imports("pipeline/fit.rs", &files);
    assert!(fit_deps.contains("fit/mod.rs") && fit_deps.contains("pipeline/runner.rs"), "{fit_deps:?}");
    assert!(imports("fit/mod.rs", &files).contains("fit/heart.rs"));
}

#[test]
fn an_edit_to_a_report_file_changes_only_the_report_s_and_dicom_s_code_hashes() {
    let sets = sets();
    for early in ["ingest", "segment", "fit", "plan"] {
        let late: Vec<&String> = sets[early]
            .iter()
            .filter(|f| f.starts_with("report/") || f.starts_with("dicom_out/") || f.ends_with("pipeline/report.rs"))
            .collect();
        assert!(late.is_empty(), "{early}'s code hash covers {late:?}");
    }
    let later = ["segment/", "fit/", "plan/", "robot/", "optim/", "report/", "dicom_out/", "render.rs"];
    let in_ingest: Vec<&String> = sets["ingest"].iter().filter(|f| later.iter().any(|l| f.starts_with(l))).collect();
    assert!(in_ingest.is_empty(), "ingest's code hash covers {in_ingest:?}");
    // The hash itself, with one file's content changed as if edited (no rebuild needed).
    let hashes = |edited: &str| -> BTreeMap<&str, String> {
        let target = root().join("src").join(edited);
        let read = move |p: &Path| {
            let mut b = std::fs::read(p).ok()?;
            if p == target {
                b.extend_from_slice(b"\n// an edit\n");
            }
            Some(b)
        };
        STAGES.iter().map(|s| (*s, code_sets::stage_hash(root(), s, &read))).collect()
    };
    let base = hashes("no-such-file.rs");
    for (s, h) in &base {
        assert_eq!(h, portplan::provenance::code_hash(s), "{s}: the compiled hash is not the tree's");
    }
    let changed = |edited: &str| -> Vec<&str> {
        let h = hashes(edited);
        STAGES.iter().copied().filter(|s| h[s] != base[s]).collect()
    };
    assert_eq!(changed("report/pdf.rs"), ["report", "dicom"]);
    assert_eq!(changed("pipeline/report.rs"), ["report", "dicom"]);
    assert_eq!(changed("plan/cabg.rs"), ["plan", "report", "dicom"]);
    assert_eq!(changed("ingest.rs"), STAGES);
    assert!(changed("cli.rs").is_empty() && changed("pipeline/batch.rs").is_empty());
}

#[test]
fn no_module_imports_the_runner_and_provenance_imports_no_module() {
    let allowed = |f: &str| f == "main.rs" || f == "cli.rs" || f == "error.rs" || f.starts_with("pipeline/");
    let mut bad = Vec::new();
    for f in rust_files().iter().filter(|f| !allowed(f)) {
        for (n, line) in source(f).lines().enumerate() {
            if line.contains("crate::pipeline") || line.contains("pipeline::") {
                bad.push(format!("src/{f}:{}: {}", n + 1, line.trim()));
            }
        }
    }
    assert!(bad.is_empty(), "only cli.rs, main.rs and error.rs may use the runner:\n{}", bad.join("\n"));
    let files: BTreeSet<String> = rust_files().into_iter().collect();
    for f in files.iter().filter(|f| f.starts_with("provenance/")) {
        let deps: Vec<String> = imports(f, &files).into_iter().filter(|d| !d.starts_with("provenance/")).collect();
        assert!(deps.is_empty(), "{f} imports {deps:?}");
    }
}
