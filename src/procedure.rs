//! Procedures are data: `pipelines/*.toml` say what to plan and with which settings; this module reads them.
//!
//! Each stage reads its own section (`[segment]`, `[fit]`, ...), and the pipeline runner hashes only that section
//! (plus the upstream keys) into the stage's cache key, so editing one section reruns that stage and those after
//! it. Unknown keys inside a known section are errors (a typo must not silently fall back to a default).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::fit::abdomen::BodyMeasurements;
use crate::fit::FitConfig;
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

/// A procedure file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Procedure {
    pub name: String,
    pub kind: ProcedureKind,
    #[serde(default)]
    pub description: String,
    #[serde(default)]
    pub segment: SegmentConfig,
    #[serde(default)]
    pub fit: FitConfig,
    /// Body measurements (abdominal procedures).
    #[serde(default)]
    pub abdomen: Option<BodyMeasurements>,
    /// The `[plan]` section as written; for a CABG procedure its typed form is [`Procedure::plan`].
    #[serde(default, rename = "plan", skip_serializing)]
    pub plan_table: Option<toml::Table>,
    /// The CABG planner's settings (`[plan]`, typed, unknown keys are errors; defaults when the section is absent).
    /// `None` for abdominal procedures, whose `[plan]` section belongs to `plan::abdominal`.
    #[serde(skip)]
    pub plan: Option<PlanConfig>,
    /// Directory that relative paths in the file (robot models) are resolved against.
    #[serde(skip)]
    pub base_dir: Option<PathBuf>,
    /// Later stages' sections, kept verbatim for them.
    #[serde(flatten)]
    pub rest: toml::Table,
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
    #[error("{path}: an abdominal procedure needs an [abdomen] section with the body measurements")]
    MissingAbdomen { path: String },
}

impl Procedure {
    /// Parse TOML text (`path` only names it in errors).
    pub fn parse(path: &str, text: &str) -> Result<Procedure, ProcedureError> {
        let mut p: Procedure =
            toml::from_str(text).map_err(|source| ProcedureError::Toml { path: path.into(), source })?;
        if p.kind == ProcedureKind::Abdominal && p.abdomen.is_none() {
            return Err(ProcedureError::MissingAbdomen { path: path.into() });
        }
        if p.kind == ProcedureKind::Cabg {
            let table = p.plan_table.clone().unwrap_or_default();
            p.plan = Some(
                toml::Value::Table(table)
                    .try_into()
                    .map_err(|source| ProcedureError::Plan { path: path.into(), source })?,
            );
        }
        Ok(p)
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
        assert_eq!(c.kind, ProcedureKind::Cabg);
        assert_eq!(c.fit.lima_points, 10);
        assert_eq!(c.fit.lad_points, 5);
        let a = Procedure::parse("x", DEFAULT_ABDOMINAL).unwrap();
        assert_eq!(a.kind, ProcedureKind::Abdominal);
        assert_eq!(a.abdomen.unwrap(), BodyMeasurements::song_typical());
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
}
