"""The loop's heartbeat: the host-monotonic time of its newest period, in shared memory.

The loop thread stamps it at the end of every period; the web process reads it to judge the
loop process by its periods (app/server/supervision/loop_client.py). It does not travel on
the pipe, so neither the loop process's sender thread nor the web process's reader (either
may wait for a CPU or the GIL on a busy host) can make a live loop look stalled, or a stalled
one look live.

Two aligned 8-byte integers, each written and read by one machine store or load (a numpy
element of a page-aligned mapping), so a reader sees either a cell's old value or its new
one, never a mix. Not ``struct.pack_into``: it zeroes its bytes before it writes them, one
byte at a time, and a reader in between read a count of 0 or a time of 0 from a live loop
(a spurious stall that killed it: bench/README.md, issue 33; tests/server/test_heartbeat.py
catches it). The writer stores the time before the count, and the reader loads the count
before the time, so the time read is from the count's period or a newer one.
"""

from __future__ import annotations

import mmap
import os

import numpy as np

__all__ = ["Heartbeat"]

_SIZE = 16  # int64 period time (host monotonic, ns) | int64 period count
_ENDED = -1


class Heartbeat:
    def __init__(self, name: str, *, create: bool = False) -> None:
        self.name = name
        self.path = f"/dev/shm/{name}"
        flags = os.O_RDWR | (os.O_CREAT | os.O_TRUNC if create else 0)
        fd = os.open(self.path, flags, 0o600)
        try:
            if create:
                os.ftruncate(fd, _SIZE)
            self._map = mmap.mmap(fd, _SIZE)
        finally:
            os.close(fd)
        self._cells: np.ndarray | None = np.ndarray((2,), np.int64, buffer=self._map)
        self._count = 0

    def beat(self, t_monotonic: float) -> None:
        self._count += 1
        self._store(t_monotonic, self._count)

    def end(self, t_monotonic: float) -> None:
        """The loop thread ended (outside its period's guard): its process exits on its own
        (code 3), which the web process then reads as a death with its reason, not a stall.
        Said by a count of -1."""
        self._store(t_monotonic, _ENDED)

    def _store(self, t_monotonic: float, count: int) -> None:
        cells = self._cells
        if cells is None:
            raise ValueError("the heartbeat is closed")
        cells[0] = round(t_monotonic * 1e9)
        cells[1] = count

    def read(self) -> tuple[float, int]:
        """(time of the newest period, periods so far); (0.0, 0) before the first; a count
        of -1 once the loop thread ended."""
        cells = self._cells
        if cells is None:
            raise ValueError("the heartbeat is closed")
        k = int(cells[1])
        t = int(cells[0])
        return t * 1e-9, k

    def close(self, unlink: bool = False) -> None:
        self._cells = None  # the view first: a mapping with a live export cannot close
        try:
            self._map.close()
        except (BufferError, ValueError):
            pass
        if unlink:
            try:
                os.unlink(self.path)
            except OSError:
                pass
