//! Benchmarks of the segment and fit stages on the shared chest series (255 x 512 x 512), or on the phantom when
//! `../shared` is absent. The stage functions are timed alone (inputs loaded once), as the pipeline calls them.
//! Run with `cargo bench --bench stages`. Before the segment benchmark, three runs are timed by the process's CPU
//! time (user + system, from `/proc/self/stat` on Linux) beside their wall-clock time: on a shared machine the CPU
//! time says what the code costs when the wall clock is stretched by other work.

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use portplan::fit::{self, FitConfig, FitInput};
use portplan::segment::{self, SegmentConfig};

/// The process's user + system CPU time (s), from `/proc/self/stat` (clock ticks of 1/100 s, Linux's USER_HZ).
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let (u, s): (f64, f64) = (f.get(11)?.parse().ok()?, f.get(12)?.parse().ok()?);
    Some((u + s) / 100.0)
}

fn bench(c: &mut Criterion) {
    let chest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ct/chest-midrc-419639-000082");
    let (name, volume) = if chest.is_dir() {
        ("chest-midrc", portplan::ingest::load_dir(&chest).expect("chest series loads"))
    } else {
        eprintln!("../shared/data/ct not found: benchmarking the phantom instead");
        ("phantom", portplan::phantom::generate(&Default::default()).volume)
    };
    let pb = indicatif::ProgressBar::hidden();
    for _ in 0..3 {
        let (t0, c0) = (std::time::Instant::now(), cpu_seconds());
        segment::run(&volume, &SegmentConfig::default(), &pb).unwrap();
        if let (Some(a), Some(b)) = (c0, cpu_seconds()) {
            eprintln!("segment/{name}: {:.2} s wall, {:.2} s CPU (user + system)", t0.elapsed().as_secs_f64(), b - a);
        }
    }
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
