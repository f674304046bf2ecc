//! Label values used in every label map the project writes or reads.
//!
//! Where TotalSegmentator (v2, task `total`) has a class, we use its number, so that its predictions and ours
//! compare directly: ribs left 1-12 = 92-103, right 1-12 = 104-115, sternum 116, costal cartilages 117, heart 51,
//! aorta 52, liver 5, gallbladder 4, vertebrae T1-T12 = 43-32, L1-L5 = 31-27, scapulae 71/72, clavicles 73/74,
//! spinal cord 79. Classes TotalSegmentator's `total` task does not have get values from 200 up.

/// Nothing (outside the body, or air).
pub const BACKGROUND: u8 = 0;
pub const GALLBLADDER: u8 = 4;
pub const LIVER: u8 = 5;
pub const HEART: u8 = 51;
pub const AORTA: u8 = 52;
pub const SCAPULA_LEFT: u8 = 71;
pub const SCAPULA_RIGHT: u8 = 72;
pub const CLAVICLE_LEFT: u8 = 73;
pub const CLAVICLE_RIGHT: u8 = 74;
pub const SPINAL_CORD: u8 = 79;
pub const STERNUM: u8 = 116;
pub const COSTAL_CARTILAGE: u8 = 117;
/// Soft tissue inside the skin not otherwise labelled (skin, fat, muscle, unlabelled organs).
pub const BODY: u8 = 200;
pub const LUNG_LEFT: u8 = 201;
pub const LUNG_RIGHT: u8 = 202;
/// Vertebral column where the level is not resolved.
pub const SPINE: u8 = 203;
/// Bone not assigned to any named structure (humerus, pelvis, unassigned fragments).
pub const OTHER_BONE: u8 = 204;
/// Intercostal-space region on the chest wall (both sides; the ICS number is in `ribs.json`).
pub const ICS_REGION: u8 = 205;
/// Patient table (outside the body).
pub const TABLE: u8 = 206;

/// Body side. Patient left is +x in LPS.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Left,
    Right,
}

impl Side {
    /// Both sides, left first.
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];

    /// +1 for left (LPS +x), -1 for right.
    pub fn sign(self) -> f64 {
        match self {
            Side::Left => 1.0,
            Side::Right => -1.0,
        }
    }

    /// "left" or "right".
    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }
}

/// Label of rib `number` (1-12) on `side`.
pub fn rib(side: Side, number: u8) -> u8 {
    assert!((1..=12).contains(&number), "rib number {number} out of 1..=12");
    match side {
        Side::Left => 91 + number,
        Side::Right => 103 + number,
    }
}

/// Side and number of a rib label, or `None` for any other label.
pub fn rib_of_label(label: u8) -> Option<(Side, u8)> {
    match label {
        92..=103 => Some((Side::Left, label - 91)),
        104..=115 => Some((Side::Right, label - 103)),
        _ => None,
    }
}

/// Label of thoracic vertebra T`n` (1-12), TotalSegmentator numbering (T1 = 43 ... T12 = 32).
pub fn thoracic_vertebra(n: u8) -> u8 {
    assert!((1..=12).contains(&n));
    44 - n
}

/// Label of lumbar vertebra L`n` (1-5): L1 = 31 ... L5 = 27.
pub fn lumbar_vertebra(n: u8) -> u8 {
    assert!((1..=5).contains(&n));
    32 - n
}

/// Either lung.
pub fn is_lung(label: u8) -> bool {
    label == LUNG_LEFT || label == LUNG_RIGHT
}

/// True for any vertebra label (TotalSegmentator 26-50) or the unresolved spine.
pub fn is_spine(label: u8) -> bool {
    (26..=50).contains(&label) || label == SPINE
}

/// The name of a label value, TotalSegmentator's (v2, task `total`) where it has the class, else ours; None for
/// values the project never writes.
pub fn name(label: u8) -> Option<String> {
    if let Some((side, n)) = rib_of_label(label) {
        return Some(format!("rib_{}_{n}", side.name()));
    }
    Some(
        match label {
            BACKGROUND => "background",
            GALLBLADDER => "gallbladder",
            LIVER => "liver",
            HEART => "heart",
            AORTA => "aorta",
            SCAPULA_LEFT => "scapula_left",
            SCAPULA_RIGHT => "scapula_right",
            CLAVICLE_LEFT => "clavicula_left",
            CLAVICLE_RIGHT => "clavicula_right",
            SPINAL_CORD => "spinal_cord",
            STERNUM => "sternum",
            COSTAL_CARTILAGE => "costal_cartilages",
            BODY => "body_other_soft_tissue",
            LUNG_LEFT => "lung_left",
            LUNG_RIGHT => "lung_right",
            SPINE => "vertebrae_unresolved",
            OTHER_BONE => "other_bone",
            ICS_REGION => "intercostal_spaces",
            TABLE => "table",
            26 => "vertebrae_S1",
            27..=31 => return Some(format!("vertebrae_L{}", 32 - label)),
            32..=43 => return Some(format!("vertebrae_T{}", 44 - label)),
            44..=50 => return Some(format!("vertebrae_C{}", 51 - label)),
            _ => return None,
        }
        .to_string(),
    )
}

/// Every label value [`name`] knows, ascending.
pub fn known() -> Vec<u8> {
    (0..=255u8).filter(|&l| name(l).is_some()).collect()
}

/// A display colour per label (ribs by number, bone light, soft tissue dim).
pub fn colour(label: u8) -> [u8; 3] {
    if let Some((side, n)) = rib_of_label(label) {
        let t = (n as f64 - 1.0) / 11.0;
        let base = [(230.0 - 120.0 * t) as u8, (120.0 + 100.0 * t) as u8, (60.0 + 150.0 * t) as u8];
        return if side == Side::Left { base } else { [base[2], base[1], base[0]] };
    }
    match label {
        BACKGROUND => [0, 0, 0],
        GALLBLADDER => [140, 200, 60],
        LIVER => [180, 90, 60],
        HEART => [200, 40, 60],
        AORTA => [230, 60, 60],
        STERNUM => [240, 240, 230],
        COSTAL_CARTILAGE => [150, 190, 220],
        BODY => [200, 170, 150],
        LUNG_LEFT | LUNG_RIGHT => [120, 170, 230],
        ICS_REGION => [255, 170, 40],
        TABLE => [90, 90, 90],
        26..=50 | SPINE => [225, 215, 160],
        _ => [200, 200, 200],
    }
}

/// A 3D Slicer colour table (`.ctbl`: `value name R G B A` per line, `#` comments) for the labels in `values`.
pub fn slicer_colour_table(values: &[u8], title: &str) -> String {
    let mut out = format!("# {title}\n# Color table file written by portplan (3D Slicer .ctbl format)\n");
    out.push_str(&format!("# {} values\n", values.len()));
    for &v in values {
        let c = colour(v);
        let alpha = if v == BACKGROUND { 0 } else { 255 };
        out.push_str(&format!(
            "{v} {} {} {} {} {alpha}\n",
            name(v).unwrap_or_else(|| format!("label_{v}")),
            c[0],
            c[1],
            c[2]
        ));
    }
    out
}

/// TotalSegmentator's class map style: `{"1": "spleen", ...}` (value as a string -> name), background left out.
pub fn class_map_json(values: &[u8]) -> serde_json::Value {
    let map: serde_json::Map<String, serde_json::Value> = values
        .iter()
        .filter(|&&v| v != BACKGROUND)
        .map(|&v| (v.to_string(), serde_json::Value::String(name(v).unwrap_or_else(|| format!("label_{v}")))))
        .collect();
    serde_json::Value::Object(map)
}

/// Value of intercostal space `number` on `side` in `ics_labels.nii.gz`: left 1-11, right 21-31.
pub fn ics_value(side: Side, number: u8) -> u8 {
    match side {
        Side::Left => number,
        Side::Right => 20 + number,
    }
}

/// The name of an `ics_labels.nii.gz` value ("intercostal_space_left_3").
pub fn ics_name(value: u8) -> Option<String> {
    match value {
        1..=11 => Some(format!("intercostal_space_left_{value}")),
        21..=31 => Some(format!("intercostal_space_right_{}", value - 20)),
        _ => None,
    }
}

/// The colour table of `ics_labels.nii.gz`.
pub fn ics_colour_table() -> String {
    let mut out = "# Intercostal spaces, one label each (portplan ics_labels.nii.gz)\n# Color table file written by \
                   portplan (3D Slicer .ctbl format)\n0 background 0 0 0 0\n"
        .to_string();
    for side in Side::BOTH {
        for n in 1..=11 {
            let v = ics_value(side, n);
            let c = colour(rib(side, n));
            out.push_str(&format!("{v} {} {} {} {} 255\n", ics_name(v).expect("in range"), c[0], c[1], c[2]));
        }
    }
    out
}

/// One label per intercostal space: each voxel of `labels` that is [`ICS_REGION`] gets the value
/// ([`ics_value`]) of the nearest ICS mid-curve point (curves as (side, number, LPS points)); others 0.
pub fn split_ics(
    labels: &ndarray::Array3<u8>,
    g: &crate::volume::Geometry,
    curves: &[(Side, u8, Vec<[f64; 3]>)],
) -> ndarray::Array3<u8> {
    use rayon::prelude::*;
    let pts: Vec<([f64; 3], u8)> =
        curves.iter().flat_map(|(side, n, c)| c.iter().map(move |p| (*p, ics_value(*side, *n)))).collect();
    let mut out = ndarray::Array3::<u8>::zeros(labels.raw_dim());
    if pts.is_empty() {
        return out;
    }
    let nk = labels.shape()[0];
    let planes: Vec<Vec<(usize, usize, u8)>> = (0..nk)
        .into_par_iter()
        .map(|k| {
            let mut v = Vec::new();
            for ((j, i), &l) in labels.index_axis(ndarray::Axis(0), k).indexed_iter() {
                if l != ICS_REGION {
                    continue;
                }
                let p = g.index_to_lps([i as f64, j as f64, k as f64]);
                let best = pts
                    .iter()
                    .map(|(q, val)| ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2), *val))
                    .min_by(|a, b| a.0.total_cmp(&b.0))
                    .map(|x| x.1)
                    .unwrap_or(0);
                v.push((j, i, best));
            }
            v
        })
        .collect();
    for (k, plane) in planes.into_iter().enumerate() {
        for (j, i, val) in plane {
            out[[k, j, i]] = val;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rib_labels_match_totalsegmentator() {
        assert_eq!(rib(Side::Left, 1), 92);
        assert_eq!(rib(Side::Left, 12), 103);
        assert_eq!(rib(Side::Right, 1), 104);
        assert_eq!(rib(Side::Right, 12), 115);
        for side in Side::BOTH {
            for n in 1..=12 {
                assert_eq!(rib_of_label(rib(side, n)), Some((side, n)));
            }
        }
        assert_eq!(rib_of_label(116), None);
        assert_eq!(thoracic_vertebra(1), 43);
        assert_eq!(thoracic_vertebra(12), 32);
        assert_eq!(lumbar_vertebra(1), 31);
    }

    #[test]
    fn names_colour_table_and_class_map() {
        assert_eq!(name(rib(Side::Left, 3)).unwrap(), "rib_left_3");
        assert_eq!(name(thoracic_vertebra(1)).unwrap(), "vertebrae_T1");
        assert_eq!(name(lumbar_vertebra(5)).unwrap(), "vertebrae_L5");
        assert_eq!(name(STERNUM).unwrap(), "sternum");
        let ctbl = slicer_colour_table(&known(), "test");
        assert!(ctbl.lines().any(|l| l == "0 background 0 0 0 0"), "{ctbl}");
        for l in ctbl.lines().filter(|l| !l.starts_with('#')) {
            let f: Vec<&str> = l.split(' ').collect();
            assert_eq!(f.len(), 6, "value name R G B A: {l}");
            assert!(f[0].parse::<u8>().is_ok() && f[2..].iter().all(|x| x.parse::<u8>().is_ok()), "{l}");
        }
        let map = class_map_json(&known());
        assert_eq!(map["116"], "sternum");
        assert_eq!(map["205"], "intercostal_spaces");
        assert!(map.get("0").is_none());
        assert_eq!(ics_name(ics_value(Side::Right, 4)).unwrap(), "intercostal_space_right_4");
        assert!(ics_colour_table().lines().any(|l| l.starts_with("3 intercostal_space_left_3 ")));
    }
}
