"""Tracking over a horizon (issue 37): a receding-horizon QP over the regulators' lag plans the
paper's P form's feedforward.

The paper's P form on a tracking trial aims its QP at the target the regulators' time constant
tau ahead and pulls its pressures toward the target's static pressures F there, F(t + tau): a
shift that keeps the phase of a first-order lag but not its amplitude (|e^{i w tau} / (1 +
i w tau) - 1| of the swing: 10 % at 0.5 Hz). ``horizon`` keeps the P form's QP, its aim and
its feedback, and replaces that feedforward by a plan: each period, over the next ``horizon_s``
seconds in ``steps`` steps (the first one the control period), the commands whose pressures,
through the lag discretised exactly, inside the box [0, the channel's effective limit] and the
slew band |u - P| <= S tau, bring the model's linearised shape J_k (Q_k - F_k) closest to the
target's (core/controllers/lag_horizon.py has the QP; docs/model.md, "Tracking over a
horizon", its derivation). OSQP solves it, warm-started from the last period's plan; its first
command is the QP's feedforward. What the QP returns is then kept inside the band and the box
about the regulators' predicted pressure (so the regulators never slew) and passes the one
pressure check like any controller's.

What it keeps:

- the model's response J (m markers x N muscles) per phase bin of the cycle, from the rig's
  forward statics (as ilc's projector), and F on a grid four times finer than the period,
  built in ``prepare_trajectory`` before the trial (N + 1 statics solves a bin);
- two predicted states of the lag cascade (regulators P, arm Q; ``arm_tau_s`` = 0: Q = P):
  one under the commands sent (the band's centre, and where the plan starts by default; the
  board's reading replaces P when there is one), one under the plan's own first moves
  (where it starts with ``plan_from=feedforward``);
- with ``learn`` on, ilc's learning (core/controllers/ilc.py, its parameters): the error of
  cycle k moves cycle k+1's aim and the plan's F.

A target that is not periodic is tracked by the paper's P form alone (recorded as ``note``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from core.controllers.api import ControllerContext, ControllerInput, ControllerOutput
from core.controllers.ilc import ILC, ILCParams
from core.controllers.lag_horizon import LagHorizonPlanner, LagModel
from core.inverse_statics import InverseStatics
from core.statics import StaticsSolver

__all__ = ["Horizon", "HorizonParams", "PhaseTable"]

# The step of the finite difference for J: 1 kPa, small against the 10 kPa swing, large against
# the statics solver's tolerance.
_DP_PA = 1e3


@dataclass(frozen=True)
class HorizonParams(ILCParams):
    """``horizon_s``: how far the plan looks ahead (s); ``steps``: its steps (the first the
    control period, the rest equal); ``arm_tau_s``: the arm's own lag behind its statics (s,
    0: none); ``regularization``: rad^2 per kPa^2 toward the target's static pressures where
    the shape does not decide them; ``effort_weight``: rad^2 per kPa^2 on each change of
    command; ``table_bins``: phase bins of the model's response per cycle; ``aim_lead_s``: how
    far ahead the P form's QP aims (< 0: the regulators' tau, as the paper's); ``plan_from``:
    the state the plan starts from, the feedforward's own (its first moves') or the commands
    sent (for isolating that choice: docs/model.md); ``learn``: ilc's
    learning on top (then ilc's parameters, ``gain``, ``cutoff_hz``, ... apply as in ilc)."""

    horizon_s: float = 0.6
    steps: int = 12
    arm_tau_s: float = 0.0
    regularization: float = 1e-3
    effort_weight: float = 1e-4
    table_bins: int = 40
    aim_lead_s: float = -1.0
    plan_from: Literal["feedforward", "sent"] = "sent"
    learn: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.horizon_s <= 10.0:
            raise ValueError(f"horizon_s: must be in (0, 10] s, got {self.horizon_s!r}")
        if not 1 <= self.steps <= 60:
            raise ValueError(f"steps: must be in [1, 60], got {self.steps!r}")
        if not 0.0 <= self.arm_tau_s <= 5.0:
            raise ValueError(f"arm_tau_s: must be in [0, 5] s, got {self.arm_tau_s!r}")
        for name in ("regularization", "effort_weight"):
            value = getattr(self, name)
            if not value >= 0.0:
                raise ValueError(f"{name}: must be >= 0 rad^2/kPa^2, got {value!r}")
        if not self.aim_lead_s <= 5.0:
            raise ValueError(f"aim_lead_s: must be <= 5 s (< 0: tau), got {self.aim_lead_s!r}")
        if self.plan_from not in ("feedforward", "sent"):
            raise ValueError(f"plan_from: feedforward or sent, got {self.plan_from!r}")
        if not 2 <= self.table_bins <= 1000:
            raise ValueError(f"table_bins: must be in [2, 1000], got {self.table_bins!r}")


class PhaseTable:
    """Per phase bin j of a periodic trajectory: the model's response ``jac`` (bins, m, N)
    rad/Pa at the target's static pressures F_j; ``at(t)`` interpolates it linearly over the
    phase."""

    def __init__(self, trajectory: Any, bins: int, forward: StaticsSolver,
                 statics: InverseStatics, ff_step_s: float) -> None:
        self.cycle_s = float(trajectory.cycle_s)
        self.bins = int(bins)
        # The static pressures F on a finer grid (``ff_step_s`` apart): the plan needs them at
        # every step's end each period, and the trajectory's own spline costs ~0.1 ms a call.
        fine = max(self.bins, int(math.ceil(self.cycle_s / ff_step_s)))
        self.ff_pa = np.array([_pressures(trajectory.at(i * self.cycle_s / fine))
                               for i in range(fine)])
        jac = []
        dead = statics.dead_zone_pa
        top = statics.p_max_eff_pa + dead
        for j in range(self.bins):
            sample = trajectory.at(j * self.cycle_s / self.bins)
            p = np.asarray(sample.pressures_pa, float)
            # The response where each muscle acts: from its dead zone up (below it the
            # muscle is slack and its column would be 0, which no plan could use).
            base = np.maximum(p, dead)
            ref = forward.solve(tuple(base)).theta_markers_rad
            cols = []
            for i in range(len(p)):
                step = np.zeros_like(p)
                step[i] = _DP_PA if base[i] + _DP_PA <= top[i] else -_DP_PA
                cols.append((forward.solve(tuple(base + step)).theta_markers_rad - ref)
                            / step[i])
            jac.append(np.array(cols).T)
        self.jac = np.array(jac)

    def pressures(self, t_s: np.ndarray) -> np.ndarray:
        """F (k, N) Pa at the times ``t_s`` (k,), linear between the fine grid's points."""
        fine = len(self.ff_pa)
        x = (np.asarray(t_s, float) % self.cycle_s) / self.cycle_s * fine
        j0 = np.floor(x).astype(int) % fine
        w = (x - np.floor(x))[:, None]
        return (1 - w) * self.ff_pa[j0] + w * self.ff_pa[(j0 + 1) % fine]

    def at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """J (k, m, N) at the times ``t_s`` (k,)."""
        x = (np.asarray(t_s, float) % self.cycle_s) / self.cycle_s * self.bins
        j0 = np.floor(x).astype(int) % self.bins
        j1 = (j0 + 1) % self.bins
        w = (x - np.floor(x))
        jac = (1 - w)[:, None, None] * self.jac[j0] + w[:, None, None] * self.jac[j1]
        return jac


class Horizon(ILC):
    """The paper's P form with a receding-horizon plan over the regulators' lag (OSQP) as its
    feedforward, optionally with ilc's learning (the module's doc)."""

    name = "horizon"
    version = "1"
    mode = "p"
    Params = HorizonParams

    def __init__(self, params: HorizonParams, context: ControllerContext) -> None:
        super().__init__(params, context)
        rig = context.rig
        self.lag = LagModel(rig.regulator.time_constant_s, rig.regulator.slew_rate_pa_s,
                            params.arm_tau_s)
        dt = context.period_s
        rest = max(params.horizon_s - dt, 0.0)
        k = params.steps if rest > 0 else 1
        steps = [dt] + ([rest / (k - 1)] * (k - 1) if k > 1 else [])
        self.steps_s = np.array(steps)
        self.ends_s = np.cumsum(self.steps_s)  # each step's end, from now
        self.planner = LagHorizonPlanner(self.lag, self.steps_s, context.limits.effective_pa,
                                         params.regularization, params.effort_weight)
        self._tables: dict[tuple[float, int], PhaseTable] = {}
        if params.aim_lead_s >= 0:
            self.aim.lead_s = float(params.aim_lead_s)

    def reset(self) -> None:
        super().reset()
        n = self.context.limits.n
        # (P, Q), Pa, both from rest (the trial starts vented): ``x`` the regulators' and the
        # arm's under the commands sent, ``x_ff`` under the plan's own first moves alone.
        self.x = np.zeros((2, n))
        self.x_ff = np.zeros((2, n))
        self._u_ff = np.zeros(n)
        self._t: float | None = None
        self.table: PhaseTable | None = None
        self.iterations: list[int] = []
        self.unsolved = 0

    def prepare_trajectory(self, trajectory: Any) -> None:
        """The phase table (and, learning, ilc's projectors) before the trial's first period,
        off the loop's clock."""
        if _periodic(trajectory):
            self._table(trajectory)
            if self.params.learn:
                super().prepare_trajectory(trajectory)

    def _table(self, trajectory: Any) -> PhaseTable:
        cycle_s = float(trajectory.cycle_s)
        bins = max(2, min(self.params.table_bins,
                          int(math.floor(cycle_s / self.context.period_s + 1e-9))))
        key = (round(cycle_s, 9), bins)
        if key not in self._tables:
            self._tables[key] = PhaseTable(trajectory, bins, self.forward, self.statics,
                                           0.25 * self.context.period_s)
        return self._tables[key]

    def compute(self, inp: ControllerInput) -> ControllerOutput:
        if self.params.learn or not _periodic(inp.trajectory):
            # ilc's learning (its aim and feedforward offsets) through ``track`` below, or,
            # for a target that is not periodic, the paper's controller alone.
            return super().compute(inp)
        return self.track(inp, None, None, {})

    def track(self, inp: ControllerInput, aim_offset_grid: np.ndarray | None = None,
              feedforward_offset_pa: np.ndarray | None = None,
              record: dict[str, Any] | None = None) -> ControllerOutput:
        """The paper's QP (its aim the lag ahead, its feedback) with the planned command as its
        feedforward, in place of the target's static pressures the lag ahead."""
        if not _periodic(inp.trajectory):
            return super().track(inp, aim_offset_grid, feedforward_offset_pa, record)
        if self.table is None:
            self.table = self._table(inp.trajectory)
        t = float(inp.t_s)
        self._predict(inp, t)
        times = t + self.ends_s
        jac = self.table.at(times)
        ff = self.table.pressures(times)
        if feedforward_offset_pa is not None:  # ilc's move of the feedforward, held
            ff = ff + np.asarray(feedforward_offset_pa, float)[None, :]
        # Where the plan starts (``plan_from``): the pressures the commands sent reached (the
        # default, chosen on the rod: seeds 0-2, 0.5 Hz, RMS 0.22-0.24 against 0.33-0.34 from
        # its own feedforward), or the feedforward's own state, so that the plan does not pull
        # the pressures back from where the P form's feedback pushed them (docs/model.md,
        # "Tracking over a horizon"; docs/results.md section 8).
        start, last = ((self.x_ff, self._u_ff) if self.params.plan_from == "feedforward"
                       else (self.x, np.asarray(inp.last_command_pa, float)))
        plan = self.planner.solve(start, last, jac, ff, np.zeros(jac.shape[:2]))
        if not np.all(np.isfinite(plan.u_pa)):
            return ControllerOutput(inp.last_command_pa, {"status": plan.status},
                                    fault=f"horizon QP: no finite plan ({plan.status})")
        if not plan.solved:
            self.unsolved += 1
        self.iterations.append(plan.iterations)
        lead = self.aim.lead_s
        paper_ff = _pressures(inp.trajectory.at(t + lead) if lead > 0 else inp.trajectory.at(t))
        record = {**(record or {}), "status": plan.status, "iterations": plan.iterations,
                  "planned_pa": [round(float(v), 1) for v in plan.u_pa[0]],
                  "predicted_pa": [round(float(v), 1) for v in self.x[0]]}
        self._u_ff = plan.u_pa[0].copy()
        out = super().track(inp, aim_offset_grid, plan.u_pa[0] - paper_ff, record)
        if out.fault is not None:
            return out
        # The command sent kept inside the band the lag's model holds in (|u - P| <= S tau,
        # so the regulators never slew) and the box: the plan's constraints on what is sent.
        band = self.planner.band_kpa * 1e3
        u = np.clip(np.asarray(out.pressures_pa, float), self.x[0] - band, self.x[0] + band)
        u = np.clip(u, 0.0, np.asarray(self.context.limits.effective_pa, float))
        return ControllerOutput(u, out.record)

    def _predict(self, inp: ControllerInput, t: float) -> None:
        """The regulators' and the arm's pressures now, from the last command over the time
        since the last period (exact lag); the board's reading, when given, replaces P."""
        if self._t is not None and t > self._t:
            self.x = self.lag.advance(self.x, inp.last_command_pa, t - self._t)
            self.x_ff = self.lag.advance(self.x_ff, self._u_ff, t - self._t)
        self._t = t
        if inp.measured_pa is not None and np.all(np.isfinite(inp.measured_pa)):
            self.x[0] = np.asarray(inp.measured_pa, float)
            if self.lag.arm_tau_s == 0:
                self.x[1] = self.x[0]

    def end_of_trial(self, outcome: Any) -> dict[str, Any]:
        out = super().end_of_trial(outcome) if self.params.learn else {"note": self.note}
        it = np.array(self.iterations) if self.iterations else np.zeros(1)
        return {**out, "periods": len(self.iterations), "unsolved": self.unsolved,
                "iterations_p50": float(np.percentile(it, 50)),
                "iterations_max": int(it.max())}


def _periodic(trajectory: Any) -> bool:
    return (trajectory is not None and trajectory.cycle_s is not None
            and trajectory.kind == "periodic")


def _pressures(sample: Any) -> np.ndarray:
    if sample.pressures_pa is None:
        raise ValueError("horizon: the trajectory has no static pressures (its feedforward)")
    return np.asarray(sample.pressures_pa, float)
