"""Calibrations: run a sweep on the rig as a special trial, read its fit, apply it
(app/server/services/calibration_job.py; started by app/server/services/service.py like any
trial)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from app.server.api.deps import LabDep, ReadAuth, WriteAuth
from app.server.api.routes.common import errors
from app.server.api.schemas import (
    CalibrationApplied,
    CalibrationCreate,
    CalibrationCreated,
    CalibrationPublic,
)
from app.server.services import service

router = APIRouter(prefix="/api/calibrations")

CALIBRATION_NAME = service.CALIBRATION_NAME
CalibrationId = Annotated[int, Path(ge=0, description="the calibration's trial id")]


@router.post("", status_code=201, dependencies=[WriteAuth], response_model=CalibrationCreated,
             responses=errors(401, 403, 409, 422, 503))
def create_calibration(body: CalibrationCreate, lab: LabDep) -> dict:
    """Start a sweep; 409 while a trial runs or the loop is not idle."""
    trial_id, total = service.start_calibration(lab, body)
    return {"id": trial_id, "status": "running", "total": total}


@router.get("/{trial_id:int}", dependencies=[ReadAuth], response_model=CalibrationPublic,
            responses=errors(401, 403, 404, 422))
def get_calibration(trial_id: CalibrationId, lab: LabDep) -> dict:
    """The sweep's state and, once fitted, the fit."""
    return service.calibration_public(lab, trial_id)


@router.post("/{trial_id:int}/apply", dependencies=[WriteAuth], response_model=CalibrationApplied,
             responses=errors(401, 403, 404, 409, 422, 503))
def apply_calibration(trial_id: CalibrationId, lab: LabDep) -> dict:
    """Swap the controller's model for the calibrated rig; 409 while a trial runs or without a
    fit."""
    return service.apply_calibration(lab, trial_id)
