//! Developer tool for the segment stage: `cargo run --release --example segment_dev -- <series dir> <out prefix>`
//! loads a DICOM series (through `portplan::ingest::load_dir`), optionally dumps the raw volume for inspection
//! (`--dump`), runs `segment::run`, and writes `<prefix>_qc.png`, `<prefix>_labels.nii.gz` and `<prefix>_ribs.json`.

use std::path::Path;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = Path::new(&args[1]);
    let prefix = &args[2];
    let t0 = Instant::now();
    let vol = if let Some(seed) = args[1].strip_prefix("phantom:") {
        let ph =
            portplan::phantom::generate(&portplan::phantom::PhantomSpec { seed: seed.parse()?, ..Default::default() });
        let flat: Vec<u8> = ph.labels.iter().copied().collect();
        std::fs::write(
            format!("{prefix}_truth.nii.gz"),
            portplan::nifti::encode_nii_gz(&ph.volume.geometry, &flat, "truth"),
        )?;
        std::fs::write(format!("{prefix}_truth.json"), serde_json::to_string(&ph.truth)?)?;
        ph.volume
    } else {
        portplan::ingest::load_dir(dir)?
    };
    eprintln!("loaded {:?} spacing {:?} in {:.2?}", vol.geometry.dims, vol.geometry.spacing, t0.elapsed());
    if args.iter().any(|a| a == "--dump") {
        let bytes: Vec<u8> = vol.hu.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(format!("{prefix}_hu.raw"), bytes)?;
        std::fs::write(format!("{prefix}_geom.json"), serde_json::to_string(&vol.geometry)?)?;
        if args.iter().any(|a| a == "--only-dump") {
            return Ok(());
        }
    }
    let t1 = Instant::now();
    let mut cfg = portplan::segment::SegmentConfig::default();
    if let Ok(v) = std::env::var("SEG_WEAK") {
        cfg.bone_weak_hu = v.parse()?;
    }
    if let Ok(v) = std::env::var("SEG_STRONG") {
        cfg.bone_strong_hu = v.parse()?;
    }
    if std::env::var_os("SEG_UNANCHORED").is_some() {
        cfg.number_unanchored = true;
    }
    let seg = portplan::segment::run(&vol, &cfg, &indicatif::ProgressBar::hidden())?;
    eprintln!("segment in {:.2?}", t1.elapsed());
    seg.qc.save(format!("{prefix}_qc.png"))?;
    let flat: Vec<u8> = seg.labels.iter().copied().collect();
    std::fs::write(
        format!("{prefix}_labels.nii.gz"),
        portplan::nifti::encode_nii_gz(&vol.geometry, &flat, "portplan segment"),
    )?;
    std::fs::write(format!("{prefix}_ribs.json"), serde_json::to_string_pretty(&seg.report)?)?;
    for w in &seg.report.warnings {
        eprintln!("WARNING: {w}");
    }
    for r in &seg.report.ribs {
        eprintln!(
            "{:5} {:>4} label {:3} n {:7} conf {:.2} z [{:.0},{:.0}] {}",
            r.side.name(),
            r.number.map(|n| n.to_string()).unwrap_or("-".into()),
            r.label,
            r.voxel_count,
            r.confidence,
            r.bbox[0][2],
            r.bbox[1][2],
            r.reason
        );
    }
    Ok(())
}
