"""The loop's live controls: health, state, target, named targets, controller, open-loop
pressure, e-stop, resume and the shape preview (the camera is app/server/api/routes/camera.py).

``/api/health`` and ``POST /api/estop`` are ``async def`` with async dependencies only: they run
on the event loop and never wait for the worker pool the plain-``def`` routes share (which a
flood of slow requests can fill)."""

from __future__ import annotations

import asyncio
import json
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import Response
from pydantic import Field

from app.server.api.deps import LabDep, ReadAuth, WriteAuth
from app.server.api.errors import Unavailable
from app.server.api.routes.common import errors
from app.server.api.schemas import (
    PRESSURE_LIMIT_KPA,
    ControllerPublic,
    ControllerSettings,
    EStopPublic,
    HealthPublic,
    LoopStatePublic,
    NamedTargetCreate,
    NamedTargetPublic,
    PressureCommand,
    PressurePublic,
    ResumeRequest,
    ShapePublic,
    Snapshot,
    StrictNumber,
    TargetPublic,
    TargetSpec,
)
from app.server.services import service
from core.params import MAX_MUSCLES

router = APIRouter(prefix="/api")

READ = errors(401, 403)
WRITE = errors(401, 403, 409, 422, 503)


@router.get("/health", response_model=HealthPublic)
async def health(lab: LabDep) -> dict:
    """Liveness; no token needed. Answered on the event loop (never queued)."""
    runner = lab.runner
    problems = lab.problems()
    alive = runner is not None and runner.alive
    return {
        "status": "down" if not alive else ("degraded" if problems else "ok"),
        "problems": problems,
        "rig": lab.rig_params.kind,
        "rig_name": lab.rig_name,
        "state": runner.state if runner is not None else None,
        "fault": _latched_reason(runner),
        "state_source": lab.settings.state_source,
        "n_markers": lab.n_markers,
        "n_muscles": lab.n_muscles,
        # A rig whose muscles sit around the backbone (issue 38): 3; a planar rig: 2.
        "dimension": 3 if lab.three_d else 2,
        "muscles": lab.muscles_public(),
        "max_pressure_kpa": lab.max_pressure_kpa,
        "rate_hz": lab.rig_params.controller.rate_hz,
        "viser_url": lab.viz.url if lab.viz is not None else None,
        "interrupted_at_start": lab.interrupted_at_start,
    }


def _latched_reason(runner) -> str | None:
    """The fault's or the e-stop's reason while latched (it says whether the vent was
    confirmed), else None."""
    if runner is None or runner.state not in ("fault", "estop"):
        return None
    fault = getattr(runner, "fault", None)
    return fault.get("reason") if isinstance(fault, dict) else None


@router.post("/estop", response_model=EStopPublic, responses=errors(503))
async def post_estop(lab: LabDep) -> dict:
    """Vent at once, from any state; ends a running trial as aborted. No token needed
    (stopping is always safe). Answered with what was done, once it is done: vented by the
    loop (its confirmation), or by the web process itself when the loop did not confirm in
    time (it stops the loop process first); 503 with what failed when no vent was confirmed.
    The e-stop runs on threads of its own (Lab.estop), never behind the loop's period or a
    request worker."""
    if lab.runner is None:
        raise Unavailable("the control loop is not running")
    outcome = await asyncio.wrap_future(lab.estop("e-stop"))
    if not outcome.vented:
        raise Unavailable(f"e-stop: the vent is not confirmed: {outcome.detail}")
    return {"state": "estop", "vented_by": outcome.by, "detail": outcome.detail}


@router.get("/state", dependencies=[ReadAuth], response_model=Snapshot,
            responses=errors(401, 403, 503))
async def state(lab: LabDep) -> Response:
    """The latest snapshot (the websocket's ``snapshot`` message)."""
    snap = lab.hub.latest
    if snap is None:
        raise Unavailable("no snapshot yet")
    # Already JSON-safe: json.dumps directly is ~10x cheaper than FastAPI's encoder.
    return Response(json.dumps(snap), media_type="application/json")


@router.put("/target", dependencies=[WriteAuth], response_model=TargetPublic,
            responses=errors(401, 403, 404, 409, 422, 503))
def put_target(body: TargetSpec, lab: LabDep) -> dict:
    """Set the live target (shown and used by the next trial that names none). The answer
    carries the target's ``reach`` under the current controller settings: the QP's
    realizability residual and, where that leaves it open (a target not made from pressures
    with a residual above 1), the nearest shape the arm holds, searched before answering (up
    to ~0.35 s of statics), with a warning when the target lies out of reach."""
    return service.set_target(lab, body)


@router.get("/target", dependencies=[ReadAuth], response_model=TargetPublic | None,
            responses=errors(401, 403, 503))
def get_target(lab: LabDep) -> dict | None:
    return service.live_target(lab)


@router.post("/targets", status_code=201, dependencies=[WriteAuth],
             response_model=NamedTargetPublic, responses=errors(401, 403, 409, 422))
def create_named_target(body: NamedTargetCreate, lab: LabDep) -> dict:
    return service.save_named_target(lab, body)


@router.get("/targets", dependencies=[ReadAuth], response_model=list[NamedTargetPublic],
            responses=READ)
def list_named_targets(lab: LabDep) -> list[dict]:
    return service.named_targets(lab)


@router.get("/controller", dependencies=[ReadAuth], response_model=ControllerPublic,
            responses=READ)
def get_controller(lab: LabDep) -> dict:
    return lab.controller_public()


@router.get("/controller/defaults", dependencies=[ReadAuth], response_model=ControllerPublic,
            responses=READ)
def get_controller_defaults(lab: LabDep) -> dict:
    """The rig's default controller settings (its rig file's ``[controller]``, the server's
    default hold), not the current ones: send them as a trial's ``controller`` (or PUT them
    here) to run with the rig's settings whatever was changed since."""
    return lab.controller_defaults_public()


@router.put("/controller", dependencies=[WriteAuth], response_model=ControllerPublic,
            responses=WRITE)
def put_controller(body: ControllerSettings, lab: LabDep) -> dict:
    """Change the controller between trials (a new QP is set up); unset fields are kept."""
    return service.set_controller(lab, body)


@router.post("/pressure", dependencies=[WriteAuth], response_model=PressurePublic,
             responses=WRITE)
def post_pressure(body: PressureCommand, lab: LabDep) -> dict:
    """Open-loop setpoints, only while idle."""
    service.set_open_loop(lab, body.pressure_kpa)
    return {"pressure_kpa": body.pressure_kpa}


@router.post("/resume", dependencies=[WriteAuth], response_model=LoopStatePublic,
             responses=errors(401, 403, 409, 422, 503))
def post_resume(lab: LabDep, body: ResumeRequest | None = None) -> dict:
    """Leave ``fault`` or ``estop``: re-arm the board at the safe pressure, state idle (a
    digital twin that died is started again first); 409 when the board will not re-arm, or
    when ``clear`` names another state than the loop's."""
    return {"state": service.resume(lab, body.clear if body is not None else None)}


_PRESSURE_ITEM = dict(allow_inf_nan=False, ge=0.0, le=PRESSURE_LIMIT_KPA,
                      json_schema_extra={"x-rig-maximum": "max_pressure_kpa"})
# Two forms of one query. /openapi.json documents the rig's (app/server/api/main.py, x-rig-param):
# on a
# two-muscle rig p1_kpa and p2_kpa, required, as always (pressure_kpa works there too, and is
# in docs/api.md); on any other rig pressure_kpa, N times. The service checks the form.
PressureQuery = Annotated[float | None, Query(
    allow_inf_nan=False, ge=0.0, le=PRESSURE_LIMIT_KPA,
    json_schema_extra={"x-rig-maximum": "max_pressure_kpa", "x-rig-param": "two_muscles"},
    description="two-muscle rigs: this muscle's pressure"), StrictNumber]
PressureListQuery = Annotated[
    list[Annotated[float, Field(**_PRESSURE_ITEM), StrictNumber]] | None,
    Query(min_length=1, max_length=MAX_MUSCLES,
          json_schema_extra={"x-rig-items": "n_muscles", "x-rig-param": "n_muscles_query"},
          description="one per muscle in channel order, repeated: "
                      "pressure_kpa=0&pressure_kpa=15&...")]


@router.get("/shape", dependencies=[ReadAuth], response_model=ShapePublic,
            responses=errors(401, 403, 422))
def get_shape(lab: LabDep, pressure_kpa: PressureListQuery = None,
              p1_kpa: PressureQuery = None, p2_kpa: PressureQuery = None) -> dict:
    """The model's static shape at one pressure per muscle (the target preview):
    ``pressure_kpa`` repeated N times, or on a two-muscle rig ``p1_kpa`` and ``p2_kpa``. On a
    3D rig the 3D statics' shape: ``points3d_m`` (x, y, z down, m), ``points_m`` its (y, z),
    ``theta_markers_rad`` the markers' bend angles, ``tip_m`` (x, y, z)."""
    p, pressures_pa = service.shape_pressures_kpa(lab, pressure_kpa, p1_kpa, p2_kpa)
    if lab.three_d:
        return service.shape3d_public(lab, p, pressures_pa)
    shape = lab.shape(pressures_pa)
    return {
        "pressure_kpa": p,
        "points_m": [[round(float(y), 5), round(float(z), 5)] for y, z in shape.points_m],
        "theta_markers_rad": [round(float(v), 6) for v in shape.theta_markers_rad],
        "tip_m": [round(float(v), 5) for v in shape.tip_m],
    }
