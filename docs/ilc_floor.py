"""How much of a tracking error the ilc can learn (docs/results.md section 8, "Issue 37").

Runs one noise-free tracking trial (the plant's own angles, no marker noise) with the ilc and
splits each cycle's error at the markers into its part in the span the learning acts on (the
model's response to each muscle's pressure at that phase, ILC._projector) and the rest, which
no pressure moves at that instant, so the learning cannot remove it. ``--params '{"gain":
1e-9, "warmup_s": 1e9}'`` is the paper's P form (the ilc that never learns). Also prints the
cycle-to-cycle repeatability of the error (RMS over the cycle of e_{k+1}(phase) - e_k(phase)).

    .venv/bin/python docs/ilc_floor.py --plant elastica-endclamp --frequency-hz 0.2 --cycles 5
"""

from __future__ import annotations

import argparse
import json
import types

import numpy as np

from core.controllers.api import ControllerContext
from core.controllers.registry import build, choose
from core.experiments import TrialSpec, plant_trajectory, run_tracking
from core.params import load_rig


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(x * x, axis=1)))) if len(x) else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--plant", default="elastica-endclamp")
    ap.add_argument("--frequency-hz", type=float, default=0.2)
    ap.add_argument("--cycles", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--params", default="{}", help="the ilc's parameters, JSON")
    args = ap.parse_args()
    rig = load_rig(None)
    f = args.frequency_hz
    traj = plant_trajectory(rig, (10e3, 0.0), (0.0, 10e3), f, args.cycles / f, args.plant)
    choice = choose("ilc", json.loads(args.params))
    r = run_tracking(rig, traj, TrialSpec(seed=args.seed, plant=args.plant, noise_rad=0.0,
                                          controller=choice))
    ctl = build(choice, ControllerContext.of(rig, rig.controller))
    ctl.learner = types.SimpleNamespace(cycle_s=1.0 / f, bins=ctl.params.bins,
                                        width=r.theta_markers_rad.shape[1])
    e = r.theta_markers_rad - r.target_markers_rad
    span = np.array([ctl._projector(types.SimpleNamespace(t_s=t, trajectory=traj)) @ v
                     for t, v in zip(r.t_s, e, strict=True)])
    cyc = np.floor(r.t_s * f + 1e-9).astype(int)
    n = int(round(1.0 / f * rig.controller.rate_hz))
    print(f"{args.plant} {f:g} Hz seed {args.seed} {args.params}: fallback "
          f"{r.end_summary['fallback']}")
    for c in range(args.cycles):
        s = cyc == c
        rep = (_rms(e[(c + 1) * n:(c + 2) * n] - e[c * n:(c + 1) * n])
               if (c + 2) * n <= len(e) else float("nan"))
        print(f"cycle {c}: RMS {_rms(e[s]):.4f}  learnable {_rms(span[s]):.4f}  "
              f"not {_rms(e[s] - span[s]):.4f}  next cycle's change {rep:.4f}")


if __name__ == "__main__":
    main()
