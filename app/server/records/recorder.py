"""The one writer thread for the loop's records: samples in batches, trial ends in order.

The loop thread only puts plain tuples on a queue. The writer inserts samples at least every
``flush_s`` (so a crash loses at most that much) and applies a trial's end after its samples,
so a finished trial's record is complete when its end is visible. A trial's end may carry a
callback run once its row is written (the runner announces the end then, so a client that
rereads the records on the announcement finds the trial ended, not still running).

A database that cannot be written (disk full, a file-size limit, a read-only or vanished file)
is never silent: the first failed write sets ``failure`` (the reason, "records: cannot write
the database: ...") and calls ``on_failure`` once (the lab faults the loop: vent, abort the
trial with that reason). What failed is kept, in order, and retried every ``flush_s``: samples
(up to ``max_pending_rows``, the oldest dropped beyond and counted in ``lost``), then the
trials' ends, which ``unwritten_end`` shows meanwhile. The first retry that succeeds with
nothing left clears ``failure``.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from sqlalchemy import insert, update
from sqlalchemy.engine import Engine

from app.loop import snapshot as wire
from app.server.api.errors import database_failure
from app.server.records.db import Sample, Trial, utcnow, vector_json
from app.server.records.three_d import estimate_columns

if TYPE_CHECKING:
    from app.loop.runner import PeriodSample, TrialEnd

__all__ = ["Recorder"]

log = logging.getLogger("softarm.recorder")

_STOP = object()


class Recorder:
    def __init__(self, engine: Engine, flush_s: float = 0.5,
                 max_pending_rows: int = 20_000) -> None:
        self.engine = engine
        self.flush_s = flush_s
        self.max_pending_rows = max_pending_rows
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="softarm-recorder", daemon=True)
        self._idle = threading.Event()
        self.written = 0
        self.errors = 0
        self.lost = 0  # sample rows dropped while the database could not take them
        self.failure: str | None = None
        self.on_failure: Callable[[str], None] | None = None
        # What failed to be written, retried in this order: samples, then ends (by trial id,
        # the fields of several ends of one trial merged). The ends are read by other threads.
        self._pending_rows: list[dict[str, Any]] = []
        self._ends_lock = threading.Lock()
        self._pending_ends: dict[int, dict[str, Any]] = {}
        # Trials whose record says ``dimension`` 3 (set with their first 3D sample's write).
        self._three_d: set[int] = set()

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._q.put(_STOP)
        self._thread.join(timeout_s)

    # -- called from the loop thread (never blocks) ------------------------------------------
    def sample(self, period: PeriodSample) -> None:
        """A period of a trial, as its samples row (built here, in the caller's thread: the
        row holds plain values, not the loop's arrays)."""
        self._q.put(("sample", sample_row(period)))

    def trial_ended(self, end: TrialEnd, after: Callable[[], None] | None = None) -> None:
        """A trial's end as its record's fields; ``after`` as for end_trial; ``end.more``
        (the spec's further fields) is called here, on the writer thread."""
        self.end_trial(end.trial_id, {
            "status": str(end.status),
            "reason": end.reason,
            "ended_at": utcnow(),
            "time_to_converge_s": end.time_to_converge_s,
            "final_error": wire.num(end.final_error),
            "final_pressure_pa_json": vector_json(end.final_pressure_pa),
        }, after=after, more=end.more)

    def end_trial(self, trial_id: int, fields: dict[str, Any],
                  after: Callable[[], None] | None = None,
                  more: Callable[[], dict[str, Any]] | None = None) -> None:
        """Queue a trial's end; ``more()``, when given, adds fields on the writer thread
        before it is written (a failure is logged and leaves them out); ``after()`` runs on the
        writer thread once it is written (or failed to be: the announcement must not be lost
        with the row)."""
        self._q.put(("end", trial_id, fields, after, more))

    def unwritten_end(self, trial_id: int) -> dict[str, Any] | None:
        """The fields of this trial's end that the database has not taken yet (None when
        there are none): the record as it will be once the disk takes it."""
        with self._ends_lock:
            fields = self._pending_ends.get(trial_id)
            return None if fields is None else dict(fields)

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything queued so far is written (tests, shutdown)."""
        done = threading.Event()
        self._q.put(("barrier", done))
        return done.wait(timeout_s)

    # -- writer thread -----------------------------------------------------------------------
    def _run(self) -> None:
        batch: list[dict[str, Any]] = []
        deadline = time.monotonic() + self.flush_s
        while True:
            timeout = max(deadline - time.monotonic(), 0.0)
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is _STOP:
                self._write_samples(batch)
                self._drain_ends()
                if self.failure is not None:
                    with self._ends_lock:
                        ends = sorted(self._pending_ends)
                    log.error("stopping with records unwritten (%s): %d samples, the ends of "
                              "trials %s; a restart marks those trials interrupted",
                              self.failure, len(self._pending_rows), ends)
                return
            if item is not None:
                kind = item[0]
                if kind == "sample":
                    batch.append(item[1])
                    if time.monotonic() < deadline:
                        continue
                elif kind == "end":
                    self._write_samples(batch)
                    batch = []
                    self._write_end(item[1], self._with_more(item[1], item[2], item[4]))
                    self._announce(item[3])
                elif kind == "barrier":
                    self._write_samples(batch)
                    batch = []
                    item[1].set()
            if time.monotonic() >= deadline:
                self._write_samples(batch)
                batch = []
                if self.failure is not None:
                    self._retry_ends()
                deadline = time.monotonic() + self.flush_s

    def _drain_ends(self) -> None:
        """After the stop: trial ends queued behind it are still written and announced."""
        while True:
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                return
            if isinstance(item, tuple) and item[0] == "end":
                self._write_end(item[1], self._with_more(item[1], item[2], item[4]))
                self._announce(item[3])

    @staticmethod
    def _with_more(trial_id: int, fields: dict[str, Any],
                   more: Callable[[], dict[str, Any]] | None) -> dict[str, Any]:
        if more is None:
            return fields
        try:
            return {**fields, **more()}
        except Exception:  # noqa: BLE001 - the end is written without its extras
            log.exception("the end record of trial %d failed", trial_id)
            return fields

    @staticmethod
    def _announce(after: Callable[[], None] | None) -> None:
        if after is None:
            return
        try:
            after()
        except Exception:  # noqa: BLE001 - the writer must outlive a listener
            log.exception("trial-end announcement failed")

    def _write_samples(self, batch: list[dict[str, Any]]) -> bool:
        """Write what failed before, then ``batch``; True when nothing is left unwritten."""
        rows = self._pending_rows + batch if self._pending_rows else list(batch)
        batch.clear()
        if not rows:
            return True
        new_3d = {r["trial_id"] for r in rows if r.get("rotvec_markers_json") is not None
                  and r["trial_id"] not in self._three_d}
        try:
            with self.engine.begin() as conn:
                conn.execute(insert(Sample.__table__), rows)
                if new_3d:  # the trial is on a 3D rig: its record says so (issue 38)
                    t = Trial.__table__
                    conn.execute(update(t).where(t.c.id.in_(sorted(new_3d)))
                                 .values(dimension=3))
        except Exception as exc:  # noqa: BLE001 - the writer must outlive a bad batch
            self.errors += 1
            over = len(rows) - self.max_pending_rows
            if over > 0:
                self.lost += over
                rows = rows[over:]
            self._pending_rows = rows
            self._failed(exc, f"could not write {len(rows)} samples")
            return False
        self.written += len(rows)
        self._three_d |= new_3d
        self._pending_rows = []
        self._maybe_recovered()
        return True

    def _write_end(self, trial_id: int, fields: dict[str, Any]) -> None:
        with self._ends_lock:
            if trial_id in self._pending_ends:  # an earlier end of this trial waits: keep order
                self._pending_ends[trial_id].update(fields)
                return
        if self._pending_rows or not self._update_trial(trial_id, fields):
            # Its samples come first; the end waits for them (and for the disk).
            with self._ends_lock:
                self._pending_ends.setdefault(trial_id, {}).update(fields)

    def _update_trial(self, trial_id: int, fields: dict[str, Any]) -> bool:
        try:
            with self.engine.begin() as conn:
                conn.execute(update(Trial.__table__).where(Trial.__table__.c.id == trial_id)
                             .values(**fields))
        except Exception as exc:  # noqa: BLE001
            self.errors += 1
            self._failed(exc, f"could not end trial {trial_id}")
            return False
        return True

    def _retry_ends(self) -> None:
        if self._pending_rows and not self._write_samples([]):
            return
        while True:
            with self._ends_lock:
                if not self._pending_ends:
                    break
                trial_id, fields = next(iter(self._pending_ends.items()))
                fields = dict(fields)
            if not self._update_trial(trial_id, fields):
                return
            with self._ends_lock:
                # Fields that came while it was written stay for the next round.
                now = self._pending_ends.get(trial_id)
                if now == fields:
                    del self._pending_ends[trial_id]
        self._maybe_recovered()

    def _failed(self, exc: BaseException, what: str) -> None:
        reason = database_failure(exc)
        first = self.failure is None
        self.failure = reason
        if not first:
            return
        log.error("%s: %s", what, reason)
        if self.on_failure is not None:
            try:
                self.on_failure(reason)
            except Exception:  # noqa: BLE001 - the writer must outlive a listener
                log.exception("records failure listener failed")

    def _maybe_recovered(self) -> None:
        if self.failure is None or self._pending_rows:
            return
        with self._ends_lock:
            if self._pending_ends:
                return
        log.warning("records: the database takes writes again (%d sample rows lost)",
                    self.lost)
        self.failure = None


def sample_row(p: PeriodSample) -> dict[str, Any]:
    """The ``samples`` row of one period (app.server.records.db.Sample's columns)."""
    num, est, out = wire.num, p.estimate, p.output
    theta = est.theta_markers_rad if est is not None and est.valid else None
    return {
        "trial_id": p.trial_id,
        "k": p.k,
        "t_s": p.t_s,
        "error_norm": num(out.error_norm) if out is not None else None,
        "command_pa_json": vector_json(p.command_pa),
        "measured_pa_json": vector_json(p.reading.measured_pa) if p.reading else None,
        "gain_json": vector_json(out.qp.gain)
        if out is not None and out.qp is not None and out.qp.solved else None,
        "residual": num(out.qp.realizability_residual)
        if out is not None and out.qp is not None else None,
        "markers_found": est.found if est is not None else 0,
        "theta_markers_json": None if theta is None else
        "[" + ",".join(f"{v:.6f}" for v in theta) + "]",
        # A tracking trial's target this period (core.trajectory.TargetSample); None otherwise.
        "target_theta_markers_json": None if p.target is None else
        "[" + ",".join(f"{float(v):.6f}" for v in p.target.theta_markers_rad) + "]",
        "controller_json": controller_record_json(getattr(p, "controller_record", None)),
        # A 3D estimate's markers (issue 38, migration 0009); null for a planar one.
        **estimate_columns(est),
    }


# A named controller's per-period record is "small" (docs/controllers.md): at 30 Hz a
# 2 KiB record is 60 KB/s of rows. A bigger one is kept as a note that says so, never a
# lost sample.
CONTROLLER_RECORD_MAX_CHARS = 2048


def controller_record_json(record: Any) -> str | None:
    """A named controller's record of one period as the ``samples.controller_json`` text."""
    if not record:
        return None
    text = json.dumps(wire.plain(record), separators=(",", ":"), allow_nan=False)
    if len(text) > CONTROLLER_RECORD_MAX_CHARS:
        text = json.dumps({"_dropped": f"the controller's record was {len(text)} characters "
                                        f"(more than {CONTROLLER_RECORD_MAX_CHARS})"})
    return text
