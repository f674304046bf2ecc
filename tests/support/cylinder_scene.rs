//! The synthetic CABG scene shared by `tests/plan.rs` and `benches/plan.rs`: a cylinder body with left ICS 2-7,
//! the LIMA and the LAD, so that the planner is exercised on exact, hand-checkable geometry.
#![allow(dead_code)]

use portplan::fit::site::PortSite;
use portplan::fit::surface::{BodySurface, SkinRing};
use portplan::fit::targets::TargetCurve;
use portplan::fit::{Anatomy, IcsCurve, IcsSample, LineCrossing, Provenance, Spline};
use portplan::labels::Side;

pub const R_SKIN: f64 = 160.0;

/// Half the sternum's width in the scene: a port's distance to the sternum is its arc length from the midline less
/// this, so that the sternal end of every ICS (u below about 0.05) is closer to the sternum than the 25 mm margin.
pub const STERNUM_HALF_WIDTH_MM: f64 = 30.0;

/// The site of a port of ICS `k` at arc length `arc_mm` from the midline: between ribs k and k+1, 7 mm from each,
/// skin imaged.
pub fn site(k: u8, arc_mm: f64) -> PortSite {
    PortSite {
        bone_clearance_mm: 7.0,
        nearest_bone: Some(format!("rib_left_{k}")),
        rib_above: Some(k),
        rib_below: Some(k + 1),
        above: format!("rib {k} at 7.0 mm"),
        below: format!("rib {} at 7.0 mm", k + 1),
        sternum_distance_mm: Some(arc_mm - STERNUM_HALF_WIDTH_MM),
        skin_entry: None,
        skin_imaged: true,
        skin_note: String::new(),
    }
}

/// A cylinder body (radius 160 mm, axis z, table at y = 160), left ICS 2-7 as arcs 25 mm under the skin from
/// 20 deg to 95 deg lateral of anterior, the LIMA and LAD inside.
pub fn phantom_anatomy() -> Anatomy {
    let rings: Vec<SkinRing> = (0..=50)
        .map(|k| SkinRing { z: -450.0 + 10.0 * k as f64, centre: [0.0, 0.0], radius_mm: vec![R_SKIN; 72] })
        .collect();
    let body = BodySurface { rings, posterior_y_mm: R_SKIN, anterior_y_mm: -R_SKIN };
    let mut ics = Vec::new();
    for k in 2u8..=7 {
        let z = -80.0 - 25.0 * k as f64;
        let r = R_SKIN - 25.0;
        let (a0, a1) = (20f64.to_radians(), 95f64.to_radians());
        let at = |u: f64| {
            let a = a0 + (a1 - a0) * u;
            [r * a.sin(), -r * a.cos(), z]
        };
        let pts: Vec<[f64; 3]> = (0..=20).map(|i| at(i as f64 / 20.0)).collect();
        let spline = Spline::fit(&pts, 8).unwrap();
        let samples = (0..=50)
            .map(|i| {
                let u = i as f64 / 50.0;
                let a = a0 + (a1 - a0) * u;
                IcsSample {
                    u,
                    point: spline.point(u),
                    tangent: [a.cos(), a.sin(), 0.0],
                    normal: [a.sin(), -a.cos(), 0.0],
                    width_mm: Some(15.0),
                    clearance_upper_mm: Some(7.0),
                    clearance_lower_mm: Some(7.0),
                    skin_point: Some([R_SKIN * a.sin(), -R_SKIN * a.cos(), z]),
                    depth_mm: Some(25.0),
                    up: [0.0, 0.0, 1.0],
                    site: site(k, r * a),
                }
            })
            .collect();
        let length_mm = spline.length();
        let crossings = vec![
            LineCrossing { line: "MCL".into(), u: 0.2, point: at(0.2), miss_mm: 0.0 },
            LineCrossing { line: "AAL".into(), u: 0.6, point: at(0.6), miss_mm: 0.0 },
            LineCrossing { line: "MAL".into(), u: 1.0, point: at(1.0), miss_mm: 0.0 },
        ];
        ics.push(IcsCurve {
            side: Side::Left,
            number: k,
            numbering_confidence: 1.0,
            numbering_note: String::new(),
            spline,
            length_mm,
            samples,
            crossings,
        });
    }
    let lima: Vec<[f64; 3]> = (0..10).map(|i| [25.0, -125.0, -150.0 - 10.0 * i as f64]).collect();
    let lad: Vec<[f64; 3]> = (0..5).map(|i| [35.0, -80.0, -220.0 - 8.0 * i as f64]).collect();
    Anatomy {
        format_version: portplan::fit::ANATOMY_FORMAT_VERSION,
        ics,
        reference_lines: vec![],
        lima: Some(TargetCurve {
            name: "LIMA".into(),
            curve: lima.clone(),
            targets: lima,
            provenance: Provenance::Automatic("test".into()),
        }),
        lad: Some(TargetCurve {
            name: "LAD".into(),
            curve: lad.clone(),
            targets: lad,
            provenance: Provenance::Automatic("test".into()),
        }),
        heart: None,
        coronary_calcium: vec![],
        coronary_calcium_threshold_hu: portplan::fit::coronary::CALCIUM_HU,
        body,
        abdomen: None,
        warnings: vec![],
    }
}
