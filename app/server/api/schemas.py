"""Request and response models of the REST API (kPa and named units at this edge).

One model family per resource, as in the FastAPI full-stack template: ``XCreate``/``XSpec`` for
what a client sends, ``XPublic`` for what the server answers (every route names its
``response_model``). Request models are strict (no ``true`` → 1.0, no ``"10"`` → 10.0), forbid
unknown fields, refuse NaN and infinities, and give every number a range the loop can use.

Limits that depend on the running rig carry a marker in their JSON schema
(``x-rig-maximum: max_pressure_kpa``, ``x-rig-minimum: period_s``, ``x-rig-items: n_markers``
or ``n_muscles``): app/server/api/main.py writes the rig's value into /openapi.json, and the
service checks the same value, with a 422 naming the field. Every pressure vector has one
entry per muscle in channel order (``rig.muscles``; 1..MAX_MUSCLES here, the rig's N in
/openapi.json).
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    field_validator,
    model_validator,
)

from app.loop.protocol import LoopState as LoopStateEnum
from core.calibration import CalibrationSpec
from core.params import MAX_MUSCLES

__all__ = [
    "ANGLE_MAX_RAD", "PRESSURE_LIMIT_KPA", "ID_MAX", "free_parameters",
    "TargetSpec", "Bend", "NamedTargetCreate", "ShapeSpec", "PressureShapeSpec", "TrajectorySpec",
    "TrialTargetSpec",
    "ControllerSpec", "TrialCreate", "PressureCommand", "TrackingSummaryPublic",
    "CalibrationCreate",
    "ErrorBody", "FieldError", "HealthPublic", "MusclePublic", "PressureVector", "Snapshot",
    "TargetPublic", "NamedTargetPublic",
    "ControllerPublic", "ControllerParamPublic", "ControllerInfoPublic",
    "TrialCreated", "TrialPublic", "SamplePublic", "SamplesPublic",
    "PressurePublic", "LoopStatePublic", "EStopPublic", "ControllerSettings", "ShapePublic",
    "CalibrationCreated",
    "CalibrationPublic", "CalibrationApplied",
    "TrialUpdate", "TrialGroup", "TrialDiff", "DiffRow", "RigConfigPublic",
    "FramePublic", "FramesPublic", "PlaybackRequest", "PlaybackInstant",
    "StrictNumber", "StrictInteger", "IsoTime", "ResumeRequest",
]

# Marker angles: a few turns either way. A real arm bends well under one turn; beyond this a
# number is a typo or a fuzzer, and would drive the QP to a pressure limit.
ANGLE_MAX_RAD = round(4 * math.pi, 6)
# The schema's ceiling for any pressure; the running rig's (lower) maximum is checked too and
# written into /openapi.json.
PRESSURE_LIMIT_KPA = 1000.0
# The largest id/offset a request may name (the database stores up to 2^63 - 1). Ids and
# offsets beyond it are unknown (404) or refused (422), never a database overflow (500).
# 2^53, not the database's 2^63 - 1: JSON numbers are doubles to most clients (JavaScript, and
# the schema's own "maximum"), and 2^63 - 1 is not one, so a validator compares against
# 9223372036854775808 and lets 2^63 + 191 through.
ID_MAX = 2**53

# Numbers in a query string as a person writes them. Python's float() and int(), which
# pydantic follows, also read "1_0" as 10 and " 1" as 1; a query is not Python source, so
# those are refused (422) rather than guessed at.
_NUMBER_RE = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_INTEGER_RE = re.compile(r"[+-]?[0-9]+")
# An ISO 8601 date, optionally with a time: "0.5" is not a time (pydantic reads a number as
# seconds since 1970).
_ISO_TIME_RE = re.compile(r"[0-9]{4}-[0-9]{2}-[0-9]{2}(?:[T ][0-9:.]+(?:Z|[+-][0-9:]+)?)?",
                          re.IGNORECASE)


def _strict(pattern: re.Pattern, what: str):
    def check(value: Any) -> Any:
        if isinstance(value, str) and pattern.fullmatch(value) is None:
            raise ValueError(f"{value[:40]!r} is not {what}")
        return value
    return BeforeValidator(check)


StrictNumber = _strict(_NUMBER_RE, "a plain decimal number")
StrictInteger = _strict(_INTEGER_RE, "a plain integer")
IsoTime = _strict(_ISO_TIME_RE, "an ISO 8601 time (2026-01-31 or 2026-01-31T12:00:00Z)")

_RIG_PRESSURE = {"x-rig-maximum": "max_pressure_kpa"}
_RIG_PERIOD = {"x-rig-minimum": "period_s"}

PressureKPa = Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=PRESSURE_LIMIT_KPA,
                                     json_schema_extra=_RIG_PRESSURE)]
# A pressure vector: one entry per muscle (channel order). The schema allows 1..MAX_MUSCLES;
# /openapi.json and the service (app/server/lab.py check_pressures_kpa) hold it to the rig's N.
_RIG_MUSCLES = {"x-rig-items": "n_muscles"}
PressureVector = Annotated[list[PressureKPa], Field(min_length=1, max_length=MAX_MUSCLES,
                                                    json_schema_extra=_RIG_MUSCLES)]
AngleRad = Annotated[float, Field(allow_inf_nan=False, ge=-ANGLE_MAX_RAD, le=ANGLE_MAX_RAD)]


def _integral(v: Any) -> Any:
    # JSON Schema's "integer" includes 5.0; strict validation would refuse it (but true and
    # "5" stay refused).
    return int(v) if isinstance(v, float) and v.is_integer() else v


def _range(lo: float, hi: float, *, lo_open: bool = False) -> Any:
    if lo_open:
        return Annotated[float, Field(allow_inf_nan=False, gt=lo, le=hi)]
    return Annotated[float, Field(allow_inf_nan=False, ge=lo, le=hi)]


_TWO_FRAMES_S = math.ceil(2 * CalibrationSpec.frame_period_s * 1e6) / 1e6

_TARGET_FORMS = ("from_pressure_kpa", "theta_markers_rad", "capture", "named", "bends")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


def _one_of(*forms: str) -> dict[str, Any]:
    return {"oneOf": [{"required": [f]} for f in forms]}


class Bend(_Strict):
    """One section's bend (issue 38): toward ``direction_deg`` around the backbone (the
    muscles' angle convention, the rod bends toward a muscle at its angle), with the two
    muscles either side of it sharing ``magnitude_kpa`` (all of it on a muscle at exactly
    that angle)."""

    direction_deg: float = Field(allow_inf_nan=False, ge=-360.0, le=360.0)
    magnitude_kpa: PressureKPa


class TargetSpec(_Strict):
    """Exactly one of: the static shape at given pressures (one per muscle), the marker
    angles (one per marker of the rig; a planar rig's), the current estimate (``capture:
    true``), a saved target's ``named``, or a bend per section (``bends``, from the clamp
    outward: the form for a rig whose muscles sit around the backbone). The forms are not
    nullable: a form is given or left out (the schema's ``oneOf`` says so)."""

    model_config = ConfigDict(json_schema_extra=_one_of(*_TARGET_FORMS))

    from_pressure_kpa: PressureVector = Field(None)
    theta_markers_rad: list[AngleRad] = Field(
        None, min_length=1, max_length=200, json_schema_extra={"x-rig-items": "n_markers"})
    capture: Literal[True] = Field(None, description="true: the current estimate",
                                   json_schema_extra={"type": "boolean"})
    named: str = Field(None, min_length=1, max_length=100)
    bends: list[Bend] = Field(None, min_length=1, max_length=MAX_MUSCLES,
                              json_schema_extra={"x-rig-items": "n_sections"})

    @field_validator("capture", mode="before")
    @classmethod
    def _capture_true(cls, v: Any) -> Any:
        if v is not True:  # strict: 1 is not true, false is not meaningful
            raise ValueError("capture: only true is meaningful (omit it otherwise)")
        return v

    @model_validator(mode="after")
    def _exactly_one(self) -> TargetSpec:
        given = [k for k in _TARGET_FORMS if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of from_pressure_kpa, theta_markers_rad, capture, named, "
                "bends" + (f" (got {', '.join(given)})" if given else "")
            )
        return self


class NamedTargetCreate(TargetSpec):
    model_config = ConfigDict(json_schema_extra={
        **_one_of("from_pressure_kpa", "theta_markers_rad", "capture", "bends"),
        "not": {"required": ["named"]}})

    name: str = Field(min_length=1, max_length=100, pattern=r"^[\w .:+-]+$")

    @model_validator(mode="after")
    def _not_named(self) -> NamedTargetCreate:
        if self.named is not None:
            raise ValueError("a named target is saved from a shape, not from another name")
        return self


class ShapeSpec(TargetSpec):
    """One shape of a trajectory: a target form that names a fixed shape (from pressures,
    marker angles or a saved target's name; not ``capture``, which is the arm's shape at an
    instant the request cannot fix)."""

    model_config = ConfigDict(json_schema_extra={
        **_one_of("from_pressure_kpa", "theta_markers_rad", "named"),
        "not": {"required": ["capture"]}})

    @model_validator(mode="after")
    def _not_capture(self) -> ShapeSpec:
        if self.capture is not None:
            raise ValueError("a trajectory's shape is given by pressures, marker angles or a "
                             "saved target's name, not captured")
        return self


class PressureShapeSpec(ShapeSpec):
    """An end of a periodic trajectory: a static shape made from pressures, its own
    ``from_pressure_kpa`` or a saved target's ``named`` (one made from pressures)."""

    model_config = ConfigDict(json_schema_extra={
        **_one_of("from_pressure_kpa", "named"),
        "not": {"anyOf": [{"required": ["capture"]}, {"required": ["theta_markers_rad"]}]}})

    @model_validator(mode="after")
    def _from_pressures(self) -> PressureShapeSpec:
        if self.theta_markers_rad is not None:
            raise ValueError("a periodic trajectory goes between static shapes made from "
                             "pressures: give from_pressure_kpa, or a saved target made "
                             "from them")
        return self


# A trajectory's times, in seconds; their rig-dependent bounds (x-rig-*) are written into
# /openapi.json: the loop period, and the regulators' slew (app/server/lab.py schema_limits).
_TrackTime = Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=3600.0)]
# The schema's maximum frequency and minimum transition are those any two shapes within the
# rig's range can follow at the regulators' slew (pi f |dP| and pi |dP| / 2T at the largest
# |dP|); the server holds a smaller swing to its own bound (core.trajectory check_trajectory),
# so it may go faster than the schema's figure.
# At least half a cycle in the longest duration (3600 s); the server holds each request to
# half a cycle in its own duration_s (app/server/services/trajectories.py min_frequency_hz).
_Frequency = Annotated[float, Field(allow_inf_nan=False, ge=1.0 / 7200.0, le=100.0,
                                    json_schema_extra={
    "x-rig-maximum": "tracking_max_frequency_hz"})]
_Transition = Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=3600.0,
                                     json_schema_extra={
                                         "x-rig-minimum": "tracking_min_transition_s"})]
_Duration = Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=3600.0,
                                   json_schema_extra=_RIG_PERIOD)]
_TRAJECTORY_FIELDS = {"periodic": ("between", "frequency_hz", "duration_s", "lead_s"),
                      "sequence": ("targets", "hold_s", "transition_s", "and_back",
                                   "duration_s", "lead_s")}
_TRAJECTORY_REQUIRED = {"periodic": ("between", "frequency_hz", "duration_s"),
                        "sequence": ("targets", "hold_s", "transition_s")}


def _trajectory_kinds() -> dict[str, Any]:
    """The schema's rule of kinds: each kind's required fields, and none of the other's."""
    every = {f for fields in _TRAJECTORY_FIELDS.values() for f in fields}
    branches = []
    for kind, fields in _TRAJECTORY_FIELDS.items():
        foreign = sorted(every - set(fields))
        branches.append({"properties": {"kind": {"const": kind}},
                         "required": ["kind", *_TRAJECTORY_REQUIRED[kind]],
                         "not": {"anyOf": [{"required": [f]} for f in foreign]}})
    return {"oneOf": branches}


class TrajectorySpec(_Strict):
    """A moving target (core.trajectory). ``periodic``: the static shape at pressures going
    back and forth between the two shapes of ``between`` (each made from pressures) with a
    smooth profile of ``frequency_hz``, for ``duration_s``. ``sequence``: ``targets`` (at
    least two, each listed once) in turn, each held ``hold_s`` and moved to the next over
    ``transition_s``; ``and_back``: then back through them to the first (S, C: S, C, S); for
    ``duration_s`` (unset: one pass). ``lead_s``: how far ahead the controller looks along
    the trajectory (unset: the procedure's default, the regulators' time constant). A tracking
    trial ends ``completed`` at ``duration_s``, never by the stopping error. Fields are given
    or left out, never null (as the target forms)."""

    model_config = ConfigDict(json_schema_extra=_trajectory_kinds())

    kind: Literal["periodic", "sequence"]
    between: list[PressureShapeSpec] = Field(None, min_length=2, max_length=2,
                                             json_schema_extra={"uniqueItems": True})
    frequency_hz: _Frequency = Field(None)
    targets: list[ShapeSpec] = Field(None, min_length=2, max_length=100,
                                     json_schema_extra={"uniqueItems": True})
    hold_s: _TrackTime = Field(None)
    transition_s: _Transition = Field(None)
    and_back: bool = Field(None)
    duration_s: _Duration = Field(None)
    lead_s: Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=5.0)] = Field(None)

    @model_validator(mode="after")
    def _fields_of_kind(self) -> TrajectorySpec:
        mine = _TRAJECTORY_FIELDS[self.kind]
        other = [k for k in ("between", "frequency_hz", "targets", "hold_s", "transition_s",
                             "and_back") if k not in mine and getattr(self, k) is not None]
        if other:
            raise ValueError(f"{', '.join(other)}: not a field of a {self.kind} trajectory "
                             f"(it takes {', '.join(mine)})")
        missing = [k for k in _TRAJECTORY_REQUIRED[self.kind] if getattr(self, k) is None]
        if missing:
            raise ValueError(f"{', '.join(missing)}: required for a {self.kind} trajectory")
        return self

    @field_validator("between", "targets")
    @classmethod
    def _each_once(cls, shapes: list[ShapeSpec] | None, info) -> list[ShapeSpec] | None:
        # The schema's uniqueItems: the same shape twice is no motion (periodic), and a
        # sequence that returns says and_back.
        seen: dict[str, int] = {}
        for i, shape in enumerate(shapes or []):
            key = repr(sorted(shape.model_dump(exclude_none=True).items()))
            if key in seen:
                raise ValueError(f"shape {i} repeats shape {seen[key]}; list each once"
                                 + (" (and_back: true returns through them)"
                                    if info.field_name == "targets" else ""))
            seen[key] = i
        return shapes


_TRIAL_TARGET_FORMS = (*_TARGET_FORMS, "trajectory")


class TrialTargetSpec(TargetSpec):
    """A trial's target: one of TargetSpec's forms, or a ``trajectory`` (a moving target; only
    a trial follows one, so PUT /api/target and saved targets do not take it)."""

    model_config = ConfigDict(json_schema_extra=_one_of(*_TRIAL_TARGET_FORMS))

    trajectory: TrajectorySpec = Field(None)

    @model_validator(mode="after")
    def _exactly_one(self) -> TrialTargetSpec:  # type: ignore[override]
        given = [k for k in _TRIAL_TARGET_FORMS if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of from_pressure_kpa, theta_markers_rad, capture, named, "
                "bends, trajectory" + (f" (got {', '.join(given)})" if given else ""))
        return self

    def static(self) -> TargetSpec:
        """The same target as a TargetSpec (a form other than trajectory)."""
        return TargetSpec(**self.model_dump(exclude_none=True))


class ControllerSettings(_Strict):
    """A partial update of the live controller configuration (PUT /api/controller: the
    paper's QP; unset fields keep their value).

    Ranges: where the scaled QP stays well-conditioned (measured: OSQP solves every state of
    a grid of shapes across them; 1e308 made the problem non-convex in floating point)."""

    mode: Literal["p", "pd"] | None = None
    gain_lower_bound: _range(1.0, 1e9) | None = None
    k_theta: _range(1.0, 1e9) | None = None
    gain_upper_ratio: _range(1.0, 1e6, lo_open=True) | None = None
    regularization: _range(1e-6, 1e3) | None = None
    pressure_regularization: _range(1e-9, 1e3) | None = None
    p_max_kpa: Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=PRESSURE_LIMIT_KPA,
                                      json_schema_extra=_RIG_PRESSURE)] | None = None
    stop_error: _range(0.0, 10.0, lo_open=True) | None = None
    hold_s: _range(0.0, 60.0) | None = None
    model_correction: bool | None = None  # beyond the paper (core/model_correction.py)


class ControllerSpec(ControllerSettings):
    """A trial's controller: the settings above, and optionally a named controller.

    Ranges: where the scaled QP stays well-conditioned (measured: OSQP solves every state of
    a grid of shapes across them; 1e308 made the problem non-convex in floating point)."""

    # Bring your own controller (issue 37, docs/controllers.md): a controller by its name
    # (built in: paper-p, paper-pd; or a package's ``softarm.controllers`` entry point) and
    # its parameters, for one trial. Left out: the paper's QP, exactly as before. The fields
    # above still set the stopping error, the hold and the pressure cap it runs under.
    name: str | None = Field(None, min_length=1, max_length=100,
                             pattern=r"^[A-Za-z0-9][\w.:-]*$")
    params: dict[str, Any] | None = Field(None, max_length=100)


TimeoutS = Annotated[float, Field(allow_inf_nan=False, ge=0.001, le=3600.0,
                                  json_schema_extra=_RIG_PERIOD)]


Tag = Annotated[str, Field(min_length=1, max_length=50, pattern=r"^[\w .:+/=-]+$")]
Note = Annotated[str, Field(max_length=4000)]


def _distinct_tags(tags: list[str] | None) -> list[str] | None:
    if tags is not None and len(set(tags)) != len(tags):
        raise ValueError("tags: lists a tag twice")
    return tags


class TrialCreate(_Strict):
    # A tracking trial ends at its trajectory's duration_s: it takes no timeout_s.
    model_config = ConfigDict(json_schema_extra={"not": {
        "required": ["target", "timeout_s"],
        "properties": {"target": {"required": ["trajectory"]}}}})

    name: str = Field(min_length=1, max_length=200)
    tags: list[Tag] | None = Field(None, max_length=20, json_schema_extra={"uniqueItems": True})
    note: Note | None = None
    target: TrialTargetSpec | None = None
    controller: ControllerSpec | None = None
    timeout_s: TimeoutS | None = Field(None, description="at least one loop period; not with "
                                       "a trajectory, which ends at its duration_s")

    @model_validator(mode="after")
    def _tags_once(self) -> TrialCreate:
        _distinct_tags(self.tags)
        return self


class TrialUpdate(_Strict):
    """Run metadata changed after the fact (unset fields keep their value; ``note: ""``
    clears the note). No field may be null: leave it out instead."""

    model_config = ConfigDict(json_schema_extra={"minProperties": 1})

    name: str = Field(None, min_length=1, max_length=200)  # type: ignore[assignment]
    tags: list[Tag] = Field(None, max_length=20,  # type: ignore[assignment]
                            json_schema_extra={"uniqueItems": True})
    note: Note = None  # type: ignore[assignment]

    @model_validator(mode="after")
    def _something(self) -> TrialUpdate:
        if self.name is None and self.tags is None and self.note is None:
            raise ValueError("give at least one of name, tags, note")
        _distinct_tags(self.tags)
        return self


class PressureCommand(_Strict):
    """Open-loop setpoints, one per muscle (channel order)."""

    pressure_kpa: PressureVector


def free_parameters(n_muscles: int) -> tuple[str, ...]:
    """The calibration's free parameters on a rig of ``n_muscles`` muscles: per-muscle knobs
    are numbered 1..N in channel order (core.calibration's names)."""
    return ("ej", *(f"force_scale_{i}" for i in range(1, n_muscles + 1)),
            *(f"dead_zone_{i}" for i in range(1, n_muscles + 1)), "clamp_angle", "camera_roll")


# Any rig's; /openapi.json lists the running rig's (x-rig-enum), the service refuses others.
FreeParameter = Annotated[Literal[free_parameters(MAX_MUSCLES)],  # type: ignore[misc]
                          Field(json_schema_extra={"x-rig-enum": "free_parameters"})]
N_FREE_PARAMETERS = len(free_parameters(MAX_MUSCLES))


class CalibrationCreate(_Strict):
    """A calibration sweep (app/server/services/calibration_job.py). Unset: the default sweep (each
    muscle
    alone at 1..30 kPa, then pairs), every parameter free, core.calibration.CalibrationSpec's
    settling. ``pressures_kpa``: sweep points, each a pressure vector (one entry per muscle)."""

    pressures_kpa: list[PressureVector] | None \
        = Field(None, min_length=3, max_length=200, json_schema_extra={"uniqueItems": True})
    free: list[FreeParameter] | None = Field(None, min_length=1, max_length=N_FREE_PARAMETERS,
                                             json_schema_extra={"uniqueItems": True})
    settle_timeout_s: Annotated[float, Field(allow_inf_nan=False, ge=0.001, le=600.0,
                                             json_schema_extra=_RIG_PERIOD)] | None = None
    # At least two camera frames (core.calibration.CalibrationSpec.frame_period_s).
    settle_window_s: Annotated[float, Field(allow_inf_nan=False, ge=_TWO_FRAMES_S, le=60.0)] \
        | None = None
    settle_tolerance_rad: _range(0.0, 0.5, lo_open=True) | None = None
    average_frames: Annotated[int, Field(ge=1, le=1000)] | None = None

    _integral_frames = field_validator("average_frames", mode="before")(
        classmethod(lambda cls, v: _integral(v)))

    @model_validator(mode="after")
    def _distinct(self) -> CalibrationCreate:
        if self.pressures_kpa is not None:
            seen: dict[tuple[float, ...], int] = {}
            for i, p in enumerate(self.pressures_kpa):
                key = tuple(p)
                if key in seen:
                    raise ValueError(f"pressures_kpa: needs at least 3 distinct points, each "
                                     f"once; point {i} repeats point {seen[key]}")
                seen[key] = i
        if self.free is not None and len(set(self.free)) != len(self.free):
            raise ValueError("free: lists a parameter twice")
        return self


# -- responses -------------------------------------------------------------------------------
class FieldError(BaseModel):
    field: str = Field(description="dotted with indices, e.g. target.from_pressure_kpa[0]")
    message: str
    type: str


class ErrorBody(BaseModel):
    """Every error: ``detail`` is text; a 422 adds one entry per field in ``errors``."""

    detail: str
    errors: list[FieldError] | None = None


# The loop's states as the API names them: the loop's own enum (app/loop/protocol.py).
LoopState = Literal[tuple(state.value for state in LoopStateEnum)]  # type: ignore[valid-type]


class MusclePublic(BaseModel):
    """One muscle of the rig; its index in ``muscles`` is its board channel minus one."""

    name: str
    side: Literal[1, -1] = Field(description="+1 bends toward +theta, -1 toward -theta")
    span_start_m: float
    span_end_m: float
    offset_m: float
    max_pressure_kpa: float = Field(description="the most this channel accepts: the "
                                    "muscle's and the regulator's limit, whichever is lower")
    angle_deg: float | None = Field(None, description="its angle around the backbone "
                                    "(issue 38; +-90 on a planar rig)")


class HealthPublic(BaseModel):
    status: Literal["ok", "degraded", "down"] = Field(
        description="ok; degraded: the loop runs but something it needs does not "
        "(``problems`` says what: a dead twin, a database that cannot be written); down: the "
        "loop does not run")
    problems: list[str] = Field(default_factory=list)
    rig: Literal["sim", "hardware"]
    rig_name: str
    state: LoopState | None
    fault: str | None = Field(None, description="in fault or estop: the reason, which says "
                              "what was done (the vent confirmed or not) and what to do")
    state_source: Literal["vision", "truth"]
    n_markers: int
    n_muscles: int = Field(description="N: the length of every pressure vector")
    dimension: Literal[2, 3] = Field(2, description="3: a rig whose muscles sit around the "
                                     "backbone (issue 38: 3D targets, two cameras); 2: planar")
    muscles: list[MusclePublic] = Field(description="in channel order (channel i+1 drives "
                                        "muscles[i])")
    max_pressure_kpa: float = Field(description="the lowest channel's maximum")
    rate_hz: float
    viser_url: str | None
    interrupted_at_start: int


class LoopStats(BaseModel):
    model_config = ConfigDict(extra="allow")  # the runner's timing of the period's parts

    rate_hz: float  # achieved: periods completed per second of the rig's time, last 5 s
    nominal_hz: float | None = None  # the controller's rate
    step_p50_ms: float
    step_p99_ms: float
    missed: int  # schedule slots that passed with no step, since start
    late: int | None = None  # periods that overran by less than one
    periods: int | None = None
    missed_last_minute: int | None = None


class TrialBrief(BaseModel):
    id: int
    name: str
    status: str
    elapsed_s: float
    # "trial" (a posture), "tracking" (its target moves: target_markers_rad is the target
    # now) or "calibration" (a sweep).
    kind: Literal["trial", "tracking", "calibration"] | None = None
    controller: dict[str, Any] | None = Field(
        None, description="a named controller's own record of the last period (issue 37; "
        "the ilc's cycle and per-cycle RMS so far); absent for the paper's QP")


class FaultInfo(BaseModel):
    reason: str
    at: str


class Snapshot(BaseModel):
    """The loop's latest state (also the websocket's ``snapshot`` message)."""

    type: Literal["snapshot"]
    seq: int
    t: float
    state: LoopState
    theta_markers_rad: list[float] | None
    target_markers_rad: list[float] | None
    error_norm: float | None
    stop_error: float
    command_kpa: list[float] | None
    measured_kpa: list[float] | None = Field(
        description="the board's reading this period (null when it gave none; read in every "
                    "state, so a vent shows the pressure falling)")
    gain: list[float] | None
    residual: float | None
    markers_found: int
    points_m: list[list[float]] | None
    loop: LoopStats
    trial: TrialBrief | None
    fault: FaultInfo | None
    rig: Literal["sim", "hardware"]


class TargetPublic(BaseModel):
    source: str = Field(description="pressure, markers, capture, named or direction")
    theta_markers_rad: list[float]
    pressure_kpa: list[float] | None = None
    name: str | None = None
    # A bend per section's target (issue 38) and a 3D rig's target (its marker and grid
    # frames as rotation vectors, rad, and its tip, m: app/server/records/three_d.py).
    bends: list[Bend] | None = None
    dimension: int | None = None
    rotvec_markers_rad: list[list[float | None]] | None = None
    rotvec_grid_rad: list[list[float | None]] | None = None
    tip_m: list[float | None] | None = None
    # PUT /api/target only: how far the target is from the arm's reach (TargetReach below).
    reach: TargetReach | None = None


class NamedTargetPublic(BaseModel):
    id: int
    name: str
    source: str
    theta_markers_rad: list[float]
    pressure_kpa: list[float] | None
    created_at: str


class ControllerPublic(BaseModel):
    model_config = ConfigDict(extra="allow")  # fields other rounds add (e.g. model_correction)

    mode: Literal["p", "pd"]
    gain_lower_bound: float
    k_theta: float
    gain_upper_ratio: float
    regularization: float
    pressure_regularization: float
    p_max_kpa: float
    stop_error: float
    hold_s: float
    rate_hz: float
    model_correction: bool = False


class ControllerParamPublic(BaseModel):
    """One parameter of a named controller's ``Params`` (app/server/services/controllers.py):
    its JSON type (``other``: a type a form cannot edit as one value), its default (absent:
    required, or a default that is not plain JSON), its ``choices`` (a ``Literal``'s values)
    and the bounds its declaration states
    (pydantic constraints, ``Annotated`` ones, or the dataclass field's metadata); checks made
    only in ``__post_init__`` are not listed (the 409 names them)."""

    name: str
    type: Literal["number", "integer", "boolean", "string", "other"]
    default: Any = None
    required: bool = False
    choices: list[Any] | None = None  # a ``Literal``'s values: one of these
    minimum: float | None = None
    maximum: float | None = None
    exclusive_minimum: bool = False
    exclusive_maximum: bool = False
    description: str | None = None


class ControllerInfoPublic(BaseModel):
    """A controller a trial can name (``controller.name`` of POST /api/trials, a queued
    trial, ``softarm experiment --controller``). ``source``: ``built-in`` (core's) or
    ``entry point`` (an installed package's ``softarm.controllers`` entry point: then
    ``entry_point`` is its ``module:Class`` and ``package`` its distribution). ``error``: a
    package whose entry point does not load (it cannot be chosen until fixed)."""

    name: str
    version: str
    description: str
    source: Literal["built-in", "entry point"]
    dimensions: list[int] = Field(default_factory=lambda: [2], description="the rigs it "
                                  "controls: 2 planar, 3 muscles around the backbone")
    entry_point: str | None = None
    package: str | None = None
    package_version: str | None = None
    params: list[ControllerParamPublic]
    error: str | None = None


# not_started: a start the loop did not carry out (it refused, or did not answer before the
# start's deadline); the record stays, with the reason, so that no id is given twice.
TrialStatus = Literal["running", "converged", "timeout", "stopped", "aborted", "interrupted",
                      "completed", "not_started"]


class NearestReachable(BaseModel):
    error_rad: float  # the paper's ||e|| between that shape and the target
    pressure_kpa: list[float]  # the pressures that hold it, one per muscle


class TargetReach(BaseModel):
    """The target's reach, as the trial's record keeps it
    (app.server.services.service.nearest_reach)."""
    # The QP's realizability residual at the target (||l - l*|| / ||l*|| with the arm at the
    # target): near 0 when the controller's model holds the shape exactly.
    target_residual: float | None = None
    # Whether the nearest static shape was searched for (residual above 1, a target not made
    # from pressures); then ``nearest_reachable`` is that shape (absent if the search failed).
    searched: bool
    nearest_reachable: NearestReachable | None = None
    warnings: list[str] = Field(default_factory=list)


TargetPublic.model_rebuild()  # its ``reach`` is a TargetReach, defined after it


class TrialCreated(BaseModel):
    id: int
    # The trial's status when the start was answered: a short trial can have ended already.
    status: TrialStatus
    target_residual: float | None = None
    # "reachable": the residual alone says so (no warning will come); "searching": the
    # nearest-shape search runs after this answer and reports by the ``target_reach`` event
    # and the trial's ``reach``.
    reach: Literal["reachable", "searching"]
    warnings: list[str] = Field(default_factory=list)


class TrialGroup(BaseModel):
    key: str
    count: int
    converged: int
    trial_ids: list[int]
    mean_time_to_converge_s: float | None
    mean_final_error: float | None


class DiffRow(BaseModel):
    key: str
    a: Any = None
    b: Any = None
    same: bool


class TrialDiff(BaseModel):
    a: int
    b: int
    target: list[DiffRow]
    controller: list[DiffRow]
    rig: list[DiffRow]
    differing: int


class RigConfigPublic(BaseModel):
    id: int
    name: str
    kind: str
    digest: str
    created_at: str | None
    params: dict[str, Any]


class FramePublic(BaseModel):
    n: int
    t_s: float
    found: int
    valid: bool
    reason: str | None


class FramesPublic(BaseModel):
    trial_id: int
    duration_s: float
    frames: list[FramePublic]


class PlaybackRequest(_Strict):
    trial_id: int = Field(ge=0, le=ID_MAX)
    t_s: float = Field(ge=0.0, le=1e6, allow_inf_nan=False)

    _integral_id = field_validator("trial_id", mode="before")(
        classmethod(lambda cls, v: _integral(v)))


class PlaybackInstant(BaseModel):
    """A recorded trial at ``t_s``: the sample at or before it (``k``, ``sample_t_s``), the
    rod's joints in the rod frame (``points_m``: y, z down, m), the target's marker angles and
    the camera frame taken then (``frame``, for /frames/{n}.jpg). ``mode`` live: the 3D view
    shows the live arm and the other fields are null."""

    mode: Literal["live", "playback"] = "playback"
    trial_id: int | None = None
    t_s: float | None = None
    duration_s: float | None = None
    k: int | None = None
    sample_t_s: float | None = None
    error_norm: float | None = None
    theta_markers_rad: list[float] | None = None
    target_markers_rad: list[float] | None = None
    points_m: list[list[float]] | None = None
    command_kpa: list[float | None] | None = None
    measured_kpa: list[float | None] | None = None
    frame: int | None = None
    frame_t_s: float | None = None
    # A 3D trial's instant (issue 38; null for a planar one): the sample's marker frames as
    # rotation vectors (rad, core/rod3d.py's world frame), their centres (m), confidences,
    # and the target's marker rotation vectors.
    rotvec_markers_rad: list[list[float | None] | None] | None = None
    points_markers_m: list[list[float | None] | None] | None = None
    confidence: list[float | None] | None = None
    target_rotvec_markers_rad: list[list[float | None] | None] | None = None
    # ... and its rod in 3D for the viser view: the clamp and the markers' centres, and the
    # target's centreline (m, the same frame).
    points3d_m: list[list[float]] | None = None
    target_points3d_m: list[list[float]] | None = None


class TrackingSummaryPublic(BaseModel):
    """How well a tracking trial followed its trajectory (core.tracking.TrackingSummary):
    RMS of ||e_theta|| after the first cycle, the worst ||e_theta||, and the lag (s) that best
    aligns the measured marker angles with the target's. Null where the trial ended before
    there was enough to say (an e-stop in the first cycle)."""

    model_config = ConfigDict(extra="allow")  # what core's summary adds

    rms_error_after_first_cycle: float | None = None
    worst_error: float | None = None
    lag_s: float | None = None
    cycle_rms: list[float | None] | None = Field(
        None, description="RMS ||e_theta|| of each cycle, in order (a named controller's "
        "trial: a learning controller's error falls cycle by cycle)")
    controller_end: dict[str, Any] | None = Field(
        None, description="what a named controller said at the trial's end (its "
        "end_of_trial: the ilc's learned correction, which can seed the next trial of the "
        "same trajectory, and its fallback reason if it fell back)")


class TrialPublic(BaseModel):
    model_config = ConfigDict(extra="allow")  # metadata other rounds add (tags, note, ...)

    id: int
    name: str
    status: TrialStatus
    reason: str | None
    started_at: str | None
    ended_at: str | None
    time_to_converge_s: float | None
    final_error: float | None
    final_pressure_kpa: list[float] | None
    target: dict[str, Any]
    controller: dict[str, Any]
    timeout_s: float
    samples_count: int
    rig_config_id: int | None
    replay: bool
    tags: list[str] = Field(default_factory=list)
    note: str | None = None
    rig_name: str | None = None
    frames: bool = False
    reach: TargetReach | None = None
    # A tracking trial (target.source "trajectory", migration 0006): the trajectory as it ran
    # (core.trajectory.Trajectory.spec(), SI) and, once it ended, how well it was followed.
    trajectory: dict[str, Any] | None = None
    tracking: TrackingSummaryPublic | None = None


class SamplePublic(BaseModel):
    k: int
    t_s: float
    error_norm: float | None
    command_kpa: list[float | None]
    measured_kpa: list[float | None]
    gain: list[float | None] | None = Field(
        None, description="the QP's gain that period (the snapshot's gain); null when "
        "unsolved or recorded before migration 0003")
    residual: float | None
    markers_found: int
    theta_markers_rad: list[float] | None
    target_theta_markers_rad: list[float] | None = Field(
        None, description="the target that period: a tracking trial's moving target, else "
        "the trial's fixed target (null when the record has none)")
    controller: dict[str, Any] | None = Field(
        None, description="a named controller's own record of that period (its gains, "
        "residual, a learning controller's cycle: docs/controllers.md); null for the "
        "paper's QP")
    # A 3D rig's sample (issue 38, migration 0009; app/server/records/three_d.py): absent for
    # a planar one. Its theta_markers_rad are then the markers' bend angles.
    rotvec_markers_rad: list[list[float | None] | None] | None = Field(
        None, description="a 3D trial's marker frames as rotation vectors [x, y, z] (rad, "
        "core/rod3d.py's world frame: z down, the clamp at the origin; core.rod3d.so3_exp "
        "gives the frame back); absent for a planar trial")
    points_markers_m: list[list[float | None] | None] | None = Field(
        None, description="a 3D trial's triangulated marker centres [x, y, z] (m); absent "
        "for a planar trial")
    confidence: list[float | None] | None = Field(
        None, description="a 3D trial's per-marker confidence in [0, 1]; absent for a planar "
        "trial")


class SamplesPublic(BaseModel):
    trial_id: int
    samples: list[SamplePublic]


class PressurePublic(BaseModel):
    pressure_kpa: list[float]


class LoopStatePublic(BaseModel):
    state: LoopState


class EStopPublic(BaseModel):
    """What an e-stop did: the board vented, by the control loop (``loop``) or by the web
    process itself (``web``: the loop did not confirm in time and was stopped)."""

    state: LoopState
    vented_by: Literal["loop", "web"]
    detail: str


class ResumeRequest(BaseModel):
    """What the caller means to clear. Optional for the dashboard, which asks its operator
    first; a script names it, and a state that is not the one named is a 409 (nothing is
    cleared): a script that saw a fault must not clear an e-stop pressed since."""

    model_config = ConfigDict(extra="forbid")
    clear: Literal["estop", "fault"] | None = None


class ShapePublic(BaseModel):
    pressure_kpa: list[float]
    points_m: list[list[float]]
    theta_markers_rad: list[float]
    tip_m: list[float]
    points3d_m: list[list[float]] | None = None  # a 3D rig's (issue 38)


class CalibrationCreated(BaseModel):
    id: int
    status: Literal["running"]
    total: int


class CalibrationPublic(BaseModel):
    model_config = ConfigDict(extra="allow")

    id: int
    status: TrialStatus
    fit_status: Literal["sweeping", "fitting", "done", "refused", "aborted"]
    reason: str | None
    trial_reason: str | None
    progress: dict[str, int]
    pressures_kpa: list[list[float]]
    free: list[str]
    spec: dict[str, Any]
    applied: bool
    samples_count: int
    started_at: str | None
    fit: dict[str, Any] | None


class CalibrationApplied(BaseModel):
    id: int
    applied: bool
    rig_config_id: int | None
    parameters: dict[str, float]


# -- comparisons of 2-6 trials (issue 39: app/server/api/routes/compare.py) ------------------
class CompareShift(BaseModel):
    id: int
    shift_s: float
    source: str  # the alignment that gave it, or "override"
    rms_rad: float | None = None  # auto: RMS marker-angle residual at this shift
    rms_at_zero_rad: float | None = None  # auto: the same with no shift


class CompareAlignment(BaseModel):
    mode: Literal["start", "target_change", "convergence", "auto", "event"]
    event: str | None
    reference: int
    method: str
    shifts: list[CompareShift]


class CompareFrame(BaseModel):
    n: int
    t_s: float


class CompareTrial(BaseModel):
    id: int
    name: str
    status: str
    rig_name: str | None
    started_at: str | None
    muscles: list[str]
    shift_s: float
    duration_s: float
    period_s: float
    events: dict[str, float]
    events_aligned: dict[str, float]
    t_s: list[float | None]
    t_aligned_s: list[float | None]
    error_norm: list[float | None]
    command_kpa: list[list[float | None]]
    measured_kpa: list[list[float | None]]
    theta_rad: list[list[float | None]]
    target_theta_rad: list[list[float | None]]
    frames: list[CompareFrame]


class CompareRow(BaseModel):
    key: str
    values: list[Any]
    same: bool


class ComparePublic(BaseModel):
    ids: list[int]
    align: CompareAlignment
    trials: list[CompareTrial]
    settings: dict[str, list[CompareRow]]
    differing: int
    warnings: list[str]
