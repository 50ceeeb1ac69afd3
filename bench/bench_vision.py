"""Vision benchmark (issue 4): per-frame time of the whole estimate and accuracy against the
renderer's ground truth.

    .venv/bin/python bench/bench_vision.py [--frames N] [--quick] [--cv-threads N] [--only 1280x720]

Timing: a smooth swinging motion rendered at 640x480, 1280x720 and 1920x1080 (same field of
view, so the marker radius scales with the width), each estimated with the full-frame search
and with ROI tracking, for the contour and the Hough detector; median and p99 of
MarkerEstimator.estimate, and (issue 22: the box is shared, so a wall-clock p99 measures the
neighbours) its p99 less the time the thread waited for a CPU (Linux schedstat run delay) and
the thread's CPU time per frame. ``--cv-threads`` sets OpenCV's threads (the server uses 1);
the last two columns count the loop thread only, so they are exact with 1. Accuracy:
1280x720, three noise levels, random shapes: fraction of
frames with all ten markers found, marker-angle error (median, p95), theta error at the markers,
centre error in px. Results go in bench/README.md, section Vision, with this command.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from core.devices.base import Frame  # noqa: E402
from core.kinematics import make_grid  # noqa: E402
from core.params import RigParams  # noqa: E402
from core.vision.estimator import MarkerEstimator  # noqa: E402
from core.vision.render import Renderer  # noqa: E402

RESOLUTIONS = ((640, 480), (1280, 720), (1920, 1080))
NOISE_LEVELS = (
    ("clean", {"pixel_noise": 0.0}),
    ("default", {"pixel_noise": 2.0}),
    ("hard", {"pixel_noise": 6.0, "blur_px": 1.0, "lighting_gradient": 0.3, "twist_rad": 0.4}),
)


def rig_for(width: int, height: int, method: str, track: bool, **camera) -> RigParams:
    base = RigParams()
    # Same field of view: the focal length scales with the width (930 px at 1280).
    cam = dataclasses.replace(base.camera, width_px=width, height_px=height,
                              focal_px=930.0 * width / 1280, **camera)
    vis = dataclasses.replace(base.vision, method=method, track_roi=track)
    return base.replace(camera=cam, vision=vis)


def swing(rig: RigParams, n: int) -> list[np.ndarray]:
    """A motion at camera rate: tip angle swinging between -2 and 2 rad over 4 s."""
    grid = make_grid(rig)
    u = grid.s_nodes / grid.length_m
    out = []
    for k in range(n):
        t = k / 30
        out.append(2.0 * math.sin(2 * math.pi * t / 4) * u**1.5 + 0.1 * math.sin(3 * t) * u)
    return out


def _run_delay_s() -> float:
    """This thread's time spent waiting on a run queue so far (s), NaN where not readable."""
    try:
        with open("/proc/thread-self/schedstat") as f:
            return int(f.read().split()[1]) * 1e-9
    except (OSError, IndexError, ValueError):
        return math.nan


def timing(frames: int, only: str | None = None, coarse: bool = True) -> list[tuple]:
    rows = []
    for w, h in RESOLUTIONS:
        if only is not None and f"{w}x{h}" != only:
            continue
        for method in ("contour", "hough"):
            for track in (False, True):
                rig = rig_for(w, h, method, track)
                r = Renderer(rig)
                images = [r.render(th)[0] for th in swing(rig, frames)]
                est = MarkerEstimator(rig) if coarse else MarkerEstimator(rig, coarse_search=False)
                est.estimate(Frame(images[0], 0.0, 0))  # warm-up
                ts, on_cpu, cpu, tracked, valid = [], [], [], 0, 0
                for k, img in enumerate(images):
                    d0, c0 = _run_delay_s(), time.thread_time()
                    t0 = time.perf_counter()
                    e = est.estimate(Frame(img, k / 30, k))
                    t1 = time.perf_counter()
                    ts.append(t1 - t0)
                    on_cpu.append(t1 - t0 - (_run_delay_s() - d0))
                    cpu.append(time.thread_time() - c0)
                    tracked += est.last_path == "tracked"
                    valid += e.valid
                ms = np.array(ts) * 1e3
                rows.append((f"{w}x{h}", method, "tracked" if track else "full",
                             np.median(ms), np.percentile(ms, 99),
                             np.percentile(np.array(on_cpu) * 1e3, 99),
                             np.median(cpu) * 1e3, np.percentile(np.array(cpu) * 1e3, 99),
                             tracked / frames, valid / frames,
                             0.5 * rig.camera.marker_diameter_m * rig.camera.focal_px
                             / rig.camera.distance_m))
                print("| {} | {} | {} | {:.2f} | {:.2f} | {:.2f} | {:.2f} | {:.2f} | {:.0%} | "
                      "{:.1%} | {:.1f} |".format(*rows[-1]), flush=True)
    return rows


def accuracy(frames: int, method: str) -> None:
    rng = np.random.default_rng(0)
    for name, cam in NOISE_LEVELS:
        rig = rig_for(1280, 720, method, False, **cam, seed=1)
        grid = make_grid(rig)
        u = grid.s_nodes / grid.length_m
        r = Renderer(rig)
        est = MarkerEstimator(rig)
        all_found, ang, th, pos = 0, [], [], []
        for k in range(frames):
            tip = rng.uniform(-2.8, 2.8)
            theta = tip * u ** rng.uniform(1.0, 2.0) + rng.normal(0, 0.1) * np.sin(3 * np.pi * u)
            img, truth = r.render(theta)
            e = est.estimate(Frame(img, k / 30, k))
            if e.found == 10:
                all_found += 1
            if not e.valid:
                continue
            a = np.array([m.angle_rad for m in e.markers])
            c = np.array([[m.x_px, m.y_px] for m in e.markers])
            ang.append(np.abs(np.angle(np.exp(1j * (a - truth.angles_rad)))))
            th.append(np.abs(e.theta_markers_rad - truth.theta_markers_rad))
            pos.append(np.hypot(*(c - truth.centres_px).T))
        ang_d = np.degrees(np.concatenate(ang)) if ang else np.array([np.nan])
        th_d = np.degrees(np.concatenate(th)) if th else np.array([np.nan])
        pos_px = np.concatenate(pos) if pos else np.array([np.nan])
        print(f"| {method} | {name} | {all_found / frames:.1%} | {np.median(ang_d):.2f} | "
              f"{np.percentile(ang_d, 95):.2f} | {np.median(th_d):.2f} | "
              f"{np.percentile(th_d, 95):.2f} | {np.median(pos_px):.2f} | "
              f"{np.percentile(pos_px, 95):.2f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--quick", action="store_true", help="60 frames each, for a smoke run")
    ap.add_argument("--cv-threads", type=int, default=None,
                    help="cv2.setNumThreads (default: OpenCV's own; the server uses 1)")
    ap.add_argument("--only", help="one frame size, e.g. 1280x720, and no accuracy tables")
    ap.add_argument("--no-coarse", action="store_true",
                    help="the full-frame search at full size only (before issue 22)")
    args = ap.parse_args()
    n = 60 if args.quick else args.frames
    import cv2

    if args.cv_threads is not None:
        cv2.setNumThreads(args.cv_threads)

    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} "
          f"CPUs, OpenCV {cv2.__version__} ({cv2.getNumThreads()} threads), {n} frames each")
    print(f"# load average {os.getloadavg()[0]:.2f} at the start")
    print("\n| frame | detector | search | median ms | p99 ms | p99 on CPU ms | CPU median ms "
          "| CPU p99 ms | tracked | valid | r px |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    timing(n, args.only, not args.no_coarse)
    print(f"# load average {os.getloadavg()[0]:.2f} at the end")
    if args.only:
        return
    print("\n| detector | noise | all 10 found | angle err median deg | p95 | "
          "theta err median deg | p95 | centre err median px | p95 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for method in ("contour", "hough"):
        accuracy(n, method)


if __name__ == "__main__":
    main()
