//! 3D Slicer markups (`.mrk.json`): export of curves and points, and import of a surgeon's corrected curves.
//!
//! Slicer's schema (markups-schema-v1.0.3) holds a list of markups, each with a `type` (`Curve`, `Fiducial`, ...),
//! a `coordinateSystem` (`LPS` or `RAS`), `coordinateUnits` (`mm` or `um`) and `controlPoints` with `position` in
//! that system. We always write LPS mm and a `name`. On import, read as Slicer's own writer
//! (`vtkMRMLMarkupsJsonStorageNode`) writes:
//! - **no `name`**: Slicer keeps the node name in the file name (`LAD.mrk.json`) and in the point labels
//!   (`LAD-1`, from the label format `%N-%d`). A markup's name is its `name` when present, else the file name
//!   without `.mrk.json` / `.json` when the file holds one markup, else the common point-label stem ("LAD-1",
//!   "LAD-2" -> "LAD").
//! - **unplaced points**: `"position": ""` with `positionStatus` `undefined` (or `preview`, `missing`) are skipped,
//!   with a warning naming the point.
//! - **units**: `mm` as is, `um` divided by 1000; any other unit is refused.
//! - RAS positions are converted to LPS (x and y negated). Display properties and measurements are ignored.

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
    #[error("{path}: markup \"{name}\" has coordinate units \"{units}\"; only mm and um are understood")]
    Units { path: String, name: String, units: String },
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
    /// `mm` (Slicer's default) or `um`.
    #[serde(default = "default_units")]
    pub coordinate_units: String,
    #[serde(default)]
    pub control_points: Vec<ControlPoint>,
}

fn default_units() -> String {
    "mm".into()
}

fn default_system() -> String {
    "LPS".into()
}

/// One control point.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct ControlPoint {
    #[serde(default)]
    pub id: String,
    #[serde(default)]
    pub label: String,
    /// The position, or (Slicer, for an unplaced point) the empty string.
    pub position: Position,
    /// Slicer's `defined`, `preview`, `undefined` or `missing`; absent means defined.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_status: Option<String>,
}

/// A control point's position: three numbers, or anything else (Slicer writes `""` for an unplaced point).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Position {
    Defined(Vec3),
    Other(serde_json::Value),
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
                coordinate_units: "mm".into(),
                control_points: it
                    .points_lps
                    .iter()
                    .enumerate()
                    .map(|(n, p)| ControlPoint {
                        id: (n + 1).to_string(),
                        label: format!("{}-{}", it.name, n + 1),
                        position: Position::Defined(*p),
                        position_status: Some("defined".into()),
                    })
                    .collect(),
            })
            .collect(),
    }
}

/// Parse markups JSON; every markup's points come back in LPS mm (see the module doc for names, units and
/// unplaced points).
pub fn parse(path: &str, json: &str) -> Result<Vec<NamedPoints>, MarkupsError> {
    parse_with_warnings(path, json).map(|(items, _)| items)
}

/// The file name without its directory and without `.mrk.json` (or `.json`).
fn file_stem(path: &str) -> String {
    let name = std::path::Path::new(path).file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    for ext in [".mrk.json", ".json"] {
        if name.len() > ext.len() && name.to_ascii_lowercase().ends_with(ext) {
            return name[..name.len() - ext.len()].to_string();
        }
    }
    name
}

/// The common stem of point labels written by Slicer's label format `%N-%d` ("LAD-1", "LAD-2" -> "LAD").
fn label_stem(points: &[ControlPoint]) -> Option<String> {
    let stems: Vec<&str> = points
        .iter()
        .map(|c| c.label.trim())
        .filter(|l| !l.is_empty())
        .map(|l| match l.rsplit_once('-') {
            Some((stem, n)) if !stem.is_empty() && n.chars().all(|c| c.is_ascii_digit()) => stem,
            _ => l,
        })
        .collect();
    let first = *stems.first()?;
    stems.iter().all(|s| *s == first).then(|| first.to_string())
}

/// [`parse`], with a warning for every point skipped (unplaced) and every name taken from elsewhere than `name`.
pub fn parse_with_warnings(path: &str, json: &str) -> Result<(Vec<NamedPoints>, Vec<String>), MarkupsError> {
    let f: MarkupsFile =
        serde_json::from_str(json).map_err(|e| MarkupsError::Parse { path: path.into(), reason: e.to_string() })?;
    let single = f.markups.len() == 1;
    let mut out = Vec::new();
    let mut warnings = Vec::new();
    for (k, m) in f.markups.into_iter().enumerate() {
        let name = if !m.name.trim().is_empty() {
            m.name.trim().to_string()
        } else if single && !file_stem(path).is_empty() {
            file_stem(path)
        } else if let Some(stem) = label_stem(&m.control_points) {
            stem
        } else {
            format!("markup {}", k + 1)
        };
        let flip = match m.coordinate_system.to_ascii_uppercase().as_str() {
            "LPS" => false,
            "RAS" => true,
            other => return Err(MarkupsError::CoordinateSystem { path: path.into(), name, system: other.into() }),
        };
        let scale = match m.coordinate_units.trim() {
            "mm" | "" => 1.0,
            "um" => 1e-3,
            other => return Err(MarkupsError::Units { path: path.into(), name, units: other.into() }),
        };
        let mut pts = Vec::new();
        for (n, c) in m.control_points.iter().enumerate() {
            let status = c.position_status.as_deref().unwrap_or("defined");
            match (&c.position, status) {
                (Position::Defined(p), "defined") => {
                    let p = [p[0] * scale, p[1] * scale, p[2] * scale];
                    pts.push(if flip { [-p[0], -p[1], p[2]] } else { p });
                }
                _ => warnings.push(format!(
                    "{path}: markup \"{name}\": control point {} ({}) is not placed (position status {status}); \
                     skipped",
                    n + 1,
                    if c.label.is_empty() { "no label" } else { c.label.as_str() }
                )),
            }
        }
        out.push(NamedPoints { name, kind: m.kind, points_lps: pts });
    }
    Ok((out, warnings))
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

    /// A curve exactly as 3D Slicer 5's `vtkMRMLMarkupsJsonStorageNode` writes it: no `name` (it is in the file
    /// name and the point labels), `coordinateUnits`, orientation, status flags, measurements and display
    /// properties, and an unplaced point written as `"position": ""` with `positionStatus` `undefined`.
    pub const SLICER_LAD: &str = r#"{
    "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#",
    "markups": [
        {
            "type": "Curve",
            "coordinateSystem": "LPS",
            "coordinateUnits": "mm",
            "locked": false,
            "fixedNumberOfControlPoints": false,
            "labelFormat": "%N-%d",
            "lastUsedControlPointNumber": 3,
            "controlPoints": [
                {
                    "id": "1",
                    "label": "LAD-1",
                    "description": "",
                    "associatedNodeID": "vtkMRMLScalarVolumeNode1",
                    "position": [12.5, -40.25, -180.0],
                    "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                    "selected": true,
                    "locked": false,
                    "visibility": true,
                    "positionStatus": "defined"
                },
                {
                    "id": "2",
                    "label": "LAD-2",
                    "description": "",
                    "associatedNodeID": "vtkMRMLScalarVolumeNode1",
                    "position": [20.0, -35.0, -200.0],
                    "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                    "selected": true,
                    "locked": false,
                    "visibility": true,
                    "positionStatus": "defined"
                },
                {
                    "id": "3",
                    "label": "LAD-3",
                    "description": "",
                    "associatedNodeID": "",
                    "position": "",
                    "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                    "selected": true,
                    "locked": false,
                    "visibility": true,
                    "positionStatus": "undefined"
                }
            ],
            "measurements": [
                {
                    "name": "length",
                    "enabled": true,
                    "value": 26.5,
                    "units": "mm",
                    "printFormat": "%-#4.4g%s"
                }
            ],
            "display": {
                "visibility": true,
                "opacity": 1.0,
                "color": [0.4, 1.0, 1.0],
                "selectedColor": [1.0, 0.5000076295109483, 0.5000076295109483],
                "activeColor": [0.4, 1.0, 0.0],
                "propertiesLabelVisibility": true,
                "pointLabelsVisibility": false,
                "textScale": 3.0,
                "glyphType": "Sphere3D",
                "glyphScale": 3.0,
                "glyphSize": 5.0,
                "useGlyphScale": true,
                "sliceProjection": false,
                "lineThickness": 0.2,
                "lineColorFadingStart": 1.0,
                "lineColorFadingEnd": 10.0,
                "lineColorFadingSaturation": 1.0,
                "lineColorFadingHueOffset": 0.0,
                "handlesInteractive": false,
                "snapMode": "toVisibleSurface"
            }
        }
    ]
}"#;

    #[test]
    fn slicer_written_file_is_named_by_its_file_and_skips_unplaced_points() {
        let (items, warnings) = parse_with_warnings("/some/where/LAD.mrk.json", SLICER_LAD).unwrap();
        assert_eq!(items.len(), 1);
        assert_eq!(items[0].name, "LAD", "the node name comes from the file name");
        assert_eq!(items[0].points_lps, vec![[12.5, -40.25, -180.0], [20.0, -35.0, -200.0]]);
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(warnings[0].contains("control point 3 (LAD-3) is not placed"), "{warnings:?}");
        // Under another file name, the point labels (LAD-1, LAD-2, ...) name it.
        let (items, _) = parse_with_warnings("corrected.json.txt", SLICER_LAD).unwrap();
        assert_eq!(items[0].name, "corrected.json.txt", "one markup: the file name as it is");
        let two =
            SLICER_LAD.replacen("\"markups\": [", "\"markups\": [{\"type\": \"Fiducial\", \"controlPoints\": []},", 1);
        let (items, _) = parse_with_warnings("x/LAD.mrk.json", &two).unwrap();
        assert_eq!(items[1].name, "LAD", "two markups: named by their point labels");
    }

    #[test]
    fn coordinate_units_are_honoured_or_refused() {
        let um = SLICER_LAD.replace("\"coordinateUnits\": \"mm\"", "\"coordinateUnits\": \"um\"");
        let items = parse("LAD.mrk.json", &um).unwrap();
        assert_eq!(items[0].points_lps[0], [0.0125, -0.04025, -0.18]);
        let cm = SLICER_LAD.replace("\"coordinateUnits\": \"mm\"", "\"coordinateUnits\": \"cm\"");
        let e = parse("LAD.mrk.json", &cm).unwrap_err();
        assert!(matches!(e, MarkupsError::Units { .. }) && e.to_string().contains("\"cm\""), "{e}");
        let ras = SLICER_LAD.replace("\"coordinateSystem\": \"LPS\"", "\"coordinateSystem\": \"RAS\"");
        assert_eq!(parse("LAD.mrk.json", &ras).unwrap()[0].points_lps[0], [-12.5, 40.25, -180.0]);
    }
}
