//! 3D Slicer markups (`.mrk.json`): export of curves and points, and import of a surgeon's corrected curves.
//!
//! Slicer's schema (markups-schema-v1.0.3) holds a list of markups, each with a `type` (`Curve`, `Fiducial`, ...),
//! a `coordinateSystem` (`LPS` or `RAS`) and `controlPoints` with `position` in that system. We always write LPS;
//! on import, RAS positions are converted to LPS (x and y negated). Nothing else of the schema (display
//! properties, measurements) is interpreted; unknown fields are ignored.

use serde::{Deserialize, Serialize};

use crate::volume::Vec3;

/// The schema URL Slicer expects.
pub const SCHEMA: &str = "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#";

/// Errors reading a markups file.
#[derive(Debug, thiserror::Error)]
pub enum MarkupsError {
    #[error("{path}: not a 3D Slicer markups file: {reason}")]
    Parse { path: String, reason: String },
    #[error("{path}: markup \"{name}\" has coordinate system \"{system}\"; only LPS and RAS are understood")]
    CoordinateSystem { path: String, name: String, system: String },
    #[error("{path}: markup \"{name}\" has {count} control point(s); a curve needs at least 2")]
    TooFewPoints { path: String, name: String, count: usize },
}

/// The file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MarkupsFile {
    #[serde(rename = "@schema", default)]
    pub schema: String,
    pub markups: Vec<Markup>,
}

/// One markup.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct Markup {
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(default)]
    pub name: String,
    #[serde(default = "default_system")]
    pub coordinate_system: String,
    #[serde(default)]
    pub control_points: Vec<ControlPoint>,
}

fn default_system() -> String {
    "LPS".into()
}

/// One control point.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ControlPoint {
    #[serde(default)]
    pub id: String,
    #[serde(default)]
    pub label: String,
    pub position: Vec3,
}

/// A named curve or point set in LPS.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedPoints {
    pub name: String,
    pub kind: String,
    pub points_lps: Vec<Vec3>,
}

/// Build a markups file (LPS) from named curves/point sets.
pub fn to_markups(items: &[NamedPoints]) -> MarkupsFile {
    MarkupsFile {
        schema: SCHEMA.into(),
        markups: items
            .iter()
            .map(|it| Markup {
                kind: it.kind.clone(),
                name: it.name.clone(),
                coordinate_system: "LPS".into(),
                control_points: it
                    .points_lps
                    .iter()
                    .enumerate()
                    .map(|(n, p)| ControlPoint {
                        id: (n + 1).to_string(),
                        label: format!("{}-{}", it.name, n + 1),
                        position: *p,
                    })
                    .collect(),
            })
            .collect(),
    }
}

/// Parse markups JSON; every markup's points come back in LPS.
pub fn parse(path: &str, json: &str) -> Result<Vec<NamedPoints>, MarkupsError> {
    let f: MarkupsFile =
        serde_json::from_str(json).map_err(|e| MarkupsError::Parse { path: path.into(), reason: e.to_string() })?;
    let mut out = Vec::new();
    for m in f.markups {
        let flip = match m.coordinate_system.to_ascii_uppercase().as_str() {
            "LPS" => false,
            "RAS" => true,
            other => {
                return Err(MarkupsError::CoordinateSystem { path: path.into(), name: m.name, system: other.into() })
            }
        };
        let pts = m
            .control_points
            .iter()
            .map(|c| if flip { [-c.position[0], -c.position[1], c.position[2]] } else { c.position })
            .collect();
        out.push(NamedPoints { name: m.name, kind: m.kind, points_lps: pts });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_ras_conversion() {
        let items = vec![NamedPoints {
            name: "LIMA".into(),
            kind: "Curve".into(),
            points_lps: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
        }];
        let json = serde_json::to_string(&to_markups(&items)).unwrap();
        assert!(json.contains("\"coordinateSystem\":\"LPS\"") && json.contains("\"controlPoints\""));
        assert_eq!(parse("x", &json).unwrap(), items);
        let ras = r#"{"markups":[{"type":"Curve","name":"LAD","coordinateSystem":"RAS",
            "controlPoints":[{"position":[10.0,-20.0,30.0]},{"position":[1.0,2.0,3.0]}]}]}"#;
        let got = parse("y", ras).unwrap();
        assert_eq!(got[0].points_lps, vec![[-10.0, 20.0, 30.0], [-1.0, -2.0, 3.0]]);
        assert!(matches!(parse("z", "{\"markups\": 3}"), Err(MarkupsError::Parse { .. })));
        let bad = r#"{"markups":[{"type":"Curve","name":"A","coordinateSystem":"IJK","controlPoints":[]}]}"#;
        assert!(matches!(parse("w", bad), Err(MarkupsError::CoordinateSystem { .. })));
    }
}
