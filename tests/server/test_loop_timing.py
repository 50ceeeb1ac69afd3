"""The loop's achieved rate (app/loop/timing.py): the snapshot's ``rate_hz`` and the
status bar's LOOP show the rate the loop kept, beside the nominal one, so a loop missing most
of its periods does not read "30.0 Hz"."""

from __future__ import annotations

import pytest

from app.loop.timing import StepStats


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _run(stats: StepStats, clock: Clock, n: int, period_s: float, missed: int = 0) -> None:
    for _ in range(n):
        stats.add(0.001)
        stats.add_missed(missed)
        clock.t += period_s
        stats.period_done(clock.t)


def test_the_rate_is_the_one_kept_and_the_misses_are_counted_a_minute():
    clock = Clock()
    stats = StepStats(clock=clock)
    assert stats.summary(30.0)["rate_hz"] == 0.0  # nothing run yet
    _run(stats, clock, 300, 1 / 30)  # 10 s at 30 Hz, every period on time
    loop = stats.summary(30.0, every=1)
    assert loop["rate_hz"] == pytest.approx(30.0) and loop["nominal_hz"] == 30.0
    # Then each period overruns by two: one in three slots runs (10 Hz).
    _run(stats, clock, 600, 0.1, missed=2)
    loop = stats.summary(30.0, every=1)
    assert loop["missed_last_minute"] == 1200
    assert loop["rate_hz"] == pytest.approx(10.0)
    # A minute later, on time again: the old misses have left the window.
    _run(stats, clock, 1801, 1 / 30)
    loop = stats.summary(30.0, every=1)
    assert loop["missed_last_minute"] == 0 and loop["rate_hz"] == pytest.approx(30.0)
