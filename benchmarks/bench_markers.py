"""Marker tracking: time per frame and accuracy over random poses.

Renders the markers of random grasps with the synthetic camera and tracks them.
Prints, per camera setup, the worst and 95th-percentile errors of the object
position (mm) and angle (deg) and of the finger markers (mm), for handplan's
tracker and for a baseline: the usual per-marker pipeline (ArUco sub-pixel
corners, one solvePnP per marker, poses taken relative to the base marker).
Then the time per frame of detection + pose, and of rendering, against the
100 ms of a 10 Hz control step.

    python benchmarks/bench_markers.py                  # 200 poses per setup, 100 timed frames
    python benchmarks/bench_markers.py --poses 50 --frames 30
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from handplan.hardware.vision.camera import Intrinsics  # noqa: E402
from handplan.hardware.vision.marker_layout import MARKER_NAMES, square_corners  # noqa: E402
from handplan.hardware.vision.markers import MarkerTracker  # noqa: E402
from handplan.layout import wrap_angle  # noqa: E402
from handplan.emulator.camera import DEFAULT_INTRINSICS, SyntheticCamera  # noqa: E402
from handplan.stopping import run_script

cv2.setNumThreads(1)

TARGET_MM, TARGET_DEG = 0.5, 0.5
STEP_BUDGET_MS = 100.0  # one 10 Hz control step
TARGET_MS = 30.0  # leaves the step's other 70 ms to the servos, the model and the controller

# a grasp as the simulator holds cyl35: object centre, then f1..f4 (m) around it
_GRASP = np.array([30.5, 103.8, 0.0, -0.0016, 0.0687, 0.0621, 0.0687, 0.0020, 0.0989, 0.0589, 0.0989, 85.0, -86.6])

SETUPS = {
    "1280x960, straight down": {},
    "1280x960, tilted 12 deg, lens distortion, blur": dict(
        intrinsics=Intrinsics(1350.0, 1352.0, 645.0, 470.0, (-0.15, 0.08, 0.001, -0.0005, 0.0), (1280, 960)),
        tilt_deg=12.0, yaw_deg=8.0, noise=3.0, blur_sigma=0.7),
    "640x480, straight down": dict(intrinsics=Intrinsics(700.0, 700.0, 319.5, 239.5, (), (640, 480))),
}


def random_grasp(rng) -> np.ndarray:
    """The grasp moved by up to 25 mm and turned anywhere, fingers following the object."""
    row = _GRASP.copy()
    dx, dy = rng.uniform(-25, 25), rng.uniform(-25, 40)
    row[0] += dx
    row[1] += dy
    row[2] = rng.uniform(-math.pi, math.pi)
    row[3:11] += np.tile([dx / 1000.0, dy / 1000.0], 4) + rng.normal(0.0, 0.002, 8)
    return row


def baseline_pose(detector, layout, intrinsics, image) -> np.ndarray | None:
    """Object x, y, angle and f1..f4 (mm) from per-marker solvePnP relative to the base."""
    corners, ids, _ = detector.detectMarkers(image)
    if ids is None:
        return None
    by_id = {int(i): q.reshape(4, 2) for q, i in zip(corners, ids.ravel())}
    poses = {}
    for name in MARKER_NAMES:
        spec = layout.spec(name)
        if spec.id not in by_id:
            return None
        obj = np.hstack([square_corners(spec.size), np.zeros((4, 1))])
        ok, rvec, tvec = cv2.solvePnP(obj, by_id[spec.id], intrinsics.matrix, intrinsics.dist_coeffs,
                                      flags=cv2.SOLVEPNP_IPPE_SQUARE)
        poses[name] = (cv2.Rodrigues(rvec)[0], tvec.ravel())
    rb, tb = poses["base"]
    bx, by, ba = layout.base_pose
    c, s = math.cos(ba), math.sin(ba)
    out = []
    for name in MARKER_NAMES[1:]:
        r, t = poses[name]
        p = rb.T @ (t - tb)  # marker centre in the base marker's frame
        rel = rb.T @ r
        x, y = bx + c * p[0] - s * p[1], by + s * p[0] + c * p[1]
        out += [x, y] if name != "object" else [x, y, wrap_angle(math.atan2(rel[1, 0], rel[0, 0]) + ba)]
    return np.array(out)


def accuracy(setup: dict, poses: int, seed: int):
    rng = np.random.default_rng(seed)
    row = random_grasp(rng)
    cam = SyntheticCamera(lambda: row, seed=seed, **setup)
    tracker = MarkerTracker(cam, cam.intrinsics, cam.layout)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    ours, base, lost = [], [], 0
    for _ in range(poses):
        row = random_grasp(rng)
        image = cam.render(row)
        tracker.reset()  # independent poses: no jump history
        reading = tracker.measure(image)
        if not reading.valid or not reading.fingers_seen.all():
            lost += 1
            continue
        fingers = np.abs(reading.values[3:11] - row[3:11]).max() * 1000.0
        ours.append((math.hypot(*(reading.values[:2] - row[:2])),
                     math.degrees(abs(wrap_angle(reading.values[2] - row[2]))), fingers))
        b = baseline_pose(detector, cam.layout, cam.intrinsics, image)
        if b is not None:
            base.append((math.hypot(*(b[:2] - row[:2])), math.degrees(abs(wrap_angle(b[2] - row[2]))),
                         np.abs(b[3:] - row[3:11] * 1000.0).max()))
    return np.array(ours), np.array(base), lost


def frame_times(frames: int, seed: int):
    rng = np.random.default_rng(seed)
    row = random_grasp(rng)
    cam = SyntheticCamera(lambda: row, obj="cyl35", seed=seed)
    tracker = MarkerTracker(cam, cam.intrinsics, cam.layout)
    tracker.measure(cam.render(row))  # warm-up
    render, measure = [], []
    for _ in range(frames):
        row = row.copy()
        row[0:2] += rng.normal(0.0, 0.3, 2)  # a slow motion, as in a run
        t0 = time.perf_counter()
        image = cam.render(row)
        t1 = time.perf_counter()
        tracker.measure(image)
        t2 = time.perf_counter()
        render.append(1e3 * (t1 - t0))
        measure.append(1e3 * (t2 - t1))
    return np.array(render), np.array(measure)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=200, help="random poses per camera setup")
    ap.add_argument("--frames", type=int, default=100, help="frames timed")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    print(f"accuracy over {args.poses} random poses (target: object within {TARGET_MM} mm and {TARGET_DEG} deg)")
    print(f"{'setup':48s} {'tracker':10s} {'pos max':>8s} {'pos p95':>8s} {'deg max':>8s} {'deg p95':>8s}"
          f" {'fing max':>9s}")
    for name, setup in SETUPS.items():
        ours, base, lost = accuracy(setup, args.poses, args.seed)
        for label, errs in (("handplan", ours), ("baseline", base)):
            if len(errs) == 0:
                print(f"{name:48s} {label:10s} (no complete detections)")
                continue
            print(f"{name:48s} {label:10s} {errs[:, 0].max():8.3f} {np.percentile(errs[:, 0], 95):8.3f}"
                  f" {errs[:, 1].max():8.3f} {np.percentile(errs[:, 1], 95):8.3f} {errs[:, 2].max():9.3f}")
        if lost:
            print(f"{'':48s} ({lost} of {args.poses} poses had a marker hidden by another)")

    render, measure = frame_times(args.frames, args.seed)
    w, h = DEFAULT_INTRINSICS.image_size
    print(f"\ntime per frame, {w}x{h}, 6 markers, 1 thread ({args.frames} frames)")
    print(f"{'measure':44s} {'median':>8s} {'p95':>8s} {'target':>8s} {'budget':>8s}")
    print(f"{'detection + pose (ms)':44s} {np.median(measure):8.1f} {np.percentile(measure, 95):8.1f}"
          f" {TARGET_MS:8.0f} {STEP_BUDGET_MS:8.0f}")
    print(f"{'synthetic camera render (ms)':44s} {np.median(render):8.1f} {np.percentile(render, 95):8.1f}")
    total = np.median(render + measure)
    print(f"{'render + track, --camera synthetic (ms)':44s} {total:8.1f}"
          f"   {STEP_BUDGET_MS / total:.1f}x headroom in a 10 Hz step")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_markers"))
