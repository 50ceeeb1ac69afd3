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


def _plant_run(rig, pressures, hold: bool, sim_s: float = 10.0) -> float:
    """Real-time factor of ``sim_s`` at 30 Hz periods: holding ``pressures`` from their
    equilibrium, or the first ``sim_s`` after a step to them from rest."""
    plant = Plant(rig)
    if hold:
        plant.settle(pressures, duration_s=5.0, dt=1 / 30)
    t0 = time.perf_counter()
    for _ in range(int(sim_s * 30)):
        plant.step(1 / 30, pressures)
    return sim_s / (time.perf_counter() - t0)


def _settling_time(rig, dt: float, pressure_pa: float, duration_s: float = 10.0) -> float:
    """When the tip was last more than 1 mm from where it ends, after a 0 -> P step."""
    plant = Plant(rig)
    tips, times = [], []
    for _ in range(int(round(duration_s / dt))):
        plant.step(dt, (pressure_pa, 0.0))
        tips.append(plant.points_m[-1].copy())
        times.append(plant.time_s)
    gap = np.linalg.norm(np.array(tips) - tips[-1], axis=1)
    outside = np.flatnonzero(gap > 1e-3)
    return times[outside[-1] + 1] if outside.size else 0.0


def bench_plant(rig) -> None:
    # Hold and step interleaved, three rounds, medians: the ratio is what the issue asks for,
    # and on a shared box both halves of it must see the same load.
    hold, step = [], []
    for _ in range(3):
        hold.append(_plant_run(rig, (10e3, 0.0), hold=True))
        step.append(_plant_run(rig, (30e3, 0.0), hold=False))
    h, s = float(np.median(hold)), float(np.median(step))
    print(f"plant n=30 at 30 Hz periods: holding 10 kPa {h:.0f}x real time "
          f"({1e3 / (30 * h):.2f} ms a period), the 10 s after 0->30 kPa {s:.0f}x "
          f"({1e3 / (30 * s):.2f} ms), ratio {s / h:.2f} (rounds: hold "
          f"{', '.join(f'{v:.0f}' for v in hold)}; step {', '.join(f'{v:.0f}' for v in step)})")
    for p in (5e3, 10e3, 20e3, 30e3):
        coarse, fine = _settling_time(rig, 1 / 30, p), _settling_time(rig, 1e-3, p)
        print(f"plant step 0->{p / 1e3:.0f} kPa, tip within 1 mm of its end after: "
              f"{coarse:.2f} s at 1/30 s periods, {fine:.2f} s at 1 ms "
              f"({(coarse - fine) / fine:+.1%})")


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
