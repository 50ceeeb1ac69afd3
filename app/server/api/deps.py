"""FastAPI dependencies: the Lab, and the token checks.

Mutating endpoints need ``Authorization: Bearer <token>`` (401 without one, 403 for a wrong one),
except ``POST /api/estop``: stopping is always safe, so it needs none. Reads need the token when
the server is bound beyond loopback; a GET may carry it as ``?token=`` instead (the dashboard's
first page load, the camera image). A wrong token is refused always.

Every dependency here is ``async def``: FastAPI runs a plain ``def`` dependency on its shared
worker pool, and nothing on the e-stop's or health's path may wait for that pool.
"""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Security
from fastapi.security import HTTPBearer

from app.server.lab import Lab

__all__ = ["LabDep", "WriteAuth", "ReadAuth", "token_ok", "get_lab", "presented_token"]

# Only so /openapi.json declares the scheme on the routes that need it; the checks are below.
_bearer_scheme = HTTPBearer(auto_error=False, description="the token softarm serve prints")


async def get_lab(request: Request) -> Lab:
    return request.app.state.lab


def _bearer(request: Request) -> str | None:
    header = request.headers.get("authorization")
    if not header:
        return None
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        raise HTTPException(401, detail="Authorization: expected 'Bearer <token>'",
                            headers={"WWW-Authenticate": "Bearer"})
    return value.strip()


def presented_token(request: Request) -> str | None:
    """The token a request carries (the Bearer header, or ``?token=`` on a GET), unchecked."""
    try:
        token = _bearer(request)
    except HTTPException:
        return None
    if token is None and request.method in ("GET", "HEAD"):
        token = request.query_params.get("token")
    return token


def token_ok(lab: Lab, token: str) -> bool:
    expected = lab.settings.token or ""
    return bool(expected) and secrets.compare_digest(token.encode(), expected.encode())


async def require_write(request: Request, lab: Annotated[Lab, Depends(get_lab)],
                        _declared=Security(_bearer_scheme)) -> None:
    token = _bearer(request)
    if token is None:
        raise HTTPException(401, detail="Authorization: a Bearer token is required",
                            headers={"WWW-Authenticate": "Bearer"})
    if not token_ok(lab, token):
        raise HTTPException(403, detail="Authorization: wrong token")


async def require_read(request: Request, lab: Annotated[Lab, Depends(get_lab)]) -> None:
    token = _bearer(request)
    if token is None and request.method in ("GET", "HEAD"):
        token = request.query_params.get("token")
    if token is None:
        if lab.settings.reads_need_token:
            raise HTTPException(401, detail="token: required when bound beyond loopback",
                                headers={"WWW-Authenticate": "Bearer"})
        return
    if not token_ok(lab, token):
        raise HTTPException(403, detail="token: wrong token")


LabDep = Annotated[Lab, Depends(get_lab)]
WriteAuth = Depends(require_write)
ReadAuth = Depends(require_read)
