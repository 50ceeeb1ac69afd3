"""The simulated pressure board: the PressureBoard contract in front of the digital twin.

It holds setpoints and arming state only. The regulators' physics (first-order lag, slew limit)
lives in the plant (core/plant.py), which the sim rig steps with ``board.commanded_pa``; ``read()``
reports the plant's regulator pressures (``pressure_source()``) plus the QB3 sensor noise. The board
does not import the plant, so tests can hand it any callable.

Semantics shared with the serial board (tests/helpers/board_contract.py):
- boots vented and disarmed; ``set_pressures`` before ``arm()`` raises BoardFault("not armed");
- ``set_pressures`` refuses (ValueError) non-finite values and values outside [0, max] and leaves
  the setpoints unchanged;
- ``vent()`` sets every setpoint to 0 *and disarms*: resuming needs ``arm()``;
- a fault (``inject_fault`` here; a dead link, the board's watchdog or overpressure trip there)
  vents, makes ``set_pressures`` and ``read`` raise BoardFault and shows in ``status().fault``,
  latched until ``arm()``, which clears it and arms at zero pressure. ``vent()`` always works.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from core.devices.base import BoardFault, BoardReading, BoardStatus, check_setpoints
from core.params import RigParams

__all__ = ["SimBoard"]


class SimBoard:
    """One simulated channel per muscle. ``pressure_source()`` returns the true regulator
    pressures, shape (N,), Pa; ``clock()`` gives reading timestamps (e.g. ``lambda:
    plant.time_s``)."""

    def __init__(self, rig: RigParams, pressure_source: Callable[[], np.ndarray], seed: int = 0,
                 *, clock: Callable[[], float] = time.monotonic) -> None:
        self.max_pressures_pa = rig.max_pressures_pa
        self.n_channels = len(self.max_pressures_pa)
        self._zero = (0.0,) * self.n_channels
        self._source = pressure_source
        self._clock = clock
        self._noise_pa = rig.regulator.sensor_noise_pa
        self._rng = np.random.default_rng(seed)
        self._setpoints = self._zero
        self._armed = False
        self._fault: str | None = None
        self._closed = False
        self._commands = 0

    @property
    def commanded_pa(self) -> np.ndarray:
        """What the regulators are told now, shape (N,), Pa: zero unless armed."""
        return np.array(self._setpoints if self._armed else self._zero)

    def inject_fault(self, reason: str = "injected") -> None:
        """Test hook: behave as a board that just latched a fault (vented, disarmed)."""
        self._fault = reason
        self._armed = False
        self._setpoints = self._zero

    def arm(self) -> None:
        self._check_open()
        self._fault = None
        self._setpoints = self._zero
        self._armed = True

    def set_pressures(self, pressures_pa: tuple[float, float]) -> None:
        values = check_setpoints(pressures_pa, self.max_pressures_pa)
        self._check_usable()
        if not self._armed:
            raise BoardFault("not armed")
        self._setpoints = values
        self._commands += 1

    def read(self) -> BoardReading:
        self._check_usable()
        true = np.asarray(self._source(), dtype=float).reshape(-1)
        if true.shape != (self.n_channels,):
            raise BoardFault(f"the plant reports {true.shape[0]} regulator pressures for "
                             f"{self.n_channels} channels")
        measured = true + self._noise_pa * self._rng.standard_normal(self.n_channels)
        return BoardReading(
            setpoints_pa=self._setpoints if self._armed else self._zero,
            measured_pa=tuple(float(v) for v in measured),
            timestamp_s=float(self._clock()),
        )

    def vent(self) -> None:
        self._setpoints = self._zero
        self._armed = False

    def status(self) -> BoardStatus:
        return BoardStatus(
            connected=not self._closed,
            armed=self._armed,
            fault=self._fault,
            detail={"kind": "sim", "commands": self._commands},
        )

    def close(self) -> None:
        self.vent()
        self._closed = True

    def _check_open(self) -> None:
        if self._closed:
            raise BoardFault("board closed")

    def _check_usable(self) -> None:
        self._check_open()
        if self._fault is not None:
            raise BoardFault(self._fault)
