"""The loop's timing: the compute per period and its parts, and missed periods.

``step`` is the compute from the newest frame in hand to the pressures written to the board
(estimate + procedure/QP + board write); the parts are each stage on its own: ``grab`` (the
camera call: a render on the in-process sim, a shared-memory copy on the twin, including any
wait for a frame), ``estimate``, ``qp`` (the procedure's step), ``board`` (write and read
back), ``record`` and ``publish``; and, where Linux shows them (/proc/thread-self/schedstat),
what the step's wall time was made of: ``step_cpu`` (on a CPU, the thread's own CPU clock),
``step_wait`` (runnable, waiting for a CPU: the host's scheduler, from schedstat) and
``step_blocked``, the rest (waiting for the GIL, a lock or I/O: in the web process, mostly the
GIL held by another thread). The CPU part is not schedstat's: its on-CPU figure for a thread
that is running when read is brought up to date only at scheduler events (a tick, a
preemption), so for a 2 ms step on a quiet box it read 0.5 ms (p50; bench/bench_schedstat.py,
ordinary and real-time threads alike) and the missing time showed up as "blocked". Percentiles are
over the last ``window`` periods; missed
periods (schedule slots that passed with no step) are counted in total and over the last
minute; late periods (ended after their slot by less than a period, so the next starts at once
and costs no slot) in total.

``rate_hz`` is the rate the loop achieved, not the one it was asked for (``nominal_hz``):
periods completed per second over the last ``rate_window_s`` of wall time, divided by the sim
speed (so a lock-step sim at 3x shows its rig's rate). A loop that overruns shows a lower rate
and a count of missed periods per minute.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

__all__ = ["PARTS", "StepStats", "PeriodTimer"]

PARTS = ("grab", "estimate", "qp", "board", "record", "publish", "step_cpu", "step_wait",
         "step_blocked")


def _sched_s() -> tuple[float, float] | None:
    """(time on a CPU, time runnable waiting for one) of the calling thread so far, s; None
    where /proc/thread-self/schedstat is not readable. The first is the thread's CPU clock
    (exact when read); the second schedstat's run delay, complete for every wait that has
    ended, which for the calling thread, running as it reads, is every wait."""
    try:
        with open("/proc/thread-self/schedstat", "rb") as f:
            wait = f.read().split()[1]
        return time.thread_time(), int(wait) * 1e-9
    except (OSError, ValueError, IndexError):
        return None


class PeriodTimer:
    """Stage times of one period, in seconds (``mark(part)`` ends the stage that began at the
    previous mark)."""

    __slots__ = ("parts", "_last", "started", "_in_hand", "_written", "_sched0")

    def __init__(self) -> None:
        self.parts: dict[str, float] = {}
        self._last = self.started = time.perf_counter()
        self._in_hand: float | None = None
        self._written: float | None = None
        self._sched0: tuple[float, float] | None = None

    def step_s(self) -> float:
        """The step: from the frame in hand to the bytes written; without a new frame or a
        write, the period's compute as a whole."""
        if self._in_hand is not None and self._written is not None:
            return self._written - self._in_hand
        return time.perf_counter() - self.started

    # The step runs from the frame in hand to the bytes written; setting each end also reads
    # the thread's scheduler times, so the step's CPU and run-queue wait are known.
    @property
    def frame_in_hand(self) -> float | None:
        return self._in_hand

    @frame_in_hand.setter
    def frame_in_hand(self, t: float | None) -> None:
        self._in_hand = t
        self._sched0 = _sched_s() if t is not None else None

    @property
    def written(self) -> float | None:
        return self._written

    @written.setter
    def written(self, t: float | None) -> None:
        self._written = t
        s0 = self._sched0
        if t is None or s0 is None or self._in_hand is None:
            return
        s1 = _sched_s()
        if s1 is not None:
            cpu, wait = s1[0] - s0[0], s1[1] - s0[1]
            self.parts["step_cpu"] = cpu
            self.parts["step_wait"] = wait
            self.parts["step_blocked"] = max(t - self._in_hand - cpu - wait, 0.0)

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

    def __init__(self, window: int = 600, clock=time.monotonic, rate_window_s: float = 5.0,
                 speed: float = 1.0) -> None:
        self.rate_window_s = rate_window_s
        self.speed = speed
        self._ends: deque[float] = deque()
        self.times_s: deque[float] = deque(maxlen=window)
        self.parts_s: dict[str, deque[float]] = {p: deque(maxlen=window) for p in PARTS}
        # Missed: slots of the schedule that passed with no step (a period that overran by
        # more than a whole period). Late: periods that ended after their slot, by less than a
        # period; the next starts at once and the schedule holds.
        self.missed = 0
        self.late = 0
        self.periods = 0
        self._missed_at: deque[tuple[float, int]] = deque()
        self._clock = clock
        self._cached: tuple[int, dict] | None = None

    def add(self, step_s: float, parts: dict[str, float] | None = None) -> None:
        self.times_s.append(step_s)
        self.periods += 1
        for name, v in (parts or {}).items():
            if name in self.parts_s:
                self.parts_s[name].append(v)

    def period_done(self, now: float) -> None:
        """A period ended at ``now`` (wall clock, s)."""
        self._ends.append(now)
        cutoff = now - self.rate_window_s
        while len(self._ends) > 2 and self._ends[0] < cutoff:
            self._ends.popleft()

    def achieved_hz(self) -> float | None:
        """Periods completed per second of the rig's time over the window; None before two."""
        if len(self._ends) < 2:
            return None
        span = self._ends[-1] - self._ends[0]
        if span <= 0:
            return None
        return (len(self._ends) - 1) / span / self.speed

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

    @staticmethod
    def _p(times: deque[float]) -> tuple[float, float]:
        if not times:
            return 0.0, 0.0
        p50, p99 = np.percentile(np.fromiter(times, float), [50, 99])
        return float(p50 * 1e3), float(p99 * 1e3)

    def percentiles_ms(self) -> tuple[float, float]:
        return self._p(self.times_s)

    def summary(self, rate_hz: float, every: int = 10) -> dict:
        """The snapshot's ``loop`` field (``rate_hz`` the achieved rate, 0 until two
        periods have ended; ``nominal_hz`` the controller's); the percentiles and the rate are
        recomputed every ``every`` periods (seven percentiles of 600 values each period would
        be a part of their own)."""
        if self._cached is not None and self.periods - self._cached[0] < every:
            out = dict(self._cached[1])
            out["missed"] = self.missed
            out["late"] = self.late
            out["periods"] = self.periods
            out["missed_last_minute"] = self.missed_last_minute()
            return out
        achieved = self.achieved_hz()
        p50, p99 = self.percentiles_ms()
        parts = {}
        for name, times in self.parts_s.items():
            a, b = self._p(times)
            parts[name] = {"p50_ms": round(a, 3), "p99_ms": round(b, 3)}
        out = {"rate_hz": round(achieved, 2) if achieved is not None else 0.0,
               "nominal_hz": rate_hz, "step_p50_ms": round(p50, 3),
               "step_p99_ms": round(p99, 3),
               "missed": self.missed, "late": self.late, "periods": self.periods,
               "missed_last_minute": self.missed_last_minute(),
               "parts": parts}
        self._cached = (self.periods, out)
        return dict(out)
