"""One trial as an MCAP file that Foxglove opens with its well-known schemas (foxglove-sdk).

Channels (every message stamped at the trial's start plus its loop time ``t_s``):
- ``/camera/image``        foxglove.CompressedImage (JPEG, the raw recorded frame);
- ``/camera/detections``   foxglove.ImageAnnotations (a circle per detected marker, its number),
  so the estimate is drawn over the image in Foxglove's Image panel;
- ``/arm/scene``           foxglove.SceneUpdate: entity ``rod`` (the estimated backbone) and
  entity ``target`` (the target's shape, a ghost), in frame ``world`` (the viser scene's axes);
- ``/signals``             JSON (with its JSON schema): ‖e_θ‖, command and measured pressure per
  muscle (kPa, N entries in channel order; measured null without a reading), the QP's gain
  (null for records made before migration 0003 or when unsolved), its realizability residual,
  markers found, θ at each marker and the target's θ (that instant's: a tracking trial's target
  moves, and so does the scene's ``target`` entity), and a named controller's own record of
  the period (``controller``, null when not asked). A Plot panel reads them as
  ``/signals.error_norm``, ``/signals.command_kpa[3]``, ``/signals.theta_rad[3]``...
The trial's record (target, controller settings, rig, tags, note) is written as MCAP metadata
``trial`` and as a JSON attachment ``trial.json``.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from app.server.records.db import vector_of
from app.server.records.frames import FrameRecord
from app.server.viz import to_world
from core.estimation import grid_from_markers
from core.kinematics import Grid, centreline

__all__ = ["TrialExport", "write_trial_mcap", "TOPICS", "SIGNALS_SCHEMA", "ByteSink",
           "stream_options", "stream_trial_mcap"]

TOPICS = ("/camera/image", "/camera/detections", "/arm/scene", "/signals")

_NUM = {"type": ["number", "null"]}
_NUMS = {"type": "array", "items": _NUM}
SIGNALS_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "softarm.Signals",
    "properties": {
        "k": {"type": "integer"}, "t_s": {"type": "number"},
        "error_norm": _NUM, "residual": _NUM, "markers_found": {"type": "integer"},
        "command_kpa": _NUMS, "measured_kpa": _NUMS, "gain": _NUMS,
        "theta_rad": _NUMS, "target_theta_rad": _NUMS,
        # A named controller's own record of the period (issue 37), null when not asked.
        "controller": {"type": ["object", "null"]},
    },
}


@dataclass
class TrialExport:
    """What one export needs, read by the route from the database and the frame store."""

    trial: dict[str, Any]               # the trial as the API shows it (target, controller...)
    started_at: datetime
    samples: Sequence[Any]              # app.server.records.db.Sample rows (Pa inside)
    grid: Grid                          # the model's grid (marker positions along the rod)
    frames: list[FrameRecord] = field(default_factory=list)
    frames_dir: Path | None = None


# Streaming (issue 36: 25.7 s for a 2-s trial at load 48, all of it before the first byte).
STREAM_CHUNK = 256 << 10  # a chunk's uncompressed size: bytes reach the client as it goes


def stream_options():
    """The MCAP writer's options for a stream: no seeking (each chunk is written once, whole),
    chunks of STREAM_CHUNK, and zstd on one thread at its fastest level. The writer's default
    compressed on as many threads as the box has CPUs, which on a loaded 2-core box only
    queued more runnable threads (bench/README.md, issue 36); the camera's JPEGs barely
    compress anyway."""
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    return MCAPWriteOptions(disable_seeking=True, chunk_size=STREAM_CHUNK,
                            compression=MCAPCompression.Zstd, compression_level=1,
                            compression_threads=0)


class ByteSink:
    """A write-only binary file that hands each write to ``emit``: the MCAP writer with
    ``stream_options`` never seeks (it asks for its position at most)."""

    def __init__(self, emit) -> None:
        self._emit = emit
        self._pos = 0

    def write(self, b) -> int:
        data = bytes(b)
        if data:
            self._emit(data)
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = 0) -> int:
        target = {0: offset, 1: self._pos + offset}.get(whence)
        if target != self._pos:
            raise OSError("a streamed MCAP cannot seek")
        return self._pos

    def flush(self) -> None:
        pass

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False


def stream_trial_mcap(data: TrialExport, chunk_bytes: int = STREAM_CHUNK):
    """The trial's MCAP as an iterator of byte strings, written by a thread of its own as they
    are taken (at most a few chunks ahead), so the first bytes leave before the last frame is
    read and a large trial never sits in memory whole. Closing the iterator early (the
    client went away) stops the writer at its next write."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=8)
    stop = threading.Event()
    done = object()
    pending = bytearray()

    def emit(b: bytes) -> None:
        pending.extend(b)
        if len(pending) >= chunk_bytes:
            put(bytes(pending))
            pending.clear()

    def put(item) -> None:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.5)
                return
            except queue.Full:
                continue
        raise _Cancelled

    def run() -> None:
        try:
            write_trial_mcap(ByteSink(emit), data, stream_options())
            if pending:
                put(bytes(pending))
            put(done)
        except _Cancelled:
            pass
        except BaseException as exc:  # noqa: BLE001 - handed to the reader, which raises it
            with contextlib.suppress(_Cancelled):
                put(exc)

    worker = threading.Thread(target=run, name="softarm-mcap-export", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()


class _Cancelled(Exception):
    pass


def _record(text: str | None) -> dict[str, Any] | None:
    return json.loads(text) if text else None


def _ns(t0_ns: int, t_s: float) -> int:
    return t0_ns + int(round(t_s * 1e9))


def _stamp(t_ns: int):
    from foxglove.messages import Timestamp

    return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def _line(points_world: np.ndarray, rgba: tuple[float, float, float, float], thickness: float):
    from foxglove.messages import Color, LinePrimitive, LinePrimitiveLineType, Point3

    return LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=thickness,
                         scale_invariant=False,
                         points=[Point3(x=float(x), y=float(y), z=float(z))
                                 for x, y, z in points_world],
                         color=Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))


def _shape_world(grid: Grid, theta_markers: Iterable[float]) -> np.ndarray:
    theta_grid = grid_from_markers(grid, np.asarray(list(theta_markers), dtype=float))
    return to_world(centreline(grid, theta_grid))


def write_trial_mcap(dest: Path | BinaryIO, data: TrialExport,
                     writer_options: Any = None) -> dict[str, int]:
    """Write the trial to ``dest`` (a path that does not exist yet, or a binary file: seekable,
    or any with ``writer_options`` that disable seeking, as ``stream_options`` does).
    Returns the number of messages written per topic."""
    import foxglove
    from foxglove.channels import (
        CompressedImageChannel,
        ImageAnnotationsChannel,
        SceneUpdateChannel,
    )
    from foxglove.messages import (
        CircleAnnotation,
        Color,
        CompressedImage,
        ImageAnnotations,
        Point2,
        SceneEntity,
        SceneUpdate,
        TextAnnotation,
    )

    t0 = data.started_at if data.started_at.utcoffset() is not None \
        else data.started_at.replace(tzinfo=UTC)
    t0_ns = int(t0.timestamp()) * 1_000_000_000 + t0.microsecond * 1000
    target = (data.trial.get("target") or {}).get("theta_markers_rad")
    target_world = _shape_world(data.grid, target) if target else None
    counts = dict.fromkeys(TOPICS, 0)

    ctx = foxglove.Context()  # one per export: nothing shared with other requests
    with foxglove.open_mcap(dest, context=ctx, writer_options=writer_options) as writer:
        image_ch = CompressedImageChannel("/camera/image", context=ctx)
        det_ch = ImageAnnotationsChannel("/camera/detections", context=ctx)
        scene_ch = SceneUpdateChannel("/arm/scene", context=ctx)
        signals_ch = foxglove.Channel("/signals", schema=SIGNALS_SCHEMA, context=ctx)

        trial_meta = {k: v if isinstance(v, str) else json.dumps(v)
                      for k, v in data.trial.items() if v is not None}
        writer.write_metadata("trial", trial_meta)
        writer.attach(log_time=t0_ns, create_time=t0_ns, name="trial.json",
                      media_type="application/json",
                      data=json.dumps(data.trial, default=str).encode())

        for s in data.samples:
            t_ns = _ns(t0_ns, s.t_s)
            theta = json.loads(s.theta_markers_json) if s.theta_markers_json else None
            moving = getattr(s, "target_theta_markers_json", None)
            here = json.loads(moving) if moving else target
            here_world = _shape_world(data.grid, here) if moving else target_world
            signals_ch.log({
                "k": s.k, "t_s": s.t_s, "error_norm": s.error_norm, "residual": s.residual,
                "markers_found": s.markers_found,
                "command_kpa": vector_of(s.command_pa_json, 1e-3, 4),
                "measured_kpa": vector_of(s.measured_pa_json, 1e-3, 4),
                "gain": vector_of(s.gain_json),
                "theta_rad": theta, "target_theta_rad": here,
                "controller": _record(getattr(s, "controller_json", None)),
            }, log_time=t_ns)
            counts["/signals"] += 1
            entities = []
            stamp = _stamp(t_ns)
            if theta is not None:
                entities.append(SceneEntity(timestamp=stamp, frame_id="world", id="rod",
                                            lines=[_line(_shape_world(data.grid, theta),
                                                         (0.9, 0.9, 0.9, 1.0), 0.012)]))
            if here_world is not None:
                entities.append(SceneEntity(timestamp=stamp, frame_id="world", id="target",
                                            lines=[_line(here_world, (0.3, 0.8, 0.45, 0.6),
                                                         0.006)]))
            if entities:
                scene_ch.log(SceneUpdate(entities=entities), log_time=t_ns)
                counts["/arm/scene"] += 1

        red = Color(r=1.0, g=0.2, b=0.2, a=1.0)
        white = Color(r=1.0, g=1.0, b=1.0, a=1.0)
        for f in data.frames:
            if data.frames_dir is None:
                break
            path = data.frames_dir / f.file
            if not path.is_file():
                continue
            t_ns = _ns(t0_ns, f.t_s)
            stamp = _stamp(t_ns)
            image_ch.log(CompressedImage(timestamp=stamp, frame_id="camera",
                                         data=path.read_bytes(), format="jpeg"), log_time=t_ns)
            counts["/camera/image"] += 1
            circles, texts = [], []
            for index, x, y, _angle, r in f.markers:
                if not (np.isfinite(x) and np.isfinite(y)):
                    continue
                d = 2.0 * max(r if np.isfinite(r) else 0.0, 4.0)
                circles.append(CircleAnnotation(timestamp=stamp, position=Point2(x=x, y=y),
                                                diameter=d, thickness=2.0, outline_color=red))
                if index >= 0:
                    texts.append(TextAnnotation(timestamp=stamp,
                                                position=Point2(x=x + d, y=y),
                                                text=str(int(index) + 1), font_size=14.0,
                                                text_color=white))
            status = f"{f.found} markers" + ("" if f.valid else f": {f.reason}")
            texts.append(TextAnnotation(timestamp=stamp, position=Point2(x=10.0, y=24.0),
                                        text=status, font_size=18.0, text_color=white))
            det_ch.log(ImageAnnotations(circles=circles, texts=texts), log_time=t_ns)
            counts["/camera/detections"] += 1
    return counts
