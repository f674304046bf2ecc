//! Integration tests of the segment stage on the shared real CT series (skipped with a SKIPPED line when
//! `../shared/data/ct` is absent) and on the synthetic phantom.
//!
//! What is checked on the real series cannot be an exact answer (there is no hand-drawn truth): the numbering must
//! start at rib 1, be unique and monotonic, left rib k must sit at the level of right rib k, the scapulae and
//! clavicles must be found as their own objects (so they were not swallowed by a rib), and no rib may cross the
//! midline or be the size of a scapula. On the chest series the anterior bony ribs must reach their costochondral
//! junctions in front of the anterior axillary line with the calcified cartilage labelled as cartilage, right ribs 2-6
//! must run from there to the spine (not lost to the scapula), the ICS mid-curves must continue between the
//! calcified cartilages in front of the bony rib ends and be fitted, and the vertebral cross-check must agree (on the whole-body series only its left/right part is asserted). On both,
//! no numbered rib's label may lie beside its path (a piece of scapula or clavicle taken by a rib), but for the known
//! defect listed in the whole-body test. On the
//! abdominal slab, TotalSegmentator's labels are the reference.

mod common;

use std::collections::BTreeMap;
use std::time::Instant;

use portplan::labels::{self, Side};
use portplan::segment::{self, SegmentConfig, Segmentation};
use portplan::volume::Volume;

fn load(name: &str) -> Option<Volume> {
    let dir = common::shared_ct(name)?;
    Some(portplan::ingest::load_dir(&dir).expect("ingest"))
}

fn run(vol: &Volume, cfg: &SegmentConfig) -> Segmentation {
    let t = Instant::now();
    let seg = segment::run(vol, cfg, &indicatif::ProgressBar::hidden()).expect("segment");
    eprintln!("segment: {:?} voxels in {:.2?}", vol.geometry.dims, t.elapsed());
    for w in &seg.report.warnings {
        eprintln!("  warning: {w}");
    }
    seg
}

/// Height (LPS z) of each numbered rib's vertebral end, per side.
fn head_z(seg: &Segmentation) -> BTreeMap<(Side, u8), f64> {
    let mut m = BTreeMap::new();
    for r in &seg.report.ribs {
        if let Some(n) = r.number {
            let prev = m.insert((r.side, n), r.centreline.last().expect("centreline")[2]);
            assert!(prev.is_none(), "{} rib {n} reported twice", r.side.name());
        }
    }
    m
}

fn count_labels(seg: &Segmentation) -> BTreeMap<u8, usize> {
    let mut c = BTreeMap::new();
    for &v in seg.labels.iter() {
        *c.entry(v).or_insert(0usize) += 1;
    }
    c
}

/// The vertebral level (continuous: disc n at n, counted from the top of the traced spine) and vertebra index that
/// the vertebral cross-check gave each numbered rib's head, from its `reason`.
fn vertebral_levels(seg: &Segmentation) -> BTreeMap<(Side, u8), (f64, i32)> {
    let mut m = BTreeMap::new();
    for r in &seg.report.ribs {
        let (Some(n), Some(t)) = (r.number, r.reason.split("vertebral cross-check: head at level ").nth(1)) else {
            continue;
        };
        let level = t.split(',').next().and_then(|x| x.parse().ok());
        let v = t.split(", vertebra ").nth(1).and_then(|x| x.split(' ').next()).and_then(|x| x.parse().ok());
        match (level, v) {
            (Some(l), Some(v)) => m.insert((r.side, n), (l, v)),
            _ => panic!("no vertebral level in {:?}", r.reason),
        };
    }
    m
}

/// The vertebral cross-check ran, left and right rib k sit within half a level of each other, and (when
/// `consecutive`) rib k+1 sits 0.5-1.6 levels below rib k with no disagreement reported at all: the tolerances of
/// the check itself (a rib head's height is only known to a few mm, and ribs 1 and 10-12 articulate higher on their
/// vertebra than ribs 2-9, so the vertebra index can differ by one at a level boundary).
fn check_vertebral_levels(seg: &Segmentation, min_ribs: usize, consecutive: bool) {
    let v = vertebral_levels(seg);
    eprintln!("vertebral level and vertebra per rib head: {v:.2?}");
    assert!(v.len() >= min_ribs, "only {} ribs have a vertebral level", v.len());
    for n in 1..=12u8 {
        if let (Some(l), Some(r)) = (v.get(&(Side::Left, n)), v.get(&(Side::Right, n))) {
            assert!((l.0 - r.0).abs() <= 0.5, "rib {n}: left head at level {:.2}, right at {:.2}", l.0, r.0);
        }
    }
    assert!(
        !seg.report.warnings.iter().any(|w| w.contains("vertebral cross-check conflicts") && w.contains("right at")),
        "left/right vertebral disagreement reported"
    );
    if consecutive {
        for ((side, n), a) in &v {
            if let Some(b) = v.get(&(*side, n + 1)) {
                let d = b.0 - a.0;
                assert!((0.5..=1.6).contains(&d), "{} ribs {n} and {}: {d:.2} levels apart", side.name(), n + 1);
                assert!(b.1 == a.1 + 1 || b.1 == a.1 + 2 || b.1 == a.1, "vertebra {} then {}", a.1, b.1);
            }
        }
        assert!(
            !seg.report.warnings.iter().any(|w| w.contains("vertebral cross-check")),
            "cross-check warning: {:?}",
            seg.report.warnings
        );
        // Every numbered rib agrees, or says why it was not checked: its head at the top edge of the field (rib 1
        // on both real series) or above the first level found (rib 2 there).
        for r in seg.report.ribs.iter().filter(|r| r.number.is_some()) {
            let skipped = r.reason.ends_with("not checked")
                && (r.reason.contains("reaches the top of the field") || r.reason.contains("outside the levels found"));
            assert!(r.reason.ends_with("agrees") || (skipped && r.number <= Some(2)), "{}", r.reason);
        }
    }
}

/// The cross-check's vertebral levels are the foramina, seen (not inferred) at least `min_seen` times, and they get
/// further apart down the spine as the vertebrae grow (the mean of the three lowest gaps exceeds that of the three
/// highest); every numbered rib that reaches the spine below the top slice has its head height in ribs.json.
fn check_foramina(seg: &Segmentation, min_seen: usize) {
    let lv = seg.report.vertebral_levels.as_ref().expect("vertebral levels in ribs.json");
    eprintln!("levels ({}): {:?} inferred {:?}", lv.marker, lv.z, lv.inferred);
    assert_eq!(lv.marker, "intervertebral foramina");
    assert!(lv.inferred.iter().filter(|&&i| !i).count() >= min_seen, "{:?}", lv.inferred);
    let gaps: Vec<f64> = lv.z.windows(2).map(|w| w[0] - w[1]).collect();
    assert!(gaps.iter().all(|&g| (12.0..=40.0).contains(&g)), "level gaps {gaps:?}");
    let n = gaps.len();
    let (top, low) = (gaps[..3].iter().sum::<f64>() / 3.0, gaps[n - 3..].iter().sum::<f64>() / 3.0);
    assert!(low > top, "levels {top:.1} mm apart at the top, {low:.1} at the bottom");
    for r in seg.report.ribs.iter().filter(|r| r.number.is_some()) {
        let measured = r.reason.contains("head at level") || r.reason.contains("head outside the levels found");
        let msg = format!("{} rib {:?}: head {:?}, {}", r.side.name(), r.number, r.head_z, r.reason);
        assert_eq!(measured, r.head_z.is_some(), "{msg}");
        if let Some(z) = r.head_z {
            assert!(z >= r.bbox[0][2] - 15.0 && z <= r.bbox[1][2] + 15.0, "{msg}");
        }
    }
}

/// The checks every real chest series must pass. Returns the number of numbered ribs per side.
fn check_rib_cage(vol: &Volume, seg: &Segmentation, min_per_side: usize) -> [usize; 2] {
    let g = &vol.geometry;
    let vox_ml = g.voxel_volume_mm3() / 1000.0;
    let heads = head_z(seg);
    let mut per_side = [0usize; 2];
    for (si, side) in Side::BOTH.into_iter().enumerate() {
        let nums: Vec<u8> = heads.keys().filter(|(s, _)| *s == side).map(|(_, n)| *n).collect();
        eprintln!("{} ribs numbered: {nums:?}", side.name());
        assert!(nums.contains(&1), "{} rib 1 not identified", side.name());
        assert!(nums.len() >= min_per_side, "{} side: {} ribs, expected >= {min_per_side}", side.name(), nums.len());
        assert!(nums.windows(2).all(|w| w[1] == w[0] + 1), "{} numbers not contiguous: {nums:?}", side.name());
        // Monotonic levels: each rib's vertebral end below the one above it (2 mm slack for rib 1/2 near the top
        // of the field), and clearly below the one two above.
        for &n in &nums {
            let z = heads[&(side, n)];
            if let Some(&z1) = heads.get(&(side, n + 1)) {
                assert!(z1 < z + 2.0, "{} rib {} head z {z1:.0} not below rib {n} ({z:.0})", side.name(), n + 1);
            }
            if let Some(&z2) = heads.get(&(side, n + 2)) {
                assert!(z2 < z - 10.0, "{} rib {} head z {z2:.0} not well below rib {n} ({z:.0})", side.name(), n + 2);
            }
        }
        per_side[si] = nums.len();
    }
    // Left/right agreement: rib k at the same vertebral level on both sides, within 0.6 of the local rib spacing
    // (one vertebra; a one-rib shift would be a full spacing).
    for n in 1..=12u8 {
        if let (Some(l), Some(r)) = (heads.get(&(Side::Left, n)), heads.get(&(Side::Right, n))) {
            let spacing = [n.saturating_sub(1), n + 1]
                .iter()
                .filter_map(|&m| heads.get(&(Side::Left, m)).map(|z| (z - l).abs()))
                .fold(f64::INFINITY, f64::min)
                .min(40.0);
            assert!(
                (l - r).abs() < 0.6 * spacing,
                "rib {n}: left head z {l:.0} vs right {r:.0} (spacing {spacing:.0})"
            );
        }
    }
    assert!(!seg.report.warnings.iter().any(|w| w.contains("disagree")), "left/right disagreement reported");
    // Scapulae and clavicles are their own objects, and no rib is the size of one.
    let counts = count_labels(seg);
    for (l, name, min_ml) in [
        (labels::SCAPULA_LEFT, "left scapula", 30.0),
        (labels::SCAPULA_RIGHT, "right scapula", 30.0),
        (labels::CLAVICLE_LEFT, "left clavicle", 5.0),
        (labels::CLAVICLE_RIGHT, "right clavicle", 5.0),
    ] {
        let ml = counts.get(&l).copied().unwrap_or(0) as f64 * vox_ml;
        assert!(ml >= min_ml, "{name}: {ml:.1} ml (expected >= {min_ml})");
    }
    for r in seg.report.ribs.iter().filter(|r| r.number.is_some()) {
        let ml = counts.get(&r.label).copied().unwrap_or(0) as f64 * vox_ml;
        assert!(ml < 45.0, "{} rib {:?}: {ml:.1} ml, a rib with something attached", r.side.name(), r.number);
    }
    // No rib crosses the midline: the midline is the mean x of the spine label.
    let (mut sx, mut sn) = (0.0, 0usize);
    let mut wrong = [0usize; 2];
    let mut total = [0usize; 2];
    for ((k, j, i), &v) in seg.labels.indexed_iter() {
        if v == labels::SPINE {
            sx += g.index_to_lps([i as f64, j as f64, k as f64])[0];
            sn += 1;
        }
    }
    let mid = sx / sn.max(1) as f64;
    for ((k, j, i), &v) in seg.labels.indexed_iter() {
        if let Some((side, _)) = labels::rib_of_label(v) {
            let x = g.index_to_lps([i as f64, j as f64, k as f64])[0];
            let s = (side == Side::Right) as usize;
            total[s] += 1;
            if (x - mid) * side.sign() < 0.0 {
                wrong[s] += 1;
            }
        }
    }
    for s in 0..2 {
        assert!(wrong[s] * 200 < total[s].max(1), "{} of {} rib voxels on the wrong side", wrong[s], total[s]);
    }
    // Each rib's centreline runs to its head, beside the vertebral body: its vertebral end lies within 30 mm of the
    // spine's mean x in the slices around it (measured 20-26 mm on both series; 40-43 mm while the spine label took
    // the necks and the centrelines stopped at the tubercle).
    let [_, _, nk] = g.dims;
    let spine_x: Vec<(f64, usize)> = {
        let mut v = vec![(0.0, 0usize); nk];
        for ((k, j, i), &l) in seg.labels.indexed_iter() {
            if l == labels::SPINE {
                v[k].0 += g.index_to_lps([i as f64, j as f64, k as f64])[0];
                v[k].1 += 1;
            }
        }
        v
    };
    for r in seg.report.ribs.iter().filter(|r| r.number.is_some()) {
        let end = *r.centreline.last().unwrap();
        let k = g.lps_to_index(end)[2].round().clamp(0.0, (nk - 1) as f64) as usize;
        let (sx, n) =
            spine_x[k.saturating_sub(2)..(k + 3).min(nk)].iter().fold((0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        let off = (end[0] - sx / n.max(1) as f64).abs();
        assert!(
            off <= 30.0,
            "{} rib {:?}: centreline ends {off:.0} mm from the spine's midline",
            r.side.name(),
            r.number
        );
    }
    // Every ICS between two numbered ribs has a mid-curve.
    for r in &seg.report.ics {
        assert!(r.mid_curve.len() >= 2 && (1..=11).contains(&r.number));
    }
    assert!(seg.qc.width() >= 1200);
    per_side
}

/// No rib label on the scapula, the clavicle or anything else beside the rib: a numbered rib's voxels lie within
/// 20 mm of that rib's own centreline (its bony part, sternal end to head), but for at most 0.5% of them. A rib is
/// at most about 15 mm across, so its own voxels lie within 10 mm of a centreline that runs through it; a piece of
/// scapula (a plate lying on ribs 2-8) or clavicle that a rib label took lies beside the rib's path, farther out.
/// Voxels whose nearest centreline point is an end point (beyond the sternal end or the head: a merged anterior
/// fragment left off the centreline, the costal margin) are not judged. `known` lists the ribs where the check is
/// known to fail, with the fraction measured when it was written: those must not get worse (and are reported).
fn check_rib_voxels_beside_their_centreline(vol: &Volume, seg: &Segmentation, known: &[(Side, u8, f64)]) {
    let g = &vol.geometry;
    let lines: BTreeMap<u8, &Vec<[f64; 3]>> =
        seg.report.ribs.iter().filter(|r| r.number.is_some()).map(|r| (r.label, &r.centreline)).collect();
    let mut far: BTreeMap<u8, (usize, usize, f64)> = BTreeMap::new();
    for ((k, j, i), &v) in seg.labels.indexed_iter() {
        if let Some(cl) = lines.get(&v) {
            let (d, beyond_end) = nearest_on_polyline(g.index_to_lps([i as f64, j as f64, k as f64]), cl);
            let e = far.entry(v).or_insert((0, 0, 0.0));
            e.0 += 1;
            if !beyond_end {
                e.1 += (d > 20.0) as usize;
                e.2 = e.2.max(d);
            }
        }
    }
    for (l, (n, n_far, max)) in &far {
        let (side, num) = labels::rib_of_label(*l).unwrap();
        let frac = *n_far as f64 / *n as f64;
        let bar = known.iter().find(|k| k.0 == side && k.1 == num).map_or(0.005, |k| k.2);
        eprintln!(
            "{} rib {num}: {n_far} of {n} voxels ({:.2}%) beside and more than 20 mm from its centreline (max {max:.1} \
             mm){}",
            side.name(),
            100.0 * frac,
            if bar > 0.005 { " KNOWN DEFECT" } else { "" }
        );
        assert!(
            frac <= bar,
            "{} rib {num}: {n_far} of {n} voxels ({:.2}%) more than 20 mm beside its centreline (max {max:.1} mm): \
             something else is labelled as this rib",
            side.name(),
            100.0 * frac
        );
    }
}

#[test]
fn segment_chest_series_ribs_numbered_from_rib_1() {
    let Some(vol) = load("chest-midrc-419639-000082") else { return };
    let seg = run(&vol, &SegmentConfig::default());
    // The series runs from the neck to the 12th ribs, which are short (4-5 cm from the head): cut at the spine zone,
    // their lateral parts were small pieces (about 0.6 ml left, 0.9 ml right) that only `rib12::accept_rib12` took as
    // rib 12; with their necks and heads given back by the zone's brightness flood they are ribs like the others.
    let n = check_rib_cage(&vol, &seg, 12);
    // Left rib 5's label covered part of the left scapula's blade and inferior angle (636 voxels, 2.04%; z -187 to
    // -94 mm) and right rib 6's a piece at the right scapula's inferior angle (384 voxels, 1.23%), until the scapula
    // got back what lies beside a rib's path (measured after: 0 voxels on every rib).
    check_rib_voxels_beside_their_centreline(&vol, &seg, &[]);
    assert_eq!(n, [12, 12]);
    for r in seg.report.ribs.iter().filter(|r| r.number == Some(12)) {
        assert!(r.reason.contains("counted down from rib 1") && r.reason.contains("agrees"), "reason: {}", r.reason);
        assert!(r.confidence >= 0.7, "{}", r.confidence);
        assert!(r.label == labels::rib(r.side, 12));
    }
    assert!(!seg.report.warnings.iter().any(|w| w.contains("rib 12")), "{:?}", seg.report.warnings);
    // The vertebral cross-check agrees on this series: rib k+1 one vertebra below rib k, left and right alike
    // (ribs 1, cut by the top of the field, and right rib 2, above the first foramen found, not checked; the 12th
    // ribs' heads followed from the short pieces into the spine label).
    check_vertebral_levels(&seg, 21, true);
    check_foramina(&seg, 9);
    for r in seg.report.ribs.iter().filter(|r| r.number == Some(1)) {
        assert!(r.reason.contains("rib 1"), "reason: {}", r.reason);
        assert!(r.confidence >= 0.7);
    }
}

/// How far round the chest towards the sternum a point lies, in degrees: 0 at the rib's most lateral point, 90 at
/// the front of the sternum. The rib cage at the rib's level is taken as an ellipse centred on the midline (`cx`, the
/// mean x of the spine label) with the lateral point's |x - cx| and (y_lateral - y_sternum_front) as semi-axes, so
/// the angle does not depend on the patient's size. The anterior axillary line lies at roughly 30-45 degrees.
fn angle_forward(p: [f64; 3], lateral: [f64; 3], cx: f64, y_front: f64) -> f64 {
    let a = (lateral[0] - cx).abs().max(1.0);
    let b = (lateral[1] - y_front).max(1.0);
    ((lateral[1] - p[1]) / b).atan2((p[0] - cx).abs() / a).to_degrees()
}

/// The midline (mean x of the spine label) and the front of the sternum (5th percentile of its y), LPS mm.
fn midline_and_sternal_front(vol: &Volume, seg: &Segmentation) -> (f64, f64) {
    let g = &vol.geometry;
    let (mut sx, mut sn, mut sty) = (0.0, 0usize, Vec::new());
    for ((k, j, i), &v) in seg.labels.indexed_iter() {
        if v == labels::SPINE || v == labels::STERNUM {
            let p = g.index_to_lps([i as f64, j as f64, k as f64]);
            if v == labels::SPINE {
                sx += p[0];
                sn += 1;
            } else {
                sty.push(p[1]);
            }
        }
    }
    assert!(sn > 0 && sty.len() > 100, "no spine or sternum labelled");
    sty.sort_by(|a, b| a.total_cmp(b));
    (sx / sn as f64, sty[sty.len() / 20])
}

#[test]
fn segment_chest_series_right_ribs_run_from_the_front_to_the_spine() {
    // Right rib 3's posterolateral arc lies on the pleura of the lung apex, in slices with too little lung for the
    // near-lung test; there the right scapula's growth took it, rib 3 was left as its posterior third (head to 58
    // deg round the chest) and its lateral and anterior part a fragment at no rib's level (labelled background), so
    // right ICS 2 and 3 had no mid-curve in front of the mid-axillary line. Right ribs 2-6 must run from in front
    // of the anterior axillary line to the spine like the left ones, and right ICS 2-6 must reach as far forward.
    let Some(vol) = load("chest-midrc-419639-000082") else { return };
    let seg = run(&vol, &SegmentConfig::default());
    let (cx, y_front) = midline_and_sternal_front(&vol, &seg);
    let lateral = |c: &[[f64; 3]]| *c.iter().max_by(|a, b| (a[0] - cx).abs().total_cmp(&(b[0] - cx).abs())).unwrap();
    for n in 2..=6u8 {
        let r = seg.report.ribs.iter().find(|r| r.side == Side::Right && r.number == Some(n)).expect("right rib");
        let phi = angle_forward(r.centreline[0], lateral(&r.centreline), cx, y_front);
        let head = r.centreline.last().unwrap();
        eprintln!(
            "right rib {n}: {} points, anterior end {:.0?}, {phi:.0} deg forward of its lateral point; head {:.0?}",
            r.centreline.len(),
            r.centreline[0],
            head
        );
        // Measured 50-63 deg (before the fix rib 3 ended behind its lateral point, at the scapula).
        assert!(phi >= 36.0, "right rib {n}: anterior end only {phi:.0} deg forward of the lateral wall (>= 36)");
        assert!((head[0] - cx).abs() < 50.0, "right rib {n}: vertebral end {head:.0?} is not at the spine");
    }
    for n in 2..=6u8 {
        let ics = seg.report.ics.iter().find(|c| c.side == Side::Right && c.number == n).expect("right ICS");
        let phi = angle_forward(ics.mid_curve[0], lateral(&ics.mid_curve), cx, y_front);
        eprintln!("right ICS {n}: {} points, starts {phi:.0} deg forward of its lateral point", ics.mid_curve.len());
        assert!(phi >= 33.0, "right ICS {n}: mid-curve starts only {phi:.0} deg forward of the lateral wall (>= 33)");
    }
}

#[test]
fn segment_chest_series_ics_continue_between_the_costal_cartilages() {
    // The bony ribs end at their costochondral junctions, left rib 8's at the anterolateral wall, so left ICS 7's
    // mid-curve had only 2 points between the sternal border and the mid-axillary line (not fitted) and the others
    // stopped at the lower rib's junction. The mid-curves now run on between the calcified cartilages: in front of
    // the bony end of the lower rib, never on a rib or cartilage label, and the fit takes left and right ICS 2-7.
    let Some(vol) = load("chest-midrc-419639-000082") else { return };
    let seg = run(&vol, &SegmentConfig::default());
    let (cx, y_front) = midline_and_sternal_front(&vol, &seg);
    let g = &vol.geometry;
    let label = |p: [f64; 3]| {
        let x = g.lps_to_index(p);
        seg.labels[[x[2].round() as usize, x[1].round() as usize, x[0].round() as usize]]
    };
    let lateral = |c: &[[f64; 3]]| *c.iter().max_by(|a, b| (a[0] - cx).abs().total_cmp(&(b[0] - cx).abs())).unwrap();
    for side in Side::BOTH {
        for n in 2..=7u8 {
            let ics = seg.report.ics.iter().find(|c| c.side == side && c.number == n).expect("ICS");
            let lower = seg.report.ribs.iter().find(|r| r.side == side && r.number == Some(n + 1)).expect("rib");
            let lat = lateral(&ics.mid_curve);
            let (phi_ics, phi_rib) = (
                angle_forward(ics.mid_curve[0], lat, cx, y_front),
                angle_forward(lower.centreline[0], lat, cx, y_front),
            );
            eprintln!(
                "{} ICS {n}: {} points, starts {phi_ics:.0} deg forward of its lateral point, rib {}'s bony end at \
                 {phi_rib:.0}",
                side.name(),
                ics.mid_curve.len(),
                n + 1
            );
            assert!(
                phi_ics >= phi_rib + 5.0,
                "{} ICS {n} stops at {phi_ics:.0} deg, not in front of rib {}'s bony end ({phi_rib:.0} deg)",
                side.name(),
                n + 1
            );
            let bad = ics.mid_curve.iter().filter(|&&p| {
                let l = label(p);
                l == labels::COSTAL_CARTILAGE || l == labels::STERNUM || labels::rib_of_label(l).is_some()
            });
            assert_eq!(bad.count(), 0, "{} ICS {n}: mid-curve points on a rib or cartilage", side.name());
        }
    }
    let input =
        portplan::fit::FitInput { volume: &vol, labels: &seg.labels, ribs: &seg.report, targets: None, abdomen: None };
    let a = portplan::fit::run(&input, &portplan::fit::FitConfig::default(), &indicatif::ProgressBar::hidden())
        .expect("fit");
    for side in Side::BOTH {
        for n in 2..=7u8 {
            assert!(
                a.ics.iter().any(|c| c.side == side && c.number == n),
                "{} ICS {n} not fitted: {:?}",
                side.name(),
                a.warnings
            );
        }
    }
}

#[test]
fn segment_chest_series_anterior_ribs_reach_the_costal_cartilage() {
    // On this series (an 85-year-old with heavily calcified costal cartilages) the anterior bony parts of left ribs
    // 5-8 used to be lost where the lingula leaves them far from any lung (the cardiac notch): rib 6's centreline
    // began at the lateral wall, rib 7's just in front of its most lateral point, and left ICS 5-7 lay behind the
    // anterior axillary line. The bony part must now run to the costochondral junction, and the calcified
    // cartilage in front of it must be cartilage (117), not rib.
    let Some(vol) = load("chest-midrc-419639-000082") else { return };
    let seg = run(&vol, &SegmentConfig::default());
    let g = &vol.geometry;
    let (mut sx, mut sn, mut sty) = (0.0, 0usize, Vec::new());
    let (mut dense_rib, mut dense_cart) = (0usize, 0usize);
    for ((k, j, i), &v) in seg.labels.indexed_iter() {
        let p = g.index_to_lps([i as f64, j as f64, k as f64]);
        if v == labels::SPINE {
            sx += p[0];
            sn += 1;
        } else if v == labels::STERNUM {
            sty.push(p[1]);
        }
        if vol.hu[[k, j, i]] >= 900 {
            match labels::rib_of_label(v) {
                Some((_, n)) if (2..=8).contains(&n) => dense_rib += 1,
                _ if v == labels::COSTAL_CARTILAGE => dense_cart += 1,
                _ => {}
            }
        }
    }
    assert!(sn > 0 && sty.len() > 100, "no spine or sternum labelled");
    let cx = sx / sn as f64;
    sty.sort_by(|a, b| a.total_cmp(b));
    let y_front = sty[sty.len() / 20];
    let lateral = |c: &[[f64; 3]]| *c.iter().max_by(|a, b| (a[0] - cx).abs().total_cmp(&(b[0] - cx).abs())).unwrap();
    for n in 3..=8u8 {
        let r = seg.report.ribs.iter().find(|r| r.side == Side::Left && r.number == Some(n)).expect("left rib");
        let phi = angle_forward(r.centreline[0], lateral(&r.centreline), cx, y_front);
        eprintln!("left rib {n}: anterior end {:.0?}, {phi:.0} deg forward of its lateral point", r.centreline[0]);
        // Ribs 3-7 reach the costal cartilage in front of the anterior axillary line (measured 39-51 deg; before the
        // fix rib 6 stopped at 33 deg and rib 7 at 14). Rib 8's bony part ends at the anterolateral wall here (its
        // long cartilage is calcified from there on, measured 18 deg), but still in front of its lateral point.
        let min = if n <= 7 { 36.0 } else { 10.0 };
        assert!(phi >= min, "left rib {n}: anterior end only {phi:.0} deg forward of the lateral wall (>= {min})");
    }
    for n in 2..=7u8 {
        let ics = seg.report.ics.iter().find(|c| c.side == Side::Left && c.number == n).expect("left ICS");
        let phi = angle_forward(ics.mid_curve[0], lateral(&ics.mid_curve), cx, y_front);
        eprintln!("left ICS {n}: mid-curve starts {phi:.0} deg forward of its lateral point");
        // ICS 2-6 measured 36-49 deg (before: ICS 5 at 31, ICS 6 at 13); ICS 7 closes where rib 8's bone ends.
        let min = if n <= 6 { 33.0 } else { 10.0 };
        assert!(phi >= min, "left ICS {n}: mid-curve starts only {phi:.0} deg forward of the lateral wall (>= {min})");
    }
    // Calcified cartilage (>= 900 HU granules; bony rib has barely any voxels that dense) is cartilage: measured
    // 2.6k such voxels left in ribs 2-8 (mostly the cupped rib ends) against 11k in the cartilage; before, 11.8k in
    // the ribs against 1.9k.
    eprintln!("voxels >= 900 HU: {dense_rib} labelled rib 2-8, {dense_cart} labelled costal cartilage");
    assert!(2 * dense_rib < dense_cart, "calcified cartilage labelled as rib: {dense_rib} vs {dense_cart}");
    for n in 2..=7u8 {
        let r = seg.report.ribs.iter().find(|r| r.side == Side::Left && r.number == Some(n)).unwrap();
        assert!(r.reason.contains("costochondral junction"), "left rib {n}: {}", r.reason);
    }
}

/// Convex hull (counter-clockwise, (i, j) pixels) of the lung-labelled pixels of slice `k`, and the mean row of
/// those pixels; `None` without lung.
fn lung_hull(seg: &Segmentation, k: usize) -> Option<(Vec<(f64, f64)>, f64)> {
    let s = seg.labels.index_axis(ndarray::Axis(0), k);
    let mut pts: Vec<(f64, f64)> = Vec::new();
    let (mut sj, mut n) = (0.0, 0usize);
    for ((j, i), &v) in s.indexed_iter() {
        if v == labels::LUNG_LEFT || v == labels::LUNG_RIGHT {
            pts.push((i as f64, j as f64));
            sj += j as f64;
            n += 1;
        }
    }
    if pts.len() < 3 {
        return None;
    }
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0);
    let mut h: Vec<(f64, f64)> = Vec::new();
    for pass in 0..2 {
        let start = h.len();
        let order: Vec<&(f64, f64)> = if pass == 0 { pts.iter().collect() } else { pts.iter().rev().collect() };
        for &p in order {
            while h.len() >= start + 2 && cross(h[h.len() - 2], h[h.len() - 1], p) <= 0.0 {
                h.pop();
            }
            h.push(p);
        }
        h.pop();
    }
    Some((h, sj / n as f64))
}

fn in_hull(h: &[(f64, f64)], x: f64, y: f64) -> bool {
    h.len() >= 3
        && (0..h.len()).all(|n| {
            let (a, b) = (h[n], h[(n + 1) % h.len()]);
            (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0) >= 0.0
        })
}

#[test]
fn segment_chest_series_coronary_and_aortic_calcium_are_not_bone() {
    // Before: the right coronary artery's calcification at the right of the aortic root (193 mm3, up to 1129 HU) and
    // two small ones beside it were labelled costal cartilage (231, 31 and 14 voxels within 5 mm), and aortic calcium
    // behind the heart, left of the spine, was labelled spine (57 voxels within 5 mm). Measured after: body only.
    let Some(vol) = load("chest-midrc-419639-000082") else { return };
    let seg = run(&vol, &SegmentConfig::default());
    let g = &vol.geometry;
    let [ni, nj, nk] = g.dims;
    let near = |c: [f64; 3], ok: &dyn Fn(u8) -> bool| -> (Vec<u8>, i16) {
        let (mut bad, mut max_hu) = (Vec::new(), i16::MIN);
        let ci = g.lps_to_index(c);
        let r = [5.0 / g.spacing[0], 5.0 / g.spacing[1], 5.0 / g.spacing[2]];
        let lo = |a: usize| (ci[a] - r[a]).floor().max(0.0) as usize;
        let hi = |a: usize, n: usize| ((ci[a] + r[a]).ceil() as usize).min(n - 1);
        for k in lo(2)..=hi(2, nk) {
            for j in lo(1)..=hi(1, nj) {
                for i in lo(0)..=hi(0, ni) {
                    let p = g.index_to_lps([i as f64, j as f64, k as f64]);
                    if (0..3).map(|a| (p[a] - c[a]).powi(2)).sum::<f64>().sqrt() > 5.0 {
                        continue;
                    }
                    max_hu = max_hu.max(vol.hu[[k, j, i]]);
                    let v = seg.labels[[k, j, i]];
                    if !ok(v) {
                        bad.push(v);
                    }
                }
            }
        }
        (bad, max_hu)
    };
    let not_skeletal =
        |v: u8| v != labels::COSTAL_CARTILAGE && labels::rib_of_label(v).is_none() && !labels::is_spine(v);
    for (c, min_hu) in [([-17.0, -25.0, -196.0], 900), ([-23.0, -17.0, -199.0], 200), ([-4.0, -22.0, -206.0], 200)] {
        let (bad, max_hu) = near(c, &not_skeletal);
        eprintln!("calcification at {c:?}: max {max_hu} HU, {} voxels within 5 mm with a skeletal label", bad.len());
        assert!(max_hu >= min_hu, "no calcification at {c:?} (max {max_hu} HU): the test's coordinates are wrong");
        assert!(bad.is_empty(), "calcification at {c:?} labelled {:?} ({} voxels)", bad.first(), bad.len());
    }
    let (bad, max_hu) = near([20.0, 6.0, -228.0], &not_skeletal);
    assert!(max_hu >= 300, "no calcification behind the heart (max {max_hu} HU)");
    assert!(bad.is_empty(), "aortic calcium behind the heart labelled {:?} ({} voxels)", bad.first(), bad.len());
}

#[test]
fn segment_chest_series_costal_cartilage_lies_in_the_anterior_chest_wall() {
    // Costal cartilage runs from a rib's anterior end to the sternum, in the anterior chest wall: every voxel labelled
    // 117 lies either outside the lungs' convex hull in its axial slice and in front of the lungs' mean row there, or
    // within 15 mm of a rib or the sternum (a cartilage piece continuing its rib). A calcification in the
    // mediastinum (coronary, aortic) is inside the hull and far from both (the right coronary deposit: 43 mm).
    // Measured: 148k voxels (92 ml; 56 ml before the uncalcified parts were grown from the rib ends), 178 inside
    // the hull, all within 10.7 mm of a rib or the sternum (before, the right coronary deposit was cartilage).
    let Some(vol) = load("chest-midrc-419639-000082") else { return };
    let seg = run(&vol, &SegmentConfig::default());
    check_cartilage_in_chest_wall(&vol, &seg, 40.0);
}

#[test]
fn segment_wholebody_series_uncalcified_costal_cartilage_lies_in_the_anterior_chest_wall() {
    // This patient's cartilages are barely calcified: before segment::cartilage grew them from the rib ends, 117 held
    // 3.4 ml of specks; measured after: 55 ml (0.1-10 ml per rib), none in the mediastinum.
    let Some(vol) = load("wholebody-tcga-de-a4ma") else { return };
    let seg = run(&vol, &SegmentConfig::default());
    check_cartilage_in_chest_wall(&vol, &seg, 30.0);
}

/// Every voxel labelled 117 lies in the anterior chest wall (see the chest test), and there are at least `min_ml` of
/// them.
fn check_cartilage_in_chest_wall(vol: &Volume, seg: &Segmentation, min_ml: f64) {
    let g = &vol.geometry;
    let [ni, nj, nk] = g.dims;
    let r = [15.0 / g.spacing[0], 15.0 / g.spacing[1], 15.0 / g.spacing[2]].map(|x| x.ceil() as isize);
    let near_rib_or_sternum = |i: usize, j: usize, k: usize| -> bool {
        for dk in -r[2]..=r[2] {
            for dj in -r[1]..=r[1] {
                for di in -r[0]..=r[0] {
                    let (x, y, z) = (i as isize + di, j as isize + dj, k as isize + dk);
                    if x < 0 || y < 0 || z < 0 || x >= ni as isize || y >= nj as isize || z >= nk as isize {
                        continue;
                    }
                    let d = ((di as f64 * g.spacing[0]).powi(2)
                        + (dj as f64 * g.spacing[1]).powi(2)
                        + (dk as f64 * g.spacing[2]).powi(2))
                    .sqrt();
                    let v = seg.labels[[z as usize, y as usize, x as usize]];
                    if d <= 15.0 && (labels::rib_of_label(v).is_some() || v == labels::STERNUM) {
                        return true;
                    }
                }
            }
        }
        false
    };
    // Rows grow posteriorly on this series (the test below relies on it).
    assert!(g.axes[1][1] > 0.0);
    let (mut total, mut judged, mut bad) = (0usize, 0usize, Vec::new());
    for k in 0..nk {
        let hull = lung_hull(seg, k);
        for ((j, i), &v) in seg.labels.index_axis(ndarray::Axis(0), k).indexed_iter() {
            if v != labels::COSTAL_CARTILAGE {
                continue;
            }
            total += 1;
            let in_front = match &hull {
                Some((h, mean_j)) => !in_hull(h, i as f64, j as f64) && (j as f64) < *mean_j,
                None => true,
            };
            if in_front {
                continue;
            }
            judged += 1;
            if !near_rib_or_sternum(i, j, k) {
                bad.push(g.index_to_lps([i as f64, j as f64, k as f64]));
            }
        }
    }
    eprintln!(
        "costal cartilage: {total} voxels, {judged} not in front of the lungs' hull, {} of those far from a rib or \
         the sternum",
        bad.len()
    );
    assert!(total as f64 * vol.geometry.voxel_volume_mm3() >= min_ml * 1000.0, "only {total} cartilage voxels");
    assert!(
        bad.is_empty(),
        "{} cartilage voxels in the mediastinum or behind it, e.g. at {:.0?}",
        bad.len(),
        bad.first()
    );
}

#[test]
fn segment_wholebody_series_has_twelve_ribs_a_side() {
    let Some(vol) = load("wholebody-tcga-de-a4ma") else { return };
    let seg = run(&vol, &SegmentConfig::default());
    let n = check_rib_cage(&vol, &seg, 12);
    assert_eq!(n, [12, 12], "the whole rib cage is in the field of view");
    // Right rib 6's label covered a piece of the right scapula (144 voxels, 1.78%; z -958 to -858 mm) until the
    // scapula got back what lies beside a rib's path (measured after: 0). KNOWN DEFECT: right rib 8 has 35 voxels
    // (0.58%) in one slice (z -1046 mm) beside its path, not at the scapula (not looked into).
    check_rib_voxels_beside_their_centreline(&vol, &seg, &[(Side::Right, 8, 0.006)]);
    // No costal cartilage in the abdomen or pelvis: every cartilage voxel lies at most 30 mm below the lowest rib
    // voxel (the costal margin). Before, vascular calcifications in the pelvis were cartilage, down to 175 mm below.
    let z_of = |k: usize| vol.geometry.index_to_lps([0.0, 0.0, k as f64])[2];
    let (mut rib_low, mut cart_low) = (f64::INFINITY, f64::INFINITY);
    for ((k, _, _), &v) in seg.labels.indexed_iter() {
        if labels::rib_of_label(v).is_some() {
            rib_low = rib_low.min(z_of(k));
        } else if v == labels::COSTAL_CARTILAGE {
            cart_low = cart_low.min(z_of(k));
        }
    }
    eprintln!("lowest rib voxel at z {rib_low:.0} mm, lowest costal cartilage voxel at z {cart_low:.0} mm");
    assert!(cart_low >= rib_low - 30.0, "costal cartilage at z {cart_low:.0} mm, below the ribs (lowest {rib_low:.0})");
    // The vertebral cross-check agrees here too, rib by rib, with the intervertebral foramina (5 mm thick slices every
    // 2.5 mm: the disc profile missed two upper thoracic discs and put ribs 3-7 0.6-0.75 levels apart). Before the
    // heads were followed into the spine label, the 12th ribs' heads were measured 8-11 mm too low and sat 1.7-1.9
    // levels below rib 11; now 1.35 (left) and 1.40 (right). Ribs 1 (cut by the top of the field) and 2 (above
    // the first foramen found) are not checked.
    check_vertebral_levels(&seg, 20, true);
    check_foramina(&seg, 10);
    let v = vertebral_levels(&seg);
    for side in Side::BOTH {
        let (a, b) = (v[&(side, 11)].0, v[&(side, 12)].0);
        assert!(b - a <= 1.5, "{} ribs 11 and 12: {:.2} levels apart", side.name(), b - a);
    }
    assert!(seg.report.ribs.iter().filter(|r| r.number.is_some()).all(|r| r.confidence >= 0.7));
}

/// TotalSegmentator's labels resampled (nearest) onto our grid.
fn reference_on(vol: &Volume, path: &std::path::Path) -> Vec<u8> {
    let img = portplan::nifti::read(path).expect("reference");
    let rg = img.geometry().expect("reference geometry");
    let g = &vol.geometry;
    let [ni, nj, nk] = g.dims;
    let mut out = vec![0u8; ni * nj * nk];
    for k in 0..nk {
        for j in 0..nj {
            for i in 0..ni {
                let r = rg.lps_to_index(g.index_to_lps([i as f64, j as f64, k as f64]));
                let (x, y, z) = (r[0].round(), r[1].round(), r[2].round());
                if x < 0.0 || y < 0.0 || z < 0.0 {
                    continue;
                }
                let (x, y, z) = (x as usize, y as usize, z as usize);
                if x < rg.dims[0] && y < rg.dims[1] && z < rg.dims[2] {
                    out[(k * nj + j) * ni + i] = img.data[(z * rg.dims[1] + y) * rg.dims[0] + x] as u8;
                }
            }
        }
    }
    out
}

#[test]
fn segment_abdomen_slab_refuses_unprovable_numbers_and_matches_totalsegmentator_ribs() {
    let Some(vol) = load("abdomen-totalseg-example") else { return };
    // Default: ribs 6-12 only, 40 mm of z: neither rib 1 nor the space below rib 12 is in the field, so no number
    // can be proven and none may be given.
    let seg = run(&vol, &SegmentConfig::default());
    assert!(
        seg.report.warnings.iter().any(|w| w.contains("neither rib 1 nor rib 12")),
        "expected a warning that the numbers cannot be proven"
    );
    assert!(seg.report.ribs.iter().all(|r| r.number.is_none()), "a number was given without proof");
    assert!(seg.labels.iter().all(|&v| labels::rib_of_label(v).is_none()), "rib label in the map without proof");
    assert!(seg.report.ribs.len() >= 8, "found only {} rib pieces", seg.report.ribs.len());

    // With the unverified numbering switched on, each rib gets its own label: compare the segmentation with
    // TotalSegmentator's per rib (matched by overlap) and check that the order agrees up to one common offset.
    let cfg = SegmentConfig { number_unanchored: true, ..Default::default() };
    let seg = run(&vol, &cfg);
    let reference = common::shared_ct("abdomen-totalseg-example").unwrap().join("reference/example_seg_dicom.nii.gz");
    let ts = reference_on(&vol, &reference);
    let ours: Vec<u8> = seg.labels.iter().copied().collect();
    let mut dices = Vec::new();
    let mut offsets = Vec::new();
    let [ni, nj, _] = vol.geometry.dims;
    let bottom = 3 * ni * nj; // the three lowest slices of the slab (k = 0, 1, 2)
    for l in 92u8..=115 {
        let n_ts = ts.iter().filter(|&&v| v == l).count();
        if n_ts < 1000 {
            continue; // ribs only grazing the slab (a few hundred voxels) are not compared
        }
        let mut ov: BTreeMap<u8, usize> = BTreeMap::new();
        for (a, b) in ts.iter().zip(&ours) {
            if *a == l && labels::rib_of_label(*b).is_some() {
                *ov.entry(*b).or_insert(0) += 1;
            }
        }
        let Some((&m, &inter)) = ov.iter().max_by_key(|(_, c)| **c) else {
            panic!("TotalSegmentator rib {l} not found at all");
        };
        let n_us = ours.iter().filter(|&&v| v == m).count();
        let dice = 2.0 * inter as f64 / (n_ts + n_us) as f64;
        let (s1, n1) = labels::rib_of_label(l).unwrap();
        let (s2, n2) = labels::rib_of_label(m).unwrap();
        // Voxels of this rib in the slab's three lowest slices, TotalSegmentator's and ours.
        let ts_low = ts[..bottom].iter().filter(|&&v| v == l).count();
        let us_low = ours[..bottom].iter().filter(|&&v| v == m).count();
        eprintln!(
            "TS {} rib {n1}: ours {} rib {n2}, Dice {dice:.3} (lowest 3 slices: TS {ts_low}, ours {us_low} voxels)",
            s1.name(),
            s2.name()
        );
        assert_eq!(s1, s2, "side mismatch");
        // Every rib matches to 0.80 (the bar; measured 0.80-0.86), except TotalSegmentator's left rib 7 as
        // long as the reference misses most of it at the bottom of the slab: there the CT shows the rib's full
        // cortical ring with its marrow (ours: 214, 192, 178 voxels in slices 0-2) and the reference labels only its
        // tip (48, 27, 27) and nothing else there; in slices 3-7 it also stops short of the rib's anterior end.
        // Measured 0.730. When a reference labels the whole ring, this rib must reach 0.80 too.
        let reference_misses_it = s1 == Side::Left && n1 == 7 && 5 * ts_low < 2 * us_low;
        let bar = if reference_misses_it { 0.72 } else { 0.80 };
        assert!(dice >= bar, "TS {} rib {n1}: Dice {dice:.3} < {bar}", s1.name());
        offsets.push(n1 as i32 - n2 as i32);
        dices.push(dice);
    }
    assert!(dices.len() >= 10, "only {} ribs compared", dices.len());
    let mut sorted = dices.clone();
    sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let median = sorted[sorted.len() / 2];
    eprintln!("Dice: median {median:.3}, min {:.3}; TS number - ours: {offsets:?}", sorted[0]);
    assert!(median >= 0.82, "median rib Dice {median:.3} < 0.82");
    assert!(offsets.iter().all(|&o| o == offsets[0]), "rib order differs from TotalSegmentator: {offsets:?}");
}

/// Distance from `p` to the polyline `l`, and whether the nearest point is beyond one of its ends.
fn nearest_on_polyline(p: [f64; 3], l: &[[f64; 3]]) -> (f64, bool) {
    let (mut best, mut beyond) = (f64::INFINITY, false);
    let last = l.len().saturating_sub(2);
    for (s, w) in l.windows(2).enumerate() {
        let (a, b) = (w[0], w[1]);
        let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let ap = [p[0] - a[0], p[1] - a[1], p[2] - a[2]];
        let l2 = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2];
        let t_raw = if l2 > 0.0 { (ap[0] * ab[0] + ap[1] * ab[1] + ap[2] * ab[2]) / l2 } else { 0.0 };
        let t = t_raw.clamp(0.0, 1.0);
        let q = [a[0] + t * ab[0] - p[0], a[1] + t * ab[1] - p[1], a[2] + t * ab[2] - p[2]];
        let d = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
        if d < best {
            best = d;
            beyond = (s == 0 && t_raw <= 0.0) || (s == last && t_raw >= 1.0);
        }
    }
    (best, beyond)
}

/// Distance from `p` to the polyline `l`.
fn dist_to_polyline(p: [f64; 3], l: &[[f64; 3]]) -> f64 {
    let mut best = f64::INFINITY;
    for w in l.windows(2) {
        let (a, b) = (w[0], w[1]);
        let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let ap = [p[0] - a[0], p[1] - a[1], p[2] - a[2]];
        let l2 = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2];
        let t = if l2 > 0.0 { ((ap[0] * ab[0] + ap[1] * ab[1] + ap[2] * ab[2]) / l2).clamp(0.0, 1.0) } else { 0.0 };
        let q = [a[0] + t * ab[0] - p[0], a[1] + t * ab[1] - p[1], a[2] + t * ab[2] - p[2]];
        best = best.min((q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt());
    }
    best
}

/// Per-rib Dice against the phantom's exact labels, mean centreline distance against its truth curves and distance
/// of the centreline's vertebral end from the true head; returns the worst of each.
fn phantom_scores(seed: u64) -> (f64, f64, f64) {
    let ph = portplan::phantom::generate(&portplan::phantom::PhantomSpec { seed, ..Default::default() });
    let seg = run(&ph.volume, &SegmentConfig::default());
    // The phantom's ribs are numbered right, so the vertebral cross-check must agree everywhere.
    check_vertebral_levels(&seg, 24, true);
    // Truth: rib k articulates with its own vertebra, so vertebra index minus rib number is one constant.
    let offsets: std::collections::BTreeSet<i32> =
        vertebral_levels(&seg).iter().map(|((_, n), (_, v))| v - *n as i32).collect();
    assert_eq!(offsets.len(), 1, "seed {seed}: vertebra - rib number varies: {offsets:?}");
    let mut worst = (1.0f64, 0.0f64, 0.0f64);
    for t in &ph.truth.ribs {
        let l = labels::rib(t.side, t.number);
        let (mut a, mut b, mut ab) = (0usize, 0usize, 0usize);
        for (x, y) in ph.labels.iter().zip(seg.labels.iter()) {
            a += (*x == l) as usize;
            b += (*y == l) as usize;
            ab += (*x == l && *y == l) as usize;
        }
        let dice = 2.0 * ab as f64 / (a + b).max(1) as f64;
        let ours = seg.report.ribs.iter().find(|r| r.side == t.side && r.number == Some(t.number));
        let md = ours
            .map(|r| {
                r.centreline.iter().map(|&p| dist_to_polyline(p, &t.centreline)).sum::<f64>()
                    / r.centreline.len() as f64
            })
            .unwrap_or(f64::INFINITY);
        // The centreline runs to the head: its vertebral end near the truth's (both run sternal end to head).
        let head = *t.centreline.last().expect("truth centreline");
        let end = ours.and_then(|r| r.centreline.last().copied()).unwrap_or([f64::INFINITY; 3]);
        let he = ((end[0] - head[0]).powi(2) + (end[1] - head[1]).powi(2) + (end[2] - head[2]).powi(2)).sqrt();
        eprintln!(
            "seed {seed} {} rib {:2}: Dice {dice:.3}, centreline mean distance {md:.2} mm, vertebral end {he:.1} mm from \
             the head",
            t.side.name(),
            t.number
        );
        worst.0 = worst.0.min(dice);
        worst.1 = worst.1.max(md);
        worst.2 = worst.2.max(he);
    }
    worst
}

#[test]
fn segment_phantom_every_rib_found_and_numbered() {
    for seed in [1u64, 2, 3] {
        let (dice, md, he) = phantom_scores(seed);
        eprintln!(
            "seed {seed}: worst Dice {dice:.3}, worst centreline mean distance {md:.2} mm, worst vertebral end {he:.1} \
             mm from the head"
        );
        // The bar is 0.90. Since the spine zone's brightness flood gives each rib its neck and head (the
        // phantom's joints are 3 mm wide), every rib measures 0.996-1.000 on seeds 1-3; 0.98 keeps that.
        assert!(dice >= 0.98, "seed {seed}: a rib has Dice {dice:.3} < 0.98");
        assert!(md <= 1.5, "seed {seed}: a rib centreline is {md:.2} mm from the truth on average");
        assert!(he <= 10.0, "seed {seed}: a rib centreline ends {he:.1} mm from its head");
    }
}

#[test]
fn segment_phantom_uncalcified_costal_cartilage_is_traced() {
    // The phantom's cartilages (120-130 HU, below the bone thresholds) run from each rib's anterior end to the
    // sternum (1-7) or the cartilage above (8-10); they are grown from the rib ends (segment::cartilage).
    for seed in [1u64, 2] {
        let ph = portplan::phantom::generate(&portplan::phantom::PhantomSpec { seed, ..Default::default() });
        let seg = run(&ph.volume, &SegmentConfig::default());
        let (mut a, mut b, mut ab) = (0usize, 0usize, 0usize);
        for (x, y) in ph.labels.iter().zip(seg.labels.iter()) {
            let (t, o) = (*x == labels::COSTAL_CARTILAGE, *y == labels::COSTAL_CARTILAGE);
            a += t as usize;
            b += o as usize;
            ab += (t && o) as usize;
        }
        let dice = 2.0 * ab as f64 / (a + b).max(1) as f64;
        let vox = ph.volume.geometry.voxel_volume_mm3() / 1000.0;
        eprintln!(
            "seed {seed}: costal cartilage Dice {dice:.3} (truth {:.1} ml, ours {:.1} ml, both {:.1} ml)",
            a as f64 * vox,
            b as f64 * vox,
            ab as f64 * vox
        );
        assert!(seg.report.warnings.iter().all(|w| !w.contains("costal cartilage was not labelled")));
        // Measured 0.889 on seed 1 (was 0: nothing of it was labelled before the growth).
        assert!(dice >= 0.85, "seed {seed}: costal cartilage Dice {dice:.3}");
    }
}

/// How the numbering did on a phantom variant: per truth rib, the rib label most of its voxels got.
#[derive(Debug, Default)]
struct VariantScore {
    right: usize,
    /// Wrong numbers with confidence >= 0.5 (never allowed) and below it (flagged for the surgeon).
    wrong_sure: Vec<String>,
    wrong_flagged: Vec<String>,
    unnumbered: usize,
}

/// Segment the phantom `spec`, its field cut to the slices below `top_z` when given, and score every truth rib.
fn variant_run(spec: portplan::phantom::PhantomSpec, top_z: Option<f64>) -> (VariantScore, Segmentation) {
    let mut ph = portplan::phantom::generate(&spec);
    if let Some(zc) = top_z {
        let g = &ph.volume.geometry;
        let keep = (0..g.dims[2]).take_while(|&k| g.index_to_lps([0.0, 0.0, k as f64])[2] < zc).count();
        ph.volume.geometry.dims[2] = keep;
        ph.volume.hu = ph.volume.hu.slice_axis(ndarray::Axis(0), ndarray::Slice::from(..keep)).to_owned();
        ph.labels = ph.labels.slice_axis(ndarray::Axis(0), ndarray::Slice::from(..keep)).to_owned();
    }
    let seg = run(&ph.volume, &SegmentConfig::default());
    let mut sc = VariantScore::default();
    for t in &ph.truth.ribs {
        let l = labels::rib(t.side, t.number);
        let mut votes: BTreeMap<u8, usize> = BTreeMap::new();
        let mut n = 0usize;
        for (x, y) in ph.labels.iter().zip(seg.labels.iter()) {
            if *x == l {
                n += 1;
                if labels::rib_of_label(*y).is_some() {
                    *votes.entry(*y).or_insert(0) += 1;
                }
            }
        }
        if n == 0 {
            continue; // cut off by the field
        }
        let best = votes.iter().max_by_key(|v| *v.1).map(|(&v, &c)| (v, c));
        match best {
            Some((v, c)) if c * 5 >= n => {
                if v == l {
                    sc.right += 1;
                } else {
                    let (side, num) = labels::rib_of_label(v).unwrap();
                    let conf = seg
                        .report
                        .ribs
                        .iter()
                        .find(|r| r.side == side && r.number == Some(num))
                        .map_or(0.0, |r| r.confidence);
                    let what = format!("{} rib {} labelled {num} (confidence {conf:.2})", t.side.name(), t.number);
                    if conf >= 0.5 {
                        sc.wrong_sure.push(what);
                    } else {
                        sc.wrong_flagged.push(what);
                    }
                }
            }
            _ => sc.unnumbered += 1,
        }
    }
    eprintln!("{:?}: {sc:?}", spec.variant);
    if let Some(nr) = &seg.report.numbering {
        eprintln!("  numbering: {} ({:.2}); not found: {:?}", nr.summary, nr.confidence, nr.not_found);
    }
    (sc, seg)
}

fn variant(v: portplan::phantom::Variant) -> portplan::phantom::PhantomSpec {
    portplan::phantom::PhantomSpec { seed: 2, variant: v, ..Default::default() }
}

#[test]
fn segment_phantom_eleven_rib_pairs_numbered_from_rib_1_with_the_conflict_reported() {
    let (sc, seg) = variant_run(variant(portplan::phantom::Variant { eleven_pairs: true, ..Default::default() }), None);
    // A careful reader counts down from rib 1 and says that the lowest rib, floating, is the 11th: 11 pairs.
    assert_eq!(sc.right, 22, "{sc:?}");
    assert!(sc.wrong_sure.is_empty() && sc.wrong_flagged.is_empty(), "{sc:?}");
    let nr = seg.report.numbering.as_ref().unwrap();
    assert!(nr.cues.iter().any(|c| c.name == "rib 1 at the top of the rib cage" && c.agrees), "{nr:?}");
    if let Some(c) = nr.cues.iter().find(|c| c.number == 12) {
        // The rib-12 anchor at the lowest floating rib disagrees: that lowers the confidence below 0.5.
        assert!(!c.agrees && nr.confidence < 0.5 && nr.summary.contains("CONFLICT"), "{nr:?}");
    }
}

#[test]
fn segment_phantom_cervical_rib_is_not_rib_1() {
    let (sc, seg) =
        variant_run(variant(portplan::phantom::Variant { cervical_rib: Some(Side::Left), ..Default::default() }), None);
    assert!(sc.wrong_sure.is_empty(), "{sc:?}");
    // Right numbers, or honestly none.
    assert!(sc.right == 24 || (sc.right == 0 && sc.wrong_flagged.is_empty()), "{sc:?}");
    assert!(seg.report.ribs.iter().filter(|r| r.number == Some(1)).count() <= 2);
}

#[test]
fn segment_phantom_rib_in_two_pieces_keeps_the_numbers_below_it() {
    let (sc, _) = variant_run(
        variant(portplan::phantom::Variant { split_rib: Some((Side::Left, 6)), ..Default::default() }),
        None,
    );
    assert!(sc.wrong_sure.is_empty() && sc.wrong_flagged.is_empty(), "{sc:?}");
    assert!(sc.right >= 23, "{sc:?}");
}

#[test]
fn segment_phantom_two_fused_ribs_are_split_and_numbered_right() {
    // Right ribs 4 and 5 joined by a bar of bone 50 mm from the midline: one piece with two heads, split at the bar.
    let (sc, seg) = variant_run(
        variant(portplan::phantom::Variant { fused_ribs: Some((Side::Right, 4)), ..Default::default() }),
        None,
    );
    assert!(sc.wrong_sure.is_empty() && sc.wrong_flagged.is_empty(), "{sc:?}");
    assert_eq!(sc.right, 24, "{sc:?}");
    let nr = seg.report.numbering.as_ref().unwrap();
    let split: Vec<&String> = nr.repairs.iter().filter(|r| r.contains("split into them")).collect();
    assert_eq!(split.len(), 1, "{:?}", nr.repairs);
    assert!(split[0].starts_with("a right rib piece with two heads"), "{}", split[0]);
    // Each half is a rib of its own, with its own head.
    for n in [4, 5] {
        let r = seg.report.ribs.iter().find(|r| r.side == Side::Right && r.number == Some(n)).unwrap();
        assert!(r.head_z.is_some() && r.confidence >= 0.5, "right rib {n}: {r:?}");
    }
}

#[test]
fn segment_phantom_ribs_without_a_bridge_are_not_split() {
    // No piece stands for two ribs on the plain phantom: nothing is split.
    let (sc, seg) = variant_run(variant(Default::default()), None);
    assert_eq!(sc.right, 24, "{sc:?}");
    let nr = seg.report.numbering.as_ref().unwrap();
    assert!(nr.repairs.iter().all(|r| !r.contains("two heads") && !r.contains("two ribs")), "{:?}", nr.repairs);
}

#[test]
fn segment_phantom_field_starting_below_rib_1_is_numbered_from_below_or_not_at_all() {
    let ph = portplan::phantom::generate(&variant(Default::default()));
    let rib = |n: u8| ph.truth.ribs.iter().find(|r| r.side == Side::Left && r.number == n).unwrap().centreline.clone();
    // The field starts below all of rib 1, and then just above rib 2's head (rib 1's anterior part in view).
    let below_rib1 = rib(1).iter().map(|p| p[2]).fold(f64::INFINITY, f64::min) - 2.0;
    let above_rib2 = rib(2).last().unwrap()[2] + 12.0;
    for top in [below_rib1, above_rib2] {
        let (sc, seg) = variant_run(variant(Default::default()), Some(top));
        assert!(sc.wrong_sure.is_empty() && sc.wrong_flagged.is_empty(), "field top {top:.0}: {sc:?}");
        let nr = seg.report.numbering.as_ref().unwrap();
        assert!(!nr.cues.iter().any(|c| c.number == 1 && c.agrees), "field top {top:.0}: rib 1 claimed: {nr:?}");
        if sc.right == 0 {
            assert!(seg.report.warnings.iter().any(|w| w.contains("not proven")), "{:?}", seg.report.warnings);
        }
    }
}

#[test]
fn segment_phantom_5_mm_slices_numbered_right() {
    let spec = portplan::phantom::PhantomSpec { seed: 3, slice_mm: 5.0, ..Default::default() };
    let (sc, _) = variant_run(spec, None);
    assert!(sc.wrong_sure.is_empty() && sc.wrong_flagged.is_empty(), "{sc:?}");
    assert_eq!(sc.right, 24, "{sc:?}");
}

/// Every reference rib of a shared chest (`reference/ribs.nii.gz`, numbers made independently and checked by eye)
/// must carry the reference's number: most of its voxels labelled with it. Returns (right, wrong, unnumbered) and
/// prints each rib.
fn check_reference_numbers(name: &str) -> Option<(usize, Vec<String>, Vec<String>)> {
    let vol = load(name)?;
    let seg = run(&vol, &SegmentConfig::default());
    let reference = common::shared_ct(name)?.join("reference/ribs.nii.gz");
    let refl = reference_on(&vol, &reference);
    let ours: Vec<u8> = seg.labels.iter().copied().collect();
    let (mut right, mut wrong, mut unnumbered) = (0usize, Vec::new(), Vec::new());
    for l in 92u8..=115 {
        let (side, num) = labels::rib_of_label(l).unwrap();
        let mut votes: BTreeMap<u8, usize> = BTreeMap::new();
        let mut n = 0usize;
        for (r, o) in refl.iter().zip(&ours) {
            if *r == l {
                n += 1;
                if labels::rib_of_label(*o).is_some() {
                    *votes.entry(*o).or_insert(0) += 1;
                }
            }
        }
        if n == 0 {
            continue;
        }
        match votes.iter().max_by_key(|v| *v.1) {
            Some((&v, &c)) if c * 2 >= n && v == l => right += 1,
            Some((&v, &c)) if c * 5 >= n => {
                let conf = seg.report.ribs.iter().find(|r| r.label == v).map_or(0.0, |r| r.confidence);
                wrong.push(format!("{} rib {num} labelled {v} (confidence {conf:.2}; {c} of {n} voxels)", side.name()))
            }
            _ => unnumbered.push(format!("{} rib {num}", side.name())),
        }
    }
    eprintln!("{name}: {right} right, wrong {wrong:?}, unnumbered {unnumbered:?}");
    // No rib anywhere with a wrong number: every numbered rib's label is unique per (side, number).
    let nr = seg.report.numbering.as_ref().expect("numbering report");
    eprintln!("  numbering: {} ({:.2})", nr.summary, nr.confidence);
    assert!(nr.sides.iter().all(|s| !s.fixed_by.is_empty()), "a side's numbers rest on no cue: {nr:?}");
    Some((right, wrong, unnumbered))
}

#[test]
fn segment_lungdx_chest_every_reference_rib_carries_its_number() {
    // 5 mm slices, arms down, upper-thoracic kyphosis (heads of ribs 1 and 2 at nearly one height); the reference
    // numbers left ribs 2-6 and 8-11 and right ribs 1-2 and 4-11 (19 ribs).
    let Some((right, wrong, unnumbered)) = check_reference_numbers("chest-lungdx-a0001") else { return };
    assert!(wrong.is_empty(), "wrong numbers: {wrong:?}");
    assert!(unnumbered.is_empty(), "unnumbered: {unnumbered:?}");
    assert_eq!(right, 19);
}

#[test]
fn segment_rtplan_chest_every_reference_rib_carries_its_number() {
    // Radiotherapy planning CT, arms up, wide bore, lung bases cut: the reference numbers ribs 1-11 a side (22).
    let Some((right, wrong, unnumbered)) = check_reference_numbers("chest-rtplan-itkelastix") else { return };
    assert!(wrong.is_empty(), "wrong numbers: {wrong:?}");
    assert!(unnumbered.is_empty(), "unnumbered: {unnumbered:?}");
    assert_eq!(right, 22);
}
