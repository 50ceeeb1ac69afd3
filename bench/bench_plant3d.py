"""The 3D chain twin's cost per step (core/plant3d.py, issue 38): the twin steps it every 5 ms,
the 30 Hz loop every 33 ms. Run:

    .venv/bin/python bench/bench_plant3d.py            # the table of bench/README.md
    .venv/bin/python bench/bench_plant3d.py --sim-s 2  # shorter

For 3 muscles (rigs/sim_ring3.toml) and 4 (ring_rig of rigs/sim.toml's muscle, at 90 deg from
0.3 rad), on the rig's own (round) backbone, 30 segments, from rest: a script of pressure
steps (one muscle, then two neighbours, then all but one; each held a third of the run), so
the arm swings, twists and holds. Each call of ``step(dt)`` is timed with
``time.perf_counter`` (wall time: the load shows in p99); the real-time factor is the simulated
time over the wall time of all calls. Also printed: Newton iterations and Jacobians per step,
halved sub-steps, and the tip's largest gap between dt = 5 ms and 33 ms runs in the first
second of the first swing (the stepper's accuracy at the loop's period). Nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from core.muscle_ring import load_rig3d
from core.params import load_rig
from core.plant3d import Plant3D
from core.rod3d import ring_rig

ROOT = Path(__file__).resolve().parent.parent


def _script(n_muscles: int, sim_s: float):
    """(until_s, pressures) steps: one muscle at 20 kPa, two neighbours at 10, all but the
    last at 8 kPa."""
    one = np.zeros(n_muscles)
    one[0] = 20e3
    two = np.zeros(n_muscles)
    two[:2] = 10e3
    most = np.full(n_muscles, 8e3)
    most[-1] = 0.0
    return [(sim_s / 3, one), (2 * sim_s / 3, two), (sim_s, most)]


def run(rig, layout, dt: float, sim_s: float) -> dict:
    plant = Plant3D(rig, layout)
    plant.step(dt, np.zeros(rig.n_muscles))  # warm-up (first calls of numpy / LAPACK)
    plant.reset()
    times, tips = [], []
    wall = 0.0
    for until, p in _script(rig.n_muscles, sim_s):
        while plant.time_s < until - 1e-9:
            t0 = time.perf_counter()
            plant.step(dt, p)
            el = time.perf_counter() - t0
            wall += el
            times.append(el)
            tips.append((plant.time_s, plant.tip_m))
    t = np.array(times)
    steps = len(t)
    return {
        "mean_ms": 1e3 * float(np.mean(t)),
        "p99_ms": 1e3 * float(np.percentile(t, 99)),
        "max_ms": 1e3 * float(np.max(t)),
        "rt_factor": sim_s / wall,
        "newton_per_step": plant.newton_iterations / steps,
        "jacobians_per_step": plant.jacobians / steps,
        "halved": plant.substeps_halved,
        "finite": bool(np.all(np.isfinite(plant.rotations))),
        "tips": tips,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-s", type=float, default=6.0, help="simulated seconds per run")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} "
          f"{os.getloadavg()[2]:.2f}, {args.sim_s:g} simulated s per run, 30 segments")
    base = load_rig(ROOT / "rigs" / "sim.toml")
    rigs = [("3 muscles", load_rig3d(ROOT / "rigs" / "sim_ring3.toml"), None),
            ("4 muscles", *ring_rig(base, 4, 0.3))]
    print("| rig | dt | mean | p99 | max | real time | Newton / step | Jacobians / step "
          "| halved |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, rig, layout in rigs:
        out = {}
        for dt in (0.005, 0.033):
            r = out[dt] = run(rig, layout, dt, args.sim_s)
            print(f"| {name} | {dt * 1e3:g} ms | {r['mean_ms']:.3f} ms | {r['p99_ms']:.3f} ms "
                  f"| {r['max_ms']:.2f} ms | {r['rt_factor']:.0f}x | "
                  f"{r['newton_per_step']:.2f} | {r['jacobians_per_step']:.2f} | "
                  f"{r['halved']} |", flush=True)
        # Over the first second of the swing only: the one-muscle shape it swings to is a
        # saddle on this backbone (docs/model.md), which the two runs leave at times set by
        # round-off (within 2 s at 20 kPa on four muscles).
        span = min(1.0, args.sim_s / 3)
        ft = np.array([s for s, _ in out[0.005]["tips"]])
        fx = np.array([x for _, x in out[0.005]["tips"]])
        gap = 0.0
        for s, x in out[0.033]["tips"]:
            if s <= span:
                ref = np.array([np.interp(s, ft, fx[:, a]) for a in range(3)])
                gap = max(gap, float(np.linalg.norm(x - ref)))
        print(f"  {name}: the tip's largest gap between dt = 33 ms and 5 ms in the first "
              f"{span:g} s (one muscle, 0 -> 20 kPa): {gap * 1e3:.1f} mm")

if __name__ == "__main__":
    main()
