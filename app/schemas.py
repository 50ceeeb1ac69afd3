"""Request and response models of the REST API (kPa and named units at this edge).

Every request model forbids unknown fields and refuses NaN and infinities. Limits that depend on
the rig (the number of markers, the pressure maximum) are checked by the routes against the
running rig, with the same 422 and a message that names the field.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, model_validator

__all__ = [
    "Finite",
    "TargetSpec",
    "NamedTargetCreate",
    "ControllerSpec",
    "TrialCreate",
    "PressureCommand",
    "CalibrationCreate",
]

Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[float, Field(allow_inf_nan=False, ge=0.0)]
Positive = Annotated[float, Field(allow_inf_nan=False, gt=0.0)]

_TARGET_FORMS = ("from_pressure_kpa", "theta_markers_rad", "capture", "named")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TargetSpec(_Strict):
    """Exactly one of: the static shape at two pressures, ten marker angles, the current
    estimate (``capture: true``), or a saved target's ``named`` (an extension)."""

    from_pressure_kpa: list[NonNegative] | None = Field(None, min_length=2, max_length=2)
    theta_markers_rad: list[Finite] | None = Field(None, min_length=1, max_length=200)
    capture: Literal[True] | None = None
    named: str | None = Field(None, min_length=1, max_length=100)

    @model_validator(mode="after")
    def _exactly_one(self) -> TargetSpec:
        given = [k for k in _TARGET_FORMS if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of from_pressure_kpa, theta_markers_rad, capture, named"
                + (f" (got {', '.join(given)})" if given else "")
            )
        return self


class NamedTargetCreate(TargetSpec):
    name: str = Field(min_length=1, max_length=100, pattern=r"^[\w .:+-]+$")

    @model_validator(mode="after")
    def _not_named(self) -> NamedTargetCreate:
        if self.named is not None:
            raise ValueError("a named target is saved from a shape, not from another name")
        return self


class ControllerSpec(_Strict):
    """A partial update of the controller configuration (unset fields keep their value)."""

    mode: Literal["p", "pd"] | None = None
    gain_lower_bound: Positive | None = None
    k_theta: Positive | None = None
    gain_upper_ratio: Annotated[float, Field(allow_inf_nan=False, gt=1.0)] | None = None
    regularization: Positive | None = None
    pressure_regularization: Positive | None = None
    p_max_kpa: Positive | None = None
    stop_error: Positive | None = None
    hold_s: Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=60.0)] | None = None


Tag = Annotated[str, Field(min_length=1, max_length=50, pattern=r"^[\w .:+/=-]+$")]
Note = Annotated[str, Field(max_length=4000)]


def _distinct_tags(tags: list[str] | None) -> list[str] | None:
    if tags is not None and len(set(tags)) != len(tags):
        raise ValueError("tags: lists a tag twice")
    return tags


class TrialCreate(_Strict):
    name: str = Field(min_length=1, max_length=200)
    tags: list[Tag] | None = Field(None, max_length=20)
    note: Note | None = None
    target: TargetSpec | None = None
    controller: ControllerSpec | None = None
    timeout_s: Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=3600.0)] | None = None


    @model_validator(mode="after")
    def _tags_once(self) -> TrialCreate:
        _distinct_tags(self.tags)
        return self


class PressureCommand(_Strict):
    pressure_kpa: list[NonNegative] = Field(min_length=2, max_length=2)


class CaptureFlag(_Strict):
    capture: StrictBool


FreeParameter = Literal["ej", "force_scale_1", "force_scale_2", "dead_zone_1", "dead_zone_2",
                        "clamp_angle", "camera_roll"]


class CalibrationCreate(_Strict):
    """A calibration sweep (app/calibration.py). Unset: the default sweep (each muscle alone at
    1..30 kPa, then pairs), every parameter free, core.calibration.CalibrationSpec's settling.
    Pairs are checked against the rig's maximum by the route."""

    pressures_kpa: list[Annotated[list[NonNegative], Field(min_length=2, max_length=2)]] | None \
        = Field(None, min_length=3, max_length=200)
    free: list[FreeParameter] | None = Field(None, min_length=1, max_length=7)
    settle_timeout_s: Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=600.0)] | None = None
    settle_window_s: Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=60.0)] | None = None
    settle_tolerance_rad: Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=0.5)] | None \
        = None
    average_frames: Annotated[int, Field(ge=1, le=1000)] | None = None

    @model_validator(mode="after")
    def _distinct(self) -> CalibrationCreate:
        if self.pressures_kpa is not None:
            distinct = {(round(a, 9), round(b, 9)) for a, b in self.pressures_kpa}
            if len(distinct) < 3:
                raise ValueError(f"pressures_kpa: needs at least 3 distinct pairs, got "
                                 f"{len(distinct)}")
        if self.free is not None and len(set(self.free)) != len(self.free):
            raise ValueError("free: lists a parameter twice")
        return self
