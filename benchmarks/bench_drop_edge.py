"""Where the simulated hand loses the object: from the grasp, hands perturbed as the drop-prone
benchmark's are (`--hand-noise`), each driven open in a fixed direction until the object is lost.

Prints, per opening direction (actuator steps per 0.1 s), over `--hands` hands (the first the nominal
one): the steps until the loss, the object's position `--before` steps before it (where a plan that
stops there still holds it) and why the run ended. The drop-prone scenarios' goals sit below these
positions, which is why tracking them rarely drops the object.

    python benchmarks/bench_drop_edge.py
    python benchmarks/bench_drop_edge.py --object elp40 --hands 6 --hand-noise 0.05
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from handplan.control.session import perturbed_hand
from handplan.errors import InputError
from handplan.sim.hand_params import load_hand
from handplan.sim.planar_hand import PlanarHand
from handplan.stopping import check, run_script

#: opening both fingers alike, one of them, and mostly one
DIRECTIONS = ((-1.0, -1.0), (-1.5, 0.0), (0.0, -1.5), (-1.0, -0.3), (-0.3, -1.0))
MAX_STEPS = 5000  # an opening that never loses the object ends here


def open_until_lost(obj: str, params, seed: int, direction) -> tuple[np.ndarray, str]:
    """The object's (x, y, angle) at every step from the grasp while the hand opens, and why it ended."""
    hand = PlanarHand(obj, params, seed=seed)
    if not hand.grasp():
        return np.empty((0, 3)), "no grasp"
    poses = [hand.observe()[:3]]
    for _ in range(MAX_STEPS):
        result = hand.step(direction)
        if not result.ok:
            return np.array(poses), str(result.reason)
        poses.append(hand.observe()[:3])
    return np.array(poses), "held"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--object", default="cyl35", help="object (default cyl35)")
    ap.add_argument("--hand", default="blue", help="hand preset (default blue)")
    ap.add_argument("--hands", type=int, default=12, help="hands per direction, the first nominal (default 12)")
    ap.add_argument("--hand-noise", type=float, default=0.1, help="relative hand perturbation (default 0.1)")
    ap.add_argument("--before", type=int, default=10, help="report the position this many steps before the loss")
    ap.add_argument("--seed", type=int, default=0, help="seed of the hands (default 0)")
    args = ap.parse_args(argv)
    if args.hands < 1 or args.before < 0 or not 0 <= args.hand_noise <= 0.3:
        raise InputError("--hands/--before/--hand-noise", None, f"expected a positive count, a count >= 0 and a "
                                                                f"fraction in [0, 0.3], got {args.hands}, "
                                                                f"{args.before}, {args.hand_noise}")
    base = load_hand(args.hand)
    rng = np.random.default_rng(args.seed)
    print(f"{args.object} on {args.hand}, {args.hands} hands (hand noise {args.hand_noise:g}); position "
          f"{args.before} steps before the loss")
    print(f"{'direction':>13}  {'steps to the loss':>20}  {'x before (mm)':>15}  {'y before (mm)':>15}  ended")
    for direction in DIRECTIONS:
        steps, xs, ys, ends = [], [], [], set()
        for k in range(args.hands):
            check()
            params = perturbed_hand(base, args.hand_noise, rng) if k else base
            poses, why = open_until_lost(args.object, params, k, direction)
            if not len(poses):
                ends.add(why)
                continue
            steps.append(len(poses))
            x, y = poses[max(0, len(poses) - 1 - args.before), :2]
            xs.append(x)
            ys.append(y)
            ends.add(why)
        if not steps:
            print(f"{str(direction):>13}  no hand grasped the object")
            continue
        print(f"{str(direction):>13}  {min(steps):>9d} - {max(steps):<8d}  {min(xs):6.1f} - {max(xs):<6.1f}  "
              f"{min(ys):6.1f} - {max(ys):<6.1f}  {', '.join(sorted(ends))}")
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_drop_edge"))
