//! The quick-look picture: coronal (seen from the front, patient right on the left) and sagittal (anterior on the
//! left) maximum-intensity projections of the bone, each rib coloured by its number (the same colour on both sides,
//! so a left/right mismatch shows as two colours at one level), rib names written beside them, ICS mid-curves drawn,
//! the vertebral levels of the numbering cross-check as ticks at the sagittal panel's posterior edge with each rib
//! head measured against them as a dot in its rib's colour (rib k's dots one tick below rib k-1's), and the warnings
//! printed at the top.
//!
//! The projections, the palette and the drawing are [`crate::render`]'s; this module chooses what is shown and
//! where the labels go. Deliberately not done: 3D rendering or per-slice overlays.

use image::{Rgb, RgbImage};
use ndarray::Array3;

use super::RibsReport;
use crate::labels;
use crate::render::{self, Projector, ViewKind};
use crate::volume::{Vec3, Volume};

/// HU window of the projections (bone).
const WINDOW_HU: (f64, f64) = (100.0, 1300.0);
/// HU added to rib voxels in the projections, so that a rib stays visible in front of the spine.
const RIB_BOOST_HU: i16 = 300;
/// Width of both panels together, px (the picture is at least 1200 px wide, at most 1 px per mm).
const PANELS_WIDTH_PX: f64 = 1400.0;
const GAP_PX: u32 = 10;
const WARNING_LINES: usize = 8;

/// Rib k's colour: the report's palette entry k - 1, the same on both sides.
fn rib_colour(number: u8) -> [u8; 3] {
    render::palette(number as usize - 1)
}

fn colour_of(label: u8) -> Option<[u8; 3]> {
    if let Some((_, n)) = labels::rib_of_label(label) {
        return Some(rib_colour(n));
    }
    match label {
        labels::STERNUM => Some([200, 200, 255]),
        labels::COSTAL_CARTILAGE => Some([150, 255, 150]),
        labels::CLAVICLE_LEFT | labels::CLAVICLE_RIGHT => Some([120, 120, 255]),
        labels::SCAPULA_LEFT | labels::SCAPULA_RIGHT => Some([255, 150, 80]),
        _ => None,
    }
}

/// The HU boost of a label's voxels in the projections, `None` for labels that are not bone.
fn boost(l: u8) -> Option<i16> {
    if labels::rib_of_label(l).is_some() {
        return Some(RIB_BOOST_HU);
    }
    let bone = labels::is_spine(l)
        || matches!(
            l,
            labels::STERNUM
                | labels::COSTAL_CARTILAGE
                | labels::CLAVICLE_LEFT
                | labels::CLAVICLE_RIGHT
                | labels::SCAPULA_LEFT
                | labels::SCAPULA_RIGHT
                | labels::OTHER_BONE
        );
    bone.then_some(0)
}

/// One panel: its projection and where it sits in the picture.
struct Panel {
    img: RgbImage,
    proj: Projector,
    x0: i32,
}

impl Panel {
    fn px(&self, p: Vec3, y0: i32) -> (i32, i32) {
        let (x, y) = self.proj.to_px(p);
        (x + self.x0, y + y0)
    }
}

/// Render the QC picture (>= 1200 px wide).
pub fn render(vol: &Volume, lab: &Array3<u8>, rep: &RibsReport) -> RgbImage {
    let g = &vol.geometry;
    let [ni, nj, _] = g.dims;
    let (wmm_c, wmm_s) = (ni as f64 * g.spacing[0], nj as f64 * g.spacing[1]);
    let px_mm = ((wmm_c + wmm_s) / PANELS_WIDTH_PX).min(1.0);
    let (lo, hi) = WINDOW_HU;
    let panel = |kind| render::label_mip(vol, lab, kind, px_mm, lo, hi, &boost, &colour_of);
    let header = 30 + 18 * rep.warnings.len().min(WARNING_LINES) as u32;
    let (Some((ci, cp)), Some((si, sp))) = (panel(ViewKind::Coronal), panel(ViewKind::Sagittal)) else {
        // The segment stage accepts only grids the projection can handle; a picture that says so, all the same.
        let mut img = RgbImage::new(1200, header + 40);
        render::draw(&mut img, |a| {
            render::label(a, "no projection: the grid is not axis-aligned", (6, 4), 18, [255; 3])
        });
        return img;
    };
    let cor = Panel { x0: 0, img: ci, proj: cp };
    let sag = Panel { x0: (cor.img.width() + GAP_PX) as i32, img: si, proj: sp };
    let w = (sag.x0 as u32 + sag.img.width()).max(1200);
    let h = header + cor.img.height().max(sag.img.height());
    let mut img = RgbImage::from_pixel(w, h, Rgb([0, 0, 0]));
    for p in [&cor, &sag] {
        image::imageops::overlay(&mut img, &p.img, p.x0 as i64, header as i64);
    }
    let y0 = header as i32;
    let sag_right = sag.x0 + sag.img.width() as i32;
    render::draw(&mut img, |area| {
        for s in &rep.ics {
            for p in [&cor, &sag] {
                let pts: Vec<(i32, i32)> = s.mid_curve.iter().map(|q| p.px(*q, y0)).collect();
                render::polyline(area, &pts, [255, 255, 255], 1);
            }
        }
        // The vertebral levels of the cross-check, as ticks beside the sagittal panel's posterior edge (green: seen;
        // grey: inferred), and each rib head measured against them as a dot in its rib's colour on the tick column.
        if let Some(lv) = &rep.vertebral_levels {
            let x1 = sag_right - 4;
            for (z, inferred) in lv.z.iter().zip(&lv.inferred) {
                let y = sag.px([0.0, 0.0, *z], y0).1;
                let c = if *inferred { [150, 150, 150] } else { [80, 255, 80] };
                render::polyline(area, &[(x1 - 26, y), (x1, y)], c, 1);
            }
            for r in &rep.ribs {
                let (Some(num), Some(z)) = (r.number, r.head_z) else { continue };
                let y = sag.px([0.0, 0.0, z], y0).1;
                let x = x1 - if r.side == labels::Side::Left { 8 } else { 18 };
                render::dot(area, (x, y), 2, rib_colour(num));
            }
        }
        let nrib = rep.ribs.iter().filter(|r| r.number.is_some()).count();
        let title = format!(
            "portplan segment QC: {nrib} numbered ribs, {} ICS. Left: coronal MIP (patient right on the left); right: \
             sagittal MIP (anterior on the left){}",
            rep.ics.len(),
            rep.vertebral_levels
                .as_ref()
                .map(|l| format!("; ticks at right: {}, dots: rib heads", l.marker))
                .unwrap_or_default()
        );
        render::label(area, &title, (6, 4), 18, [255, 255, 255]);
        for (n, wtext) in rep.warnings.iter().take(WARNING_LINES).enumerate() {
            render::label(area, &format!("! {wtext}"), (6, 26 + 18 * n as i32), 15, [255, 200, 80]);
        }
        for r in &rep.ribs {
            let Some(num) = r.number else { continue };
            let (Some(post), Some(lat)) = (
                r.centreline.last(),
                r.centreline.iter().max_by(|a, b| (a[0] * r.side.sign()).total_cmp(&(b[0] * r.side.sign()))),
            ) else {
                continue;
            };
            let c = rib_colour(num);
            let name = format!("{}{}", if r.side == labels::Side::Left { "L" } else { "R" }, num);
            // Coronal: at the most lateral point, written outside the rib (patient left is on the viewer's right).
            let (x, y) = cor.px(*lat, y0);
            let dx = if r.side == labels::Side::Left { 6 } else { -30 };
            render::label(area, &name, (x + dx, y - 8), 16, c);
            // Sagittal: at the vertebral end, left names behind, right names in front of it.
            let (x, y) = sag.px(*post, y0);
            let dx = if r.side == labels::Side::Left { 8 } else { -34 };
            render::label(area, &name, (x + dx, y - 8), 16, c);
        }
    });
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rib_colours_are_the_report_palette_and_twelve_distinct() {
        let c: Vec<[u8; 3]> = (1..=12).map(rib_colour).collect();
        for (k, a) in c.iter().enumerate() {
            assert_eq!(*a, render::palette(k));
            assert!(c[k + 1..].iter().all(|b| b != a), "rib {} shares its colour", k + 1);
        }
        assert_eq!(colour_of(labels::rib(labels::Side::Left, 12)), Some(c[11]));
        assert_eq!(boost(0), None);
        assert_eq!(boost(labels::rib(labels::Side::Right, 3)), Some(RIB_BOOST_HU));
    }
}
