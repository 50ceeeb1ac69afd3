"""The digital twin as hardware: the chain plant on its own real-time clock, the board firmware
emulator on a pseudo-terminal driving the plant's regulators, and the camera renderer writing
the newest frame into shared memory (docs/architecture.md, "Processes").

The server reaches it exactly as it reaches the arm: ``SerialBoard`` on the pty, a camera
driver on the frames (core/devices/shm_camera.py ``ShmCamera``). The true shape goes on a side
channel that only tests, benches and ``--state truth`` read. ``Twin`` owns three threads in
its process (``softarm twin``, app/cli/twin.py): the plant, stepped by the wall time that
passed (capped per step, so a stall loses time rather than bursting); the camera, rendering at
``camera.fps`` the state ``camera.latency_s`` old; the emulator's pty server. The plant,
renderer and emulator are the same classes the in-process, lock-step sim uses.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from core.devices.camera import SimCamera
from core.devices.emulator import (
    BoardEmulator,
    PtyBoardEmulator,
    TcpBoardEmulator,
    emulator_config,
)
from core.devices.shm_camera import ShmFrameWriter, ShmTruthWriter
from core.params import RigParams
from core.plants import plant_for, rotations_of_state, state_vector

__all__ = ["TwinEndpoints", "Twin"]


@dataclass(frozen=True)
class TwinEndpoints:
    """Where a running twin is reached: the board's pty, the frames' and the truth's
    shared-memory names, and the twin's pid."""

    board_port: str
    camera: str
    truth: str
    pid: int

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @staticmethod
    def from_json(text: str) -> TwinEndpoints:
        raw = json.loads(text)
        if not isinstance(raw, dict):
            raise ValueError("twin endpoints: expected a JSON object")
        try:
            return TwinEndpoints(str(raw["board_port"]), str(raw["camera"]), str(raw["truth"]),
                                 int(raw.get("pid", 0)))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"twin endpoints: {exc}") from exc


class Twin:
    """The plant, its camera and its board, each on its own thread, in real time.

    ``plant_period_s``: how often the plant thread wakes; ``max_step_s`` caps one step (time
    beyond it is lost and shows in the real-time factor). ``name`` prefixes the shared-memory
    blocks (default ``softarm-<pid>``)."""

    def __init__(self, params: RigParams, seed: int = 0, *, name: str | None = None,
                 plant_period_s: float = 0.005, max_step_s: float = 0.05,
                 max_camera_lag_s: float | None = None,
                 link_path: str | None = None,
                 board_tcp: tuple[str, int] | None = None) -> None:
        self.params = params
        # A 3D rig (issue 38: muscles around the backbone) has the 3D chain and two cameras;
        # the truth channel then carries its segments' rotations (9n) for theta (n).
        self.three_d = not params.planar
        self.plant = plant_for(params)  # touched by the plant thread only
        # What the other threads see, swapped under the lock after each step (the step itself
        # runs outside it, so the emulator's replies never wait for the plant).
        self._lock = threading.Lock()
        # One pressure per board channel = per muscle, in the rig's order.
        self._commanded = np.zeros(params.n_muscles)
        self._theta = state_vector(self.plant)
        self._time_s = self.plant.time_s
        self._pressures = self.plant.regulator_pressures_pa
        self._stop = threading.Event()
        self.plant_period_s = plant_period_s
        self.max_step_s = max_step_s
        # The plant waits for its camera: it runs at most this far (plant time) ahead of the
        # last frame's sampling (default three frame periods). On a busy host the renderer,
        # the twin's heaviest thread, falls behind first; a plant that ran on would make the
        # camera silent in the rig's own terms (seen at a load of 31 on 2 cores: 1.28 s of
        # plant time without a frame). Time the plant waits is lost, as a stall's is, and
        # shows in the real-time factor. A camera thread that is dead stops the plant; the
        # server's ShmCamera then sees no new frame for its dead_after_s.
        self.max_camera_lag_s = (3.0 / params.camera.fps if max_camera_lag_s is None
                                 else max_camera_lag_s)
        cam = params.camera
        seeded = params.replace(camera=dataclasses.replace(cam, seed=seed))
        if self.three_d:
            from core.devices.stereo import SimStereoCamera

            # Both views side by side in one frame (core/devices/stereo.py).
            self.camera = SimStereoCamera(seeded, self._rotations_for_camera, seed=seed)
        else:
            self.camera = SimCamera(seeded, self._state_for_camera)
        self._camera_mono = 0.0
        self._camera_plant_t = 0.0
        self._camera_started = False
        self.emulator = BoardEmulator(emulator_config(params, seed=seed), regulators=self)
        # The board on a pty (same machine), or on TCP (``board_tcp``: another container).
        # The board runs on the plant's clock, as the camera's frames do: a twin starved of
        # CPU slows its arm, its camera and its board's watchdog together, so that a board
        # watchdog trip means the server let the arm go uncommanded for watchdog_s of the
        # arm's time (on a loaded box the host's 2 s passed while the plant moved far less).
        self.pty = (TcpBoardEmulator(self.emulator, *board_tcp, clock=self.plant_clock)
                    if board_tcp is not None
                    else PtyBoardEmulator(self.emulator, link_path=link_path,
                                          clock=self.plant_clock))
        prefix = name or f"softarm-{os.getpid()}"
        self.frames = ShmFrameWriter(f"{prefix}-camera", cam.height_px,
                                     cam.width_px * (2 if self.three_d else 1))
        try:
            self.truth = ShmTruthWriter(f"{prefix}-truth", self._theta.size)
        except Exception:
            self.frames.close()
            raise
        self.real_time_factor = 1.0
        self.frames_dropped = 0
        self._threads: list[threading.Thread] = []

    def plant_clock(self) -> float:
        """The plant's time (s): the twin's own clock."""
        with self._lock:
            return self._time_s

    # -- core.devices.emulator.RegulatorLink (emulator thread) --------------------------------
    def command_pa(self, pressures_pa: tuple[float, ...]) -> None:
        with self._lock:
            self._commanded[:] = pressures_pa

    def pressures_pa(self) -> tuple[float, ...]:
        with self._lock:
            p = self._pressures
        return tuple(float(v) for v in p)

    # -- life cycle ---------------------------------------------------------------------------
    def endpoints(self) -> TwinEndpoints:
        if isinstance(self.pty, TcpBoardEmulator):
            host, port = self.pty.address
            board = f"socket://{host}:{port}"
        else:
            board = self.pty.path
        return TwinEndpoints(board, self.frames.block.name, self.truth.block.name, os.getpid())

    def start(self) -> TwinEndpoints:
        self.pty.start()
        self._publish_truth(time.monotonic())
        for target, name in ((self._plant_loop, "twin-plant"), (self._camera_loop, "twin-camera")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        return self.endpoints()

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self.pty.stop()
        self.frames.close()
        self.truth.close()

    @property
    def alive(self) -> bool:
        return bool(self._threads) and all(th.is_alive() for th in self._threads)

    # -- the plant ----------------------------------------------------------------------------
    def _plant_loop(self) -> None:
        last = window_t0 = time.monotonic()
        window_sim = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            dt = min(now - last, self.max_step_s)
            last = now
            with self._lock:
                lead = self._time_s - self._camera_plant_t
            if self._camera_started and lead > self.max_camera_lag_s:
                dt = 0.0  # waiting for the camera
            if dt > 0:
                with self._lock:
                    commanded = self._commanded.copy()
                self.plant.step(dt, commanded)
                theta, t = state_vector(self.plant), self.plant.time_s
                pressures = self.plant.regulator_pressures_pa
                with self._lock:
                    self._theta, self._time_s, self._pressures = theta, t, pressures
                window_sim += dt
            if now - window_t0 >= 1.0:
                self.real_time_factor = window_sim / (now - window_t0)
                window_t0, window_sim = now, 0.0
            self._publish_truth(now)
            left = self.plant_period_s - (time.monotonic() - now)
            if left > 0:
                self._stop.wait(left)

    def _publish_truth(self, mono: float) -> None:
        with self._lock:
            theta, t = self._theta, self._time_s
        self.truth.write(theta, t, self.real_time_factor, self.emulator.counters["rx_lines"],
                         mono)

    # -- the camera ---------------------------------------------------------------------------
    def _state_for_camera(self) -> tuple[np.ndarray, float]:
        with self._lock:
            theta, t = self._theta, self._time_s
            self._camera_plant_t = t
            self._camera_started = True
        self._camera_mono = time.monotonic()
        return theta, t

    def _rotations_for_camera(self) -> tuple[np.ndarray, float]:
        state, t = self._state_for_camera()
        return rotations_of_state(state), t

    def _camera_loop(self) -> None:
        period = 1.0 / self.params.camera.fps
        next_t = time.monotonic()
        while not self._stop.is_set():
            frame = self.camera.grab()
            # The frame shows the plant at sim time frame.timestamp_s; on the shared clock that
            # is the moment of sampling minus how much older the rendered state was.
            stamp = self._camera_mono - (self._camera_plant_t - frame.timestamp_s)
            # When it was taken on the plant's clock goes along: the server judges camera
            # silence on the rig's clock, which a starved twin slows with its plant.
            self.frames.write(frame.image, stamp, self._camera_plant_t)
            next_t += period
            now = time.monotonic()
            if now > next_t:
                self.frames_dropped += int((now - next_t) // period) + 1
                next_t = now
            else:
                self._stop.wait(next_t - now)
