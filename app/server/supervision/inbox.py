"""What the loop publishes, delivered in the web process (``Inbox``, on the client's reader
thread): each period's snapshot to the telemetry hub and the period listeners, events, the
trial's samples and its end to the recorder, a sweep's progress to its callback, and the
replies to the calls that wait for them (app/server/supervision/loop_client.py).

Every message is a dataclass of app/loop/protocol.py, handled in one ``match``; the status
that comes with a message replaces the client's whole (``LoopClient.take_status``).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from typing import Any

import numpy as np

from app.loop import protocol as p
from app.loop.session import TrialEnd

__all__ = ["Inbox"]

log = logging.getLogger("softarm.loop")


class Inbox:
    def __init__(self, client: Any) -> None:
        self.client = client
        self.last_snap: dict | None = None
        self.last_command = np.zeros(client.n_muscles)
        self._pending: dict[int, tuple[threading.Event, list]] = {}
        self._lock = threading.Lock()

    # -- replies awaited -----------------------------------------------------------------------
    def expect(self, req: int) -> tuple[threading.Event, list]:
        """A reply to wait for: its event and the box it lands in, ``(ok, value)``."""
        done, box = threading.Event(), []
        with self._lock:
            self._pending[req] = (done, box)
        return done, box

    def forget(self, req: int) -> None:
        with self._lock:
            self._pending.pop(req, None)

    def answer(self, req: int, answer: tuple) -> None:
        with self._lock:
            pending = self._pending.get(req)
        if pending is not None:
            pending[1].append(answer)
            pending[0].set()

    def fail_pending(self, reason: str) -> None:
        """Every call still waiting is answered with ``reason`` (the loop stopped or was
        acted for): none waits for a reply that will not come."""
        from app.loop.protocol import RunnerError

        with self._lock:
            pending = list(self._pending.values())
        for done, box in pending:
            box.append((False, RunnerError(reason)))
            done.set()

    # -- the reader ----------------------------------------------------------------------------
    def read(self, link: Any, conn: Any) -> None:
        """Until the loop's end of the channel closes; then, unless this process stopped it,
        its death is acted for."""
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            except Exception:  # noqa: BLE001 - one message that cannot be read
                if conn.closed:  # closed under the read (a restart): the channel's end
                    break
                log.exception("loop: unreadable message")
                continue
            try:
                self.dispatch(msg)
            except Exception:  # noqa: BLE001 - a listener's bug is not the loop's death
                log.exception("loop: handling %s failed", type(msg).__name__)
        link.wait(2.0)
        if not self.client.stopping:
            self.client.guard.died(link)

    def dispatch(self, msg: Any) -> None:
        c = self.client
        match msg:
            case p.Period(snap=snap, status=status, estimate=estimate, view=view_meta):
                if c.dead is not None:
                    return  # a stopped loop's last words: this process's status stands
                c.take_status(status)
                if estimate is not None:
                    c.latest_estimate = estimate
                if view_meta is not None:
                    c.views.estimate_of(*view_meta)
                command = snap.get("command_kpa") if isinstance(snap, dict) else None
                if command is not None:
                    self.last_command = np.asarray(command, float) * 1e3
                self.last_snap = snap
                c.hub.publish_snapshot(snap)
                for fn in c.period_listeners:
                    try:
                        fn(snap)
                    except Exception:  # noqa: BLE001
                        log.exception("period listener failed")
            case p.Event(event=event, trial_id=tid, reason=reason, extra=extra):
                c.hub.publish_event(event, tid, reason, **extra)
            case p.SampleRow(period=period):
                if c.recorder is not None:
                    c.recorder.sample(period)
            case p.Progress(trial_id=tid, done=n_done, total=total):
                spec = c.specs.get(tid)
                progress = getattr(spec.procedure, "progress", None) if spec else None
                if progress is not None:
                    progress(n_done, total)
            case p.TrialEnded(end=end, procedure=procedure, events=events, status=status):
                c.take_status(status)
                self.trial_ended(end, procedure, events)
            case p.Reply(req=req, ok=ok, value=value, status=status):
                c.take_status(status)
                self.answer(req, (ok, value))
            case p.EStopDone(req=req, vented=vented, error=error, status=status):
                c.take_status(status)
                self.answer(req, (vented, error))
            case _:
                log.error("loop: unknown message %s", type(msg).__name__)

    def trial_ended(self, end: TrialEnd, procedure: Any, events: tuple) -> None:
        """A trial's end: its procedure's final state adopted into this process's spec, the
        end recorded, then its events announced and the listeners told."""
        c = self.client
        spec = c.specs.pop(end.trial_id, None)
        if spec is not None and procedure is not None:
            _adopt(spec.procedure, procedure)
        if spec is not None and spec.end_record is not None:
            end = dataclasses.replace(end, more=spec.end_record)
        hub = c.hub

        def announce() -> None:
            for ev in events:
                hub.publish_event(ev.event, ev.trial_id, ev.reason, **ev.extra)

        if c.recorder is not None:
            c.recorder.trial_ended(end, after=announce)
        else:
            announce()
        for fn in c.trial_end_listeners:
            try:
                fn(end.trial_id, end.status)
            except Exception:  # noqa: BLE001
                log.exception("trial-end listener failed")


def _adopt(local: Any, ended: Any) -> None:
    """A procedure's final state, as it came back from the loop, into this process's own
    procedure object (its ``end_record`` reads it), keeping what stays here (a sweep's
    ``progress`` callback)."""
    kept = {k: getattr(local, k) for k in ("progress",) if hasattr(local, k)}
    for name, value in vars(ended).items():
        if name not in kept:
            setattr(local, name, value)
