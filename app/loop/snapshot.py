"""The telemetry snapshot's wire format: what one loop period publishes, as JSON-safe values.

Units at this edge are the API's (kPa, ms); the loop hands SI values. The websocket, the
``/api/state`` route and the viser view read these dicts; docs/api.md documents the fields.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Any

import numpy as np

from core.kinematics import Grid, centreline
from core.loop import StepOutput, Target, centreline3d, error_axes, error_norm_of

__all__ = ["num", "values", "now_iso", "snapshot"]


def num(x: Any) -> float | None:
    """A JSON-safe float (None for NaN/inf/None)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def values(a: np.ndarray | None, scale: float = 1.0, nd: int = 6) -> list | None:
    """An array as a flat list of rounded floats (None for non-finite entries)."""
    if a is None:
        return None
    return [round(float(v) * scale, nd) if math.isfinite(float(v)) else None
            for v in np.asarray(a).ravel()]


def now_iso() -> str:
    return datetime.now(UTC).isoformat().replace("+00:00", "Z")


def snapshot(*, t_s: float, state: str, rig_kind: str, grid: Grid, estimate: Any,
             target: Target | None, output: StepOutput | None, command_pa: np.ndarray | None,
             measured_pa: tuple[float, float] | None, stop_error: float,
             loop: dict[str, Any], trial: dict[str, Any] | None,
             fault: dict[str, str] | None) -> dict[str, Any]:
    """One period's snapshot. ``measured_pa`` None when the board gave no reading this period
    (its field is then null, never a made-up zero: a vented arm shows its pressure falling)."""
    est = estimate
    theta_m = est.theta_markers_rad if est is not None and est.valid else None
    points = None
    if est is not None and est.valid and est.three_d:
        # A 3D shape's planar view: its centreline's (y, z), the plane the planar rig bends
        # in (docs/conventions.md), seen along x; the 3D fields carry all of it.
        flat = values(centreline3d(grid.ds, est.rotations_grid)[:, 1:], nd=5)
        points = [flat[i:i + 2] for i in range(0, len(flat), 2)]
    elif est is not None and est.valid and est.theta_grid_rad is not None:
        flat = values(centreline(grid, est.theta_grid_rad), nd=5)
        points = [flat[i:i + 2] for i in range(0, len(flat), 2)]
    err = None
    three_d = _three_d(est, target, grid)
    if output is not None:
        err = num(output.error_norm)
    elif theta_m is not None and target is not None:
        err = (num(error_norm_of(est, target)) if est.three_d == target.three_d
               else None)
    qp = output.qp if output is not None else None
    return {
        "type": "snapshot",
        "seq": 0,
        "t": round(t_s, 4),
        "state": state,
        "theta_markers_rad": values(theta_m),
        "target_markers_rad": values(target.theta_markers_rad) if target is not None else None,
        "error_norm": err,
        "stop_error": stop_error,
        "command_kpa": values(command_pa, 1e-3, 4),
        "measured_kpa": values(np.asarray(measured_pa), 1e-3, 4)
        if measured_pa is not None else None,
        "gain": values(qp.gain, 1.0, 1) if qp is not None and qp.solved else None,
        "residual": num(qp.realizability_residual) if qp is not None else None,
        "markers_found": int(est.found) if est is not None else 0,
        "points_m": points,
        "loop": loop,
        "trial": trial,
        "fault": fault,
        "rig": rig_kind,
        **three_d,
    }


def _three_d(est: Any, target: Target | None, grid: Grid) -> dict[str, Any]:
    """A 3D rig's fields (issue 38): the centreline and the target's in 3D (m, world frame:
    z down, the clamp at the origin), the triangulated markers and their confidence, and the
    error per bending plane (core.loop.error_axes). Absent on a planar rig."""
    out: dict[str, Any] = {}
    valid = est is not None and est.valid
    if valid and est.three_d and est.rotations_grid is not None:
        out["points3d_m"] = _rows(centreline3d(grid.ds, est.rotations_grid))
        if est.points_m is not None:
            out["markers3d_m"] = _rows(est.points_m)
        if est.confidence is not None:
            out["confidence"] = values(est.confidence, nd=3)
    if target is not None and target.three_d:
        out["target_points3d_m"] = _rows(centreline3d(grid.ds, target.rotations_grid))
        if valid and est.three_d:
            out["error_axes_rad"] = values(error_axes(est, target), nd=4)
    return out


def _rows(a: np.ndarray) -> list:
    return [values(row, nd=5) for row in np.asarray(a, float)]


def plain(value: Any) -> Any:
    """``value`` as JSON holds it: numpy scalars and arrays as numbers and lists, a
    non-finite number as null (the records' JSON refuses NaN), anything else as its words, so
    a record is never lost to a type json cannot write. The one such function (a
    controller's own record, a trajectory's spec, a tracking summary)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if hasattr(value, "tolist"):  # numpy
        return plain(value.tolist())
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float)):
        return value if math.isfinite(value) else None
    return str(value)


def of_runner(runner: Any, estimate: Any, output: Any = None, command: np.ndarray | None = None,
              reading: Any = None) -> dict[str, Any]:
    """The loop's snapshot of this period (app/loop/runner.py ``LoopRunner``): a running
    trial's controller and its target now (a tracking trial's moves), zero command once
    vented, the last estimate when this period had none."""
    trial = runner.trial
    ctl = trial.spec.controller if trial is not None else runner.controller
    if command is None:
        command = np.zeros(runner.n_muscles) if runner.machine.latched else runner.open_loop_pa
    target = runner.target
    if trial is not None and trial.moving_target is not None:
        target = trial.moving_target.as_target()  # a tracking trial's target now
    return snapshot(
        t_s=runner.t, state=runner.state, rig_kind=runner.rig.kind, grid=runner.rig.grid,
        estimate=estimate if estimate is not None else runner.latest_estimate,
        target=target, output=output, command_pa=command,
        measured_pa=reading.measured_pa if reading is not None else None,
        stop_error=ctl.config.stop_error, loop=runner.stats.summary(runner.rate_hz),
        trial=None if trial is None else trial.view(runner.t), fault=runner.fault)
