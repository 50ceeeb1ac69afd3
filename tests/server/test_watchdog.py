"""The stall rule for a loop that is a thread of the web process (issue 38's stop): whatever
held this process (its GIL, a collection, the CPU) held the watch too, and that time is not
the loop thread's stall. CI lost two trials to it: the in-process loop judged "published no
period for 2 s" with the loop thread found mid-period when the watch woke."""

from __future__ import annotations

import os
import time

import pytest

from app.server.supervision.watchdog import WatchHolds, stalled
from tests.helpers.server_harness import LiveServer, wait_for


class _Heartbeat:
    def __init__(self, t: float, k: int = 5) -> None:
        self.t, self.k = t, k

    def read(self) -> tuple[float, int]:
        return self.t, self.k


class _Link:
    who = "the control loop thread (in this process)"
    same_process = True

    def __init__(self) -> None:
        self.pid = os.getpid()
        self.dumped = 0

    def poll(self) -> int | None:
        return None

    def dump_stacks(self) -> None:
        self.dumped += 1


def test_a_hold_is_counted_from_the_planned_wake_and_only_after_the_stamp():
    holds = WatchHolds()
    holds.slept(0.0, 0.02, 0.021)  # a millisecond late: the scheduler's noise, not a hold
    assert holds.held_since(-1.0) == 0.0
    holds.slept(1.0, 0.02, 3.02)  # due at 1.02, woke at 3.02: held 2 s
    assert holds.held_since(0.0) == pytest.approx(2.0)
    assert holds.held_since(2.02) == pytest.approx(1.0)  # the part after the stamp only
    assert holds.held_since(3.5) == 0.0
    holds.slept(3.02, 0.02, 3.54)
    assert holds.held_since(0.0) == pytest.approx(2.5)


def test_a_stamp_as_old_as_this_process_was_held_is_not_a_stall():
    now = time.monotonic()
    hb, link = _Heartbeat(now - 3.0), _Link()
    holds = WatchHolds()
    holds.slept(now - 2.9, 0.02, now - 0.3)  # held 2.58 s since the stamp
    assert stalled(hb, link, now - 10.0, 2.0, holds=holds) is None
    assert link.dumped == 0


def test_a_stamp_older_than_the_holds_explain_is_a_stall_that_says_them():
    now = time.monotonic()
    hb, link = _Heartbeat(now - 3.0), _Link()
    holds = WatchHolds()
    holds.slept(now - 2.9, 0.02, now - 2.38)  # held 0.5 s: the loop's 3 s are 2.5 s its own
    why = stalled(hb, link, now - 10.0, 2.0, holds=holds)
    assert why is not None and "published no period for 3.0" in why, why
    assert "held its watch 0.50 s" in why, why
    # Without the holds (a loop process: this process's holds do not hold it) the same age
    # is a stall, and says nothing of holds.
    why = stalled(hb, link, now - 10.0, 2.0)
    assert why is not None and "held its watch" not in why, why


@pytest.mark.slow
def test_the_web_process_held_past_the_stall_rule_is_not_blamed_on_its_loop_thread(tmp_path):
    """A C call that keeps the GIL about 5 s (past the in-process rule's 2 s) beside a loop thread
    of this process (the twin rig). Before WatchHolds the watch called it the loop thread's
    stall (3 of 3 tries, notes of issue 38's stop); now whatever fault follows is the devices'
    own (the board's watchdog heard no command), never a stall of the loop thread."""
    t0 = time.monotonic()
    sum(range(2_000_000))
    per = max(time.monotonic() - t0, 1e-4)
    n = int(2_000_000 * 5.0 / per)  # 5 s on this box now: past the rule with room
    with LiveServer(tmp_path, loop_process=False, camera_silence_s=1.5) as srv:
        assert srv.lab.runner.link.same_process
        stall_s = srv.lab.runner.stall_s
        wait_for(lambda: srv.state()["state"] == "idle", 20.0, what="idle")
        t0 = time.monotonic()
        sum(range(n))  # one C call: the GIL is not given up inside it
        held = time.monotonic() - t0
        time.sleep(1.0)
        state = srv.state()
    print(f"held the GIL {held:.2f} s (stall rule {stall_s:.1f} s): state {state['state']}, "
          f"{state['fault']}")
    if held <= stall_s:
        pytest.skip(f"the hold ({held:.2f} s) did not pass the stall rule ({stall_s} s)")
    reason = (state["fault"] or {}).get("reason", "")
    assert "published no period" not in reason, reason


def test_the_watch_ends_with_its_server(tmp_path):
    """The watch ran forever: one thread per server, waking at 50 Hz and keeping its lab
    alive. Over a test suite's hundred-odd servers their wake-ups crowded the test process
    (issue 38's stop: found chasing the suite's late stalls)."""
    import threading

    def watches() -> set[int]:
        return {t.ident for t in threading.enumerate() if t.name == "softarm-loop-watch"}

    before = watches()
    with LiveServer(tmp_path, twin=False, state_source="truth") as srv:
        mine = watches() - before
        assert len(mine) == 1, mine
        assert srv.state()["state"] == "idle"
    wait_for(lambda: not (watches() & mine), 5.0, what="the server's watch to end")
