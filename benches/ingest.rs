//! Benchmark of the ingest stage (scan + decode + write volume.bin and volume.nii.gz) on the shared real series,
//! or on a generated fixture series when `../shared` is absent. Run with `cargo bench --bench ingest`.

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use portplan::ingest::IngestConfig;
use portplan::pipeline::{Runner, Verbosity};

#[path = "../tests/common/mod.rs"]
mod common;

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("ingest");
    group.sample_size(10);
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ct");
    let fixture = tempfile::tempdir().unwrap();
    let mut sets: Vec<(String, std::path::PathBuf)> = Vec::new();
    for name in ["chest-midrc-419639-000082", "wholebody-tcga-de-a4ma", "abdomen-totalseg-example"] {
        if shared.join(name).is_dir() {
            sets.push((name.to_string(), shared.join(name)));
        }
    }
    if sets.is_empty() {
        eprintln!("../shared/data/ct not found: benchmarking a generated 120-slice 256x256 fixture instead");
        common::write_series(fixture.path(), &common::series(120, 1.0, 256, 256));
        sets.push(("fixture-120x256x256".into(), fixture.path().to_path_buf()));
    }
    for (name, dir) in sets {
        let out = tempfile::tempdir().unwrap();
        // A new run per iteration: within one run the stage is computed once and then remembered.
        group.bench_function(&name, |b| {
            b.iter(|| {
                Runner::new(out.path(), true, Verbosity::Quiet).ingest(&dir, &IngestConfig::default()).unwrap();
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
