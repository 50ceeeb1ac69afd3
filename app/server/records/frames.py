"""Each trial's camera frames on disk, beside the database: JPEGs plus an index of detections.

The loop thread only hands over references (a period listener takes ``runner.latest_view``, the
frame with its own estimate); a writer thread of its own encodes and writes, so the loop never
waits on JPEG or the disk. When the writer falls behind, frames are dropped (and counted), never
queued without bound. Each trial's directory is bounded in bytes; past the bound the rest of the
trial is not recorded and the index says so.

The frames are stored raw (no overlay): ``index.jsonl`` keeps, per frame, the detections the
estimator made on that very frame, so the overlay of core.vision.overlay can be drawn again, the
same, at any time (``overlay_jpeg``).

Layout: ``<data_dir>/frames/trial_<id>/<n>.jpg`` and ``index.jsonl`` (one JSON object per frame:
``n``, ``t_s`` from the trial's start on the loop clock, ``file``, ``found``, ``valid``,
``reason``, ``markers`` as ``[index, x_px, y_px, angle_rad, radius_px]``).
"""

from __future__ import annotations

import json
import logging
import math
import queue
import shutil
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.server.resources import make_private_dir
from core.estimation import MarkerObservation, StateEstimate

__all__ = ["FrameStore", "FrameRecord", "read_index", "overlay_jpeg", "FRAMES_SUBDIR"]

log = logging.getLogger("softarm.frames")

FRAMES_SUBDIR = "frames"
INDEX_NAME = "index.jsonl"
_STOP = object()


@dataclass
class FrameRecord:
    """One stored frame as the index describes it."""

    n: int
    t_s: float
    file: str
    found: int
    valid: bool
    reason: str | None
    markers: list[list[float]] = field(default_factory=list)

    def estimate(self) -> StateEstimate:
        """The detections as a StateEstimate (for draw_overlay; no angles of the shape)."""
        obs = tuple(MarkerObservation(x_px=m[1], y_px=m[2], angle_rad=m[3], radius_px=m[4],
                                      index=int(m[0])) for m in self.markers)
        return StateEstimate(self.valid, self.reason, self.found, self.t_s, None, None, obs)


def _finite(v: float) -> float | None:
    return round(float(v), 3) if math.isfinite(v) else None


def _record(n: int, t_s: float, estimate: StateEstimate) -> dict[str, Any]:
    return {
        "n": n, "t_s": round(float(t_s), 4), "file": f"{n:06d}.jpg",
        "found": int(estimate.found), "valid": bool(estimate.valid), "reason": estimate.reason,
        "markers": [[m.index, _finite(m.x_px), _finite(m.y_px), _finite(m.angle_rad),
                     _finite(m.radius_px)] for m in estimate.markers],
    }


def read_index(directory: Path) -> list[FrameRecord]:
    """The frames of one trial, in time order; [] when none were recorded. A torn last line
    (the server stopped mid-write) is skipped."""
    path = Path(directory) / INDEX_NAME
    if not path.is_file():
        return []
    out: list[FrameRecord] = []
    for line in path.read_text().splitlines():
        try:
            d = json.loads(line)
        except json.JSONDecodeError:
            continue
        if "n" not in d:
            continue  # a note line ({"truncated": ...})
        nan = float("nan")
        markers = [[m[0], *(nan if v is None else v for v in m[1:])] for m in d["markers"]]
        out.append(FrameRecord(d["n"], d["t_s"], d["file"], d["found"], d["valid"],
                               d["reason"], markers))
    return out


def overlay_jpeg(directory: Path, record: FrameRecord, quality: int = 85) -> bytes:
    """The stored frame with its detections drawn (core.vision.overlay), as JPEG bytes."""
    import cv2

    from core.vision.overlay import draw_overlay

    image = cv2.imread(str(Path(directory) / record.file), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"frame {record.file} is missing")
    ok, buf = cv2.imencode(".jpg", draw_overlay(image, record.estimate()),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


class _TrialFrames:
    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.n = 0
        self.bytes = 0
        self.full = False
        self.index = None


class FrameStore:
    """Records the frames of running trials. ``every``: one frame in ``every`` loop periods
    that brought a new frame; ``max_bytes``: per trial; ``queue_len``: frames in flight."""

    def __init__(self, data_dir: Path, *, every: int = 1, max_bytes: int = 64 << 20,
                 quality: int = 80, queue_len: int = 8) -> None:
        if every < 1:
            raise ValueError("every must be >= 1")
        self.root = Path(data_dir) / FRAMES_SUBDIR
        self.every = every
        self.max_bytes = max_bytes
        self.quality = quality
        self._q: queue.Queue = queue.Queue(maxsize=queue_len)
        self._thread = threading.Thread(target=self._run, name="softarm-frames", daemon=True)
        self._noted: set[int] = set()  # loop thread: trials whose frames_dir is noted
        self._last_frame: Any = None
        self._periods = 0
        self._runner: Any = None
        self._recorder: Any = None
        self.dropped = 0
        self.written = 0
        self.errors = 0

    # -- wiring --------------------------------------------------------------------------------
    def relative_dir(self, trial_id: int) -> str:
        """The trial's directory relative to the data directory (what Trial.frames_dir keeps)."""
        return f"{FRAMES_SUBDIR}/trial_{trial_id}"

    def directory(self, trial_id: int) -> Path:
        return self.root / f"trial_{trial_id}"

    def attach(self, runner: Any, recorder: Any = None) -> None:
        """Listen to ``runner``'s periods and trial ends; ``recorder``
        (app.server.records.recorder) notes
        the trial's frames_dir once its first frame was taken."""
        self._runner = runner
        self._recorder = recorder
        runner.period_listeners.append(self._on_period)
        runner.trial_end_listeners.append(self._on_end)

    def start(self) -> None:
        make_private_dir(self.root)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        if not self._thread.is_alive():
            return
        self._q.put(_STOP)
        self._thread.join(timeout_s)

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until every frame handed over so far is on disk (tests, export)."""
        if not self._thread.is_alive():
            return True
        done = threading.Event()
        self._q.put(("barrier", done), timeout=timeout_s)
        return done.wait(timeout_s)

    def delete(self, trial_id: int) -> None:
        shutil.rmtree(self.directory(trial_id), ignore_errors=True)

    # -- loop thread (never blocks) ------------------------------------------------------------
    def _on_period(self, snap: dict) -> None:
        trial = snap.get("trial")
        view = self._runner.latest_view if self._runner is not None else None
        if trial is None or view is None:
            return
        frame, estimate = view
        if frame is self._last_frame:
            return  # no new frame this period
        last = getattr(self._last_frame, "index", None)
        self._last_frame = frame
        if last is not None and self._periods and frame.index > last + 1:
            # Frames the loop's view replaced before this process read them (a web process
            # that waited for a CPU): not written, so counted as the full queue's are.
            self.dropped += (frame.index - last - 1) // self.every
        self._periods += 1
        if (self._periods - 1) % self.every:
            return
        try:
            self._q.put_nowait(("frame", int(trial["id"]), float(trial["elapsed_s"]),
                                frame.image, estimate))
        except queue.Full:
            self.dropped += 1
            return
        if self._recorder is not None and trial["id"] not in self._noted:
            self._noted.add(trial["id"])
            self._recorder.end_trial(trial["id"], {"frames_dir": self.relative_dir(trial["id"])})

    def _on_end(self, trial_id: int, _status: str) -> None:
        self._periods = 0
        self._noted.discard(trial_id)
        try:
            self._q.put_nowait(("end", trial_id))
        except queue.Full:
            pass  # the writer closes the index when the next trial starts anyway

    # -- writer thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        open_trials: dict[int, _TrialFrames] = {}
        while True:
            item = self._q.get()
            if item is _STOP:
                break
            try:
                if item[0] == "frame":
                    self._write(open_trials, *item[1:])
                elif item[0] == "end":
                    t = open_trials.pop(item[1], None)
                    if t is not None and t.index is not None:
                        t.index.close()
                elif item[0] == "barrier":
                    for t in open_trials.values():
                        if t.index is not None:
                            t.index.flush()
                    item[1].set()
            except Exception:  # noqa: BLE001 - the writer must outlive one bad frame
                self.errors += 1
                log.exception("frame writer failed")
        for t in open_trials.values():
            if t.index is not None:
                t.index.close()

    def _write(self, open_trials: dict[int, _TrialFrames], trial_id: int, t_s: float,
               image: np.ndarray, estimate: StateEstimate) -> None:
        import cv2

        t = open_trials.get(trial_id)
        if t is None:
            for other in open_trials.values():  # a trial whose end was lost
                if other.index is not None:
                    other.index.close()
            open_trials.clear()
            t = open_trials[trial_id] = _TrialFrames(self.directory(trial_id))
            make_private_dir(t.directory)
            t.index = (t.directory / INDEX_NAME).open("a", encoding="utf-8")
        if t.full:
            return
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        data = buf.tobytes()
        if t.bytes + len(data) > self.max_bytes:
            t.full = True
            t.index.write(json.dumps({"truncated": f"frames beyond {self.max_bytes} bytes "
                                      f"were not recorded", "t_s": round(t_s, 4)}) + "\n")
            t.index.flush()
            return
        rec = _record(t.n, t_s, estimate)
        (t.directory / rec["file"]).write_bytes(data)
        t.index.write(json.dumps(rec, allow_nan=False) + "\n")
        t.n += 1
        t.bytes += len(data)
        self.written += 1
