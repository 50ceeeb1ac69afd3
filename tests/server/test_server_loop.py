"""The runner's own duties (issue 13's share): the board is read in every state, so a vented arm
is seen falling, and the e-stop vents from the caller's thread without waiting on the loop."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest

from app.loop.observe import Observer
from app.loop.timing import PeriodTimer, StepStats
from core.devices.base import CameraFault
from tests.helpers.server_harness import LiveServer, wait_for


def test_after_an_estop_the_snapshot_shows_the_pressure_falling(tmp_path):
    with LiveServer(tmp_path, sim_speed=2.0) as srv:
        r = srv.http.post("/api/pressure", json={"pressure_kpa": [20.0, 0.0]})
        assert r.status_code == 200, r.text
        wait_for(lambda: (srv.lab.hub.latest["measured_kpa"] or [0])[0] > 18.0, 10.0,
                 what="the regulator at 20 kPa")
        assert srv.http.post("/api/estop").status_code == 200
        seen = []

        def falling():
            s = srv.lab.hub.latest
            if s["state"] == "estop" and s["measured_kpa"] is not None:
                if not seen or s["seq"] != seen[-1][0]:
                    seen.append((s["seq"], s["measured_kpa"][0]))
            return len(seen) >= 20
        wait_for(falling, 10.0, 0.005, "snapshots in estop")
    values = [v for _seq, v in seen]
    assert values[0] > 2.0, values  # the regulator still holds pressure just after the vent
    assert values[-1] < values[0] / 2, values  # and it falls, period by period
    assert all(b <= a + 0.5 for a, b in zip(values, values[1:], strict=False)), values


def test_estop_vents_while_the_loop_is_blocked(tmp_path):
    with LiveServer(tmp_path, twin=False) as srv:  # reads SimBoard's commanded pressures
        runner = srv.lab.runner
        board = srv.lab.rig.board
        inside, release = threading.Event(), threading.Event()

        def block():
            inside.set()
            release.wait(10.0)
        runner.local.step_hook = block
        try:
            assert inside.wait(5.0)
            assert board.status().armed
            runner.estop("test e-stop")  # from this thread, the loop stuck in its period
            assert not board.status().armed and list(board.commanded_pa) == [0.0, 0.0]
            assert not release.is_set() and runner.state != "estop"  # the loop had not run
        finally:
            runner.local.step_hook = None
            release.set()
        wait_for(lambda: runner.state == "estop", 5.0, what="the loop to record the e-stop")


# -- camera silence in the rig's terms (issue 22) ---------------------------------------------

class _Truth:
    """The twin's side channel: its plant time and the heartbeat's stamp (host clock)."""

    def __init__(self) -> None:
        self.plant_t = 0.0
        self.stamp = 0.0

    def read(self):
        return np.zeros(3), self.plant_t, 1.0, 0, self.stamp


def _observer(camera_silence_s=0.5, period_s=1 / 30):
    host = {"now": 0.0}
    truth = _Truth()
    rig = SimpleNamespace(truth=truth, plant=None, has_truth=True,
                          camera=SimpleNamespace(grab=lambda timeout_s: None))
    obs = Observer(rig, "vision", object(), grab_timeout_s=0.0,
                   camera_silence_s=camera_silence_s, truth_noise_rad=0.0, seed=0,
                   period_s=period_s, host_clock=lambda: host["now"])

    def period(host_dt, plant_dt):
        host["now"] += host_dt
        truth.plant_t += plant_dt
        truth.stamp = host["now"]  # the twin's plant thread is alive
        return obs.observe(host["now"], PeriodTimer(), None)
    return obs, period, truth, host


def test_a_twin_slowed_by_a_busy_host_is_not_a_silent_camera():
    """Host seconds go by without frames while the twin's plant, starved of CPU, advances a
    tenth as fast: its camera is on time by its own clock."""
    obs, period, _truth, _host = _observer()
    for _ in range(60):  # 2 s of host time, 0.2 s of rig time
        assert period(1 / 30, 1 / 300) is None
    with pytest.raises(CameraFault, match="camera silent for 0.5"):
        for _ in range(20):  # the rig's clock now runs on: 0.5 s of it is a silent camera
            period(1 / 30, 1 / 30)


def test_a_server_off_the_cpu_does_not_fault_itself_for_silence():
    """One long period (the server was descheduled): seconds on both clocks, but the loop
    polled the camera once; silence needs that many of its own periods."""
    obs, period, _truth, _host = _observer()
    assert period(0.0, 0.0) is None
    assert period(2.0, 2.0) is None
    assert obs.silent_periods == 2


def test_a_stopped_twin_is_caught_by_its_heartbeat():
    obs, period, truth, host = _observer()
    period(1 / 30, 1 / 30)
    host["now"] += 2.0  # frozen: neither its clock nor its heartbeat moves
    with pytest.raises(CameraFault, match="digital twin stopped responding"):
        obs.observe(host["now"], PeriodTimer(), None)


def _heartbeat_age_at_fault(obs, truth, host, waits, wait_share, seconds=12.0, step=1 / 30):
    """Periods with no frame and a heartbeat that stands still, the twin's plant thread
    waiting for a CPU ``wait_share`` of the time: the heartbeat's age (host s) when the
    observer faults, None if it does not within ``seconds``."""
    for _ in range(round(seconds / step)):
        host["now"] += step
        waits.grow(101, wait_share * step)
        try:
            obs.observe(host["now"], PeriodTimer(), None)
        except CameraFault as exc:
            assert "digital twin stopped responding" in str(exc)
            return host["now"] - truth.stamp
    return None


class _Waits:
    """The twin's threads' run-queue waits (101 its plant thread, 102 one that sleeps) and
    the supervisor's history of them, sampled every 0.2 s (TwinSupervisor._sample_waits)."""

    def __init__(self, host) -> None:
        from app.server.supervision.twin_supervisor import WaitHistory

        self.host = host
        self.now = {101: 3.0, 102: 1.0}
        self.history = WaitHistory()
        self.history.add(host["now"], dict(self.now))
        self.sampled = host["now"]

    def grow(self, tid, dt):
        self.now[tid] += dt
        if self.host["now"] - self.sampled >= 0.2 - 1e-9:
            self.sampled = self.host["now"]
            self.history.add(self.host["now"], dict(self.now))

    def waited_since(self, t):
        return self.history.waited_since(t, dict(self.now))


def _watched():
    """An observer that sees how long the twin waited for a CPU (TwinSupervisor.waited_since)."""
    obs, period, truth, host = _observer()
    period(1 / 30, 1 / 30)
    waits = _Waits(host)
    obs.twin_waited_since = waits.waited_since
    return obs, truth, host, waits


def test_a_frozen_twin_is_caught_within_its_limit_in_its_own_terms():
    """Frozen by a bug (its threads sleep or spin: none waits for a CPU): caught once its
    heartbeat is older than twin_stall_s, within a period, as on the host's clock."""
    obs, truth, host, waits = _watched()
    age = _heartbeat_age_at_fault(obs, truth, host, waits, wait_share=0.0)
    assert age is not None and obs.twin_stall_s < age <= obs.twin_stall_s + 1 / 30 + 1e-9


def test_a_twin_starved_of_cpu_is_not_frozen():
    """Running but kept off the CPU: its plant thread waits on the run queue the whole time
    its heartbeat stands still, so the heartbeat is not stale, until the host's own bound
    (twin_stall_max_s). Without the waits (the old rule) it faulted at 1.5 s."""
    obs, truth, host, waits = _watched()
    age = _heartbeat_age_at_fault(obs, truth, host, waits, wait_share=1.0)
    assert age is not None and obs.twin_stall_max_s < age <= obs.twin_stall_max_s + 0.04
    obs, truth, host, waits = _watched()
    obs.twin_waited_since = None
    age = _heartbeat_age_at_fault(obs, truth, host, waits, wait_share=1.0)
    assert age is not None and age <= obs.twin_stall_s + 0.04


def test_a_server_off_the_cpu_as_long_as_its_twin_does_not_fault_it_on_its_first_look():
    """Bench run 2026-12-18 12:45 (busy phase): the loop's first look at a heartbeat came at
    1.6 s, with the twin starved too; a rule that counted waits only from its own first look
    found none and faulted. The supervisor's samples from before the beat count them."""
    obs, truth, host, waits = _watched()
    assert _heartbeat_age_at_fault(obs, truth, host, waits, 1.0, seconds=1.6, step=1.6) is None
    assert _heartbeat_age_at_fault(obs, truth, host, waits, 1.0, seconds=1.6, step=0.2) is None


def test_a_twin_half_starved_and_frozen_is_caught_later_but_caught():
    """Frozen on a busy host: its threads wait half the time (say the frozen plant spins and
    shares the CPU): the stale time counts at half speed, so the fault comes at twice
    twin_stall_s."""
    obs, truth, host, waits = _watched()
    age = _heartbeat_age_at_fault(obs, truth, host, waits, wait_share=0.5)
    assert age is not None and 2 * obs.twin_stall_s - 1e-6 < age <= 2 * obs.twin_stall_s + 1 / 15


def test_a_heartbeat_that_moves_again_is_judged_from_its_new_beat():
    obs, truth, host, waits = _watched()
    assert _heartbeat_age_at_fault(obs, truth, host, waits, 1.0, seconds=3.0) is None
    truth.stamp = host["now"]  # the twin got the CPU back: its plant thread wrote
    obs.observe(host["now"], PeriodTimer(), None)
    # Frozen now: what it waited before the new beat does not count.
    age = _heartbeat_age_at_fault(obs, truth, host, waits, wait_share=0.0)
    assert age is not None and age <= obs.twin_stall_s + 1 / 30 + 1e-9


def test_the_wait_history_never_forgives_more_than_it_saw():
    from app.server.supervision.twin_supervisor import WaitHistory

    h = WaitHistory()
    assert h.waited_since(0.0, {1: 5.0}) is None  # no sample yet
    h.add(10.0, {1: 1.0, 2: 0.0})
    h.add(11.0, {1: 1.5, 2: 0.2})
    # Since 10.5: from the sample at 10.0 (the newest not after it); the most of any thread.
    assert h.waited_since(10.5, {1: 2.0, 2: 2.0, 3: 9.0}) == pytest.approx(2.0)
    # Since before the first sample: from the oldest (less forgiven, never more).
    assert h.waited_since(5.0, {1: 1.2, 2: 0.0}) == pytest.approx(0.2)
    assert h.waited_since(12.0, {1: 1.5, 2: 0.2}) == 0.0
    assert h.waited_since(12.0, None) is None


def test_run_delays_of_a_sleeping_process_do_not_grow():
    """The /proc reader behind the rule: a process that sleeps (as a frozen twin's threads
    do) has threads whose run-queue waits stand still."""
    import subprocess
    import sys

    from app.server.supervision.twin_supervisor import run_delays

    child = subprocess.Popen([sys.executable, "-c", "import time; print('up', flush=True); "
                              "time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "up"
        wait_for(lambda: _sleeping(child.pid), 10.0, what="the child to sleep")
        first = run_delays(child.pid)
        assert first and all(v >= 0.0 for v in first.values())
        threading.Event().wait(0.3)
        again = run_delays(child.pid)
        assert set(again) == set(first)
        assert all(again[t] == first[t] for t in first)
    finally:
        child.kill()
        child.wait()
    assert run_delays(child.pid) is None


def _sleeping(pid):
    with open(f"/proc/{pid}/stat", "rb") as f:
        return f.read().rsplit(b")", 1)[1].split()[0] == b"S"


def test_the_step_is_split_into_cpu_and_run_queue_wait():
    """The step's parts from the thread's scheduler times: on a CPU and waiting for one, each
    at most the step's wall time (the rest was blocked: the GIL, a lock, I/O)."""
    import os

    timer = PeriodTimer()
    timer.frame_in_hand = timer.mark("grab")
    x = 0
    for i in range(200_000):  # some work on the CPU
        x += i
    threading.Event().wait(0.01)  # and some time blocked
    timer.written = timer.mark("qp")
    wall = timer.written - timer.frame_in_hand
    if not os.path.exists("/proc/thread-self/schedstat"):
        pytest.skip("no schedstat on this system")
    assert 0.0 < timer.parts["step_cpu"] <= wall + 1e-3
    assert 0.0 <= timer.parts["step_wait"] <= wall + 1e-3
    assert timer.parts["step_cpu"] + timer.parts["step_wait"] < wall  # 10 ms blocked
    assert 0.0 < timer.parts["step_blocked"] <= wall
    idle = PeriodTimer()
    idle.frame_in_hand = None  # no frame this period: no step to split
    idle.written = idle.mark("board")
    assert "step_cpu" not in idle.parts


def test_a_real_time_step_on_the_cpu_is_not_read_as_blocked():
    """Schedstat's on-CPU figure for a running thread is brought up to date only at scheduler
    events (it read 0.5 ms of 2.16 ms on a quiet box), which showed up as time blocked on the
    GIL; the step's CPU part is the thread's own CPU clock. A step that only computes is
    almost all on a CPU. Real-time here so that no preemption updates the figure by chance."""
    import os

    from core.host import set_realtime

    if not os.path.exists("/proc/thread-self/schedstat"):
        pytest.skip("no schedstat on this system")
    out: list[tuple[float, float]] = []
    refused: list[str | None] = []

    def steps() -> None:
        refused.append(set_realtime(10))
        if refused[0] is not None:
            return
        for _ in range(20):
            timer = PeriodTimer()
            timer.frame_in_hand = timer.mark("grab")
            x = 0
            for i in range(60_000):  # a millisecond or so of the CPU, nothing else
                x += i
            timer.written = timer.mark("qp")
            out.append((timer.written - timer.frame_in_hand, timer.parts["step_blocked"]))
            threading.Event().wait(0.005)

    t = threading.Thread(target=steps)
    t.start()
    t.join()
    if refused[0] is not None:
        pytest.skip(refused[0])
    blocked_share = sorted(b / w for w, b in out)[len(out) // 2]
    assert blocked_share < 0.2, out


def test_the_loop_rate_is_the_achieved_one():
    stats = StepStats(speed=1.0)
    for k in range(31):  # 30 periods in 2 s: a loop asked for 30 Hz that manages 15
        stats.add(0.001)
        stats.period_done(k * 2 / 30)
    loop = stats.summary(30.0, every=1)
    assert loop["rate_hz"] == pytest.approx(15.0) and loop["nominal_hz"] == 30.0
