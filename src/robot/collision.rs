//! Arm collision geometry (capsules and spheres outside the body) and distances (Azimian eqs. 8-9).
//!
//! The fast path uses the exact closed-form segment-segment distance (Ericson, *Real-Time Collision Detection*,
//! 5.1.9) minus the radii; it is signed (negative = overlap depth along the closest-point line) and continuous, which
//! an optimiser can use. The `*_parry` functions compute the same quantities with parry3d's general queries
//! (unsigned: 0 when shapes overlap) and exist to cross-check the fast path. The distance from an arm to a fixed
//! point set (the skin's vertices, in the plan's verification) goes through a [`PointCloud`], whose chunks that
//! cannot hold a nearer point are skipped: the brute force's value, faster.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d_f64::query;
use parry3d_f64::shape::{Ball, Capsule, TriMesh};

use super::dh::{JointVector, Pose};
use super::model::{CollisionFrame, RobotModel, MAX_CAPSULES, MAX_SPHERES};

/// A capsule in world coordinates, mm.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldCapsule {
    pub a: Point3<f64>,
    pub b: Point3<f64>,
    pub radius: f64,
}

/// A sphere in world coordinates, mm.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldSphere {
    pub center: Point3<f64>,
    pub radius: f64,
}

/// An arm's primitives placed in the world for one configuration (fixed capacity, no heap).
#[derive(Clone, Copy, Debug)]
pub struct PosedGeometry {
    pub capsules: [WorldCapsule; MAX_CAPSULES],
    pub n_capsules: usize,
    pub spheres: [WorldSphere; MAX_SPHERES],
    pub n_spheres: usize,
}

impl Default for PosedGeometry {
    fn default() -> Self {
        let c = WorldCapsule { a: Point3::origin(), b: Point3::origin(), radius: 0.0 };
        let s = WorldSphere { center: Point3::origin(), radius: 0.0 };
        PosedGeometry { capsules: [c; MAX_CAPSULES], n_capsules: 0, spheres: [s; MAX_SPHERES], n_spheres: 0 }
    }
}

impl PosedGeometry {
    /// Places `model`'s collision primitives for joint values `q`, with the port (RCM) frame at `port` in the world.
    pub fn pose(model: &RobotModel, port: &Pose, q: &JointVector) -> Self {
        let mut g = PosedGeometry::default();
        g.update(model, port, q);
        g
    }

    /// In-place version of [`Self::pose`].
    #[inline]
    pub fn update(&mut self, model: &RobotModel, port: &Pose, q: &JointVector) {
        let frames = model.collision_frames(q);
        let idx = |f: CollisionFrame| match f {
            CollisionFrame::Rcm => 0,
            CollisionFrame::Yaw => 1,
            CollisionFrame::Shaft => 2,
            CollisionFrame::Instrument => 3,
        };
        let depth = model.collision_frame_depth(CollisionFrame::Instrument, q);
        let rw = port.rotation.matrix();
        let tw = port.translation.vector;
        let place = |f: CollisionFrame, p: &[f64; 3]| -> Point3<f64> {
            let dz = if f == CollisionFrame::Instrument { depth } else { 0.0 };
            let local = frames[idx(f)] * Vector3::new(p[0], p[1], p[2] + dz);
            Point3::from(rw * local + tw)
        };
        let c = &model.collision;
        self.n_capsules = c.capsules.len().min(MAX_CAPSULES);
        for (i, cap) in c.capsules.iter().take(MAX_CAPSULES).enumerate() {
            self.capsules[i] =
                WorldCapsule { a: place(cap.frame, &cap.a_mm), b: place(cap.frame, &cap.b_mm), radius: cap.radius_mm };
        }
        self.n_spheres = c.spheres.len().min(MAX_SPHERES);
        for (i, s) in c.spheres.iter().take(MAX_SPHERES).enumerate() {
            self.spheres[i] = WorldSphere { center: place(s.frame, &s.center_mm), radius: s.radius_mm };
        }
    }

    pub fn capsules(&self) -> &[WorldCapsule] {
        &self.capsules[..self.n_capsules]
    }

    pub fn spheres(&self) -> &[WorldSphere] {
        &self.spheres[..self.n_spheres]
    }
}

/// Exact squared distance between segments `p1-q1` and `p2-q2`, with the closest-point parameters `(s, t)`.
#[inline]
pub fn segment_segment_sq(p1: &Point3<f64>, q1: &Point3<f64>, p2: &Point3<f64>, q2: &Point3<f64>) -> (f64, f64, f64) {
    const EPS: f64 = 1e-18;
    let d1 = q1 - p1;
    let d2 = q2 - p2;
    let r = p1 - p2;
    let a = d1.dot(&d1);
    let e = d2.dot(&d2);
    let f = d2.dot(&r);
    let (s, t);
    if a <= EPS && e <= EPS {
        return (r.dot(&r), 0.0, 0.0);
    }
    if a <= EPS {
        s = 0.0;
        t = (f / e).clamp(0.0, 1.0);
    } else {
        let c = d1.dot(&r);
        if e <= EPS {
            t = 0.0;
            s = (-c / a).clamp(0.0, 1.0);
        } else {
            let b = d1.dot(&d2);
            let denom = a * e - b * b;
            let mut s0 = if denom > EPS * a * e { ((b * f - c * e) / denom).clamp(0.0, 1.0) } else { 0.0 };
            let mut t0 = (b * s0 + f) / e;
            if t0 < 0.0 {
                t0 = 0.0;
                s0 = (-c / a).clamp(0.0, 1.0);
            } else if t0 > 1.0 {
                t0 = 1.0;
                s0 = ((b - c) / a).clamp(0.0, 1.0);
            }
            s = s0;
            t = t0;
        }
    }
    let c1 = p1 + d1 * s;
    let c2 = p2 + d2 * t;
    ((c1 - c2).norm_squared(), s, t)
}

/// Distance from a point to a segment.
#[inline]
pub fn point_segment_distance(x: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>) -> f64 {
    let d = b - a;
    let l2 = d.norm_squared();
    let t = if l2 > 0.0 { ((x - a).dot(&d) / l2).clamp(0.0, 1.0) } else { 0.0 };
    (x - (a + d * t)).norm()
}

/// Signed capsule-capsule distance (negative when overlapping).
#[inline]
pub fn capsule_capsule(a: &WorldCapsule, b: &WorldCapsule) -> f64 {
    segment_segment_sq(&a.a, &a.b, &b.a, &b.b).0.sqrt() - a.radius - b.radius
}

/// Signed capsule-sphere distance.
#[inline]
pub fn capsule_sphere(a: &WorldCapsule, s: &WorldSphere) -> f64 {
    point_segment_distance(&s.center, &a.a, &a.b) - a.radius - s.radius
}

/// Signed sphere-sphere distance.
#[inline]
pub fn sphere_sphere(a: &WorldSphere, b: &WorldSphere) -> f64 {
    (a.center - b.center).norm() - a.radius - b.radius
}

/// Eq. 8: minimum signed distance between two arms' primitive sets, mm (`+inf` if either set is empty).
#[inline]
pub fn min_distance(x: &PosedGeometry, y: &PosedGeometry) -> f64 {
    let mut d = f64::INFINITY;
    for_each_pair_distance(x, y, |v| d = d.min(v));
    d
}

/// Calls `f` with the distance of every primitive pair between two arms (capsule-capsule, capsule-sphere,
/// sphere-sphere).
#[inline]
fn for_each_pair_distance(x: &PosedGeometry, y: &PosedGeometry, mut f: impl FnMut(f64)) {
    for a in x.capsules() {
        for b in y.capsules() {
            f(capsule_capsule(a, b));
        }
        for s in y.spheres() {
            f(capsule_sphere(a, s));
        }
    }
    for s in x.spheres() {
        for b in y.capsules() {
            f(capsule_sphere(b, s));
        }
        for t in y.spheres() {
            f(sphere_sphere(s, t));
        }
    }
}

/// Smooth minimum distance between two arms: `-tau ln sum_ij exp(-d_ij / tau)` over every primitive pair, and the
/// hard minimum. The smooth value is at most the hard one and at least `hard - tau ln(pairs)`; unlike the hard minimum
/// it does not kink where the closest pair changes, which an optimiser with finite-difference gradients needs.
pub fn soft_min_distance(x: &PosedGeometry, y: &PosedGeometry, tau: f64) -> (f64, f64) {
    let mut ds = [0.0f64; (MAX_CAPSULES + MAX_SPHERES) * (MAX_CAPSULES + MAX_SPHERES)];
    let mut n = 0;
    for_each_pair_distance(x, y, |v| {
        ds[n] = v;
        n += 1;
    });
    let ds = &ds[..n];
    let hard = ds.iter().copied().fold(f64::INFINITY, f64::min);
    if !hard.is_finite() {
        return (hard, hard);
    }
    // Summed in order. Once the sum is at least 1 (every term is at most 1, the hard minimum's is 1), a term below
    // 2^-53 changes no bit of it, so its exp is skipped: the same value as summing every term.
    let mut sum = 0.0;
    for d in ds {
        let z = -(d - hard) / tau;
        if sum < 1.0 || z > NEGLIGIBLE_EXPONENT || z.is_nan() {
            sum += z.exp();
        }
    }
    (hard - tau * sum.ln(), hard)
}

/// An exponent below which `exp` is under 2^-53 (exp(-37) = 8.5e-17 < 1.1e-16): such a term added to a sum of at
/// least 1 rounds away, so [`soft_min_distance`] and the planner's smooth maximum (`plan::cabg::SmoothMax`) skip
/// its exp.
pub const NEGLIGIBLE_EXPONENT: f64 = -37.0;

/// Eq. 9: clearance `C = inf_k d_min(k)` over per-target minimum distances.
pub fn clearance(dmins: &[f64]) -> f64 {
    dmins.iter().copied().fold(f64::INFINITY, f64::min)
}

fn parry_capsule(c: &WorldCapsule) -> (Isometry3<f64>, Capsule) {
    (Isometry3::identity(), Capsule::new(c.a, c.b, c.radius))
}

fn parry_ball(s: &WorldSphere) -> (Isometry3<f64>, Ball) {
    (Isometry3::from_parts(Translation3::from(s.center.coords), UnitQuaternion::identity()), Ball::new(s.radius))
}

/// [`min_distance`] through parry3d (unsigned: 0 on overlap). For cross-checks.
pub fn min_distance_parry(x: &PosedGeometry, y: &PosedGeometry) -> f64 {
    let mut d = f64::INFINITY;
    let mut upd = |v: Result<f64, _>| {
        if let Ok(v) = v {
            d = f64::min(d, v);
        }
    };
    for a in x.capsules() {
        let (pa, ga) = parry_capsule(a);
        for b in y.capsules() {
            let (pb, gb) = parry_capsule(b);
            upd(query::distance(&pa, &ga, &pb, &gb));
        }
        for s in y.spheres() {
            let (pb, gb) = parry_ball(s);
            upd(query::distance(&pa, &ga, &pb, &gb));
        }
    }
    for s in x.spheres() {
        let (pa, ga) = parry_ball(s);
        for b in y.capsules() {
            let (pb, gb) = parry_capsule(b);
            upd(query::distance(&pa, &ga, &pb, &gb));
        }
        for t in y.spheres() {
            let (pb, gb) = parry_ball(t);
            upd(query::distance(&pa, &ga, &pb, &gb));
        }
    }
    d
}

/// Minimum signed distance from an arm's primitives to a set of body-surface points (e.g. skin vertices), mm.
/// Brute force over the points; negative when a point lies inside a primitive. [`distance_to_cloud`] gives the
/// same value faster.
pub fn distance_to_points(g: &PosedGeometry, points: &[Point3<f64>]) -> f64 {
    let mut d = f64::INFINITY;
    for p in points {
        for c in g.capsules() {
            d = d.min(point_segment_distance(p, &c.a, &c.b) - c.radius);
        }
        for s in g.spheres() {
            d = d.min((p - s.center).norm() - s.radius);
        }
    }
    d
}

/// Points of a [`PointCloud`] chunk: consecutive points (a skin ring's vertices lie next to each other).
const CLOUD_CHUNK: usize = 32;
/// What a chunk's lower bound must exceed the best distance so far by to be skipped, mm: far above the rounding of
/// either computation (about 1e-13 mm at body coordinates), so a skipped chunk cannot hold the minimum.
const CLOUD_SLACK_MM: f64 = 1e-6;

/// A fixed point set (e.g. the skin's vertices) in chunks of consecutive points with their bounding boxes, for
/// [`distance_to_cloud`].
#[derive(Debug, Clone, Default)]
pub struct PointCloud {
    points: Vec<Point3<f64>>,
    /// Per chunk: its first point, its end, and its bounding box (lower and upper corner).
    chunks: Vec<(usize, usize, [f64; 3], [f64; 3])>,
}

impl PointCloud {
    pub fn new(points: Vec<Point3<f64>>) -> Self {
        let chunks = (0..points.len())
            .step_by(CLOUD_CHUNK)
            .map(|i0| {
                let i1 = (i0 + CLOUD_CHUNK).min(points.len());
                let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
                for p in &points[i0..i1] {
                    for a in 0..3 {
                        lo[a] = lo[a].min(p[a]);
                        hi[a] = hi[a].max(p[a]);
                    }
                }
                (i0, i1, lo, hi)
            })
            .collect();
        PointCloud { points, chunks }
    }

    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Distance between two axis-aligned boxes (0 when they overlap): at most the distance between any point of one
/// and any point of the other.
fn box_gap(lo_a: &[f64; 3], hi_a: &[f64; 3], lo_b: &[f64; 3], hi_b: &[f64; 3]) -> f64 {
    (0..3).map(|k| (lo_b[k] - hi_a[k]).max(lo_a[k] - hi_b[k]).max(0.0).powi(2)).sum::<f64>().sqrt()
}

/// [`distance_to_points`] over `cloud`, exactly the same value: each point's distance is computed by the same
/// expression, but chunks whose bounding box lies further from a primitive's box (less its radius) than the best
/// distance so far are skipped, nearest chunks first. A point in a skipped chunk is at least that far, so the
/// minimum is unchanged.
pub fn distance_to_cloud(g: &PosedGeometry, cloud: &PointCloud) -> f64 {
    // The primitives' boxes: (lower corner, upper corner, radius); capsules first, then spheres.
    let mut prims = [([0.0; 3], [0.0; 3], 0.0); MAX_CAPSULES + MAX_SPHERES];
    let mut n = 0;
    for c in g.capsules() {
        prims[n] = ([0, 1, 2].map(|k| c.a[k].min(c.b[k])), [0, 1, 2].map(|k| c.a[k].max(c.b[k])), c.radius);
        n += 1;
    }
    let n_caps = n;
    for s in g.spheres() {
        prims[n] = (s.center.coords.into(), s.center.coords.into(), s.radius);
        n += 1;
    }
    let prims = &prims[..n];
    let bound = |ch: &(usize, usize, [f64; 3], [f64; 3]), p: &([f64; 3], [f64; 3], f64)| {
        box_gap(&p.0, &p.1, &ch.2, &ch.3) - p.2
    };
    let mut order: Vec<(f64, usize)> = cloud
        .chunks
        .iter()
        .enumerate()
        .map(|(i, ch)| (prims.iter().map(|p| bound(ch, p)).fold(f64::INFINITY, f64::min), i))
        .collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut d = f64::INFINITY;
    for (lb, i) in order {
        if lb >= d + CLOUD_SLACK_MM {
            // Sorted: every later chunk is at least as far.
            break;
        }
        let ch = &cloud.chunks[i];
        let pts = &cloud.points[ch.0..ch.1];
        for (c, prim) in g.capsules().iter().zip(prims) {
            if bound(ch, prim) >= d + CLOUD_SLACK_MM {
                continue;
            }
            for p in pts {
                d = d.min(point_segment_distance(p, &c.a, &c.b) - c.radius);
            }
        }
        for (s, prim) in g.spheres().iter().zip(&prims[n_caps..]) {
            if bound(ch, prim) >= d + CLOUD_SLACK_MM {
                continue;
            }
            for p in pts {
                d = d.min((p - s.center).norm() - s.radius);
            }
        }
    }
    d
}

/// Minimum distance from an arm's primitives to a triangulated body surface (parry3d; 0 on contact/penetration).
pub fn distance_to_mesh(g: &PosedGeometry, mesh: &TriMesh) -> f64 {
    let id = Isometry3::identity();
    let mut d = f64::INFINITY;
    for c in g.capsules() {
        let (pc, gc) = parry_capsule(c);
        if let Ok(v) = query::distance(&pc, &gc, &id, mesh) {
            d = d.min(v);
        }
    }
    for s in g.spheres() {
        let (ps, gs) = parry_ball(s);
        if let Ok(v) = query::distance(&ps, &gs, &id, mesh) {
            d = d.min(v);
        }
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Skipping the negligible terms' exp gives the full sum's value bit for bit: random arms (spheres, so that every
    /// pair distance is set directly), distances spread from overlapping to hundreds of taus away, the hard minimum
    /// anywhere in the order.
    #[test]
    fn soft_min_distance_skips_no_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut skipped = 0;
        for _ in 0..2000 {
            let mut g = [PosedGeometry::default(), PosedGeometry::default()];
            for (a, g) in g.iter_mut().enumerate() {
                g.n_spheres = MAX_SPHERES;
                g.n_capsules = rng.random_range(0..=MAX_CAPSULES);
                let spread = if rng.random_bool(0.5) { 5.0 } else { 200.0 };
                for s in g.spheres.iter_mut() {
                    let c = [0, 1, 2].map(|_| rng.random_range(-spread..spread));
                    *s = WorldSphere { center: Point3::new(c[0] + 50.0 * a as f64, c[1], c[2]), radius: 3.0 };
                }
                for c in g.capsules.iter_mut() {
                    let p = [0; 6].map(|_| rng.random_range(-spread..spread));
                    c.a = Point3::new(p[0], p[1], p[2]);
                    c.b = Point3::new(p[3], p[4], p[5]);
                    c.radius = 2.0;
                }
            }
            let tau = if rng.random_bool(0.5) { 0.5 } else { 0.05 };
            let (soft, hard) = soft_min_distance(&g[0], &g[1], tau);
            let mut ds = Vec::new();
            for_each_pair_distance(&g[0], &g[1], |v| ds.push(v));
            let full: f64 = ds.iter().map(|d| (-(d - hard) / tau).exp()).sum();
            skipped += ds.iter().filter(|d| -(*d - hard) / tau < NEGLIGIBLE_EXPONENT).count();
            assert_eq!(soft.to_bits(), (hard - tau * full.ln()).to_bits(), "tau {tau}, distances {ds:?}");
        }
        assert!(skipped > 10_000, "only {skipped} negligible terms: the test does not exercise the skip");
    }

    #[test]
    fn crossing_segments() {
        let (d2, s, t) = segment_segment_sq(
            &Point3::new(-1.0, 0.0, 0.0),
            &Point3::new(1.0, 0.0, 0.0),
            &Point3::new(0.0, -1.0, 2.0),
            &Point3::new(0.0, 1.0, 2.0),
        );
        assert!((d2 - 4.0).abs() < 1e-12 && (s - 0.5).abs() < 1e-12 && (t - 0.5).abs() < 1e-12);
    }

    #[test]
    fn parallel_and_degenerate_segments() {
        let (d2, _, _) = segment_segment_sq(
            &Point3::new(0.0, 0.0, 0.0),
            &Point3::new(1.0, 0.0, 0.0),
            &Point3::new(2.0, 1.0, 0.0),
            &Point3::new(3.0, 1.0, 0.0),
        );
        assert!((d2 - 2.0).abs() < 1e-12);
        let (d2, _, _) = segment_segment_sq(
            &Point3::new(0.0, 0.0, 0.0),
            &Point3::new(0.0, 0.0, 0.0),
            &Point3::new(3.0, 4.0, -1.0),
            &Point3::new(3.0, 4.0, 1.0),
        );
        assert!((d2 - 25.0).abs() < 1e-12);
    }
}
