"""The loop thread's priority (settings.loop_nice, issue 22)."""

from __future__ import annotations

import os
import sys
import threading
from types import SimpleNamespace

import pytest

from app.server.lab import Lab


def _nice_of(tid: int) -> int:
    with open(f"/proc/self/task/{tid}/stat", "rb") as f:
        return int(f.read().rsplit(b")", 1)[1].split()[16])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is Linux's")
def test_loop_nice_applies_to_the_loop_thread_only():
    """A positive nice (allowed without privilege) lands on the loop thread's own task; the
    process's other threads keep theirs."""
    release = threading.Event()
    loop = threading.Thread(target=release.wait, daemon=True)
    loop.start()
    try:
        before = _nice_of(threading.get_native_id())
        Lab._set_loop_nice(SimpleNamespace(runner=SimpleNamespace(_thread=loop)), 5)
        assert _nice_of(loop.native_id) == 5
        assert _nice_of(threading.get_native_id()) == before
    finally:
        release.set()
        loop.join()


def test_a_refused_loop_nice_is_logged_not_raised(monkeypatch, caplog):
    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "setpriority", refuse)
    loop = threading.Thread(target=lambda: None)
    loop.start()
    loop.join()
    with caplog.at_level("WARNING", logger="softarm.lab"):
        Lab._set_loop_nice(SimpleNamespace(runner=SimpleNamespace(_thread=loop)), -10)
    assert "loop_nice -10 refused" in caplog.text
