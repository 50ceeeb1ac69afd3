"""The comparison page's rods at one instant (app/server/api/routes/compare.py, issue 39); the
comparison itself is ComparePublic in app/server/api/schemas.py."""

from __future__ import annotations

from pydantic import BaseModel

__all__ = ["CompareRod", "CompareRods"]


class CompareRod(BaseModel):
    trial_id: int
    t_s: float                                # the trial's own time asked for
    k: int | None                             # the sample at or before it
    points_m: list[list[float]] | None        # the rod, [y, z] from the clamp
    target_points_m: list[list[float]] | None  # that instant's target shape


class CompareRods(BaseModel):
    rods: list[CompareRod]
