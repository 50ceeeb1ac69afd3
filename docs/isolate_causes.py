"""The cause-isolation runs docs/results.md cites (chain plant, seed 0, exact model unless
said): switch a suspect off and on and see the result move.

    .venv/bin/python docs/isolate_causes.py noise      # why the pressure settles low
    .venv/bin/python docs/isolate_causes.py gain       # why low k_bar fails

``noise``: 20 and 30 kPa targets, 12 s, marker noise 0.01 rad; the QP's model l (l0, B) built
from the noisy shape (the paper's loop) or from the noise-free one with e_theta still noisy, the
reverse, both through a 0.2-per-period low-pass, and the gains held at k_bar. ``gain``: the
20 kPa target at k_bar = 1e4 ... 1e6, seeds 0-2: as run, without the per-seed 5 % plant
perturbation, without noise too, and at 2 Hz.
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

from core.controller import QPController
from core.estimation import truth_estimate
from core.experiments import TrialSpec, plant_target, run_trial
from core.loop import control_step
from core.params import load_rig
from core.plant import Plant


def _noise_trial(rig, pressure_pa: float, mode: str, duration_s: float = 12.0):
    target = plant_target(rig, (pressure_pa, 0.0))
    config = rig.controller
    if mode == "gains held at k_bar":
        config = dataclasses.replace(config, gain_upper_ratio=1.000001)
    ctrl, plant, rng = QPController(rig, config), Plant(rig), np.random.default_rng(0)
    model_input = ctrl.model.actual_input
    dt, cmds, errs, smooth = 1 / 30, [], [], None
    for k in range(int(duration_s * 30)):
        noisy = truth_estimate(plant.grid, plant.theta, k * dt, rng, 0.01)
        clean = truth_estimate(plant.grid, plant.theta, k * dt)
        est = noisy
        if mode == "l from the noise-free shape":
            ctrl.model.actual_input = lambda _th, c=clean.theta_grid_rad: model_input(c)
        elif mode == "e from the noise-free shape":
            ctrl.model.actual_input = lambda _th, n=noisy.theta_grid_rad: model_input(n)
            est = clean
        elif mode == "both through a low-pass":
            smooth = (noisy.theta_grid_rad if smooth is None
                      else smooth + 0.2 * (noisy.theta_grid_rad - smooth))
            est = dataclasses.replace(noisy, theta_grid_rad=smooth)
        out = control_step(ctrl, est, target)
        plant.step(dt, out.command_pa)
        cmds.append(out.command_pa[0])
        errs.append(out.error_norm)
    return np.mean(cmds[-60:]) / 1e3, np.mean(errs[-60:])


def noise() -> None:
    rig = load_rig()
    print("| case | 20 kPa: settled P, error | 30 kPa: settled P, error |\n|---|---|---|")
    for mode in ("the paper's loop", "l from the noise-free shape",
                 "e from the noise-free shape", "both through a low-pass",
                 "gains held at k_bar"):
        cells = [_noise_trial(rig, p, mode) for p in (20e3, 30e3)]
        print(f"| {mode} | " + " | ".join(f"{p:.2f} kPa, {e:.3f}" for p, e in cells) + " |",
              flush=True)


def gain() -> None:
    rig = load_rig()
    target = plant_target(rig, (20e3, 0.0))
    cases = (("as run", TrialSpec()), ("no perturbation", TrialSpec(perturbation=0.0)),
             ("no perturbation, no noise", TrialSpec(perturbation=0.0, noise_rad=0.0)),
             ("2 Hz", TrialSpec(rate_hz=2.0, duration_s=30.0)))
    print("| k̄ | " + " | ".join(c for c, _ in cases) + " |\n|---|" + "---|" * len(cases))
    for kb in (1e4, 3e4, 3e5, 1e6):
        cfg = dataclasses.replace(rig.controller, gain_lower_bound=kb)
        cells = []
        for _label, spec in cases:
            rs = [run_trial(rig, target, dataclasses.replace(spec, seed=s), cfg)
                  for s in range(3)]
            cells.append(f"{sum(r.converged for r in rs)}/3, error "
                         f"{np.mean([r.final_error for r in rs]):.3f}")
        print(f"| {kb:g} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    {"noise": noise, "gain": gain}[sys.argv[1] if len(sys.argv) > 1 else "noise"]()
