"""``/ws/telemetry``: the loop's snapshots and events as JSON text messages.

Each client has its own queues (app/server/telemetry.py): a slow or silent client loses old
snapshots, never events, and never slows the loop or the other clients. The token is
``?token=``; on a refused token the socket is accepted and closed with code 4401
(missing) or 4403 (wrong).
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.server.api.deps import token_ok

router = APIRouter()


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
    sub = lab.hub.subscribe()

    async def drain_incoming() -> bool:
        """Clients have nothing to say; reading notices a close promptly. True for a binary
        frame (this socket speaks text: it is answered with a close, code 1003)."""
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return False
            if message.get("bytes") is not None:
                return True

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
                if not reader.cancelled() and reader.exception() is None and reader.result():
                    await websocket.close(code=1003, reason="binary frames are not accepted")
                return
            for text in sub.next_batch():
                await websocket.send_text(text)
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        reader.cancel()
        lab.hub.unsubscribe(sub)
