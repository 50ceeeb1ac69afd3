"""The 3D hardware rig end to end without hardware (issue 38): two recorded videos as its two
cameras (the ``[stereo]`` table's sources, paired into one side-by-side frame), their
calibration file, and the firmware emulator on a pseudo-terminal as the Arduino; assembled by
the server's own ``build_rig`` and driven by the live server."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from core.devices.emulator import BoardEmulator, PtyBoardEmulator, emulator_config
from core.devices.stereo import SimStereoCamera
from core.muscle_ring import load_rig3d
from core.plant3d import Plant3D
from core.rig import build_rig
from core.vision.estimators import estimator_for
from core.vision.render3d import sim_camera_pair
from core.vision.stereo_calibrate import StereoCalibration
from tests.helpers.server_harness import LiveServer, wait_for

RING3 = Path(__file__).resolve().parents[2] / "rigs" / "sim_ring3.toml"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """3 s of the twin bending toward muscle 1 (1.5 kPa), each camera's view in its own
    lossless video, and the pair's calibration file (the sim's own cameras)."""
    rig = load_rig3d(RING3)
    plant = Plant3D(rig)
    camera = SimStereoCamera(rig, lambda: (plant.rotations, plant.time_s))
    w, h = rig.camera.width_px, rig.camera.height_px
    d = tmp_path_factory.mktemp("stereo")
    paths = [d / "camera1.avi", d / "camera2.avi"]
    writers = [cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (w, h))
               for p in paths]
    for _ in range(90):
        plant.step(1 / 30, (1.5e3, 0.0, 0.0))
        image = camera.grab(0.0).image
        writers[0].write(image[:, :w])
        writers[1].write(image[:, w:])
    for wr in writers:
        wr.release()
    calib = StereoCalibration(sim_camera_pair(rig), (0.0, 0.0), 0.0, (0, 0, 0), 0.0)
    return paths, calib.save(d / "stereo.json")


@pytest.fixture()
def emulator():
    rig = load_rig3d(RING3)
    with PtyBoardEmulator(BoardEmulator(emulator_config(rig))) as emu:
        yield emu


def _rig_file(tmp_path, recorded, port) -> Path:
    (a, b), calib = recorded
    text = RING3.read_text().replace('kind = "sim"\nname = "sim-ring3"',
                                     'kind = "hardware"\nname = "bench3d"', 1)
    # Emulated in this test's process: the reply deadline of a loaded box (as the planar
    # hardware test's), and a board watchdog of 2 s (the twin's: a loop process that waits
    # for a CPU on a loaded CI box once tripped the 0.5 s one before the trial began).
    text = text.replace('[board]\nkind = "sim"',
                        f'[board]\nkind = "serial"\nport = "{port}"\ntimeout_s = 1.0\n'
                        'watchdog_s = 2.0', 1)
    text += (f'\n[stereo]\nsources = ["{a}", "{b}"]\ncalibration = "{calib}"\n'
             'max_skew_s = 0.02\n')
    assert 'kind = "hardware"' in text and 'kind = "serial"' in text
    path = tmp_path / "hardware3d.toml"
    path.write_text(text)
    return path


def test_the_3d_hardware_rig_pairs_its_two_videos_into_valid_estimates(tmp_path, recorded,
                                                                        emulator):
    params = load_rig3d(_rig_file(tmp_path, recorded, emulator.path))
    rig = build_rig(params)
    try:
        assert rig.kind == "hardware" and rig.three_d and not rig.simulated
        estimator = estimator_for(params)
        valid = 0
        for _ in range(30):
            frame = rig.camera.grab(1.0)
            assert frame is not None and frame.image.shape == (720, 2560, 3)
            est = estimator.estimate(frame)
            valid += est.valid
        assert valid >= 28
        assert est.three_d and est.points_m[-1][1] > 0.05  # bent toward muscle 1 (+y)
    finally:
        rig.close()


def test_a_3d_hardware_server_vents_and_aborts_when_the_board_is_unplugged(
        tmp_path, recorded, emulator):
    with LiveServer(tmp_path, rig=_rig_file(tmp_path, recorded, emulator.path)) as srv:
        health = srv.anon.get("/api/health").json()
        assert health["rig"] == "hardware" and health["n_muscles"] == 3
        tid = srv.start_trial(target={"bends": [{"direction_deg": 90, "magnitude_kpa": 1.5}]},
                              timeout_s=30)
        wait_for(lambda: srv.state()["state"] == "running", 10.0, what="trial running")
        srv.wait_samples(tid, 3)
        assert any(ch.setpoint_kpa > 0 for ch in emulator.emulator.channels)
        emulator.unplug()
        record = srv.wait_trial_end(tid, timeout_s=20.0)
        assert record["status"] == "aborted" and record["reason"]
        state = srv.state()
        assert state["state"] == "fault" and "board fault" in state["fault"]["reason"], state
        wait_for(lambda: emulator.emulator.state != "ARMED", 5.0, what="watchdog vent")
        assert all(ch.setpoint_kpa == 0.0 for ch in emulator.emulator.channels)
        assert np.isfinite(record["samples_count"])
