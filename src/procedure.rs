//! Procedures are data: `pipelines/*.toml` say what to plan and with which settings; this module reads them.
//!
//! Each stage reads its own section (`[segment]`, `[fit]`, ...), and the pipeline runner hashes only that section
//! (plus the upstream keys) into the stage's cache key, so editing one section reruns that stage and those after
//! it. Unknown keys inside a known section are errors (a typo must not silently fall back to a default).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::fit::abdomen::BodyMeasurements;
use crate::fit::FitConfig;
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
    #[error("{path}: an abdominal procedure needs an [abdomen] section with the body measurements")]
    MissingAbdomen { path: String },
}

impl Procedure {
    /// Parse TOML text (`path` only names it in errors).
    pub fn parse(path: &str, text: &str) -> Result<Procedure, ProcedureError> {
        let p: Procedure = toml::from_str(text).map_err(|source| ProcedureError::Toml { path: path.into(), source })?;
        if p.kind == ProcedureKind::Abdominal && p.abdomen.is_none() {
            return Err(ProcedureError::MissingAbdomen { path: path.into() });
        }
        Ok(p)
    }

    /// Read a procedure file.
    pub fn load(path: &Path) -> Result<Procedure, ProcedureError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ProcedureError::Io { path: p.clone(), source })?;
        Self::parse(&p, &text)
    }

    /// The built-in CABG procedure.
    pub fn default_cabg() -> Procedure {
        Self::parse("pipelines/cabg.toml (built in)", DEFAULT_CABG).expect("the built-in procedure parses")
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
        let e = Procedure::parse("p.toml", "name = \"x\"\nkind = \"abdominal\"\n").unwrap_err().to_string();
        assert!(e.contains("[abdomen]"), "{e}");
    }
}
