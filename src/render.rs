//! Pictures for people: maximum-intensity projections and slices of a volume with curves, points and text drawn
//! over them, in radiological orientation (the patient's right on the viewer's left, anterior up in axial views,
//! superior up in coronal and sagittal views). Used by the quality-control images of each stage and by the report.
//!
//! Images are resampled to isotropic pixels (`px_mm`), so distances look right. Text uses DejaVu Sans embedded in
//! the binary (no system fonts). This module computes pixels; it writes no files.

use std::sync::Once;

use image::{Rgb, RgbImage};
use plotters::prelude::*;
use rayon::prelude::*;

use crate::volume::{Vec3, Volume};

static FONTS: Once = Once::new();

/// Register the embedded fonts with plotters (idempotent).
pub fn ensure_fonts() {
    FONTS.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
        let _ = plotters::style::register_font("sans-serif", FontStyle::Bold, dejavu::sans::bold());
    });
}

/// Which projection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ViewKind {
    /// Looking from the front: columns along x, rows along -z.
    Coronal,
    /// Looking from the patient's left: columns along y (anterior left), rows along -z.
    Sagittal,
    /// One axial plane at height z: columns along x, rows along y (anterior up).
    Axial(f64),
}

/// Maps LPS points to pixels of a rendered view.
#[derive(Debug, Clone, Copy)]
pub struct Projector {
    pub kind: ViewKind,
    /// LPS coordinates of the top-left pixel centre (the two in-plane ones matter).
    pub min: Vec3,
    pub max: Vec3,
    pub px_mm: f64,
    pub width: u32,
    pub height: u32,
}

impl Projector {
    /// Pixel (column, row) of an LPS point.
    pub fn to_px(&self, p: Vec3) -> (i32, i32) {
        let s = self.px_mm;
        match self.kind {
            ViewKind::Coronal => (((p[0] - self.min[0]) / s).round() as i32, ((self.max[2] - p[2]) / s).round() as i32),
            ViewKind::Sagittal => {
                (((p[1] - self.min[1]) / s).round() as i32, ((self.max[2] - p[2]) / s).round() as i32)
            }
            ViewKind::Axial(_) => {
                (((p[0] - self.min[0]) / s).round() as i32, ((p[1] - self.min[1]) / s).round() as i32)
            }
        }
    }

    /// LPS point of a pixel (the coordinate along the view direction is taken from `depth`).
    pub fn to_lps(&self, col: f64, row: f64, depth: f64) -> Vec3 {
        let s = self.px_mm;
        match self.kind {
            ViewKind::Coronal => [self.min[0] + col * s, depth, self.max[2] - row * s],
            ViewKind::Sagittal => [depth, self.min[1] + col * s, self.max[2] - row * s],
            ViewKind::Axial(z) => [self.min[0] + col * s, self.min[1] + row * s, z],
        }
    }
}

/// The LPS bounding box of a volume's grid (axis-aligned).
pub fn lps_bounds(v: &Volume) -> (Vec3, Vec3) {
    let g = &v.geometry;
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for c in 0..8 {
        let idx = [
            if c & 1 == 0 { 0.0 } else { (g.dims[0] - 1) as f64 },
            if c & 2 == 0 { 0.0 } else { (g.dims[1] - 1) as f64 },
            if c & 4 == 0 { 0.0 } else { (g.dims[2] - 1) as f64 },
        ];
        let p = g.index_to_lps(idx);
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// Render a view of `v`: a MIP (coronal/sagittal) or a slice (axial) windowed to [lo, hi] HU, grey. `colour`
/// optionally tints pixels by the value a closure returns for the voxel that produced them (e.g. a label colour).
pub fn render(
    v: &Volume,
    kind: ViewKind,
    px_mm: f64,
    lo: f64,
    hi: f64,
    colour: Option<&(dyn Fn([usize; 3]) -> Option<[u8; 3]> + Sync)>,
) -> (RgbImage, Projector) {
    if let Some(mip) = axis_aligned_mip(v, kind) {
        // Fast path: the projection was reduced along the array axis (sequential memory); look it up per pixel.
        return project(v, kind, px_mm, &mip, |ii, h| shade(h as f64, lo, hi, colour.and_then(|c| c(ii))));
    }
    let proj = projector(v, kind, px_mm);
    let (min, max, width, height) = (proj.min, proj.max, proj.width, proj.height);
    let g = &v.geometry;
    let depth_range = match kind {
        ViewKind::Coronal => (min[1], max[1], g.spacing[1]),
        ViewKind::Sagittal => (min[0], max[0], g.spacing[0]),
        ViewKind::Axial(z) => (z, z, 1.0),
    };
    let mut img = RgbImage::new(width, height);
    let rows: Vec<Vec<[u8; 3]>> = (0..height)
        .into_par_iter()
        .map(|row| {
            (0..width)
                .map(|col| {
                    let mut best = f64::NEG_INFINITY;
                    let mut best_idx = None;
                    let mut d = depth_range.0;
                    loop {
                        let p = proj.to_lps(col as f64, row as f64, d);
                        let f = g.lps_to_index(p);
                        let idx = [f[0].round(), f[1].round(), f[2].round()];
                        if idx.iter().zip(g.dims).all(|(x, n)| *x >= 0.0 && *x < n as f64) {
                            let ii = [idx[0] as usize, idx[1] as usize, idx[2] as usize];
                            let h = v.hu[[ii[2], ii[1], ii[0]]] as f64;
                            if h > best {
                                best = h;
                                best_idx = Some(ii);
                            }
                        }
                        d += depth_range.2;
                        if d > depth_range.1 {
                            break;
                        }
                    }
                    let grey = if best.is_finite() { ((best - lo) / (hi - lo)).clamp(0.0, 1.0) * 255.0 } else { 0.0 };
                    let gval = grey as u8;
                    match (colour, best_idx) {
                        (Some(c), Some(ii)) => match c(ii) {
                            Some(rgb) => {
                                let a = 0.65;
                                [
                                    (rgb[0] as f64 * a + gval as f64 * (1.0 - a)) as u8,
                                    (rgb[1] as f64 * a + gval as f64 * (1.0 - a)) as u8,
                                    (rgb[2] as f64 * a + gval as f64 * (1.0 - a)) as u8,
                                ]
                            }
                            None => [gval; 3],
                        },
                        _ => [gval; 3],
                    }
                })
                .collect()
        })
        .collect();
    for (r, row) in rows.into_iter().enumerate() {
        for (c, px) in row.into_iter().enumerate() {
            img.put_pixel(c as u32, r as u32, Rgb(px));
        }
    }
    (img, proj)
}

/// Maps LPS points to pixels of an oblique (rotated) projection from [`render_surface`].
#[derive(Debug, Clone, Copy)]
pub struct ObliqueProjector {
    /// Centre of the view (LPS mm), drawn at the image centre.
    pub centre: Vec3,
    /// Unit vectors: image right, image up, and the viewing direction (into the picture).
    pub right: Vec3,
    pub up: Vec3,
    pub view: Vec3,
    pub px_mm: f64,
    pub width: u32,
    pub height: u32,
}

impl ObliqueProjector {
    /// A view looking at `centre` from the front, turned by `azimuth` about the patient's long axis (positive
    /// turns the viewer towards the patient's left) and raised by `elevation` (positive looks down from above).
    pub fn looking_at(centre: Vec3, azimuth: f64, elevation: f64, px_mm: f64, width: u32, height: u32) -> Self {
        // From the front (anterior, -y in LPS) the viewer looks along +y; image right is the patient's left (+x).
        let (sa, ca) = azimuth.sin_cos();
        let (se, ce) = elevation.sin_cos();
        // Horizontal viewing direction turned about z, then tilted down by the elevation.
        let h = [-sa, ca, 0.0];
        let view = [h[0] * ce, h[1] * ce, -se];
        let right = [ca, sa, 0.0];
        let up = crate::volume::cross(right, view);
        let up = if up[2] < 0.0 { [-up[0], -up[1], -up[2]] } else { up };
        ObliqueProjector { centre, right, up, view, px_mm, width, height }
    }

    /// Pixel (column, row) of an LPS point.
    pub fn to_px(&self, p: Vec3) -> (i32, i32) {
        let d = crate::volume::sub(p, self.centre);
        let x = crate::volume::dot(d, self.right) / self.px_mm + self.width as f64 / 2.0;
        let y = -crate::volume::dot(d, self.up) / self.px_mm + self.height as f64 / 2.0;
        (x.round() as i32, y.round() as i32)
    }

    /// Depth of a point along the viewing direction relative to the centre, mm (larger is farther).
    pub fn depth(&self, p: Vec3) -> f64 {
        crate::volume::dot(crate::volume::sub(p, self.centre), self.view)
    }
}

/// A shaded surface rendering of the voxels `colour` accepts (e.g. bone labels), seen through `proj`: each ray
/// stops at the first accepted voxel; the colour is shaded by the surface normal from the depth map (headlight) and
/// by depth, so the result reads as 3D. Returns the image and the depth map (mm along the view; +inf for no hit).
pub fn render_surface(
    v: &Volume,
    proj: &ObliqueProjector,
    step_mm: f64,
    colour: &(dyn Fn([usize; 3]) -> Option<[u8; 3]> + Sync),
    background: [u8; 3],
) -> (RgbImage, Vec<f64>) {
    let g = &v.geometry;
    let (lo, hi) = lps_bounds(v);
    let half_diag = 0.5 * ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2)).sqrt();
    let (w, h) = (proj.width, proj.height);
    let hits: Vec<(f64, [u8; 3])> = (0..h)
        .into_par_iter()
        .flat_map_iter(|row| {
            (0..w).map(move |col| {
                let dx = (col as f64 - w as f64 / 2.0) * proj.px_mm;
                let dy = -(row as f64 - h as f64 / 2.0) * proj.px_mm;
                let base = [
                    proj.centre[0] + dx * proj.right[0] + dy * proj.up[0],
                    proj.centre[1] + dx * proj.right[1] + dy * proj.up[1],
                    proj.centre[2] + dx * proj.right[2] + dy * proj.up[2],
                ];
                // The ray in index space, clipped to the grid (slab test), then marched.
                let f0 = g.lps_to_index([
                    base[0] - half_diag * proj.view[0],
                    base[1] - half_diag * proj.view[1],
                    base[2] - half_diag * proj.view[2],
                ]);
                let f1 = g.lps_to_index([
                    base[0] + half_diag * proj.view[0],
                    base[1] + half_diag * proj.view[1],
                    base[2] + half_diag * proj.view[2],
                ]);
                let (mut s0, mut s1) = (0.0f64, 1.0f64);
                for a in 0..3 {
                    let d = f1[a] - f0[a];
                    let (lo_a, hi_a) = (-0.5, g.dims[a] as f64 - 0.5);
                    if d.abs() < 1e-12 {
                        if f0[a] < lo_a || f0[a] > hi_a {
                            return (f64::INFINITY, background);
                        }
                    } else {
                        let (ta, tb) = ((lo_a - f0[a]) / d, (hi_a - f0[a]) / d);
                        s0 = s0.max(ta.min(tb));
                        s1 = s1.min(ta.max(tb));
                    }
                }
                let ds = step_mm / (2.0 * half_diag);
                let mut sp = s0;
                while sp <= s1 {
                    let idx = [
                        (f0[0] + sp * (f1[0] - f0[0])).round(),
                        (f0[1] + sp * (f1[1] - f0[1])).round(),
                        (f0[2] + sp * (f1[2] - f0[2])).round(),
                    ];
                    if idx.iter().zip(g.dims).all(|(x, n)| *x >= 0.0 && *x < n as f64) {
                        if let Some(c) = colour([idx[0] as usize, idx[1] as usize, idx[2] as usize]) {
                            return (-half_diag + sp * 2.0 * half_diag, c);
                        }
                    }
                    sp += ds;
                }
                (f64::INFINITY, background)
            })
        })
        .collect();
    let depth: Vec<f64> = hits.iter().map(|x| x.0).collect();
    let finite: Vec<f64> = depth.iter().copied().filter(|d| d.is_finite()).collect();
    let (dmin, dmax) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |m, &d| (m.0.min(d), m.1.max(d)));
    let mut img = RgbImage::from_pixel(w, h, Rgb(background));
    for row in 0..h {
        for col in 0..w {
            let i = (row * w + col) as usize;
            let (d, c) = hits[i];
            if !d.is_finite() {
                continue;
            }
            let at = |cc: u32, rr: u32| {
                let j = (rr.min(h - 1) * w + cc.min(w - 1)) as usize;
                if depth[j].is_finite() {
                    depth[j]
                } else {
                    d
                }
            };
            let gx = (at(col + 1, row) - at(col.saturating_sub(1), row)) / (2.0 * proj.px_mm);
            let gy = (at(col, row + 1) - at(col, row.saturating_sub(1))) / (2.0 * proj.px_mm);
            let lambert = 1.0 / (1.0 + gx * gx + gy * gy).sqrt();
            let fog = if dmax > dmin { 1.0 - 0.45 * (d - dmin) / (dmax - dmin) } else { 1.0 };
            let s = (0.25 + 0.75 * lambert) * fog;
            img.put_pixel(col, row, Rgb([(c[0] as f64 * s) as u8, (c[1] as f64 * s) as u8, (c[2] as f64 * s) as u8]));
        }
    }
    (img, depth)
}

/// The projector of a `kind` view of `v`'s whole grid at `px_mm`.
fn projector(v: &Volume, kind: ViewKind, px_mm: f64) -> Projector {
    let (min, max) = lps_bounds(v);
    let (w_mm, h_mm) = match kind {
        ViewKind::Coronal => (max[0] - min[0], max[2] - min[2]),
        ViewKind::Sagittal => (max[1] - min[1], max[2] - min[2]),
        ViewKind::Axial(_) => (max[0] - min[0], max[1] - min[1]),
    };
    let width = (w_mm / px_mm).round() as u32 + 1;
    let height = (h_mm / px_mm).round() as u32 + 1;
    Projector { kind, min, max, px_mm, width, height }
}

/// The image of a projection from [`index_mip`]: per pixel, the (k, a) cell it falls in, and `pixel` of the winning
/// voxel's index [i, j, k] and value; black outside the grid and where no voxel competed.
fn project(
    v: &Volume,
    kind: ViewKind,
    px_mm: f64,
    mip: &[(i16, u16)],
    pixel: impl Fn([usize; 3], i16) -> [u8; 3] + Sync,
) -> (RgbImage, Projector) {
    let proj = projector(v, kind, px_mm);
    let g = &v.geometry;
    let [ni, nj, nk] = g.dims;
    let coronal = matches!(kind, ViewKind::Coronal);
    let na = if coronal { ni } else { nj };
    let depth0 = if coronal { proj.min[1] } else { proj.min[0] };
    let rows: Vec<Vec<[u8; 3]>> = (0..proj.height)
        .into_par_iter()
        .map(|row| {
            (0..proj.width)
                .map(|col| {
                    let f = g.lps_to_index(proj.to_lps(col as f64, row as f64, depth0));
                    let (a, k) = if coronal { (f[0].round(), f[2].round()) } else { (f[1].round(), f[2].round()) };
                    if a < 0.0 || k < 0.0 || a >= na as f64 || k >= nk as f64 {
                        return [0u8; 3];
                    }
                    let (h, d) = mip[k as usize * na + a as usize];
                    if d == NO_VOXEL {
                        return [0u8; 3];
                    }
                    let ii = if coronal {
                        [a as usize, d as usize, k as usize]
                    } else {
                        [d as usize, a as usize, k as usize]
                    };
                    pixel(ii, h)
                })
                .collect()
        })
        .collect();
    let mut img = RgbImage::new(proj.width, proj.height);
    for (r, row) in rows.into_iter().enumerate() {
        for (c, px) in row.into_iter().enumerate() {
            img.put_pixel(c as u32, r as u32, Rgb(px));
        }
    }
    (img, proj)
}

/// A coronal or sagittal maximum-intensity projection of a labelled volume, for the segment stage's picture: only
/// voxels whose label `boost` accepts compete, with that label's HU boost added (so that ribs stay in front of the
/// spine at equal brightness); the pixel is the winning value windowed to [lo, hi] and tinted by `colour` of the
/// winning voxel's label, black where no voxel competes. The projection runs along the array axes, so each grid
/// axis must be dominated by one LPS axis (|cos| >= 0.999, what the segment stage accepts); `None` otherwise, for
/// an axial view, or when the label map's shape is not the volume's. Pixels are isotropic (`px_mm`) and oriented
/// as in [`render`].
#[allow(clippy::too_many_arguments)]
pub fn label_mip(
    v: &Volume,
    labels: &ndarray::Array3<u8>,
    kind: ViewKind,
    px_mm: f64,
    lo: f64,
    hi: f64,
    boost: &(dyn Fn(u8) -> Option<i16> + Sync),
    colour: &(dyn Fn(u8) -> Option<[u8; 3]> + Sync),
) -> Option<(RgbImage, Projector)> {
    let g = &v.geometry;
    if !(0..3).all(|a| g.axes[a][a].abs() >= 0.999) || labels.dim() != v.hu.dim() {
        return None;
    }
    let table: Vec<Option<i16>> = (0..=255u8).map(boost).collect();
    let mip = index_mip(v, kind, |k, j, i, h| table[labels[[k, j, i]] as usize].map(|b| h.saturating_add(b)))?;
    Some(project(v, kind, px_mm, &mip, |ii, h| shade(h as f64, lo, hi, colour(labels[[ii[2], ii[1], ii[0]]]))))
}

/// Grey from HU in [lo, hi], blended with a tint.
fn shade(h: f64, lo: f64, hi: f64, tint: Option<[u8; 3]>) -> [u8; 3] {
    let gval = (((h - lo) / (hi - lo)).clamp(0.0, 1.0) * 255.0) as u8;
    match tint {
        Some(rgb) => {
            let a = 0.65;
            [
                (rgb[0] as f64 * a + gval as f64 * (1.0 - a)) as u8,
                (rgb[1] as f64 * a + gval as f64 * (1.0 - a)) as u8,
                (rgb[2] as f64 * a + gval as f64 * (1.0 - a)) as u8,
            ]
        }
        None => [gval; 3],
    }
}

/// The depth recorded in an [`index_mip`] cell that no voxel won.
const NO_VOXEL: u16 = u16::MAX;

/// For a coronal (sagittal) MIP of a grid whose axes are the LPS axes (rows along y, columns along x): per (k, i)
/// (per (k, j)) the maximum HU along j (along i) and where it is; row-major over k. None for other grids or views.
fn axis_aligned_mip(v: &Volume, kind: ViewKind) -> Option<Vec<(i16, u16)>> {
    let g = &v.geometry;
    let aligned = (0..3)
        .all(|a| (0..3).all(|c| if a == c { g.axes[a][a].abs() > 1.0 - 1e-9 } else { g.axes[a][c].abs() < 1e-9 }));
    if !aligned {
        return None;
    }
    index_mip(v, kind, |_, _, _, h| Some(h))
}

/// A coronal (sagittal) projection along the array's j (i) axis: per (k, i) (per (k, j)), the largest `value(k, j, i,
/// hu)` and the depth index it came from (the first of equals, in array order; [`NO_VOXEL`] where `value` gave
/// `None` for every voxel); row-major over k. None for an axial view.
fn index_mip(
    v: &Volume,
    kind: ViewKind,
    value: impl Fn(usize, usize, usize, i16) -> Option<i16> + Sync,
) -> Option<Vec<(i16, u16)>> {
    if !matches!(kind, ViewKind::Coronal | ViewKind::Sagittal) {
        return None;
    }
    let [ni, nj, nk] = v.geometry.dims;
    let coronal = matches!(kind, ViewKind::Coronal);
    let na = if coronal { ni } else { nj };
    let per_k: Vec<Vec<(i16, u16)>> = (0..nk)
        .into_par_iter()
        .map(|k| {
            let slice = v.hu.index_axis(ndarray::Axis(0), k);
            let mut best = vec![(i16::MIN, NO_VOXEL); na];
            for j in 0..nj {
                for i in 0..ni {
                    let Some(h) = value(k, j, i, slice[[j, i]]) else { continue };
                    let (a, d) = if coronal { (i, j) } else { (j, i) };
                    if h > best[a].0 || best[a].1 == NO_VOXEL {
                        best[a] = (h, d as u16);
                    }
                }
            }
            best
        })
        .collect();
    Some(per_k.into_iter().flatten().collect())
}

/// A distinct colour for index `n` (a fixed palette of 12, cycled; rib k is drawn in entry k - 1).
pub fn palette(n: usize) -> [u8; 3] {
    const P: [[u8; 3]; 12] = [
        [230, 25, 75],
        [60, 180, 75],
        [255, 225, 25],
        [0, 130, 200],
        [245, 130, 48],
        [145, 30, 180],
        [70, 240, 240],
        [240, 50, 230],
        [210, 245, 60],
        [250, 190, 212],
        [0, 128, 128],
        [170, 110, 40],
    ];
    P[n % P.len()]
}

/// Draw on an image with plotters (lines, text), then hand the pixels back.
pub fn draw(img: &mut RgbImage, f: impl FnOnce(&DrawingArea<BitMapBackend, plotters::coord::Shift>)) {
    ensure_fonts();
    let (w, h) = img.dimensions();
    let buf: &mut [u8] = img.as_mut();
    let area = BitMapBackend::with_buffer(buf, (w, h)).into_drawing_area();
    f(&area);
    let _ = area.present();
}

/// A polyline in pixel coordinates.
pub fn polyline(
    area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    pts: &[(i32, i32)],
    rgb: [u8; 3],
    width: u32,
) {
    if pts.len() < 2 {
        return;
    }
    let _ = area.draw(&PathElement::new(pts.to_vec(), RGBColor(rgb[0], rgb[1], rgb[2]).stroke_width(width)));
}

/// A filled dot.
pub fn dot(area: &DrawingArea<BitMapBackend, plotters::coord::Shift>, p: (i32, i32), r: i32, rgb: [u8; 3]) {
    let _ = area.draw(&Circle::new(p, r, RGBColor(rgb[0], rgb[1], rgb[2]).filled()));
}

/// Text with a dark outline so it reads over any background.
pub fn label(
    area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    text: &str,
    p: (i32, i32),
    size: u32,
    rgb: [u8; 3],
) {
    let shadow = ("sans-serif", size as f64).into_font().color(&BLACK);
    for (dx, dy) in [(-1, 0), (1, 0), (0, -1), (0, 1), (1, 1)] {
        let _ = area.draw(&Text::new(text.to_string(), (p.0 + dx, p.1 + dy), shadow.clone()));
    }
    let style = ("sans-serif", size as f64).into_font().color(&RGBColor(rgb[0], rgb[1], rgb[2]));
    let _ = area.draw(&Text::new(text.to_string(), p, style));
}

/// Put images side by side on a dark background, scaled to a common height, with a title strip on top.
pub fn montage(images: &[&RgbImage], height: u32, title: &str) -> RgbImage {
    let scaled: Vec<RgbImage> = images
        .iter()
        .map(|im| {
            let w = (im.width() as f64 * height as f64 / im.height().max(1) as f64).round().max(1.0) as u32;
            image::imageops::resize(*im, w, height, image::imageops::FilterType::Triangle)
        })
        .collect();
    let gap = 12;
    let top = 44;
    let width: u32 = scaled.iter().map(|i| i.width()).sum::<u32>() + gap * (scaled.len() as u32 + 1);
    let mut out = RgbImage::from_pixel(width, height + top + gap, Rgb([20, 20, 24]));
    let mut x = gap;
    for im in &scaled {
        image::imageops::overlay(&mut out, im, x as i64, top as i64);
        x += im.width() + gap;
    }
    draw(&mut out, |a| label(a, title, (gap as i32, 10), 24, [240, 240, 240]));
    out
}

/// Encode an image as PNG bytes.
pub fn png_bytes(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    let enc = image::codecs::png::PngEncoder::new(&mut out);
    image::ImageEncoder::write_image(enc, img.as_raw(), img.width(), img.height(), image::ExtendedColorType::Rgb8)
        .expect("PNG encoding of an in-memory image");
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Geometry;

    #[test]
    fn projector_round_trips_and_orientation_is_radiological() {
        let g = Geometry {
            dims: [10, 8, 6],
            spacing: [1.0, 1.0, 2.0],
            origin: [-5.0, -4.0, 0.0],
            axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        };
        let mut hu = ndarray::Array3::<i16>::from_elem(g.shape(), -1000);
        hu[[5, 2, 9]] = 1000; // superior, anterior, patient-left voxel
        let v = Volume { geometry: g, hu };
        let (img, p) = render(&v, ViewKind::Coronal, 1.0, -1000.0, 1000.0, None);
        let q = v.geometry.index_to_lps([9.0, 2.0, 5.0]);
        let (c, r) = p.to_px(q);
        assert_eq!(img.get_pixel(c as u32, r as u32).0, [255, 255, 255]);
        // Patient left (+x) is on the viewer's right, superior at the top.
        assert!(c as u32 > img.width() / 2 && r == 0);
        let back = p.to_lps(c as f64, r as f64, q[1]);
        assert!((back[0] - q[0]).abs() < 1e-9 && (back[2] - q[2]).abs() < 1e-9);
        let (_, pa) = render(&v, ViewKind::Axial(q[2]), 1.0, -1000.0, 1000.0, None);
        let (_, row) = pa.to_px(q);
        assert!(row < 4, "anterior is up in axial views");
        let png = png_bytes(&img);
        assert_eq!(&png[1..4], b"PNG");
    }
}
