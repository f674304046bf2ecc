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

/// True for any vertebra label (TotalSegmentator 26-50) or the unresolved spine.
/// Either lung.
pub fn is_lung(label: u8) -> bool {
    label == LUNG_LEFT || label == LUNG_RIGHT
}

pub fn is_spine(label: u8) -> bool {
    (26..=50).contains(&label) || label == SPINE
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
}
