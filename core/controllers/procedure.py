"""A closed-loop trial run by any controller on the interface (core/controllers/api.py), under
the rules that are the same for every controller:

- it is built from its ``ControllerChoice`` (name, parameters) where the loop runs, on the
  procedure's first period: the procedure pickles as its choice, never the controller object;
- each period with a valid estimate it is called once; what it returns passes the one pressure
  check (core/pressure.py ``PressureLimits.check`` against min(channel limit, the cap)): a
  value above its channel's limit, NaN, or a wrong length is a fault with the check's reason;
- a controller that raises, or that reports a fault of its own, is a fault;
- calls that take longer than their budget (``budget_fraction`` of the period, 0.5) on
  ``overrun_limit`` (3) periods in a row are a fault, and so is one call longer than
  ``HARD_PERIODS`` (1) period at once. The time counted is the call's wall time
  less the time its thread waited for a CPU (Linux schedstat's run delay, where readable), so
  a loaded host's scheduler never makes a controller's call look long; sleeping, blocking and
  computing all count, and so does time waiting for the GIL, which another thread may hold for
  tens of ms once (in the web process, loop_process off: a trivial call measured 24 ms there),
  hence three in a row. A call that blocks past the web process's stall rule (no period for
  0.2 s, app/server/supervision/loop_client.py) is caught by that rule first: the loop
  process is stopped, the board vented by the web process, the trial aborted.

A fault is returned in ``Decision.fault`` with the safe pressure: the driver (the server's loop,
app/loop/runner.py) vents the board and aborts the trial with the reason, as for any control
fault. The convergence rule and the timeout are TrialProcedure's (core/procedure.py), judged on
the error the procedure computes itself, never one the controller reports."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from core.controllers.api import Controller, ControllerContext, ControllerInput, ControllerOutput
from core.controllers.registry import ControllerChoice, build
from core.estimation import StateEstimate
from core.loop import StepOutput, Target, VelocityEstimator, error_norm_of
from core.pressure import PressureError, PressureLimits
from core.procedure import _EPS_S, ConvergenceRule, Decision, Outcome

__all__ = ["ControllerProcedure", "BUDGET_FRACTION", "OVERRUN_LIMIT", "HARD_PERIODS", "own_time_s"]

# A controller's call may take this share of the period (the rest is the loop's: the estimate,
# the board exchange, publishing).
BUDGET_FRACTION = 0.5
# Over budget this many periods in a row is a fault (one long call may be another thread's GIL).
OVERRUN_LIMIT = 3
# One call longer than this many periods is a fault at once: no GIL hold is that long in the
# loop process, and the period's own work and the fault's vent (bounded at 0.1 s) must still
# come in under the web process's 0.2 s stall rule (an 83 ms call did not, on the twin).
HARD_PERIODS = 1.0


def own_time_s() -> float:
    """The calling thread's clock that stops while it waits for a CPU: the wall clock less
    schedstat's run delay (where /proc/thread-self/schedstat is not readable, the wall clock)."""
    now = time.perf_counter()
    try:
        with open("/proc/thread-self/schedstat", "rb") as f:
            return now - int(f.read().split()[1]) * 1e-9
    except (OSError, ValueError, IndexError):
        return now


def _said(exc: PressureError) -> str:
    """The check's refusal in the loop's words: the muscle (1-based) and Pa."""
    if exc.index is None or exc.value is None:
        return str(exc)
    if not np.isfinite(exc.value):
        return f"muscle {exc.index + 1}: {float(exc.value)} is not finite"
    return f"muscle {exc.index + 1}: {exc.value:g} Pa outside [0, {exc.top:g}] Pa"


class ControllerProcedure:
    """A trial toward a static ``target`` by the controller ``choice`` names (see the module's
    doc). ``context``: the rig, the QP settings (the stopping error, the cap), the limits and
    the period. ``end_summary``: what the controller's ``end_of_trial`` returned;
    ``last_record``: its last period's record."""

    def __init__(self, choice: ControllerChoice, context: ControllerContext, target: Target,
                 timeout_s: float, hold_s: float, *, stop_at_convergence: bool = True,
                 budget_fraction: float = BUDGET_FRACTION,
                 overrun_limit: int = OVERRUN_LIMIT) -> None:
        if not (np.isfinite(budget_fraction) and budget_fraction > 0):
            raise ValueError(f"budget_fraction must be > 0, got {budget_fraction!r}")
        self.choice = choice
        self.context = context
        self.target = target
        self.timeout_s = float(timeout_s)
        self.hold_s = float(hold_s)
        self.stop_at_convergence = stop_at_convergence
        self.budget_s = float(budget_fraction) * context.period_s
        self.overrun_limit = max(1, int(overrun_limit))
        self.overruns: list[float] = []  # the current run of calls over budget, s
        self.rule = ConvergenceRule(context.config.stop_error, hold_s)
        self.limits = PressureLimits.of(context.limits.effective_pa)
        self.velocity = VelocityEstimator()
        self.safe_pa = np.minimum(np.full(context.limits.n, context.config.safe_pressure_pa),
                                  self.limits.channel_max_pa)
        self.last_command = self.safe_pa.copy()
        self.last_error: float | None = None
        self.last_record: dict[str, Any] = {}
        self.end_summary: dict[str, Any] | None = None
        self.calls = 0
        self.worst_call_s = 0.0
        self._controller: Controller | None = None
        self._ended = False

    # The controller object stays in the process that built it: a pickled procedure (a
    # trial's spec on its way to the loop process) carries its choice and builds anew.
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_controller"] = None
        return state

    def prepare(self) -> None:
        """Build the controller now, in the caller's thread (the loop process's command
        thread), not on the loop thread's first period: finding a package's entry point and
        importing it takes longer than the loop may go without a period (0.2 s)."""
        _ = self.controller

    @property
    def controller(self) -> Controller:
        if self._controller is None:
            self._controller = build(self.choice, self.context)
            self._controller.reset()
        return self._controller

    def _name(self) -> str:
        return f"controller {self.choice.name}"

    def _error(self, estimate: StateEstimate) -> float:
        """The paper's ||e|| of this estimate: over the markers' angles on a planar rig, their
        frames' rotation angles on a 3D one (core.loop.error_norm_of)."""
        return error_norm_of(estimate, self.target)

    def step(self, estimate: StateEstimate | None, t_s: float,
             reading: object | None = None) -> Decision:
        timed_out = t_s >= self.timeout_s - _EPS_S
        if timed_out and not self.stop_at_convergence:
            return self._end(Decision(self.last_command, self._final()))
        out = None
        if estimate is not None:
            if not estimate.valid or estimate.theta_grid_rad is None:
                reason = estimate.reason or "invalid estimate"
                return Decision(self.safe_pa, output=StepOutput(self.safe_pa, float("nan"),
                                                                None, reason), fault=reason)
            omega = self.velocity.update(estimate.theta_grid_rad, estimate.timestamp_s)
            try:
                err = self._error(estimate)
            except ValueError as exc:  # a planar estimate for a 3D target, or the reverse
                return self._fault(str(exc), float("nan"))
            measured = getattr(reading, "measured_pa", None)
            inp = ControllerInput(
                t_s=float(t_s), period_s=self.context.period_s, estimate=estimate,
                omega_rad_s=omega, target=self.target, target_rate_rad_s=None,
                error_norm=err,
                measured_pa=None if measured is None else np.asarray(measured, float),
                last_command_pa=self.last_command.copy(), rig=self.context.rig,
                limits=self.context.limits)
            command, fault = self._call(inp)
            if fault is not None:
                return self._fault(fault, err)
            out = StepOutput(command, err, None, None)
            self.last_command = command
            self.last_error = err
            self.rule.update(err, t_s)
        if self.stop_at_convergence and out is not None and self.rule.held(t_s):
            return self._end(Decision(self.last_command, self._converged(), output=out))
        if timed_out:
            return self._end(Decision(self.last_command, self._final(), output=out))
        return Decision(self.last_command, output=out)

    def _call(self, inp: ControllerInput) -> tuple[np.ndarray, str | None]:
        """The controller's call under the rules: (the checked command, None) or (_, fault)."""
        try:
            controller = self.controller
        except Exception as exc:  # noqa: BLE001 - a plug-in that cannot be built is a fault
            return self.safe_pa, f"{self._name()} could not be built: {type(exc).__name__}: {exc}"
        t0 = own_time_s()
        try:
            result = controller.compute(inp)
        except Exception as exc:  # noqa: BLE001 - a controller that raises is a fault
            return self.safe_pa, f"{self._name()} raised {type(exc).__name__}: {exc}"
        spent = own_time_s() - t0
        self.calls += 1
        self.worst_call_s = max(self.worst_call_s, spent)
        if spent > self.budget_s:
            self.overruns.append(spent)
            if spent > HARD_PERIODS * self.context.period_s:
                return self.safe_pa, (f"{self._name()} overran its period budget: "
                                      f"{spent * 1e3:.1f} ms > {self.budget_s * 1e3:.1f} ms "
                                      f"(more than {HARD_PERIODS:g} period in one call)")
            if len(self.overruns) >= self.overrun_limit:
                took = ", ".join(f"{v * 1e3:.1f}" for v in self.overruns)
                return self.safe_pa, (f"{self._name()} overran its period budget "
                                      f"{len(self.overruns)} periods in a row: {took} ms > "
                                      f"{self.budget_s * 1e3:.1f} ms")
        else:
            self.overruns.clear()
        if not isinstance(result, ControllerOutput):
            return self.safe_pa, (f"{self._name()} returned {type(result).__name__}, not a "
                                  "ControllerOutput")
        self.last_record = dict(result.record or {})
        if result.fault is not None:
            return self.safe_pa, str(result.fault)
        try:
            command = self.limits.check(result.pressures_pa)
        except PressureError as exc:
            return self.safe_pa, f"{self._name()} commanded a refused pressure: {_said(exc)}"
        return np.asarray(command, dtype=float), None

    def _fault(self, reason: str, err: float) -> Decision:
        self._end(None, Outcome("aborted", reason))
        out = StepOutput(self.safe_pa, err, None, reason)
        return Decision(self.safe_pa, output=out, fault=reason)

    def _end(self, decision: Decision | None, outcome: Outcome | None = None) -> Decision | None:
        """The controller's end-of-trial hook, once (its failure is kept, never raised)."""
        outcome = outcome or (decision.outcome if decision is not None else None)
        if not self._ended and self._controller is not None:
            self._ended = True
            try:
                self.end_summary = self._controller.end_of_trial(outcome)
            except Exception as exc:  # noqa: BLE001 - the trial's end stands
                self.end_summary = {"error": f"end_of_trial raised {type(exc).__name__}: {exc}"}
        return decision

    def _converged(self) -> Outcome:
        return Outcome("converged", None, self.rule.below_since if self.stop_at_convergence
                       else self.rule.converged_at)

    def _final(self) -> Outcome:
        err = self.last_error
        if (not self.stop_at_convergence and self.rule.converged_at is not None
                and err is not None and err < self.rule.stop_error):
            return self._converged()
        return Outcome("timeout", f"not converged within {self.timeout_s:g} s")
