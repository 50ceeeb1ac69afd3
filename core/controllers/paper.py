"""The paper's P and PD forms as controllers on the interface (core/controllers/api.py): thin
adapters over core/controller.py's QPController, whose commands they return unchanged (a test
holds them bit-identical to TrialProcedure's). Their settings are the server's QP settings
(``ControllerContext.config``: the gain bound, k_theta, the regularisations, the cap, the
model correction); they take no parameters of their own.

On a tracking trial (``ControllerInput.trajectory`` given) they do what
core.procedure.TrackingProcedure does at its defaults, bit for bit (tests/core/
test_controller_tracking.py): the QP toward the target the regulators' time constant ahead,
that target's static pressures as the feedforward (weight ``FEEDFORWARD_WEIGHT``) and, in the
PD form, its rate through the velocity estimate's low-pass as omega*."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from core.controller import QPController
from core.controllers.api import Controller, ControllerContext, ControllerInput, ControllerOutput
from core.loop import StepOutput, Target, VelocityEstimator, control_step
from core.procedure import FEEDFORWARD_WEIGHT

__all__ = ["PaperP", "PaperPD", "TrackingAim"]


class TrackingAim:
    """TrackingProcedure's aim for a controller on the interface: where the QP aims at t (the
    target ``lead_s`` ahead), the rate the PD form compares omega with (low-passed like the
    velocity estimate, ``VelocityEstimator.tau_s``) and the feedforward pressures."""

    def __init__(self, lead_s: float, feedforward_weight: float = FEEDFORWARD_WEIGHT) -> None:
        self.lead_s = float(lead_s)
        self.feedforward_weight = float(feedforward_weight)
        self.tau_s = VelocityEstimator().tau_s
        self.reset()

    def reset(self) -> None:
        self._rate: np.ndarray | None = None
        self._rate_t: float | None = None

    def rate(self, rate: np.ndarray, t: float) -> np.ndarray:
        """TrackingProcedure._rate_like_omega, the same arithmetic."""
        if self._rate is None or self._rate_t is None or t <= self._rate_t:
            self._rate, self._rate_t = np.array(rate, dtype=float), t
            return self._rate
        dt = t - self._rate_t
        a = dt / (self.tau_s + dt)
        self._rate = (1 - a) * self._rate + a * np.asarray(rate, dtype=float)
        self._rate_t = t
        return self._rate


class _Paper(Controller):
    version = "1"
    mode = "p"

    def __init__(self, params: Any, context: ControllerContext) -> None:
        super().__init__(params, context)
        config = dataclasses.replace(context.config, mode=self.mode)
        self.qp = QPController(context.rig, config)
        self.aim = TrackingAim(context.rig.regulator.time_constant_s)

    def reset(self) -> None:
        # A fresh QP (no warm start, no model-correction estimate), as a trial's controller is.
        self.qp = QPController(self.context.rig, self.qp.config)
        self.aim.reset()

    def compute(self, inp: ControllerInput) -> ControllerOutput:
        if inp.trajectory is not None:
            return self.track(inp)
        pd = self.mode == "pd"
        out = control_step(self.qp, inp.estimate, inp.target, inp.omega_rad_s if pd else None,
                           target_rate=inp.target_rate_rad_s if pd else None)
        return self._output(out)

    def track(self, inp: ControllerInput, aim_offset_grid: np.ndarray | None = None,
              feedforward_offset_pa: np.ndarray | None = None,
              record: dict[str, Any] | None = None) -> ControllerOutput:
        """One tracking period: the QP toward the target ``lead_s`` ahead (moved by
        ``aim_offset_grid`` (n,) when given), with its feedforward (plus
        ``feedforward_offset_pa`` (N,)). A learning controller adds its corrections here."""
        lead = self.aim.lead_s
        sample = inp.trajectory.at(inp.t_s + lead) if lead > 0 else inp.trajectory.at(inp.t_s)
        target = sample.as_target()
        if aim_offset_grid is not None:
            target = Target(target.theta_markers_rad, target.theta_grid_rad + aim_offset_grid,
                            target.source, target.pressures_pa)
        ff = sample.pressures_pa if self.aim.feedforward_weight > 0 else None
        if ff is not None and feedforward_offset_pa is not None:
            ff = np.asarray(ff, float) + feedforward_offset_pa
        pd = self.mode == "pd"
        rate = self.aim.rate(sample.rate_grid_rad_s, inp.estimate.timestamp_s) if pd else None
        out = control_step(self.qp, inp.estimate, target, inp.omega_rad_s if pd else None,
                           target_rate=rate, feedforward_pa=ff,
                           feedforward_weight=self.aim.feedforward_weight)
        return self._output(out, record)

    @staticmethod
    def _output(out: StepOutput, record: dict[str, Any] | None = None) -> ControllerOutput:
        qp = out.qp
        record = dict(record or {})
        if qp is not None:
            record["residual"] = float(qp.realizability_residual)
            if qp.solved:
                record["gain_mean"] = float(np.mean(qp.gain))
        return ControllerOutput(out.command_pa, record, out.fault)


class PaperP(_Paper):
    """The paper's proportional form: the per-period QP for the pressures and the gain
    function (core/controller.py, docs/model.md)."""

    name = "paper-p"
    mode = "p"


class PaperPD(_Paper):
    """The paper's PD form: the same QP with the velocity term (k_theta, the estimate's omega
    and, for a moving target, its rate)."""

    name = "paper-pd"
    mode = "pd"
