"""The loop's achieved rate (app/server/loop_timing.py): the status bar's LOOP shows it, not the
nominal rate, so a loop missing most of its periods does not read "30.0 Hz"."""

from __future__ import annotations

from app.server.loop_timing import StepStats


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_achieved_rate_is_the_share_of_due_periods_that_ran():
    clock = Clock()
    stats = StepStats(clock=clock)
    assert stats.summary(30.0)["achieved_hz"] == 30.0  # nothing due yet
    for _ in range(300):  # 10 s at 30 Hz, every period on time
        stats.add(0.001)
        clock.t += 1 / 30
    assert stats.summary(30.0)["achieved_hz"] == 30.0
    # Then each period overruns by two: one in three due periods runs (10 Hz).
    for _ in range(600):
        stats.add(0.09)
        stats.add_missed(2)
        clock.t += 0.1
    loop = stats.summary(30.0, every=1)
    assert loop["missed_last_minute"] == 1200
    assert loop["achieved_hz"] == round(30.0 * 600 / 1800, 2)
    # A minute later, on time again: the old misses have left the window.
    for _ in range(1801):
        stats.add(0.001)
        clock.t += 1 / 30
    loop = stats.summary(30.0, every=1)
    assert loop["missed_last_minute"] == 0 and loop["achieved_hz"] == 30.0
