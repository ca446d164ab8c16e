"""Cost of rerun logging: a control loop with and without `--rerun FILE.rrd`, and a collection's recording size.

Targets (issue 8): logging keeps the loop within 10 % of its speed without
it (ratio <= 1.10), and a 300,000-transition collection recording stays
under 200 MB.

The loop is the strict case: a SimHand (about 0.3 ms a step) driven by a
proportional controller that costs next to nothing, logging everything a
tracker logs (row, action, reference, prediction with std, p_fail, compute
time). A model-based controller (about 1 ms) makes the ratio smaller still.
Runs with and without logging alternate; medians are printed, of wall
time and of the process's CPU time (which includes rerun's threads and is
the steadier figure where other work shares the cores).

    python benchmarks/bench_viz.py                              # loop + 300,000-transition collection
    python benchmarks/bench_viz.py --collect 30000              # a smaller collection (size extrapolated)
    python benchmarks/bench_viz.py --data data/cyl35.npz        # record an existing dataset
    python benchmarks/bench_viz.py --no-collect
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from handplan.hardware.sim_hand import SimHand
from handplan.stopping import run_script
from handplan.viz import open_recording, record_collection

TARGET_RATIO = 1.10
TARGET_MB_300K = 200.0


def control_loop(steps: int, rec=None, seed: int = 0) -> tuple[float, float]:
    """(wall s, CPU s of the whole process) per step of a SimHand loop tracking a sliding reference.

    The CPU time includes rerun's own threads (encoding, writing), so it is
    the cost of logging even where other work shares the machine's cores.
    """
    hand = SimHand("cyl35", "blue", seed=seed)
    hand.grasp()
    row = hand.observe()
    x0 = row[0]
    std = np.array([0.3, 0.3])
    t0, p0 = time.perf_counter(), time.process_time()
    for k in range(steps):
        c0 = time.perf_counter()
        ref = (x0 + 12.0 * np.sin(k / 150.0), row[1])
        g = float(np.clip(0.3 * (ref[0] - row[0]), -1.0, 1.0))
        action = (-g, g)  # -gamma1, +gamma2 moves the object toward +x
        predicted = row.copy()
        predicted[0] += 0.1 * g
        ms = (time.perf_counter() - c0) * 1e3
        if rec is not None:
            rec.log_step(k, row, action=action, reference=ref, predicted=predicted, predicted_std=std,
                         p_fail=0.01, compute_ms=ms)
        if not hand.apply(action).ok:
            hand.reset()
            hand.grasp()
        row = hand.observe()
    if rec is not None:
        rec.close()
    return (time.perf_counter() - t0) / steps, (time.process_time() - p0) / steps


def loop_overhead(steps: int, repeats: int, tmp: Path):
    """Medians of (wall, CPU) per step without and with logging, runs alternating; the recording's size."""
    plain, logged, size = [], [], 0.0
    for r in range(repeats):
        plain.append(control_loop(steps))
        path = tmp / f"loop_{r}.rrd"
        logged.append(control_loop(steps, open_recording(str(path), name="bench loop", hand="blue",
                                                         object="cyl35")))
        size = path.stat().st_size / 1e6
    med = lambda runs, i: statistics.median(r[i] for r in runs)  # noqa: E731
    return (med(plain, 0), med(plain, 1)), (med(logged, 0), med(logged, 1)), size


def collection_size(transitions: int | None, data: str | None, tmp: Path) -> tuple[int, float, float]:
    from handplan.data.dataset import load_any

    if data:
        dataset = load_any(data)
    else:
        from handplan.collection.sim import CollectionConfig, collect

        dataset = collect(CollectionConfig(object="cyl35", transitions=transitions, seed=0), tmp / "bench.npz")
    path = tmp / "collection.rrd"
    t0 = time.perf_counter()
    record_collection(dataset, str(path))
    seconds = time.perf_counter() - t0
    return len(dataset), path.stat().st_size / 1e6, seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=3000, help="loop steps per run (default 3000)")
    ap.add_argument("--repeats", type=int, default=5, help="runs with and without logging (default 5)")
    ap.add_argument("--collect", type=int, default=300_000, metavar="N", help="collection size (default 300000)")
    ap.add_argument("--data", metavar="FILE", help="record this dataset instead of collecting one")
    ap.add_argument("--no-collect", action="store_true", help="only the loop")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (wall0, cpu0), (wall1, cpu1), size = loop_overhead(args.steps, args.repeats, tmp)
        print(f"{'measure':52s} {'no logging':>12s} {'--rerun FILE':>13s} {'ratio':>7s} {'target':>8s}")
        for label, a, b in (("control loop, wall time (ms/step)", wall0, wall1),
                            ("control loop, CPU time incl. rerun threads (ms/step)", cpu0, cpu1)):
            ratio = b / a
            print(f"{label:52s} {a * 1e3:12.3f} {b * 1e3:13.3f} {ratio:7.3f} {TARGET_RATIO:8.2f}  "
                  f"{'ok' if ratio <= TARGET_RATIO else 'MISSED'}")
        print(f"{'logging cost per step, CPU (us)':52s} {'':12s} {(cpu1 - cpu0) * 1e6:13.1f}")
        print(f"{'loop recording, %d steps (MB)' % args.steps:52s} {'':12s} {size:13.2f}")
        if args.no_collect:
            return
        n, mb, seconds = collection_size(args.collect, args.data, tmp)
        per_300k = mb * 300_000 / n
        print(f"{'collection recording, %d transitions (MB)' % n:52s} {'':12s} {mb:13.1f}")
        print(f"{'  scaled to 300,000 transitions (MB)':52s} {'':12s} {per_300k:13.1f} {'':7s} "
              f"{TARGET_MB_300K:8.0f}  {'ok' if per_300k < TARGET_MB_300K else 'MISSED'}")
        print(f"{'  time to write the recording (s)':52s} {'':12s} {seconds:13.1f}")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_viz"))
