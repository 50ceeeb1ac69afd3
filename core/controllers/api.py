"""The controller interface (issue 37): what any controller, the paper's or a lab's, is given
each period and what it returns.

A controller is a class with a ``name``, a ``version``, a ``Params`` type (a frozen dataclass
that validates itself in ``__post_init__``, or a pydantic model) and three methods:

- ``compute(inp: ControllerInput) -> ControllerOutput`` once per control period with a valid
  estimate: the pressures to command (Pa, one per muscle, board channel order) and a small
  record of its own for this period (gains, residual, anything JSON-like it wants kept);
- ``reset()`` before a trial's first period (a controller object serves one trial, but a
  driver may reuse it);
- ``end_of_trial(outcome)`` once when the procedure ends by itself (converged, timeout) or on
  a fault of the controller's; what it returns (a dict or None) is kept as the procedure's
  ``end_summary``.

It is built as ``cls(params, context)`` in the process that runs the loop (the loop process
on the server): a trial's spec travels as (name, params), never as the object, so a
controller need not be picklable. Its commands pass the one pressure check
(core/pressure.py: within [0, min(channel limit, cap)], finite, one per muscle); one that
raises, returns a refused vector or overruns its period budget is a fault (the board vented,
the trial aborted with the reason): core/controllers/procedure.py applies these rules, the
same for every controller. Units are SI (rad, s, Pa) throughout.
"""

from __future__ import annotations

import dataclasses
import typing
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from core.estimation import StateEstimate
from core.loop import Target
from core.params import ControllerParams, RigParams
from core.pressure import PressureLimits

__all__ = ["Controller", "ControllerContext", "ControllerInput", "ControllerOutput",
           "NoParams", "ParamsError", "validate_params", "params_dict"]


class ParamsError(ValueError):
    """A controller's parameters refused: ``field`` names the offending key (None: the whole)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class ControllerContext:
    """What a controller is built with: the rig's parameters (geometry, muscles, regulators:
    ``rig.regulator.time_constant_s`` is their lag), the server's QP settings (``config``:
    rate, stopping error, the pressure cap; the paper's forms use all of it), the pressure
    limits its commands are checked against and the control period."""

    rig: RigParams
    config: ControllerParams
    limits: PressureLimits
    period_s: float

    @classmethod
    def of(cls, rig: RigParams, config: ControllerParams) -> ControllerContext:
        return cls(rig, config, PressureLimits.of(rig.max_pressures_pa, config.max_pressure_pa),
                   1.0 / float(config.rate_hz))


@dataclass(frozen=True)
class ControllerInput:
    """One period's view of the arm, given to ``Controller.compute``.

    ``estimate``: the newest valid StateEstimate (``theta_markers_rad`` (m,), ``theta_grid_rad``
    (n,) on the model's grid, ``timestamp_s`` its capture time); its confidence is ``found``
    (markers seen, of ``len(theta_markers_rad)``) and ``cross_check_rad`` (the worst gap
    between a marker's orientation and its neighbours' chord; NaN where not measured).
    ``omega_rad_s`` (n,): dtheta/dt on the grid, the loop's low-passed finite difference
    (core.loop.VelocityEstimator). ``target``: the shape to reach (markers and grid);
    ``target_rate_rad_s`` (n,) its rate for a moving target, None for a static one.
    ``error_norm``: the paper's ||e_theta|| (rad) of this estimate against the target, which
    is what the convergence rule judges. ``measured_pa`` (N,): the board's last reading, None
    before the first. ``last_command_pa`` (N,): what the loop last commanded. ``t_s``: seconds
    since the trial started; ``period_s``: the control period; ``rig``, ``limits``: as in the
    context (repeated so that a pure function of the input suffices). ``trajectory``: on a
    tracking trial the core.trajectory.Trajectory the target moves along (``at(t)`` the target
    at any t from the trial's start, ``cycle_s`` its period when periodic), for a controller
    that looks ahead or learns per cycle; None for a static target."""

    t_s: float
    period_s: float
    estimate: StateEstimate
    omega_rad_s: np.ndarray | None
    target: Target
    target_rate_rad_s: np.ndarray | None
    error_norm: float
    measured_pa: np.ndarray | None
    last_command_pa: np.ndarray
    rig: RigParams
    limits: PressureLimits
    trajectory: Any = None


@dataclass(frozen=True)
class ControllerOutput:
    """What ``compute`` returns: ``pressures_pa`` (N,) Pa, one per muscle; ``record``: a small
    dict of its own for this period (numbers, short lists, strings). ``fault``: the controller
    refusing to command (its solver failed, its model does not hold): the reason, and the
    loop vents like any fault; the pressures are then ignored."""

    pressures_pa: Any
    record: Mapping[str, Any] = field(default_factory=dict)
    fault: str | None = None


@dataclass(frozen=True)
class NoParams:
    """The parameters of a controller that takes none."""


class Controller(ABC):
    """The base of every controller (see the module's doc). Subclasses set ``name`` (what
    ``POST /api/trials`` and the registry call it), ``version`` and ``Params``, keep
    ``self.params`` and ``self.context`` (set here), and implement ``compute``."""

    name: ClassVar[str]
    version: ClassVar[str] = "0"
    Params: ClassVar[type] = NoParams
    # The rigs it can control: 2, a planar rig (theta in its input); 3, a rig whose muscles
    # sit around the backbone (the estimate's and target's frames, issue 38). A 3D rig's
    # trials refuse a controller without 3 here, by name, before any record.
    dimensions: ClassVar[tuple[int, ...]] = (2,)

    def __init__(self, params: Any, context: ControllerContext) -> None:
        self.params = params
        self.context = context

    @abstractmethod
    def compute(self, inp: ControllerInput) -> ControllerOutput:
        """This period's pressures (and record); called only with a valid estimate."""

    def reset(self) -> None:  # noqa: B027 - a hook: most controllers need nothing here
        """Forget every state kept between periods (called before a trial's first period)."""

    def prepare_trajectory(self, trajectory: Any) -> None:  # noqa: B027 - an optional hook
        """On a tracking trial, once after ``reset`` and before the first period, in the thread
        that builds the controller (the loop process's command thread, not the loop's): the
        core.trajectory.Trajectory it will be given, for work that would not fit a period
        (tables over the cycle). Not called for a static target."""

    def end_of_trial(self, outcome: Any) -> dict[str, Any] | None:
        """The trial ended by itself (``outcome``: core.procedure.Outcome) or on a fault of the
        controller's (``outcome.status`` is ``aborted``, its reason the fault). What it
        returns is kept as the procedure's ``end_summary``."""
        return None


# -- parameters ------------------------------------------------------------------------------
def _coerce(name: str, kind: Any, value: Any) -> Any:
    """A JSON (or ``--set key=value`` string) value as the field's declared scalar type."""
    if isinstance(kind, str):  # postponed annotations that get_type_hints could not resolve
        kind = {"float": float, "int": int, "bool": bool, "str": str}.get(kind, Any)
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
            return value.lower() in ("true", "1")
        raise ParamsError(f"{name}: needs true or false, got {value!r}", name)
    if kind in (int, float):
        if isinstance(value, bool):
            raise ParamsError(f"{name}: needs a number, got {value!r}", name)
        if isinstance(value, str):
            try:
                value = kind(value)
            except ValueError:
                raise ParamsError(f"{name}: needs a number, got {value!r}", name) from None
        if kind is int and isinstance(value, float):
            if not value.is_integer():
                raise ParamsError(f"{name}: needs an integer, got {value!r}", name)
            value = int(value)
        if not isinstance(value, (int, float)):
            raise ParamsError(f"{name}: needs a number, got {value!r}", name)
        if not np.isfinite(value):
            raise ParamsError(f"{name}: needs a finite number, got {value!r}", name)
        return kind(value)
    if kind is str and not isinstance(value, str):
        raise ParamsError(f"{name}: needs a string, got {value!r}", name)
    return value


def validate_params(params_type: type, values: Mapping[str, Any] | None) -> Any:
    """``values`` (a JSON object) as an instance of ``params_type``: a frozen dataclass
    (unknown keys refused, scalars coerced to the declared type, then its ``__post_init__``)
    or a pydantic model (``model_validate``). ParamsError names the field."""
    values = dict(values or {})
    validate = getattr(params_type, "model_validate", None)
    if validate is not None:  # pydantic, without importing it here
        try:
            return validate(values)
        except ValueError as exc:  # pydantic's ValidationError is a ValueError
            errors = getattr(exc, "errors", None)
            loc = None
            if callable(errors):
                first = (errors() or [{}])[0]
                loc = ".".join(str(p) for p in first.get("loc", ())) or None
                msg = first.get("msg", str(exc))
                raise ParamsError(f"{loc}: {msg}" if loc else msg, loc) from exc
            raise ParamsError(str(exc)) from exc
    if not dataclasses.is_dataclass(params_type):
        raise TypeError(f"{params_type!r}: a controller's Params is a dataclass or a pydantic "
                        "model")
    fields = {f.name: f for f in dataclasses.fields(params_type) if f.init}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ParamsError(f"{unknown[0]}: not a parameter (known: "
                          f"{', '.join(sorted(fields)) or 'none'})", unknown[0])
    try:
        hints = typing.get_type_hints(params_type)
    except Exception:  # noqa: BLE001 - unresolvable annotations: coerce by the raw strings
        hints = {n: f.type for n, f in fields.items()}
    coerced = {k: _coerce(k, hints.get(k, Any), v) for k, v in values.items()}
    try:
        return params_type(**coerced)
    except ParamsError:
        raise
    except (TypeError, ValueError) as exc:
        raise ParamsError(str(exc)) from exc


def params_dict(params: Any) -> dict[str, Any]:
    """A validated parameters object as the JSON object it came from (for the record)."""
    dump = getattr(params, "model_dump", None)
    if dump is not None:
        return dict(dump())
    return dataclasses.asdict(params)
