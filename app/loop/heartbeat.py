"""The loop's heartbeat: the host-monotonic time of its newest period, in shared memory.

The loop thread stamps it at the end of every period; the web process reads it to judge the
loop process by its periods (app/server/supervision/loop_client.py). It does not travel on
the pipe, so neither the loop process's sender thread nor the web process's reader (either
may wait for a CPU or the GIL on a busy host) can make a live loop look stalled, or a stalled
one look live. One aligned 8-byte float and one 8-byte count: a reader sees either the old
value or the new, never a torn one.
"""

from __future__ import annotations

import mmap
import os
import struct

__all__ = ["Heartbeat"]

_LAYOUT = struct.Struct("<dq")  # period time (host monotonic, s), period count


class Heartbeat:
    def __init__(self, name: str, *, create: bool = False) -> None:
        self.name = name
        self.path = f"/dev/shm/{name}"
        flags = os.O_RDWR | (os.O_CREAT | os.O_TRUNC if create else 0)
        fd = os.open(self.path, flags, 0o600)
        try:
            if create:
                os.ftruncate(fd, _LAYOUT.size)
            self._map = mmap.mmap(fd, _LAYOUT.size)
        finally:
            os.close(fd)
        self._count = 0

    def beat(self, t_monotonic: float) -> None:
        self._count += 1
        _LAYOUT.pack_into(self._map, 0, t_monotonic, self._count)

    def end(self, t_monotonic: float) -> None:
        """The loop thread ended (outside its period's guard): its process exits on its own
        (code 3), which the web process then reads as a death with its reason, not a stall.
        Said by a count of -1."""
        _LAYOUT.pack_into(self._map, 0, t_monotonic, -1)

    def read(self) -> tuple[float, int]:
        """(time of the newest period, periods so far); (0.0, 0) before the first; a count
        of -1 once the loop thread ended."""
        t, k = _LAYOUT.unpack_from(self._map, 0)
        return float(t), int(k)

    def close(self, unlink: bool = False) -> None:
        try:
            self._map.close()
        except (BufferError, ValueError):
            pass
        if unlink:
            try:
                os.unlink(self.path)
            except OSError:
                pass
