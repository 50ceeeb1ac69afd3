"""The two-section arm's S-shapes (issue 16), printed as the markdown of docs/results.md §7:

    .venv/bin/python docs/s_shape_checks.py [--trials 5] [--workers 1]

1. Reach: for each S target (the plant's static shape at opposite-side pressures on the two
   sections of rigs/sim_2section.toml), the closest shape the paper's two-muscle arm
   (rigs/sim.toml) can hold, over a 1 kPa grid of its two pressures (0-30 kPa each), as the
   paper's error norm over the ten markers: the two-muscle arm bends one way along its whole
   length, so it cannot make an S.
2. Convergence: the convergence experiment on the two-section arm at those targets (the CLI,
   ``softarm experiment convergence --rig rigs/sim_2section.toml --targets-kpa ...``), with the
   paper's controller and with the model correction (beyond the paper).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from pathlib import Path

import numpy as np

from app.cli import main as cli
from core.experiments import plant_target
from core.loop import error_norm
from core.params import load_rig
from core.statics import StaticsSolver

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "results" / "s_shape"
SECTIONED = ROOT / "rigs" / "sim_2section.toml"
TARGETS_KPA = ("10,0,0,10", "20,0,0,20", "0,15,15,0")


def best_two_muscle_error(target) -> tuple[float, tuple[float, float], object]:
    """The smallest error norm of the two-muscle arm's static shapes to ``target`` over a
    1 kPa grid of (P1, P2), the pressures and the shape that give it (plants' muscle law)."""
    two = load_rig()
    solver = StaticsSolver(two, slack_muscles=False)
    best = (np.inf, (0.0, 0.0), None)
    for p1 in np.arange(0.0, 30.5e3, 1e3):
        theta, p_prev = None, None
        for p2 in np.arange(0.0, 30.5e3, 1e3):
            # Continuation along P2 from the last solution: one Newton solve per grid point.
            shape = solver.solve((p1, p2), theta, p_prev)
            theta, p_prev = shape.theta, np.array([p1, p2])
            err = error_norm(shape.theta_markers_rad, target)
            if err < best[0]:
                best = (err, (p1, p2), shape)
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    rig = load_rig(SECTIONED)
    OUT.mkdir(parents=True, exist_ok=True)
    shapes, labels = [], []
    print("| S target (kPa: base+, base−, tip+, tip−) | two-muscle arm's best error "
          "| at (P1, P2) kPa |")
    print("|---|---|---|")
    for text in TARGETS_KPA:
        p = tuple(float(v) * 1e3 for v in text.split(","))
        err, (p1, p2), closest = best_two_muscle_error(plant_target(rig, p))
        print(f"| {text} | {err:.3f} | ({p1 / 1e3:g}, {p2 / 1e3:g}) |")
        if text == TARGETS_KPA[1]:
            shapes += [StaticsSolver(rig, slack_muscles=False).solve(p), closest]
            labels += [f"two sections, {text} kPa (target)",
                       f"two muscles, closest: ({p1 / 1e3:g}, {p2 / 1e3:g}) kPa"]
    from app.cli.plots import plot_shapes

    plot_shapes(shapes, labels, str(OUT / "s_target_vs_two_muscles.png"),
                "An S target and the two-muscle arm's closest shape")
    print()
    print("| controller | S target (kPa) | converged | time to 0.15 (s) | final error | "
          "settled P (kPa) |")
    print("|---|---|---|---|---|---|")
    for label, extra, sub in (("paper's (P form)", ["--no-model-correction"], "paper"),
                              ("with model correction", ["--model-correction"],
                               "model_correction")):
        out = OUT / sub
        with contextlib.redirect_stdout(io.StringIO()):  # the CLI's own table: in out/
            code = cli(["experiment", "convergence", "--rig", str(SECTIONED), "--targets-kpa",
                        *TARGETS_KPA, "--trials", str(args.trials), "--workers",
                        str(args.workers), "--out", str(out), *extra])
        if code != 0:
            print(f"convergence run failed ({code})", file=sys.stderr)
            return code
        data = json.loads((out / "convergence.json").read_text())
        # Wall time differs run to run; the results beside it do not.
        (out / "convergence.cost.json").unlink(missing_ok=True)
        for text in TARGETS_KPA:
            s = data["per_pressure"][text]
            trials = [t for t in data["trials"]
                      if ",".join(f"{v:g}" for v in t["target_pressure_kpa"]) == text]
            settled = np.mean([t["final_pressures_kpa"] for t in trials], axis=0)
            t_mean, t_std = s["time_to_converge_s_mean"], s["time_to_converge_s_std"]
            t_cell = "—" if t_mean is None else f"{t_mean:.2f} ± {t_std:.2f}"
            print(f"| {label} | {text} | {s['converged']}/{s['trials']} | {t_cell} | "
                  f"{s['final_error_mean']:.3f} | "
                  f"{', '.join(f'{v:.1f}' for v in settled)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
