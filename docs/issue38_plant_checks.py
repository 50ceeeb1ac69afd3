"""Issue 38: the 3D PyElastica plant (core/plant_elastica3d.py) against the planar PyElastica
plant, a closed-form arc and core/rod3d.py's statics. Prints a JSON line per check; the
figures are in docs/results.md ("The 3D PyElastica judge").

    PYTHONPATH=. .venv/bin/python docs/issue38_plant_checks.py [--n 30] [--settle-s 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np

from core.models import muscle_force
from core.params import load_rig
from core.plant_elastica import ElasticaPlant
from core.plant_elastica3d import ElasticaPlant3D
from core.rod3d import MuscleLayout3D, Rod3DParams, Statics3D, planar_theta, ring_rig


def damped(rig, factor=3.0):
    return rig.replace(plant=dataclasses.replace(
        rig.plant, air_damping_n_s_m2=rig.plant.air_damping_n_s_m2 * factor))


# Out-of-plane bending and twist stiffened (J_2 = 100 J, J_t = 400 J): the planar curls are
# stable, so a planar shape stays planar whatever the round-off.
STIFF = Rod3DParams(torsion_factor=400.0, second_moment_ratio=100.0)


def planar(rig, n, settle_s):
    """The planar layout (phi = +-90 deg) against the planar plant, the same rig and steps:
    on the stiffened backbone, and on the round one (where the curl is a saddle)."""
    out = []
    r = damped(rig).replace(grid=dataclasses.replace(rig.grid, n_nodes=n))
    for backbone, p in [(b, p) for b in ("stiff", "round")
                        for p in ((10e3, 0.0), (0.0, 20e3), (30e3, 5e3))]:
        a = ElasticaPlant(r)
        b = ElasticaPlant3D(r, rod3d=STIFF if backbone == "stiff" else None)
        t0 = time.process_time()
        a.settle(p, settle_s, 1 / 30)
        b.settle(p, settle_s, 1 / 30)
        pts3 = b.points_m
        out.append({"check": "planar", "backbone": backbone, "n": n,
                    "kpa": [v / 1e3 for v in p],
                    "theta_max_diff_rad": float(np.max(np.abs(planar_theta(b.rotations)
                                                              - a.theta))),
                    "points_max_diff_m": float(np.max(np.abs(pts3[:, 1:] - a.points_m))),
                    "out_of_plane_m": float(np.max(np.abs(pts3[:, 0]))),
                    "tip_m": pts3[-1].tolist(), "cpu_s": time.process_time() - t0})
    return out


def arc(rig, n, settle_s):
    """g = 0, one muscle over the whole rod at phi: the arc of curvature kappa*,
    EJ kappa* = d F(d kappa*), in the vertical plane through the muscle. 200 Pa, the drag at
    0.3 x (near critical: weightless, the first mode is ~1 rad/s), ``settle_s`` x 2."""
    out = []
    rod = dataclasses.replace(rig.rod, gravity_m_s2=0.0)
    one = damped(rig, 0.3).replace(rod=rod, muscles=(rig.muscles[0],),
                                   grid=dataclasses.replace(rig.grid, n_nodes=n))
    m = one.muscles[0]
    p = 200.0
    from scipy.optimize import brentq

    def f(k):
        return m.offset_m * float(muscle_force(p, np.array(m.offset_m * k), radius_m=m.radius_m,
                                               a=m.coefficient_a, b=m.coefficient_b,
                                               eps_max=m.max_contraction)) \
            - rod.bending_stiffness_n_m2 * k
    k_star = brentq(f, 1e-6, 0.99 / m.offset_m)
    for phi_deg in (0.0, 37.0, 200.0):
        phi = math.radians(phi_deg)
        plant = ElasticaPlant3D(one, MuscleLayout3D.from_rig(one, [phi]))
        plant.settle([p], 2.0 * settle_s, 1 / 30)
        kap = plant.curvature_per_m
        n_phi = np.array([-math.sin(phi), math.cos(phi), 0.0])
        toward = np.array([math.cos(phi), math.sin(phi), 0.0])
        normal = np.cross(toward, [0.0, 0.0, 1.0])
        pts = plant.points_m
        # node i >= 1 at (i - 1/2) ds (the centred clamp), node 0 the clamp itself
        s = np.concatenate([[0.0], (np.arange(1, n + 1) - 0.5) * plant._ds_rod])
        exact = (np.outer((1 - np.cos(k_star * s)) / k_star, toward)
                 + np.outer(np.sin(k_star * s) / k_star, [0.0, 0.0, 1.0]))
        out.append({"check": "arc", "n": n, "phi_deg": phi_deg, "kappa_star": k_star,
                    "kappa_mean_along_n": float(np.mean(kap @ n_phi)),
                    "kappa_rel_spread": float(np.ptp(kap @ n_phi) / k_star),
                    "kappa_off_n_max": float(np.max(np.abs(kap - np.outer(kap @ n_phi, n_phi)))),
                    "out_of_plane_m": float(np.max(np.abs(pts @ normal))),
                    "points_vs_arc_max_m": float(np.max(np.linalg.norm(pts - exact, axis=1))),
                    "clamped_half_element_m": k_star * (plant._ds_rod / 2) ** 2 / 2})
    return out


def statics(rig, n, settle_s, cases):
    out = []
    for n_m, p_kpa in cases:
        ring, layout = ring_rig(rig, n_m, 0.3)
        ring = ring.replace(grid=dataclasses.replace(ring.grid, n_nodes=n))
        p = np.array(p_kpa) * 1e3
        t0 = time.process_time()
        plant = ElasticaPlant3D(damped(ring), layout)
        plant.settle(p, settle_s, 1 / 30)
        cpu = time.process_time() - t0
        shape = Statics3D(ring, layout, slack_muscles=False).solve(p)
        settled = shape if shape.stable else Statics3D(ring, layout).settle(shape)
        tip = plant.points_m[-1]
        out.append({"check": "statics3d", "n": n, "muscles": n_m, "kpa": list(p_kpa),
                    "stable_as_found": shape.stable, "min_stiff": shape.min_stiffness_n_m,
                    "tip_plant_m": tip.tolist(), "tip_statics_m": shape.tip_m.tolist(),
                    "tip_gap_mm": 1e3 * float(np.linalg.norm(tip - shape.tip_m)),
                    "tip_gap_settled_mm": 1e3 * float(np.linalg.norm(tip - settled.tip_m)),
                    "max_twist_plant": float(np.max(np.abs(plant.curvature_per_m[:, 2]))),
                    "max_twist_statics": float(np.max(np.abs(settled.curvature[:, 2]))),
                    "cpu_s": cpu})
    return out


def targets(rig, n, settle_s):
    """Two convergence targets (core.experiments3d, twist stiffened x 100) against the plant
    settled at their pressures: are they the plant's own equilibria?"""
    from core.experiments3d import error_norm3d, target_from_statics
    from core.rod3d import frames_at

    out = []
    ring, layout = ring_rig(rig, 3, 0.3)
    ring = ring.replace(grid=dataclasses.replace(ring.grid, n_nodes=n))
    r3 = Rod3DParams(torsion_factor=200.0)
    for p in ((0.0, 2e3, 2e3), (4e3, 0.0, 0.0)):
        t = target_from_statics(ring, layout, p, rod3d=r3)
        plant = ElasticaPlant3D(damped(ring), layout, rod3d=r3)
        plant.settle(p, settle_s, 1 / 30)
        marks = frames_at(plant.grid, plant.rotations, plant.clamp_rotation)
        out.append({"check": "target", "n": n, "kpa": [v / 1e3 for v in p],
                    "error_norm_rad": error_norm3d(marks, t.markers),
                    "tip_gap_mm": 1e3 * float(np.linalg.norm(plant.points_m[-1]
                                                             - np.array(t.tip_m)))})
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, nargs="+", default=[30])
    ap.add_argument("--settle-s", type=float, default=3.0)
    ap.add_argument("--part", nargs="+", default=["planar", "arc", "statics", "targets"])
    args = ap.parse_args()
    rig = load_rig()
    cases = [(3, (30, 10, 0)), (3, (10, 0, 0)), (3, (20, 20, 0)),
             (4, (30, 10, 0, 0)), (4, (10, 0, 0, 0)), (4, (20, 20, 0, 0))]
    for n in args.n:
        for part, fn in (("planar", planar), ("arc", arc), ("statics", statics),
                         ("targets", targets)):
            if part in args.part:
                for r in (fn(rig, n, args.settle_s, cases) if part == "statics"
                          else fn(rig, n, args.settle_s)):
                    print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
