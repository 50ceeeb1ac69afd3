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


@dataclass
class BoardKit:
    board: PressureBoard
    make_fault: Callable[[], None]


class BoardContract:
    def test_is_a_pressure_board(self, kit):
        assert isinstance(kit.board, PressureBoard)
        assert len(kit.board.max_pressures_pa) == 2

    def test_boots_disarmed_and_refuses_to_set(self, kit):
        status = kit.board.status()
        assert status.connected and not status.armed and status.fault is None
        assert kit.board.read().setpoints_pa == (0.0, 0.0)
        with pytest.raises(BoardFault, match="not armed"):
            kit.board.set_pressures((1000.0, 1000.0))

    def test_arm_set_read(self, kit):
        kit.board.arm()
        assert kit.board.status().armed
        kit.board.set_pressures((12345.0, 678.0))
        reading = kit.board.read()
        assert reading.setpoints_pa == (12345.0, 678.0)
        assert all(math.isfinite(v) for v in reading.measured_pa)
        assert math.isfinite(reading.timestamp_s)

    def test_accepts_the_limits_exactly(self, kit):
        kit.board.arm()
        top = kit.board.max_pressures_pa
        kit.board.set_pressures((top[0], 0.0))
        kit.board.set_pressures((0.0, top[1]))
        assert kit.board.read().setpoints_pa == (0.0, top[1])

    def test_refuses_out_of_range_and_non_finite_without_change(self, kit):
        kit.board.arm()
        kit.board.set_pressures((2000.0, 3000.0))
        top = kit.board.max_pressures_pa
        for bad in [(top[0] + 1.0, 0.0), (0.0, top[1] + 1.0), (-1.0, 0.0), (math.nan, 0.0),
                    (0.0, math.inf), (1.0,), (1.0, 2.0, 3.0)]:
            with pytest.raises(ValueError):
                kit.board.set_pressures(bad)
        assert kit.board.read().setpoints_pa == (2000.0, 3000.0)
        assert kit.board.status().armed

    def test_vent_zeroes_and_disarms(self, kit):
        kit.board.arm()
        kit.board.set_pressures((5000.0, 5000.0))
        kit.board.vent()
        assert not kit.board.status().armed
        assert kit.board.read().setpoints_pa == (0.0, 0.0)
        with pytest.raises(BoardFault):
            kit.board.set_pressures((1000.0, 0.0))
        kit.board.arm()
        assert kit.board.read().setpoints_pa == (0.0, 0.0)  # re-armed at zero, not at 5 kPa

    def test_a_fault_latches_until_arm(self, kit):
        kit.board.arm()
        kit.board.set_pressures((5000.0, 5000.0))
        kit.make_fault()
        with pytest.raises(BoardFault):
            kit.board.read()
        with pytest.raises(BoardFault):
            kit.board.set_pressures((1000.0, 1000.0))
        status = kit.board.status()
        assert status.fault and not status.armed
        kit.board.vent()  # the server vents on any fault, then re-arms
        assert kit.board.status().fault
        kit.board.arm()
        status = kit.board.status()
        assert status.armed and status.fault is None
        assert kit.board.read().setpoints_pa == (0.0, 0.0)
        kit.board.set_pressures((1000.0, 1000.0))

    def test_close_vents_and_refuses_further_use(self, kit):
        kit.board.arm()
        kit.board.set_pressures((1000.0, 1000.0))
        kit.board.close()
        assert not kit.board.status().armed
        with pytest.raises(BoardFault):
            kit.board.set_pressures((0.0, 0.0))
