"""Issue 38: one trial of core.experiments3d on seed 0 with one suspect switched, to isolate
why the 3D P form did not converge at the rig's k_bar (docs/results.md, "The 3D PyElastica
judge"). Twist stiffened x 100 (every target a stable equilibrium), 6 s, 30 Hz.

    PYTHONPATH=. .venv/bin/python docs/issue38_isolate.py CASE [NAME=VALUE ...]

CASE names the target (planar: the planar pair at 4 kPa; on1: 4 kPa on muscle 1 of three;
between23: 2 + 2 kPa on muscles 2 and 3) and the switches in it: nonoise (the true state),
bendnoise (no noise about the tangent), notwisterr (e_R's twist component zeroed),
bendonly (the QP's twist rows dropped); NAME=VALUE are [controller] overrides. Not part of
core: the switches patch the trial's functions for this one run.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np

import core.experiments3d as X
from core.controller3d import QPController3D
from core.params import load_rig
from core.rod3d import MuscleLayout3D, Rod3DParams, ring_rig, so3_exp


def _bend_noise_estimate(grid, rotations, clamp, rng, noise):
    """The trial's estimate without the noise about each marker's tangent."""
    markers = X.frames_at(grid, rotations, clamp)
    turn = rng.normal(0.0, noise, (markers.shape[0], 3))
    turn[:, 2] = 0.0
    markers = markers @ so3_exp(turn)
    s = np.concatenate([[0.0], grid.marker_s_m])
    frames = np.concatenate([clamp[None], markers])
    return X.slerp_profile(s, frames, np.minimum(grid.s_nodes, s[-1])), markers


def main() -> None:
    case = sys.argv[1]
    overrides = tuple((k, float(v)) for k, v in (a.split("=", 1) for a in sys.argv[2:]))
    rig = load_rig()
    r3 = Rod3DParams(torsion_factor=200.0)
    if case.startswith("planar"):
        ring, lay, p = rig, MuscleLayout3D.from_rig(rig), np.array([4e3, 0.0])
    else:
        ring, lay = ring_rig(rig, 3, 0.3)
        p = np.array([4e3, 0, 0]) if "on1" in case else np.array([0, 2e3, 2e3])
    if "bendnoise" in case:
        X.estimate_rotations = _bend_noise_estimate
    if "notwisterr" in case:
        errors = QPController3D.errors

        def no_twist_error(self, r, t):
            e = errors(self, r, t)
            e[:, 2] = 0.0
            return e
        QPController3D.errors = no_twist_error
    if "bendonly" in case:
        problem = QPController3D.problem

        def bend_rows(self, *a, **k):
            pr = problem(self, *a, **k)
            c, bs, e = pr.c.copy(), pr.bs.copy(), pr.e.copy()
            c[:, 2], bs[:, 2, :], e[:, 2] = 0.0, 0.0, 0.0
            return dataclasses.replace(pr, c=c, bs=bs, e=e)
        QPController3D.problem = bend_rows
    target = X.target_from_statics(ring, lay, p, case, rod3d=r3)
    spec = X.Trial3DSpec(duration_s=6.0, noise_rad=0.0 if "nonoise" in case else 0.01, seed=0,
                         controller=overrides)
    t0 = time.time()
    r = X.run_trial3d(ring, lay, target, spec, rod3d=r3)
    print(case, *sys.argv[2:], "wall", round(time.time() - t0), "converged", r["converged"],
          r["time_to_converge_s"], "final true error", round(r["final_true_error"], 3))
    print(" true error every 0.6 s", r["true_error"][::6])
    print(" command Pa every 1.5 s", r["command_pa"][::15])
    print(" largest twist 1/m every 0.6 s", r["max_twist_per_m"][::6], flush=True)


if __name__ == "__main__":
    main()
