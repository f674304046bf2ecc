//! Rib numbering for the whole rib cage at once: both sides and the spine together.
//!
//! Every rib piece that reaches the spine gets a level: the place of its head along the spine's curve
//! ([`SpineCurve`]: arc length down the spinal canal's front edge in the sagittal plane, so that with upper-thoracic
//! kyphosis, where the heads of ribs 1-3 step backwards more than downwards, consecutive heads are still a vertebra
//! apart). The levels of both sides are aligned ([`ladder`]: left and right ribs of one number articulate with the
//! same vertebra, so a left and a right head within half a rib spacing are a pair), a gap of 1.6 local spacings or
//! more is a level that both sides miss, and a small piece at the level of a full rib on its side is a piece of that
//! rib, never a rib of its own. The ladder's levels are then numbered by anchors ([`anchors`]), each of which says
//! which level is which rib: rib 1 at the top of the rib cage (the field shows the vertebra above it, and no rib
//! piece lies above it), rib 1 where a rib's anterior end meets the manubrium just below the jugular notch, rib 12 at
//! the lowest rib-bearing level (a floating rib with free field below it). Any anchor on either side numbers both
//! sides. The numbering that the most anchor weight agrees with is chosen; every anchor that disagrees is reported
//! and caps the confidence below 0.5, the level at which the planner tells the surgeon to count the ribs on the CT
//! before marking the ports. Without any anchor the ribs stay unnumbered.
//!
//! A piece that stands for two ribs (its head between two levels its side lacks, or far more voxels than its side's
//! ribs nearby beside such a level) makes no level and is listed in [`Ladder::two_ribs`]: the segment stage tries to
//! split it into its two ribs ([`super::fused`]) and builds the ladder again; where the split is not clean, it stays
//! unnumbered.
//!
//! Deliberately not done here: naming vertebrae (the cervical transverse foramina are not looked for), the sternal
//! angle as an anchor for rib 2, and cutting voxels (the split is [`super::fused`]'s).
//! The object search and the shape tests are in [`super::ribs`]; the vertebral cross-check in [`super::levels`].

use serde::{Deserialize, Serialize};

use crate::labels::Side;

/// Two heads on opposite sides closer than this many rib spacings along the spine are a pair (one level).
pub const PAIR_TOLERANCE: f64 = 0.5;
/// ... and, where a side's levels are extrapolated (fewer than three pieces reach the spine), within this many.
pub const THIN_PAIR_TOLERANCE: f64 = 0.75;
/// Two pieces on one side closer than this many spacings cannot both be ribs: the weaker is a piece of the other.
pub const SAME_LEVEL_TOLERANCE: f64 = 0.45;
/// Two pieces on one side nearer than [`SAME_LEVEL_TOLERANCE`] are still two ribs when both span this angle (deg)
/// and the smaller has this fraction of the larger's voxels.
pub const LONG_RIB_SPAN_DEG: f64 = 60.0;
pub const LIKE_SIZE_FRACTION: f64 = 0.5;
/// A piece with more than this many times the voxels of its side's ribs at the neighbouring levels, beside a level
/// where its side has no rib, stands for two ribs.
pub const TWO_RIBS_VOXELS: f64 = 1.6;
/// A one-sided level nearer than this many spacings to both its neighbours, which lack its side, is no level.
pub const BETWEEN_LEVELS: f64 = 0.75;
/// A gap of at least this many local spacings between consecutive levels holds a level both sides miss (the vertebrae
/// grow downwards, so the local spacing is that of the neighbouring gaps).
pub const MISSING_LEVEL_GAP: f64 = 1.75;
/// A piece joins the nearest level within this many local spacings.
pub const ATTACH_TOLERANCE: f64 = 0.45;
/// A piece spanning less than this angle round the chest (deg) that is not cut by the field is small ...
pub const WEAK_SPAN_DEG: f64 = 30.0;
/// ... and so is one with fewer voxels than this fraction of the median spine-reaching piece on its side; a piece
/// that is small by both counts is a fragment, never a level of its own.
pub const WEAK_VOXEL_FRACTION: f64 = 0.35;
/// The rib-1 anchor at the top of the rib cage needs the field to reach this many rib spacings above the top
/// level's heads (so that the vertebra above, which carries no rib, is in the field).
pub const TOP_ROOM_SPACINGS: f64 = 0.6;
/// Bone beside the spine above the top level that belongs to no rib piece, from this volume (ml) on, blocks the
/// rib-1 anchor at the top of the rib cage.
pub const BONE_ABOVE_ML: f64 = 0.5;
/// The rib-12 anchor needs this much field (mm) below the lowest level's lowest voxel (L1 and its level in view).
pub const BOTTOM_ROOM_MM: f64 = 30.0;
/// A floating rib's anterior end lies less than this far round the chest (deg; 180 = the front).
pub const FLOATING_MAX_THETA: f64 = 115.0;
/// A one-sided top level whose rib has less than this fraction of the voxels of the rib below it on its side, and
/// less than [`CERVICAL_SPAN_FRACTION`] of its angular span, is a possible cervical rib.
pub const CERVICAL_VOXEL_FRACTION: f64 = 0.3;
pub const CERVICAL_SPAN_FRACTION: f64 = 0.45;
/// Numbers resting on anchors that conflict get at most this confidence: below the planner's threshold (0.5).
pub const CONFLICT_CONFIDENCE: f64 = 0.45;

/// The anchors' weights: how much each says about the count (rib 1 is the surest landmark of the chest).
pub const WEIGHT_TOP_BOTH_SIDES: f64 = 0.9;
pub const WEIGHT_TOP_ONE_SIDE: f64 = 0.85;
pub const WEIGHT_MANUBRIUM: f64 = 0.8;
pub const WEIGHT_BELOW_CERVICAL: f64 = 0.55;
pub const WEIGHT_BOTTOM: f64 = 0.6;

/// A head further than this (mm, in the sagittal plane) from the spine's curve is not projected onto it.
pub const HEAD_OFF_CURVE_MM: f64 = 40.0;

/// The spine's curve in the sagittal plane, top to bottom, with its arc length.
#[derive(Debug, Clone)]
pub struct SpineCurve {
    /// LPS z, mm, strictly decreasing.
    z: Vec<f64>,
    /// LPS y of the curve at each z, mm.
    y: Vec<f64>,
    /// Arc length from the first point, mm.
    s: Vec<f64>,
}

impl SpineCurve {
    /// From (z, y) samples (any order; one per slice). `y` is smoothed by a running median and then a running mean
    /// over `smooth_mm` either side, so that a noisy slice does not bend the curve. `None` with fewer than 2 samples.
    pub fn new(samples: &[(f64, f64)], smooth_mm: f64) -> Option<SpineCurve> {
        let mut v: Vec<(f64, f64)> = samples.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
        v.sort_by(|a, b| b.0.total_cmp(&a.0));
        v.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-6);
        if v.len() < 2 {
            return None;
        }
        let z: Vec<f64> = v.iter().map(|p| p.0).collect();
        let raw: Vec<f64> = v.iter().map(|p| p.1).collect();
        // Symmetric windows (shrunk near the ends, so that a straight spine stays straight).
        let window = |k: usize| {
            let lo = (0..=k).rev().take_while(|&q| z[q] - z[k] <= smooth_mm).last().unwrap_or(k);
            let hi = (k..z.len()).take_while(|&q| z[k] - z[q] <= smooth_mm).last().unwrap_or(k);
            let m = (k - lo).min(hi - k);
            (k - m, k + m)
        };
        let med: Vec<f64> = (0..z.len())
            .map(|k| {
                let (lo, hi) = window(k);
                let mut w = raw[lo..=hi].to_vec();
                w.sort_by(|a, b| a.total_cmp(b));
                w[w.len() / 2]
            })
            .collect();
        let y: Vec<f64> = (0..z.len())
            .map(|k| {
                let (lo, hi) = window(k);
                med[lo..=hi].iter().sum::<f64>() / (hi + 1 - lo) as f64
            })
            .collect();
        let mut s = vec![0.0];
        for k in 1..z.len() {
            s.push(s[k - 1] + ((z[k - 1] - z[k]).powi(2) + (y[k - 1] - y[k]).powi(2)).sqrt());
        }
        Some(SpineCurve { z, y, s })
    }

    /// A straight vertical spine (s = -z): for tests and for scans without a traced canal.
    pub fn vertical(z_top: f64, z_bottom: f64) -> SpineCurve {
        SpineCurve { z: vec![z_top, z_bottom], y: vec![0.0, 0.0], s: vec![0.0, z_top - z_bottom] }
    }

    /// Arc length at height `z` (extended beyond the ends at one mm of arc per mm of height).
    pub fn s_at_z(&self, z: f64) -> f64 {
        let n = self.z.len();
        if z >= self.z[0] {
            return self.s[0] - (z - self.z[0]);
        }
        if z <= self.z[n - 1] {
            return self.s[n - 1] + (self.z[n - 1] - z);
        }
        let k = self.z.iter().position(|&q| q < z).unwrap_or(n - 1);
        let t = (self.z[k - 1] - z) / (self.z[k - 1] - self.z[k]);
        self.s[k - 1] + t * (self.s[k] - self.s[k - 1])
    }

    /// Arc length of the point of the curve nearest to (y, z) in the sagittal plane: the level of a rib head that
    /// lies beside the spine.
    pub fn s_of(&self, y: f64, z: f64) -> f64 {
        if !y.is_finite() {
            return self.s_at_z(z);
        }
        let (mut best, mut at) = (f64::INFINITY, self.s_at_z(z));
        for k in 1..self.z.len() {
            let (az, ay, bz, by) = (self.z[k - 1], self.y[k - 1], self.z[k], self.y[k]);
            let (dz, dy) = (bz - az, by - ay);
            let l2 = dz * dz + dy * dy;
            let t = if l2 > 0.0 { (((z - az) * dz + (y - ay) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
            let (pz, py) = (az + t * dz, ay + t * dy);
            let d = (pz - z).powi(2) + (py - y).powi(2);
            if d < best {
                best = d;
                at = self.s[k - 1] + t * (self.s[k] - self.s[k - 1]);
            }
        }
        // A head lies within a few centimetres of the canal's front edge; a point far from the curve (a head measured
        // off the spine, a short curve in a thin slab) takes the level of its height instead.
        if best > HEAD_OFF_CURVE_MM * HEAD_OFF_CURVE_MM {
            return self.s_at_z(z);
        }
        // Beyond the ends: continue vertically.
        if z > self.z[0] {
            at = at.min(self.s_at_z(z));
        } else if z < self.z[self.z.len() - 1] {
            at = at.max(self.s_at_z(z));
        }
        at
    }
}

/// One rib piece (a candidate of [`super::ribs::candidates`]) as the numbering sees it.
#[derive(Debug, Clone)]
pub struct Piece {
    pub side: Side,
    /// Level along the spine (arc length, mm, increasing downwards).
    pub s: f64,
    /// Height of the head (LPS z, mm), or of the level key where the piece does not reach the spine.
    pub head_z: f64,
    pub reaches_spine: bool,
    /// Highest and lowest LPS z of the piece, mm.
    pub z_top: f64,
    pub z_bottom: f64,
    /// Angular span round the chest axis (deg) and its anterior end's angle (180 = the front).
    pub theta_span: f64,
    pub theta_max: f64,
    pub voxels: usize,
    /// Cut by the first or last slice of the field.
    pub truncated: bool,
    /// Its anterior end lies at the manubrium's height, just below the jugular notch (see
    /// `segment::PieceMaker::piece`).
    pub at_manubrium: bool,
    /// Bone at a rib's place beside the spine above this piece, within two rib spacings, that belongs to no rib
    /// piece (ml; see `segment::bone_beside_spine`): a rib merged into the shoulder girdle would show there.
    pub bone_above_ml: f64,
}

/// Where a piece went.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The side's rib at this level.
    Main(usize),
    /// A further piece at the level of the side's rib `Main(level)`: one rib with it only if the caller finds that
    /// it continues it.
    Extra(usize),
    /// Above the top level (bone at a rib's place above the highest rib).
    Above,
    /// At no level.
    Stray,
}

/// One level of the ladder: a vertebra's pair of ribs.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Level {
    /// Arc length along the spine, mm.
    pub s_mm: f64,
    /// Indices of the main left and right pieces.
    pub left: Option<usize>,
    pub right: Option<usize>,
    /// Inserted where both sides miss the rib (the gap to its neighbours).
    pub inserted: bool,
}

/// The ladder of levels and where each piece went.
#[derive(Debug, Clone)]
pub struct Ladder {
    pub levels: Vec<Level>,
    pub roles: Vec<Role>,
    /// Median level-to-level spacing, mm of arc.
    pub spacing: f64,
    /// What was repaired, in words.
    pub notes: Vec<String>,
    /// Pieces that stand for two ribs (fused, or merged by thick slices), left out of the levels: candidates for
    /// [`super::fused::split_two_heads`].
    pub two_ribs: Vec<usize>,
}

fn median(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut v = v.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    Some(v[v.len() / 2])
}

/// Build the ladder from the pieces of both sides (see the module doc).
pub fn ladder(pieces: &[Piece]) -> Ladder {
    let mut notes = Vec::new();
    let mut roles = vec![Role::Stray; pieces.len()];
    // Small pieces never make a level of their own.
    let side_median = |side: Side| {
        median(
            &pieces.iter().filter(|p| p.side == side && p.reaches_spine).map(|p| p.voxels as f64).collect::<Vec<_>>(),
        )
        .unwrap_or(0.0)
    };
    let med = [side_median(Side::Left), side_median(Side::Right)];
    let si = |s: Side| (s == Side::Right) as usize;
    let weak = |p: &Piece| {
        p.theta_span < WEAK_SPAN_DEG && !p.truncated && (p.voxels as f64) < WEAK_VOXEL_FRACTION * med[si(p.side)]
    };
    // Levels come from the pieces that reach the spine; a side with fewer than three of them (a thin slab, where
    // the ribs are cut before they reach it) makes its levels from every piece, at their extrapolated levels.
    let at_spine = |side: Side| pieces.iter().filter(|p| p.side == side && p.reaches_spine).count();
    let thin = [at_spine(Side::Left) < 3, at_spine(Side::Right) < 3];
    let mut strong: [Vec<usize>; 2] = [Vec::new(), Vec::new()];
    for (n, p) in pieces.iter().enumerate() {
        if (p.reaches_spine || thin[si(p.side)]) && !weak(p) {
            strong[si(p.side)].push(n);
        }
    }
    for v in strong.iter_mut() {
        v.sort_by(|&a, &b| pieces[a].s.total_cmp(&pieces[b].s));
    }
    // A first spacing: the median step between consecutive strong pieces of either side.
    let steps: Vec<f64> =
        strong.iter().flat_map(|v| v.windows(2).map(|w| pieces[w[1]].s - pieces[w[0]].s).collect::<Vec<_>>()).collect();
    let sp0 = median(&steps).unwrap_or(24.0).clamp(12.0, 40.0);
    // Two strong pieces on one side at one level: the one with fewer voxels is a piece of the other, unless both are
    // long ribs of like size.
    let two_ribs = |a: &Piece, b: &Piece| {
        let (lo, hi) = (a.voxels.min(b.voxels) as f64, a.voxels.max(b.voxels) as f64);
        lo >= LIKE_SIZE_FRACTION * hi && a.theta_span >= LONG_RIB_SPAN_DEG && b.theta_span >= LONG_RIB_SPAN_DEG
    };
    for v in strong.iter_mut() {
        let mut keep: Vec<usize> = Vec::new();
        for &n in v.iter() {
            match keep.last().copied() {
                // Two long ribs of like size are two ribs, however near their heads were measured (a head drawn up
                // by an osteophyte): the alignment with the other side places them.
                Some(m)
                    if pieces[n].s - pieces[m].s < SAME_LEVEL_TOLERANCE * sp0 && !two_ribs(&pieces[n], &pieces[m]) =>
                {
                    let (big, small) = if pieces[n].voxels > pieces[m].voxels { (n, m) } else { (m, n) };
                    notes.push(format!(
                        "{} rib pieces {:.0} mm apart along the spine ({} and {} voxels): one level, the smaller is \
                         a piece of the larger",
                        pieces[n].side.name(),
                        pieces[n].s - pieces[m].s,
                        pieces[big].voxels,
                        pieces[small].voxels
                    ));
                    *keep.last_mut().unwrap() = big;
                }
                _ => keep.push(n),
            }
        }
        *v = keep;
    }
    // Align the two sides (Needleman-Wunsch: a pair scores by how close its heads are, a one-sided level scores 0).
    let (l, r) = (&strong[0], &strong[1]);
    // Extrapolated levels (a thin slab) are rougher than heads at the spine: they pair within THIN_PAIR_TOLERANCE.
    let tol = if thin[0] || thin[1] { THIN_PAIR_TOLERANCE } else { PAIR_TOLERANCE } * sp0;
    let score = |a: usize, b: usize| {
        let d = (pieces[a].s - pieces[b].s).abs();
        if d < tol {
            Some(1.0 - (d / tol).powi(2) + 0.01)
        } else {
            None
        }
    };
    let (nl, nr) = (l.len(), r.len());
    // dp[i][j]: best score aligning l[..i] with r[..j]; back[i][j]: 0 pair, 1 left alone, 2 right alone.
    let mut dp = vec![vec![0.0f64; nr + 1]; nl + 1];
    let mut back = vec![vec![0u8; nr + 1]; nl + 1];
    for i in 0..=nl {
        for j in 0..=nr {
            if i == 0 && j == 0 {
                continue;
            }
            let mut best = (f64::NEG_INFINITY, 0u8);
            if i > 0 && dp[i - 1][j] > best.0 {
                best = (dp[i - 1][j], 1);
            }
            if j > 0 && dp[i][j - 1] > best.0 {
                best = (dp[i][j - 1], 2);
            }
            if i > 0 && j > 0 {
                if let Some(sc) = score(l[i - 1], r[j - 1]) {
                    if dp[i - 1][j - 1] + sc > best.0 {
                        best = (dp[i - 1][j - 1] + sc, 0);
                    }
                }
            }
            dp[i][j] = best.0;
            back[i][j] = best.1;
        }
    }
    let mut levels: Vec<Level> = Vec::new();
    let (mut i, mut j) = (nl, nr);
    while i > 0 || j > 0 {
        match back[i][j] {
            0 => {
                let s = 0.5 * (pieces[l[i - 1]].s + pieces[r[j - 1]].s);
                levels.push(Level { s_mm: s, left: Some(l[i - 1]), right: Some(r[j - 1]), inserted: false });
                i -= 1;
                j -= 1;
            }
            1 => {
                levels.push(Level { s_mm: pieces[l[i - 1]].s, left: Some(l[i - 1]), right: None, inserted: false });
                i -= 1;
            }
            _ => {
                levels.push(Level { s_mm: pieces[r[j - 1]].s, left: None, right: Some(r[j - 1]), inserted: false });
                j -= 1;
            }
        }
    }
    levels.reverse();
    levels.sort_by(|a, b| a.s_mm.total_cmp(&b.s_mm));
    // A one-sided level squeezed between two levels that lack its side (both nearer than BETWEEN_LEVELS spacings) is
    // one piece standing for two ribs (fused, or merged by thick slices) or a head measured between two levels: it
    // makes no level, and its piece stays unnumbered, so that the numbers below it stay right.
    let mut between: Vec<usize> = Vec::new();
    let mut excluded = vec![false; pieces.len()];
    let mut fused: Vec<usize> = Vec::new();
    for k in 1..levels.len().saturating_sub(1) {
        let (a, m, b) = (&levels[k - 1], &levels[k], &levels[k + 1]);
        let side_of = |l: &Level| (l.left.is_some(), l.right.is_some());
        let (ml, mr) = side_of(m);
        if ml == mr {
            continue;
        }
        let lacks = |l: &Level| if ml { l.left.is_none() } else { l.right.is_none() };
        if lacks(a) && lacks(b) && m.s_mm - a.s_mm < BETWEEN_LEVELS * sp0 && b.s_mm - m.s_mm < BETWEEN_LEVELS * sp0 {
            let n = m.left.or(m.right).unwrap();
            notes.push(format!(
                "a {} rib piece lies between two levels ({:.0} and {:.0} mm from them along the spine) where that side has no other rib: one piece for two ribs (fused?), left unnumbered",
                pieces[n].side.name(),
                m.s_mm - a.s_mm,
                b.s_mm - m.s_mm
            ));
            between.push(k);
            excluded[n] = true;
            fused.push(n);
        }
    }
    for &k in between.iter().rev() {
        levels.remove(k);
    }
    // Levels both sides miss: a gap of MISSING_LEVEL_GAP local spacings or more.
    let gaps: Vec<f64> = levels.windows(2).map(|w| w[1].s_mm - w[0].s_mm).collect();
    let spacing = median(&gaps).unwrap_or(sp0).clamp(12.0, 40.0);
    let local = |g: usize| {
        let near: Vec<f64> =
            (g.saturating_sub(2)..(g + 3).min(gaps.len())).filter(|&x| x != g).map(|x| gaps[x]).collect();
        median(&near).unwrap_or(spacing).clamp(0.7 * spacing, 1.4 * spacing)
    };
    let mut filled: Vec<Level> = Vec::new();
    for (g, w) in levels.windows(2).enumerate() {
        if g == 0 {
            filled.push(w[0].clone());
        }
        let loc = local(g);
        let gap = w[1].s_mm - w[0].s_mm;
        // Only where both sides' levels are heads at the spine: extrapolated levels (a thin slab) are too rough.
        if !thin[0] && !thin[1] && gap >= MISSING_LEVEL_GAP * loc {
            let m = (gap / loc).round().max(2.0) as usize;
            notes.push(format!(
                "a gap of {gap:.0} mm along the spine between two rib levels ({:.1} local spacings of {loc:.0} mm) \
                 holds {} level(s) that neither side shows: left as gaps so that the numbers below stay right",
                gap / loc,
                m - 1
            ));
            for q in 1..m {
                filled.push(Level {
                    s_mm: w[0].s_mm + gap * q as f64 / m as f64,
                    left: None,
                    right: None,
                    inserted: true,
                });
            }
        }
        filled.push(w[1].clone());
    }
    if levels.len() == 1 {
        filled = levels.clone();
    }
    let mut levels = filled;
    // The lowest ribs can be short stubs (rib 12, a few centimetres long), too small to make a level above: small
    // pieces at the spine 0.6-1.6 spacings below the lowest level are a level of their own (one a side, the nearest
    // to one spacing below).
    if let Some(last) = levels.last().cloned() {
        let loc = if levels.len() >= 2 { last.s_mm - levels[levels.len() - 2].s_mm } else { spacing };
        let mut low = Level { s_mm: 0.0, left: None, right: None, inserted: false };
        for side in Side::BOTH {
            let best = (0..pieces.len())
                .filter(|&n| {
                    let p = &pieces[n];
                    let below = (p.s - last.s_mm) / loc;
                    p.side == side && p.reaches_spine && (0.6..=1.6).contains(&below)
                })
                .min_by(|&a, &b| {
                    let d = |n: usize| (pieces[n].s - last.s_mm - loc).abs();
                    d(a).total_cmp(&d(b))
                });
            if side == Side::Left {
                low.left = best;
            } else {
                low.right = best;
            }
        }
        let ss: Vec<f64> = [low.left, low.right].into_iter().flatten().map(|n| pieces[n].s).collect();
        if !ss.is_empty() {
            low.s_mm = ss.iter().sum::<f64>() / ss.len() as f64;
            notes.push(format!(
                "short rib pieces {:.1} spacings below the lowest full rib level make the lowest level ({})",
                (low.s_mm - last.s_mm) / loc,
                [low.left.map(|_| "left"), low.right.map(|_| "right")]
                    .into_iter()
                    .flatten()
                    .collect::<Vec<_>>()
                    .join(" and ")
            ));
            levels.push(low);
        }
    }
    for (k, lv) in levels.iter().enumerate() {
        for n in [lv.left, lv.right].into_iter().flatten() {
            roles[n] = Role::Main(k);
        }
    }
    // A piece much larger than its side's ribs at the neighbouring levels, beside a level where its side has no rib,
    // stands for two ribs (fused, or merged by thick slices): it stays unnumbered rather than give one number to two.
    for k in 0..levels.len() {
        for side in Side::BOTH {
            let at = |l: &Level| if side == Side::Left { l.left } else { l.right };
            let Some(n) = at(&levels[k]) else { continue };
            let empty_beside = [k.checked_sub(1), Some(k + 1)]
                .into_iter()
                .flatten()
                .filter(|&q| q < levels.len())
                .any(|q| at(&levels[q]).is_none() && !levels[q].inserted);
            let near: Vec<f64> = (k.saturating_sub(2)..(k + 3).min(levels.len()))
                .filter(|&q| q != k)
                .filter_map(|q| at(&levels[q]))
                .map(|m| pieces[m].voxels as f64)
                .collect();
            if let Some(m) = median(&near) {
                if empty_beside && near.len() >= 2 && pieces[n].voxels as f64 > TWO_RIBS_VOXELS * m {
                    notes.push(format!(
                        "a {} rib piece of {} voxels ({:.1} times its side's ribs nearby) beside a level where that side \
                         has no rib: one piece for two ribs (fused?), left unnumbered",
                        side.name(),
                        pieces[n].voxels,
                        pieces[n].voxels as f64 / m
                    ));
                    excluded[n] = true;
                    fused.push(n);
                }
            }
        }
    }
    for lv in levels.iter_mut() {
        for slot in [&mut lv.left, &mut lv.right] {
            if let Some(n) = slot.filter(|&n| excluded[n]) {
                roles[n] = Role::Stray;
                *slot = None;
            }
        }
    }
    // Every other piece: at the nearest level within the tolerance (the side's rib there if it has none), above the
    // top level, or stray.
    if let Some(top) = levels.first() {
        for (n, p) in pieces.iter().enumerate() {
            if matches!(roles[n], Role::Main(_)) || excluded[n] {
                continue;
            }
            let (k, d) = levels
                .iter()
                .enumerate()
                .map(|(k, lv)| (k, (lv.s_mm - p.s).abs()))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            let loc = if k + 1 < levels.len() {
                levels[k + 1].s_mm - levels[k].s_mm
            } else if k > 0 {
                levels[k].s_mm - levels[k - 1].s_mm
            } else {
                spacing
            };
            roles[n] = if d <= ATTACH_TOLERANCE * loc {
                Role::Extra(k)
            } else if p.s < top.s_mm {
                Role::Above
            } else {
                Role::Stray
            };
        }
    }
    // At a level with no main piece on a side, the largest extra piece of that side becomes the main piece.
    let mut order: Vec<usize> = (0..pieces.len()).collect();
    order.sort_by_key(|&n| std::cmp::Reverse(pieces[n].voxels));
    for n in order {
        if let Role::Extra(k) = roles[n] {
            let slot = if pieces[n].side == Side::Left { &mut levels[k].left } else { &mut levels[k].right };
            if slot.is_none() {
                *slot = Some(n);
                roles[n] = Role::Main(k);
            }
        }
    }
    fused.sort_unstable();
    fused.dedup();
    Ladder { levels, roles, spacing, notes, two_ribs: fused }
}

/// What the field and the anatomy around the ladder show, for [`anchors`].
#[derive(Debug, Clone)]
pub struct Field {
    /// LPS z of the field's top and bottom slices, mm.
    pub z_top: f64,
    pub z_bottom: f64,
}

/// A cue that names one level's rib number.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Cue {
    /// Short name: "rib 1 at the top of the rib cage", "rib 1 at the manubrium", "rib 12 at the lowest rib level".
    pub name: String,
    /// The ladder level it names (0 = top) and the number it gives that level.
    pub level: usize,
    pub number: u8,
    pub weight: f64,
    /// Whether the chosen numbering agrees with it.
    pub agrees: bool,
    pub detail: String,
}

/// Cues that did not fire, with why (for ribs.json).
#[derive(Debug, Clone, Default)]
pub struct AnchorSearch {
    pub cues: Vec<Cue>,
    pub not_found: Vec<String>,
    /// The level of a possible cervical rib (above rib 1), if one was seen.
    pub cervical: Option<usize>,
}

/// Look for the anchors on the ladder (see the module doc).
pub fn anchors(pieces: &[Piece], lad: &Ladder, field: &Field) -> AnchorSearch {
    let mut out = AnchorSearch::default();
    let lv = &lad.levels;
    if lv.is_empty() {
        return out;
    }
    let mains =
        |k: usize| -> Vec<&Piece> { [lv[k].left, lv[k].right].into_iter().flatten().map(|n| &pieces[n]).collect() };
    // Rib 1 at the top of the rib cage.
    let top = mains(0);
    let above: Vec<&Piece> =
        pieces.iter().zip(&lad.roles).filter(|(_, r)| **r == Role::Above).map(|(p, _)| p).collect();
    let head_z = top.iter().map(|p| p.head_z).fold(f64::NEG_INFINITY, f64::max);
    let room = field.z_top - head_z;
    let bone_above = top.iter().map(|p| (p.side, p.bone_above_ml)).filter(|b| b.1 >= BONE_ABOVE_ML).collect::<Vec<_>>();
    let one_sided_top = top.len() == 1;
    let cervical = if one_sided_top && lv.len() > 1 {
        let p = top[0];
        let below = if p.side == Side::Left { lv[1].left } else { lv[1].right };
        below.map(|b| &pieces[b]).filter(|b| {
            (p.voxels as f64) < CERVICAL_VOXEL_FRACTION * b.voxels as f64
                && p.theta_span < CERVICAL_SPAN_FRACTION * b.theta_span
        })
    } else {
        None
    };
    if let Some(b) = cervical {
        out.cervical = Some(0);
        out.not_found.push(format!(
            "rib 1 at the top of the rib cage: the top level holds one small {} rib ({} voxels, {:.0} deg round the \
             chest) above a full rib ({} voxels, {:.0} deg): a possible cervical rib",
            top[0].side.name(),
            top[0].voxels,
            top[0].theta_span,
            b.voxels,
            b.theta_span
        ));
        let room1 = field.z_top - mains(1).iter().map(|p| p.head_z).fold(f64::NEG_INFINITY, f64::max);
        out.cues.push(Cue {
            name: "rib 1 below a cervical rib".into(),
            level: 1,
            number: 1,
            weight: WEIGHT_BELOW_CERVICAL,
            agrees: false,
            detail: format!(
                "the first full pair of ribs below a small one-sided rib, {room1:.0} mm below the top of the field"
            ),
        });
    } else if !above.is_empty() {
        out.not_found.push(format!(
            "rib 1 at the top of the rib cage: {} rib-like piece(s) lie above the highest rib level (highest at z \
             {:.0} mm): a rib may be missed above it",
            above.len(),
            above.iter().map(|p| p.z_top).fold(f64::NEG_INFINITY, f64::max)
        ));
    } else if let Some((side, ml)) = bone_above.first() {
        out.not_found.push(format!(
            "rib 1 at the top of the rib cage: {ml:.1} ml of bone beside the spine above the highest {} rib belongs to no rib (a rib 1 merged into the shoulder girdle?)",
            side.name()
        ));
    } else if room < TOP_ROOM_SPACINGS * lad.spacing {
        out.not_found.push(format!(
            "rib 1 at the top of the rib cage: the field ends {room:.0} mm above the highest rib (less than {:.0} mm, \
             {TOP_ROOM_SPACINGS} rib spacings: the level above is not in view)",
            TOP_ROOM_SPACINGS * lad.spacing
        ));
    } else {
        let sides = top.iter().map(|p| p.side.name()).collect::<Vec<_>>().join(" and ");
        out.cues.push(Cue {
            name: "rib 1 at the top of the rib cage".into(),
            level: 0,
            number: 1,
            weight: if one_sided_top { WEIGHT_TOP_ONE_SIDE } else { WEIGHT_TOP_BOTH_SIDES },
            agrees: false,
            detail: format!(
                "the highest rib level ({sides}), heads at the spine, {room:.0} mm of field above it with no rib piece"
            ),
        });
    }
    // Rib 1 at the manubrium: the top level's (below a cervical rib, the next level's) anterior end lies at the
    // manubrium's height. Only the top rib is asked: rib 2's anterior end can lie as high (30 mm below the notch).
    let k1 = if out.cervical.is_some() { 1 } else { 0 };
    if k1 < lv.len() && mains(k1).iter().any(|p| p.at_manubrium) {
        out.cues.push(Cue {
            name: "rib 1 at the manubrium".into(),
            level: k1,
            number: 1,
            weight: WEIGHT_MANUBRIUM,
            agrees: false,
            detail: "the highest rib's anterior end lies at the manubrium's top, just below the jugular notch".into(),
        });
    } else {
        out.not_found
            .push("rib 1 at the manubrium: the highest rib's anterior end is not at the manubrium's top".into());
    }
    // Rib 12 at the lowest rib-bearing level.
    let last = lv.len() - 1;
    let bottom = mains(last);
    let low = bottom.iter().map(|p| p.z_bottom).fold(f64::INFINITY, f64::min);
    let room_below = low - field.z_bottom;
    if bottom.is_empty() {
        out.not_found.push("rib 12 at the lowest rib level: the lowest level is inferred".into());
    } else if room_below < BOTTOM_ROOM_MM {
        out.not_found.push(format!(
            "rib 12 at the lowest rib level: the field ends {room_below:.0} mm below the lowest rib (less than \
             {BOTTOM_ROOM_MM:.0} mm: a rib below may be cut off)"
        ));
    } else if let Some(p) = bottom.iter().find(|p| p.theta_max > FLOATING_MAX_THETA || p.truncated || !p.reaches_spine)
    {
        out.not_found.push(format!(
            "rib 12 at the lowest rib level: the lowest {} rib reaches {:.0} deg round the chest (a floating rib ends \
             before {FLOATING_MAX_THETA:.0})",
            p.side.name(),
            p.theta_max
        ));
    } else {
        out.cues.push(Cue {
            name: "rib 12 at the lowest rib level".into(),
            level: last,
            number: 12,
            weight: WEIGHT_BOTTOM,
            agrees: false,
            detail: format!(
                "the lowest rib-bearing level, floating ribs with {room_below:.0} mm of field below them (assumes 12 \
                 pairs)"
            ),
        });
    }
    out
}

/// The numbering chosen from the cues: the number of the top level, the confidence it carries, and the cues marked
/// agreeing or not.
#[derive(Debug, Clone)]
pub struct Choice {
    /// Number of ladder level 0 (level k gets `first + k`); `None` when no cue fixes it or cues tie.
    pub first: Option<i32>,
    pub confidence: f64,
    pub cues: Vec<Cue>,
    pub summary: String,
}

/// Choose the numbering that the most cue weight agrees with.
pub fn choose(mut cues: Vec<Cue>) -> Choice {
    let mut votes: std::collections::BTreeMap<i32, f64> = Default::default();
    for c in &cues {
        *votes.entry(c.number as i32 - c.level as i32).or_insert(0.0) += c.weight;
    }
    let mut ranked: Vec<(i32, f64)> = votes.into_iter().collect();
    ranked.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let Some(&(first, w)) = ranked.first() else {
        return Choice { first: None, confidence: 0.0, cues, summary: "no anchor in the field of view".into() };
    };
    if ranked.get(1).is_some_and(|r| (r.1 - w).abs() < 1e-9) {
        return Choice {
            first: None,
            confidence: 0.0,
            summary: format!(
                "anchors conflict with equal weight ({}): ribs left unnumbered",
                cues.iter()
                    .map(|c| format!("{} says level {} is rib {}", c.name, c.level + 1, c.number))
                    .collect::<Vec<_>>()
                    .join("; ")
            ),
            cues,
        };
    }
    for c in cues.iter_mut() {
        c.agrees = c.number as i32 - c.level as i32 == first;
    }
    let best = cues.iter().filter(|c| c.agrees).map(|c| c.weight).fold(0.0, f64::max);
    let against: Vec<&Cue> = cues.iter().filter(|c| !c.agrees).collect();
    let confidence = if against.is_empty() { best } else { best.min(CONFLICT_CONFIDENCE) };
    let summary = format!(
        "numbered by {}{}",
        cues.iter().filter(|c| c.agrees).map(|c| c.name.as_str()).collect::<Vec<_>>().join(" and "),
        if against.is_empty() {
            String::new()
        } else {
            format!(
                "; CONFLICT: {} (numbers not sure: count the ribs on the CT)",
                against
                    .iter()
                    .map(|c| format!("{} would make level {} rib {} ({})", c.name, c.level + 1, c.number, c.detail))
                    .collect::<Vec<_>>()
                    .join("; ")
            )
        }
    );
    Choice { first: Some(first), confidence, cues, summary }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn piece(side: Side, s: f64) -> Piece {
        Piece {
            side,
            s,
            reaches_spine: true,
            z_top: -s + 5.0,
            z_bottom: -s - 60.0,
            theta_span: 120.0,
            theta_max: 140.0,
            voxels: 5000,
            truncated: false,
            at_manubrium: false,
            head_z: -s,
            bone_above_ml: 0.0,
        }
    }

    fn both(levels: &[f64]) -> Vec<Piece> {
        levels.iter().flat_map(|&s| [piece(Side::Left, s), piece(Side::Right, s + 2.0)]).collect()
    }

    #[test]
    fn spine_curve_measures_arc_length_and_projects_heads_beside_it() {
        // A spine tilted 45 degrees: y = z (going up means going back), from z = 0 down to z = -100.
        let samples: Vec<(f64, f64)> = (0..=100).map(|k| (-(k as f64), -(k as f64))).collect();
        let c = SpineCurve::new(&samples, 2.0).unwrap();
        let r2 = 2f64.sqrt();
        assert!((c.s_at_z(-50.0) - 50.0 * r2).abs() < 1e-6);
        // A head 10 mm off the curve, perpendicular to it, at the curve point z = -50: s = 50 sqrt 2.
        let (z, y) = (-50.0 + 10.0 / r2, -50.0 - 10.0 / r2);
        assert!((c.s_of(y, z) - 50.0 * r2).abs() < 1e-6, "{}", c.s_of(y, z));
        // Two heads at one height but 20 mm apart front to back are 14 mm apart along the spine.
        assert!((c.s_of(-40.0, -50.0) - c.s_of(-60.0, -50.0)).abs() > 13.0);
        // Beyond the ends the curve goes on vertically.
        assert!((c.s_at_z(10.0) + 10.0).abs() < 1e-9);
    }

    #[test]
    fn ladder_pairs_the_sides_and_leaves_a_gap_for_a_rib_both_sides_miss() {
        // Levels every 24 mm; level 5 missing on both sides.
        let s: Vec<f64> = (0..12).filter(|&k| k != 5).map(|k| 24.0 * k as f64).collect();
        let p = both(&s);
        let lad = ladder(&p);
        assert_eq!(lad.levels.len(), 12, "{:?}", lad.levels);
        assert!(lad.levels[5].inserted && lad.levels[5].left.is_none());
        assert!(lad.levels.iter().enumerate().all(|(k, l)| k == 5 || (l.left.is_some() && l.right.is_some())));
        assert!((lad.spacing - 24.0).abs() < 1.0);
    }

    #[test]
    fn a_small_piece_beside_a_rib_is_not_a_level_and_a_one_sided_rib_keeps_the_numbers_below() {
        let mut p = both(&(0..12).map(|k| 24.0 * k as f64).collect::<Vec<_>>());
        // A fragment on the left 9 mm below left level 2 (a tubercle or transverse process piece).
        p.push(Piece { theta_span: 14.0, voxels: 500, ..piece(Side::Left, 57.0) });
        // The right rib at level 7 is missing (merged into the scapula).
        p.retain(|q| !(q.side == Side::Right && (q.s - 170.0).abs() < 1.0));
        let lad = ladder(&p);
        assert_eq!(lad.levels.len(), 12);
        assert_eq!(lad.roles[p.len() - 1], Role::Extra(2));
        assert!(lad.levels[7].right.is_none() && lad.levels[7].left.is_some());
    }

    #[test]
    fn two_pieces_of_one_rib_at_one_level_are_one_level() {
        let mut p = both(&(0..10).map(|k| 24.0 * k as f64).collect::<Vec<_>>());
        // Left rib at level 4 in two pieces 4 mm apart in level, the second with 0.3 of the first's voxels.
        p.push(Piece { voxels: 1500, ..piece(Side::Left, 100.0) });
        let lad = ladder(&p);
        assert_eq!(lad.levels.len(), 10);
        assert!(matches!(lad.roles[p.len() - 1], Role::Extra(4)), "{:?}", lad.roles[p.len() - 1]);
        // Two long ribs of like size stay two ribs however near their heads were measured (a head drawn up by an
        // osteophyte): the alignment with the other side places them.
        let mut p = both(&(0..10).map(|k| 24.0 * k as f64).collect::<Vec<_>>());
        // Right rib 5's head drawn up to 10.5 mm below right rib 4's (within the same-level tolerance, 10.8 mm), and
        // 11.5 mm from left rib 5's (within the pairing tolerance, 12 mm).
        for q in p.iter_mut().filter(|q| q.side == Side::Right && (q.s - 122.0).abs() < 1.0) {
            q.s = 108.5;
        }
        let lad = ladder(&p);
        assert_eq!(lad.levels.len(), 10, "{:?}", lad.levels);
        assert!(lad.levels.iter().all(|l| l.left.is_some() && l.right.is_some()), "{:?}", lad.levels);
    }

    #[test]
    fn one_piece_between_two_levels_makes_no_level() {
        let mut p = both(&(0..12).map(|k| 24.0 * k as f64).collect::<Vec<_>>());
        // Right ribs 4 and 5 fused into one piece whose head sits half-way between their levels.
        p.retain(|q| q.side != Side::Right || ((q.s - 98.0).abs() >= 1.0 && (q.s - 122.0).abs() >= 1.0));
        p.push(Piece { voxels: 9000, ..piece(Side::Right, 110.0) });
        let lad = ladder(&p);
        assert_eq!(lad.levels.len(), 12, "{:?}", lad.levels);
        assert_eq!(lad.roles[p.len() - 1], Role::Stray);
        assert_eq!(lad.two_ribs, vec![p.len() - 1]);
        assert!(lad.levels[4].right.is_none() && lad.levels[5].right.is_none() && lad.levels[6].right.is_some());
    }

    fn field() -> Field {
        Field { z_top: 30.0, z_bottom: -400.0 }
    }

    #[test]
    fn rib_1_at_the_top_numbers_both_sides_and_the_bottom_agrees_with_12_levels() {
        let mut p = both(&(0..12).map(|k| 24.0 * k as f64).collect::<Vec<_>>());
        for q in p.iter_mut().filter(|q| q.s > 250.0) {
            q.theta_max = 90.0;
        }
        let lad = ladder(&p);
        let a = anchors(&p, &lad, &Field { z_top: 30.0, z_bottom: -360.0 });
        let c = choose(a.cues);
        assert_eq!(c.first, Some(1), "{}", c.summary);
        assert!(c.cues.iter().all(|q| q.agrees), "{:?}", c.cues);
        assert_eq!(c.confidence, WEIGHT_TOP_BOTH_SIDES);
    }

    #[test]
    fn eleven_pairs_keep_the_numbers_from_rib_1_and_report_the_conflict() {
        let mut p = both(&(0..11).map(|k| 24.0 * k as f64).collect::<Vec<_>>());
        for q in p.iter_mut().filter(|q| q.s > 220.0) {
            q.theta_max = 90.0;
        }
        let lad = ladder(&p);
        let c = choose(anchors(&p, &lad, &Field { z_top: 30.0, z_bottom: -360.0 }).cues);
        assert_eq!(c.first, Some(1));
        assert!(c.confidence < 0.5);
        assert!(
            c.summary.contains("CONFLICT") && c.summary.contains("rib 12 at the lowest rib level"),
            "{}",
            c.summary
        );
    }

    #[test]
    fn a_field_without_room_above_or_below_has_no_anchor() {
        let p = both(&(0..8).map(|k| 24.0 * k as f64).collect::<Vec<_>>());
        let lad = ladder(&p);
        let a = anchors(&p, &lad, &Field { z_top: 8.0, z_bottom: -200.0 });
        assert!(a.cues.is_empty(), "{:?}", a.cues);
        assert_eq!(choose(a.cues).first, None);
        // A rib piece above the top level blocks the top anchor even with room.
        let mut p = both(&(1..8).map(|k| 24.0 * k as f64).collect::<Vec<_>>());
        p.push(Piece { reaches_spine: false, theta_span: 50.0, ..piece(Side::Left, 0.0) });
        let lad = ladder(&p);
        let a = anchors(&p, &lad, &field());
        assert!(a.cues.iter().all(|c| c.name != "rib 1 at the top of the rib cage"), "{:?}", a.cues);
    }

    #[test]
    fn a_small_one_sided_rib_above_the_first_pair_is_a_possible_cervical_rib() {
        let mut p = both(&(1..13).map(|k| 24.0 * k as f64).collect::<Vec<_>>());
        p.push(Piece { theta_span: 30.0, voxels: 800, ..piece(Side::Right, 0.0) });
        let lad = ladder(&p);
        assert_eq!(lad.levels.len(), 13);
        let a = anchors(&p, &lad, &field());
        assert_eq!(a.cervical, Some(0));
        let c = choose(a.cues);
        assert_eq!(c.first, Some(0), "{}", c.summary);
    }
}
