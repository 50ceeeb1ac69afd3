"""FastAPI dependencies: the Lab, and the token checks.

Mutating endpoints need ``Authorization: Bearer <token>`` (401 without one, 403 for a wrong one).
Reads need it too when the server is bound beyond loopback; a GET may carry it as ``?token=``
instead (the dashboard's first page load, the camera image). A wrong token is refused always.
"""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request

from app.lab import Lab

__all__ = ["LabDep", "WriteAuth", "ReadAuth", "token_ok", "get_lab"]


def get_lab(request: Request) -> Lab:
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


def token_ok(lab: Lab, token: str) -> bool:
    expected = lab.settings.token or ""
    return bool(expected) and secrets.compare_digest(token.encode(), expected.encode())


def require_write(request: Request, lab: Annotated[Lab, Depends(get_lab)]) -> None:
    token = _bearer(request)
    if token is None:
        raise HTTPException(401, detail="Authorization: a Bearer token is required",
                            headers={"WWW-Authenticate": "Bearer"})
    if not token_ok(lab, token):
        raise HTTPException(403, detail="Authorization: wrong token")


def require_read(request: Request, lab: Annotated[Lab, Depends(get_lab)]) -> None:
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
