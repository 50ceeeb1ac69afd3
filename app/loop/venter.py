"""The e-stop's own thread to the board, so that stopping never waits on the loop thread.

The e-stop is answered with what was done (issue 33): ``vent`` returns once the board took
the vent, or says why it cannot say so (not within the caller's wait, or the vent failed).
A serial board may be mid-exchange with the loop thread when the e-stop comes; this thread
queues the vent behind that exchange, and the caller (perhaps the event loop) waits only
``wait_s``. The loop thread then records the e-stop and vents again.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

__all__ = ["EStopVenter"]

log = logging.getLogger("softarm.loop")


class EStopVenter:
    """``board``: a callable giving the rig's board now (a restarted twin swaps it)."""

    def __init__(self, board: Callable[[], Any], stop: threading.Event) -> None:
        self._board = board
        self._stop = stop
        self._wanted = threading.Event()
        self._done = threading.Event()
        self._error: str | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="softarm-vent", daemon=True)
        self._thread.start()

    def vent(self, wait_s: float) -> tuple[bool, str | None]:
        """(True, None) once the board took the vent; (False, why) otherwise."""
        thread = self._thread
        if thread is None or not thread.is_alive():
            return self._vent_here()
        self._done.clear()
        self._error = None
        self._wanted.set()
        if not self._done.wait(wait_s):
            return False, (f"the vent was not confirmed by the board within "
                           f"{wait_s * 1e3:.0f} ms")
        error = self._error
        return error is None, error

    def _vent_here(self) -> tuple[bool, str | None]:
        try:
            self._board().vent()
            return True, None
        except Exception as exc:  # noqa: BLE001 - said to the caller; the loop vents again
            log.exception("vent on e-stop failed")
            return False, f"the vent failed: {exc}"

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._wanted.wait(0.5):
                continue
            self._wanted.clear()
            ok, error = self._vent_here()
            self._error = None if ok else error
            self._done.set()
