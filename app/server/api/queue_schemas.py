"""The experiment queue's models (app/server/services/queue.py, app/server/api/routes/queue.py)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from app.server.api.schemas import CalibrationCreate, TrialCreate, TrialTargetSpec

__all__ = ["QueueItemCreate", "QueueAdd", "QueueMove", "QueuePause", "QueueLoop", "QueueResume",
           "QueueItemPublic", "QueuePublic", "RestBody", "QueueCleared"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class RestBody(_Strict):
    """Vent and wait until the arm is still (app.server.services.queue.RestSpec)."""

    window_s: float = Field(1.0, allow_inf_nan=False, gt=0.0, le=60.0)
    tolerance_rad: float = Field(0.01, allow_inf_nan=False, gt=0.0, le=1.0)
    timeout_s: float = Field(30.0, allow_inf_nan=False, gt=0.0, le=3600.0)


class QueuedTrial(TrialCreate):
    target: TrialTargetSpec  # required: the live target may change before the item runs


class TrialItem(_Strict):
    """A closed-loop trial: the POST /api/trials body (its target required: the live target
    may change before the item runs)."""

    kind: Literal["trial"]
    trial: QueuedTrial

    def body(self) -> dict[str, Any]:
        return self.trial.model_dump(exclude_none=True)


class CalibrationItem(_Strict):
    """A calibration sweep: the POST /api/calibrations body (unset: the default sweep)."""

    kind: Literal["calibration"]
    calibration: CalibrationCreate = Field(default_factory=CalibrationCreate)

    def body(self) -> dict[str, Any]:
        return self.calibration.model_dump(exclude_none=True)


class WaitItem(_Strict):
    kind: Literal["wait"]
    seconds: float = Field(allow_inf_nan=False, gt=0.0, le=86400.0)

    def body(self) -> dict[str, Any]:
        return {"seconds": self.seconds}


class RestItem(_Strict):
    """Vent and wait until the arm is still."""

    kind: Literal["rest"]
    rest: RestBody = Field(default_factory=RestBody)

    def body(self) -> dict[str, Any]:
        return self.rest.model_dump()


QueueItemCreate = Annotated[TrialItem | CalibrationItem | WaitItem | RestItem,
                            Field(discriminator="kind")]


def _integral(v: Any) -> Any:
    """JSON Schema's integers include 3.0 (as the other bodies take them)."""
    return int(v) if isinstance(v, float) and v.is_integer() else v


class QueueAdd(_Strict):
    items: list[QueueItemCreate] = Field(min_length=1, max_length=1000)
    # Where among all items (0 = first); unset: at the end.
    position: int | None = Field(None, ge=0, le=100000)
    # Names the campaign: its trials carry the tag ``campaign:<name>``, so the history shows
    # one campaign's trials together (filter or group by that tag).
    campaign: str | None = Field(None, min_length=1, max_length=40,
                                 pattern=r"^[\w .:+/=-]+$")

    _integral_position = field_validator("position", mode="before")(
        classmethod(lambda cls, v: _integral(v)))


class QueueMove(_Strict):
    position: int = Field(ge=0, le=100000)

    _integral_position = field_validator("position", mode="before")(
        classmethod(lambda cls, v: _integral(v)))


class QueuePause(_Strict):
    # False: after the current item; True: now (the running trial is stopped and vented, its
    # item interrupted, to be re-queued).
    now: bool = False


class QueueResume(_Strict):
    # Re-queue the items a restart or a pause-now interrupted (in their places) first.
    requeue_interrupted: bool = False


class QueueLoop(_Strict):
    loop: bool


class QueueItemPublic(BaseModel):
    id: int
    position: int
    kind: str
    spec: dict[str, Any]
    status: Literal["queued", "running", "done", "failed", "interrupted", "stopped"]
    trial_id: int | None
    outcome: str | None
    message: str | None
    campaign: str | None
    rest_s: float | None = None
    start_error_rad: float | None = None
    created_at: str | None
    started_at: str | None
    ended_at: str | None


class QueuePublic(BaseModel):
    state: Literal["idle", "running", "pausing", "paused"]
    reason: str | None
    loop: bool
    current: int | None
    total: int
    done: int
    queued: int
    time_left_s: float | None
    # The last rest's distance from the hanging arm's static shape (the paper's error norm).
    rest_error_rad: float | None
    items: list[QueueItemPublic]


class QueueCleared(BaseModel):
    removed: int
