"""The PressureBoard contract (core/devices/base.py) that every board passes.

A test module subclasses ``BoardContract`` and provides a ``kit`` fixture: a ``BoardKit`` with
the board under test (fresh: just connected, disarmed) and a way to make it latch a fault.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import pytest

from core.devices.base import BoardFault, PressureBoard
from core.params import MuscleParams, RigParams


def rig_with_muscles(n: int, **sections) -> RigParams:
    """The default rig with ``n`` muscles (alternating sides, the whole rod each): n channels."""
    muscles = tuple(MuscleParams(name=f"muscle{i + 1}", side=1 if i % 2 == 0 else -1)
                    for i in range(n))
    return RigParams(muscles=muscles, **sections)


@dataclass
class BoardKit:
    board: PressureBoard
    make_fault: Callable[[], None]
    channels: int = 2  # what the board under test must have: the rig's muscle count


def spread(n: int, first: float, step: float) -> tuple[float, ...]:
    """A different pressure per channel (so a swapped or dropped channel shows): first,
    first + step, ..."""
    return tuple(first + step * i for i in range(n))


class BoardContract:
    def test_is_a_pressure_board(self, kit):
        assert isinstance(kit.board, PressureBoard)
        assert len(kit.board.max_pressures_pa) == kit.channels

    def test_boots_disarmed_and_refuses_to_set(self, kit):
        n = kit.channels
        status = kit.board.status()
        assert status.connected and not status.armed and status.fault is None
        assert kit.board.read().setpoints_pa == (0.0,) * n
        with pytest.raises(BoardFault, match="not armed"):
            kit.board.set_pressures((1000.0,) * n)

    def test_arm_set_read(self, kit):
        n = kit.channels
        kit.board.arm()
        assert kit.board.status().armed
        command = spread(n, 12345.0, -1111.0)
        kit.board.set_pressures(command)
        reading = kit.board.read()
        assert reading.setpoints_pa == command
        assert len(reading.measured_pa) == n
        assert all(math.isfinite(v) for v in reading.measured_pa)
        assert math.isfinite(reading.timestamp_s)

    def test_accepts_the_limits_exactly(self, kit):
        n = kit.channels
        kit.board.arm()
        top = kit.board.max_pressures_pa
        for k in range(n):
            at_max = tuple(top[k] if i == k else 0.0 for i in range(n))
            kit.board.set_pressures(at_max)
            assert kit.board.read().setpoints_pa == at_max

    def test_refuses_out_of_range_and_non_finite_without_change(self, kit):
        n = kit.channels
        kit.board.arm()
        before = spread(n, 2000.0, 1000.0)
        kit.board.set_pressures(before)
        top = kit.board.max_pressures_pa
        bad = [(1.0,) * (n - 1), (1.0,) * (n + 1), ()]
        for k in range(n):
            for value in (top[k] + 1.0, -1.0, math.nan, math.inf):
                bad.append(tuple(value if i == k else 0.0 for i in range(n)))
        for pressures in bad:
            with pytest.raises(ValueError):
                kit.board.set_pressures(pressures)
        assert kit.board.read().setpoints_pa == before
        assert kit.board.status().armed

    def test_vent_zeroes_and_disarms(self, kit):
        n = kit.channels
        kit.board.arm()
        kit.board.set_pressures((5000.0,) * n)
        kit.board.vent()
        assert not kit.board.status().armed
        assert kit.board.read().setpoints_pa == (0.0,) * n
        with pytest.raises(BoardFault):
            kit.board.set_pressures((1000.0,) * n)
        kit.board.arm()
        assert kit.board.read().setpoints_pa == (0.0,) * n  # re-armed at zero, not at 5 kPa

    def test_a_fault_latches_until_arm(self, kit):
        n = kit.channels
        kit.board.arm()
        kit.board.set_pressures((5000.0,) * n)
        kit.make_fault()
        with pytest.raises(BoardFault):
            kit.board.read()
        with pytest.raises(BoardFault):
            kit.board.set_pressures((1000.0,) * n)
        status = kit.board.status()
        assert status.fault and not status.armed
        kit.board.vent()  # the server vents on any fault, then re-arms
        assert kit.board.status().fault
        kit.board.arm()
        status = kit.board.status()
        assert status.armed and status.fault is None
        assert kit.board.read().setpoints_pa == (0.0,) * n
        kit.board.set_pressures((1000.0,) * n)

    def test_close_vents_and_refuses_further_use(self, kit):
        n = kit.channels
        kit.board.arm()
        kit.board.set_pressures((1000.0,) * n)
        kit.board.close()
        assert not kit.board.status().armed
        with pytest.raises(BoardFault):
            kit.board.set_pressures((0.0,) * n)
