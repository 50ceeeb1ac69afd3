"""The loop's timing: the compute per period and its parts, and missed periods.

``step`` is the compute from the newest frame in hand to the pressures written to the board
(estimate + procedure/QP + board write); the parts are each stage on its own: ``grab`` (the
camera call: a render on the in-process sim, a shared-memory copy on the twin, including any
wait for a frame), ``estimate``, ``qp`` (the procedure's step), ``board`` (write and read
back), ``record`` and ``publish``. Percentiles are over the last ``window`` periods; missed
periods are counted in total and over the last minute.

``achieved_hz``: the rate the loop actually kept over the last minute (or since its start, if
younger), the nominal rate times the share of due periods that ran: a loop that misses 1300
periods a minute at 30 Hz runs at ~8 Hz, which the nominal "30 Hz" hid. In the loop's own time
(periods of 1/rate_hz), so the in-process sim at ``sim_speed`` 4 keeping up reads 30 Hz too.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

__all__ = ["PARTS", "StepStats", "PeriodTimer"]

PARTS = ("grab", "estimate", "qp", "board", "record", "publish")


class PeriodTimer:
    """Stage times of one period, in seconds (``mark(part)`` ends the stage that began at the
    previous mark)."""

    __slots__ = ("parts", "_last", "started", "frame_in_hand", "written")

    def __init__(self) -> None:
        self.parts: dict[str, float] = {}
        self._last = self.started = time.perf_counter()
        self.frame_in_hand: float | None = None
        self.written: float | None = None

    def restart(self) -> None:
        """Start timing anew here (what came before the restart belongs to no part)."""
        self._last = time.perf_counter()

    def mark(self, part: str) -> float:
        now = time.perf_counter()
        self.parts[part] = self.parts.get(part, 0.0) + now - self._last
        self._last = now
        return now


class StepStats:
    """Step and part percentiles over the last ``window`` periods; missed-period counts."""

    def __init__(self, window: int = 600, clock=time.monotonic) -> None:
        self.times_s: deque[float] = deque(maxlen=window)
        self.parts_s: dict[str, deque[float]] = {p: deque(maxlen=window) for p in PARTS}
        self.missed = 0
        self.periods = 0
        self._missed_at: deque[tuple[float, int]] = deque()
        self._done_at: deque[float] = deque()  # one entry per period run in the last minute
        self._clock = clock
        self._cached: tuple[int, dict] | None = None

    def add(self, step_s: float, parts: dict[str, float] | None = None) -> None:
        self.times_s.append(step_s)
        self.periods += 1
        now = self._clock()
        self._done_at.append(now)
        while self._done_at[0] < now - 60.0:
            self._done_at.popleft()
        for name, v in (parts or {}).items():
            if name in self.parts_s:
                self.parts_s[name].append(v)

    def add_missed(self, n: int) -> None:
        if n <= 0:
            return
        self.missed += n
        self._missed_at.append((self._clock(), n))

    def missed_last_minute(self) -> int:
        cutoff = self._clock() - 60.0
        while self._missed_at and self._missed_at[0][0] < cutoff:
            self._missed_at.popleft()
        return sum(n for _t, n in self._missed_at)

    def achieved_hz(self, rate_hz: float) -> float:
        """The nominal rate times the share of the last minute's due periods that ran."""
        missed = self.missed_last_minute()
        cutoff = self._clock() - 60.0
        while self._done_at and self._done_at[0] < cutoff:
            self._done_at.popleft()
        done = len(self._done_at)
        return rate_hz * done / (done + missed) if done + missed else rate_hz

    @staticmethod
    def _p(times: deque[float]) -> tuple[float, float]:
        if not times:
            return 0.0, 0.0
        p50, p99 = np.percentile(np.fromiter(times, float), [50, 99])
        return float(p50 * 1e3), float(p99 * 1e3)

    def percentiles_ms(self) -> tuple[float, float]:
        return self._p(self.times_s)

    def summary(self, rate_hz: float, every: int = 10) -> dict:
        """The snapshot's ``loop`` field; the percentiles are recomputed every ``every``
        periods (seven percentiles of 600 values each period would be a part of their own)."""
        if self._cached is not None and self.periods - self._cached[0] < every:
            out = dict(self._cached[1])
            out["missed"] = self.missed
            out["missed_last_minute"] = self.missed_last_minute()
            out["achieved_hz"] = round(self.achieved_hz(rate_hz), 2)
            return out
        p50, p99 = self.percentiles_ms()
        parts = {}
        for name, times in self.parts_s.items():
            a, b = self._p(times)
            parts[name] = {"p50_ms": round(a, 3), "p99_ms": round(b, 3)}
        out = {"rate_hz": rate_hz, "step_p50_ms": round(p50, 3), "step_p99_ms": round(p99, 3),
               "missed": self.missed, "missed_last_minute": self.missed_last_minute(),
               "achieved_hz": round(self.achieved_hz(rate_hz), 2), "parts": parts}
        self._cached = (self.periods, out)
        return dict(out)
