"""The camera image: the newest frame with the detections drawn, as one JPEG or an MJPEG stream.

Both are ``async``: a stream is a coroutine that sleeps on the event loop between frames, not a
worker thread held for its whole life (40 slow streams used to fill the worker pool and starve
the e-stop). Streams are capped per client address and in all (429 beyond). A frame is encoded
once, off the event loop, however many clients watch it.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Annotated, Any

import cv2
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response, StreamingResponse

from app.server.api.deps import LabDep, ReadAuth, presented_token
from app.server.api.errors import NotFound, TooManyRequests
from app.server.api.routes.common import errors
from app.server.api.schemas import StrictNumber
from app.server.lab import Lab

__all__ = ["router", "FrameEncoder", "StreamSlots"]

router = APIRouter(prefix="/api")

BOUNDARY = "softarmframe"
log = logging.getLogger("softarm.camera")


def _encode(view: Any, quality: int) -> bytes | None:
    from core.vision.overlay import draw_overlay

    frame, estimate = view
    image = draw_overlay(frame.image, estimate)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return buf.tobytes() if ok else None


class FrameEncoder:
    """The newest view as JPEG, encoded at most once per view (in a worker thread)."""

    def __init__(self, quality: int = 75) -> None:
        self.quality = quality
        self._lock = asyncio.Lock()
        self._view: Any = None
        self._data: bytes | None = None

    async def jpeg(self, view: Any) -> bytes | None:
        async with self._lock:
            if view is not self._view:
                self._data = await asyncio.to_thread(_encode, view, self.quality)
                self._view = view
            return self._data


class StreamSlots:
    """Open MJPEG streams, counted per client (its address, and whether it gave the token)
    and in all. ``reserved`` of the slots are kept for clients that gave the token: streams
    without it (reads need none on loopback) can hold at most ``total - reserved``, so eight
    streams that never read cannot lock the operator out (issue 35: 429 for 15-30 s), and the
    per-client cap counts the two kinds apart (all of loopback is one address)."""

    def __init__(self, per_client: int, total: int, reserved: int = 1) -> None:
        self.per_client, self.total = per_client, total
        self.reserved = min(max(reserved, 0), total - 1)
        self._by_client: dict[tuple[str, bool], int] = {}

    @property
    def open(self) -> int:
        return sum(self._by_client.values())

    def open_by(self, authenticated: bool) -> int:
        return sum(n for (_c, auth), n in self._by_client.items() if auth == authenticated)

    def take(self, client: str, authenticated: bool = False) -> tuple[str, bool]:
        """A slot for ``client``; returns its key for ``give``. 429 when none is left."""
        # Event-loop only (no await between check and count): no lock needed.
        if self.open >= self.total:
            raise TooManyRequests(f"camera: {self.total} streams are open (the server's cap)")
        if not authenticated and self.open_by(False) >= self.total - self.reserved:
            raise TooManyRequests(f"camera: {self.total - self.reserved} streams without the "
                                  f"token are open (the last {self.reserved} are kept for a "
                                  "client with the token)")
        key = (client, authenticated)
        if self._by_client.get(key, 0) >= self.per_client:
            raise TooManyRequests(f"camera: {self.per_client} streams are open from {client} "
                                  "(the per-client cap)")
        self._by_client[key] = self._by_client.get(key, 0) + 1
        return key

    def give(self, key: tuple[str, bool] | str) -> None:
        if isinstance(key, str):
            key = (key, False)
        n = self._by_client.get(key, 0) - 1
        if n > 0:
            self._by_client[key] = n
        else:
            self._by_client.pop(key, None)


def _camera(lab: Lab) -> tuple[FrameEncoder, StreamSlots]:
    """This lab's encoder and stream slots (made on first use, on the event loop)."""
    cam = lab.extras.get("camera_http")
    if cam is None:
        s = lab.settings
        cam = (FrameEncoder(), StreamSlots(s.camera_streams_per_client, s.camera_streams_max))
        lab.extras["camera_http"] = cam
    return cam


class _SlotStream(StreamingResponse):
    """The MJPEG response: gives the stream's slot back however it ends (a client that leaves
    before the first frame never starts the body's generator, so its ``finally`` cannot do
    it), and drops a client that takes no frame for ``send_timeout_s``: one that never reads
    would otherwise hold its slot, and its part of the server's buffers, for ever (8 such
    clients locked every other viewer out with 429). A dropped stream returns unfinished, so
    the server closes its connection."""

    def __init__(self, *args: Any, release: Any, send_timeout_s: float, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._release = release
        self.send_timeout_s = send_timeout_s

    async def __call__(self, scope, receive, send) -> None:
        try:
            await self._stream(receive, send)
        finally:
            self._release()

    async def _stream(self, receive, send) -> None:
        async def timed(message: dict) -> None:
            # The server's send waits while the client's buffers are full (flow control).
            await asyncio.wait_for(send(message), self.send_timeout_s)

        async def gone() -> None:
            while (await receive())["type"] != "http.disconnect":
                pass

        listener = asyncio.ensure_future(gone())
        parts = aiter(self.body_iterator)
        part: asyncio.Future | None = None
        try:
            await timed({"type": "http.response.start", "status": self.status_code,
                         "headers": self.raw_headers})
            while True:
                part = asyncio.ensure_future(anext(parts))
                done, _ = await asyncio.wait({part, listener},
                                             return_when=asyncio.FIRST_COMPLETED)
                if part not in done:  # the client left between frames
                    return
                try:
                    chunk = part.result()
                except StopAsyncIteration:
                    break
                await timed({"type": "http.response.body", "body": chunk, "more_body": True})
            await timed({"type": "http.response.body", "body": b"", "more_body": False})
        except TimeoutError:
            log.info("camera stream dropped: its client took no frame for %g s",
                     self.send_timeout_s)
        finally:
            listener.cancel()
            if part is not None and not part.done():
                part.cancel()
                await asyncio.gather(part, return_exceptions=True)
            aclose = getattr(self.body_iterator, "aclose", None)
            if aclose is not None:
                await aclose()


JPEG = {"content": {"image/jpeg": {"schema": {"type": "string", "format": "binary"}}},
        "description": "the newest frame with the detections drawn"}
MJPEG = {"content": {f"multipart/x-mixed-replace; boundary={BOUNDARY}":
                     {"schema": {"type": "string", "format": "binary"}}},
         "description": "MJPEG: one JPEG part per new frame"}


@router.get("/camera.jpg", dependencies=[ReadAuth], response_class=Response,
            responses={200: JPEG, **errors(401, 403, 404)})
async def camera_jpg(lab: LabDep) -> Response:
    """The newest frame with the detections drawn (encoded on request, never by the loop)."""
    runner = lab.runner
    view = runner.latest_view if runner is not None else None
    data = await _camera(lab)[0].jpeg(view) if view is not None else None
    if data is None:
        raise NotFound("no camera frame (state_source truth, or none yet)")
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})


@router.get("/camera.mjpeg", dependencies=[ReadAuth], response_class=StreamingResponse,
            responses={200: MJPEG, **errors(401, 403, 404, 422, 429)})
async def camera_mjpeg(request: Request, lab: LabDep,
                       fps: Annotated[float, Query(ge=0.1, le=30), StrictNumber] = 10.0
                       ) -> StreamingResponse:
    """An MJPEG stream of the annotated frames at up to ``fps`` (default 10); 429 beyond the
    per-client or the total cap on open streams."""
    if lab.settings.state_source != "vision":
        raise NotFound("no camera frames with state_source truth")
    encoder, slots = _camera(lab)
    client = request.client.host if request.client is not None else "?"
    # ReadAuth refused a wrong token already: one given here is the right one.
    key = slots.take(client, authenticated=presented_token(request) is not None)

    async def frames():
        period = 1.0 / fps
        last = None
        while lab.runner is not None and lab.runner.alive:
            view = lab.runner.latest_view
            if view is not None and view is not last:
                last = view
                data = await encoder.jpeg(view)
                if data:
                    yield (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                           f"Content-Length: {len(data)}\r\n\r\n").encode() + data + b"\r\n"
            await asyncio.sleep(period)

    return _SlotStream(frames(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}",
                       headers={"Cache-Control": "no-store"},
                       release=lambda: slots.give(key),
                       send_timeout_s=lab.settings.stream_send_timeout_s)
