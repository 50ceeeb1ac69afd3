"""Reproduce everything in docs/results.md:

    .venv/bin/python docs/run_results.py [--quick] [--workers N | --scheduler tcp://HOST:8786]

Runs the three experiments through the CLI (figures, JSON and tables into docs/results/), then
the robustness table (plant E +-30 %, muscle force +-20 %, regulator lag 0.05-0.5 s, 2 vs 30 Hz)
and the vision-vs-truth comparison, printed as markdown. Every trial is a task of
``app.cli.cluster.run_tasks`` (default: a LocalCluster with one worker per core); the seeds make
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
from app.cli.cluster import Execution, add_arguments, execution_from_args, run_tasks
from app.cli.experiment import ProgressBar
from app.cli.trial_tasks import TrialTask, run_task, task_label
from core.experiments import TrialSpec, plant_target, run_trial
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
    """One row per (label, rig, spec[, controller]) case: ``trials`` seeds at each of
    PRESSURES_PA, all the cases' trials run as one batch of tasks. Targets are the arm's own
    shapes (core.experiments.plant_target) on the spec's plant."""
    tasks = []
    for i, (label, rig, spec, *controller) in enumerate(cases):
        for p in PRESSURES_PA:
            target = plant_target(rig, (p, 0.0), spec.plant)
            for k in range(trials):
                tasks.append(TrialTask((i, p), f"{label} P={p / 1e3:g} kPa", rig, target,
                                       dataclasses.replace(spec, seed=spec.seed + k),
                                       *controller))
    outcome = run_tasks(run_task, tasks, execution, ProgressBar(first), task_label)
    if outcome.failures or outcome.interrupted:
        for f in outcome.failures:
            print(f"trial failed: {f.label}: {f.error}", file=sys.stderr)
        raise SystemExit(f"{len(outcome.failures)} trials failed"
                         + (", interrupted" if outcome.interrupted else ""))
    lines = [f"| {first} | converged | time to 0.15 (s) | worst (s) | final error | "
             "overshoot (rad) |", "|---|---|---|---|---|---|"]
    for i, (label, *_setup) in enumerate(cases):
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


def _case_rig(rig, **plant):
    return rig.replace(plant=dataclasses.replace(rig.plant, **plant))


MODEL_ERRORS = ((0.75, 0.7), (0.75, 1.3), (1.25, 0.7), (1.25, 1.3))


def model_error_goal(trials: int, execution: Execution, plant: str = "chain",
                     duration_s: float = 15.0, corners=MODEL_ERRORS) -> list[str]:
    """Issue 12's goal: 10/20/30 kPa with the plant's muscle force x0.75/x1.25 and E
    x0.7/x1.3, no calibration, the paper's form against the model correction."""
    rig = load_rig()
    spec = TrialSpec(duration_s=duration_s, plant=plant, perturbation=0.0)
    cases = []
    for fs, es in corners:
        arm = _case_rig(rig, muscle_force_scale=fs, youngs_modulus_scale=es)
        for label, mc in (("paper (P form)", False), ("model correction", True)):
            cases.append((f"{plant}, force × {fs}, E × {es}, {label}", arm, spec,
                          dataclasses.replace(rig.controller, model_correction=mc)))
    return _table(cases, trials, execution, "plant, model error, controller")


def noise_mechanism(pressures_kpa=(5, 10, 15, 20, 25, 30), duration_s: float = 15.0
                    ) -> list[str]:
    """Why the pressure settles low at high targets: the exact model (no per-seed
    perturbation), marker noise on and off, and the shape low-pass of l (the fix) on and off.
    One trial per pressure (seed 0); settled P = mean command over the last second."""
    rig = load_rig()
    cases = [("no noise", 0.0, 0.0), ("noise 0.01 rad (the paper's form)", 0.01, 0.0),
             ("noise 0.01 rad, l at a 0.15 s low-pass of the shape", 0.01, 0.15)]
    lines = ["| case | " + " | ".join(f"{p:g} kPa: P, error" for p in pressures_kpa) + " |",
             "|---|" + "---|" * len(pressures_kpa)]
    for label, noise, tau in cases:
        cfg = dataclasses.replace(rig.controller, model_shape_lowpass_s=tau)
        cells = []
        for p in pressures_kpa:
            r = run_trial(rig, plant_target(rig, (p * 1e3, 0.0)),
                          TrialSpec(duration_s=duration_s, noise_rad=noise, perturbation=0.0),
                          cfg)
            cells.append(f"{np.mean(r.command_pa[-30:, 0]) / 1e3:.2f}, "
                         f"{np.mean(r.error[-30:]):.3f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
    return lines


def damping_sensitivity(trials: int, execution: Execution) -> list[str]:
    """The loop on the plant's old damping (joint 1e-3, drag 0.5) and on the default."""
    rig = load_rig()
    old = _case_rig(rig, joint_damping_n_m_s=1e-3, air_damping_n_s_m2=0.5)
    cases = []
    for label, r in (("joint 1e-2, drag 1.0 (default)", rig),
                     ("joint 1e-3, drag 0.5 (old)", old)):
        cases.append((f"{label}, 30 Hz", r, TrialSpec(duration_s=15.0)))
        cases.append((f"{label}, 2 Hz", r, TrialSpec(rate_hz=2.0, duration_s=30.0)))
    return _table(cases, trials, execution, "plant damping, loop")


# PyElastica's damper as a rate: the drag c per length is c ds per node of mass rho A ds, so
# velocities decay at nu = c / (rho A) (the rig's c = 1.0 N s/m^2 is 5.6 /s).
DAMPING_PER_S = (3.0, 5.0, 10.0)


def drag_for_rate(rig, nu_per_s: float) -> float:
    return nu_per_s * rig.rod.density_kg_m3 * rig.rod.area_m2


def elastica(duration_s: float, execution: Execution, trials: int = 3,
             only: set[str] | None = None) -> None:
    """The paper's experiments and the model-error goal on the Cosserat plant (issue 21):
    ``trials`` seeds per point (5 for Fig. 6), ``duration_s`` each, every trial a Dask task
    (``--workers``). ``only`` picks parts by name (``ELASTICA_PARTS``)."""
    out = OUT / "elastica"
    out.mkdir(parents=True, exist_ok=True)
    where = (["--scheduler", execution.scheduler] if execution.scheduler
             else ["--workers", str(execution.workers)])
    rig = load_rig()

    def run(part: str, *argv: str, sub: str = "") -> None:
        if only is None or part in only:
            rc = cli(["experiment", *argv, "--plant", "elastica", "--duration-s",
                      f"{duration_s:g}", "--out", str(out / part / sub), *where])
            if rc:
                print(f"part {part} failed (exit {rc})", file=sys.stderr)

    run("fig6", "convergence", "--trials", str(max(trials, 5)))
    run("lambda", "convergence", "--pressures-kpa", "20", "30", "--trials", str(trials),
        "--sweep", "controller.regularization=1e-6,1e-5,1e-4,1e-3,1e-2")
    # The chain's cause of the low settle at high pressure (docs/results.md section 3): the
    # marker noise's bias of l, which a low-pass of the shape l sees takes out.
    run("lowpass", "convergence", "--pressures-kpa", "20", "30", "--trials", str(trials),
        "--sweep", "controller.model_shape_lowpass_s=0,0.15")
    run("gain", "gain-sweep", "--trials", str(trials),
        "--lower-bounds", "1e4", "3e4", "1e5", "3e5", "1e6")
    drags = ",".join(f"{drag_for_rate(rig, nu):.4g}" for nu in DAMPING_PER_S)
    run("damping", "convergence", "--trials", str(trials),
        "--sweep", f"plant.air_damping_n_s_m2={drags}")
    # The PD form of Theorem 1 where the P form whips (3 /s), and at the rig's damping: its
    # working gains on the chain (k_bar 1e4, k_theta 3e4; tests/core/test_controller.py) and
    # lambda 1e-2 (docs/model.md, "The QP").
    low = f"{drag_for_rate(rig, DAMPING_PER_S[0]):.4g}"
    run("damping_pd", "convergence", "--trials", str(trials),
        "--sweep", "controller.mode=pd", "--sweep", "controller.gain_lower_bound=1e4",
        "--sweep", "controller.k_theta=3e4", "--sweep", "controller.regularization=1e-2",
        "--sweep", f"plant.air_damping_n_s_m2={low},{rig.plant.air_damping_n_s_m2:g}")
    run("shear", "convergence", "--trials", str(trials),
        "--sweep", "plant.shear_stiffness_scale=1,100")
    for seed in range(trials):  # one trial per pressure and seed
        run("replication", "replication", "--pressures-kpa", "5", "10", "15", "20", "25", "30",
            "--seed", str(seed), sub=f"seed{seed}")
    run("s_shape", "convergence", "--rig", "rigs/sim_2section.toml", "--targets-kpa",
        "10,0,0,10", "20,0,0,20", "0,15,15,0", "--trials", str(trials))
    if only is None or "model_error" in only:
        text = ["## Model error, Cosserat plant",
                *model_error_goal(trials, execution, "elastica", duration_s)]
        (out / "model_error.md").write_text("\n".join(text) + "\n")
        print("\n".join(text))


ELASTICA_PARTS = ("fig6", "lambda", "lowpass", "gain", "damping", "damping_pd", "shear",
                  "replication", "s_shape", "model_error")


def main() -> None:
    ap = argparse.ArgumentParser(description="Reproduce docs/results.md")
    ap.add_argument("--quick", action="store_true", help="2-trial smoke run")
    ap.add_argument("--elastica", action="store_true",
                    help="the Cosserat plant's runs only (heavy: run it niced)")
    ap.add_argument("--part", action="append", choices=ELASTICA_PARTS,
                    help="with --elastica: only these parts (repeatable)")
    add_arguments(ap)
    args = ap.parse_args()
    execution = execution_from_args(args)
    if args.elastica:
        elastica(3.0 if args.quick else 15.0, execution, 1 if args.quick else 3,
                 set(args.part) if args.part else None)
        return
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
            "## Vision vs truth", *vision_vs_truth(1 if quick else 2, execution), "",
            "## Noise mechanism", *noise_mechanism(), "",
            "## Model error, chain plant", *model_error_goal(1 if quick else 3, execution), "",
            "## Damping", *damping_sensitivity(1 if quick else 3, execution)]
    (OUT / "robustness.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))


if __name__ == "__main__":
    main()
