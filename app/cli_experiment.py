"""`softarm experiment convergence|gain-sweep|replication`: the paper's experiments on the sim.

Each writes a PNG, a JSON file and a markdown table into ``--out`` and prints a progress bar.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from core.experiments import (
    TrialResult,
    TrialSpec,
    convergence_experiment,
    gain_sweep,
    replication,
)
from core.params import load_rig


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", default=None, help="rig file (default rigs/sim.toml)")
    p.add_argument("--rate-hz", type=float, default=30.0, help="control rate (2 = the paper's)")
    p.add_argument("--seed", type=int, default=0, help="first trial's seed")
    p.add_argument("--out", default="out", help="output folder")
    p.add_argument("--duration-s", type=float, default=15.0, help="simulated time per trial")
    p.add_argument("--delay-s", type=float, default=0.0, help="measurement delay")
    p.add_argument("--noise-rad", type=float, default=0.01, help="noise on theta at markers")
    p.add_argument("--state", choices=("truth", "vision"), default="truth",
                   help="state from the plant + noise, or through rendered camera frames")
    p.add_argument("--perturbation", type=float, default=0.05,
                   help="relative std of the plant's E and muscle force per seed")


def register(sub: argparse._SubParsersAction) -> None:
    exp = sub.add_parser("experiment", help="run one of the paper's experiments on the sim")
    esub = exp.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    c = esub.add_parser("convergence", help="posture convergence (paper Fig. 6)")
    c.add_argument("--pressures-kpa", type=float, nargs="+", default=[10, 20, 30])
    c.add_argument("--trials", type=int, default=5)
    _common(c)
    c.set_defaults(handler=run_convergence)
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


class _Bar:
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


def _spec(args: argparse.Namespace) -> TrialSpec:
    return TrialSpec(rate_hz=args.rate_hz, duration_s=args.duration_s, delay_s=args.delay_s,
                     noise_rad=args.noise_rad, state=args.state, seed=args.seed,
                     perturbation=args.perturbation)


def _check_pressures(rig, values_kpa) -> list[float]:
    pmax = min(rig.max_pressures_pa) / 1e3
    for v in values_kpa:
        if not (0 < v <= pmax):
            raise ValueError(f"--pressures-kpa: {v:g} is outside (0, {pmax:g}] kPa")
    return [v * 1e3 for v in values_kpa]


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


def _stats_table(label: str, rows: dict[str, dict]) -> list[str]:
    """Markdown lines of per-row ``_stats``: converged count, time to 0.15, overshoot, error."""
    lines = [f"| {label} | converged | time to 0.15 (s) | overshoot (rad) | final error |",
             "|---|---|---|---|---|"]
    for key, s in rows.items():
        lines.append(f"| {key} | {s['converged']}/{s['trials']} | "
                     f"{_fmt(s['time_to_converge_s_mean'])} ± {_fmt(s['time_to_converge_s_std'])}"
                     f" | {s['overshoot_rad_mean']:.3f} | {s['final_error_mean']:.3f} |")
    return lines


def run_convergence(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    _check_trials(args.trials)
    pressures = _check_pressures(rig, args.pressures_kpa)
    spec = _spec(args)
    out = _outdir(args.out)
    results = convergence_experiment(rig, pressures, args.trials, spec, _Bar("convergence"))
    from app.plots import plot_convergence

    plot_convergence(results, rig.controller.stop_error, out / "convergence.png",
                     f"Posture convergence ({args.state}, {args.rate_hz:g} Hz)")
    payload = {
        "experiment": "convergence", "rate_hz": args.rate_hz, "state": args.state,
        "stop_error": rig.controller.stop_error,
        "per_pressure": {f"{p / 1e3:g}": _stats(rs) for p, rs in results.items()},
        "trials": [r.summary() for rs in results.values() for r in rs],
    }
    (out / "convergence.json").write_text(json.dumps(payload, indent=2))
    lines = _stats_table("P (kPa)", {f"{p / 1e3:g}": _stats(rs) for p, rs in results.items()})
    (out / "convergence.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out / 'convergence.png'}, {out / 'convergence.json'}")
    return 0


def run_gain_sweep(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    _check_trials(args.trials)
    (pressure,) = _check_pressures(rig, [args.pressure_kpa])
    for kb in args.lower_bounds:
        if not (np.isfinite(kb) and kb > 0):
            raise ValueError(f"--lower-bounds: {kb:g} must be positive")
    spec = _spec(args)
    out = _outdir(args.out)
    results = gain_sweep(rig, args.lower_bounds, args.trials, spec, pressure, _Bar("gain-sweep"))
    from app.plots import plot_gain_sweep

    plot_gain_sweep(results, rig.controller.stop_error, out / "gain_sweep.png")
    rows = {f"{kb:g}": _stats(rs) for kb, rs in results.items()}
    (out / "gain_sweep.json").write_text(json.dumps(
        {"experiment": "gain-sweep", "pressure_kpa": args.pressure_kpa, "rate_hz": args.rate_hz,
         "per_lower_bound": rows,
         "trials": {k: [r.summary() for r in rs] for k, rs in
                    zip(rows, results.values(), strict=True)}}, indent=2))
    lines = _stats_table("k̄", rows)
    (out / "gain_sweep.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out / 'gain_sweep.png'}, {out / 'gain_sweep.json'}")
    return 0


def run_replication(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    pressures = _check_pressures(rig, args.pressures_kpa)
    spec = _spec(args)
    out = _outdir(args.out)
    results = replication(rig, pressures, spec, _Bar("replication"))
    from app.plots import plot_replication

    plot_replication(rig, results, out / "replication.png")
    rows = []
    lines = ["| target P (kPa) | settled P (kPa) | ΔP (kPa) | final error | converged |",
             "|---|---|---|---|---|"]
    for p, r in zip(pressures, results, strict=True):
        settled = float(np.mean(r.command_pa[-30:, 0])) / 1e3
        rows.append({**r.summary(), "settled_pressure_kpa": settled,
                     "target_markers_rad": r.target.theta_markers_rad.round(5).tolist(),
                     "reached_markers_rad": r.theta_final_markers_rad.round(5).tolist()})
        lines.append(f"| {p / 1e3:g} | {settled:.2f} | {settled - p / 1e3:+.2f} | "
                     f"{r.final_error:.3f} | {r.converged} |")
    (out / "replication.json").write_text(json.dumps({"experiment": "replication",
                                                      "rate_hz": args.rate_hz,
                                                      "trials": rows}, indent=2))
    (out / "replication.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out / 'replication.png'}, {out / 'replication.json'}")
    return 0
