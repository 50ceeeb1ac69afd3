"""Both pressure boards pass the same contract (tests/board_contract.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from board_contract import BoardContract, BoardKit

from core.devices.emulator import BoardEmulator, EmulatorConfig, PtyBoardEmulator
from core.devices.serial_board import SerialBoard
from core.devices.sim_board import SimBoard
from core.params import BoardParams, RigParams


class TestSimBoard(BoardContract):
    @pytest.fixture
    def kit(self):
        holder = {}
        board = SimBoard(RigParams(), lambda: holder["board"].commanded_pa, seed=3)
        holder["board"] = board
        return BoardKit(board, lambda: board.inject_fault("injected"))


class TestSerialBoardOnEmulator(BoardContract):
    @pytest.fixture
    def kit(self, tmp_path):
        emulator = BoardEmulator(EmulatorConfig(seed=2))
        with PtyBoardEmulator(emulator, link_path=tmp_path / "ttyBOARD") as pty:
            params = BoardParams(kind="serial", watchdog_s=0.3, banner_timeout_s=1.0)
            board = SerialBoard.open(pty.path, params, RigParams().max_pressures_pa)
            # The serial board's own latched fault: its watchdog, tripped by host silence.
            yield BoardKit(board, lambda: time.sleep(0.8))
            board.close()


def test_sim_board_reports_the_plant_pressures_with_sensor_noise():
    rig = RigParams()
    true = np.array([10e3, 2e3])
    board = SimBoard(rig, lambda: true, seed=0)
    readings = np.array([board.read().measured_pa for _ in range(2000)])
    assert readings.mean(axis=0) == pytest.approx(true, abs=5.0)
    assert readings.std(axis=0) == pytest.approx([rig.regulator.sensor_noise_pa] * 2, rel=0.1)


def test_sim_board_commands_zero_unless_armed():
    board = SimBoard(RigParams(), lambda: np.zeros(2))
    assert board.commanded_pa.tolist() == [0.0, 0.0]
    board.arm()
    board.set_pressures((3e3, 4e3))
    assert board.commanded_pa.tolist() == [3e3, 4e3]
    board.inject_fault("x")
    assert board.commanded_pa.tolist() == [0.0, 0.0]


def test_sim_board_limits_are_the_smaller_of_muscle_and_regulator():
    rig = RigParams()
    rig = rig.replace(regulator=type(rig.regulator)(max_pressure_pa=20e3))
    board = SimBoard(rig, lambda: np.zeros(2))
    assert board.max_pressures_pa == (20e3, 20e3)
    board.arm()
    with pytest.raises(ValueError):
        board.set_pressures((25e3, 0.0))
