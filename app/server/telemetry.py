"""Fan-out of the loop's snapshots and events to websocket clients, never blocking the loop.

The loop thread calls ``publish_snapshot`` / ``publish_event``: each stores its message and,
when an asyncio loop is attached, schedules one wake-up on it (``call_soon_threadsafe`` only
writes to a self-pipe, it never waits), so no JSON is encoded on the loop thread. The wake-up,
on the event loop, encodes each message once and hands the same text to every client (and
``latest_json`` serves that text to ``GET /api/state``, so 50 reads a second do not encode it 50
times): snapshots into a small deque that keeps the newest (a slow client loses old snapshots,
nobody waits for it), events into an unbounded list (never dropped). One sequence counter
numbers both, so a client can order what it gets.
"""

from __future__ import annotations

import asyncio
import json
import threading
from collections import deque
from typing import Any

__all__ = ["TelemetryHub", "Subscriber"]

# A client this far behind on events (which are rare) is not reading at all: drop the client.
_MAX_PENDING_EVENTS = 10_000


class Subscriber:
    """One websocket client's queues; read by its own task on the event loop."""

    def __init__(self, maxlen: int) -> None:
        self.snapshots: deque[tuple[int, str]] = deque(maxlen=maxlen)
        self.events: deque[tuple[int, str]] = deque()
        self.wake = asyncio.Event()
        self.overflowed = False
        self.dropped = 0
        # The newest snapshot's seq handed to this client: a delivery scheduled before the
        # client subscribed may carry the snapshot it got on subscribing (sent twice before).
        self.snapshot_seq = 0
        # Messages numbered up to here predate the client (it starts from that snapshot).
        self.joined_seq = 0

    def next_batch(self) -> list[str]:
        """Everything pending in sequence order: all events, the snapshots still queued."""
        out = sorted([*self.events, *self.snapshots])
        self.events.clear()
        self.snapshots.clear()
        self.wake.clear()
        return [text for _seq, text in out]


class TelemetryHub:
    """Latest snapshot + subscribers. Thread-safe publish; delivery on one asyncio loop."""

    def __init__(self, client_queue: int = 4) -> None:
        self.client_queue = client_queue
        self._lock = threading.Lock()
        self._seq = 0
        self._latest: dict[str, Any] | None = None
        self._latest_text: tuple[int, str] | None = None  # (seq, JSON) of a snapshot
        self._pending_snapshot: dict[str, Any] | None = None
        self._pending_events: list[dict[str, Any]] = []
        self._wake_scheduled = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._subscribers: set[Subscriber] = set()
        self.events_log: deque[dict[str, Any]] = deque(maxlen=200)

    # -- loop thread side --------------------------------------------------------------------
    def attach(self, loop: asyncio.AbstractEventLoop | None) -> None:
        self._loop = loop

    def next_seq(self) -> int:
        with self._lock:
            self._seq += 1
            return self._seq

    def publish_snapshot(self, snapshot: dict[str, Any]) -> None:
        with self._lock:
            self._seq += 1
            snapshot["seq"] = self._seq
            self._latest = snapshot
            self._pending_snapshot = snapshot
        self._schedule()

    def publish_event(self, event: str, trial_id: int | None = None,
                      reason: str | None = None, **extra: Any) -> dict[str, Any]:
        """``extra``: event-specific JSON-safe fields (e.g. a calibration's progress)."""
        with self._lock:
            self._seq += 1
            msg = {"type": "event", "seq": self._seq, "event": event, "trial_id": trial_id,
                   "reason": reason, **extra}
            self._pending_events.append(msg)
            self.events_log.append(msg)
        self._schedule()
        return msg

    @property
    def latest(self) -> dict[str, Any] | None:
        return self._latest

    def latest_json(self) -> str | None:
        """The latest snapshot as JSON text, encoded once per snapshot whoever asks first."""
        with self._lock:
            snap, cached = self._latest, self._latest_text
        if snap is None:
            return None
        if cached is not None and cached[0] == snap["seq"]:
            return cached[1]
        text = json.dumps(snap)
        with self._lock:
            if self._latest is snap:
                self._latest_text = (snap["seq"], text)
        return text

    def _schedule(self) -> None:
        loop = self._loop
        if loop is None:
            with self._lock:
                self._pending_events.clear()
                self._pending_snapshot = None
            return
        with self._lock:
            if self._wake_scheduled:
                return
            self._wake_scheduled = True
        try:
            loop.call_soon_threadsafe(self._deliver)
        except RuntimeError:  # the event loop is closed (shutdown)
            with self._lock:
                self._wake_scheduled = False

    # -- event loop side ---------------------------------------------------------------------
    def _deliver(self) -> None:
        with self._lock:
            self._wake_scheduled = False
            events, self._pending_events = self._pending_events, []
            snap, self._pending_snapshot = self._pending_snapshot, None
        encoded_events = [(e["seq"], json.dumps(e)) for e in events]
        encoded_snap = None
        if snap is not None:
            cached = self._latest_text
            encoded_snap = cached if cached is not None and cached[0] == snap["seq"] \
                else (snap["seq"], json.dumps(snap))
            with self._lock:
                if self._latest is snap:
                    self._latest_text = encoded_snap
        for sub in list(self._subscribers):
            fresh = [e for e in encoded_events if e[0] > sub.joined_seq]
            if fresh:
                sub.events.extend(fresh)
                if len(sub.events) > _MAX_PENDING_EVENTS:
                    sub.overflowed = True
            if encoded_snap is not None and encoded_snap[0] > sub.snapshot_seq:
                sub.snapshot_seq = encoded_snap[0]
                if len(sub.snapshots) == sub.snapshots.maxlen:
                    sub.dropped += 1
                sub.snapshots.append(encoded_snap)
            sub.wake.set()

    def subscribe(self) -> Subscriber:
        sub = Subscriber(self.client_queue)
        latest = self._latest
        if latest is not None:
            sub.snapshot_seq = sub.joined_seq = latest["seq"]
            sub.snapshots.append((latest["seq"], json.dumps(latest)))
            sub.wake.set()
        self._subscribers.add(sub)
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        self._subscribers.discard(sub)
