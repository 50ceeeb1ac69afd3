"""The loop's threads' priority (settings.loop_nice and rt_priority, issue 22), as the loop
applies them to itself (app/loop/child.py ``_prioritise``, on the loop process and on the
in-process loop alike)."""

from __future__ import annotations

import os
import sys
import threading
from types import SimpleNamespace

import pytest

from app.loop.child import _prioritise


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
        granted = _prioritise(SimpleNamespace(_thread=loop, _venter=None),
                              SimpleNamespace(loop_nice=5, rt_priority=0))
        assert granted == "SCHED_OTHER at nice 5"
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
    with caplog.at_level("WARNING", logger="softarm.loop"):
        granted = _prioritise(SimpleNamespace(_thread=loop, _venter=None),
                              SimpleNamespace(loop_nice=-10, rt_priority=0))
    assert "loop_nice -10 refused" in caplog.text and "refused" in granted


# -- real-time scheduling (settings.rt_priority, core/host.py) ---------------------------------

def _fifo_allowed() -> bool:
    """Whether this process may use SCHED_FIFO (root or CAP_SYS_NICE), tried on a thread."""
    from core.host import set_realtime

    out: list[str | None] = []
    t = threading.Thread(target=lambda: out.append(set_realtime(1)))
    t.start()
    t.join()
    return out == [None]


needs_fifo = pytest.mark.skipif(not sys.platform.startswith("linux") or not _fifo_allowed(),
                                reason="SCHED_FIFO needs Linux and CAP_SYS_NICE")


@needs_fifo
def test_rt_priority_puts_the_loop_and_its_vent_thread_in_fifo_and_nothing_else():
    from core.host import scheduling_of

    release = threading.Event()
    loop = threading.Thread(target=release.wait, name="softarm-loop", daemon=True)
    venter = threading.Thread(target=release.wait, name="softarm-vent", daemon=True)
    loop.start()
    venter.start()
    try:
        # From a thread of its own: the loop's command thread (its third FIFO thread).
        commands = threading.Thread(target=lambda: _prioritise(
            SimpleNamespace(_thread=loop, _venter=venter),
            SimpleNamespace(loop_nice=0, rt_priority=20)))
        commands.start()
        commands.join()
        assert scheduling_of(loop.native_id) == ("fifo", 20)
        assert scheduling_of(venter.native_id) == ("fifo", 20)
        assert scheduling_of(threading.get_native_id())[0] == "other"
    finally:
        release.set()
        loop.join()
        venter.join()


def test_a_refused_rt_priority_is_logged_not_raised(monkeypatch, caplog):
    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    loop = threading.Thread(target=lambda: None)
    loop.start()
    loop.join()
    with caplog.at_level("WARNING", logger="softarm.loop"):
        granted = _prioritise(SimpleNamespace(_thread=loop, _venter=None),
                              SimpleNamespace(loop_nice=0, rt_priority=30))
    assert "SCHED_FIFO 30 refused" in caplog.text and "refused" in granted


def test_a_real_time_priority_out_of_range_is_refused():
    from core.host import set_realtime

    with pytest.raises(ValueError, match="1..99"):
        set_realtime(0)
    with pytest.raises(ValueError, match="1..99"):
        set_realtime(100)


def test_rt_priority_setting_is_range_checked():
    from pydantic import ValidationError

    from app.server.settings import Settings

    assert Settings(rt_priority=40).rt_priority == 40
    with pytest.raises(ValidationError):
        Settings(rt_priority=95)
    with pytest.raises(ValidationError):
        Settings(rt_priority=-1)


@needs_fifo
def test_the_twin_started_with_a_priority_runs_every_thread_in_fifo():
    """Every thread of the twin, the board emulator's included, inherits the policy: asked
    before the twin's threads start."""
    from app.server.supervision.twin_supervisor import TwinSupervisor
    from core.host import scheduling_of
    from core.params import load_rig

    sup = TwinSupervisor(load_rig(None), rt_priority=7)
    sup.start()
    try:
        pid = sup.proc.pid
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        assert len(tids) > 1
        policies = [scheduling_of(t) for t in tids]
        # and one more: core/host.py's guard of the real-time share, at 99 (issue 36)
        assert policies.count(("fifo", 99)) == 1, policies
        assert set(policies) - {("fifo", 99)} == {("fifo", 7)}, policies
    finally:
        sup.stop()


def test_serve_refuses_an_rt_priority_out_of_range_in_one_line(capsys, tmp_path):
    from app.cli.command import main

    code = main(["serve", "--rt-priority", "95", "--db", str(tmp_path / "x.db")])
    err = capsys.readouterr().err
    assert code == 2
    assert "rt_priority" in err and "90" in err
    assert not (tmp_path / "x.db").exists()


def test_the_twin_refuses_an_rt_priority_out_of_range(capsys):
    from app.cli.command import main

    assert main(["twin", "--rt-priority", "95"]) == 2
    assert "--rt-priority: 1..90" in capsys.readouterr().err


# -- the garbage collector (settings.gc_freeze, core/host.py) -----------------------------------

class _Node:
    def __init__(self) -> None:
        self.me = self  # a reference cycle: only the cyclic collector frees it


def test_freezing_the_startup_heap_leaves_later_garbage_collected():
    """What is alive at the freeze is out of the collector's scans; a cycle made after it is
    still found and freed."""
    import gc
    import weakref

    from core.host import freeze_startup_heap

    assert gc.get_freeze_count() == 0
    kept = _Node()
    try:
        frozen = freeze_startup_heap()
        # Objects were frozen. (Not an equality with a later count: threads of earlier tests
        # still running free frozen objects or freeze their own meanwhile; seen 26 more, 5 less.)
        assert frozen > 0 and gc.get_freeze_count() > 0
        assert not any(o is kept for o in gc.get_objects())  # frozen: not tracked for scans
        later = _Node()
        ref = weakref.ref(later)
        del later
        gc.collect()
        assert ref() is None
    finally:
        gc.unfreeze()


def test_the_server_freezes_its_startup_heap_when_asked_and_only_then(tmp_path):
    import gc

    from tests.helpers.server_harness import LiveServer

    assert gc.get_freeze_count() == 0
    for wanted in (False, True):
        (tmp_path / str(wanted)).mkdir()
        try:
            with LiveServer(tmp_path / str(wanted), twin=False, gc_freeze=wanted):
                assert (gc.get_freeze_count() > 0) == wanted
        finally:
            gc.unfreeze()
