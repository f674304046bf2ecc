#!/usr/bin/env python3
"""Time pymoo's NSGA-II on ZDT1 with the setting of `cargo bench --bench optim` (nsga2/zdt1_pop100_gen250_*).

ZDT1 with 30 variables, population 100, 250 generations, pymoo's defaults (SBX eta 15 p 0.9, polynomial
mutation eta 20 p 1/n, duplicate elimination on, as pymoo ships it). Installs pymoo with pip if missing.
Prints seconds per run (minimum and median of --repeats runs after one warm-up) and the final front's
hypervolume w.r.t. (1.1, 1.1). Usage: python3 bench/pymoo_nsga2.py [--repeats 5] [--seed 1]
"""
import argparse
import importlib
import statistics
import subprocess
import sys
import time


def ensure_pymoo():
    try:
        importlib.import_module("pymoo")
    except ImportError:
        subprocess.check_call([sys.executable, "-m", "pip", "install", "--quiet", "pymoo"])
        importlib.invalidate_caches()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    ensure_pymoo()

    import pymoo
    from pymoo.algorithms.moo.nsga2 import NSGA2
    from pymoo.indicators.hv import HV
    from pymoo.optimize import minimize
    from pymoo.problems import get_problem

    problem = get_problem("zdt1", n_var=30)

    def run(seed):
        algorithm = NSGA2(pop_size=100)
        t0 = time.perf_counter()
        res = minimize(problem, algorithm, ("n_gen", 250), seed=seed, verbose=False)
        return time.perf_counter() - t0, res

    run(args.seed)  # warm-up (imports, JIT-free but first-call overheads)
    times = []
    res = None
    for i in range(args.repeats):
        t, res = run(args.seed + i)
        times.append(t)
    hv = HV(ref_point=[1.1, 1.1])(res.F)
    print(f"pymoo {pymoo.__version__} NSGA-II ZDT1 n_var=30 pop=100 gen=250 ({args.repeats} runs)")
    print(f"seconds: min {min(times):.3f} median {statistics.median(times):.3f}")
    print(f"last run: {len(res.F)} front points, HV(1.1, 1.1) = {hv:.5f}")


if __name__ == "__main__":
    main()
