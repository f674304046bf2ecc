//! Provenance, the bottom layer of the cache: the tool version, each stage's code hash, and the two hash functions
//! every key and manifest is made of ([`hash_parts`], SHA-256 of length-prefixed parts; [`content_hash`], XXH3-128
//! of a file's bytes).
//!
//! It imports no other module of the crate, so that any module (a planner recording its robot's hash, the PDF
//! recording the tool version) can use it without importing the runner. It does no I/O; building keys, writing
//! manifests and checking them is the runner's job. Which source files each stage's code hash covers is
//! [`code_sets`], shared with `build.rs`, which computes the hashes.

pub mod code_sets;

/// The tool version that goes into every cache key.
pub const TOOL_VERSION: &str = env!("CARGO_PKG_VERSION");

/// The hash of the source code `stage`'s artifacts depend on (its files in [`code_sets::SETS`], with `Cargo.toml`,
/// `Cargo.lock` and `build.rs`), computed by `build.rs`; part of the stage's cache key, so that a stage cached by
/// other code is recomputed. A name that is no stage gets the hash of every source file.
pub fn code_hash(stage: &str) -> &'static str {
    match stage {
        "ingest" => env!("PORTPLAN_CODE_HASH_INGEST"),
        "segment" => env!("PORTPLAN_CODE_HASH_SEGMENT"),
        "fit" => env!("PORTPLAN_CODE_HASH_FIT"),
        "plan" => env!("PORTPLAN_CODE_HASH_PLAN"),
        "report" => env!("PORTPLAN_CODE_HASH_REPORT"),
        "dicom" => env!("PORTPLAN_CODE_HASH_DICOM"),
        _ => env!("PORTPLAN_CODE_HASH_ALL"),
    }
}

/// SHA-256 of the concatenated parts (each prefixed by its length), as hex.
/// SHA-256 of `bytes`, as lowercase hex (what `sha256sum` prints for a file of these bytes).
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

pub fn hash_parts(parts: &[&[u8]]) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    for p in parts {
        h.update((p.len() as u64).to_le_bytes());
        h.update(p);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// XXH3-128 of `bytes`, as hex (the content hash a manifest records for each file).
pub fn content_hash(bytes: &[u8]) -> String {
    format!("{:032x}", xxhash_rust::xxh3::xxh3_128(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_stage_has_its_own_compiled_hash_equal_to_the_tree_s() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        for stage in code_sets::STAGES {
            let now = code_sets::stage_hash(root, stage, &|p| std::fs::read(p).ok());
            assert_eq!(code_hash(stage), now, "{stage}: build.rs hashed other files than code_sets names");
        }
        assert_eq!(code_hash("no such stage"), code_sets::stage_hash(root, code_sets::ALL, &|p| std::fs::read(p).ok()));
    }
}
