//! The synthetic phantom: determinism, anatomy invariants the later stages rely on, and the DICOM / NIfTI / JSON
//! round trip.

use std::collections::HashMap;
use std::sync::OnceLock;
use std::time::Instant;

use portplan::labels::{self, Side};
use portplan::phantom::{generate, write_series, GroundTruth, Phantom, PhantomSpec};
use portplan::volume::{dot, norm, Vec3};

fn default_phantom() -> &'static Phantom {
    static P: OnceLock<Phantom> = OnceLock::new();
    P.get_or_init(|| generate(&PhantomSpec::default()))
}

fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Label at the voxel nearest to an LPS point (None outside the grid).
fn label_at(p: &Phantom, x: Vec3) -> Option<u8> {
    let idx = p.volume.geometry.lps_to_index(x);
    let r: Vec<i64> = idx.iter().map(|v| v.round() as i64).collect();
    let d = p.volume.geometry.dims;
    if r.iter().zip(d.iter()).any(|(&v, &n)| v < 0 || v >= n as i64) {
        return None;
    }
    Some(p.labels[[r[2] as usize, r[1] as usize, r[0] as usize]])
}

/// Labels of the voxels within `radius_vox` (Chebyshev) of the voxel nearest to `x`.
fn labels_near(p: &Phantom, x: Vec3, radius_vox: i64) -> Vec<u8> {
    let idx = p.volume.geometry.lps_to_index(x);
    let d = p.volume.geometry.dims;
    let c: Vec<i64> = idx.iter().map(|v| v.round() as i64).collect();
    let mut out = vec![];
    for dk in -radius_vox..=radius_vox {
        for dj in -radius_vox..=radius_vox {
            for di in -radius_vox..=radius_vox {
                let (i, j, k) = (c[0] + di, c[1] + dj, c[2] + dk);
                if i >= 0 && j >= 0 && k >= 0 && (i as usize) < d[0] && (j as usize) < d[1] && (k as usize) < d[2] {
                    out.push(p.labels[[k as usize, j as usize, i as usize]]);
                }
            }
        }
    }
    out
}

fn rib(t: &GroundTruth, side: Side, n: u8) -> &[Vec3] {
    &t.ribs.iter().find(|r| r.side == side && r.number == n).expect("every rib has truth").centreline
}

fn nearest(curve: &[Vec3], x: Vec3) -> &Vec3 {
    curve.iter().min_by(|a, b| norm(sub(**a, x)).total_cmp(&norm(sub(**b, x)))).unwrap()
}

#[test]
fn phantom_is_deterministic_and_seed_dependent() {
    let spec = PhantomSpec { seed: 7, ..PhantomSpec::default() };
    let a = generate(&spec);
    let b = generate(&spec);
    assert_eq!(a.volume.geometry, b.volume.geometry);
    assert!(a.volume.hu == b.volume.hu, "same spec, different HU");
    assert!(a.labels == b.labels, "same spec, different labels");
    assert_eq!(serde_json::to_string(&a.truth).unwrap(), serde_json::to_string(&b.truth).unwrap());

    let c = default_phantom();
    assert!(a.volume.hu != c.volume.hu);
    assert!(a.labels != c.labels);
    assert_ne!(a.truth.vertebra_z, c.truth.vertebra_z);
    assert_ne!(a.truth.ribs[4].centreline, c.truth.ribs[4].centreline);
}

#[test]
fn phantom_default_grid_and_speed() {
    let t = Instant::now();
    let p = generate(&PhantomSpec::default());
    let dt = t.elapsed();
    eprintln!("default phantom generated in {dt:?}");
    assert!(dt.as_secs_f64() < 20.0, "generation took {dt:?}");
    let g = &p.volume.geometry;
    assert_eq!(g.dims, [256, 256, 200]);
    assert_eq!(g.spacing, [1.5, 1.5, 2.0]);
    assert_eq!(g.axes, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
    assert_eq!(p.volume.hu.shape(), &[200, 256, 256]);
    // Covers from above the rib-1 apex and clavicles to below T12 (about L2).
    let z_top = g.origin[2] + g.extent_mm()[2];
    let t1 = p.truth.vertebra_z[0];
    let t12 = p.truth.vertebra_z[11];
    assert!(z_top > t1 + 40.0, "top {z_top} vs T1 {t1}");
    assert!(g.origin[2] < t12 - 2.0 * 22.0, "bottom {} vs T12 {t12}", g.origin[2]);
    assert!(p.labels.iter().any(|&l| l == labels::lumbar_vertebra(2)));
}

fn check_vertebral_levels(p: &Phantom) {
    let t = &p.truth;
    assert_eq!(t.vertebra_z.len(), 12);
    for w in t.vertebra_z.windows(2) {
        let d = w[0] - w[1];
        assert!((21.0..=27.0).contains(&d), "level spacing {d}");
    }
    for n in 1..=12u8 {
        let z = t.vertebra_z[(n - 1) as usize];
        // The vertebral body centre is about 60-90 mm in front of the back, on the midline.
        let lab = labels_near(p, [0.0, 112.0 - 75.0, z], 2);
        assert!(lab.contains(&labels::thoracic_vertebra(n)), "T{n} not at its centre z {z}");
    }
}

fn check_all_ribs_present_with_plausible_size(p: &Phantom) {
    let mut count: HashMap<u8, usize> = HashMap::new();
    for &l in p.labels.iter() {
        *count.entry(l).or_default() += 1;
    }
    let vox = p.volume.geometry.voxel_volume_mm3();
    for side in Side::BOTH {
        for n in 1..=12 {
            let c = *count.get(&labels::rib(side, n)).unwrap_or(&0);
            let cm3 = c as f64 * vox / 1000.0;
            let (lo, hi) = if n >= 11 { (1.5, 15.0) } else { (5.0, 35.0) };
            assert!((lo..=hi).contains(&cm3), "{} rib {n}: {cm3:.1} cm3", side.name());
        }
    }
    for l in [
        labels::STERNUM,
        labels::COSTAL_CARTILAGE,
        labels::HEART,
        labels::AORTA,
        labels::LIVER,
        labels::GALLBLADDER,
        labels::SCAPULA_LEFT,
        labels::SCAPULA_RIGHT,
        labels::CLAVICLE_LEFT,
        labels::CLAVICLE_RIGHT,
        labels::SPINAL_CORD,
        labels::BODY,
        labels::LUNG_LEFT,
        labels::LUNG_RIGHT,
        portplan::phantom::SPLEEN,
        portplan::phantom::STOMACH,
        portplan::phantom::KIDNEY_LEFT,
        portplan::phantom::KIDNEY_RIGHT,
    ] {
        assert!(count.get(&l).copied().unwrap_or(0) > 500, "label {l} missing or tiny");
    }
    if p.truth.spec.table {
        assert!(count.get(&labels::TABLE).copied().unwrap_or(0) > 500, "no table");
    }
    for n in 1..=12 {
        assert!(count.get(&labels::thoracic_vertebra(n)).copied().unwrap_or(0) > 1000, "T{n}");
    }
    // Lungs: each between 1 and 4 litres.
    for l in [labels::LUNG_LEFT, labels::LUNG_RIGHT] {
        let litres = count[&l] as f64 * vox / 1e6;
        assert!((1.0..=4.0).contains(&litres), "lung {l}: {litres:.2} l");
    }
}

/// No 26-neighbour contact between voxels of two different labels from `group`.
fn contacts(p: &Phantom, group: impl Fn(u8) -> Option<u32>) -> Vec<(u8, u8)> {
    let l = &p.labels;
    let (nk, nj, ni) = l.dim();
    let mut found = vec![];
    for k in 0..nk {
        for j in 0..nj {
            for i in 0..ni {
                let a = l[[k, j, i]];
                let Some(ga) = group(a) else { continue };
                for dk in 0..=1i64 {
                    for dj in -1..=1i64 {
                        for di in -1..=1i64 {
                            if (dk, dj, di) <= (0, 0, 0) {
                                continue;
                            }
                            let (kk, jj, ii) = (k as i64 + dk, j as i64 + dj, i as i64 + di);
                            if kk >= nk as i64 || jj < 0 || jj >= nj as i64 || ii < 0 || ii >= ni as i64 {
                                continue;
                            }
                            let b = l[[kk as usize, jj as usize, ii as usize]];
                            if let Some(gb) = group(b) {
                                if gb != ga && !found.contains(&(a.min(b), a.max(b))) {
                                    found.push((a.min(b), a.max(b)));
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    found
}

fn check_ribs_do_not_touch_each_other(p: &Phantom) {
    let c = contacts(p, |l| labels::rib_of_label(l).map(|_| l as u32));
    assert!(c.is_empty(), "touching rib labels: {c:?}");
}

fn check_scapulae_and_clavicles_do_not_touch_ribs(p: &Phantom) {
    let c = contacts(p, |l| match l {
        92..=115 => Some(0),
        labels::SCAPULA_LEFT | labels::SCAPULA_RIGHT | labels::CLAVICLE_LEFT | labels::CLAVICLE_RIGHT => Some(l as u32),
        _ => None,
    });
    assert!(c.is_empty(), "scapula/clavicle touching a rib: {c:?}");
}

/// A rib may touch its own vertebra (the costovertebral and costotransverse joints), never another one.
fn check_ribs_touch_only_their_own_vertebra(p: &Phantom) {
    let c = contacts(p, |l| match l {
        92..=115 => Some(labels::rib_of_label(l).map(|(_, n)| n as u32).unwrap()),
        32..=43 => Some(44 - l as u32),
        26..=31 | 44..=50 => Some(100 + l as u32),
        _ => None,
    });
    let wrong: Vec<_> =
        c.iter().filter(|(a, b)| labels::rib_of_label(*b).is_some() && !(32..=43).contains(a)).collect();
    assert!(wrong.is_empty(), "ribs touching a non-thoracic vertebra: {wrong:?}");
    for &(v, r) in &c {
        if let (Some((_, n)), true) = (labels::rib_of_label(r), (32..=43).contains(&v)) {
            assert_eq!(labels::thoracic_vertebra(n), v, "rib {r} touches vertebra {v}");
        }
    }
}

fn check_rib_heads_sit_at_their_vertebrae_and_ribs_descend_anteriorly(p: &Phantom) {
    let t = &p.truth;
    for r in &t.ribs {
        let head = *r.centreline.last().unwrap();
        let front = r.centreline[0];
        let vz = t.vertebra_z[(r.number - 1) as usize];
        assert!(
            (head[2] - vz).abs() <= 8.0,
            "{} rib {}: head z {} vs T{} {}",
            r.side.name(),
            r.number,
            head[2],
            r.number,
            vz
        );
        assert!(head[0] * r.side.sign() > 8.0 && head[0].abs() < 40.0, "rib {} head x {}", r.number, head[0]);
        let near = labels_near(p, head, 5);
        assert!(near.contains(&labels::thoracic_vertebra(r.number)), "rib {} head not beside T{}", r.number, r.number);
        assert!(front[2] < head[2] - 20.0, "rib {} does not descend: {} -> {}", r.number, head[2], front[2]);
        if r.number <= 10 {
            // The thoracic inlet (rib 1) is shallow, ribs 8-10 end anterolaterally at the costal margin; the
            // others reach well forward.
            let depth = match r.number {
                1 => 50.0,
                8..=10 => 65.0,
                _ => 80.0,
            };
            assert!(front[1] < head[1] - depth, "rib {} anterior end not anterior: {front:?} vs {head:?}", r.number);
        }
        // Ordered, ~2 mm spacing.
        for w in r.centreline.windows(2) {
            let d = norm(sub(w[1], w[0]));
            assert!((1.0..=3.0).contains(&d), "rib {} spacing {d}", r.number);
        }
        // The centreline runs inside its own mask.
        let lab = labels::rib(r.side, r.number);
        let inside = r.centreline.iter().filter(|&&x| label_at(p, x) == Some(lab)).count();
        assert!(inside as f64 >= 0.95 * r.centreline.len() as f64, "rib {} centreline outside its mask", r.number);
    }
    // Lower ribs fall further from head to front than upper ones.
    let drop = |n: u8| {
        let c = rib(t, Side::Left, n);
        c.last().unwrap()[2] - c[0][2]
    };
    assert!(drop(8) > drop(2));
}

fn check_ics_lie_between_their_ribs(p: &Phantom) {
    let t = &p.truth;
    assert_eq!(t.ics.len(), 22);
    // The costal curve of rib n: its cartilage (sternal end first) then its bony centreline.
    let costal = |side: Side, n: u8| -> Vec<Vec3> {
        let mut c: Vec<Vec3> = t
            .cartilages
            .iter()
            .find(|c| c.side == side && c.number == n)
            .map(|c| c.centreline.iter().rev().copied().collect())
            .unwrap_or_default();
        c.extend_from_slice(rib(t, side, n));
        c
    };
    for ics in &t.ics {
        let upper = &costal(ics.side, ics.number)[..];
        let lower = &costal(ics.side, ics.number + 1)[..];
        assert!(ics.bony_from < ics.mid_curve.len());
        if ics.number <= 6 {
            assert!(ics.bony_from > 0, "ICS {} does not reach the cartilages", ics.number);
            // It starts close to the sternum.
            assert!(ics.mid_curve[0][0].abs() < 40.0, "ICS {} starts at {:?}", ics.number, ics.mid_curve[0]);
        }
        assert!(ics.mid_curve.len() >= 10, "ICS {} too short", ics.number);
        for &m in &ics.mid_curve {
            let u = nearest(upper, m);
            let l = nearest(lower, m);
            assert!(m[2] < u[2] && m[2] > l[2], "ICS {} point {m:?} not between ribs", ics.number);
            assert_ne!(label_at(p, m), Some(labels::COSTAL_CARTILAGE), "ICS {} point {m:?} in cartilage", ics.number);
            let near = labels_near(p, m, 1);
            for lab in [labels::rib(ics.side, ics.number), labels::rib(ics.side, ics.number + 1), labels::STERNUM] {
                assert!(
                    !near.contains(&lab),
                    "{} ICS {} point {m:?} inside rib mask {lab}; upper {u:?} lower {l:?}",
                    ics.side.name(),
                    ics.number
                );
            }
        }
        // Anterior to posterior.
        assert!(ics.mid_curve[0][1] < ics.mid_curve.last().unwrap()[1]);
    }
}

fn check_lima_beside_the_sternum_inside_the_chest_wall(p: &Phantom) {
    let t = &p.truth;
    assert!(t.lima.len() >= 20);
    let g = &p.volume.geometry;
    assert!(t.lima[0][2] > t.lima.last().unwrap()[2], "LIMA runs superior to inferior");
    for &x in &t.lima {
        assert!(x[0] > 0.0, "LIMA is on the left");
        // Left sternal border in this slice and row band, from the label map.
        let idx = g.lps_to_index(x);
        let k = idx[2].round() as usize;
        let mut border = f64::NEG_INFINITY;
        for j in 0..g.dims[1] {
            for i in 0..g.dims[0] {
                if p.labels[[k, j, i]] == labels::STERNUM {
                    border = border.max(g.origin[0] + i as f64 * g.spacing[0]);
                }
            }
        }
        assert!(border.is_finite(), "no sternum at LIMA z {}", x[2]);
        let lateral = x[0] - border;
        assert!((8.0..=22.0).contains(&lateral), "LIMA {x:?} is {lateral:.1} mm lateral of the sternum");
        assert_eq!(label_at(p, x), Some(labels::BODY), "LIMA {x:?} not in soft tissue");
        // Inside the chest wall: soft tissue in front for at least 15 mm, lung or mediastinum not in front.
        for d in [3.0, 6.0, 9.0, 12.0, 15.0] {
            let l = label_at(p, [x[0], x[1] - d, x[2]]).unwrap();
            assert!(l != labels::BACKGROUND && l != labels::LUNG_LEFT, "LIMA {x:?} too close to the skin or lung");
        }
    }
}

fn check_lad_on_the_heart_surface(p: &Phantom) {
    let t = &p.truth;
    assert!(t.lad.len() >= 20);
    let (c, s, a) = (t.heart_centre, t.heart_semi_axes, t.heart_axes);
    for &x in &t.lad {
        let d = sub(x, c);
        let q: f64 = (0..3).map(|i| (dot(d, a[i]) / s[i]).powi(2)).sum();
        assert!((q - 1.0).abs() < 1e-6, "LAD point off the ellipsoid: q = {q}");
        let near = labels_near(p, x, 1);
        assert!(
            near.contains(&labels::HEART) && near.iter().any(|&l| l != labels::HEART),
            "LAD {x:?} not on the mask surface"
        );
    }
    // Base to apex: the apex end is left, anterior and inferior of the base end.
    let (base, apex) = (t.lad[0], *t.lad.last().unwrap());
    assert!(apex[0] > base[0] && apex[1] < base[1] && apex[2] < base[2]);
    assert!(c[0] > 0.0, "heart is left of the midline");
    assert_eq!(label_at(p, c), Some(labels::HEART));
}

fn check_hu_values_are_sane(p: &Phantom) {
    let mut sum: HashMap<u8, (f64, usize)> = HashMap::new();
    for (h, l) in p.volume.hu.iter().zip(p.labels.iter()) {
        let e = sum.entry(*l).or_default();
        e.0 += *h as f64;
        e.1 += 1;
    }
    let mean = |l: u8| sum[&l].0 / sum[&l].1 as f64;
    assert!((mean(labels::BACKGROUND) + 1000.0).abs() < 5.0, "air {}", mean(labels::BACKGROUND));
    for l in [labels::LUNG_LEFT, labels::LUNG_RIGHT] {
        assert!((mean(l) + 850.0).abs() < 30.0, "lung {}", mean(l));
    }
    for side in Side::BOTH {
        for n in 1..=12 {
            assert!(mean(labels::rib(side, n)) > 300.0, "rib {n} mean {}", mean(labels::rib(side, n)));
        }
    }
    assert!(mean(labels::thoracic_vertebra(6)) > 250.0);
    assert!(mean(labels::STERNUM) > 300.0);
    let cart = mean(labels::COSTAL_CARTILAGE);
    assert!((80.0..=200.0).contains(&cart), "cartilage {cart}");
    for (l, lo, hi) in [(labels::HEART, 20.0, 60.0), (labels::LIVER, 40.0, 80.0), (labels::AORTA, 20.0, 60.0)] {
        assert!((lo..=hi).contains(&mean(l)), "label {l}: {}", mean(l));
    }
    // Subcutaneous fat: 5 mm under the anterior skin at mid-chest.
    let g = &p.volume.geometry;
    let z = p.truth.vertebra_z[5];
    let k = g.lps_to_index([0.0, 0.0, z])[2].round() as usize;
    let mut fat = vec![];
    for i in (g.dims[0] / 2 - 20)..(g.dims[0] / 2 + 20) {
        let j0 = (0..g.dims[1]).find(|&j| p.labels[[k, j, i]] == labels::BODY).unwrap();
        let j = j0 + (5.0 / g.spacing[1]).round() as usize;
        fat.push(p.volume.hu[[k, j, i]] as f64);
    }
    let fat = fat.iter().sum::<f64>() / fat.len() as f64;
    assert!((-130.0..=-70.0).contains(&fat), "fat {fat}");
    // HU stay in the range the unsigned DICOM storage can hold exactly.
    assert!(p.volume.hu.iter().all(|&h| (-1024..=3071).contains(&h)));
}

#[test]
fn phantom_series_round_trip() {
    use dicom_dictionary_std::{tags, uids};
    use dicom_pixeldata::PixelDecoder;

    let p = default_phantom();
    let dir = tempfile::tempdir().unwrap();
    let w = write_series(p, dir.path()).unwrap();
    let g = &p.volume.geometry;
    let nk = g.dims[2];
    assert_eq!(w.files.len(), nk);
    assert!(w.files[0].ends_with("dicom/IMG0001.dcm"));
    let mut seen_z = vec![];
    for (n, f) in w.files.iter().enumerate() {
        let obj = dicom_object::open_file(f).unwrap();
        assert_eq!(obj.meta().transfer_syntax().trim_end_matches('\0'), uids::EXPLICIT_VR_LITTLE_ENDIAN);
        let st = |t| obj.element(t).unwrap().to_str().unwrap().trim().to_string();
        let fl = |t| obj.element(t).unwrap().to_multi_float64().unwrap();
        assert_eq!(st(tags::SOP_CLASS_UID).trim_end_matches('\0'), uids::CT_IMAGE_STORAGE);
        assert_eq!(st(tags::MODALITY), "CT");
        assert_eq!(st(tags::PATIENT_NAME), "PHANTOM^SEED1");
        assert_eq!(st(tags::PHOTOMETRIC_INTERPRETATION), "MONOCHROME2");
        assert!(st(tags::STUDY_INSTANCE_UID).starts_with("2.25."));
        let instance: usize = obj.element(tags::INSTANCE_NUMBER).unwrap().to_int().unwrap();
        assert_eq!(instance, n + 1);
        let k = nk - instance;
        let ipp = fl(tags::IMAGE_POSITION_PATIENT);
        let expect = g.index_to_lps([0.0, 0.0, k as f64]);
        for c in 0..3 {
            assert!((ipp[c] - expect[c]).abs() < 1e-3, "IPP {ipp:?} vs {expect:?}");
        }
        seen_z.push(ipp[2]);
        assert_eq!(fl(tags::IMAGE_ORIENTATION_PATIENT), vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        assert_eq!(fl(tags::PIXEL_SPACING), vec![g.spacing[1], g.spacing[0]]);
        assert_eq!(fl(tags::SLICE_THICKNESS), vec![g.spacing[2]]);
        assert_eq!(obj.element(tags::ROWS).unwrap().to_int::<usize>().unwrap(), g.dims[1]);
        assert_eq!(obj.element(tags::COLUMNS).unwrap().to_int::<usize>().unwrap(), g.dims[0]);
        assert_eq!(obj.element(tags::PIXEL_REPRESENTATION).unwrap().to_int::<u16>().unwrap(), 0);
        assert_eq!(obj.element(tags::BITS_STORED).unwrap().to_int::<u16>().unwrap(), 16);
        let intercept = fl(tags::RESCALE_INTERCEPT)[0];
        let slope = fl(tags::RESCALE_SLOPE)[0];
        assert_eq!((intercept, slope), (-1024.0, 1.0));
        // Stored values, rescaled by hand, and the decoder's modality LUT both give the HU exactly.
        let raw = obj.element(tags::PIXEL_DATA).unwrap().to_bytes().unwrap();
        let plane = g.dims[0] * g.dims[1];
        assert_eq!(raw.len(), 2 * plane);
        let hu = p.volume.hu.index_axis(ndarray::Axis(0), k);
        for (n, (b, h)) in raw.chunks_exact(2).zip(hu.iter()).enumerate() {
            let v = u16::from_le_bytes([b[0], b[1]]) as f64 * slope + intercept;
            assert_eq!(v, *h as f64, "slice {k} pixel {n}");
        }
        if n % 50 == 0 {
            let dec = obj.decode_pixel_data().unwrap().to_ndarray::<f32>().unwrap();
            assert_eq!(dec.shape(), &[1, g.dims[1], g.dims[0], 1]);
            for ((j, i), h) in hu.indexed_iter() {
                assert_eq!(dec[[0, j, i, 0]], *h as f32);
            }
        }
    }
    // Instance order runs from the head down: positions strictly decreasing.
    assert!(seen_z.windows(2).all(|w| w[1] < w[0]));

    // Labels through the project's NIfTI reader, same geometry and values.
    let nii = portplan::nifti::read(&w.labels_nii).unwrap();
    let ng = nii.geometry().unwrap();
    assert_eq!(ng.dims, g.dims);
    for a in 0..3 {
        assert!((ng.spacing[a] - g.spacing[a]).abs() < 1e-4);
        assert!((ng.origin[a] - g.origin[a]).abs() < 1e-3);
        for c in 0..3 {
            assert!((ng.axes[a][c] - g.axes[a][c]).abs() < 1e-6);
        }
    }
    assert_eq!(nii.data.len(), p.labels.len());
    assert!(nii.data.iter().zip(p.labels.iter()).all(|(a, &b)| *a == b as f32));

    // Ground truth JSON round trip.
    let text = std::fs::read_to_string(&w.truth_json).unwrap();
    let back: GroundTruth = serde_json::from_str(&text).unwrap();
    assert_eq!(serde_json::to_string(&back).unwrap(), serde_json::to_string(&p.truth).unwrap());
    // Same seed, same UIDs.
    let w2 = write_series(p, tempfile::tempdir().unwrap().path()).unwrap();
    assert_eq!(w.series_instance_uid, w2.series_instance_uid);
}

#[test]
fn phantom_write_error_names_the_path() {
    let p = default_phantom();
    let dir = tempfile::tempdir().unwrap();
    let blocker = dir.path().join("file");
    std::fs::write(&blocker, b"x").unwrap();
    let err = write_series(p, &blocker.join("sub")).unwrap_err();
    assert!(err.to_string().contains("file"), "{err}");
}

#[test]
fn phantom_vertebral_levels() {
    check_vertebral_levels(default_phantom());
}

#[test]
fn phantom_all_ribs_present_with_plausible_size() {
    check_all_ribs_present_with_plausible_size(default_phantom());
}

#[test]
fn phantom_ribs_do_not_touch_each_other() {
    check_ribs_do_not_touch_each_other(default_phantom());
}

#[test]
fn phantom_scapulae_and_clavicles_do_not_touch_ribs() {
    check_scapulae_and_clavicles_do_not_touch_ribs(default_phantom());
}

#[test]
fn phantom_rib_heads_sit_at_their_vertebrae_and_ribs_descend_anteriorly() {
    check_rib_heads_sit_at_their_vertebrae_and_ribs_descend_anteriorly(default_phantom());
}

#[test]
fn phantom_ics_lie_between_their_ribs() {
    check_ics_lie_between_their_ribs(default_phantom());
}

#[test]
fn phantom_lima_beside_the_sternum_inside_the_chest_wall() {
    check_lima_beside_the_sternum_inside_the_chest_wall(default_phantom());
}

#[test]
fn phantom_lad_on_the_heart_surface() {
    check_lad_on_the_heart_surface(default_phantom());
}

#[test]
fn phantom_hu_values_are_sane() {
    check_hu_values_are_sane(default_phantom());
}

/// The anatomy invariants hold for other seeds too (body size, level spacing, rib slope and fat all vary), and
/// without the table.
#[test]
fn phantom_invariants_hold_for_other_seeds() {
    for seed in [2, 3, 4, 5] {
        let p = generate(&PhantomSpec { seed, table: seed % 2 == 0, ..PhantomSpec::default() });
        assert_eq!(p.labels.iter().any(|&l| l == labels::TABLE), seed % 2 == 0);
        check_vertebral_levels(&p);
        check_all_ribs_present_with_plausible_size(&p);
        check_ribs_do_not_touch_each_other(&p);
        check_ribs_touch_only_their_own_vertebra(&p);
        check_scapulae_and_clavicles_do_not_touch_ribs(&p);
        check_rib_heads_sit_at_their_vertebrae_and_ribs_descend_anteriorly(&p);
        check_ics_lie_between_their_ribs(&p);
        check_lima_beside_the_sternum_inside_the_chest_wall(&p);
        check_lad_on_the_heart_surface(&p);
        check_hu_values_are_sane(&p);
    }
}

/// Other grids (coarser pixels, thicker slices, a smaller matrix) generate without trouble.
#[test]
fn phantom_other_grids() {
    let p = generate(&PhantomSpec {
        seed: 9,
        table: true,
        pixel_mm: 2.5,
        slice_mm: 5.0,
        matrix: 160,
        ..PhantomSpec::default()
    });
    assert_eq!(p.volume.geometry.dims, [160, 160, 80]);
    for side in Side::BOTH {
        for n in 1..=12 {
            assert!(p.labels.iter().any(|&l| l == labels::rib(side, n)));
        }
    }
}

/// Rewriting into the same directory leaves no stale slices of a longer earlier series.
#[test]
fn phantom_rewrite_replaces_the_series() {
    let dir = tempfile::tempdir().unwrap();
    write_series(default_phantom(), dir.path()).unwrap();
    let small = generate(&PhantomSpec {
        seed: 3,
        table: false,
        pixel_mm: 3.0,
        slice_mm: 8.0,
        matrix: 128,
        ..PhantomSpec::default()
    });
    let w = write_series(&small, dir.path()).unwrap();
    let n = std::fs::read_dir(&w.dicom_dir).unwrap().count();
    assert_eq!(n, small.volume.geometry.dims[2]);
    assert_eq!(n, w.files.len());
}

#[test]
fn phantom_ribs_touch_only_their_own_vertebra() {
    check_ribs_touch_only_their_own_vertebra(default_phantom());
}

/// Nonsense grid values are clamped rather than exhausting memory or panicking.
#[test]
fn phantom_degenerate_spec_is_clamped() {
    let p = generate(&PhantomSpec {
        seed: 1,
        table: false,
        pixel_mm: f64::NAN,
        slice_mm: 1e6,
        matrix: 0,
        ..PhantomSpec::default()
    });
    assert_eq!(p.volume.geometry.dims[0], 16);
    assert_eq!(p.truth.spec.slice_mm, 20.0);
    assert_eq!(p.truth.spec.pixel_mm, PhantomSpec::default().pixel_mm);
}
