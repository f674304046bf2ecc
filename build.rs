//! Build script: a hash of the library's source code (every file under `src/`, and `Cargo.lock` for the
//! dependencies' versions), exported as `PORTPLAN_CODE_HASH`. The pipeline's cache keys include it, so a cached
//! stage computed by other code is recomputed, never reused (the format versions still say when a file's layout
//! changed). FNV-1a, 64 bits: a change detector, not a security measure.

use std::fs;
use std::path::{Path, PathBuf};

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(rd) = fs::read_dir(dir) else { return };
    for e in rd.flatten() {
        let p = e.path();
        if p.is_dir() {
            files(&p, out);
        } else {
            out.push(p);
        }
    }
}

fn main() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    let mut list = Vec::new();
    files(&root.join("src"), &mut list);
    list.push(root.join("Cargo.lock"));
    list.sort();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h ^= *b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    for p in &list {
        if let Ok(bytes) = fs::read(p) {
            eat(p.strip_prefix(&root).unwrap_or(p).to_string_lossy().as_bytes());
            eat(&[0]);
            eat(&bytes);
        }
    }
    println!("cargo:rustc-env=PORTPLAN_CODE_HASH={h:016x}");
    println!("cargo:rerun-if-changed=src");
    println!("cargo:rerun-if-changed=Cargo.lock");
}
