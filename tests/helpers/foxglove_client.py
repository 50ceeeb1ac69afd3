"""A small client of the Foxglove WebSocket protocol (foxglove.sdk.v1, which the SDK's server
speaks, and foxglove.websocket.v1 offered too, as Foxglove's app does: the server's
``serverInfo`` and ``advertise`` as JSON text, ``subscribe`` from the client, then binary
message-data frames: opcode 1, subscription id u32, log time u64, payload), for the live
Foxglove server's tests and bench/bench_foxglove_live.py. Standard library and websockets."""

from __future__ import annotations

import json
import struct
import time
from typing import Any

from websockets.sync.client import connect

__all__ = ["FoxgloveClient"]

# The SDK's server (0.30) refuses a client offering only the older name (HTTP 400).
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


class FoxgloveClient:
    def __init__(self, url: str, timeout_s: float = 10.0) -> None:
        self.ws = connect(url, subprotocols=SUBPROTOCOLS, open_timeout=timeout_s,
                          max_size=None)
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[str, dict[str, Any]] = {}  # by topic
        self.subscriptions: dict[int, str] = {}        # subscription id -> topic
        self._next = 1

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _text(self, msg: str) -> None:
        op = json.loads(msg)
        if op.get("op") == "serverInfo":
            self.server_info = op
        elif op.get("op") == "advertise":
            for ch in op["channels"]:
                self.channels[ch["topic"]] = ch

    def wait_channels(self, topics: set[str], timeout_s: float = 10.0) -> dict[str, dict]:
        """Read until every topic in ``topics`` is advertised."""
        deadline = time.monotonic() + timeout_s
        while not topics <= set(self.channels):
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"not advertised: {topics - set(self.channels)} "
                                     f"(got {sorted(self.channels)})")
            msg = self.ws.recv(timeout=left)
            if isinstance(msg, str):
                self._text(msg)
        return {t: self.channels[t] for t in topics}

    def subscribe(self, *topics: str) -> None:
        subs = []
        for topic in topics:
            sid = self._next
            self._next += 1
            self.subscriptions[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def receive(self, timeout_s: float) -> tuple[str, int, bytes] | None:
        """The next message-data frame as (topic, log time ns, payload); None if a text
        frame came instead (it is read: a new advertisement is kept) or none in
        ``timeout_s``."""
        try:
            msg = self.ws.recv(timeout=timeout_s)
        except TimeoutError:
            return None
        if isinstance(msg, str):
            self._text(msg)
            return None
        if msg[0] != MESSAGE_DATA:
            return None
        sid, log_time = struct.unpack_from("<IQ", msg, 1)
        return self.subscriptions.get(sid, "?"), log_time, bytes(msg[13:])
