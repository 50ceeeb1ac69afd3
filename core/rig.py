"""Assemble a rig: the same object for the sim and the hardware, so the loop cannot tell them
apart (docs/architecture.md, "Two rigs share every line of code above the drivers").

A ``Rig`` owns a camera, a pressure board and, on the sim rig, the plant they observe and drive.
``advance(dt)`` lets simulated time pass (the plant is stepped with the board's setpoints); on
the hardware rig it does nothing, since real time passes by itself.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.devices.base import Camera, PressureBoard
from core.kinematics import Grid, make_grid
from core.params import RigParams
from core.plant import Plant
from core.plants import plant_for, rotations_of_state, state_vector

__all__ = ["Rig", "build_rig", "build_sim_rig", "build_twin_rig", "build_hardware_rig"]

TWIN_BOARD_TIMEOUT_S = 0.5
TWIN_BOARD_WATCHDOG_S = 2.0


@dataclass
class Rig:
    """A camera and a board (and the sim plant, when simulated)."""

    params: RigParams
    grid: Grid
    camera: Camera
    board: PressureBoard
    plant: Plant | None = None
    # The twin process's side channel (core.devices.shm_camera.ShmTruthReader) and the grid
    # its true shape lives on: the true shape without an in-process plant.
    truth: Any = None
    truth_grid: Grid | None = None

    @property
    def kind(self) -> str:
        return self.params.kind

    @property
    def three_d(self) -> bool:
        """A rig whose muscles leave the plane (issue 38): the 3D chain, two cameras."""
        return not self.params.planar

    @property
    def simulated(self) -> bool:
        """In-process, lock-step sim: the loop lets its time pass (``advance``)."""
        return self.plant is not None

    @property
    def has_truth(self) -> bool:
        """The true shape can be read (the in-process sim, or the twin's side channel)."""
        return self.plant is not None or self.truth is not None

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds pass: the sim plant is stepped toward the board's setpoints."""
        if self.plant is not None:
            with self._lock:
                self.plant.step(dt, self.board.commanded_pa)  # type: ignore[attr-defined]

    @property
    def plant_grid(self) -> Grid:
        """The grid the true shape lives on (the plant's; the model's when there is none)."""
        if self.plant is not None:
            return self.plant.grid
        return self.truth_grid if self.truth_grid is not None else self.grid

    def true_theta(self) -> tuple[np.ndarray, float] | None:
        """The plant's true shape and time (sim only; for ``--state truth`` and tests): theta
        (n,) on a planar rig, the segments' rotations flattened (9n,) on a 3D one
        (core.twin.rotations_of_state). From the twin: the plant time on the shared
        monotonic clock, the frames' clock."""
        if self.plant is None:
            if self.truth is None:
                return None
            sample = self.truth.read()
            if sample is None:
                return None
            theta, _plant_t, _rtf, _commands, stamp = sample
            return theta, stamp
        with self._lock:
            return state_vector(self.plant), self.plant.time_s

    def close(self) -> None:
        for device in (self.board, self.camera, self.truth):
            if device is None:
                continue
            try:
                device.close()
            except Exception:  # noqa: BLE001 - closing must reach every device
                pass

    def __post_init__(self) -> None:
        self._lock = threading.Lock()


def build_sim_rig(params: RigParams, seed: int = 0) -> Rig:
    """The digital twin: plant + simulated board (regulators inside the plant) + rendered
    camera of the plant's shape."""
    from core.devices.camera import SimCamera
    from core.devices.sim_board import SimBoard

    plant = plant_for(params)
    board = SimBoard(params, lambda: plant.regulator_pressures_pa, seed=seed,
                     clock=lambda: plant.time_s)
    rig_holder: dict[str, Rig] = {}

    def state() -> tuple[np.ndarray, float]:
        snap = rig_holder["rig"].true_theta()
        assert snap is not None
        return snap

    if params.planar:
        camera = SimCamera(params, state)
    else:
        from core.devices.stereo import SimStereoCamera

        def rotations() -> tuple[np.ndarray, float]:
            vec, t = state()
            return rotations_of_state(vec), t

        camera = SimStereoCamera(params, rotations, seed=seed)
    rig = Rig(params, make_grid(params), camera, board, plant)
    rig_holder["rig"] = rig
    return rig


def twin_board_params(params: RigParams):  # -> core.params.BoardParams
    """The twin's board timings. It is the firmware emulator in a process that shares its
    machine with the server and everything else: on a loaded box a reply can be later than the
    Arduino's 0.2 s and the loop can stall past a 0.5 s watchdog. The sim rig's board gets
    looser timings (the hardware rig keeps its own)."""
    return dataclasses.replace(
        params.board, timeout_s=max(params.board.timeout_s, TWIN_BOARD_TIMEOUT_S),
        watchdog_s=max(params.board.watchdog_s, TWIN_BOARD_WATCHDOG_S))


def build_twin_rig(params: RigParams, endpoints: Any) -> Rig:
    """The sim rig reached as hardware: ``SerialBoard`` on the twin's pty, ``ShmCamera`` on
    its frames, the true shape from its side channel (``endpoints``: core.twin.TwinEndpoints).
    The twin's plant runs in its own process on its own clock: the rig is not ``simulated``."""
    from core.devices.serial_board import SerialBoard
    from core.devices.shm_camera import ShmCamera, ShmTruthReader

    camera = ShmCamera(endpoints.camera)
    try:
        truth = ShmTruthReader(endpoints.truth)
        try:
            board = SerialBoard.open(endpoints.board_port, twin_board_params(params),
                                     params.max_pressures_pa)
        except Exception:
            truth.close()
            raise
    except Exception:
        camera.close()
        raise
    return Rig(params, make_grid(params), camera, board, None, truth=truth,
               truth_grid=plant_for(params).grid)


def build_hardware_rig(params: RigParams) -> Rig:
    """The lab's rig: an OpenCV camera (device index, URL or video file) and the Arduino."""
    from core.devices.camera import open_camera
    from core.devices.serial_board import open_board

    board = open_board(params)
    try:
        camera = open_camera(params) if params.planar else _open_stereo(params)
    except Exception:
        board.close()
        raise
    return Rig(params, make_grid(params), camera, board, None)


def _open_stereo(params: RigParams):
    """A 3D rig's two cameras as one (core/devices/stereo.py PairedCamera): each source of
    ``[stereo]`` opened as ``camera.source`` would be, held to its calibration's size."""
    from core.devices.camera import open_camera
    from core.devices.stereo import open_stereo_camera
    from core.vision.estimator3d import stereo_cameras

    def open_view(source: str):
        return open_camera(params.replace(camera=dataclasses.replace(params.camera,
                                                                     source=source)))

    return open_stereo_camera(params, open_view=open_view, cameras=stereo_cameras(params))


def build_rig(params: RigParams, seed: int = 0) -> Rig:
    """The rig a rig file describes (``kind = "sim"`` or ``"hardware"``)."""
    return build_sim_rig(params, seed) if params.kind == "sim" else build_hardware_rig(params)
