"""Reproduce everything in docs/results.md:

    .venv/bin/python docs/run_results.py [--quick] [--workers N | --scheduler tcp://HOST:8786]

Runs the three experiments through the CLI (figures, JSON and tables into docs/results/), then
the robustness table (plant E +-30 %, muscle force +-20 %, regulator lag 0.05-0.5 s, 2 vs 30 Hz)
and the vision-vs-truth comparison, printed as markdown. Every trial is a task of
``app.cluster.run_tasks`` (default: a LocalCluster with one worker per core); the seeds make
the numbers the same on any number of workers.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np

from app.cli import main as cli
from app.cli_experiment import ProgressBar
from app.cluster import Execution, add_arguments, execution_from_args, run_tasks
from app.trial_tasks import TrialTask, run_task, task_label
from core.experiments import TrialSpec, plant_target
from core.params import load_rig

OUT = Path(__file__).resolve().parent / "results"
PRESSURES_PA = (10e3, 20e3, 30e3)


def _row(label: str, rs: list) -> str:
    conv = [r.time_to_converge_s for r in rs if r.converged]
    t = f"{np.mean(conv):.2f} ± {np.std(conv):.2f}" if conv else "—"
    worst = max((r.time_to_converge_s or np.inf) for r in rs)
    return (f"| {label} | {sum(r.converged for r in rs)}/{len(rs)} | {t} | "
            f"{'—' if not np.isfinite(worst) else f'{worst:.2f}'} | "
            f"{np.mean([r.final_error for r in rs]):.3f} | "
            f"{np.mean([r.overshoot_rad for r in rs]):.2f} |")


def _table(cases: list, trials: int, execution: Execution, first: str) -> list[str]:
    """One row per (label, rig, spec) case: ``trials`` seeds at each of PRESSURES_PA, all the
    cases' trials run as one batch of tasks."""
    tasks = []
    for i, (label, rig, spec) in enumerate(cases):
        for p in PRESSURES_PA:
            target = plant_target(rig, (p, 0.0))
            for k in range(trials):
                tasks.append(TrialTask((i, p), f"{label} P={p / 1e3:g} kPa", rig, target,
                                       dataclasses.replace(spec, seed=spec.seed + k)))
    outcome = run_tasks(run_task, tasks, execution, ProgressBar(first), task_label)
    if outcome.failures or outcome.interrupted:
        for f in outcome.failures:
            print(f"trial failed: {f.label}: {f.error}", file=sys.stderr)
        raise SystemExit(f"{len(outcome.failures)} trials failed"
                         + (", interrupted" if outcome.interrupted else ""))
    lines = [f"| {first} | converged | time to 0.15 (s) | worst (s) | final error | "
             "overshoot (rad) |", "|---|---|---|---|---|---|"]
    for i, (label, _rig, _spec) in enumerate(cases):
        rs = [r for t, r in zip(tasks, outcome.results, strict=True) if t.group[0] == i]
        lines.append(_row(label, rs))
    return lines


def robustness(trials: int, execution: Execution) -> list[str]:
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
    return _table(cases, trials, execution, "case")


def vision_vs_truth(trials: int, execution: Execution) -> list[str]:
    rig = load_rig()
    cases = [(state, rig, TrialSpec(duration_s=12.0, state=state))
             for state in ("truth", "vision")]
    return _table(cases, trials, execution, "state")


def main() -> None:
    ap = argparse.ArgumentParser(description="Reproduce docs/results.md")
    ap.add_argument("--quick", action="store_true", help="2-trial smoke run")
    add_arguments(ap)
    args = ap.parse_args()
    execution = execution_from_args(args)
    with contextlib.ExitStack() as stack:
        if execution.uses_dask and execution.scheduler is None:
            # One LocalCluster for every experiment and table, not one started per command.
            from distributed import LocalCluster

            cluster = stack.enter_context(LocalCluster(
                n_workers=execution.workers, threads_per_worker=1, dashboard_address=":0",
                silence_logs=logging.ERROR))
            execution = Execution(scheduler=cluster.scheduler_address)
        where = ["--scheduler", execution.scheduler] if execution.scheduler else ["--workers",
                                                                                  "1"]
        _run(2 if args.quick else 5, args.quick, where, execution)


def _run(trials: int, quick: bool, where: list[str], execution: Execution) -> None:
    OUT.mkdir(exist_ok=True)
    for sub, extra in (("convergence", ["--trials", str(trials)]),
                       ("gain-sweep", ["--trials", str(trials)]),
                       ("replication", [])):
        cli(["experiment", sub, "--out", str(OUT), *extra, *where])
    cli(["experiment", "convergence", "--trials", str(trials), "--rate-hz", "2",
         "--duration-s", "30", "--out", str(OUT / "rate_2hz"), *where])
    text = ["## Robustness", *robustness(1 if quick else 3, execution), "",
            "## Vision vs truth", *vision_vs_truth(1 if quick else 2, execution)]
    (OUT / "robustness.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))


if __name__ == "__main__":
    main()
