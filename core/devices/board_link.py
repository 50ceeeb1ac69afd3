"""The control loop's link to its pressure board: one exchange a period, the bounded vent, and
the board's faults in an operator's words.

The loop (app/loop/runner.py) keeps pacing, the state and the fault rules; this keeps what is
the board's: a board with a pipelined exchange (SerialBoard: ``submit``/``collect``) gets one
write a period and its reply is awaited after the write, until the period's end, so that the
wire and the board's (or the twin's) scheduling are not in the step; an older board's
``set_pressures`` and ``read`` run back to back. The board is read in every state, so that
after a vent the operator sees the pressure fall. The rig's board may be swapped (a restarted
twin's): the link always talks to ``rig.board``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from core.devices.base import BoardFault, BoardReading

__all__ = ["BoardLink", "Exchange", "fault_words"]


@dataclass(frozen=True)
class Exchange:
    """One period's exchange: the reading (None when none came), the first fault in an
    operator's words (None: none), and when the command went out (``time.perf_counter``)."""

    reading: BoardReading | None
    fault: str | None
    written: float


def fault_words(exc: BoardFault | str) -> str:
    """A board fault in an operator's words, with what to do (the driver's words after)."""
    text = str(exc)
    if text.startswith("link"):
        return (f"board fault: {text}. The board stopped answering; its own watchdog vents "
                "it. Check the USB cable and that no other program holds the port, then "
                "press Resume")
    if "overpressure" in text:
        return (f"board fault: {text}. A muscle's pressure passed its limit and the board "
                "vented; check the regulator and the muscle's limit in the rig file, then "
                "press Resume")
    if "watchdog" in text:
        return (f"board fault: {text}. The board heard no command in time and vented; "
                "press Resume to re-arm")
    return f"board fault: {text}"


class BoardLink:
    def __init__(self, rig: Any, dt: float) -> None:
        self.rig = rig
        self.dt = float(dt)

    @property
    def board(self) -> Any:
        return self.rig.board

    def exchange(self, command_pa: tuple[float, ...] | None, period_end: float,
                 check_status: bool = True) -> Exchange:
        """Write ``command_pa`` (None: write nothing, read only), then read the board back.
        ``check_status``: a reading's latched fault (``board.status()``) counts too."""
        board = self.board
        fault: str | None = None
        reading: BoardReading | None = None
        if getattr(board, "pipelined", None) is not None:
            try:
                board.submit(command_pa)
            except BoardFault as exc:
                fault = fault_words(exc)
            written = time.perf_counter()
            try:
                reading = board.collect(period_end)
            except BoardFault as exc:
                fault = fault or fault_words(exc)
        else:
            if command_pa is not None:
                try:
                    board.set_pressures(command_pa)
                except BoardFault as exc:
                    fault = fault_words(exc)
            written = time.perf_counter()
            try:
                reading = board.read()
            except BoardFault as exc:
                fault = fault or fault_words(exc)
        if reading is not None and check_status and fault is None:
            status = board.status()
            if status.fault:
                fault = fault_words(status.fault)
        return Exchange(reading, fault, written)

    def vent_now(self) -> None:
        """Vent without waiting long: a board with a pipelined exchange gets the VENT on the
        wire at once and its answer awaited for a few periods only (a board that does not
        answer then is not answering: its link counts as down and its watchdog vents it), so
        that a fault is reported at once even when the board, or the twin, is frozen, and the
        loop's period is not held (the web process judges the loop by its periods)."""
        board = self.board
        if getattr(board, "pipelined", None) is not None:
            board.vent(timeout_s=max(0.1, 2 * self.dt))
        else:
            board.vent()
