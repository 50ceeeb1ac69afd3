"""The loop's live controls: health, state, target, named targets, controller, open-loop
pressure, e-stop, resume, the shape preview, and the camera image."""

from __future__ import annotations

import json
import math
import time
from typing import Annotated

import cv2
from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import Response, StreamingResponse
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session, select

from app.db import NamedTarget, dumps, iso
from app.deps import LabDep, ReadAuth, WriteAuth
from app.lab import Lab, unprocessable
from app.runner import RunnerError
from app.schemas import ControllerSpec, NamedTargetCreate, PressureCommand, TargetSpec
from core.controller import QPController

router = APIRouter(prefix="/api")


def _runner(lab: Lab):
    if lab.runner is None or not lab.runner.alive:
        raise HTTPException(503, detail="the control loop is not running")
    return lab.runner


def _command(fn, *args):
    try:
        return fn(*args)
    except RunnerError as exc:
        raise HTTPException(409, detail=str(exc)) from exc
    except TimeoutError as exc:
        raise HTTPException(503, detail="the control loop did not answer in time") from exc


@router.get("/health")
def health(lab: LabDep) -> dict:
    """Liveness; no token needed."""
    runner = lab.runner
    return {
        "status": "ok" if runner is not None and runner.alive else "down",
        "rig": lab.rig_params.kind,
        "rig_name": lab.rig_params.name,
        "state": runner.state if runner is not None else None,
        "state_source": lab.settings.state_source,
        "n_markers": lab.n_markers,
        "max_pressure_kpa": lab.max_pressure_kpa,
        "rate_hz": lab.rig_params.controller.rate_hz,
        "viser_url": lab.viz.url if lab.viz is not None else None,
        "interrupted_at_start": lab.interrupted_at_start,
    }


@router.get("/state", dependencies=[ReadAuth])
def state(lab: LabDep) -> Response:
    """The latest snapshot (the websocket's ``snapshot`` message)."""
    snap = lab.hub.latest
    if snap is None:
        raise HTTPException(503, detail="no snapshot yet")
    # Already JSON-safe: json.dumps directly is ~10x cheaper than FastAPI's encoder.
    return Response(json.dumps(snap), media_type="application/json")


@router.put("/target", dependencies=[WriteAuth])
def put_target(body: TargetSpec, lab: LabDep) -> dict:
    """Set the live target (shown and used by the next trial that names none)."""
    runner = _runner(lab)
    target, record = lab.resolve_target(body, field="target")
    _command(runner.set_target, target)
    lab.target_record = record
    return record


@router.get("/target", dependencies=[ReadAuth])
def get_target(lab: LabDep) -> dict | None:
    runner = _runner(lab)
    if runner.target is None:
        return None
    return lab.target_record or {
        "source": runner.target.source,
        "theta_markers_rad": [float(v) for v in runner.target.theta_markers_rad]}


@router.post("/targets", status_code=201, dependencies=[WriteAuth])
def create_named_target(body: NamedTargetCreate, lab: LabDep) -> dict:
    spec = TargetSpec(**body.model_dump(exclude={"name"}, exclude_none=True))
    _target, record = lab.resolve_target(spec, field="target")
    row = NamedTarget(name=body.name, source=record["source"],
                      theta_markers_json=dumps(record["theta_markers_rad"]),
                      pressure_kpa_json=dumps(record["pressure_kpa"])
                      if "pressure_kpa" in record else None)
    with Session(lab.engine) as session:
        session.add(row)
        try:
            session.commit()
        except IntegrityError as exc:
            raise HTTPException(409, detail=f"name: a target named {body.name!r} exists") from exc
        session.refresh(row)
        return _named_public(row)


def _named_public(row: NamedTarget) -> dict:
    return {"id": row.id, "name": row.name, "source": row.source,
            "theta_markers_rad": json.loads(row.theta_markers_json),
            "pressure_kpa": json.loads(row.pressure_kpa_json) if row.pressure_kpa_json else None,
            "created_at": iso(row.created_at)}


@router.get("/targets", dependencies=[ReadAuth])
def list_named_targets(lab: LabDep) -> list[dict]:
    with Session(lab.engine) as session:
        rows = session.exec(select(NamedTarget).order_by(NamedTarget.name)).all()
        return [_named_public(r) for r in rows]


@router.get("/controller", dependencies=[ReadAuth])
def get_controller(lab: LabDep) -> dict:
    return lab.controller_public()


@router.put("/controller", dependencies=[WriteAuth])
def put_controller(body: ControllerSpec, lab: LabDep) -> dict:
    """Change the controller between trials (a new QP is set up); unset fields are kept."""
    runner = _runner(lab)
    config, hold = lab.merged_controller(body)
    if runner.running_trial_id is not None:
        raise HTTPException(409, detail="a trial is running; change the controller between "
                            "trials")
    controller = QPController(lab.rig_params, config)
    _command(runner.set_controller, controller)
    lab.controller_config, lab.hold_s = config, hold
    return lab.controller_public()


@router.post("/pressure", dependencies=[WriteAuth])
def post_pressure(body: PressureCommand, lab: LabDep) -> dict:
    """Open-loop setpoints, only while idle."""
    runner = _runner(lab)
    p = lab.check_pressures_kpa("pressure_kpa", body.pressure_kpa)
    _command(runner.set_open_loop, p)
    return {"pressure_kpa": body.pressure_kpa}


@router.post("/estop", dependencies=[WriteAuth])
def post_estop(lab: LabDep) -> dict:
    """Vent at once, from any state; ends a running trial as aborted."""
    if lab.runner is None:
        raise HTTPException(503, detail="the control loop is not running")
    lab.runner.estop("e-stop")
    return {"state": "estop"}


@router.post("/resume", dependencies=[WriteAuth])
def post_resume(lab: LabDep) -> dict:
    """Leave ``fault`` or ``estop``: re-arm the board at the safe pressure, state idle."""
    runner = _runner(lab)
    try:
        _command(runner.resume)
    except HTTPException:
        raise
    except Exception as exc:  # noqa: BLE001 - a board that will not arm
        raise HTTPException(409, detail=f"resume failed: {exc}") from exc
    return {"state": runner.state}


@router.get("/shape", dependencies=[ReadAuth])
def get_shape(lab: LabDep, p1_kpa: Annotated[float, Query()],
              p2_kpa: Annotated[float, Query()]) -> dict:
    """The model's static shape at two pressures (the target preview)."""
    for name, v in (("p1_kpa", p1_kpa), ("p2_kpa", p2_kpa)):
        if not math.isfinite(v):
            raise unprocessable(name, "must be a finite number")
    p = lab.check_pressures_kpa("p_kpa", [p1_kpa, p2_kpa])
    shape = lab.shape(p)
    return {
        "pressure_kpa": [p1_kpa, p2_kpa],
        "points_m": [[round(float(y), 5), round(float(z), 5)] for y, z in shape.points_m],
        "theta_markers_rad": [round(float(v), 6) for v in shape.theta_markers_rad],
        "tip_m": [round(float(v), 5) for v in shape.tip_m],
    }


def _camera_jpeg(lab: Lab, quality: int = 80) -> bytes | None:
    runner = lab.runner
    view = runner.latest_view if runner is not None else None
    if view is None:
        return None
    frame, estimate = view
    from core.vision.overlay import draw_overlay

    image = draw_overlay(frame.image, estimate)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return buf.tobytes() if ok else None


@router.get("/camera.jpg", dependencies=[ReadAuth])
def camera_jpg(lab: LabDep) -> Response:
    """The newest frame with the detections drawn (encoded on request, never by the loop)."""
    data = _camera_jpeg(lab)
    if data is None:
        raise HTTPException(404, detail="no camera frame (state_source truth, or none yet)")
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})


@router.get("/camera.mjpeg", dependencies=[ReadAuth])
def camera_mjpeg(lab: LabDep, fps: Annotated[float, Query(gt=0, le=30)] = 10.0
                 ) -> StreamingResponse:
    """An MJPEG stream of the annotated frames at ``fps`` (default 10)."""
    boundary = "softarmframe"

    def frames():
        period = 1.0 / fps
        last = None
        while lab.runner is not None and lab.runner.alive:
            view = lab.runner.latest_view
            if view is not None and view is not last:
                last = view
                data = _camera_jpeg(lab, 70)
                if data:
                    yield (f"--{boundary}\r\nContent-Type: image/jpeg\r\n"
                           f"Content-Length: {len(data)}\r\n\r\n").encode() + data + b"\r\n"
            time.sleep(period)

    return StreamingResponse(frames(), media_type=f"multipart/x-mixed-replace; boundary={boundary}")
