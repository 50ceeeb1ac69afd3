"""Frames and the twin's true shape through POSIX shared memory, newest value only.

The digital twin (core/twin.py) is a separate process; it writes each rendered frame into one
shared-memory block and the server's camera driver (``ShmCamera``, a core.devices.base.Camera
beside OpenCVCamera) copies the newest one out, so a 1280x720 frame never goes through a pipe.
A seqlock guards each block: the writer makes the sequence number odd, writes, makes it even;
a reader copies and keeps the copy only if it saw the same even number before and after. The
writer never waits for a reader, and a reader only ever retries (x86 stores are not reordered
with each other, and each numpy store here is a plain memory store).

Block layout (little-endian, 64-byte header, then the payload):
  u64 seq | f64 timestamp (time.monotonic, s, system-wide) | u64 index | u32 magic | u32 kind |
  u32 d0 | u32 d1 | u32 d2 | u32 pad | f64 extra[2]
``kind`` 1: a frame, payload uint8 (d0=H, d1=W, d2=3) BGR, and extra[0] when it was taken
on the rig's clock (the twin's plant time, s; NaN when the writer has none). ``kind`` 2: the
true shape, payload float64: theta (d0 = n values on the plant grid), then the plant time
(s), the twin's real-time factor and the board emulator's received-command count (d1 = 3).
"""

from __future__ import annotations

import functools
import math
import mmap
import os
import time
from multiprocessing import shared_memory

import numpy as np

from core.devices.base import CameraFault, Frame

__all__ = ["TornRead", "SeqlockBlock", "ShmFrameWriter", "ShmCamera", "ShmTruthWriter",
           "ShmTruthReader"]


class TornRead(CameraFault):
    """No consistent copy of a block within the reader's wait (the writer kept overtaking)."""


_MAGIC = 0x534F4654  # "SOFT"
_HEADER = 64
KIND_FRAME, KIND_TRUTH = 1, 2


class SeqlockBlock:
    """One shared-memory block with a seqlock header. ``create`` on the writer's side;
    otherwise attach to an existing ``name`` (and leave its unlinking to the writer)."""

    def __init__(self, name: str, *, create: bool = False, kind: int = 0,
                 dims: tuple[int, int, int] = (0, 0, 0), payload_bytes: int = 0) -> None:
        self.shm: shared_memory.SharedMemory | None = None
        self._map: mmap.mmap | None = None
        if create:
            self.shm = shared_memory.SharedMemory(name=name, create=True,
                                                  size=_HEADER + payload_bytes)
            buf = self.shm.buf
        else:
            # A plain mapping of /dev/shm/<name>, not SharedMemory: Python's resource tracker
            # would otherwise unlink the writer's block when this reader exits.
            try:
                fd = os.open(f"/dev/shm/{name}", os.O_RDONLY)
            except FileNotFoundError as exc:
                raise CameraFault(f"no shared-memory block {name!r} (is the twin running?)") \
                    from exc
            try:
                self._map = mmap.mmap(fd, 0, prot=mmap.PROT_READ)
            finally:
                os.close(fd)
            buf = memoryview(self._map)
        self._buf = buf
        self._u64 = np.ndarray((8,), np.uint64, buffer=buf)
        self._f64 = np.ndarray((8,), np.float64, buffer=buf)
        self._u32 = np.ndarray((16,), np.uint32, buffer=buf)
        self.owner = create
        if create:
            self._u64[:] = 0
            self._u32[6] = _MAGIC
            self._u32[7] = kind
            self._u32[8:11] = dims
        elif int(self._u32[6]) != _MAGIC or (kind and int(self._u32[7]) != kind):
            self.close()
            raise CameraFault(f"shared-memory block {name!r} is not a softarm block of kind "
                              f"{kind}")
        self.name = name
        self.dims = tuple(int(v) for v in self._u32[8:11])

    @property
    def payload(self) -> memoryview:
        return self._buf[_HEADER:]

    @property
    def seq(self) -> int:
        return int(self._u64[0])

    def write(self, fill, timestamp_s: float, index: int, extra: float = float("nan")) -> None:
        """``fill(payload)`` writes the payload; readers retry while it does."""
        self._u64[0] += np.uint64(1)  # odd: writing
        fill()
        self._f64[1] = timestamp_s
        self._u64[2] = np.uint64(index)
        self._f64[6] = extra
        self._u64[0] += np.uint64(1)  # even: consistent

    def read(self, copy, max_wait_s: float = 0.25, clock=time.monotonic
             ) -> tuple[int, float, int, float] | None:
        """``copy()`` copies the payload out; returns (seq, timestamp, index, extra) of a
        consistent copy, or None when nothing was written yet. Raises TornRead when no
        consistent copy came within ``max_wait_s``.

        Bounded by time, not by a count of tries: on a loaded host the reader can be
        descheduled in the middle of a 2.7 MB copy while the writer moves on (a frame every
        33 ms), so any fixed number of tries can be used up in one bad moment. The wait is
        measured from the first try, so a reader that was itself off the CPU still gets tries
        once it runs."""
        deadline = None
        tries = 0
        while True:
            s1 = int(self._u64[0])
            if s1 == 0:
                return None
            if not s1 & 1:
                copy()
                ts = float(self._f64[1])
                index = int(self._u64[2])
                extra = float(self._f64[6])
                if int(self._u64[0]) == s1:
                    return s1, ts, index, extra
            tries += 1
            now = clock()
            if deadline is None:
                deadline = now + max_wait_s
            elif now >= deadline:
                raise TornRead(f"shared-memory block {self.name!r}: no consistent copy in "
                               f"{max_wait_s:g} s ({tries} tries)")
            # The writer is mid-write (or overtook the copy): let it finish.
            time.sleep(0 if tries < 4 else 0.0005)

    def close(self) -> None:
        # Views into the buffer must go before the mapping can close.
        self._u64 = self._f64 = self._u32 = None  # type: ignore[assignment]
        if self._map is not None:
            try:
                self._buf.release()
                self._map.close()
            except BufferError:  # a Frame's view still alive; the mapping goes with it
                pass
        if self.shm is not None:
            try:
                self.shm.close()
            except BufferError:
                pass
            if self.owner:
                try:
                    self.shm.unlink()
                except FileNotFoundError:
                    pass


class ShmFrameWriter:
    """The twin's side of the camera: ``write(image, timestamp_s)`` publishes a frame."""

    def __init__(self, name: str, height_px: int, width_px: int) -> None:
        self.block = SeqlockBlock(name, create=True, kind=KIND_FRAME,
                                  dims=(height_px, width_px, 3),
                                  payload_bytes=height_px * width_px * 3)
        self._image = np.ndarray((height_px, width_px, 3), np.uint8, buffer=self.block.payload)
        self.index = 0

    def write(self, image: np.ndarray, timestamp_s: float,
              rig_time_s: float = float("nan")) -> None:
        """``timestamp_s``: when the frame was taken, on the system-wide monotonic clock;
        ``rig_time_s``: the same moment on the rig's own clock (the twin's plant time)."""
        if image.shape != self._image.shape:
            raise ValueError(f"frame shape {image.shape} != {self._image.shape}")
        self.block.write(lambda: np.copyto(self._image, image), timestamp_s, self.index,
                         rig_time_s)
        self.index += 1

    def close(self) -> None:
        self._image = None  # type: ignore[assignment]
        self.block.close()


class ShmCamera:
    """A Camera that reads the twin's newest frame from shared memory.

    ``grab(timeout_s)`` returns the newest frame not yet returned, waiting at most
    ``timeout_s`` (polling every ``poll_s``); None when none came. When the frame stops
    changing for ``dead_after_s`` the camera is gone: CameraFault, as OpenCVCamera does."""

    def __init__(self, name: str, *, poll_s: float = 0.001, dead_after_s: float = 2.0,
                 clock=time.monotonic, torn_wait_s: float = 0.1) -> None:
        self.block = SeqlockBlock(name, kind=KIND_FRAME)
        self._torn_wait_s = torn_wait_s
        self.torn_reads = 0
        h, w, c = self.block.dims
        self.shape = (h, w, c)
        self._src = np.ndarray(self.shape, np.uint8, buffer=self.block.payload)
        self._poll_s = poll_s
        self._dead_after_s = dead_after_s
        self._clock = clock
        self._returned_seq = 0
        self._last_change = clock()
        self._seen_seq = self.block.seq
        self._closed = False

    def grab(self, timeout_s: float) -> Frame | None:
        if self._closed:
            raise CameraFault("shm camera is closed")
        deadline = self._clock() + max(0.0, timeout_s)
        while True:
            now = self._clock()
            seq = self.block.seq
            if seq != self._seen_seq:
                self._seen_seq, self._last_change = seq, now
            if seq != self._returned_seq and not seq & 1:
                out = np.empty(self.shape, np.uint8)
                try:
                    got = self.block.read(functools.partial(np.copyto, out, self._src),
                                          max_wait_s=max(timeout_s, self._torn_wait_s))
                except TornRead:
                    # Not a dead camera: the writer kept overtaking a reader that was off the
                    # CPU. No frame this period; the loop judges silence in the rig's terms.
                    self.torn_reads += 1
                    return None
                if got is not None:
                    self._returned_seq = got[0]
                    rig_t = got[3] if math.isfinite(got[3]) else None
                    return Frame(out, got[1], got[2], rig_t)
            if now - self._last_change > self._dead_after_s:
                raise CameraFault(f"camera (twin shared memory {self.block.name}) delivered no "
                                  f"frame for {now - self._last_change:.1f} s")
            if now >= deadline:
                return None
            time.sleep(min(self._poll_s, max(0.0, deadline - now)))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._src = None  # type: ignore[assignment]
            self.block.close()


class ShmTruthWriter:
    """The twin's true shape on its side channel (tests, benches and ``--state truth``)."""

    def __init__(self, name: str, n: int) -> None:
        self.block = SeqlockBlock(name, create=True, kind=KIND_TRUTH, dims=(n, 3, 0),
                                  payload_bytes=8 * (n + 3))
        self._values = np.ndarray((n + 3,), np.float64, buffer=self.block.payload)
        self.index = 0

    def write(self, theta: np.ndarray, plant_time_s: float, real_time_factor: float,
              board_commands: int, timestamp_s: float) -> None:
        n = self._values.size - 3

        def fill() -> None:
            self._values[:n] = theta
            self._values[n:] = (plant_time_s, real_time_factor, board_commands)
        self.block.write(fill, timestamp_s, self.index)
        self.index += 1

    def close(self) -> None:
        self._values = None  # type: ignore[assignment]
        self.block.close()


class ShmTruthReader:
    """Reads the twin's side channel: ``read()`` -> (theta, plant_time_s, real_time_factor,
    board_commands, monotonic timestamp) or None before the first write."""

    def __init__(self, name: str) -> None:
        self.block = SeqlockBlock(name, kind=KIND_TRUTH)
        n = self.block.dims[0]
        self._src = np.ndarray((n + 3,), np.float64, buffer=self.block.payload)
        self.n = n

    def read(self) -> tuple[np.ndarray, float, float, int, float] | None:
        out = np.empty(self.n + 3)
        got = self.block.read(lambda: np.copyto(out, self._src))
        if got is None:
            return None
        return out[:self.n], float(out[self.n]), float(out[self.n + 1]), \
            int(out[self.n + 2]), got[1]

    def close(self) -> None:
        self._src = None  # type: ignore[assignment]
        self.block.close()
