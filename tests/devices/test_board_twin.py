"""The twin's board wiring for N muscles (core/twin.py): the firmware emulator on the twin's pty
has one channel per muscle, drives the plant's N regulators and reads their N pressures back
through its monitor ADC, and the host's SerialBoard reaches it like the arm's board."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from core.devices.base import BoardFault
from core.devices.serial_board import BoardMismatch, SerialBoard
from core.params import BoardParams, load_rig
from core.twin import Twin

RIGS = Path(__file__).resolve().parents[2] / "rigs"
# Loose timings: the twin's plant thread shares two cores with everything else here.
PARAMS = BoardParams(kind="serial", timeout_s=0.5, watchdog_s=2.0, banner_timeout_s=1.0)


@pytest.mark.parametrize("rig_file", ["sim.toml", "sim_2section.toml"])
def test_the_twins_board_drives_each_muscles_regulator(rig_file):
    rig = load_rig(RIGS / rig_file)
    n = rig.n_muscles
    twin = Twin(rig, name=f"softarm-boardtest-{os.getpid()}-{n}")
    try:
        endpoints = twin.start()
        assert twin.emulator.n_channels == n
        board = SerialBoard.open(endpoints.board_port, PARAMS, rig.max_pressures_pa)
        try:
            assert board.banner.channels == n
            board.arm()
            # A different pressure per muscle, so that a swapped channel shows.
            command = tuple(4e3 + 4e3 * k for k in range(n))
            board.set_pressures(command)
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                measured = board.read().measured_pa
                if all(abs(m - c) < 600.0 for m, c in zip(measured, command, strict=True)):
                    break
                time.sleep(0.05)
            # The plant's regulators (0.15 s lag, 100 kPa/s slew) reached each setpoint: the
            # monitor's 10-bit ADC resolves 49 Pa, the QB3 model adds its sensor noise.
            assert measured == pytest.approx(command, abs=600.0)
            board.vent()
        finally:
            board.close()
    finally:
        twin.stop()


def test_the_twins_board_is_refused_by_a_host_for_another_muscle_count():
    rig = load_rig(RIGS / "sim_2section.toml")
    twin = Twin(rig, name=f"softarm-boardtest-{os.getpid()}-mismatch")
    try:
        endpoints = twin.start()
        with pytest.raises(BoardMismatch, match="has 4 channels but the rig has 2 muscles"):
            SerialBoard.open(endpoints.board_port, PARAMS, (30e3, 30e3))
        assert isinstance(BoardMismatch("x"), BoardFault)  # the server treats it as a fault
    finally:
        twin.stop()
