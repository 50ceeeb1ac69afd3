"""Targets on a rig whose muscles sit around the backbone (issue 38), and the bend form on any
rig: a TargetSpec -> (core.loop.Target with its frames, the record's JSON).

The forms on a 3D rig: pressures (the 3D statics' shape, core/target3d.py), a bend per section
(``bends``: direction and magnitude, split between the muscles either side), the current
estimate (``capture``: its frames) and a saved target's ``named`` (saved with pressures: the
shape is made again from them on this rig). Marker angles alone (``theta_markers_rad``) do
not say which way the rod bends, so a 3D rig refuses them, as it refuses a saved target
without pressures. On a planar rig ``bends`` is a bend toward one of its muscles (+-90 deg).
A direction out of a section's reach, or a magnitude past a muscle's limit, is a 422 naming
the field and saying what is reachable.
"""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

from app.server.api.errors import Conflict, Unprocessable
from app.server.records.three_d import target_record
from core.loop import Target, target_from_pressures
from core.rod3d import MuscleLayout3D
from core.target3d import (
    Target3DError,
    bend_pressures,
    target3d_from_pressures,
    target3d_from_rotations,
)

if TYPE_CHECKING:
    from app.server.api.schemas import TargetSpec
    from app.server.lab import Lab

__all__ = ["resolve_target3d", "bend_target_pressures"]


def bend_target_pressures(lab: Lab, spec: TargetSpec, field: str) -> tuple[float, ...]:
    """The pressures (Pa) of a ``bends`` target on ``lab``'s rig; 422 naming the bend."""
    bends = [(math.radians(b.direction_deg), 1e3 * b.magnitude_kpa) for b in spec.bends]
    try:
        p = bend_pressures(lab.rig_params, MuscleLayout3D.from_rig(lab.rig_params), bends,
                           lab.rig_params.max_pressures_pa)
    except Target3DError as exc:
        where = f"{field}.{exc.field}" if exc.field else field
        raise Unprocessable(where, str(exc)) from exc
    return tuple(float(v) for v in p)


def resolve_target3d(lab: Lab, spec: TargetSpec, field: str) -> tuple[Target, dict[str, Any]]:
    """The Target and its record for ``spec`` on a 3D rig (or a ``bends`` spec on a planar
    one)."""
    if not lab.three_d:  # bends on a planar rig: a pressure target
        p = bend_target_pressures(lab, spec, field)
        with lab.statics_lock:
            target = target_from_pressures(lab.statics, p)
        record = {"source": "direction", "bends": _bends(spec),
                  "pressure_kpa": [round(v / 1e3, 6) for v in p]}
        record["theta_markers_rad"] = [round(float(v), 6) for v in target.theta_markers_rad]
        return target, record
    statics = lab.statics3d
    if spec.from_pressure_kpa is not None:
        p = lab.check_pressures_kpa(f"{field}.from_pressure_kpa", spec.from_pressure_kpa)
        target = _solve(lab, statics, p, "pressure", field)
        record: dict[str, Any] = {"source": "pressure",
                                  "pressure_kpa": list(spec.from_pressure_kpa)}
    elif spec.bends is not None:
        p = bend_target_pressures(lab, spec, field)
        target = _solve(lab, statics, p, "direction", field)
        record = {"source": "direction", "bends": _bends(spec),
                  "pressure_kpa": [round(v / 1e3, 6) for v in p]}
    elif spec.theta_markers_rad is not None:
        raise Unprocessable(f"{field}.theta_markers_rad",
                            "marker angles do not say which way a 3D rig's rod bends: give "
                            "from_pressure_kpa, bends, capture or a saved target's name")
    elif spec.capture:
        est = lab.runner.latest_estimate if lab.runner is not None else None
        if est is None or not est.valid or est.rotations_grid is None:
            raise Conflict(f"{field}.capture: no valid 3D estimate to capture"
                           + (f" ({est.reason})" if est is not None and est.reason else ""))
        target = target3d_from_rotations(statics, est.rotations_grid, "capture")
        record = {"source": "capture"}
    else:
        row = lab.named_target_row(spec.named, field)
        if not row.pressure_kpa_json:
            raise Unprocessable(f"{field}.named", f"{row.name!r} was saved without pressures; "
                                "a 3D rig's saved target is made again from its pressures")
        kpa = json.loads(row.pressure_kpa_json)
        p = lab.check_pressures_kpa(f"{field}.named", kpa)
        target = _solve(lab, statics, p, "named", field)
        record = {"source": "named", "name": row.name, "pressure_kpa": kpa}
    # Its bend angles, marker and grid frames (rotation vectors) and tip: the records' one form.
    return target, target_record(target, record)


def _bends(spec: TargetSpec) -> list[dict[str, float]]:
    return [{"direction_deg": b.direction_deg, "magnitude_kpa": b.magnitude_kpa}
            for b in spec.bends]


def _solve(lab: Lab, statics, pressures_pa, source: str, field: str) -> Target:
    try:
        with lab.statics_lock:
            return target3d_from_pressures(statics, pressures_pa, source)
    except RuntimeError as exc:  # core.rod3d.Statics3DError: no static shape found
        raise Unprocessable(field, f"no static shape at these pressures: {exc}") from exc
