"""The experiment queue: items the server runs one after another on its own thread, kept in the
trial database so a campaign survives its script and the server's restarts (issue 25).

Items are closed-loop trials (the POST /api/trials body, validated the same way), calibration
sweeps, waits, and rests ("vent and let the arm come still"). Before every trial or sweep the
arm is vented and left to come to rest (the estimate still for a window), so every trial starts
from the hanging arm, as the paper's did.

Who may move it: any fault or e-stop, and any trial that ends ``aborted``, pauses the queue;
only an operator's ``resume`` runs it again, never a script implicitly (resuming the queue does
not clear a latched e-stop or fault: the rig's own resume does, and the queue refuses to run
while the loop is not idle). A server restart leaves the queue paused; an item that was running
is marked ``interrupted`` and can be re-queued.

The queue only calls the service (app.server.services.service), as the routes do; it never touches
the
rig. Its thread polls the runner's state and the records at ``poll_s``: a trial's end is read
from its record, so the queue sees the same outcome the history shows.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import func, update
from sqlmodel import Session, select

from app.loop.protocol import ESTOP, FAULT, RunnerError
from app.server.api.errors import Conflict, LabError, NotFound, Unprocessable
from app.server.api.schemas import CalibrationCreate, TrialCreate
from app.server.lab import Lab
from app.server.records.db import QueueItem, dumps, iso, utcnow
from app.server.services import service
from app.server.services.trajectories import resolve_trajectory

__all__ = ["ExperimentQueue", "QueueState", "RestSpec", "ITEM_KINDS"]

log = logging.getLogger("softarm.queue")

ITEM_KINDS = ("trial", "calibration", "wait", "rest")
# The most items one rig's queue holds (run ones included, until cleared): each read of the
# queue returns them all.
MAX_ITEMS = 5000
# Statuses an item can be re-queued from (it ran, or tried to, and did not finish cleanly).
REQUEUEABLE = ("interrupted", "failed", "stopped", "done")


class QueueState:
    IDLE = "idle"  # nothing queued, or never started
    RUNNING = "running"
    PAUSING = "pausing"  # pause after the current item
    PAUSED = "paused"  # by an operator, a fault, an e-stop or a restart


@dataclass(frozen=True)
class RestSpec:
    """When the arm counts as still: over ``window_s`` the mean marker angles of the window's
    two halves differ by at most ``tolerance_rad`` at every marker (the estimate's noise,
    0.005 rad on the sim rig, averages out of the means; a swing does not). ``timeout_s``: a
    rest that never comes pauses the queue."""

    window_s: float = 1.0
    tolerance_rad: float = 0.01
    timeout_s: float = 30.0


class _Paused(Exception):
    """The current item stops because the queue was paused now or stopped."""


class ExperimentQueue:
    def __init__(self, lab: Lab, *, rest: RestSpec | None = None, poll_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.lab = lab
        self.rest = rest or RestSpec()
        self.poll_s = poll_s
        self.clock = clock
        self.state = QueueState.IDLE
        self.reason: str | None = None
        self.loop = False
        self.current: int | None = None  # the running item's id
        self.rest_error_rad: float | None = None  # the last rest's distance to the hanging arm
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pause_now = threading.Event()
        self._thread: threading.Thread | None = None
        self._durations: dict[str, list[float]] = {}  # kind -> seconds, for the time left

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """At server start: an item left running by the previous process is interrupted, and
        a queue with work left is paused (an operator resumes it, never the restart)."""
        with Session(self.lab.engine) as session:
            left = session.exec(self._mine(select(QueueItem)).where(
                QueueItem.status == "running")).all()
            left_ids = [int(row.id) for row in left]
            for row in left:
                row.status = "interrupted"
                row.message = "server stopped while the item ran"
                row.ended_at = utcnow()
                session.add(row)
            session.commit()
            pending = session.exec(self._mine(select(func.count(QueueItem.id))).where(
                QueueItem.status == "queued")).one()
        if left_ids or pending:
            self.state = QueueState.PAUSED
            self.reason = ("server restarted: item " + ", ".join(map(str, left_ids))
                           + " interrupted" if left_ids else "server restarted")
        self._thread = threading.Thread(target=self._run, name="softarm-queue", daemon=True)
        self._thread.start()

    def stop_thread(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    # -- edits (any thread) ------------------------------------------------------------------
    def _mine(self, q):
        return q.where(QueueItem.rig_name == self.lab.rig_name)

    def validate(self, kind: str, spec: dict[str, Any], field: str) -> dict[str, Any]:
        """The item's body as the matching start would take it: 422 naming ``field`` else."""
        if kind == "trial":
            body = TrialCreate.model_validate(spec)
            if body.target is None:
                raise Unprocessable(f"{field}.target", "a queued trial needs its target "
                                    "(the live target may change before it runs)")
            config, _ = self.lab.merged_controller(body.controller, field=f"{field}.controller")
            # A named controller's name and parameters, as the start checks them (404, 409).
            service.controller_choice(self.lab, body.controller, config,
                                      field=f"{field}.controller")
            if body.target.trajectory is not None:
                if body.timeout_s is not None:
                    raise Unprocessable(f"{field}.timeout_s", "a tracking trial ends at its "
                                        "trajectory's duration_s; leave timeout_s out")
                resolve_trajectory(self.lab, body.target.trajectory,
                                   f"{field}.target.trajectory")
            else:
                self.lab.resolve_target(body.target.static(), field=f"{field}.target")
            if body.timeout_s is not None:
                service.check_period(self.lab, f"{field}.timeout_s", body.timeout_s)
            return body.model_dump(exclude_none=True)
        if kind == "calibration":
            body = CalibrationCreate.model_validate(spec)
            service.check_calibration(self.lab, body, field)  # the start's own check
            return body.model_dump(exclude_none=True)
        return spec  # wait and rest: validated by their schemas (app.server.api.queue_schemas)

    def add(self, items: list[tuple[str, dict[str, Any]]], position: int | None = None,
            campaign: str | None = None) -> list[QueueItem]:
        """Queue ``items`` (kind, validated body) at ``position`` (0 = first of the items not
        yet run; None = the end), in their order. Nothing is added if one is refused; 422
        when the queue would hold more than MAX_ITEMS."""
        with self._lock, Session(self.lab.engine) as session:
            n = self._count(session)
            if n + len(items) > MAX_ITEMS:
                raise Unprocessable("items", f"the queue holds {n} items (run ones included) "
                                    f"and takes at most {MAX_ITEMS}: clear the done ones "
                                    "(DELETE /api/queue/items?which=all) first")
            at = n if position is None else max(0, min(position, n))
            # The rows after ``at`` move down in one statement: positions stay 0..n-1
            # (renumbering every row, loaded as objects, made an add at 3000 items take 1.7 s
            # on a loaded box, and over 10 s at load 30).
            self._shift(session, at, None, len(items))
            rows = [QueueItem(rig_name=self.lab.rig_name, position=at + i, kind=kind,
                              spec_json=dumps(spec), status="queued", campaign=campaign)
                    for i, (kind, spec) in enumerate(items)]
            session.add_all(rows)
            session.commit()
            for r in rows:
                session.refresh(r)
                session.expunge(r)
        self._wake.set()
        return rows

    def _count(self, session: Session) -> int:
        return int(session.exec(self._mine(select(func.count(QueueItem.id)))).one())

    def _shift(self, session: Session, start: int, stop: int | None, by: int) -> None:
        """Positions in [start, stop) (stop None: to the end) moved by ``by``, in SQL."""
        q = update(QueueItem).where(QueueItem.rig_name == self.lab.rig_name,
                                    QueueItem.position >= start)
        if stop is not None:
            q = q.where(QueueItem.position < stop)
        session.execute(q.values(position=QueueItem.position + by))

    def _order(self, session: Session) -> list[QueueItem]:
        """Every item of this rig in position order (run ones keep their place)."""
        return list(session.exec(self._mine(select(QueueItem)).order_by(
            QueueItem.position, QueueItem.id)).all())

    @staticmethod
    def _renumber(session: Session, order: list[QueueItem]) -> None:
        for i, row in enumerate(order):
            row.position = i
            session.add(row)

    def _get(self, session: Session, item_id: int) -> QueueItem:
        row = session.get(QueueItem, item_id) if 0 <= item_id < 2**53 else None
        if row is None or row.rig_name != self.lab.rig_name:
            raise NotFound(f"queue item {item_id} not found")
        return row

    def move(self, item_id: int, position: int) -> None:
        with self._lock, Session(self.lab.engine) as session:
            row = self._get(session, item_id)
            if row.status == "running":
                raise Conflict(f"queue item {item_id} is running")
            old, new = row.position, max(0, min(position, self._count(session) - 1))
            # The rows between move by one, in SQL (positions are 0..n-1).
            if new > old:
                self._shift(session, old + 1, new + 1, -1)
            elif new < old:
                self._shift(session, new, old, 1)
            row.position = new
            session.add(row)
            session.commit()

    def remove(self, item_id: int) -> None:
        with self._lock, Session(self.lab.engine) as session:
            row = self._get(session, item_id)
            if row.status == "running":
                raise Conflict(f"queue item {item_id} is running: pause now first")
            session.delete(row)
            session.commit()
            self._renumber(session, self._order(session))
            session.commit()

    def clear(self, which: str = "queued") -> int:
        """Remove the items not yet run (``queued``) or every item but the running one
        (``all``); returns how many."""
        with self._lock, Session(self.lab.engine) as session:
            rows = [r for r in self._order(session) if r.status != "running"
                    and (which == "all" or r.status == "queued")]
            for r in rows:
                session.delete(r)
            session.commit()
            self._renumber(session, self._order(session))
            session.commit()
            return len(rows)

    def requeue(self, item_id: int) -> QueueItem:
        """An item that ran (interrupted, failed, stopped, done) queued again in its place."""
        with self._lock, Session(self.lab.engine) as session:
            row = self._get(session, item_id)
            if row.status not in REQUEUEABLE:
                raise Conflict(f"queue item {item_id} is {row.status}; only an item that ran "
                               f"({', '.join(REQUEUEABLE)}) can be queued again")
            _queue_again(row)
            session.add(row)
            session.commit()
            session.refresh(row)
            session.expunge(row)
        self._wake.set()
        return row

    def requeue_interrupted(self) -> int:
        with self._lock, Session(self.lab.engine) as session:
            ids = [int(r.id) for r in self._order(session) if r.status == "interrupted"]
        for item_id in ids:
            self.requeue(item_id)
        return len(ids)

    # -- control (any thread) ----------------------------------------------------------------
    def run(self) -> str:
        """Start, or resume after a pause. Refused while the loop is latched in fault or
        e-stop: the operator clears the rig first (POST /api/resume), then the queue."""
        runner = service.runner_of(self.lab)
        if runner.state in (FAULT, ESTOP):
            raise Conflict(f"the loop is in {runner.state}: clear it first (POST /api/resume), "
                           "then resume the queue")
        with self._lock:
            self._pause_now.clear()
            self.state, self.reason = QueueState.RUNNING, None
        self._wake.set()
        return self.state

    def pause(self, now: bool = False, reason: str = "paused by the operator") -> str:
        """After the current item, or ``now``: the running trial is stopped (vented) and its
        item marked interrupted, to be re-queued."""
        with self._lock:
            if self.state in (QueueState.IDLE, QueueState.PAUSED) and not now:
                self.state, self.reason = QueueState.PAUSED, reason
                return self.state
            if now or self.current is None:
                self._pause_now.set()
                self.state, self.reason = QueueState.PAUSED, reason
            else:
                self.state, self.reason = QueueState.PAUSING, reason
        self._wake.set()
        return self.state

    def set_loop(self, on: bool) -> None:
        self.loop = bool(on)
        self._wake.set()

    # -- reading -----------------------------------------------------------------------------
    def items(self) -> list[QueueItem]:
        with Session(self.lab.engine) as session:
            rows = self._order(session)
            for r in rows:
                session.expunge(r)
            return rows

    def public(self) -> dict[str, Any]:
        # The state before the items: the queue's thread writes an item's end before it sets
        # the state idle, so a state read after the items could say idle beside an item still
        # running (seen in the suite: ['done', 'running'] with "idle"). Read first, an idle
        # state's items are all ended.
        state, reason, loop, current = self.state, self.reason, self.loop, self.current
        rows = self.items()
        items = [item_public(r) for r in rows]  # each spec parsed once
        queued = [i for i in items if i["status"] in ("queued", "running")]
        left = self._time_left(queued)
        return {
            "state": state, "reason": reason, "loop": loop,
            "current": current, "total": len(rows),
            "done": sum(r.status in ("done", "failed", "stopped", "interrupted") for r in rows),
            "queued": sum(r.status == "queued" for r in rows),
            "time_left_s": left, "rest_error_rad": self.rest_error_rad,
            "items": items}

    def _time_left(self, items: list[dict[str, Any]]) -> float | None:
        """From the mean of the finished items of each kind (a trial's timeout bounds it
        before any has finished); None when nothing is known. ``items``: item_public's."""
        total, known = 0.0, False
        for i in items:
            spec, kind = i["spec"], i["kind"]
            seen = self._durations.get(kind)
            if seen:
                total += sum(seen) / len(seen)
            elif kind == "wait":
                total += float(spec.get("seconds", 0.0))
            elif kind == "trial":
                total += float(spec.get("timeout_s") or self.lab.settings.default_timeout_s)
            else:
                continue
            known = True
        return round(total, 1) if known else None

    # -- the queue's thread ------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            if self.state != QueueState.RUNNING:
                if self.state == QueueState.PAUSING:
                    self.state = QueueState.PAUSED
                continue
            row = self._next()
            if row is None:
                if self.loop and self._restart_loop():
                    continue
                with self._lock:
                    if self.state == QueueState.RUNNING:
                        self.state, self.reason = QueueState.IDLE, "queue empty"
                continue
            try:
                self._execute(row)
            except Exception as exc:  # noqa: BLE001 - a bug must pause, not kill the queue
                log.exception("queue item %s failed", row.id)
                self._finish(row.id, "failed", None, f"{type(exc).__name__}: {exc}")
                self.pause(reason=f"item {row.id} failed: {exc}")
            finally:
                self.current = None
            with self._lock:
                if self.state == QueueState.PAUSING:
                    self.state = QueueState.PAUSED
            self._wake.set()

    def _next(self) -> QueueItem | None:
        with Session(self.lab.engine) as session:
            row = session.exec(self._mine(select(QueueItem)).where(
                QueueItem.status == "queued").order_by(QueueItem.position,
                                                       QueueItem.id)).first()
            if row is not None:
                row.status, row.started_at = "running", utcnow()
                session.add(row)
                session.commit()
                session.refresh(row)
                session.expunge(row)
                self.current = row.id
            return row

    def _restart_loop(self) -> bool:
        """Loop mode: every item that finished cleanly is queued again, in order."""
        with self._lock, Session(self.lab.engine) as session:
            rows = [r for r in self._order(session) if r.status == "done"]
            for r in rows:
                _queue_again(r)
                session.add(r)
            session.commit()
            return bool(rows)

    def _finish(self, item_id: int, status: str, outcome: str | None,
                message: str | None, trial_id: int | None = None) -> None:
        with Session(self.lab.engine) as session:
            row = session.get(QueueItem, item_id)
            if row is None:
                return  # removed meanwhile (only queued items can be; kept for safety)
            row.status, row.outcome, row.message = status, outcome, message
            if trial_id is not None:
                row.trial_id = trial_id
            row.ended_at = utcnow()
            session.add(row)
            session.commit()
            if row.started_at is not None and status == "done":
                self._durations.setdefault(row.kind, []).append(
                    (row.ended_at - row.started_at).total_seconds())
        self.lab.hub.publish_event("queue_item", trial_id, message, item_id=item_id,
                                   status=status, outcome=outcome, queue_state=self.state)

    def _execute(self, row: QueueItem) -> None:
        spec = json.loads(row.spec_json)
        self.lab.hub.publish_event("queue_item", None, None, item_id=row.id, status="running",
                                   outcome=None, queue_state=self.state)
        try:
            if row.kind == "wait":
                self._sleep(float(spec["seconds"]))
                self._finish(row.id, "done", None, None)
            elif row.kind == "rest":
                self._rest(RestSpec(**spec))
                self._finish(row.id, "done", None, None)
            else:
                t0 = self.clock()
                self._rest(self.rest)
                self._note_rest(row.id, self.clock() - t0)
                self._run_record(row, spec)
        except _Paused as why:
            self._finish(row.id, "interrupted", None, str(why))

    def _note_rest(self, item_id: int, seconds: float) -> None:
        with Session(self.lab.engine) as session:
            row = session.get(QueueItem, item_id)
            if row is not None:
                row.rest_s, row.start_error_rad = seconds, self.rest_error_rad
                session.add(row)
                session.commit()

    def _sleep(self, seconds: float) -> None:
        end = self.clock() + seconds
        while self.clock() < end:
            self._check_paused()
            time.sleep(min(self.poll_s, max(end - self.clock(), 0.0)))

    def _check_paused(self) -> None:
        if self._pause_now.is_set() or self._stop.is_set():
            raise _Paused(self.reason or "paused")
        runner = self.lab.runner
        if runner is not None and runner.state in (FAULT, ESTOP):
            reason = (runner.fault or {}).get("reason") or runner.state
            self.pause(now=True, reason=f"{runner.state}: {reason}")
            raise _Paused(f"{runner.state}: {reason}")

    def _rest(self, rest: RestSpec) -> None:
        """Vent, then wait until the arm is still (RestSpec); records how far the still arm is
        from the hanging arm's static shape (``rest_error_rad``, the paper's error norm)."""
        runner = service.runner_of(self.lab)
        self._check_paused()
        runner.set_open_loop(tuple(0.0 for _ in range(self.lab.n_muscles)))
        window: list[tuple[float, np.ndarray]] = []
        deadline = self.clock() + rest.timeout_s
        while True:
            self._check_paused()
            est = runner.latest_estimate
            now = self.clock()
            if est is not None and est.valid:
                window.append((now, np.asarray(est.theta_markers_rad, dtype=float)))
            window = [(t, th) for t, th in window if now - t <= rest.window_s]
            if window and now - window[0][0] >= 0.9 * rest.window_s and len(window) >= 6:
                half = len(window) // 2
                a = np.mean([th for _t, th in window[:half]], axis=0)
                b = np.mean([th for _t, th in window[half:]], axis=0)
                if float(np.max(np.abs(a - b))) <= rest.tolerance_rad:
                    hang = self.lab.shape(tuple(0.0 for _ in range(self.lab.n_muscles)))
                    self.rest_error_rad = float(np.linalg.norm(b - hang.theta_markers_rad))
                    return
            if now > deadline:
                raise _Paused(self._pause_from_thread(
                    f"the arm did not come to rest within {rest.timeout_s:g} s"))
            time.sleep(self.poll_s)

    def _pause_from_thread(self, reason: str) -> str:
        self.pause(now=True, reason=reason)
        return reason

    def _run_record(self, row: QueueItem, spec: dict[str, Any]) -> None:
        """Start the item's trial or sweep, wait for its record to end, and judge it."""
        try:
            if row.kind == "trial":
                body = TrialCreate.model_validate(spec)
                tid = service.start_trial_checked(self.lab, body).id
            else:
                tid, _total = service.start_calibration(
                    self.lab, CalibrationCreate.model_validate(spec))
        except (LabError, RunnerError, TimeoutError) as exc:
            reason = f"could not start: {exc}"
            self._finish(row.id, "failed", None, reason)
            self.pause(now=True, reason=f"item {row.id} {reason}")
            return
        with Session(self.lab.engine) as session:
            item = session.get(QueueItem, row.id)
            if item is not None:
                item.trial_id = tid
                session.add(item)
                session.commit()
        runner = service.runner_of(self.lab)
        while runner.running_trial_id == tid:
            if self._stop.is_set():
                # The server is stopping: the trial ends as the server's stop ends it, and
                # the item, still running in the records, is interrupted at the next start.
                return
            if self._pause_now.is_set():
                runner.stop_trial(tid)
                runner.set_open_loop(tuple(0.0 for _ in range(self.lab.n_muscles)))
                self._finish(row.id, "interrupted", "stopped", self.reason or "paused now",
                             tid)
                return
            time.sleep(self.poll_s)
        trial, _n = service.get_trial(self.lab, tid)
        if trial.status == "running" and self.lab.recorder is not None:
            self.lab.recorder.flush(5.0)
            trial, _n = service.get_trial(self.lab, tid)
        status = trial.status
        if status in ("aborted", "stopped", "interrupted"):
            # Any fault or e-stop (or an operator's stop) pauses the queue: only an operator
            # runs it again.
            why = trial.reason or status
            latched = runner.state if runner.state in (FAULT, ESTOP) else None
            self._finish(row.id, "failed", status, why, tid)
            self.pause(now=True, reason=(f"{latched}: " if latched else "")
                       + f"item {row.id}: trial {tid} {status}: {why}")
            return
        self._finish(row.id, "done", status, trial.reason, tid)


def _queue_again(row: QueueItem) -> None:
    """An item that ran, queued as new: what its run left (trial, outcome, rest) forgotten."""
    row.status, row.trial_id, row.outcome, row.message = "queued", None, None, None
    row.started_at = row.ended_at = row.rest_s = row.start_error_rad = None


def item_public(row: QueueItem) -> dict[str, Any]:
    return {"id": row.id, "position": row.position, "kind": row.kind,
            "spec": json.loads(row.spec_json), "status": row.status, "trial_id": row.trial_id,
            "outcome": row.outcome, "message": row.message, "campaign": row.campaign,
            "rest_s": row.rest_s, "start_error_rad": row.start_error_rad,
            "created_at": iso(row.created_at), "started_at": iso(row.started_at),
            "ended_at": iso(row.ended_at)}
