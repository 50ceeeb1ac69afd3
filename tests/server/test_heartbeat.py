"""The loop's heartbeat is read whole while the loop thread stamps it (issue 33).

The web process kills a loop process whose heartbeat it reads as stale. The first layout
(``struct.pack_into``, which zeroes its bytes and then writes them one at a time) let a
reader in another process see a count of 0 or a time of 0 from a live loop (on the old
layout this test counts 3 000 to 136 000 torn reads of 300 000 on the 2-core box), and so a
spurious stall that vented the board and aborted the trial (CI, test_queue). This test reads
the block from another process while the writer flips between two stamps; a time or a count that
is neither stamp's is a torn read (the two cells are stored one after the other, so a time
with the other stamp's count is not).
"""

from __future__ import annotations

import multiprocessing as mp
import os

from app.loop.heartbeat import Heartbeat

_TIMES, _COUNTS = {1.0, 2.0}, {255, 256}  # 255 -> 256 carries into the count's second byte


def _write(name: str, ready, stop) -> None:
    hb = Heartbeat(name)
    ready.set()
    while not stop.is_set():
        for _ in range(500):
            hb._count = 254
            hb.beat(1.0)
            hb.beat(2.0)
    hb.close()


def test_a_reader_in_another_process_never_sees_a_torn_stamp():
    name = f"softarm-test-hb-{os.getpid()}"
    hb = Heartbeat(name, create=True)
    hb._count = 254
    hb.beat(1.0)
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    writer = ctx.Process(target=_write, args=(name, ready, stop), daemon=True)
    writer.start()
    try:
        assert ready.wait(60), "the writer did not start"
        torn = [v for v in (hb.read() for _ in range(300_000))
                if v[0] not in _TIMES or v[1] not in _COUNTS]
    finally:
        stop.set()
        writer.join(10)
        hb.close(unlink=True)
    assert writer.exitcode == 0
    assert torn == [], f"{len(torn)} torn reads, e.g. {torn[:3]}"


def test_the_end_and_the_first_period_read_as_said(tmp_path):
    name = f"softarm-test-hb2-{os.getpid()}"
    writer = Heartbeat(name, create=True)
    reader = Heartbeat(name)
    try:
        assert reader.read() == (0.0, 0)
        writer.beat(12345.678901234)
        t, k = reader.read()
        assert k == 1 and abs(t - 12345.678901234) < 1e-9
        writer.end(12346.0)
        assert reader.read() == (12346.0, -1)
    finally:
        reader.close()
        writer.close(unlink=True)
    assert not os.path.exists(f"/dev/shm/{name}")
    try:
        reader.read()
    except ValueError:
        pass
    else:
        raise AssertionError("a closed heartbeat read without error")
