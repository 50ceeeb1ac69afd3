"""The live loop in Foxglove (issue 39): an optional Foxglove WebSocket server (foxglove-sdk)
publishing every period on the channels and schemas of the trial export
(app/server/records/export_mcap.py): ``/signals`` (its JSON schema, one message per loop
period), ``/arm/scene`` (entities ``rod`` and ``target`` in frame ``world``), ``/camera/image``
(the newest frame as JPEG) with ``/camera/detections`` (the estimate's markers over it).

Off by default (``Settings.foxglove_port`` None); ``softarm serve --foxglove-port 8765`` or
``SOFTARM_FOXGLOVE_PORT`` starts it (0 picks a free port; the port is printed at start). It
listens on ``foxglove_host``, the loopback address unless the operator names another: the
Foxglove WebSocket protocol has no authentication, so, like viser, it is display only and not
reachable from another machine unless asked for.

Live, ``/signals.k`` counts the periods this server has published (consecutive: a client that
sees a gap lost messages) and ``t_s`` is the loop's time; the trial export's ``k`` is the
trial's period. Nothing here runs on the loop's thread: the hub's snapshot is handed over
(a bounded queue, the oldest dropped and counted if the sender ever falls that far behind) and
a sender thread of its own logs it; the camera is encoded only while a client subscribes to
it, at most ``camera_hz`` times a second.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from app.server.records.export_mcap import SIGNALS_SCHEMA, TOPICS
from app.server.viz import to_world
from core.estimation import grid_from_markers
from core.kinematics import centreline

__all__ = ["FoxgloveLive"]

log = logging.getLogger("softarm.foxglove")


class FoxgloveLive:
    """The Foxglove server of one lab; ``start`` hooks the telemetry hub, ``stop`` unhooks."""

    def __init__(self, lab: Any, host: str = "127.0.0.1", port: int = 8765,
                 camera_hz: float = 10.0, queue_max: int = 1024) -> None:
        self.lab = lab
        self.host, self.requested_port = host, port
        self.camera_period_s = 1.0 / camera_hz if camera_hz > 0 else None
        self._queue: deque[dict[str, Any]] = deque()
        self._queue_max = queue_max
        self._cond = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._hooked: Any = None
        self.server: Any = None
        self.published = 0     # /signals messages logged (the next one's k)
        self.dropped = 0       # snapshots dropped here (the sender that far behind)
        self._last_view: Any = None
        self._last_camera = 0.0
        self._target_key: Any = None
        self._target_world: np.ndarray | None = None

    @property
    def port(self) -> int:
        return int(self.server.port) if self.server is not None else self.requested_port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self) -> FoxgloveLive:
        import foxglove
        from foxglove.channels import (
            CompressedImageChannel,
            ImageAnnotationsChannel,
            SceneUpdateChannel,
        )

        self.ctx = foxglove.Context()  # its own: nothing shared with the MCAP exports
        name = f"softarm {getattr(self.lab, 'rig_name', '')}".strip()
        self.server = foxglove.start_server(name=name, host=self.host,
                                            port=self.requested_port, context=self.ctx)
        self.signals = foxglove.Channel("/signals", schema=SIGNALS_SCHEMA, context=self.ctx)
        self.scene = SceneUpdateChannel("/arm/scene", context=self.ctx)
        self.image = CompressedImageChannel("/camera/image", context=self.ctx)
        self.detections = ImageAnnotationsChannel("/camera/detections", context=self.ctx)
        self.topics = tuple(c.topic() for c in (self.image, self.detections, self.scene,
                                                  self.signals))
        if set(self.topics) != set(TOPICS):  # the export's channels, by name
            raise RuntimeError(f"foxglove: live topics {self.topics} are not {TOPICS}")
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()
        hub = self.lab.hub
        original = hub.publish_snapshot

        def publish_snapshot(snapshot: dict[str, Any]) -> None:
            original(snapshot)
            self.offer(snapshot)

        self._hooked = (hub, original)
        hub.publish_snapshot = publish_snapshot
        return self

    def stop(self) -> None:
        if self._hooked is not None:
            hub, original = self._hooked
            hub.publish_snapshot = original
            self._hooked = None
        with self._cond:
            self._stop = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    # -- the hub's thread: hand over, never wait ------------------------------------------------
    def offer(self, snapshot: dict[str, Any]) -> None:
        with self._cond:
            if len(self._queue) >= self._queue_max:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(snapshot)
            self._cond.notify()

    # -- the sender thread --------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._stop:
                    self._cond.wait(0.5)
                if self._stop:
                    return
                batch = list(self._queue)
                self._queue.clear()
            for snap in batch:
                try:
                    self._publish(snap)
                except Exception:  # noqa: BLE001 - one bad snapshot must not end the stream
                    log.exception("foxglove: a snapshot could not be published")

    def _publish(self, s: dict[str, Any]) -> None:
        now = time.time_ns()
        k = self.published
        self.signals.log({
            "k": k, "t_s": s.get("t"), "error_norm": s.get("error_norm"),
            "residual": s.get("residual"), "markers_found": s.get("markers_found") or 0,
            "command_kpa": s.get("command_kpa"), "measured_kpa": s.get("measured_kpa"),
            "gain": s.get("gain"), "theta_rad": s.get("theta_markers_rad"),
            "target_theta_rad": s.get("target_markers_rad"),
            # A named controller's own record of the period (issue 37), as in the export.
            "controller": (s.get("trial") or {}).get("controller"),
        }, log_time=now)
        self.published = k + 1
        if self.scene.has_sinks():
            self._scene(s, now)
        if self.image.has_sinks() or self.detections.has_sinks():
            self._camera(now)

    def _scene(self, s: dict[str, Any], now: int) -> None:
        from foxglove.messages import SceneEntity, SceneUpdate

        stamp = _stamp(now)
        entities = []
        if s.get("points_m"):
            rod = to_world(np.asarray(s["points_m"], dtype=float))
            entities.append(SceneEntity(timestamp=stamp, frame_id="world", id="rod",
                                        lines=[_line(rod, (0.9, 0.9, 0.9, 1.0), 0.012)]))
        target = s.get("target_markers_rad")
        if target:
            key = tuple(target)
            if key != self._target_key:
                grid = self.lab.statics.model.grid
                theta = grid_from_markers(grid, np.asarray(target, dtype=float))
                self._target_key, self._target_world = key, to_world(centreline(grid, theta))
            entities.append(SceneEntity(timestamp=stamp, frame_id="world", id="target",
                                        lines=[_line(self._target_world, (0.3, 0.8, 0.45, 0.6),
                                                     0.006)]))
        if entities:
            self.scene.log(SceneUpdate(entities=entities), log_time=now)

    def _camera(self, now: int) -> None:
        if self.camera_period_s is None:
            return
        mono = time.monotonic()
        if mono - self._last_camera < self.camera_period_s:
            return
        runner = self.lab.runner
        view = getattr(runner, "latest_view", None) if runner is not None else None
        if view is None or view is self._last_view:
            return
        self._last_view, self._last_camera = view, mono
        import cv2
        from foxglove.messages import (
            CircleAnnotation,
            Color,
            CompressedImage,
            ImageAnnotations,
            Point2,
            TextAnnotation,
        )

        frame, estimate = view
        ok, buf = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, 75])
        if not ok:
            return
        stamp = _stamp(now)
        self.image.log(CompressedImage(timestamp=stamp, frame_id="camera", data=buf.tobytes(),
                                       format="jpeg"), log_time=now)
        red, white = Color(r=1.0, g=0.2, b=0.2, a=1.0), Color(r=1.0, g=1.0, b=1.0, a=1.0)
        circles, texts = [], []
        for m in getattr(estimate, "markers", None) or []:
            if not (np.isfinite(m.x_px) and np.isfinite(m.y_px)):
                continue
            d = 2.0 * max(m.radius_px if np.isfinite(m.radius_px) else 0.0, 4.0)
            circles.append(CircleAnnotation(timestamp=stamp, position=Point2(x=m.x_px, y=m.y_px),
                                            diameter=d, thickness=2.0, outline_color=red))
            if m.index >= 0:
                texts.append(TextAnnotation(timestamp=stamp,
                                            position=Point2(x=m.x_px + d, y=m.y_px),
                                            text=str(int(m.index) + 1), font_size=14.0,
                                            text_color=white))
        if estimate is not None:
            status = f"{estimate.found} markers" + ("" if estimate.valid
                                                     else f": {estimate.reason}")
            texts.append(TextAnnotation(timestamp=stamp, position=Point2(x=10.0, y=24.0),
                                        text=status, font_size=18.0, text_color=white))
        self.detections.log(ImageAnnotations(circles=circles, texts=texts), log_time=now)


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
