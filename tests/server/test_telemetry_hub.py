"""The hub encodes each snapshot once, whoever reads it: every websocket client and GET
/api/state get the same text object."""

from __future__ import annotations

import asyncio
import json

from app.server.telemetry import TelemetryHub


def test_each_snapshot_is_encoded_once_for_all_readers(monkeypatch):
    calls = {"n": 0}
    real = json.dumps

    def counting(obj, *a, **k):
        if isinstance(obj, dict) and obj.get("type") == "snapshot":
            calls["n"] += 1
        return real(obj, *a, **k)

    monkeypatch.setattr("app.server.telemetry.json.dumps", counting)

    async def run() -> tuple[list[str], str | None]:
        hub = TelemetryHub(client_queue=4)
        hub.attach(asyncio.get_running_loop())
        subs = [hub.subscribe() for _ in range(20)]
        hub.publish_snapshot({"type": "snapshot", "seq": 0, "t": 1.0})
        await asyncio.sleep(0.01)  # the event loop delivers
        texts = [sub.next_batch()[0] for sub in subs]
        return texts, hub.latest_json()

    texts, state = asyncio.run(run())
    assert calls["n"] == 1, calls
    assert all(t is texts[0] for t in texts) and state is texts[0]
    assert json.loads(state)["seq"] == 1
