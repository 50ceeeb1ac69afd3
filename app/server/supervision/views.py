"""The loop process's newest camera frame, as the web process sees it: the frame from the
loop process's shared-memory block (written each period it had a new frame), its estimate
from the periods' messages, matched by frame index.

Read only when the block changed: the same object is returned until then, so the camera's
stream (app/server/api/routes/camera.py) can compare and skip an unchanged frame.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from typing import Any

import numpy as np

from core.devices.base import Frame

__all__ = ["LoopViews"]

_KEPT = 8  # estimates kept by frame index (the block's frame is at most a period behind)


class LoopViews:
    def __init__(self, name: str) -> None:
        self.name = name  # the shared-memory block's name (/dev/shm/NAME)
        self._estimates: OrderedDict[int, Any] = OrderedDict()
        self._block: Any = None
        self._cache: tuple[int, tuple[Frame, Any]] | None = None
        self._lock = threading.Lock()

    def estimate_of(self, index: int, estimate: Any) -> None:
        """A period's message: frame ``index`` came with ``estimate``."""
        with self._lock:
            self._estimates[index] = estimate
            while len(self._estimates) > _KEPT:
                self._estimates.popitem(last=False)

    def latest(self) -> tuple[Frame, Any] | None:
        with self._lock:
            block = self._block
            if block is None:
                if not self._estimates:
                    return None
                from core.devices.shm_camera import KIND_FRAME, SeqlockBlock

                try:
                    block = self._block = SeqlockBlock(self.name, kind=KIND_FRAME)
                except Exception:  # noqa: BLE001 - not written yet
                    return None
            seq = block.seq
            cached = self._cache
            if cached is not None and cached[0] == seq:
                return cached[1]
            h, w, c = block.dims
            out = np.empty((h, w, c), np.uint8)
            src = np.ndarray((h, w, c), np.uint8, buffer=block.payload)
            try:
                got = block.read(lambda: np.copyto(out, src), max_wait_s=0.05)
            except Exception:  # noqa: BLE001 - torn: the previous view stands
                return cached[1] if cached is not None else None
            if got is None:
                return None
            seq, stamp, index, extra = got
            estimate = self._estimates.get(index)
            if estimate is None:
                return cached[1] if cached is not None else None
            view = (Frame(out, stamp, index, None if np.isnan(extra) else extra), estimate)
            self._cache = (seq, view)
            return view

    def forget(self) -> None:
        """Nothing shown until the next period's frame (a calibration's new model)."""
        with self._lock:
            self._cache = None
            self._estimates.clear()

    def close(self) -> None:
        """The block closed and its name (and the heartbeat's) removed: the loop process
        stopped or is being replaced."""
        with self._lock:
            block, self._block, self._cache = self._block, None, None
            self._estimates.clear()
        if block is not None:
            block.close()
        for name in (self.name, f"{self.name}-hb"):
            try:
                os.unlink(f"/dev/shm/{name}")
            except OSError:
                pass
