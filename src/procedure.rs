//! Procedures are data: `pipelines/*.toml` say what to plan and with which settings; this module reads them.
//!
//! Each stage reads its own section (`[segment]`, `[fit]`, `[plan]` or `[plan.abdominal]`, `[abdomen]`), and the
//! pipeline runner hashes only that section (plus the upstream keys) into the stage's cache key, so editing one
//! section reruns that stage and those after it.
//!
//! Every setting is read and every typo is an error naming the key and the file: the top level and every section
//! refuse unknown keys (a misspelt section such as `[segmnet]` is an unknown top-level key), so a typo never
//! silently falls back to a default. `[plan]` is typed by the procedure's `kind` ([`PlanSection`]), read once from
//! the file: the CABG planner's [`PlanConfig`] in a CABG procedure; in an abdominal one it holds only
//! `[plan.abdominal]` ([`AbdominalConfig`]). `[abdomen]` (the body measurements) is required in an abdominal
//! procedure and refused in a CABG one, where nothing would read it.

use std::path::{Path, PathBuf};

use serde::{de::Error as _, Deserialize, Deserializer, Serialize};

use crate::fit::abdomen::BodyMeasurements;
use crate::fit::FitConfig;
use crate::plan::abdominal::AbdominalConfig;
use crate::plan::PlanConfig;
use crate::segment::SegmentConfig;

/// The built-in CABG procedure (`pipelines/cabg.toml`), used when no `--procedure` is given.
pub const DEFAULT_CABG: &str = include_str!("../pipelines/cabg.toml");
/// The built-in abdominal procedure.
pub const DEFAULT_ABDOMINAL: &str = include_str!("../pipelines/cholecystectomy-appendectomy.toml");

/// What kind of plan a procedure asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ProcedureKind {
    /// Coronary bypass: ports in intercostal spaces (Azimian et al.).
    Cabg,
    /// Cholecystectomy + appendectomy: ports on the pneumoperitoneum (Song et al.).
    Abdominal,
}

/// A procedure file, parsed and typed. Unknown keys anywhere are errors (see the module doc).
#[derive(Debug, Clone)]
pub struct Procedure {
    pub name: String,
    pub description: String,
    /// `[segment]`; its keys are checked against [`SegmentConfig`]'s fields ([`strict_segment`]).
    pub segment: SegmentConfig,
    pub fit: FitConfig,
    /// Body measurements (`[abdomen]`): present in every abdominal procedure, absent in a CABG one.
    pub abdomen: Option<BodyMeasurements>,
    /// The `[plan]` section, typed by the procedure's kind; its variant is the procedure's [`ProcedureKind`].
    pub plan: PlanSection,
    /// Directory that relative paths in the file (robot models) are resolved against.
    pub base_dir: Option<PathBuf>,
}

/// The `[plan]` section of a procedure, one variant per kind of procedure, each parsed from the file's `[plan]` table
/// exactly once and refusing unknown keys.
#[derive(Debug, Clone, PartialEq)]
pub enum PlanSection {
    /// The CABG planner's settings (defaults when the section is absent).
    Cabg(Box<PlanConfig>),
    /// The abdominal planner's settings, `[plan.abdominal]` (defaults when absent).
    Abdominal(AbdominalConfig),
}

/// `[plan]` of an abdominal procedure: it holds only `[plan.abdominal]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct AbdominalPlanTable {
    #[serde(default)]
    abdominal: AbdominalConfig,
}

/// The file as written: every section typed except `[plan]`, whose type depends on `kind`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ProcedureFile {
    name: String,
    kind: ProcedureKind,
    #[serde(default)]
    description: String,
    #[serde(default, deserialize_with = "strict_segment")]
    segment: SegmentConfig,
    #[serde(default)]
    fit: FitConfig,
    #[serde(default)]
    abdomen: Option<BodyMeasurements>,
    #[serde(default)]
    plan: Option<toml::Value>,
}

/// `[segment]`, with unknown keys refused. [`SegmentConfig`] lives with the segment stage and does not deny unknown
/// fields itself, so the keys are checked here against the fields its default serialises (every field: none is
/// optional or skipped).
fn strict_segment<'de, D: Deserializer<'de>>(d: D) -> Result<SegmentConfig, D::Error> {
    let table = toml::Table::deserialize(d)?;
    let known = toml::Table::try_from(SegmentConfig::default()).map_err(D::Error::custom)?;
    if let Some(k) = table.keys().find(|k| !known.contains_key(*k)) {
        let names: Vec<String> = known.keys().map(|n| format!("`{n}`")).collect();
        return Err(D::Error::custom(format!("[segment]: unknown field `{k}`, expected one of {}", names.join(", "))));
    }
    toml::Value::Table(table).try_into().map_err(D::Error::custom)
}

/// Errors reading a procedure file.
#[derive(Debug, thiserror::Error)]
pub enum ProcedureError {
    #[error("{path}: cannot read: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: {source}")]
    Toml { path: String, source: toml::de::Error },
    #[error("{path}: [plan]: {source}")]
    Plan { path: String, source: toml::de::Error },
    #[error("{path}: [abdomen] belongs to an abdominal procedure; this one is `kind = \"cabg\"`")]
    AbdomenInCabg { path: String },
    #[error("{path}: an abdominal procedure needs an [abdomen] section with the body measurements")]
    MissingAbdomen { path: String },
}

impl Procedure {
    /// Parse TOML text (`path` only names it in errors).
    pub fn parse(path: &str, text: &str) -> Result<Procedure, ProcedureError> {
        let f: ProcedureFile =
            toml::from_str(text).map_err(|source| ProcedureError::Toml { path: path.into(), source })?;
        let table = f.plan.unwrap_or_else(|| toml::Value::Table(Default::default()));
        let plan = match f.kind {
            ProcedureKind::Cabg => {
                if f.abdomen.is_some() {
                    return Err(ProcedureError::AbdomenInCabg { path: path.into() });
                }
                PlanSection::Cabg(
                    table.try_into().map_err(|source| ProcedureError::Plan { path: path.into(), source })?,
                )
            }
            ProcedureKind::Abdominal => {
                if f.abdomen.is_none() {
                    return Err(ProcedureError::MissingAbdomen { path: path.into() });
                }
                let t: AbdominalPlanTable =
                    table.try_into().map_err(|source| ProcedureError::Plan { path: path.into(), source })?;
                PlanSection::Abdominal(t.abdominal)
            }
        };
        Ok(Procedure {
            name: f.name,
            description: f.description,
            segment: f.segment,
            fit: f.fit,
            abdomen: f.abdomen,
            plan,
            base_dir: None,
        })
    }

    /// What kind of plan the procedure asks for.
    pub fn kind(&self) -> ProcedureKind {
        match self.plan {
            PlanSection::Cabg(_) => ProcedureKind::Cabg,
            PlanSection::Abdominal(_) => ProcedureKind::Abdominal,
        }
    }

    /// The CABG planner's settings, if this is a CABG procedure.
    pub fn cabg_plan(&self) -> Option<&PlanConfig> {
        match &self.plan {
            PlanSection::Cabg(c) => Some(c),
            PlanSection::Abdominal(_) => None,
        }
    }

    /// The abdominal planner's settings, if this is an abdominal procedure.
    pub fn abdominal_plan(&self) -> Option<&AbdominalConfig> {
        match &self.plan {
            PlanSection::Abdominal(c) => Some(c),
            PlanSection::Cabg(_) => None,
        }
    }

    /// Read a procedure file.
    pub fn load(path: &Path) -> Result<Procedure, ProcedureError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ProcedureError::Io { path: p.clone(), source })?;
        let mut proc_ = Self::parse(&p, &text)?;
        proc_.base_dir =
            path.parent().map(|d| if d.as_os_str().is_empty() { PathBuf::from(".") } else { d.to_path_buf() });
        Ok(proc_)
    }

    /// The built-in CABG procedure.
    pub fn default_cabg() -> Procedure {
        let mut p = Self::parse("pipelines/cabg.toml (built in)", DEFAULT_CABG).expect("the built-in procedure parses");
        p.base_dir = Some(PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines")));
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn built_in_procedures_parse_with_their_documented_values() {
        let c = Procedure::default_cabg();
        assert_eq!(c.kind(), ProcedureKind::Cabg);
        assert_eq!(c.fit.lima_points, 10);
        assert_eq!(c.fit.lad_points, 5);
        let a = Procedure::parse("x", DEFAULT_ABDOMINAL).unwrap();
        assert_eq!(a.kind(), ProcedureKind::Abdominal);
        assert_eq!(a.abdomen, Some(BodyMeasurements::song_typical()));
        // The plan section's variant is the kind, and each planner's settings are there only for its kind.
        assert!(matches!(c.plan, PlanSection::Cabg(_)) && c.abdominal_plan().is_none());
        assert!(matches!(a.plan, PlanSection::Abdominal(_)) && a.cabg_plan().is_none());
    }

    #[test]
    fn typos_are_errors_that_name_the_file() {
        let bad = "name = \"x\"\nkind = \"cabg\"\n[fit]\nlima_ofset_mm = 3.0\n";
        let e = Procedure::parse("pipelines/bad.toml", bad).unwrap_err().to_string();
        assert!(e.contains("pipelines/bad.toml") && e.contains("lima_ofset_mm"), "{e}");
        let bad = "name = \"x\"\nkind = \"cabg\"\n[plan]\nrestart = 3\n";
        let e = Procedure::parse("pipelines/bad.toml", bad).unwrap_err().to_string();
        assert!(e.contains("[plan]") && e.contains("restart"), "{e}");
        let e = Procedure::parse("p.toml", "name = \"x\"\nkind = \"abdominal\"\n").unwrap_err().to_string();
        assert!(e.contains("[abdomen]"), "{e}");
    }

    /// Insert `line` just after the section header `header` (which must be in `text`).
    fn with_line(text: &str, header: &str, line: &str) -> String {
        assert!(text.contains(header), "{header} not in the procedure");
        text.replacen(header, &format!("{header}{line}\n"), 1)
    }

    #[test]
    fn a_typo_in_any_section_or_at_the_top_level_is_an_error_naming_key_and_file() {
        let cabg = DEFAULT_CABG;
        let abd = DEFAULT_ABDOMINAL;
        let cases: Vec<(&str, String, &str)> = vec![
            ("top level", format!("descripton = \"x\"\n{cabg}"), "descripton"),
            ("top level, misspelt [segment]", format!("{cabg}\n[segmnet]\nbone_strong_hu = 250\n"), "segmnet"),
            ("top level, misspelt [fit]", format!("{cabg}\n[fitt]\nlad_points = 4\n"), "fitt"),
            ("top level, misspelt [plan]", format!("{abd}\n[pln]\nseed = 3\n"), "pln"),
            ("top level, misspelt [report]", format!("{cabg}\n[reprot]\nanonymise = true\n"), "reprot"),
            ("[segment]", with_line(cabg, "[segment]\n", "bone_strong = 250"), "bone_strong"),
            ("[segment], abdominal", with_line(abd, "[segment]\n", "rib_trim = 1"), "rib_trim"),
            ("[fit]", with_line(cabg, "[fit]\n", "lima_ofset_mm = 3.0"), "lima_ofset_mm"),
            ("[plan]", with_line(cabg, "[plan]\n", "restart = 3"), "restart"),
            ("[plan.robot]", with_line(cabg, "[plan.robot]\n", "fil = \"x.toml\""), "fil"),
            ("[abdomen]", with_line(abd, "[abdomen]\n", "h_cm = 170.0"), "h_cm"),
            ("[plan.abdominal]", with_line(abd, "[plan.abdominal]\n", "generation = 4"), "generation"),
            ("[plan] of an abdominal procedure", format!("{abd}\n[plan.abdominl]\nseed = 2\n"), "abdominl"),
            ("[plan.abdominal] in a CABG procedure", format!("{cabg}\n[plan.abdominal]\nseed = 2\n"), "abdominal"),
            ("[abdomen] in a CABG procedure", format!("{cabg}\n[abdomen]\nh_mm = 1700.0\n"), "[abdomen]"),
        ];
        for (what, text, key) in cases {
            let e = match Procedure::parse("pipelines/bad.toml", &text) {
                Ok(_) => panic!("{what}: `{key}` was accepted"),
                Err(e) => e.to_string(),
            };
            assert!(e.contains("pipelines/bad.toml") && e.contains(key), "{what}: the error does not name it: {e}");
        }
    }

    #[test]
    fn plan_abdominal_is_read() {
        let text = DEFAULT_ABDOMINAL.replacen("generations = 250", "generations = 4", 1).replacen(
            "seed = 1 ",
            "seed = 99 ",
            1,
        );
        let p = Procedure::parse("x.toml", &text).unwrap();
        let c = AbdominalConfig::from_procedure(&p).unwrap();
        assert_eq!((c.generations, c.seed), (4, 99));
        // Absent: the documented defaults.
        let p = Procedure::parse("x.toml", &DEFAULT_ABDOMINAL[..DEFAULT_ABDOMINAL.find("[plan.abdominal]").unwrap()])
            .unwrap();
        assert_eq!(AbdominalConfig::from_procedure(&p).unwrap(), AbdominalConfig::default());
    }
}
