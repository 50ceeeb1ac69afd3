"""The loop's states, the moves between them and what entering a latched state does (issue
33: a state machine, the enum everywhere). ``IDLE`` holds the operator's setpoints;
``RUNNING`` runs a procedure; ``FAULT`` and ``ESTOP`` are vented and latched until an
operator resumes.

A move the table does not allow is a bug of the loop's, raised at once, never a silent
change: e.g. nothing leaves ``ESTOP`` but a resume, and a fault never overwrites an e-stop.
Entering ``FAULT`` or ``ESTOP`` vents first (bounded: a frozen board must not hold the
loop's period, by which the web process judges the loop), then aborts the running trial with
the reason, which says what was done (vented, or why the vent is not confirmed).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from app.loop import snapshot as wire
from app.loop.protocol import ESTOP, FAULT, IDLE, RUNNING, LoopState

__all__ = ["LoopMachine", "IllegalMove", "MOVES"]

log = logging.getLogger("softarm.loop")

# state -> the states it may move to (a move to itself is a no-op and always allowed).
MOVES: dict[LoopState, frozenset[LoopState]] = {
    IDLE: frozenset({RUNNING, FAULT, ESTOP}),
    RUNNING: frozenset({IDLE, FAULT, ESTOP}),
    FAULT: frozenset({IDLE, ESTOP}),  # resume; an e-stop pressed while faulted
    ESTOP: frozenset({IDLE}),  # resume only
}


class IllegalMove(RuntimeError):
    """A move between states that MOVES does not allow (a bug, not an operator's error)."""


def _vent_not_confirmed(exc: BaseException) -> str:
    """A failed vent in a fault's or an e-stop's reason (the log has the traceback)."""
    return (f"The vent was sent but the board did not confirm it ({exc}): its pressures "
            "stand until it reads the vent or its own watchdog vents it.")


class LoopMachine:
    """The state, the latched reason (``fault``: {"reason", "at"} in FAULT and ESTOP) and
    whether the vent on latching was confirmed (``vented``). ``vent``: the bounded vent
    (core/devices/board_link.py); ``publish(event, trial_id, reason)``: the loop's events;
    ``abort(reason)``: end the running trial, if any, ``aborted``."""

    def __init__(self, vent: Callable[[], None] | None = None,
                 publish: Callable[..., None] | None = None,
                 abort: Callable[[str], None] | None = None) -> None:
        self.state: LoopState = IDLE
        self.fault: dict[str, str] | None = None
        self.vented = False
        self._vent = vent or (lambda: None)
        self._publish = publish or (lambda *a: None)
        self._abort = abort or (lambda reason: None)

    @property
    def latched(self) -> bool:
        return self.state in (FAULT, ESTOP)

    @property
    def armed(self) -> bool:
        """The board may be commanded (idle setpoints or a procedure)."""
        return self.state in (IDLE, RUNNING)

    def move(self, new: LoopState, reason: str | None = None) -> None:
        """Move to ``new``; entering FAULT or ESTOP latches ``reason``, IDLE clears it."""
        new = LoopState(new)
        if new != self.state and new not in MOVES[self.state]:
            raise IllegalMove(f"the loop cannot move from {self.state} to {new}")
        self.state = new
        if new in (FAULT, ESTOP):
            self.fault = {"reason": reason or str(new), "at": wire.now_iso()}
        elif new == IDLE:
            self.fault = None

    # -- entering the latched states (loop thread) -------------------------------------------
    def _vent_latched(self) -> str | None:
        """Vent; None when confirmed, else the words for the reason."""
        try:
            self._vent()
            self.vented = True
            return None
        except Exception as exc:  # noqa: BLE001
            log.exception("vent on fault failed")
            self.vented = False
            return _vent_not_confirmed(exc)

    def enter_fault(self, reason: str, cause: Callable[[], str | None] | None = None) -> None:
        """Vent, abort the running trial with ``reason``, latch FAULT. ``cause``: asked for
        what lies behind a device's fault (the twin's exit; it may wait briefly for it)."""
        if self.latched and self.vented:
            return  # vented when it latched, and commanded nothing since
        failed = self._vent_latched()
        if self.latched:
            return  # a fault never overwrites an e-stop (or the first fault's reason)
        # A reason that names the twin already says what happened; asking the supervisor
        # would wait for an exit that a stopped (not dead) twin never makes.
        if cause is not None and "digital twin" not in reason:
            try:
                why = cause()
            except Exception:  # noqa: BLE001 - the fault stands without its context
                log.exception("fault context failed")
                why = None
            if why and why not in reason:
                reason = f"{why}: {reason}"
        # The reason says what was done, as the log does (issue 35): the causes' own words
        # claim no vent.
        said = reason.replace(" The board was vented.", "").rstrip()
        said += "" if said.endswith((".", "!", "?")) else "."  # two sentences, not one run on
        reason = f"{said} {failed or 'The board was vented.'}"
        log.warning("fault: %s", reason)
        self.move(FAULT, reason)
        self._abort(reason)
        self._publish("fault", None, reason)

    def enter_estop(self, reason: str) -> None:
        failed = self._vent_latched()
        if failed is not None:
            reason = f"{reason}. {failed}"
        # ESTOP before the trial's end: its listeners (the queue) see a latched loop.
        self.move(ESTOP, reason)
        self._abort(reason)
        self._publish("estop", None, reason)
