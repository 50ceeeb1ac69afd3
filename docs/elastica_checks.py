"""The Cosserat plant against the exact statics, and what the regulators' slew does to a 30 kPa
step (docs/model.md, "The Cosserat plant"). Heavy: run it niced, in the background.

    .venv/bin/python docs/elastica_checks.py statics [--elements 30 50 100] [--pressures-kpa ...]
    .venv/bin/python docs/elastica_checks.py step [--elements 30]

``statics``: each pressure on muscle 1 from rest for ``--settle-s`` simulated seconds with the
air drag raised ``--drag-factor`` times (the equilibrium does not depend on the damping; the
settling does), then the tip against the statics on a 400-segment grid (the continuum limit of
the chain: it moves < 0.1 mm from 200 segments). ``step``: a sudden 30 kPa command through the
rig's regulators, and through "unprotected" ones (no slew limit, 1 ms lag), 2 s each.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import time
from pathlib import Path

import numpy as np

from core.params import load_rig
from core.plant_elastica import ElasticaPlant
from core.statics import StaticsSolver

OUT = Path(__file__).resolve().parent / "results"


def statics_table(elements: list[int], pressures_kpa: list[float], settle_s: float,
                  drag_factor: float, axial_scale: float = 1.0) -> list[dict]:
    rig = load_rig()
    damped = rig.replace(plant=dataclasses.replace(
        rig.plant, air_damping_n_s_m2=rig.plant.air_damping_n_s_m2 * drag_factor,
        shear_stiffness_scale=axial_scale, stretch_stiffness_scale=axial_scale))
    exact = StaticsSolver(rig, n_nodes=400)
    rows = []
    for n in elements:
        for p_kpa in pressures_kpa:
            p = (p_kpa * 1e3, 0.0)
            plant = ElasticaPlant(damped, n)
            t0 = time.perf_counter()
            plant.settle(p, duration_s=settle_s, dt=1 / 30)
            wall = time.perf_counter() - t0
            tip, ref = plant.points_m[-1], exact.solve(p).tip_m
            before = plant.points_m[-1].copy()
            plant.settle(p, duration_s=0.2, dt=1 / 30)
            row = {"elements": n, "pressure_kpa": p_kpa, "axial_stiffness_scale": axial_scale,
                   "tip_gap_mm": float(np.linalg.norm(tip - ref) * 1e3),
                   "tip_m": tip.round(5).tolist(), "exact_tip_m": ref.round(5).tolist(),
                   "still_moving_mm_per_s": float(np.linalg.norm(plant.points_m[-1] - before)
                                                  / 0.2 * 1e3),
                   "length_m": float(np.sum(np.linalg.norm(np.diff(plant.points_m, axis=0),
                                                           axis=1))),
                   "wall_s_per_sim_s": wall / settle_s}
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def step_table(n: int, duration_s: float = 2.0) -> list[dict]:
    rig = load_rig()
    bare = rig.replace(regulator=dataclasses.replace(rig.regulator, slew_rate_pa_s=1e9,
                                                     time_constant_s=1e-3))
    rows = []
    for (label, r), slack in itertools.product(
            (("rig regulators (100 kPa/s slew, 0.15 s lag)", rig),
             ("unprotected (no slew, 1 ms lag)", bare)), (False, True)):
        plant = ElasticaPlant(r, n, slack_muscles=slack)
        max_turn, min_theta, max_theta, max_kappa = 0.0, 0.0, 0.0, 0.0
        for _ in range(int(round(duration_s * 30))):
            plant.step(1 / 30, (30e3, 0.0))
            th = np.unwrap(plant.theta)  # along s: a coil turns past 2 pi
            min_theta, max_theta = min(min_theta, th.min()), max(max_theta, th.max())
            max_kappa = max(max_kappa, float(np.max(np.abs(plant.curvature_per_m))))
            max_turn = max(max_turn, float(th.max() - th.min()))
        row = {"regulators": label, "muscle law past eps_max": "slack" if slack else "resists",
               "elements": n, "theta_min_rad": round(min_theta, 3),
               "theta_max_rad": round(max_theta, 3), "max_turning_rad": round(max_turn, 3),
               "max_abs_curvature_per_m": round(max_kappa, 2),
               "coiled": bool(max_turn > 2 * np.pi)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=("statics", "step"))
    ap.add_argument("--elements", type=int, nargs="+", default=[30, 50, 100])
    ap.add_argument("--pressures-kpa", type=float, nargs="+", default=[5, 10, 20, 30])
    ap.add_argument("--settle-s", type=float, default=3.0)
    ap.add_argument("--drag-factor", type=float, default=3.0)
    ap.add_argument("--axial-scale", type=float, default=1.0,
                    help="stiffen shear and stretch this many times (isolates the stretch)")
    args = ap.parse_args()
    OUT.mkdir(exist_ok=True)
    if args.what == "statics":
        out = statics_table(args.elements, args.pressures_kpa, args.settle_s, args.drag_factor,
                            args.axial_scale)
    else:
        out = step_table(args.elements[0])
    tag = "" if args.axial_scale == 1.0 else f"_axial{args.axial_scale:g}"
    (OUT / f"elastica_{args.what}_{'_'.join(map(str, args.elements))}{tag}.json").write_text(
        json.dumps(out, indent=2))
