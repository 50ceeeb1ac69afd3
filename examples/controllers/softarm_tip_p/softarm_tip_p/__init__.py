"""tip-p: a plain proportional controller on the tip angle, the template for a controller of
your own (docs/controllers.md).

Each period: e = theta*_tip - theta_tip (rad, the last grid node); each muscle commands its
share of the target's own pressures (when the target was made from pressures and
``feedforward`` is on) plus ``gain_pa_per_rad * e`` on the muscles whose side bends the rod the
way e asks (``side`` +1 toward +theta), each clipped to [0, its limit]. Clipping is the
controller's job: softarm checks, never clamps, and a command over a limit is a fault."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.controllers.api import Controller, ControllerInput, ControllerOutput

__all__ = ["TipP", "TipPParams"]


@dataclass(frozen=True)
class TipPParams:
    """``gain_pa_per_rad``: Pa per rad of tip error (> 0); ``feedforward``: start from the
    target's pressures when it has them."""

    gain_pa_per_rad: float = 20e3
    feedforward: bool = True

    def __post_init__(self) -> None:
        if not (np.isfinite(self.gain_pa_per_rad) and self.gain_pa_per_rad > 0):
            raise ValueError(f"gain_pa_per_rad: must be > 0, got {self.gain_pa_per_rad!r}")


class TipP(Controller):
    name = "tip-p"
    version = "0.1.0"
    Params = TipPParams

    def __init__(self, params: TipPParams, context) -> None:
        super().__init__(params, context)
        self.sides = np.array([m.side for m in context.rig.muscles], dtype=float)
        self.top = np.array(context.limits.effective_pa)

    def compute(self, inp: ControllerInput) -> ControllerOutput:
        err = float(inp.target.theta_grid_rad[-1] - inp.estimate.theta_grid_rad[-1])
        ff = inp.target.pressures_pa if self.params.feedforward else None
        base = np.zeros_like(self.top) if ff is None else np.asarray(ff, dtype=float)
        push = self.params.gain_pa_per_rad * err * self.sides
        command = np.clip(base + np.maximum(push, 0.0), 0.0, self.top)
        return ControllerOutput(command, {"tip_error_rad": err})
