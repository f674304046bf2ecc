//! A dense dual active-set solver (Goldfarb and Idnani 1983) for small strictly convex QPs.
//!
//! Solves `min 1/2 x'Gx + q'x` subject to `a_i'x = b_i` (the first `n_eq` rows) and `a_j'x <= b_j` (the others),
//! with `G` symmetric positive definite, and returns the minimiser with multipliers `z` such that
//! `Gx + q + A'z = 0`, `z_j >= 0` on the inequalities. It is the SQP's regular subproblem ([`super::sqp`]): ten
//! variables and some thirty rows, for which clarabel's sparse interior-point set-up (symbolic factorisation,
//! equilibration, a dozen Newton steps) costs more than the whole dual active-set solve.
//!
//! The method starts from the unconstrained minimiser `-G^{-1}q`, which is dual feasible, and adds violated
//! constraints one at a time (the equalities first, then the most violated inequality, measured by distance
//! `-(b - a'x) / |a|`), dropping an active inequality whenever its multiplier would turn negative. It keeps
//! `J = L^{-T} Q` and the upper triangular `R` of `J'N = [R; 0]` (`G = LL'`, `N` the active normals), updated by
//! Givens rotations, so each step costs O(n^2). A constraint that cannot be added (its normal depends on the
//! active ones and no multiplier can give way) proves the QP infeasible: [`QpOutcome::Infeasible`].
//!
//! Deliberately absent: semidefinite `G` (the SQP's elastic QP, with zero curvature in its slacks, stays with
//! clarabel), warm starts from a previous active set, and sparse data. Why not a crate: the one pure-Rust
//! Goldfarb-Idnani implementation (`quadprog`) is GPL-2.0, which this MIT/Apache crate cannot take.

/// How [`solve`] ended.
#[derive(Debug, Clone, PartialEq)]
pub enum QpOutcome {
    /// The minimiser and the multipliers of every row (zero for the inactive ones).
    Solved { x: Vec<f64>, z: Vec<f64> },
    /// The constraints have no common point (to the solver's tolerance).
    Infeasible,
    /// `G` is not numerically positive definite, or the iteration limit was hit: use another solver.
    Failed,
}

/// Solve the QP. `g` is `n x n` column-major (only its lower triangle is read), `a` is `m x n` row-major, the
/// first `n_eq` rows are equalities.
pub fn solve(n: usize, g: &[f64], q: &[f64], a: &[f64], b: &[f64], n_eq: usize) -> QpOutcome {
    let m = b.len();
    debug_assert_eq!(g.len(), n * n);
    debug_assert_eq!(q.len(), n);
    debug_assert_eq!(a.len(), m * n);
    debug_assert!(n_eq <= m);
    let Some(l) = cholesky(n, g) else {
        return QpOutcome::Failed;
    };
    // J = L^{-T}: solve L' J = I column by column (J is upper triangular).
    let mut j = vec![0.0; n * n]; // column-major
    for c in 0..n {
        for r in (0..=c).rev() {
            let mut s = if r == c { 1.0 } else { 0.0 };
            for k in r + 1..=c {
                s -= l[k + r * n] * j[k + c * n]; // L'[r, k] = L[k, r]
            }
            j[r + c * n] = s / l[r + r * n];
        }
    }
    // x = -G^{-1} q = -J J' q.
    let mut x = vec![0.0; n];
    {
        let jtq: Vec<f64> = (0..n).map(|c| dot(&j[c * n..(c + 1) * n], q)).collect();
        for c in 0..n {
            for r in 0..n {
                x[r] -= j[r + c * n] * jtq[c];
            }
        }
    }
    let norms: Vec<f64> = (0..m).map(|i| dot(row(a, n, i), row(a, n, i)).sqrt()).collect();
    // A zero row reads 0 = b or 0 <= b: it holds or it never will.
    for i in 0..m {
        if norms[i] == 0.0 && (if i < n_eq { b[i].abs() > 1e-11 } else { b[i] < -1e-11 }) {
            return QpOutcome::Infeasible;
        }
    }
    // Active set: row index, sign (the GI normal is -sign * a_i, so that its slack sign * (b - a'x) is >= 0 when
    // satisfied; -1 only for an equality entered from its other side), multiplier.
    let mut active: Vec<(usize, f64)> = Vec::with_capacity(n);
    let mut u: Vec<f64> = Vec::with_capacity(n);
    let mut r_mat = vec![0.0; n * n]; // column-major, upper triangular q x q
    let mut is_active = vec![false; m];
    let mut d = vec![0.0; n];
    let mut z = vec![0.0; n];
    let mut rr = vec![0.0; n];
    let mut np = vec![0.0; n];
    let max_steps = 10 * (m + n) + 20;
    let mut steps = 0;
    let mut next_eq = 0;
    loop {
        // 1. The constraint to add: the next equality, else the most violated inequality.
        let (p, sign) = if next_eq < n_eq {
            let i = next_eq;
            next_eq += 1;
            let s = b[i] - dot(row(a, n, i), &x);
            (i, if s > 0.0 { -1.0 } else { 1.0 })
        } else {
            let mut worst: Option<(usize, f64)> = None;
            let xnorm = norm(&x);
            for i in n_eq..m {
                if is_active[i] || norms[i] == 0.0 {
                    continue;
                }
                let s = b[i] - dot(row(a, n, i), &x);
                if s < -slack_tolerance(b[i], norms[i], xnorm) {
                    let dist = s / norms[i];
                    if worst.is_none_or(|(_, w)| dist < w) {
                        worst = Some((i, dist));
                    }
                }
            }
            match worst {
                Some((i, _)) => (i, 1.0),
                None => break,
            }
        };
        if norms[p] == 0.0 {
            continue; // 0 = b with b (nearly) zero, checked above
        }
        for k in 0..n {
            np[k] = -sign * a[p * n + k];
        }
        let mut u_new = 0.0;
        // 2. Move towards satisfying constraint p, dropping active inequalities on the way.
        loop {
            steps += 1;
            if steps > max_steps {
                return QpOutcome::Failed;
            }
            let nq = active.len();
            for c in 0..n {
                d[c] = dot(&j[c * n..(c + 1) * n], &np);
            }
            // Primal direction z = J2 d2, dual direction r = R^{-1} d1.
            z.fill(0.0);
            for c in nq..n {
                for rw in 0..n {
                    z[rw] += j[rw + c * n] * d[c];
                }
            }
            for i in (0..nq).rev() {
                let mut s = d[i];
                for k in i + 1..nq {
                    s -= r_mat[i + k * n] * rr[k];
                }
                rr[i] = s / r_mat[i + i * n];
            }
            let d2sq: f64 = d[nq..].iter().map(|v| v * v).sum();
            let dsq: f64 = d.iter().map(|v| v * v).sum();
            // Partial step: the largest that keeps every active inequality's multiplier >= 0.
            let mut t1 = f64::INFINITY;
            let mut drop = None;
            for i in 0..nq {
                if active[i].0 >= n_eq && rr[i] > 0.0 {
                    let t = u[i] / rr[i];
                    if t < t1 {
                        t1 = t;
                        drop = Some(i);
                    }
                }
            }
            // Full step: the one that makes constraint p active.
            let slack = sign * (b[p] - dot(row(a, n, p), &x));
            let t2 = if d2sq > 1e-24 * dsq.max(f64::MIN_POSITIVE) { -slack / d2sq } else { f64::INFINITY };
            let t = t1.min(t2);
            if !t.is_finite() {
                // An equality that depends on the active ones and already holds (a repeated row) adds nothing.
                // Equalities come first, before any inequality is active, so no partial step has moved x or the
                // multipliers on this constraint's behalf yet.
                if p < n_eq && slack.abs() <= slack_tolerance(b[p], norms[p], norm(&x)) {
                    break;
                }
                return QpOutcome::Infeasible;
            }
            for i in 0..nq {
                u[i] -= t * rr[i];
            }
            u_new += t;
            if t2.is_finite() {
                for k in 0..n {
                    x[k] += t * z[k];
                }
            }
            if t2 <= t1 {
                add_constraint(n, nq, &mut j, &mut r_mat, &mut d);
                active.push((p, sign));
                u.push(u_new);
                is_active[p] = true;
                break;
            }
            let k = drop.expect("t1 finite implies a constraint to drop");
            is_active[active[k].0] = false;
            active.remove(k);
            u.remove(k);
            drop_constraint(n, nq, k, &mut j, &mut r_mat);
        }
    }
    let mut zs = vec![0.0; m];
    for (&(i, sign), &ui) in active.iter().zip(&u) {
        zs[i] = sign * ui;
    }
    QpOutcome::Solved { x, z: zs }
}

fn row(a: &[f64], n: usize, i: usize) -> &[f64] {
    &a[i * n..(i + 1) * n]
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The slack within which a row `a x <= b` (or `= b`) counts as met at `x`: relative to the sizes of `b` and of
/// `|a| |x|`, which bound the rounding error of `b - a x`.
fn slack_tolerance(b: f64, row_norm: f64, x_norm: f64) -> f64 {
    1e-11 * (1.0 + b.abs() + row_norm * x_norm)
}

fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

/// Lower Cholesky factor (column-major), or `None` when a pivot is not clearly positive.
fn cholesky(n: usize, g: &[f64]) -> Option<Vec<f64>> {
    let mut l = vec![0.0; n * n];
    let scale = (0..n).fold(0.0f64, |s, k| s.max(g[k + k * n].abs()));
    for c in 0..n {
        let mut diag = g[c + c * n];
        for k in 0..c {
            diag -= l[c + k * n] * l[c + k * n];
        }
        if diag.is_nan() || diag <= 1e-14 * scale {
            return None;
        }
        let dc = diag.sqrt();
        l[c + c * n] = dc;
        for r in c + 1..n {
            let mut s = g[r + c * n];
            for k in 0..c {
                s -= l[r + k * n] * l[c + k * n];
            }
            l[r + c * n] = s / dc;
        }
    }
    Some(l)
}

/// Givens rotation `(c, s)` taking `(x, y)` to `(hypot, 0)`.
fn givens(x: f64, y: f64) -> (f64, f64, f64) {
    let h = x.hypot(y);
    if h == 0.0 {
        (1.0, 0.0, 0.0)
    } else {
        (x / h, y / h, h)
    }
}

/// Rotate columns `c0`, `c1` of the column-major `n x n` matrix `j`.
fn rotate_columns(n: usize, j: &mut [f64], c0: usize, c1: usize, c: f64, s: f64) {
    for rw in 0..n {
        let (p, q) = (j[rw + c0 * n], j[rw + c1 * n]);
        j[rw + c0 * n] = c * p + s * q;
        j[rw + c1 * n] = -s * p + c * q;
    }
}

/// Append the normal whose `J'n` is `d` as active constraint `nq` (0-based): rotate `d[nq..]` into `d[nq]` (and
/// the same columns of `J`), then `d[..=nq]` is `R`'s new column.
fn add_constraint(n: usize, nq: usize, j: &mut [f64], r_mat: &mut [f64], d: &mut [f64]) {
    for i in (nq + 1..n).rev() {
        let (c, s, h) = givens(d[i - 1], d[i]);
        d[i - 1] = h;
        d[i] = 0.0;
        rotate_columns(n, j, i - 1, i, c, s);
    }
    for i in 0..=nq {
        r_mat[i + nq * n] = d[i];
    }
}

/// Remove active constraint `k` of `nq`: delete `R`'s column `k`, then restore its upper triangle with rotations
/// of rows `i, i+1` (and of `J`'s columns `i, i+1`).
fn drop_constraint(n: usize, nq: usize, k: usize, j: &mut [f64], r_mat: &mut [f64]) {
    for c in k..nq - 1 {
        for i in 0..=c + 1 {
            r_mat[i + c * n] = r_mat[i + (c + 1) * n];
        }
    }
    for i in 0..n {
        r_mat[i + (nq - 1) * n] = 0.0;
    }
    for c in k..nq - 1 {
        let (cs, sn, h) = givens(r_mat[c + c * n], r_mat[c + 1 + c * n]);
        r_mat[c + c * n] = h;
        r_mat[c + 1 + c * n] = 0.0;
        for cc in c + 1..nq - 1 {
            let (p, q) = (r_mat[c + cc * n], r_mat[c + 1 + cc * n]);
            r_mat[c + cc * n] = cs * p + sn * q;
            r_mat[c + 1 + cc * n] = -sn * p + cs * q;
        }
        rotate_columns(n, j, c, c + 1, cs, sn);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn solved(o: QpOutcome) -> (Vec<f64>, Vec<f64>) {
        match o {
            QpOutcome::Solved { x, z } => (x, z),
            other => panic!("expected a solution, got {other:?}"),
        }
    }

    /// min x^2/2 + y^2/2 + x s.t. x + 2y >= 1, worked by hand: the constraint is active, x = -1 + z,
    /// y = 2z, x + 2y = 1 gives z = 0.4, (x, y) = (-0.6, 0.8).
    #[test]
    fn hand_worked_single_constraint() {
        let (x, z) = solved(solve(2, &[1.0, 0.0, 0.0, 1.0], &[1.0, 0.0], &[-1.0, -2.0], &[-1.0], 0));
        assert!((x[0] + 0.6).abs() < 1e-14 && (x[1] - 0.8).abs() < 1e-14, "{x:?}");
        assert!((z[0] - 0.4).abs() < 1e-14, "{z:?}");
    }

    /// An equality entered from either side, and a bound that must be dropped again: min |x - (3, 3)|^2 / 2
    /// s.t. x0 + x1 = 2 and x0 <= 5. Answer (1, 1), multiplier 2 on the equality, 0 on the bound.
    #[test]
    fn equality_and_inactive_bound() {
        let g = [1.0, 0.0, 0.0, 1.0];
        let (x, z) = solved(solve(2, &g, &[-3.0, -3.0], &[1.0, 1.0, 1.0, 0.0], &[2.0, 5.0], 1));
        assert!((x[0] - 1.0).abs() < 1e-14 && (x[1] - 1.0).abs() < 1e-14, "{x:?}");
        assert!((z[0] - 2.0).abs() < 1e-13 && z[1] == 0.0, "{z:?}");
        // The other side: the unconstrained minimiser (-3, -3) is below the plane; the multiplier is negative.
        let (x, z) = solved(solve(2, &g, &[3.0, 3.0], &[1.0, 1.0, 1.0, 0.0], &[2.0, 5.0], 1));
        assert!((x[0] - 1.0).abs() < 1e-14 && (x[1] - 1.0).abs() < 1e-14, "{x:?}");
        assert!((z[0] + 4.0).abs() < 1e-13, "{z:?}");
    }

    #[test]
    fn infeasible_and_indefinite_are_reported() {
        let g = [1.0, 0.0, 0.0, 1.0];
        // x0 <= -1 and -x0 <= -1 (x0 >= 1).
        assert_eq!(solve(2, &g, &[0.0, 0.0], &[1.0, 0.0, -1.0, 0.0], &[-1.0, -1.0], 0), QpOutcome::Infeasible);
        // Two parallel equalities that disagree.
        assert_eq!(solve(2, &g, &[0.0, 0.0], &[1.0, 1.0, 2.0, 2.0], &[1.0, 3.0], 2), QpOutcome::Infeasible);
        assert_eq!(solve(2, &[1.0, 0.0, 0.0, -1.0], &[0.0, 0.0], &[], &[], 0), QpOutcome::Failed);
        // A zero row that can never hold.
        assert_eq!(solve(2, &g, &[0.0, 0.0], &[0.0, 0.0], &[-1.0], 0), QpOutcome::Infeasible);
    }

    /// A repeated equality (rows that depend on each other and agree) is redundant, not infeasible: min |x|^2 / 2
    /// s.t. x0 + x1 = 2 twice (the second scaled by 2) gives (1, 1).
    #[test]
    fn consistent_dependent_equalities_are_redundant() {
        let g = [1.0, 0.0, 0.0, 1.0];
        let (x, z) = solved(solve(2, &g, &[0.0, 0.0], &[1.0, 1.0, 2.0, 2.0], &[2.0, 4.0], 2));
        assert!((x[0] - 1.0).abs() < 1e-14 && (x[1] - 1.0).abs() < 1e-14, "{x:?}");
        // Stationarity x + z0 (1, 1) + z1 (2, 2) = 0 with one row carrying it all.
        assert!((x[0] + z[0] + 2.0 * z[1]).abs() < 1e-13, "{z:?}");
    }

    /// Random QPs of the SQP's shape (10 variables, 2 equalities, 9 general inequalities, 20 bounds; some
    /// infeasible) against clarabel: the same outcome, the same minimiser and objective, and KKT multipliers.
    #[test]
    fn random_qps_agree_with_clarabel() {
        use super::super::sqp::dense_to_csc;
        use clarabel::solver::{
            DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, SupportedConeT, ZeroConeT,
        };
        use rand::{Rng, SeedableRng};
        use rand_chacha::ChaCha8Rng;
        const N: usize = 10;
        let (n_eq, n_gen) = (2, 9);
        let m = n_eq + n_gen + 2 * N;
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let (mut n_solved, mut n_infeasible, mut n_active) = (0, 0, 0);
        for case in 0..300 {
            // G = M M' + 0.01 I with a wide spread of curvatures.
            let mm: Vec<f64> = (0..N * N).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut g = vec![0.0; N * N];
            for r in 0..N {
                for c in 0..N {
                    let s: f64 = (0..N).map(|k| mm[r * N + k] * mm[c * N + k]).sum();
                    g[r + c * N] = s + if r == c { 0.01 } else { 0.0 };
                }
            }
            let q: Vec<f64> = (0..N).map(|_| rng.random_range(-5.0..5.0)).collect();
            let mut a = vec![0.0; m * N];
            let mut b = vec![0.0; m];
            for i in 0..n_eq + n_gen {
                for k in 0..N {
                    a[i * N + k] = rng.random_range(-1.0..1.0);
                }
                // Infeasible for about one case in six: right-hand sides far negative.
                b[i] = if case % 6 == 5 { rng.random_range(-3.0..-1.0) } else { rng.random_range(-0.5..1.0) };
            }
            for k in 0..N {
                let hi = rng.random_range(0.1..2.0);
                let lo = rng.random_range(0.1..2.0);
                a[(n_eq + n_gen + k) * N + k] = 1.0;
                b[n_eq + n_gen + k] = hi;
                a[(n_eq + n_gen + N + k) * N + k] = -1.0;
                b[n_eq + n_gen + N + k] = lo;
            }
            let ours = solve(N, &g, &q, &a, &b, n_eq);

            // clarabel's P is G's upper triangle (row-major here, for dense_to_csc).
            let g_upper: Vec<f64> =
                (0..N * N).map(|k| if k / N <= k % N { g[k / N + (k % N) * N] } else { 0.0 }).collect();
            let pm = dense_to_csc(N, N, &g_upper);
            let am = dense_to_csc(m, N, &a);
            let cones: [SupportedConeT<f64>; 2] = [ZeroConeT(n_eq), NonnegativeConeT(m - n_eq)];
            let settings = DefaultSettings { verbose: false, ..DefaultSettings::default() };
            let mut cl = DefaultSolver::new(&pm, &q, &am, &b, &cones, settings).unwrap();
            cl.solve();
            let cl_ok = matches!(cl.solution.status, SolverStatus::Solved);
            match ours {
                QpOutcome::Solved { x, z } => {
                    assert!(cl_ok, "case {case}: clarabel says {:?}", cl.solution.status);
                    n_solved += 1;
                    // The objective agrees to clarabel's accuracy, x to what that allows at G's condition.
                    let obj = |x: &[f64]| {
                        let mut f = dot(&q, x);
                        for r in 0..N {
                            for c in 0..N {
                                f += 0.5 * x[r] * g[r + c * N] * x[c];
                            }
                        }
                        f
                    };
                    let (fo, fc) = (obj(&x), obj(&cl.solution.x));
                    assert!((fo - fc).abs() < 1e-7 * (1.0 + fc.abs()), "case {case}: objective {fo} vs {fc}");
                    let dx = x.iter().zip(&cl.solution.x).fold(0.0f64, |s, (u, v)| s.max((u - v).abs()));
                    assert!(dx < 1e-4, "case {case}: x differs by {dx}");
                    // KKT to rounding (clarabel's are to 1e-8): stationarity, feasibility, dual sign,
                    // complementarity.
                    for k in 0..N {
                        let mut r = q[k];
                        for c in 0..N {
                            r += g[k + c * N] * x[c];
                        }
                        for i in 0..m {
                            r += a[i * N + k] * z[i];
                        }
                        assert!(r.abs() < 1e-9, "case {case}: stationarity {r}");
                    }
                    for i in 0..m {
                        let s = b[i] - dot(row(&a, N, i), &x);
                        if i < n_eq {
                            assert!(s.abs() < 1e-9, "case {case}: equality {i} residual {s}");
                        } else {
                            assert!(s > -1e-9 && z[i] >= 0.0, "case {case}: row {i} slack {s} z {}", z[i]);
                            assert!((s * z[i]).abs() < 1e-9, "case {case}: complementarity {}", s * z[i]);
                            n_active += usize::from(z[i] > 0.0);
                        }
                    }
                }
                QpOutcome::Infeasible => {
                    assert!(
                        matches!(
                            cl.solution.status,
                            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible
                        ),
                        "case {case}: clarabel says {:?}",
                        cl.solution.status
                    );
                    n_infeasible += 1;
                }
                QpOutcome::Failed => panic!("case {case}: failed"),
            }
        }
        eprintln!("{n_solved} solved ({n_active} active inequalities in all), {n_infeasible} infeasible");
        assert!(n_solved > 150 && n_infeasible > 20 && n_active > 2 * n_solved);
    }
}
