//! Integration tests of the robot module against the shipped robot files in `pipelines/robots/`.

use std::f64::consts::{FRAC_PI_2, PI};
use std::path::PathBuf;

use nalgebra::{DMatrix, Matrix3, Point3, Rotation3, SMatrix, Translation3, Unit, UnitQuaternion, Vector3};
use portplan::robot::collision::{
    capsule_capsule, capsule_sphere, clearance, distance_to_cloud, distance_to_mesh, distance_to_points, min_distance,
    min_distance_parry, soft_min_distance, PointCloud, PosedGeometry, WorldCapsule, WorldSphere,
};
use portplan::robot::dh::{Chain, Jacobian, JointVector, Pose};
use portplan::robot::ik::{self, IkError, IkTarget};
use portplan::robot::indices::{self, kappa_fp_fo, kappa_fp_fo_reference};
use portplan::robot::model::{CollisionOverride, RobotRef};
use portplan::robot::{
    song_eq1_jacobian, EvalSettings, JointKind, PairEvaluator, PortPose, RobotModel, Target, TargetKind,
};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Everything lives in `mod robot` so that `cargo test robot` selects these tests.
mod robot {
    use super::*;

    fn robots_dir() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("pipelines/robots")
    }

    fn load(name: &str) -> RobotModel {
        RobotModel::from_toml_file(&robots_dir().join(name)).unwrap_or_else(|e| panic!("{e}"))
    }

    const MODELS: [&str; 3] = ["azimian_davinci.toml", "dvrk_psm_lnd.toml", "song_7dof.toml"];

    fn random_q(m: &RobotModel, rng: &mut ChaCha8Rng, shrink: f64) -> JointVector {
        let mut q = JointVector::zeros();
        for (i, j) in m.joints.iter().enumerate() {
            let mid = 0.5 * (j.min + j.max);
            let half = 0.5 * (j.max - j.min) * shrink;
            q[i] = rng.random_range(mid - half..=mid + half);
        }
        q
    }

    /// Rotation vector of a small rotation from its skew part (accurate for tiny angles, unlike an acos-based log).
    fn vee_log(r: &Matrix3<f64>) -> Vector3<f64> {
        let v = Vector3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)]) * 0.5;
        let s = v.norm();
        if s < 1e-300 {
            v
        } else {
            v * (s.asin() / s)
        }
    }

    fn fd_jacobian(chain: &Chain, q: &JointVector, n: usize) -> Jacobian {
        let mut j = Jacobian::zeros();
        for i in 0..n {
            let h = if chain.rows()[i].kind == JointKind::Prismatic { 1e-3 } else { 1e-6 };
            let mut qp = *q;
            let mut qm = *q;
            qp[i] += h;
            qm[i] -= h;
            let tp = chain.tip(&qp);
            let tm = chain.tip(&qm);
            let v = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
            let w = vee_log(&(tp.rotation.matrix() * tm.rotation.matrix().transpose())) / (2.0 * h);
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&w);
        }
        j
    }

    #[test]
    fn all_robot_files_load_with_rcm_at_port_origin() {
        for name in MODELS {
            let m = load(name);
            let tip0 = m.chain().tip(&JointVector::zeros());
            // The RCM is the port-frame origin: yaw and pitch axes pass through it at any configuration.
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            for _ in 0..10 {
                let q = random_q(&m, &mut rng, 1.0);
                for i in 0..3 {
                    let (p, w) = m.chain().axis(&q, i);
                    let off = p.coords - w * w.dot(&p.coords);
                    assert!(off.norm() < 1e-9, "{name}: axis {i} misses the RCM by {}", off.norm());
                }
            }
            // q = 0 is the straight instrument: the tip lies on the home shaft line.
            let t = tip0.translation.vector;
            assert!((t - m.home.shaft * t.dot(&m.home.shaft)).norm() < 1e-9, "{name}");
        }
        let dv = load("dvrk_psm_lnd.toml");
        assert_eq!(dv.dof(), 6);
        // Metres converted to mm.
        assert!((dv.joints[2].max - 240.0).abs() < 1e-9);
        assert!((dv.home.wrist_link_mm - 9.1).abs() < 1e-9 && (dv.home.jaw_mm - 10.2).abs() < 1e-9);
        assert!((dv.home.depth0_mm + 15.6).abs() < 1e-9);
        assert!((dv.characteristic_length_mm - 100.0).abs() < 1e-9);
        let az = load("azimian_davinci.toml");
        assert!(az.home.wrist_link_mm.abs() < 1e-12 && (az.home.jaw_mm - 19.3).abs() < 1e-9);
        let song = load("song_7dof.toml");
        assert_eq!((song.dof(), song.passive.len()), (3, 4));
    }

    #[test]
    fn bad_files_give_errors_naming_file_and_field() {
        let e = RobotModel::from_toml_file(&robots_dir().join("no_such_robot.toml")).unwrap_err().to_string();
        assert!(e.contains("no_such_robot.toml"), "{e}");
        let text = std::fs::read_to_string(robots_dir().join("dvrk_psm_lnd.toml")).unwrap();
        let e =
            RobotModel::from_toml_str(&text.replacen("role = \"outer_pitch\"", "role = \"outer_pich\"", 1), "x.toml")
                .unwrap_err()
                .to_string();
        assert!(e.contains("x.toml") && e.contains("outer_pich"), "{e}");
        // Insertion axis moved 10 mm off the RCM.
        let e =
            RobotModel::from_toml_str(&text.replacen("offset = -0.4318", "offset = -0.4318\na = 0.01", 1), "y.toml")
                .unwrap_err()
                .to_string();
        assert!(e.contains("y.toml") && e.contains("joints[2]") && e.contains("RCM"), "{e}");
        let e = RobotModel::from_toml_str(&text.replacen("min = 0.0", "min = \"zero\"", 1), "z.toml").unwrap_err();
        assert!(e.to_string().contains("z.toml") && e.to_string().contains("min"), "{e}");
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for name in MODELS {
            let m = load(name);
            for _ in 0..50 {
                let q = random_q(&m, &mut rng, 0.95);
                let (_, j) = m.chain().jacobian(&q);
                let fd = fd_jacobian(m.chain(), &q, m.dof());
                let err = (j - fd).abs().max();
                let scale = j.abs().max().max(1.0);
                assert!(err < 1e-6 * scale, "{name}: |J - FD| = {err} at {q:?}");
                assert!(j.columns(m.dof(), 7 - m.dof()).abs().max() == 0.0);
            }
        }
        // Song's whole 7-row table.
        let m = load("song_7dof.toml");
        let full = m.full_chain();
        for _ in 0..50 {
            let mut q = JointVector::zeros();
            for i in 0..4 {
                q[i] = rng.random_range(-1.0..1.0) * if i == 0 { 100.0 } else { 1.0 };
            }
            q[4] = rng.random_range(-1.0..1.0);
            q[5] = rng.random_range(-1.2..1.2);
            q[6] = rng.random_range(10.0..250.0);
            let (_, j) = full.jacobian(&q);
            let fd = fd_jacobian(&full, &q, 7);
            assert!((j - fd).abs().max() < 1e-6 * j.abs().max(), "song full table");
        }
    }

    #[test]
    fn song_eq1_matches_dh_jacobian() {
        let m = load("song_7dof.toml");
        let r = Rotation3::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2).into_inner();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..100 {
            let (t5, t6, d7) = (rng.random_range(-PI..PI), rng.random_range(-PI..PI), rng.random_range(1.0..300.0));
            let q = JointVector::from_column_slice(&[t5, t6, d7, 0.0, 0.0, 0.0, 0.0]);
            let (_, j) = m.chain().jacobian(&q);
            let j3: SMatrix<f64, 6, 3> = j.fixed_columns::<3>(0).into_owned();
            let e1 = song_eq1_jacobian(t5, t6, d7);
            let mut rot = SMatrix::<f64, 6, 3>::zeros();
            rot.fixed_rows_mut::<3>(0).copy_from(&(r * e1.fixed_rows::<3>(0)));
            rot.fixed_rows_mut::<3>(3).copy_from(&(r * e1.fixed_rows::<3>(3)));
            assert!((j3 - rot).abs().max() < 1e-9 * d7.max(1.0), "Table-1 J vs rotated eq. 1 at {t5} {t6} {d7}");
        }
        // The variant the paper's eq. 1 was written for: alpha_4 = +3pi/4, in frame 4 directly.
        let text = std::fs::read_to_string(robots_dir().join("song_7dof.toml")).unwrap();
        let plus = RobotModel::from_toml_str(
            &text.replace("alpha_rad = -2.356194490192345", "alpha_rad = 2.356194490192345"),
            "+",
        )
        .unwrap();
        for _ in 0..50 {
            let (t5, t6, d7) = (rng.random_range(-PI..PI), rng.random_range(-PI..PI), rng.random_range(1.0..300.0));
            let q = JointVector::from_column_slice(&[t5, t6, d7, 0.0, 0.0, 0.0, 0.0]);
            let (_, j) = plus.chain().jacobian(&q);
            let j3: SMatrix<f64, 6, 3> = j.fixed_columns::<3>(0).into_owned();
            assert!((j3 - song_eq1_jacobian(t5, t6, d7)).abs().max() < 1e-9 * d7.max(1.0));
        }
        // Passive chain + port frame reproduce the full table.
        let qp = m.passive_defaults();
        let full = m.full_chain();
        let qa = JointVector::from_column_slice(&[0.3, -0.4, 120.0, 0.0, 0.0, 0.0, 0.0]);
        let mut qf = JointVector::zeros();
        qf.as_mut_slice()[..4].copy_from_slice(&qp);
        qf.as_mut_slice()[4..7].copy_from_slice(&qa.as_slice()[..3]);
        let a = full.tip(&qf);
        let b = m.passive_to_port(&qp) * m.chain().tip(&qa);
        assert!((a.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-9);
        // Eq. 7: the RCM is offset by L4 = d5 sqrt2/2 along +y4 (and d5 sqrt2/2 downwards).
        let rcm = m.rcm_in_active_base_mm;
        let l4 = 435.0; // d5 = 435 sqrt2 (plan::abdominal, "Link lengths")
        assert!((rcm - Vector3::new(0.0, l4, -l4)).norm() < 1e-9, "{rcm:?}");
    }

    #[test]
    fn azimian_table_matches_dvrk_without_wrist_offset() {
        let az = load("azimian_davinci.toml");
        let text = std::fs::read_to_string(robots_dir().join("dvrk_psm_lnd.toml")).unwrap();
        let dv0 = RobotModel::from_toml_str(
            &text.replace("a = 0.0091", "a = 0.0").replace("d = 0.0102", "d = 0.0193"),
            "dv0",
        )
        .unwrap();
        let dv = load("dvrk_psm_lnd.toml");
        let r0 = Rotation3::from_axis_angle(&Vector3::x_axis(), -FRAC_PI_2);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..200 {
            let q = random_q(&dv, &mut rng, 1.0);
            let mut qa = q;
            qa[0] = -q[0];
            qa[2] = q[2] - 15.6;
            let ta = az.chain().tip(&qa);
            let td = dv0.chain().tip(&q);
            let pa = r0 * ta.translation.vector;
            let aa = r0 * ta.rotation.matrix().column(az.approach_axis).into_owned();
            assert!((pa - td.translation.vector).norm() < 1e-9);
            assert!((aa - td.rotation.matrix().column(dv0.approach_axis)).norm() < 1e-12);
            // With the real 9.1 mm offset the shaft and wrist-pitch axis still coincide.
            let (p5a, w5a) = az.chain().axis(&qa, 4);
            let (p5d, w5d) = dv.chain().axis(&q, 4);
            assert!((r0 * p5a.coords - p5d.coords).norm() < 1e-9);
            assert!((r0 * w5a).cross(&w5d).norm() < 1e-12);
            // ... and the real tip is within the wrist offset of the simplified one.
            let d = (dv.chain().tip(&q).translation.vector - td.translation.vector).norm();
            assert!(d <= 2.0 * 9.1 + 1e-9);
        }
        // Limits agree after the mapping.
        assert!((az.joints[2].min - (dv.joints[2].min - 15.6)).abs() < 1e-9);
    }

    #[test]
    fn kappas_at_least_three_and_frame_invariant() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for name in MODELS {
            let m = load(name);
            for _ in 0..100 {
                let q = random_q(&m, &mut rng, 0.9);
                let (_, j) = m.chain().jacobian(&q);
                let (kfp, kfo) = kappa_fp_fo(&j, m.dof());
                let dj = DMatrix::from_column_slice(6, m.dof(), &j.as_slice()[..6 * m.dof()]);
                let (rfp, rfo) = kappa_fp_fo_reference(&dj);
                if m.dof() == 6 {
                    assert!(kfp >= 3.0 - 1e-9 && kfo >= 3.0 - 1e-9, "{name}: {kfp} {kfo}");
                    assert!((kfp - rfp).abs() < 1e-6 * rfp && (kfo - rfo).abs() < 1e-6 * rfo, "{name}: fast vs ref");
                } else {
                    // 3 active joints: Jfp has rank < 3, the index is infinite (no fixed-position rotation).
                    assert!(kfp.is_infinite() && rfp.is_infinite(), "{name}: {kfp} {rfp} at {q:?}");
                }
                // Change of base frame: rotate the whole port frame.
                let rot = Rotation3::from_scaled_axis(Vector3::new(
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                ));
                let mut c2 = *m.chain();
                c2.base = Pose::from_parts(Translation3::new(10.0, -40.0, 3.0), rot) * c2.base;
                let (_, j2) = c2.jacobian(&q);
                let (k2fp, k2fo) = kappa_fp_fo(&j2, m.dof());
                if kfp.is_finite() {
                    assert!((k2fp - kfp).abs() < 1e-7 * kfp && (k2fo - kfo).abs() < 1e-7 * kfo);
                }
            }
        }
    }

    fn isotropic_pair(rng: &mut ChaCha8Rng) -> Jacobian {
        // Jv = [I 0] Q, Jw = [0 I] Q with Q an orthogonal 6x6 (via QR of a random matrix): both restricted Jacobians are
        // isometries of a 3-space, so both kappas are exactly 3.
        let a = DMatrix::<f64>::from_fn(6, 6, |_, _| rng.random_range(-1.0..1.0));
        let q = a.qr().q();
        let mut j = Jacobian::zeros();
        for r in 0..6 {
            for c in 0..6 {
                j[(r, c)] = q[(r, c)];
            }
        }
        j
    }

    #[test]
    fn kappa_equals_three_only_when_isotropic() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..20 {
            let j = isotropic_pair(&mut rng);
            let (a, b) = kappa_fp_fo(&j, 6);
            assert!((a - 3.0).abs() < 1e-9 && (b - 3.0).abs() < 1e-9, "{a} {b}");
            // Stretch one angular direction: Jfp's singular values become unequal, kfp > 3.
            let mut j2 = j;
            for c in 0..6 {
                j2[(3, c)] *= 1.5;
            }
            let (a2, _) = kappa_fp_fo(&j2, 6);
            assert!(a2 > 3.0 + 1e-3, "{a2}");
        }
    }

    proptest! {
        #![proptest_config(Config { cases: 200, rng_seed: RngSeed::Fixed(42), failure_persistence: None, ..Config::default() })]

        #[test]
        fn prop_kappa_bound_and_reference(vals in proptest::collection::vec(-1.0f64..1.0, 36)) {
            let mut j = Jacobian::zeros();
            for r in 0..6 { for c in 0..6 { j[(r, c)] = vals[r * 6 + c]; } }
            let (a, b) = kappa_fp_fo(&j, 6);
            let (ra, rb) = kappa_fp_fo_reference(&DMatrix::from_iterator(6, 6, (0..36).map(|k| j[(k % 6, k / 6)])));
            if ra.is_finite() && ra < 1e6 { prop_assert!((a - ra).abs() < 1e-6 * ra); }
            if rb.is_finite() && rb < 1e6 { prop_assert!((b - rb).abs() < 1e-6 * rb); }
            prop_assert!(a >= 3.0 - 1e-9 && b >= 3.0 - 1e-9);
        }

        #[test]
        fn prop_segment_distance_matches_parry(c in proptest::collection::vec(-100.0f64..100.0, 12)) {
            let p = |i: usize| Point3::new(c[i], c[i + 1], c[i + 2]);
            let (d2, s, t) = portplan::robot::collision::segment_segment_sq(&p(0), &p(3), &p(6), &p(9));
            let seg1 = parry3d_f64::shape::Segment::new(p(0), p(3));
            let seg2 = parry3d_f64::shape::Segment::new(p(6), p(9));
            let pd = parry3d_f64::query::details::distance_segment_segment(&nalgebra::Isometry3::identity(), &seg1, &seg2);
            prop_assert!((d2.sqrt() - pd).abs() < 1e-9, "{} vs parry {}", d2.sqrt(), pd);
            prop_assert!((0.0..=1.0).contains(&s) && (0.0..=1.0).contains(&t));
        }

        #[test]
        fn prop_ik_round_trip_dvrk(u in proptest::collection::vec(0.01f64..0.99, 6)) {
            let m = load("dvrk_psm_lnd.toml");
            let mut q = JointVector::zeros();
            for (i, j) in m.joints.iter().enumerate() {
                q[i] = j.min + u[i] * (j.max - j.min);
            }
            let t = m.chain().tip(&q);
            let p = Point3::from(t.translation.vector);
            let a = t.rotation.matrix().column(2).into_owned();
            match ik::solve_unchecked(&m, &IkTarget { position: p, approach: Some(a) }) {
                Ok(sol) => {
                    let t2 = m.chain().tip(&sol.q);
                    prop_assert!((t2.translation.vector - p.coords).norm() < 1e-6);
                    prop_assert!((t2.rotation.matrix().column(2) - a).norm() < 1e-9);
                }
                Err(IkError::TooClose { .. }) => {}
                Err(e) => prop_assert!(false, "{e}"),
            }
        }

        #[test]
        fn prop_tcv_scale_invariant(s in proptest::collection::vec(0.1f64..10.0, 6), k in 0.01f64..100.0) {
            let t1 = indices::tcv_from_singular_values(&s);
            let scaled: Vec<f64> = s.iter().map(|x| x * k).collect();
            let t2 = indices::tcv_from_singular_values(&scaled);
            prop_assert!((t1 - t2).abs() <= 1e-9 * t1.abs().max(1.0));
            prop_assert!(t1 > 0.0);
        }
    }

    #[test]
    fn tcv_of_normalised_song_jacobian() {
        let m = load("song_7dof.toml");
        let q = JointVector::from_column_slice(&[0.2, 0.5, 150.0, 0.0, 0.0, 0.0, 0.0]);
        let (_, j) = m.chain().jacobian(&q);
        let kinds: Vec<JointKind> = m.joints.iter().map(|j| j.kind).collect();
        let jn = indices::normalised_jacobian(&j, &kinds, m.characteristic_length_mm);
        // Independent: singular values of J^T J of the hand-normalised 6x3 matrix.
        let l = m.characteristic_length_mm;
        let mut h = DMatrix::<f64>::zeros(6, 3);
        for r in 0..6 {
            for c in 0..3 {
                let rs = if r < 3 { 1.0 / l } else { 1.0 };
                let cs = if c == 2 { l } else { 1.0 };
                h[(r, c)] = j[(r, c)] * rs * cs;
            }
        }
        let ev = (h.transpose() * &h).symmetric_eigen().eigenvalues;
        let sv: Vec<f64> = ev.iter().map(|e| e.max(0.0).sqrt()).collect();
        let want = indices::tcv_from_singular_values(&sv);
        let got = indices::tcv(&jn);
        assert!((got - want).abs() < 1e-9 * want, "{got} {want}");
        // Dimensionless: a different length changes it (so the choice matters and is explicit).
        let jn2 = indices::normalised_jacobian(&j, &kinds, 10.0 * l);
        assert!((indices::tcv(&jn2) - got).abs() > 1e-6);
        assert!((indices::gdi(&[got, got]) + got).abs() < 1e-12);
        assert_eq!(indices::tcv_at(&m, &q), got);
        // Song's Table 5-7 values are GDI ~ -4.5 (tcv ~ 4.5); ours must at least be positive and finite here.
        assert!(got.is_finite() && got > 0.0, "{got}");
    }

    fn fib_sphere(n: usize) -> Vec<Vector3<f64>> {
        let g = PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let t = g * i as f64;
                Vector3::new(r * t.cos(), r * t.sin(), z)
            })
            .collect()
    }

    /// Points on a capsule surface: the cylinder (rings along the axis) and both caps.
    fn capsule_surface(c: &WorldCapsule, rings: usize, per_ring: usize, cap_pts: usize) -> Vec<Point3<f64>> {
        let ax = c.b - c.a;
        let u = Unit::new_normalize(ax);
        let e1 = u.cross(&if u.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() }).normalize();
        let e2 = u.cross(&e1);
        let mut out = Vec::new();
        for i in 0..=rings {
            let p = c.a + ax * (i as f64 / rings as f64);
            for k in 0..per_ring {
                let t = 2.0 * PI * k as f64 / per_ring as f64;
                out.push(p + (e1 * t.cos() + e2 * t.sin()) * c.radius);
            }
        }
        for d in fib_sphere(cap_pts) {
            let end = if d.dot(&u) >= 0.0 { c.b } else { c.a };
            out.push(end + d * c.radius);
        }
        out
    }

    #[test]
    fn capsule_distances_match_surface_sampling_and_parry() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let rp = |rng: &mut ChaCha8Rng, s: f64| {
            Point3::new(rng.random_range(-s..s), rng.random_range(-s..s), rng.random_range(-s..s))
        };
        let mut checked = 0;
        for _ in 0..40 {
            let a = WorldCapsule { a: rp(&mut rng, 60.0), b: rp(&mut rng, 60.0), radius: rng.random_range(5.0..10.0) };
            let off = Vector3::new(rng.random_range(-80.0..80.0), rng.random_range(-80.0..80.0), 90.0);
            let b = WorldCapsule {
                a: rp(&mut rng, 60.0) + off,
                b: rp(&mut rng, 60.0) + off,
                radius: rng.random_range(5.0..10.0),
            };
            let exact = capsule_capsule(&a, &b);
            let sa = capsule_surface(&a, 80, 48, 600);
            let sb = capsule_surface(&b, 80, 48, 600);
            let mut brute = f64::INFINITY;
            for p in &sa {
                for q in &sb {
                    brute = brute.min((p - q).norm());
                }
            }
            if exact > 0.0 {
                assert!(brute >= exact - 1e-9, "sampled {brute} < exact {exact}");
                assert!(brute - exact < 0.5, "sampled {brute} vs exact {exact}");
                checked += 1;
            }
            let mut ga = PosedGeometry::default();
            ga.capsules[0] = a;
            ga.n_capsules = 1;
            let mut gb = PosedGeometry::default();
            gb.capsules[0] = b;
            gb.n_capsules = 1;
            let parry = min_distance_parry(&ga, &gb);
            // parry goes through GJK for capsule pairs: agreement to ~1e-6 mm, not to round-off.
            assert!((parry - exact.max(0.0)).abs() < 1e-5, "parry {parry} vs exact {exact}");
            // A sphere too.
            let s = WorldSphere { center: rp(&mut rng, 50.0) + off, radius: rng.random_range(1.0..20.0) };
            gb.spheres[0] = s;
            gb.n_spheres = 1;
            let e = min_distance(&ga, &gb);
            let p = min_distance_parry(&ga, &gb);
            assert!((p - e.max(0.0)).abs() < 1e-5, "with sphere: parry {p} vs exact {e}");
            assert!((e - exact.min(capsule_sphere(&a, &s))).abs() < 1e-12);
        }
        assert!(checked > 20, "only {checked} separated pairs");
    }

    /// The culled distance to a point cloud is the brute force's value, bit for bit: arms posed at random about a
    /// port on an elliptical "chest" of skin rings (points near, touching and inside the arm included), and a
    /// cloud whose chunks are scattered (no spatial order to exploit).
    #[test]
    fn distance_to_cloud_equals_the_brute_force_exactly() {
        let mut rng = ChaCha8Rng::seed_from_u64(33);
        let mut rings = Vec::new();
        for k in 0..60 {
            let z = -150.0 + 5.0 * k as f64;
            for i in 0..72 {
                let a = std::f64::consts::TAU * i as f64 / 72.0;
                rings.push(Point3::new(160.0 * a.cos(), 110.0 * a.sin(), z));
            }
        }
        let mut scattered: Vec<Point3<f64>> = (0..3000)
            .map(|_| {
                Point3::new(
                    rng.random_range(-400.0..400.0),
                    rng.random_range(-400.0..400.0),
                    rng.random_range(-400.0..400.0),
                )
            })
            .collect();
        let clouds = [PointCloud::new(rings.clone()), PointCloud::new(std::mem::take(&mut scattered))];
        let mut near = 0;
        for name in MODELS {
            let m = load(name);
            for _ in 0..100 {
                let q = random_q(&m, &mut rng, 0.9);
                // A port on the front of the chest, the shaft pointing in, the base turned at random.
                let a = rng.random_range(0.5..2.6);
                let t = Translation3::new(160.0 * f64::cos(a), -110.0 * f64::sin(a), rng.random_range(-100.0..100.0));
                let r = Rotation3::from_euler_angles(
                    rng.random_range(-PI..PI),
                    rng.random_range(-PI..PI),
                    rng.random_range(-PI..PI),
                );
                let g = PosedGeometry::pose(&m, &Pose::from_parts(t, r), &q);
                for c in &clouds {
                    let brute = distance_to_points(&g, c.points());
                    assert_eq!(distance_to_cloud(&g, c).to_bits(), brute.to_bits(), "{name}: {brute}");
                    near += (brute < 20.0) as usize;
                }
            }
        }
        assert!(near > 50, "only {near} arms came within 20 mm of the points");
        assert_eq!(distance_to_cloud(&PosedGeometry::default(), &PointCloud::new(vec![])), f64::INFINITY);
    }

    #[test]
    fn body_surface_distance_points_and_mesh_agree() {
        let m = load("dvrk_psm_lnd.toml");
        let port = Pose::identity();
        let q = JointVector::from_column_slice(&[0.1, -0.2, 100.0, 0.0, 0.0, 0.0, 0.0]);
        let g = PosedGeometry::pose(&m, &port, &q);
        // A big horizontal plane z = 1000 mm (far behind the arm: the arm parts lie at z > 0 for this shaft along -z).
        let zc = 1000.0;
        let verts = vec![
            Point3::new(-3000.0, -3000.0, zc),
            Point3::new(3000.0, -3000.0, zc),
            Point3::new(3000.0, 3000.0, zc),
            Point3::new(-3000.0, 3000.0, zc),
        ];
        let mesh = parry3d_f64::shape::TriMesh::new(verts, vec![[0, 1, 2], [0, 2, 3]]).unwrap();
        let dm = distance_to_mesh(&g, &mesh);
        let mut want = f64::INFINITY;
        for c in g.capsules() {
            want = want.min(zc - c.a.z.max(c.b.z) - c.radius);
        }
        for s in g.spheres() {
            want = want.min(zc - s.center.z - s.radius);
        }
        assert!((dm - want).abs() < 1e-6, "{dm} {want}");
        let mut pts = Vec::new();
        for i in -300..=300 {
            for k in -300..=300 {
                pts.push(Point3::new(i as f64 * 5.0, k as f64 * 5.0, zc));
            }
        }
        let dp = distance_to_points(&g, &pts);
        assert!(dp >= dm - 1e-9 && dp - dm < 0.5, "{dp} {dm}");
    }

    #[test]
    fn soft_min_distance_is_within_tau_ln_n_below_the_hard_minimum() {
        let m = load("azimian_davinci.toml");
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let n_pairs = ((m.collision.capsules.len() + m.collision.spheres.len()) as f64).powi(2);
        for _ in 0..200 {
            let q = JointVector::from_column_slice(&[
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.9..0.9),
                rng.random_range(0.0..200.0),
                0.0,
                0.0,
                0.0,
                0.0,
            ]);
            let a = PosedGeometry::pose(&m, &Pose::identity(), &q);
            let port = Pose::from_parts(
                Translation3::new(rng.random_range(-300.0..300.0), rng.random_range(-300.0..300.0), 0.0),
                Rotation3::from_euler_angles(0.0, 0.0, rng.random_range(-PI..PI)),
            );
            let b = PosedGeometry::pose(&m, &port, &q);
            let hard = min_distance(&a, &b);
            for tau in [0.1, 0.5, 5.0] {
                let (soft, h) = soft_min_distance(&a, &b, tau);
                assert_eq!(h, hard);
                assert!(soft <= hard + 1e-12 && soft >= hard - tau * n_pairs.ln() - 1e-9, "{soft} {hard} {tau}");
            }
        }
    }

    #[test]
    fn instrument_holder_travels_with_the_insertion() {
        // The holder's near end sits 416.2 mm behind the wrist-pitch axis (FK), so 416.2 - q3 behind the RCM.
        let m = load("azimian_davinci.toml");
        let holder = m.collision.capsules.iter().position(|c| c.name == "instrument holder").unwrap();
        for q3 in [0.0, 80.0, 224.0] {
            let q = JointVector::from_column_slice(&[0.3, -0.4, q3, 0.0, 0.0, 0.0, 0.0]);
            let g = PosedGeometry::pose(&m, &Pose::identity(), &q);
            let c = &g.capsules()[holder];
            let shaft = m.collision_frame(portplan::robot::model::CollisionFrame::Shaft, &q).column(2).into_owned();
            // Depth along the shaft (negative = behind the RCM) and distance off the shaft line.
            let depth = c.a.coords.dot(&shaft);
            let off = (c.a.coords - shaft * depth).norm();
            assert!((depth - (q3 - 416.2)).abs() < 1e-9 && off < 1e-9, "q3 {q3}: depth {depth}, off {off}");
            // The wrist-pitch point from the kinematic chain is 416.2 mm in front of the holder.
            let chain = m.chain();
            let wrist = chain.tip(&JointVector::from_column_slice(&[0.3, -0.4, q3, 0.0, 0.0, 0.0, 0.0]));
            let tip_depth = wrist.translation.vector.dot(&shaft);
            assert!(tip_depth > depth + 416.2 - 1e-6, "tip {tip_depth} vs holder {depth}");
        }
    }

    #[test]
    fn ik_round_trips_across_workspace() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        for name in MODELS {
            let m = load(name);
            let mut n_ok = 0;
            for _ in 0..2000 {
                let q = random_q(&m, &mut rng, 0.98);
                let t = m.chain().tip(&q);
                let p = Point3::from(t.translation.vector);
                let a = t.rotation.matrix().column(m.approach_axis).into_owned();
                let target = IkTarget { position: p, approach: Some(a) };
                let sol = match ik::solve_unchecked(&m, &target) {
                    Ok(s) => s,
                    Err(IkError::TooClose { .. }) => continue,
                    Err(e) => panic!("{name}: {e}"),
                };
                let t2 = m.chain().tip(&sol.q);
                let err = (t2.translation.vector - p.coords).norm();
                assert!(err < 1e-6, "{name}: |FK(IK(p)) - p| = {err} mm");
                if m.dof() == 6 {
                    let a2 = t2.rotation.matrix().column(m.approach_axis).into_owned();
                    assert!((a2 - a).norm() < 1e-9, "{name}: approach off by {}", (a2 - a).norm());
                    assert_eq!(sol.q[4], 0.0);
                    // The other planar-bend solution (roll + pi, yaw negated) reaches the same tip pose.
                    let mut alt = sol.q;
                    alt[3] += PI;
                    alt[5] = -alt[5];
                    let t3 = m.chain().tip(&alt);
                    assert!((t3.translation.vector - p.coords).norm() < 1e-6);
                    assert!((t3.rotation.matrix().column(m.approach_axis) - a).norm() < 1e-9);
                } else {
                    assert!(sol.approach_error_rad < 1e-9);
                }
                n_ok += 1;
            }
            assert!(n_ok > 1900, "{name}: {n_ok}");
        }
    }

    #[test]
    fn ik_reports_limits_never_clamps() {
        let m = load("dvrk_psm_lnd.toml");
        // Far beyond the reach along the home shaft.
        let far = IkTarget { position: Point3::from(m.home.shaft * 600.0), approach: None };
        match ik::solve(&m, &far) {
            Err(IkError::Unreachable { distance_mm, max_mm }) => {
                assert!((distance_mm - 600.0).abs() < 1e-9);
                assert!((max_mm - (240.0 - 15.6 + 9.1 + 10.2)).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
        let raw = ik::solve_unchecked(&m, &far).unwrap();
        assert!(raw.q[2] > 240.0, "insertion must not be clamped: {}", raw.q[2]);
        // Approach bent 100 degrees from the shaft: the wrist yaw (max 80 deg) is exceeded.
        let s = m.home.shaft;
        let perp = m.home.pitch_axis;
        let a = Rotation3::from_axis_angle(&Unit::new_normalize(perp), 100f64.to_radians()) * s;
        let t = IkTarget { position: Point3::from(s * 120.0), approach: Some(a) };
        match ik::solve(&m, &t) {
            Err(IkError::JointLimit { joint, value_deg, max_deg, min_deg }) => {
                assert_eq!(joint, "wrist yaw");
                // 100 deg plus the tilt of the shaft towards the displaced wrist-yaw axis.
                assert!(value_deg.abs() > 100.0 && value_deg.abs() < 110.0, "{value_deg}");
                assert!((max_deg - 1.396f64.to_degrees()).abs() < 1e-9 && min_deg < 0.0);
            }
            other => panic!("{other:?}"),
        }
        // Outer pitch beyond 0.925 rad.
        let dir = Rotation3::from_axis_angle(&Unit::new_normalize(m.home.pitch_axis), 1.2) * s;
        let dir2 = Rotation3::from_axis_angle(&Unit::new_normalize(m.home.yaw_axis), 0.0) * dir;
        let e = ik::solve(&m, &IkTarget { position: Point3::from(dir2 * 150.0), approach: Some(dir2) }).unwrap_err();
        match e {
            IkError::JointLimit { joint: "outer pitch", value_deg, .. } => {
                assert!((value_deg.abs() - 1.2f64.to_degrees()).abs() < 1e-6)
            }
            other => panic!("{other:?}"),
        }
        assert!(e.to_string().contains("outer pitch"));
        // Within limits: fine.
        assert!(ik::solve(&m, &IkTarget { position: Point3::from(s * 150.0), approach: Some(s) }).is_ok());
    }

    fn cabg_scene(m: &RobotModel) -> (PortPose, PortPose, Vec<Target>) {
        // LPS mm, supine: anterior is -y. LIMA along the inner left anterior chest wall, LAD on the heart below it.
        // Approach: from between the two ports towards the target, tilted anteriorly (LIMA, on the chest wall) or
        // posteriorly (LAD, on the heart).
        let pl = Point3::new(150.0, -40.0, 20.0);
        let pr = Point3::new(140.0, -50.0, 130.0);
        let mid = nalgebra::center(&pl, &pr);
        let mut targets = Vec::new();
        for k in 0..10 {
            let p = Point3::new(40.0, -60.0, 120.0 - 20.0 * k as f64);
            let approach = ((p - mid).normalize() + Vector3::new(0.0, -0.3, 0.0)).normalize();
            targets.push(Target { position_mm: p, approach, kind: TargetKind::Lima });
        }
        for k in 0..5 {
            let p = Point3::new(30.0 + 2.0 * k as f64, 0.0, 20.0 - 10.0 * k as f64);
            let approach = ((p - mid).normalize() + Vector3::new(0.0, 0.4, 0.0)).normalize();
            targets.push(Target { position_mm: p, approach, kind: TargetKind::Lad });
        }
        let centre = Point3::new(35.0, -35.0, 60.0);
        let left = PortPose::aimed_at(m, pl, centre, centre - pl, FRAC_PI_2);
        let right = PortPose::aimed_at(m, pr, centre, centre - pr, -FRAC_PI_2);
        (left, right, targets)
    }

    #[test]
    fn pair_evaluator_matches_independent_computation() {
        let m = load("dvrk_psm_lnd.toml");
        let (left, right, targets) = cabg_scene(&m);
        let mut ev = PairEvaluator::new(m.clone(), m.clone(), EvalSettings::default(), 16);
        let cap_before = ev.last().targets.capacity();
        let out = ev.evaluate(&left, &right, &targets).clone();
        assert_eq!(out.targets.len(), 15);
        // The scene is a sensible one: everything reachable within limits, arms apart.
        assert_eq!((out.summary.n_failed_left, out.summary.n_failed_right), (0, 0));
        assert!(out.summary.clearance_mm > 0.0, "{}", out.summary.clearance_mm);
        assert_eq!(ev.last().targets.capacity(), cap_before, "buffer reallocated");
        let mut dmins = Vec::new();
        let mut fps = Vec::new();
        for (t, te) in targets.iter().zip(&out.targets) {
            for (port, e) in [(&left, &te.left), (&right, &te.right)] {
                assert!(e.solved);
                let pose = port.pose();
                let tip = pose * m.chain().tip(&e.q);
                assert!((tip.translation.vector - t.position_mm.coords).norm() < 1e-6);
                let shaft = (tip.translation.vector - port.position_mm.coords).normalize();
                // Shaft (RCM -> wrist) differs from RCM -> tip by the wrist bend only; both point the same way roughly.
                assert!(shaft.dot(&e.shaft) > 0.9);
                let (_, j) = m.chain().jacobian(&e.q);
                let (kfp, kfo) = kappa_fp_fo(&j, m.dof());
                assert_eq!((kfp, kfo), (e.kfp, e.kfo));
                let elev = (e.shaft.y).asin(); // up = -y, so elevation = asin(shaft . +y)
                assert!((elev - e.elevation_rad).abs() < 1e-12);
                assert!((e.deflection_rad - e.shaft.angle(&port.inward_normal)).abs() < 1e-9);
                if e.error.is_none() {
                    assert!(e.limits.within_limits());
                }
            }
            assert!((te.manipulation_angle_rad - te.left.shaft.angle(&te.right.shaft)).abs() < 1e-9);
            let gl = PosedGeometry::pose(&m, &left.pose(), &te.left.q);
            let gr = PosedGeometry::pose(&m, &right.pose(), &te.right.q);
            let d = min_distance(&gl, &gr);
            assert_eq!(d, te.min_distance_mm);
            let dp = min_distance_parry(&gl, &gr);
            assert!((dp - d.max(0.0)).abs() < 1e-5, "{dp} {d}");
            dmins.push(d);
            fps.push(te.left.kfp);
        }
        assert_eq!(out.summary.clearance_mm, clearance(&dmins));
        assert!((out.summary.fpgci_left - indices::global_index(&fps)).abs() < 1e-12);
        assert!(
            (out.summary.cgci - 0.5 * (out.summary.cgci_left + out.summary.cgci_right)).abs() < 1e-12
                && out.summary.cgci_left >= 6.0
        );
        // The insertion unit enters kfo (and only through the insertion column).
        let mut ev2 = PairEvaluator::new(
            m.clone(),
            m.clone(),
            EvalSettings { insertion_unit_mm: 100.0, ..EvalSettings::default() },
            16,
        );
        let o2 = ev2.evaluate(&left, &right, &targets);
        let t0 = &o2.targets[0].left;
        let (_, mut j) = m.chain().jacobian(&t0.q);
        j.column_mut(2).scale_mut(100.0);
        assert_eq!(kappa_fp_fo(&j, 6), (t0.kfp, t0.kfo));
        assert!(o2.summary.fogci_left < out.summary.fogci_left);
        // Moving the arms apart increases the clearance.
        let mut far_right = right;
        far_right.position_mm.z += 150.0;
        let far = PortPose::aimed_at(
            &m,
            far_right.position_mm,
            Point3::new(35.0, -35.0, 60.0),
            right.inward_normal,
            -FRAC_PI_2,
        );
        let c2 = ev.evaluate(&left, &far, &targets).summary.clearance_mm;
        assert!(c2 > out.summary.clearance_mm, "{c2} vs {}", out.summary.clearance_mm);
    }

    #[test]
    fn same_arm_twice_gives_equal_numbers_and_overlap() {
        let m = load("azimian_davinci.toml");
        let (left, _, targets) = cabg_scene(&m);
        let mut ev = PairEvaluator::new(m.clone(), m, EvalSettings::default(), 15);
        let out = ev.evaluate(&left, &left, &targets);
        for te in &out.targets {
            assert_eq!(te.left.kfp, te.right.kfp);
            assert!(te.manipulation_angle_rad.abs() < 1e-6);
            assert!(te.min_distance_mm < 0.0, "coincident arms overlap");
        }
        assert_eq!(out.summary.fpgci_left, out.summary.fpgci_right);
    }

    #[test]
    fn procedure_file_can_reference_and_override_a_robot() {
        let text = r#"
file = "dvrk_psm_lnd.toml"
[collision]
radius_margin_mm = 10.0
[[collision.patch]]
name = "yaw housing"
radius_mm = 120.0
"#;
        let r: RobotRef = toml::from_str(text).unwrap();
        let m = r.resolve(&robots_dir(), "procedure.toml").unwrap();
        let s = m.collision.spheres.iter().find(|s| s.name == "yaw housing").unwrap();
        assert_eq!(s.radius_mm, 130.0);
        assert!(m.collision.capsules.iter().all(|c| c.radius_mm == 60.0));
        let bad: RobotRef =
            toml::from_str("file = \"dvrk_psm_lnd.toml\"\n[[collision.patch]]\nname = \"x\"\n").unwrap();
        let e = bad.resolve(&robots_dir(), "procedure.toml").unwrap_err().to_string();
        assert!(e.contains("procedure.toml") && e.contains("`x`"), "{e}");
        let o: Result<CollisionOverride, _> = toml::from_str("radius_margn_mm = 1.0");
        assert!(o.is_err(), "unknown override fields are rejected");
        // Inline robot.
        let inline = format!(
            "[inline]\n{}",
            std::fs::read_to_string(robots_dir().join("song_7dof.toml"))
                .unwrap()
                .lines()
                .filter(|l| !l.trim_start().starts_with('#'))
                .map(|l| {
                    if l.starts_with("[[") || l.starts_with('[') {
                        l.replacen('[', "[inline.", 1).replace("[inline.[", "[[inline.")
                    } else {
                        l.to_string()
                    }
                })
                .collect::<Vec<_>>()
                .join("\n")
        );
        let r: RobotRef = toml::from_str(&inline).unwrap_or_else(|e| panic!("{e}\n{inline}"));
        let m = r.resolve(&robots_dir(), "procedure.toml").unwrap();
        assert_eq!(m.name, "song_7dof");
    }

    #[test]
    fn port_aim_points_home_shaft_at_target() {
        let m = load("azimian_davinci.toml");
        let p = Point3::new(10.0, -20.0, 30.0);
        let aim = Point3::new(50.0, 40.0, -10.0);
        let pp = PortPose::aimed_at(&m, p, aim, Vector3::y(), 0.7);
        let dir = pp.orientation * m.home.shaft;
        assert!((dir - (aim - p).normalize()).norm() < 1e-12);
        let _ = UnitQuaternion::<f64>::identity();
    }
}
