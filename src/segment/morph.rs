//! Image-processing helpers on flat `u8` masks in the `[nk, nj, ni]` layout (i fastest): 2D and 3D connected
//! components (run-based union-find; 3D in parallel over slices), 2D hole filling, 2D square erosion/dilation, per-slice 2D Euclidean distance transforms in mm and a
//! 3D hysteresis threshold. Hand-written rather than taken from ndarray-ndimage so that every pass works on `u8`
//! masks in place with rayon over slices and never materialises an `i32`/`f64` copy of the volume.
//!
//! These helpers know nothing about anatomy; they do not resample and assume the mask layout above.

use rayon::prelude::*;

/// Grid size `[ni, nj, nk]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    pub ni: usize,
    pub nj: usize,
    pub nk: usize,
}

impl Dims {
    pub fn slice_len(&self) -> usize {
        self.ni * self.nj
    }
    pub fn len(&self) -> usize {
        self.ni * self.nj * self.nk
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    #[inline]
    pub fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.nj + j) * self.ni + i
    }
    #[inline]
    pub fn ijk(&self, idx: usize) -> (usize, usize, usize) {
        let i = idx % self.ni;
        let r = idx / self.ni;
        (i, r % self.nj, r / self.nj)
    }
}

/// Connected components of a 2D mask (8-connected when `conn8`), as a label image (0 = background, 1.. = component)
/// and the pixel count of each component (index 0 unused).
pub fn label_2d(mask: &[bool], ni: usize, nj: usize, conn8: bool) -> (Vec<u32>, Vec<usize>) {
    // Runs of each row, joined (union-find on run numbers) with the touching runs of the row above; components are
    // numbered in the order of their first pixel, as a scan with a flood fill would number them.
    let mut runs: Vec<(u32, u32, u32)> = Vec::new();
    let mut row_start = Vec::with_capacity(nj + 1);
    for j in 0..nj {
        row_start.push(runs.len());
        let row = &mask[j * ni..(j + 1) * ni];
        let mut i = 0;
        while i < ni {
            if row[i] {
                let a = i;
                while i + 1 < ni && row[i + 1] {
                    i += 1;
                }
                runs.push((j as u32, a as u32, i as u32));
            }
            i += 1;
        }
    }
    row_start.push(runs.len());
    let mut parent: Vec<u32> = (0..runs.len() as u32).collect();
    let find = |p: &mut [u32], mut x: u32| {
        while p[x as usize] != x {
            let g = p[p[x as usize] as usize];
            p[x as usize] = g;
            x = g;
        }
        x
    };
    let slack = conn8 as u32;
    for j in 1..nj {
        let (mut x, mut y) = (row_start[j], row_start[j - 1]);
        while x < row_start[j + 1] && y < row_start[j] {
            let (a, b) = (runs[x], runs[y]);
            if a.1 <= b.2 + slack && b.1 <= a.2 + slack {
                let (ra, rb) = (find(&mut parent, x as u32), find(&mut parent, y as u32));
                if ra != rb {
                    let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
                    parent[hi as usize] = lo;
                }
            }
            if a.2 < b.2 {
                x += 1;
            } else {
                y += 1;
            }
        }
    }
    let mut lab = vec![0u32; ni * nj];
    let mut sizes = vec![0usize];
    let mut id_of = vec![0u32; runs.len()];
    for r in 0..runs.len() {
        let root = find(&mut parent, r as u32) as usize;
        if root == r {
            id_of[r] = sizes.len() as u32;
            sizes.push(0);
        } else {
            id_of[r] = id_of[root];
        }
        let (j, a, b) = runs[r];
        let id = id_of[r];
        sizes[id as usize] += (b - a + 1) as usize;
        lab[j as usize * ni + a as usize..=j as usize * ni + b as usize].fill(id);
    }
    (lab, sizes)
}

/// Fill the holes of a 2D mask: background pixels not 4-connected to the image border become foreground. Only holes
/// of at most `max_hole` pixels are filled (`usize::MAX` fills all).
pub fn fill_holes_2d(mask: &mut [bool], ni: usize, nj: usize, max_hole: usize) {
    let bg: Vec<bool> = mask.iter().map(|&m| !m).collect();
    let (lab, sizes) = label_2d(&bg, ni, nj, false);
    let mut touches = vec![false; sizes.len()];
    for i in 0..ni {
        touches[lab[i] as usize] = true;
        touches[lab[(nj - 1) * ni + i] as usize] = true;
    }
    for j in 0..nj {
        touches[lab[j * ni] as usize] = true;
        touches[lab[j * ni + ni - 1] as usize] = true;
    }
    for p in 0..ni * nj {
        let l = lab[p] as usize;
        if l != 0 && !touches[l] && sizes[l] <= max_hole {
            mask[p] = true;
        }
    }
}

/// 2D binary erosion (`erode`) or dilation by a (2r+1)x(2r+1) square, separable with running counts (O(1) per
/// pixel). Outside the image counts as background.
pub fn square_morph_2d(mask: &[bool], ni: usize, nj: usize, r: usize, erode: bool) -> Vec<bool> {
    let w = (2 * r + 1) as u16;
    let decide = |c: u16| if erode { c == w } else { c > 0 };
    // Horizontal pass: window [x - r, x + r] along each row, foreground counted inside the image.
    let mut tmp = vec![false; ni * nj];
    for (row, t) in mask.chunks_exact(ni).zip(tmp.chunks_exact_mut(ni)) {
        let mut c = row[..r.min(ni)].iter().filter(|&&v| v).count() as u16;
        for x in 0..ni {
            if x + r < ni {
                c += row[x + r] as u16;
            }
            if x > r {
                c -= row[x - r - 1] as u16;
            }
            t[x] = decide(c);
        }
    }
    // Vertical pass: one running count per column, a row added and a row dropped per output row.
    let mut cnt = vec![0u16; ni];
    for y in 0..r.min(nj) {
        for (c, &v) in cnt.iter_mut().zip(&tmp[y * ni..(y + 1) * ni]) {
            *c += v as u16;
        }
    }
    let mut out = vec![false; ni * nj];
    for y in 0..nj {
        if y + r < nj {
            for (c, &v) in cnt.iter_mut().zip(&tmp[(y + r) * ni..(y + r + 1) * ni]) {
                *c += v as u16;
            }
        }
        if y > r {
            for (c, &v) in cnt.iter_mut().zip(&tmp[(y - r - 1) * ni..(y - r) * ni]) {
                *c -= v as u16;
            }
        }
        for (o, &c) in out[y * ni..(y + 1) * ni].iter_mut().zip(&cnt) {
            *o = decide(c);
        }
    }
    out
}

/// 2D binary closing by the 3x3 cross (dilation, then erosion; outside the image counts as background): fills
/// clefts and slots up to two pixels wide (and so closes a cavity whose opening is that narrow), nothing wider.
pub fn close_cross_2d(mask: &[bool], ni: usize, nj: usize) -> Vec<bool> {
    let step = |m: &[bool], erode: bool| -> Vec<bool> {
        let mut out = vec![false; ni * nj];
        for j in 0..nj {
            for i in 0..ni {
                let p = j * ni + i;
                let nb = [m[p], i > 0 && m[p - 1], i + 1 < ni && m[p + 1], j > 0 && m[p - ni], j + 1 < nj && m[p + ni]];
                out[p] = if erode { nb.iter().all(|&b| b) } else { nb.iter().any(|&b| b) };
            }
        }
        out
    };
    step(&step(mask, false), true)
}

/// Local enclosure fill: a pixel is set when it is set in `mask` or when `mask` has a set pixel within `li` pixels
/// to its left and to its right and within `lj` pixels above and below it (fills marrow cavities and small holes
/// without labelling the background).
pub fn enclosed_fill_2d(mask: &[bool], ni: usize, nj: usize, li: usize, lj: usize) -> Vec<bool> {
    // Nothing outside the set pixels' bounding box can be enclosed: work on that box alone.
    let (mut i0, mut i1, mut j0, mut j1) = (ni, 0, nj, 0);
    for (j, row) in mask.chunks_exact(ni).enumerate() {
        if let (Some(a), Some(b)) = (row.iter().position(|&v| v), row.iter().rposition(|&v| v)) {
            (i0, i1, j0, j1) = (i0.min(a), i1.max(b), j0.min(j), j);
        }
    }
    if i0 > i1 {
        return vec![false; ni * nj];
    }
    if (i0, i1, j0, j1) != (0, ni - 1, 0, nj - 1) {
        let (w, h) = (i1 - i0 + 1, j1 - j0 + 1);
        let crop: Vec<bool> = (j0..=j1).flat_map(|j| mask[j * ni + i0..=j * ni + i1].iter().copied()).collect();
        let f = enclosed_fill_2d(&crop, w, h, li, lj);
        let mut out = vec![false; ni * nj];
        for y in 0..h {
            out[(j0 + y) * ni + i0..=(j0 + y) * ni + i1].copy_from_slice(&f[y * w..(y + 1) * w]);
        }
        return out;
    }
    // Distance (in pixels, capped) to the last set pixel in each direction.
    let cap = u16::MAX;
    let mut l = vec![cap; ni * nj];
    let mut r = vec![cap; ni * nj];
    for j in 0..nj {
        let mut dl = cap;
        for i in 0..ni {
            let p = j * ni + i;
            dl = if mask[p] { 0 } else { dl.saturating_add(1) };
            l[p] = dl;
        }
        let mut dr = cap;
        for i in (0..ni).rev() {
            let p = j * ni + i;
            dr = if mask[p] { 0 } else { dr.saturating_add(1) };
            r[p] = dr;
        }
    }
    let mut out: Vec<bool> = (0..ni * nj).map(|p| mask[p] || (l[p] as usize <= li && r[p] as usize <= li)).collect();
    let (mut du, mut dd) = (vec![cap; ni], vec![cap; ni]);
    let mut up = vec![cap; ni * nj];
    for j in 0..nj {
        for i in 0..ni {
            let p = j * ni + i;
            du[i] = if mask[p] { 0 } else { du[i].saturating_add(1) };
            up[p] = du[i];
        }
    }
    for j in (0..nj).rev() {
        for i in 0..ni {
            let p = j * ni + i;
            dd[i] = if mask[p] { 0 } else { dd[i].saturating_add(1) };
            if !mask[p] {
                out[p] = out[p] && up[p] as usize <= lj && dd[i] as usize <= lj;
            }
        }
    }
    out
}

/// 1D squared-distance transform (Felzenszwalb & Huttenlocher) of `f` (0 at sites, large elsewhere), with sample
/// spacing `h` (so distances are in mm^2).
fn dt1d(f: &[f64], h: f64, out: &mut [f64], v: &mut Vec<usize>, z: &mut Vec<f64>) {
    let n = f.len();
    v.clear();
    z.clear();
    v.resize(n, 0);
    z.resize(n + 1, 0.0);
    let inter = |q: usize, p: usize| {
        let (a, b) = (q as f64 * h, p as f64 * h);
        ((f[q] + a * a) - (f[p] + b * b)) / (2.0 * (a - b))
    };
    let mut k = 0usize;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    for q in 1..n {
        let mut s = inter(q, v[k]);
        while s <= z[k] {
            k -= 1;
            s = inter(q, v[k]);
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = f64::INFINITY;
    }
    k = 0;
    for q in 0..n {
        while z[k + 1] < q as f64 * h {
            k += 1;
        }
        let p = v[k];
        let d = (q as f64 - p as f64) * h;
        out[q] = d * d + f[p];
    }
}

/// Exact 2D Euclidean distance (mm) from every pixel to the nearest foreground pixel of `mask`; pixel size
/// `di` x `dj` mm. Pixels of an empty mask get `f32::INFINITY`.
pub fn edt_2d(mask: &[bool], ni: usize, nj: usize, di: f32, dj: f32) -> Vec<f32> {
    const BIG: f64 = 1e12;
    // Along the columns the input is 0 at the mask and BIG elsewhere, so the squared distance is that to the nearest
    // mask pixel of the column, `((j - p) * dj)^2`, the value the 1D transform gives (BIG in a column without one):
    // two scans over the rows (down, then up) find it with the rows contiguous in memory.
    let h = dj as f64;
    let mut g = vec![BIG; ni * nj];
    let mut last = vec![usize::MAX; ni];
    let mut scan = |rows: &mut dyn Iterator<Item = usize>| {
        last.fill(usize::MAX);
        for j in rows {
            let (mrow, grow) = (&mask[j * ni..(j + 1) * ni], &mut g[j * ni..(j + 1) * ni]);
            for i in 0..ni {
                if mrow[i] {
                    last[i] = j;
                }
                if last[i] != usize::MAX {
                    let d = (j as f64 - last[i] as f64) * h;
                    grow[i] = grow[i].min(d * d);
                }
            }
        }
    };
    scan(&mut (0..nj));
    scan(&mut (0..nj).rev());
    let (mut v, mut z) = (Vec::new(), Vec::new());
    let mut out = vec![0f32; ni * nj];
    let mut rowo = vec![0f64; ni];
    for j in 0..nj {
        dt1d(&g[j * ni..(j + 1) * ni], di as f64, &mut rowo, &mut v, &mut z);
        for i in 0..ni {
            out[j * ni + i] = if rowo[i] >= BIG * 0.5 { f32::INFINITY } else { rowo[i].sqrt() as f32 };
        }
    }
    out
}

/// 3D connected components of the voxels where `pred` holds (26-connected when `conn26`, else 6-connected), largest
/// first (equal sizes in the order of their first voxel), each as its voxel indices in ascending order.
///
/// Run-based and parallel over slices: each slice's rows are cut into runs of consecutive voxels, runs are joined
/// (union-find on run numbers) with the overlapping runs of the row above in the same slice and of the three rows
/// (26-connected; the same row when 6-connected) of the slice below, and each component's runs are expanded into
/// voxel indices at the end. The components are the same as a flood fill's, and so is their order.
pub fn components_3d(mask: &[u8], d: Dims, pred: impl Fn(u8) -> bool + Sync, conn26: bool) -> Vec<Vec<u32>> {
    let (ni, nj) = (d.ni, d.nj);
    let n = d.slice_len();
    // Per slice: runs as (row, first i, last i), and the index of each row's first run (nj + 1 entries).
    type SliceRuns = (Vec<(u32, u32, u32)>, Vec<u32>);
    // Where `pred` rejects 0, a row of zeros (most rows of a sparse mask) holds no run: skipped by a quick test.
    let zero_is_out = !pred(0);
    let slices: Vec<SliceRuns> = mask
        .par_chunks(n)
        .map(|sl| {
            let mut runs = Vec::new();
            let mut row_start = Vec::with_capacity(nj + 1);
            for j in 0..nj {
                row_start.push(runs.len() as u32);
                let row = &sl[j * ni..(j + 1) * ni];
                if zero_is_out && row.iter().fold(0u8, |a, &v| a | v) == 0 {
                    continue;
                }
                let mut i = 0;
                while i < ni {
                    if pred(row[i]) {
                        let a = i;
                        while i + 1 < ni && pred(row[i + 1]) {
                            i += 1;
                        }
                        runs.push((j as u32, a as u32, i as u32));
                    }
                    i += 1;
                }
            }
            row_start.push(runs.len() as u32);
            (runs, row_start)
        })
        .collect();
    let mut offset = Vec::with_capacity(slices.len() + 1);
    offset.push(0usize);
    for (r, _) in &slices {
        offset.push(offset.last().unwrap() + r.len());
    }
    let total = *offset.last().unwrap();
    let mut parent: Vec<u32> = (0..total as u32).collect();
    fn find(p: &mut [u32], mut x: u32) -> u32 {
        while p[x as usize] != x {
            let g = p[p[x as usize] as usize];
            p[x as usize] = g;
            x = g;
        }
        x
    }
    let union = |p: &mut [u32], a: u32, b: u32| {
        let (ra, rb) = (find(p, a), find(p, b));
        if ra != rb {
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            p[hi as usize] = lo;
        }
    };
    // Runs of rows `a` (numbers from `oa`) and `b` (from `ob`) that touch: overlap, or (diagonal neighbours) meet
    // at a corner.
    let slack = conn26 as u32;
    let join_rows = |p: &mut [u32], a: &[(u32, u32, u32)], oa: usize, b: &[(u32, u32, u32)], ob: usize| {
        let (mut x, mut y) = (0, 0);
        while x < a.len() && y < b.len() {
            let (ra, rb) = (a[x], b[y]);
            if ra.1 <= rb.2 + slack && rb.1 <= ra.2 + slack {
                union(p, (oa + x) as u32, (ob + y) as u32);
            }
            // Advance the run that ends first.
            if ra.2 < rb.2 {
                x += 1;
            } else {
                y += 1;
            }
        }
    };
    type Runs = [(u32, u32, u32)];
    fn row<'a>(rs: &[u32], runs: &'a Runs, j: usize) -> (usize, &'a Runs) {
        (rs[j] as usize, &runs[rs[j] as usize..rs[j + 1] as usize])
    }
    for (k, (runs, rs)) in slices.iter().enumerate() {
        for j in 1..nj {
            let (sa, a) = row(rs, runs, j);
            let (sb, b) = row(rs, runs, j - 1);
            // Within a slice, 26-connectivity is 8-connectivity and 6 is 4.
            join_rows(&mut parent, a, offset[k] + sa, b, offset[k] + sb);
        }
        if k + 1 < slices.len() {
            let (nruns, nrs) = &slices[k + 1];
            for j in 0..nj {
                let (sa, a) = row(rs, runs, j);
                if a.is_empty() {
                    continue;
                }
                let rows = if conn26 { j.saturating_sub(1)..(j + 2).min(nj) } else { j..j + 1 };
                for jb in rows {
                    let (sb, b) = row(nrs, nruns, jb);
                    if conn26 {
                        join_rows(&mut parent, a, offset[k] + sa, b, offset[k + 1] + sb);
                    } else {
                        // 6-connected across slices: the same voxel only, no corner contact.
                        let (mut x, mut y) = (0, 0);
                        while x < a.len() && y < b.len() {
                            if a[x].1 <= b[y].2 && b[y].1 <= a[x].2 {
                                union(&mut parent, (offset[k] + sa + x) as u32, (offset[k + 1] + sb + y) as u32);
                            }
                            if a[x].2 < b[y].2 {
                                x += 1;
                            } else {
                                y += 1;
                            }
                        }
                    }
                }
            }
        }
    }
    // Components: roots are their lowest-numbered run, which holds the component's first voxel.
    let mut comp_of = vec![u32::MAX; total];
    let mut sizes: Vec<(usize, u32)> = Vec::new(); // (voxel count, root run)
    for r in 0..total {
        let root = find(&mut parent, r as u32) as usize;
        if comp_of[root] == u32::MAX {
            comp_of[root] = sizes.len() as u32;
            sizes.push((0, root as u32));
        }
        comp_of[r] = comp_of[root];
    }
    let mut k_of_run = Vec::with_capacity(total);
    for (k, (runs, _)) in slices.iter().enumerate() {
        k_of_run.extend(std::iter::repeat_n(k as u32, runs.len()));
    }
    let run_at = |r: usize| {
        let k = k_of_run[r] as usize;
        slices[k].0[r - offset[k]]
    };
    for r in 0..total {
        let (_, a, b) = run_at(r);
        sizes[comp_of[r] as usize].0 += (b - a + 1) as usize;
    }
    let mut comps: Vec<Vec<u32>> = sizes.iter().map(|&(c, _)| Vec::with_capacity(c)).collect();
    for r in 0..total {
        let (j, a, b) = run_at(r);
        let base = (k_of_run[r] as usize * nj + j as usize) * ni;
        comps[comp_of[r] as usize].extend((base + a as usize) as u32..=(base + b as usize) as u32);
    }
    // Largest first; equal sizes by first voxel (the order a scan in index order would find them).
    let mut order: Vec<usize> = (0..comps.len()).collect();
    order.sort_by_key(|&c| (std::cmp::Reverse(sizes[c].0), sizes[c].1));
    let mut comps: Vec<Option<Vec<u32>>> = comps.into_iter().map(Some).collect();
    order.into_iter().map(|c| comps[c].take().unwrap()).collect()
}

/// The 6 or 26 neighbour offsets `(di, dj, dk)`.
pub fn neighbour_offsets(conn26: bool) -> Vec<(isize, isize, isize)> {
    let mut v = Vec::new();
    for dk in -1isize..=1 {
        for dj in -1isize..=1 {
            for di in -1isize..=1 {
                let n = di.abs() + dj.abs() + dk.abs();
                if n == 0 || (!conn26 && n > 1) {
                    continue;
                }
                v.push((di, dj, dk));
            }
        }
    }
    v
}

/// Hysteresis threshold: voxels with `value >= strong` and every voxel with `value >= weak` 26-connected to one,
/// restricted to voxels where `allowed` is true. Returns a 0/1 mask.
pub fn hysteresis(values: &[i16], d: Dims, strong: i16, weak: i16, allowed: &[bool]) -> Vec<u8> {
    let mut out: Vec<u8> = values
        .par_iter()
        .zip(allowed.par_iter())
        .map(|(&v, &a)| {
            if a && v >= strong {
                2
            } else if a && v >= weak {
                1
            } else {
                0
            }
        })
        .collect();
    // The weak voxels 26-connected to a strong one are exactly the components of (weak or strong) that hold a strong
    // voxel.
    let comps = components_3d(&out, d, |v| v != 0, true);
    let keep: Vec<bool> = comps.par_iter().map(|c| c.iter().any(|&q| out[q as usize] == 2)).collect();
    out.par_iter_mut().for_each(|v| *v = 0);
    for (c, k) in comps.iter().zip(keep) {
        if k {
            for &q in c {
                out[q as usize] = 1;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Flood-fill references (the implementations the run-based ones replaced): components in scan order of their
    /// first voxel, then (3D) largest first, stable.
    fn flood_2d(mask: &[bool], ni: usize, nj: usize, conn8: bool) -> (Vec<u32>, Vec<usize>) {
        let mut lab = vec![0u32; ni * nj];
        let mut sizes = vec![0usize];
        for start in 0..ni * nj {
            if !mask[start] || lab[start] != 0 {
                continue;
            }
            let id = sizes.len() as u32;
            let (mut n, mut stack) = (0, vec![start]);
            lab[start] = id;
            while let Some(p) = stack.pop() {
                n += 1;
                let (i, j) = ((p % ni) as isize, (p / ni) as isize);
                for (di, dj) in [(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)] {
                    let (x, y) = (i + di, j + dj);
                    if (!conn8 && di != 0 && dj != 0) || x < 0 || y < 0 || x >= ni as isize || y >= nj as isize {
                        continue;
                    }
                    let q = y as usize * ni + x as usize;
                    if mask[q] && lab[q] == 0 {
                        lab[q] = id;
                        stack.push(q);
                    }
                }
            }
            sizes.push(n);
        }
        (lab, sizes)
    }

    fn flood_3d(mask: &[u8], d: Dims, conn26: bool) -> Vec<Vec<u32>> {
        let mut seen = vec![false; d.len()];
        let mut comps = Vec::new();
        for start in 0..d.len() {
            if mask[start] == 0 || seen[start] {
                continue;
            }
            seen[start] = true;
            let (mut comp, mut stack) = (Vec::new(), vec![start]);
            while let Some(p) = stack.pop() {
                comp.push(p as u32);
                let (i, j, k) = d.ijk(p);
                for (a, b, c) in neighbour_offsets(conn26) {
                    let (x, y, z) = (i as isize + a, j as isize + b, k as isize + c);
                    if x < 0 || y < 0 || z < 0 || x >= d.ni as isize || y >= d.nj as isize || z >= d.nk as isize {
                        continue;
                    }
                    let q = d.idx(x as usize, y as usize, z as usize);
                    if mask[q] != 0 && !seen[q] {
                        seen[q] = true;
                        stack.push(q);
                    }
                }
            }
            comp.sort_unstable();
            comps.push(comp);
        }
        comps.sort_by_key(|c| std::cmp::Reverse(c.len()));
        comps
    }

    /// A reproducible pseudo-random mask with about `fill` of its voxels set (xorshift).
    fn random_mask(len: usize, fill: f64, seed: u64) -> Vec<u8> {
        let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                ((x >> 11) as f64 / (1u64 << 53) as f64) < fill
            })
            .map(|b| b as u8)
            .collect()
    }

    #[test]
    fn run_based_components_match_a_flood_fill() {
        for (seed, fill) in [(1u64, 0.3), (2, 0.45), (3, 0.55), (4, 0.7)] {
            let (ni, nj) = (23, 17);
            let m2: Vec<bool> = random_mask(ni * nj, fill, seed).iter().map(|&v| v == 1).collect();
            for conn8 in [false, true] {
                assert_eq!(label_2d(&m2, ni, nj, conn8), flood_2d(&m2, ni, nj, conn8), "2D seed {seed} conn8 {conn8}");
            }
            let d = Dims { ni: 13, nj: 11, nk: 9 };
            let m3 = random_mask(d.len(), fill * 0.6, seed + 10);
            for conn26 in [false, true] {
                assert_eq!(components_3d(&m3, d, |v| v == 1, conn26), flood_3d(&m3, d, conn26), "3D seed {seed}");
            }
        }
    }

    #[test]
    fn square_morph_matches_brute_force() {
        let (ni, nj) = (19, 14);
        for (seed, fill) in [(5u64, 0.3), (6, 0.6), (7, 0.85)] {
            let m: Vec<bool> = random_mask(ni * nj, fill, seed).iter().map(|&v| v == 1).collect();
            for r in 1..=3usize {
                for erode in [false, true] {
                    let brute: Vec<bool> = (0..ni * nj)
                        .map(|p| {
                            let (i, j) = ((p % ni) as isize, (p / ni) as isize);
                            let r = r as isize;
                            let mut inside =
                                (j - r..=j + r).flat_map(|y| (i - r..=i + r).map(move |x| (x, y))).map(|(x, y)| {
                                    x >= 0
                                        && y >= 0
                                        && x < ni as isize
                                        && y < nj as isize
                                        && m[y as usize * ni + x as usize]
                                });
                            if erode {
                                inside.all(|v| v)
                            } else {
                                inside.any(|v| v)
                            }
                        })
                        .collect();
                    assert_eq!(square_morph_2d(&m, ni, nj, r, erode), brute, "r {r} erode {erode} seed {seed}");
                }
            }
        }
    }

    #[test]
    fn label_2d_counts_components() {
        // Two blobs touching diagonally: one component with 8-connectivity, two with 4.
        let (ni, nj) = (5, 4);
        let mut m = vec![false; ni * nj];
        m[0] = true;
        m[ni + 1] = true;
        m[3 * ni + 4] = true;
        let (_, s8) = label_2d(&m, ni, nj, true);
        let (_, s4) = label_2d(&m, ni, nj, false);
        assert_eq!(s8.len() - 1, 2);
        assert_eq!(s4.len() - 1, 3);
    }

    #[test]
    fn fill_holes_fills_only_enclosed_and_small() {
        let (ni, nj) = (7, 7);
        let mut m = vec![false; ni * nj];
        for j in 1..6 {
            for i in 1..6 {
                m[j * ni + i] = !(2..=4).contains(&i) || !(2..=4).contains(&j);
            }
        }
        let mut small = m.clone();
        fill_holes_2d(&mut small, ni, nj, 4);
        assert!(!small[3 * ni + 3], "a 9-pixel hole is larger than 4");
        fill_holes_2d(&mut m, ni, nj, usize::MAX);
        assert!(m[3 * ni + 3]);
        assert!(!m[0]);
    }

    #[test]
    fn edt_matches_brute_force() {
        let (ni, nj) = (9, 6);
        let mut m = vec![false; ni * nj];
        m[2 * ni + 3] = true;
        m[5 * ni + 8] = true;
        let d = edt_2d(&m, ni, nj, 0.7, 1.3);
        for j in 0..nj {
            for i in 0..ni {
                let mut best = f32::INFINITY;
                for (q, &f) in m.iter().enumerate() {
                    if f {
                        let (x, y) = ((q % ni) as f32, (q / ni) as f32);
                        let dd = (((i as f32 - x) * 0.7).powi(2) + ((j as f32 - y) * 1.3).powi(2)).sqrt();
                        best = best.min(dd);
                    }
                }
                assert!((d[j * ni + i] - best).abs() < 1e-4, "({i},{j}) {} vs {best}", d[j * ni + i]);
            }
        }
        assert!(edt_2d(&[false; 4], 2, 2, 1.0, 1.0)[0].is_infinite());
    }

    #[test]
    fn enclosed_fill_on_the_bounding_box_equals_the_full_image() {
        // A random mask (its set pixels reach every edge, so no cropping) and the same mask inside an empty border
        // (cropped to it): the same fill.
        let (ni, nj, b) = (21, 16, 5);
        for (seed, fill) in [(8u64, 0.2), (9, 0.4), (10, 0.6)] {
            let mut m: Vec<bool> = random_mask(ni * nj, fill, seed).iter().map(|&v| v == 1).collect();
            for p in [0, ni - 1, (nj - 1) * ni, nj * ni - 1] {
                m[p] = true;
            }
            let direct = enclosed_fill_2d(&m, ni, nj, 3, 2);
            let (wi, wj) = (ni + 2 * b, nj + 2 * b);
            let mut padded = vec![false; wi * wj];
            for j in 0..nj {
                padded[(j + b) * wi + b..(j + b) * wi + b + ni].copy_from_slice(&m[j * ni..(j + 1) * ni]);
            }
            let f = enclosed_fill_2d(&padded, wi, wj, 3, 2);
            for j in 0..wj {
                for i in 0..wi {
                    let inside = (b..b + ni).contains(&i) && (b..b + nj).contains(&j);
                    let want = inside && direct[(j - b) * ni + i - b];
                    assert_eq!(f[j * wi + i], want, "seed {seed} at ({i}, {j})");
                }
            }
        }
    }

    #[test]
    fn enclosed_fill_fills_rings_not_gaps() {
        let (ni, nj) = (9, 9);
        let mut m = vec![false; ni * nj];
        // A ring around (2,2) and two bars with a gap between them at (6, 2..=6).
        for (i, j) in [(1, 1), (2, 1), (3, 1), (1, 2), (3, 2), (1, 3), (2, 3), (3, 3)] {
            m[j * ni + i] = true;
        }
        for j in 2..=6 {
            m[j * ni + 5] = true;
            m[j * ni + 7] = true;
        }
        let f = enclosed_fill_2d(&m, ni, nj, 2, 2);
        assert!(f[2 * ni + 2], "ring centre filled");
        assert!(!f[4 * ni + 6], "a gap open above and below is not a hole");
        assert!(!f[0], "outside untouched");
    }

    #[test]
    fn cross_closing_fills_a_slot_up_to_two_pixels_wide_and_no_wider() {
        // A bone block (x 1..=7, y 1..=9) with a marrow cavity (x 3..=5, y 5..=7) that opens to the outside through a
        // slot (y 1..=4) one or two pixels wide: the closing fills the slot between its end pixels, and the cavity is
        // then a hole. Through a slot three pixels wide the cavity stays open.
        let (ni, nj) = (9, 11);
        let block = |slot: &[usize]| {
            let mut m = vec![false; ni * nj];
            for y in 1..=9 {
                for x in 1..=7 {
                    let cavity = (3..=5).contains(&x) && (5..=7).contains(&y);
                    let in_slot = slot.contains(&x) && y <= 4;
                    m[y * ni + x] = !cavity && !in_slot;
                }
            }
            m
        };
        for slot in [&[4][..], &[4, 5]] {
            let mut c = close_cross_2d(&block(slot), ni, nj);
            assert!(c[2 * ni + 4] && c[3 * ni + 4] && !c[ni + 4], "slot {slot:?} filled between its end pixels");
            assert!(!c[6 * ni + 4], "cavity not filled by the closing itself");
            fill_holes_2d(&mut c, ni, nj, usize::MAX);
            assert!(c[6 * ni + 4] && !c[0] && !c[ni + 8], "slot {slot:?}: cavity filled, nothing outside");
        }
        let mut c = close_cross_2d(&block(&[3, 4, 5]), ni, nj);
        fill_holes_2d(&mut c, ni, nj, usize::MAX);
        assert!(!c[6 * ni + 4] && !c[3 * ni + 4], "a slot three pixels wide is not closed");
    }

    #[test]
    fn square_morph_erodes_and_dilates() {
        let (ni, nj) = (8, 8);
        let mut m = vec![false; ni * nj];
        for j in 2..6 {
            for i in 2..6 {
                m[j * ni + i] = true;
            }
        }
        let e = square_morph_2d(&m, ni, nj, 1, true);
        assert_eq!(e.iter().filter(|&&v| v).count(), 4);
        let dl = square_morph_2d(&m, ni, nj, 1, false);
        assert_eq!(dl.iter().filter(|&&v| v).count(), 36);
    }

    #[test]
    fn components_and_hysteresis_3d() {
        let d = Dims { ni: 6, nj: 3, nk: 3 };
        let mut v = vec![0i16; d.len()];
        // A weak bar along i at (j=1,k=1) with one strong voxel; a separate weak voxel.
        for i in 0..4 {
            v[d.idx(i, 1, 1)] = 150;
        }
        v[d.idx(0, 1, 1)] = 300;
        v[d.idx(5, 0, 0)] = 150;
        let allowed = vec![true; d.len()];
        let h = hysteresis(&v, d, 200, 120, &allowed);
        assert_eq!(h.iter().filter(|&&x| x == 1).count(), 4);
        let mut m = h.clone();
        m[d.idx(5, 0, 0)] = 1;
        let c = components_3d(&m, d, |x| x == 1, true);
        assert_eq!(c.len(), 2);
        assert_eq!(c[0].len(), 4);
    }
}
