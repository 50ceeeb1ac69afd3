"""The runner's own duties (issue 13's share): the board is read in every state, so a vented arm
is seen falling, and the e-stop vents from the caller's thread without waiting on the loop."""

from __future__ import annotations

import threading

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
        runner.step_hook = block
        try:
            assert inside.wait(5.0)
            assert board.status().armed
            runner.estop("test e-stop")  # from this thread, the loop stuck in its period
            assert not board.status().armed and list(board.commanded_pa) == [0.0, 0.0]
            assert not release.is_set() and runner.state != "estop"  # the loop had not run
        finally:
            runner.step_hook = None
            release.set()
        wait_for(lambda: runner.state == "estop", 5.0, what="the loop to record the e-stop")
