"""Calibration on the running rig (issue 8): ``POST /api/calibrations`` runs a sweep as a special
trial, a worker fits it, ``apply`` swaps the controller's model.

The sweep runs inside the loop thread, one period at a time, like a trial: it is
core.procedure.SweepProcedure, the same object ``softarm calibrate`` drives through
core.calibration.run_sweep, so both settle by one rule. The loop's own safety rules hold
unchanged: a board fault, camera silence, invalid estimates beyond the grace or an e-stop vent
the board and end the trial ``aborted`` with the reason. The fit (seconds of statics solves)
never runs on the loop thread or the event loop: the trial-end listener hands the data to a
worker thread.

Records: the trial row (name ``calibration``, target ``{"source": "calibration", ...}``; the
trials table has no kind column and needs none) and, once fitted, one JSON file per calibration
under ``<data dir>/calibrations/`` (like the replays), so a result survives a restart.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np

from app.server.resources import make_private_dir
from core.calibration import (
    PARAMETER_UNITS,
    CalibrationRefused,
    CalibrationSpec,
    SweepData,
    calibrated_sim_rig,
    fit,
)
from core.estimation import StateEstimate
from core.procedure import SweepProcedure
from core.statics import StaticsSolver

__all__ = ["CalibrationService", "CALIBRATION_SOURCE"]

log = logging.getLogger("softarm.calibration")

CALIBRATION_SOURCE = "calibration"


def _r(v: float, nd: int = 9) -> float | None:
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


class RodPoints:
    """A sweep's ``points_of``: an estimate's marker centres in the rod frame (m, 2), or None
    unless every marker was seen in order. An object, not a closure: the sweep's procedure
    travels to the loop process (app/server/supervision/loop_client.py)."""

    def __init__(self, pixel_map: Any, n_markers: int) -> None:
        self.pixel_map = pixel_map
        self.n_markers = int(n_markers)

    def __call__(self, est: StateEstimate) -> np.ndarray | None:
        obs = est.markers
        if [o.index for o in obs] != list(range(self.n_markers)):
            return None
        return self.pixel_map.to_rod(np.array([[o.x_px, o.y_px] for o in obs]))


class CalibrationService:
    """The lab's calibrations: start one (a sweep trial), fit when it ends, apply a fit."""

    def __init__(self, lab: Any) -> None:
        self.lab = lab
        self._lock = threading.Lock()
        self._records: dict[int, dict[str, Any]] = {}
        self._results: dict[int, Any] = {}  # id -> CalibrationResult (this process only)
        self._steppers: dict[int, SweepProcedure] = {}
        self._workers: list[threading.Thread] = []

    @property
    def directory(self) -> Path:
        return self.lab.settings.data_dir / "calibrations"

    def attach(self, runner: Any) -> None:
        runner.trial_end_listeners.append(self._on_trial_end)

    # -- start (route thread) ----------------------------------------------------------------
    def stepper(self, trial_id: int, points_pa: list[tuple[float, float]],
                spec: CalibrationSpec, free: tuple[str, ...]) -> SweepProcedure:
        runner = self.lab.runner
        hub = self.lab.hub

        def progress(done: int, total: int) -> None:  # loop thread: publish never blocks
            rec = self._records.get(trial_id)
            if rec is not None:
                rec["progress"] = {"done": done, "total": total}
            hub.publish_event("calibration_progress", trial_id, None, done=done, total=total)

        points_of = None
        if runner.state_source == "vision" and runner.estimator is not None:
            points_of = RodPoints(runner.estimator.pixel_map,
                                  len(self.lab.rig_params.grid.marker_s_m))

        st = SweepProcedure(points_pa, spec, runner.dt, progress, points_of)
        with self._lock:
            self._steppers[trial_id] = st
            self._records[trial_id] = {
                "id": trial_id, "fit_status": "sweeping", "reason": None,
                "progress": {"done": 0, "total": len(points_pa)},
                "pressures_kpa": [[v / 1e3 for v in p] for p in points_pa],
                "free": list(free), "spec": dataclasses.asdict(spec), "fit": None,
                "applied": False}
        return st

    def forget(self, trial_id: int) -> None:
        with self._lock:
            self._steppers.pop(trial_id, None)
            self._records.pop(trial_id, None)

    # -- the sweep's end (loop thread) -------------------------------------------------------
    def _on_trial_end(self, trial_id: int, status: str) -> None:
        with self._lock:
            st = self._steppers.pop(trial_id, None)
            rec = self._records.get(trial_id)
        if st is None or rec is None:
            return  # an ordinary trial
        if status != "completed":
            reason = self._trial_reason(trial_id) or status
            rec.update(fit_status="aborted", reason=reason)
            self._save(trial_id)
            self.lab.hub.publish_event("calibration_refused", trial_id,
                                       f"sweep {status}: {reason}")
            return
        rec["fit_status"] = "fitting"
        # The fit takes seconds: never on the loop thread.
        w = threading.Thread(target=self._fit, args=(trial_id, st.data()), daemon=True,
                             name=f"softarm-calibration-{trial_id}")
        self._workers.append(w)
        w.start()

    def _trial_reason(self, trial_id: int) -> str | None:
        # Called from the runner's _end_trial, which has just set it (the row is written
        # later, by the recorder).
        runner = self.lab.runner
        return None if runner is None else runner.last_end_reason

    # -- the fit (worker thread) -------------------------------------------------------------
    def _fit(self, trial_id: int, data: SweepData) -> None:
        rec = self._records[trial_id]
        rig = self.lab.rig_params
        try:
            result = fit(rig, data, tuple(rec["free"]))
        except (CalibrationRefused, ValueError) as exc:
            rec.update(fit_status="refused", reason=str(exc))
            self._save(trial_id)
            self.lab.hub.publish_event("calibration_refused", trial_id, str(exc))
            return
        except Exception as exc:  # noqa: BLE001 - a bug in the fit must still be reported
            log.exception("calibration fit failed")
            rec.update(fit_status="refused", reason=f"fit failed: {type(exc).__name__}: {exc}")
            self._save(trial_id)
            self.lab.hub.publish_event("calibration_refused", trial_id, rec["reason"])
            return
        rec.update(fit_status="done", fit=self._fit_public(rig, data, result))
        self._results[trial_id] = (rig, result)
        self._save(trial_id)
        self.lab.hub.publish_event("calibration_done", trial_id, None,
                                   summary=self.summary(rec["fit"]))

    @staticmethod
    def summary(fit_public: dict[str, Any]) -> dict[str, Any]:
        return {"rms_rad": fit_public["rms_rad"], "nominal_rms_rad": fit_public["nominal_rms_rad"],
                "parameters": {p["name"]: p["fitted"] for p in fit_public["parameters"]}}

    @staticmethod
    def _fit_public(rig: Any, data: SweepData, result: Any) -> dict[str, Any]:
        # Marker angles modelled by the fitted and the uncalibrated model at each pressure
        # pair, for the measured-vs-modelled plot (the fit itself may have used the chords).
        roll = result.values.get("camera_roll", 0.0)
        fitted = StaticsSolver(result.rig)
        nominal = StaticsSolver(rig)
        points = []
        model_all = []
        for j, p in enumerate(data.pressures_pa):
            model = fitted.solve(p).theta_markers_rad + roll
            model_all.append(model)
            points.append({
                "pressure_kpa": [_r(v / 1e3, 4) for v in p],
                "measured_rad": [_r(v, 6) for v in data.theta_markers_rad[j]],
                "model_rad": [_r(v, 6) for v in model],
                "nominal_rad": [_r(v, 6) for v in nominal.solve(p).theta_markers_rad]})
        resid = np.array(model_all) - data.theta_markers_rad
        return {
            "parameters": [{k: (_r(v) if isinstance(v, float) else v) for k, v in row.items()}
                           for row in result.table()],
            "rms_rad": _r(result.rms_rad), "nominal_rms_rad": _r(result.nominal_rms_rad),
            "observable": result.observable, "condition_number": _r(result.condition_number, 3),
            "residual_per_marker_rad": [_r(v, 6) for v in np.sqrt(np.mean(resid**2, axis=0))],
            "fit_residual_per_observable_rad": [_r(v, 6)
                                                for v in result.residual_per_marker_rad],
            "units": {n: PARAMETER_UNITS[n] for n in result.free},
            "points": points,
        }

    def _save(self, trial_id: int) -> None:
        rec = self._records.get(trial_id)
        if rec is None:
            return
        try:
            make_private_dir(self.directory)
            path = self.directory / f"calibration_{trial_id}.json"
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(rec, allow_nan=False))
            tmp.replace(path)  # whole or not at all
        except (OSError, ValueError):
            log.exception("could not save calibration %s", trial_id)

    # -- read and apply (route thread) -------------------------------------------------------
    def record(self, trial_id: int) -> dict[str, Any] | None:
        rec = self._records.get(trial_id)
        if rec is not None:
            return rec
        path = self.directory / f"calibration_{trial_id}.json"
        if path.is_file():
            rec = json.loads(path.read_text())
            rec["applied"] = False  # this process runs the file's rig until applied again
            self._records[trial_id] = rec
            return rec
        return None

    def calibrated_rig(self, trial_id: int) -> Any:
        """The rig params with the fit in place (None when this process has no such fit).

        On the sim rig the plant's scales are re-expressed so that the stored configuration
        still describes the same physical arm (core.calibration.calibrated_sim_rig); the
        model keeps every fitted value, dead zones and camera roll included."""
        base_result = self._results.get(trial_id)
        rec = self._records.get(trial_id)
        if base_result is None:
            if rec is None or rec.get("fit") is None:
                return None
            from core.calibration import apply_parameters

            values = {p["name"]: p["fitted"] for p in rec["fit"]["parameters"]}
            return apply_parameters(self.lab.rig_params, values)
        base, result = base_result
        rig = result.rig
        if rig.kind == "sim":
            rig = rig.replace(plant=calibrated_sim_rig(base, result).plant)
        return rig

    def mark_applied(self, trial_id: int) -> None:
        with self._lock:
            for tid, rec in self._records.items():
                rec["applied"] = tid == trial_id
