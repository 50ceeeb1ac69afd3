"""Playback of recorded trials: their camera frames (raw or with the detections redrawn), the
trial at one instant, the viser scene showing that instant instead of the live arm; and the
stored rig configurations trials ran with."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi import Path as PathParam
from fastapi.responses import Response

from app.server.api.deps import LabDep, ReadAuth, WriteAuth
from app.server.api.errors import Conflict, NotFound
from app.server.api.routes.common import errors
from app.server.api.schemas import (
    ID_MAX,
    FramesPublic,
    PlaybackInstant,
    PlaybackRequest,
    RigConfigPublic,
    StrictNumber,
)
from app.server.lab import Lab
from app.server.records.playback import TrialTimeline
from app.server.services import service

router = APIRouter()

TrialId = Annotated[int, PathParam(ge=0, description="a trial's id")]
JPEG = {"image/jpeg": {"schema": {"type": "string", "format": "binary"}}}


def _timeline(lab: Lab, trial_id: int) -> TrialTimeline:
    tl = lab.playback.timeline(trial_id) if 0 <= trial_id <= ID_MAX else None
    if tl is None:
        raise NotFound(f"trial {trial_id} not found")
    return tl


@router.get("/api/trials/{trial_id:int}/frames", dependencies=[ReadAuth],
            response_model=FramesPublic, responses=errors(401, 403, 404, 422))
def list_frames(trial_id: TrialId, lab: LabDep) -> dict:
    """The trial's recorded camera frames (none on the truth state source or with frames
    off); ``t_s`` on the trial's loop clock, as the samples'."""
    tl = _timeline(lab, trial_id)
    return {"trial_id": trial_id, "duration_s": tl.duration_s,
            "frames": [{"n": f.n, "t_s": f.t_s, "found": f.found, "valid": f.valid,
                        "reason": f.reason} for f in tl.frames]}


@router.get("/api/trials/{trial_id:int}/frames/{n:int}.jpg", dependencies=[ReadAuth],
            response_class=Response,
            responses={200: {"content": JPEG, "description": "the frame as JPEG"},
                       **errors(401, 403, 404, 422)})
def get_frame(trial_id: TrialId, n: Annotated[int, PathParam(ge=0, description="the frame's "
                                                                 "number")], lab: LabDep,
              overlay: Annotated[bool, Query(description="draw the detections made on this "
                                                         "frame")] = True) -> Response:
    from app.server.records.frames import overlay_jpeg

    tl = _timeline(lab, trial_id)
    if n >= len(tl.frames):
        raise NotFound(f"trial {trial_id} has no frame {n} ({len(tl.frames)} recorded)")
    record, directory = tl.frames[n], tl.directory
    if directory is None:
        raise NotFound(f"trial {trial_id} has no frames directory")
    try:
        data = overlay_jpeg(directory, record) if overlay \
            else (directory / record.file).read_bytes()
    except FileNotFoundError as exc:
        raise NotFound(f"frame {n} of trial {trial_id} is gone") from exc
    return Response(data, media_type="image/jpeg",
                    headers={"Cache-Control": "private, max-age=3600"})


@router.get("/api/trials/{trial_id:int}/at", dependencies=[ReadAuth],
            response_model=PlaybackInstant, responses=errors(401, 403, 404, 422))
def trial_at(trial_id: TrialId, lab: LabDep,
             t_s: Annotated[float, Query(ge=0.0, le=1e6, allow_inf_nan=False,
                                         description="s from the trial's start"),
                           StrictNumber] = 0.0
             ) -> dict:
    """The trial at one instant (nothing changes on the server)."""
    return _timeline(lab, trial_id).instant(t_s, lab.statics.model.grid)


@router.put("/api/viz/playback", dependencies=[WriteAuth], response_model=PlaybackInstant,
            responses=errors(401, 403, 404, 409, 422))
def show_playback(body: PlaybackRequest, lab: LabDep) -> dict:
    """viser shows this trial at this instant instead of the live arm, until DELETE, a trial
    starts, or five minutes pass without another instant; 409 while a trial runs."""
    if lab.runner is not None and lab.runner.running_trial_id is not None:
        raise Conflict("a trial is running; the 3D view shows it live")
    instant = _timeline(lab, body.trial_id).instant(body.t_s, lab.statics.model.grid)
    lab.playback.shown = instant
    if lab.viz is not None:
        lab.viz.show_playback(instant)
    return instant


@router.get("/api/viz/playback", dependencies=[ReadAuth], response_model=PlaybackInstant,
            responses=errors(401, 403))
def shown_playback(lab: LabDep) -> dict:
    """What the 3D view shows: ``mode`` live, or the instant of a recorded trial."""
    shown = lab.playback.shown
    if shown is not None and lab.viz is not None and not lab.viz.showing_playback:
        shown = lab.playback.shown = None  # viser went back to live by itself
    return {"mode": "live"} if shown is None else shown


@router.delete("/api/viz/playback", dependencies=[WriteAuth], response_model=PlaybackInstant,
               responses=errors(401, 403))
def end_playback(lab: LabDep) -> dict:
    """The 3D view back to the live arm."""
    lab.playback.shown = None
    if lab.viz is not None:
        lab.viz.show_playback(None)
    return {"mode": "live"}


@router.get("/api/rig-configs/{rig_config_id:int}", dependencies=[ReadAuth],
            response_model=RigConfigPublic, responses=errors(401, 403, 404, 422))
def get_rig_config(rig_config_id: Annotated[int, PathParam(ge=0)], lab: LabDep) -> dict:
    """A rig's full parameter set as stored when a trial ran with it (trials'
    ``rig_config_id``)."""
    return service.rig_config_public(lab, rig_config_id)
