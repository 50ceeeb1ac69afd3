"""Assemble a rig: the same object for the sim and the hardware, so the loop cannot tell them
apart (ARCHITECTURE.md, "Two rigs share every line of code above the drivers").

A ``Rig`` owns a camera, a pressure board and, on the sim rig, the plant they observe and drive.
``advance(dt)`` lets simulated time pass (the plant is stepped with the board's setpoints); on
the hardware rig it does nothing, since real time passes by itself.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from core.devices.base import Camera, PressureBoard
from core.kinematics import Grid, make_grid
from core.params import RigParams
from core.plant import Plant

__all__ = ["Rig", "build_rig", "build_sim_rig", "build_hardware_rig"]


@dataclass
class Rig:
    """A camera and a board (and the sim plant, when simulated)."""

    params: RigParams
    grid: Grid
    camera: Camera
    board: PressureBoard
    plant: Plant | None = None

    @property
    def kind(self) -> str:
        return self.params.kind

    @property
    def simulated(self) -> bool:
        return self.plant is not None

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds pass: the sim plant is stepped toward the board's setpoints."""
        if self.plant is not None:
            with self._lock:
                self.plant.step(dt, self.board.commanded_pa)  # type: ignore[attr-defined]

    @property
    def plant_grid(self) -> Grid:
        """The grid the true shape lives on (the plant's; the model's when there is none)."""
        return self.plant.grid if self.plant is not None else self.grid

    def true_theta(self) -> tuple[np.ndarray, float] | None:
        """The plant's true shape and time (sim only; for ``--state truth`` and tests)."""
        if self.plant is None:
            return None
        with self._lock:
            return self.plant.theta.copy(), self.plant.time_s

    def close(self) -> None:
        for device in (self.board, self.camera):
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

    plant = Plant(params)
    board = SimBoard(params, lambda: plant.regulator_pressures_pa, seed=seed,
                     clock=lambda: plant.time_s)
    rig_holder: dict[str, Rig] = {}

    def state() -> tuple[np.ndarray, float]:
        snap = rig_holder["rig"].true_theta()
        assert snap is not None
        return snap

    camera = SimCamera(params, state)
    rig = Rig(params, make_grid(params), camera, board, plant)
    rig_holder["rig"] = rig
    return rig


def build_hardware_rig(params: RigParams) -> Rig:
    """The lab's rig: an OpenCV camera (device index, URL or video file) and the Arduino."""
    from core.devices.camera import open_camera
    from core.devices.serial_board import open_board

    board = open_board(params)
    try:
        camera = open_camera(params)
    except Exception:
        board.close()
        raise
    return Rig(params, make_grid(params), camera, board, None)


def build_rig(params: RigParams, seed: int = 0) -> Rig:
    """The rig a rig file describes (``kind = "sim"`` or ``"hardware"``)."""
    return build_sim_rig(params, seed) if params.kind == "sim" else build_hardware_rig(params)
