"""`softarm experiment convergence|gain-sweep|replication|tracking`: the paper's experiments on
the sim, and tracking a moving shape (issue 26, beyond the paper). On a 3D rig (muscles around
the backbone, issue 38) ``convergence`` and ``tracking`` run the 3D experiments instead
(app/cli/experiment3d.py: the posture targets of core/experiments3d.py, the cone of
core/tracking3d.py); the planar options they cannot take are refused in one line.

Each writes a PNG, a JSON file and a markdown table into ``--out`` and prints a progress bar.

Every experiment is planned as a flat list of ``TrialTask``s (app/cli/trial_tasks.py: rig, target,
spec with its own seed, controller) and run by ``app.cli.cluster.run_tasks``: in this process
(``--workers 1``), on a Dask LocalCluster (``--workers N``, the default N = the cores) or on a
running cluster (``--scheduler``). Results are regrouped by each task's ``group``, so the files
are the same whatever ran them. ``--sweep SECTION.FIELD=V1,V2`` (app/cli/sweep.py) repeats the
experiment at every point of a grid of rig / controller / trial fields; the table gains one
column per axis and the JSON one entry per point (``"sweep"``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from app.cli.cluster import Outcome, add_arguments, execution_from_args, run_tasks
from app.cli.pressures import parse_pressure_vector
from app.cli.sweep import Axis, SweepPoint, apply_point, grid, parse_axis
from app.cli.trial_tasks import TrackingTask, TrialTask, run_task, run_tracking_task, task_label
from core.experiments import (
    PD_GAINS,
    TrackingOptions,
    TrialResult,
    TrialSpec,
    plant_target,
    plant_trajectory,
    static_mismatch,
    target_pressures,
)
from core.params import ControllerParams, RigError, RigParams, load_rig
from core.plants import PLANTS

# Exit code when some trials failed (their records are in the JSON, the others written).
EXIT_TRIALS_FAILED = 1
EXIT_INTERRUPTED = 130


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", default=None, help="rig file (default rigs/sim.toml)")
    p.add_argument("--rate-hz", type=float, default=30.0, help="control rate (2 = the paper's)")
    p.add_argument("--seed", type=int, default=0, help="first trial's seed (planar rigs)")
    p.add_argument("--out", default="out", help="output folder")
    p.add_argument("--duration-s", type=float, default=15.0, help="simulated time per trial")
    p.add_argument("--delay-s", type=float, default=0.0, help="measurement delay")
    p.add_argument("--noise-rad", type=float, default=0.01, help="noise on theta at markers")
    p.add_argument("--state", choices=("truth", "vision"), default="truth",
                   help="state from the plant + noise, or through rendered camera frames")
    p.add_argument("--perturbation", type=float, default=0.05,
                   help="relative std of the plant's E and muscle force per seed")
    p.add_argument("--plant", default=None, metavar="{" + ",".join(PLANTS) + "}",
                   help="the simulated arm: the chain twin, PyElastica's Cosserat rod with its "
                        "clamp at element 0's centre (elastica) or with PyElastica's end clamp "
                        "(elastica-endclamp: statics 0.08-0.13 off the controller's model; "
                        "needs .[elastica]); lock-step, not real time. Offsets of its E, muscle "
                        "force and damping: --sweep plant.youngs_modulus_scale=... etc. "
                        "Default: chain; on a 3D rig elastica (the 3D Cosserat rod, the judge) "
                        "where installed, else chain (the 3D chain: the controller's own model, "
                        "a twin)")
    p.add_argument("--model-correction", action=argparse.BooleanOptionalAction, default=None,
                   help="estimate the model's moment error online while the arm holds and take "
                        "it out of l (beyond the paper; default: the rig's "
                        "controller.model_correction)")
    p.add_argument("--sweep", action="append", default=[], metavar="SECTION.FIELD=V1,V2,...",
                   help="repeat the experiment for each value of a rig field (rod., plant., "
                   "controller., muscles., ...) or trial field (trial.noise_rad, ...); "
                   "repeat the option for a grid")
    p.add_argument("--controller", default=None, metavar="NAME",
                   help="a named controller (docs/controllers.md: paper-p, paper-pd, ilc, "
                        "horizon, or an installed package's); default: the paper's QP")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="set_params",
                   help="a parameter of --controller (repeatable)")
    add_arguments(p)


def register(sub: argparse._SubParsersAction) -> None:
    exp = sub.add_parser("experiment", help="run one of the paper's experiments on the sim")
    esub = exp.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    c = esub.add_parser("convergence", help="posture convergence (paper Fig. 6; on a 3D rig "
                        "the 3D controller toward bends in four directions, issue 38)")
    c.add_argument("--pressures-kpa", type=float, nargs="+", default=None,
                   help="targets: the shapes at these pressures on muscle 1 alone "
                        "(default 10 20 30; planar rigs)")
    c.add_argument("--targets-kpa", nargs="+", default=None, metavar="P1,P2,...",
                   help="targets: the shapes at these pressure vectors, one comma-separated "
                        "value per muscle each (e.g. 0,15,15,0 20,0,0,20 on a four-muscle rig; "
                        "planar rigs)")
    c.add_argument("--trials", type=int, default=None, help="seeds per target (default 5; "
                   "planar rigs)")
    c.add_argument("--magnitudes-kpa", type=float, nargs="+", default=None,
                   help="3D rigs: the bend magnitudes, each in four directions (on muscle 1, "
                        "between 1 and 2, on 2, between 2 and 3: core.experiments3d"
                        ".direction_targets; default 2 4 6)")
    _seeds_argument(c)
    _common(c)
    c.set_defaults(handler=run_convergence, duration_s=None, seed=None)
    g = esub.add_parser("gain-sweep", help="gain lower bound trade-off (section V)")
    g.add_argument("--lower-bounds", type=float, nargs="+", default=[1e4, 3e4, 1e5, 3e5, 1e6])
    g.add_argument("--trials", type=int, default=5)
    g.add_argument("--pressure-kpa", type=float, default=20.0)
    _common(g)
    g.set_defaults(handler=run_gain_sweep)
    r = esub.add_parser("replication", help="shape replication 5-30 kPa (paper Fig. 7)")
    r.add_argument("--pressures-kpa", type=float, nargs="+", default=[5, 10, 15, 20, 25, 30])
    _common(r)
    r.set_defaults(handler=run_replication)
    k = esub.add_parser("tracking", help="follow a shape that moves between two static shapes "
                        "(issue 26, beyond the paper)")
    k.add_argument("--between-kpa", nargs="+", default=None, metavar="P1,P2,...",
                   help="the two endpoints: the shapes at these pressure vectors (kPa, one value "
                        "per muscle); P(t) goes between them by a raised cosine (default 10,0 "
                        "0,10; planar rigs)")
    k.add_argument("--frequency-hz", type=float, nargs="+", default=None,
                   help="default 0.05 0.1 0.2 0.5; on a 3D rig the cone's turns per second, "
                        "default 0.1")
    k.add_argument("--cycles", type=float, default=2.0,
                   help="trial length in cycles of each frequency (unless --duration-s)")
    k.add_argument("--trials", type=int, default=None, help="seeds per frequency (default 1; "
                   "planar rigs)")
    k.add_argument("--magnitude-kpa", type=float, default=None,
                   help="3D rigs: the cone's bend, that of this pressure on one muscle "
                        "(core.tracking3d.cone_trajectory; default 4)")
    k.add_argument("--phases", type=int, default=None,
                   help="3D rigs: the cone's precomputed shapes per turn (default 36)")
    _seeds_argument(k)
    k.add_argument("--mode", choices=("p", "pd"), default=None,
                   help="the controller's form (default: the rig's)")
    k.add_argument("--lead-s", type=float, default=None,
                   help="aim this far ahead of the target (default: the regulators' time "
                        "constant; 0 switches the lead off)")
    k.add_argument("--feedforward-weight", type=float, default=None,
                   help="weight of the QP's pull toward the target's static pressures "
                        "(0 switches the feedforward off; default: the planar QP's, on a 3D "
                        "rig 0)")
    k.add_argument("--no-rate", action="store_true",
                   help="PD form with omega* = 0 instead of the target's rate")
    k.add_argument("--oracle-feedforward", action="store_true",
                   help="feed forward the pressures that generated the target shapes (an "
                        "oracle on a simulated plant) instead of the controller's model's "
                        "inverse statics of them")
    k.add_argument("--no-rate-lowpass", action="store_true",
                   help="PD form: the target's exact rate as omega*, not passed through the "
                        "velocity estimate's low-pass")
    _common(k)
    k.set_defaults(handler=run_tracking_experiment, duration_s=None, seed=None)


def _seeds_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="3D rigs: the trials' seeds (each seed: the plant's E and muscle force "
                        "perturbed, the noise drawn; default 0)")


# A planar run's defaults of the options whose default is None so that a 3D rig can refuse
# them when given (app/cli/experiment3d.py), and the 3D experiments' own options.
PLANAR_DEFAULTS = {"convergence": {"trials": 5, "duration_s": 15.0, "seed": 0},
                   "tracking": {"trials": 1, "seed": 0, "between_kpa": ("10,0", "0,10"),
                                "frequency_hz": (0.05, 0.1, 0.2, 0.5)}}
THREE_D_ONLY = (("seeds", "--seeds", "--seed and --trials"),
                ("magnitudes_kpa", "--magnitudes-kpa", "--pressures-kpa or --targets-kpa"),
                ("magnitude_kpa", "--magnitude-kpa", "--between-kpa"),
                ("phases", "--phases", None))


def _is_3d(args: argparse.Namespace) -> bool:
    """Whether ``--rig`` is a 3D rig (muscles around the backbone)."""
    return not load_rig(args.rig, planar=False).planar


class ProgressBar:
    """Finished trials out of all, on stderr."""

    def __init__(self, label: str) -> None:
        self.label, self.t0 = label, time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        width = 30
        filled = int(width * done / total)
        sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] "
                         f"{done}/{total} {time.perf_counter() - self.t0:5.1f}s")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _choice(args: argparse.Namespace):
    """--controller NAME --set key=value ... as a checked ControllerChoice (None: the QP)."""
    from core.controllers.registry import choose

    if args.controller is None:
        if args.set_params:
            raise ValueError("--set needs --controller")
        return None
    params = {}
    for item in args.set_params:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ValueError(f"--set {item}: needs KEY=VALUE")
        params[key.strip()] = value.strip()
    try:
        return choose(args.controller, params)
    except LookupError as exc:
        raise ValueError(f"--controller: {exc}") from None
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--set: {args.controller}: {exc}") from None


def _spec(args: argparse.Namespace) -> TrialSpec:
    return TrialSpec(rate_hz=args.rate_hz, duration_s=args.duration_s, delay_s=args.delay_s,
                     noise_rad=args.noise_rad, state=args.state, seed=args.seed,
                     perturbation=args.perturbation, plant=args.plant,
                     controller=_choice(args))


def _planar_options(args: argparse.Namespace) -> None:
    """A planar run: the 3D experiments' options refused, the planar defaults filled in."""
    for dest, flag, instead in THREE_D_ONLY:
        if getattr(args, dest, None) is not None:
            raise ValueError(f"{flag}: 3D rigs only (muscles around the backbone)"
                             + (f"; a planar rig takes {instead}" if instead else ""))
    for dest, value in PLANAR_DEFAULTS.get(args.experiment, {}).items():
        if getattr(args, dest) is None:
            setattr(args, dest, list(value) if isinstance(value, tuple) else value)
    if args.plant is None:
        args.plant = "chain"
    if args.plant not in PLANTS:
        raise ValueError(f"--plant {args.plant}: unknown plant (one of {', '.join(PLANTS)})")


def _load(args: argparse.Namespace) -> RigParams:
    """The rig, with the controller's model correction switched on by --model-correction."""
    _planar_options(args)
    rig = load_rig(args.rig)
    if args.model_correction is not None:
        rig = rig.replace(controller=dataclasses.replace(rig.controller,
                                                         model_correction=args.model_correction))
    args.model_correction = rig.controller.model_correction
    return rig


def _run_info(args: argparse.Namespace) -> dict:
    """What every output file says about how it was made: the plant and the switch."""
    info = {"plant": args.plant, "model_correction": bool(args.model_correction)}
    choice = _choice(args) if getattr(args, "controller", None) is not None else None
    if choice is not None:
        info["controller"] = choice.record()
    return info


def _target(cache: dict, rig: RigParams, pressures: tuple, plant: str):
    """``plant_target``, once per plant, rig physics and pressures: the Cosserat rod's settle
    costs seconds, and a sweep of controller fields alone needs the same targets at every
    point (the controller section is not part of the key)."""
    key = (rig.replace(controller=ControllerParams()), tuple(pressures), plant)
    if key not in cache:
        cache[key] = plant_target(rig, pressures, plant)
    return cache[key]


def _mismatch(rig: RigParams, target, plant: str, label: str) -> float | None:
    """The target's static mismatch against the controller's model (core.experiments
    .static_mismatch), printed as it is measured so that every result says how far its plant
    is from the model."""
    value = static_mismatch(rig, target)
    if value is not None:
        print(f"static mismatch of the {plant} plant against the controller's model at "
              f"{label}: {value:.4f} rad (||e|| between its settled shape and the model's "
              "statics)")
    return value


def _report_cost(out: Path, stem: str, args: argparse.Namespace, outcome: Outcome,
                 wall_s: float) -> None:
    """The run's wall-clock seconds per simulated second (lock-step: the plant's speed, not
    real time; over all workers together when the run was spread), printed and written to
    ``<stem>.cost.json`` beside the results, which stay the same bit for bit on any run."""
    done = [r for r in outcome.results if r is not None]
    sim_s = sum(float(r.t_s[-1]) + 1.0 / args.rate_hz for r in done)
    cost = {"plant": args.plant, "wall_s": round(wall_s, 3), "simulated_s": round(sim_s, 3),
            "wall_s_per_sim_s": round(wall_s / sim_s, 4) if sim_s else None}
    (out / f"{stem}.cost.json").write_text(json.dumps(cost, indent=2))
    print(f"{args.plant} plant: {cost['wall_s_per_sim_s']} wall s per simulated s "
          f"({cost['wall_s']} s for {cost['simulated_s']} simulated s)")


def _check_pressures(rig, values_kpa) -> list[float]:
    pmax = rig.max_pressures_pa[0] / 1e3
    for v in values_kpa:
        if not (0 < v <= pmax):
            raise ValueError(f"--pressures-kpa: {v:g} is outside (0, {pmax:g}] kPa "
                             f"(muscle 1's range)")
    return [v * 1e3 for v in values_kpa]


def _target_label(key) -> str:
    """A convergence target's name in tables and JSON: "10" (kPa on muscle 1) or "0,15,15,0"."""
    if isinstance(key, tuple):
        return ",".join(f"{v / 1e3:g}" for v in key)
    return f"{key / 1e3:g}"


def _check_trials(n: int) -> None:
    if n < 1:
        raise ValueError(f"--trials must be at least 1, got {n}")


def _outdir(path: str) -> Path:
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    return out


def _stats(results: list[TrialResult]) -> dict:
    times = [r.time_to_converge_s for r in results if r.converged]
    return {
        "trials": len(results),
        "converged": sum(r.converged for r in results),
        "time_to_converge_s_mean": float(np.mean(times)) if times else None,
        "time_to_converge_s_std": float(np.std(times)) if times else None,
        "overshoot_rad_mean": float(np.mean([r.overshoot_rad for r in results])),
        "final_error_mean": float(np.mean([r.final_error for r in results])),
    }


def _fmt(v, spec=".2f") -> str:
    return "—" if v is None else format(v, spec)


def _cell(v: Any) -> str:
    return format(v, "g") if isinstance(v, float) else str(v)


def _stats_table(label: str, rows: dict[tuple, dict], axes: list[str]) -> list[str]:
    """Markdown lines of per-row ``_stats``: converged count, time to 0.15, overshoot, error.
    Row keys are (axis values..., the experiment's own key)."""
    head = "".join(f"| {a} " for a in axes)
    lines = [f"{head}| {label} | converged | time to 0.15 (s) | overshoot (rad) | final error | "
             "static mismatch |", "|---" * (len(axes) + 6) + "|"]
    for key, s in rows.items():
        cells = "".join(f"| {_cell(v)} " for v in key)
        lines.append(f"{cells}| {s['converged']}/{s['trials']} | "
                     f"{_fmt(s['time_to_converge_s_mean'])} ± {_fmt(s['time_to_converge_s_std'])}"
                     f" | {s['overshoot_rad_mean']:.3f} | {s['final_error_mean']:.3f} | "
                     f"{_fmt(s.get('static_mismatch'), '.3f')} |")
    return lines


# -- planning and running -------------------------------------------------------------------
@dataclasses.dataclass
class _Points:
    """The sweep's axes and, per grid point, the rig and trial spec it makes."""

    axes: list[Axis]
    points: list[SweepPoint]
    setups: list[tuple[RigParams, TrialSpec]]

    @property
    def names(self) -> list[str]:
        return [a.name for a in self.axes]


def _points(args: argparse.Namespace, rig: RigParams, spec: TrialSpec,
            taken: dict[str, str] | None = None) -> _Points:
    """Parse ``--sweep`` options; ``taken`` maps fields the experiment sets itself to the
    option that sets them (refused as axes)."""
    taken = {"trial.seed": "--seed and --trials", **(taken or {})}
    axes = []
    for text in args.sweep:
        axis = parse_axis(text, rig, spec)
        if axis.name in taken:
            raise RigError(f"--sweep {axis.name}: this experiment sets it ({taken[axis.name]})")
        axes.append(axis)
    points = grid(axes)
    return _Points(axes, points, [apply_point(rig, spec, pt) for pt in points])


def _where(point: SweepPoint) -> str:
    return f" [{point.label()}]" if point.values else ""


def _execute(args: argparse.Namespace, tasks: list[TrialTask], what: str) -> Outcome:
    outcome = run_tasks(run_task, tasks, execution_from_args(args), ProgressBar(what), task_label)
    report_outcome(outcome, len(tasks), what)
    return outcome


def report_outcome(outcome: Outcome, planned: int, what: str) -> None:
    """Each failed trial, and an interruption, on stderr."""
    for f in outcome.failures:
        print(f"softarm experiment {what}: trial failed: {f.label}: {f.error}", file=sys.stderr)
    if outcome.interrupted:
        print(f"\nsoftarm experiment {what}: interrupted; writing the {outcome.finished} of "
              f"{planned} trials that finished", file=sys.stderr)


def _regroup(tasks: list[TrialTask], outcome: Outcome, n_points: int, keys: list
             ) -> list[dict[Any, list[TrialResult]]]:
    """Per grid point, the experiment's key -> its finished trials, in task order (not
    completion order); keys with no finished trial are left out."""
    per_point: list[dict[Any, list[TrialResult]]] = [{k: [] for k in keys}
                                                     for _ in range(n_points)]
    for task, result in zip(tasks, outcome.results, strict=True):
        if result is not None:
            point, key = task.group
            per_point[point][key].append(result)
    return [{k: rs for k, rs in d.items() if rs} for d in per_point]


def _finish(payload: dict, outcome: Outcome, tasks: list[TrialTask]) -> int:
    """Add failures / interruption to the payload (only when there are any, so a clean run's
    JSON keeps its fields) and return the exit code."""
    if outcome.failures:
        payload["failed"] = [{**tasks[f.index].describe(), "error": f.error}
                             for f in outcome.failures]
    if outcome.interrupted:
        payload["interrupted"] = {"finished": outcome.finished, "planned": len(tasks)}
        return EXIT_INTERRUPTED
    return EXIT_TRIALS_FAILED if outcome.failures else 0


def _write(out: Path, stem: str, payload: dict, lines: list[str], pictures: list[Path]) -> None:
    (out / f"{stem}.json").write_text(json.dumps(payload, indent=2))
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {', '.join(str(p) for p in [*pictures, out / f'{stem}.json'])}")


def _per_point(pts: _Points, bodies: list[dict], header: dict) -> dict:
    """Without --sweep: the header and the one body (today's JSON, field for field). With it:
    the axes and one entry per grid point."""
    if not pts.axes:
        return {**header, **bodies[0]}
    return {**header, "axes": pts.names,
            "sweep": [{"point": pt.as_dict(), **body}
                      for pt, body in zip(pts.points, bodies, strict=True)]}


def _plot_if_single(pts: _Points, draw: Callable[[], Path]) -> list[Path]:
    # One figure per run; a sweep's points are compared in its table and JSON instead.
    return [] if pts.axes else [draw()]


# -- the experiments ------------------------------------------------------------------------
def run_convergence(args: argparse.Namespace) -> int:
    if _is_3d(args):
        from app.cli.experiment3d import run_convergence3d

        return run_convergence3d(args)
    rig = _load(args)
    _check_trials(args.trials)
    if args.targets_kpa is not None and args.pressures_kpa is not None:
        raise ValueError("give --pressures-kpa or --targets-kpa, not both")
    # Keys: a number (muscle 1 alone, the paper's targets) or a pressure vector (any muscles).
    pressures: list = ([parse_pressure_vector(t, rig, "--targets-kpa") for t in args.targets_kpa]
                       if args.targets_kpa is not None
                       else _check_pressures(rig, args.pressures_kpa or [10, 20, 30]))
    if len(set(pressures)) != len(pressures):
        raise ValueError("the same target is given twice")
    pts = _points(args, rig, _spec(args))
    out = _outdir(args.out)
    tasks, targets = [], {}
    mismatch: dict[tuple, float | None] = {}
    for i, (point, (prig, pspec)) in enumerate(zip(pts.points, pts.setups, strict=True)):
        for p in pressures:
            target = _target(targets, prig, target_pressures(prig, p), pspec.plant)
            mismatch[i, p] = _mismatch(prig, target, pspec.plant,
                                       f"{_target_label(p)} kPa{_where(point)}")
            for k in range(args.trials):
                tasks.append(TrialTask((i, p), f"convergence P={_target_label(p)} kPa"
                                       f"{_where(point)}", prig, target,
                                       dataclasses.replace(pspec, seed=pspec.seed + k)))
    t0 = time.perf_counter()
    outcome = _execute(args, tasks, "convergence")
    wall_s, info = time.perf_counter() - t0, _run_info(args)
    groups = _regroup(tasks, outcome, len(pts.points), pressures)
    bodies, rows = [], {}
    for i, (point, results) in enumerate(zip(pts.points, groups, strict=True)):
        per = {_target_label(p): {**_stats(rs), "static_mismatch": mismatch[i, p]}
               for p, rs in results.items()}
        bodies.append({"per_pressure": per,
                       "trials": [r.summary() for rs in results.values() for r in rs]})
        rows.update({(*[v for _, v in point.values], k): s for k, s in per.items()})

    def draw() -> Path:
        from app.cli.plots import plot_convergence

        plot_convergence(groups[0], rig.controller.stop_error, out / "convergence.png",
                         f"Posture convergence ({args.state}, {args.rate_hz:g} Hz)")
        return out / "convergence.png"

    pictures = _plot_if_single(pts, draw) if groups[0] else []
    payload = _per_point(pts, bodies, {"experiment": "convergence", "rate_hz": args.rate_hz,
                                       "state": args.state,
                                       "stop_error": rig.controller.stop_error, **info})
    code = _finish(payload, outcome, tasks)
    _write(out, "convergence", payload, _stats_table("P (kPa)", rows, pts.names), pictures)
    _report_cost(out, "convergence", args, outcome, wall_s)
    return code


def run_gain_sweep(args: argparse.Namespace) -> int:
    rig = _load(args)
    _check_trials(args.trials)
    (pressure,) = _check_pressures(rig, [args.pressure_kpa])
    for kb in args.lower_bounds:
        if not (np.isfinite(kb) and kb > 0):
            raise ValueError(f"--lower-bounds: {kb:g} must be positive")
    pts = _points(args, rig, _spec(args),
                  taken={"controller.gain_lower_bound": "--lower-bounds"})
    out = _outdir(args.out)
    tasks, targets = [], {}
    for i, (point, (prig, pspec)) in enumerate(zip(pts.points, pts.setups, strict=True)):
        target = _target(targets, prig, target_pressures(prig, pressure), pspec.plant)
        mismatch = _mismatch(prig, target, pspec.plant, f"{args.pressure_kpa:g} kPa"
                             f"{_where(point)}")
        for kb in args.lower_bounds:
            cfg = dataclasses.replace(prig.controller, gain_lower_bound=kb)
            for k in range(args.trials):
                tasks.append(TrialTask((i, kb), f"gain-sweep k_bar={kb:g}{_where(point)}", prig,
                                       target, dataclasses.replace(pspec, seed=pspec.seed + k),
                                       cfg))
    t0 = time.perf_counter()
    outcome = _execute(args, tasks, "gain-sweep")
    wall_s, info = time.perf_counter() - t0, _run_info(args)
    groups = _regroup(tasks, outcome, len(pts.points), list(args.lower_bounds))
    bodies, rows = [], {}
    for point, results in zip(pts.points, groups, strict=True):
        per = {f"{kb:g}": {**_stats(rs), "static_mismatch": mismatch}
               for kb, rs in results.items()}
        bodies.append({"per_lower_bound": per,
                       "trials": {k: [r.summary() for r in rs]
                                  for k, rs in zip(per, results.values(), strict=True)}})
        rows.update({(*[v for _, v in point.values], k): s for k, s in per.items()})

    def draw() -> Path:
        from app.cli.plots import plot_gain_sweep

        plot_gain_sweep(groups[0], rig.controller.stop_error, out / "gain_sweep.png")
        return out / "gain_sweep.png"

    pictures = _plot_if_single(pts, draw) if groups[0] else []
    payload = _per_point(pts, bodies, {"experiment": "gain-sweep",
                                       "pressure_kpa": args.pressure_kpa,
                                       "rate_hz": args.rate_hz, **info})
    code = _finish(payload, outcome, tasks)
    _write(out, "gain_sweep", payload, _stats_table("k̄", rows, pts.names), pictures)
    _report_cost(out, "gain_sweep", args, outcome, wall_s)
    return code


def run_replication(args: argparse.Namespace) -> int:
    rig = _load(args)
    pressures = _check_pressures(rig, args.pressures_kpa)
    pts = _points(args, rig, _spec(args))
    out = _outdir(args.out)
    tasks, targets = [], {}
    mismatch: dict[tuple, float | None] = {}
    for i, (point, (prig, pspec)) in enumerate(zip(pts.points, pts.setups, strict=True)):
        for p in pressures:
            target = _target(targets, prig, target_pressures(prig, p), pspec.plant)
            mismatch[i, p] = _mismatch(prig, target, pspec.plant, f"{p / 1e3:g} kPa"
                                       f"{_where(point)}")
            tasks.append(TrialTask((i, p), f"replication P={p / 1e3:g} kPa{_where(point)}",
                                   prig, target, pspec))
    t0 = time.perf_counter()
    outcome = _execute(args, tasks, "replication")
    wall_s, info = time.perf_counter() - t0, _run_info(args)
    groups = _regroup(tasks, outcome, len(pts.points), pressures)
    head = "".join(f"| {a} " for a in pts.names)
    lines = [f"{head}| target P (kPa) | settled P (kPa) | ΔP (kPa) | final error | converged | "
             "static mismatch |", "|---" * (len(pts.names) + 6) + "|"]
    bodies = []
    for i, (point, results) in enumerate(zip(pts.points, groups, strict=True)):
        rows = []
        cells = "".join(f"| {_cell(v)} " for _, v in point.values)
        for p, (r,) in results.items():
            settled = float(np.mean(r.command_pa[-30:, 0])) / 1e3
            rows.append({**r.summary(), "settled_pressure_kpa": settled,
                         "static_mismatch": mismatch[i, p],
                         "target_markers_rad": r.target.theta_markers_rad.round(5).tolist(),
                         "reached_markers_rad": r.theta_final_markers_rad.round(5).tolist()})
            lines.append(f"{cells}| {p / 1e3:g} | {settled:.2f} | {settled - p / 1e3:+.2f} | "
                         f"{r.final_error:.3f} | {r.converged} | "
                         f"{_fmt(mismatch[i, p], '.3f')} |")
        bodies.append({"trials": rows})

    def draw() -> Path:
        from app.cli.plots import plot_replication

        plot_replication(rig, [rs[0] for rs in groups[0].values()], out / "replication.png")
        return out / "replication.png"

    pictures = _plot_if_single(pts, draw) if groups[0] else []
    payload = _per_point(pts, bodies, {"experiment": "replication", "rate_hz": args.rate_hz,
                                       **info})
    code = _finish(payload, outcome, tasks)
    _write(out, "replication", payload, lines, pictures)
    _report_cost(out, "replication", args, outcome, wall_s)
    return code


def _tracking_table(rows: dict[tuple, dict], axes: list[str]) -> list[str]:
    head = "".join(f"| {a} " for a in axes)
    lines = [f"{head}| f (Hz) | trials | RMS ‖e‖ after cycle 1 | worst ‖e‖ | lag (s) | "
             "RMS (truth) | RMS per cycle (mean) |", "|---" * (len(axes) + 7) + "|"]
    for key, s in rows.items():
        cells = "".join(f"| {_cell(v)} " for v in key)
        per_cycle = " ".join(f"{v:.3f}" for v in s.get("cycle_rms_mean") or []) or "—"
        lines.append(f"{cells}| {s['trials']} | {_fmt(s['rms_mean'], '.3f')} ± "
                     f"{_fmt(s['rms_std'], '.3f')} | {_fmt(s['worst_mean'], '.3f')} | "
                     f"{_fmt(s['lag_mean'], '.3f')} | {_fmt(s['truth_rms_mean'], '.3f')} | "
                     f"{per_cycle} |")
    return lines


def _mean_std(values: list) -> tuple[float | None, float | None]:
    vs = [v for v in values if v is not None and np.isfinite(v)]
    return (float(np.mean(vs)), float(np.std(vs))) if vs else (None, None)


def _tracking_stats(results: list) -> dict:
    rms = _mean_std([r.summary.rms_error_after_first_cycle for r in results])
    return {"trials": len(results), "rms_mean": rms[0], "rms_std": rms[1],
            "worst_mean": _mean_std([r.summary.worst_error for r in results])[0],
            "lag_mean": _mean_std([r.summary.lag_s for r in results])[0],
            "truth_rms_mean": _mean_std([r.truth.rms_error_after_first_cycle
                                         for r in results])[0],
            "truth_lag_mean": _mean_std([r.truth.lag_s for r in results])[0],
            "cycle_rms_mean": _per_cycle_mean([r.cycle_rms for r in results]),
            "fallbacks": sum(1 for r in results
                             if r.end_summary and r.end_summary.get("fallback"))}


def _per_cycle_mean(runs: list[list[float]]) -> list[float]:
    """The mean over trials of each cycle's RMS ||e|| (cycles every trial has)."""
    n = min((len(r) for r in runs), default=0)
    return [round(float(np.mean([r[c] for r in runs])), 5) for c in range(n)]


def run_tracking_experiment(args: argparse.Namespace) -> int:
    from core.trajectory import check_trajectory

    if _is_3d(args):
        from app.cli.experiment3d import run_tracking3d_experiment

        return run_tracking3d_experiment(args)
    rig = _load(args)
    choice = _choice(args)  # a named controller (issue 37), checked before anything runs
    if choice is not None and (args.lead_s is not None or args.feedforward_weight is not None
                               or args.no_rate or args.no_rate_lowpass):
        raise ValueError("--controller: --lead-s, --feedforward-weight, --no-rate and "
                         "--no-rate-lowpass set the paper's QP; a named controller aims as it "
                         "chooses (its own --set parameters)")
    _check_trials(args.trials)
    if len(args.between_kpa) != 2:
        raise ValueError(f"--between-kpa: a periodic trajectory needs two shapes (two pressure "
                         f"vectors), got {len(args.between_kpa)}")
    ends = [parse_pressure_vector(t, rig, "--between-kpa", allow_zero=True)
            for t in args.between_kpa]
    freqs = list(args.frequency_hz)
    for f in freqs:
        if not (np.isfinite(f) and f > 0):
            raise ValueError(f"--frequency-hz: {f:g} must be positive")
    if not (np.isfinite(args.cycles) and args.cycles > 0):
        raise ValueError(f"--cycles: {args.cycles:g} must be positive")
    if args.duration_s is not None and not (np.isfinite(args.duration_s)
                                            and args.duration_s > 0):
        raise ValueError(f"--duration-s: {args.duration_s:g} must be positive")
    if args.mode is not None and args.mode != rig.controller.mode:
        # From the rig's P form to PD, the PD form's working gains (PD_GAINS) replace the P
        # form's, before --sweep so an axis can still vary them.
        gains = PD_GAINS if args.mode == "pd" else {}
        rig = rig.replace(controller=dataclasses.replace(rig.controller, mode=args.mode,
                                                         **gains))
    config = rig.controller
    options = TrackingOptions(
        lead_s=args.lead_s,
        use_rate=not args.no_rate,
        lowpass_rate=not args.no_rate_lowpass,
        **({} if args.feedforward_weight is None
           else {"feedforward_weight": args.feedforward_weight}))
    durations = {f: args.duration_s or args.cycles / f for f in freqs}
    for f in freqs:
        try:
            check_trajectory(rig, config, pressures_pa=ends, frequency_hz=f,
                             duration_s=durations[f])
        except ValueError as exc:
            field, _, rest = str(exc).partition(": ")
            flag = {"frequency_hz": "--frequency-hz", "shapes": "--between-kpa",
                    "duration_s": "--duration-s"}.get(field, "--between-kpa")
            raise ValueError(f"{flag}: {rest}") from None
    base = dataclasses.replace(_spec_without_duration(args), controller=choice)
    pts = _points(args, rig, base, taken={"controller.mode": "--mode"})
    out = _outdir(args.out)
    tasks = []
    mismatch: dict[tuple, float | None] = {}
    for i, (point, (prig, pspec)) in enumerate(zip(pts.points, pts.setups, strict=True)):
        pconfig = prig.controller
        cache: dict = {}
        for f in freqs:
            traj = plant_trajectory(prig, ends[0], ends[1], f, durations[f], pspec.plant,
                                    shape_cache=cache,
                                    oracle_feedforward=args.oracle_feedforward)
            if f == freqs[0]:
                for end in ends:
                    label = ",".join(f"{v / 1e3:g}" for v in end)
                    shape = (cache.get(tuple(round(float(v), 6) for v in end))
                             or plant_target(prig, end, pspec.plant))
                    mismatch[i, label] = _mismatch(prig, shape, pspec.plant,
                                                   f"{label} kPa{_where(point)}")
            for k in range(args.trials):
                tasks.append(TrackingTask((i, f), f"tracking f={f:g} Hz{_where(point)}", prig,
                                          traj, dataclasses.replace(pspec, seed=pspec.seed + k),
                                          pconfig, options))
    t0 = time.perf_counter()
    outcome = run_tasks(run_tracking_task, tasks, execution_from_args(args),
                        ProgressBar("tracking"), task_label)
    report_outcome(outcome, len(tasks), "tracking")
    wall_s, info = time.perf_counter() - t0, _run_info(args)
    groups = _regroup(tasks, outcome, len(pts.points), freqs)
    bodies, rows = [], {}
    for point, results in zip(pts.points, groups, strict=True):
        per = {f"{f:g}": _tracking_stats(rs) for f, rs in results.items()}
        learned = {k: [r.end_summary["learned"] for r in rs
                       if r.end_summary and r.end_summary.get("learned")]
                   for k, rs in zip(per, results.values(), strict=True)}
        if any(learned.values()):
            (out / "learned").mkdir(exist_ok=True)
            for k, rs in zip(per, results.values(), strict=True):
                for r in rs:
                    if r.end_summary and r.end_summary.get("learned"):
                        suffix = f"_{len(bodies)}" if pts.axes else ""
                        (out / "learned" / f"f{k}_seed{r.seed}{suffix}.json").write_text(
                            json.dumps(r.end_summary["learned"]))
        bodies.append({"per_frequency": per,
                       "static_mismatch": {lab: v for (j, lab), v in mismatch.items()
                                           if j == i},
                       "trials": {k: [r.summary_json() for r in rs]
                                  for k, rs in zip(per, results.values(), strict=True)}})
        rows.update({(*[v for _, v in point.values], k): s for k, s in per.items()})

    def draw() -> Path:
        from app.cli.plots import plot_tracking

        form = choice.name if choice is not None else f"{config.mode.upper()} form"

        plot_tracking(groups[0], rig.controller.stop_error, out / "tracking.png",
                      f"Tracking ({form}, {args.plant})")
        return out / "tracking.png"

    pictures = _plot_if_single(pts, draw) if groups[0] else []
    payload = _per_point(pts, bodies, {
        "experiment": "tracking", "rate_hz": args.rate_hz, "mode": config.mode,
        "gain_lower_bound": config.gain_lower_bound, "k_theta": config.k_theta,
        "between_kpa": [[v / 1e3 for v in e] for e in ends],
        "feedforward": "oracle" if args.oracle_feedforward else "model",
        "options": {**dataclasses.asdict(options),
                    "lead_s": (rig.regulator.time_constant_s if options.lead_s is None
                               else options.lead_s)},
        "cycles": None if args.duration_s else args.cycles,
        "stop_error": rig.controller.stop_error, **info})
    code = _finish(payload, outcome, tasks)
    _write(out, "tracking", payload, _tracking_table(rows, pts.names), pictures)
    _report_cost(out, "tracking", args, outcome, wall_s)
    return code


def _spec_without_duration(args: argparse.Namespace) -> TrialSpec:
    # A tracking trial's length is its trajectory's; the spec's duration is not used.
    return TrialSpec(rate_hz=args.rate_hz, duration_s=1.0, delay_s=args.delay_s,
                     noise_rad=args.noise_rad, state=args.state, seed=args.seed,
                     perturbation=args.perturbation, plant=args.plant)
