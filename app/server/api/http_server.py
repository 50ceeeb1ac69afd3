"""The HTTP server's own limits (uvicorn), set in one place for ``softarm serve`` and the tests.

uvicorn times out an idle keep-alive connection but not one that never finishes its request's
head: 1000 connections that each send a header line a minute (slow-loris) all stayed open. The
protocol here closes a connection whose request head is not complete ``header_timeout_s``
after it opened (or after its previous response): the clock stops when the head is in (a
slow response, a long camera stream or a websocket are not timed by it). Heads are also capped
in size (h11's incomplete-event limit; httptools has its own).

The telemetry websocket takes no messages worth more than a few bytes (the dashboard sends
none): a frame is refused above ``WS_MAX_MESSAGE_BYTES`` (closed with 1009 on the frame's
header, before its payload is read), compression is off and the receive queue is short.
uvicorn's defaults (16 MiB frames, permessage-deflate, 32 queued messages) let one client that
sent 16 MiB text frames hold the event loop, and the e-stop answered on it, for 12-48 s while
the server grew by 330 MB (issue 35): each frame was inflated, decoded and queued on the
event loop, several per read. Here a frame costs the loop at most a few KiB of work.
"""

from __future__ import annotations

import asyncio
from typing import Any

import uvicorn
from uvicorn.protocols.http.auto import AutoHTTPProtocol

from app.server.settings import Settings

__all__ = ["server_config", "with_header_timeout", "WS_MAX_MESSAGE_BYTES"]

KEEP_ALIVE_S = 5
MAX_HEAD_BYTES = 16 * 1024
# The largest websocket message a client may send (app/server/api/routes/telemetry.py).
WS_MAX_MESSAGE_BYTES = 4096
WS_MAX_QUEUE = 4


def with_header_timeout(base: type[asyncio.Protocol], timeout_s: float) -> type:
    """``base`` (a uvicorn HTTP protocol) that closes a connection whose request head is not
    complete ``timeout_s`` after it opened or after the previous response."""

    class HeaderTimeoutProtocol(base):  # type: ignore[misc, valid-type]
        _head_timer: asyncio.TimerHandle | None = None

        def _arm(self) -> None:
            self._disarm()
            cycle = self.cycle

            def expire() -> None:
                # No request head has come in since the clock started.
                if self.cycle is cycle and not self.transport.is_closing():
                    self.transport.close()

            self._head_timer = self.loop.call_later(timeout_s, expire)

        def _disarm(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def connection_made(self, transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm()

        def handle_websocket_upgrade(self, *args: Any) -> None:
            self._disarm()  # the websocket's own protocol takes the connection over
            super().handle_websocket_upgrade(*args)

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

    HeaderTimeoutProtocol.__name__ = f"HeaderTimeout{base.__name__}"
    return HeaderTimeoutProtocol


def server_config(app: Any, settings: Settings, **kwargs: Any) -> uvicorn.Config:
    """The uvicorn configuration of a lab server (``kwargs``: uvicorn's own, e.g. log_level)."""
    kwargs.setdefault("http", with_header_timeout(AutoHTTPProtocol, settings.header_timeout_s))
    kwargs.setdefault("ws_max_size", WS_MAX_MESSAGE_BYTES)
    kwargs.setdefault("ws_max_queue", WS_MAX_QUEUE)
    kwargs.setdefault("ws_per_message_deflate", False)
    return uvicorn.Config(app, timeout_keep_alive=KEEP_ALIVE_S,
                          h11_max_incomplete_event_size=MAX_HEAD_BYTES, **kwargs)
