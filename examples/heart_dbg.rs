fn main() {
    let out = std::path::PathBuf::from(std::env::args().nth(1).unwrap());
    let yc: f64 = std::env::args().nth(2).map(|s| s.parse().unwrap()).unwrap_or(-18.0);
    let v = portplan::pipeline::read_volume_bin(&out.join("ingest/volume.bin")).unwrap();
    let (_, labels) = portplan::nifti::read_labels(&out.join("segment/labels.nii.gz")).unwrap();
    let grid = portplan::fit::Grid { g: &v.geometry, labels: &labels, hu: &v.hu };
    let mut w = vec![];
    let h = portplan::fit::targets::heart(&grid, &mut w).unwrap();
    let set: std::collections::HashSet<[usize; 3]> = h.mask.iter().copied().collect();
    let g = &v.geometry;
    let yj = g.lps_to_index([0.0, yc, 0.0])[1].round() as usize;
    let (nk, _, ni) = v.hu.dim();
    let mut img = image::RgbImage::new(ni as u32, nk as u32);
    for r in 0..nk {
        for i in 0..ni {
            let k = nk - 1 - r;
            let h2 = v.hu[[k, yj, i]] as f64;
            let g2 = (((h2 + 200.0) / 400.0).clamp(0.0, 1.0) * 255.0) as u8;
            let l = labels[[k, yj, i]];
            let c = if set.contains(&[i, yj, k]) {
                [200, g2 / 2, g2 / 2]
            } else if l == 201 || l == 202 {
                [g2 / 2, g2 / 2, 120]
            } else {
                [g2; 3]
            };
            img.put_pixel(i as u32, r as u32, image::Rgb(c));
        }
    }
    img.save("/tmp/heart_cor.png").unwrap();
}
