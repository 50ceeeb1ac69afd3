"""A walk through postures (docs/results.md §8): the 10 kPa shape, the hanging arm, the mirrored
10 kPa shape and back, each held 2 s with raised-cosine transitions of T s between them, on the
chain twin, P and PD forms, three seeds each: the transitions through the static shapes at the
interpolated pressures (``statics=``) or the linear blend of the postures, with the tracking
defaults and with the feedforward and lead off.

    .venv/bin/python docs/tracking_sequence.py        # ~1 min on one core

Reports, per T, the RMS and worst ||e|| from the end of the first hold (the start from rest
excluded) to the end, and the RMS over the last 1.5 s of each hold after the first (settled at
a posture).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from core.experiments import (
    PD_GAINS,
    TrackingOptions,
    TrialSpec,
    perturbed_rig,
    run_tracking,
)
from core.loop import target_from_pressures
from core.params import load_rig
from core.statics import StaticsSolver
from core.trajectory import check_trajectory, posture_sequence

WAYPOINTS = [(10e3, 0.0), (0.0, 0.0), (0.0, 10e3), (0.0, 0.0), (10e3, 0.0)]
HOLD_S = 2.0


def main() -> None:
    rig = load_rig()
    statics = StaticsSolver(perturbed_rig(rig), slack_muscles=False)  # the arm's shapes
    grid = StaticsSolver(rig).model.grid
    shapes = [target_from_pressures(statics, p) for p in WAYPOINTS]
    print("| form | transitions | options | T (s) | RMS after hold 1 | worst after hold 1 | "
          "RMS settled |")
    print("|---|---|---|---|---|---|---|")
    for mode in ("p", "pd"):
        config = dataclasses.replace(rig.controller, mode=mode,
                                     **(PD_GAINS if mode == "pd" else {}))
        for how, opts, label in (
                ("statics", TrackingOptions(), "defaults"),
                ("statics", TrackingOptions(lead_s=0.0, feedforward_weight=0.0),
                 "no lead, no feedforward"),
                ("linear", TrackingOptions(), "defaults"),
                ("linear", TrackingOptions(lead_s=0.0, feedforward_weight=0.0),
                 "no lead, no feedforward")):
            for trans in (1.0, 2.0, 4.0):
                check_trajectory(rig, config, pressures_pa=WAYPOINTS, hold_s=HOLD_S,
                                 transition_s=trans)
                traj = posture_sequence(shapes, HOLD_S, trans, None, grid=grid,
                                        statics=statics if how == "statics" else None)
                rms, worst, settled = [], [], []
                for seed in range(3):
                    r = run_tracking(rig, traj, TrialSpec(seed=seed), config, opts)
                    after = r.t_s >= HOLD_S
                    rms.append(np.sqrt(np.nanmean(r.error[after] ** 2)))
                    worst.append(np.nanmax(r.error[after]))
                    ends = [HOLD_S * (j + 1) + trans * j for j in range(len(WAYPOINTS))]
                    held = np.zeros_like(after)
                    for end in ends[1:]:  # the first hold has the start from rest
                        held |= (r.t_s >= end - 1.5) & (r.t_s < end)
                    settled.append(np.sqrt(np.nanmean(r.error[held] ** 2)))
                print(f"| {mode.upper()} | {how} | {label} | {trans:g} | {np.mean(rms):.3f} | "
                      f"{np.mean(worst):.3f} | {np.mean(settled):.3f} |", flush=True)


if __name__ == "__main__":
    main()
