"""Issue 38: posture convergence of the paper's 3D controller (P form, core/controller3d.py) on
the 3D PyElastica rod (core/plant_elastica3d.py), every trial a Dask task (LocalCluster of 2
workers; ``--workers 1``: in this process). Targets: core/rod3d.py's statics at 3 magnitudes x
4 bend directions (core.experiments3d.direction_targets). Writes trials.jsonl, summary.md and
cost.json.

The command ``softarm experiment convergence --rig rigs/sim_ring3.toml`` runs the same trials
on a rig file (its muscles' angles and its [rod3d] backbone); this driver keeps the issue's
recorded runs reproducible (ring rigs built from rigs/sim.toml, the named backbones below) and
runs them through the command's task, Dask plumbing, writers and table
(app/cli/experiment3d.py).

    PYTHONPATH=. .venv/bin/python docs/issue38_convergence.py --seeds 5 6 7 \\
        --backbone round|torsion100 [--set regularization=1e-3] --out docs/results/issue38/NAME

The model correction (core/model_correction3d.py) is off unless ``--set model_correction=true``
(core.experiments3d.run_trial3d); each trial then records its final |b| and updates.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from app.cli.cluster import Execution
from app.cli.experiment3d import (
    Task3D,
    convergence_table,
    run_trials3d,
    uptime,
    write_cost,
    write_trials,
)
from core.experiments3d import Trial3DSpec, direction_targets, target_from_statics
from core.params import load_rig
from core.rod3d import Rod3DParams, ring_rig

# "round": the silicone as modelled (J_2 = J, G J_t = 0.67 EJ), on which the one-muscle curls
# are saddles (docs/model.md, "Stability"); "torsion100": the twist stiffened 100 x
# (J_t = 200 J), bending still isotropic: every one of the 12 targets is then a stable
# equilibrium (docs/results.md). Both the plant and the controller's model take the same.
BACKBONES = {"round": Rod3DParams(), "torsion100": Rod3DParams(torsion_factor=200.0)}


def _value(text: str):
    try:
        return float(text)
    except ValueError:
        return {"true": True, "false": False}.get(text.lower(), text)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--muscles", type=int, default=3)
    ap.add_argument("--first-angle-rad", type=float, default=0.3)
    ap.add_argument("--magnitudes-kpa", type=float, nargs="+", default=[2.0, 4.0, 6.0])
    ap.add_argument("--directions", type=int, nargs="+", default=[0, 1, 2, 3],
                    help="which of the four bend directions (0 on 1, 1 between 1,2, ...)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[5, 6, 7])
    ap.add_argument("--duration-s", type=float, default=6.0)
    ap.add_argument("--rate-hz", type=float, default=30.0)
    ap.add_argument("--noise-rad", type=float, default=0.01)
    ap.add_argument("--perturbation", type=float, default=0.05,
                    help="relative std of the plant's E and muscle force per seed")
    ap.add_argument("--backbone", choices=sorted(BACKBONES), default="round")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a [controller] override, e.g. regularization=1e-3")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--list-targets", action="store_true",
                    help="print each target's stability and tip angle, run nothing")
    args = ap.parse_args()
    if args.out is None and not args.list_targets:
        raise SystemExit("--out is required (or --list-targets)")
    if not 1 <= args.workers <= 2:
        raise SystemExit("--workers must be 1 or 2 (the box has 2 cores)")
    overrides = []
    for item in args.set:
        if "=" not in item:
            raise SystemExit(f"--set needs NAME=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        overrides.append((k, _value(v)))
    rig = load_rig()
    ring, layout = ring_rig(rig, args.muscles, args.first_angle_rad)
    rod3d = BACKBONES[args.backbone]
    pairs = direction_targets(layout, [m * 1e3 for m in args.magnitudes_kpa])
    pairs = [pr for i, pr in enumerate(pairs) if i % 4 in args.directions]
    targets = [target_from_statics(ring, layout, p, label, rod3d=rod3d) for label, p in pairs]
    if args.list_targets:
        for t in targets:
            tilt = np.degrees(np.arccos(np.clip(t.rotations[-1][2, 2], -1.0, 1.0)))
            print(f"{args.muscles} muscles, {args.backbone}: {t.label}: "
                  f"{'stable' if t.stable else 'saddle'}, tip tangent {tilt:.0f} deg from "
                  f"down, tip {np.round(np.array(t.tip_m) * 1e3, 1).tolist()} mm")
        return
    tasks = [Task3D((s, t.label), f"{args.muscles} muscles, {args.backbone}: {t.label}", ring,
                    layout, t,
                    Trial3DSpec(rate_hz=args.rate_hz, duration_s=args.duration_s,
                                noise_rad=args.noise_rad, seed=s,
                                perturbation=args.perturbation, controller=tuple(overrides)),
                    rod3d=rod3d)
             for s in args.seeds for t in targets]
    args.out.mkdir(parents=True, exist_ok=True)
    load_before = uptime()
    t0 = time.time()
    outcome = run_trials3d(tasks, Execution(workers=args.workers), "convergence")
    wall = time.time() - t0
    load_after = uptime()
    results = [r for r in outcome.results if r is not None]
    write_trials(args.out / "trials.jsonl", results)
    lines = [f"# {args.muscles} muscles, backbone {args.backbone}, seeds {args.seeds}, "
             f"{args.duration_s:g} s, {args.rate_hz:g} Hz, noise {args.noise_rad} rad, "
             f"perturbation {args.perturbation:g}, "
             f"controller overrides {overrides or 'none'}", "",
             *convergence_table(targets, results, args.seeds)]
    (args.out / "summary.md").write_text("\n".join(lines) + "\n")
    write_cost(args.out / "cost.json", wall, args.duration_s * len(results), results,
               args.workers, load_before, load_after)
    print("\n".join(lines))
    if outcome.failures or outcome.interrupted:
        raise SystemExit(f"{len(tasks) - len(results)} of {len(tasks)} trials did not finish")


if __name__ == "__main__":
    main()
