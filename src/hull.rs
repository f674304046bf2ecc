//! The 2-D convex hull (Andrew's monotone chain) and the point-in-hull test, for the lungs' per-slice hull that
//! stands for the mediastinum: the segment stage's calcification rule, the fit stage's heart candidates and its
//! calcium deposits, the costal cartilage's growth. Deliberately only these: no polygon clipping, areas or 3-D hulls.

/// Convex hull of a mask's rows in one axial slice (`slice` row-major, `ni` columns): the first and last pixel of each
/// row where `inside` holds, in (column, row). With the lung labels this is the lungs' hull that stands for the
/// mediastinum.
pub fn row_extent_hull(slice: &[u8], ni: usize, inside: impl Fn(u8) -> bool) -> Vec<[f64; 2]> {
    let mut pts: Vec<[f64; 2]> = Vec::new();
    for (j, row) in slice.chunks(ni).enumerate() {
        if let (Some(a), Some(b)) = (row.iter().position(|&v| inside(v)), row.iter().rposition(|&v| inside(v))) {
            pts.push([a as f64, j as f64]);
            if b != a {
                pts.push([b as f64, j as f64]);
            }
        }
    }
    convex_hull(&pts)
}

/// Convex hull (Andrew's monotone chain), counter-clockwise.
pub fn convex_hull(pts: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p = pts.to_vec();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cr = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    let mut lower: Vec<[f64; 2]> = Vec::new();
    for &q in &p {
        while lower.len() >= 2 && cr(lower[lower.len() - 2], lower[lower.len() - 1], q) <= 0.0 {
            lower.pop();
        }
        lower.push(q);
    }
    let mut upper: Vec<[f64; 2]> = Vec::new();
    for &q in p.iter().rev() {
        while upper.len() >= 2 && cr(upper[upper.len() - 2], upper[upper.len() - 1], q) <= 0.0 {
            upper.pop();
        }
        upper.push(q);
    }
    lower.pop();
    upper.pop();
    lower.extend(upper);
    lower
}

/// Whether `q` lies inside (or on) a counter-clockwise convex polygon.
pub fn inside_hull(h: &[[f64; 2]], q: [f64; 2]) -> bool {
    h.len() >= 3
        && (0..h.len()).all(|i| {
            let (a, b) = (h[i], h[(i + 1) % h.len()]);
            (b[0] - a[0]) * (q[1] - a[1]) - (b[1] - a[1]) * (q[0] - a[0]) >= 0.0
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_contains_interior_not_exterior() {
        let pts = vec![[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0], [5.0, 5.0], [2.0, 8.0]];
        let h = convex_hull(&pts);
        assert_eq!(h.len(), 4);
        assert!(inside_hull(&h, [5.0, 5.0]));
        assert!(inside_hull(&h, [0.0, 5.0]));
        assert!(!inside_hull(&h, [11.0, 5.0]));
        assert!(!inside_hull(&h, [-0.1, -0.1]));
    }

    #[test]
    fn fewer_than_three_points_make_no_hull_that_holds_anything() {
        assert!(convex_hull(&[]).is_empty());
        assert!(!inside_hull(&convex_hull(&[[1.0, 1.0], [2.0, 2.0]]), [1.5, 1.5]));
    }
}
