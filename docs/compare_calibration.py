"""Calibrated vs uncalibrated control on the mis-specified sim rig (docs/results.md,
"Calibration" > "Calibrated vs uncalibrated control").

    .venv/bin/python docs/compare_calibration.py [--rig rigs/sim_misspecified.toml] [--json FILE]

1. Calibrate: the default sweep (21 shapes) on the sim rig, estimates from the plant's true
   shape (``--state truth``: no camera, so ``camera_roll`` is not fitted), then
   ``core.calibration.fit``.
2. ``calibrated_sim_rig``: the same physical arm (plant), its controller's model replaced by
   the fit.
3. The paper's convergence experiment (10, 20, 30 kPa on muscle 1, 3 seeded trials each, 15 s)
   and replication (5..30 kPa) with each model. Two kinds of target:
   - "arm": the shape the *arm* takes at the known pressure (how the paper recorded its
     targets), the same target for both models, so the comparison is of the controller only;
   - "model": ``convergence_experiment(rig, ...)`` as written, whose targets are each model's
     own statics at the pressure (for the uncalibrated model that shape may not be one the
     arm can reach at all).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from core.calibration import (  # noqa: E402
    calibrated_sim_rig,
    default_sweep_pressures,
    fit,
    run_sweep,
    truth_source,
)
from core.experiments import (  # noqa: E402
    TrialSpec,
    convergence_experiment,
    plant_target,
    run_trial,
)
from core.params import load_rig  # noqa: E402
from core.plant import perturbed_rig  # noqa: E402
from core.rig import build_rig  # noqa: E402

CONVERGENCE_PA = [10e3, 20e3, 30e3]
REPLICATION_PA = [5e3, 10e3, 15e3, 20e3, 25e3, 30e3]
TRIALS = 3
SPEC = TrialSpec(duration_s=15)


def calibrate(rig):
    hw = build_rig(rig)
    try:
        data = run_sweep(hw, truth_source(hw), default_sweep_pressures(rig.max_pressures_pa))
    finally:
        hw.close()
    free = ("ej", "force_scale_1", "force_scale_2", "dead_zone_1", "dead_zone_2", "clamp_angle")
    return fit(rig, data, free)


def convergence_rows(results) -> list[dict]:
    rows = []
    for p, trials in results.items():
        t = [r.time_to_converge_s for r in trials if r.converged]
        rows.append({"p_kpa": p / 1e3, "converged": sum(r.converged for r in trials),
                     "trials": len(trials),
                     "t_mean_s": float(np.mean(t)) if t else None,
                     "t_std_s": float(np.std(t)) if t else None,
                     "final_error": float(np.mean([r.final_error for r in trials]))})
    return rows


def arm_convergence(rig, arm) -> dict:
    # convergence_experiment's loop, with the arm's own shape as the target.
    out = {}
    for p in CONVERGENCE_PA:
        target = plant_target(arm, (p, 0.0))
        out[p] = [run_trial(rig, target, dataclasses.replace(SPEC, seed=SPEC.seed + i))
                  for i in range(TRIALS)]
    return out


def replication_rows(rig, arm, arm_targets: bool) -> list[dict]:
    rows = []
    for p in REPLICATION_PA:
        target = plant_target(arm if arm_targets else rig, (p, 0.0))
        r = run_trial(rig, target, SPEC)
        rows.append({"p_kpa": p / 1e3, "settled_kpa": float(r.final_pressures_pa[0]) / 1e3,
                     "final_error": r.final_error, "converged": r.converged})
    return rows


def md_convergence(rows) -> str:
    lines = ["| P (kPa) | converged | time to converge (s) | mean final error |",
             "|---|---|---|---|"]
    for r in rows:
        t = "—" if r["t_mean_s"] is None else f"{r['t_mean_s']:.2f} ± {r['t_std_s']:.2f}"
        lines.append(f"| {r['p_kpa']:g} | {r['converged']}/{r['trials']} | {t} | "
                     f"{r['final_error']:.3f} |")
    return "\n".join(lines)


def md_replication(rows) -> str:
    lines = ["| target P (kPa) | settled P (kPa) | ΔP (kPa) | final error | converged |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['p_kpa']:g} | {r['settled_kpa']:.2f} | "
                     f"{r['settled_kpa'] - r['p_kpa']:+.2f} | {r['final_error']:.3f} | "
                     f"{r['converged']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default=str(ROOT / "rigs" / "sim_misspecified.toml"))
    ap.add_argument("--json", help="also write every number to this file")
    args = ap.parse_args(argv)
    rig = load_rig(Path(args.rig))
    arm = perturbed_rig(rig)  # what the arm physically is (for the "arm" targets)
    t0 = time.monotonic()
    result = calibrate(rig)
    t_cal = time.monotonic() - t0
    cal = calibrated_sim_rig(rig, result)
    print(f"calibration: {t_cal:.1f} s, rms {math.degrees(result.rms_rad):.4f} deg "
          f"(uncalibrated {math.degrees(result.nominal_rms_rad):.3f} deg)")
    for row in result.table():
        print(f"  {row['name']:<14} nominal {row['nominal']:.6g}  fitted {row['fitted']:.6g}"
              f"  ± {row['sigma']:.2g}")
    out: dict = {"calibration": {"rms_rad": result.rms_rad,
                                 "nominal_rms_rad": result.nominal_rms_rad,
                                 "table": result.table(), "seconds": t_cal}}
    for label, model in (("uncalibrated", rig), ("calibrated", cal)):
        t0 = time.monotonic()
        conv_arm = convergence_rows(arm_convergence(model, arm))
        conv_model = convergence_rows(convergence_experiment(model, CONVERGENCE_PA, TRIALS,
                                                             SPEC))
        rep_arm = replication_rows(model, arm, True)
        rep_model = replication_rows(model, arm, False)
        out[label] = {"convergence_arm_targets": conv_arm,
                      "convergence_model_targets": conv_model,
                      "replication_arm_targets": rep_arm,
                      "replication_model_targets": rep_model,
                      "seconds": time.monotonic() - t0}
        print(f"\n## {label} ({out[label]['seconds']:.0f} s)")
        print("\nconvergence, arm targets\n" + md_convergence(conv_arm))
        print("\nconvergence, model targets (convergence_experiment as written)\n"
              + md_convergence(conv_model))
        print("\nreplication, arm targets\n" + md_replication(rep_arm))
        print("\nreplication, model targets\n" + md_replication(rep_model))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
