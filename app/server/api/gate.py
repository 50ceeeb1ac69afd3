"""The request gate: the token and the body's size checked before any body is read or parsed
(a pure ASGI middleware: no thread, no buffering beyond the cap).

Bodies used to be parsed before the token was looked at, and had no cap: four clients posting
25 MB of JSON without a token held the e-stop for 4.9 s while the parser ran. Here:

- a write (any method but GET, HEAD, OPTIONS) without ``Authorization: Bearer <token>`` is
  answered 401 (403 for a wrong token) before one byte of its body is read; the e-stop is the
  one write that needs no token (stopping is always safe), and it is the only path let through;
- a body whose ``Content-Length`` is above ``max_body_bytes`` is answered 413 at once; a body
  without one (chunked) is read here up to the cap and answered 413 the moment it passes it.
  The body is then handed on as it came (at most the cap is ever held).

- a write to a path that takes no such method (``DELETE /api/health``) or to no path at all
  goes on to the router, which answers 405 (naming the methods in ``Allow``) or 404 without
  reading the body: the token is asked for where it would let something happen, and a 401
  there said the method existed (issue 35).

Answering without reading the body leaves it unread, so the server closes that connection
(h11 cannot find the next request's start): the sender stops, nothing more is received.
The routes' own token dependencies (app/server/api/deps.py) stay: this gate is the first line.
"""

from __future__ import annotations

import json
import secrets

from starlette.routing import Match

from app.server.settings import Settings

__all__ = ["RequestGate", "TOKEN_FREE_WRITES"]

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
# Writes that need no token: the e-stop (docs/architecture.md, "Safety rules").
TOKEN_FREE_WRITES = frozenset({"/api/estop"})


class _TooLarge(Exception):
    pass


class RequestGate:
    def __init__(self, app, settings: Settings) -> None:
        self.app = app
        self.max_body = int(settings.max_body_bytes)
        self.token = (settings.token or "").encode()

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        method = scope["method"]
        if method in SAFE_METHODS:
            return await self.app(scope, receive, send)
        headers = {}
        for k, v in scope["headers"]:
            if k in (b"authorization", b"content-length", b"transfer-encoding"):
                headers[k] = v
        if scope["path"] not in TOKEN_FREE_WRITES and _routed(scope):
            refusal = self._auth_refusal(headers.get(b"authorization"))
            if refusal is not None:
                return await _answer(send, *refusal, www_authenticate=True)
        length = headers.get(b"content-length")
        if length is not None:
            try:
                n = int(length.decode("latin-1").strip())
            except ValueError:
                n = -1
            if n < 0 or not length.strip().isdigit():
                return await _answer(send, 400, "Content-Length: not a byte count")
            if n > self.max_body:
                return await _answer(send, 413, self._too_large(n))
            # The server (h11) holds the body to its Content-Length: no more can come.
            return await self.app(scope, receive, send)
        # No length given (chunked, or no body): read it here, up to the cap.
        try:
            messages = await self._read_capped(receive)
        except _TooLarge:
            return await _answer(send, 413, self._too_large(None))
        replay = iter(messages)

        async def replayed():
            try:
                return next(replay)
            except StopIteration:
                return await receive()

        return await self.app(scope, replayed, send)

    def _auth_refusal(self, header: bytes | None) -> tuple[int, str] | None:
        if not header:
            return 401, "Authorization: a Bearer token is required"
        scheme, _, value = header.decode("latin-1").partition(" ")
        value = value.strip()
        if scheme.lower() != "bearer" or not value:
            return 401, "Authorization: expected 'Bearer <token>'"
        if not self.token or not secrets.compare_digest(value.encode("latin-1"), self.token):
            return 403, "Authorization: wrong token"
        return None

    def _too_large(self, n: int | None) -> str:
        size = f"{n} bytes" if n is not None else "the body"
        return (f"body: {size} is more than this server takes ({self.max_body} bytes, "
                "max_body_bytes)")

    async def _read_capped(self, receive) -> list[dict]:
        messages, total = [], 0
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                return messages
            total += len(message.get("body", b""))
            if total > self.max_body:
                raise _TooLarge
            if not message.get("more_body", False):
                return messages


def _routed(scope) -> bool:
    """Whether a route takes this method at this path (False: the router answers 405 or 404,
    reading no body). ``scope["app"]`` is the application Starlette set before its
    middleware; without one, every write is taken as routed."""
    app = scope.get("app")
    routes = getattr(getattr(app, "router", None), "routes", None)
    if routes is None:
        return True
    for route in routes:
        match, _child = route.matches(scope)
        if match == Match.FULL:
            return True
    return False


async def _answer(send, status: int, detail: str, *, www_authenticate: bool = False) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"),
               (b"content-length", str(len(body)).encode()),
               # The body was not read: this connection cannot carry another request.
               (b"connection", b"close")]
    if www_authenticate and status == 401:
        headers.append((b"www-authenticate", b"Bearer"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
