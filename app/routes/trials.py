"""Trials: start (one at a time), list, read, samples as JSON or CSV, stop, 3D replay."""

from __future__ import annotations

import json
import tempfile
from datetime import UTC, datetime
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse, Response
from sqlalchemy import func
from sqlmodel import Session, select

from app.db import Sample, Trial, dumps, iso
from app.deps import LabDep, ReadAuth, WriteAuth
from app.export_csv import samples_csv
from app.lab import Lab
from app.routes.control import _command, _runner
from app.runner import RunnerError, TrialSpec
from app.schemas import TrialCreate
from core.controller import QPController

router = APIRouter(prefix="/api/trials")

STATUSES = ("running", "converged", "timeout", "stopped", "aborted", "interrupted",
            "completed")  # completed: a calibration sweep (app/calibration.py)


def trial_public(row: Trial, samples_count: int, lab: Lab) -> dict:
    p = None
    if row.final_pressure1_pa is not None and row.final_pressure2_pa is not None:
        p = [round(row.final_pressure1_pa * 1e-3, 4), round(row.final_pressure2_pa * 1e-3, 4)]
    return {
        "id": row.id,
        "name": row.name,
        "status": row.status,
        "reason": row.reason,
        "started_at": iso(row.started_at),
        "ended_at": iso(row.ended_at),
        "time_to_converge_s": row.time_to_converge_s,
        "final_error": row.final_error,
        "final_pressure_kpa": p,
        "target": json.loads(row.target_json),
        "controller": json.loads(row.controller_json),
        "timeout_s": row.timeout_s,
        "samples_count": samples_count,
        "rig_config_id": row.rig_config_id,
        "replay": lab.replay_path(row.id).is_file(),
        "tags": json.loads(row.tags_json) if row.tags_json else [],
        "note": row.note,
        "rig_name": row.rig_name,
        "frames": bool(row.frames_dir),
    }


@router.post("", status_code=201, dependencies=[WriteAuth])
def create_trial(body: TrialCreate, lab: LabDep) -> dict:
    """Start a closed-loop trial; 409 while another runs or the loop is faulted."""
    runner = _runner(lab)
    with lab.trial_lock:
        if runner.running_trial_id is not None:
            raise HTTPException(409, detail=f"trial {runner.running_trial_id} is running")
        if runner.state != "idle":
            raise HTTPException(409, detail=f"the loop is in state {runner.state}; resume first")
        if body.target is not None:
            target, record = lab.resolve_target(body.target, field="target")
        elif runner.target is not None:
            target = runner.target
            record = lab.target_record or {
                "source": target.source,
                "theta_markers_rad": [float(v) for v in target.theta_markers_rad]}
        else:
            raise HTTPException(422, detail="target: no live target set; give one")
        config, hold = lab.merged_controller(body.controller)
        controller = QPController(lab.rig_params, config)
        timeout = body.timeout_s or lab.settings.default_timeout_s
        row = Trial(name=body.name, status="running", timeout_s=timeout, hold_s=hold,
                    target_json=dumps(record),
                    controller_json=dumps(lab.controller_public(config, hold)),
                    rig_config_id=lab.rig_config_id, rig_name=lab.rig_params.name,
                    tags_json=dumps(body.tags or []), note=body.note)
        with Session(lab.engine) as session:
            session.add(row)
            session.commit()
            session.refresh(row)
            trial_id = row.id
        spec = TrialSpec(trial_id, body.name, target, controller, timeout, hold)
        try:
            runner.start_trial(spec)
        except (RunnerError, TimeoutError) as exc:
            with Session(lab.engine) as session:
                stale = session.get(Trial, trial_id)
                if stale is not None:
                    session.delete(stale)
                    session.commit()
            code = 409 if isinstance(exc, RunnerError) else 503
            raise HTTPException(code, detail=str(exc) or "the loop did not answer") from exc
    return {"id": trial_id, "status": "running"}


@router.get("", dependencies=[ReadAuth])
def list_trials(
    lab: LabDep,
    status: Annotated[Literal[STATUSES] | None, Query()] = None,  # type: ignore[valid-type]
    since: Annotated[datetime | None, Query()] = None,
    name: Annotated[str | None, Query(max_length=200)] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> list[dict]:
    """Newest first. ``since`` is an ISO time (trials started at or after it)."""
    counts = (select(Sample.trial_id, func.count(Sample.id).label("n"))
              .group_by(Sample.trial_id).subquery())
    q = select(Trial, func.coalesce(counts.c.n, 0)).outerjoin(counts,
                                                              counts.c.trial_id == Trial.id)
    if status is not None:
        q = q.where(Trial.status == status)
    if since is not None:
        if since.utcoffset() is None:
            since = since.replace(tzinfo=UTC)
        q = q.where(Trial.started_at >= since)
    if name is not None:
        q = q.where(Trial.name == name)
    q = q.order_by(Trial.id.desc()).offset(offset).limit(limit)
    with Session(lab.engine) as session:
        return [trial_public(row, int(n), lab) for row, n in session.exec(q).all()]


def _get_trial(lab: Lab, trial_id: int) -> tuple[Trial, int]:
    with Session(lab.engine) as session:
        row = session.get(Trial, trial_id)
        if row is None:
            raise HTTPException(404, detail=f"trial {trial_id} not found")
        if row.status == "running" and lab.runner is not None \
                and lab.runner.running_trial_id != trial_id and lab.recorder is not None:
            # It ended in the loop; its end is queued behind samples at the writer.
            lab.recorder.flush(2.0)
            session.refresh(row)
        n = session.exec(select(func.count(Sample.id)).where(Sample.trial_id == trial_id)).one()
        session.expunge(row)
        return row, int(n)


@router.get("/{trial_id}", dependencies=[ReadAuth])
def get_trial(trial_id: int, lab: LabDep) -> dict:
    row, n = _get_trial(lab, trial_id)
    return trial_public(row, n, lab)


@router.get("/{trial_id}/samples", dependencies=[ReadAuth])
def get_samples(trial_id: int, lab: LabDep,
                format: Annotated[Literal["json", "csv"], Query()] = "json") -> Response:
    """The trial's time series, one row per loop period (pressures in kPa)."""
    row, _n = _get_trial(lab, trial_id)
    with Session(lab.engine) as session:
        samples = session.exec(select(Sample).where(Sample.trial_id == trial_id)
                               .order_by(Sample.k)).all()

    def kpa(v):
        return None if v is None else round(v * 1e-3, 4)

    if format == "csv":
        text = samples_csv(trial_public(row, len(samples), lab), samples, lab.n_markers)
        return Response(text, media_type="text/csv", headers={
            "Content-Disposition": f'attachment; filename="trial_{trial_id}.csv"'})
    out = [{"k": s.k, "t_s": s.t_s, "error_norm": s.error_norm,
            "command_kpa": [kpa(s.command1_pa), kpa(s.command2_pa)],
            "measured_kpa": [kpa(s.measured1_pa), kpa(s.measured2_pa)],
            "residual": s.residual, "markers_found": s.markers_found,
            "theta_markers_rad": json.loads(s.theta_markers_json)
            if s.theta_markers_json else None} for s in samples]
    return Response(json.dumps({"trial_id": trial_id, "samples": out}),
                    media_type="application/json")


@router.post("/{trial_id}/stop", dependencies=[WriteAuth])
def stop_trial(trial_id: int, lab: LabDep) -> dict:
    runner = _runner(lab)
    _get_trial(lab, trial_id)
    stopped = _command(runner.stop_trial, trial_id)
    if not stopped:
        raise HTTPException(409, detail=f"trial {trial_id} is not running")
    if lab.recorder is not None:
        lab.recorder.flush(2.0)
    row, n = _get_trial(lab, trial_id)
    return trial_public(row, n, lab)


@router.get("/{trial_id}/replay", dependencies=[ReadAuth])
def get_replay(trial_id: int, lab: LabDep) -> FileResponse:
    """The trial's 3D replay (viser scene recording), playable in viser's client."""
    _get_trial(lab, trial_id)
    path = lab.replay_path(trial_id)
    if not path.is_file():
        raise HTTPException(404, detail=f"trial {trial_id} has no replay (viser off, or running)")
    return FileResponse(path, media_type="application/octet-stream",
                        filename=f"trial_{trial_id}.viser")


@router.get("/{trial_id}/export.mcap", dependencies=[ReadAuth],
            response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}},
                             "description": "the trial as MCAP (Foxglove schemas)"},
                       404: {"description": "no such trial"}})
def export_mcap(trial_id: int, lab: LabDep) -> Response:
    """The trial as an MCAP file for Foxglove: camera frames, detections, the rod and target
    as a 3D scene, and the scalar signals (app/export_mcap.py lists the channels)."""
    from app.export_mcap import TrialExport, write_trial_mcap
    from app.frames import read_index

    row, _n = _get_trial(lab, trial_id)
    with Session(lab.engine) as session:
        samples = session.exec(select(Sample).where(Sample.trial_id == trial_id)
                               .order_by(Sample.k)).all()
    if lab.frames is not None and row.status == "running":
        lab.frames.flush(2.0)
    frames_dir = lab.frames_path(row.frames_dir)
    data = TrialExport(trial=trial_public(row, len(samples), lab), started_at=row.started_at,
                       samples=samples, grid=lab.statics.model.grid,
                       frames=read_index(frames_dir) if frames_dir else [],
                       frames_dir=frames_dir)
    with tempfile.SpooledTemporaryFile(max_size=32 << 20) as tmp:
        write_trial_mcap(tmp, data)  # type: ignore[arg-type]
        tmp.seek(0)
        body = tmp.read()
    return Response(body, media_type="application/octet-stream", headers={
        "Content-Disposition": f'attachment; filename="trial_{trial_id}.mcap"'})
