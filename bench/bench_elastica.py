"""The Cosserat plant's cost (issue 21). Run: .venv/bin/python bench/bench_elastica.py

CPU seconds per simulated second (time.process_time, one process) of ``ElasticaPlant`` at 30
elements (the default), holding 20 kPa on muscle 1 from rest at 1/30 s periods, and a cProfile
breakdown of the same run: how much of it is PyElastica's own step and how much is ours (the
muscle forcing, the regulator, the theta read). The aim (issue 21) is 1.5 CPU-s per simulated s
on one core of the shared box. Results go in bench/README.md.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time

from core.params import load_rig
from core.plants import make_plant


def cpu_per_sim_s(n_elements: int, sim_s: float, pressure_pa: float) -> tuple[float, float]:
    rig = load_rig()
    plant = make_plant("elastica", rig, n_elements)
    periods = int(round(sim_s * 30))
    c0, w0 = time.process_time(), time.perf_counter()
    for _ in range(periods):
        plant.step(1 / 30, (pressure_pa, 0.0))
        plant.theta  # noqa: B018 - the loop reads the shape every period
    return (time.process_time() - c0) / sim_s, (time.perf_counter() - w0) / sim_s


def profile(n_elements: int, sim_s: float, pressure_pa: float, top: int) -> str:
    rig = load_rig()
    plant = make_plant("elastica", rig, n_elements)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(int(round(sim_s * 30))):
        plant.step(1 / 30, (pressure_pa, 0.0))
        plant.theta  # noqa: B018
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(top)
    return out.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--elements", type=int, nargs="+", default=[30])
    ap.add_argument("--sim-s", type=float, default=2.0)
    ap.add_argument("--pressure-kpa", type=float, default=20.0)
    ap.add_argument("--profile", action="store_true", help="print a cProfile breakdown too")
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args()
    p = args.pressure_kpa * 1e3
    make_plant("elastica", load_rig(), 4).step(1 / 30, (0.0, 0.0))  # numba's JIT, not timed
    for n in args.elements:
        rig = load_rig()
        plant = make_plant("elastica", rig, n)
        cpu, wall = cpu_per_sim_s(n, args.sim_s, p)
        steps = 1.0 / plant.time_step_s
        print(f"elastica n={n}: {cpu:.2f} CPU-s per simulated s ({wall:.2f} wall s), "
              f"time step {plant.time_step_s * 1e6:.1f} us, {steps:.0f} steps per simulated s, "
              f"{cpu / steps * 1e6:.1f} CPU-us per step")
    if args.profile:
        print(profile(args.elements[0], min(args.sim_s, 1.0), p, args.top))


if __name__ == "__main__":
    main()
