"""MPC solve time: one control step of the CasADi MPC (horizon rollout + Jacobian, Gauss-Newton QP).

Builds the MPC for the cyl35 NN of the control benchmark (trained on sim data and cached by
benchmarks/bench_control.py, or --model), plans cyl35_slot_left with it, then times `act` along
the plan's states: median, 95th percentile and fastest call (the speed on uncontended cores when
other processes share the machine), against the target of 30 ms per solve, for each horizon and
iteration count asked; the carrot step on the same states is the baseline.

    python benchmarks/bench_mpc.py
    python benchmarks/bench_mpc.py --horizons 10,15,20 --iterations 1,2
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from handplan.stopping import run_script

TARGET_MS = 30.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="/tmp/handplan_bench/ctl_cyl35_nn_shoot100k_e60.npz")
    ap.add_argument("--scenario", default="cyl35_slot_left")
    ap.add_argument("--horizons", default="10,20")
    ap.add_argument("--iterations", default="1,2")
    ap.add_argument("--calls", type=int, default=150)
    args = ap.parse_args()

    from handplan.control import make_controller
    from handplan.control.reference import Reference
    from handplan.dynamics import load_model
    from handplan.planners import plan
    from handplan.scenario import load_scenario

    if not Path(args.model).exists():
        raise SystemExit(f"{args.model} not found: run benchmarks/bench_control.py --scenarios {args.scenario} first")
    sc = load_scenario(args.scenario)
    model = load_model(args.model)
    p = plan(sc, model=args.model, seed=0, time=10)
    ref = Reference.from_plan(p)
    rows = np.array(p.states)
    rows[:, 11:13] = np.nan_to_num(rows[:, 11:13])
    idx = np.linspace(0, len(rows) - 2, args.calls).astype(int)

    def timed(ctrl):
        ctrl.reset(rows[0], rows[0])
        times = []
        for k, i in enumerate(idx):
            t0 = time.perf_counter()
            ctrl.act(rows[i], k)
            times.append(time.perf_counter() - t0)
        t = np.array(times[5:]) * 1e3
        return np.median(t), np.percentile(t, 95), t.min()

    carrot = timed(make_controller("carrot", model, ref, sc))
    print(f"{'controller':<28}{'median ms':>10}{'p95 ms':>9}{'fastest':>9}   target")
    print(f"{'carrot (baseline)':<28}{carrot[0]:>10.2f}{carrot[1]:>9.2f}{carrot[2]:>9.2f}")
    for N in (int(v) for v in args.horizons.split(",")):
        for it in (int(v) for v in args.iterations.split(",")):
            sc_n = sc.__class__(**{**sc.__dict__, "controller": sc.controller.__class__(
                **{**sc.controller.__dict__, "horizon": N})})
            med, p95, fast = timed(make_controller("mpc", model, ref, sc_n, options={"iterations": it}))
            ok = "ok" if med <= TARGET_MS else "MISSES TARGET"
            print(f"{f'mpc N={N}, {it} GN iteration(s)':<28}{med:>10.2f}{p95:>9.2f}{fast:>9.2f}   <= {TARGET_MS:.0f} ms {ok}")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_mpc"))
