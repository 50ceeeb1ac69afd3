"""A controller that misbehaves on purpose, for the tests of the rules every controller runs
under (core/controllers/procedure.py): after ``after`` good periods it returns 45 kPa, NaN or
the wrong number of pressures, raises, or sleeps ``sleep_periods`` periods. Found by its
entry point (tests/helpers/plugins.py makes one) in the loop process as in the tests'."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from core.controllers.api import Controller, ControllerOutput

HOWS = ("45kpa", "nan", "length", "raise", "sleep", "fault")


@dataclass(frozen=True)
class MisbehaveParams:
    how: str = "45kpa"
    after: int = 3
    sleep_periods: float = 10.0

    def __post_init__(self) -> None:
        if self.how not in HOWS:
            raise ValueError(f"how: one of {', '.join(HOWS)}, got {self.how!r}")
        if self.after < 0:
            raise ValueError(f"after: >= 0, got {self.after}")


class Misbehave(Controller):
    name = "test-misbehave"
    version = "0.0.1"
    Params = MisbehaveParams

    def reset(self) -> None:
        self.k = 0

    def compute(self, inp):
        self.k += 1
        n = inp.limits.n
        good = np.full(n, 8e3)  # a pressure that a vent is then seen to take away
        if self.k <= self.params.after:
            return ControllerOutput(good, {"k": self.k})
        how = self.params.how
        if how == "45kpa":
            return ControllerOutput(np.r_[45e3, np.full(n - 1, 0.0)])
        if how == "nan":
            return ControllerOutput(np.r_[np.full(n - 1, 8e3), np.nan])
        if how == "length":
            return ControllerOutput(np.full(n + 1, 8e3))
        if how == "raise":
            raise RuntimeError("deliberate failure")
        if how == "fault":
            return ControllerOutput(good, fault="test-misbehave: its model does not hold")
        time.sleep(self.params.sleep_periods * inp.period_s)
        return ControllerOutput(good)
