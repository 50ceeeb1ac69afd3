"""Why the horizon's plan from the commands sent (``plan_from=sent``) beats the plan from its
own feedforward (docs/results.md section 8, "Issue 37: a horizon over the lag"): the two
things ``plan_from`` switches, one at a time, on the same CLI trial as docs/run_issue37.sh.

``plan_from`` hands the plan two things from one side or the other: the state it starts from
(the regulators' pressures under the commands sent, or under the plan's own first moves) and
the last command its effort term prices a change from (the command sent, or the plan's own
last first move). This script registers ``horizon-iso``, the horizon at ``plan_from=sent``
whose plan is given each of the two from the side its parameters name (``start``, ``anchor``:
``sent`` | ``feedforward``); both ``sent`` is the default horizon, both ``feedforward`` is
``plan_from=feedforward`` (the same code path: the horizon's own track, the solve only handed
other arguments; they reproduced hz_tune_05_sent and hz_tune_05 to the digits recorded).
Each trial's ``controller_end`` in tracking.json adds what the commands did: ``dp_rms_kpa``,
the RMS over periods and muscles of the regulators' pressure under the commands sent less that
under the plan's own first moves (how far the P form's
feedback and the band moved the pressures from the feedforward's); ``band_frac``, the
fraction of periods where the command sent sits on the band |u - P| = S tau; with
``shadow=true`` also the plan solved from the other start each period (diagnostics only, a
second planner, not sent): ``du0_rms_kpa`` the RMS of this plan's first move less the
other's, and ``du0_slope`` its least-squares slope on the pressure difference (the first
move's response to where the pressures are); ``p_err_rms_kpa`` the regulators' pressure
under the commands sent less the target's static pressure now, ``fb_rms_kpa`` the command sent
less the plan's first move (what the P form's feedback and the band add to the feedforward),
``u0_ff_rms_kpa`` the plan's first move less the paper's feedforward F(t + tau).

    PYTHONPATH=. .venv/bin/python docs/horizon_plan_from.py experiment tracking \\
        --plant elastica-endclamp --mode p --frequency-hz 0.5 --cycles 3 --trials 3 \\
        --seed 0 --workers 1 --controller horizon-iso --set start=feedforward --out DIR

(``--workers 1``: the trials in this process, where the registration holds.)
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.controllers import registry
from core.controllers.api import ControllerContext, ControllerInput, ControllerOutput
from core.controllers.horizon import Horizon, HorizonParams
from core.controllers.lag_horizon import LagHorizonPlanner


@dataclass(frozen=True)
class IsoParams(HorizonParams):
    """``start``: the state the plan starts from; ``anchor``: the last command its effort term
    prices a change from (``sent`` | ``feedforward`` each); ``shadow``: also solve the plan
    from the other start (recorded, never sent); ``start_mix`` in [0, 1]: the plan starts
    from x_ff + start_mix (x - x_ff) instead (0: the feedforward's state, 1: the sent's)."""

    start: str = "sent"
    anchor: str = "sent"
    shadow: bool = False
    start_mix: float = -1.0

    def mixed(self) -> bool:
        return 0.0 <= self.start_mix <= 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("start", "anchor"):
            if getattr(self, name) not in ("sent", "feedforward"):
                raise ValueError(f"{name}: sent or feedforward, got {getattr(self, name)!r}")
        if not (self.start_mix < 0 or self.mixed()):
            raise ValueError(f"start_mix: in [0, 1] (< 0: start decides), got {self.start_mix!r}")
        if self.plan_from != "sent":
            raise ValueError("horizon-iso: plan_from stays sent (start and anchor switch it)")


class HorizonIso(Horizon):
    """The horizon whose plan gets its start and its last command from the sides named."""

    name = "horizon-iso"
    Params = IsoParams

    def __init__(self, params: IsoParams, context: ControllerContext) -> None:
        super().__init__(params, context)
        self._solve = self.planner.solve
        self.planner.solve = self._iso_solve  # type: ignore[method-assign]
        p = self.params
        self._shadow = (LagHorizonPlanner(self.lag, self.steps_s, context.limits.effective_pa,
                                          p.regularization, p.effort_weight)
                        if p.shadow else None)

    def reset(self) -> None:
        super().reset()
        self._dp: list[np.ndarray] = []
        self._du0: list[np.ndarray] = []
        self._band = 0
        self._n = 0
        self._p_err: list[np.ndarray] = []
        self._fb: list[np.ndarray] = []
        self._u0_ff: list[np.ndarray] = []

    def _iso_solve(self, x0: np.ndarray, last: np.ndarray, jac: np.ndarray, ff: np.ndarray,
                   miss: np.ndarray) -> Any:
        # Called by Horizon.track with (self.x, the last command sent) at plan_from=sent.
        p = self.params
        start = self.x_ff if p.start == "feedforward" else x0
        if p.mixed():
            start = self.x_ff + p.start_mix * (self.x - self.x_ff)
        anchor = self._u_ff if p.anchor == "feedforward" else last
        plan = self._solve(start, anchor, jac, ff, miss)
        dp = np.asarray(self.x[0] - self.x_ff[0], float)
        self._dp.append(dp)
        if self.table is not None and self._t is not None:
            t = np.array([self._t])
            self._p_err.append(self.x[0] - self.table.pressures(t)[0])
            lead = self.aim.lead_s
            self._u0_ff.append(plan.u_pa[0] - self.table.pressures(t + max(lead, 0.0))[0])
        if self._shadow is not None:
            other = self.x if p.start == "feedforward" else self.x_ff
            alt = self._shadow.solve(other, anchor, jac, ff, miss)
            sign = 1.0 if p.start == "sent" else -1.0  # (from sent) - (from feedforward)
            self._du0.append(sign * (plan.u_pa[0] - alt.u_pa[0]))
        return plan

    def track(self, inp: ControllerInput, aim_offset_grid: np.ndarray | None = None,
              feedforward_offset_pa: np.ndarray | None = None,
              record: dict[str, Any] | None = None) -> ControllerOutput:
        out = super().track(inp, aim_offset_grid, feedforward_offset_pa, record)
        if out.fault is None and self.table is not None:
            band = self.planner.band_kpa * 1e3
            gap = np.abs(np.asarray(out.pressures_pa, float) - self.x[0])
            self._band += int(np.any(gap >= band - 1.0))
            self._n += 1
            self._fb.append(np.asarray(out.pressures_pa, float) - self._u_ff)
        return out

    def end_of_trial(self, outcome: Any) -> dict[str, Any]:
        out = super().end_of_trial(outcome)
        dp = np.array(self._dp) / 1e3 if self._dp else np.zeros((1, 1))
        out.update(start=self.params.start, anchor=self.params.anchor,
                   dp_rms_kpa=round(float(np.sqrt(np.mean(dp ** 2))), 4),
                   band_frac=round(self._band / max(self._n, 1), 4),
                   start_mix=self.params.start_mix)
        for key, rows in (("p_err_rms_kpa", self._p_err), ("fb_rms_kpa", self._fb),
                          ("u0_ff_rms_kpa", self._u0_ff)):
            if rows:
                out[key] = round(float(np.sqrt(np.mean((np.array(rows) / 1e3) ** 2))), 4)
        if self._du0:
            du = np.array(self._du0) / 1e3
            x, y = dp[:len(du)].ravel(), du.ravel()
            out.update(du0_rms_kpa=round(float(np.sqrt(np.mean(y ** 2))), 4),
                       du0_slope=round(float(x @ y / max(x @ x, 1e-12)), 4))
        return out


registry.BUILTINS[HorizonIso.name] = HorizonIso


if __name__ == "__main__":
    from app.cli import main

    sys.exit(main(sys.argv[1:]))
