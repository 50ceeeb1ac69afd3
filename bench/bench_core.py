"""Physics and controller benchmarks (issues 2 and 3). Run: .venv/bin/python bench/bench_core.py

Prints the figures recorded in bench/README.md: statics solve time on the 5x5 pressure grid, the
plant's real-time factor, and the QP's solve time (median, p99) at 10, 30 and 100 nodes with the
same problem through a generic path (scipy's bounded least squares on the lifted problem) and
the pressures' distance to the exact reduced oracle.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import lsq_linear

from core.controller import QPController, reduced_oracle
from core.params import load_rig
from core.plant import Plant
from core.statics import StaticsSolver


def bench_statics(rig) -> None:
    solver = StaticsSolver(rig)
    times = []
    for _ in range(3):
        for p1 in np.linspace(0, 30e3, 5):
            for p2 in np.linspace(0, 30e3, 5):
                t0 = time.perf_counter()
                solver.solve((p1, p2))
                times.append(time.perf_counter() - t0)
    t = np.array(times) * 1e3
    print(f"statics 5x5 grid, n=30: median {np.median(t):.2f} ms, p99 {np.percentile(t, 99):.2f}"
          f" ms, max {t.max():.2f} ms ({len(t)} solves)")


def bench_plant(rig) -> None:
    for label, pressures in (("hold 10 kPa", (10e3, 0.0)), ("step 0->30 kPa", (30e3, 0.0))):
        plant = Plant(rig)
        if label.startswith("hold"):
            plant.settle(pressures, duration_s=5.0, dt=1 / 30)
        t0 = time.perf_counter()
        sim = 10.0
        for _ in range(int(sim * 30)):
            plant.step(1 / 30, pressures)
        wall = time.perf_counter() - t0
        print(f"plant n=30 at 30 Hz steps, {label}: real-time factor {sim / wall:.0f}x "
              f"({wall / (sim * 30) * 1e3:.2f} ms per 33 ms step)")


def _generic(prob):
    """The same scaled QP as bounded linear least squares in (p, kappa) (lifted form)."""
    n = prob.e.size
    sw = np.sqrt(prob.w)
    a = np.zeros((2 * n + 2, n + 2))
    a[:n, :2] = sw[:, None] * prob.bs
    a[:n, 2:] = np.diag(sw * prob.e)
    a[n:2 * n, 2:] = np.diag(np.sqrt(prob.lam) * sw)
    a[2 * n:, :2] = np.sqrt(prob.mu) * np.eye(2)
    b = np.concatenate([-sw * prob.c, np.sqrt(prob.lam) * sw, [0.0, 0.0]])
    lo = np.concatenate([[0, 0], np.ones(n)])
    hi = np.concatenate([[1, 1], np.full(n, prob.kappa_max)])
    return lsq_linear(a, b, bounds=(lo, hi), tol=1e-12, method="bvls").x


def bench_qp(rig) -> None:
    for n in (10, 30, 100):
        statics = StaticsSolver(rig, n_nodes=n)
        ctrl = QPController(rig, n_nodes=n)
        target = statics.solve((20e3, 0.0)).theta
        rng = np.random.default_rng(0)
        # A closed-loop-like sequence: shapes along a pressure ramp toward the target, noisy.
        states = [statics.solve((p, 0.0)).theta + rng.normal(0, 0.005, n)
                  for p in np.linspace(0, 25e3, 120)]
        # Pass 1 times OSQP alone, as the loop runs it; pass 2 checks it against the oracle and
        # times the generic path (interleaving them would put their cache misses in OSQP's p99).
        t_osqp, its, results = [], [], []
        for th in states:
            res = ctrl.solve(th, target)
            t_osqp.append(res.solve_time_s)
            its.append(res.iterations)
            results.append(res)
        t_gen, err, gen_err = [], [], []
        for th, res in zip(states, results, strict=True):
            prob = ctrl.problem(th, target)
            t0 = time.perf_counter()
            x = _generic(prob)
            t_gen.append(time.perf_counter() - t0)
            p_opt, _ = reduced_oracle(prob)
            err.append(np.max(np.abs(p_opt * prob.p_max_pa - res.pressures_pa)))
            gen_err.append(np.max(np.abs(p_opt - x[:2]) * prob.p_max_pa))
        o, g = np.array(t_osqp) * 1e6, np.array(t_gen) * 1e6
        print(f"QP n={n:3d}: OSQP step median {np.median(o):.0f} us, p99 "
              f"{np.percentile(o, 99):.0f} us, iterations median {np.median(its):.0f}; "
              f"generic (scipy BVLS) median {np.median(g):.0f} us -> ratio "
              f"{np.median(g) / np.median(o):.1f}x; |P - oracle| max OSQP {max(err):.2f} Pa, "
              f"generic {max(gen_err):.2f} Pa")


if __name__ == "__main__":
    rig = load_rig()
    bench_statics(rig)
    bench_plant(rig)
    bench_qp(rig)
