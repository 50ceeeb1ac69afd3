"""What the routes ask of the lab, in one place: start a trial or a calibration (one sequence for
both), read and stop trials, change the controller, and the loop's commands.

Everything here raises the domain errors of app/server/api/errors.py (or the runner's RunnerError
and
TimeoutError); app/server/api/errors.py maps them to HTTP. The routes only translate between HTTP
and
these calls.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import delete, func, or_
from sqlmodel import Session, select

from app.columns import flatten
from app.loop.protocol import ESTOP, FAULT, IDLE
from app.loop.runner import LoopRunner, RunnerError, TrialSpec
from app.loop.snapshot import plain
from app.server.api.errors import Conflict, NotFound, Unavailable, Unprocessable
from app.server.api.schemas import (
    ID_MAX,
    CalibrationApplied,
    CalibrationCreate,
    CalibrationPublic,
    ControllerPublic,
    ControllerSpec,
    DiffRow,
    NamedTargetCreate,
    NamedTargetPublic,
    TargetPublic,
    TargetSpec,
    TrialCreate,
    TrialCreated,
    TrialDiff,
    TrialGroup,
    TrialPublic,
    free_parameters,
)
from app.server.lab import Lab, target_statics
from app.server.records.db import (
    IdFloor,
    NamedTarget,
    RigConfig,
    Sample,
    Trial,
    dumps,
    iso,
    utcnow,
    vector_of,
)
from app.server.services.calibration_job import CALIBRATION_SOURCE
from app.server.services.trajectories import (
    resolve_trajectory,
    summary_json,
    tracking_procedure,
    trajectory_key,
)
from core.calibration import CalibrationSpec, antagonist_pairs, default_sweep_pressures
from core.controller import QPController
from core.controller3d import QPController3D
from core.controllers.api import ControllerContext, ParamsError
from core.controllers.procedure import ControllerProcedure
from core.controllers.registry import ControllerChoice, UnknownController
from core.controllers.registry import build as build_controller
from core.controllers.registry import choose as choose_controller
from core.controllers.registry import lookup as lookup_controller
from core.controllers.tracking import tracking_procedure as named_tracking_procedure
from core.params import ControllerParams
from core.pressure import PressureError
from core.reach import nearest_static_shape
from core.rod3d import MuscleLayout3D

__all__ = [
    "CALIBRATION_NAME", "runner_of", "start_trial", "start_calibration", "check_calibration",
    "get_trial",
    "trial_public", "list_trials", "samples_of", "sample_public", "trial_muscles",
    "stop_trial",
    "calibration_public", "apply_calibration", "set_controller", "set_target",
    "live_target_reach", "live_target",
    "save_named_target", "named_targets", "set_open_loop", "shape_pressures_kpa", "resume",
]

CALIBRATION_NAME = "calibration"
log = logging.getLogger("softarm.service")


def runner_of(lab: Lab) -> LoopRunner:
    if lab.runner is None or not lab.runner.alive:
        raise Unavailable("the control loop is not running")
    return lab.runner


def check_period(lab: Lab, field: str, value: float) -> None:
    period = lab.period_s
    if value < period - 1e-12:
        raise Unprocessable(field, f"{value:g} s is shorter than one loop period "
                            f"({period:g} s)")


# -- starting: one sequence for trials and calibrations --------------------------------------
def _start(lab: Lab, runner: LoopRunner, make_row: Callable[[], Trial],
           make_spec: Callable[[int], TrialSpec],
           on_refused: Callable[[int], None] | None = None) -> int:
    """Under the trial lock: refuse unless idle, insert the ``running`` row, hand the spec to
    the loop; on the loop's refusal the row is deleted again (no trial that never ran)."""
    with lab.trial_lock:
        if runner.running_trial_id is not None:
            raise Conflict(f"trial {runner.running_trial_id} is running")
        if runner.state != IDLE:
            raise Conflict(f"the loop is in state {runner.state}; resume first")
        failure = lab.recorder.failure if lab.recorder is not None else None
        if failure is not None:
            # A trial that cannot be recorded is not started (503: it passes with the disk).
            raise Unavailable(f"{failure}; no trial starts until the records can be written")
        row = make_row()
        with Session(lab.engine) as session:
            row.id = _next_trial_id(session)
            session.add(row)
            session.commit()
            session.refresh(row)
            trial_id = int(row.id)
        try:
            runner.start_trial(make_spec(trial_id))
        except (RunnerError, TimeoutError) as exc:
            if on_refused is not None:
                on_refused(trial_id)
            # Kept, marked: deleting it would give its id to the next start (SQLite reuses
            # the largest rowid), and a start that ran after all must find its own record.
            with Session(lab.engine) as session:
                stale = session.get(Trial, trial_id)
                if stale is not None and stale.status == "running":
                    stale.status = "not_started"
                    stale.reason = f"the control loop did not start it: {exc}"
                    stale.ended_at = utcnow()
                    session.add(stale)
                    session.commit()
            raise
    return trial_id


def _next_trial_id(session: Session) -> int:
    """Above every id ever given (``id_floors``, raised in the same transaction as the
    insert), so that a deleted trial's id is never given again. Called under the trial lock:
    one server per database (app/server/supervision/instance.py) and one start at a time."""
    floor = session.get(IdFloor, "trials")
    newest = session.exec(select(func.max(Trial.id))).one() or 0
    next_id = max(int(newest), floor.value if floor is not None else 0) + 1
    if floor is None:
        floor = IdFloor(name="trials", value=next_id)
    floor.value = next_id
    session.add(floor)
    return next_id


def controller_choice(lab: Lab, spec: ControllerSpec | None, config: ControllerParams,
                      field: str = "controller") -> ControllerChoice | None:
    """A named controller (issue 37) checked here, so that a bad name (404) or bad parameters
    (409) is refused naming it before any record: its name found (built in or by entry
    point), its parameters validated and the controller built once (a constructor that
    refuses the rig is refused here too; the loop process builds its own). None: the paper's
    QP as before. ``field``: where the body holds ``spec`` (a queued trial's:
    ``items[i].trial.controller``)."""
    # 404 and 409, not 422: the schema cannot say which names are installed nor what each
    # controller's parameters are, so these bodies are schema-valid (the schema test holds
    # every route to that); each answer still names the field.
    if spec is None or spec.name is None:
        if spec is not None and spec.params is not None:
            raise Conflict(f"{field}.params: parameters need a controller.name")
        if lab.three_d:  # the paper's QP on a 3D rig is its 3D form (issue 38)
            return choose_controller("paper3d_pd" if config.mode == "pd" else "paper3d", None)
        return None
    try:
        choice = choose_controller(spec.name, spec.params)
    except UnknownController as exc:
        raise NotFound(f"{field}.name: {exc}") from exc
    except ParamsError as exc:
        where = f"{field}.params" + (f".{exc.field}" if exc.field else "")
        raise Conflict(f"{where}: {spec.name}: {exc}") from exc
    except TypeError as exc:  # an installed package that does not load
        raise Conflict(f"{field}.name: {exc}") from exc
    if lab.three_d and 3 not in getattr(lookup_controller(choice.name), "dimensions", (2,)):
        raise Conflict(f"{field}.name: {spec.name} controls planar rigs only; this rig's "
                       "muscles sit around the backbone: use paper3d or paper3d_pd")
    try:
        build_controller(choice, ControllerContext.of(lab.rig_params, config))
    except Exception as exc:  # noqa: BLE001 - a plug-in's refusal, named
        raise Conflict(f"{field}: {spec.name} could not be built on this rig: "
                       f"{type(exc).__name__}: {exc}") from exc
    return choice


def start_trial(lab: Lab, body: TrialCreate, report: dict[str, Any] | None = None) -> int:
    """A closed-loop trial toward ``body.target`` (or the live target). With ``report``, the
    target's reach (target_reach) is measured once the trial has started and put there."""
    runner = runner_of(lab)
    if body.target is not None and body.target.trajectory is not None:
        return _start_tracking(lab, runner, body, report)
    if body.timeout_s is not None:
        check_period(lab, "timeout_s", body.timeout_s)
    if body.target is not None:
        target, record = lab.resolve_target(body.target.static(), field="target")
    elif runner.target is not None:
        target = runner.target
        record = lab.target_record or {
            "source": target.source,
            "theta_markers_rad": [float(v) for v in target.theta_markers_rad]}
    else:
        raise Unprocessable("target", "no live target set; give one")
    config, hold = lab.merged_controller(body.controller)
    choice = controller_choice(lab, body.controller, config)
    controller = QPController(lab.rig_params, config)
    timeout = body.timeout_s or lab.settings.default_timeout_s
    public = lab.controller_public(config, hold)
    if choice is not None:
        public.update(choice.record())

    def row() -> Trial:
        return Trial(name=body.name, status="running", timeout_s=timeout, hold_s=hold,
                     target_json=dumps(record),
                     controller_json=dumps(public),
                     rig_config_id=lab.rig_config_id, rig_name=lab.rig_name,
                     tags_json=dumps(body.tags or []), note=body.note,
                     dimension=3 if lab.three_d else None)

    def spec(tid: int) -> TrialSpec:
        if choice is None:
            return TrialSpec.trial(tid, body.name, target, controller, timeout, hold)
        # Built in the loop process from (name, params) on its first period (issue 37).
        procedure = ControllerProcedure(choice, ControllerContext.of(lab.rig_params, config),
                                        target, timeout, hold)
        return TrialSpec(tid, body.name, procedure, controller, target)

    trial_id = _start(lab, runner, row, spec)
    if report is not None:
        report.update(target=target, config=config, source=record.get("source"))
    return trial_id


def _start_tracking(lab: Lab, runner: LoopRunner, body: TrialCreate,
                    report: dict[str, Any] | None) -> int:
    """A tracking trial: the controller follows ``body.target.trajectory`` (a moving target)
    until its duration and the trial ends ``completed`` (app/server/services/trajectories.py builds
    and
    checks it; a refusal changes nothing). Its summary is written with its end."""
    assert body.target is not None and body.target.trajectory is not None
    if lab.three_d:
        raise Conflict("target.trajectory: tracking runs on planar rigs only so far; on this "
                       "3D rig give a static target (from_pressure_kpa, bends, capture, named)")
    if body.timeout_s is not None:
        raise Unprocessable("timeout_s", "a tracking trial ends at its trajectory's "
                            "duration_s; leave timeout_s out")
    config, hold = lab.merged_controller(body.controller)
    choice = controller_choice(lab, body.controller, config)
    built = resolve_trajectory(lab, body.target.trajectory, "target.trajectory")
    controller = QPController(lab.rig_params, config)
    public = lab.controller_public(config, hold)
    if choice is None:
        procedure = tracking_procedure(controller, built)
    else:
        # A named controller follows the trajectory (issue 37: core/controllers/tracking.py);
        # it is built in the loop process from (name, params), off the loop's period.
        procedure = named_tracking_procedure(choice, lab.rig_params, config, built.trajectory)
        public.update(choice.record())

    def row() -> Trial:
        return Trial(name=body.name, status="running", timeout_s=built.duration_s, hold_s=hold,
                     target_json=dumps(built.record), trajectory_json=dumps(built.spec),
                     controller_json=dumps(public),
                     rig_config_id=lab.rig_config_id, rig_name=lab.rig_name,
                     tags_json=dumps(body.tags or []), note=body.note)

    def end_record() -> dict[str, Any]:
        summary = summary_json(procedure)
        if choice is not None:
            summary["cycle_rms"] = plain(procedure.cycle_rms())
            summary["controller_end"] = plain(procedure.end_summary) \
                if procedure.end_summary else None
        return {"tracking_json": dumps(summary)}

    trial_id = _start(lab, runner, row,
                      lambda tid: TrialSpec.tracking(tid, body.name, procedure, controller,
                                                     end_record))
    if report is not None:
        report.update(target=built.first, config=config, source=built.reach_source)
    return trial_id


def start_trial_checked(lab: Lab, body: TrialCreate) -> TrialCreated:
    """start_trial, answered at once with the trial's true status and the QP's realizability
    residual at the target (one QP solve, ~ms). Where the residual alone cannot say the target
    is reachable, the search for the nearest static shape (up to ~0.35 s of statics, more on a
    loaded box) runs after the answer, on a thread of its own: its warnings reach the operator
    as a ``target_reach`` event and the trial's record (``reach``). The search is advice: the
    trial runs whatever it finds (the operator may want to see an unreachable target fail)."""
    report: dict[str, Any] = {}
    trial_id = start_trial(lab, body, report)
    target, config, source = report["target"], report["config"], report["source"]
    residual = target_residual(lab, target, config)
    out: dict[str, Any] = {"id": trial_id, "warnings": [],
                           "target_residual": residual if math.isfinite(residual) else None}
    if needs_reach_search(residual, source):
        out["reach"] = "searching"
        threading.Thread(target=_search_and_report, name=f"reach-{trial_id}", daemon=True,
                         args=(lab, trial_id, target, config, residual)).start()
    else:
        out["reach"] = "reachable"
        _store_reach(lab, trial_id, {"target_residual": out["target_residual"],
                                     "searched": False, "warnings": []})
    return TrialCreated(**out, status=_status_now(lab, trial_id))


def _status_now(lab: Lab, trial_id: int) -> str:
    """The trial's status as it is when the start is answered: a short trial on a busy box
    may have ended already, and a 201 saying "running" would then be false."""
    runner = lab.runner
    if runner is not None and runner.running_trial_id == trial_id:
        return "running"
    return get_trial(lab, trial_id)[0].status


def _search_and_report(lab: Lab, trial_id: int, target, config, residual: float) -> None:
    reach = nearest_reach(lab, target, config, residual)
    try:
        _store_reach(lab, trial_id, reach)
    except Exception:  # noqa: BLE001 - advice: a record that cannot take it must not kill us
        log.exception("could not store the target's reach of trial %d", trial_id)
    lab.hub.publish_event("target_reach", trial_id, None, warnings=reach["warnings"],
                          nearest_reachable=reach.get("nearest_reachable"),
                          target_residual=reach["target_residual"])


def _store_reach(lab: Lab, trial_id: int, reach: dict[str, Any]) -> None:
    with Session(lab.engine) as session:
        row = session.get(Trial, trial_id)
        if row is not None:
            row.reach_json = dumps(reach)
            session.add(row)
            session.commit()


def _calibration_spec(lab: Lab, body: CalibrationCreate, at: str = "") -> CalibrationSpec:
    updates = {k: v for k, v in body.model_dump(exclude_none=True).items()
               if k in ("settle_timeout_s", "settle_window_s", "settle_tolerance_rad",
                        "average_frames")}
    for k in ("settle_timeout_s", "settle_window_s"):
        if k in updates:
            check_period(lab, f"{at}{k}", updates[k])
    if body.free is not None:
        n, known = lab.n_muscles, free_parameters(lab.n_muscles)
        for i, name in enumerate(body.free):
            if name not in known:
                raise Unprocessable(f"{at}free[{i}]", f"{name} names muscle "
                                    f"{name.rpartition('_')[2]}; the rig has {n} muscle"
                                    f"{'s' if n != 1 else ''}")
        updates["free"] = tuple(body.free)
    try:
        return dataclasses.replace(CalibrationSpec(), **updates)
    except ValueError as exc:  # e.g. a settle window shorter than two frames
        raise Unprocessable(at.rstrip(".") or "body", str(exc)) from exc


def check_calibration(lab: Lab, body: CalibrationCreate, field: str = ""
                      ) -> tuple[CalibrationSpec, list[tuple[float, ...]]]:
    """A calibration request checked against this rig, as its start and the queue both take
    it (one check: the queue used to take a 45 kPa point its start refused): the sweep's
    settings and its points (Pa); a 422 naming the field (under ``field``) otherwise."""
    if lab.three_d:
        raise Conflict("calibration: the sweep fits a planar arm's model; this rig's muscles "
                       "sit around the backbone (issue 38), which it does not calibrate yet")
    at = f"{field}." if field else ""
    spec = _calibration_spec(lab, body, at)
    if body.pressures_kpa is not None:
        points = [lab.check_pressures_kpa(f"{at}pressures_kpa[{i}]", list(p))
                  for i, p in enumerate(body.pressures_kpa)]
    else:
        caps = [top * 1e3 for top in lab.channel_max_pressures_kpa]
        rig = lab.rig_params
        # Each muscle alone, then each antagonist pair together (as the CLI and the page).
        points = [tuple(p) for p in default_sweep_pressures(rig.max_pressures_pa,
                                                            antagonist_pairs(rig))
                  if all(v <= cap for v, cap in zip(p, caps, strict=True))]
    return spec, points


def start_calibration(lab: Lab, body: CalibrationCreate) -> tuple[int, int]:
    """A calibration sweep as a special trial; returns (id, number of points)."""
    runner = runner_of(lab)
    spec, points = check_calibration(lab, body)
    # A sweep point lasts at most the settle timeout plus the frames averaged: the trial's
    # recorded timeout is that bound (the sweep enforces it per point).
    timeout = len(points) * (spec.settle_timeout_s + spec.average_frames * runner.dt + 1.0)

    def row() -> Trial:
        record = {"source": CALIBRATION_SOURCE,
                  "pressure_kpa": [[v / 1e3 for v in p] for p in points]}
        settings = {"calibration": {**dataclasses.asdict(spec), "free": list(spec.free)}}
        return Trial(name=CALIBRATION_NAME, status="running", timeout_s=timeout, hold_s=0.0,
                     target_json=dumps(record), controller_json=dumps(settings),
                     rig_config_id=lab.rig_config_id, rig_name=lab.rig_name)

    def make_spec(tid: int) -> TrialSpec:
        stepper = lab.calibrations.stepper(tid, points, spec, spec.free)
        return TrialSpec.sweep(tid, CALIBRATION_NAME, stepper, runner.controller)

    trial_id = _start(lab, runner, row, make_spec, on_refused=lab.calibrations.forget)
    return trial_id, len(points)


# -- trial records ---------------------------------------------------------------------------
def trial_public(lab: Lab, row: Trial, samples_count: int) -> TrialPublic:
    """The record as the API shows it: the row's columns, JSON text parsed, Pa as kPa."""
    return TrialPublic(
        id=row.id, name=row.name, status=row.status, reason=row.reason,
        started_at=iso(row.started_at), ended_at=iso(row.ended_at),
        time_to_converge_s=row.time_to_converge_s, final_error=row.final_error,
        final_pressure_kpa=vector_of(row.final_pressure_pa_json, 1e-3, 4),
        target=json.loads(row.target_json), controller=json.loads(row.controller_json),
        timeout_s=row.timeout_s, samples_count=samples_count,
        rig_config_id=row.rig_config_id, replay=lab.replay_path(row.id).is_file(),
        tags=json.loads(row.tags_json) if row.tags_json else [], note=row.note,
        rig_name=row.rig_name, frames=bool(row.frames_dir),
        reach=json.loads(row.reach_json) if row.reach_json else None,
        trajectory=json.loads(row.trajectory_json) if row.trajectory_json else None,
        tracking=json.loads(row.tracking_json) if row.tracking_json else None)


def _row_or_not_found(session: Session, model: type, row_id: int, what: str):
    """The row of ``model`` with this id; NotFound for an unknown id (any integer: ids beyond
    the database's range are simply unknown, and never reach it)."""
    row = session.get(model, row_id) if 0 <= row_id <= ID_MAX else None
    if row is None:
        raise NotFound(f"{what} {row_id} not found")
    return row


def get_trial(lab: Lab, trial_id: int) -> tuple[Trial, int]:
    """The row and its sample count; NotFound for an unknown id."""
    with Session(lab.engine) as session:
        row = _row_or_not_found(session, Trial, trial_id, "trial")
        if row.status == "running" and lab.runner is not None \
                and lab.runner.running_trial_id != trial_id and lab.recorder is not None:
            # It ended in the loop; its end is queued behind samples at the writer.
            lab.recorder.flush(2.0)
            session.refresh(row)
        n = session.exec(select(func.count(Sample.id)).where(Sample.trial_id == trial_id)).one()
        session.expunge(row)
    unwritten = lab.recorder.unwritten_end(trial_id) if lab.recorder is not None else None
    if unwritten:
        # Its end is waiting for a database that cannot be written: the record as it will
        # be (aborted, with the reason), not "running" for ever.
        for key, value in unwritten.items():
            if hasattr(row, key):
                setattr(row, key, value)
    return row, int(n)


def _like(text: str) -> str:
    """A LIKE pattern matching ``text`` literally anywhere (``\\`` escapes % and _)."""
    return "%" + text.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"


def _filtered(q, status: str | None, since: datetime | None, name: str | None,
              text: str | None = None, tag: str | None = None, kind: str | None = None,
              rig: str | None = None):
    if status is not None:
        q = q.where(Trial.status == status)
    if since is not None:
        if since.utcoffset() is None:
            since = since.replace(tzinfo=UTC)
        q = q.where(Trial.started_at >= since)
    if name is not None:
        q = q.where(Trial.name == name)
    if rig is not None:
        q = q.where(Trial.rig_name == rig)
    if text:
        pat = _like(text.lower())
        q = q.where(or_(func.lower(Trial.name).like(pat, escape="\\"),
                        func.lower(func.coalesce(Trial.tags_json, "")).like(pat, escape="\\"),
                        func.lower(func.coalesce(Trial.note, "")).like(pat, escape="\\")))
    if tag:
        # tags_json is a JSON list of strings as app.server.records.db.dumps writes it: ["a","b"].
        q = q.where(func.coalesce(Trial.tags_json, "").like(_like(json.dumps(tag)),
                                                             escape="\\"))
    if kind == "tracking":
        q = q.where(Trial.trajectory_json.is_not(None))
    elif kind is not None:
        is_cal = Trial.target_json.like(_like(f'"source":"{CALIBRATION_SOURCE}"'),
                                        escape="\\")
        q = q.where(is_cal if kind == "calibration" else ~is_cal)
    return q


def list_trials(lab: Lab, status: str | None, since: datetime | None, name: str | None,
                limit: int, offset: int, rig: str | None = None, text: str | None = None,
                tag: str | None = None, kind: str | None = None) -> list[TrialPublic]:
    """Newest first. ``rig``: one rig's trials of a database several rigs share; ``text``: a
    case-insensitive substring of the name, a tag or the note; ``tag``: carries exactly this
    tag; ``kind``: trial (posture and tracking trials), tracking (those following a
    trajectory) or calibration (sweeps)."""
    counts = (select(Sample.trial_id, func.count(Sample.id).label("n"))
              .group_by(Sample.trial_id).subquery())
    q = select(Trial, func.coalesce(counts.c.n, 0)).outerjoin(counts,
                                                              counts.c.trial_id == Trial.id)
    q = _filtered(q, status, since, name, text, tag, kind, rig)
    q = q.order_by(Trial.id.desc()).offset(offset).limit(limit)
    with Session(lab.engine) as session:
        return [trial_public(lab, row, int(n)) for row, n in session.exec(q).all()]


def samples_of(lab: Lab, trial_id: int) -> list[Sample]:
    get_trial(lab, trial_id)
    with Session(lab.engine) as session:
        return list(session.exec(select(Sample).where(Sample.trial_id == trial_id)
                                 .order_by(Sample.k)).all())


def sample_public(s: Sample, target: list[float] | None = None) -> dict[str, Any]:
    """A sample as the API shows it (kPa, one entry per muscle); ``measured_kpa`` is N nulls
    when the board gave no reading that period. ``target_theta_markers_rad``: the sample's
    own (a tracking trial's moving target), else ``target`` (the trial's fixed one)."""
    command = vector_of(s.command_pa_json, 1e-3, 4) or []
    return {"k": s.k, "t_s": s.t_s, "error_norm": s.error_norm,
            "command_kpa": command,
            "measured_kpa": vector_of(s.measured_pa_json, 1e-3, 4) or [None] * len(command),
            "gain": vector_of(s.gain_json, 1.0, 1),
            "residual": s.residual, "markers_found": s.markers_found,
            "theta_markers_rad": json.loads(s.theta_markers_json)
            if s.theta_markers_json else None,
            "target_theta_markers_rad": json.loads(s.target_theta_markers_json)
            if s.target_theta_markers_json else target,
            "controller": json.loads(s.controller_json) if s.controller_json else None}


def trial_muscles(lab: Lab, row: Trial, samples: list[Sample]) -> list[str]:
    """The names of the muscles a trial's pressure vectors list, in channel order: from the
    rig config it ran with (a shared database holds other rigs' trials), else the running
    rig's; trimmed or numbered to the length its samples have."""
    names: list[str] = list(lab.rig_params.muscle_names)
    if row.rig_config_id is not None:
        with Session(lab.engine) as session:
            rc = session.get(RigConfig, row.rig_config_id)
        if rc is not None:
            muscles = json.loads(rc.params_json).get("muscles")
            if isinstance(muscles, list) and muscles:
                names = [str(m.get("name", f"muscle{i + 1}")) if isinstance(m, dict)
                         else f"muscle{i + 1}" for i, m in enumerate(muscles)]
    n = len(vector_of(samples[0].command_pa_json) or []) if samples else len(names)
    return [names[i] if i < len(names) else f"muscle{i + 1}" for i in range(n)]


def stop_trial(lab: Lab, trial_id: int) -> TrialPublic:
    runner = runner_of(lab)
    get_trial(lab, trial_id)
    if not runner.stop_trial(trial_id):
        raise Conflict(f"trial {trial_id} is not running")
    if lab.recorder is not None:
        lab.recorder.flush(2.0)
    row, n = get_trial(lab, trial_id)
    return trial_public(lab, row, n)


# -- calibrations ----------------------------------------------------------------------------
def calibration_public(lab: Lab, trial_id: int) -> CalibrationPublic:
    row, n = get_trial(lab, trial_id)
    rec = lab.calibrations.record(trial_id)
    if rec is None or row.name != CALIBRATION_NAME:
        raise NotFound(f"calibration {trial_id} not found")
    return CalibrationPublic.model_validate({
        **rec, "status": row.status, "trial_reason": row.reason, "samples_count": n,
        "started_at": iso(row.started_at)})


def apply_calibration(lab: Lab, trial_id: int) -> CalibrationApplied:
    """Swap the controller's model for the calibrated rig (between trials only)."""
    runner = runner_of(lab)
    rec = calibration_public(lab, trial_id)
    if rec.fit_status != "done":
        raise Conflict(f"calibration {trial_id} has no fit to apply "
                       f"({rec.fit_status}{': ' + rec.reason if rec.reason else ''})")
    rig = lab.calibrations.calibrated_rig(trial_id)
    if rig is None:
        raise Conflict(f"calibration {trial_id} has no fit to apply")
    with lab.trial_lock:
        if runner.running_trial_id is not None:
            raise Conflict(f"trial {runner.running_trial_id} is running; apply a calibration "
                           "between trials")
        lab.apply_rig(rig)
    lab.calibrations.mark_applied(trial_id)
    return CalibrationApplied(
        id=trial_id, applied=True, rig_config_id=lab.rig_config_id,
        parameters={p["name"]: p["fitted"] for p in rec.fit["parameters"]})


# -- live controls ---------------------------------------------------------------------------
def set_controller(lab: Lab, spec: ControllerSpec) -> ControllerPublic:
    """A partial change: the fields given replace the current ones. Read, merge and store
    under the lab's controller lock, so two concurrent changes of different fields both
    stand (merged outside it, one of two concurrent PUTs was lost 19 times in 20)."""
    runner = runner_of(lab)
    name, params = getattr(spec, "name", None), getattr(spec, "params", None)
    if name is not None or params is not None:  # PUT's schema has neither; a script's may
        raise Unprocessable("name" if name is not None else "params",
                            "a named controller is chosen per trial (POST /api/trials with "
                            "controller.name); the live controller is the paper's QP")
    with lab.controller_lock:
        config, hold = lab.merged_controller(spec)
        if runner.running_trial_id is not None:
            raise Conflict("a trial is running; change the controller between trials")
        runner.set_controller(QPController(lab.rig_params, config))
        lab.controller_config, lab.hold_s = config, hold
        return ControllerPublic.model_validate(lab.controller_public())


def set_target(lab: Lab, spec: TargetSpec) -> TargetPublic:
    """Set the live target; the answer is its record with its ``reach`` under the current
    controller settings (the operator learns at "Set target" that a target is out of reach,
    not when a trial toward it starts). The reach is advice: the target is set whatever it
    says, and a failed search only turns into a warning."""
    runner = runner_of(lab)
    target, record = lab.resolve_target(spec, field="target")
    runner.set_target(target)
    lab.target_record = record
    return TargetPublic.model_validate(
        {**record, "reach": live_target_reach(lab, target, record.get("source"))})


def live_target_reach(lab: Lab, target, source: str | None) -> dict[str, Any]:
    """A target's reach as TargetReach carries it: the residual alone where it decides,
    else the nearest-shape search (run here, before the answer: up to ~0.35 s of statics)."""
    config = lab.controller_config
    residual = target_residual(lab, target, config)
    if needs_reach_search(residual, source):
        return nearest_reach(lab, target, config, residual)
    return {"target_residual": residual if math.isfinite(residual) else None,
            "searched": False, "warnings": []}


def live_target(lab: Lab) -> TargetPublic | None:
    runner = runner_of(lab)
    if runner.target is None:
        return None
    return TargetPublic.model_validate(lab.target_record or {
        "source": runner.target.source,
        "theta_markers_rad": [float(v) for v in runner.target.theta_markers_rad]})


def _named_public(row: NamedTarget) -> NamedTargetPublic:
    return NamedTargetPublic(
        id=row.id, name=row.name, source=row.source,
        theta_markers_rad=json.loads(row.theta_markers_json),
        pressure_kpa=json.loads(row.pressure_kpa_json) if row.pressure_kpa_json else None,
        created_at=iso(row.created_at))


def save_named_target(lab: Lab, body: NamedTargetCreate) -> NamedTargetPublic:
    from sqlalchemy.exc import IntegrityError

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
            raise Conflict(f"name: a target named {body.name!r} exists") from exc
        session.refresh(row)
        return _named_public(row)


def named_targets(lab: Lab) -> list[NamedTargetPublic]:
    with Session(lab.engine) as session:
        rows = session.exec(select(NamedTarget).order_by(NamedTarget.name)).all()
        return [_named_public(r) for r in rows]


def shape_pressures_kpa(lab: Lab, pressure_kpa: list[float] | None, p1_kpa: float | None,
                        p2_kpa: float | None) -> tuple[list[float], tuple[float, ...]]:
    """The shape preview's pressures from its query, as (kPa list, Pa tuple): ``pressure_kpa``
    (any N), or the two-muscle form ``p1_kpa``/``p2_kpa`` (kept for two-muscle rigs, its
    errors named by those fields as before); one form only."""
    pair = {k: v for k, v in (("p1_kpa", p1_kpa), ("p2_kpa", p2_kpa)) if v is not None}
    n = lab.n_muscles
    if pressure_kpa is not None:
        if pair:
            raise Unprocessable("pressure_kpa", "give pressure_kpa or p1_kpa/p2_kpa, not both")
        return list(pressure_kpa), lab.check_pressures_kpa("pressure_kpa", pressure_kpa)
    if n != 2:
        raise Unprocessable(next(iter(pair), "pressure_kpa"),
                            f"the rig has {n} muscle{'s' if n != 1 else ''}: give "
                            f"pressure_kpa {n} time{'s' if n != 1 else ''} (p1_kpa/p2_kpa "
                            "are for two-muscle rigs)")
    for name in ("p1_kpa", "p2_kpa"):
        if name not in pair:
            raise Unprocessable(name, "required (or give pressure_kpa once per muscle)",
                                "missing")
    values = [float(p1_kpa), float(p2_kpa)]  # type: ignore[arg-type]
    try:
        return values, lab.pressure_limits.check(values, scale=1e3)
    except PressureError as exc:
        name = ("p1_kpa", "p2_kpa")[exc.index or 0]
        raise Unprocessable(name, f"{exc.value:g} kPa lies outside [0, {exc.top:g}] kPa"
                            ) from None


def shape3d_public(lab: Lab, pressure_kpa: list[float], pressures_pa) -> dict[str, Any]:
    """GET /api/shape on a 3D rig: the 3D statics' shape at those pressures (the arm's law, as
    a target from them: core/target3d.py), its centreline in 3D and seen along x."""
    from core.loop import centreline3d
    from core.target3d import target3d_from_pressures

    with lab.statics_lock:
        shape = lab.statics3d.solve(pressures_pa)
    target = target3d_from_pressures(lab.statics3d, pressures_pa)
    pts = centreline3d(lab.statics3d.model.grid.ds, shape.rotations)
    return {"pressure_kpa": pressure_kpa,
            "points_m": [[round(float(y), 5), round(float(z), 5)] for _x, y, z in pts],
            "points3d_m": [[round(float(v), 5) for v in row] for row in pts],
            "theta_markers_rad": [round(float(v), 6) for v in target.theta_markers_rad],
            "tip_m": [round(float(v), 5) for v in shape.tip_m]}


def set_open_loop(lab: Lab, pressure_kpa: list[float]) -> None:
    runner = runner_of(lab)
    runner.set_open_loop(lab.check_pressures_kpa("pressure_kpa", pressure_kpa))


def resume(lab: Lab, clear: str | None = None) -> str:
    """Leave fault/estop. ``clear`` ("estop" or "fault"), when given, must name the current
    state (409 otherwise: nothing is cleared). A twin that died is started again first
    (app/server/lab.py, restart_twin). A board that will not re-arm (gone, or not answering
    within the runner's 3 s) is a 409 with the reason, as documented: the state stays
    latched."""
    runner = runner_of(lab)
    if clear is not None and runner.state != clear:
        raise Conflict(f"the loop is in state {runner.state}, not {clear}; nothing was "
                       "cleared")
    if lab.twin_dead() is not None and runner.state in (FAULT, ESTOP):
        try:
            lab.restart_twin()
        except Exception as exc:  # noqa: BLE001 - a twin that will not start: say why
            log.exception("restarting the digital twin failed")
            raise Conflict(f"resume failed: the digital twin did not start again: {exc}"
                           ) from exc
    try:
        runner.resume(clear)
    except TimeoutError as exc:
        raise Conflict(f"resume failed: the board did not re-arm within 3 s (state "
                       f"{runner.state})") from exc
    except RunnerError:
        raise
    except Exception as exc:  # noqa: BLE001 - a board that will not arm
        raise Conflict(f"resume failed: {exc}") from exc
    _await_published_state(lab, runner.state)
    return runner.state


def _await_published_state(lab: Lab, state: str, timeout_s: float = 1.0) -> None:
    """Until the published snapshot (GET /api/state, the socket) says ``state``: a script
    that reads /api/state right after this answer must not see the state it just left (a
    period's snapshot is published at its end). Bounded: a loop that stopped publishing
    leaves the answer as it is."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        snap = lab.hub.latest
        if snap is not None and snap.get("state") == state:
            return
        time.sleep(0.005)


# -- run metadata ----------------------------------------------------------------------------
# Below this the controller's model holds the target exactly: reachable targets (static shapes
# at any pressure pair on the two-muscle sim rig) measure <= 0.05, hand-made unreachable ones
# 36..212 (tests/server/test_trial_metadata.py). Above it the residual alone decides nothing: on a
# sectioned arm the reachable S shapes (sections bent opposite ways, rigs/sim_2section.toml)
# measure 12..17 made from pressures and 50..88 given as their marker angles (the grid then
# interpolated from the markers; 35..115 over 5..30 kPa), because the controller's slack
# muscle law gives no force where the kink contracts a muscle past eps_max, yet the loop
# converges to them. So above it the nearest static shape is searched for (core.reach) and
# decides.
UNREACHABLE_RESIDUAL = 1.0
# Targets made by pressures (from_pressure_kpa; a bend per section, issue 38): the arm's own
# static shapes, reachable by construction. (A 3D target twisted by gravity loses its twist
# to the cameras, core/estimation3d.py, so its residual at e = 0 can read far above 1 though
# the QP finds its pressures: 37 on 4/1/0 kPa, the pressures to 0.25 kPa.)
MADE_BY_PRESSURES = ("pressure", "direction")


def target_residual(lab: Lab, target, config) -> float:
    """The QP's realizability residual with the arm at the target (e = 0); inf if unsolved.
    A fresh controller: the loop's keeps its warm start."""
    return _target_qp(lab, target, config)[1]


def _target_qp(lab: Lab, target, config) -> tuple[Any, float]:
    """The QP solved with the arm at the target, and its realizability residual (inf if
    unsolved)."""
    if target.three_d:  # the 3D QP at the target's frames (core/controller3d.py)
        qp = QPController3D(lab.rig_params, MuscleLayout3D.from_rig(lab.rig_params),
                            config).solve(target.rotations_grid, target.rotations_grid)
    else:
        qp = QPController(lab.rig_params, config).solve(target.theta_grid_rad,
                                                        target.theta_grid_rad)
    return qp, float(qp.realizability_residual) if qp.solved else float("inf")


def needs_reach_search(residual: float, source: str | None) -> bool:
    """Whether the residual alone leaves the target's reach open: above UNREACHABLE_RESIDUAL,
    for a target not made from pressures (those are the arm's own shapes, reachable by
    construction: their nearest shape is 1e-6 rad away)."""
    return not residual <= UNREACHABLE_RESIDUAL and source not in MADE_BY_PRESSURES


def target_reach(lab: Lab, target, config, source: str | None) -> dict[str, Any]:
    """How far the target is from the arm's reach:
    ``target_residual`` (target_residual above) and, where needs_reach_search, ``nearest``:
    the static shape closest to it (core.reach.NearestShape), searched from the QP's answer
    (``search_failed`` where the search raised). A fresh controller and statics: the loop's
    controller keeps its warm start, the lab's statics its own."""
    qp, residual = _target_qp(lab, target, config)
    out: dict[str, Any] = {"target_residual": residual, "stop_error": config.stop_error}
    if needs_reach_search(residual, source) and target.three_d:
        # The nearest-shape search (core/reach.py) is planar; a 3D target's reach is its
        # residual alone, said as such.
        out["nearest"] = None
        out["planar_search_only"] = True
    elif needs_reach_search(residual, source):
        starts = [qp.pressures_pa] if qp.solved else []
        try:
            out["nearest"] = nearest_static_shape(target_statics(lab.rig_params),
                                                  target.theta_markers_rad, starts)
        except Exception:  # noqa: BLE001 - advice only: a failed search must not stop a trial
            log.exception("the nearest-shape search failed; warning from the residual alone")
            out["nearest"] = None
            out["search_failed"] = True
    return out


def nearest_reach(lab: Lab, target, config, residual: float) -> dict[str, Any]:
    """The search's verdict as the record and the ``target_reach`` event carry it:
    ``target_residual``, ``nearest_reachable`` {error_rad, pressure_kpa} (absent where the
    search failed) and ``warnings`` (empty when the nearest shape is within the stopping
    error)."""
    report = target_reach(lab, target, config, None)
    nearest = report.get("nearest")
    warnings = []
    if report.get("planar_search_only"):
        warnings.append(
            f"target may be unreachable: the QP's realizability residual at the target is "
            f"{residual:.3g} (above {UNREACHABLE_RESIDUAL:g}); the search for the nearest "
            f"shape the arm holds runs on planar rigs only")
    elif report.get("search_failed"):
        warnings.append(
            f"target may be unreachable: the QP's realizability residual at the target is "
            f"{residual:.3g} (above {UNREACHABLE_RESIDUAL:g}) and the search for the nearest "
            f"shape the arm holds failed (see the server log)")
    elif nearest is not None and not nearest.error_rad <= config.stop_error:
        kpa = ", ".join(f"{v / 1e3:.1f}" for v in nearest.pressures_pa)
        warnings.append(
            f"target unreachable: the nearest shape the arm holds (at {kpa} kPa) is "
            f"{nearest.error_rad:.3g} rad from it, above the stopping error "
            f"{config.stop_error:g} rad, and the QP's realizability residual at the target "
            f"is {residual:.3g}; the muscles will chatter until the timeout")
    out: dict[str, Any] = {"target_residual": residual if math.isfinite(residual) else None,
                           "searched": True, "warnings": warnings}
    if nearest is not None:
        out["nearest_reachable"] = {
            "error_rad": round(nearest.error_rad, 6),
            "pressure_kpa": [round(v / 1e3, 3) for v in nearest.pressures_pa]}
    return out


def update_trial(lab: Lab, trial_id: int, body) -> TrialPublic:
    get_trial(lab, trial_id)
    with Session(lab.engine) as session:
        row = session.get(Trial, trial_id)
        if row is None:
            raise NotFound(f"trial {trial_id} not found")
        if body.name is not None:
            row.name = body.name
        if body.tags is not None:
            row.tags_json = dumps(body.tags)
        if body.note is not None:
            row.note = body.note or None
        session.add(row)
        session.commit()
    row, n = get_trial(lab, trial_id)
    return trial_public(lab, row, n)


def delete_trial(lab: Lab, trial_id: int) -> None:
    """The record, its samples, its frames and its replay; refused while it runs."""
    row, _n = get_trial(lab, trial_id)
    if row.status == "running":
        raise Conflict(f"trial {trial_id} is running; stop it first")
    with Session(lab.engine) as session:
        session.exec(delete(Sample).where(Sample.trial_id == trial_id))  # type: ignore[call-overload]
        stale = session.get(Trial, trial_id)
        if stale is not None:
            session.delete(stale)
        session.commit()
    frames = lab.frames_path(row.frames_dir)
    if frames is not None:
        import shutil

        shutil.rmtree(frames, ignore_errors=True)
    lab.replay_path(trial_id).unlink(missing_ok=True)
    lab.playback.forget(trial_id)


def _target_key(target: dict[str, Any]) -> str:
    if target.get("source") == "trajectory":
        return trajectory_key(target)
    if target.get("source") == "pressure" and target.get("pressure_kpa") is not None:
        return "from " + " / ".join(f"{float(p):.1f}" for p in target["pressure_kpa"]) + " kPa"
    if target.get("source") == "named" and target.get("name"):
        return f"named {target['name']}"
    theta = target.get("theta_markers_rad") or []
    return "theta " + ",".join(f"{float(v):.2f}" for v in theta)


def group_trials(lab: Lab, by: str, **filters: Any) -> list[TrialGroup]:
    """Trials (filtered as list_trials) grouped by target or by tag (a trial is in each of its
    tags' groups; untagged ones under ``""``), biggest group first."""
    rows = list_trials(lab, limit=10_000, offset=0, **filters)
    groups: dict[str, list[TrialPublic]] = {}
    for r in rows:
        keys = [_target_key(r.target)] if by == "target" else (r.tags or [""])
        for k in keys:
            groups.setdefault(k, []).append(r)

    def mean(values: list[float | None]) -> float | None:
        vals = [v for v in values if v is not None]
        return sum(vals) / len(vals) if vals else None

    out = [TrialGroup(key=k, count=len(g), converged=sum(r.status == "converged" for r in g),
                      trial_ids=[r.id for r in g],
                      mean_time_to_converge_s=mean([r.time_to_converge_s for r in g]),
                      mean_final_error=mean([r.final_error for r in g]))
           for k, g in groups.items()]
    return sorted(out, key=lambda g: (-g.count, g.key))


def _diff(a: dict[str, Any], b: dict[str, Any]) -> list[DiffRow]:
    # Keys as the client DataFrame's column names (app.columns.flatten): one flattening.
    # What differs first (issue 36: the rig's ~90 identical keys came before the one that
    # differed), each group in key order.
    fa, fb = flatten("", a), flatten("", b)
    rows = [DiffRow(key=k, a=fa.get(k), b=fb.get(k), same=fa.get(k) == fb.get(k))
            for k in sorted(set(fa) | set(fb))]
    return sorted(rows, key=lambda r: r.same)


def rig_config_public(lab: Lab, rig_config_id: int) -> dict[str, Any]:
    with Session(lab.engine) as session:
        row = _row_or_not_found(session, RigConfig, rig_config_id, "rig config")
        return {"id": row.id, "name": row.name, "kind": row.kind, "digest": row.digest,
                "created_at": iso(row.created_at), "params": json.loads(row.params_json)}


def diff_trials(lab: Lab, a: int, b: int) -> TrialDiff:
    """Two trials' settings side by side: target, controller, rig parameters."""
    ra, rb = (trial_public(lab, *get_trial(lab, i)) for i in (a, b))

    def rig(r: TrialPublic) -> dict[str, Any]:
        return {} if r.rig_config_id is None else \
            rig_config_public(lab, r.rig_config_id)["params"]

    parts = {"target": _diff(ra.target, rb.target),
             "controller": _diff(ra.controller, rb.controller), "rig": _diff(rig(ra), rig(rb))}
    return TrialDiff(a=a, b=b, **parts,
                     differing=sum(not r.same for rows in parts.values() for r in rows))
