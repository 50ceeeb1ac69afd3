"""``/ws/telemetry``: the loop's snapshots and events as JSON text messages.

Each client has its own queues (app/server/telemetry.py): a slow or silent client loses old
snapshots, never events, and never slows the loop or the other clients. The token is
``?token=``; on a refused token the socket is accepted and closed with code 4401
(missing) or 4403 (wrong).

Clients have nothing to say here, and what they send is bounded (issue 35): a frame above
``WS_MAX_MESSAGE_BYTES`` is refused by the server's protocol (1009, before its payload is
read; app/server/api/http_server.py), a binary frame is closed with 1003, a text message from
a client without the token (reads need none on loopback) with 1008, and one with the token
may send at most ``MAX_MESSAGES_PER_S`` a second (1008 beyond); what is accepted is dropped.
"""

from __future__ import annotations

import asyncio
import time

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.server.api.deps import token_ok

router = APIRouter()

MAX_MESSAGES_PER_S = 20


class _Refused(Exception):
    """The client sent what this socket does not take: close with ``code`` and ``reason``."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code, self.reason = code, reason


@router.websocket("/ws/telemetry")
async def telemetry(websocket: WebSocket) -> None:
    lab = websocket.app.state.lab
    token = websocket.query_params.get("token")
    await websocket.accept()
    if token is None and lab.settings.reads_need_token:
        await websocket.close(code=4401, reason="token required")
        return
    if token is not None and not token_ok(lab, token):
        await websocket.close(code=4403, reason="wrong token")
        return
    authenticated = token is not None
    sub = lab.hub.subscribe()

    async def drain_incoming() -> None:
        """Clients have nothing to say; reading notices a close promptly, and what a client
        may send is checked here (_Refused: the socket is closed with its code)."""
        window_start, count = time.monotonic(), 0
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            if message.get("bytes") is not None:
                raise _Refused(1003, "binary frames are not accepted")
            if not authenticated:
                raise _Refused(1008, "sending needs the token (?token=)")
            now = time.monotonic()
            if now - window_start >= 1.0:
                window_start, count = now, 0
            count += 1
            if count > MAX_MESSAGES_PER_S:
                raise _Refused(1008, f"more than {MAX_MESSAGES_PER_S} messages a second")

    reader = asyncio.create_task(drain_incoming())
    try:
        while True:
            if sub.overflowed:
                await websocket.close(code=1013, reason="not reading its events")
                return
            waiter = asyncio.create_task(sub.wake.wait())
            done, _ = await asyncio.wait({waiter, reader}, return_when=asyncio.FIRST_COMPLETED)
            if reader in done:
                waiter.cancel()
                refused = None if reader.cancelled() else reader.exception()
                if isinstance(refused, _Refused):
                    await websocket.close(code=refused.code, reason=refused.reason)
                return
            for text in sub.next_batch():
                await websocket.send_text(text)
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        reader.cancel()
        lab.hub.unsubscribe(sub)
