//! Build script: one hash of the source code per stage, exported as `PORTPLAN_CODE_HASH_<STAGE>` (and
//! `PORTPLAN_CODE_HASH_ALL` over every file). Which files a stage's hash covers is the table in
//! `src/provenance/code_sets.rs`, included here so that the build and the tests read the same table. Each stage's
//! cache key includes its hash (`provenance::code_hash`), so a stage cached by other code is recomputed, never
//! reused, while an edit to code a stage does not run (the report's, for the ingest) leaves it cached.

#[allow(dead_code)]
#[path = "src/provenance/code_sets.rs"]
mod code_sets;

use std::path::PathBuf;

fn main() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    let read = |p: &std::path::Path| std::fs::read(p).ok();
    for stage in code_sets::STAGES.iter().chain([&code_sets::ALL]) {
        let h = code_sets::stage_hash(&root, stage, &read);
        println!("cargo:rustc-env=PORTPLAN_CODE_HASH_{}={h}", stage.to_uppercase());
    }
    println!("cargo:rerun-if-changed=src");
    println!("cargo:rerun-if-changed=Cargo.lock");
    println!("cargo:rerun-if-changed=Cargo.toml");
    println!("cargo:rerun-if-changed=build.rs");
}
