//! The fit stage's quick-look picture: the curves over a coronal bone MIP and over an axial slice.

use image::RgbImage;

use super::Anatomy;
use crate::labels::Side;
use crate::render::{self, ViewKind};
use crate::volume::Volume;

/// Colours: left ICS warm, right ICS cool, LIMA green, LAD red, reference lines grey.
const LIMA: [u8; 3] = [60, 220, 90];
const LAD: [u8; 3] = [255, 60, 60];
const LINES: [u8; 3] = [200, 200, 200];

fn ics_colour(side: Side, k: u8) -> [u8; 3] {
    let t = (k as f64 - 1.0) / 10.0;
    match side {
        Side::Left => [255, (200.0 - 150.0 * t) as u8, (60.0 * t) as u8],
        Side::Right => [(60.0 * t) as u8, (200.0 - 120.0 * t) as u8, 255],
    }
}

/// Render the picture (>= 1200 px wide).
pub fn picture(v: &Volume, a: &Anatomy) -> RgbImage {
    let px = 1.0;
    let (mut cor, pc) = render::render(v, ViewKind::Coronal, px, 100.0, 1200.0, None);
    render::draw(&mut cor, |area| {
        for l in &a.reference_lines {
            let pts: Vec<_> = l.points.iter().map(|p| pc.to_px(*p)).collect();
            render::polyline(area, &pts, LINES, 1);
            if let Some(top) = l.points.last() {
                let (x, y) = pc.to_px(*top);
                render::label(area, &l.name, (x - 12, y - 18), 13, LINES);
            }
        }
        for c in &a.ics {
            let pts: Vec<_> = c.samples.iter().map(|s| pc.to_px(s.point)).collect();
            let col = ics_colour(c.side, c.number);
            render::polyline(area, &pts, col, 2);
            if let Some(&(x, y)) = pts.first() {
                render::label(area, &c.number.to_string(), (x - 6, y - 8), 13, col);
            }
        }
        for (t, col) in [(&a.lima, LIMA), (&a.lad, LAD)] {
            if let Some(t) = t {
                let pts: Vec<_> = t.curve.iter().map(|p| pc.to_px(*p)).collect();
                render::polyline(area, &pts, col, 2);
                for p in &t.targets {
                    render::dot(area, pc.to_px(*p), 3, col);
                }
            }
        }
    });
    // Axial slice at the level of the left 4th ICS's lateral part (or the middle of the scan).
    let z = a
        .ics(Side::Left, 4)
        .map(|c| c.point(0.5)[2])
        .unwrap_or_else(|| v.geometry.index_to_lps([0.0, 0.0, v.geometry.dims[2] as f64 / 2.0])[2]);
    let (mut ax, pa) = render::render(v, ViewKind::Axial(z), px, -400.0, 600.0, None);
    render::draw(&mut ax, |area| {
        for c in &a.ics {
            for s in &c.samples {
                if (s.point[2] - z).abs() < 3.0 {
                    let p = pa.to_px(s.point);
                    render::dot(area, p, 3, ics_colour(c.side, c.number));
                    let tip = [s.point[0] + 20.0 * s.normal[0], s.point[1] + 20.0 * s.normal[1], s.point[2]];
                    render::polyline(area, &[p, pa.to_px(tip)], [255, 255, 255], 1);
                }
            }
        }
        for (t, col) in [(&a.lima, LIMA), (&a.lad, LAD)] {
            if let Some(t) = t {
                for p in t.curve.iter().filter(|p| (p[2] - z).abs() < 4.0) {
                    render::dot(area, pa.to_px(*p), 4, col);
                }
            }
        }
        render::label(area, &format!("axial z = {z:.0} mm (normals 20 mm)"), (8, 8), 16, [255, 255, 255]);
    });
    let h = 900;
    render::montage(&[&cor, &ax], h, "fit: ICS curves (left warm, right cool), LIMA green, LAD red, MCL/AAL/MAL grey")
}
