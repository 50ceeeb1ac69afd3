"""What N muscles cost (issue 16). Run: .venv/bin/python bench/bench_muscles.py

For N = 1, 2, 4, 6 muscles (the paper's rod; N = 4 is rigs/sim_2section.toml, N = 6 three
sections of two, N = 1 one muscle over the whole rod) at n = 30: the QP's time per period
(OSQP update + solve, median and p99 over 600 periods of random states), the statics' time from
the hanging rod, and the chain plant's real-time factor holding a pressure vector at 30 Hz
periods. Prints a markdown table for bench/README.md.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from core.controller import QPController  # noqa: E402
from core.plant import Plant  # noqa: E402
from core.statics import StaticsSolver  # noqa: E402
from tests.core.test_n_muscles import _rig_of  # noqa: E402  (the same rigs the tests check)


def qp_times(rig, rng) -> np.ndarray:
    solver = StaticsSolver(rig)
    shapes = [solver.solve(rng.choice([0.0, 3e3, 10e3, 25e3], size=rig.n_muscles)).theta
              for _ in range(8)]
    ctrl = QPController(rig)
    out = []
    for i in range(600):
        a, b = shapes[rng.integers(len(shapes))], shapes[rng.integers(len(shapes))]
        theta = 0.5 * (a + b) + rng.normal(0.0, 0.01, a.shape)
        t0 = time.perf_counter()
        res = ctrl.solve(theta, b)
        dt = time.perf_counter() - t0
        if i >= 50 and res.solved:  # after OSQP's first factorisations
            out.append(dt)
    return np.array(out) * 1e6


def statics_ms(rig, rng) -> float:
    solver = StaticsSolver(rig)
    times = []
    for _ in range(15):
        p = rng.uniform(0.0, 30e3, size=rig.n_muscles)
        t0 = time.perf_counter()
        solver.solve(p)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def plant_factor(rig) -> float:
    plant = Plant(rig)
    p = np.where(np.arange(rig.n_muscles) % 2 == 0, 10e3, 0.0)
    plant.settle(p, duration_s=5.0, dt=1 / 30)
    t0 = time.perf_counter()
    for _ in range(300):
        plant.step(1 / 30, p)
    return 10.0 / (time.perf_counter() - t0)


def main() -> None:
    rng = np.random.default_rng(0)
    print("| N muscles | QP per period: median, p99 (µs) | statics from the hanging rod, "
          "median (ms) | plant holding, real-time factor |")
    print("|---|---|---|---|")
    for n in (1, 2, 4, 6):
        rig = _rig_of(n)
        t = qp_times(rig, rng)
        print(f"| {n} | {np.median(t):.0f}, {np.percentile(t, 99):.0f} | "
              f"{statics_ms(rig, rng):.2f} | {plant_factor(rig):.0f}× |")


if __name__ == "__main__":
    main()
