"""A trial's moving target from its request: the shapes resolved, core's Trajectory built and
checked against the rig, and the record the trial keeps (issue 26).

The request (app.server.api.schemas.TrajectorySpec) names its shapes as targets are named
everywhere else (pressures in kPa, marker angles, a saved target's name); the science
(θ*(s, t), ∂tθ*, the regulators' limits) is core.trajectory's. Every refusal is a 422 naming
the field, raised before anything is written or sent to the loop: a refused trajectory
changes nothing.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from app.loop.snapshot import plain
from app.server.api.errors import Unprocessable
from app.server.api.schemas import ShapeSpec, TrajectorySpec
from core.controller import QPController
from core.loop import Target
from core.procedure import TrackingProcedure
from core.trajectory import Trajectory, check_trajectory, periodic_between, posture_sequence

if TYPE_CHECKING:
    from app.server.lab import Lab

__all__ = ["BuiltTrajectory", "resolve_trajectory", "tracking_procedure", "summary_json",
           "trajectory_key", "min_frequency_hz"]


@dataclass(frozen=True)
class BuiltTrajectory:
    """A checked trajectory and what the trial's record keeps of it."""

    trajectory: Trajectory
    record: dict[str, Any]  # the trial's target record (source "trajectory"; kPa, rad)
    spec: dict[str, Any]  # core's spec() of what runs (SI), JSON-safe
    first: Target  # the target at t = 0 (the start's realizability residual)
    reach_source: str  # "pressure" when every shape was made from pressures (no reach search)
    lead_s: float | None

    @property
    def duration_s(self) -> float:
        return float(self.trajectory.duration_s)


def _shape(lab: Lab, spec: ShapeSpec, field: str) -> tuple[Target, dict[str, Any]]:
    target, record = lab.resolve_target(spec, field=field)
    if target.pressures_pa is None and record.get("pressure_kpa") is not None:
        # A saved target made from pressures keeps them: the trajectory can use them.
        target = Target(target.theta_markers_rad, target.theta_grid_rad, target.source,
                        tuple(float(v) * 1e3 for v in record["pressure_kpa"]))
    return target, record


def resolve_trajectory(lab: Lab, spec: TrajectorySpec,
                       field: str = "target.trajectory") -> BuiltTrajectory:
    """``spec`` as a core Trajectory on the lab's rig, checked first (core.trajectory
    check_trajectory: at least two different shapes, pressures within the rig's range, rates
    within the regulators' slew, positive times) and then built; Unprocessable naming the
    field otherwise. The rig's range, not the trial's controller P_max: as for a static target
    made from pressures, a lower P_max bounds what the QP commands, not the target."""
    if spec.duration_s is not None and spec.duration_s < lab.period_s - 1e-12:
        # As a timeout: a trial shorter than one period would end before it controlled.
        raise Unprocessable(f"{field}.duration_s", f"{spec.duration_s:g} s is shorter than "
                            f"one loop period ({lab.period_s:g} s)")
    if spec.kind == "periodic" and spec.frequency_hz is not None \
            and spec.duration_s is not None:
        _check_frequency(lab, spec.frequency_hz, spec.duration_s, field)
    grid = lab.statics.model.grid
    periodic = spec.kind == "periodic"
    shapes_field = f"{field}.{'between' if periodic else 'targets'}"
    forms = (spec.between if periodic else spec.targets) or []
    shapes = [_shape(lab, s, f"{shapes_field}[{i}]") for i, s in enumerate(forms)]
    if not periodic and spec.and_back:
        shapes = shapes + shapes[-2::-1]  # and back through them to the first
    targets = [t for t, _rec in shapes]
    if periodic:
        for i, target in enumerate(targets):
            if target.pressures_pa is None:
                raise Unprocessable(f"{shapes_field}[{i}]", "a periodic trajectory goes "
                                    "between static shapes made from pressures: give "
                                    "from_pressure_kpa, or a saved target made from them")
    pressures = [t.pressures_pa for t in targets]
    known = pressures if all(p is not None for p in pressures) else None
    try:
        if periodic:
            assert spec.frequency_hz is not None and spec.duration_s is not None  # the schema
            check_trajectory(lab.rig_params, None, pressures_pa=known,
                             frequency_hz=spec.frequency_hz, duration_s=spec.duration_s,
                             shapes=len(targets))
            with lab.statics_lock:
                trajectory = periodic_between(lab.statics, pressures[0], pressures[1],
                                              spec.frequency_hz, spec.duration_s, grid=grid)
        else:
            assert spec.hold_s is not None and spec.transition_s is not None  # the schema
            check_trajectory(lab.rig_params, None, pressures_pa=known, hold_s=spec.hold_s,
                             transition_s=spec.transition_s, duration_s=spec.duration_s,
                             shapes=len(targets))
            trajectory = posture_sequence(targets, spec.hold_s, spec.transition_s,
                                          spec.duration_s, grid=grid)
    except ValueError as exc:
        raise _named(field, shapes_field, exc, len(forms)) from exc
    record: dict[str, Any] = {"source": "trajectory", "kind": spec.kind}
    if periodic:
        record.update(between=[rec for _t, rec in shapes], frequency_hz=spec.frequency_hz)
    else:
        record.update(targets=[rec for _t, rec in shapes], hold_s=spec.hold_s,
                      transition_s=spec.transition_s)
        if spec.and_back:
            record["and_back"] = True
    record["duration_s"] = float(trajectory.duration_s)
    if spec.lead_s is not None:
        record["lead_s"] = spec.lead_s
    first = trajectory.at(0.0).as_target()
    record["theta_markers_rad"] = [round(float(v), 6) for v in first.theta_markers_rad]
    source = "pressure" if known is not None else "trajectory"
    return BuiltTrajectory(trajectory, record, plain(trajectory.spec()), first, source,
                           spec.lead_s)


def min_frequency_hz(duration_s: float) -> float:
    """The slowest periodic trajectory a trial of ``duration_s`` follows: half a cycle in its
    duration, so that the target reaches the other shape at least once (1e-300 Hz was taken:
    a trial whose target never moved). The duration is at least one loop period, so the
    loop's rate bounds it too: at most 1 / (2 period)."""
    return 1.0 / (2.0 * duration_s)


def _check_frequency(lab: Lab, frequency_hz: float, duration_s: float, field: str) -> None:
    lowest = min_frequency_hz(duration_s)
    if frequency_hz < lowest * (1 - 1e-9):
        raise Unprocessable(f"{field}.frequency_hz", f"{frequency_hz:g} Hz is too slow for "
                            f"duration_s {duration_s:g} s: the target would not reach the "
                            f"other shape; at least {lowest:.6g} Hz (half a cycle in the "
                            "trial's duration), or a longer duration_s")


# The names core.trajectory's ValueErrors begin with (check_trajectory names its field first).
_CORE_FIELD = re.compile(r"(shapes|targets|pressures_pa(?:\[\d+\])?|frequency_hz|duration_s|"
                         r"hold_s|transition_s(?:\[\d+\])?|lead_s)(?=[: ]|$):? ?")


def _named(field: str, shapes_field: str, exc: ValueError, n_given: int) -> Unprocessable:
    """core's ValueError as a 422 naming the request's field: core's ``pressures_pa[i]`` and
    ``shapes`` are the request's shapes (``between`` or ``targets``; and_back's return
    numbered as the shapes it repeats), ``transition_s[j]`` the request's one transition time
    with the step it failed at, the other times by their own names."""
    text = str(exc)
    m = _CORE_FIELD.match(text)
    if m is None:
        return Unprocessable(field, text)
    head, rest = m.group(1), text[m.end():] if ":" in m.group(0) else text

    def given(i: int) -> int:  # and_back's shape i is the request's 2 (n - 1) - i
        return i if i < n_given else 2 * (n_given - 1) - i

    index = re.search(r"\[(\d+)\]$", head)
    if head in ("shapes", "targets"):
        return Unprocessable(shapes_field, rest)
    if head.startswith("pressures_pa") and index:
        return Unprocessable(f"{shapes_field}[{given(int(index.group(1)))}]", rest)
    if head.startswith("transition_s") and index:
        j = int(index.group(1))
        return Unprocessable(f"{field}.transition_s", f"the step from shape {given(j)} to "
                             f"shape {given(j + 1)}: {rest}")
    return Unprocessable(f"{field}.{head}", rest)


def tracking_procedure(controller: QPController, built: BuiltTrajectory) -> TrackingProcedure:
    if built.lead_s is None:
        return TrackingProcedure(controller, built.trajectory)
    return TrackingProcedure(controller, built.trajectory, lead_s=built.lead_s)


def summary_json(procedure: TrackingProcedure) -> dict[str, Any]:
    """The procedure's tracking summary as the record keeps it (non-finite figures null)."""
    return plain(procedure.summary().to_json())


def trajectory_key(target: dict[str, Any]) -> str:
    """A tracking trial's group key (GET /api/trials/groups?by=target): its kind, shapes and
    timing, so repeats of one trajectory group together."""

    def shape(rec: dict[str, Any]) -> str:
        if rec.get("source") == "named" and rec.get("name"):
            return str(rec["name"])
        if rec.get("pressure_kpa") is not None:
            return "/".join(f"{float(p):.1f}" for p in rec["pressure_kpa"]) + " kPa"
        return "θ " + ",".join(f"{float(v):.2f}" for v in rec.get("theta_markers_rad") or [])

    if target.get("kind") == "periodic":
        shapes = " ↔ ".join(shape(r) for r in target.get("between") or [])
        return f"periodic {shapes} at {float(target.get('frequency_hz') or 0):g} Hz"
    shapes = " → ".join(shape(r) for r in target.get("targets") or [])
    return f"sequence {shapes}"
