"""The web process acting for its control loop when the loop cannot (issue 33: safety that
holds across the boundary): ``LoopGuard``, one per ``LoopClient``.

- It watches the loop's heartbeat (app/server/supervision/watchdog.py ``stalled``): no
  period for ``stall_s`` (stopped, starved, deadlocked) and it takes over.
- It judges this process's own health checks (a twin it did not start) and reports a fault to
  the loop, which vents and records it.
- It takes over when the loop died, stalled or did not confirm an e-stop: the link stops the
  loop for good (nothing it queued is carried out), the board is vented through this side's
  own handle, a running trial ends ``aborted`` with the reason, and the status shows ``fault``
  (``estop`` for an e-stop) in words that say what was done and what failed. The operator's
  resume starts the loop again (``restart``).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from typing import Any

from app.loop import protocol as p
from app.loop import snapshot as wire
from app.loop.protocol import ESTOP, FAULT, IDLE, RUNNING, LoopState, RunnerError
from app.loop.session import TrialEnd
from app.server.supervision.watchdog import WatchHolds, stalled

# How long a resume waits for the loop it replaces to have ended. A killed process ends at
# once; a loop thread stopped inside a period ends when its device call returns (a serial
# read's timeout, well under a second).
OLD_LOOP_END_S = 5.0

__all__ = ["LoopGuard"]

log = logging.getLogger("softarm.loop")


class LoopGuard:
    def __init__(self, client: Any) -> None:
        self.client = client
        self._dead_lock = threading.Lock()  # one take-over at a time (stall, e-stop, death)
        self._restart_lock = threading.Lock()
        self._watching = False
        self._watch_lock = threading.Lock()  # the watch's start against its end
        self._holds = WatchHolds()  # the watch's own holds (for a loop thread of this process)

    def watch(self) -> None:
        """Start the watch (and the health checks, when there are any), once per client and
        again after a stop (the watch ends with its client's stop)."""
        with self._watch_lock:
            if self._watching:
                return
            self._watching = True
        threading.Thread(target=self._watch, name="softarm-loop-watch", daemon=True).start()
        if self.client.health_checks:
            threading.Thread(target=self._check_health, name="softarm-loop-health",
                             daemon=True).start()

    def _check_health(self) -> None:
        """Checks of this process (a twin it did not start): a reason is reported to the loop
        once while the loop is armed (it vents and records the fault)."""
        c = self.client
        reported: str | None = None
        while not c.stopping:
            if c.state in (IDLE, RUNNING) and c.dead is None:
                reason = next((r for r in (check() for check in c.health_checks)
                               if r is not None), None)
                if reason is not None and reason != reported:
                    c.report_fault(reason)
                reported = reason
            elif c.state not in (IDLE, RUNNING):
                reported = None
            time.sleep(c.dt)

    def _watch(self) -> None:
        """The loop judged by its periods: the heartbeat is read fresh, so a wait of this
        process for a CPU or the GIL delays the judgement but never makes a live loop look
        stalled."""
        step = min(0.02, self.client.stall_s / 5)
        while True:
            asleep_at = time.monotonic()
            time.sleep(step)
            self._holds.slept(asleep_at, step, time.monotonic())
            with self._watch_lock:
                # The client stopped (the server's shutdown): the watch ends with it. It ran
                # forever before, one thread per server waking at 50 Hz and keeping its lab
                # alive: the test suite's process held over a hundred of them.
                if self.client.stopping:
                    self._watching = False
                    return
            try:
                self._look()
            except Exception:  # noqa: BLE001 - the watch must outlive any one look
                log.exception("loop watch: one look failed")

    def _look(self) -> None:
        c = self.client
        hb, link = c.heartbeat, c.link
        if c.stopping or c.dead is not None or hb is None or link is None:
            return
        holds = self._holds if getattr(link, "same_process", False) else None
        why = stalled(hb, link, c.ready_at, c.stall_s, c.loop_tid, holds)
        if why is not None:
            self.take_over(why, FAULT, link=link, unless_dead=True)

    def died(self, link: Any) -> None:
        self.take_over(f"{link.name} died (pid {link.pid}, exit code {link.poll()})", FAULT,
                       link=link, unless_dead=True)

    def take_over(self, reason: str, state: LoopState, link: Any = None,
                  unless_dead: bool = False) -> Any:
        """Act for the loop: stop it, vent from here, abort its trial, show ``state``. Once
        dead, a later e-stop vents again and shows ``estop``. Returns the EStopOutcome, or
        None where there was nothing to act for."""
        from app.server.supervision.loop_client import EStopOutcome

        c = self.client
        with self._dead_lock:
            if unless_dead and c.dead is not None:
                return None  # stopped by this process (a stall, an e-stop): acted for
            if link is not None and c.link is not None and link is not c.link:
                return None  # a look at a loop already replaced by a restart
            link = link if link is not None else c.link
            first = c.dead is None
            if link is not None and link.poll() is None:
                link.kill()
            vented, how = link.vent(c.boot) if link is not None else (False, "no loop")
            done = ("The board was vented by the web process" if vented else
                    f"The web process could not vent the board ({how}); its watchdog vents "
                    "a board that hears no command")
            words = f"{reason}. {done}; press Resume to start the control loop again"
            tid = c.status.trial_id if first else None
            if first:
                c.dead = words
            c.status = dataclasses.replace(c.status, state=state, trial_id=None,
                                           fault={"reason": words, "at": wire.now_iso()})
            log.error("%s", words)
        if first:
            c.inbox.fail_pending(words)
            if tid is not None:
                # The procedure's state died with the loop: no end_record (its summary).
                spec = c.specs.get(tid)
                if spec is not None:
                    c.specs[tid] = dataclasses.replace(spec, end_record=None)
                end = TrialEnd(tid, "aborted", words, None, None,
                               c.inbox.last_command.copy())
                c.inbox.trial_ended(end, None, (p.Event("trial_aborted", tid, words),))
        c.hub.publish_event("estop" if state == ESTOP else "fault", None, words)
        last = c.inbox.last_snap
        if isinstance(last, dict):
            # The last word on the loop until it runs again: the state, no trial, no command,
            # and no measured pressure (nothing reads the board now: a stale reading would
            # look like a pressure still held).
            snap = {k: v for k, v in last.items() if k != "seq"}
            snap.update(state=str(state), fault=c.status.fault, trial=None,
                        command_kpa=[0.0] * c.n_muscles, measured_kpa=None)
            c.hub.publish_snapshot(snap)
        return EStopOutcome(vented, "web", words)

    def restart(self) -> None:
        """The operator's resume of a loop this process acted for: a new one, on the boot as
        it is now (a calibration's model, a restarted twin's devices, the gains)."""
        from app.server.supervision.loop_client import LoopProcessError

        c = self.client
        with self._restart_lock:
            if c.dead is None:
                return
            old = c.link
            if old is not None and not old.wait(OLD_LOOP_END_S):
                # A loop thread held in a device call cannot be killed, and it still holds the
                # rig's devices (a serial port is locked to one opener): a new loop would fail
                # to open them. Say so, and keep the fault; the board was vented at take-over.
                raise RunnerError(
                    f"{old.who} has not ended {OLD_LOOP_END_S:g} s after it was stopped: it "
                    "still holds the rig's devices, so no new loop was started; press Resume "
                    "again once it ends (or restart the server)")
            log.warning("starting the control loop again (%s)", c.dead)
            c.close_channel()
            c.boot = dataclasses.replace(c.boot, controller_config=c.controller.config)
            try:
                c.start()
            except LoopProcessError as exc:
                raise RunnerError(str(exc)) from exc
