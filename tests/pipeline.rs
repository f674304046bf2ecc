//! The pipeline runner end to end on the phantom: ingest reproduces the phantom's volume exactly, and a change to
//! one stage's configuration reruns that stage and the ones after it, never those before.

mod common;

use common::*;
use portplan::phantom::{generate, write_series, PhantomSpec};

#[test]
fn ingest_of_the_phantom_equals_the_volume_it_wrote() {
    let tmp = tempfile::tempdir().unwrap();
    let ph = generate(&PhantomSpec { seed: 2, ..Default::default() });
    write_series(&ph, &tmp.path().join("ph")).unwrap();
    let out = tmp.path().join("out");
    let o = portplan(&["ingest", tmp.path().join("ph/dicom").to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let v = portplan::pipeline::read_volume_bin(&out.join("ingest/volume.bin")).unwrap();
    assert_eq!(v.hu, ph.volume.hu, "HU differ from the phantom's");
    let (g, w) = (&v.geometry, &ph.volume.geometry);
    assert_eq!(g.dims, w.dims);
    for a in 0..3 {
        assert!((g.spacing[a] - w.spacing[a]).abs() < 1e-6, "spacing {a}");
        assert!((g.origin[a] - w.origin[a]).abs() < 1e-4, "origin {a}");
        for c in 0..3 {
            assert!((g.axes[a][c] - w.axes[a][c]).abs() < 1e-9);
        }
    }
    // The label map the phantom wrote opens on the same grid as the volume NIfTI.
    let (lg, labels) = portplan::nifti::read_labels(&tmp.path().join("ph/truth/labels.nii.gz")).unwrap();
    let vol = portplan::nifti::read(&out.join("ingest/volume.nii.gz")).unwrap().geometry().unwrap();
    assert_eq!(labels, ph.labels);
    for a in 0..3 {
        assert!((lg.origin[a] - vol.origin[a]).abs() < 1e-3 && (lg.spacing[a] - vol.spacing[a]).abs() < 1e-5);
    }
}

#[test]
fn a_stage_config_change_reruns_that_stage_and_later_ones_only() {
    let tmp = tempfile::tempdir().unwrap();
    let ph = generate(&PhantomSpec { seed: 3, ..Default::default() });
    write_series(&ph, &tmp.path().join("ph")).unwrap();
    let dicom = tmp.path().join("ph/dicom");
    let out = tmp.path().join("out");
    let proc_a = tmp.path().join("a.toml");
    std::fs::write(&proc_a, portplan::procedure::DEFAULT_CABG).unwrap();
    let fit = |p: &std::path::Path| {
        let o = portplan(&[
            "fit",
            dicom.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--procedure",
            p.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", text(&o));
        text(&o)
    };
    let first = fit(&proc_a);
    assert!(
        first.contains("ingest: computed") && first.contains("segment: computed") && first.contains("fit: computed"),
        "{first}"
    );
    let again = fit(&proc_a);
    for s in ["ingest", "segment", "fit"] {
        assert!(again.contains(&format!("{s}: up to date")), "{s} should be reused:\n{again}");
    }
    // Change only the [fit] section: ingest and segment are reused, fit is recomputed.
    let proc_b = tmp.path().join("b.toml");
    std::fs::write(
        &proc_b,
        portplan::procedure::DEFAULT_CABG.replace("lima_offset_mm = 15.0", "lima_offset_mm = 12.0"),
    )
    .unwrap();
    let changed = fit(&proc_b);
    assert!(changed.contains("ingest: up to date") && changed.contains("segment: up to date"), "{changed}");
    assert!(changed.contains("fit: computed"), "{changed}");
}
