"""MPPI with the simulated hand as its model: time per control step against the 100 ms period.

Each sample costs a simulator rollout of the horizon, so the sampling MPC on
the sim is bounded by simulator steps per second. Prints ms per step for the
default sample count alone (the baseline, measured in this run), for more
samples, and for the same samples spread over a local process pool
(`controller.options: {workers: K}`), from the start of a shipped scenario.

    python benchmarks/bench_mppi_sim.py
    python benchmarks/bench_mppi_sim.py --scenario cyl35_slot_left --samples 8,32 --workers 1,2,4 --steps 5
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from handplan.stopping import run_script


def step_ms(scenario, samples: int, workers: int, steps: int) -> float:
    from handplan.control.mppi import MPPIController
    from handplan.control.reference import Reference
    from handplan.dynamics import SimModel
    from handplan.scenario_start import scenario_start

    import numpy as np

    _, first, row = scenario_start(scenario)
    goal = np.asarray(scenario.goal.position, dtype=float)
    line = row[:2] + np.linspace(0.0, 1.0, 31)[:, None] * (goal - row[:2])
    ctrl = MPPIController(SimModel(scenario.profile(), scenario.hand), Reference(line, np.zeros((30, 2))),
                          horizon=scenario.controller.horizon, goal=scenario.goal, samples=samples, workers=workers)
    try:
        ctrl.reset(row, first)
        ctrl.act(row, 0)  # warm-up (the pool's workers start here)
        times = []
        for step in range(1, steps + 1):
            t0 = time.perf_counter()
            ctrl.act(row, step)
            times.append(time.perf_counter() - t0)
    finally:
        ctrl.close()
    return 1e3 * statistics.median(times)


def main() -> None:
    from handplan.control.mppi import SIM_SAMPLES
    from handplan.scenario import load_scenario

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="cyl35_pocket")
    ap.add_argument("--samples", default=f"{SIM_SAMPLES},32", help="comma-separated sample counts")
    ap.add_argument("--workers", default="1,2", help="comma-separated pool sizes")
    ap.add_argument("--steps", type=int, default=5, help="timed control steps per setting")
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    base = step_ms(sc, SIM_SAMPLES, 1, args.steps)
    print(f"{args.scenario}, horizon {sc.controller.horizon}: ms per MPPI step (median of {args.steps})")
    print(f"  baseline: {SIM_SAMPLES} samples, no pool: {base:.0f} ms (period 100 ms)")
    for n in (int(v) for v in args.samples.split(",")):
        for w in (int(v) for v in args.workers.split(",")):
            ms = step_ms(sc, n, w, args.steps)
            print(f"  {n:4d} samples, {w} worker(s): {ms:6.0f} ms  ({ms / base:.2f}x the baseline)")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_mppi_sim"))
