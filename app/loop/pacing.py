"""The loop's clock: one period every ``period_wall`` seconds of the host's monotonic clock.

A period that ran a little long costs no slot (the next starts at once, on schedule, and is
counted late); whole periods that went by without a step are counted missed and the schedule
starts afresh rather than bursting to catch up (a burst of steps on stale frames helps no
one and would load the board's link).
"""

from __future__ import annotations

import threading
import time

from app.loop.timing import StepStats

__all__ = ["Pacer"]


class Pacer:
    def __init__(self, period_wall_s: float, stats: StepStats, stop: threading.Event) -> None:
        self.period_wall_s = period_wall_s
        self.stats = stats
        self._stop = stop
        self._next = time.monotonic()

    @property
    def period_end(self) -> float:
        """When the period now beginning ends (the board's reply is awaited until then)."""
        return self._next + self.period_wall_s

    def wait_next(self) -> None:
        """The period is done: count it and wait for the next one's start."""
        self.stats.period_done(time.monotonic())
        period = self.period_wall_s
        self._next += period
        now = time.monotonic()
        late = now - self._next
        if late >= period:
            self.stats.add_missed(int(late // period))
            self._next = now
        elif late > 0:
            self.stats.late += 1
        else:
            self._stop.wait(-late)
