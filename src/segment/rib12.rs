//! Rib 12 from a short piece: whether a piece too short for a rib, below rib 11 of a side counted down from rib 1,
//! is that side's rib 12.
//!
//! A 12th rib can be too short for [`super::ribs::rib_like`] (see the short 12th ribs in [`super::ribs`]); loosening
//! the rib test would take in the lumbar transverse processes, so such a piece is numbered 12 only here, on evidence:
//! [`find`] takes the ladder's numbered ribs of both sides and the described objects, picks the short pieces below
//! each side's lowest rib candidate that pass [`super::ribs::short_rib_shape`], and accepts one on a side by
//! [`accept_rib12`] (its level 0.6-1.5 local rib spacings below rib 11, a partner on the other side within half a
//! spacing, its medial end not one piece with the vertebra in the axial plane). It returns the accepted pieces with
//! their number's confidence ([`RIB12_SHORT_CONFIDENCE`] at most) and reason, the warnings for a side where two
//! pieces could be rib 12 or one near that level failed a test, and every piece it weighed with its evidence.
//!
//! Deliberately not done here: looking at voxels (the in-plane join test, [`super::ribs::joined_to_vertebra_in_plane`],
//! is handed in by the caller as a function), numbering any rib but 12, numbering a side not counted from rib 1, and
//! writing anything into the caller's label map, level lists or vertebral cross-check (the caller does that from the
//! result). It prints nothing and reads no environment.

use super::ribs::{self, Kind, ObjInfo};
use crate::labels::Side;

/// Short pieces are looked for between these distances (mm of level key) below the side's lowest rib candidate.
pub const SHORT_PIECE_MIN_BELOW_MM: f64 = 5.0;
pub const SHORT_PIECE_MAX_BELOW_MM: f64 = 100.0;
/// A side is searched only when it was counted down from rib 1 to rib 11 with at least this many numbered ribs.
pub const MIN_NUMBERED_RIBS: usize = 4;
/// The side's local rib spacing is the median of its last this many gaps (each divided by the ribs it spans).
pub const SPACING_GAPS: usize = 3;
/// Rib 12's level lies this many local rib spacings below rib 11's (at least, at most).
pub const BELOW_RIB11_MIN_SPACINGS: f64 = 0.6;
pub const BELOW_RIB11_MAX_SPACINGS: f64 = 1.5;
/// The spacing a level difference is divided by is at least this (mm), against a degenerate spacing.
pub const MIN_SPACING_MM: f64 = 1.0;
/// The partner on the other side lies within this many local rib spacings of the piece's level.
pub const PARTNER_TOLERANCE_SPACINGS: f64 = 0.5;
/// A medial end joined to its vertebra in the axial plane in more than one of this many of its slices is a
/// transverse process, not a rib's neck.
pub const JOINED_ONE_IN_SLICES: usize = 3;
/// A piece whose lowest voxel is at most this far (mm) above the bottom of the field is truncated by it.
pub const TRUNCATED_WITHIN_MM: f64 = 5.0;
/// A rejected piece is named in a warning when it lies within these many local rib spacings below rib 11 (where rib
/// 12 would be); pieces further off are not rib 12 candidates worth a warning.
pub const WARN_BELOW_RIB11_MIN_SPACINGS: f64 = 0.4;
pub const WARN_BELOW_RIB11_MAX_SPACINGS: f64 = 2.0;

/// Confidence given to a rib 12 accepted by [`accept_rib12`] (a rib counted from rib 1 gets 0.8-0.9).
pub const RIB12_SHORT_CONFIDENCE: f64 = 0.6;

/// What is known about a short piece below a side's rib 11 (see [`accept_rib12`]); levels are level keys, mm.
#[derive(Debug, Clone)]
pub struct Rib12Evidence {
    /// The piece's level: its medial end brought to 20 deg along the rib slope ([`ribs::level_of`] without the head).
    pub level: f64,
    /// The level of rib 11 on the same side.
    pub rib11_level: f64,
    /// The side's local rib spacing (median of its last [`SPACING_GAPS`] gaps), mm.
    pub spacing: f64,
    /// The nearest level, on the other side, of a piece that passes [`ribs::short_rib_shape`] or of a rib 12.
    pub partner_level: Option<f64>,
    /// (joined, slices) from [`ribs::joined_to_vertebra_in_plane`].
    pub joined: (usize, usize),
    /// Height of the piece's lowest voxel above the bottom of the field, mm.
    pub above_fov_bottom: f64,
}

/// Whether a short piece that passed [`ribs::short_rib_shape`] below rib 11 (the side counted from rib 1) is rib 12:
/// its level lies [`BELOW_RIB11_MIN_SPACINGS`]-[`BELOW_RIB11_MAX_SPACINGS`] local rib spacings below rib 11's, the
/// other side has a partner within [`PARTNER_TOLERANCE_SPACINGS`] of it, and its medial end is not one piece with
/// the vertebra in the axial plane (joined in at most one in [`JOINED_ONE_IN_SLICES`] of its slices). Its shortness
/// is explained either by the field (its lowest voxel within [`TRUNCATED_WITHIN_MM`] of the bottom: truncated) or by
/// the anatomy (a free end inside the field: a short floating rib). `Ok` holds the reason for the report, `Err` why
/// it was not accepted.
pub fn accept_rib12(e: &Rib12Evidence) -> Result<String, String> {
    let below = (e.rib11_level - e.level) / e.spacing.max(MIN_SPACING_MM);
    if !(BELOW_RIB11_MIN_SPACINGS..=BELOW_RIB11_MAX_SPACINGS).contains(&below) {
        return Err(format!(
            "{below:.2} rib spacings below rib 11 ({BELOW_RIB11_MIN_SPACINGS}-{BELOW_RIB11_MAX_SPACINGS} wanted)"
        ));
    }
    let partner = match e.partner_level {
        Some(p) if (p - e.level).abs() <= PARTNER_TOLERANCE_SPACINGS * e.spacing => p,
        Some(p) => return Err(format!("no partner on the other side (nearest {:.0} mm away)", (p - e.level).abs())),
        None => return Err("no partner on the other side".into()),
    };
    let (joined, slices) = e.joined;
    if slices == 0 || JOINED_ONE_IN_SLICES * joined > slices {
        return Err(format!(
            "its medial end is one piece with the vertebra in {joined} of {slices} slices (a transverse process?)"
        ));
    }
    let end = if e.above_fov_bottom <= TRUNCATED_WITHIN_MM {
        format!("truncated by the bottom of the field ({:.0} mm above it)", e.above_fov_bottom)
    } else {
        format!("short, its free end inside the field ({:.0} mm above the bottom)", e.above_fov_bottom)
    };
    Ok(format!(
        "the lowest rib is a short piece ({end}) whose neck and head lie in the \
         spine zone, taken as rib 12 because it leaves the spine downwards and laterally like the ribs above, lies \
         {below:.2} rib spacings ({:.0} mm) below rib 11, has a partner on the other side {:.0} mm from its level, \
         and is separate from the vertebra in {} of {slices} slices of its medial end (not a transverse process)",
        e.rib11_level - e.level,
        (partner - e.level).abs(),
        slices - joined
    ))
}

/// One side's ribs as the ladder numbered them.
#[derive(Debug, Clone)]
pub struct SideRibs {
    pub side: Side,
    /// The side's numbered main pieces (one per level), top to bottom in the ladder's order: (number 1-12, level
    /// key mm).
    pub mains: Vec<(u8, f64)>,
    /// The lowest level key of the side's rib candidates, mm (infinite when it has none).
    pub lowest_candidate_level: f64,
}

/// The inputs of [`find`].
#[derive(Debug, Clone, Copy)]
pub struct Input<'a> {
    /// The described objects (indices into this are what [`Rib12::obj`] names).
    pub info: &'a [ObjInfo],
    /// Left then right, as [`Side::BOTH`].
    pub sides: &'a [SideRibs; 2],
    /// The measured rib slope, mm of descent per degree ([`ribs::rib_slope`]).
    pub slope: f64,
    /// Half width of the spine zone, mm ([`ribs::RibParams::zone_half_width`]).
    pub zone_half_width: f64,
    /// Voxel volume, mm^3.
    pub vox_mm3: f64,
    /// LPS z of the bottom of the field, mm.
    pub fov_bottom: f64,
    /// The numbers were counted down from rib 1 (an agreeing rib-1 anchor, not numbered unverified).
    pub from_rib1: bool,
    /// The numbering's summary, quoted in the reason.
    pub summary: &'a str,
    /// The numbering's confidence; a rib 12 from a short piece gets at most [`RIB12_SHORT_CONFIDENCE`].
    pub base_confidence: f64,
}

/// A short piece taken as rib 12.
#[derive(Debug, Clone)]
pub struct Rib12 {
    /// Index into [`Input::info`].
    pub obj: usize,
    pub side: Side,
    /// Its level key, mm.
    pub level: f64,
    /// Its head's height (LPS z, mm) when it was followed from the medial end into the spine label.
    pub head_z: Option<f64>,
    pub confidence: f64,
    pub reason: String,
}

/// A short piece weighed as rib 12, with the verdict of [`accept_rib12`].
#[derive(Debug, Clone)]
pub struct Considered {
    pub side: Side,
    /// Index into [`Input::info`].
    pub obj: usize,
    pub evidence: Rib12Evidence,
    pub verdict: Result<String, String>,
}

/// What [`find`] decided.
#[derive(Debug, Clone, Default)]
pub struct Outcome {
    /// At most one per side.
    pub ribs: Vec<Rib12>,
    /// Per side in order: two or more pieces that could each be rib 12, or pieces near its level that failed.
    pub warnings: Vec<String>,
    /// Every piece weighed, in order.
    pub considered: Vec<Considered>,
}

/// The short pieces of one side that may be its lowest rib, cut from their neck and head at the spine zone's edge
/// (they pass [`ribs::short_rib_shape`]), between [`SHORT_PIECE_MIN_BELOW_MM`] and [`SHORT_PIECE_MAX_BELOW_MM`]
/// below the side's lowest rib candidate: (object index, level key mm).
fn short_pieces(input: &Input, s: &SideRibs) -> Vec<(usize, f64)> {
    let lowest = s.lowest_candidate_level;
    input
        .info
        .iter()
        .enumerate()
        .filter(|(_, o)| o.side == s.side && matches!(o.kind, Kind::Spine | Kind::Other))
        .map(|(m, o)| (m, ribs::level_of(o, input.slope, false)))
        .filter(|&(m, l)| {
            l < lowest - SHORT_PIECE_MIN_BELOW_MM
                && l > lowest - SHORT_PIECE_MAX_BELOW_MM
                && ribs::short_rib_shape(&input.info[m], input.zone_half_width, input.vox_mm3).is_ok()
        })
        .collect()
}

/// Rib 12 of each side from a short piece below its rib 11 (see the module's doc). `joined` gives
/// [`ribs::joined_to_vertebra_in_plane`] of an object.
pub fn find(input: &Input, joined: impl Fn(&ObjInfo) -> (usize, usize)) -> Outcome {
    let info = input.info;
    let short: Vec<Vec<(usize, f64)>> = input.sides.iter().map(|s| short_pieces(input, s)).collect();
    let mut out = Outcome::default();
    for (si, s) in input.sides.iter().enumerate() {
        let side = s.side;
        let mut mains = s.mains.clone();
        mains.sort_by_key(|m| m.0);
        let Some(&(last, rib11_level)) = mains.last() else { continue };
        if !(input.from_rib1 && last == 11 && mains.len() >= MIN_NUMBERED_RIBS) {
            continue;
        }
        // The local spacing: the median of the last gaps, each divided by the ribs it spans.
        let mut gaps: Vec<f64> =
            mains.windows(2).map(|w| (w[0].1 - w[1].1) / (w[1].0 - w[0].0).max(1) as f64).collect();
        gaps.drain(..gaps.len().saturating_sub(SPACING_GAPS));
        gaps.sort_by(|a, b| a.total_cmp(b));
        let spacing = gaps[gaps.len() / 2];
        // The other side's rib 12 levels, in the ladder's order.
        let other12: Vec<f64> = input.sides[1 - si].mains.iter().filter(|m| m.0 == 12).map(|m| m.1).collect();
        let mut accepted: Vec<(usize, f64, String)> = Vec::new();
        let mut rejected: Vec<(usize, String)> = Vec::new();
        for &(m, level) in &short[si] {
            let o = &info[m];
            let partner_level = short[1 - si]
                .iter()
                .map(|p| p.1)
                .chain(other12.iter().copied())
                .min_by(|a, b| (a - level).abs().total_cmp(&(b - level).abs()));
            let e = Rib12Evidence {
                level,
                rib11_level,
                spacing,
                partner_level,
                joined: joined(o),
                above_fov_bottom: o.bbox_lps[0][2] - input.fov_bottom,
            };
            let r = accept_rib12(&e);
            match &r {
                Ok(why) => accepted.push((m, level, why.clone())),
                Err(why) => {
                    let below = (rib11_level - level) / spacing;
                    if (WARN_BELOW_RIB11_MIN_SPACINGS..=WARN_BELOW_RIB11_MAX_SPACINGS).contains(&below) {
                        rejected.push((m, why.clone()));
                    }
                }
            }
            out.considered.push(Considered { side, obj: m, evidence: e, verdict: r });
        }
        let name = |m: usize| {
            let o = &info[m];
            format!(
                "{:.1} ml at z {:.0} to {:.0} mm",
                o.count as f64 * input.vox_mm3 / 1000.0,
                o.bbox_lps[0][2],
                o.bbox_lps[1][2]
            )
        };
        if accepted.len() == 1 {
            let (m, level, why) = accepted.pop().unwrap();
            let o = &info[m];
            // The head as for every rib (followed from the medial end into the spine label), when it was found
            // there; `head_z` falls back to the medial end's height otherwise, which is not the head.
            let followed = o.head_z.is_finite() && o.head_z != o.medial_z;
            let reason = format!(
                "level 12 counted down from rib 1 ({}): {why}{}",
                input.summary,
                if followed {
                    format!("; head followed from its medial end into the spine label, at z {:.0} mm", o.head_z)
                } else {
                    "; its head was not found in the spine label".to_string()
                }
            );
            out.ribs.push(Rib12 {
                obj: m,
                side,
                level,
                head_z: followed.then_some(o.head_z),
                confidence: RIB12_SHORT_CONFIDENCE.min(input.base_confidence),
                reason,
            });
        } else if accepted.len() > 1 {
            out.warnings.push(format!(
                "{} side: {} short pieces below rib 11 could each be rib 12 ({}): rib 12 left unnumbered",
                side.name(),
                accepted.len(),
                accepted.iter().map(|a| name(a.0)).collect::<Vec<_>>().join("; ")
            ));
        } else {
            for (m, why) in rejected {
                out.warnings.push(format!(
                    "{} side: a short rib-like piece below rib 11 ({}) was not taken as rib 12: {why}",
                    side.name(),
                    name(m)
                ));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rib_12_needs_the_level_a_partner_and_a_medial_end_apart_from_the_vertebra() {
        let good = Rib12Evidence {
            level: -309.0,
            rib11_level: -283.0,
            spacing: 30.0,
            partner_level: Some(-309.1),
            joined: (0, 7),
            above_fov_bottom: 16.0,
        };
        let why = accept_rib12(&good).expect("accepted");
        assert!(why.contains("free end inside the field (16 mm above the bottom)"), "{why}");
        assert!(why.contains("0.87 rib spacings (26 mm) below rib 11") && why.contains("7 of 7 slices"), "{why}");
        let cut = Rib12Evidence { above_fov_bottom: 2.0, ..good.clone() };
        assert!(accept_rib12(&cut).unwrap().contains("truncated by the bottom of the field"));
        // One joined slice in seven is a neck touching its transverse process; three in seven is not a rib.
        assert!(accept_rib12(&Rib12Evidence { joined: (1, 7), ..good.clone() }).is_ok());
        let tp = accept_rib12(&Rib12Evidence { joined: (3, 7), ..good.clone() }).unwrap_err();
        assert!(tp.contains("transverse process"), "{tp}");
        assert!(accept_rib12(&Rib12Evidence { joined: (0, 0), ..good.clone() }).is_err());
        // No partner, or one at another level.
        assert!(accept_rib12(&Rib12Evidence { partner_level: None, ..good.clone() }).unwrap_err().contains("partner"));
        let off = accept_rib12(&Rib12Evidence { partner_level: Some(-330.0), ..good.clone() }).unwrap_err();
        assert!(off.contains("21 mm away"), "{off}");
        // Too close under rib 11 (a piece of it), or two spacings down (rib 12 missed: an L1 transverse process).
        assert!(accept_rib12(&Rib12Evidence { level: -292.0, partner_level: Some(-292.0), ..good.clone() }).is_err());
        let low = accept_rib12(&Rib12Evidence { level: -343.0, partner_level: Some(-343.0), ..good.clone() });
        let low = low.unwrap_err();
        assert!(low.contains("2.00 rib spacings below rib 11 (0.6-1.5 wanted)"), "{low}");
    }

    #[test]
    fn a_side_not_counted_from_rib_1_or_without_rib_11_is_not_searched() {
        let sides = [
            SideRibs {
                side: Side::Left,
                mains: (1..=11).map(|n| (n, -30.0 * n as f64)).collect(),
                lowest_candidate_level: -330.0,
            },
            SideRibs {
                side: Side::Right,
                mains: (1..=10).map(|n| (n, -30.0 * n as f64)).collect(),
                lowest_candidate_level: -300.0,
            },
        ];
        let input = Input {
            info: &[],
            sides: &sides,
            slope: 0.55,
            zone_half_width: 38.0,
            vox_mm3: 1.0,
            fov_bottom: -400.0,
            from_rib1: true,
            summary: "rib 1 at the top",
            base_confidence: 0.9,
        };
        let out = find(&input, |_| panic!("no piece to test"));
        assert!(out.ribs.is_empty() && out.warnings.is_empty() && out.considered.is_empty());
    }
}
