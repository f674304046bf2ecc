//! Splitting one rib piece that carries two ribs: two ribs fused by a bridge of bone (callus, an ossified ligament,
//! cartilage) or merged where thick slices blur the gap between them. The numbering ([`super::numbering::ladder`])
//! flags such a piece (its head lies between two levels where its side has no other rib, or it has far more voxels
//! than its side's ribs nearby beside a level its side lacks); [`split_two_heads`] then looks for the two ribs in
//! it. Every rib meets the spine with a head of its own, so the piece's most medial, posterior voxels (its necks and
//! heads) must fall into two separate clusters one vertebra apart along the spine. The piece's voxels then go to the
//! head they are nearest to through the piece (geodesic territories: a breadth-first growth from both heads at once),
//! so that the piece is cut at the bridge, half-way along it. The split is clean only when the two territories touch
//! over a small interface (a bridge's cross-section, not a rib's length: ribs merged along their whole length are not
//! split) and are of like size; the caller keeps it only when both halves are ribs and take the two levels.
//!
//! Deliberately not done: splitting a piece whose heads are fused too (one medial cluster: nothing tells the two
//! ribs apart there), a piece of more than two ribs, or one that holds fragments of other objects. Such a piece stays
//! unnumbered, as a rib is either numbered right or left unnumbered.

use super::morph::Dims;
use super::numbering::{Ladder, Piece, Role, SpineCurve};
use super::ribs::{rib_like, Cand, Frame, Kind, ObjInfo, Objects, SPINE_ID};
use super::spine::SpineTrace;

/// The necks and heads: posterior voxels (no more than this far in front of the vertebral front, mm, as for the head
/// in [`super::ribs::describe`]) ...
pub const HEAD_FRONT_MM: f64 = 15.0;
/// ... within this far (mm) of the piece's most medial posterior voxel. The heads of one side end 11-24 mm from the
/// midline; a neck runs 25-30 mm laterally to the tubercle, so two ribs fused beyond their tubercles still show two
/// necks within this band.
pub const HEAD_BAND_MM: f64 = 12.0;
/// Each head cluster holds at least this fraction of the band's voxels (smaller clusters are a tubercle's or an
/// osteophyte's fragment).
pub const HEAD_MIN_FRACTION: f64 = 0.2;
/// The two heads lie this many rib spacings apart along the spine, at least (one vertebra: consecutive ribs) ...
pub const HEADS_MIN_SPACINGS: f64 = 0.5;
/// ... and at most.
pub const HEADS_MAX_SPACINGS: f64 = 1.6;
/// The territories' interface (voxels of either with a 26-neighbour in the other) is at most this fraction of the
/// smaller territory: a bridge of bone is a few millimetres thick, a rib 10-15 mm wide over 25-30 cm.
pub const MAX_INTERFACE_FRACTION: f64 = 0.1;
/// The smaller territory has at least this fraction of the larger's voxels (consecutive ribs are of like size).
pub const LIKE_SIZE_FRACTION: f64 = 0.5;
/// At most this fraction of the piece may be unreached from both heads.
pub const MAX_UNREACHED_FRACTION: f64 = 0.01;

/// A clean split: the voxels (volume indices) of the lower rib, and what was measured.
#[derive(Debug, Clone)]
pub struct Split {
    /// Voxels of the territory of the lower head (the higher head's keep the piece's id).
    pub lower: Vec<u32>,
    /// Voxels of the upper and lower territories.
    pub voxels: [usize; 2],
    /// Voxels on the interface between them.
    pub interface: usize,
    /// The heads' heights (LPS z, mm) and their distance along the spine (mm).
    pub head_z: [f64; 2],
    pub heads_apart_mm: f64,
}

/// Split object `id` (its voxels in `obj`, within the voxel-index box `bbox`) into the territories of its two heads,
/// if it has two and the split is clean (see the module doc). `spacing` is the ladder's rib spacing (mm of arc along
/// `curve`). `Err` says why not, in words.
pub fn split_two_heads(
    obj: &[u16],
    id: u16,
    bbox: [[usize; 3]; 2],
    f: &Frame,
    sp: &SpineTrace,
    curve: &SpineCurve,
    spacing: f64,
) -> Result<Split, String> {
    let d = f.d;
    let [lo, hi] = bbox;
    if (0..3).any(|a| lo[a] > hi[a]) || hi[0] >= d.ni || hi[1] >= d.nj || hi[2] >= d.nk {
        return Err("empty or out-of-grid bounding box".into());
    }
    // The piece on a local grid (its bounding box, one voxel of margin).
    let (bi, bj, bk) = (hi[0] - lo[0] + 3, hi[1] - lo[1] + 3, hi[2] - lo[2] + 3);
    let local = Dims { ni: bi, nj: bj, nk: bk };
    let mut grid = vec![0u8; local.len()];
    const IN: u8 = 1;
    const HEAD: u8 = 2;
    let mut vox: Vec<(usize, usize)> = Vec::new(); // (local index, volume index)
    for k in lo[2]..=hi[2] {
        for j in lo[1]..=hi[1] {
            for i in lo[0]..=hi[0] {
                let q = d.idx(i, j, k);
                if obj[q] == id {
                    let p = local.idx(i - lo[0] + 1, j - lo[1] + 1, k - lo[2] + 1);
                    grid[p] = IN;
                    vox.push((p, q));
                }
            }
        }
    }
    if vox.is_empty() {
        return Err("no voxels".into());
    }
    // The necks and heads.
    let posterior = |q: usize| {
        let (i, j, k) = d.ijk(q);
        (f.dp(sp, j, k) > -HEAD_FRONT_MM).then(|| f.dx(sp, i, k).abs())
    };
    let pmin = vox.iter().filter_map(|&(_, q)| posterior(q)).fold(f64::INFINITY, f64::min);
    if !pmin.is_finite() {
        return Err("no posterior voxels".into());
    }
    let mut band = 0usize;
    for &(p, q) in &vox {
        if posterior(q).is_some_and(|dx| dx < pmin + HEAD_BAND_MM) {
            grid[p] |= HEAD;
            band += 1;
        }
    }
    let offs: Vec<isize> = super::morph::neighbour_offsets(true)
        .iter()
        .map(|&(a, b, c)| (c * bj as isize + b) * bi as isize + a)
        .collect();
    // Clusters of the band (26-connected), largest first.
    let mut seen = vec![false; grid.len()];
    let mut clusters: Vec<Vec<usize>> = Vec::new();
    for &(p, _) in &vox {
        if grid[p] & HEAD == 0 || seen[p] {
            continue;
        }
        seen[p] = true;
        let mut c = vec![p];
        let mut n = 0;
        while n < c.len() {
            let x = c[n];
            n += 1;
            for &o in &offs {
                // The margin keeps every neighbour of a piece voxel on the grid.
                let y = (x as isize + o) as usize;
                if grid[y] & HEAD != 0 && !seen[y] {
                    seen[y] = true;
                    c.push(y);
                }
            }
        }
        clusters.push(c);
    }
    clusters.sort_by_key(|c| std::cmp::Reverse(c.len()));
    let big: Vec<&Vec<usize>> = clusters.iter().filter(|c| c.len() as f64 >= HEAD_MIN_FRACTION * band as f64).collect();
    if big.len() != 2 {
        return Err(format!(
            "{} head cluster(s) of at least {HEAD_MIN_FRACTION} of the {band} neck and head voxels (two needed)",
            big.len()
        ));
    }
    // Each cluster's place (mean LPS y, z) and its level along the spine.
    let to_vol = |p: usize| {
        let (i, j, k) = local.ijk(p);
        (i + lo[0] - 1, j + lo[1] - 1, k + lo[2] - 1)
    };
    let place = |c: &[usize]| {
        let (mut y, mut z) = (0.0, 0.0);
        for &p in c {
            let (i, j, k) = to_vol(p);
            let l = f.lps(i as f64, j as f64, k as f64);
            y += l[1];
            z += l[2];
        }
        let n = c.len() as f64;
        (y / n, z / n)
    };
    let (mut a, mut b) = (place(big[0]), place(big[1]));
    let (mut ca, mut cb) = (big[0], big[1]);
    if b.1 > a.1 {
        std::mem::swap(&mut a, &mut b);
        std::mem::swap(&mut ca, &mut cb);
    }
    let apart = curve.s_of(b.0, b.1) - curve.s_of(a.0, a.1);
    if !(HEADS_MIN_SPACINGS * spacing..=HEADS_MAX_SPACINGS * spacing).contains(&apart) {
        return Err(format!(
            "its two head clusters lie {apart:.0} mm apart along the spine ({:.2} rib spacings of {spacing:.0} mm; \
             {HEADS_MIN_SPACINGS}-{HEADS_MAX_SPACINGS} needed)",
            apart / spacing
        ));
    }
    // Geodesic territories: the distance through the piece from each head (Dijkstra over the 26-neighbourhood with
    // each step's length in mm, so that a voxel far out along both ribs goes to the head it is nearer to, not to
    // whichever front a chessboard count reaches first); at equal distances the upper head's.
    const UPPER: u8 = 4;
    const LOWER: u8 = 8;
    let steps: Vec<(isize, f64)> = super::morph::neighbour_offsets(true)
        .iter()
        .map(|&(a, b, c)| {
            let len = ((a as f64 * f.di).powi(2) + (b as f64 * f.dj).powi(2) + (c as f64 * f.dk).powi(2)).sqrt();
            ((c * bj as isize + b) * bi as isize + a, len)
        })
        .collect();
    let mut dist = vec![f64::INFINITY; grid.len()];
    let mut heap = std::collections::BinaryHeap::new();
    for (c, t) in [(ca, UPPER), (cb, LOWER)] {
        for &p in c {
            if dist[p] > 0.0 {
                dist[p] = 0.0;
                heap.push(std::cmp::Reverse((0u64, t, p)));
            }
        }
    }
    while let Some(std::cmp::Reverse((bits, t, x))) = heap.pop() {
        if grid[x] & (UPPER | LOWER) != 0 {
            continue;
        }
        grid[x] |= t;
        let dx = f64::from_bits(bits);
        for &(o, len) in &steps {
            let y = (x as isize + o) as usize;
            let dn = dx + len;
            if grid[y] & IN != 0 && grid[y] & (UPPER | LOWER) == 0 && dn <= dist[y] {
                dist[y] = dn;
                // Non-negative distances order as their bits do.
                heap.push(std::cmp::Reverse((dn.to_bits(), t, y)));
            }
        }
    }
    let (mut nu, mut nl, mut unreached, mut interface) = (0usize, 0usize, 0usize, 0usize);
    let mut lower = Vec::new();
    for &(p, q) in &vox {
        let t = grid[p] & (UPPER | LOWER);
        match t {
            UPPER => nu += 1,
            LOWER => {
                nl += 1;
                lower.push(q as u32);
            }
            _ => {
                unreached += 1;
                continue;
            }
        }
        let other = if t == UPPER { LOWER } else { UPPER };
        if offs.iter().any(|&o| grid[(p as isize + o) as usize] & other != 0) {
            interface += 1;
        }
    }
    if unreached as f64 > MAX_UNREACHED_FRACTION * vox.len() as f64 {
        return Err(format!("{unreached} of its {} voxels are reached from neither head", vox.len()));
    }
    let small = nu.min(nl);
    if (small as f64) < LIKE_SIZE_FRACTION * nu.max(nl) as f64 {
        return Err(format!("the heads' territories are unlike in size ({nu} and {nl} voxels)"));
    }
    if interface as f64 > MAX_INTERFACE_FRACTION * small as f64 {
        return Err(format!(
            "the heads' territories touch over {interface} voxels ({:.0} % of the smaller one): merged along their \
             length, not bridged",
            100.0 * interface as f64 / small as f64
        ));
    }
    Ok(Split { lower, voxels: [nu, nl], interface, head_z: [a.1, b.1], heads_apart_mm: apart })
}

/// The numbering's input and ladder, as the segment stage builds them from the objects' descriptions
/// (`segment::PieceMaker::number`): each side's rib candidates, the pieces (with their side and candidate index) and
/// the ladder.
#[derive(Debug, Clone)]
pub struct Numbered {
    pub all_cands: Vec<Vec<Cand>>,
    pub pieces: Vec<Piece>,
    pub piece_cand: Vec<(usize, usize)>,
    pub lad: Ladder,
}

/// Split the pieces the ladder lists as two ribs ([`Ladder::two_ribs`]) where that is clean: a piece of one object
/// whose [`split_two_heads`] succeeds has its lower territory made a new object; both halves are described again
/// (`describe(objs, only)` for the ids flagged in `only`), must be rib-like ([`rib_like`]), and the ladder is built
/// again (`number`). The split is kept when each half is the main piece of its level and the two levels are
/// consecutive on the piece's side; otherwise the object is put back as it was (and stays unnumbered). Returns what
/// was split, or why not, for the numbering's repairs.
#[allow(clippy::too_many_arguments)]
pub fn repair(
    objs: &mut Objects,
    info: &mut Vec<ObjInfo>,
    state: &mut Numbered,
    f: &Frame,
    sp: &SpineTrace,
    curve: &SpineCurve,
    vox_mm3: f64,
    describe: impl Fn(&Objects, &[bool]) -> Vec<ObjInfo>,
    number: impl Fn(&[ObjInfo]) -> Numbered,
) -> Vec<String> {
    let mut notes = Vec::new();
    let mut tried: Vec<u16> = Vec::new();
    loop {
        // The next flagged piece not tried yet.
        let next = state.lad.two_ribs.iter().copied().find(|&n| {
            let (si, ci) = state.piece_cand[n];
            state.all_cands[si][ci].members.iter().all(|&m| !tried.contains(&info[m].id))
        });
        let Some(n) = next else { break };
        let (si, ci) = state.piece_cand[n];
        let c = &state.all_cands[si][ci];
        let side = state.pieces[n].side;
        tried.extend(c.members.iter().map(|&m| info[m].id));
        if c.members.len() != 1 {
            notes.push(format!(
                "the {} piece standing for two ribs holds {} objects: not split, left unnumbered",
                side.name(),
                c.members.len()
            ));
            continue;
        }
        let m = c.members[0];
        let (id, bbox) = (info[m].id, info[m].bbox_idx);
        let split = match split_two_heads(&objs.obj, id, bbox, f, sp, curve, state.lad.spacing) {
            Ok(s) => s,
            Err(why) => {
                notes.push(format!(
                    "the {} piece standing for two ribs was not split: {why}; left unnumbered",
                    side.name()
                ));
                continue;
            }
        };
        if objs.n + 1 >= SPINE_ID as usize {
            notes.push("no object id left to split a piece standing for two ribs".into());
            break;
        }
        let new_id = (objs.n + 1) as u16;
        objs.n += 1;
        for &q in &split.lower {
            objs.obj[q as usize] = new_id;
        }
        let mut only = vec![false; objs.n + 1];
        only[id as usize] = true;
        only[new_id as usize] = true;
        let fresh = describe(objs, &only);
        let halves: Vec<&ObjInfo> = [id, new_id].iter().filter_map(|&i| fresh.iter().find(|o| o.id == i)).collect();
        let ribs = halves.len() == 2 && halves.iter().all(|o| rib_like(o, vox_mm3) && o.side == side);
        let kept = if ribs {
            let mut info2 = info.clone();
            info2[m] = ObjInfo { kind: Kind::Rib, ..halves[0].clone() };
            info2.push(ObjInfo { kind: Kind::Rib, ..halves[1].clone() });
            let st = number(&info2);
            // Each half the sole member of a main piece, at consecutive levels.
            let level_of = |obj_index: usize| {
                (0..st.pieces.len()).find_map(|p| {
                    let (a, b) = st.piece_cand[p];
                    let cand = &st.all_cands[a][b];
                    match st.lad.roles[p] {
                        Role::Main(k) if cand.members == [obj_index] => Some(k),
                        _ => None,
                    }
                })
            };
            match (level_of(m), level_of(info2.len() - 1)) {
                (Some(a), Some(b)) if b == a + 1 => Some((info2, st, a)),
                (a, b) => {
                    notes.push(format!(
                        "the {} piece standing for two ribs was split by its two heads, but the halves did not take two \
                         consecutive levels (levels {:?} and {:?}): put back, left unnumbered",
                        side.name(),
                        a.map(|k| k + 1),
                        b.map(|k| k + 1)
                    ));
                    None
                }
            }
        } else {
            notes.push(format!(
                "the {} piece standing for two ribs was split by its two heads, but the halves are not both rib-shaped: \
                 put back, left unnumbered",
                side.name()
            ));
            None
        };
        match kept {
            Some((info2, st, k)) => {
                *info = info2;
                *state = st;
                notes.push(format!(
                    "a {} rib piece with two heads {:.0} mm apart along the spine (z {:.0} and {:.0} mm) stood for two \
                     ribs (fused?): split into them by the heads' territories through it ({} and {} voxels, touching \
                     over {}), now levels {} and {}",
                    side.name(),
                    split.heads_apart_mm,
                    split.head_z[0],
                    split.head_z[1],
                    split.voxels[0],
                    split.voxels[1],
                    split.interface,
                    k + 1,
                    k + 2
                ));
            }
            None => {
                for &q in &split.lower {
                    objs.obj[q as usize] = id;
                }
                objs.n -= 1;
            }
        }
    }
    notes
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Geometry;
    use std::ops::Range;

    /// A 1 mm grid with the spine at column 10, its vertebral front at row 10, and two straight "ribs" along +i at
    /// heights z = 20 and 40 mm, 4 x 4 voxels thick, from 10 to 65 mm from the midline.
    fn two_ribs() -> (Vec<u16>, Frame, SpineTrace, SpineCurve) {
        let d = Dims { ni: 80, nj: 40, nk: 60 };
        let geom = Geometry {
            dims: [d.ni, d.nj, d.nk],
            spacing: [1.0; 3],
            origin: [0.0; 3],
            axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        };
        let f = Frame { d, di: 1.0, dj: 1.0, dk: 1.0, sx: 1.0, sy: 1.0, geom };
        let sp = SpineTrace { xs: vec![10.0; d.nk], ya: vec![10.0; d.nk], found: vec![true; d.nk] };
        let mut obj = vec![0u16; d.len()];
        for k0 in [20, 40] {
            fill(&mut obj, d, 20..76, 15..19, k0..k0 + 4);
        }
        (obj, f, sp, SpineCurve::vertical(60.0, 0.0))
    }

    /// Sets the box `is` x `js` x `ks` of `obj` to object 7.
    fn fill(obj: &mut [u16], d: Dims, is: Range<usize>, js: Range<usize>, ks: Range<usize>) {
        for k in ks {
            for j in js.clone() {
                for i in is.clone() {
                    obj[d.idx(i, j, k)] = 7;
                }
            }
        }
    }

    fn bbox(obj: &[u16], d: Dims) -> [[usize; 3]; 2] {
        let mut b = [[usize::MAX; 3], [0; 3]];
        for (q, &o) in obj.iter().enumerate() {
            if o == 7 {
                let (i, j, k) = d.ijk(q);
                for (a, v) in [i, j, k].into_iter().enumerate() {
                    b[0][a] = b[0][a].min(v);
                    b[1][a] = b[1][a].max(v);
                }
            }
        }
        b
    }

    #[test]
    fn two_ribs_joined_by_a_bridge_are_split_at_the_bridge() {
        let (mut obj, f, sp, curve) = two_ribs();
        let d = f.d;
        // A bridge 4 x 4 voxels thick from one rib down to the other, 50-53 mm from the midline.
        fill(&mut obj, d, 60..64, 15..19, 24..40);
        let s = split_two_heads(&obj, 7, bbox(&obj, d), &f, &sp, &curve, 20.0).unwrap();
        assert!((s.heads_apart_mm - 20.0).abs() < 0.5, "{s:?}");
        assert!(s.head_z[0] > s.head_z[1]);
        // The lower territory: the lower rib and the lower half of the bridge, nothing of the upper rib.
        for &q in &s.lower {
            let (_, _, k) = d.ijk(q as usize);
            assert!(k < 32, "voxel at k {k} given to the lower rib");
        }
        assert_eq!(s.voxels[0] + s.voxels[1], obj.iter().filter(|&&o| o == 7).count());
        assert!(s.interface > 0 && s.interface <= 40, "{s:?}");
    }

    #[test]
    fn ribs_merged_along_their_length_or_with_one_head_are_not_split() {
        // Merged along the whole shaft beyond the necks (thick slices blurring the gap): the territories touch over
        // the shaft's length.
        let (mut obj, f, sp, curve) = two_ribs();
        let d = f.d;
        fill(&mut obj, d, 40..76, 15..19, 24..40);
        let e = split_two_heads(&obj, 7, bbox(&obj, d), &f, &sp, &curve, 20.0).unwrap_err();
        assert!(e.contains("touch over"), "{e}");
        // Fused at the heads too: one head cluster.
        let (mut obj, f, sp, curve) = two_ribs();
        fill(&mut obj, d, 20..30, 15..19, 24..40);
        let e = split_two_heads(&obj, 7, bbox(&obj, d), &f, &sp, &curve, 20.0).unwrap_err();
        assert!(e.contains("head cluster"), "{e}");
        // Heads too far apart for consecutive ribs.
        let (obj, f, sp, curve) = two_ribs();
        let e = split_two_heads(&obj, 7, bbox(&obj, d), &f, &sp, &curve, 10.0).unwrap_err();
        assert!(e.contains("rib spacings"), "{e}");
    }
}
