"""Two cameras (issue 38): calibration from rendered boards, then stereo estimates of rendered
3D static shapes against the truth, and the time per estimate. Run:

    .venv/bin/python bench/bench_stereo.py                # the tables of docs/results.md
    .venv/bin/python bench/bench_stereo.py --seeds 0 1 2 --repeats 20
    .venv/bin/python bench/bench_stereo.py --estimator      # the loop's estimator only (4.)

1. The sim pair (render3d.sim_camera_pair: 80 deg apart, 0.7 m, a mild barrel lens) is
   calibrated from 20 rendered shots of a 9 x 6 chessboard (stereo_calibrate); printed: each
   camera's and the pair's reprojection error, the triangulated squares' error, and how far
   the calibrated cameras are from the truth.
2. Shapes: Statics3D equilibria of a ring of three muscles, muscle 1 toward +y (across both
   views), muscle 2 at 210 deg and muscle 3 at 330 deg (muscle 2 bends the rod toward the
   cameras). Each is rendered by both views with pixel noise 2 (the rig's), three noise seeds
   (camera 2's seed is camera 1's + 100), and estimated with the *calibrated* cameras
   (StereoEstimator). Errors against the shape's markers (render3d.marker_poses): tip position
   (marker 10 at s = L), mm; the tangent at each marker, deg. The same views through the true
   cameras give the calibration's share.
3. Time per estimate: detection in both views (HSV, threshold, contours, rim fits), the walk,
   triangulation, the checks and the spline: StereoEstimator.estimate on a pair already in
   memory, ``--repeats`` times per pair, process CPU and wall clock.
4. ``--estimator``: the loop's call, StereoStateEstimator.estimate on a side-by-side Frame
   (core/vision/estimator3d.py: the split, StereoEstimator, the frames by parallel transport
   and geodesically onto the grid) on rigs/sim_ring3.toml, the sim's true pair, at the sim's
   camera size (1280 x 720 per view) and with views scaled down (focal length with them),
   against the 5 ms period budget; mean and p99 wall clock and process CPU, the frames-only
   part apart, the errors against the truth at each size (a smaller view is only worth its
   time if it still sees the shape), and StereoRenderer.render's time (the twin's camera).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time

import cv2
import numpy as np

from core.devices.base import Frame
from core.devices.stereo import StereoRenderer
from core.muscle_ring import load_rig3d
from core.params import load_rig
from core.rod3d import Statics3D, ring_rig, slerp_profile, transport_frames
from core.vision.estimator3d import StereoStateEstimator
from core.vision.render3d import ViewRenderer, board_poses, marker_poses, sim_camera_pair
from core.vision.stereo import StereoEstimator
from core.vision.stereo_calibrate import calibrate_stereo
from core.vision.stereo_camera import BoardSpec

SHAPES_KPA = ((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (2.0, 0.0, 0.0), (5.0, 0.0, 0.0),
              (10.0, 0.0, 0.0), (30.0, 0.0, 0.0), (1.5, 1.0, 0.0), (1.0, 1.0, 1.0),
              (30.0, 5.0, 5.0), (2.0, 0.0, 1.0), (0.0, 0.0, 2.0), (0.0, 3.0, 0.0))


def _turn_deg(r):
    return math.degrees(float(np.linalg.norm(cv2.Rodrigues(np.ascontiguousarray(r))[0])))


def calibration_part(rig, cams, board):
    poses = board_poses(board, 20, seed=0, cameras=cams)
    shots = tuple([ViewRenderer.for_rig(c, rig, seed=v).render_board(board, r, t)
                   for r, t in poses] for v, c in enumerate(cams))
    t0 = time.perf_counter()
    cal = calibrate_stereo(shots, board, *poses[0])
    dt = time.perf_counter() - t0
    print(f"calibration: {cal.shots} shots (camera 1, camera 2, both), {dt:.2f} s")
    print(f"  reprojection rms: camera 1 {cal.intrinsic_rms_px[0]:.3f} px, camera 2 "
          f"{cal.intrinsic_rms_px[1]:.3f} px, stereo {cal.stereo_rms_px:.3f} px; "
          f"triangulated squares {cal.square_error_m * 1e3:.3f} mm rms off 20 mm")
    print("| camera | fx err | fy err | principal point err | k1 err | centre err | turn err |")
    print("|---|---|---|---|---|---|---|")
    for v, (got, true) in enumerate(zip(cal.cameras, cams, strict=True)):
        k, kt = got.camera_matrix, true.camera_matrix
        print(f"| {v + 1} | {(k[0, 0] / kt[0, 0] - 1) * 100:+.2f} % | "
              f"{(k[1, 1] / kt[1, 1] - 1) * 100:+.2f} % | "
              f"{np.hypot(*(k[:2, 2] - kt[:2, 2])):.1f} px | "
              f"{got.dist_coeffs[0] - true.dist_coeffs[0]:+.4f} | "
              f"{np.linalg.norm(got.centre_m - true.centre_m) * 1e3:.1f} mm | "
              f"{_turn_deg(got.rotation @ true.rotation.T):.2f} deg |")
    base = np.linalg.norm(cal.cameras[0].centre_m - cal.cameras[1].centre_m)
    base_t = np.linalg.norm(cams[0].centre_m - cams[1].centre_m)
    rel = cal.cameras[1].rotation @ cal.cameras[0].rotation.T
    rel_t = cams[1].rotation @ cams[0].rotation.T
    print(f"  pair: baseline {base * 1e3:.1f} mm (true {base_t * 1e3:.1f}), relative turn "
          f"off by {_turn_deg(rel @ rel_t.T):.2f} deg")
    return cal


def shapes_part(rig, cams, cal, seeds, repeats):
    ring, layout = ring_rig(rig, 3, math.pi / 2)
    statics = Statics3D(ring, layout)
    est = StereoEstimator(ring, cal.cameras)
    # The same views through the true cameras: the calibration's share of the errors.
    est_true = StereoEstimator(ring, cams)
    print("\n| pressures kPa | valid | tip err mm mean / max | tangent err deg: worst marker "
          "(mean / max over seeds) | all tangents max | true cameras: tip max / tangents max "
          "| min confidence | ms per estimate median / p95 (wall) | CPU ms median |")
    print("|---|---|---|---|---|---|---|---|---|")
    all_tip, all_tan, all_wall, all_detect = [], [], [], []
    for p_kpa in SHAPES_KPA:
        shape = statics.solve(np.array(p_kpa) * 1e3)
        markers = marker_poses(statics.model, shape)
        tips, tans, confs, walls, cpus, faults = [], [], [], [], [], []
        detects, true_tip, true_tan = [], [], []
        for seed in seeds:
            views = [ViewRenderer.for_rig(c, ring, seed=seed + 100 * v)
                     .render_rod(shape.points_m, markers)[0] for v, c in enumerate(cams)]
            e = est.estimate(views)
            et = est_true.estimate(views)
            if et.valid:
                true_tip.append(np.linalg.norm(et.tip_m - markers.points_m[-1]) * 1e3)
                true_tan.append(float(np.max(np.degrees(np.arccos(np.clip(np.einsum(
                    "ij,ij->i", et.tangents, markers.tangents), -1, 1))))))
            for _ in range(repeats):
                w0, c0 = time.perf_counter(), time.process_time()
                est.estimate(views)
                walls.append(time.perf_counter() - w0)
                cpus.append(time.process_time() - c0)
                w0 = time.perf_counter()
                est.detect_view(0, views[0])
                est.detect_view(1, views[1])
                detects.append(time.perf_counter() - w0)
            if not e.valid:
                faults.append(e.reason)
                continue
            tips.append(np.linalg.norm(e.tip_m - markers.points_m[-1]) * 1e3)
            ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", e.tangents,
                                                         markers.tangents), -1, 1)))
            tans.append(ang)
            confs.append(float(e.confidence.min()))
        walls_ms = np.array(walls) * 1e3
        all_wall.extend(walls_ms)
        all_detect.extend(np.array(detects) * 1e3)
        timing = (f"{np.median(walls_ms):.1f} / {np.percentile(walls_ms, 95):.1f} | "
                  f"{np.median(cpus) * 1e3:.1f}")
        label = ", ".join(f"{p:g}" for p in p_kpa)
        if not tips:
            print(f"| {label} | 0 of {len(seeds)}: {faults[0]} | - | - | - | - | - | "
                  f"{timing} |")
            continue
        tan = np.array(tans)
        worst = int(np.argmax(tan.max(axis=0)))
        all_tip.extend(tips)
        all_tan.append(tan.max())
        print(f"| {label} | {len(tips)} of {len(seeds)} | {np.mean(tips):.2f} / "
              f"{np.max(tips):.2f} | marker {worst + 1}: {tan[:, worst].mean():.2f} / "
              f"{tan[:, worst].max():.2f} | {tan.max():.2f} | {max(true_tip):.2f} / "
              f"{max(true_tan):.2f} | {min(confs):.2f} | {timing} |")
    print(f"\nover the valid estimates: tip error max {max(all_tip):.2f} mm, tangent error max "
          f"{max(all_tan):.2f} deg; time per estimate median {np.median(all_wall):.1f} ms, "
          f"p95 {np.percentile(all_wall, 95):.1f} ms, max {np.max(all_wall):.1f} ms "
          f"(30 Hz: 33.3 ms); of which detection in both views (timed apart) median "
          f"{np.median(all_detect):.1f} ms")


ESTIMATOR_SHAPES_KPA = ((0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (5.0, 0.0, 0.0), (30.0, 0.0, 0.0),
                        (1.5, 1.0, 0.0), (1.0, 1.0, 1.0), (30.0, 5.0, 5.0))
RIG3 = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "rigs", "sim_ring3.toml")


def estimator_part(scales, repeats: int, seeds) -> None:
    import dataclasses

    rig0 = load_rig3d(RIG3)
    statics = Statics3D(rig0)
    shapes = [statics.solve(np.array(p) * 1e3) for p in ESTIMATOR_SHAPES_KPA]
    truth = [marker_poses(statics.model, sh) for sh in shapes]
    print(f"\nStereoStateEstimator.estimate on side-by-side frames, {RIG3.split('/')[-1]}, "
          f"the sim's true pair; {len(shapes)} shapes x {len(seeds)} noise seeds x {repeats} "
          "calls; budget 5 ms")
    print("| view (each) | frame | calls | wall ms mean / p99 | CPU ms mean / p99 | frames "
          "only ms mean | valid | tip err mm max | tangent err deg max | render ms mean |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for scale in scales:
        cam = rig0.camera
        w, h = int(round(cam.width_px * scale)), int(round(cam.height_px * scale))
        rig = rig0.replace(camera=dataclasses.replace(cam, width_px=w, height_px=h,
                                                      focal_px=cam.focal_px * scale))
        est = StereoStateEstimator(rig, sim_camera_pair(rig))
        walls, cpus, parts, renders, tips, tans = [], [], [], [], [], []
        valid = total = 0
        for seed in seeds:
            rend = StereoRenderer(rig, seed=seed)
            for sh, mk in zip(shapes, truth, strict=True):
                t0 = time.perf_counter()
                img = rend.render(sh.rotations)
                renders.append(time.perf_counter() - t0)
                frame = Frame(img, 0.0, 0)
                e = est.estimate(frame)
                total += 1
                if e.valid:
                    valid += 1
                    tips.append(np.linalg.norm(e.points_m[-1] - mk.points_m[-1]) * 1e3)
                    tans.append(float(np.max(np.degrees(np.arccos(np.clip(np.einsum(
                        "ij,ij->i", e.rotations_markers[:, :, 2], mk.tangents), -1, 1))))))
                    tang = est.last_stereo.tangents
                for _ in range(repeats):
                    w0, c0 = time.perf_counter(), time.process_time()
                    est.estimate(frame)
                    walls.append(time.perf_counter() - w0)
                    cpus.append(time.process_time() - c0)
                if e.valid:
                    for _ in range(repeats):
                        w0 = time.perf_counter()
                        fr = transport_frames(est.clamp_rotation, tang)
                        slerp_profile(est._knots_s, np.concatenate(
                            [est.clamp_rotation[None], fr]), est._query_s)
                        parts.append(time.perf_counter() - w0)
        wm, cm = np.array(walls) * 1e3, np.array(cpus) * 1e3
        print(f"| {w} x {h} | {2 * w} x {h} | {wm.size} | {wm.mean():.2f} / "
              f"{np.percentile(wm, 99):.2f} | {cm.mean():.2f} / {np.percentile(cm, 99):.2f} | "
              f"{np.mean(parts) * 1e3:.3f} | {valid} of {total} | "
              f"{max(tips) if tips else float('nan'):.2f} | "
              f"{max(tans) if tans else float('nan'):.2f} | {np.mean(renders) * 1e3:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--estimator", action="store_true",
                    help="time the loop's StereoStateEstimator only (part 4)")
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 0.75, 0.5],
                    help="view sizes for --estimator, as fractions of the sim camera's")
    args = ap.parse_args()
    load = os.getloadavg()
    print(f"box: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; OpenCV {cv2.__version__}, "
          f"{cv2.getNumThreads()} OpenCV threads")
    if args.estimator:
        estimator_part(args.scales, args.repeats, args.seeds)
        print(f"load at the end {os.getloadavg()[0]:.2f}")
        return
    rig = load_rig()
    cams = sim_camera_pair(rig)
    cal = calibration_part(rig, cams, BoardSpec())
    shapes_part(rig, cams, cal, args.seeds, args.repeats)


if __name__ == "__main__":
    main()
