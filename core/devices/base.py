"""The device Protocols the control loop talks to; sim and real implementations share them.

Units are SI (Pa, s). kPa appears only at the serial wire (core/devices/serial_board.py).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from core.pressure import PressureError, PressureLimits

__all__ = [
    "StateDelay",
    "check_setpoints",
    "BoardFault",
    "CameraFault",
    "BoardReading",
    "BoardStatus",
    "Frame",
    "PressureBoard",
    "Camera",
]


class BoardFault(RuntimeError):
    """The board is gone, latched in a fault, or answered something that cannot be trusted."""


class CameraFault(RuntimeError):
    """The camera is gone or silent."""


@dataclass(frozen=True)
class BoardReading:
    """One READ: what the board was told and what the regulators' sensors measure, one value
    per channel (channel i drives the rig's muscles[i])."""

    setpoints_pa: tuple[float, ...]
    measured_pa: tuple[float, ...]
    timestamp_s: float


@dataclass(frozen=True)
class BoardStatus:
    connected: bool
    armed: bool
    fault: str | None = None
    detail: dict = field(default_factory=dict)


@runtime_checkable
class PressureBoard(Protocol):
    """N pressure channels, one per muscle, in the rig's muscle order; N = len(max_pressures_pa).

    ``set_pressures`` refuses (ValueError) a vector of another length than N and any value that
    is not finite or lies outside [0, max_pressure_pa] of its channel: it never clamps. Callers
    that want clamping do it before the call (the control step does). Any transport failure raises
    BoardFault and leaves ``status().fault`` set.
    """

    max_pressures_pa: tuple[float, ...]

    def arm(self) -> None: ...

    def set_pressures(self, pressures_pa: tuple[float, ...]) -> None: ...

    def read(self) -> BoardReading: ...

    def vent(self) -> None: ...

    def status(self) -> BoardStatus: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class Frame:
    """One camera image: BGR uint8 of shape (H, W, 3), with its capture time and index.
    ``rig_time_s``: when it was taken on the rig's own clock, where the rig has one apart from
    the host's (the twin's plant time, which slows when the twin's process is starved of CPU);
    None for a camera on the host's clock."""

    image: np.ndarray
    timestamp_s: float
    index: int
    rig_time_s: float | None = None


@runtime_checkable
class Camera(Protocol):
    """A source of frames. ``grab`` returns the newest frame not yet returned, waiting at most
    ``timeout_s``; None when none came (the loop treats that as camera silence)."""

    def grab(self, timeout_s: float) -> Frame | None: ...

    def close(self) -> None: ...


def check_setpoints(pressures_pa: object, max_pressures_pa: tuple[float, ...]
                    ) -> tuple[float, ...]:
    """The contract's refusal rule (core/pressure.py's one check): one finite value per
    channel, each within [0, max] of its channel, else ValueError (nothing is clamped)."""
    try:
        return PressureLimits.of(max_pressures_pa).check(pressures_pa)
    except PressureError as exc:
        if exc.index is None:
            raise ValueError(str(exc)) from None
        if not math.isfinite(exc.value):
            raise ValueError(f"channel {exc.index + 1}: pressure {exc.value!r} is not "
                             "finite") from None
        raise ValueError(f"channel {exc.index + 1}: {exc.value:.1f} Pa outside "
                         f"[0, {exc.top:.1f}] Pa; refused") from None


class StateDelay:
    """A simulated camera's latency: the states it was shown (any array) with their times, and
    the one ``latency_s`` old at each new time (the oldest kept when none is that old). A
    time that goes backwards (a plant reset) starts a new history. Shared by the sim's one
    camera and its stereo pair (core/devices/camera.py, core/devices/stereo.py)."""

    def __init__(self, latency_s: float) -> None:
        self.latency_s = float(latency_s)
        self._times: deque[float] = deque()
        self._states: deque[np.ndarray] = deque()

    def __call__(self, state: np.ndarray, t: float) -> tuple[np.ndarray, float]:
        if self._times and t < self._times[-1]:
            self._times.clear()
            self._states.clear()
        self._times.append(t)
        self._states.append(state)
        target = t - self.latency_s
        # Drop history older than what the latency needs, keeping one state at or before it.
        while len(self._times) > 1 and self._times[1] <= target:
            self._times.popleft()
            self._states.popleft()
        k = max(bisect.bisect_right(list(self._times), target) - 1, 0)
        return self._states[k], self._times[k]
