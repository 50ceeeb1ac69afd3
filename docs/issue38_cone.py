"""Issue 38: tracking a cone (core/tracking3d.py: the tip tangent at the bend of m on one
muscle, its direction turning around the ring at f) with the paper's 3D controller (P form,
core/controller3d.py) on the 3D PyElastica rod, every trial a Dask task (LocalCluster of 2
workers; ``--workers 1``: in this process). Writes cone.json (the trajectory's check),
trials.jsonl, summary.md, cost.json.

The command ``softarm experiment tracking --rig rigs/sim_ring3.toml`` tracks the same cone on a
rig file (one lead and feedforward weight a run); this driver keeps the issue's recorded runs
(ring rigs from rigs/sim.toml, named backbones, lists of leads, weights and variants) and runs
them through the command's task, Dask plumbing, writers and cone check
(app/cli/experiment3d.py).

    PYTHONPATH=. .venv/bin/python docs/issue38_cone.py --seeds 0 1 2 --leads-s 0 0.15 \\
        [--set gain_lower_bound=3e4] [--set model_correction=true] --out docs/results/issue38/NAME

Each seed runs once per lead (0: the controller aims at the target of now; 0.15 s: of now +
the regulators' time constant). The model correction is off unless asked, as in
docs/issue38_convergence.py.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from app.cli.cluster import Execution
from app.cli.experiment3d import (
    Task3D,
    cone_check,
    run_trials3d,
    uptime,
    write_cost,
    write_trials,
)
from core.experiments3d import Trial3DSpec
from core.params import load_rig
from core.rod3d import ring_rig
from core.tracking3d import cone_trajectory
from docs.issue38_convergence import BACKBONES, _value


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--muscles", type=int, default=3)
    ap.add_argument("--first-angle-rad", type=float, default=0.3)
    ap.add_argument("--magnitude-kpa", type=float, default=4.0)
    ap.add_argument("--frequency-hz", type=float, default=0.1)
    ap.add_argument("--cycles", type=float, default=3.0)
    ap.add_argument("--phases", type=int, default=36)
    ap.add_argument("--leads-s", type=float, nargs="+", default=[0.15])
    ap.add_argument("--ff-weights", type=float, nargs="+", default=[0.0],
                    help="the feedforward's weights (0: none), each run with every lead")
    ap.add_argument("--seeds", type=int, nargs="+", default=[5, 6, 7])
    ap.add_argument("--rate-hz", type=float, default=30.0)
    ap.add_argument("--noise-rad", type=float, default=0.01)
    ap.add_argument("--perturbation", type=float, default=0.05)
    ap.add_argument("--backbone", choices=sorted(BACKBONES), default="torsion100")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--variant", action="append", default=[], metavar="LABEL:NAME=VALUE,...",
                    help="run every seed and lead also under these overrides (on top of --set)"
                         "; without any, one variant, 'base'")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    if not 1 <= args.workers <= 2:
        raise SystemExit("--workers must be 1 or 2 (the box has 2 cores)")
    def parse(items):
        out = []
        for item in items:
            if "=" not in item:
                raise SystemExit(f"--set needs NAME=VALUE, got {item!r}")
            k, v = item.split("=", 1)
            out.append((k, _value(v)))
        return out

    overrides = parse(args.set)
    variants = {"base": overrides}
    if args.variant:
        variants = {}
        for item in args.variant:
            label, _, rest = item.partition(":")
            variants[label] = overrides + parse([x for x in rest.split(",") if x])
    rig = load_rig()
    ring, layout = ring_rig(rig, args.muscles, args.first_angle_rad)
    args.out.mkdir(parents=True, exist_ok=True)
    load_before = uptime()
    t0 = time.time()
    cone = cone_trajectory(ring, layout, args.magnitude_kpa * 1e3, args.frequency_hz,
                           args.phases, rod3d=BACKBONES[args.backbone])
    check = cone_check(cone)
    check["build_wall_s"] = time.time() - t0
    (args.out / "cone.json").write_text(json.dumps(check, indent=1))
    duration = args.cycles / args.frequency_hz
    rod3d = BACKBONES[args.backbone]
    # A variant's ff_corrected=true is the trial's, not the controller's: the feedforward on
    # the corrected model (core/controller3d.py _corrected_feedforward; with the correction).
    ff_corrected = {label: any(k == "ff_corrected" and v for k, v in ov)
                    for label, ov in variants.items()}
    controller_ov = {label: tuple((k, v) for k, v in ov if k != "ff_corrected")
                     for label, ov in variants.items()}
    tasks = [Task3D((label, ffw, lead), f"cone {label}, ff {ffw:g}, lead {lead:g} s", ring,
                    layout, cone,
                    Trial3DSpec(rate_hz=args.rate_hz, duration_s=duration,
                                noise_rad=args.noise_rad, seed=s,
                                perturbation=args.perturbation,
                                controller=controller_ov[label]),
                    rod3d=rod3d, lead_s=lead, feedforward_weight=ffw,
                    feedforward_corrected=ff_corrected[label])
             for label in variants for ffw in args.ff_weights
             for lead in args.leads_s for s in args.seeds]
    outcome = run_trials3d(tasks, Execution(workers=args.workers), "cone")
    results = []
    for task, r in zip(tasks, outcome.results, strict=True):
        if r is not None:
            label = task.group[0]
            results.append({**r, "variant": label,
                            "overrides": [list(x) for x in variants[label]]})
    wall = time.time() - t0
    load_after = uptime()
    write_trials(args.out / "trials.jsonl", results)
    lines = [f"# cone: {args.muscles} muscles, backbone {args.backbone}, "
             f"{args.magnitude_kpa:g} kPa, {args.frequency_hz:g} Hz, {args.cycles:g} cycles, "
             f"{args.phases} phases, seeds {args.seeds}, {args.rate_hz:g} Hz, noise "
             f"{args.noise_rad} rad, perturbation {args.perturbation:g}, controller overrides "
             f"{overrides or 'none'}, variants {variants}", "",
             f"trajectory: bend {check['bend_deg_range'][0]:.2f}-{check['bend_deg_range'][1]:.2f}"
             f" deg, tip azimuth off its phase <= {check['azimuth_error_deg_max']:.4f} deg, tip "
             f"radius {check['tip_radius_mm_range'][0]:.0f}-{check['tip_radius_mm_range'][1]:.0f}"
             f" mm, all stable {check['all_stable']}", "",
             "| variant | ff weight | lead (s) | seed | per-cycle RMS ||e|| (estimate) | "
             "per-cycle RMS (truth) | RMS after cycle 1 est / truth | worst after 1 | "
             "tip lag (s) | QP failures | correction updates |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(
            f"| {r['variant']} | {r['feedforward_weight']:g} | {r['lead_s']:g} | {r['seed']} | "
            + " ".join(f"{v:.3f}" for v in r["cycle_rms_error"]) + " | "
            + " ".join(f"{v:.3f}" for v in r["cycle_rms_true_error"]) + " | "
            + f"{r['rms_error_after_first_cycle']:.3f} / "
            + f"{r['rms_true_error_after_first_cycle']:.3f} | "
            + f"{r['worst_error_after_first_cycle']:.3f} | {r['tip_lag_s']:.3f} | "
            + f"{r['qp_failures']} | {r['correction_updates']} |")
    lines.append("")
    for label, ffw, lead in [(v, w, d) for v in variants for w in args.ff_weights
                             for d in args.leads_s]:
        rs = [r for r in results if r["lead_s"] == lead and r["variant"] == label
              and r["feedforward_weight"] == ffw]
        lines.append(f"{label}, ff {ffw:g}, lead {lead:g} s: mean RMS after cycle 1, estimate "
                     f"{np.mean([r['rms_error_after_first_cycle'] for r in rs]):.3f}, truth "
                     f"{np.mean([r['rms_true_error_after_first_cycle'] for r in rs]):.3f}")
    (args.out / "summary.md").write_text("\n".join(lines) + "\n")
    write_cost(args.out / "cost.json", wall, duration * len(results), results, args.workers,
               load_before, load_after)
    print("\n".join(lines))
    if outcome.failures or outcome.interrupted:
        raise SystemExit(f"{len(tasks) - len(results)} of {len(tasks)} trials did not finish")


if __name__ == "__main__":
    main()
