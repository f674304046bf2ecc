//! Benchmarks of the segment and fit stages on the shared chest series (255 x 512 x 512), or on the phantom when
//! `../shared` is absent. The stage functions are timed alone (inputs loaded once), as the pipeline calls them.
//! Run with `cargo bench --bench stages`.

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use portplan::fit::{self, FitConfig, FitInput};
use portplan::segment::{self, SegmentConfig};

fn bench(c: &mut Criterion) {
    let chest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ct/chest-midrc-419639-000082");
    let (name, volume) = if chest.is_dir() {
        ("chest-midrc", portplan::ingest::load_dir(&chest).expect("chest series loads"))
    } else {
        eprintln!("../shared/data/ct not found: benchmarking the phantom instead");
        ("phantom", portplan::phantom::generate(&Default::default()).volume)
    };
    let pb = indicatif::ProgressBar::hidden();
    let mut group = c.benchmark_group("stages");
    group.sample_size(10);
    group.bench_function(format!("segment/{name}"), |b| {
        b.iter(|| segment::run(&volume, &SegmentConfig::default(), &pb).unwrap())
    });
    let seg = segment::run(&volume, &SegmentConfig::default(), &pb).unwrap();
    group.bench_function(format!("fit/{name}"), |b| {
        b.iter(|| {
            let input =
                FitInput { volume: &volume, labels: &seg.labels, ribs: &seg.report, targets: None, abdomen: None };
            fit::run(&input, &FitConfig::default(), &pb).unwrap()
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
