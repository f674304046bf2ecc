//! Exact squared Euclidean distance transform on a regular 3-D grid (Felzenszwalb and Huttenlocher's separable
//! lower envelope of parabolas), with a spacing per axis so that anisotropic grids get true millimetre distances.
//!
//! Used by the planner's skin distance field (`plan::skin`, isotropic cells) and the fit stage's heart estimate
//! (a ball opening on a 2 mm grid, `fit::heart`). Deliberately not here: signed fields, feature transforms
//! (which cell is nearest) and any interpolation; callers build those from the squared distances.

use rayon::prelude::*;

/// Squared distance "infinity": larger than any distance on a grid that fits in memory.
pub const FAR: f32 = 1e20;

/// Squared Euclidean distance from every cell to the nearest cell where `mask == target`, in squared units of
/// `spacing` (one entry per axis, x first). `mask` holds `n[0] * n[1] * n[2]` cells, x fastest, then y, then z.
/// Where no cell matches, every entry is [`FAR`].
pub fn edt_sq(mask: &[bool], n: [usize; 3], target: bool, spacing: [f32; 3]) -> Vec<f32> {
    assert_eq!(mask.len(), n[0] * n[1] * n[2], "mask size does not match the grid");
    let (nx, ny, nz) = (n[0], n[1], n[2]);
    let mut d = vec![0f32; mask.len()];
    if d.is_empty() {
        return d;
    }
    let w = spacing.map(|s| s * s);
    // x: contiguous rows, set from the mask in the same pass.
    d.par_chunks_mut(nx).zip(mask.par_chunks(nx)).for_each_init(
        || Envelope::new(nx),
        |s, (row, m)| {
            for (r, &b) in row.iter_mut().zip(m) {
                *r = if b == target { 0.0 } else { FAR };
            }
            s.run(row, w[0]);
        },
    );
    // y: per z plane, each column.
    d.par_chunks_mut(nx * ny)
        .for_each_init(|| (Envelope::new(ny), vec![0f32; ny]), |(s, col), pl| s.columns(pl, col, w[1]));
    // z: per y row index j, the slab of the nz rows (x runs) at that j gathered into a buffer (contiguous reads),
    // each of its nx columns transformed, in parallel over j; then written back plane by plane in parallel.
    let plane = nx * ny;
    let slabs: Vec<Vec<f32>> = (0..ny)
        .into_par_iter()
        .map_init(
            || (Envelope::new(nz), vec![0f32; nz]),
            |(s, col), j| {
                let mut slab = vec![0f32; nz * nx];
                for k in 0..nz {
                    slab[k * nx..(k + 1) * nx].copy_from_slice(&d[k * plane + j * nx..k * plane + (j + 1) * nx]);
                }
                s.columns(&mut slab, col, w[2]);
                slab
            },
        )
        .collect();
    d.par_chunks_mut(plane).enumerate().for_each(|(k, pl)| {
        for (j, slab) in slabs.iter().enumerate() {
            pl[j * nx..(j + 1) * nx].copy_from_slice(&slab[k * nx..(k + 1) * nx]);
        }
    });
    d
}

/// The 1-D lower envelope of parabolas `w (q - p)^2 + f(p)`, with its scratch buffers (reused per thread).
#[derive(Debug, Clone)]
pub struct Envelope {
    v: Vec<usize>,
    z: Vec<f32>,
    out: Vec<f32>,
}

impl Envelope {
    pub fn new(n: usize) -> Self {
        Envelope { v: vec![0; n], z: vec![0.0; n + 1], out: vec![0.0; n] }
    }

    /// [`Self::run`] on every column of `block`, `col.len()` rows of `block.len() / col.len()` cells (row-major),
    /// through `col` as the gathered column.
    fn columns(&mut self, block: &mut [f32], col: &mut [f32], w: f32) {
        let nx = block.len() / col.len().max(1);
        for i in 0..nx {
            for (r, c) in col.iter_mut().enumerate() {
                *c = block[r * nx + i];
            }
            self.run(col, w);
            for (r, c) in col.iter().enumerate() {
                block[r * nx + i] = *c;
            }
        }
    }

    /// Replace `f` by `min_p w (q - p)^2 + f(p)` (cells at [`FAR`] are no parabola roots).
    pub fn run(&mut self, f: &mut [f32], w: f32) {
        let n = f.len();
        if n == 0 {
            return;
        }
        if self.out.len() < n {
            *self = Envelope::new(n);
        }
        let (v, z) = (&mut self.v, &mut self.z);
        let mut k = 0usize;
        // Skip leading "infinite" cells as parabola roots: they never win against a finite one.
        let Some(first) = f.iter().position(|&x| x < FAR) else { return };
        v[0] = first;
        z[0] = f32::NEG_INFINITY;
        z[1] = f32::INFINITY;
        let para = |f: &[f32], p: usize| f[p] + w * (p * p) as f32;
        for q in first + 1..n {
            if f[q] >= FAR {
                continue;
            }
            let mut s = (para(f, q) - para(f, v[k])) / (2.0 * w * (q as f32 - v[k] as f32));
            // z[0] = -inf ends the loop at k = 0 at the latest.
            while s <= z[k] {
                k -= 1;
                s = (para(f, q) - para(f, v[k])) / (2.0 * w * (q as f32 - v[k] as f32));
            }
            k += 1;
            v[k] = q;
            z[k] = s;
            z[k + 1] = f32::INFINITY;
        }
        let mut k = 0usize;
        for q in 0..n {
            while z[k + 1] < q as f32 {
                k += 1;
            }
            let p = v[k];
            let dq = q as f32 - p as f32;
            self.out[q] = w * dq * dq + f[p];
        }
        f.copy_from_slice(&self.out[..n]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_dimensional_transform_matches_brute_force() {
        for w in [1.0f32, 0.49, 6.25] {
            let mut f = vec![FAR, 0.0, FAR, FAR, FAR, 4.0, FAR, 0.0, FAR, FAR];
            let orig = f.clone();
            Envelope::new(f.len()).run(&mut f, w);
            for q in 0..f.len() {
                let brute = (0..orig.len())
                    .filter(|&p| orig[p] < FAR)
                    .map(|p| w * (q as f32 - p as f32).powi(2) + orig[p])
                    .fold(f32::INFINITY, f32::min);
                assert!((f[q] - brute).abs() <= 1e-4 * brute.max(1.0), "w {w} cell {q}: {} vs {brute}", f[q]);
            }
        }
    }

    #[test]
    fn three_dimensional_transform_matches_brute_force() {
        let n = [7, 5, 6];
        let seeds = [(1usize, 1usize, 1usize), (5, 3, 4), (2, 4, 0)];
        let mut mask = vec![false; 7 * 5 * 6];
        for &(x, y, z) in &seeds {
            mask[(z * 5 + y) * 7 + x] = true;
        }
        for sp in [[1.0f32, 1.0, 1.0], [0.7, 0.7, 2.5], [2.0, 1.0, 0.5]] {
            let d = edt_sq(&mask, n, true, sp);
            for z in 0..6 {
                for y in 0..5 {
                    for x in 0..7 {
                        let brute = seeds
                            .iter()
                            .map(|&(a, b, c)| {
                                (sp[0] * (x as f32 - a as f32)).powi(2)
                                    + (sp[1] * (y as f32 - b as f32)).powi(2)
                                    + (sp[2] * (z as f32 - c as f32)).powi(2)
                            })
                            .fold(f32::INFINITY, f32::min);
                        let got = d[(z * 5 + y) * 7 + x];
                        assert!((got - brute).abs() <= 1e-4 * brute.max(1.0), "{sp:?} ({x},{y},{z}): {got} vs {brute}");
                    }
                }
            }
        }
    }

    #[test]
    fn no_target_cell_leaves_everything_far() {
        let d = edt_sq(&[false; 8], [2, 2, 2], true, [1.0; 3]);
        assert!(d.iter().all(|&v| v == FAR));
    }
}
