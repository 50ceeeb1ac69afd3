"""``/api/queue``: the experiment queue the server keeps (app/server/services/queue.py). Edits are
validated as a trial start is; pausing and resuming are the operator's (a script that finds the
queue paused by a fault must not resume it on its own)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Response

from app.server.api.deps import LabDep, ReadAuth, WriteAuth
from app.server.api.errors import Unavailable, Unprocessable
from app.server.api.queue_schemas import (
    QueueAdd,
    QueueCleared,
    QueueLoop,
    QueueMove,
    QueuePause,
    QueuePublic,
    QueueResume,
)
from app.server.api.routes.common import errors
from app.server.services.queue import ExperimentQueue

router = APIRouter(prefix="/api/queue")

ItemId = Annotated[int, Path(ge=0, description="a queue item's id")]


def _queue(lab) -> ExperimentQueue:
    q = lab.extras.get("queue")
    if q is None:
        raise Unavailable("the experiment queue is not running")
    return q


@router.get("", dependencies=[ReadAuth], response_model=QueuePublic,
            responses=errors(401, 403, 503))
def get_queue(lab: LabDep) -> dict:
    """The queue's state, progress and every item in order."""
    return _queue(lab).public()


@router.post("/items", status_code=201, dependencies=[WriteAuth], response_model=QueuePublic,
             responses=errors(401, 403, 404, 409, 422, 503))
def add_items(body: QueueAdd, lab: LabDep) -> dict:
    """Add items (at ``position``, or the end); every item is checked as its start would be
    (a trial's named controller too: 404 unknown, 409 parameters it refuses), and nothing is
    added if one is refused."""
    q = _queue(lab)
    items = []
    for i, item in enumerate(body.items):
        field = f"items[{i}].{item.kind}"
        spec = item.body()
        if body.campaign is not None and item.kind == "trial":
            tags = [t for t in spec.get("tags", []) if t != f"campaign:{body.campaign}"]
            if len(tags) >= 20:
                raise Unprocessable(f"{field}.tags", "at most 19 tags with a campaign (its "
                                    "tag campaign:<name> is added)")
            spec["tags"] = [*tags, f"campaign:{body.campaign}"]
        items.append((item.kind, q.validate(item.kind, spec, field)))
    q.add(items, body.position, body.campaign)
    return q.public()


@router.post("/items/{item_id}/move", dependencies=[WriteAuth], response_model=QueuePublic,
             responses=errors(401, 403, 404, 409, 422, 503))
def move_item(item_id: ItemId, body: QueueMove, lab: LabDep) -> dict:
    q = _queue(lab)
    q.move(item_id, body.position)
    return q.public()


@router.post("/items/{item_id}/requeue", dependencies=[WriteAuth], response_model=QueuePublic,
             responses=errors(401, 403, 404, 409, 422, 503))
def requeue_item(item_id: ItemId, lab: LabDep) -> dict:
    """An item that ran (interrupted, failed, stopped, done) queued again in its place."""
    q = _queue(lab)
    q.requeue(item_id)
    return q.public()


@router.delete("/items/{item_id}", status_code=204, dependencies=[WriteAuth],
               responses=errors(401, 403, 404, 409, 422, 503))
def remove_item(item_id: ItemId, lab: LabDep) -> Response:
    _queue(lab).remove(item_id)
    return Response(status_code=204)


@router.delete("/items", dependencies=[WriteAuth], response_model=QueueCleared,
               responses=errors(401, 403, 422, 503))
def clear_items(lab: LabDep, which: Annotated[Literal["queued", "all"], Query(
        description="queued: the items not yet run; all: every item but the running one")]
        = "queued") -> dict:
    return {"removed": _queue(lab).clear(which)}


@router.post("/start", dependencies=[WriteAuth], response_model=QueuePublic,
             responses=errors(401, 403, 409, 503))
def start_queue(lab: LabDep) -> dict:
    """Run the queue (also: resume after a pause). 409 while the loop is in fault or
    e-stop: clear the rig first (POST /api/resume)."""
    q = _queue(lab)
    q.run()
    return q.public()


@router.post("/resume", dependencies=[WriteAuth], response_model=QueuePublic,
             responses=errors(401, 403, 409, 422, 503))
def resume_queue(lab: LabDep, body: QueueResume | None = None) -> dict:
    """An operator's word that the queue may run again (as start); with
    ``requeue_interrupted`` the items a restart or a pause-now interrupted are queued again
    in their places first, so one call picks a campaign up where it stopped."""
    q = _queue(lab)
    if body is not None and body.requeue_interrupted:
        q.requeue_interrupted()
    return start_queue(lab)


@router.post("/pause", dependencies=[WriteAuth], response_model=QueuePublic,
             responses=errors(401, 403, 422, 503))
def pause_queue(lab: LabDep, body: QueuePause | None = None) -> dict:
    q = _queue(lab)
    q.pause(now=bool(body and body.now))
    return q.public()


@router.post("/stop", dependencies=[WriteAuth], response_model=QueuePublic,
             responses=errors(401, 403, 503))
def stop_queue(lab: LabDep) -> dict:
    """Pause now: the running trial is stopped and vented, its item interrupted."""
    q = _queue(lab)
    q.pause(now=True, reason="stopped by the operator")
    return q.public()


@router.put("/loop", dependencies=[WriteAuth], response_model=QueuePublic,
            responses=errors(401, 403, 422, 503))
def set_loop(body: QueueLoop, lab: LabDep) -> dict:
    """Loop mode: when the last item is done, every done item is queued again."""
    q = _queue(lab)
    q.set_loop(body.loop)
    return q.public()
