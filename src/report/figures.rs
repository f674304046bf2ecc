//! The report's CT figures: the rib cage in a coronal bone MIP and in a shaded oblique rendering with ribs
//! numbered, the ICS curves, reference lines, LIMA, LAD, ports, instrument paths and the arms' capsules; axial
//! slices through each port (or through representative intercostal spaces when there is no plan).
//!
//! Every figure is framed with millimetre axes in LPS (or a scale bar for the oblique view), a title and a legend,
//! and is at least [`FIGURE_W`] pixels wide.

use image::{Rgb, RgbImage};
use ndarray::Array3;
use plotters::prelude::*;

use super::view::PlanView;
use crate::fit::Anatomy;
use crate::labels::{self, Side};
use crate::render::{self, ObliqueProjector, Projector, ViewKind};
use crate::segment::RibsReport;
use crate::volume::{Vec3, Volume};

/// Width of every framed figure, pixels.
pub const FIGURE_W: u32 = 1400;
const LEFT: u32 = 86;
const TOP: u32 = 56;
const BOTTOM: u32 = 74;
const LEGEND_W: u32 = 300;

pub const LIMA: [u8; 3] = [40, 200, 80];
pub const LAD: [u8; 3] = [240, 50, 50];
pub const LINES: [u8; 3] = [190, 190, 190];
pub const PATH: [u8; 3] = [255, 230, 0];
pub const PORT: [u8; 3] = [255, 140, 0];
pub const ICS_L: [u8; 3] = [255, 170, 40];
pub const ICS_R: [u8; 3] = [80, 170, 255];

/// Colour of rib `n` (both sides alike, so pairs read as levels).
pub fn rib_colour(n: u8) -> [u8; 3] {
    const P: [[u8; 3]; 12] = [
        [230, 80, 80],
        [240, 160, 60],
        [230, 220, 70],
        [130, 210, 80],
        [60, 190, 150],
        [70, 180, 230],
        [100, 120, 240],
        [170, 100, 230],
        [230, 100, 200],
        [200, 140, 110],
        [150, 200, 200],
        [210, 210, 150],
    ];
    P[(n.clamp(1, 12) - 1) as usize]
}

/// Colour of a port by role.
pub fn port_colour(role: &str) -> [u8; 3] {
    if role.contains("endoscope") || role.contains("camera") {
        [0, 220, 255]
    } else if role.contains("right") {
        [255, 80, 200]
    } else {
        PORT
    }
}

/// A linear map from an axis value (mm) to a pixel coordinate of the (scaled) image.
#[derive(Debug, Clone)]
pub struct Axis {
    pub label: String,
    /// px = offset + scale * value
    pub offset: f64,
    pub scale: f64,
}

fn legend_box(area: &DrawingArea<BitMapBackend, plotters::coord::Shift>, x: i32, y: i32, items: &[(String, [u8; 3])]) {
    let style = ("sans-serif", 19.0).into_font().color(&BLACK);
    for (n, (name, c)) in items.iter().enumerate() {
        let yy = y + 30 * n as i32;
        let _ = area.draw(&Rectangle::new([(x, yy + 2), (x + 26, yy + 20)], RGBColor(c[0], c[1], c[2]).filled()));
        let _ = area.draw(&Rectangle::new([(x, yy + 2), (x + 26, yy + 20)], BLACK.stroke_width(1)));
        let _ = area.draw(&Text::new(name.clone(), (x + 34, yy), style.clone()));
    }
}

/// Put `img` on a white canvas [`FIGURE_W`] wide with a title, tick marks every `tick_mm` on both axes (or a scale
/// bar when `axes` is None) and a legend on the right.
pub fn frame(
    img: &RgbImage,
    title: &str,
    axes: Option<(&Axis, &Axis)>,
    scale_bar_px_per_mm: Option<f64>,
    tick_mm: f64,
    legend: &[(String, [u8; 3])],
) -> RgbImage {
    let h = img.height() + TOP + BOTTOM;
    let h = h.max(TOP + BOTTOM + 30 * legend.len() as u32 + 40);
    let mut out = RgbImage::from_pixel(FIGURE_W, h, Rgb([255, 255, 255]));
    image::imageops::overlay(&mut out, img, LEFT as i64, TOP as i64);
    let (iw, ih) = (img.width() as i32, img.height() as i32);
    render::draw(&mut out, |area| {
        // Long titles (a port's full description) shrink to stay on the figure, down to 15 px.
        let avail = (FIGURE_W - LEFT - 10) as f64;
        let mut size = 26.0;
        while size > 15.0
            && area
                .estimate_text_size(
                    title,
                    &("sans-serif", size).into_font().style(FontStyle::Bold).into_text_style(area),
                )
                .map_or(0, |s| s.0) as f64
                > avail
        {
            size -= 1.0;
        }
        let title_style = ("sans-serif", size).into_font().style(FontStyle::Bold).color(&BLACK);
        let _ = area.draw(&Text::new(title.to_string(), (LEFT as i32, 14), title_style));
        let (l, t) = (LEFT as i32, TOP as i32);
        let _ = area.draw(&Rectangle::new([(l - 1, t - 1), (l + iw, t + ih)], BLACK.stroke_width(2)));
        let tick_style = ("sans-serif", 17.0).into_font().color(&BLACK);
        if let Some((hx, vy)) = axes {
            for (ax, horizontal) in [(hx, true), (vy, false)] {
                let extent = if horizontal { iw } else { ih } as f64;
                // Values at both ends of the axis.
                let v0 = (0.0 - ax.offset) / ax.scale;
                let v1 = (extent - ax.offset) / ax.scale;
                let (lo, hi) = (v0.min(v1), v0.max(v1));
                let mut v = (lo / tick_mm).ceil() * tick_mm;
                while v <= hi {
                    let p = (ax.offset + ax.scale * v).round() as i32;
                    if horizontal {
                        let x = l + p;
                        let _ = area.draw(&PathElement::new(vec![(x, t + ih), (x, t + ih + 8)], BLACK.stroke_width(2)));
                        let s = format!("{v:.0}");
                        let _ =
                            area.draw(&Text::new(s.clone(), (x - 5 * s.len() as i32, t + ih + 12), tick_style.clone()));
                    } else {
                        let y = t + p;
                        let _ = area.draw(&PathElement::new(vec![(l - 8, y), (l, y)], BLACK.stroke_width(2)));
                        let s = format!("{v:.0}");
                        let _ =
                            area.draw(&Text::new(s.clone(), (l - 14 - 10 * s.len() as i32, y - 9), tick_style.clone()));
                    }
                    v += tick_mm;
                }
            }
            let axis_style = ("sans-serif", 19.0).into_font().color(&BLACK);
            let _ = area.draw(&Text::new(hx.label.clone(), (l, t + ih + 40), axis_style.clone()));
            let _ = area.draw(&Text::new(
                vy.label.clone(),
                (4, t + ih + 4),
                axis_style.transform(FontTransform::Rotate270),
            ));
        }
        if let Some(ppm) = scale_bar_px_per_mm {
            let len = (50.0 * ppm).round() as i32;
            let y = t + ih + 22;
            let _ = area.draw(&PathElement::new(vec![(l, y), (l + len, y)], BLACK.stroke_width(4)));
            for x in [l, l + len] {
                let _ = area.draw(&PathElement::new(vec![(x, y - 8), (x, y + 8)], BLACK.stroke_width(2)));
            }
            let _ =
                area.draw(&Text::new("50 mm (at the centre plane)".to_string(), (l + len + 14, y - 10), tick_style));
        }
        legend_box(area, l + iw + 24, t + 8, legend);
    });
    out
}

/// Scale an image by `s` and return it with the projector scaled alike.
fn scaled(img: &RgbImage, p: &Projector, s: f64) -> (RgbImage, Projector) {
    let w = ((img.width() as f64) * s).round().max(1.0) as u32;
    let h = ((img.height() as f64) * s).round().max(1.0) as u32;
    let out = image::imageops::resize(img, w, h, image::imageops::FilterType::Triangle);
    (out, Projector { px_mm: p.px_mm / s, width: w, height: h, ..*p })
}

fn max_image_w() -> u32 {
    FIGURE_W - LEFT - LEGEND_W
}

/// Draw a capsule (projected) as a translucent thick segment.
fn capsule(
    area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    a: (i32, i32),
    b: (i32, i32),
    r_px: f64,
    rgb: [u8; 3],
) {
    // A light fill and a solid outline: several arms' capsules overlap on a projection, and the anatomy under them
    // must stay readable.
    let c = RGBAColor(rgb[0], rgb[1], rgb[2], 0.10);
    let edge = RGBColor(rgb[0], rgb[1], rgb[2]);
    let w = (2.0 * r_px).round().max(2.0) as u32;
    let _ = area.draw(&PathElement::new(vec![a, b], c.stroke_width(w)));
    let (dx, dy) = ((b.0 - a.0) as f64, (b.1 - a.1) as f64);
    let len = (dx * dx + dy * dy).sqrt();
    if len > 0.5 {
        let (nx, ny) = (-dy / len * r_px, dx / len * r_px);
        for sgn in [1.0, -1.0] {
            let off = |p: (i32, i32)| (p.0 + (sgn * nx).round() as i32, p.1 + (sgn * ny).round() as i32);
            let _ = area.draw(&PathElement::new(vec![off(a), off(b)], edge.stroke_width(2)));
        }
    }
    let _ = area.draw(&Circle::new(a, r_px as i32, edge.stroke_width(2)));
    let _ = area.draw(&Circle::new(b, r_px as i32, edge.stroke_width(2)));
    let _ = area.draw(&PathElement::new(vec![a, b], edge.stroke_width(1)));
}

/// The label colour closure used for the bone views: ribs by number, sternum, cartilage, spine.
fn bone_colour(labels: &Array3<u8>) -> impl Fn([usize; 3]) -> Option<[u8; 3]> + Sync + '_ {
    move |ii: [usize; 3]| {
        let l = labels[[ii[2], ii[1], ii[0]]];
        if let Some((_, n)) = labels::rib_of_label(l) {
            return Some(rib_colour(n));
        }
        match l {
            labels::STERNUM => Some([235, 235, 235]),
            labels::COSTAL_CARTILAGE => Some([170, 200, 220]),
            labels::CLAVICLE_LEFT | labels::CLAVICLE_RIGHT => Some([200, 200, 200]),
            32..=43 | labels::SPINE => Some([150, 150, 150]),
            _ => None,
        }
    }
}

/// Rib number labels: at the most lateral point of each numbered rib's centreline.
fn rib_label_points(ribs: &RibsReport) -> Vec<(String, Vec3, u8)> {
    ribs.ribs
        .iter()
        .filter_map(|r| {
            let n = r.number?;
            let p = r
                .centreline
                .iter()
                .copied()
                .max_by(|a, b| (a[0] * r.side.sign()).total_cmp(&(b[0] * r.side.sign())))?;
            Some((format!("{}{n}", if r.side == Side::Left { "L" } else { "R" }), p, n))
        })
        .collect()
}

/// Coronal bone MIP of the rib cage with ribs coloured and numbered, ICS curves, reference lines, LIMA, LAD and,
/// with a plan, the ports, instrument paths and the arms' capsules.
pub fn coronal(v: &Volume, labels: &Array3<u8>, ribs: &RibsReport, a: &Anatomy, plan: Option<&PlanView>) -> RgbImage {
    let colour = bone_colour(labels);
    let (img, p) = render::render(v, ViewKind::Coronal, 1.0, 150.0, 1300.0, Some(&colour));
    let s = (max_image_w() as f64 / img.width() as f64).min(1000.0 / img.height() as f64);
    let (mut img, p) = scaled(&img, &p, s);
    let to = |q: Vec3| p.to_px(q);
    render::draw(&mut img, |area| {
        for l in &a.reference_lines {
            let pts: Vec<_> = l.points.iter().map(|q| to(*q)).collect();
            render::polyline(area, &pts, LINES, 1);
            if let Some(top) = l.points.last() {
                let (x, y) = to(*top);
                render::label(area, &l.name, (x - 14, y - 22), 16, LINES);
            }
        }
        for c in &a.ics {
            let pts: Vec<_> = c.samples.iter().map(|q| to(q.point)).collect();
            render::polyline(area, &pts, if c.side == Side::Left { ICS_L } else { ICS_R }, 2);
        }
        for (name, q, n) in rib_label_points(ribs) {
            let (x, y) = to(q);
            render::label(area, &name, (x - 14, y - 10), 17, rib_colour(n));
        }
        draw_targets(area, a, &to);
        if let Some(plan) = plan {
            draw_plan(area, plan, &to, p.px_mm);
        }
    });
    let ax_h = Axis {
        label: "x (mm, LPS): patient right  \u{2190}  \u{2192}  patient left".into(),
        offset: -p.min[0] / p.px_mm,
        scale: 1.0 / p.px_mm,
    };
    let ax_v = Axis { label: "z (mm, LPS): superior up".into(), offset: p.max[2] / p.px_mm, scale: -1.0 / p.px_mm };
    let mut legend = vec![
        ("ribs (colour = number)".to_string(), rib_colour(4)),
        ("left ICS curves".to_string(), ICS_L),
        ("right ICS curves".to_string(), ICS_R),
        ("MCL / AAL / MAL".to_string(), LINES),
    ];
    legend.extend(target_legend(a, " (targets = dots)"));
    if let Some(plan) = plan {
        legend.extend(plan_legend(plan));
    }
    frame(
        &img,
        "Coronal bone MIP: rib cage, ICS, targets (radiological: patient right on the left)",
        Some((&ax_h, &ax_v)),
        None,
        50.0,
        &legend,
    )
}

/// Legend entries for the target curves the anatomy has (none for a procedure without LIMA and LAD).
fn target_legend(a: &Anatomy, suffix: &str) -> Vec<(String, [u8; 3])> {
    [(&a.lima, "LIMA", LIMA), (&a.lad, "LAD", LAD)]
        .into_iter()
        .filter(|(t, _, _)| t.is_some())
        .map(|(_, name, c)| (format!("{name}{suffix}"), c))
        .collect()
}

fn plan_legend(plan: &PlanView) -> Vec<(String, [u8; 3])> {
    let mut out: Vec<(String, [u8; 3])> =
        plan.ports.iter().map(|p| (format!("port: {}", p.role), port_colour(&p.role))).collect();
    if !plan.paths.is_empty() {
        out.push(("instrument paths".into(), PATH));
    }
    if !plan.capsules.is_empty() {
        out.push((format!("arm capsules at {} (outlines)", short(&plan.posed_at, 14)), [150, 150, 150]));
    }
    out
}

fn short(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        format!("{}\u{2026}", s.chars().take(n).collect::<String>())
    }
}

fn draw_targets(
    area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    a: &Anatomy,
    to: &dyn Fn(Vec3) -> (i32, i32),
) {
    for (t, col) in [(&a.lima, LIMA), (&a.lad, LAD)] {
        if let Some(t) = t {
            let pts: Vec<_> = t.curve.iter().map(|q| to(*q)).collect();
            render::polyline(area, &pts, col, 3);
            for q in &t.targets {
                render::dot(area, to(*q), 5, col);
            }
            if let Some(first) = t.curve.first() {
                let (x, y) = to(*first);
                render::label(area, &t.name, (x + 8, y - 8), 17, col);
            }
        }
    }
}

fn draw_plan(
    area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    plan: &PlanView,
    to: &dyn Fn(Vec3) -> (i32, i32),
    px_mm: f64,
) {
    for c in &plan.capsules {
        let col = if c.arm.contains("endo") {
            [0, 220, 255]
        } else if c.arm.contains("right") {
            [255, 80, 200]
        } else {
            PORT
        };
        capsule(area, to(c.a), to(c.b), c.radius_mm / px_mm, col);
    }
    for path in &plan.paths {
        if let Some(port) = plan.ports.get(path.port) {
            render::polyline(area, &[to(port.position), to(path.target)], PATH, 2);
        }
    }
    for (n, port) in plan.ports.iter().enumerate() {
        let q = to(port.position);
        render::dot(area, q, 9, [255, 255, 255]);
        render::dot(area, q, 7, port_colour(&port.role));
        render::label(area, &format!("P{}", n + 1), (q.0 + 10, q.1 - 24), 20, port_colour(&port.role));
    }
}

/// A shaded oblique rendering of the bony thorax (from the front-left, slightly above), with the same overlays.
pub fn oblique(v: &Volume, labels: &Array3<u8>, ribs: &RibsReport, a: &Anatomy, plan: Option<&PlanView>) -> RgbImage {
    let (lo, hi) = render::lps_bounds(v);
    // Centre on the rib cage if there is one, else on the grid.
    let pts: Vec<Vec3> = ribs.ribs.iter().flat_map(|r| r.centreline.iter().copied()).collect();
    let centre = if pts.is_empty() {
        [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0]
    } else {
        let n = pts.len() as f64;
        let m = pts.iter().fold([0.0; 3], |s, p| [s[0] + p[0], s[1] + p[1], s[2] + p[2]]);
        [m[0] / n, m[1] / n, m[2] / n]
    };
    let span_x = (hi[0] - lo[0]).max(hi[1] - lo[1]) * 1.05;
    let span_z = (hi[2] - lo[2]).min(420.0) * 1.05;
    let w_px = max_image_w();
    let px_mm = span_x / w_px as f64;
    let h_px = ((span_z / px_mm).round() as u32).min(1100);
    // Render at half resolution and scale up (the shading is smooth; overlays are drawn at full resolution).
    let coarse =
        ObliqueProjector::looking_at(centre, 35f64.to_radians(), 15f64.to_radians(), px_mm * 2.0, w_px / 2, h_px / 2);
    let colour = bone_colour(labels);
    let (img, _) = render::render_surface(v, &coarse, 1.4, &colour, [18, 18, 26]);
    let mut img = image::imageops::resize(&img, w_px, h_px, image::imageops::FilterType::Triangle);
    let proj = ObliqueProjector { px_mm, width: w_px, height: h_px, ..coarse };
    let to = |q: Vec3| proj.to_px(q);
    render::draw(&mut img, |area| {
        for c in &a.ics {
            let pts: Vec<_> = c.samples.iter().map(|q| to(q.point)).collect();
            render::polyline(area, &pts, if c.side == Side::Left { ICS_L } else { ICS_R }, 2);
        }
        for (name, q, n) in rib_label_points(ribs) {
            let (x, y) = to(q);
            render::label(area, &name, (x - 14, y - 10), 17, rib_colour(n));
        }
        draw_targets(area, a, &to);
        if let Some(plan) = plan {
            draw_plan(area, plan, &to, px_mm);
        }
        render::label(
            area,
            "view from the front-left, 35\u{b0} oblique, 15\u{b0} from above",
            (10, 10),
            18,
            [240, 240, 240],
        );
    });
    let mut legend = vec![
        ("ribs (colour = number)".to_string(), rib_colour(4)),
        ("sternum".to_string(), [235, 235, 235]),
        ("costal cartilage".to_string(), [170, 200, 220]),
        ("left ICS curves".to_string(), ICS_L),
    ];
    legend.extend(target_legend(a, ""));
    if let Some(plan) = plan {
        legend.extend(plan_legend(plan));
    }
    frame(
        &img,
        "3D view of the rib cage (shaded surface rendering of the bone labels)",
        None,
        Some(1.0 / px_mm),
        50.0,
        &legend,
    )
}

/// An axial slice at height `z` with ribs tinted, the ICS points at that level, LIMA/LAD, and (with a plan) the
/// ports and their instrument paths projected onto the slice. `focus` is drawn as a ring (the port of this slice).
pub fn axial(
    v: &Volume,
    labels: &Array3<u8>,
    a: &Anatomy,
    plan: Option<&PlanView>,
    z: f64,
    title: &str,
    focus: Option<Vec3>,
) -> RgbImage {
    let colour = bone_colour(labels);
    let (img, p) = render::render(v, ViewKind::Axial(z), 1.0, -400.0, 800.0, Some(&colour));
    let s = (max_image_w() as f64 / img.width() as f64).min(900.0 / img.height() as f64);
    let (mut img, p) = scaled(&img, &p, s);
    let to = |q: Vec3| p.to_px(q);
    render::draw(&mut img, |area| {
        for c in &a.ics {
            for smp in c.samples.iter().filter(|smp| (smp.point[2] - z).abs() < 2.5) {
                let col = if c.side == Side::Left { ICS_L } else { ICS_R };
                render::dot(area, to(smp.point), 4, col);
            }
            if let Some(smp) =
                c.samples.iter().filter(|smp| (smp.point[2] - z).abs() < 2.5).min_by(|x, y| x.u.total_cmp(&y.u))
            {
                let (x, y) = to(smp.point);
                let col = if c.side == Side::Left { ICS_L } else { ICS_R };
                render::label(area, &format!("ICS {}", c.number), (x - 20, y - 30), 17, col);
            }
        }
        for (t, col) in [(&a.lima, LIMA), (&a.lad, LAD)] {
            if let Some(t) = t {
                for q in t.curve.iter().filter(|q| (q[2] - z).abs() < 3.0) {
                    render::dot(area, to(*q), 5, col);
                }
            }
        }
        if let Some(plan) = plan {
            for path in &plan.paths {
                if let Some(port) = plan.ports.get(path.port) {
                    if (port.position[2] - z).abs() < 1.0 || focus == Some(port.position) {
                        render::polyline(area, &[to(port.position), to(path.target)], PATH, 2);
                        render::dot(area, to(path.target), 5, PATH);
                    }
                }
            }
            for (n, port) in plan.ports.iter().enumerate() {
                if (port.position[2] - z).abs() < 15.0 {
                    let q = to(port.position);
                    render::dot(area, q, 8, port_colour(&port.role));
                    render::label(area, &format!("P{}", n + 1), (q.0 + 10, q.1 - 26), 20, port_colour(&port.role));
                }
            }
        }
        if let Some(f) = focus {
            let q = to(f);
            let _ = area.draw(&Circle::new(q, 16, WHITE.stroke_width(3)));
        }
        render::label(
            area,
            &format!("axial slice z = {z:.0} mm (LPS), seen from the feet"),
            (10, 10),
            18,
            [255, 255, 255],
        );
    });
    let ax_h = Axis {
        label: "x (mm, LPS): patient right  \u{2190}  \u{2192}  patient left".into(),
        offset: -p.min[0] / p.px_mm,
        scale: 1.0 / p.px_mm,
    };
    let ax_v = Axis { label: "y (mm, LPS): anterior up".into(), offset: -p.min[1] / p.px_mm, scale: 1.0 / p.px_mm };
    let mut legend = vec![
        ("ribs (colour = number)".to_string(), rib_colour(4)),
        ("left ICS at this level".to_string(), ICS_L),
        ("right ICS at this level".to_string(), ICS_R),
    ];
    legend.extend(target_legend(a, ""));
    if let Some(plan) = plan {
        legend.extend(plan.ports.iter().map(|p| (format!("port: {}", p.role), port_colour(&p.role))));
        if !plan.paths.is_empty() {
            legend.push(("instrument path (projected)".into(), PATH));
        }
    }
    frame(&img, title, Some((&ax_h, &ax_v)), None, 50.0, &legend)
}

/// The chest surface as the surgeon sees it, from the front and the patient's left (30 degrees): the skin
/// (shaded), the ribs shown through it (tinted by number and numbered), the anterior midline and the sternal notch
/// where the CT has them, and each port's skin incision (P1..); a scale bar at the incisions' depth.
pub fn skin_surface(
    v: &Volume,
    labels: &Array3<u8>,
    ribs: &RibsReport,
    a: &Anatomy,
    plan: &PlanView,
    lm: &super::landmarks::Landmarks,
) -> RgbImage {
    let skins: Vec<Vec3> = plan.ports.iter().filter_map(|p| p.skin).collect();
    let (lo, hi) = render::lps_bounds(v);
    let n = skins.len().max(1) as f64;
    let m = skins.iter().fold([0.0; 3], |s, p| [s[0] + p[0], s[1] + p[1], s[2] + p[2]]);
    let mut centre = if skins.is_empty() {
        [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0]
    } else {
        [m[0] / n, m[1] / n, m[2] / n]
    };
    // Keep the midline in the picture: centre between the midline and the ports.
    if let Some(x) = lm.midline_x_mm {
        centre[0] = 0.5 * (centre[0] + x) + 20.0;
    }
    let w_px = max_image_w();
    let span_x = 340.0;
    let px_mm = span_x / w_px as f64;
    let span_z = 300.0f64;
    let h_px = (span_z / px_mm).round() as u32;
    let coarse = ObliqueProjector::looking_at(centre, 30f64.to_radians(), 0.0, px_mm * 2.0, w_px / 2, h_px / 2);
    let skin = |ii: [usize; 3]| {
        let l = labels[[ii[2], ii[1], ii[0]]];
        (l != labels::BACKGROUND && l != labels::TABLE).then_some([228, 190, 165])
    };
    let bone = |ii: [usize; 3]| {
        let l = labels[[ii[2], ii[1], ii[0]]];
        if let Some((_, n)) = labels::rib_of_label(l) {
            return Some(rib_colour(n));
        }
        match l {
            labels::STERNUM => Some([245, 245, 245]),
            labels::COSTAL_CARTILAGE => Some([170, 200, 220]),
            labels::CLAVICLE_LEFT | labels::CLAVICLE_RIGHT => Some([210, 210, 210]),
            _ => None,
        }
    };
    let (skin_img, _) = render::render_surface(v, &coarse, 1.0, &skin, [30, 30, 40]);
    // Soften the voxel terraces of the skin's shading.
    let skin_img = image::imageops::blur(&skin_img, 1.0);
    let (bone_img, bone_depth) = render::render_surface(v, &coarse, 1.4, &bone, [0, 0, 0]);
    let mut mixed = skin_img.clone();
    for (k, px) in mixed.pixels_mut().enumerate() {
        if bone_depth[k].is_finite() {
            let b = bone_img.as_raw()[3 * k..3 * k + 3].to_vec();
            for c in 0..3 {
                px.0[c] = (px.0[c] as f64 * 0.6 + b[c] as f64 * 0.4) as u8;
            }
        }
    }
    let mut img = image::imageops::resize(&mixed, w_px, h_px, image::imageops::FilterType::Triangle);
    let proj = ObliqueProjector { px_mm, width: w_px, height: h_px, ..coarse };
    let to = |q: Vec3| proj.to_px(q);
    render::draw(&mut img, |area| {
        if let Some(x) = lm.midline_x_mm {
            let pts: Vec<(i32, i32)> = a
                .body
                .rings
                .iter()
                .filter(|r| (r.z - centre[2]).abs() < span_z / 2.0)
                .filter_map(|r| super::landmarks::onto_skin(&a.body, [x, r.centre[1] - 100.0, r.z]))
                .map(to)
                .collect();
            render::polyline(area, &pts, [40, 40, 160], 2);
            if let Some(first) = pts.first() {
                render::label(area, "anterior midline", (first.0 + 6, first.1 - 24), 16, [40, 40, 160]);
            }
        }
        if let Some(nq) = lm.sternal_notch_skin_mm {
            let q = to(nq);
            render::dot(area, q, 7, [40, 40, 160]);
            render::label(area, "sternal notch", (q.0 + 10, q.1 - 12), 17, [40, 40, 160]);
        }
        for r in ribs.ribs.iter() {
            let Some(num) = r.number else { continue };
            let Some(p) = r.centreline.iter().copied().min_by(|x, y| proj.depth(*x).total_cmp(&proj.depth(*y))) else {
                continue;
            };
            let (x, y) = to(p);
            let name = format!("{}{num}", if r.side == Side::Left { "L" } else { "R" });
            render::label(area, &name, (x - 10, y - 10), 16, [20, 20, 20]);
        }
        for (n, port) in plan.ports.iter().enumerate() {
            let Some(sk) = port.skin else { continue };
            let q = to(sk);
            render::dot(area, q, 10, [255, 255, 255]);
            render::dot(area, q, 7, port_colour(&port.role));
            render::label(area, &format!("P{}", n + 1), (q.0 + 12, q.1 - 26), 22, [0, 0, 0]);
        }
        render::label(area, "seen from the front and the patient's left (30\u{b0})", (10, 10), 18, [240, 240, 240]);
    });
    let mut legend = vec![
        ("skin".to_string(), [228, 190, 165]),
        ("ribs (through the skin)".to_string(), rib_colour(4)),
        ("costal cartilage".to_string(), [170, 200, 220]),
        ("midline, sternal notch".to_string(), [40, 40, 160]),
    ];
    legend.extend(plan.ports.iter().enumerate().filter(|(_, p)| p.skin.is_some()).map(|(n, p)| {
        (format!("P{}: {}", n + 1, p.role.replace(" instrument", "").replace(" arm", "")), port_colour(&p.role))
    }));
    frame(&img, "Skin incisions on the chest surface", None, Some(1.0 / px_mm), 50.0, &legend)
}
