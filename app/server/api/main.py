"""The FastAPI application: ``create_app(settings)`` builds it; its lifespan starts the Lab
(lock, migrations, rig, loop thread, writer, viser) and stops it (the loop vents on exit)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import Depends, FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles

from app.server.api import errors
from app.server.api.deps import require_read
from app.server.api.gate import RequestGate
from app.server.api.guard import HostOriginGuard
from app.server.api.routes import calibration, camera, control, playback, telemetry, trials
from app.server.api.routes import compare as compare_routes
from app.server.api.routes import controllers as controller_routes
from app.server.api.routes import queue as queue_routes
from app.server.lab import Lab
from app.server.resources import static_dir
from app.server.services.queue import ExperimentQueue
from app.server.settings import Settings
from app.server.supervision.instance import InstanceLock
from core.params import RigParams

__all__ = ["create_app", "STATIC_DIR", "rig_openapi"]

STATIC_DIR = static_dir()


def _not_null(schema: dict[str, Any]) -> dict[str, Any]:
    """An optional parameter's schema (``anyOf: [X, null]``) as the required one's (X)."""
    branches = [b for b in schema.get("anyOf", ()) if b != {"type": "null"}]
    if len(branches) != 1:
        return schema
    return {**{k: v for k, v in schema.items() if k != "anyOf"}, **branches[0]}


def _patch(node: Any, limits: dict[str, Any]) -> None:
    """Write the rig's values where app/server/api/schemas.py put an ``x-rig-*`` marker: a maximum,
    a
    minimum, an array's length, an enum (``x-rig-enum``), and parameters that only some rigs
    take (``x-rig-param``: kept where ``limits[value]`` is true, required there)."""
    if isinstance(node, dict):
        key = node.get("x-rig-maximum")
        if key in limits:
            node.pop("exclusiveMaximum", None)
            node["maximum"] = limits[key]
        key = node.get("x-rig-minimum")
        if key in limits:
            node.pop("exclusiveMinimum", None)
            node["minimum"] = limits[key]
        key = node.get("x-rig-items")
        if key in limits:
            node["minItems"] = node["maxItems"] = int(limits[key])
        key = node.get("x-rig-enum")
        if key in limits:
            node["enum"] = list(limits[key])
        params = node.get("parameters")
        if isinstance(params, list):
            kept = []
            for param in params:
                schema = param.get("schema", {}) if isinstance(param, dict) else {}
                key = schema.get("x-rig-param")
                if key is None:
                    kept.append(param)
                elif limits.get(key):
                    kept.append({**param, "required": True, "schema": _not_null(schema)})
            node["parameters"] = kept
        for v in node.values():
            _patch(v, limits)
    elif isinstance(node, list):
        for v in node:
            _patch(v, limits)


def rig_openapi(app: FastAPI, lab: Lab) -> Callable[[], dict[str, Any]]:
    """/openapi.json with this rig's limits in place (pressure maximum, loop period, marker
    and muscle counts, the calibration's parameters, the shape query's form): the schema
    states the ranges the server enforces."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version,
                                 description=app.description, routes=app.routes)
            _patch(schema, lab.schema_limits())
            app.openapi_schema = schema
        return app.openapi_schema

    return openapi


def _start_foxglove(lab: Lab, settings: Settings):
    """The live Foxglove server when ``foxglove_port`` is set (off by default); its address
    printed, as the dashboard's is."""
    if settings.foxglove_port is None:
        return None
    import sys

    from app.server.api.foxglove_live import FoxgloveLive

    live = FoxgloveLive(lab, settings.foxglove_host, settings.foxglove_port,
                        settings.foxglove_camera_hz).start()
    lab.extras["foxglove"] = live
    where = ("loopback only" if settings.foxglove_host in ("127.0.0.1", "localhost", "::1")
             else f"listening on {settings.foxglove_host}, no authentication")
    print(f"softarm: Foxglove   {live.url} (the live loop: /signals, /arm/scene, "
          f"/camera/image, /camera/detections; {where})", file=sys.stderr, flush=True)
    return live


def create_app(settings: Settings, rig_params: RigParams | None = None,
               on_started: Callable[[Lab], None] | None = None,
               instance_lock: InstanceLock | None = None) -> FastAPI:
    """The app for one rig (the stored or a generated token when ``settings`` has none);
    ``on_started(lab)`` runs once the lab is up (the CLI prints the URLs there);
    ``instance_lock``: the database's lock when the caller took it already (softarm serve)."""
    if not settings.token:
        settings = settings.with_token()
    lab = Lab(settings, rig_params)
    lab.instance_lock = instance_lock

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await asyncio.to_thread(lab.start, asyncio.get_running_loop())
        # The experiment queue drives the lab only through the service, as the routes do.
        queue = ExperimentQueue(lab)
        lab.extras["queue"] = queue
        try:
            queue.start()
        except BaseException:
            await asyncio.to_thread(lab.stop)  # vent and release the rig: the start failed
            raise
        try:
            live = _start_foxglove(lab, settings)
        except BaseException:
            await asyncio.to_thread(queue.stop_thread)
            await asyncio.to_thread(lab.stop)
            raise
        if on_started is not None:
            on_started(lab)
        try:
            yield
        finally:
            lab.hub.attach(None)
            # The queue first: a server stopping mid-item leaves it running in the records,
            # marked interrupted at the next start.
            await asyncio.to_thread(queue.stop_thread)
            if live is not None:
                await asyncio.to_thread(live.stop)
            await asyncio.to_thread(lab.stop)

    app = FastAPI(title="softarm lab server", version="0.1.0", lifespan=lifespan,
                  description="Closed-loop shape control of a pneumatic soft arm; see docs/api.md.")
    app.state.lab = lab
    errors.install(app)
    # The last added runs first: the Host/Origin check, then the token and the body's size,
    # both before any body is read.
    app.add_middleware(RequestGate, settings=settings)
    app.add_middleware(HostOriginGuard, settings=settings)
    app.include_router(control.router)
    app.include_router(camera.router)
    app.include_router(trials.router)
    app.include_router(telemetry.router)
    app.include_router(calibration.router)
    app.include_router(playback.router)
    app.include_router(queue_routes.router)
    app.include_router(compare_routes.router)
    app.include_router(controller_routes.router)
    app.openapi = rig_openapi(app, lab)  # type: ignore[method-assign]

    @app.get("/", include_in_schema=False, dependencies=[Depends(require_read)])
    async def index():
        page = STATIC_DIR / "index.html" if STATIC_DIR is not None else None
        if page is not None and page.is_file():
            return FileResponse(page, headers={"Cache-Control": "no-store"})
        return HTMLResponse("<!doctype html><title>softarm</title><p>softarm lab server: the "
                            "dashboard (static/index.html) is not installed. API: "
                            "<a href='/docs'>/docs</a></p>")

    if STATIC_DIR is not None:
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
