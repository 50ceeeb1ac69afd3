"""The paper's P and PD forms as controllers on the interface (core/controllers/api.py): thin
adapters over core/controller.py's QPController, whose commands they return unchanged (a test
holds them bit-identical to TrialProcedure's). Their settings are the server's QP settings
(``ControllerContext.config``: the gain bound, k_theta, the regularisations, the cap, the
model correction); they take no parameters of their own."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from core.controller import QPController
from core.controllers.api import Controller, ControllerContext, ControllerInput, ControllerOutput
from core.loop import control_step

__all__ = ["PaperP", "PaperPD"]


class _Paper(Controller):
    version = "1"
    mode = "p"

    def __init__(self, params: Any, context: ControllerContext) -> None:
        super().__init__(params, context)
        config = dataclasses.replace(context.config, mode=self.mode)
        self.qp = QPController(context.rig, config)

    def reset(self) -> None:
        # A fresh QP (no warm start, no model-correction estimate), as a trial's controller is.
        self.qp = QPController(self.context.rig, self.qp.config)

    def compute(self, inp: ControllerInput) -> ControllerOutput:
        pd = self.mode == "pd"
        out = control_step(self.qp, inp.estimate, inp.target, inp.omega_rad_s if pd else None,
                           target_rate=inp.target_rate_rad_s if pd else None)
        qp = out.qp
        record: dict[str, Any] = {}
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
