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


# -- the shared-memory reader (issue 22) ------------------------------------------------------

def test_the_seqlock_reader_waits_out_a_slow_writer_instead_of_counting_tries():
    """A writer that holds the block mid-write for longer than 50 quick tries (a loaded host)
    is waited for, within the reader's time bound; past the bound it is a TornRead."""
    import threading

    import numpy as np

    from core.devices.shm_camera import SeqlockBlock, TornRead

    name = f"softarm-seqlock-{os.getpid()}"
    block = SeqlockBlock(name, create=True, kind=1, dims=(1, 1, 1), payload_bytes=8)
    reader = SeqlockBlock(name, kind=1)
    try:
        payload = np.ndarray((1,), np.float64, buffer=block.payload)
        block.write(lambda: payload.__setitem__(0, 1.0), 1.0, 1, extra=7.5)
        inside, release = threading.Event(), threading.Event()

        def slow_fill():
            inside.set()
            release.wait(5.0)
            payload[0] = 2.0

        writer = threading.Thread(target=block.write, args=(slow_fill, 2.0, 2))
        writer.start()
        assert inside.wait(5.0)
        out = np.empty(1)
        src = np.ndarray((1,), np.float64, buffer=reader.payload)
        with pytest.raises(TornRead, match="no consistent copy in 0.05 s"):
            reader.read(lambda: np.copyto(out, src), max_wait_s=0.05)
        # Released while the reader waits: it gets the new copy, not an error.
        threading.Timer(0.2, release.set).start()
        got = reader.read(lambda: np.copyto(out, src), max_wait_s=10.0)
        writer.join(5.0)
        assert got[2] == 2 and out[0] == 2.0
    finally:
        release.set()
        reader.close()
        block.close()


def test_frames_carry_the_twins_plant_time_and_a_torn_read_is_no_frame(monkeypatch):
    import numpy as np

    from core.devices.shm_camera import ShmCamera, ShmFrameWriter

    name = f"softarm-rigtime-{os.getpid()}"
    writer = ShmFrameWriter(name, 4, 4)
    cam = ShmCamera(name, torn_wait_s=0.01)
    try:
        writer.write(np.zeros((4, 4, 3), np.uint8), 100.0, rig_time_s=3.25)
        frame = cam.grab(0.0)
        assert frame.timestamp_s == 100.0 and frame.rig_time_s == 3.25
        writer.write(np.zeros((4, 4, 3), np.uint8), 101.0)
        assert cam.grab(0.0).rig_time_s is None  # a writer with no rig clock
        # A writer that overtakes every copy (a reader off the CPU while frames go by): no
        # consistent copy within the bound is no frame this period, not a camera fault.
        block = writer.block
        block._u64[0] += np.uint64(2)
        real_copy = np.copyto

        def overtaken(dst, src):
            real_copy(dst, src)
            block._u64[0] += np.uint64(2)  # the writer finished another frame meanwhile
        monkeypatch.setattr(np, "copyto", overtaken)
        assert cam.grab(0.0) is None and cam.torn_reads == 1
        monkeypatch.undo()
    finally:
        cam.close()
        writer.close()


def test_the_twins_board_keeps_the_twins_time(tmp_path):
    """The board's watchdog runs on the clock it is given (the twin gives its plant's): while
    that clock stands still (a starved twin) the watchdog does not trip however long the host
    waits; once it runs past the watchdog, it does."""
    from core.devices.emulator import BoardEmulator, EmulatorConfig, PtyBoardEmulator

    clock = {"t": 100.0}
    emulator = BoardEmulator(EmulatorConfig(seed=1))
    with PtyBoardEmulator(emulator, link_path=tmp_path / "ttyBOARD",
                          clock=lambda: clock["t"]) as emu:
        board = SerialBoard.open(emu.path, PARAMS, (30e3, 30e3))
        try:
            board.arm()  # watchdog 2 s of the board's time
            board.set_pressures((5e3, 0.0))
            time.sleep(2.5)  # host time: the board's clock did not move
            assert emulator.state == "ARMED"
            clock["t"] += 2.1
            deadline = time.monotonic() + 10.0
            while emulator.state == "ARMED" and time.monotonic() < deadline:
                time.sleep(0.01)
            assert emulator.state == "FAULT" and emulator.reason == "watchdog"
        finally:
            board.close()


def test_the_twins_plant_waits_for_its_camera():
    """A renderer kept off the CPU holds the plant's clock (within three frame periods of the
    last frame) instead of letting the arm run on unseen: in the rig's own time the camera is
    never silent for long because the host is busy."""
    import threading

    rig = load_rig(RIGS / "sim.toml")
    twin = Twin(rig, name=f"softarm-camlag-{os.getpid()}")
    release = threading.Event()
    real_grab = twin.camera.grab
    calls = {"n": 0}

    def starved_grab(timeout_s=0.0):
        calls["n"] += 1
        if calls["n"] > 3:
            release.wait(10.0)  # the renderer gets no CPU
        return real_grab(timeout_s)

    twin.camera.grab = starved_grab
    try:
        twin.start()
        deadline = time.monotonic() + 10.0
        while calls["n"] <= 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(1.0)  # a second of host time with the renderer stuck
        with twin._lock:
            lead = twin._time_s - twin._camera_plant_t
        assert lead <= twin.max_camera_lag_s + twin.max_step_s, lead
    finally:
        release.set()
        twin.stop()
