"""`softarm calibrate`: fit the rig's model to measured shapes (issue 8, core/calibration.py).

calibrate [--rig FILE] [--pressures-kpa P1,P2 ...] [--free NAME ...] [--out FILE]
          [--state vision|truth] [--sim-camera-roll-deg X]
                            drive a pressure sweep on the rig, fit, write a calibrated rig file
calibrate --from-trials ID ... --db PATH [--rig FILE] [--out FILE]
                            fit from the settled segments of recorded trials (no sweep)

Nothing is written when the sweep faults (the board is vented) or the fit refuses; both exit
with one line on stderr and a non-zero code.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sqlite3
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from app.cli.pressures import parse_pressure_vector
from core.calibration import (
    FREE_PARAMETERS,
    CalibrationRefused,
    CalibrationResult,
    CalibrationSpec,
    SweepAborted,
    SweepData,
    antagonist_pairs,
    default_sweep_pressures,
    fit,
    run_sweep,
    settled_segments,
    split_calibration_table,
    truth_source,
    vision_source,
)
from core.params import DEFAULT_RIG_PATH, RigParams, read_rig_tables, rig_from_dict

# Exit codes: 2 bad input (as app/cli/command.py), 3 the sweep aborted or the fit refused.
EXIT_REFUSED = 3


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``calibrate``."""
    p = sub.add_parser("calibrate", help="fit the model's parameters to measured shapes")
    p.add_argument("--rig", default=str(DEFAULT_RIG_PATH), help="rig TOML file to start from")
    p.add_argument("--pressures-kpa", nargs="+", metavar="P1,P2,...",
                   help="sweep points: one comma-separated pressure per muscle each, kPa")
    p.add_argument("--default-sweep", action="store_true",
                   help="sweep the default points (each muscle alone at 1..30 kPa, then pairs: "
                        "21 shapes, minutes on the arm)")
    p.add_argument("--free", nargs="+", metavar="NAME",
                   help=f"parameters to fit (default: the rig's [calibration] free, else all: "
                        f"{' '.join(FREE_PARAMETERS)})")
    p.add_argument("--out", help="calibrated rig file to write (default: print the fit only)")
    p.add_argument("--state", default="vision", help="vision (camera) or truth (sim plant)")
    p.add_argument("--sim-camera-roll-deg", type=float, default=0.0,
                   help="sim only: render with the camera rolled by this much more than the "
                        "rig file says (a mis-specified roll for the fit to find)")
    p.add_argument("--from-trials", nargs="+", metavar="ID",
                   help="fit from these recorded trials' settled segments instead of a sweep")
    p.add_argument("--db", help="SQLite database file of the trials (with --from-trials)")
    p.add_argument("--json", action="store_true", help="print the fit as one JSON object")
    p.set_defaults(handler=cmd_calibrate)


def load_with_spec(path: Path) -> tuple[dict[str, Any], RigParams, CalibrationSpec]:
    """The raw rig file, its rig and its [calibration] spec."""
    raw = read_rig_tables(path)
    rest, spec = split_calibration_table(raw)
    return raw, rig_from_dict(rest), spec


def parse_pairs(values: list[str], rig: RigParams) -> list[tuple[float, ...]]:
    """"P1,...,PN" strings in kPa -> sweep points in Pa, one pressure per muscle each."""
    return [parse_pressure_vector(v, rig, "--pressures-kpa", allow_zero=True) for v in values]


def trial_samples(db: Path, trial_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s (k,), command_pa (k, N), theta_markers_rad (k, m), NaN rows where invalid) of one
    trial in app/server/records/db.py's ``samples`` table: the pressures from ``command_pa_json``
    (migration
    0003), or from ``command1_pa``/``command2_pa`` in a database the server has not migrated
    since. Read-only: the file is opened with mode=ro, so it is never migrated from here."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        if con.execute("SELECT 1 FROM trials WHERE id = ?", (trial_id,)).fetchone() is None:
            raise ValueError(f"--from-trials: no trial {trial_id} in {db}")
        columns = {r[1] for r in con.execute("PRAGMA table_info(samples)")}
        pressures = ("command_pa_json" if "command_pa_json" in columns
                     else "'[' || command1_pa || ',' || command2_pa || ']'")
        rows = con.execute(
            f"SELECT t_s, {pressures}, theta_markers_json FROM samples "
            "WHERE trial_id = ? ORDER BY k", (trial_id,)).fetchall()
    except sqlite3.DatabaseError as exc:
        raise ValueError(f"--db {db}: {exc}") from exc
    finally:
        con.close()
    try:
        commands = [json.loads(r[1]) for r in rows]
    except (TypeError, ValueError):
        raise ValueError(f"--from-trials: trial {trial_id} has a sample without its "
                         "commanded pressures") from None
    widths = {len(c) if isinstance(c, list) else -1 for c in commands}
    if len(widths) > 1 or any(w < 1 for w in widths):
        raise ValueError(f"--from-trials: trial {trial_id}'s samples do not all hold one "
                         "pressure per muscle")
    thetas = [json.loads(r[2]) if r[2] else None for r in rows]
    m = max((len(t) for t in thetas if t), default=0)
    th = np.full((len(rows), m), np.nan)
    for i, t in enumerate(thetas):
        if t and len(t) == m:
            th[i] = t
    t_s = np.array([r[0] for r in rows], dtype=float)
    n = widths.pop() if widths else 1
    cmd = np.array(commands, dtype=float).reshape(-1, n)
    return t_s, cmd, th


def data_from_trials(db: Path, ids: list[str], rig: RigParams) -> SweepData:
    if not db.is_file():
        raise FileNotFoundError(f"no such database: {db}")
    pressures, thetas = [], []
    for raw_id in ids:
        try:
            trial_id = int(raw_id)
        except ValueError:
            raise ValueError(f"--from-trials: {raw_id!r} is not a trial id") from None
        t_s, cmd, th = trial_samples(db, trial_id)
        if th.shape[1] not in (0, len(rig.grid.marker_s_m)):
            raise ValueError(f"trial {trial_id} has {th.shape[1]} markers, the rig "
                             f"{len(rig.grid.marker_s_m)}")
        if th.shape[1] == 0:
            continue
        if cmd.shape[0] and cmd.shape[1] != rig.n_muscles:
            raise ValueError(f"trial {trial_id} commanded {cmd.shape[1]} pressures per sample; "
                             f"rig '{rig.name}' has {rig.n_muscles} muscles")
        for p, theta in settled_segments(t_s, cmd, th):
            pressures.append(np.clip(p, 0.0, rig.max_pressures_pa))
            thetas.append(theta)
    if not pressures:
        raise CalibrationRefused("the trials have no settled segments to fit")
    return SweepData.from_points(pressures, thetas)


def sweep_data(args: argparse.Namespace, rig: RigParams, spec: CalibrationSpec) -> SweepData:
    from core.rig import build_rig
    from core.vision.estimator import MarkerEstimator

    if args.state not in ("vision", "truth"):
        raise ValueError(f"--state must be vision or truth, got {args.state!r}")
    roll = float(args.sim_camera_roll_deg)
    if not (math.isfinite(roll) and abs(roll) <= 30.0):
        raise ValueError("--sim-camera-roll-deg must be a finite number within [-30, 30]")
    if rig.kind != "sim" and (roll != 0.0 or args.state == "truth"):
        raise ValueError("--state truth and --sim-camera-roll-deg need a sim rig")
    points = (parse_pairs(args.pressures_kpa, rig) if args.pressures_kpa
              else default_sweep_pressures(rig.max_pressures_pa, antagonist_pairs(rig)))
    # The rendering camera may differ from the rig file's; the estimator keeps the file's, as
    # it would on a real arm whose camera was mounted off true.
    world = rig
    if roll:
        world = rig.replace(camera=dataclasses.replace(
            rig.camera, roll_rad=rig.camera.roll_rad + math.radians(roll)))
    hw = build_rig(world)
    try:
        source = (truth_source(hw) if args.state == "truth"
                  else vision_source(hw, MarkerEstimator(rig)))

        def progress(done: int, total: int) -> None:
            print(f"\rsweep: {done}/{total} points settled", end="", file=sys.stderr,
                  flush=True)

        data = run_sweep(hw, source, points, spec, progress)
        print(file=sys.stderr)
        return data
    finally:
        hw.close()


def _deg(name: str) -> bool:
    return name in ("clamp_angle", "camera_roll")


def format_fit(result: CalibrationResult) -> str:
    """The fit as a table: nominal, fitted, 1-sigma; angles in deg, dead zones in kPa."""
    lines = [f"{'parameter':<15}{'unit':>7}{'nominal':>13}{'fitted':>13}{'± 1 sigma':>12}"]
    for row in result.table():
        n = row["name"]
        k, unit = ((180 / math.pi, "deg") if _deg(n) else (1e-3, "kPa") if n.startswith("dead")
                   else (1.0, row["unit"]))
        lines.append(f"{n:<15}{unit:>7}{row['nominal'] * k:>13.6g}{row['fitted'] * k:>13.6g}"
                     f"{row['sigma'] * k:>12.3g}")
    lines.append(f"rms residual of the {result.observable} {math.degrees(result.rms_rad):.4f} "
                 f"deg (uncalibrated "
                 f"{math.degrees(result.nominal_rms_rad):.4f} deg) over {result.n_points} "
                 f"shapes; condition number of J^T J {result.condition_number:.3g}")
    where = "marker" if result.observable == "angles" else "interior marker (chord)"
    lines.append(f"residual per {where} (deg): " + " ".join(
        f"{math.degrees(v):.3f}" for v in result.residual_per_marker_rad))
    return "\n".join(lines)


def calibrated_raw(raw: dict[str, Any], result: CalibrationResult) -> dict[str, Any]:
    """The input rig file's tables with the fitted values in their SI keys (any _deg/_kpa
    alias of a key we set is dropped, or the loader would see it twice)."""
    out = json.loads(json.dumps(raw))  # deep copy of plain TOML data
    rig = result.rig
    v = result.values
    rod = out.setdefault("rod", {})
    if "ej" in v:
        rod.pop("youngs_modulus_kpa", None)
        rod["youngs_modulus_pa"] = float(f"{rig.rod.youngs_modulus_pa:.6g}")
    if "clamp_angle" in v:
        rod.pop("clamp_angle_deg", None)
        rod["clamp_angle_rad"] = round(rig.rod.clamp_angle_rad, 6)
    muscles = out.get("muscles")
    if not isinstance(muscles, list) or len(muscles) != rig.n_muscles:
        muscles = out["muscles"] = [{"name": m.name, "side": m.side} for m in rig.muscles]
    for i, m in enumerate(rig.muscles):
        if f"force_scale_{i + 1}" in v:
            muscles[i]["force_scale"] = round(m.force_scale, 6)
        if f"dead_zone_{i + 1}" in v:
            muscles[i].pop("dead_zone_kpa", None)
            muscles[i]["dead_zone_pa"] = round(m.dead_zone_pa, 3)
    if "camera_roll" in v:
        cam = out.setdefault("camera", {})
        if rig.camera.calib_scale_m_per_px > 0 and len(rig.camera.calib_clamp_px) == 2:
            cam.pop("calib_gravity_angle_deg", None)
            cam["calib_gravity_angle_rad"] = round(rig.camera.calib_gravity_angle_rad, 6)
        else:
            cam.pop("roll_deg", None)
            cam["roll_rad"] = round(rig.camera.roll_rad, 6)
    return out


def write_rig(path: Path, raw: dict[str, Any], result: CalibrationResult, source: str) -> None:
    import tomli_w  # only the commands that write rig files need it

    body = tomli_w.dumps(calibrated_raw(raw, result))
    rest, _ = split_calibration_table(tomllib.loads(body))
    rig_from_dict(rest)  # refuse to write a rig file that would not load
    header = "\n".join(f"# {line}" if line else "#" for line in [
        f"Calibrated by `softarm calibrate` from {source}.",
        "Fit (nominal = the rig file it started from; camera_roll is the offset added):",
        *format_fit(result).splitlines(),
    ])
    path.write_text(header + "\n\n" + body)


def cmd_calibrate(args: argparse.Namespace) -> int:
    raw, rig, spec = load_with_spec(Path(args.rig))
    if args.free:
        spec = dataclasses.replace(spec, free=tuple(args.free))
    if args.out is not None:
        out = Path(args.out)
        if not out.parent.is_dir():
            raise FileNotFoundError(f"--out: no such directory: {out.parent}")
    try:
        if args.from_trials:
            if not args.db:
                raise ValueError("--from-trials needs --db PATH")
            if args.pressures_kpa or args.default_sweep:
                raise ValueError("--from-trials excludes --pressures-kpa and --default-sweep")
            data = data_from_trials(Path(args.db), args.from_trials, rig)
            source = f"trials {' '.join(args.from_trials)} of {args.db}"
        else:
            if args.db:
                raise ValueError("--db is only used with --from-trials")
            if not args.pressures_kpa and not args.default_sweep:
                # Run bare, it used to start a 21-point sweep at once: the arm moves only when
                # asked to.
                raise ValueError("say what to fit: --default-sweep (21 shapes), "
                                 "--pressures-kpa P1,P2 ... or --from-trials ID ... --db PATH")
            if args.pressures_kpa and args.default_sweep:
                raise ValueError("--pressures-kpa and --default-sweep exclude each other")
            data = sweep_data(args, rig, spec)
            source = f"a {len(data.pressures_pa)}-point sweep ({args.state})"
        result = fit(rig, data, spec=spec)
    except (CalibrationRefused, SweepAborted) as exc:
        print(f"softarm calibrate: refused: {exc}; nothing written", file=sys.stderr)
        return EXIT_REFUSED
    if args.json:
        print(json.dumps({"fit": result.table(), "rms_rad": result.rms_rad,
                          "nominal_rms_rad": result.nominal_rms_rad,
                          "residual_per_marker_rad": result.residual_per_marker_rad.tolist(),
                          "condition_number": result.condition_number,
                          "points": result.n_points}))
    else:
        print(format_fit(result))
    if args.out is not None:
        write_rig(Path(args.out), raw, result, source)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0
