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
    let (min, max) = lps_bounds(v);
    let (w_mm, h_mm) = match kind {
        ViewKind::Coronal => (max[0] - min[0], max[2] - min[2]),
        ViewKind::Sagittal => (max[1] - min[1], max[2] - min[2]),
        ViewKind::Axial(_) => (max[0] - min[0], max[1] - min[1]),
    };
    let width = (w_mm / px_mm).round() as u32 + 1;
    let height = (h_mm / px_mm).round() as u32 + 1;
    let proj = Projector { kind, min, max, px_mm, width, height };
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

/// A distinct colour for index `n` (a fixed palette, cycled).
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
        [220, 190, 255],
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
