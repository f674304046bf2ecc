//! report: the per-patient PDF a surgeon reads, and each of its figures as a PNG.
//!
//! A pure function ([`build`]) from typed artifacts (the study's metadata and volume, the segmentation, the fitted
//! anatomy, the plan when there is one, every stage's warnings, and the options) to a [`Report`]: the PDF bytes, the
//! figures, and a JSON summary. The pipeline runner writes them to `OUT/report/`.
//!
//! What the PDF holds, in order:
//! 1. **Summary** (page 1): patient and study (or nothing identifying with `anonymise`), procedure, scan date,
//!    tool version, seed, configuration hash; then the warning boxes (a red box: findings to read before the
//!    ports; a plan that failed its verification is "not recommended" there, with the failed check's values and
//!    what to do); the ports as a surgeon marks them (sides named: "robot's right instrument: patient's left 2nd
//!    ICS"; the skin incision in LPS mm, its distances along the skin from the anterior midline and the sternal
//!    notch ([`landmarks`]), the ICS counted from the sternal angle, the deep point) and the verification, or a
//!    plain statement that no plan is available and why; every warning any stage raised (for a procedure other
//!    than CABG, without the fit stage's LIMA/LAD/heart ones).
//! 2. **Plan figures** (with a plan): the ranked ICS pairs (normalised overall index with the spread over restarts,
//!    infeasible pairs marked), clearance against the acceptable minimum, angles against their preferred values,
//!    CGCI per pair (angles on an axis that holds the negative ones); for the abdominal procedure the Pareto front, the chosen scheme against schemes I and II, and
//!    the port layout.
//! 3. **Incision sites** (CABG with a plan): the chest surface from the front-left, ribs through the skin, the
//!    incisions, the midline and the notch, a scale bar; under it a table of the ports as labelled on it (where,
//!    the distances along the skin from the midline and the notch, the depth of the deep point).
//! 4. **CT figures**: the coronal bone MIP and a shaded 3D view of the rib cage with ribs numbered, ICS curves, LIMA,
//!    LAD, ports and the arms' capsules; an axial slice through each port (or through representative spaces).
//! 5. **Anatomy tables**: ribs found (volumes in ml) and how each was numbered; the ICS curves with their width and depth.
//!
//! Pages: the sections flow on without forced page breaks; figures are packed onto pages by the rule of
//! [`pdf::Layout::figure`] (two figures share a page at a common scale down to [`pdf::MIN_FIGURE_SCALE`], a figure
//! alone on its page takes the column width, headings stay with their figure, what follows a figure flows under
//! it), so that no page holds a single figure above a blank half page. `summary.json` records how each page is
//! used (`layout`: its blocks and the fraction of its height, [`pdf::PageUse`]).
//!
//! Determinism: the same inputs give the same bytes. The only date in the file is [`ReportOptions::date`] (the
//! caller pins it: by default the scan date), and the PDF's document ID is derived from the configuration hash.
//! Plans are drawn through [`view::PlanView`], so the drawing code does not depend on the plan stages' schemas.

pub mod adapt;
pub mod charts;
pub mod figures;
pub mod landmarks;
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
pub use view::{PlanStatus, PlanView, RobustnessView};

/// Format version of `OUT/report/` (the PDF's layout, figure names, `summary.json`); bump when any changes.
pub const REPORT_FORMAT_VERSION: u32 = 3;

/// Errors of the report stage.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("PDF serialisation failed: {0}")]
    Pdf(String),
    #[error("bad report date {0:?}: expected YYYY-MM-DD or YYYYMMDD")]
    Date(String),
}

/// The run finished and wrote its report, but recommends no ports: the plan failed its verification, found no
/// feasible set-up, or is absent. `run` and `report` end with this error (exit code
/// [`crate::error::EXIT_NOT_RECOMMENDED`]) after writing every file.
#[derive(Debug, thiserror::Error)]
#[error("the report recommends no ports: {reason} (see {report})")]
pub struct NotRecommended {
    pub reason: String,
    pub report: String,
}

impl NotRecommended {
    /// From a report stage's `summary.json`; None when its ports are recommended.
    pub fn from_summary(summary: &serde_json::Value, report: &std::path::Path) -> Option<NotRecommended> {
        if summary["plan"]["recommended"].as_bool() == Some(true) {
            return None;
        }
        let reason = summary["plan"]["not_recommended_because"]
            .as_str()
            .or(summary["plan"]["absent"].as_str())
            .unwrap_or("no plan")
            .to_string();
        Some(NotRecommended { reason, report: report.display().to_string() })
    }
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
    /// How each page is used (its blocks and the fraction of its height), also in `summary.json` as `layout`.
    pub layout: Vec<pdf::PageUse>,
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
    // Only what the procedure has: an abdominal report draws no LIMA, LAD, heart or coronary calcium (the fit
    // stage estimates them whatever the procedure).
    let abdominal_anatomy;
    let anatomy: &Anatomy = if o.procedure_kind == ProcedureKind::Cabg {
        input.anatomy
    } else {
        abdominal_anatomy =
            Anatomy { lima: None, lad: None, heart: None, coronary_calcium: vec![], ..input.anatomy.clone() };
        &abdominal_anatomy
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
    // The study table: the short items two to a row, then the CT and the configuration hash on rows of their own
    // (page 1 must hold the study, the warnings and both ports in full).
    let mut short: Vec<[String; 2]> = Vec::new();
    if o.anonymise {
        short.push(["Patient".into(), "anonymised (name, ID, age and sex left out)".into()]);
    } else {
        short.push(["Patient".into(), person_name(&m.patient_name)]);
        short.push(["Patient ID".into(), or_dash(&m.patient_id)]);
        short.push(["Sex, age".into(), format!("{}, {}", or_dash(&m.patient_sex), or_dash(&m.patient_age))]);
    }
    short.push(["Scan date".into(), dicom_date(&m.study_date)]);
    short.push([
        "Study / series".into(),
        format!("{} / {}", or_dash(&m.study_description), or_dash(&m.series_description)),
    ]);
    short.push(["Procedure".into(), format!("{} ({:?})", o.procedure_name, o.procedure_kind).to_lowercase()]);
    short.push(["Tool version".into(), format!("portplan {}", o.tool_version)]);
    short.push([
        "Seed".into(),
        plan.and_then(|p| p.seed).map(|s| s.to_string()).unwrap_or_else(|| "\u{2014} (no plan)".into()),
    ]);
    short.push(["Report date".into(), o.date.iso_day()]);
    let paired: Vec<Vec<String>> = short
        .chunks(2)
        .map(|c| {
            let mut row = c[0].to_vec();
            row.extend(c.get(1).cloned().unwrap_or_default());
            row
        })
        .collect();
    l.table(&["", "", "", ""], &paired, &[1.0, 1.6, 1.0, 1.6], 8.5);
    let mut rows: Vec<Vec<String>> = Vec::new();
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
    rows.push(vec!["Configuration hash".into(), o.config_key.clone()]);
    l.table(&["", ""], &rows, &[1.0, 4.2], 8.5);

    // Page-1 warning boxes, right under the study table, above the ports: the rib-numbering flag (the ports' rib
    // numbers are not sure: count the ribs on the CT first) and the plan's "not recommended" below.
    let landmarks = landmarks::find(input.labels, &input.volume.geometry, &input.anatomy.body);
    let port_marks: Vec<Option<landmarks::PortMarks>> = plan
        .map(|p| p.ports.iter().map(|q| q.skin.map(|s| landmarks::marks(&input.anatomy.body, &landmarks, s))).collect())
        .unwrap_or_default();
    if let Some(alert) = plan.and_then(|p| p.numbering_alert.as_ref()) {
        // The box's title already says it; the flag's message (also a plan warning) starts with the same words.
        let text = alert.strip_prefix("RIB NUMBERING NOT SURE:").map(str::trim_start).unwrap_or(alert);
        let mut chars = text.chars();
        let text: String = chars.next().map(|c| c.to_uppercase().chain(chars).collect()).unwrap_or_default();
        l.warning_box("RIB NUMBERING NOT SURE", &[text]);
    }
    match (plan, input.plan) {
        (Some(p), _) if !p.ports.is_empty() => {
            let recommended = p.recommended();
            if let Some(why) = p.not_recommended_because() {
                let mut items = vec![format!("Not recommended: {why}.")];
                if let Some(v) = &p.verification {
                    items.extend(v.advice.iter().map(|a| format!("What to do: {a}")));
                }
                l.warning_box("PORTS NOT RECOMMENDED", &items);
                l.heading("Set-up found (NOT recommended; shown for review only)", 60.0);
            } else {
                l.heading("Recommended ports", 60.0);
                if let Some(tie) = &p.tie {
                    l.paragraph_styled(&format!("Tie. {tie}"), 9.5, true, BLACK, 0.0);
                }
                if let Some(r) = p.robustness.first() {
                    let (col, words) = if r.fragile { (RED, "Robustness: FRAGILE.") } else { (BLACK, "Robustness.") };
                    l.paragraph_styled(
                        &format!("{words} {} (the table \"Robustness of the best pairs\" below).", r.summary),
                        9.0,
                        r.fragile,
                        col,
                        0.0,
                    );
                }
            }
            if p.pairs.is_empty() {
                l.paragraph("Sides: \"robot's left/right\" names the robot's instrument arm; \"patient's left/right\" and \"to the patient's left\" are the patient's sides.");
            } else {
                l.paragraph(
                    "Sides: \"robot's right/left instrument\" names the robot's arm; \"patient's left\" is the \
                     patient's side (both CABG ports are in the patient's left chest). Mark the skin incision; the \
                     deep point is where the port's remote centre sits in the intercostal space.",
                );
            }
            for (n, port) in p.ports.iter().enumerate() {
                let colour = if recommended { BLACK } else { pdf::GREY };
                l.paragraph_styled(
                    &format!("P{}  {}: {}", n + 1, port.role, port.description),
                    10.0,
                    true,
                    colour,
                    0.0,
                );
                let mut rows = Vec::new();
                match (&port.skin, port_marks.get(n).and_then(|m| m.as_ref())) {
                    (Some(sk), Some(m)) => {
                        let mut words = vec![format!("LPS {} mm", lps(*sk))];
                        if let Some(d) = m.from_midline_along_skin_mm {
                            words.push(format!("{d:.0} mm from the anterior midline along the skin"));
                        }
                        // Chest ports are measured from the notch too; abdominal ones are given from the umbilicus.
                        match (m.from_sternal_notch_along_skin_mm, m.below_sternal_notch_mm) {
                            _ if port.ics.is_none() => {}
                            (Some(d), Some(b)) => words.push(format!(
                                "{d:.0} mm from the sternal notch along the skin ({:.0} mm {} it)",
                                b.abs(),
                                if b >= 0.0 { "below" } else { "above" }
                            )),
                            _ => words.push(format!(
                                "no distance from the sternal notch: {}",
                                landmarks.sternal_notch_missing.as_deref().unwrap_or("not found")
                            )),
                        }
                        rows.push(vec!["Skin incision".into(), words.join("; ")]);
                    }
                    _ => rows.push(vec![
                        "Skin incision".into(),
                        "not known (the port's line does not leave the skin model)".into(),
                    ]),
                }
                if let Some(k) = port.ics {
                    rows.push(vec!["Rib space".into(), landmarks::count_from_sternal_angle(k)]);
                }
                if port.ics.is_some() || port.skin.is_none() {
                    let depth = port.skin.map(|s| {
                        let d = port.position;
                        ((s[0] - d[0]).powi(2) + (s[1] - d[1]).powi(2) + (s[2] - d[2]).powi(2)).sqrt()
                    });
                    rows.push(vec![
                        "Deep point".into(),
                        format!(
                            "LPS {} mm (the remote centre of motion in the intercostal space){}",
                            lps(port.position),
                            depth.map(|d| format!(", {d:.1} mm deep to the incision")).unwrap_or_default()
                        ),
                    ]);
                }
                l.table(&["", ""], &rows, &[1.0, 4.6], 8.5);
            }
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
            l.warning_box(
                "NO PORTS RECOMMENDED",
                &["The plan stage ran but found no feasible set-up: no ports are recommended.".to_string()],
            );
            let why: Vec<String> =
                p.pairs.iter().filter(|q| !q.reason.is_empty()).map(|q| format!("{}: {}", q.label, q.reason)).collect();
            if !why.is_empty() {
                l.paragraph(&format!("What stopped each of the {} candidate pairs (ICS of the robot's right / left instrument; most violated constraint of its least violating start):", p.pairs.len()));
                l.bullets(&why, BLACK);
            }
        }
        (None, PlanStatus::Absent(why)) => {
            l.heading("Ports", 60.0);
            l.paragraph_styled(&format!("No plan is available: {why}"), 10.5, true, RED, 0.0);
            l.paragraph("The pages below show the anatomy the planner would work from; no port is recommended.");
        }
        (None, PlanStatus::Present(_)) => unreachable!("plan is Some when present"),
    }

    l.heading("Warnings", 30.0);
    let mut all: Vec<String> = Vec::new();
    let mut cabg_only = 0;
    for s in input.warnings {
        for w in &s.warnings {
            // The fit stage's CABG target warnings do not concern another procedure.
            let cabg_words = ["LIMA", "LAD", "coronary calcium", "heart"];
            if o.procedure_kind != ProcedureKind::Cabg && s.stage == "fit" && cabg_words.iter().any(|c| w.contains(c)) {
                cabg_only += 1;
                continue;
            }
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
    if cabg_only > 0 {
        l.paragraph(&format!(
            "({cabg_only} warning(s) of the fit stage about the CABG targets are left out: this procedure does not \
             use them; they are in fit/manifest.json.)"
        ));
    }
    if o.procedure_kind == ProcedureKind::Cabg {
        provenance(&mut l, anatomy);
    }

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
                &[
                    "pair: ICS of the robot's right / left instrument",
                    "feasible",
                    "index",
                    "clearance mm",
                    "CGCI",
                    "why infeasible",
                ],
                &rows,
                &[1.6, 0.8, 0.7, 1.0, 0.7, 3.7],
                7.5,
            );
            let f = charts::ranked_pairs(p);
            l.figure("pairs_index", &f, 300.0, "Ranked ICS pairs (Azimian Fig. 4): normalised overall index, higher is better; error bars span the restarts; infeasible pairs are grey, hatched and marked.");
            figures.push(("pairs_index".into(), f));
            let f = charts::clearance(p);
            l.figure("pairs_clearance", &f, 300.0, &format!("Clearance per pair (Azimian Fig. 5): minimum distance between the arms (and to the body) over the targets, against the acceptable minimum of {:.0} mm.", p.min_clearance_mm));
            figures.push(("pairs_clearance".into(), f));
            if p.pairs.iter().any(|q| !q.angles.is_empty()) {
                let f = charts::angles(p);
                l.figure("pairs_angles", &f, 300.0, "Angles per pair against their preferred ranges (shaded).");
                figures.push(("pairs_angles".into(), f));
            }
            if p.pairs.iter().any(|q| q.cgci.is_some()) {
                let f = charts::cgci(p);
                l.figure("pairs_cgci", &f, 300.0, "Combined global conditioning index (CGCI) per pair: the weighted mean of the arms' condition numbers, lower is more dexterous (its isotropic minimum is 3 (gamma_fp + gamma_fo)).");
                figures.push(("pairs_cgci".into(), f));
            }
            if !p.robustness.is_empty() {
                robustness_section(&mut l, p, &mut figures);
            }
        }
        if let Some(ab) = &p.abdominal {
            l.heading("Abdominal plan", 300.0);
            if !ab.front.is_empty() {
                let f = charts::pareto(ab);
                l.figure("pareto", &f, 330.0, "Pareto front of the final population (Song Fig. 7); the chosen set-up and the comparison schemes are marked.");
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
                if ab.schemes.len() == 1 {
                    l.paragraph("Schemes I-III could not be evaluated on this patient (see the warnings): only the chosen set-up is listed.");
                }
            }
            let f = charts::layout(input.volume, anatomy, p);
            l.figure("port_layout", &f, 330.0, "Port layout (Song Fig. 9) on a coronal view of the body: the chosen scheme's ports, and schemes I and II for comparison.");
            figures.push(("port_layout".into(), f));
        }
    }

    lap("summary_and_charts");
    // ---- CT figures.
    let cabg = o.procedure_kind == ProcedureKind::Cabg;
    let targets_words = match (&anatomy.lima, &anatomy.lad) {
        (Some(_), Some(_)) => " LIMA (green) and LAD (red) with their target points.",
        (Some(_), None) => " the LIMA (green) with its target points.",
        (None, Some(_)) => " the LAD (red) with its target points.",
        (None, None) => "",
    };
    if let Some(p) = plan.filter(|p| p.ports.iter().any(|q| q.skin.is_some()) && cabg) {
        l.heading("Incision sites on the chest surface", 330.0);
        let img = figures::skin_surface(input.volume, input.labels, input.ribs, anatomy, p, &landmarks);
        l.figure("incisions_on_skin", &img, 600.0, "The body surface seen from the front and the patient's left (30\u{b0}), with the ribs shown through the skin (numbered, patient's side) and the skin incisions P1.. (see page 1); the anterior midline and the sternal notch are marked where the CT shows them. The scale bar holds at the depth of the incisions.");
        figures.push(("incisions_on_skin".into(), img));
        incision_table(&mut l, p, &port_marks);
        lap("skin_surface");
    }
    l.heading(
        if cabg { "The rib cage, targets and ports on the CT" } else { "The bony thorax and the ports on the CT" },
        330.0,
    );
    let cor = figures::coronal(input.volume, input.labels, input.ribs, anatomy, plan);
    l.figure("coronal", &cor, 560.0, &format!("Coronal maximum-intensity projection of the bone, ribs coloured by number (L = patient left, R = patient right, at each rib's lateral end), the fitted ICS curves from the sternal border to the mid-axillary line and the reference lines.{targets_words} With a plan: ports P1.. (see page 1; for the CABG the deep points in the intercostal spaces), instrument paths and the arms' capsules."));
    figures.push(("coronal".into(), cor));
    lap("coronal");
    let obl = figures::oblique(input.volume, input.labels, input.ribs, anatomy, plan);
    l.figure("rib_cage_3d", &obl, 560.0, "Shaded 3D rendering of the bony thorax from the front and the patient's left (35\u{b0} oblique, 15\u{b0} from above) with the same overlays; the scale bar holds at the depth of the rib cage's centre.");
    figures.push(("rib_cage_3d".into(), obl));
    lap("oblique");
    for (name, z, title, focus) in axial_levels(anatomy, plan) {
        let img = figures::axial(input.volume, input.labels, anatomy, plan, z, &title, focus);
        let targets =
            if targets_words.is_empty() { String::new() } else { format!(";{}", targets_words.trim_end_matches('.')) };
        // The page packing (pdf::Layout::figure) puts the two port slices on one page, shrunk as they need.
        l.figure(&name, &img, 560.0, &format!("{title}. Ribs tinted by number; dots: ICS curve samples within 2.5 mm of the slice{targets}; instrument paths projected onto the slice."));
        figures.push((name, img));
    }

    lap("axial");
    // ---- Anatomy tables: they flow on under the last CT figure (no forced page break, see pdf::Layout::figure).
    let g = &input.volume.geometry;
    anatomy_tables(&mut l, input.ribs, anatomy, g.spacing[0] * g.spacing[1] * g.spacing[2] * 1e-3);

    let text = l.text();
    let pages = l.page_count();
    let layout = l.pages_used();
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
            PlanStatus::Present(p) => {
                let chosen = p.chosen_pair.and_then(|i| p.pairs.get(i));
                serde_json::json!({
                    "recommended": p.recommended(),
                    "not_recommended_because": p.not_recommended_because(),
                    "ports": p.ports.iter().zip(port_marks.iter().chain(std::iter::repeat(&None))).map(|(q, m)| serde_json::json!({
                        "role": q.role,
                        "description": q.description,
                        "ics": q.ics,
                        "skin_incision_lps_mm": q.skin,
                        "deep_point_lps_mm": q.position,
                        "from_midline_along_skin_mm": m.as_ref().and_then(|m| m.from_midline_along_skin_mm),
                        "from_sternal_notch_along_skin_mm": m.as_ref().and_then(|m| m.from_sternal_notch_along_skin_mm),
                        "below_sternal_notch_mm": m.as_ref().and_then(|m| m.below_sternal_notch_mm),
                    })).collect::<Vec<_>>(),
                    "verification": p.verification,
                    "chosen_pair": chosen.map(|q| q.label.clone()),
                    "chosen_pair_meaning": chosen.map(|_| "ICS of the robot's right instrument / of its left instrument, both in the patient's left chest"),
                    "objective": chosen.and_then(|q| q.objective),
                    "clearance_mm": chosen.and_then(|q| q.clearance_mm),
                    "sternal_notch_skin_lps_mm": landmarks.sternal_notch_skin_mm,
                    "frame": "DICOM LPS, mm",
                })
            }
            PlanStatus::Absent(why) => serde_json::json!({ "absent": why, "recommended": false }),
        },
        "warnings": input.warnings,
        "figures": figures.iter().map(|(n, i)| serde_json::json!({"name": format!("{n}.png"), "width": i.width(), "height": i.height()})).collect::<Vec<_>>(),
        "layout": layout,
    });
    Ok(Report { pdf, figures, summary, text, layout, timings_s: timings })
}

/// The table under the incision sites figure: each port's label on the figure with the numbers a surgeon marks it by
/// (those of page 1), so that the figure and what it shows share a page.
fn incision_table(l: &mut Layout, p: &PlanView, marks: &[Option<landmarks::PortMarks>]) {
    let mm = |v: Option<f64>| v.map(|d| format!("{d:.0} mm")).unwrap_or_else(|| "\u{2014}".into());
    let rows: Vec<Vec<String>> = p
        .ports
        .iter()
        .enumerate()
        .filter(|(_, q)| q.skin.is_some())
        .map(|(n, q)| {
            let m = marks.get(n).and_then(|m| m.as_ref());
            let notch =
                match (m.and_then(|m| m.from_sternal_notch_along_skin_mm), m.and_then(|m| m.below_sternal_notch_mm)) {
                    (Some(d), Some(b)) => {
                        format!("{d:.0} mm ({:.0} mm {} it)", b.abs(), if b >= 0.0 { "below" } else { "above" })
                    }
                    (d, _) => mm(d),
                };
            let depth = q.skin.map(|s| {
                let d = q.position;
                ((s[0] - d[0]).powi(2) + (s[1] - d[1]).powi(2) + (s[2] - d[2]).powi(2)).sqrt()
            });
            vec![
                format!("P{} {}", n + 1, q.role),
                q.description.split(" (").next().unwrap_or(&q.description).to_string(),
                mm(m.and_then(|m| m.from_midline_along_skin_mm)),
                notch,
                mm(depth),
            ]
        })
        .collect();
    l.table(
        &[
            "port",
            "where (patient's side)",
            "from the anterior midline, along the skin",
            "from the sternal notch, along the skin",
            "deep point under the incision",
        ],
        &rows,
        &[1.3, 2.2, 1.2, 1.3, 1.0],
        7.5,
    );
}

/// The robustness table of the best pairs and the chart of the chosen one.
fn robustness_section(l: &mut Layout, p: &PlanView, figures: &mut Vec<(String, image::RgbImage)>) {
    l.heading("Robustness of the best pairs", 200.0);
    l.paragraph(
        "Each pair's plan re-checked after a port lands 5 or 10 mm medial or lateral along its space, one space up or \
         down (a miscount), or the LAD lies 10 mm off its estimate. The arms are re-posed at the moved ports (the \
         base orientations optimised again from the plan's); a cell gives feasible or not, the minimum inter-arm \
         distance (mm) and the change of CGCI (+ = less dexterous); \"kept\" says whether the plan's own set-up, \
         only the joints re-solved, still holds. A plan that fails after a 5 mm shift is fragile.",
    );
    for r in &p.robustness {
        l.paragraph_styled(&r.summary, 8.5, r.fragile, if r.fragile { RED } else { BLACK }, 0.0);
    }
    let pairs: Vec<&RobustnessView> = p.robustness.iter().collect();
    let mut header = vec!["perturbation".to_string()];
    header.extend(pairs.iter().map(|r| format!("pair {}", r.label)));
    let rows: Vec<Vec<String>> = (0..pairs[0].rows.len())
        .map(|i| {
            let mut row = vec![pairs[0].rows[i].perturbation.clone()];
            for r in &pairs {
                row.push(match r.rows.get(i) {
                    None => String::new(),
                    Some(o) => {
                        let kept = if o.kept_setup_feasible { "kept" } else { "not kept" };
                        match (o.feasible, o.clearance_mm, o.cgci_change) {
                            (true, Some(c), Some(d)) => format!("yes, {c:.0} mm, {d:+.2}; {kept}"),
                            (false, Some(c), _) => format!("NO ({}), {c:.0} mm", o.why),
                            _ => format!("not checked: {}", o.why),
                        }
                    }
                });
            }
            row
        })
        .collect();
    let header: Vec<&str> = header.iter().map(String::as_str).collect();
    let mut widths = vec![2.4f32];
    widths.extend(std::iter::repeat_n(1.9f32, pairs.len()));
    let f = charts::robustness(pairs[0], p.min_clearance_mm);
    l.figure("robustness", &f, 215.0, &format!("Robustness of the recommended pair {}: the minimum inter-arm distance after each perturbation, the arms re-posed at the moved ports; red: not feasible (a constraint or check fails, e.g. the table or a port site), grey: not checked.", pairs[0].label));
    l.table(&header, &rows, &widths, 6.5);
    figures.push(("robustness".into(), f));
}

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
                format!("Axial slice through the patient's left {} ICS (its middle)", crate::fit::ics::ordinal(k)),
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
                format!(
                    "Axial slice through the patient's {} {} ICS",
                    c.side.name(),
                    crate::fit::ics::ordinal(c.number)
                ),
                None,
            ));
        }
    }
    out
}

/// `ml_per_voxel`: one voxel's volume in ml.
fn anatomy_tables(l: &mut Layout, ribs: &RibsReport, a: &Anatomy, ml_per_voxel: f64) {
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
                format!("{:.1}", r.voxel_count as f64 * ml_per_voxel),
                r.reason.clone(),
            ]
        })
        .collect();
    if rows.is_empty() {
        l.paragraph("No ribs were found.");
    } else {
        l.table(
            &["side (patient's)", "number", "confidence", "volume ml", "how it was numbered"],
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
                format!("patient's {} {}", c.side.name(), crate::fit::ics::ordinal(c.number)),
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
