"""Both pressure boards pass the same contract (tests/helpers/board_contract.py), for boards of 1,
2, 4 and 6 channels (one per muscle)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from core.devices.base import BoardFault
from core.devices.emulator import BoardEmulator, EmulatorConfig, PtyBoardEmulator
from core.devices.serial_board import SerialBoard
from core.devices.sim_board import SimBoard
from core.params import BoardParams, RigParams
from tests.helpers.board_contract import BoardContract, BoardKit, rig_with_muscles

CHANNELS = [1, 2, 4, 6]


class TestSimBoard(BoardContract):
    @pytest.fixture(params=CHANNELS, ids=lambda n: f"{n}ch")
    def kit(self, request):
        n = request.param
        holder = {}
        board = SimBoard(rig_with_muscles(n), lambda: holder["board"].commanded_pa, seed=3)
        holder["board"] = board
        return BoardKit(board, lambda: board.inject_fault("injected"), n)


class TestSerialBoardOnEmulator(BoardContract):
    @pytest.fixture(params=CHANNELS, ids=lambda n: f"{n}ch")
    def kit(self, request, tmp_path):
        n = request.param
        emulator = BoardEmulator(EmulatorConfig(n_channels=n, seed=2))
        with PtyBoardEmulator(emulator, link_path=tmp_path / "ttyBOARD") as pty:
            params = BoardParams(kind="serial", watchdog_s=0.3, banner_timeout_s=1.0)
            board = SerialBoard.open(pty.path, params, rig_with_muscles(n).max_pressures_pa)
            # The serial board's own latched fault: its watchdog, tripped by host silence.
            yield BoardKit(board, lambda: time.sleep(0.8), n)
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
    # The controller's maximum lowered with it: a rig whose QP may ask above a channel's limit
    # is refused since issue 20.
    rig = rig.replace(regulator=type(rig.regulator)(max_pressure_pa=20e3),
                      controller=dataclasses.replace(rig.controller, max_pressure_pa=20e3))
    board = SimBoard(rig, lambda: np.zeros(2))
    assert board.max_pressures_pa == (20e3, 20e3)
    board.arm()
    with pytest.raises(ValueError):
        board.set_pressures((25e3, 0.0))


def test_sim_board_has_one_channel_per_muscle():
    rig = rig_with_muscles(4)
    board = SimBoard(rig, lambda: np.array([1e3, 2e3, 3e3, 4e3]))
    assert board.max_pressures_pa == (30e3,) * 4
    board.arm()
    board.set_pressures((1e3, 2e3, 3e3, 4e3))
    assert board.commanded_pa.tolist() == [1e3, 2e3, 3e3, 4e3]
    assert board.read().measured_pa == pytest.approx([1e3, 2e3, 3e3, 4e3], abs=300.0)
    with pytest.raises(ValueError, match="need 4 pressures"):
        board.set_pressures((1e3, 2e3))


def test_sim_board_limits_per_channel_from_each_muscle():
    rig = rig_with_muscles(3)
    muscles = tuple(dataclasses.replace(m, max_pressure_pa=top)
                    for m, top in zip(rig.muscles, (30e3, 20e3, 10e3), strict=True))
    rig = rig.replace(muscles=muscles,
                      controller=dataclasses.replace(rig.controller, max_pressure_pa=10e3))
    board = SimBoard(rig, lambda: np.zeros(3))
    assert board.max_pressures_pa == (30e3, 20e3, 10e3)
    board.arm()
    board.set_pressures((30e3, 20e3, 10e3))
    with pytest.raises(ValueError, match="channel 3"):
        board.set_pressures((0.0, 0.0, 10001.0))


def test_sim_board_refuses_a_plant_of_another_size():
    board = SimBoard(rig_with_muscles(4), lambda: np.zeros(2))
    with pytest.raises(BoardFault, match="2 regulator pressures for 4 channels"):
        board.read()
