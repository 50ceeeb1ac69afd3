"""The hardware rig end to end without hardware: a recorded video as the webcam and the firmware
emulator on a real pseudo-terminal as the Arduino, assembled by the same `build_rig` the server
uses, then driven by the control step and by the live server."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from core.controller import QPController
from core.devices.camera import SimCamera
from core.devices.emulator import PtyBoardEmulator
from core.loop import control_step, target_from_pressures
from core.params import DEFAULT_RIG_PATH, load_rig
from core.plant import Plant
from core.rig import build_rig
from core.statics import StaticsSolver
from core.vision.estimator import MarkerEstimator
from tests.helpers.server_harness import LiveServer, wait_for


@pytest.fixture(scope="module")
def recorded_clip(tmp_path_factory):
    """A 2 s clip of the twin inflating muscle 1, recorded from the simulated camera."""
    rig = load_rig()
    plant = Plant(rig)
    camera = SimCamera(rig, lambda: (plant.theta.copy(), plant.time_s))
    path = tmp_path_factory.mktemp("clip") / "arm.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0,
                             (rig.camera.width_px, rig.camera.height_px))
    for _ in range(60):
        plant.step(1 / 30, (8e3, 0.0))
        writer.write(camera.grab(0.0).image)
    writer.release()
    return path


@pytest.fixture()
def emulator():
    with PtyBoardEmulator() as emu:
        yield emu


def _hardware_rig_file(tmp_path, clip, port):
    text = DEFAULT_RIG_PATH.read_text().replace('kind = "sim"\nname = "sim"',
                                                'kind = "hardware"\nname = "bench"', 1)
    text = text.replace('source = "sim"', f'source = "{clip}"', 1)
    # The emulator is a thread of this test process: on a loaded CI box it can answer later than
    # a USB Arduino does, so its reply deadline is 1 s (link lost after 2 s), not the default
    # 0.2 s. What these tests check (the loop closes, an unplug vents and aborts) is the same.
    text = text.replace('[board]\nkind = "sim"',
                        f'[board]\nkind = "serial"\nport = "{port}"\ntimeout_s = 1.0', 1)
    assert 'kind = "hardware"' in text and 'kind = "serial"' in text
    path = tmp_path / "hardware.toml"
    path.write_text(text)
    return path


def test_hardware_rig_closes_the_loop_through_video_and_the_emulated_board(
        tmp_path, recorded_clip, emulator):
    params = load_rig(_hardware_rig_file(tmp_path, recorded_clip, emulator.path))
    rig = build_rig(params)
    try:
        assert rig.kind == "hardware" and not rig.simulated
        rig.advance(1 / 30)  # real time passes by itself: a no-op
        estimator = MarkerEstimator(params)
        ctrl = QPController(params)
        target = target_from_pressures(StaticsSolver(params), (8e3, 0.0))
        rig.board.arm()
        valid = 0
        for _ in range(40):
            frame = rig.camera.grab(1.0)
            assert frame is not None
            est = estimator.estimate(frame)
            valid += est.valid
            out = control_step(ctrl, est, target)
            rig.board.set_pressures(tuple(out.command_pa))
            reading = rig.board.read()
            assert np.all(np.abs(np.array(reading.setpoints_pa) - out.command_pa) <= 1.0)
            assert all(0.0 <= p <= 30e3 for p in reading.setpoints_pa)
        assert valid >= 38
        rig.board.vent()
        assert rig.board.read().setpoints_pa == (0.0, 0.0)
    finally:
        rig.close()


def test_server_on_the_hardware_rig_vents_and_aborts_when_the_board_is_unplugged(
        tmp_path, recorded_clip, emulator):
    rig_file = _hardware_rig_file(tmp_path, recorded_clip, emulator.path)
    with LiveServer(tmp_path, rig=rig_file, state_source="vision") as srv:
        health = srv.anon.get("/api/health").json()
        assert health["rig"] == "hardware"
        trial_id = srv.start_trial(target={"from_pressure_kpa": [8, 0]}, timeout_s=30)
        wait_for(lambda: srv.state()["state"] == "running", 10.0, what="trial running")
        emulator.unplug()
        record = srv.wait_trial_end(trial_id, timeout_s=20.0)
        assert record["status"] == "aborted"
        assert record["reason"]
        state = srv.state()
        assert state["state"] == "fault" and "board fault" in state["fault"]["reason"], state
        # The host cannot reach a board that is gone; the firmware's watchdog vents it.
        wait_for(lambda: emulator.emulator.state != "ARMED", 5.0, what="watchdog vent")
        assert all(ch.setpoint_kpa == 0.0 for ch in emulator.emulator.channels)


def test_a_rig_file_naming_a_missing_video_is_refused(tmp_path, emulator):
    params = load_rig(_hardware_rig_file(tmp_path, tmp_path / "none.avi", emulator.path))
    params = params.replace(camera=dataclasses.replace(params.camera,
                                                       source=str(tmp_path / "none.avi")))
    from core.devices.base import CameraFault

    with pytest.raises(CameraFault, match="cannot open camera"):
        build_rig(params).close()
