"""Two cameras over the shapes the 3D arm takes (issue 38): how many of them the stereo
estimate holds, how well, and how fast. Run:

    PYTHONPATH=. .venv/bin/python bench/scan_stereo_shapes.py            # the default pair
    PYTHONPATH=. .venv/bin/python bench/scan_stereo_shapes.py --seeds 0 1 2 \\
        --pairs 40,0 45,0 45,20 --diameters 0.02 0.015

Shapes: rigs/sim_ring3.toml's 3D statics (Statics3D(rig, layout, slack_muscles=False)) of
bends toward 12 directions (0, 30, ... 330 deg) at 1.5, 3 and 5 kPa
(core.target3d.bend_pressures): 36 shapes, from a gentle bend to a curl whose tip comes back
up to the clamp's height. Each is drawn by StereoRenderer (pixel noise 2, seed ``--seeds``,
camera 2's + 100) through a camera pair (render3d.sim_camera_pair: half-angle, elevation in
deg, ``--pairs``) with a marker diameter (``--diameters``), and estimated by
StereoStateEstimator on the side-by-side frame with the same (true) cameras.

Printed per configuration: invalid estimates (and their reasons), over the valid ones the
largest tip error (marker 10, mm) and the largest tangent error of any estimated marker
(deg), the markers identified in both views / from one view and the other's outline / filled
in, and the time per estimate (wall mean and p99, process CPU mean, ms); ``-v`` prints each
shape.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time

import numpy as np

from core.devices.base import Frame
from core.devices.stereo import StereoRenderer
from core.muscle_ring import load_rig3d
from core.rod3d import MuscleLayout3D, Statics3D
from core.target3d import bend_pressures
from core.vision.estimator3d import StereoStateEstimator
from core.vision.render3d import sim_camera_pair

RIG3 = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "rigs", "sim_ring3.toml")
MAGNITUDES_PA = (1.5e3, 3e3, 5e3)
DIRECTIONS_DEG = tuple(range(0, 360, 30))


def shapes(rig, magnitudes_pa=MAGNITUDES_PA, directions_deg=DIRECTIONS_DEG):
    """[(kPa, direction deg, StaticShape3D)] of the bends (by default the 36)."""
    layout = MuscleLayout3D.from_rig(rig)
    statics = Statics3D(rig, layout, slack_muscles=False)
    return [(mag / 1e3, d, statics.solve(bend_pressures(rig, layout, [(math.radians(d), mag)])))
            for mag in magnitudes_pa for d in directions_deg]


def scan(rig, cams, cases, seeds, verbose=False):
    """One configuration over ``cases`` and ``seeds``: a dict of the figures."""
    est = StereoStateEstimator(rig, cams)
    bad, tips, tans, walls, cpus, wrong = [], [], [], [], [], []
    support = np.zeros(3, int)
    for seed in seeds:
        ren = StereoRenderer(rig, cams, seed=seed)
        for kpa, d, sh in cases:
            frame = Frame(ren.render(sh.rotations), 0.0, 0)
            truth = ren.last_truth[1]
            t0, c0 = time.perf_counter(), time.process_time()
            e = est.estimate(frame)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            if not e.valid:
                bad.append((kpa, d, seed, e.reason))
                if verbose:
                    print(f"  {kpa:g} kPa {d:3g} deg seed {seed}: invalid: {e.reason}")
                continue
            st = est.last_stereo
            ok = st.support >= 0
            tip = float(np.linalg.norm(e.points_m[-1] - truth.points_m[-1]) * 1e3) \
                if ok[-1] else math.nan
            tan = np.degrees(np.arccos(np.clip(np.einsum(
                "ij,ij->i", st.tangents[ok], truth.tangents[ok]), -1.0, 1.0)))
            tips.append(tip)
            tans.append(float(tan.max()))
            if tan.max() > 1.5 or tip > 2.0:
                wrong.append((kpa, d, seed, tip, float(tan.max())))
            for s in st.support[ok]:
                support[s] += 1
            if verbose:
                print(f"  {kpa:g} kPa {d:3g} deg seed {seed}: found {e.found}, support "
                      f"{''.join(map(str, st.support))}, tip {tip:.2f} mm, tangent "
                      f"{tan.max():.2f} deg")
    w = np.array(walls) * 1e3
    return dict(total=len(walls), bad=bad, tip=max(tips, default=math.nan),
                tan=max(tans, default=math.nan),
                tan_over=sum(t > 1.5 for t in tans), tip_over=sum(t > 2.0 for t in tips),
                support=support, mean=w.mean(), p99=np.percentile(w, 99),
                cpu=np.mean(cpus) * 1e3, wrong=wrong)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--pairs", nargs="+", default=["40,0"],
                    help="camera pairs as half-angle,elevation in deg (default 40,0: the "
                         "sim's pair)")
    ap.add_argument("--diameters", type=float, nargs="+", default=[None],
                    help="marker diameters, m (default: the rig's)")
    ap.add_argument("--kpa", type=float, nargs="+", default=None,
                    help="bend magnitudes, kPa (default 1.5 3 5)")
    ap.add_argument("--directions", type=float, nargs="+", default=None,
                    help="bend directions, deg (default 0 30 ... 330); the shapes off the "
                         "scan: --kpa 2.25 4 6 --directions 15 45 ... 345")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    rig0 = load_rig3d(RIG3)
    load = os.getloadavg()
    print(f"load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {os.cpu_count()} CPUs")
    t0 = time.perf_counter()
    cases = shapes(rig0,
                   MAGNITUDES_PA if args.kpa is None else [k * 1e3 for k in args.kpa],
                   DIRECTIONS_DEG if args.directions is None else args.directions)
    print(f"{len(cases)} shapes solved in {time.perf_counter() - t0:.1f} s; seeds {args.seeds}")
    print("| marker mm | half-angle, elevation deg | invalid | tip err max mm | tangent err "
          "max deg (shapes > 1.5) | markers: both / one + outline / filled | wall ms mean / p99 | "
          "CPU ms mean |")
    print("|---|---|---|---|---|---|---|---|")
    for diam in args.diameters:
        rig = rig0 if diam is None else rig0.replace(
            camera=dataclasses.replace(rig0.camera, marker_diameter_m=diam))
        for pair in args.pairs:
            half, elev = (float(x) for x in pair.split(","))
            cams = sim_camera_pair(rig, half_angle_rad=math.radians(half),
                                   elevation_rad=math.radians(elev))
            r = scan(rig, cams, cases, args.seeds, args.verbose)
            s = r["support"]
            print(f"| {rig.camera.marker_diameter_m * 1e3:g} | {half:g}, {elev:g} | "
                  f"{len(r['bad'])} of {r['total']} | {r['tip']:.2f} | {r['tan']:.2f} "
                  f"({r['tan_over']}) | {s[2]} / {s[1]} / {s[0]} | {r['mean']:.1f} / "
                  f"{r['p99']:.1f} | {r['cpu']:.1f} |", flush=True)
            for kpa, d, seed, why in r["bad"][:6]:
                print(f"    invalid: {kpa:g} kPa toward {d:g} deg (seed {seed}): {why}")
            for kpa, d, seed, tip, tan in r["wrong"][:6]:
                print(f"    valid but off: {kpa:g} kPa toward {d:g} deg (seed {seed}): tip "
                      f"{tip:.2f} mm, tangent {tan:.2f} deg")
    load = os.getloadavg()
    print(f"load at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
