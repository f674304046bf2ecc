//! The plan's charts (plotters on a bitmap, DejaVu fonts): ranked pairs with the spread over restarts (Azimian
//! Fig. 4), clearance against the acceptable minimum (Fig. 5), angles against their preferred ranges, CGCI per pair;
//! for the abdominal procedure the Pareto front (Song Fig. 7) and the port layout (Fig. 9).

use image::{Rgb, RgbImage};
use plotters::coord::ranged1d::SegmentValue;
use plotters::prelude::*;

use super::figures::{self, Axis};
use super::view::{AbdominalView, PairView, PlanView, RobustnessView};
use crate::fit::Anatomy;
use crate::render::{self, ViewKind};
use crate::volume::Volume;

/// Chart size, pixels.
pub const CHART_W: u32 = 1400;
pub const CHART_H: u32 = 720;

/// The pair axis: the labels are "2 / 7", the ICS of the robot's right instrument, then of its left.
pub const PAIR_AXIS: &str =
    "candidate pair: ICS of the robot's right instrument / of its left (both in the patient's left chest); best first";

const FEASIBLE: RGBColor = RGBColor(60, 110, 190);
const CHOSEN: RGBColor = RGBColor(20, 150, 60);
const INFEASIBLE: RGBColor = RGBColor(175, 175, 175);

fn canvas() -> RgbImage {
    RgbImage::from_pixel(CHART_W, CHART_H, Rgb([255, 255, 255]))
}

/// Pairs in display order: feasible by index (best first), then infeasible; with their original indices.
pub fn ordered(p: &PlanView) -> Vec<(usize, &PairView)> {
    let mut v: Vec<(usize, &PairView)> = p.pairs.iter().enumerate().collect();
    v.sort_by(|a, b| {
        b.1.feasible
            .cmp(&a.1.feasible)
            .then(b.1.index.unwrap_or(f64::NEG_INFINITY).total_cmp(&a.1.index.unwrap_or(f64::NEG_INFINITY)))
            .then(a.0.cmp(&b.0))
    });
    v
}

fn label_of(labels: &[String], v: &SegmentValue<i32>) -> String {
    match v {
        SegmentValue::CenterOf(i) | SegmentValue::Exact(i) => labels.get(*i as usize).cloned().unwrap_or_default(),
        SegmentValue::Last => String::new(),
    }
}

/// The axes the per-pair charts share: one segment per label along x (each written under its segment), `y` up the
/// side, the title above; `None` when plotters cannot lay them out.
struct Axes<'s> {
    title: &'s str,
    title_size: u32,
    labels: &'s [String],
    label_size: u32,
    y: std::ops::Range<f64>,
    y_desc: &'s str,
    x_desc: &'s str,
}

type CategoryChart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    plotters::coord::cartesian::Cartesian2d<
        plotters::coord::ranged1d::SegmentedCoord<plotters::coord::types::RangedCoordi32>,
        plotters::coord::types::RangedCoordf64,
    >,
>;

fn category_axes<'a, 'b>(
    area: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    a: &Axes,
) -> Option<CategoryChart<'a, 'b>> {
    let n = a.labels.len().max(1) as i32;
    let mut chart = ChartBuilder::on(area)
        .caption(a.title, ("sans-serif", a.title_size).into_font().style(FontStyle::Bold))
        .margin(16)
        .x_label_area_size(90)
        .y_label_area_size(90)
        .build_cartesian_2d((0..(n - 1).max(1)).into_segmented(), a.y.clone())
        .ok()?;
    let _ = chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n as usize)
        .x_label_formatter(&|v| label_of(a.labels, v))
        .x_label_style(("sans-serif", a.label_size))
        .y_label_style(("sans-serif", 18))
        .y_desc(a.y_desc)
        .x_desc(a.x_desc)
        .axis_desc_style(("sans-serif", 20))
        .draw();
    Some(chart)
}

/// The error-bar range of a pair, if any.
type SpreadFn<'a> = &'a dyn Fn(&PairView) -> Option<[f64; 2]>;

/// A bar chart over the pairs: `value` gives the bar (None: no bar), `spread` optional error bars, `reference` an
/// optional horizontal line (value, legend text); feasible bars below the reference are drawn red.
struct Bars<'a> {
    title: &'a str,
    y_label: &'a str,
    value: &'a dyn Fn(&PairView) -> Option<f64>,
    spread: Option<SpreadFn<'a>>,
    reference: Option<(f64, String)>,
}

fn bar_chart(p: &PlanView, b: &Bars) -> RgbImage {
    let pairs = ordered(p);
    let n = pairs.len().max(1) as i32;
    let labels: Vec<String> = pairs.iter().map(|(_, q)| q.label.clone()).collect();
    let mut ymax = pairs
        .iter()
        .filter_map(|(_, q)| {
            let v = (b.value)(q);
            let s = b.spread.and_then(|f| f(q)).map(|s| s[1]);
            v.into_iter().chain(s).reduce(f64::max)
        })
        .fold(0.0f64, f64::max);
    if let Some((r, _)) = &b.reference {
        ymax = ymax.max(*r);
    }
    let ymax = if ymax > 0.0 { ymax * 1.18 } else { 1.0 };
    let mut img = canvas();
    render::draw(&mut img, |area| {
        let _ = area.fill(&WHITE);
        let axes = Axes {
            title: b.title,
            title_size: 28,
            labels: &labels,
            label_size: 17,
            y: 0.0..ymax,
            y_desc: b.y_label,
            x_desc: PAIR_AXIS,
        };
        let Some(mut chart) = category_axes(area, &axes) else { return };
        let mut legend_done = [false; 3];
        for (i, (orig, q)) in pairs.iter().enumerate() {
            let i = i as i32;
            let chosen = p.chosen_pair == Some(*orig);
            match (b.value)(q) {
                Some(v) if q.feasible => {
                    let bad = b.reference.as_ref().is_some_and(|(r, _)| v < *r);
                    let col = if bad {
                        RGBColor(200, 50, 50)
                    } else if chosen {
                        CHOSEN
                    } else {
                        FEASIBLE
                    };
                    let mut r =
                        Rectangle::new([(SegmentValue::Exact(i), 0.0), (SegmentValue::Exact(i + 1), v)], col.filled());
                    r.set_margin(0, 0, 6, 6);
                    let which = if chosen { 1 } else { 0 };
                    let s = chart.draw_series(std::iter::once(r));
                    if let Ok(s) = s {
                        if !legend_done[which] && !bad {
                            legend_done[which] = true;
                            let c = col;
                            s.label(if chosen { "chosen pair" } else { "feasible pair" })
                                .legend(move |(x, y)| Rectangle::new([(x, y - 8), (x + 20, y + 8)], c.filled()));
                        }
                    }
                }
                v => {
                    // Infeasible (or no value): a grey hatched stub and the word.
                    let h = v.unwrap_or(ymax * 0.06).min(ymax * 0.9).max(ymax * 0.03);
                    let mut r = Rectangle::new(
                        [(SegmentValue::Exact(i), 0.0), (SegmentValue::Exact(i + 1), h)],
                        INFEASIBLE.filled(),
                    );
                    r.set_margin(0, 0, 6, 6);
                    if let Ok(s) = chart.draw_series(std::iter::once(r)) {
                        if !legend_done[2] {
                            legend_done[2] = true;
                            s.label("infeasible pair")
                                .legend(|(x, y)| Rectangle::new([(x, y - 8), (x + 20, y + 8)], INFEASIBLE.filled()));
                        }
                    }
                    let _ = chart.draw_series(std::iter::once(Text::new(
                        if q.feasible { "no value" } else { "infeasible" },
                        (SegmentValue::CenterOf(i), h + ymax * 0.02),
                        ("sans-serif", 17)
                            .into_font()
                            .color(&RGBColor(150, 30, 30))
                            .transform(FontTransform::Rotate270),
                    )));
                }
            }
            if let Some(f) = b.spread {
                if let (Some([lo, hi]), Some(v), true) = (f(q), (b.value)(q), q.feasible) {
                    let _ = v;
                    let x = SegmentValue::CenterOf(i);
                    let _ = chart.draw_series(std::iter::once(PathElement::new(
                        vec![(x.clone(), lo), (x.clone(), hi)],
                        BLACK.stroke_width(2),
                    )));
                    for end in [lo, hi] {
                        let cap = EmptyElement::at((x.clone(), end))
                            + PathElement::new(vec![(-9, 0), (9, 0)], BLACK.stroke_width(2));
                        let _ = chart.draw_series(std::iter::once(cap));
                    }
                }
            }
        }
        if let Some((r, text)) = &b.reference {
            let c = RGBColor(200, 30, 30);
            if let Ok(s) = chart.draw_series(DashedLineSeries::new(
                vec![(SegmentValue::Exact(0), *r), (SegmentValue::Exact(n), *r)],
                12,
                8,
                c.stroke_width(3),
            )) {
                s.label(text.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
            }
        }
        if b.spread.is_some() {
            let _ = chart.draw_series(std::iter::empty::<Circle<(SegmentValue<i32>, f64), i32>>()).map(|s| {
                s.label("spread over restarts (min\u{2013}max)")
                    .legend(|(x, y)| PathElement::new(vec![(x + 10, y - 8), (x + 10, y + 8)], BLACK.stroke_width(2)))
            });
        }
        let _ = chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .label_font(("sans-serif", 18))
            .draw();
    });
    img
}

/// Azimian Fig. 4: the normalised overall index per pair, with the spread over restarts.
pub fn ranked_pairs(p: &PlanView) -> RgbImage {
    bar_chart(
        p,
        &Bars {
            title: "Ranked ICS pairs: normalised overall index",
            y_label: "normalised overall index (1 = best)",
            value: &|q| q.index,
            spread: Some(&|q| q.index_spread),
            reference: None,
        },
    )
}

/// Azimian Fig. 5: clearance per pair against the acceptable minimum.
pub fn clearance(p: &PlanView) -> RgbImage {
    bar_chart(
        p,
        &Bars {
            title: "Clearance per pair",
            y_label: "minimum clearance over the targets (mm)",
            value: &|q| q.clearance_mm,
            spread: None,
            reference: Some((p.min_clearance_mm, format!("acceptable minimum {:.0} mm", p.min_clearance_mm))),
        },
    )
}

/// CGCI per pair.
pub fn cgci(p: &PlanView) -> RgbImage {
    bar_chart(
        p,
        &Bars {
            title: "Combined global conditioning index per pair",
            y_label: "CGCI (lower is more dexterous)",
            value: &|q| q.cgci,
            spread: None,
            reference: None,
        },
    )
}

/// The angles chart's y range, degrees: every value and every preferred value or band (negative angles included),
/// with a margin, on 10-degree steps; at least 0 to 90.
pub fn angle_axis_deg(p: &PlanView) -> (f64, f64) {
    let (mut y0, mut y1) = (0.0f64, 90.0f64);
    for q in &p.pairs {
        for a in &q.angles {
            for v in [a.value_rad, a.preferred_rad[0], a.preferred_rad[1]] {
                if v.is_finite() {
                    y0 = y0.min(v.to_degrees());
                    y1 = y1.max(v.to_degrees());
                }
            }
        }
    }
    (((y0 - 5.0) / 10.0).floor() * 10.0, ((y1 + 5.0) / 10.0).ceil() * 10.0)
}

/// Each angle per pair (points) against its preferred range (a band of the same colour), in degrees.
pub fn angles(p: &PlanView) -> RgbImage {
    let pairs = ordered(p);
    let n = pairs.len().max(1) as i32;
    let labels: Vec<String> = pairs.iter().map(|(_, q)| q.label.clone()).collect();
    let mut names: Vec<String> = Vec::new();
    for (_, q) in &pairs {
        for a in &q.angles {
            if !names.contains(&a.name) {
                names.push(a.name.clone());
            }
        }
    }
    let (y0, y1) = angle_axis_deg(p);
    let mut img = canvas();
    render::draw(&mut img, |area| {
        let _ = area.fill(&WHITE);
        let axes = Axes {
            title: "Angles per pair against their preferred values",
            title_size: 28,
            labels: &labels,
            label_size: 17,
            y: y0..y1,
            y_desc: "angle (degrees; negative = below the horizontal)",
            x_desc: PAIR_AXIS,
        };
        let Some(mut chart) = category_axes(area, &axes) else { return };
        if y0 < 0.0 {
            let _ = chart.draw_series(std::iter::once(PathElement::new(
                vec![(SegmentValue::Exact(0), 0.0), (SegmentValue::Exact(n), 0.0)],
                BLACK.stroke_width(2),
            )));
        }
        for (k, name) in names.iter().enumerate() {
            let c = render::palette(k + 3);
            let col = RGBColor(c[0], c[1], c[2]);
            // The preferred band (from the first pair that has this angle).
            let mut preferred = String::new();
            if let Some(a) = pairs.iter().flat_map(|(_, q)| q.angles.iter()).find(|a| &a.name == name) {
                let [lo, hi] = [a.preferred_rad[0].to_degrees(), a.preferred_rad[1].to_degrees()];
                preferred = if (hi - lo).abs() < 0.5 {
                    format!("preferred {lo:.0}\u{b0} (dashed)")
                } else {
                    format!("preferred {lo:.0}\u{2013}{hi:.0}\u{b0} (band)")
                };
                if (hi - lo).abs() < 0.5 {
                    // A single preferred value: a dashed line of the angle's colour.
                    let _ = chart.draw_series(DashedLineSeries::new(
                        vec![(SegmentValue::Exact(0), lo), (SegmentValue::Exact(n), lo)],
                        14,
                        8,
                        col.stroke_width(3),
                    ));
                } else {
                    let _ = chart.draw_series(std::iter::once(Rectangle::new(
                        [(SegmentValue::Exact(0), lo), (SegmentValue::Exact(n), hi)],
                        col.mix(0.15).filled(),
                    )));
                }
            }
            let pts: Vec<(SegmentValue<i32>, f64)> = pairs
                .iter()
                .enumerate()
                .filter_map(|(i, (_, q))| {
                    q.angles
                        .iter()
                        .find(|a| &a.name == name)
                        .map(|a| (SegmentValue::CenterOf(i as i32), a.value_rad.to_degrees()))
                })
                .collect();
            let _ = chart.draw_series(LineSeries::new(pts.clone(), col.stroke_width(2)));
            if let Ok(s) = chart.draw_series(pts.iter().map(|(x, y)| Circle::new((x.clone(), *y), 7, col.filled()))) {
                s.label(format!("{name}; {preferred}")).legend(move |(x, y)| Circle::new((x + 10, y), 7, col.filled()));
            }
        }
        let _ = chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .label_font(("sans-serif", 18))
            .draw();
    });
    img
}

/// Song Fig. 7: the Pareto front, the chosen point and the schemes compared.
pub fn pareto(ab: &AbdominalView) -> RgbImage {
    let mut pts: Vec<[f64; 2]> = ab.front.clone();
    let scheme_pts: Vec<(String, [f64; 2])> = ab
        .schemes
        .iter()
        // The chosen set-up is drawn once, as the cross below (not also as a scheme triangle).
        .filter(|s| !s.name.starts_with("chosen"))
        .filter_map(|s| {
            let get = |n: &str| s.values.iter().find(|(k, _)| k == n).map(|(_, v)| *v);
            Some((s.name.clone(), [get(&ab.objectives[0])?, get(&ab.objectives[1])?]))
        })
        .collect();
    pts.extend(scheme_pts.iter().map(|s| s.1));
    pts.extend(ab.chosen);
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for p in &pts {
        x0 = x0.min(p[0]);
        x1 = x1.max(p[0]);
        y0 = y0.min(p[1]);
        y1 = y1.max(p[1]);
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    let (dx, dy) = ((x1 - x0).max(1e-6) * 0.08, (y1 - y0).max(1e-6) * 0.08);
    let mut img = canvas();
    render::draw(&mut img, |area| {
        let _ = area.fill(&WHITE);
        let Ok(mut chart) = ChartBuilder::on(area)
            .caption("Pareto front of the final population", ("sans-serif", 28).into_font().style(FontStyle::Bold))
            .margin(16)
            .x_label_area_size(70)
            .y_label_area_size(100)
            .build_cartesian_2d((x0 - dx)..(x1 + dx), (y0 - dy)..(y1 + dy))
        else {
            return;
        };
        let dir = |m: bool| if m { "minimised" } else { "maximised" };
        let _ = chart
            .configure_mesh()
            .x_desc(format!("{} ({})", ab.objectives[0], dir(ab.minimise[0])))
            .y_desc(format!("{} ({})", ab.objectives[1], dir(ab.minimise[1])))
            .label_style(("sans-serif", 18))
            .axis_desc_style(("sans-serif", 20))
            .draw();
        let mut front = ab.front.clone();
        front.sort_by(|a, b| a[0].total_cmp(&b[0]));
        if let Ok(s) = chart.draw_series(front.iter().map(|p| Circle::new((p[0], p[1]), 6, FEASIBLE.filled()))) {
            s.label("non-dominated set-ups").legend(|(x, y)| Circle::new((x + 10, y), 6, FEASIBLE.filled()));
        }
        for (k, (name, p)) in scheme_pts.iter().enumerate() {
            let c = render::palette(k + 4);
            let col = RGBColor(c[0], c[1], c[2]);
            if let Ok(s) = chart.draw_series(std::iter::once(TriangleMarker::new((p[0], p[1]), 12, col.filled()))) {
                s.label(name.clone()).legend(move |(x, y)| TriangleMarker::new((x + 10, y), 9, col.filled()));
            }
        }
        if let Some(c) = ab.chosen {
            if let Ok(s) = chart.draw_series(std::iter::once(Cross::new((c[0], c[1]), 14, CHOSEN.stroke_width(4)))) {
                s.label("chosen set-up").legend(|(x, y)| Cross::new((x + 10, y), 8, CHOSEN.stroke_width(3)));
            }
        }
        let _ = chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .label_font(("sans-serif", 18))
            .draw();
    });
    img
}

/// Song Fig. 9: the ports of the chosen scheme and of the comparison schemes on a coronal view of the body, with
/// the umbilicus, gallbladder and McBurney's point from the abdominal model.
pub fn layout(v: &Volume, a: &Anatomy, p: &PlanView) -> RgbImage {
    let (img, pr) = render::render(v, ViewKind::Coronal, 1.0, -200.0, 1300.0, None);
    let max_w = figures::FIGURE_W - 86 - 300;
    let s = (max_w as f64 / img.width() as f64).min(1000.0 / img.height() as f64);
    let w = (img.width() as f64 * s).round() as u32;
    let h = (img.height() as f64 * s).round() as u32;
    let mut img = image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle);
    let pr = render::Projector { px_mm: pr.px_mm / s, width: w, height: h, ..pr };
    let mut legend: Vec<(String, [u8; 3])> = Vec::new();
    render::draw(&mut img, |area| {
        if let Some(m) = &a.abdomen {
            for (name, q, c) in [
                ("umbilicus", m.umbilicus, [255, 255, 255]),
                ("gallbladder", m.gallbladder_centre, [60, 220, 90]),
                ("McBurney", m.mcburney, [255, 60, 60]),
            ] {
                let xy = pr.to_px(q);
                render::dot(area, xy, 7, c);
                render::label(area, name, (xy.0 + 10, xy.1 - 10), 17, c);
                legend.push((name.to_string(), c));
            }
        }
        let mut sets: Vec<(String, Vec<(String, crate::volume::Vec3)>)> =
            vec![("chosen".into(), p.ports.iter().map(|q| (q.role.clone(), q.position)).collect())];
        if let Some(ab) = &p.abdominal {
            for sc in ab.schemes.iter().skip(1).filter(|sc| !sc.ports.is_empty()) {
                sets.push((sc.name.clone(), sc.ports.clone()));
            }
        }
        for (k, (name, ports)) in sets.iter().enumerate() {
            let c = if k == 0 { figures::PORT } else { render::palette(k + 4) };
            for (role, q) in ports {
                let xy = pr.to_px(*q);
                if k == 0 {
                    render::dot(area, xy, 9, c);
                } else {
                    let _ = area.draw(&TriangleMarker::new(xy, 9, RGBColor(c[0], c[1], c[2]).filled()));
                }
                if k == 0 {
                    render::label(area, role, (xy.0 + 12, xy.1 + 4), 16, c);
                }
            }
            legend.push((format!("ports: {name}"), c));
        }
    });
    let ax_h = Axis {
        label: "x (mm, LPS): patient right  \u{2190}  \u{2192}  patient left".into(),
        offset: -pr.min[0] / pr.px_mm,
        scale: 1.0 / pr.px_mm,
    };
    let ax_v = Axis { label: "z (mm, LPS): superior up".into(), offset: pr.max[2] / pr.px_mm, scale: -1.0 / pr.px_mm };
    figures::frame(&img, "Port layout on the body (coronal MIP)", Some((&ax_h, &ax_v)), None, 50.0, &legend)
}

/// The robustness chart of one pair: the minimum inter-arm clearance after each perturbation (the arms re-posed at
/// the moved ports), against the acceptable minimum; perturbations after which the set-up is not feasible are red,
/// those that could not be checked (off the fitted curve, a space not fitted) are marked.
pub fn robustness(r: &RobustnessView, min_clearance_mm: f64) -> RgbImage {
    let n = r.rows.len().max(1) as i32;
    let ymax = r.rows.iter().filter_map(|o| o.clearance_mm).fold(min_clearance_mm, f64::max).max(1.0) * 1.15;
    let ymin = r.rows.iter().filter_map(|o| o.clearance_mm).fold(0.0f64, f64::min) * 1.15;
    let labels: Vec<String> = r.rows.iter().map(|o| o.short.clone()).collect();
    let mut img = canvas();
    render::draw(&mut img, |area| {
        let _ = area.fill(&WHITE);
        let title = format!("Robustness of pair {}: clearance after each perturbation (arms re-posed)", r.label);
        let axes = Axes {
            title: &title,
            title_size: 26,
            labels: &labels,
            label_size: 15,
            y: ymin..ymax,
            y_desc: "minimum inter-arm distance over the targets (mm)",
            x_desc: "R / L: the robot's right / left instrument's port moved -mm medially or +mm laterally along its ICS, or to ICS k; LAD moved 10 mm",
        };
        let Some(mut chart) = category_axes(area, &axes) else { return };
        let mut legend = [false; 3];
        for (i, o) in r.rows.iter().enumerate() {
            let i = i as i32;
            let (v, col, which, name) = match o.clearance_mm {
                Some(v) if o.feasible => (v, FEASIBLE, 0, "feasible"),
                Some(v) => (v, RGBColor(200, 50, 50), 1, "not feasible"),
                None => (ymax * 0.04, INFEASIBLE, 2, "not checked (off the fitted curve or space)"),
            };
            let mut rect =
                Rectangle::new([(SegmentValue::Exact(i), 0.0), (SegmentValue::Exact(i + 1), v)], col.filled());
            rect.set_margin(0, 0, 4, 4);
            if let Ok(s) = chart.draw_series(std::iter::once(rect)) {
                if !legend[which] {
                    legend[which] = true;
                    s.label(name).legend(move |(x, y)| Rectangle::new([(x, y - 8), (x + 20, y + 8)], col.filled()));
                }
            }
        }
        let c = RGBColor(200, 30, 30);
        if let Ok(s) = chart.draw_series(DashedLineSeries::new(
            vec![(SegmentValue::Exact(0), min_clearance_mm), (SegmentValue::Exact(n), min_clearance_mm)],
            12,
            8,
            c.stroke_width(3),
        )) {
            s.label(format!("acceptable minimum {min_clearance_mm:.0} mm"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
        }
        let _ = chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .label_font(("sans-serif", 17))
            .draw();
    });
    img
}
