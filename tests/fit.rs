//! Tests of the fit stage: exact ones on the phantom (fit fed the phantom's true ribs and labels, so that fit's own
//! error is measured), end-to-end ones through the binary on the phantom and the shared real series, and the
//! markups round trip.

mod common;

use std::path::Path;

use common::*;
use portplan::fit::{self, Anatomy, FitConfig, FitInput};
use portplan::labels::{self, Side};
use portplan::phantom::{generate, Phantom, PhantomSpec};
use portplan::segment::{IcsInfo, RibInfo, RibsReport};
use portplan::volume::Vec3;

fn dist(a: Vec3, b: Vec3) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Distance from `p` to a polyline (brute force over dense samples of each segment).
fn to_polyline(line: &[Vec3], p: Vec3) -> f64 {
    let mut best = f64::INFINITY;
    for w in line.windows(2) {
        for s in 0..=20 {
            let t = s as f64 / 20.0;
            let q = [
                w[0][0] + (w[1][0] - w[0][0]) * t,
                w[0][1] + (w[1][1] - w[0][1]) * t,
                w[0][2] + (w[1][2] - w[0][2]) * t,
            ];
            best = best.min(dist(p, q));
        }
    }
    best
}

/// The phantom's truth as if the segment stage had found it exactly.
fn truth_report(ph: &Phantom) -> RibsReport {
    let g = &ph.volume.geometry;
    let ribs = ph
        .truth
        .ribs
        .iter()
        .map(|r| {
            let mut lo = [f64::INFINITY; 3];
            let mut hi = [f64::NEG_INFINITY; 3];
            for p in &r.centreline {
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
            }
            let label = labels::rib(r.side, r.number);
            RibInfo {
                side: r.side,
                number: Some(r.number),
                label,
                voxel_count: ph.labels.iter().filter(|&&l| l == label).count(),
                centreline: r.centreline.clone(),
                bbox: [lo, hi],
                confidence: 1.0,
                reason: "phantom truth".into(),
                head_z: None,
            }
        })
        .collect();
    let _ = g;
    let ics = ph
        .truth
        .ics
        .iter()
        .map(|c| IcsInfo {
            side: c.side,
            number: c.number,
            mid_curve: c.mid_curve[c.bony_from..].to_vec(),
            numbering_confidence: 1.0,
            numbering_note: String::new(),
        })
        .collect();
    RibsReport {
        numbering: None,
        format_version: portplan::segment::RIBS_FORMAT_VERSION,
        ribs,
        ics,
        vertebral_levels: None,
        warnings: vec![],
    }
}

fn fit_phantom(seed: u64) -> (Phantom, Anatomy) {
    let ph = generate(&PhantomSpec { seed, ..Default::default() });
    let report = truth_report(&ph);
    let input = FitInput { volume: &ph.volume, labels: &ph.labels, ribs: &report, targets: None, abdomen: None };
    let a = fit::run(&input, &FitConfig::default(), &indicatif::ProgressBar::hidden()).unwrap();
    (ph, a)
}

#[test]
fn phantom_ics_curves_lie_on_the_true_mid_curves() {
    for seed in [1, 3] {
        let (ph, a) = fit_phantom(seed);
        assert!(a.ics.len() >= 16, "seed {seed}: only {} ICS curves fitted: {:?}", a.ics.len(), a.warnings);
        for c in &a.ics {
            let truth = ph.truth.ics.iter().find(|t| t.side == c.side && t.number == c.number).unwrap();
            let d: Vec<f64> = c.samples.iter().map(|s| to_polyline(&truth.mid_curve, s.point)).collect();
            let mean = d.iter().sum::<f64>() / d.len() as f64;
            assert!(mean <= 2.0, "seed {seed} {} ICS {}: mean distance {mean:.2} mm", c.side.name(), c.number);
            if c.number <= 7 {
                assert!(c.length_mm > 40.0, "{} ICS {} is only {:.0} mm long", c.side.name(), c.number, c.length_mm);
            }
            // Between its ribs: both rib masks found on either side, never on the curve itself.
            let between = c
                .samples
                .iter()
                .filter(|s| {
                    s.clearance_upper_mm.is_some_and(|v| v > 0.0) && s.clearance_lower_mm.is_some_and(|v| v > 0.0)
                })
                .count();
            assert!(
                between as f64 >= 0.9 * c.samples.len() as f64,
                "{} ICS {}: {between}/{} samples between the ribs",
                c.side.name(),
                c.number,
                c.samples.len()
            );
            for s in &c.samples {
                assert_ne!(
                    labels::rib_of_label(ph.labels[idx(&ph, s.point)]).map(|r| r.1),
                    Some(c.number),
                    "curve inside rib {}",
                    c.number
                );
                // Outward: the skin point along the normal exists and lies farther from the body axis.
                let skin = s.skin_point.expect("skin point along the normal");
                let r0 = (s.point[0].powi(2) + (s.point[1] - 0.0).powi(2)).sqrt();
                let r1 = (skin[0].powi(2) + skin[1].powi(2)).sqrt();
                assert!(r1 > r0, "normal points inwards at u = {}", s.u);
                assert!((5.0..80.0).contains(&s.depth_mm.unwrap()), "soft-tissue depth {:?}", s.depth_mm);
            }
            // The left side's u = 0 end is at the sternal border, u = 1 at the mid-axillary line: x grows outward.
            assert!((c.point(1.0)[0] - c.point(0.0)[0]) * c.side.sign() > 20.0);
        }
    }
}

fn idx(ph: &Phantom, p: Vec3) -> [usize; 3] {
    let f = ph.volume.geometry.lps_to_index(p);
    [f[2].round() as usize, f[1].round() as usize, f[0].round() as usize]
}

#[test]
fn phantom_lima_and_lad_are_within_tolerance() {
    for seed in [1, 2] {
        let (ph, a) = fit_phantom(seed);
        let lima = a.lima.as_ref().expect("LIMA");
        assert_eq!(lima.targets.len(), 10);
        let mean = lima.targets.iter().map(|p| to_polyline(&ph.truth.lima, *p)).sum::<f64>() / 10.0;
        assert!(mean <= 5.0, "seed {seed}: LIMA mean distance {mean:.1} mm");
        let lad = a.lad.as_ref().expect("LAD");
        assert_eq!(lad.targets.len(), 5);
        let mean = lad.targets.iter().map(|p| to_polyline(&ph.truth.lad, *p)).sum::<f64>() / 5.0;
        assert!(mean <= 10.0, "seed {seed}: LAD mean distance {mean:.1} mm ({:?})", lad.provenance);
    }
}

#[test]
fn port_descriptions_name_the_space_and_a_reference_line() {
    let (_, a) = fit_phantom(1);
    let c = a.ics(Side::Left, 5).expect("left ICS 5");
    let d = c.describe(0.5);
    assert!(d.starts_with("left 5th ICS"), "{d}");
    assert!(d.contains("line"), "{d}");
    assert!(a.reference_lines.iter().filter(|l| l.side == Side::Left).count() == 3);
}

fn run_fit(dir: &Path, out: &Path, extra: &[&str]) -> Anatomy {
    let mut args = vec!["fit", dir.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let o = portplan(&args);
    assert!(o.status.success(), "{}", text(&o));
    serde_json::from_slice(&std::fs::read(out.join("fit/anatomy.json")).unwrap()).unwrap()
}

#[test]
fn markups_round_trip_through_targets() {
    let tmp = tempfile::tempdir().unwrap();
    let ph = generate(&PhantomSpec { seed: 4, ..Default::default() });
    portplan::phantom::write_series(&ph, &tmp.path().join("ph")).unwrap();
    let dicom = tmp.path().join("ph/dicom");
    let out = tmp.path().join("out");
    let a = run_fit(&dicom, &out, &[]);
    let (lima, lad) = (a.lima.clone().expect("LIMA"), a.lad.clone().expect("LAD"));
    // Re-import the exported file: same curves, same targets, provenance says markups.
    let mrk = out.join("fit/anatomy.mrk.json");
    let out2 = tmp.path().join("out2");
    let b = run_fit(&dicom, &out2, &["--targets", mrk.to_str().unwrap()]);
    let (lima2, lad2) = (b.lima.unwrap(), b.lad.unwrap());
    for (x, y) in [(&lima, &lima2), (&lad, &lad2)] {
        assert_eq!(x.curve.len(), y.curve.len());
        for (p, q) in x.curve.iter().zip(&y.curve) {
            assert!(dist(*p, *q) < 1e-6, "{} curve changed in the round trip", x.name);
        }
        for (p, q) in x.targets.iter().zip(&y.targets) {
            assert!(dist(*p, *q) < 0.5, "{} targets moved {:.3} mm", x.name, dist(*p, *q));
        }
        assert!(matches!(y.provenance, portplan::fit::Provenance::Markups(_)));
    }
    // A RAS file is converted; a broken one is an error naming the file.
    let bad = tmp.path().join("bad.mrk.json");
    std::fs::write(&bad, "{\"markups\": 5}").unwrap();
    let o = portplan(&[
        "fit",
        dicom.to_str().unwrap(),
        "--out",
        out2.to_str().unwrap(),
        "--targets",
        bad.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3), "{}", text(&o));
    assert!(text(&o).contains("bad.mrk.json"));
}

/// Checks on a real series: every ICS curve between its ribs, normals outward, LIMA behind the cartilages in the
/// chest wall, LAD on the heart's anterior surface.
fn check_real(name: &str) -> Option<Anatomy> {
    let dir = shared_ct(name)?;
    let out = tempfile::tempdir().unwrap();
    let a = run_fit(&dir, out.path(), &[]);
    let (_, lab) = portplan::nifti::read_labels(&out.path().join("segment/labels.nii.gz")).unwrap();
    let vol = portplan::pipeline::read_volume_bin(&out.path().join("ingest/volume.bin")).unwrap();
    let body = portplan::fit::filled_body(&lab);
    let grid = portplan::fit::Grid { g: &vol.geometry, labels: &lab, hu: &vol.hu, body: Some(&body) };
    assert!(a.ics.len() >= 8, "{name}: only {} ICS curves: {:?}", a.ics.len(), a.warnings);
    for c in &a.ics {
        let upper = labels::rib(c.side, c.number);
        let lower = labels::rib(c.side, c.number + 1);
        let mut between = 0;
        for s in &c.samples {
            let l = grid.label(s.point);
            assert!(
                l != upper && l != lower,
                "{name} {} ICS {}: curve point at u {} inside a bounding rib (label {l}, clearances {:?} {:?})",
                c.side.name(),
                c.number,
                s.u,
                s.clearance_upper_mm,
                s.clearance_lower_mm
            );
            if s.clearance_upper_mm.is_some_and(|v| v > 0.0) && s.clearance_lower_mm.is_some_and(|v| v > 0.0) {
                between += 1;
            }
            // Outward normal, checked independently of fit's rule: along it no lung within 60 mm while against it
            // there is; where the lung is on neither side (costal margin), along it the body ends sooner.
            let at = |sign: f64, t: f64| {
                [
                    s.point[0] + sign * t * s.normal[0],
                    s.point[1] + sign * t * s.normal[1],
                    s.point[2] + sign * t * s.normal[2],
                ]
            };
            let lung = |sign: f64| {
                (1..=120)
                    .any(|t| matches!(grid.label(at(sign, 0.5 * t as f64)), labels::LUNG_LEFT | labels::LUNG_RIGHT))
            };
            let first_out = |sign: f64| (1..1600).map(|t| t as f64 * 0.25).find(|t| !grid.inside_body(at(sign, *t)));
            let (lf, lb) = (lung(1.0), lung(-1.0));
            let ok = if lf != lb { lb } else { first_out(1.0).is_some_and(|f| first_out(-1.0).is_none_or(|b| b >= f)) };
            assert!(
                ok,
                "{name} {} ICS {} u {}: normal points inwards (lung ahead {lf}, behind {lb})",
                c.side.name(),
                c.number,
                s.u
            );
        }
        // Beyond never entering a rib (above), the curve must have both bounding ribs beside it (within 40 mm along
        // the rib-to-rib direction) over a good part of its length; towards the sternum the upper bound is often
        // calcified cartilage the segmentation does not label, so not everywhere.
        eprintln!(
            "{name} {} ICS {}: {between}/{} samples between labelled ribs",
            c.side.name(),
            c.number,
            c.samples.len()
        );
        assert!(
            between as f64 >= 0.4 * c.samples.len() as f64,
            "{name} {} ICS {}: only {between}/{} samples have both ribs beside them",
            c.side.name(),
            c.number,
            c.samples.len()
        );
    }
    if let Some(lima) = &a.lima {
        let wall = |q: Vec3| {
            let l = grid.label(q);
            labels::rib_of_label(l).is_some() || l == labels::COSTAL_CARTILAGE || l == labels::STERNUM
        };
        for p in &lima.targets {
            let l = grid.label(*p);
            assert!(
                grid.inside_body(*p) && l != labels::LUNG_LEFT && l != labels::LUNG_RIGHT,
                "{name}: LIMA point {p:?} label {l}"
            );
            // In the chest wall: at least 8 mm behind the skin in front of it.
            let skin = (0..400).map(|s| s as f64 * 0.5).find(|d| !grid.inside_body([p[0], p[1] - d, p[2]])).unwrap();
            assert!(skin >= 8.0, "{name}: LIMA point {p:?} only {skin} mm under the skin");
            // Behind the sternum/cartilage plane: bone or cartilage in front of it within 40 mm, in a column up to
            // 10 mm to either side and 15 mm above or below (a point level with an intercostal space has the
            // cartilages just above and below it), by label or, where cartilage is not labelled, by density.
            let behind = [-10.0, -5.0, 0.0, 5.0, 10.0].iter().any(|dx| {
                [-15.0, -7.5, 0.0, 7.5, 15.0].iter().any(|dz| {
                    (1..80).any(|s| {
                        let q = [p[0] + dx, p[1] - 0.5 * s as f64, p[2] + dz];
                        wall(q) || grid.hu(q) > 100
                    })
                })
            });
            assert!(behind, "{name}: LIMA point {p:?} has no cartilage, rib or sternum in front of it");
        }
    }
    if let (Some(lad), Some(h)) = (&a.lad, &a.heart) {
        for p in &lad.targets {
            let d = h.anterior_surface.iter().map(|q| dist(*p, *q)).fold(f64::INFINITY, f64::min);
            assert!(d < 8.0, "{name}: LAD target {p:?} is {d:.1} mm from the heart's anterior surface");
        }
    }
    // Coronary calcium: every deposit is bright, off the ribs, sternum and spine, in the mediastinum beside the
    // heart; none is left unmeasured against the LAD.
    if let Some(h) = &a.heart {
        for d in &a.coronary_calcium {
            assert!(d.peak_hu >= 130 && d.volume_mm3 >= 3.0, "{name}: {d:?}");
            assert!(d.peak_hu >= a.coronary_calcium_threshold_hu, "{name}: {d:?} under the threshold");
            let l = grid.label(d.centroid);
            assert!(labels::rib_of_label(l).is_none() && l != labels::STERNUM, "{name}: deposit on bone {l}: {d:?}");
            let in_box = (0..3).all(|x| d.centroid[x] >= h.bbox[0][x] - 15.0 && d.centroid[x] <= h.bbox[1][x] + 15.0);
            assert!(in_box, "{name}: deposit {d:?} away from the heart (box {:?})", h.bbox);
            assert!(d.distance_to_lad_mm.is_some(), "{name}: {d:?}");
        }
    }
    Some(a)
}

#[test]
fn real_chest_series_fit_checks() {
    let a = check_real("chest-midrc-419639-000082");
    // The elderly patient's coronary calcium is found: a large deposit (211 mm3, 1129 HU when measured) at the
    // right of the aortic root, where the right coronary artery leaves it (labelled costal cartilage by segment).
    if let Some(a) = a {
        let big: Vec<_> = a.coronary_calcium.iter().filter(|d| d.volume_mm3 >= 100.0 && d.peak_hu >= 600).collect();
        assert!(!big.is_empty(), "no large coronary deposit found: {:?}", a.coronary_calcium);
        assert!(big.iter().all(|d| d.centroid[0] < 0.0), "the large deposit lies right of the midline: {big:?}");
    }
}

#[test]
fn real_wholebody_series_fit_checks() {
    check_real("wholebody-tcga-de-a4ma");
}

/// The heart estimate (no heart label from segment) against the phantom's true heart, seeds 1-3: Dice and centroid.
/// Measured: Dice 0.967 on seed 1.
#[test]
fn phantom_heart_estimate_matches_the_true_heart() {
    for seed in [1, 2, 3] {
        let ph = generate(&PhantomSpec { seed, ..Default::default() });
        let seg = portplan::segment::run(&ph.volume, &Default::default(), &indicatif::ProgressBar::hidden()).unwrap();
        assert!(!seg.labels.iter().any(|&l| l == labels::HEART), "segment labels no heart: the estimate is tested");
        let grid = fit::Grid { g: &ph.volume.geometry, labels: &seg.labels, hu: &ph.volume.hu, body: None };
        let est = fit::heart::estimate(&grid);
        let truth = ph.labels.iter().filter(|&&l| l == labels::HEART).count();
        let both = est.iter().filter(|&&[i, j, k]| ph.labels[[k, j, i]] == labels::HEART).count();
        let dice = 2.0 * both as f64 / (est.len() + truth) as f64;
        let g = &ph.volume.geometry;
        let n = est.len().max(1) as f64;
        let mut c = [0.0; 3];
        for &[i, j, k] in &est {
            let p = g.index_to_lps([i as f64, j as f64, k as f64]);
            for a in 0..3 {
                c[a] += p[a] / n;
            }
        }
        let off = dist(c, ph.truth.heart_centre);
        eprintln!("seed {seed}: heart Dice {dice:.3}, centroid {off:.1} mm from the truth, {} voxels", est.len());
        assert!(dice >= 0.90, "seed {seed}: heart Dice {dice:.3}");
        assert!(off <= 5.0, "seed {seed}: heart centroid {off:.1} mm off");
    }
}

/// Coronary calcium on the phantom: a deposit put on the true LAD (2 mm outside the heart) pulls the automatic LAD
/// through it; one put on the right of the heart (where the right coronary artery runs) is found and reported, and
/// leaves the LAD alone. Through the segment stage, so whatever label it gives the deposits.
#[test]
fn phantom_coronary_calcium_guides_the_lad() {
    let mut ph = generate(&PhantomSpec { seed: 1, ..Default::default() });
    let c = ph.truth.heart_centre;
    let g = ph.volume.geometry.clone();
    let outward = |p: Vec3, by: f64| {
        let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        let n = dist(p, c);
        [p[0] + d[0] / n * by, p[1] + d[1] / n * by, p[2] + d[2] / n * by]
    };
    let on_lad = outward(ph.truth.lad[22], 2.0);
    // The right of the heart: march from the centre to the patient's right (-x) and a little forwards until the
    // true heart ends, then 3 mm on.
    let mut q = c;
    while ph.labels[idx(&ph, q)] == labels::HEART {
        q = [q[0] - 0.5, q[1] - 0.15, q[2]];
    }
    let on_rca = [q[0] - 3.0, q[1] - 1.0, q[2]];
    for centre in [on_lad, on_rca] {
        let f = g.lps_to_index(centre);
        // Groove fat around the artery (the phantom's fat around the heart is only 4 mm thick, and real coronary
        // arteries lie in fat, not against the lung), then the calcified plaque.
        for dk in -8i64..=8 {
            for dj in -8i64..=8 {
                for di in -8i64..=8 {
                    let v = [f[0].round() as i64 + di, f[1].round() as i64 + dj, f[2].round() as i64 + dk];
                    let p = g.index_to_lps([v[0] as f64, v[1] as f64, v[2] as f64]);
                    let h = &mut ph.volume.hu[[v[2] as usize, v[1] as usize, v[0] as usize]];
                    if dist(p, centre) <= 6.0 && *h < -200 {
                        *h = -100;
                    }
                }
            }
        }
        for dk in -3i64..=3 {
            for dj in -3i64..=3 {
                for di in -3i64..=3 {
                    let v = [f[0].round() as i64 + di, f[1].round() as i64 + dj, f[2].round() as i64 + dk];
                    let p = g.index_to_lps([v[0] as f64, v[1] as f64, v[2] as f64]);
                    if dist(p, centre) <= 1.8 {
                        ph.volume.hu[[v[2] as usize, v[1] as usize, v[0] as usize]] = 450;
                    }
                }
            }
        }
    }
    let seg = portplan::segment::run(&ph.volume, &Default::default(), &indicatif::ProgressBar::hidden()).unwrap();
    let input = FitInput { volume: &ph.volume, labels: &seg.labels, ribs: &seg.report, targets: None, abdomen: None };
    let a = fit::run(&input, &FitConfig::default(), &indicatif::ProgressBar::hidden()).unwrap();
    eprintln!("deposits: {:?}", a.coronary_calcium);
    let near = |p: Vec3| a.coronary_calcium.iter().find(|d| dist(d.centroid, p) <= 2.0);
    let d_lad = near(on_lad).expect("the deposit on the LAD is found");
    assert!(d_lad.on_lad, "{d_lad:?}");
    assert!(d_lad.distance_to_lad_mm.unwrap() <= 2.0, "the LAD passes through it: {d_lad:?}");
    let d_rca = near(on_rca).expect("the deposit on the right of the heart is found");
    assert!(!d_rca.on_lad && d_rca.distance_to_lad_mm.unwrap() > 12.0, "{d_rca:?}");
    assert_eq!(a.coronary_calcium.len(), 2, "no other deposit on a phantom: {:?}", a.coronary_calcium);
    let lad = a.lad.as_ref().unwrap();
    let mean = lad.targets.iter().map(|p| to_polyline(&ph.truth.lad, *p)).sum::<f64>() / 5.0;
    assert!(mean <= 10.0, "LAD {mean:.1} mm from the truth");
    assert!(format!("{:?}", lad.provenance).contains("calcium"), "{:?}", lad.provenance);
}

/// The groove search: a fat-filled groove 3 mm deep carved into the phantom's heart along the true LAD is found
/// (the provenance says groove, not geometric) and the LAD targets lie within 4 mm of the truth.
#[test]
fn phantom_lad_follows_a_visible_groove() {
    let mut ph = generate(&PhantomSpec { seed: 1, ..Default::default() });
    let g = ph.volume.geometry.clone();
    let (nk, nj, ni) = ph.labels.dim();
    let lad = ph.truth.lad.clone();
    let (lo, hi) = lad.iter().fold(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]), |(lo, hi), p| {
        (std::array::from_fn(|a| lo[a].min(p[a] - 5.0)), std::array::from_fn(|a| hi[a].max(p[a] + 5.0)))
    });
    let (a, b) = (g.lps_to_index(lo), g.lps_to_index(hi));
    let r = |x: f64, y: f64, n: usize| (x.min(y).floor().max(0.0) as usize, (x.max(y).ceil() as usize).min(n - 1));
    let ((i0, i1), (j0, j1), (k0, k1)) = (r(a[0], b[0], ni), r(a[1], b[1], nj), r(a[2], b[2], nk));
    let mut carved = 0;
    for k in k0..=k1 {
        for j in j0..=j1 {
            for i in i0..=i1 {
                let p = g.index_to_lps([i as f64, j as f64, k as f64]);
                if ph.labels[[k, j, i]] == labels::HEART && to_polyline(&lad, p) <= 3.0 {
                    ph.volume.hu[[k, j, i]] = -100;
                    carved += 1;
                }
            }
        }
    }
    assert!(carved > 200, "the groove was carved ({carved} voxels)");
    let seg = portplan::segment::run(&ph.volume, &Default::default(), &indicatif::ProgressBar::hidden()).unwrap();
    let input = FitInput { volume: &ph.volume, labels: &seg.labels, ribs: &seg.report, targets: None, abdomen: None };
    let a = fit::run(&input, &FitConfig::default(), &indicatif::ProgressBar::hidden()).unwrap();
    let lad_fit = a.lad.as_ref().unwrap();
    let how = format!("{:?}", lad_fit.provenance);
    assert!(how.contains("groove (deepest concavity"), "the groove is found: {how}");
    let mean = lad_fit.targets.iter().map(|p| to_polyline(&lad, *p)).sum::<f64>() / 5.0;
    eprintln!("LAD along a carved groove: {mean:.1} mm from the truth ({how})");
    assert!(mean <= 4.0, "LAD {mean:.1} mm from the truth");
}

/// End to end on the phantom: fit fed the segment stage's own output (not the truth), so the two stages' errors
/// add up (measured: worst ICS mean 2.97 / 0.68 mm, LIMA 4.0 / 5.1 mm on seeds 1 / 2). Every space the
/// segmentation gives is fitted within 3.5 mm of the true mid-curve (mean), no curve sample lies in a true bounding
/// rib, and the LIMA is within 6 mm.
#[test]
fn phantom_through_segmentation_fits_the_true_curves() {
    for seed in [1, 2] {
        let ph = generate(&PhantomSpec { seed, ..Default::default() });
        let seg = portplan::segment::run(&ph.volume, &Default::default(), &indicatif::ProgressBar::hidden()).unwrap();
        let input =
            FitInput { volume: &ph.volume, labels: &seg.labels, ribs: &seg.report, targets: None, abdomen: None };
        let a = fit::run(&input, &FitConfig::default(), &indicatif::ProgressBar::hidden()).unwrap();
        assert!(a.ics.len() >= 16, "seed {seed}: only {} ICS curves: {:?}", a.ics.len(), a.warnings);
        let mut worst: f64 = 0.0;
        for c in &a.ics {
            let truth = ph.truth.ics.iter().find(|t| t.side == c.side && t.number == c.number).unwrap();
            let d: Vec<f64> = c.samples.iter().map(|s| to_polyline(&truth.mid_curve, s.point)).collect();
            let mean = d.iter().sum::<f64>() / d.len() as f64;
            worst = worst.max(mean);
            assert!(mean <= 3.5, "seed {seed} {} ICS {}: mean distance {mean:.2} mm", c.side.name(), c.number);
            for s in &c.samples {
                let l = ph.labels[idx(&ph, s.point)];
                assert!(
                    labels::rib_of_label(l).is_none_or(|r| r.1 != c.number && r.1 != c.number + 1),
                    "seed {seed} {} ICS {}: a sample lies in a true bounding rib",
                    c.side.name(),
                    c.number
                );
            }
        }
        let lima = a.lima.as_ref().expect("LIMA");
        let lima_mean = lima.targets.iter().map(|p| to_polyline(&ph.truth.lima, *p)).sum::<f64>() / 10.0;
        let lad = a.lad.as_ref().expect("LAD");
        let lad_mean = lad.targets.iter().map(|p| to_polyline(&ph.truth.lad, *p)).sum::<f64>() / 5.0;
        eprintln!(
            "seed {seed}: {} ICS, worst mean {worst:.2} mm; LIMA {lima_mean:.1} mm, LAD {lad_mean:.1} mm",
            a.ics.len()
        );
        assert!(lima_mean <= 6.0, "seed {seed}: LIMA {lima_mean:.1} mm");
        // Without a heart label the fit stage estimates the heart itself (fit::heart); the LAD is then placed on
        // that estimate. Before the persistence split it took in the organs under the diaphragm (86-106 mm off),
        // then with a floor interpolated between the lung bases 21-27 mm; now 8.4-8.5 mm (seeds 1-2).
        assert!(lad_mean <= 10.0, "seed {seed}: LAD {lad_mean:.1} mm from the truth ({:?})", lad.provenance);
    }
}
