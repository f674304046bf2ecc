//! The CABG planner's global phase: structured starts for the SQP of every candidate pair.
//!
//! Each pair's problem has many local optima. They are set mostly by the arms' *roll* about the line from the port
//! to the targets (which way the arm's links leave the port: towards the head, the feet, the axilla or the midline)
//! and by where on its ICS each port sits; the SQP from one start stays in that start's basin. From random starts a
//! pair's best basin is reached by one start in twelve or by none, and the ranking would change with the seed.
//!
//! The search here covers those choices systematically instead:
//! 1. **Per port, a table.** For every ICS a candidate pair uses, `u_samples` positions along the curve's port locus
//!    ([`super::locus`], where a port may be cut) and its two ends ([`positions`]) crossed with
//!    `roll_samples` rolls of a base orientation aimed at the targets' centroid. Each entry is one arm's full pass
//!    ([`Problem::arm_pass`]: inverse kinematics at every target, indices, its skin and table margins). An arm's pass
//!    does not depend on the other arm, so a table serves every pair its ICS is in.
//! 2. **Per pair, every combination worth trying.** At each pair of positions, the `orientations` best rolls of each
//!    arm (by that arm's own constraint violation and dexterity) are combined, and the pair's objective and
//!    inter-arm distance evaluated ([`Problem::combine`]).
//! 3. **Distinct starts.** Combinations are ranked by the objective plus a penalty on the violated constraints, and
//!    the best `starts` are kept whose ports are not both within a grid step of a kept start's, with at most a
//!    third of them at any one port position. The SQP runs from those; with screening (`screen_starts` of them, a
//!    few iterations each, see [`super::PlanConfig::screen_starts`]) only the best `restarts` of them run on.
//!
//! The planner ([`super::cabg::plan`]) re-aims at the ports of each pair's best basins ([`starts_at_ports`]: both
//! arms aimed anew from exactly there, not from the grid's positions), then runs exchange rounds: pairs that share
//! an ICS try each other's optimum for that arm, each pair tries the better optima of the pairs one space away
//! whole, its optimum with either arm turned one or two roll steps and, in the first round, with an arm's
//! orientation from another of its runs ([`super::cabg::TRANSPLANTS`]), until nothing improves; last, the best
//! start of each of its best basins is polished with the smoothing refined.
//!
//! The seed shifts the grid (positions between the ends by a fraction of a step, rolls by a fraction of a step), one
//! shift per ICS: it exists so that tests can show the optimum does not hinge on where the grid happens to fall.
//! It does not pick starts at random.
//!
//! What this deliberately does not do: it does not tilt the start orientations off the aim line (the SQP does), and
//! it does not prune pairs against each other (every pair gets the same number of starts, so their optima are
//! comparable).

use std::f64::consts::TAU;

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::cabg::{ArmPass, Problem, N_IN, N_VAR, VIOLATION_SCALE};
use crate::fit::IcsCurve;
use crate::robot::PortPose;

/// Penalty on the violated constraints in a combination's merit, per unit of violation (joint margins as fractions of
/// the range, deflection in rad, skin, table and inter-arm distance in cm). The starts aim the arm at the targets'
/// centroid and most violate something that the SQP then repairs by tilting the arm, so the violation at the start
/// is a weak guide: with 1, a start that violates the table by 1 cm ranks with one whose objective is 1 worse (10
/// drew the starts to the few positions where the aimed arm happens to fit, and missed better basins on the shared
/// chest series).
pub const MERIT_PENALTY: f64 = 1.0;

/// The grid of the search.
#[derive(Debug, Clone, Copy)]
pub struct SearchGrid {
    /// Positions per ICS curve, evenly spaced over its port locus (u in [u0, u1)); the locus's two ends are added
    /// (see [`positions`]).
    pub u_samples: usize,
    /// Base rolls per position, evenly spaced over a turn.
    pub roll_samples: usize,
    /// Best rolls per arm kept at each position for combining.
    pub orientations: usize,
}

/// One entry of a port's table.
#[derive(Debug, Clone)]
pub struct Entry {
    pub iu: usize,
    pub ir: usize,
    pub u: f64,
    pub q: [f64; 4],
    pub pass: ArmPass,
    /// This arm's own merit: half its CGCI normalised (its share of the objective's first term) plus the penalty.
    pub merit: f64,
}

/// The table of one ICS curve: `(u_samples + 2) x roll_samples` entries (the [`positions`]), row-major by position.
#[derive(Debug, Clone)]
pub struct PortTable {
    pub ics: u8,
    pub entries: Vec<Entry>,
    /// For each position, the indices of its `orientations` best entries.
    pub best: Vec<Vec<usize>>,
}

/// A start for the SQP.
#[derive(Debug, Clone)]
pub struct Start {
    pub x: [f64; N_VAR],
    /// Objective plus penalty at the start.
    pub merit: f64,
    /// Grid cell (u index right, u index left, roll index right, roll index left).
    pub cell: [usize; 4],
}

/// The shift of the grid of `ics` for `seed`: (position, roll), each a fraction of a step in [0, 1).
pub fn grid_shift(seed: u64, ics: u8) -> (f64, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(0x5EA4_C400_0000_0000 | ics as u64);
    (rng.random_range(0.0..1.0), rng.random_range(0.0..1.0))
}

/// The entry of an arm at `u` on `curve` aimed at the targets' centroid with base roll `roll`, with its own merit.
fn aimed_entry(problem: &Problem, curve: &IcsCurve, u: f64, roll: f64, iu: usize, ir: usize) -> Entry {
    let pos = Point3::from(Vector3::from(curve.point(u)));
    let normal = -Vector3::from(curve.normal(u));
    let aim = PortPose::aimed_at(&problem.model, pos, problem.centroid, normal, roll);
    let qc = aim.orientation.quaternion();
    let q = [qc.w, qc.i, qc.j, qc.k];
    let pass = problem.arm_pass(curve, u, &q);
    let iso = 3.0 * (problem.cfg.gamma_fp + problem.cfg.gamma_fo);
    let merit = 0.5 * problem.cfg.w_cgci * pass.cgci(&problem.cfg) / iso + MERIT_PENALTY * pass.violation();
    Entry { iu, ir, u, q, pass, merit }
}

/// The positions of a table on the port locus [u0, u1], ascending: the two ends, and between them `grid.u_samples`
/// evenly spaced over [u0, u1) and shifted by `shift` of a step (so `u_samples + 2` in all; with a shift of 0 the
/// first of them is u0 again: a row of the table spent twice, its twin starts merged as any within a grid step).
///
/// The ends are not shifted by the seed. The clearance and dexterity terms often push a port to the end of its
/// locus (the arms apart: one port at its sternal end, the other at its lateral end), and a shifted grid reaches
/// such a corner only when its shift happens to fall near the end (chest-rtplan's pairs 3/6 and 4/6 have their
/// optima at u 0.00/0.94 and 0.00/0.98; CHANGELOG has what the seeds did without the ends).
pub fn positions(grid: &SearchGrid, u0: f64, u1: f64, shift: f64) -> Vec<f64> {
    let nu = grid.u_samples.max(1);
    let inner = (0..nu).map(|iu| u0 + (u1 - u0) * (iu as f64 + shift) / nu as f64);
    std::iter::once(u0).chain(inner).chain(std::iter::once(u1)).collect()
}

/// Builds the table of one ICS curve (entries evaluated in parallel; the result does not depend on the threads).
pub fn port_table(problem: &Problem, ics: u8, curve: &IcsCurve, grid: &SearchGrid, seed: u64) -> PortTable {
    let (su, sr) = grid_shift(seed, ics);
    let (u0, u1) = problem.u_range(curve).unwrap_or((0.0, 1.0));
    let us = positions(grid, u0, u1, su);
    let nu = us.len();
    let nr = grid.roll_samples.max(1);
    let entries: Vec<Entry> = (0..nu * nr)
        .into_par_iter()
        .map(|k| {
            let (iu, ir) = (k / nr, k % nr);
            aimed_entry(problem, curve, us[iu], TAU * (ir as f64 + sr) / nr as f64, iu, ir)
        })
        .collect();
    let best = (0..nu)
        .map(|iu| {
            let mut idx: Vec<usize> = (iu * nr..(iu + 1) * nr).collect();
            idx.sort_by(|&a, &b| entries[a].merit.total_cmp(&entries[b].merit).then(a.cmp(&b)));
            idx.truncate(grid.orientations.max(1));
            idx
        })
        .collect();
    PortTable { ics, entries, best }
}

/// The violation part of a combination's merit (see [`MERIT_PENALTY`]) from the pair's hard constraint values.
fn pair_violation(hard: &[f64; N_IN]) -> f64 {
    hard.iter().zip(VIOLATION_SCALE).map(|(h, s)| h.max(0.0) / s).sum()
}

/// The `starts` best distinct combinations of two port tables (right instrument's, left's), best first. Ties are
/// broken by grid cell, so the order does not depend on the threads.
pub fn pair_starts(problem: &Problem, right: &PortTable, left: &PortTable, starts: usize) -> Vec<Start> {
    let (n_right, n_left) = (right.best.len(), left.best.len());
    let mut combos: Vec<Start> = (0..n_right * n_left)
        .into_par_iter()
        .flat_map_iter(|k| {
            let (a, b) = (k / n_left, k % n_left);
            let mut work = Vec::with_capacity(problem.targets.len());
            let mut out = Vec::new();
            for &i in &right.best[a] {
                for &j in &left.best[b] {
                    let (er, el) = (&right.entries[i], &left.entries[j]);
                    let mut x = [0.0; N_VAR];
                    x[0] = er.u;
                    x[1] = el.u;
                    x[2..6].copy_from_slice(&er.q);
                    x[6..10].copy_from_slice(&el.q);
                    let v = problem.combine(&er.pass, &el.pass, &x, &mut work);
                    let f = if v.f.is_finite() { v.f } else { 1e6 };
                    out.push(Start {
                        x,
                        merit: f + MERIT_PENALTY * pair_violation(&v.hard),
                        cell: [a, b, er.ir, el.ir],
                    });
                }
            }
            out
        })
        .collect();
    combos.sort_by(|p, q| p.merit.total_cmp(&q.merit).then(p.cell.cmp(&q.cell)));
    // Two starts whose ports are both within one grid step of each other's are one start: the SQP moves the ports
    // that far, and the orientation is what the exchange rounds of the planner explore around the optima.
    let near = |p: &[usize; 4], q: &[usize; 4]| {
        let du = |i: usize| (p[i] as i64 - q[i] as i64).abs() <= 1;
        du(0) && du(1)
    };
    // No more than a third of the starts (rounded up) at one arm's position or its neighbours: a position where a
    // constraint cannot be met (a joint limit at the sternal end of a short space) can otherwise draw every start
    // on the strength of its small violation there.
    let quota = starts.div_ceil(3).max(1);
    let mut chosen: Vec<Start> = Vec::with_capacity(starts);
    for c in combos {
        if chosen.len() >= starts {
            break;
        }
        if chosen.iter().any(|s| near(&s.cell, &c.cell)) {
            continue;
        }
        let crowd = |i: usize| chosen.iter().filter(|s| (s.cell[i] as i64 - c.cell[i] as i64).abs() <= 1).count();
        if crowd(0) >= quota || crowd(1) >= quota {
            continue;
        }
        chosen.push(c);
    }
    chosen
}

/// Fresh starts at the ports of a set-up `x` (a basin's best point): each arm aimed at the targets' centroid from
/// exactly its port in `x`, `grid.roll_samples` rolls each (offset by half a step from the seed-free origin, not
/// shifted by the seed: the ports are where the basin is, wherever the grid fell), each arm's `grid.orientations`
/// best rolls combined, and the `n` best combinations by merit in which at least one arm is turned more than 16
/// degrees from its orientation in `x` (|q . q'| < 0.99) and no roll of either arm is used twice. A basin found by
/// its ports can hold better orientations than the one its runs ended in: on the whole-body series with seed 10,
/// pair 2/6's runs reached its best ports (u 0.48/0.62-0.65) only with orientations that end 0.30 worse than the
/// pair's optimum there.
pub fn starts_at_ports(
    problem: &Problem,
    right: &IcsCurve,
    left: &IcsCurve,
    x: &[f64],
    grid: &SearchGrid,
    n: usize,
) -> Vec<Start> {
    let nr = grid.roll_samples.max(1);
    let arm = |curve: &IcsCurve, u: f64| -> Vec<Entry> {
        let mut row: Vec<Entry> = (0..nr)
            .into_par_iter()
            .map(|ir| aimed_entry(problem, curve, u, TAU * (ir as f64 + 0.5) / nr as f64, 0, ir))
            .collect();
        row.sort_by(|a, b| a.merit.total_cmp(&b.merit).then(a.ir.cmp(&b.ir)));
        row.truncate(grid.orientations.max(1));
        row
    };
    let (rr, ll) = (arm(right, x[0]), arm(left, x[1]));
    let turned = |q: &[f64; 4], o: usize| q.iter().zip(&x[o..o + 4]).map(|(a, b)| a * b).sum::<f64>().abs() < 0.99;
    let mut work = Vec::with_capacity(problem.targets.len());
    let mut combos: Vec<Start> = Vec::new();
    for er in &rr {
        for el in &ll {
            if !turned(&er.q, 2) && !turned(&el.q, 6) {
                continue;
            }
            let mut y = [0.0; N_VAR];
            y[0] = er.u;
            y[1] = el.u;
            y[2..6].copy_from_slice(&er.q);
            y[6..10].copy_from_slice(&el.q);
            let v = problem.combine(&er.pass, &el.pass, &y, &mut work);
            let f = if v.f.is_finite() { v.f } else { 1e6 };
            combos.push(Start { x: y, merit: f + MERIT_PENALTY * pair_violation(&v.hard), cell: [0, 0, er.ir, el.ir] });
        }
    }
    combos.sort_by(|p, q| p.merit.total_cmp(&q.merit).then(p.cell.cmp(&q.cell)));
    // Each roll of either arm in one start at most: the best combinations often share one arm's best roll, and the
    // merit (the arms aimed at the centroid) is a weak guide to which of them ends best.
    let mut chosen: Vec<Start> = Vec::with_capacity(n);
    for c in combos {
        if chosen.len() >= n {
            break;
        }
        if chosen.iter().all(|s| s.cell[2] != c.cell[2] && s.cell[3] != c.cell[3]) {
            chosen.push(c);
        }
    }
    chosen
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_are_both_ends_and_the_shifted_grid_between_them() {
        let grid = SearchGrid { u_samples: 4, roll_samples: 1, orientations: 1 };
        let at = |shift: f64| positions(&grid, 0.2, 1.0, shift);
        let expect = [0.2, 0.2 + 0.2 * 0.25, 0.4 + 0.2 * 0.25, 0.6 + 0.2 * 0.25, 0.8 + 0.2 * 0.25, 1.0];
        assert_eq!(at(0.25).len(), 6);
        for (u, e) in at(0.25).iter().zip(expect) {
            assert!((u - e).abs() < 1e-12, "{:?}", at(0.25));
        }
        // The ends do not move with the seed's shift; the positions between them do.
        let (a, b) = (at(0.0), at(0.9));
        assert!(a[0] == b[0] && a[5] == b[5] && a[0] == 0.2 && a[5] == 1.0);
        assert!((b[1] - a[1] - 0.18).abs() < 1e-12);
        assert!(b.windows(2).all(|w| w[0] < w[1]) && a.windows(2).all(|w| w[0] <= w[1]));
    }
}
