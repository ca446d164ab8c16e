"""The Model-O's marker layout through the tracker: what the camera sees of a three-finger hand.

Simulated Model-O episodes (cyl35, random discrete actions held a few steps, the pair's two fingers
driven apart as often as together) are rendered by the synthetic camera with the default Model-O
layout (`MarkerLayout.for_fingers(3)`: the back finger's markers on tabs) and tracked. Prints, per
marker, how often it was seen and its error against the sim's point (median, 95th percentile, worst,
mm), the object's error, and the closest the back finger's markers came to the front finger's.

    python benchmarks/bench_model_o_markers.py                 # 8 episodes of up to 150 steps
    python benchmarks/bench_model_o_markers.py --episodes 2 --steps 50
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from handplan.emulator.camera import SyntheticCamera  # noqa: E402
from handplan.hardware.vision.marker_layout import MarkerLayout  # noqa: E402
from handplan.hardware.vision.markers import MarkerTracker  # noqa: E402
from handplan.hardware.sim_hand import SimHand  # noqa: E402
from handplan.layout import discrete_actions  # noqa: E402
from handplan.stopping import run_script  # noqa: E402

HOLD_STEPS = 5


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=150, help="step cap per episode")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.steps < 1:
        ap.error("--episodes and --steps must be positive")
    layout = MarkerLayout.for_fingers(3)
    names = layout.finger_names
    actions = discrete_actions(3)
    rng = np.random.default_rng(args.seed)
    seen, errors, object_errors, gaps = [], [], [], {"proximal": [], "distal": []}
    frames = 0
    for episode in range(args.episodes):
        hand = SimHand("cyl35", hand="model_o", seed=args.seed + episode)
        if not hand.grasp():
            continue
        camera = SyntheticCamera(hand.observe, layout=layout, obj="cyl35", seed=episode)
        tracker = MarkerTracker(camera, camera.intrinsics, layout)
        action = actions[0]
        for step in range(args.steps):
            row = hand.observe()
            poses = camera.marker_poses(row)
            gaps["proximal"].append(np.hypot(*np.subtract(poses["f3"][:2], poses["f1"][:2])))
            gaps["distal"].append(np.hypot(*np.subtract(poses["f6"][:2], poses["f4"][:2])))
            reading = tracker.measure(camera.render(row))
            frames += 1
            seen.append(reading.fingers_seen)
            errors.append(np.hypot(*(reading.values[3:15] - row[3:15]).reshape(6, 2).T) * 1000.0)
            object_errors.append(np.hypot(*(reading.values[:2] - row[:2])))
            if step % HOLD_STEPS == 0:
                action = actions[rng.integers(len(actions))]
            if not hand.apply(action).ok:
                break
    if not frames:
        print("no grasp held: nothing tracked")
        return 1
    seen, errors = np.array(seen), np.array(errors)
    print(f"Model-O marker layout: {frames} frames in {args.episodes} episodes (cyl35, 1280x960 straight down)")
    print(f"{'marker':>8} {'finger':>14} {'seen':>7} {'median':>7} {'p95':>7} {'max':>7}  (mm)")
    fingers = ("front", "thumb", "back (tab)")
    for k, name in enumerate(names):
        e = errors[:, k][np.isfinite(errors[:, k])]
        part = "proximal" if k < 3 else "distal"
        print(f"{name:>8} {fingers[k % 3] + ' ' + part[:4]:>14} {seen[:, k].mean():7.3f} "
              + (f"{np.median(e):7.3f} {np.percentile(e, 95):7.3f} {e.max():7.3f}" if len(e) else "    n/a"))
    o = np.array(object_errors)
    o = o[np.isfinite(o)]
    print(f"  object: seen {len(o) / frames:.3f}, error median {np.median(o):.3f}, p95 {np.percentile(o, 95):.3f}, "
          f"max {o.max():.3f} mm")
    print(f"  closest back-to-front marker centres: proximal {min(gaps['proximal']):.1f} mm, distal "
          f"{min(gaps['distal']):.1f} mm (a marker with its margin is {12.0 * 8 / 6:.0f} mm wide)")
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_model_o_markers"))
