//! report: the per-patient PDF a surgeon reads, and each of its figures as a PNG.
//!
//! A pure function ([`build`]) from typed artifacts (the study's metadata and volume, the segmentation, the fitted
//! anatomy, the plan when there is one, every stage's warnings, and the options) to a [`Report`]: the PDF bytes, the
//! figures, and a JSON summary. The pipeline runner writes them to `OUT/report/`.
//!
//! What the PDF holds, in order:
//! 1. **Summary** (page 1): patient and study (or nothing identifying with `anonymise`), procedure, scan date,
//!    tool version, seed, configuration hash; the recommended ports in words and LPS mm and the verification
//!    result, or a plain statement that no plan is available and why; every warning any stage raised.
//! 2. **Plan figures** (with a plan): the ranked ICS pairs (normalised overall index with the spread over restarts,
//!    infeasible pairs marked), clearance against the acceptable minimum, angles against their preferred values,
//!    CGCI per pair; for the abdominal procedure the Pareto front, the chosen scheme against schemes I and II, and
//!    the port layout.
//! 3. **CT figures**: the coronal bone MIP and a shaded 3D view of the rib cage with ribs numbered, ICS curves, LIMA,
//!    LAD, ports and the arms' capsules; an axial slice through each port (or through representative spaces).
//! 4. **Anatomy tables**: ribs found and how each was numbered; the ICS curves with their width and depth.
//!
//! Determinism: the same inputs give the same bytes. The only date in the file is [`ReportOptions::date`] (the
//! caller pins it: by default the scan date), and the PDF's document ID is derived from the configuration hash.
//! Plans are drawn through [`view::PlanView`], so the drawing code does not depend on the plan stages' schemas.

pub mod adapt;
pub mod charts;
pub mod figures;
pub mod pdf;
pub mod view;

use image::RgbImage;
use ndarray::Array3;
use serde::Serialize;

use crate::fit::Anatomy;
use crate::ingest::StudyMeta;
use crate::labels::Side;
use crate::procedure::ProcedureKind;
use crate::segment::RibsReport;
use crate::volume::{Vec3, Volume};
use pdf::{Layout, PdfDate, BLACK, GREEN, RED};
pub use view::{PlanStatus, PlanView};

/// Format version of `OUT/report/` (the PDF's layout, figure names, `summary.json`); bump when any changes.
pub const REPORT_FORMAT_VERSION: u32 = 1;

/// Errors of the report stage.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("PDF serialisation failed: {0}")]
    Pdf(String),
    #[error("bad report date {0:?}: expected YYYY-MM-DD or YYYYMMDD")]
    Date(String),
}

/// How to render.
#[derive(Debug, Clone, Serialize)]
pub struct ReportOptions {
    /// Leave out the patient's name, ID, age and sex (and the study UID).
    pub anonymise: bool,
    /// The PDF's creation date. The runner passes `--date`, else `SOURCE_DATE_EPOCH`, else the scan date.
    pub date: PdfDate,
    /// Procedure name and kind (from the procedure file).
    pub procedure_name: String,
    pub procedure_kind: ProcedureKind,
    pub procedure_description: String,
    /// The configuration hash printed in the header: the plan stage's key when there is a plan, else fit's.
    pub config_key: String,
    pub tool_version: String,
}

/// The warnings of one stage.
#[derive(Debug, Clone, Serialize)]
pub struct StageWarnings {
    pub stage: String,
    pub warnings: Vec<String>,
}

/// Everything the report reads.
#[derive(Debug)]
pub struct ReportInput<'a> {
    pub volume: &'a Volume,
    pub meta: &'a StudyMeta,
    pub labels: &'a Array3<u8>,
    pub ribs: &'a RibsReport,
    pub anatomy: &'a Anatomy,
    pub plan: &'a PlanStatus,
    /// Every stage's warnings, in pipeline order.
    pub warnings: &'a [StageWarnings],
    pub options: &'a ReportOptions,
}

/// The rendered report.
#[derive(Debug)]
pub struct Report {
    pub pdf: Vec<u8>,
    /// (file stem, image): written as `OUT/report/<stem>.png`.
    pub figures: Vec<(String, RgbImage)>,
    pub summary: serde_json::Value,
    /// The PDF's text by page (what the layout drew), for the summary and tests.
    pub text: Vec<Vec<String>>,
    /// Wall-clock seconds per part.
    pub timings_s: std::collections::BTreeMap<String, f64>,
}

fn lps(p: Vec3) -> String {
    format!("({:.1}, {:.1}, {:.1})", p[0], p[1], p[2])
}

fn or_dash(s: &str) -> String {
    if s.trim().is_empty() {
        "\u{2014}".into()
    } else {
        s.trim().to_string()
    }
}

/// DICOM `YYYYMMDD` as `YYYY-MM-DD` (as given when it does not parse).
pub fn dicom_date(s: &str) -> String {
    PdfDate::from_dicom(s).map(|d| d.iso_day()).unwrap_or_else(|| or_dash(s))
}

/// DICOM person name `Family^Given^...` as "Given Family".
fn person_name(s: &str) -> String {
    let parts: Vec<&str> = s.split('^').map(str::trim).filter(|p| !p.is_empty()).collect();
    match parts.len() {
        0 => "\u{2014}".into(),
        1 => parts[0].to_string(),
        _ => format!("{} {}", parts[1..].join(" "), parts[0]),
    }
}

/// Build the report.
pub fn build(input: &ReportInput) -> Result<Report, ReportError> {
    let o = input.options;
    let m = input.meta;
    let plan = match input.plan {
        PlanStatus::Present(p) => Some(p.as_ref()),
        PlanStatus::Absent(_) => None,
    };
    let footer = if o.anonymise {
        format!(
            "portplan {}: {} (anonymised); a planning aid, to be checked against the CT",
            o.tool_version, o.procedure_name
        )
    } else {
        format!(
            "portplan {}, {}, ID {}: a planning aid; check against the CT",
            o.tool_version,
            person_name(&m.patient_name),
            or_dash(&m.patient_id)
        )
    };
    let mut l = Layout::new(&footer);
    let mut figures: Vec<(String, RgbImage)> = Vec::new();
    let mut timings = std::collections::BTreeMap::new();
    let mut clock = std::time::Instant::now();
    let mut lap = |name: &str| {
        timings.insert(name.to_string(), clock.elapsed().as_secs_f64());
        clock = std::time::Instant::now();
    };

    // ---- Page 1: summary.
    l.paragraph_styled(&format!("Port plan: {}", o.procedure_name), 18.0, true, pdf::ACCENT, 0.0);
    if !o.procedure_description.is_empty() {
        l.paragraph_styled(&o.procedure_description, 9.0, false, pdf::GREY, 0.0);
    }
    l.space(4.0);
    let mut rows: Vec<Vec<String>> = Vec::new();
    if o.anonymise {
        rows.push(vec!["Patient".into(), "anonymised (name, ID, age and sex left out)".into()]);
    } else {
        rows.push(vec!["Patient".into(), person_name(&m.patient_name)]);
        rows.push(vec!["Patient ID".into(), or_dash(&m.patient_id)]);
        rows.push(vec!["Sex, age".into(), format!("{}, {}", or_dash(&m.patient_sex), or_dash(&m.patient_age))]);
    }
    rows.push(vec!["Scan date".into(), dicom_date(&m.study_date)]);
    rows.push(vec![
        "Study / series".into(),
        format!("{} / {}", or_dash(&m.study_description), or_dash(&m.series_description)),
    ]);
    let g = &input.volume.geometry;
    rows.push(vec![
        "CT".into(),
        format!(
            "{}, {} slices, {}x{} px, {:.3} x {:.3} x {:.3} mm voxels, kernel {}, patient position {}",
            [m.modality.trim(), m.manufacturer.trim(), m.model.trim()]
                .iter()
                .filter(|s| !s.is_empty())
                .copied()
                .collect::<Vec<_>>()
                .join(" "),
            g.dims[2],
            g.dims[0],
            g.dims[1],
            g.spacing[0],
            g.spacing[1],
            g.spacing[2],
            or_dash(&m.convolution_kernel),
            or_dash(&m.patient_position)
        ),
    ]);
    rows.push(vec!["Procedure".into(), format!("{} ({:?})", o.procedure_name, o.procedure_kind).to_lowercase()]);
    rows.push(vec!["Tool version".into(), format!("portplan {}", o.tool_version)]);
    rows.push(vec![
        "Seed".into(),
        plan.and_then(|p| p.seed).map(|s| s.to_string()).unwrap_or_else(|| "\u{2014} (no plan)".into()),
    ]);
    rows.push(vec!["Configuration hash".into(), o.config_key.clone()]);
    rows.push(vec!["Report date".into(), o.date.iso_day()]);
    l.table(&["", ""], &rows, &[1.0, 3.6], 8.5);

    l.heading("Recommended ports", 60.0);
    match (plan, input.plan) {
        (Some(p), _) if !p.ports.is_empty() => {
            let items: Vec<String> = p
                .ports
                .iter()
                .enumerate()
                .map(|(n, port)| {
                    format!("P{}  {}: {}; LPS {} mm", n + 1, port.role, port.description, lps(port.position))
                })
                .collect();
            l.bullets(&items, BLACK);
            match &p.verification {
                Some(v) => {
                    let (word, col) = if v.passed { ("PASSED", GREEN) } else { ("FAILED", RED) };
                    l.paragraph_styled(&format!("Verification: {word}"), 10.5, true, col, 0.0);
                    l.bullets(&v.details, BLACK);
                }
                None => l.paragraph_styled("Verification: not run by the plan stage.", 10.0, true, RED, 0.0),
            }
        }
        (Some(p), _) => {
            l.paragraph_styled(
                "The plan stage ran but found no feasible set-up: no ports are recommended.",
                10.5,
                true,
                RED,
                0.0,
            );
            let why: Vec<String> =
                p.pairs.iter().filter(|q| !q.reason.is_empty()).map(|q| format!("{}: {}", q.label, q.reason)).collect();
            if !why.is_empty() {
                l.paragraph(&format!("What stopped each of the {} candidate pairs (most violated constraint of its least violating start):", p.pairs.len()));
                l.bullets(&why, BLACK);
            }
        }
        (None, PlanStatus::Absent(why)) => {
            l.paragraph_styled(&format!("No plan is available: {why}"), 10.5, true, RED, 0.0);
            l.paragraph(
                "The pages below show the anatomy the planner would work from (ribs, intercostal spaces, reference \
                 lines, LIMA and LAD); no port is recommended.",
            );
        }
        (None, PlanStatus::Present(_)) => unreachable!("plan is Some when present"),
    }

    l.heading("Warnings", 30.0);
    let mut all: Vec<String> = Vec::new();
    for s in input.warnings {
        for w in &s.warnings {
            all.push(format!("{}: {}", s.stage, w));
        }
    }
    if let Some(p) = plan {
        for w in &p.warnings {
            let line = format!("plan: {w}");
            if !all.contains(&line) {
                all.push(line);
            }
        }
    }
    if all.is_empty() {
        l.paragraph("No stage raised a warning.");
    } else {
        l.paragraph(&format!("{} warning(s), by stage:", all.len()));
        l.bullets(&all, [120, 40, 0]);
    }
    provenance(&mut l, input.anatomy);

    // ---- Plan figures.
    if let Some(p) = plan {
        if p.pairs.is_empty() && p.abdominal.is_none() {
            l.heading("Candidate port pairs", 300.0);
            l.paragraph("The plan lists no candidate pairs.");
        } else if !p.pairs.is_empty() {
            l.heading("Candidate port pairs", 120.0);
            let rows: Vec<Vec<String>> = charts::ordered(p)
                .iter()
                .map(|(i, q)| {
                    let f =
                        |v: Option<f64>, d: usize| v.map(|x| format!("{x:.d$}")).unwrap_or_else(|| "\u{2014}".into());
                    vec![
                        format!("{}{}", q.label, if p.chosen_pair == Some(*i) { " (chosen)" } else { "" }),
                        if q.feasible { "yes".into() } else { "no".into() },
                        f(q.index, 3),
                        f(q.clearance_mm, 1),
                        f(q.cgci, 3),
                        if q.feasible { String::new() } else { q.reason.clone() },
                    ]
                })
                .collect();
            l.table(
                &["pair (R / L ICS)", "feasible", "index", "clearance mm", "CGCI", "why infeasible"],
                &rows,
                &[1.3, 0.8, 0.7, 1.0, 0.7, 4.0],
                7.5,
            );
            l.ensure(300.0);
            let f = charts::ranked_pairs(p);
            l.figure(&f, 300.0, "Ranked ICS pairs (Azimian Fig. 4): normalised overall index, higher is better; error bars span the restarts; infeasible pairs are grey, hatched and marked.");
            figures.push(("pairs_index".into(), f));
            let f = charts::clearance(p);
            l.figure(&f, 300.0, &format!("Clearance per pair (Azimian Fig. 5): minimum distance between the arms (and to the body) over the targets, against the acceptable minimum of {:.0} mm.", p.min_clearance_mm));
            figures.push(("pairs_clearance".into(), f));
            if p.pairs.iter().any(|q| !q.angles.is_empty()) {
                let f = charts::angles(p);
                l.figure(&f, 300.0, "Angles per pair against their preferred ranges (shaded).");
                figures.push(("pairs_angles".into(), f));
            }
            if p.pairs.iter().any(|q| q.cgci.is_some()) {
                let f = charts::cgci(p);
                l.figure(&f, 300.0, "Combined global conditioning index (CGCI) per pair (higher is more dexterous).");
                figures.push(("pairs_cgci".into(), f));
            }
        }
        if let Some(ab) = &p.abdominal {
            l.heading("Abdominal plan", 300.0);
            if !ab.front.is_empty() {
                let f = charts::pareto(ab);
                l.figure(&f, 330.0, "Pareto front of the final population (Song Fig. 7); the chosen set-up and the comparison schemes are marked.");
                figures.push(("pareto".into(), f));
            }
            if !ab.schemes.is_empty() {
                l.subheading("The chosen scheme against schemes I and II (Song Table 5)");
                let cols: Vec<String> = ab.schemes[0].values.iter().map(|(n, _)| n.clone()).collect();
                let mut header: Vec<&str> = vec!["scheme"];
                header.extend(cols.iter().map(|s| s.as_str()));
                let rows: Vec<Vec<String>> = ab
                    .schemes
                    .iter()
                    .map(|s| {
                        let mut r = vec![s.name.clone()];
                        r.extend(s.values.iter().map(|(_, v)| {
                            if v.is_finite() {
                                format!("{v:.3}")
                            } else {
                                "\u{2014}".into()
                            }
                        }));
                        r
                    })
                    .collect();
                let widths: Vec<f32> = std::iter::once(1.6).chain(cols.iter().map(|_| 1.0)).collect();
                l.table(&header, &rows, &widths, 8.5);
            }
            let f = charts::layout(input.volume, input.anatomy, p);
            l.figure(&f, 330.0, "Port layout (Song Fig. 9) on a coronal view of the body: the chosen scheme's ports, and schemes I and II for comparison.");
            figures.push(("port_layout".into(), f));
        }
    }

    lap("summary_and_charts");
    // ---- CT figures.
    l.page_break();
    l.heading("The rib cage, targets and ports on the CT", 330.0);
    let cor = figures::coronal(input.volume, input.labels, input.ribs, input.anatomy, plan);
    l.figure(&cor, 560.0, "Coronal maximum-intensity projection of the bone, ribs coloured by number (L = patient left, R = right, at each rib's lateral end), the fitted ICS curves from the sternal border to the mid-axillary line, the reference lines, and LIMA and LAD with their target points. With a plan: ports P1.. (see page 1), instrument paths and the arms' capsules.");
    figures.push(("coronal".into(), cor));
    lap("coronal");
    let obl = figures::oblique(input.volume, input.labels, input.ribs, input.anatomy, plan);
    l.figure(&obl, 560.0, "Shaded 3D rendering of the bony thorax from the front-left (35\u{b0} oblique, 15\u{b0} from above) with the same overlays; the scale bar holds at the depth of the rib cage's centre.");
    figures.push(("rib_cage_3d".into(), obl));
    lap("oblique");
    for (name, z, title, focus) in axial_levels(input.anatomy, plan) {
        let img = figures::axial(input.volume, input.labels, input.anatomy, plan, z, &title, focus);
        l.figure(&img, 330.0, &format!("{title}. Ribs tinted by number; dots: ICS curve samples within 2.5 mm of the slice; LIMA green, LAD red; instrument paths projected onto the slice."));
        figures.push((name, img));
    }

    lap("axial");
    // ---- Anatomy tables.
    l.page_break();
    anatomy_tables(&mut l, input.ribs, input.anatomy);

    let text = l.text();
    let pages = l.page_count();
    let title = if o.anonymise {
        format!("portplan {} report (anonymised)", o.procedure_name)
    } else {
        format!("portplan {} report: {}", o.procedure_name, person_name(&m.patient_name))
    };
    let pdf = l.finish(&title, o.date, &o.config_key).map_err(ReportError::Pdf)?;
    lap("pdf");
    let summary = serde_json::json!({
        "format_version": REPORT_FORMAT_VERSION,
        "procedure": o.procedure_name,
        "anonymised": o.anonymise,
        "scan_date": dicom_date(&m.study_date),
        "report_date": o.date.iso_day(),
        "config_key": o.config_key,
        "pages": pages,
        "plan": match input.plan {
            PlanStatus::Present(p) => serde_json::json!({
                "ports": p.ports,
                "verification": p.verification,
                "chosen_pair": p.chosen_pair.and_then(|i| p.pairs.get(i)).map(|q| q.label.clone()),
            }),
            PlanStatus::Absent(why) => serde_json::json!({ "absent": why }),
        },
        "warnings": input.warnings,
        "figures": figures.iter().map(|(n, i)| serde_json::json!({"name": format!("{n}.png"), "width": i.width(), "height": i.height()})).collect::<Vec<_>>(),
    });
    Ok(Report { pdf, figures, summary, text, timings_s: timings })
}

/// Where the targets came from, in words.
fn provenance(l: &mut Layout, a: &Anatomy) {
    l.heading("Targets", 30.0);
    let mut items = Vec::new();
    for (name, t) in [("LIMA", &a.lima), ("LAD", &a.lad)] {
        items.push(match t {
            Some(t) => format!(
                "{name}: {} target points; {}",
                t.targets.len(),
                match &t.provenance {
                    crate::fit::Provenance::Automatic(how) => format!("estimated from the CT ({how})"),
                    crate::fit::Provenance::Markups(path) => format!("from the surgeon's markups file {path}"),
                }
            ),
            None => format!("{name}: not found"),
        });
    }
    if let Some(h) = &a.heart {
        items.push(format!("Heart: {:.0} ml, apex at LPS {} mm ({})", h.volume_ml, lps(h.apex), h.source));
        let cal = &a.coronary_calcium;
        items.push(if cal.is_empty() {
            format!("Coronary calcium: none found (>= {} HU)", a.coronary_calcium_threshold_hu)
        } else {
            let on = cal.iter().filter(|d| d.on_lad).count();
            let nearest =
                cal.iter().filter(|d| !d.on_lad).filter_map(|d| d.distance_to_lad_mm).fold(f64::INFINITY, f64::min);
            format!(
                "Coronary calcium (>= {} HU): {} deposit(s), {:.0} mm3, the largest at LPS {} mm; {on} on the LAD \
                 (guiding it), the nearest other {nearest:.0} mm from it (the other coronary arteries)",
                a.coronary_calcium_threshold_hu,
                cal.len(),
                cal.iter().map(|d| d.volume_mm3).sum::<f64>(),
                lps(cal[0].centroid)
            )
        });
    }
    l.bullets(&items, BLACK);
}

/// The axial slices to show: one through each port, or with no plan through the left 3rd and 5th ICS.
fn axial_levels(a: &Anatomy, plan: Option<&PlanView>) -> Vec<(String, f64, String, Option<Vec3>)> {
    if let Some(p) = plan {
        if !p.ports.is_empty() {
            return p
                .ports
                .iter()
                .enumerate()
                .map(|(n, port)| {
                    (
                        format!("axial_port{}", n + 1),
                        port.position[2],
                        format!(
                            "Axial slice through P{} ({}): {}",
                            n + 1,
                            port.role,
                            // The title takes the position ("left 3rd ICS, 2.6 cm lateral to the AAL"); the
                            // guideline and the active constraints stay in the caption.
                            port.description.split(" (").next().unwrap_or(&port.description)
                        ),
                        Some(port.position),
                    )
                })
                .collect();
        }
    }
    let mut out = Vec::new();
    for k in [3u8, 5] {
        if let Some(c) = a.ics(Side::Left, k) {
            let q = c.point(0.5);
            out.push((
                format!("axial_left_ics{k}"),
                q[2],
                format!("Axial slice through the left {} ICS (its middle)", crate::fit::ics::ordinal(k)),
                None,
            ));
        }
    }
    if out.is_empty() {
        if let Some(c) = a.ics.first() {
            let q = c.point(0.5);
            out.push((
                "axial_ics".into(),
                q[2],
                format!("Axial slice through the {} {} ICS", c.side.name(), crate::fit::ics::ordinal(c.number)),
                None,
            ));
        }
    }
    out
}

fn anatomy_tables(l: &mut Layout, ribs: &RibsReport, a: &Anatomy) {
    l.heading("Ribs found", 60.0);
    let mut rs: Vec<_> = ribs.ribs.iter().collect();
    rs.sort_by_key(|r| (r.side, r.number.unwrap_or(99)));
    let rows: Vec<Vec<String>> = rs
        .iter()
        .map(|r| {
            vec![
                r.side.name().to_string(),
                r.number.map(|n| n.to_string()).unwrap_or_else(|| "unnumbered".into()),
                format!("{:.2}", r.confidence),
                format!("{:.1}", r.voxel_count as f64 * 1e-3),
                r.reason.clone(),
            ]
        })
        .collect();
    if rows.is_empty() {
        l.paragraph("No ribs were found.");
    } else {
        l.table(
            &["side", "number", "confidence", "k voxels", "how it was numbered"],
            &rows,
            &[0.7, 0.9, 0.9, 0.8, 5.0],
            7.5,
        );
    }
    l.heading("Intercostal spaces (port loci)", 60.0);
    let mut cs: Vec<_> = a.ics.iter().collect();
    cs.sort_by_key(|c| (c.side, c.number));
    let rows: Vec<Vec<String>> = cs
        .iter()
        .map(|c| {
            let widths: Vec<f64> = c.samples.iter().filter_map(|s| s.width_mm).collect();
            let depths: Vec<f64> = c.samples.iter().filter_map(|s| s.depth_mm).collect();
            let range = |v: &[f64]| {
                if v.is_empty() {
                    "\u{2014}".to_string()
                } else {
                    let (lo, hi) = v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |m, &x| (m.0.min(x), m.1.max(x)));
                    format!("{lo:.0}\u{2013}{hi:.0}")
                }
            };
            let crossings: Vec<String> = c.crossings.iter().map(|x| format!("{} at u={:.2}", x.line, x.u)).collect();
            vec![
                format!("{} {}", c.side.name(), crate::fit::ics::ordinal(c.number)),
                format!("{:.0}", c.length_mm),
                range(&widths),
                range(&depths),
                crossings.join(", "),
            ]
        })
        .collect();
    if rows.is_empty() {
        l.paragraph("No intercostal space was fitted.");
    } else {
        l.table(
            &["ICS", "length mm", "width mm", "skin depth mm", "reference lines crossed"],
            &rows,
            &[1.1, 0.9, 0.9, 1.1, 3.0],
            7.5,
        );
    }
}
