"""Each controller's step time on a tracking trial (issue 37). Run:
.venv/bin/python bench/bench_controllers.py [--cycles 4] [--frequency-hz 0.2]
    [--controllers paper-p ilc horizon horizon:learn=true]

Drives core/controllers/tracking.py's procedure in lock-step with the chain twin (30 Hz, the
10 kPa shape and its mirror) for each controller and prints the compute time of its
``compute`` call as the procedure's budget rule counts it (own_time_s: wall time less the
thread's CPU wait, so other processes on a loaded box do not count), median, p99 and max,
against the budget (half the 33 ms period). The ilc's first cycle pays for its projectors
(N + 1 statics solves per phase bin), so its figures are given over all periods and over the
periods after the first cycle. A controller is named with its parameters as NAME:key=value,...
(``horizon:learn=true``).
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from core.controllers import procedure as proc_mod
from core.controllers.registry import choose
from core.controllers.tracking import tracking_procedure
from core.estimation import truth_estimate
from core.experiments import plant_trajectory
from core.params import load_rig
from core.plants import make_plant


def bench(label: str, cycles: float, frequency_hz: float) -> None:
    name, _, rest = label.partition(":")
    params = dict(kv.split("=", 1) for kv in rest.split(",") if kv)
    rig = load_rig(None)
    traj = plant_trajectory(rig, (10e3, 0.0), (0.0, 10e3), frequency_hz, cycles / frequency_hz)
    proc = tracking_procedure(choose(name, params), rig, rig.controller, traj)
    proc.prepare()
    plant = make_plant("chain", rig)
    rng = np.random.default_rng(0)
    dt = 1.0 / rig.controller.rate_hz
    times: list[tuple[float, float]] = []
    real = proc.controller.compute

    def timed(inp):
        t0 = proc_mod.own_time_s()
        out = real(inp)
        times.append((inp.t_s, proc_mod.own_time_s() - t0))
        return out

    proc.controller.compute = timed
    k = 0
    grid = proc.controller.qp.model.grid
    while True:
        t = k * dt
        est = truth_estimate(plant.grid, plant.theta, t, rng, 0.01, model_grid=grid)
        d = proc.step(est, t)
        if d.outcome is not None:
            break
        plant.step(dt, d.command_pa)
        k += 1
    t_s = np.array([a for a, _ in times])
    ms = np.array([b for _, b in times]) * 1e3
    after = ms[t_s >= 1.0 / frequency_hz]
    budget = 0.5 * dt * 1e3
    print(f"{label:8s} {len(ms)} calls: median {np.median(ms):.2f} ms, p99 "
          f"{np.percentile(ms, 99):.2f} ms, max {ms.max():.2f} ms; after cycle 1: median "
          f"{np.median(after):.2f}, p99 {np.percentile(after, 99):.2f}, max {after.max():.2f} "
          f"ms (budget {budget:.1f} ms); fallback: "
          f"{proc.end_summary and proc.end_summary.get('fallback')}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=float, default=4.0)
    ap.add_argument("--frequency-hz", type=float, default=0.2)
    ap.add_argument("--controllers", nargs="+",
                    default=["paper-p", "ilc", "horizon", "horizon:learn=true"])
    args = ap.parse_args()
    print(f"load average {os.getloadavg()}")
    for label in args.controllers:
        bench(label, args.cycles, args.frequency_hz)
    print(f"load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
