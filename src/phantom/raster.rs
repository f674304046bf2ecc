//! Rasterisation of the model onto the grid, one axial slice per rayon task.
//!
//! Tubular structures (ribs, cartilages, clavicles, aorta, airways, oesophagus) are stamped by sweeping along their
//! centrelines: each centreline segment that reaches the slice writes into its own small bounding box, keeping per
//! voxel the structure whose normalised cross-section distance is smallest. Everything else is a closed-form test
//! per voxel. HU are point samples at voxel centres, so the labels are exact; noise is added after.

use std::f64::consts::PI;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::labels;
use crate::volume::{dot, Geometry};

use super::anatomy::{lerp3, sub, Model, Tube};

/// Best stamp at one voxel.
#[derive(Clone, Copy)]
struct Stamp {
    rho2: f32,
    /// Index + 1 into the tube list; 0 = none.
    tube: u16,
    hu: i16,
    /// Inside the tube proper (not only its margin).
    inside: bool,
}

const EMPTY: Stamp = Stamp { rho2: f32::INFINITY, tube: 0, hu: 0, inside: false };

/// The slice grid: origin, spacing, size.
struct SliceGrid {
    ox: f64,
    oy: f64,
    di: f64,
    dj: f64,
    ni: usize,
    nj: usize,
}

fn stamp_tube(tube: &Tube, id: u16, z: f64, g: &SliceGrid, buf: &mut [Stamp]) {
    let reach = tube.max_reach() + 0.5;
    let np = tube.pts.len();
    for s in 0..np - 1 {
        let (a, b) = (tube.pts[s], tube.pts[s + 1]);
        if a[2].min(b[2]) - reach > z || a[2].max(b[2]) + reach < z {
            continue;
        }
        let ab = sub(b, a);
        let len2 = dot(ab, ab);
        if len2 <= 0.0 {
            continue;
        }
        let dir = {
            let l = len2.sqrt();
            [ab[0] / l, ab[1] / l, ab[2] / l]
        };
        let x0 = a[0].min(b[0]) - reach;
        let x1 = a[0].max(b[0]) + reach;
        let y0 = a[1].min(b[1]) - reach;
        let y1 = a[1].max(b[1]) + reach;
        let i0 = ((x0 - g.ox) / g.di).ceil().max(0.0) as usize;
        let i1 = (((x1 - g.ox) / g.di).floor()).min(g.ni as f64 - 1.0);
        let j0 = ((y0 - g.oy) / g.dj).ceil().max(0.0) as usize;
        let j1 = (((y1 - g.oy) / g.dj).floor()).min(g.nj as f64 - 1.0);
        if i1 < 0.0 || j1 < 0.0 {
            continue;
        }
        let (i1, j1) = (i1 as usize, j1 as usize);
        for j in j0..=j1 {
            let y = g.oy + j as f64 * g.dj;
            for i in i0..=i1 {
                let p = [g.ox + i as f64 * g.di, y, z];
                let ap = sub(p, a);
                let t = (dot(ap, ab) / len2).clamp(0.0, 1.0);
                let c = lerp3(a, b, t);
                let d = sub(p, c);
                let n = lerp3(tube.n[s], tube.n[s + 1], t);
                let bb = lerp3(tube.b[s], tube.b[s + 1], t);
                let rh = tube.rh[s] + (tube.rh[s + 1] - tube.rh[s]) * t;
                let rt = tube.rt[s] + (tube.rt[s + 1] - tube.rt[s]) * t;
                let (dn, db, dt) = (dot(d, n), dot(d, bb), dot(d, dir));
                let rho2 = (dn / rt).powi(2) + (db / rh).powi(2) + (dt / rt).powi(2);
                let lim = (1.0 + tube.margin_mm / rh.min(rt)).powi(2);
                if rho2 > lim {
                    continue;
                }
                let cell = &mut buf[j * g.ni + i];
                if (rho2 as f32) < cell.rho2 {
                    let inside = rho2 <= 1.0;
                    let (ih, it) = (rh - tube.shell_mm, rt - tube.shell_mm);
                    let core = ih > 0.3 && it > 0.3 && (dn / it).powi(2) + (db / ih).powi(2) + (dt / it).powi(2) <= 1.0;
                    *cell = Stamp {
                        rho2: rho2 as f32,
                        tube: id + 1,
                        hu: if core { tube.hu_core } else { tube.hu_shell },
                        inside,
                    };
                }
            }
        }
    }
}

/// Rasterise the model: (HU, labels), both `[nk, nj, ni]` in C order.
pub(super) fn rasterise(m: &Model, geom: &Geometry, seed: u64) -> (Vec<i16>, Vec<u8>) {
    let [ni, nj, nk] = geom.dims;
    let plane = ni * nj;
    let mut hu = vec![0i16; plane * nk];
    let mut lab = vec![0u8; plane * nk];
    let grid = SliceGrid { ox: geom.origin[0], oy: geom.origin[1], di: geom.spacing[0], dj: geom.spacing[1], ni, nj };
    hu.par_chunks_mut(plane).zip(lab.par_chunks_mut(plane)).enumerate().for_each(|(k, (hs, ls))| {
        let z = geom.origin[2] + k as f64 * geom.spacing[2];
        slice(m, &grid, z, hs, ls);
        let mut rng = ChaCha8Rng::seed_from_u64(
            seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (k as u64).wrapping_mul(0xD1B5_4A32_D192_ED03) ^ 0x4e4f_4953,
        );
        let sigma = m.noise_sigma;
        let mut n = 0;
        while n < plane {
            // Box-Muller: two normals per pair of uniforms.
            let u1: f64 = 1.0 - rng.random::<f64>();
            let u2: f64 = rng.random::<f64>();
            let r = (-2.0 * u1.ln()).sqrt() * sigma;
            let (sn, cs) = (2.0 * PI * u2).sin_cos();
            for g in [r * cs, r * sn] {
                if n < plane {
                    let v = hs[n] as f64 + g;
                    hs[n] = v.round().clamp(-1024.0, 3071.0) as i16;
                    n += 1;
                }
            }
        }
    });
    (hu, lab)
}

fn slice(m: &Model, g: &SliceGrid, z: f64, hs: &mut [i16], ls: &mut [u8]) {
    let s = m.s;
    // Stamps.
    let mut bone = vec![EMPTY; g.ni * g.nj];
    for (id, t) in m.bone_tubes.iter().enumerate() {
        stamp_tube(t, id as u16, z, g, &mut bone);
    }
    let mut soft = vec![EMPTY; g.ni * g.nj];
    for (id, t) in m.soft_tubes.iter().enumerate() {
        stamp_tube(t, id as u16, z, g, &mut soft);
    }

    // Per-slice constants.
    let (ba, bb, byc) = (m.body_a(z), m.body_b(z), m.body_yc(z));
    let fat = m.fat_mm;
    let (ca, cb, cyc) = m.cage(z);
    // A little more inset antero-posteriorly: room for the internal mammary vessels behind the cartilages.
    let (la, lb) = (ca - m.lung_inset, cb - m.lung_inset - 3.0);
    let w_med = m.mediastinum_half_width(z);
    let st_hw = m.sternum_half_width(z);
    let st_ht = m.sternum_half_thick(z);
    let st_y = m.sternum_y(z);
    let in_scap = z <= m.scap_z_sup && z >= m.scap_z_inf;
    let scap_t = (m.scap_z_sup - z) / (m.scap_z_sup - m.scap_z_inf);
    let phi_med = PI - (62.0 * s / ca).clamp(0.0, 0.99).asin();
    let phi_lat = 1.75 + (phi_med - 0.15 - 1.75) * scap_t;
    // The vertebra whose level contains z, and whether z is in its body or a disc.
    let mut vi = 0;
    for (n, v) in m.verts.iter().enumerate() {
        if (v.z - z).abs() < (m.verts[vi].z - z).abs() {
            vi = n;
        }
    }
    let in_body_z = (z - m.verts[vi].z).abs() <= m.verts[vi].half_h;
    let y_canal = m.y_cf + m.canal_r;

    for j in 0..g.nj {
        let y = g.oy + j as f64 * g.dj;
        for i in 0..g.ni {
            let x = g.ox + i as f64 * g.di;
            let idx = j * g.ni + i;
            let (h, l) = voxel(
                m,
                x,
                y,
                z,
                &bone[idx],
                &soft[idx],
                &Ctx {
                    ba,
                    bb,
                    byc,
                    fat,
                    ca,
                    cb,
                    cyc,
                    la,
                    lb,
                    w_med,
                    st_hw,
                    st_ht,
                    st_y,
                    in_scap,
                    phi_med,
                    phi_lat,
                    vi,
                    in_body_z,
                    y_canal,
                },
            );
            hs[idx] = h;
            ls[idx] = l;
        }
    }
}

struct Ctx {
    ba: f64,
    bb: f64,
    byc: f64,
    fat: f64,
    ca: f64,
    cb: f64,
    cyc: f64,
    la: f64,
    lb: f64,
    w_med: f64,
    st_hw: f64,
    st_ht: f64,
    st_y: f64,
    in_scap: bool,
    phi_med: f64,
    phi_lat: f64,
    vi: usize,
    in_body_z: bool,
    y_canal: f64,
}

fn ell(x: f64, y: f64, a: f64, b: f64) -> f64 {
    (x / a).powi(2) + (y / b).powi(2)
}

fn seg_dist2(px: f64, py: f64, ax: f64, ay: f64, bx: f64, by: f64) -> f64 {
    let (abx, aby) = (bx - ax, by - ay);
    let t = (((px - ax) * abx + (py - ay) * aby) / (abx * abx + aby * aby)).clamp(0.0, 1.0);
    let (dx, dy) = (px - ax - t * abx, py - ay - t * aby);
    dx * dx + dy * dy
}

/// Hounsfield units of a synovial joint space (cartilage and fluid) between a rib and its vertebra.
const JOINT_HU: i16 = 60;

/// The spine at (x, y, z): canal and cord, vertebral body or disc, posterior elements; `None` elsewhere.
fn spine_voxel(m: &Model, x: f64, y: f64, z: f64, c: &Ctx) -> Option<(i16, u8)> {
    let s = m.s;
    let v = &m.verts[c.vi];
    let rc = (x * x + (y - c.y_canal).powi(2)).sqrt();
    if rc <= m.canal_r {
        return Some(if rc <= m.cord_r { (35, labels::SPINAL_CORD) } else { (12, labels::BODY) });
    }
    if ell(x, y - v.y, v.rx, v.ry) <= 1.0 {
        if c.in_body_z {
            let inner = ell(x, y - v.y, v.rx - 1.6, v.ry - 1.6) <= 1.0 && (z - v.z).abs() <= v.half_h - 1.6;
            return Some((if inner { 220 } else { 700 }, v.label));
        }
        return Some((80, labels::BODY));
    }
    let dzv = z - v.z;
    if dzv.abs() <= v.half_h * 0.9 && rc <= m.canal_r + 4.5 * s && y > m.y_cf - 1.0 {
        return Some((620, v.label));
    }
    if dzv.abs() <= 5.5 {
        let d2 = seg_dist2(x.abs(), y, 8.0 * s, m.y_cf + 10.0 * s, v.rx + 20.0 * s, m.y_cf + 22.0 * s);
        if d2 <= (4.5 * s).powi(2) {
            return Some((620, v.label));
        }
    }
    // Spinous processes slope down: check this level and the one above.
    for vj in [c.vi, c.vi.saturating_sub(1)] {
        let w = &m.verts[vj];
        let y0 = c.y_canal + m.canal_r + 3.0;
        if x.abs() <= 3.5 * s && y >= y0 && y <= y0 + 32.0 * s {
            let shift = 0.6 * (y - y0);
            let zz = z - (w.z - shift);
            if zz <= 0.55 * w.half_h && zz >= -w.half_h {
                return Some((620, w.label));
            }
        }
    }
    None
}

fn voxel(m: &Model, x: f64, y: f64, z: f64, bone: &Stamp, soft: &Stamp, c: &Ctx) -> (i16, u8) {
    let s = m.s;
    // Outside the body: air or table.
    let in_body = y <= m.y_back && ell(x, y - c.byc, c.ba, c.bb) <= 1.0;
    if !in_body {
        if m.with_table && y >= m.y_table && y <= m.y_table + 42.0 && x.abs() < 240.0 {
            let plate = y < m.y_table + 5.0 || y > m.y_table + 37.0;
            return (if plate { 180 } else { 40 }, labels::TABLE);
        }
        return (-1000, labels::BACKGROUND);
    }
    // Bones and cartilage (ribs, costal cartilages, clavicles).
    if bone.tube > 0 && bone.inside {
        let t = &m.bone_tubes[(bone.tube - 1) as usize];
        return (bone.hu, t.label);
    }
    // Spine: canal and cord, vertebral body or disc, posterior elements. Where a rib's head or tubercle meets its
    // vertebra, the vertebra leaves a joint space (the rib tube's margin, [`super::anatomy::RIB_JOINT_MM`]).
    let v = &m.verts[c.vi];
    if let Some((h, l)) = spine_voxel(m, x, y, z, c) {
        let joint = bone.tube > 0 && labels::rib_of_label(m.bone_tubes[(bone.tube - 1) as usize].label).is_some();
        if joint && l != labels::SPINAL_CORD && l != labels::BODY {
            return (JOINT_HU, labels::BODY);
        }
        return (h, l);
    }
    // Sternum.
    if c.st_hw > 0.0 {
        let q = (x / c.st_hw).powi(4) + ((y - c.st_y) / c.st_ht).powi(4);
        if q <= 1.0 {
            let inner = (x / (c.st_hw - 1.5)).powi(4) + ((y - c.st_y) / (c.st_ht - 1.5)).powi(4) <= 1.0;
            return (if inner { 320 } else { 700 }, labels::STERNUM);
        }
    }
    // Scapulae: plates ~13 mm outside the cage, posterolateral, levels of ribs 2-7.
    if c.in_scap {
        let (xn, yn) = (x.abs() / c.ca, (y - c.cyc) / c.cb);
        let rho = (xn * xn + yn * yn).sqrt();
        if rho > 1.0 {
            let r = (x * x + (y - c.cyc).powi(2)).sqrt();
            let d_out = r * (1.0 - 1.0 / rho);
            let phi = xn.atan2(-yn);
            if (d_out - 13.0 * s).abs() <= 2.5 && phi >= c.phi_lat && phi <= c.phi_med {
                return (650, if x > 0.0 { labels::SCAPULA_LEFT } else { labels::SCAPULA_RIGHT });
            }
        }
    }
    // Skin and subcutaneous fat.
    if y > m.y_back - 2.0 || ell(x, y - c.byc, c.ba - 2.0, c.bb - 2.0) > 1.0 {
        return (25, labels::BODY);
    }
    if y > m.y_back - c.fat || ell(x, y - c.byc, c.ba - c.fat, c.bb - c.fat) > 1.0 {
        return (-100, labels::BODY);
    }
    // Kidneys sit behind the abdominal cavity, against the posterior muscles.
    let zd = m.diaphragm_z(x, y);
    if z < zd - 5.0 {
        for (n, kd) in m.kidneys.iter().enumerate() {
            if kd.q([x, y, z]) <= 1.0 {
                return (35, if n == 0 { super::KIDNEY_RIGHT } else { super::KIDNEY_LEFT });
            }
        }
    }
    // Heart (the aortic root inside it counts as heart), then aorta, airways, oesophagus.
    let p = [x, y, z];
    let qh = m.heart.q(p);
    if qh <= 1.0 {
        return (40, labels::HEART);
    }
    if soft.tube > 0 && soft.inside {
        let t = &m.soft_tubes[(soft.tube - 1) as usize];
        return (soft.hu, t.label);
    }
    let in_cavity = ell(x, y - c.cyc, c.la, c.lb) <= 1.0;
    if !in_cavity {
        return (40, labels::BODY);
    }
    if z > zd {
        // Thorax: lung unless mediastinal.
        let mediastinal = qh <= (1.0f64 + 4.0 / 36.0).powi(2)
            || soft.tube > 0
            || x.abs() < c.w_med
            || (x.abs() < v.rx + 6.0 && y > v.y - v.ry);
        if mediastinal {
            return (-80, labels::BODY);
        }
        // Lung apices: an ellipsoidal cap over each lung.
        let z_cap0 = m.z_apex - 3.0 - 75.0;
        if z > z_cap0 {
            let q = ((x.abs() - 46.0 * s) / (52.0 * s)).powi(2)
                + ((y - (m.y_cf - 25.0 * s)) / (60.0 * s)).powi(2)
                + ((z - z_cap0) / 75.0).powi(2);
            if q > 1.0 {
                return (40, labels::BODY);
            }
        }
        let hu = -850.0 + 20.0 * ((y - c.cyc) / c.cb);
        return (hu.round() as i16, if x > 0.0 { labels::LUNG_LEFT } else { labels::LUNG_RIGHT });
    }
    if z > zd - 5.0 {
        return (40, labels::BODY);
    }
    if m.gallbladder.q(p) <= 1.0 {
        return (10, labels::GALLBLADDER);
    }
    // The liver's left lobe reaches across the midline only anteriorly.
    if m.liver.q(p) <= 1.0 && x <= 15.0 * s - 0.7 * (y - m.liver.c[1]) {
        return (60, labels::LIVER);
    }
    if m.spleen.q(p) <= 1.0 {
        return (48, super::SPLEEN);
    }
    let qs = m.stomach.q(p);
    if qs <= 1.0 {
        // Wall, fluid, and an air cap anteriorly (the patient is supine).
        let st = &m.stomach;
        let wall = qs > (1.0f64 - 4.0 / st.semi[1]).powi(2);
        let air = y < st.c[1] - 0.45 * st.semi[1];
        return (
            if wall {
                40
            } else if air {
                -1000
            } else {
                12
            },
            super::STOMACH,
        );
    }
    (32, labels::BODY)
}
