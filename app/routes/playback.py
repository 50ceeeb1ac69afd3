"""Playback of recorded trials: their camera frames (raw or with the detections redrawn), the
trial at one instant, and the viser scene showing that instant instead of the live arm."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query
from fastapi import Path as PathParam
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field

from app.deps import LabDep, ReadAuth, WriteAuth
from app.lab import Lab
from app.playback import TrialTimeline

router = APIRouter()

TrialId = Annotated[int, PathParam(ge=0, le=2**63 - 1, description="a trial's id")]
JPEG = {"image/jpeg": {"schema": {"type": "string", "format": "binary"}}}


class FramePublic(BaseModel):
    n: int
    t_s: float
    found: int
    valid: bool
    reason: str | None


class FramesPublic(BaseModel):
    trial_id: int
    duration_s: float
    frames: list[FramePublic]


class PlaybackRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    trial_id: int = Field(ge=0, le=2**63 - 1)
    t_s: float = Field(ge=0.0, le=1e6, allow_inf_nan=False)


class PlaybackInstant(BaseModel):
    """The trial at ``t_s``: the sample at or before it (``k``, ``sample_t_s``), the rod's
    joints in the rod frame (``points_m``, y and z down, m), the target's marker angles, and
    the camera frame taken then (``frame``: its number, for /frames/{n}.jpg)."""

    mode: str = "playback"
    trial_id: int | None = None
    t_s: float | None = None
    duration_s: float | None = None
    k: int | None = None
    sample_t_s: float | None = None
    error_norm: float | None = None
    theta_markers_rad: list[float] | None = None
    target_markers_rad: list[float] | None = None
    points_m: list[list[float]] | None = None
    command_kpa: list[float | None] | None = None
    measured_kpa: list[float | None] | None = None
    frame: int | None = None
    frame_t_s: float | None = None


def _timeline(lab: Lab, trial_id: int) -> TrialTimeline:
    tl = lab.playback.timeline(trial_id)
    if tl is None:
        raise HTTPException(404, detail=f"trial {trial_id} not found")
    return tl


@router.get("/api/trials/{trial_id}/frames", dependencies=[ReadAuth],
            response_model=FramesPublic, responses={404: {"description": "no such trial"}})
def list_frames(trial_id: TrialId, lab: LabDep) -> dict:
    """The trial's recorded camera frames (empty when none were: truth rig, frames off)."""
    tl = _timeline(lab, trial_id)
    return {"trial_id": trial_id, "duration_s": tl.duration_s,
            "frames": [{"n": f.n, "t_s": f.t_s, "found": f.found, "valid": f.valid,
                        "reason": f.reason} for f in tl.frames]}


@router.get("/api/trials/{trial_id}/frames/{n}.jpg", dependencies=[ReadAuth],
            response_class=Response,
            responses={200: {"content": JPEG, "description": "the frame as JPEG"},
                       404: {"description": "no such trial or frame"}})
def get_frame(trial_id: TrialId, n: Annotated[int, PathParam(ge=0, le=10**9)], lab: LabDep,
              overlay: Annotated[bool, Query(description="draw the detections made on this "
                                                         "frame")] = True) -> Response:
    from app.frames import overlay_jpeg

    tl = _timeline(lab, trial_id)
    if n >= len(tl.frames):
        raise HTTPException(404, detail=f"trial {trial_id} has no frame {n} "
                            f"({len(tl.frames)} recorded)")
    record, directory = tl.frames[n], tl.directory
    assert directory is not None  # frames were read from it
    try:
        data = overlay_jpeg(directory, record) if overlay \
            else (directory / record.file).read_bytes()
    except FileNotFoundError as exc:
        raise HTTPException(404, detail=f"frame {n} of trial {trial_id} is gone") from exc
    return Response(data, media_type="image/jpeg",
                    headers={"Cache-Control": "private, max-age=3600"})


@router.get("/api/trials/{trial_id}/at", dependencies=[ReadAuth],
            response_model=PlaybackInstant, responses={404: {"description": "no such trial"}})
def trial_at(trial_id: TrialId, lab: LabDep,
             t_s: Annotated[float, Query(ge=0.0, le=1e6, allow_inf_nan=False)] = 0.0) -> dict:
    """The trial at one instant (nothing changes on the server)."""
    return _timeline(lab, trial_id).instant(t_s, lab.statics.model.grid)


@router.put("/api/viz/playback", dependencies=[WriteAuth], response_model=PlaybackInstant,
            responses={404: {"description": "no such trial"}})
def show_playback(body: PlaybackRequest, lab: LabDep) -> dict:
    """viser shows this trial at this instant instead of the live arm, until DELETE, a trial
    starts, or five minutes pass without another instant."""
    if lab.runner is not None and lab.runner.running_trial_id is not None:
        raise HTTPException(409, detail="a trial is running; the 3D view shows it live")
    instant = _timeline(lab, body.trial_id).instant(body.t_s, lab.statics.model.grid)
    lab.playback.shown = instant
    if lab.viz is not None:
        lab.viz.show_playback(instant)
    return instant


@router.get("/api/viz/playback", dependencies=[ReadAuth], response_model=PlaybackInstant)
def shown_playback(lab: LabDep) -> dict:
    """What the 3D view shows: ``mode`` live, or the instant of a recorded trial."""
    shown = lab.playback.shown
    if lab.viz is not None and lab.viz._playback is None:
        shown = lab.playback.shown = None  # viser went back to live by itself
    return {"mode": "live"} if shown is None else shown


@router.delete("/api/viz/playback", dependencies=[WriteAuth], response_model=PlaybackInstant)
def end_playback(lab: LabDep) -> dict:
    lab.playback.shown = None
    if lab.viz is not None:
        lab.viz.show_playback(None)
    return {"mode": "live"}
