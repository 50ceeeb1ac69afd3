"""The FastAPI application: ``create_app(settings)`` builds it; its lifespan starts the Lab
(migrations, rig, loop thread, writer, viser) and stops it (the loop vents on exit)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from app.deps import require_read
from app.lab import Lab
from app.routes import calibration, control, telemetry, trials
from app.settings import Settings
from core.params import RigParams

__all__ = ["create_app", "STATIC_DIR"]

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"


def _field(loc: tuple) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path")]
    out = ""
    for p in parts:
        out += f"[{p}]" if p.isdigit() else (f".{p}" if out else p)
    return out or "body"


async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = [{"field": "body" if e.get("type") == "json_invalid" else
               _field(tuple(e.get("loc", ()))), "message": e.get("msg", ""),
               "type": e.get("type", "")} for e in exc.errors()]
    detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors)
    return JSONResponse({"detail": detail, "errors": errors}, status_code=422)


def create_app(settings: Settings, rig_params: RigParams | None = None,
               on_started: Callable[[Lab], None] | None = None) -> FastAPI:
    """The app for one rig (a token is generated when ``settings`` has none);
    ``on_started(lab)`` runs once the lab is up (the CLI prints the URLs there)."""
    if not settings.token:
        settings = settings.with_token()
    lab = Lab(settings, rig_params)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await asyncio.to_thread(lab.start, asyncio.get_running_loop())
        if on_started is not None:
            on_started(lab)
        try:
            yield
        finally:
            lab.hub.attach(None)
            await asyncio.to_thread(lab.stop)

    app = FastAPI(title="softarm lab server", version="0.1.0", lifespan=lifespan,
                  description="Closed-loop shape control of a pneumatic soft arm; see docs/api.md.")
    app.state.lab = lab
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.include_router(control.router)
    app.include_router(trials.router)
    app.include_router(telemetry.router)
    app.include_router(calibration.router)

    @app.get("/", include_in_schema=False, dependencies=[Depends(require_read)])
    def index():
        page = STATIC_DIR / "index.html"
        if page.is_file():
            return FileResponse(page, headers={"Cache-Control": "no-store"})
        return HTMLResponse("<!doctype html><title>softarm</title><p>softarm lab server: the "
                            "dashboard (static/index.html) is not installed. API: "
                            "<a href='/docs'>/docs</a></p>")

    if STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
