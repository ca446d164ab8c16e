"""Simulator and collection speed, against the reference's Gazebo (about real time).

Prints: transitions/s of one process stepping the planar hand (grasps
included), the real-time factor (10 transitions/s is real time), and the wall
time of a RUM-sized collection with the given number of workers.

    python benchmarks/bench_sim.py                       # 300,000 transitions, 2 workers
    python benchmarks/bench_sim.py --transitions 50000 --workers 1
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from handplan.data.collection import CollectionConfig, collect, collection_rate
from handplan.dynamics.planar_hand import PlanarHand

GAZEBO_RATE = 10.0  # transitions/s of the reference simulation (about real time)
TARGET_RATE = 1000.0
TARGET_COLLECTION_S = 300.0


def step_rate(obj: str, steps: int = 3000) -> float:
    hand = PlanarHand(obj, "blue", seed=0)
    hand.grasp()
    start = hand.get_state()
    t0 = time.perf_counter()
    done = 0
    while done < steps:
        hand.set_state(start)
        for action in ((-1, 1), (1, -1)) * 50:
            hand.step(action)
            done += 1
    return done / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--transitions", type=int, default=300_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--object", default="cyl35")
    args = ap.parse_args()

    print(f"{'measure':44s} {'handplan':>12s} {'reference':>12s} {'target':>10s}")
    for obj in (args.object, "str40", "cre55"):
        rate = collection_rate(CollectionConfig(object=obj, seed=1), seconds=4.0)
        print(f"{'collection rate, 1 core, ' + obj + ' (tr/s)':44s} {rate:12.0f} {GAZEBO_RATE:12.0f} {TARGET_RATE:10.0f}"
              f"   {rate / GAZEBO_RATE:.0f}x real time")
    rate = step_rate(args.object)
    print(f"{'stepping only, 1 core (tr/s)':44s} {rate:12.0f} {GAZEBO_RATE:12.0f}")

    with tempfile.TemporaryDirectory() as tmp:
        config = CollectionConfig(object=args.object, transitions=args.transitions, seed=0)
        t0 = time.perf_counter()
        collect(config, Path(tmp) / "bench.npz", workers=args.workers)
        seconds = time.perf_counter() - t0
    label = f"collect {args.transitions:,} tr, {args.workers} workers (s)"
    print(f"{label:44s} {seconds:12.1f} {args.transitions / GAZEBO_RATE:12.0f} {TARGET_COLLECTION_S:10.0f}"
          f"   {args.transitions / seconds:.0f} tr/s")


if __name__ == "__main__":
    main()
