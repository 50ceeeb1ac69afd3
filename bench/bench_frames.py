"""Trial frames and exports (issue 14): JPEG cost and size of one sim camera frame (what
app/server/records/frames.py writes per recorded period), and the MCAP export of a recorded trial.

    .venv/bin/python bench/bench_frames.py [--frames 60]

The encode runs in the frame writer's thread, not the loop's; cv2 releases the GIL while it
encodes, so on a free core it costs the loop nothing, and on a saturated box it competes.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args()
    from app.server.records.export_mcap import TrialExport, write_trial_mcap
    from app.server.records.frames import FrameStore, read_index
    from core.devices.base import Frame
    from core.params import load_rig
    from core.statics import StaticsSolver
    from core.vision.estimator import MarkerEstimator
    from core.vision.render import Renderer

    rig = load_rig(None)
    shape = StaticsSolver(rig).solve((10e3, 0.0))
    image, _ = Renderer(rig).render(shape.theta)
    est = MarkerEstimator(rig).estimate(Frame(image, 0.0, 0))
    times, sizes = [], []
    for _ in range(args.frames):
        t0 = time.perf_counter()
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
        times.append(time.perf_counter() - t0)
        sizes.append(len(buf))
    med = statistics.median(times) * 1e3
    kb = statistics.mean(sizes) / 1024
    print(f"frame {image.shape[1]}x{image.shape[0]}: JPEG q80 median {med:.2f} ms, "
          f"p90 {np.percentile(times, 90) * 1e3:.2f} ms, {kb:.1f} KiB; "
          f"64 MiB per trial holds {int(64 * 1024 / kb)} frames "
          f"({64 * 1024 / kb / 30:.0f} s at 30 Hz)")

    class Runner:
        latest_view = None
        period_listeners: list = []
        trial_end_listeners: list = []

    with tempfile.TemporaryDirectory() as tmp:
        store = FrameStore(Path(tmp), queue_len=1024)
        runner = Runner()
        store.attach(runner)
        store.start()
        for k in range(args.frames):
            runner.latest_view = (Frame(image, k / 30, k), est)
            for fn in runner.period_listeners:
                fn({"trial": {"id": 1, "elapsed_s": k / 30}})
        store.flush(60)
        store.stop()
        frames = read_index(store.directory(1))

        class S:
            pass

        samples = []
        for k in range(args.frames):
            s = S()
            s.k, s.t_s, s.error_norm, s.residual, s.markers_found = k + 1, k / 30, 0.1, 0.01, 10
            s.command1_pa = s.command2_pa = s.measured1_pa = s.measured2_pa = 5e3
            s.theta_markers_json = "[" + ",".join(f"{v:.6f}" for v in shape.theta_markers_rad) + "]"
            samples.append(s)
        data = TrialExport(trial={"id": 1, "target": {"theta_markers_rad":
                                                      list(shape.theta_markers_rad)}},
                           started_at=datetime.now(UTC), samples=samples,
                           grid=StaticsSolver(rig).model.grid, frames=frames,
                           frames_dir=store.directory(1))
        write_trial_mcap(Path(tmp) / "warm.mcap", data)  # imports and first-call costs
        out = Path(tmp) / "t.mcap"
        t0 = time.perf_counter()
        write_trial_mcap(out, data)
        dt = time.perf_counter() - t0
        print(f"MCAP of {args.frames} samples + {len(frames)} frames (second export): "
              f"{dt * 1e3:.0f} ms ({dt / args.frames * 1e3:.2f} ms per period), "
              f"{out.stat().st_size / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
