"""Issue 38: posture convergence of the paper's 3D controller (P form, core/controller3d.py) on
the 3D PyElastica rod (core/plant_elastica3d.py), every trial a Dask task (LocalCluster, at
most 2 workers). Targets: core/rod3d.py's statics at 3 magnitudes x 4 bend directions
(core.experiments3d.direction_targets). Writes trials.jsonl, summary.md and cost.json.

    PYTHONPATH=. .venv/bin/python docs/issue38_convergence.py --seeds 5 6 7 \\
        --backbone round|torsion100 [--set regularization=1e-3] --out docs/results/issue38/NAME

The model correction (core/model_correction3d.py) is off unless ``--set model_correction=true``
(core.experiments3d.run_trial3d); each trial then records its final |b| and updates.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np

from core.experiments3d import Trial3DSpec, direction_targets, run_trial3d, target_from_statics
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


def _task(args):
    n_muscles, first_angle, backbone, target, spec = args
    rig = load_rig()
    ring, layout = ring_rig(rig, n_muscles, first_angle)
    t0, c0 = time.time(), time.process_time()
    out = run_trial3d(ring, layout, target, spec, rod3d=BACKBONES[backbone])
    out["wall_s"], out["cpu_s"] = time.time() - t0, time.process_time() - c0
    return out



def dask_map(task, tasks: list, workers: int) -> list:
    """Every task on a local Dask cluster of ``workers`` single-threaded processes, in order."""
    from dask.distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        return client.gather(client.map(task, tasks, pure=False))


def uptime() -> str:
    """The box's load as ``uptime`` prints it (each run records it before and after)."""
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def write_trials(out: Path, results: list) -> None:
    """One JSON line per trial, in the tasks' order."""
    with open(out / "trials.jsonl", "w") as f:
        for r in results:
            f.write(json.dumps(r) + "\n")


def write_cost(out: Path, wall_s: float, duration_s: float, results: list, workers: int,
               load_before: str, load_after: str) -> None:
    """A run's cost.json: its wall time, the trials' simulated and CPU time, the box's load."""
    sim_s = duration_s * len(results)
    (out / "cost.json").write_text(json.dumps({
        "wall_s": wall_s, "trials": len(results), "simulated_s": sim_s,
        "cpu_s": sum(r["cpu_s"] for r in results),
        "wall_s_per_simulated_s_per_worker": wall_s * workers / sim_s,
        "load_before": load_before, "load_after": load_after, "pid": os.getpid()}, indent=1))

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
    tasks = [(args.muscles, args.first_angle_rad, args.backbone, t,
              Trial3DSpec(rate_hz=args.rate_hz, duration_s=args.duration_s,
                          noise_rad=args.noise_rad, seed=s, perturbation=args.perturbation,
                          controller=tuple(overrides)))
             for s in args.seeds for t in targets]
    args.out.mkdir(parents=True, exist_ok=True)
    load_before = uptime()
    t0 = time.time()
    results = dask_map(_task, tasks, args.workers)
    wall = time.time() - t0
    load_after = uptime()
    write_trials(args.out, results)
    lines = [f"# {args.muscles} muscles, backbone {args.backbone}, seeds {args.seeds}, "
             f"{args.duration_s:g} s, {args.rate_hz:g} Hz, noise {args.noise_rad} rad, "
             f"perturbation {args.perturbation:g}, "
             f"controller overrides {overrides or 'none'}", "",
             "| target | target stable | converged | time to stop error (s) | final error "
             "(per seed) | final true error | tip gap mm | final twist 1/m | "
             "final P kPa (seed 1) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for t in targets:
        rs = [r for r in results if r["label"] == t.label]
        times = [r["time_to_converge_s"] for r in rs if r["converged"]]
        lines.append(
            f"| {t.label} | {t.stable} | {sum(r['converged'] for r in rs)}/{len(rs)} | "
            + (f"{np.mean(times):.2f}" if times else "–") + " | "
            + " ".join(f"{r['final_error']:.3f}" for r in rs) + " | "
            + " ".join(f"{r['final_true_error']:.3f}" for r in rs) + " | "
            + " ".join(f"{r['final_tip_gap_mm']:.1f}" for r in rs) + " | "
            + " ".join(f"{r['final_max_twist_per_m']:.2f}" for r in rs) + " | "
            + ", ".join(f"{v:.2f}" for v in rs[0]["final_pressures_kpa"]) + " |")
    per_seed = {s: sum(r["converged"] for r in results if r["seed"] == s) for s in args.seeds}
    times = [r["time_to_converge_s"] for r in results if r["converged"]]
    lines += ["", f"converged per seed: {per_seed} of {len(targets)}; mean time "
              + (f"{np.mean(times):.2f} s (max {np.max(times):.2f})" if times else "–")
              + f"; QP failures {sum(r['qp_failures'] for r in results)}"]
    (args.out / "summary.md").write_text("\n".join(lines) + "\n")
    write_cost(args.out, wall, args.duration_s, results, args.workers, load_before, load_after)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
