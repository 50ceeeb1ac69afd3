"""Calibrations: run a sweep on the rig as a special trial, read its fit, apply it
(app/calibration.py)."""

from __future__ import annotations

import dataclasses

from fastapi import APIRouter, HTTPException
from sqlmodel import Session

from app.calibration import CALIBRATION_SOURCE
from app.db import Trial, dumps, iso
from app.deps import LabDep, ReadAuth, WriteAuth
from app.lab import Lab, unprocessable
from app.routes.control import _runner
from app.runner import RunnerError, TrialSpec
from app.schemas import CalibrationCreate
from core.calibration import CalibrationSpec, default_sweep_pressures

router = APIRouter(prefix="/api/calibrations")

CALIBRATION_NAME = "calibration"


def _spec(body: CalibrationCreate) -> CalibrationSpec:
    updates = {k: v for k, v in body.model_dump(exclude_none=True).items()
               if k in ("settle_timeout_s", "settle_window_s", "settle_tolerance_rad",
                        "average_frames")}
    if body.free is not None:
        updates["free"] = tuple(body.free)
    try:
        return dataclasses.replace(CalibrationSpec(), **updates)
    except ValueError as exc:  # e.g. a settle window shorter than two frames
        raise unprocessable("body", str(exc)) from exc


def _delete_row(lab: Lab, trial_id: int) -> None:
    with Session(lab.engine) as session:
        stale = session.get(Trial, trial_id)
        if stale is not None:
            session.delete(stale)
            session.commit()


@router.post("", status_code=201, dependencies=[WriteAuth])
def create_calibration(body: CalibrationCreate, lab: LabDep) -> dict:
    """Start a sweep; 409 while a trial runs or the loop is not idle."""
    runner = _runner(lab)
    spec = _spec(body)
    if body.pressures_kpa is not None:
        points = [lab.check_pressures_kpa(f"pressures_kpa[{i}]", list(p))
                  for i, p in enumerate(body.pressures_kpa)]
    else:
        cap = lab.max_pressure_kpa * 1e3
        points = [p for p in default_sweep_pressures(lab.rig_params.max_pressures_pa)
                  if max(p) <= cap]
    # A sweep point lasts at most the settle timeout plus the frames averaged: the trial's
    # recorded timeout is that bound (the sweep enforces it per point).
    timeout = len(points) * (spec.settle_timeout_s + spec.average_frames * runner.dt + 1.0)
    with lab.trial_lock:
        if runner.running_trial_id is not None:
            raise HTTPException(409, detail=f"trial {runner.running_trial_id} is running")
        if runner.state != "idle":
            raise HTTPException(409, detail=f"the loop is in state {runner.state}; resume first")
        record = {"source": CALIBRATION_SOURCE,
                  "pressure_kpa": [[p[0] / 1e3, p[1] / 1e3] for p in points]}
        settings = {"calibration": {**dataclasses.asdict(spec), "free": list(spec.free)}}
        row = Trial(name=CALIBRATION_NAME, status="running", timeout_s=timeout, hold_s=0.0,
                    target_json=dumps(record), controller_json=dumps(settings),
                    rig_config_id=lab.rig_config_id)
        with Session(lab.engine) as session:
            session.add(row)
            session.commit()
            session.refresh(row)
            trial_id = row.id
        stepper = lab.calibrations.stepper(trial_id, points, spec, spec.free)
        tspec = TrialSpec(trial_id, CALIBRATION_NAME, None, runner.controller, timeout, 0.0,
                          sweep=stepper)
        try:
            runner.start_trial(tspec)
        except (RunnerError, TimeoutError) as exc:
            lab.calibrations.forget(trial_id)
            _delete_row(lab, trial_id)
            code = 409 if isinstance(exc, RunnerError) else 503
            raise HTTPException(code, detail=str(exc) or "the loop did not answer") from exc
    return {"id": trial_id, "status": "running", "total": len(points)}


def _public(lab: Lab, trial_id: int) -> dict:
    from app.routes.trials import _get_trial

    row, n = _get_trial(lab, trial_id)
    rec = lab.calibrations.record(trial_id)
    if rec is None or row.name != CALIBRATION_NAME:
        raise HTTPException(404, detail=f"calibration {trial_id} not found")
    return {**rec, "status": row.status, "trial_reason": row.reason,
            "samples_count": n, "started_at": iso(row.started_at)}


@router.get("/{trial_id}", dependencies=[ReadAuth])
def get_calibration(trial_id: int, lab: LabDep) -> dict:
    """The sweep's state and, once fitted, the fit."""
    return _public(lab, trial_id)


@router.post("/{trial_id}/apply", dependencies=[WriteAuth])
def apply_calibration(trial_id: int, lab: LabDep) -> dict:
    """Swap the controller's model for the calibrated rig; 409 while a trial runs or without a
    fit."""
    runner = _runner(lab)
    rec = _public(lab, trial_id)
    if rec["fit_status"] != "done":
        raise HTTPException(409, detail=f"calibration {trial_id} has no fit to apply "
                            f"({rec['fit_status']}{': ' + rec['reason'] if rec['reason'] else ''})")
    rig = lab.calibrations.calibrated_rig(trial_id)
    if rig is None:
        raise HTTPException(409, detail=f"calibration {trial_id} has no fit to apply")
    with lab.trial_lock:
        if runner.running_trial_id is not None:
            raise HTTPException(409, detail=f"trial {runner.running_trial_id} is running; apply "
                                "a calibration between trials")
        try:
            lab.apply_rig(rig)
        except RunnerError as exc:
            raise HTTPException(409, detail=str(exc)) from exc
        except TimeoutError as exc:
            raise HTTPException(503, detail="the control loop did not answer in time") from exc
    lab.calibrations.mark_applied(trial_id)
    return {"id": trial_id, "applied": True, "rig_config_id": lab.rig_config_id,
            "parameters": {p["name"]: p["fitted"] for p in rec["fit"]["parameters"]}}
