"""2-6 trials side by side on one time axis (issue 39): JSON or CSV, and one MCAP with every
trial under its own prefix. The work is app/server/services/compare.py's."""

from __future__ import annotations

import json
import tempfile
from typing import Annotated, Literal

from fastapi import APIRouter, Query
from fastapi.responses import Response

from app.server.api.compare_schemas import CompareRods
from app.server.api.deps import LabDep, ReadAuth
from app.server.api.routes.common import errors
from app.server.api.schemas import ComparePublic
from app.server.records.compare import ALIGN_PATTERN, MAX_TRIALS, MIN_TRIALS
from app.server.services import compare
from app.server.services.compare import AT_PATTERN, IDS_PATTERN, SHIFTS_PATTERN

router = APIRouter(prefix="/api/compare")

# The patterns are the schema's word for what app/server/services/compare.py's parsers check
# (their 422s name the field and what was wrong, in words rather than a regular expression).
IdsQ = Annotated[str, Query(
    max_length=200, json_schema_extra={"pattern": IDS_PATTERN},
    description=f"{MIN_TRIALS} to {MAX_TRIALS} trial ids, comma-separated, each once (the "
    "first is the reference the others are aligned on)")]
AlignQ = Annotated[str, Query(
    max_length=60, json_schema_extra={"pattern": ALIGN_PATTERN},
    description="start (no shift), target_change (the target's first change), convergence "
    "(each trial's converging stretch), event:<name> (a named event: start, target_change, "
    "first_estimate, first_frame, converged, end), or auto (the shift that best aligns the "
    "marker angles with the first trial's, least squares; its RMS residual is reported)")]
ShiftsQ = Annotated[str | None, Query(
    max_length=200, json_schema_extra={"pattern": SHIFTS_PATTERN},
    description="per-trial shifts (s) that replace the computed ones: id:shift,id:shift "
    "(aligned time = the trial's own t_s - its shift)")]
RigQ = Annotated[str | None, Query(min_length=1, max_length=200,
                                   description="every trial must be this rig's")]

CSV = {"text/csv": {"schema": {"type": "string"}}}
MCAP = {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}


def _compared(lab, ids: str, align: str, shifts: str | None, rig: str | None):
    return compare.compare_trials(lab, compare.parse_ids(ids), align,
                                  compare.parse_shifts(shifts), rig)


@router.get("", dependencies=[ReadAuth], response_model=ComparePublic,
            responses={200: {"content": CSV, "description": "json (the model) or csv "
                             "(format=csv: one row per trial and instant, `trial` and "
                             "`t_aligned_s` first; # lines carry the alignment)"},
                       **errors(401, 403, 404, 409, 422)})
def compare_trials(lab: LabDep, ids: IdsQ, align: AlignQ = "start", shifts: ShiftsQ = None,
                   rig: RigQ = None,
                   format: Annotated[Literal["json", "csv"], Query()] = "json") -> Response:
    """The trials' ‖e_θ‖, pressures and marker angles on one time axis (each trial's
    ``t_aligned_s`` = its ``t_s`` - its ``shift_s``), their named events, recorded frames,
    and every setting side by side (``same`` false where they differ). Each refusal names
    the field and the trial: 422 for fewer than 2 or more than 6 ids; 404 for an unknown id
    or a shift for a trial not compared; 409 for what the records refuse: an id twice, a
    trial of another rig than ``rig``, rigs of different muscle or marker counts, a trial
    without samples, an alignment instant a trial does not have."""
    c = _compared(lab, ids, align, shifts, rig)
    name = "compare_" + "_".join(map(str, c.ids))
    if format == "csv":
        return Response(compare.compare_csv(c), media_type="text/csv", headers={
            "Content-Disposition": f'attachment; filename="{name}.csv"'})
    return Response(json.dumps(compare.compare_public(c)), media_type="application/json")


@router.get("/export.mcap", dependencies=[ReadAuth], response_class=Response,
            responses={200: {"content": MCAP, "description": "every trial's channels under "
                             "/trial_<id>/, on the comparison's clock"},
                       **errors(401, 403, 404, 409, 422)})
def compare_mcap(lab: LabDep, ids: IdsQ, align: AlignQ = "start", shifts: ShiftsQ = None,
                 rig: RigQ = None) -> Response:
    """The compared trials as one MCAP for Foxglove: each trial's camera, detections, 3D
    scene and signals (the one-trial export's channels) under ``/trial_<id>``, stamped at
    the reference trial's start plus the aligned time."""
    c = _compared(lab, ids, align, shifts, rig)
    with tempfile.SpooledTemporaryFile(max_size=64 << 20) as tmp:
        compare.compare_mcap(lab, c, tmp)
        tmp.seek(0)
        body = tmp.read()
    name = "compare_" + "_".join(map(str, c.ids))
    return Response(body, media_type="application/octet-stream", headers={
        "Content-Disposition": f'attachment; filename="{name}.mcap"'})


AtQ = Annotated[str, Query(
    max_length=200, json_schema_extra={"pattern": AT_PATTERN},
    description="<trial id>:<its own time s>, comma-separated, 1 to 6 (each id once)")]


@router.get("/at", dependencies=[ReadAuth], response_model=CompareRods,
            responses=errors(401, 403, 404, 409, 422))
def compare_rods(lab: LabDep, at: AtQ) -> dict:
    """Each trial's rod (and its target's shape) at its own time, in one answer: the
    comparison page's side view while it scrubs (each trial's timeline is kept for it)."""
    return {"rods": compare.rods_at(lab, compare.parse_instants(at))}
