"""Trials: start (one at a time), list (search, filter, group), read, change the metadata,
diff two, delete, samples as JSON or CSV, MCAP, stop, 3D replay.

The work is app/server/services/service.py's; these routes translate HTTP to it and back."""

from __future__ import annotations

import json
from datetime import datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query
from fastapi.responses import FileResponse, Response, StreamingResponse

from app.server.api.deps import LabDep, ReadAuth, WriteAuth
from app.server.api.errors import NotFound
from app.server.api.routes.common import errors
from app.server.api.schemas import (
    ID_MAX,
    IsoTime,
    SamplesPublic,
    StrictInteger,
    TrialCreate,
    TrialCreated,
    TrialDiff,
    TrialGroup,
    TrialPublic,
    TrialUpdate,
)
from app.server.records.export_csv import samples_csv
from app.server.records.three_d import sample_fields
from app.server.services import service

router = APIRouter(prefix="/api/trials")

STATUSES = ("running", "converged", "timeout", "stopped", "aborted", "interrupted",
            "completed")  # completed: a calibration sweep or a tracking trial that ran its course

# Ids beyond the database's integer range are unknown ids (404), not a server error.
TrialId = Annotated[int, Path(ge=0, description="a trial's id")]


@router.post("", status_code=201, dependencies=[WriteAuth], response_model=TrialCreated,
             responses=errors(401, 403, 404, 409, 422, 503))
def create_trial(body: TrialCreate, lab: LabDep) -> dict:
    """Start a closed-loop trial; 409 while another runs or the loop is faulted. The answer
    carries the target's realizability residual and a warning when the target is out of the
    model's reach (the trial runs all the same)."""
    return service.start_trial_checked(lab, body)


StatusQ = Annotated[Literal[STATUSES] | None, Query(  # type: ignore[valid-type]
    description="completed: a calibration sweep that finished, or a tracking trial that "
    "ran its trajectory's duration")]
SinceQ = Annotated[datetime | None,
                   Query(description="ISO time: trials started at or after it"), IsoTime]
NameQ = Annotated[str | None, Query(max_length=200, description="the exact name")]
TextQ = Annotated[str | None, Query(max_length=200, description="a case-insensitive "
                                    "substring of the name, a tag or the note")]
TagQ = Annotated[str | None, Query(max_length=50, description="carries exactly this tag")]
RigQ = Annotated[str | None, Query(min_length=1, max_length=200,
                                   description="one rig's trials (a shared database)")]
KindQ = Annotated[Literal["trial", "tracking", "calibration"] | None, Query(
    description="closed-loop trials (posture and tracking), tracking trials only (a moving "
    "target), or calibration sweeps")]


@router.get("", dependencies=[ReadAuth], response_model=list[TrialPublic],
            responses=errors(401, 403, 422))
def list_trials(
    lab: LabDep,
    status: StatusQ = None,
    since: SinceQ = None,
    name: NameQ = None,
    q: TextQ = None,
    tag: TagQ = None,
    kind: KindQ = None,
    rig: RigQ = None,
    limit: Annotated[int, Query(ge=1, le=1000), StrictInteger] = 100,
    offset: Annotated[int, Query(ge=0, le=ID_MAX), StrictInteger] = 0,
) -> list[dict]:
    """Newest first."""
    return service.list_trials(lab, status, since, name, limit, offset, rig, text=q, tag=tag,
                               kind=kind)


@router.get("/groups", dependencies=[ReadAuth], response_model=list[TrialGroup],
            responses=errors(401, 403, 422))
def group_trials(
    lab: LabDep,
    by: Annotated[Literal["target", "tag"], Query(description="one group per distinct "
                                                  "target, or per tag")] = "target",
    status: StatusQ = None, since: SinceQ = None, name: NameQ = None, q: TextQ = None,
    tag: TagQ = None, kind: KindQ = None, rig: RigQ = None,
) -> list[dict]:
    """The trials the same filters as GET /api/trials select, grouped; biggest group first."""
    return service.group_trials(lab, by, status=status, since=since, name=name, text=q,
                                tag=tag, kind=kind, rig=rig)


@router.get("/diff", dependencies=[ReadAuth], response_model=TrialDiff,
            responses=errors(401, 403, 404, 422))
def diff_trials(lab: LabDep,
                a: Annotated[int, Query(ge=0, le=ID_MAX, description="a trial's id"),
                             StrictInteger],
                b: Annotated[int, Query(ge=0, le=ID_MAX, description="another trial's id"),
                             StrictInteger]
                ) -> dict:
    """Two trials' settings side by side (target, controller, rig parameters), one row per
    setting, ``same`` false where they differ."""
    return service.diff_trials(lab, a, b)


@router.get("/{trial_id:int}", dependencies=[ReadAuth], response_model=TrialPublic,
            responses=errors(401, 403, 404, 422))
def get_trial(trial_id: TrialId, lab: LabDep) -> dict:
    row, n = service.get_trial(lab, trial_id)
    return service.trial_public(lab, row, n)


@router.patch("/{trial_id:int}", dependencies=[WriteAuth], response_model=TrialPublic,
              responses=errors(401, 403, 404, 422))
def update_trial(trial_id: TrialId, body: TrialUpdate, lab: LabDep) -> dict:
    """Change a trial's name, tags or note (running or not)."""
    return service.update_trial(lab, trial_id, body)


@router.delete("/{trial_id:int}", status_code=204, dependencies=[WriteAuth],
               response_class=Response, responses=errors(401, 403, 404, 409, 422))
def delete_trial(trial_id: TrialId, lab: LabDep) -> Response:
    """Delete the trial with its samples, its camera frames and its replay; 409 while it
    runs."""
    service.delete_trial(lab, trial_id)
    return Response(status_code=204)


CSV = {"text/csv": {"schema": {"type": "string"}}}


@router.get("/{trial_id:int}/samples", dependencies=[ReadAuth], response_model=SamplesPublic,
            responses={200: {"content": CSV, "description": "json (the model) or csv "
                             "(format=csv: app/server/records/export_csv.py; "
                             "# lines carry the record)"},
                       **errors(401, 403, 404, 422)})
def get_samples(trial_id: TrialId, lab: LabDep,
                format: Annotated[Literal["json", "csv"], Query()] = "json") -> Response:
    """The trial's time series, one row per loop period (pressures in kPa)."""
    row, _n = service.get_trial(lab, trial_id)
    samples = service.samples_of(lab, trial_id)
    if format == "csv":
        record = service.trial_public(lab, row, len(samples)).model_dump()
        if row.rig_config_id is not None:
            # The rig parameters it ran with: a CSV read on its own names its rig in full.
            record["rig"] = service.rig_config_public(lab, row.rig_config_id)["params"]
        text = samples_csv(record, samples, lab.n_markers,
                           service.trial_muscles(lab, row, samples))
        return Response(text, media_type="text/csv", headers={
            "Content-Disposition": f'attachment; filename="trial_{trial_id}.csv"'})
    target = service.trial_public(lab, row, len(samples)).target.get("theta_markers_rad")
    # A 3D sample's markers (issue 38) beside its planar fields; a planar one's unchanged.
    out = [{**service.sample_public(s, target), **sample_fields(s)} for s in samples]
    return Response(json.dumps({"trial_id": trial_id, "samples": out}),
                    media_type="application/json")


@router.post("/{trial_id:int}/stop", dependencies=[WriteAuth], response_model=TrialPublic,
             responses=errors(401, 403, 404, 409, 422, 503))
def stop_trial(trial_id: TrialId, lab: LabDep) -> dict:
    return service.stop_trial(lab, trial_id)


REPLAY = {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}


@router.get("/{trial_id:int}/replay", dependencies=[ReadAuth], response_class=FileResponse,
            responses={200: {"content": REPLAY, "description": "the .viser scene recording"},
                       **errors(401, 403, 404, 422)})
def get_replay(trial_id: TrialId, lab: LabDep) -> FileResponse:
    """The trial's 3D replay (viser scene recording), playable in viser's client."""
    service.get_trial(lab, trial_id)
    path = lab.replay_path(trial_id)
    if not path.is_file():
        raise NotFound(f"trial {trial_id} has no replay (viser or viser_replays off, or "
                       "running)")
    return FileResponse(path, media_type="application/octet-stream",
                        filename=f"trial_{trial_id}.viser")


MCAP = {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}


@router.get("/{trial_id:int}/export.mcap", dependencies=[ReadAuth], response_class=Response,
            responses={200: {"content": MCAP,
                             "description": "the trial as MCAP (Foxglove schemas)"},
                       **errors(401, 403, 404, 422)})
def export_mcap(trial_id: TrialId, lab: LabDep) -> Response:
    """The trial as an MCAP file for Foxglove: camera frames, detections, the rod and target
    as a 3D scene, and the scalar signals (app/server/records/export_mcap.py lists the channels)."""
    from app.server.records.export_mcap import TrialExport, stream_trial_mcap
    from app.server.records.frames import read_index

    row, _n = service.get_trial(lab, trial_id)
    samples = service.samples_of(lab, trial_id)
    if lab.frames is not None and row.status == "running":
        lab.frames.flush(2.0)
    frames_dir = lab.frames_path(row.frames_dir)
    data = TrialExport(trial=service.trial_public(lab, row, len(samples)).model_dump(),
                       started_at=row.started_at, samples=samples, grid=lab.statics.model.grid,
                       frames=read_index(frames_dir) if frames_dir else [],
                       frames_dir=frames_dir)
    # Streamed as it is written (issue 36): the first bytes leave at once, the whole file is
    # never held, and a client that goes away stops the writer.
    return StreamingResponse(stream_trial_mcap(data), media_type="application/octet-stream",
                             headers={"Content-Disposition":
                                      f'attachment; filename="trial_{trial_id}.mcap"'})
