#!/usr/bin/env python3
"""Time pymoo's NSGA-II on Song et al.'s abdominal problem, the one `cargo bench --bench plan_abdominal` solves.

Reads the problem that bench writes (target/plan_abdominal_problem.json: the precomputed geometry of
`plan::abdominal::Geometry` for the paper's typical patient, the Scheme I/II seeds, Table 2's bounds, our front)
and implements the same objectives (GDI, eq. 8, with the closed-form tcv; CI, eq. 9) and the same 21 constraints
in numpy, vectorised over the population. First it re-evaluates our (Rust) front with this independent code and
reports the largest difference; then it runs pymoo's NSGA-II with population 100 for 250 generations (pymoo's
defaults: SBX eta 15 p 0.9, PM eta 20, duplicate elimination on), the first generation seeded with the same two
schemes as ours, and prints seconds (min and median of --repeats runs after a warm-up) and the hypervolume of
its feasible front with respect to the same reference point.
Usage: cargo bench --bench plan_abdominal; python3 bench/pymoo_song.py [--repeats 3] [--seed 1]
"""
import argparse
import json
import pathlib
import statistics
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent


def load():
    p = ROOT / "target" / "plan_abdominal_problem.json"
    return json.loads(p.read_text())


class Song:
    def __init__(self, geo):
        self.g = geo
        self.S = np.array(geo["samples"])  # (M, 3)

    def arm(self, base, t):
        g = self.g
        t2, t3, t4 = t[:, 0], t[:, 1], t[:, 2]
        t23 = t2 + t3
        psi = t23 + t4
        p4x = base[0] + g["a2"] * np.cos(t2) + g["a3"] * np.cos(t23)
        p4y = base[1] + g["a2"] * np.sin(t2) + g["a3"] * np.sin(t23)
        rx = p4x - g["l4"] * np.sin(psi)
        ry = p4y + g["l4"] * np.cos(psi)
        c, s = g["ell_centre"], g["ell_semi"]
        level = ((rx - c[0]) / s[0]) ** 2 + ((ry - c[1]) / s[1]) ** 2
        z = c[2] + s[2] * np.sqrt(np.maximum(0.0, 1.0 - level))
        rcm = np.stack([rx, ry, z], axis=1)
        j4 = np.stack([p4x, p4y, z + g["drop"]], axis=1)
        ln = np.hypot(g["l4"], g["drop"])
        axis = np.stack([-g["l4"] * np.sin(psi) / ln, g["l4"] * np.cos(psi) / ln, np.full_like(psi, -g["drop"] / ln)], axis=1)
        return rcm, j4, 0.5 * (rcm + j4), axis, level

    def reach_gdi(self, rcm, axis):
        v = self.S[None, :, :] - rcm[:, None, :]
        d = np.linalg.norm(v, axis=2)
        c = np.clip(np.einsum("nmk,nk->nm", v, axis) / d, -1.0, 1.0)
        r2 = (d / self.g["characteristic_length"]) ** 2
        s1 = np.sqrt(1.0 + r2 * (1.0 - c * c))
        s2 = np.sqrt(1.0 + r2)
        mu = (1.0 + s1 + s2) / 3.0
        sigma = np.sqrt(((1.0 - mu) ** 2 + (s1 - mu) ** 2 + (s2 - mu) ** 2) / 3.0)
        tcv = (mu + 1.0) / sigma
        return -tcv.mean(axis=1), d.min(axis=1), d.max(axis=1)

    def angles(self, left, right, centre):
        u = np.array(self.g["umbilicus"])
        l = left - centre
        r = right - centre
        e = np.broadcast_to(u - centre, l.shape)
        l = l / np.linalg.norm(l, axis=1, keepdims=True)
        r = r / np.linalg.norm(r, axis=1, keepdims=True)
        e = e / np.linalg.norm(e, axis=1, keepdims=True)
        n = np.cross(l, r)
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        ep = e - n * np.sum(n * e, axis=1, keepdims=True)

        def ang(a, b):
            return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))

        return ang(l, r), ang(ep, l), ang(ep, r)

    def evaluate(self, X):
        g = self.g
        rl, jl, ml, al, levl = self.arm(g["base_left"], X[:, 0:3])
        rr, jr, mr, ar, levr = self.arm(g["base_right"], X[:, 3:6])
        gl, dminl, dmaxl = self.reach_gdi(rl, al)
        gr, dminr, dmaxr = self.reach_gdi(rr, ar)
        he = np.zeros(len(X))
        ic = np.zeros(len(X))
        for c in g["centres"]:
            pm, pl, pr = self.angles(rl, rr, np.array(c))
            he += np.abs(pr - pl) / 2.0
            ic += np.abs(pm - g["psi_m"]) / 2.0
        ci = np.degrees(g["lambda"][0] * he + g["lambda"][1] * ic)
        F = np.stack([0.5 * (gl + gr), ci], axis=1)
        Rl, Rr = g["rect_left"], g["rect_right"]
        u = np.array(g["umbilicus"])
        k = min(g["ell_semi"][0], g["ell_semi"][1])
        dl = np.hypot(rl[:, 0] - u[0], rl[:, 1] - u[1])
        dr = np.hypot(rr[:, 0] - u[0], rr[:, 1] - u[1])
        me = np.array(g["endoscope_link4_midpoint"])
        sp, d7 = g["spacing"], g["d7_range"]
        G = np.stack([
            Rl[0][0] - rl[:, 0], rl[:, 0] - Rl[0][1], Rl[1][0] - rl[:, 1], rl[:, 1] - Rl[1][1],
            Rr[0][0] - rr[:, 0], rr[:, 0] - Rr[0][1], Rr[1][0] - rr[:, 1], rr[:, 1] - Rr[1][1],
            (levl - 1.0) * k, (levr - 1.0) * k,
            sp[0] - dl, dl - sp[1], sp[0] - dr, dr - sp[1],
            g["link4_min"] - np.linalg.norm(ml - me, axis=1),
            g["link4_min"] - np.linalg.norm(mr - me, axis=1),
            g["link4_lr_min"] - np.linalg.norm(ml - mr, axis=1),
            d7[0] - dminl, dmaxl - d7[1], d7[0] - dminr, dmaxr - d7[1],
        ], axis=1)
        return F, G


def hv2d(F, ref):
    pts = sorted([tuple(f) for f in F if f[0] < ref[0] and f[1] < ref[1]])
    area, level = 0.0, ref[1]
    for a, b in pts:
        if b < level:
            area += (ref[0] - a) * (level - b)
            level = b
    return area


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    data = load()
    song = Song(data["geometry"])

    front = data["rust_front"]
    X = np.array([m[0] for m in front])
    F, G = song.evaluate(X)
    ours = np.array([m[1] for m in front])
    print(f"re-evaluating our {len(front)}-member front in numpy: max |dGDI| {np.abs(F[:, 0] - ours[:, 0]).max():.2e}, "
          f"max |dCI| {np.abs(F[:, 1] - ours[:, 1]).max():.2e} deg, max g {G.max():.3e} mm (feasible <= 0)")

    import pymoo
    from pymoo.algorithms.moo.nsga2 import NSGA2
    from pymoo.core.problem import Problem
    from pymoo.optimize import minimize

    lo = np.array([b[0] for b in data["bounds"]])
    hi = np.array([b[1] for b in data["bounds"]])

    class P(Problem):
        def __init__(self):
            super().__init__(n_var=6, n_obj=2, n_ieq_constr=21, xl=lo, xu=hi)

        def _evaluate(self, x, out, *a, **k):
            out["F"], out["G"] = song.evaluate(x)

    def run(seed):
        rng = np.random.default_rng(seed)
        init = np.vstack([np.array(data["seeds"]), lo + rng.random((98, 6)) * (hi - lo)])
        alg = NSGA2(pop_size=100, sampling=init)
        t0 = time.perf_counter()
        res = minimize(P(), alg, ("n_gen", 250), seed=seed, verbose=False)
        return time.perf_counter() - t0, res

    run(args.seed)
    times, res = [], None
    for i in range(args.repeats):
        t, res = run(args.seed + i)
        times.append(t)
    ref = data["hv_reference"]
    hv = hv2d(res.F, ref) if res.F is not None else 0.0
    print(f"pymoo {pymoo.__version__} NSGA-II on Song's problem pop=100 gen=250 ({args.repeats} runs)")
    print(f"seconds: min {min(times):.3f} median {statistics.median(times):.3f}")
    print(f"last run: {0 if res.F is None else len(res.F)} front points, HV{tuple(ref)} = {hv:.4f}; "
          f"ours: HV {data['rust_hypervolume']:.4f} in {data['rust_nsga2_seconds']:.3f} s (single run inside the bench)")


if __name__ == "__main__":
    main()
