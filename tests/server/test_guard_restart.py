"""A resume does not start a new loop while the one it replaces still holds the rig.

A loop thread stopped inside a device call (a serial read of a board that stopped answering)
cannot be killed; it holds the serial port, which is locked to one opener. CI once saw the new
loop fail with "Could not exclusively lock port". The resume now says why it waits instead.
"""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import pytest

from app.loop.protocol import RunnerError
from app.server.supervision import guard as guard_mod
from app.server.supervision.guard import LoopGuard


@dataclasses.dataclass
class _Boot:
    controller_config: object = None


class _Link:
    who = "the control loop thread (in this process)"

    def __init__(self, ends: bool) -> None:
        self.ends = ends
        self.waited: list[float] = []

    def wait(self, timeout_s: float) -> bool:
        self.waited.append(timeout_s)
        return self.ends


def _client(link: _Link) -> SimpleNamespace:
    c = SimpleNamespace(dead="stalled", link=link, boot=_Boot(),
                        controller=SimpleNamespace(config="gains"), started=0, closed=0)
    c.start = lambda: setattr(c, "started", c.started + 1)
    c.close_channel = lambda: setattr(c, "closed", c.closed + 1)
    return c


def test_a_held_old_loop_refuses_the_restart_and_says_why(monkeypatch):
    monkeypatch.setattr(guard_mod, "OLD_LOOP_END_S", 0.01)
    link = _Link(ends=False)
    c = _client(link)
    with pytest.raises(RunnerError, match="still holds the rig's devices"):
        LoopGuard(c).restart()
    assert link.waited == [0.01]
    assert c.started == 0 and c.closed == 0, "nothing was started or closed"
    assert c.dead == "stalled", "the fault stays until a loop runs again"


def test_an_ended_old_loop_is_replaced():
    link = _Link(ends=True)
    c = _client(link)
    LoopGuard(c).restart()
    assert c.started == 1 and c.closed == 1
    assert c.boot.controller_config == "gains"
