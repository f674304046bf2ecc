//! NSGA-II (Deb, Pratap, Agarwal, Meyarivan 2002) for box-bounded, optionally constrained multi-objective
//! minimisation, plus helpers to pick a point from a front.
//!
//! Faithful to the paper and Deb's reference C code: fast non-dominated sort, crowding distance, binary
//! tournament by (rank, crowding), simulated binary crossover (bounded SBX, eta 15, probability 0.9, each
//! variable exchanged with probability 0.5), polynomial mutation (bounded, eta 20, probability 1/n per
//! variable) — pymoo's defaults — elitist (mu + lambda) survival by fronts then crowding, and Deb's
//! constraint-domination: a feasible solution beats an infeasible one, of two infeasible ones the smaller
//! total violation `sum max(0, g_j)` wins, two feasible ones compare by Pareto dominance. Constraints are
//! `g_j(x) <= 0` (the same convention as [`super::sqp`]); violations are not normalised (scale them).
//!
//! All random numbers come from one ChaCha8 stream in a fixed order on the calling thread; only the
//! evaluation of the population runs in parallel (rayon), so a seed gives the same result on any number of
//! threads. Also here: exact 2-D hypervolume, knee point, weighted choice. Deliberately NOT here: duplicate
//! elimination, integer/permutation variables, reference-point or many-objective variants (NSGA-III).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A box-bounded multi-objective problem: minimise all objectives, subject to `g_j(x) <= 0`.
pub trait MultiObjectiveProblem {
    fn n_var(&self) -> usize;
    fn n_obj(&self) -> usize;
    fn n_constr(&self) -> usize {
        0
    }
    /// Lower and upper bound of variable `k` (finite).
    fn bounds(&self, k: usize) -> (f64, f64);
    /// Objectives into `f` (length `n_obj`), constraint values into `g` (length `n_constr`, feasible `<= 0`).
    fn evaluate(&self, x: &[f64], f: &mut [f64], g: &mut [f64]);
}

/// Tunables of [`nsga2`]; the defaults are pymoo's (population 100, SBX eta 15 p 0.9, PM eta 20 p 1/n).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Nsga2Options {
    /// Population size (even, >= 4).
    pub pop_size: usize,
    pub generations: usize,
    pub seed: u64,
    pub crossover_prob: f64,
    pub crossover_eta: f64,
    /// Per-variable mutation probability; `None` means `1 / n_var`.
    pub mutation_prob: Option<f64>,
    pub mutation_eta: f64,
    /// Evaluate the population with rayon (results are identical either way).
    pub parallel: bool,
    /// Record [`GenerationStats`] every generation.
    pub record_stats: bool,
    /// With two objectives, also record the hypervolume of the feasible first front w.r.t. this point.
    pub hv_reference: Option<[f64; 2]>,
    /// Known solutions to seed the first generation with (clamped into the bounds; at most `pop_size` are
    /// used); the rest of the first generation is uniform random.
    pub initial_population: Vec<Vec<f64>>,
}

impl Default for Nsga2Options {
    fn default() -> Self {
        Self {
            pop_size: 100,
            generations: 250,
            seed: 0,
            crossover_prob: 0.9,
            crossover_eta: 15.0,
            mutation_prob: None,
            mutation_eta: 20.0,
            parallel: true,
            record_stats: true,
            hv_reference: None,
            initial_population: Vec::new(),
        }
    }
}

/// One member of the final population.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Individual {
    pub x: Vec<f64>,
    pub f: Vec<f64>,
    /// Constraint values `g` (feasible when all `<= 0`).
    pub g: Vec<f64>,
    /// Total violation `sum max(0, g_j)`; 0 when feasible.
    pub violation: f64,
    /// Non-domination rank, 0 = first front.
    pub rank: usize,
    /// Crowding distance within its front (infinite at the extremes).
    pub crowding: f64,
}

/// Cheap per-generation numbers (after survival).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GenerationStats {
    pub generation: usize,
    pub n_feasible: usize,
    pub first_front_size: usize,
    pub min_violation: f64,
    /// Per-objective minimum over the feasible members (`NaN` when none is feasible).
    pub ideal: Vec<f64>,
    /// Hypervolume of the feasible first front (only with [`Nsga2Options::hv_reference`] and 2 objectives).
    pub hypervolume: Option<f64>,
}

/// Outcome of [`nsga2`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Nsga2Result {
    pub population: Vec<Individual>,
    /// The first front of the final population, sorted by the first objective. With constraints it holds
    /// only feasible members if any is feasible (constraint-domination puts them first).
    pub front: Vec<Individual>,
    pub stats: Vec<GenerationStats>,
    pub evaluations: usize,
    pub seed: u64,
}

/// Invalid input to [`nsga2`] or a front helper.
#[derive(Debug, Error, Clone, PartialEq, Serialize, Deserialize)]
pub enum Nsga2Error {
    #[error("population size {0} must be even and at least 4")]
    PopulationSize(usize),
    #[error("problem has {n_var} variables and {n_obj} objectives; need at least 1 and 1")]
    EmptyProblem { n_var: usize, n_obj: usize },
    #[error("bounds of variable {index} [{lo}, {hi}] are not finite or lo > hi")]
    InvalidBounds { index: usize, lo: f64, hi: f64 },
    #[error("probability {name} = {value} is outside [0, 1]")]
    Probability { name: &'static str, value: f64 },
    #[error("initial solution {index} has {got} variables, the problem has {expected}")]
    InitialLength { index: usize, expected: usize, got: usize },
    #[error("empty front")]
    EmptyFront,
    #[error("{what} needs {expected} objectives, got {got}")]
    ObjectiveCount { what: &'static str, expected: usize, got: usize },
}

/// Flat storage of a set of solutions.
#[derive(Debug, Clone)]
struct Pool {
    n_var: usize,
    n_obj: usize,
    n_con: usize,
    x: Vec<f64>,
    f: Vec<f64>,
    g: Vec<f64>,
    cv: Vec<f64>,
}

impl Pool {
    fn new(size: usize, n_var: usize, n_obj: usize, n_con: usize) -> Self {
        Self {
            n_var,
            n_obj,
            n_con,
            x: vec![0.0; size * n_var],
            f: vec![0.0; size * n_obj],
            g: vec![0.0; size * n_con],
            cv: vec![0.0; size],
        }
    }
    fn x(&self, i: usize) -> &[f64] {
        &self.x[i * self.n_var..(i + 1) * self.n_var]
    }
    fn f(&self, i: usize) -> &[f64] {
        &self.f[i * self.n_obj..(i + 1) * self.n_obj]
    }
    /// Copy member `src` of `from` into slot `dst`.
    fn copy_from(&mut self, dst: usize, from: &Pool, src: usize) {
        let (nv, no, nc) = (self.n_var, self.n_obj, self.n_con);
        self.x[dst * nv..(dst + 1) * nv].copy_from_slice(&from.x[src * nv..(src + 1) * nv]);
        self.f[dst * no..(dst + 1) * no].copy_from_slice(&from.f[src * no..(src + 1) * no]);
        self.g[dst * nc..(dst + 1) * nc].copy_from_slice(&from.g[src * nc..(src + 1) * nc]);
        self.cv[dst] = from.cv[src];
    }

    /// Evaluate members `range` (objectives, constraints, violation).
    fn evaluate<P: MultiObjectiveProblem + Sync + ?Sized>(
        &mut self,
        problem: &P,
        range: std::ops::Range<usize>,
        parallel: bool,
    ) {
        let (nv, no, nc) = (self.n_var, self.n_obj, self.n_con);
        let xs = &self.x[range.start * nv..range.end * nv];
        let fs = &mut self.f[range.start * no..range.end * no];
        let gs = &mut self.g[range.start * nc..range.end * nc];
        let cvs = &mut self.cv[range.start..range.end];
        let eval = |x: &[f64], f: &mut [f64], g: &mut [f64], cv: &mut f64| {
            problem.evaluate(x, f, g);
            *cv = g.iter().map(|v| v.max(0.0)).sum();
        };
        // chunks_mut of size 0 panics: use a dummy width for unconstrained problems.
        let mut empty_g = vec![0.0; if nc == 0 { range.len() } else { 0 }];
        let (gs, gw): (&mut [f64], usize) = if nc == 0 { (&mut empty_g, 1) } else { (gs, nc) };
        if parallel {
            xs.par_chunks(nv)
                .zip(fs.par_chunks_mut(no))
                .zip(gs.par_chunks_mut(gw))
                .zip(cvs.par_iter_mut())
                .for_each(|(((x, f), g), cv)| eval(x, f, &mut g[..nc], cv));
        } else {
            xs.chunks(nv)
                .zip(fs.chunks_mut(no))
                .zip(gs.chunks_mut(gw))
                .zip(cvs.iter_mut())
                .for_each(|(((x, f), g), cv)| eval(x, f, &mut g[..nc], cv));
        }
    }
}

/// Deb's constraint-domination: does `a` dominate `b`?
pub fn constrained_dominates(fa: &[f64], cva: f64, fb: &[f64], cvb: f64) -> bool {
    match (cva > 0.0, cvb > 0.0) {
        (false, true) => true,
        (true, false) => false,
        (true, true) => cva < cvb,
        (false, false) => dominates(fa, fb),
    }
}

/// Pareto dominance for minimisation: `a` no worse everywhere and better somewhere.
pub fn dominates(a: &[f64], b: &[f64]) -> bool {
    let mut better = false;
    for (x, y) in a.iter().zip(b) {
        if x > y {
            return false;
        }
        if x < y {
            better = true;
        }
    }
    better
}

/// Reusable buffers for the fast non-dominated sort.
#[derive(Debug, Default)]
struct SortWork {
    dominated: Vec<Vec<usize>>,
    count: Vec<usize>,
    rank: Vec<usize>,
    fronts: Vec<Vec<usize>>,
    crowding: Vec<f64>,
    order: Vec<usize>,
}

impl SortWork {
    /// Fast non-dominated sort (Deb 2002, O(M N^2)) of members `0..size` of `pool` under
    /// constraint-domination, then the crowding distance within each front.
    fn sort(&mut self, pool: &Pool, size: usize) {
        self.dominated.resize_with(size, Vec::new);
        for d in &mut self.dominated[..size] {
            d.clear();
        }
        self.count.clear();
        self.count.resize(size, 0);
        self.rank.clear();
        self.rank.resize(size, usize::MAX);
        for f in &mut self.fronts {
            f.clear();
        }
        let mut n_fronts = 0;
        let push = |fronts: &mut Vec<Vec<usize>>, nf: &mut usize, level: usize, i: usize| {
            if fronts.len() <= level {
                fronts.push(Vec::new());
            }
            *nf = (*nf).max(level + 1);
            fronts[level].push(i);
        };
        for p in 0..size {
            for q in p + 1..size {
                let (fp, fq) = (pool.f(p), pool.f(q));
                if constrained_dominates(fp, pool.cv[p], fq, pool.cv[q]) {
                    self.dominated[p].push(q);
                    self.count[q] += 1;
                } else if constrained_dominates(fq, pool.cv[q], fp, pool.cv[p]) {
                    self.dominated[q].push(p);
                    self.count[p] += 1;
                }
            }
        }
        for p in 0..size {
            if self.count[p] == 0 {
                self.rank[p] = 0;
                push(&mut self.fronts, &mut n_fronts, 0, p);
            }
        }
        let mut level = 0;
        while level < n_fronts {
            let mut i = 0;
            while i < self.fronts[level].len() {
                let p = self.fronts[level][i];
                for k in 0..self.dominated[p].len() {
                    let q = self.dominated[p][k];
                    self.count[q] -= 1;
                    if self.count[q] == 0 {
                        self.rank[q] = level + 1;
                        push(&mut self.fronts, &mut n_fronts, level + 1, q);
                    }
                }
                i += 1;
            }
            level += 1;
        }
        self.fronts.truncate(n_fronts);
        self.crowding.clear();
        self.crowding.resize(size, 0.0);
        for fi in 0..self.fronts.len() {
            crowding_into(pool, &self.fronts[fi], &mut self.crowding, &mut self.order);
        }
    }
}

/// Crowding distance of the members `front` of `pool`, written into `out[member]`.
fn crowding_into(pool: &Pool, front: &[usize], out: &mut [f64], order: &mut Vec<usize>) {
    for &i in front {
        out[i] = 0.0;
    }
    if front.len() <= 2 {
        for &i in front {
            out[i] = f64::INFINITY;
        }
        return;
    }
    for m in 0..pool.n_obj {
        order.clear();
        order.extend_from_slice(front);
        order.sort_by(|&a, &b| pool.f(a)[m].total_cmp(&pool.f(b)[m]).then(a.cmp(&b)));
        let lo = pool.f(order[0])[m];
        let hi = pool.f(order[order.len() - 1])[m];
        out[order[0]] = f64::INFINITY;
        out[order[order.len() - 1]] = f64::INFINITY;
        let span = hi - lo;
        if span <= 0.0 || !span.is_finite() {
            continue;
        }
        for w in 1..order.len() - 1 {
            let i = order[w];
            if out[i].is_finite() {
                out[i] += (pool.f(order[w + 1])[m] - pool.f(order[w - 1])[m]) / span;
            }
        }
    }
}

/// Crowding distances of a set of objective vectors, all in one front (exposed for tests and reuse).
pub fn crowding_distance(objectives: &[Vec<f64>]) -> Vec<f64> {
    if objectives.is_empty() {
        return vec![];
    }
    let no = objectives[0].len();
    let mut pool = Pool::new(objectives.len(), 1, no, 0);
    for (i, f) in objectives.iter().enumerate() {
        pool.f[i * no..(i + 1) * no].copy_from_slice(f);
    }
    let front: Vec<usize> = (0..objectives.len()).collect();
    let mut out = vec![0.0; objectives.len()];
    crowding_into(&pool, &front, &mut out, &mut Vec::new());
    out
}

/// Non-dominated sort of objective vectors with violations (constraint-domination); returns the fronts as
/// index lists, best first.
pub fn non_dominated_sort(objectives: &[Vec<f64>], violations: &[f64]) -> Vec<Vec<usize>> {
    if objectives.is_empty() {
        return vec![];
    }
    let no = objectives[0].len();
    let mut pool = Pool::new(objectives.len(), 1, no, 0);
    for (i, f) in objectives.iter().enumerate() {
        pool.f[i * no..(i + 1) * no].copy_from_slice(f);
        pool.cv[i] = violations[i];
    }
    let mut w = SortWork::default();
    w.sort(&pool, objectives.len());
    w.fronts
}

/// Bounded simulated binary crossover of `p1`, `p2` into `c1`, `c2` (Deb's reference implementation).
fn sbx(
    rng: &mut ChaCha8Rng,
    p1: &[f64],
    p2: &[f64],
    c1: &mut [f64],
    c2: &mut [f64],
    lo: &[f64],
    hi: &[f64],
    prob: f64,
    eta: f64,
) {
    c1.copy_from_slice(p1);
    c2.copy_from_slice(p2);
    if rng.random::<f64>() > prob {
        return;
    }
    for k in 0..p1.len() {
        if rng.random::<f64>() > 0.5 {
            continue;
        }
        if (p1[k] - p2[k]).abs() <= 1e-14 {
            continue;
        }
        let (y1, y2) = if p1[k] < p2[k] { (p1[k], p2[k]) } else { (p2[k], p1[k]) };
        let (yl, yu) = (lo[k], hi[k]);
        let u: f64 = rng.random();
        let spread = |beta: f64| {
            let alpha = 2.0 - beta.powf(-(eta + 1.0));
            if u <= 1.0 / alpha {
                (u * alpha).powf(1.0 / (eta + 1.0))
            } else {
                (1.0 / (2.0 - u * alpha)).powf(1.0 / (eta + 1.0))
            }
        };
        let betaq1 = spread(1.0 + 2.0 * (y1 - yl) / (y2 - y1));
        let mut v1 = 0.5 * ((y1 + y2) - betaq1 * (y2 - y1));
        let betaq2 = spread(1.0 + 2.0 * (yu - y2) / (y2 - y1));
        let mut v2 = 0.5 * ((y1 + y2) + betaq2 * (y2 - y1));
        v1 = v1.clamp(yl, yu);
        v2 = v2.clamp(yl, yu);
        if rng.random::<f64>() <= 0.5 {
            c1[k] = v2;
            c2[k] = v1;
        } else {
            c1[k] = v1;
            c2[k] = v2;
        }
    }
}

/// Bounded polynomial mutation in place (Deb's reference implementation).
fn polynomial_mutation(rng: &mut ChaCha8Rng, x: &mut [f64], lo: &[f64], hi: &[f64], prob: f64, eta: f64) {
    let mut_pow = 1.0 / (eta + 1.0);
    for k in 0..x.len() {
        if rng.random::<f64>() > prob {
            continue;
        }
        let (yl, yu) = (lo[k], hi[k]);
        let span = yu - yl;
        if span <= 0.0 {
            continue;
        }
        let y = x[k];
        let d1 = (y - yl) / span;
        let d2 = (yu - y) / span;
        let u: f64 = rng.random();
        let deltaq = if u <= 0.5 {
            let xy = 1.0 - d1;
            let val = 2.0 * u + (1.0 - 2.0 * u) * xy.powf(eta + 1.0);
            val.powf(mut_pow) - 1.0
        } else {
            let xy = 1.0 - d2;
            let val = 2.0 * (1.0 - u) + 2.0 * (u - 0.5) * xy.powf(eta + 1.0);
            1.0 - val.powf(mut_pow)
        };
        x[k] = (y + deltaq * span).clamp(yl, yu);
    }
}

/// Binary tournament by (rank, crowding), ties broken by a coin flip.
fn tournament(rng: &mut ChaCha8Rng, n: usize, rank: &[usize], crowd: &[f64]) -> usize {
    let a = rng.random_range(0..n);
    let b = rng.random_range(0..n);
    let coin = rng.random::<bool>();
    if rank[a] != rank[b] {
        return if rank[a] < rank[b] { a } else { b };
    }
    if crowd[a] != crowd[b] {
        return if crowd[a] > crowd[b] { a } else { b };
    }
    if coin {
        a
    } else {
        b
    }
}

/// Run NSGA-II on `problem`.
pub fn nsga2<P: MultiObjectiveProblem + Sync + ?Sized>(
    problem: &P,
    opts: &Nsga2Options,
) -> Result<Nsga2Result, Nsga2Error> {
    let (nv, no, nc) = (problem.n_var(), problem.n_obj(), problem.n_constr());
    let np = opts.pop_size;
    if np < 4 || !np.is_multiple_of(2) {
        return Err(Nsga2Error::PopulationSize(np));
    }
    if nv == 0 || no == 0 {
        return Err(Nsga2Error::EmptyProblem { n_var: nv, n_obj: no });
    }
    let pm = opts.mutation_prob.unwrap_or(1.0 / nv as f64);
    for (name, value) in [("crossover_prob", opts.crossover_prob), ("mutation_prob", pm)] {
        if !(0.0..=1.0).contains(&value) {
            return Err(Nsga2Error::Probability { name, value });
        }
    }
    let mut lo = vec![0.0; nv];
    let mut hi = vec![0.0; nv];
    for k in 0..nv {
        let (a, b) = problem.bounds(k);
        if !(a.is_finite() && b.is_finite() && a <= b) {
            return Err(Nsga2Error::InvalidBounds { index: k, lo: a, hi: b });
        }
        lo[k] = a;
        hi[k] = b;
    }
    for (index, x) in opts.initial_population.iter().enumerate() {
        if x.len() != nv {
            return Err(Nsga2Error::InitialLength { index, expected: nv, got: x.len() });
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);

    // Parents occupy slots 0..np of `pool`, offspring np..2np; survival copies into `next`.
    let mut pool = Pool::new(2 * np, nv, no, nc);
    let mut next = Pool::new(2 * np, nv, no, nc);
    for i in 0..np {
        if let Some(x) = opts.initial_population.get(i) {
            for k in 0..nv {
                pool.x[i * nv + k] = x[k].clamp(lo[k], hi[k]);
            }
            continue;
        }
        for k in 0..nv {
            pool.x[i * nv + k] = if lo[k] == hi[k] { lo[k] } else { rng.random_range(lo[k]..hi[k]) };
        }
    }
    pool.evaluate(problem, 0..np, opts.parallel);
    let mut evaluations = np;
    let mut work = SortWork::default();
    work.sort(&pool, np);
    let mut rank = work.rank.clone();
    let mut crowd = work.crowding.clone();
    let mut stats = Vec::new();
    let mut c1 = vec![0.0; nv];
    let mut c2 = vec![0.0; nv];
    let mut chosen: Vec<usize> = Vec::with_capacity(np);

    for gen in 0..opts.generations {
        // Offspring.
        let mut slot = np;
        while slot < 2 * np {
            let a = tournament(&mut rng, np, &rank, &crowd);
            let b = tournament(&mut rng, np, &rank, &crowd);
            sbx(&mut rng, pool.x(a), pool.x(b), &mut c1, &mut c2, &lo, &hi, opts.crossover_prob, opts.crossover_eta);
            polynomial_mutation(&mut rng, &mut c1, &lo, &hi, pm, opts.mutation_eta);
            polynomial_mutation(&mut rng, &mut c2, &lo, &hi, pm, opts.mutation_eta);
            pool.x[slot * nv..(slot + 1) * nv].copy_from_slice(&c1);
            pool.x[(slot + 1) * nv..(slot + 2) * nv].copy_from_slice(&c2);
            slot += 2;
        }
        pool.evaluate(problem, np..2 * np, opts.parallel);
        evaluations += np;

        // Survival: whole fronts, then the least crowded of the last front.
        work.sort(&pool, 2 * np);
        chosen.clear();
        for front in &work.fronts {
            if chosen.len() + front.len() <= np {
                chosen.extend_from_slice(front);
            } else {
                let mut last = front.clone();
                last.sort_by(|&a, &b| work.crowding[b].total_cmp(&work.crowding[a]).then(a.cmp(&b)));
                chosen.extend_from_slice(&last[..np - chosen.len()]);
            }
            if chosen.len() == np {
                break;
            }
        }
        // Survivors keep the rank and crowding computed in the combined population, as in Deb's code and
        // pymoo (ranks are the same within the survivors, since whole better fronts survive).
        for (dst, &src) in chosen.iter().enumerate() {
            next.copy_from(dst, &pool, src);
            rank[dst] = work.rank[src];
            crowd[dst] = work.crowding[src];
        }
        std::mem::swap(&mut pool, &mut next);

        if opts.record_stats {
            stats.push(generation_stats(gen + 1, &pool, np, &rank, opts.hv_reference));
        }
    }

    let population: Vec<Individual> = (0..np)
        .map(|i| Individual {
            x: pool.x(i).to_vec(),
            f: pool.f(i).to_vec(),
            g: pool.g[i * nc..(i + 1) * nc].to_vec(),
            violation: pool.cv[i],
            rank: rank[i],
            crowding: crowd[i],
        })
        .collect();
    let mut front: Vec<Individual> = population.iter().filter(|p| p.rank == 0).cloned().collect();
    front.sort_by(|a, b| a.f[0].total_cmp(&b.f[0]).then(a.f.last().unwrap().total_cmp(b.f.last().unwrap())));
    Ok(Nsga2Result { population, front, stats, evaluations, seed: opts.seed })
}

fn generation_stats(
    generation: usize,
    pool: &Pool,
    np: usize,
    rank: &[usize],
    hv_reference: Option<[f64; 2]>,
) -> GenerationStats {
    let mut ideal = vec![f64::NAN; pool.n_obj];
    let mut n_feasible = 0;
    let mut min_violation = f64::INFINITY;
    for i in 0..np {
        min_violation = min_violation.min(pool.cv[i]);
        if pool.cv[i] <= 0.0 {
            n_feasible += 1;
            for (m, v) in pool.f(i).iter().enumerate() {
                if ideal[m].is_nan() || *v < ideal[m] {
                    ideal[m] = *v;
                }
            }
        }
    }
    GenerationStats {
        generation,
        n_feasible,
        first_front_size: rank.iter().filter(|&&r| r == 0).count(),
        min_violation,
        ideal,
        hypervolume: hv_reference.filter(|_| pool.n_obj == 2).map(|r| {
            let pts: Vec<[f64; 2]> =
                (0..np).filter(|&i| rank[i] == 0 && pool.cv[i] <= 0.0).map(|i| [pool.f(i)[0], pool.f(i)[1]]).collect();
            hypervolume_2d(&pts, r)
        }),
    }
}

/// Exact hypervolume of a set of 2-D points (minimisation) with respect to `reference`: the area dominated
/// by the points and bounded by the reference. Points not strictly better than the reference in both
/// objectives contribute nothing; dominated points and duplicates are harmless.
pub fn hypervolume_2d(points: &[[f64; 2]], reference: [f64; 2]) -> f64 {
    let mut pts: Vec<[f64; 2]> =
        points.iter().copied().filter(|p| p[0] < reference[0] && p[1] < reference[1]).collect();
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    let mut area = 0.0;
    let mut level = reference[1];
    for p in pts {
        if p[1] < level {
            area += (reference[0] - p[0]) * (level - p[1]);
            level = p[1];
        }
    }
    area
}

/// Objectives of a front as 2-D points (errors unless every member has exactly two objectives).
pub fn front_points_2d(front: &[Individual]) -> Result<Vec<[f64; 2]>, Nsga2Error> {
    front
        .iter()
        .map(|p| match p.f.as_slice() {
            [a, b] => Ok([*a, *b]),
            f => Err(Nsga2Error::ObjectiveCount { what: "2-D front", expected: 2, got: f.len() }),
        })
        .collect()
}

/// Min-max normalisation of each objective over the set (constant objectives map to 0).
fn normalise(objectives: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let no = objectives[0].len();
    let mut lo = vec![f64::INFINITY; no];
    let mut hi = vec![f64::NEG_INFINITY; no];
    for f in objectives {
        for m in 0..no {
            lo[m] = lo[m].min(f[m]);
            hi[m] = hi[m].max(f[m]);
        }
    }
    objectives
        .iter()
        .map(|f| (0..no).map(|m| if hi[m] > lo[m] { (f[m] - lo[m]) / (hi[m] - lo[m]) } else { 0.0 }).collect())
        .collect()
}

/// Knee of a bi-objective front: after min-max normalisation, the point farthest from the line through the
/// two extremes, on the side of the ideal point. Returns the index into `objectives`. With fewer than three
/// points (or a front that is a straight line) it returns the extreme with the smaller first objective.
pub fn knee_point(objectives: &[Vec<f64>]) -> Result<usize, Nsga2Error> {
    if objectives.is_empty() {
        return Err(Nsga2Error::EmptyFront);
    }
    if let Some(f) = objectives.iter().find(|f| f.len() != 2) {
        return Err(Nsga2Error::ObjectiveCount { what: "knee_point", expected: 2, got: f.len() });
    }
    let z = normalise(objectives);
    let by = |m: usize| {
        (0..z.len()).min_by(|&a, &b| z[a][m].total_cmp(&z[b][m]).then(z[a][1 - m].total_cmp(&z[b][1 - m]))).unwrap()
    };
    let (a, b) = (by(0), by(1)); // extreme best in f1 (top left), extreme best in f2 (bottom right)
    let (pa, pb) = (&z[a], &z[b]);
    let (dx, dy) = (pb[0] - pa[0], pb[1] - pa[1]);
    let len = (dx * dx + dy * dy).sqrt();
    if len == 0.0 {
        return Ok(a);
    }
    // Signed distance, positive towards the ideal (origin) side of the line from a to b.
    let mut best = a;
    let mut best_d = 0.0;
    for (i, p) in z.iter().enumerate() {
        let d = -(dx * (p[1] - pa[1]) - dy * (p[0] - pa[0])) / len;
        if d > best_d {
            best_d = d;
            best = i;
        }
    }
    Ok(best)
}

/// Weighted choice: the index minimising `sum_m w_m * f~_m` with `f~` the min-max normalised objectives.
pub fn weighted_choice(objectives: &[Vec<f64>], weights: &[f64]) -> Result<usize, Nsga2Error> {
    if objectives.is_empty() {
        return Err(Nsga2Error::EmptyFront);
    }
    if let Some(f) = objectives.iter().find(|f| f.len() != weights.len()) {
        return Err(Nsga2Error::ObjectiveCount { what: "weighted_choice", expected: weights.len(), got: f.len() });
    }
    let z = normalise(objectives);
    let score = |p: &Vec<f64>| p.iter().zip(weights).map(|(a, w)| a * w).sum::<f64>();
    Ok((0..z.len()).min_by(|&a, &b| score(&z[a]).total_cmp(&score(&z[b])).then(a.cmp(&b))).unwrap())
}

#[cfg(test)]
#[path = "nsga2_tests.rs"]
mod tests;
