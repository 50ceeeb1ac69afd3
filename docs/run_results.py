"""Reproduce everything in docs/results.md: .venv/bin/python docs/run_results.py [--quick]

Runs the three experiments through the CLI (figures, JSON and tables into docs/results/), then
the robustness table (plant E +-30 %, muscle force +-20 %, regulator lag 0.05-0.5 s, 2 vs 30 Hz)
and the vision-vs-truth comparison, printed as markdown.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from app.cli import main as cli
from core.experiments import TrialSpec, convergence_experiment
from core.params import load_rig

OUT = Path(__file__).resolve().parent / "results"


def _row(label: str, results: dict) -> str:
    rs = [r for v in results.values() for r in v]
    conv = [r.time_to_converge_s for r in rs if r.converged]
    t = f"{np.mean(conv):.2f} ± {np.std(conv):.2f}" if conv else "—"
    worst = max((r.time_to_converge_s or np.inf) for r in rs)
    return (f"| {label} | {sum(r.converged for r in rs)}/{len(rs)} | {t} | "
            f"{'—' if not np.isfinite(worst) else f'{worst:.2f}'} | "
            f"{np.mean([r.final_error for r in rs]):.3f} | "
            f"{np.mean([r.overshoot_rad for r in rs]):.2f} |")


def robustness(trials: int) -> list[str]:
    rig = load_rig()
    base = TrialSpec(duration_s=15.0)
    cases = [("nominal, 30 Hz", rig, base)]
    for s in (0.7, 1.3):
        cases.append((f"plant E × {s}", rig.replace(
            plant=dataclasses.replace(rig.plant, youngs_modulus_scale=s)), base))
    for s in (0.8, 1.2):
        cases.append((f"muscle force × {s}", rig.replace(
            plant=dataclasses.replace(rig.plant, muscle_force_scale=s)), base))
    for tau in (0.05, 0.5):
        cases.append((f"regulator lag {tau} s", rig.replace(
            regulator=dataclasses.replace(rig.regulator, time_constant_s=tau)), base))
    cases.append(("2 Hz (the paper's loop)", rig, dataclasses.replace(base, rate_hz=2.0,
                                                                     duration_s=30.0)))
    cases.append(("30 Hz, 0.1 s camera delay", rig, dataclasses.replace(base, delay_s=0.1)))
    lines = ["| case | converged | time to 0.15 (s) | worst (s) | final error | overshoot (rad) |",
             "|---|---|---|---|---|---|"]
    for label, r, spec in cases:
        res = convergence_experiment(r, [10e3, 20e3, 30e3], trials, spec)
        lines.append(_row(label, res))
        print(lines[-1], flush=True)
    return lines


def vision_vs_truth(trials: int) -> list[str]:
    rig = load_rig()
    lines = ["| state | converged | time to 0.15 (s) | worst (s) | final error | overshoot (rad) |",
             "|---|---|---|---|---|---|"]
    for state in ("truth", "vision"):
        res = convergence_experiment(rig, [10e3, 20e3, 30e3], trials,
                                     TrialSpec(duration_s=12.0, state=state))
        lines.append(_row(state, res))
        print(lines[-1], flush=True)
    return lines


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    trials = 2 if quick else 5
    OUT.mkdir(exist_ok=True)
    for sub, extra in (("convergence", ["--trials", str(trials)]),
                       ("gain-sweep", ["--trials", str(trials)]),
                       ("replication", [])):
        cli(["experiment", sub, "--out", str(OUT), *extra])
    cli(["experiment", "convergence", "--trials", str(trials), "--rate-hz", "2",
         "--duration-s", "30", "--out", str(OUT / "rate_2hz")])
    text = ["## Robustness", *robustness(3 if not quick else 1), "",
            "## Vision vs truth", *vision_vs_truth(2 if not quick else 1)]
    (OUT / "robustness.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))
