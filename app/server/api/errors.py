"""The lab's domain errors, and the one place that maps them (and the framework's own) to HTTP.

``Lab``, the service and the routes raise these; ``install(app)`` answers every error in one
body shape, ``ErrorBody`` (app/server/api/schemas.py): ``{"detail": "<text>"}``, and for 422 also
``"errors": [{"field", "message", "type"}]`` with ``detail`` = ``"field: message; ..."``.
"""

from __future__ import annotations

import json
import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

__all__ = [
    "LabError",
    "NotFound",
    "Conflict",
    "Unprocessable",
    "TooManyRequests",
    "Unavailable",
    "install",
    "field_name",
    "database_failure",
]

log = logging.getLogger("softarm.errors")


class LabError(Exception):
    """A request the lab refuses; ``status`` is the HTTP code it maps to."""

    status = 400

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class NotFound(LabError):
    """An unknown trial, calibration or named target."""

    status = 404


class Conflict(LabError):
    """Refused in the loop's or the record's current state (a trial runs, fault, ...)."""

    status = 409


class Unprocessable(LabError):
    """Input that passes the schema but breaks a rig-dependent rule; names the field."""

    status = 422

    def __init__(self, field: str, message: str, type_: str = "value_error") -> None:
        super().__init__(f"{field}: {message}")
        self.field, self.field_message, self.type = field, message, type_


class TooManyRequests(LabError):
    """A bounded resource (camera streams) is full."""

    status = 429


class Unavailable(LabError):
    """The control loop is not running or did not answer in time."""

    status = 503


def field_name(loc: tuple) -> str:
    """Pydantic's ``loc`` as the API names fields: ``target.from_pressure_kpa[0]``."""
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header")]
    out = ""
    for p in parts:
        out += f"[{p}]" if p.isdigit() else (f".{p}" if out else p)
    return out or "body"


def unprocessable_body(errors: list[dict]) -> JSONResponse:
    detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors)
    return JSONResponse({"detail": detail, "errors": errors}, status_code=422)


async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = []
    for e in exc.errors():
        kind = e.get("type", "")
        field = "body" if kind == "json_invalid" else field_name(tuple(e.get("loc", ())))
        errors.append({"field": field, "message": str(e.get("msg", "")), "type": str(kind)})
    return unprocessable_body(errors)


async def _lab_error(_request: Request, exc: LabError) -> JSONResponse:
    if isinstance(exc, Unprocessable):
        return unprocessable_body([{"field": exc.field, "message": exc.field_message,
                                    "type": exc.type}])
    headers = {"Retry-After": "1"} if exc.status in (429, 503) else None
    return JSONResponse({"detail": exc.message}, status_code=exc.status, headers=headers)


def allowed_methods(request: Request) -> list[str]:
    """Every method some route takes at this request's path. Starlette's 405 names only the
    first route whose path matched (GET /api/trials/{id}'s, not its PATCH and DELETE)."""
    from starlette.routing import Match

    methods: set[str] = set()
    scope = {**request.scope, "method": "GET"}

    def visit(routes) -> None:
        for route in routes:
            nested = getattr(route, "effective_candidates", None)  # FastAPI's include_router
            if callable(nested):
                visit(nested())
                continue
            route_methods = getattr(route, "methods", None)
            if not route_methods:
                continue
            match, _child = route.matches(scope)
            if match != Match.NONE:
                methods.update(route_methods)

    visit(request.app.router.routes)
    return sorted(methods)


async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    # Auth (401/403), unknown paths (404), wrong methods (405), and the body parser's 400.
    if exc.status_code == 400 and "parsing the body" in str(exc.detail):
        return unprocessable_body([{"field": "body", "message": "not parseable as JSON "
                                    "(or nested too deeply)", "type": "json_invalid"}])
    detail = exc.detail if isinstance(exc.detail, str) else json.dumps(exc.detail)
    headers = dict(getattr(exc, "headers", None) or {})
    if exc.status_code == 405:
        allowed = allowed_methods(request)
        if allowed:
            headers["Allow"] = ", ".join(allowed)
    return JSONResponse({"detail": detail}, status_code=exc.status_code,
                        headers=headers or None)


def _runner_error_types():
    from app.loop.runner import RunnerError

    return RunnerError


def install(app: FastAPI) -> None:
    """Register the handlers: domain errors, validation, HTTP, and the runner's refusals."""
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(LabError, _lab_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)

    async def runner_refused(_request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(exc) or "refused by the control loop"},
                            status_code=409)

    async def loop_timeout(_request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": "the control loop did not answer in time"},
                            status_code=503, headers={"Retry-After": "1"})

    async def database_failed(_request: Request, exc: Exception) -> JSONResponse:
        # A disk that is full, read-only or gone: say so (JSON, 503: it may pass), never a
        # plain-text 500 from the framework.
        log.error("database error: %s", exc)
        return JSONResponse({"detail": database_failure(exc)}, status_code=503,
                            headers={"Retry-After": "5"})

    from sqlalchemy.exc import OperationalError

    app.add_exception_handler(_runner_error_types(), runner_refused)
    app.add_exception_handler(TimeoutError, loop_timeout)
    app.add_exception_handler(OperationalError, database_failed)


def database_failure(exc: BaseException) -> str:
    """A database error as the records' one-line reason (the fault's, the 503's)."""
    inner = getattr(exc, "orig", None) or exc
    text = (str(inner).strip().splitlines() or [""])[0]
    return f"records: cannot write the database: {type(inner).__name__}: {text[:200]}"
