"""The loop's states and the moves between them (issue 33: a state machine, the enum
everywhere). ``IDLE`` holds the operator's setpoints; ``RUNNING`` runs a procedure; ``FAULT``
and ``ESTOP`` are vented and latched until an operator resumes.

A move the table does not allow is a bug of the loop's, raised at once, never a silent
change: e.g. nothing leaves ``ESTOP`` but a resume, and a fault never overwrites an e-stop.
"""

from __future__ import annotations

from app.loop import snapshot as wire
from app.loop.protocol import ESTOP, FAULT, IDLE, RUNNING, LoopState

__all__ = ["LoopMachine", "IllegalMove", "MOVES"]

# state -> the states it may move to (a move to itself is a no-op and always allowed).
MOVES: dict[LoopState, frozenset[LoopState]] = {
    IDLE: frozenset({RUNNING, FAULT, ESTOP}),
    RUNNING: frozenset({IDLE, FAULT, ESTOP}),
    FAULT: frozenset({IDLE, ESTOP}),  # resume; an e-stop pressed while faulted
    ESTOP: frozenset({IDLE}),  # resume only
}


class IllegalMove(RuntimeError):
    """A move between states that MOVES does not allow (a bug, not an operator's error)."""


class LoopMachine:
    """The state, the latched reason (``fault``: {"reason", "at"} in FAULT and ESTOP) and
    whether the vent on latching was confirmed (``vented``)."""

    def __init__(self) -> None:
        self.state: LoopState = IDLE
        self.fault: dict[str, str] | None = None
        self.vented = False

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
