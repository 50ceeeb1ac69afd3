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
A 3D trial (issue 38: its samples carry their markers' frames, app/server/records/three_d.py)
has two channels more (``TOPICS_3D``), and its scene's ``rod`` is the line from the clamp through
the markers' triangulated centres, its ``target`` the target's grid frames integrated (when its
record has them; no ghost otherwise), not the planar shape of its bend angles:
- ``/arm/markers``         foxglove.PosesInFrame in frame ``world``: each marker's centre and
  frame (a marker without a centre or a frame is left out);
- ``/signals3d``           JSON (schema ``softarm.Markers3D``): the markers' rotation vectors
  (``rotvec_rad``, core/rod3d.py's world frame: z down, the clamp at the origin), centres
  (``points_m``), ``confidence``, and the target's rotation vectors (``target_rotvec_rad``).
A planar trial's file is as before.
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
from app.server.records.three_d import frames_of, is_three_d
from app.server.viz import CLAMP_HEIGHT_M, to_world
from core.estimation import grid_from_markers
from core.kinematics import Grid, centreline

__all__ = ["TrialExport", "write_trial_mcap", "TOPICS", "TOPICS_3D", "SIGNALS_SCHEMA",
           "MARKERS3D_SCHEMA", "ByteSink", "stream_options", "stream_trial_mcap",
           "rod3d_to_world"]

TOPICS = ("/camera/image", "/camera/detections", "/arm/scene", "/signals")
TOPICS_3D = ("/arm/markers", "/signals3d")  # a 3D trial's, besides TOPICS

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


_VEC3S = {"type": ["array", "null"], "items": {"type": ["array", "null"], "items": _NUM}}
MARKERS3D_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "softarm.Markers3D",
    "properties": {
        "k": {"type": "integer"}, "t_s": {"type": "number"},
        "rotvec_rad": _VEC3S, "points_m": _VEC3S,
        "confidence": {"type": ["array", "null"], "items": _NUM},
        "target_rotvec_rad": _VEC3S,
    },
}

# core/rod3d.py's world frame (x, y toward muscle 1, z down; the clamp at the origin) to the
# scene's ``world`` (viser's: the planar rod frame's y is x, up is z, the clamp at
# CLAMP_HEIGHT_M): x_w = y, y_w = x, z_w = H - z. A proper rotation (det +1) and a shift.
_ROD3D_TO_WORLD = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def rod3d_to_world(points: np.ndarray) -> np.ndarray:
    """(k, 3) points of core/rod3d.py's world frame in the scene's ``world`` frame."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    return p @ _ROD3D_TO_WORLD.T + np.array([0.0, 0.0, CLAMP_HEIGHT_M])


def _quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """A rotation matrix's unit quaternion (x, y, z, w), Shepperd's method (stable at every
    angle, pi included)."""
    tr = float(np.trace(r))
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4)
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = s / 4
        v[j] = (r[j, i] + r[i, j]) / s
        v[k] = (r[k, i] + r[i, k]) / s
        q = (v[0], v[1], v[2], (r[k, j] - r[j, k]) / s)
    return tuple(float(c) for c in q)  # type: ignore[return-value]


def _loads(text: str | None) -> Any:
    return json.loads(text) if text else None


def _points_array(values: list | None) -> np.ndarray | None:
    if not values:
        return None
    return np.array([[np.nan] * 3 if v is None else [np.nan if c is None else c for c in v]
                     for v in values], dtype=float).reshape(-1, 3)


def _rod_3d_world(points: np.ndarray | None) -> np.ndarray | None:
    """The estimated rod of a 3D sample in the scene: the clamp, then the centres found."""
    if points is None:
        return None
    found = points[np.all(np.isfinite(points), axis=1)]
    if not len(found):
        return None
    return rod3d_to_world(np.vstack([np.zeros((1, 3)), found]))


def _target_3d_world(grid: Grid, target: dict[str, Any]) -> np.ndarray | None:
    """A 3D target's backbone in the scene, from its grid frames (core.rod3d's centreline:
    each segment ds along its tangent); None without them."""
    frames = frames_of(target.get("rotvec_grid_rad"))
    if frames is None or not len(frames) or not np.all(np.isfinite(frames)):
        return None
    steps = grid.ds * frames[:, :, 2]
    return rod3d_to_world(np.vstack([np.zeros((1, 3)), np.cumsum(steps, axis=0)]))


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
    record = data.trial.get("target") or {}
    target = record.get("theta_markers_rad")
    three_d = is_three_d(data.samples, record)
    if three_d:  # its bend angles are no planar shape: the target's frames draw it, if any
        target_world = _target_3d_world(data.grid, record)
    else:
        target_world = _shape_world(data.grid, target) if target else None
    target_rotvec = record.get("rotvec_markers_rad") if three_d else None
    counts = dict.fromkeys(TOPICS + (TOPICS_3D if three_d else ()), 0)

    ctx = foxglove.Context()  # one per export: nothing shared with other requests
    with foxglove.open_mcap(dest, context=ctx, writer_options=writer_options) as writer:
        image_ch = CompressedImageChannel("/camera/image", context=ctx)
        det_ch = ImageAnnotationsChannel("/camera/detections", context=ctx)
        scene_ch = SceneUpdateChannel("/arm/scene", context=ctx)
        signals_ch = foxglove.Channel("/signals", schema=SIGNALS_SCHEMA, context=ctx)
        if three_d:
            from foxglove.channels import PosesInFrameChannel

            poses_ch = PosesInFrameChannel("/arm/markers", context=ctx)
            markers_ch = foxglove.Channel("/signals3d", schema=MARKERS3D_SCHEMA, context=ctx)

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
            here_world = _shape_world(data.grid, here) if moving and not three_d \
                else target_world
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
            rod_world = None
            if three_d:
                rod_world = _write_markers_3d(s, t_ns, stamp, target_rotvec, poses_ch,
                                              markers_ch, counts)
            elif theta is not None:
                rod_world = _shape_world(data.grid, theta)
            if rod_world is not None:
                entities.append(SceneEntity(timestamp=stamp, frame_id="world", id="rod",
                                            lines=[_line(rod_world, (0.9, 0.9, 0.9, 1.0),
                                                         0.012)]))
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


def _write_markers_3d(s: Any, t_ns: int, stamp: Any, target_rotvec: list | None,
                      poses_ch: Any, markers_ch: Any, counts: dict[str, int]
                      ) -> np.ndarray | None:
    """A 3D sample's ``/signals3d`` message and its markers' poses; returns its rod in the
    scene (None without centres)."""
    from foxglove.messages import Pose, PosesInFrame, Quaternion, Vector3

    rotvec = _loads(getattr(s, "rotvec_markers_json", None))
    points = _loads(getattr(s, "points_markers_json", None))
    markers_ch.log({"k": s.k, "t_s": s.t_s, "rotvec_rad": rotvec, "points_m": points,
                    "confidence": _loads(getattr(s, "confidence_json", None)),
                    "target_rotvec_rad": target_rotvec}, log_time=t_ns)
    counts["/signals3d"] += 1
    pts = _points_array(points)
    frames = frames_of(rotvec)
    if pts is not None and frames is not None:
        poses = []
        world = rod3d_to_world(pts)
        for p, r in zip(world, frames, strict=False):
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(r))):
                continue
            qx, qy, qz, qw = _quaternion(_ROD3D_TO_WORLD @ r)
            poses.append(Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                              orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)))
        if poses:
            poses_ch.log(PosesInFrame(timestamp=stamp, frame_id="world", poses=poses),
                         log_time=t_ns)
            counts["/arm/markers"] += 1
    return _rod_3d_world(pts)
