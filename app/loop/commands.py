"""The loop thread's command queue: functions that other threads hand to the loop thread,
carried out at the start of its next period, each only before its deadline.

Why a queue and not a lock: the loop owns the rig and its state, and a period must never
wait on a web request. A command is a small function run between two periods; its caller
waits on a future for the answer. The deadline (host monotonic clock, app/loop/protocol.py)
is checked on the loop thread just before the function runs: a caller that gave up (its
request got a 503) is never acted for later, whatever held the command (a starved loop).
"""

from __future__ import annotations

import concurrent.futures
import logging
import queue
import time
from collections.abc import Callable
from typing import Any

from app.loop.protocol import DeadlinePassed, RunnerError

__all__ = ["CommandQueue"]

log = logging.getLogger("softarm.loop")

# How much longer than the deadline a caller waits for the answer of a command the loop
# began in time (its function runs, then the future is set).
_ANSWER_GRACE_S = 0.5


class CommandQueue:
    """``call`` (any thread: wait for the answer), ``post`` (any thread: no answer),
    ``run_due`` (the loop thread, once per period) and ``fail_pending`` (the loop's end)."""

    def __init__(self) -> None:
        self._items: queue.SimpleQueue = queue.SimpleQueue()

    def call(self, fn: Callable[[], Any], deadline: float) -> Any:
        """``fn``'s result (or its exception) once the loop thread ran it. TimeoutError when
        it did not begin before ``deadline``; it is then never carried out."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._items.put((fn, fut, deadline))
        try:
            return fut.result(timeout=max(0.0, deadline - time.monotonic()) + _ANSWER_GRACE_S)
        except concurrent.futures.TimeoutError:
            # Not begun by now it never will be (the deadline passed): no late action.
            fut.cancel()
            raise TimeoutError("the control loop did not run the command before its "
                               "deadline; it was not carried out") from None

    def post(self, fn: Callable[[], Any]) -> None:
        """Run ``fn`` at the next period; nobody waits (an e-stop's record, a reported fault).
        Its failure is logged."""
        self._items.put((fn, None, None))

    def run_due(self) -> None:
        """Carry out every queued command whose deadline has not passed (loop thread)."""
        while True:
            try:
                fn, fut, deadline = self._items.get_nowait()
            except queue.Empty:
                return
            if deadline is not None and time.monotonic() > deadline:
                if fut is not None and fut.set_running_or_notify_cancel():
                    fut.set_exception(DeadlinePassed(
                        "the command reached the loop after its deadline; not carried out"))
                continue
            if fut is None:
                try:
                    fn()
                except Exception:  # noqa: BLE001 - nobody waits for it: the log says
                    log.exception("loop command failed")
                continue
            if not fut.set_running_or_notify_cancel():
                continue  # its caller gave up
            try:
                fut.set_result(fn())
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                fut.set_exception(exc)

    def fail_pending(self) -> None:
        """The loop stopped: every waiting caller is told so (loop thread's end)."""
        while True:
            try:
                _fn, fut, _deadline = self._items.get_nowait()
            except queue.Empty:
                return
            if fut is not None and fut.set_running_or_notify_cancel():
                fut.set_exception(RunnerError("the control loop stopped"))
