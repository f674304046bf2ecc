//! The quick-look picture: coronal (seen from the front, patient right on the left) and sagittal (anterior on the
//! left) maximum-intensity projections of the bone, each rib coloured by its number (the same colour on both sides,
//! so a left/right mismatch shows as two colours at one level), rib names written beside them, ICS mid-curves drawn,
//! the vertebral levels of the numbering cross-check as ticks at the sagittal panel's posterior edge with each rib
//! head measured against them as a dot in its rib's colour (rib k's dots one tick below rib k-1's), and the warnings
//! printed at the top.
//!
//! Deliberately not done: 3D rendering or per-slice overlays.

use ndarray::Array3;
use plotters::prelude::*;
use rayon::prelude::*;

use super::RibsReport;
use crate::labels;
use crate::volume::{Vec3, Volume};

const PALETTE: [[u8; 3]; 12] = [
    [230, 25, 75],
    [60, 180, 75],
    [255, 225, 25],
    [0, 130, 200],
    [245, 130, 48],
    [145, 30, 180],
    [70, 240, 240],
    [240, 50, 230],
    [210, 245, 60],
    [250, 190, 212],
    [0, 128, 128],
    [170, 110, 40],
];

fn colour_of(label: u8) -> Option<[u8; 3]> {
    if let Some((_, n)) = labels::rib_of_label(label) {
        return Some(PALETTE[(n - 1) as usize]);
    }
    match label {
        labels::STERNUM => Some([200, 200, 255]),
        labels::COSTAL_CARTILAGE => Some([150, 255, 150]),
        labels::CLAVICLE_LEFT | labels::CLAVICLE_RIGHT => Some([120, 120, 255]),
        labels::SCAPULA_LEFT | labels::SCAPULA_RIGHT => Some([255, 150, 80]),
        _ => None,
    }
}

fn is_bone(l: u8) -> bool {
    labels::rib_of_label(l).is_some()
        || labels::is_spine(l)
        || matches!(
            l,
            labels::STERNUM
                | labels::COSTAL_CARTILAGE
                | labels::CLAVICLE_LEFT
                | labels::CLAVICLE_RIGHT
                | labels::SCAPULA_LEFT
                | labels::SCAPULA_RIGHT
                | labels::OTHER_BONE
        )
}

/// Render the QC picture (>= 1200 px wide).
pub fn render(vol: &Volume, lab: &Array3<u8>, rep: &RibsReport) -> image::RgbImage {
    let g = &vol.geometry;
    let (nk, nj, ni) = lab.dim();
    let hu = &vol.hu;
    let (sx, sy, sz) = (g.axes[0][0] >= 0.0, g.axes[1][1] >= 0.0, g.axes[2][2] >= 0.0);
    // Projections in index space: coronal [k][i] over j, sagittal [k][j] over i, both from one pass over each slice
    // (rows j in order, and i in order within a row: each projection meets its voxels in ascending order, so that the
    // first of equally bright voxels wins in both).
    let (lab_c, hu_c) = (lab.as_standard_layout(), hu.as_standard_layout());
    let (ls, hs) = (lab_c.as_slice().unwrap_or(&[]), hu_c.as_slice().unwrap_or(&[]));
    // Per label: bone at all, and rib (ribs win over other bone at equal depth so that they stay visible in front of
    // the spine).
    let kind: Vec<(bool, bool)> = (0..=255u8).map(|l| (is_bone(l), labels::rib_of_label(l).is_some())).collect();
    let colour = |best: i16, bl: u8| {
        let gray = if best == i16::MIN { 0.0 } else { ((best as f64 - 100.0) / 1200.0).clamp(0.15, 1.0) * 255.0 };
        match colour_of(bl) {
            Some(c) => [
                (c[0] as f64 * 0.75 + gray * 0.25) as u8,
                (c[1] as f64 * 0.75 + gray * 0.25) as u8,
                (c[2] as f64 * 0.75 + gray * 0.25) as u8,
            ],
            None => [gray as u8; 3],
        }
    };
    let n = ni * nj;
    // Per slice: the coronal row (one pixel per column i) and the sagittal row (one per row j).
    type Rows = (Vec<[u8; 3]>, Vec<[u8; 3]>);
    let rows: Vec<Rows> = (0..nk)
        .into_par_iter()
        .map(|k| {
            let (mut cb, mut sb) = (vec![(i16::MIN, 0u8); ni], vec![(i16::MIN, 0u8); nj]);
            if ls.len() == nk * n && hs.len() == nk * n {
                for j in 0..nj {
                    let (lr, hr) =
                        (&ls[k * n + j * ni..k * n + (j + 1) * ni], &hs[k * n + j * ni..k * n + (j + 1) * ni]);
                    for i in 0..ni {
                        let l = lr[i];
                        let (bone, rib) = kind[l as usize];
                        if bone {
                            let h = if rib { hr[i].saturating_add(300) } else { hr[i] };
                            if h > cb[i].0 {
                                cb[i] = (h, l);
                            }
                            if h > sb[j].0 {
                                sb[j] = (h, l);
                            }
                        }
                    }
                }
            }
            (cb.iter().map(|b| colour(b.0, b.1)).collect(), sb.iter().map(|b| colour(b.0, b.1)).collect())
        })
        .collect();
    let (wc, ws) = (ni, nj);
    let cor: Vec<[u8; 3]> = rows.iter().flat_map(|r| r.0.iter().copied()).collect();
    let sag: Vec<[u8; 3]> = rows.iter().flat_map(|r| r.1.iter().copied()).collect();
    let wmm_c = ni as f64 * g.spacing[0];
    let wmm_s = nj as f64 * g.spacing[1];
    let hmm = nk as f64 * g.spacing[2];
    let scale = (1400.0 / (wmm_c + wmm_s)).max(1.0);
    let header = 30 + 18 * rep.warnings.len().min(8) as u32;
    let (pw_c, pw_s, ph) = ((wmm_c * scale) as u32, (wmm_s * scale) as u32, (hmm * scale) as u32);
    let (w, h) = (pw_c + pw_s + 10, ph + header);
    let mut img = image::RgbImage::new(w.max(1200), h);
    // Panel pixel -> index.
    for y in 0..ph {
        let kf = (y as f64 / scale / g.spacing[2]) as usize;
        let k = if sz { nk - 1 - kf.min(nk - 1) } else { kf.min(nk - 1) };
        for x in 0..pw_c {
            let a = ((x as f64 / scale / g.spacing[0]) as usize).min(ni - 1);
            // Radiological view: patient right (low x in LPS) on the left.
            let i = if sx { a } else { ni - 1 - a };
            img.put_pixel(x, y + header, image::Rgb(cor[k * wc + i]));
        }
        for x in 0..pw_s {
            let a = ((x as f64 / scale / g.spacing[1]) as usize).min(nj - 1);
            // Anterior (low y) on the left.
            let j = if sy { a } else { nj - 1 - a };
            img.put_pixel(pw_c + 10 + x, y + header, image::Rgb(sag[k * ws + j]));
        }
    }
    // LPS -> pixel in each panel.
    let to_px = |p: Vec3, coronal: bool| -> (i32, i32) {
        let idx = g.lps_to_index(p);
        let kf = if sz { (nk - 1) as f64 - idx[2] } else { idx[2] };
        let y = kf * g.spacing[2] * scale + header as f64;
        let x = if coronal {
            let a = if sx { idx[0] } else { (ni - 1) as f64 - idx[0] };
            a * g.spacing[0] * scale
        } else {
            let a = if sy { idx[1] } else { (nj - 1) as f64 - idx[1] };
            pw_c as f64 + 10.0 + a * g.spacing[1] * scale
        };
        (x as i32, y as i32)
    };
    let line = |img: &mut image::RgbImage, a: (i32, i32), b: (i32, i32), c: [u8; 3]| {
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs())).max(1);
        for t in 0..=n {
            let x = a.0 + (b.0 - a.0) * t / n;
            let y = a.1 + (b.1 - a.1) * t / n;
            if x >= 0 && y >= header as i32 && (x as u32) < img.width() && (y as u32) < img.height() {
                img.put_pixel(x as u32, y as u32, image::Rgb(c));
            }
        }
    };
    for s in &rep.ics {
        for coronal in [true, false] {
            for wv in s.mid_curve.windows(2) {
                line(&mut img, to_px(wv[0], coronal), to_px(wv[1], coronal), [255, 255, 255]);
            }
        }
    }
    // The vertebral levels of the cross-check, as ticks beside the sagittal panel's posterior edge (green: seen; grey:
    // inferred), and each rib head measured against them as a dot in its rib's colour on the tick column.
    if let Some(lv) = &rep.vertebral_levels {
        let x1 = (pw_c + 10 + pw_s) as i32 - 4;
        for (z, inferred) in lv.z.iter().zip(&lv.inferred) {
            let y = to_px([0.0, 0.0, *z], false).1;
            let c = if *inferred { [150, 150, 150] } else { [80, 255, 80] };
            line(&mut img, (x1 - 26, y), (x1, y), c);
        }
        for r in &rep.ribs {
            let (Some(num), Some(z)) = (r.number, r.head_z) else { continue };
            let y = to_px([0.0, 0.0, z], false).1;
            let x = x1 - if r.side == labels::Side::Left { 8 } else { 18 };
            let c = PALETTE[(num - 1) as usize];
            for d in -2..=2 {
                line(&mut img, (x - 2, y + d), (x + 2, y + d), c);
            }
        }
    }
    let (w, h) = img.dimensions();
    let mut buf = img.into_raw();
    {
        crate::render::ensure_fonts();
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let title = TextStyle::from(("sans-serif", 18).into_font()).color(&WHITE);
        let warn = TextStyle::from(("sans-serif", 15).into_font()).color(&RGBColor(255, 200, 80));
        let nrib = rep.ribs.iter().filter(|r| r.number.is_some()).count();
        let _ = root.draw_text(
            &format!(
                "portplan segment QC: {nrib} numbered ribs, {} ICS. Left: coronal MIP (patient right on the left); right: sagittal MIP (anterior on the left){}",
                rep.ics.len(),
                rep.vertebral_levels
                    .as_ref()
                    .map(|l| format!("; ticks at right: {}, dots: rib heads", l.marker))
                    .unwrap_or_default()
            ),
            &title,
            (6, 4),
        );
        for (n, wtext) in rep.warnings.iter().take(8).enumerate() {
            let _ = root.draw_text(&format!("! {wtext}"), &warn, (6, 26 + 18 * n as i32));
        }
        for r in &rep.ribs {
            let Some(num) = r.number else { continue };
            if r.centreline.is_empty() {
                continue;
            }
            let c = PALETTE[(num - 1) as usize];
            let rgb = RGBColor(c[0], c[1], c[2]);
            let st = TextStyle::from(("sans-serif", 16).into_font()).color(&rgb);
            let name = format!("{}{}", if r.side == labels::Side::Left { "L" } else { "R" }, num);
            // Coronal: the most lateral point, written outside the rib.
            let lat = r
                .centreline
                .iter()
                .max_by(|a, b| (a[0] * r.side.sign()).partial_cmp(&(b[0] * r.side.sign())).unwrap())
                .unwrap();
            let (x, y) = to_px(*lat, true);
            let dxo = if (r.side == labels::Side::Left) == sx { 6 } else { -30 };
            let _ = root.draw_text(&name, &st, (x + dxo, y - 8));
            // Sagittal: at the vertebral end, left names behind, right names in front of it.
            let post = r.centreline.last().unwrap();
            let (x, y) = to_px(*post, false);
            let off = if r.side == labels::Side::Left { 8 } else { -34 };
            let _ = root.draw_text(&name, &st, (x + off, y - 8));
        }
        let _ = root.present();
    }
    image::RgbImage::from_raw(w, h, buf).expect("buffer size")
}
