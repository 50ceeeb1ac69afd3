"""Host and Origin checks against DNS rebinding (a pure ASGI middleware: cheap, no thread).

A server bound to loopback answers only to loopback Host names (``localhost``, ``127.x``,
``[::1]``) and the configured ``allowed_hosts``: a page on a rebinding domain that resolves to
127.0.0.1 sends its own name as Host and is refused (421). Whatever the bind, a request that
carries an ``Origin`` (browsers send one on websockets and cross-site POSTs) must come from the
page's own origin (same host and port as the Host header) or from an allowed host: 403 otherwise,
so no foreign page can read telemetry or press buttons. The one exception is the e-stop
(``POST /api/estop``, and its CORS preflight): stopping is always safe, so it is taken from any
origin, as it needs no token (issue 35: a foreign page's e-stop was answered 403 and nothing
stopped). The scheme is part of the origin: an ``https://`` page is not this plain-HTTP
server's. A Host header that is not a name (or address) with an optional port is refused (400)
before any of this.
"""

from __future__ import annotations

import json
import re
from urllib.parse import urlsplit

from app.server.settings import Settings, is_loopback

__all__ = ["HostOriginGuard", "host_name", "host_ok", "ESTOP_PATH"]

ESTOP_PATH = "/api/estop"


# A Host header is a name or an address and an optional port, nothing else (RFC 9110 7.2):
# ``127.0.0.1:1@evil.com`` is not one (a lenient split read it as 127.0.0.1).
_HOST_RE = re.compile(r"(?:\[[0-9a-f:.]+\]|[a-z0-9_](?:[a-z0-9_.-]*[a-z0-9_])?)(?::[0-9]{1,5})?")


def host_ok(host_header: str) -> bool:
    """Whether the header has the form of a Host: ``name[:port]`` or ``[v6][:port]``."""
    return _HOST_RE.fullmatch(host_header.strip().lower()) is not None


def host_name(host_header: str) -> str:
    """``example.org:8000`` -> ``example.org``; ``[::1]:80`` -> ``::1``."""
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


class HostOriginGuard:
    def __init__(self, app, settings: Settings) -> None:
        self.app = app
        self.loopback_only = is_loopback(settings.host)
        self.allowed = {h.lower() for h in settings.allowed_hosts}

    def _host_ok(self, name: str) -> bool:
        return is_loopback(name) or name in self.allowed

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]
                   if k in (b"host", b"origin")}
        host = headers.get("host", "")
        if host and not host_ok(host):
            return await self._refuse(scope, send, 400, f"Host {host[:100]!r} is not a host "
                                      "name with an optional port")
        if self.loopback_only and not self._host_ok(host_name(host)):
            return await self._refuse(scope, send, 421, f"Host {host!r} is not this server "
                                      "(bound to loopback; see allowed_hosts)")
        origin = headers.get("origin")
        if origin is not None and scope["type"] == "http" and scope["path"] == ESTOP_PATH:
            return await self._estop_from_anywhere(scope, receive, send)
        if origin is not None and origin != "null":
            parts = urlsplit(origin)
            # The page's own origin has this connection's scheme too: an https:// page is
            # not this plain-HTTP server's (ws/wss are http/https for a websocket).
            scheme = {"ws": "http", "wss": "https"}.get(scope.get("scheme", "http"),
                                                       scope.get("scheme", "http"))
            same = parts.netloc.lower() == host.lower() and parts.scheme.lower() == scheme
            if not same and (parts.hostname or "") not in self.allowed:
                return await self._refuse(scope, send, 403, f"Origin {origin!r} is not this "
                                          "server's page")
        elif origin == "null":
            return await self._refuse(scope, send, 403, "Origin 'null' is not this server's page")
        return await self.app(scope, receive, send)

    async def _estop_from_anywhere(self, scope, receive, send) -> None:
        """The e-stop from a page of any origin: its CORS preflight answered here, its POST
        passed on with ``Access-Control-Allow-Origin: *`` on the answer (so that page can see
        that it stopped); any other method goes on as usual (405)."""
        if scope["method"] == "OPTIONS":
            await send({"type": "http.response.start", "status": 204, "headers": [
                (b"access-control-allow-origin", b"*"),
                (b"access-control-allow-methods", b"POST"),
                (b"access-control-allow-headers", b"content-type"),
                (b"access-control-max-age", b"600"), (b"content-length", b"0")]})
            await send({"type": "http.response.body", "body": b""})
            return

        async def send_open(message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []),
                                                  (b"access-control-allow-origin", b"*")]}
            await send(message)

        return await self.app(scope, receive, send_open)

    @staticmethod
    async def _refuse(scope, send, status: int, detail: str) -> None:
        if scope["type"] == "websocket":
            # Closing before accepting answers the handshake with HTTP 403.
            await send({"type": "websocket.close", "code": 4403, "reason": detail[:120]})
            return
        body = json.dumps({"detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})
