"""The 3D QP's first period from the hanging rod (issue 38): the paper's 3D QP (cold, as a
trial's first period) at the camera's estimate of the straight rod toward a bend, over renders
of many noise seeds, at two pressure regularisations. Three muscles 120 deg apart pull to no
net moment along equal pressures (n1 + n2 + n3 = 0), so near the straight rod the QP is flat
there: this measures how often OSQP runs out of iterations (a solver failure: the loop vents
and aborts) and how much the answer co-contracts.

    PYTHONPATH=. .venv/bin/python docs/issue38_cold_start.py --seeds 40 --mu 1e-5 1e-2
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np

from core.controller3d import QPController3D
from core.devices.base import Frame
from core.devices.stereo import StereoRenderer
from core.muscle_ring import load_rig3d
from core.rod3d import MuscleLayout3D, Statics3D
from core.target3d import bend_pressures, target3d_from_pressures
from core.vision.estimators import estimator_for


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rig", default="rigs/sim_ring3.toml")
    ap.add_argument("--seeds", type=int, default=40, help="render noise seeds 0..N-1")
    ap.add_argument("--mu", type=float, nargs="+", default=[1e-5, 1e-2])
    ap.add_argument("--direction-deg", type=float, default=90.0)
    ap.add_argument("--magnitude-kpa", type=float, default=1.5)
    args = ap.parse_args()
    rig = load_rig3d(args.rig)
    layout = MuscleLayout3D.from_rig(rig)
    statics = Statics3D(rig, layout, slack_muscles=False)
    target = target3d_from_pressures(statics, bend_pressures(
        rig, layout, [(math.radians(args.direction_deg), 1e3 * args.magnitude_kpa)]))
    estimator = estimator_for(rig)
    states = []
    for seed in range(args.seeds):
        est = estimator.estimate(Frame(StereoRenderer(rig, seed=seed).render(statics.straight()),
                                       0.0, 0))
        if est.valid:
            states.append(est.rotations_grid)
    print(f"{len(states)} valid estimates of the straight rod of {args.seeds}; target "
          f"{args.magnitude_kpa:g} kPa toward {args.direction_deg:g} deg")
    print("| pressure regularisation | solver failures | iterations (median / max) | "
          "largest co-contraction (min of the 3 pressures, kPa) | solve ms (mean) |")
    print("|---|---|---|---|---|")
    for mu in args.mu:
        config = dataclasses.replace(rig.controller, pressure_regularization=mu)
        fails, its, cocon, t = 0, [], [], 0.0
        for rot in states:
            qp = QPController3D(rig, layout, config)
            t0 = time.perf_counter()
            res = qp.solve(rot, target.rotations_grid)
            t += time.perf_counter() - t0
            fails += int(not res.solved)
            its.append(res.iterations)
            if res.solved:
                cocon.append(float(np.min(res.pressures_pa)) / 1e3)
        print(f"| {mu:g} | {fails} of {len(states)} | {int(np.median(its))} / {max(its)} | "
              f"{max(cocon) if cocon else float('nan'):.1f} | {1e3 * t / len(states):.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
