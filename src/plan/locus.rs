//! Where along each ICS a CABG port may be cut.
//!
//! The fit stage probes every sample of an ICS curve ([`crate::fit::site`]: bone clearance, the ribs above and
//! below, the sternum, the skin entry). Here the planner's rules (`port_bone_clearance_mm`, `port_sternal_margin_mm`
//! in `[plan]`) judge each sample, and the port of that ICS is kept to the longest run of consecutive samples that
//! pass: its u bounds in the search and the SQP. Decision: one interval, not every passing stretch, so that the
//! optimiser's bounds stay simple; on the shared chests the failing samples sit at the ends of the curves (the
//! sternal border, the costal cartilages, the field of view's edge) and the longest run is the curve's middle.
//! The ends of a run are passing samples; between two samples (2 % of the curve apart) the site is not probed, so
//! the verification probes each final remote centre again on the label map ([`verify_sites`]).
//!
//! Deliberately not done: re-deriving the rules from the instrument's real cannula diameter (the robot file does
//! not carry it; the margins are stated in the procedure file).

use serde::{Deserialize, Serialize};

use super::PlanConfig;
use crate::fit::site::{probe, PortSite, SiteGrid, SiteRules};
use crate::fit::IcsCurve;
use crate::labels::Side;

/// The part of one ICS curve where a port may be cut.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PortLocus {
    pub side: Side,
    pub number: u8,
    /// u of the first and last sample of the longest run of passing samples; `None` when no two consecutive
    /// samples pass.
    pub range: Option<(f64, f64)>,
    /// Samples that pass, of all.
    pub passing: usize,
    pub samples: usize,
    /// Why the other samples fail, most frequent first ("12 x above it lies ..."), empty when all pass.
    pub excluded: Vec<String>,
}

/// The site rules of a `[plan]` section.
pub fn rules(cfg: &PlanConfig) -> SiteRules {
    SiteRules { bone_clearance_mm: cfg.port_bone_clearance_mm, sternal_margin_mm: cfg.port_sternal_margin_mm }
}

/// Judges every sample of `curve` and keeps the longest passing run.
pub fn locus(curve: &IcsCurve, rules: &SiteRules) -> PortLocus {
    let fails: Vec<Vec<String>> = curve.samples.iter().map(|s| s.site.failures(curve.number, rules)).collect();
    let mut best: Option<(usize, usize)> = None;
    let mut start = None;
    for (i, f) in fails.iter().map(|f| f.is_empty()).chain(std::iter::once(false)).enumerate() {
        match (f, start) {
            (true, None) => start = Some(i),
            (false, Some(s0)) => {
                if i - s0 >= 2 && best.is_none_or(|(a, b)| i - s0 > b - a + 1) {
                    best = Some((s0, i - 1));
                }
                start = None;
            }
            _ => {}
        }
    }
    // Reasons by kind: the text without its numbers ("4.7 mm from rib_left_5" counts with "3.9 mm from rib_left_4").
    let mut kinds: Vec<(String, usize, String)> = Vec::new();
    for f in fails.iter().flatten() {
        let kind: String = f.chars().filter(|c| !c.is_ascii_digit() && *c != '.' && *c != '-').collect();
        match kinds.iter_mut().find(|k| k.0 == kind) {
            Some(k) => k.1 += 1,
            None => kinds.push((kind, 1, f.clone())),
        }
    }
    kinds.sort_by_key(|k| std::cmp::Reverse(k.1));
    PortLocus {
        side: curve.side,
        number: curve.number,
        range: best.map(|(a, b)| (curve.samples[a].u, curve.samples[b].u)),
        passing: fails.iter().filter(|f| f.is_empty()).count(),
        samples: fails.len(),
        excluded: kinds.into_iter().map(|(_, n, example)| format!("{n} x {example}")).collect(),
    }
}

impl PortLocus {
    /// "no port site on left ICS 7: 30 x ..., 12 x ..." (when the range is empty).
    pub fn describe_empty(&self) -> String {
        format!(
            "no stretch of {} ICS {} where a port may be cut ({} of {} samples pass): {}",
            self.side.name(),
            self.number,
            self.passing,
            self.samples,
            self.excluded.join("; ")
        )
    }
}

/// The site of a port of `curve` at `u` with its remote centre at `position`, probed on the label map.
pub fn probe_port(sites: &SiteGrid, curve: &IcsCurve, u: f64, position: [f64; 3]) -> PortSite {
    probe(sites, curve.side, position, curve.up(u), curve.normal(u))
}

/// The verification's check of the final ports: each remote centre probed again on the label map and judged.
/// Returns (passed, smallest bone clearance, detail).
pub fn verify_sites(sites: &SiteGrid, ports: &[(&IcsCurve, f64, [f64; 3])], rules: &SiteRules) -> (bool, f64, String) {
    let mut ok = true;
    let mut worst = f64::INFINITY;
    let mut detail = Vec::new();
    for (curve, u, pos) in ports {
        let s = probe_port(sites, curve, *u, *pos);
        worst = worst.min(s.bone_clearance_mm);
        let f = s.failures(curve.number, rules);
        ok &= f.is_empty();
        detail.push(format!(
            "{} ICS {} at u = {u:.3}: {:.1} mm from {}, {} above, {} below, {}, skin {}{}",
            curve.side.name(),
            curve.number,
            s.bone_clearance_mm,
            s.nearest_bone.as_deref().unwrap_or("bone"),
            s.above,
            s.below,
            s.sternum_distance_mm.map(|d| format!("{d:.0} mm from the sternum")).unwrap_or("no sternum".into()),
            if s.skin_imaged { "imaged".to_string() } else { format!("not imaged ({})", s.skin_note) },
            if f.is_empty() { String::new() } else { format!(" - FAILS: {}", f.join("; ")) }
        ));
    }
    (ok, worst, detail.join("; "))
}
