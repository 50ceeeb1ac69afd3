"""The loop's state machine (app/loop/machine.py): the moves it allows, what entering a
latched state does, and that a fault never overwrites an e-stop."""

from __future__ import annotations

import pytest

from app.loop.machine import MOVES, IllegalMove, LoopMachine
from app.loop.protocol import ESTOP, FAULT, IDLE, RUNNING, LoopState


class _Log:
    def __init__(self, vent_fails: bool = False) -> None:
        self.vents = 0
        self.events: list[tuple] = []
        self.aborted: list[str] = []
        self.vent_fails = vent_fails

    def vent(self) -> None:
        self.vents += 1
        if self.vent_fails:
            raise OSError("no reply to VENT")

    def machine(self) -> LoopMachine:
        return LoopMachine(self.vent, lambda *e: self.events.append(e), self.aborted.append)


def test_every_state_has_its_moves_and_estop_leaves_only_by_resume():
    assert set(MOVES) == set(LoopState)
    assert MOVES[ESTOP] == {IDLE}
    m = LoopMachine()
    m.move(RUNNING)
    m.move(ESTOP, "pressed")
    for illegal in (RUNNING, FAULT):
        with pytest.raises(IllegalMove, match="cannot move from estop"):
            m.move(illegal)
    m.move(IDLE)
    assert m.state == IDLE and m.fault is None


def test_a_fault_vents_aborts_latches_and_says_it_vented():
    log = _Log()
    m = log.machine()
    m.move(RUNNING)
    m.enter_fault("camera silent for 0.5 s", cause=lambda: "digital twin died (code 9)")
    assert m.state == FAULT and log.vents == 1 and m.vented
    reason = m.fault["reason"]
    assert reason == ("digital twin died (code 9): camera silent for 0.5 s. "
                      "The board was vented."), reason
    assert log.aborted == [reason] and log.events == [("fault", None, reason)]
    # Latched and vented: a second fault changes nothing and vents no more.
    m.enter_fault("markers lost")
    assert log.vents == 1 and m.fault["reason"] == reason


def test_a_fault_never_overwrites_an_estop_and_a_failed_vent_is_said():
    log = _Log(vent_fails=True)
    m = log.machine()
    m.enter_estop("e-stop")
    assert m.state == ESTOP and not m.vented
    assert "did not confirm it (no reply to VENT)" in m.fault["reason"]
    m.enter_fault("board fault")  # vents again (not confirmed before), keeps the e-stop
    assert log.vents == 2 and m.state == ESTOP and m.fault["reason"].startswith("e-stop.")
