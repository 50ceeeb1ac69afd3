"""What holds the two-section arm's 20,0,0,20 kPa S target at ||e|| ~ 0.15 (docs/results.md §7):
each suspect switched off alone, five seeds each, the paper's controller.

    .venv/bin/python docs/s_shape_isolate.py

Suspects: the marker noise (``noise_rad`` 0.01 -> 0), the plant's per-seed perturbation of E
and the muscle force (5 % -> 0), and the muscle law: the controller's model lets a muscle go
slack past eps_max, the plant's chambers resist over-contraction (core.models). The last is
switched by giving the controller the plant's law (core.controller's RodModel with
slack_muscles=False) for this run only.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from unittest import mock

import numpy as np

import core.controller
from core.experiments import TrialSpec, plant_target, run_trial
from core.models import RodModel
from core.params import load_rig

RIG = Path(__file__).resolve().parent.parent / "rigs" / "sim_2section.toml"


def row(label: str, spec: TrialSpec, plants_law: bool = False) -> str:
    rig = load_rig(RIG)
    target = plant_target(rig, (20e3, 0.0, 0.0, 20e3))
    patch = (mock.patch.object(core.controller, "RodModel",
                               functools.partial(RodModel, slack_muscles=False))
             if plants_law else mock.patch.object(core.controller, "RodModel", RodModel))
    with patch:
        rs = [run_trial(rig, target, dataclasses.replace(spec, seed=s)) for s in range(5)]
    tail = [float(np.mean(r.error[-60:])) for r in rs]
    settled = np.mean([r.final_pressures_pa for r in rs], axis=0) / 1e3
    return (f"| {label} | {sum(r.converged for r in rs)}/5 | {np.mean(tail):.3f} | "
            f"{', '.join(f'{v:.1f}' for v in settled)} |")


def main() -> None:
    base = TrialSpec(duration_s=15.0)
    print("| switched off | converged | mean error, last 2 s | settled P (kPa) |")
    print("|---|---|---|---|")
    print(row("nothing (default)", base))
    print(row("marker noise", dataclasses.replace(base, noise_rad=0.0)))
    print(row("plant perturbation", dataclasses.replace(base, perturbation=0.0)))
    print(row("law mismatch (controller given the plant's law)", base, plants_law=True))
    print(row("noise and law mismatch", dataclasses.replace(base, noise_rad=0.0),
              plants_law=True))


if __name__ == "__main__":
    main()
