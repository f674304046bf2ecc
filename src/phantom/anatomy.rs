//! The geometric model of the phantom: every structure as profiles, ellipses and swept tubes in LPS mm.
//!
//! Frame: x = patient left, y = posterior, z = superior; T1's body centre is at z = 0. The level spacing `h`
//! (about 24 mm) and a body scale `s` (about 1) come from the seed; everything else is written in terms of them.
//!
//! The rib cage is a surface `cage_point(side, phi, z)`: at height z an ellipse of semi-axes `A(z)` (lateral) and
//! `B(z)` (antero-posterior) whose posterior extreme is fixed just behind the spinal canal; `phi` runs from 0 at the
//! anterior midline through pi/2 (lateral) to pi (posterior midline). Each rib's body is a curve on that surface
//! (phi from its posterior angle to its anterior end, z falling as phi falls), so ribs, intercostal spaces, costal
//! cartilages, the LIMA and the lungs are all consistent with one surface. The rib's posterior end (angle,
//! tubercle, neck, head) leaves the surface and runs medially to its own vertebra.

use std::f64::consts::PI;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::labels::{self, Side};
pub(super) use crate::volume::{add, lerp as lerp3, scale, sub, unit};
use crate::volume::{cross, dot, norm, Vec3};

use super::PhantomSpec;

pub(super) fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Piecewise interpolation of a knot table, smooth (cosine-eased) between knots, constant outside.
fn table(knots: &[(f64, f64)], x: f64) -> f64 {
    if x <= knots[0].0 {
        return knots[0].1;
    }
    for w in knots.windows(2) {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        if x <= x1 {
            let t = (x - x0) / (x1 - x0);
            let e = 0.5 - 0.5 * (PI * t).cos();
            return y0 + (y1 - y0) * e;
        }
    }
    knots[knots.len() - 1].1
}

/// Cubic Hermite point between p0 and p1 with end tangents m0, m1.
fn hermite(p0: Vec3, p1: Vec3, m0: Vec3, m1: Vec3, t: f64) -> Vec3 {
    let (t2, t3) = (t * t, t * t * t);
    let h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
    let h10 = t3 - 2.0 * t2 + t;
    let h01 = -2.0 * t3 + 3.0 * t2;
    let h11 = t3 - t2;
    let mut p = [0.0; 3];
    for c in 0..3 {
        p[c] = h00 * p0[c] + h10 * m0[c] + h01 * p1[c] + h11 * m1[c];
    }
    p
}

/// A smooth curve through control points (Catmull-Rom), sampled about every `step` mm.
fn catmull_rom(ctrl: &[Vec3], step: f64) -> Vec<Vec3> {
    let n = ctrl.len();
    let mut out = vec![ctrl[0]];
    for i in 0..n - 1 {
        let p0 = if i == 0 { sub(scale(ctrl[0], 2.0), ctrl[1]) } else { ctrl[i - 1] };
        let p3 = if i + 2 >= n { sub(scale(ctrl[n - 1], 2.0), ctrl[n - 2]) } else { ctrl[i + 2] };
        let (p1, p2) = (ctrl[i], ctrl[i + 1]);
        let m1 = scale(sub(p2, p0), 0.5);
        let m2 = scale(sub(p3, p1), 0.5);
        let steps = ((norm(sub(p2, p1)) / step).ceil() as usize).max(1);
        for s in 1..=steps {
            out.push(hermite(p1, p2, m1, m2, s as f64 / steps as f64));
        }
    }
    out
}

/// Arc length of a polyline.
pub(super) fn polyline_length(p: &[Vec3]) -> f64 {
    p.windows(2).map(|w| norm(sub(w[1], w[0]))).sum()
}

/// Resample a polyline at (nearly) uniform arc-length spacing, keeping both ends.
pub(super) fn resample(p: &[Vec3], spacing: f64) -> Vec<Vec3> {
    let total = polyline_length(p);
    let n = ((total / spacing).round() as usize).max(1);
    let step = total / n as f64;
    let mut out = Vec::with_capacity(n + 1);
    out.push(p[0]);
    let (mut seg, mut seg_start) = (0usize, 0.0f64);
    for m in 1..n {
        let target = m as f64 * step;
        while seg + 1 < p.len() - 1 && seg_start + norm(sub(p[seg + 1], p[seg])) < target {
            seg_start += norm(sub(p[seg + 1], p[seg]));
            seg += 1;
        }
        let len = norm(sub(p[seg + 1], p[seg]));
        let t = if len > 0.0 { ((target - seg_start) / len).clamp(0.0, 1.0) } else { 0.0 };
        out.push(lerp3(p[seg], p[seg + 1], t));
    }
    out.push(p[p.len() - 1]);
    out
}

/// A tubular structure swept along a centreline: elliptical cross-section with half-height `rh` (along `b`, the
/// direction closest to superior) and half-thickness `rt` (along `n`), a cortical shell of `shell_mm`.
#[derive(Debug, Clone)]
pub(super) struct Tube {
    pub label: u8,
    pub hu_shell: i16,
    pub hu_core: i16,
    pub shell_mm: f64,
    /// Margin (mm) around the tube: for soft tubes it keeps lung out (mediastinal structures); for rib tubes it is the
    /// joint space that a vertebra keeps off the rib ([`RIB_JOINT_MM`]); 0 for the other bones.
    pub margin_mm: f64,
    pub pts: Vec<Vec3>,
    pub rh: Vec<f64>,
    pub rt: Vec<f64>,
    pub n: Vec<Vec3>,
    pub b: Vec<Vec3>,
}

impl Tube {
    /// Build from a dense centreline and a radius profile `radii(arc_from_start, arc_to_end) -> (rh, rt)`.
    pub fn new(
        label: u8,
        hu_shell: i16,
        hu_core: i16,
        shell_mm: f64,
        margin_mm: f64,
        centre: &[Vec3],
        radii: impl Fn(f64, f64) -> (f64, f64),
    ) -> Tube {
        let pts = resample(centre, 0.7);
        let total = polyline_length(&pts);
        let np = pts.len();
        let (mut rh, mut rt, mut n, mut b) = (vec![], vec![], vec![], vec![]);
        let mut s = 0.0;
        for i in 0..np {
            if i > 0 {
                s += norm(sub(pts[i], pts[i - 1]));
            }
            let (h, th) = radii(s, total - s);
            rh.push(h);
            rt.push(th);
            let d = unit(sub(pts[(i + 1).min(np - 1)], pts[i.saturating_sub(1)]));
            let up = [0.0, 0.0, 1.0];
            let mut bb = sub(up, scale(d, dot(up, d)));
            if norm(bb) < 1e-6 {
                bb = [1.0, 0.0, 0.0];
            }
            let bb = unit(bb);
            b.push(bb);
            n.push(cross(d, bb));
        }
        Tube { label, hu_shell, hu_core, shell_mm, margin_mm, pts, rh, rt, n, b }
    }

    /// Largest half-extent of the cross-section plus the margin.
    pub fn max_reach(&self) -> f64 {
        self.rh.iter().chain(self.rt.iter()).fold(0.0f64, |m, &r| m.max(r)) + self.margin_mm
    }
}

/// One vertebra (C6 = -1, C7 = 0, T1 = 1 ... T12 = 12, L1 = 13, L2 = 14).
#[derive(Debug, Clone)]
pub(super) struct Vertebra {
    pub label: u8,
    /// Centre of the body, z.
    pub z: f64,
    /// Half-height of the body (the disc fills the rest of the level).
    pub half_h: f64,
    pub rx: f64,
    pub ry: f64,
    /// y of the body centre.
    pub y: f64,
}

/// Everything about one rib the rasteriser and the ground truth need.
#[derive(Debug, Clone)]
pub(super) struct Rib {
    pub side: Side,
    pub number: u8,
    /// Posterior angle: start of the cage part.
    pub phi_a: f64,
    pub z_a: f64,
    /// Anterior end of the bony rib.
    pub phi_e: f64,
    pub z_e: f64,
    /// Far end of the costal cartilage (sternal end for ribs 1-7, junction with the cartilage above for 8-10;
    /// equal to the bony end for the floating ribs). The cartilage runs on the cage linearly in (phi, z).
    pub phi_s: f64,
    pub z_s: f64,
    /// Dense centreline, head (vertebral end) first.
    pub dense: Vec<Vec3>,
}

#[derive(Debug, Clone)]
pub(super) struct Ellipsoid {
    pub c: Vec3,
    pub semi: Vec3,
    /// Unit axes of the semi-axes.
    pub axes: [Vec3; 3],
}

impl Ellipsoid {
    /// Unit sphere at the origin (a placeholder until the model sets it).
    pub fn sphere() -> Ellipsoid {
        Ellipsoid { c: [0.0; 3], semi: [1.0; 3], axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] }
    }

    /// Sum of squared normalised coordinates: < 1 inside, 1 on the surface.
    pub fn q(&self, p: Vec3) -> f64 {
        let d = sub(p, self.c);
        (0..3).map(|a| (dot(d, self.axes[a]) / self.semi[a]).powi(2)).sum()
    }
    /// Half-extent along world axis `w`.
    pub fn extent(&self, w: usize) -> f64 {
        (0..3).map(|a| (self.semi[a] * self.axes[a][w]).powi(2)).sum::<f64>().sqrt()
    }
}

/// The whole geometric model.
#[derive(Debug, Clone)]
pub(super) struct Model {
    pub s: f64,
    pub h: f64,
    pub z_top: f64,
    pub y_back: f64,
    /// Table top y (the table lies below, y larger).
    pub y_table: f64,
    pub with_table: bool,
    /// y of the posterior surface of the vertebral bodies (front of the spinal canal).
    pub y_cf: f64,
    pub canal_r: f64,
    pub cord_r: f64,
    pub fat_mm: f64,
    pub a_max: f64,
    pub z_dome0: f64,
    pub z_apex: f64,
    /// Lung boundary inset from the rib-cage surface.
    pub lung_inset: f64,
    pub verts: Vec<Vertebra>,
    pub ribs: Vec<Rib>,
    pub rib_tubes: Vec<Tube>,
    pub cartilages: Vec<(Side, u8, Vec<Vec3>)>,
    /// Bones and cartilage (ribs first, in `ribs` order, then cartilages, then clavicles).
    pub bone_tubes: Vec<Tube>,
    /// Soft tubes: aorta, trachea, bronchi, oesophagus.
    pub soft_tubes: Vec<Tube>,
    pub heart: Ellipsoid,
    pub liver: Ellipsoid,
    pub gallbladder: Ellipsoid,
    pub spleen: Ellipsoid,
    pub stomach: Ellipsoid,
    /// Right, left.
    pub kidneys: [Ellipsoid; 2],
    pub z_dome_right: f64,
    pub z_dome_left: f64,
    /// The cage ellipse the diaphragm is shaped on (at the domes, 40 mm down).
    pub diaphragm_cage: (f64, f64, f64),
    pub z_jugular: f64,
    pub z_angle: f64,
    pub z_xiphi: f64,
    pub z_xiphoid_tip: f64,
    pub scap_z_sup: f64,
    pub scap_z_inf: f64,
    pub lima: Vec<Vec3>,
    pub lad: Vec<Vec3>,
    pub noise_sigma: f64,
}

/// Anterior-end x (mm, before scaling) of ribs 1-10 and the anterior-end angle of the floating ribs 11-12.
const RIB_END_X: [f64; 10] = [38.0, 50.0, 58.0, 66.0, 74.0, 82.0, 90.0, 96.0, 100.0, 102.0];
/// Width (mm) of the joint spaces where a rib meets its vertebra (costovertebral at the head, costotransverse at the
/// tubercle): the vertebra keeps this far off the rib's surface (the rib tube's margin, see `raster`). Real joints
/// are 1-2 mm of cartilage and fluid; at the phantom's 1.5 mm voxels 3 mm is what keeps a voxel of joint between
/// the two bones along every diagonal, as a CT shows a dark line there.
pub(super) const RIB_JOINT_MM: f64 = 3.0;

/// Drop from the head to the anterior end, in level spacings.
const RIB_DROP: [f64; 12] = [1.9, 2.6, 2.9, 3.0, 3.05, 3.15, 3.3, 3.4, 3.5, 3.6, 2.7, 1.3];
/// Sternal end of cartilage k minus its rib end (z, mm): upper cartilages run down to the sternum, lower ones up.
const CARTILAGE_RISE: [f64; 7] = [-5.0, -3.0, 0.0, 3.0, 8.0, 16.0, 25.0];

impl Model {
    pub fn new(spec: &PhantomSpec) -> Model {
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0x5048_414e_544f_4d31);
        let s = rng.random_range(0.9..1.1);
        let h = 24.0 * rng.random_range(0.95..1.05);
        let slope = rng.random_range(0.92..1.08);
        let fat_mm = rng.random_range(9.0..15.0) * s;
        let noise_sigma = rng.random_range(10.0..14.0);
        let y_back = 112.0;
        let y_cf = y_back - 68.0 * s;

        // Vertebrae C6..L2 from T1 (z = 0) down, levels a little taller going down.
        let mut verts = Vec::new();
        let level = |n: i32| -> f64 {
            if n <= 0 {
                0.75 * h
            } else {
                h * (0.95 + 0.1 * (n - 1) as f64 / 13.0)
            }
        };
        let mut z = 2.0 * 0.75 * h; // C6
        for n in -1..=14i32 {
            if n > -1 {
                z -= 0.5 * (level(n - 1) + level(n));
            }
            let f = ((n - 1).max(0) as f64) / 13.0;
            let (rx, ry, disc) = if n <= 0 {
                (10.0 * s, 8.0 * s, 4.0)
            } else {
                ((13.0 + 9.0 * f) * s, (10.5 + 6.0 * f) * s, 4.5 + 5.0 * f)
            };
            verts.push(Vertebra { label: (44 - n) as u8, z, half_h: 0.5 * (level(n) - disc), rx, ry, y: y_cf - ry });
        }
        let vert = |n: i32| verts[(n + 1) as usize].clone();

        let mut m = Model {
            s,
            h,
            z_top: 52.0,
            y_back,
            y_table: y_back + 1.5,
            with_table: spec.table,
            y_cf,
            canal_r: 8.0 * s,
            cord_r: 4.5 * s,
            fat_mm,
            a_max: 134.0 * s,
            z_dome0: -7.1 * h,
            z_apex: 0.75 * h,
            lung_inset: 8.0,
            verts: verts.clone(),
            ribs: vec![],
            rib_tubes: vec![],
            cartilages: vec![],
            bone_tubes: vec![],
            soft_tubes: vec![],
            heart: Ellipsoid { c: [0.0; 3], semi: [1.0; 3], axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] },
            liver: Ellipsoid { c: [0.0; 3], semi: [1.0; 3], axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] },
            gallbladder: Ellipsoid::sphere(),
            spleen: Ellipsoid::sphere(),
            stomach: Ellipsoid::sphere(),
            kidneys: [Ellipsoid::sphere(), Ellipsoid::sphere()],
            z_dome_right: vert(9).z + 0.2 * h,
            z_dome_left: vert(9).z - 0.3 * h,
            diaphragm_cage: (1.0, 1.0, 0.0),
            z_jugular: 0.0,
            z_angle: 0.0,
            z_xiphi: 0.0,
            z_xiphoid_tip: 0.0,
            scap_z_sup: vert(2).z + 5.0,
            scap_z_inf: vert(7).z - 10.0,
            lima: vec![],
            lad: vec![],
            noise_sigma,
        };

        // Ribs.
        for side in Side::BOTH {
            for k in 1..=12u8 {
                let rib = m.build_rib(side, k, slope);
                m.ribs.push(rib);
            }
        }
        // Sternal levels from the rib ends.
        let rib_l = |m: &Model, k: u8| m.ribs[(k - 1) as usize].clone();
        let notch_z: Vec<f64> = (1..=7u8).map(|k| rib_l(&m, k).z_e + CARTILAGE_RISE[(k - 1) as usize]).collect();
        m.z_jugular = notch_z[0] + 10.0;
        m.z_angle = notch_z[1];
        m.z_xiphi = notch_z[6] - 5.0;
        m.z_xiphoid_tip = m.z_xiphi - 35.0;

        // Rib tubes.
        for r in &m.ribs {
            let (rh0, rt0) = match r.number {
                1 => (3.6, 6.5),
                2 => (5.0, 3.5),
                11 => (4.6, 3.0),
                12 => (4.5, 2.8),
                _ => (6.0, 3.1),
            };
            let floating = r.number >= 11;
            let radii = move |from_head: f64, to_end: f64| {
                let w = smoothstep(26.0, 6.0, from_head);
                let (mut a, mut b) = (rh0 + (4.6 - rh0) * w, rt0 + (4.6 - rt0) * w);
                if floating {
                    let tip = 0.45 + 0.55 * smoothstep(0.0, 30.0, to_end);
                    a *= tip;
                    b = (b * tip).max(1.8);
                }
                (a, b)
            };
            let t = Tube::new(labels::rib(r.side, r.number), 760, 280, 1.3, RIB_JOINT_MM, &r.dense, radii);
            m.rib_tubes.push(t);
        }

        // Costal cartilages: 1-7 to the sternum, 8-10 to the cartilage above.
        let mut cart_tubes = vec![];
        for side in Side::BOTH {
            let sg = side.sign();
            let mut paths: Vec<Vec<Vec3>> = vec![];
            for k in 1..=10u8 {
                let ri = m.ribs.iter().position(|r| r.side == side && r.number == k).expect("rib built");
                let r = m.ribs[ri].clone();
                let (phi_s, z_s) = if k <= 7 {
                    let zs = notch_z[(k - 1) as usize];
                    let xs = m.sternum_half_width(zs) - 1.5;
                    let (a, _, _) = m.cage(zs);
                    ((xs / a).clamp(0.0, 0.99).asin(), zs)
                } else {
                    // Join the cartilage above about 40% of the way from its rib end, just below it.
                    let above = &paths[(k - 2) as usize];
                    let target = above[(above.len() as f64 * 0.42) as usize];
                    let (a, _, _) = m.cage(target[2]);
                    ((target[0].abs() / a).clamp(0.0, 0.99).asin(), target[2] - 3.5)
                };
                m.ribs[ri].phi_s = phi_s;
                m.ribs[ri].z_s = z_s;
                paths.push(m.cage_path(sg, r.phi_e, r.z_e, phi_s, z_s));
            }
            for (k, p) in paths.iter().enumerate() {
                let k = k as u8 + 1;
                let (rh0, rt0) = if k == 1 { (4.5, 6.5) } else { (5.0, 4.0) };
                let t = Tube::new(labels::COSTAL_CARTILAGE, 130, 120, 1.0, 0.0, p, move |_, _| (rh0, rt0));
                cart_tubes.push(t);
                m.cartilages.push((side, k, p.clone()));
            }
        }

        // Clavicles: from the manubrium laterally, up and back, above rib 1.
        let mut clav_tubes = vec![];
        for side in Side::BOTH {
            let sg = side.sign();
            let z0 = m.z_jugular + 6.0;
            let w = m.sternum_half_width(m.z_jugular);
            let y0 = m.sternum_y(m.z_jugular) - 4.0;
            let yf = |z: f64| m.body_front(z) + m.fat_mm + 10.0;
            let ctrl = [
                [sg * (w + 5.0), y0, z0],
                [sg * 55.0 * s, yf(z0 + 10.0) + 2.0, z0 + 10.0],
                [sg * 95.0 * s, yf(z0 + 20.0) + 16.0, z0 + 20.0],
                [sg * 118.0 * s, yf(z0 + 26.0) + 42.0, z0 + 26.0],
            ];
            let p = catmull_rom(&ctrl, 0.5);
            let label = if side == Side::Left { labels::CLAVICLE_LEFT } else { labels::CLAVICLE_RIGHT };
            clav_tubes.push(Tube::new(label, 760, 300, 2.0, 0.0, &p, |_, _| (6.0, 6.5)));
        }
        m.bone_tubes = m.rib_tubes.clone();
        m.bone_tubes.extend(cart_tubes);
        m.bone_tubes.extend(clav_tubes);
        m.apply_variant(&spec.variant);

        m.diaphragm_cage = m.cage(m.z_dome_right - 40.0);
        m.build_organs();
        m.build_lima();
        m
    }

    /// Body lateral semi-axis at z.
    pub fn body_a(&self, z: f64) -> f64 {
        let l = -z / self.h;
        self.s
            * table(
                &[(-2.2, 58.0), (-1.3, 66.0), (0.2, 140.0), (1.5, 152.0), (4.0, 160.0), (9.0, 160.0), (13.5, 150.0)],
                l,
            )
    }
    /// Body antero-posterior semi-axis at z (before the back is flattened on the table).
    pub fn body_b(&self, z: f64) -> f64 {
        let l = -z / self.h;
        self.s
            * table(
                &[
                    (-2.2, 60.0),
                    (-1.3, 64.0),
                    (0.2, 90.0),
                    (1.5, 97.0),
                    (4.0, 110.0),
                    (8.0, 114.0),
                    (10.0, 112.0),
                    (13.5, 108.0),
                ],
                l,
            )
    }
    /// Body ellipse centre y: the ellipse reaches 8 mm past the back plane, which clips it flat.
    pub fn body_yc(&self, z: f64) -> f64 {
        self.y_back + 8.0 - self.body_b(z)
    }
    pub fn body_front(&self, z: f64) -> f64 {
        self.body_yc(z) - self.body_b(z)
    }

    /// Dome profile of the upper rib cage (1 below `z_dome0`, 0 at the apex).
    fn dome(&self, z: f64) -> f64 {
        if z <= self.z_dome0 {
            1.0
        } else {
            let r = (z - self.z_dome0) / (self.z_apex - self.z_dome0);
            (1.0 - r * r).max(0.0).sqrt()
        }
    }

    /// Rib-cage ellipse at z: (A, B, yc).
    pub fn cage(&self, z: f64) -> (f64, f64, f64) {
        let l = -z / self.h;
        let taper = 1.0 - 0.06 * smoothstep(10.5, 13.5, l);
        let a = (self.a_max * self.dome(z).max(0.05) * taper).min(self.body_a(z) - self.fat_mm - 10.0);
        let y_post = self.y_cf + 20.0 * self.s;
        let b_body = 0.5 * (y_post - (self.body_front(z) + self.fat_mm + 10.0));
        let b = b_body * (0.75 + 0.25 * self.dome(z));
        (a.max(5.0), b.max(5.0), y_post - b)
    }

    pub fn cage_point(&self, sign: f64, phi: f64, z: f64) -> Vec3 {
        let (a, b, yc) = self.cage(z);
        [sign * a * phi.sin(), yc - b * phi.cos(), z]
    }

    /// A path on the cage surface from (phi0, z0) to (phi1, z1), linear in phi and z, ~0.5 mm steps.
    fn cage_path(&self, sign: f64, phi0: f64, z0: f64, phi1: f64, z1: f64) -> Vec<Vec3> {
        let n = 200;
        (0..=n)
            .map(|i| {
                let t = i as f64 / n as f64;
                self.cage_point(sign, phi0 + (phi1 - phi0) * t, z0 + (z1 - z0) * t)
            })
            .collect()
    }

    /// A rib's cage part at `phi` (between its angle and its anterior end).
    pub fn rib_point(&self, r: &Rib, phi: f64) -> Vec3 {
        let t = ((r.phi_a - phi) / (r.phi_a - r.phi_e)).clamp(0.0, 1.0);
        let g = 0.85 * t + 0.15 * t * t;
        self.cage_point(r.side.sign(), phi, r.z_a - (r.z_a - r.z_e) * g)
    }

    /// The costal curve of a rib at `phi`: its bony part (phi >= phi_e), else its costal cartilage.
    pub fn costal_point(&self, r: &Rib, phi: f64) -> Vec3 {
        if phi >= r.phi_e || r.phi_s >= r.phi_e {
            return self.rib_point(r, phi);
        }
        let t = ((r.phi_e - phi) / (r.phi_e - r.phi_s)).clamp(0.0, 1.0);
        self.cage_point(r.side.sign(), phi, r.z_e + (r.z_s - r.z_e) * t)
    }

    /// Change the rib tubes for the spec's variant (see [`super::Variant`]). The ribs' truth (`self.ribs`) keeps
    /// every rib; `ground_truth` leaves out those the variant removes.
    fn apply_variant(&mut self, v: &super::Variant) {
        let rib_label = |side: Side, k: u8| labels::rib(side, k);
        if v.eleven_pairs {
            self.bone_tubes.retain(|t| t.label != rib_label(Side::Left, 12) && t.label != rib_label(Side::Right, 12));
        }
        let radii = |_: f64, _: f64| (3.2, 2.8);
        if let Some(side) = v.cervical_rib {
            // From C7's transverse process laterally, back and then forward, dropping 12 mm: a free end at 50 mm.
            let sg = side.sign();
            let c7 = &self.verts[1];
            let z = c7.z + 0.25 * 0.75 * self.h;
            let ctrl = [
                [sg * (c7.rx * 0.87 + 6.5), self.y_cf - 0.5 * c7.ry, z],
                [sg * (c7.rx + 18.0 * self.s), self.y_cf + 10.0 * self.s, z - 2.0],
                [sg * (c7.rx + 34.0 * self.s), self.y_cf + 8.0 * self.s, z - 7.0],
                [sg * (c7.rx + 44.0 * self.s), self.y_cf - 4.0 * self.s, z - 12.0],
            ];
            let p = catmull_rom(&ctrl, 0.5);
            self.bone_tubes.push(Tube::new(labels::OTHER_BONE, 760, 280, 1.3, RIB_JOINT_MM, &p, radii));
        }
        if let Some((side, k)) = v.split_rib {
            let r = self.ribs.iter().find(|r| r.side == side && r.number == k).expect("rib built").clone();
            let label = rib_label(side, k);
            if let Some(t) = self.bone_tubes.iter().position(|t| t.label == label) {
                let old = self.bone_tubes.remove(t);
                // Split at the lateral wall: the dense point furthest from the midline.
                let mid =
                    (0..r.dense.len()).max_by(|&a, &b| r.dense[a][0].abs().total_cmp(&r.dense[b][0].abs())).unwrap();
                let mut cut = mid;
                let mut gap = 0.0;
                while cut + 1 < r.dense.len() && gap < 6.0 {
                    gap += norm(sub(r.dense[cut + 1], r.dense[cut]));
                    cut += 1;
                }
                // Each piece keeps the radii the whole rib had at the same place (nearest resampled point).
                let near = |p: Vec3| {
                    let n = (0..old.pts.len())
                        .min_by(|&a, &b| norm(sub(old.pts[a], p)).total_cmp(&norm(sub(old.pts[b], p))))
                        .unwrap();
                    (old.rh[n], old.rt[n])
                };
                for part in [&r.dense[..=mid], &r.dense[cut..]] {
                    let mut t =
                        Tube::new(label, old.hu_shell, old.hu_core, old.shell_mm, old.margin_mm, part, |_, _| {
                            (0.0, 0.0)
                        });
                    for (n, p) in t.pts.clone().iter().enumerate() {
                        let (h, th) = near(*p);
                        t.rh[n] = h;
                        t.rt[n] = th;
                    }
                    self.bone_tubes.push(t);
                }
            }
        }
        if let Some((side, k)) = v.fused_ribs {
            // A bar of bone from rib k down to rib k+1 where both lie 50 mm from the midline.
            let at = |n: u8| {
                let r = self.ribs.iter().find(|r| r.side == side && r.number == n).expect("rib built");
                *r.dense.iter().min_by(|a, b| (a[0].abs() - 50.0).abs().total_cmp(&(b[0].abs() - 50.0).abs())).unwrap()
            };
            let (a, b) = (at(k), at(k + 1));
            let p: Vec<Vec3> = (0..=10).map(|i| lerp3(a, b, i as f64 / 10.0)).collect();
            self.bone_tubes.push(Tube::new(labels::OTHER_BONE, 760, 280, 1.3, 0.0, &p, |_, _| (4.0, 4.0)));
        }
    }

    fn build_rib(&self, side: Side, k: u8, slope: f64) -> Rib {
        let sg = side.sign();
        let v = &self.verts[(k as i32 + 1) as usize];
        let z_h = v.z + 0.25 * self.h;
        let z_a = z_h - 5.0;
        let z_e = z_h - RIB_DROP[(k - 1) as usize] * self.h * slope;
        let (a_a, _, _) = self.cage(z_a);
        let x_ang = (v.rx + 38.0 * self.s).min(0.8 * a_a);
        let phi_a = PI - (x_ang / a_a).asin();
        let phi_e = if k <= 10 {
            let (a_e, _, _) = self.cage(z_e);
            (RIB_END_X[(k - 1) as usize] * self.s / a_e).clamp(0.05, 0.98).asin()
        } else if k == 11 {
            80f64.to_radians()
        } else {
            112f64.to_radians()
        };
        let mut r = Rib { side, number: k, phi_a, z_a, phi_e, z_e, phi_s: phi_e, z_s: z_e, dense: vec![] };
        // Posterior part: head -> tubercle -> angle (Hermite), tangent-continuous into the cage part.
        let head = [sg * (v.rx * 0.87 + 6.5), self.y_cf - 0.5 * v.ry, z_h];
        let tub_x = (v.rx + 22.0 * self.s).min(x_ang - 8.0);
        let tub = [sg * tub_x, self.y_cf + 12.0 * self.s, z_h - 2.0];
        let pa = self.rib_point(&r, phi_a);
        let pa2 = self.rib_point(&r, phi_a - 0.02);
        let ta = scale(unit(sub(pa2, pa)), norm(sub(pa, tub)));
        let m_tub = scale(sub(pa, head), 0.5);
        let m_head = sub(tub, head);
        let mut dense = vec![head];
        for i in 1..=40 {
            dense.push(hermite(head, tub, m_head, m_tub, i as f64 / 40.0));
        }
        for i in 1..=40 {
            dense.push(hermite(tub, pa, m_tub, ta, i as f64 / 40.0));
        }
        let n = 600;
        for i in 1..=n {
            let phi = phi_a + (phi_e - phi_a) * i as f64 / n as f64;
            dense.push(self.rib_point(&r, phi));
        }
        r.dense = dense;
        r
    }

    /// Sternum half-width at z (0 outside the sternum).
    pub fn sternum_half_width(&self, z: f64) -> f64 {
        let s = self.s;
        if z > self.z_jugular || z < self.z_xiphoid_tip {
            0.0
        } else if z >= self.z_angle {
            let t = (self.z_jugular - z) / (self.z_jugular - self.z_angle);
            s * (25.0 - 10.0 * t)
        } else if z >= self.z_xiphi {
            let t = (self.z_angle - z) / (self.z_angle - self.z_xiphi);
            s * (14.0 + 2.0 * (PI * t).sin())
        } else {
            let t = (self.z_xiphi - z) / (self.z_xiphi - self.z_xiphoid_tip);
            s * (9.0 - 5.0 * t)
        }
    }
    /// Sternum half-thickness at z.
    pub fn sternum_half_thick(&self, z: f64) -> f64 {
        if z >= self.z_angle {
            7.0
        } else if z >= self.z_xiphi {
            6.0
        } else {
            3.5
        }
    }
    /// Sternum centre y at z: on the anterior cage surface.
    pub fn sternum_y(&self, z: f64) -> f64 {
        let (_, b, yc) = self.cage(z);
        yc - b
    }

    /// z of the diaphragm surface under (x, y).
    pub fn diaphragm_z(&self, x: f64, y: f64) -> f64 {
        let (a, b, yc) = self.diaphragm_cage;
        let w = smoothstep(-25.0, 25.0, x);
        let dome = self.z_dome_right + (self.z_dome_left - self.z_dome_right) * w;
        // Flat medially (the central tendon, a shallow saddle under the heart), falling laterally and
        // posteriorly into the costophrenic recesses.
        let qx = (x.abs() - 0.45 * a).max(0.0) / (0.55 * a);
        let qy = (y - (yc - 0.05 * b)) / b;
        let post = ((y - yc) / b).max(0.0);
        let saddle = 10.0 * (-(x / 40.0).powi(2)).exp();
        dome - saddle - 4.0 * self.h * (qx * qx + qy * qy) - 0.5 * self.h * post * post
    }

    /// Mediastinum half-width (lungs stay out of |x| < this) at z.
    pub fn mediastinum_half_width(&self, z: f64) -> f64 {
        let l = -z / self.h;
        self.s * table(&[(-1.0, 44.0), (0.0, 34.0), (1.0, 22.0), (2.5, 18.0), (3.5, 24.0), (4.6, 14.0), (6.0, 8.0)], l)
    }

    fn build_organs(&mut self) {
        let s = self.s;
        let h = self.h;
        let vz = |m: &Model, n: i32| m.verts[(n + 1) as usize].z;
        // Heart: long axis from the base (right, posterior, superior) to the apex (left, anterior, inferior).
        let el = 30f64.to_radians();
        let az = 50f64.to_radians();
        let u = unit([el.cos() * az.sin(), -el.cos() * az.cos(), -el.sin()]);
        let ant = [0.0, -1.0, 0.0];
        let v = unit(sub(ant, scale(u, dot(ant, u))));
        let w = cross(u, v);
        let semi = [56.0 * s, 34.0 * s, 44.0 * s];
        let mut heart = Ellipsoid { c: [18.0 * s, 0.0, 0.0], semi, axes: [u, v, w] };
        // Rest it on the diaphragm and against the anterior chest wall.
        let mut zc = self.z_dome_left + 0.5 * h;
        for _ in 0..3 {
            let ez = heart.extent(2);
            let ey = heart.extent(1);
            let front = self.sternum_y(zc) + self.lung_inset + 6.0;
            heart.c = [18.0 * s, front + ey, zc];
            let floor = self.diaphragm_z(heart.c[0], heart.c[1]);
            zc = floor + ez - 10.0;
        }
        heart.c[2] = zc;
        self.heart = heart.clone();

        // LAD: anterior interventricular groove, base to apex, on the ellipsoid surface.
        let psi: f64 = 0.6;
        let side = if dot(w, [1.0, 0.0, 0.0]) >= 0.0 { 1.0 } else { -1.0 };
        self.lad = (0..=40)
            .map(|i| {
                let t = -0.6 + (0.985 + 0.6) * i as f64 / 40.0;
                let r = (1.0 - t * t).sqrt();
                let mut p = add(heart.c, scale(u, semi[0] * t));
                p = add(p, scale(v, semi[1] * r * psi.cos()));
                add(p, scale(w, side * semi[2] * r * psi.sin()))
            })
            .collect();

        // Aorta: root at the heart base, ascending, arch at T3-T4, descending left of the spine to L2.
        let base = add(heart.c, scale(u, -0.55 * semi[0]));
        let v4 = self.verts[5].clone();
        let y_desc = |m: &Model, n: i32| {
            let vv = &m.verts[(n + 1) as usize];
            vv.y - 0.55 * vv.ry
        };
        let x_desc = |m: &Model, n: i32| {
            let vv = &m.verts[(n + 1) as usize];
            vv.rx + 8.0 * s
        };
        let ctrl = [
            [base[0] - 8.0 * s, base[1], base[2]],
            [-12.0 * s, self.sternum_y(vz(self, 5)) + 40.0 * s, vz(self, 5) - 0.2 * h],
            [2.0 * s, 0.5 * (self.sternum_y(vz(self, 4)) + v4.y) + 10.0, vz(self, 4) + 0.1 * h],
            [x_desc(self, 4), y_desc(self, 4) - 6.0, vz(self, 5) + 0.3 * h],
            [x_desc(self, 7), y_desc(self, 7) - 8.0, vz(self, 7)],
            [x_desc(self, 11) - 6.0, y_desc(self, 11) - 12.0, vz(self, 11)],
            [6.0 * s, y_desc(self, 14) - 18.0, vz(self, 14) - 30.0],
        ];
        let p = catmull_rom(&ctrl, 0.5);
        let total = polyline_length(&p);
        self.soft_tubes.push(Tube::new(labels::AORTA, 42, 40, 1.0, 3.0, &p, move |a, _| {
            let r = if a < 80.0 { 14.0 } else { 14.0 - 3.5 * ((a - 80.0) / (total - 80.0)) };
            (r * s, r * s)
        }));

        // Trachea and main bronchi (air with a soft wall), oesophagus.
        let y_tr = self.verts[4].y - self.verts[4].ry - 20.0 * s;
        let z_car = vz(self, 5) + 0.3 * h;
        let trachea =
            catmull_rom(&[[0.0, y_tr + 6.0, self.z_top + 8.0], [0.0, y_tr, vz(self, 2)], [0.0, y_tr, z_car]], 0.5);
        self.soft_tubes.push(Tube::new(labels::BODY, 40, -1000, 2.2, 3.0, &trachea, move |_, _| (9.0 * s, 9.0 * s)));
        for (sg, dx, dz, rr) in [(-1.0, 38.0, 26.0, 6.8), (1.0, 46.0, 36.0, 6.0)] {
            let p = catmull_rom(
                &[
                    [0.0, y_tr, z_car + 4.0],
                    [sg * 12.0 * s, y_tr + 3.0, z_car - 8.0],
                    [sg * dx * s, y_tr + 10.0, z_car - dz],
                ],
                0.5,
            );
            self.soft_tubes.push(Tube::new(labels::BODY, 40, -1000, 2.0, 2.0, &p, move |_, _| (rr * s, rr * s)));
        }
        let oes = catmull_rom(
            &[
                [4.0, y_tr + 16.0 * s, self.z_top + 8.0],
                [6.0, self.verts[6].y - self.verts[6].ry - 8.0, vz(self, 5)],
                [10.0, self.verts[10].y - self.verts[10].ry - 14.0, vz(self, 9)],
                [30.0 * s, self.verts[12].y - self.verts[12].ry - 30.0, vz(self, 11)],
            ],
            0.5,
        );
        self.soft_tubes.push(Tube::new(labels::BODY, 40, 38, 1.0, 3.0, &oes, move |_, _| (7.0 * s, 7.0 * s)));

        // Liver under the right dome; gallbladder under its inferior surface.
        let (_, b, yc) = self.cage(self.z_dome_right - 60.0);
        let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        self.liver = Ellipsoid {
            c: [-45.0 * s, yc - 0.1 * b, self.z_dome_right - 58.0],
            semi: [105.0 * s, 0.95 * b, 85.0],
            axes: id,
        };
        let gz = self.liver.c[2] - 0.62 * self.liver.semi[2];
        let (_, bg, ycg) = self.cage(gz);
        self.gallbladder =
            Ellipsoid { c: [-42.0 * s, ycg - 0.62 * bg, gz], semi: [14.0 * s, 15.0 * s, 32.0], axes: id };

        // Spleen (posterolateral under the left dome), stomach (in front of it), kidneys (beside T12-L2).
        let zl = self.z_dome_left;
        let (al, bl, ycl) = self.cage(zl - 50.0);
        self.spleen =
            Ellipsoid { c: [0.62 * al, ycl + 0.5 * bl, zl - 48.0], semi: [24.0 * s, 48.0 * s, 50.0], axes: id };
        self.stomach =
            Ellipsoid { c: [0.38 * al, ycl - 0.3 * bl, zl - 55.0], semi: [42.0 * s, 38.0 * s, 55.0], axes: id };
        let vk = self.verts[14].clone(); // L1
        let tilt = 15f64.to_radians();
        self.kidneys = [-1.0, 1.0].map(|sg: f64| {
            let z = vk.z + if sg < 0.0 { -12.0 } else { 4.0 };
            let ax = unit([sg * tilt.sin(), 0.0, tilt.cos()]);
            Ellipsoid {
                c: [sg * (vk.rx + 42.0 * s), self.y_cf + 2.0 * s, z],
                semi: [55.0, 26.0 * s, 22.0 * s],
                axes: [ax, [0.0, 1.0, 0.0], cross([0.0, 1.0, 0.0], ax)],
            }
        });
    }

    fn build_lima(&mut self) {
        // Left internal mammary artery: 14 mm lateral of the left sternal border, behind the cartilages, ICS 1-6.
        let carts: Vec<&Vec<Vec3>> =
            (1..=7u8).map(|k| &self.cartilages.iter().find(|c| c.0 == Side::Left && c.1 == k).unwrap().2).collect();
        let z_at = |path: &Vec<Vec3>, x: f64| -> f64 {
            // z where the (medially running) cartilage crosses x; nearest point if it does not.
            let mut best = (f64::INFINITY, path[0][2]);
            for p in path.iter() {
                let d = (p[0] - x).abs();
                if d < best.0 {
                    best = (d, p[2]);
                }
            }
            best.1
        };
        let x_of = |m: &Model, z: f64| m.sternum_half_width(z).max(9.0 * m.s) + 14.0;
        let x1 = x_of(self, self.z_jugular - 15.0);
        let z0 = 0.5 * (z_at(carts[0], x1) + z_at(carts[1], x1));
        let x6 = x_of(self, self.z_xiphi + 20.0);
        let z1 = 0.5 * (z_at(carts[5], x6) + z_at(carts[6], x6));
        let n = 60;
        self.lima = (0..=n)
            .map(|i| {
                let z = z0 + (z1 - z0) * i as f64 / n as f64;
                let x = x_of(self, z);
                let (a, b, yc) = self.cage(z);
                let phi = (x / a).clamp(0.0, 0.99).asin();
                // Inward normal of the ellipse at phi.
                let nrm = unit([phi.sin() / a, -phi.cos() / b, 0.0]);
                let p = [x, yc - b * phi.cos(), z];
                sub(p, scale(nrm, 7.0))
            })
            .collect();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phantom_resample_keeps_ends_and_spacing() {
        let p: Vec<Vec3> = (0..=100).map(|i| [i as f64 * 0.37, (i as f64 * 0.1).sin() * 5.0, 0.0]).collect();
        let r = resample(&p, 2.0);
        assert_eq!(r[0], p[0]);
        assert_eq!(*r.last().unwrap(), p[100]);
        let d: Vec<f64> = r.windows(2).map(|w| norm(sub(w[1], w[0]))).collect();
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        assert!((mean - 2.0).abs() < 0.1 && d.iter().all(|&x| (x - mean).abs() < 0.1), "{d:?}");
    }

    #[test]
    fn phantom_catmull_rom_interpolates_its_control_points() {
        let ctrl = [[0.0, 0.0, 0.0], [10.0, 5.0, 0.0], [20.0, 0.0, 3.0]];
        let c = catmull_rom(&ctrl, 0.5);
        for q in ctrl {
            assert!(c.iter().any(|p| norm(sub(*p, q)) < 1e-9));
        }
    }

    #[test]
    fn phantom_ribs_lie_on_the_cage_and_fall_forward() {
        let m = Model::new(&PhantomSpec::default());
        for r in &m.ribs {
            for phi in [r.phi_a, 0.5 * (r.phi_a + r.phi_e), r.phi_e] {
                let p = m.rib_point(r, phi);
                let (a, b, yc) = m.cage(p[2]);
                let q = (p[0] / a).powi(2) + ((p[1] - yc) / b).powi(2);
                assert!((q - 1.0).abs() < 1e-9);
            }
            assert!(m.rib_point(r, r.phi_e)[2] < m.rib_point(r, r.phi_a)[2]);
            // The costal curve is continuous at the costochondral junction.
            let a = m.costal_point(r, r.phi_e + 1e-9);
            let b = m.costal_point(r, r.phi_e - 1e-9);
            assert!(norm(sub(a, b)) < 1e-6);
        }
    }
}
