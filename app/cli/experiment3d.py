"""`softarm experiment convergence|tracking --rig <3D rig>` (issue 38): the 3D experiments of
core/experiments3d.py (posture convergence) and core/tracking3d.py (the tip circling a cone),
each trial a task of ``app.cli.cluster.run_tasks`` (in this process, a Dask LocalCluster or
``--scheduler``), as the planar commands (app/cli/experiment.py dispatches here when the rig's
muscles sit around the backbone; planar rigs keep the planar path).

The rig is read by ``core.muscle_ring.load_rig3d``: its muscles' angles are the layout
(``MuscleLayout3D.from_rig``), its [rod3d] the backbone of the targets, the controller's model
and the plant alike. ``--plant elastica`` (the default where PyElastica is installed) is the
3D Cosserat rod, the independent judge; ``--plant chain`` the 3D chain (core/plant3d.py), the
controller's own model: a twin, not a validation. ``--sweep controller.FIELD=V1,V2`` sets the
3D QP's settings (one value: an override; several: a grid), ``--model-correction`` switches
the model correction on (off by default in 3D: the issue-38 programme's trials ran without).

Each run writes ``<stem>.json`` (the settings, per-target or per-frequency statistics, per-seed
results, each trial's summary), ``<stem>.csv`` (a row per trial), ``<stem>.trials.jsonl`` (each
trial's record with its time series), ``<stem>.md`` (the tables) and ``<stem>.cost.json`` (wall
and CPU seconds, the box's load as ``uptime`` says before and after the trials).

docs/issue38_convergence.py and docs/issue38_cone.py (the issue's recorded runs, on ring rigs
built from rigs/sim.toml with their named backbones) run their trials through this module's
task, writers and tables.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib.util
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.cli.cluster import Outcome, execution_from_args
from app.cli.sweep import SweepPoint, apply_point, grid, parse_axis
from core.experiments import PD_GAINS, TrialSpec
from core.experiments3d import (
    PLANTS3D,
    Target3D,
    Trial3DSpec,
    direction_targets,
    run_trial3d,
    target_from_statics,
)
from core.params import RigError, RigParams
from core.rod3d import MuscleLayout3D, Rod3DParams, frames_at
from core.tracking3d import Cone3D, cone_trajectory, run_tracking3d, tip_azimuth

__all__ = ["Task3D", "run_task3d", "task3d_label", "default_plant3d", "plant_note",
           "uptime", "write_trials", "write_cost", "write_csv", "convergence_table",
           "cone_check", "run_trials3d", "run_convergence3d", "run_tracking3d_experiment"]

# What each 3D plant is, in every output's header.
PLANT_NOTES = {
    "elastica": "PyElastica's 3D Cosserat rod (core/plant_elastica3d.py): the independent judge",
    "chain": "the 3D chain (core/plant3d.py): the controller's own model, a twin, not a "
             "validation",
}
DEFAULT_MAGNITUDES_KPA = (2.0, 4.0, 6.0)
DEFAULT_DURATION_S = 6.0
DEFAULT_FREQUENCY_HZ = (0.1,)
DEFAULT_CONE_KPA = 4.0
DEFAULT_PHASES = 36
# The per-step series of a trial's record: in <stem>.trials.jsonl, not in the summaries.
SERIES = ("t_s", "error", "true_error", "command_pa", "tip_m", "target_tip_m",
          "max_twist_per_m", "wall_s", "cpu_s")


def default_plant3d() -> str:
    """The PyElastica rod where it is installed (the judge), else the 3D chain twin."""
    return "elastica" if importlib.util.find_spec("elastica") is not None else "chain"


def plant_note(plant: str) -> str:
    return PLANT_NOTES[plant]


# -- the task -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task3D:
    """One 3D trial as a picklable task: a posture target (``Target3D``) or a cone to track
    (``Cone3D``, with the tracking's lead and feedforward weight), with everything its result
    depends on. ``group`` places the result in the tables; ``label`` names it in a failure."""

    group: tuple[Any, ...]
    label: str
    rig: RigParams
    layout: MuscleLayout3D
    shape: Target3D | Cone3D
    spec: Trial3DSpec
    rod3d: Rod3DParams | None = None
    lead_s: float = 0.0
    feedforward_weight: float = 0.0
    feedforward_corrected: bool = False

    def describe(self) -> dict[str, Any]:
        """The task as plain data, for a failure's record in the results JSON."""
        return {"label": self.label, "seed": self.spec.seed,
                "spec": dataclasses.asdict(self.spec)}


def run_task3d(task: Task3D) -> dict:
    """The trial's record (core.experiments3d.run_trial3d's or core.tracking3d
    .run_tracking3d's), with its wall and CPU seconds (``wall_s``, ``cpu_s``)."""
    t0, c0 = time.time(), time.process_time()
    if isinstance(task.shape, Cone3D):
        out = run_tracking3d(task.rig, task.layout, task.shape, task.spec, rod3d=task.rod3d,
                             lead_s=task.lead_s, feedforward_weight=task.feedforward_weight,
                             feedforward_corrected=task.feedforward_corrected)
    else:
        out = run_trial3d(task.rig, task.layout, task.shape, task.spec, rod3d=task.rod3d)
    out["wall_s"], out["cpu_s"] = time.time() - t0, time.process_time() - c0
    return out


def task3d_label(task: Task3D) -> str:
    return f"{task.label} (seed {task.spec.seed})"


def run_trials3d(tasks: list[Task3D], execution, what: str, progress=None) -> Outcome:
    """Every task through ``app.cli.cluster.run_tasks`` (results in the tasks' order), each
    failure said on stderr with its label and seed."""
    from app.cli.cluster import run_tasks
    from app.cli.experiment import ProgressBar, report_outcome

    outcome = run_tasks(run_task3d, tasks, execution, progress or ProgressBar(what),
                        task3d_label)
    report_outcome(outcome, len(tasks), what)
    return outcome


# -- the writers ----------------------------------------------------------------------------
def uptime() -> str:
    """The box's load as ``uptime`` prints it (each run records it before and after)."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError as exc:  # pragma: no cover - a box without uptime
        return f"uptime: {exc}"


def write_trials(path: Path, results: list[dict]) -> None:
    """One JSON line per trial's record, in the tasks' order."""
    with open(path, "w") as f:
        for r in results:
            f.write(json.dumps(r) + "\n")


def write_cost(path: Path, wall_s: float, sim_s: float, results: list[dict],
               workers: int | None, load_before: str, load_after: str,
               plant: str | None = None) -> None:
    """A run's cost: its wall time, the trials' simulated (``sim_s``, together) and CPU time,
    the box's load before and after (``uptime``)."""
    cost = {"wall_s": wall_s, "trials": len(results), "simulated_s": sim_s,
            "cpu_s": sum(r["cpu_s"] for r in results),
            "wall_s_per_simulated_s_per_worker": (wall_s * workers / sim_s
                                                  if sim_s and workers else None),
            "load_before": load_before, "load_after": load_after, "pid": os.getpid()}
    if plant is not None:
        cost = {"plant": plant, **cost}
    path.write_text(json.dumps(cost, indent=1))


def write_csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    """A row per trial; list values joined by spaces."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for row in rows:
            w.writerow([" ".join(f"{x:g}" for x in v) if isinstance(v, list)
                        else ("" if v is None else v) for v in (row.get(c) for c in columns)])


def summary_of(record: dict) -> dict:
    """A trial's record less its per-step series."""
    return {k: v for k, v in record.items() if k not in SERIES}


def convergence_table(targets: list[Target3D], results: list[dict], seeds: list[int]
                      ) -> list[str]:
    """Markdown: a row per target (converged of the seeds, mean time, final errors per seed,
    tip gap, twist, seed 1's final pressures), then the converged count per seed."""
    lines = ["| target | target stable | converged | time to stop error (s) | final error "
             "(per seed) | final true error | tip gap mm | final twist 1/m | "
             "final P kPa (first seed) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for t in targets:
        rs = [r for r in results if r["label"] == t.label]
        if not rs:
            continue
        times = [r["time_to_converge_s"] for r in rs if r["converged"]]
        lines.append(
            f"| {t.label} | {t.stable} | {sum(r['converged'] for r in rs)}/{len(rs)} | "
            + (f"{np.mean(times):.2f}" if times else "–") + " | "
            + " ".join(f"{r['final_error']:.3f}" for r in rs) + " | "
            + " ".join(f"{r['final_true_error']:.3f}" for r in rs) + " | "
            + " ".join(f"{r['final_tip_gap_mm']:.1f}" for r in rs) + " | "
            + " ".join(f"{r['final_max_twist_per_m']:.2f}" for r in rs) + " | "
            + ", ".join(f"{v:.2f}" for v in rs[0]["final_pressures_kpa"]) + " |")
    per_seed = {s: sum(r["converged"] for r in results if r["seed"] == s) for s in seeds}
    times = [r["time_to_converge_s"] for r in results if r["converged"]]
    lines += ["", f"converged per seed: {per_seed} of {len(targets)}; mean time "
              + (f"{np.mean(times):.2f} s (max {np.max(times):.2f})" if times else "–")
              + f"; QP failures {sum(r['qp_failures'] for r in results)}"]
    return lines


def cone_check(cone: Cone3D) -> dict:
    """How the cone came out: its bends, the tip tangent's tilt and azimuth against the
    phases, the tip's radius and height, whether every phase is a stable equilibrium."""
    az = [math.remainder(tip_azimuth(t) - p, 2 * math.pi)
          for t, p in zip(cone.tips_m, cone.phases_rad, strict=True)]
    turn = np.unwrap([tip_azimuth(t) for t in [*cone.tips_m, cone.tips_m[0]]])
    radius = np.hypot(cone.tips_m[:, 0], cone.tips_m[:, 1])
    # The tip's own frame (half a segment past the last centre) and its tangent.
    tip_frames = np.array([frames_at(cone.grid, r, cone.clamp, np.array([cone.grid.length_m]))[0]
                           for r in cone.rotations])
    tangent = tip_frames[:, :, 2]
    tilt = np.degrees(np.arccos(np.clip(tangent[:, 2], -1.0, 1.0)))
    tangent_off = np.degrees([math.remainder(math.atan2(t[1], t[0]) - p, 2 * math.pi)
                              for t, p in zip(tangent, cone.phases_rad, strict=True)])
    return {"phases": cone.k, "frequency_hz": cone.frequency_hz,
            "magnitude_kpa": cone.magnitude_pa / 1e3,
            "reference_bend_deg": math.degrees(cone.reference_bend_rad),
            "bend_deg_range": [float(np.degrees(cone.bends_rad.min())),
                               float(np.degrees(cone.bends_rad.max()))],
            "tip_tangent_tilt_deg_range": [float(tilt.min()), float(tilt.max())],
            "tip_tangent_azimuth_off_phase_deg_range": [float(tangent_off.min()),
                                                        float(tangent_off.max())],
            "azimuth_error_deg_max": float(np.degrees(np.max(np.abs(az)))),
            "azimuth_turn_per_cycle_rad": float(turn[-1] - turn[0]),
            "tip_radius_mm_range": [float(1e3 * radius.min()), float(1e3 * radius.max())],
            "tip_z_mm_range": [float(1e3 * cone.tips_m[:, 2].min()),
                               float(1e3 * cone.tips_m[:, 2].max())],
            "all_stable": all(cone.stable),
            "pressures_kpa": np.round(cone.pressures_pa / 1e3, 3).tolist()}


# -- the command's checks -------------------------------------------------------------------
# Options of the planar commands a 3D rig cannot take: (dest, flag, what to use instead).
PLANAR_ONLY = {
    "convergence": (("pressures_kpa", "--pressures-kpa", "--magnitudes-kpa"),
                    ("targets_kpa", "--targets-kpa", "--magnitudes-kpa"),
                    ("trials", "--trials", "--seeds"), ("seed", "--seed", "--seeds")),
    "tracking": (("between_kpa", "--between-kpa", "--magnitude-kpa (the cone)"),
                 ("trials", "--trials", "--seeds"), ("seed", "--seed", "--seeds"),
                 ("no_rate", "--no-rate", None), ("oracle_feedforward", "--oracle-feedforward",
                                                   None),
                 ("no_rate_lowpass", "--no-rate-lowpass", None)),
}
COMMON_PLANAR_ONLY = (("controller", "--controller", "--sweep controller.FIELD=V"),
                      ("set_params", "--set", "--sweep controller.FIELD=V"))


def _refuse_planar_options(args: argparse.Namespace) -> None:
    for dest, flag, instead in (*PLANAR_ONLY[args.experiment], *COMMON_PLANAR_ONLY):
        value = getattr(args, dest, None)
        if value is not None and value is not False and value != []:  # given (0 included)
            hint = f" (use {instead})" if instead else ""
            raise ValueError(f"{flag}: planar rigs only; this 3D rig's experiment "
                             f"{args.experiment} does not take it{hint}")
    if args.state != "truth":
        raise ValueError(f"--state {args.state}: planar rigs only; the 3D trials estimate from "
                         "the plant's frames at the markers with --noise-rad")
    if args.delay_s != 0:
        raise ValueError("--delay-s: planar rigs only; the 3D trials have no measurement delay")


def _plant(args: argparse.Namespace) -> str:
    plant = args.plant or default_plant3d()
    if plant not in PLANTS3D:
        raise ValueError(f"--plant {plant}: unknown on a 3D rig (one of "
                         f"{', '.join(PLANTS3D)}; elastica-endclamp is planar only)")
    if plant == "elastica" and importlib.util.find_spec("elastica") is None:
        raise ValueError("--plant elastica needs PyElastica: pip install -e '.[elastica]' "
                         "(or --plant chain: the controller's own model, a twin)")
    return plant


def _positive(values, flag: str) -> list[float]:
    for v in values:
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{flag}: {v:g} must be positive")
    return list(values)


def _magnitudes(rig: RigParams, values_kpa, flag: str) -> list[float]:
    """Bend magnitudes (kPa): positive, within every muscle's limit (a magnitude is the
    pressure of the one-muscle bend), none twice; in Pa."""
    pmax = min(rig.max_pressures_pa) / 1e3
    for v in _positive(values_kpa, flag):
        if v > pmax:
            raise ValueError(f"{flag}: {v:g} kPa is beyond the muscles' limit ({pmax:g} kPa)")
    if len(set(values_kpa)) != len(values_kpa):
        raise ValueError(f"{flag}: a magnitude is given twice")
    return [v * 1e3 for v in values_kpa]


def _seeds(args: argparse.Namespace) -> list[int]:
    seeds = list(args.seeds) if args.seeds is not None else [0]
    if len(set(seeds)) != len(seeds):
        raise ValueError("--seeds: a seed is given twice")
    return seeds


def _spec(args: argparse.Namespace, plant: str, duration_s: float, seed: int = 0,
          controller: tuple = ()) -> Trial3DSpec:
    """The trial spec, its fields' errors said by their options."""
    try:
        return Trial3DSpec(rate_hz=args.rate_hz, duration_s=duration_s, noise_rad=args.noise_rad,
                           seed=seed, perturbation=args.perturbation, controller=controller,
                           plant=plant)
    except ValueError as exc:
        field, _, rest = str(exc).partition(" ")
        raise ValueError(f"--{field.replace('_', '-')} {rest}") from None


@dataclass
class _Points3D:
    """The --sweep grid of the QP's settings: per point, its controller overrides."""

    names: list[str]
    points: list[SweepPoint]
    overrides: list[tuple[tuple[str, Any], ...]]


def _points(args: argparse.Namespace, rig: RigParams, base: tuple[tuple[str, Any], ...],
            taken: dict[str, str]) -> _Points3D:
    """``--sweep controller.FIELD=...`` (the 3D QP's settings only) as override tuples, each
    point's on top of ``base`` (--mode's, --model-correction's)."""
    axes = []
    for text in args.sweep:
        axis = parse_axis(text, rig, TrialSpec())
        if axis.section != "controller":
            raise RigError(f"--sweep {axis.name}: a 3D rig's experiments sweep the controller's "
                           "settings only (controller.FIELD)")
        if axis.name in taken:
            raise RigError(f"--sweep {axis.name}: this experiment sets it ({taken[axis.name]})")
        axes.append(axis)
    points = grid(axes)
    base_rig = rig.replace(controller=dataclasses.replace(rig.controller, **dict(base)))
    overrides = []
    for pt in points:
        prig, _ = apply_point(base_rig, TrialSpec(), pt)
        changed = {f.name: getattr(prig.controller, f.name)
                   for f in dataclasses.fields(prig.controller)
                   if getattr(prig.controller, f.name) != getattr(rig.controller, f.name)}
        overrides.append(tuple({**dict(base), **changed}.items()))
    return _Points3D([a.name for a in axes], points, overrides)


def _where(point: SweepPoint) -> str:
    return f" [{point.label()}]" if point.values else ""


def _base_overrides(args: argparse.Namespace) -> list[tuple[str, Any]]:
    return ([("model_correction", bool(args.model_correction))]
            if args.model_correction is not None else [])


def _header(args: argparse.Namespace, rig: RigParams, plant: str, seeds: list[int],
            overrides: tuple) -> dict:
    return {"experiment": args.experiment, "dimensions": 3, "rig": rig.name,
            "muscle_angles_deg": [round(math.degrees(a), 6) for a in rig.muscle_angles_rad],
            "rod3d": dataclasses.asdict(rig.rod3d or Rod3DParams()),
            "plant": plant, "plant_note": plant_note(plant), "rate_hz": args.rate_hz,
            "noise_rad": args.noise_rad, "perturbation": args.perturbation, "seeds": seeds,
            "stop_error": rig.controller.stop_error,
            "model_correction": dict(overrides).get("model_correction", False)}


def _title(what: str, args: argparse.Namespace, rig: RigParams, plant: str, seeds: list[int],
           details: str) -> str:
    return (f"# 3D {what}: {rig.name}, plant {plant} ({plant_note(plant)}), seeds {seeds}, "
            f"{details}, {args.rate_hz:g} Hz, noise {args.noise_rad:g} rad, perturbation "
            f"{args.perturbation:g}")


def _per_point(pts: _Points3D, bodies: list[dict], header: dict) -> dict:
    if not pts.names:
        return {**header, "controller_overrides": dict(pts.overrides[0]), **bodies[0]}
    return {**header, "axes": pts.names,
            "sweep": [{"point": pt.as_dict(), "controller_overrides": dict(ov), **body}
                      for pt, ov, body in zip(pts.points, pts.overrides, bodies, strict=True)]}


def _run_and_write(args, tasks: list[Task3D], stem: str, plant: str, build) -> int:
    """Run the tasks, write the trials' records and cost, then ``build(outcome)`` ->
    (payload, table lines, csv rows, csv columns); returns the exit code."""
    from app.cli.experiment import _finish, _outdir

    out = _outdir(args.out)
    execution = execution_from_args(args)
    print(f"softarm experiment {args.experiment}: 3D rig {tasks[0].rig.name}, plant {plant}: "
          f"{plant_note(plant)}", file=sys.stderr)
    load_before, t0 = uptime(), time.perf_counter()
    outcome = run_trials3d(tasks, execution, args.experiment)
    wall_s, load_after = time.perf_counter() - t0, uptime()
    done = [r for r in outcome.results if r is not None]
    payload, lines, rows, columns = build(outcome)
    code = _finish(payload, outcome, tasks)
    (out / f"{stem}.json").write_text(json.dumps(payload, indent=2))
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    write_csv(out / f"{stem}.csv", rows, columns)
    write_trials(out / f"{stem}.trials.jsonl", done)
    workers = None if execution.scheduler else execution.workers
    sim_s = sum(t.spec.duration_s for t, r in zip(tasks, outcome.results, strict=True)
                if r is not None)
    write_cost(out / f"{stem}.cost.json", wall_s, sim_s, done, workers, load_before,
               load_after, plant)
    print("\n".join(lines))
    print(f"wrote {', '.join(str(out / f'{stem}.{x}') for x in ('json', 'csv', 'md'))}, "
          f"{out / f'{stem}.trials.jsonl'}, {out / f'{stem}.cost.json'} ({wall_s:.1f} s; "
          f"load {load_after.partition('load average:')[2].strip() or '?'})")
    return code


def _load3d(args: argparse.Namespace) -> tuple[RigParams, MuscleLayout3D, str]:
    from core.muscle_ring import load_rig3d

    _refuse_planar_options(args)
    plant = _plant(args)
    rig = load_rig3d(args.rig)
    return rig, MuscleLayout3D.from_rig(rig), plant


# -- convergence ----------------------------------------------------------------------------
CONVERGENCE_COLUMNS = ["point", "label", "seed", "target_kpa", "target_stable", "converged",
                       "time_to_converge_s", "final_error", "final_true_error",
                       "final_tip_gap_mm", "final_max_twist_per_m", "final_pressures_kpa",
                       "qp_failures"]


def run_convergence3d(args: argparse.Namespace) -> int:
    rig, layout, plant = _load3d(args)
    magnitudes = _magnitudes(rig, args.magnitudes_kpa or DEFAULT_MAGNITUDES_KPA,
                             "--magnitudes-kpa")
    seeds = _seeds(args)
    duration = args.duration_s if args.duration_s is not None else DEFAULT_DURATION_S
    _spec(args, plant, duration)  # the trial's settings checked before anything is solved
    pts = _points(args, rig, tuple(_base_overrides(args)), {"controller.rate_hz": "--rate-hz"})
    targets = [target_from_statics(rig, layout, p, label)
               for label, p in direction_targets(layout, magnitudes)]
    for t in targets:
        print(f"target {t.label}: {'a stable equilibrium' if t.stable else 'a saddle'} of the "
              f"model's statics, tip {np.round(np.array(t.tip_m) * 1e3, 1).tolist()} mm")
    tasks = [Task3D((i, t.label), f"convergence {t.label}{_where(pt)}", rig, layout, t,
                    _spec(args, plant, duration, s, ov))
             for i, (pt, ov) in enumerate(zip(pts.points, pts.overrides, strict=True))
             for s in seeds for t in targets]

    def build(outcome: Outcome):
        bodies, lines, rows = [], [], []
        for i, pt in enumerate(pts.points):
            rs = [r for task, r in zip(tasks, outcome.results, strict=True)
                  if r is not None and task.group[0] == i]
            per_target = {}
            for t in targets:
                mine = [r for r in rs if r["label"] == t.label]
                times = [r["time_to_converge_s"] for r in mine if r["converged"]]
                per_target[t.label] = {
                    "target_kpa": [v / 1e3 for v in t.pressures_pa], "target_stable": t.stable,
                    "trials": len(mine), "converged": sum(r["converged"] for r in mine),
                    "time_to_converge_s_mean": float(np.mean(times)) if times else None,
                    "final_error_mean": (float(np.mean([r["final_error"] for r in mine]))
                                         if mine else None)}
            per_seed = {}
            for s in seeds:
                mine = [r for r in rs if r["seed"] == s]
                times = [r["time_to_converge_s"] for r in mine if r["converged"]]
                per_seed[str(s)] = {
                    "trials": len(mine), "converged": sum(r["converged"] for r in mine),
                    "time_to_converge_s_mean": float(np.mean(times)) if times else None,
                    "final_errors": {r["label"]: r["final_error"] for r in mine},
                    "final_true_errors": {r["label"]: r["final_true_error"] for r in mine}}
            bodies.append({"per_target": per_target, "per_seed": per_seed,
                           "trials": [summary_of(r) for r in rs]})
            if pt.values:
                lines += [f"## {pt.label()}", ""]
            lines += [*convergence_table(targets, rs, seeds), ""]
            rows += [{"point": pt.label(), **summary_of(r)} for r in rs]
        header = {**_header(args, rig, plant, seeds, pts.overrides[0]), "duration_s": duration,
                  "hold_s": Trial3DSpec().hold_s,
                  "magnitudes_kpa": [m / 1e3 for m in magnitudes],
                  "targets": [{"label": t.label, "target_kpa": [v / 1e3 for v in t.pressures_pa],
                               "stable": t.stable, "tip_m": list(t.tip_m)} for t in targets]}
        title = _title("posture convergence", args, rig, plant, seeds,
                       f"{duration:g} s, controller overrides "
                       f"{dict(pts.overrides[0]) if not pts.names else pts.names}")
        return _per_point(pts, bodies, header), [title, "", *lines], rows, CONVERGENCE_COLUMNS

    return _run_and_write(args, tasks, "convergence", plant, build)


# -- tracking -------------------------------------------------------------------------------
TRACKING_COLUMNS = ["point", "frequency_hz", "seed", "magnitude_kpa", "lead_s",
                    "feedforward_weight", "rms_error_after_first_cycle",
                    "rms_true_error_after_first_cycle", "worst_error_after_first_cycle",
                    "tip_lag_s", "cycle_rms_error", "cycle_rms_true_error", "qp_failures"]


def _tracking_table(per: dict[str, dict]) -> list[str]:
    lines = ["| f (Hz) | seed | RMS ‖e‖ after cycle 1 (estimate / truth) | worst after 1 | "
             "tip lag (s) | per-cycle RMS (estimate) | QP failures |",
             "|---|---|---|---|---|---|---|"]
    for f, row in per.items():
        for r in row["trials_summary"]:
            lines.append(f"| {f} | {r['seed']} | {r['rms_error_after_first_cycle']:.3f} / "
                         f"{r['rms_true_error_after_first_cycle']:.3f} | "
                         f"{r['worst_error_after_first_cycle']:.3f} | {r['tip_lag_s']:.3f} | "
                         + " ".join(f"{v:.3f}" for v in r["cycle_rms_error"])
                         + f" | {r['qp_failures']} |")
    lines.append("")
    for f, row in per.items():
        lines.append(f"f = {f} Hz: RMS ‖e‖ after cycle 1 per seed {row['rms_per_seed']}; "
                     f"mean {_fmt(row['rms_mean'])} (truth {_fmt(row['truth_rms_mean'])})")
    return lines


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.3f}"


def _finite_mean(values) -> float | None:
    vs = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(vs)) if vs else None


def run_tracking3d_experiment(args: argparse.Namespace) -> int:
    rig, layout, plant = _load3d(args)
    (magnitude,) = _magnitudes(rig, [args.magnitude_kpa if args.magnitude_kpa is not None
                                     else DEFAULT_CONE_KPA], "--magnitude-kpa")
    phases = args.phases if args.phases is not None else DEFAULT_PHASES
    freqs = _positive(args.frequency_hz or DEFAULT_FREQUENCY_HZ, "--frequency-hz")
    if len(set(freqs)) != len(freqs):
        raise ValueError("--frequency-hz: a frequency is given twice")
    _positive([args.cycles], "--cycles")
    if args.duration_s is not None:
        _positive([args.duration_s], "--duration-s")
    if phases < 3:
        raise ValueError(f"--phases: {phases} is too few (at least 3)")
    lead = rig.regulator.time_constant_s if args.lead_s is None else args.lead_s
    ffw = 0.0 if args.feedforward_weight is None else args.feedforward_weight
    for v, flag in ((lead, "--lead-s"), (ffw, "--feedforward-weight")):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{flag}: {v:g} must be non-negative")
    seeds = _seeds(args)
    durations = {f: args.duration_s or args.cycles / f for f in freqs}
    for f in freqs:
        _spec(args, plant, durations[f])
        if durations[f] <= 1.0 / f + 1.0 / args.rate_hz:
            flag = "--duration-s" if args.duration_s else "--cycles"
            raise ValueError(f"{flag}: {durations[f]:g} s at {f:g} Hz ends within the first "
                             "cycle (the RMS is taken after it, the start from rest)")
    base = _base_overrides(args)
    if args.mode is not None and args.mode != rig.controller.mode:
        # As the planar command: from the P form to PD, the PD form's working gains.
        base += [("mode", args.mode), *(PD_GAINS.items() if args.mode == "pd" else [])]
    pts = _points(args, rig, tuple(base), {"controller.rate_hz": "--rate-hz",
                                           "controller.mode": "--mode"})
    t0 = time.perf_counter()
    cone0 = cone_trajectory(rig, layout, magnitude, freqs[0], phases)
    check = {**cone_check(cone0), "build_wall_s": round(time.perf_counter() - t0, 3)}
    print(f"cone: {phases} phases at {magnitude / 1e3:g} kPa, bend "
          f"{check['bend_deg_range'][0]:.1f}-{check['bend_deg_range'][1]:.1f} deg, tip radius "
          f"{check['tip_radius_mm_range'][0]:.0f}-{check['tip_radius_mm_range'][1]:.0f} mm, all "
          f"stable {check['all_stable']} ({check['build_wall_s']:.1f} s)")
    cones = {f: dataclasses.replace(cone0, frequency_hz=float(f)) for f in freqs}
    tasks = [Task3D((i, f), f"tracking f={f:g} Hz{_where(pt)}", rig, layout, cones[f],
                    _spec(args, plant, durations[f], s, ov), lead_s=lead,
                    feedforward_weight=ffw)
             for i, (pt, ov) in enumerate(zip(pts.points, pts.overrides, strict=True))
             for f in freqs for s in seeds]

    def build(outcome: Outcome):
        bodies, lines, rows = [], [], []
        for i, pt in enumerate(pts.points):
            per = {}
            for f in freqs:
                rs = [r for task, r in zip(tasks, outcome.results, strict=True)
                      if r is not None and task.group == (i, f)]
                rms = [r["rms_error_after_first_cycle"] for r in rs]
                per[f"{f:g}"] = {
                    "trials": len(rs), "duration_s": durations[f],
                    "rms_per_seed": {str(r["seed"]): r["rms_error_after_first_cycle"]
                                     for r in rs},
                    "truth_rms_per_seed": {str(r["seed"]): r["rms_true_error_after_first_cycle"]
                                           for r in rs},
                    "rms_mean": _finite_mean(rms),
                    "rms_std": float(np.std(rms)) if rms and np.all(np.isfinite(rms)) else None,
                    "truth_rms_mean": _finite_mean([r["rms_true_error_after_first_cycle"]
                                                    for r in rs]),
                    "worst_mean": _finite_mean([r["worst_error_after_first_cycle"] for r in rs]),
                    "tip_lag_s_mean": _finite_mean([r["tip_lag_s"] for r in rs]),
                    "trials_summary": [summary_of(r) for r in rs]}
                rows += [{"point": pt.label(), **summary_of(r)} for r in rs]
            if pt.values:
                lines += [f"## {pt.label()}", ""]
            lines += [*_tracking_table(per), ""]
            bodies.append({"per_frequency": {k: {kk: vv for kk, vv in v.items()
                                                 if kk != "trials_summary"}
                                             for k, v in per.items()},
                           "trials": {k: v["trials_summary"] for k, v in per.items()}})
        header = {**_header(args, rig, plant, seeds, pts.overrides[0]),
                  "magnitude_kpa": magnitude / 1e3, "frequencies_hz": freqs,
                  "cycles": None if args.duration_s else args.cycles, "lead_s": lead,
                  "feedforward_weight": ffw, "cone": check}
        title = _title("cone tracking", args, rig, plant, seeds,
                       f"{magnitude / 1e3:g} kPa, {phases} phases, lead {lead:g} s, "
                       f"feedforward weight {ffw:g}")
        return _per_point(pts, bodies, header), [title, "", *lines], rows, TRACKING_COLUMNS

    return _run_and_write(args, tasks, "tracking", plant, build)
