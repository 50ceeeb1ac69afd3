"""The controllers a trial can name (issue 37, docs/controllers.md): GET /api/controllers. The
work is app/server/services/controllers.py's; choosing one is POST /api/trials'
``controller: {name, params}`` (and a queued trial's)."""

from __future__ import annotations

from fastapi import APIRouter

from app.server.api.deps import ReadAuth
from app.server.api.routes.common import errors
from app.server.api.schemas import ControllerInfoPublic
from app.server.services import controllers

router = APIRouter(prefix="/api")


@router.get("/controllers", dependencies=[ReadAuth], response_model=list[ControllerInfoPublic],
            responses=errors(401, 403))
def list_controllers() -> list[dict]:
    """Every controller this server can run: the built-ins, then each installed package's
    ``softarm.controllers`` entry point, with its version, one line of its docstring and its
    parameters (type, default, declared bounds); a package that does not load has ``error``."""
    return controllers.catalogue()
