"""Sim-to-real calibration: sim-vs-real rollout RMSE before and after, on held-out real paths.

Calibrates the planar hand (all parameters, from the preset) on the real
validation paths of one object and hand, holding some paths out, and prints
the held-out median position RMSE at H = 100 and 400 of the uncalibrated
preset and of the calibrated hand (evaluation protocol: random start points,
the sim set to the real state, the recorded actions replayed, RMSE against
the smoothed real path; `SimModel`: the state rebuilt from the real row and
settled, the sim's motion added to the real start). Target: a 2x reduction.
Also printed: the held-out windows in which the sim failed (dropped the
object where the real hand held it, ...; scored with the positions the sim
reached) and the medians over the windows neither hand failed in, and on
the same held-out windows three baselines: the object standing still, its
last velocity kept, and each action moving it by its mean step on the
training paths (the simplest model learned from the same data).
`--fit-held-out` also fits on the held-out paths: the best this model
class reaches on them, an upper bound for any held-out figure.

    python benchmarks/bench_calibrate.py                         # cyl35, blue hand, 200 evaluations
    python benchmarks/bench_calibrate.py --hand red --start red  # the red hand's paths (mirrored frame)
    python benchmarks/bench_calibrate.py --budget 60 --params unit_angle,tendon_gain,load_scale
    python benchmarks/bench_calibrate.py --budget 300 --fit-held-out  # the model class's ceiling
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from handplan.stopping import run_script

TARGET_REDUCTION = 2.0


def main() -> None:
    from handplan.calibration.fit import calibrate, read_paths, save_calibrated_hand, split_paths, to_sim_frame
    from handplan.sim.hand_params import load_hand

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default_rum = Path(__file__).resolve().parents[2] / "shared/data/rum/validation"
    ap.add_argument("--rum-dir", default=os.environ.get("HANDPLAN_RUM_DIR", default_rum))
    ap.add_argument("--object", default="cyl35")
    ap.add_argument("--hand", default="blue", choices=("blue", "red"), help="whose real paths")
    ap.add_argument("--start", default="blue", help="starting preset or hand file (default blue)")
    ap.add_argument("--params", default="all")
    ap.add_argument("--budget", type=int, default=200)
    ap.add_argument("--method", default="auto", choices=("auto", "cmaes", "nelder-mead"))
    ap.add_argument("--sigma", type=float, default=0.15, help="initial step in unit coordinates")
    ap.add_argument("--popsize", type=int, help="CMA-ES candidates per generation")
    ap.add_argument("--load-weight", type=float, default=None, help="mm per load unit in the cost")
    ap.add_argument("--failure-cost", type=float, default=None, help="mm added per window the sim fails in")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--windows", default="100,400", help="window lengths fitted on (default 100,400)")
    ap.add_argument("--holdout", default="4,5", help="held-out path indices (default 4,5)")
    ap.add_argument("--stride", type=int, default=100, help="steps between training windows (default 100)")
    ap.add_argument("--starts", type=int, default=50, help="held-out start points per path and horizon (default 50)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--balance", action="store_true",
                    help="weigh each window length by the preset's cost on it (relative gains count alike)")
    ap.add_argument("--fit-held-out", action="store_true",
                    help="fit on the held-out paths too (in-sample: the model class's ceiling on them)")
    ap.add_argument("--out", help="also write the calibrated hand here")
    args = ap.parse_args()

    name = f"testpaths_{args.object}{'' if args.hand == 'blue' else '_' + args.hand}_d_v0.pkl"
    file = Path(args.rum_dir) / name
    data, mirrored = to_sim_frame(read_paths([str(file)]))
    holdout = [int(i) for i in args.holdout.split(",")]
    train, held = split_paths(data, holdout)
    note = " (mirrored into the sim frame)" if mirrored else ""
    fitting = " (fitted on too)" if args.fit_held_out else ""
    print(f"{name}: {len(train)} training paths, held out {holdout}{fitting}{note}; start {args.start}, parameters "
          f"{args.params}, search {args.method}, budget {args.budget} evaluations, {args.workers} workers")
    t0 = time.perf_counter()
    extra = {} if args.load_weight is None else {"load_weight": args.load_weight}
    if args.failure_cost is not None:
        extra["failure_cost"] = args.failure_cost
    shown = {"next": 25}

    def progress(done, budget):
        if done >= shown["next"] or done == budget:
            print(f"  {done}/{budget} evaluations, {time.perf_counter() - t0:.0f} s", flush=True)
            shown["next"] = (done // 25 + 1) * 25

    fitted = train + held if args.fit_held_out else train
    result = calibrate(fitted, args.object, args.start, args.params, holdout=held, budget=args.budget,
                       horizon=[int(h) for h in args.windows.split(",")], stride=args.stride,
                       starts_per_path=args.starts, workers=args.workers, method=args.method,
                       sigma=args.sigma, popsize=args.popsize, seed=args.seed, balance=args.balance, **extra,
                       progress=progress)
    seconds = time.perf_counter() - t0
    result.mirrored = mirrored
    before, after = result.holdout["before"], result.holdout["after"]
    fitted_on = " (fitted on them too: in-sample)" if args.fit_held_out else ""
    print(f"\nheld-out sim-vs-real rollout RMSE (median, mm){fitted_on}, {seconds:.0f} s:")
    fails, where_held = result.holdout_failures, result.holdout_held
    print(f"{'H':>5} {'preset':>8} {'calibrated':>11} {'reduction':>10} {'target':>8}   sim failed in   "
          "windows neither failed in: preset, calibrated")
    for h in sorted(after):
        (fb, n), (fa, _) = fails["before"][h], fails["after"][h]
        kept = where_held[h]
        print(f"{h:>5} {before[h]:8.2f} {after[h]:11.2f} {before[h] / after[h]:9.2f}x {TARGET_REDUCTION:7.1f}x"
              f"   {fb:3d}, {fa:3d} /{n:3d}   {kept['before']:.2f}, {kept['after']:.2f} mm "
              f"({kept['before'] / kept['after']:.2f}x, {kept['windows']} windows)")
    print_baselines(train, held, sorted(after), args.starts, args.seed)
    for key, b in result.train["before"]["by_window"].items():
        a = result.train["after"]["by_window"][key]
        print(f"training windows {key}: position {b['position_rmse_mm']:.2f} -> {a['position_rmse_mm']:.2f} mm, "
              f"loads {b['load_rmse']:.1f} -> {a['load_rmse']:.1f} units, sim failed in {b['sim_failed']} -> "
              f"{a['sim_failed']} of {a['windows']}")
    print(f"training cost {result.history[0]:.3f} -> {result.history[-1]:.3f} "
          f"(after {len(result.history) // 2} evaluations {result.history[len(result.history) // 2 - 1]:.3f})")
    print("found: " + ", ".join(f"{k} {v:.3g}" for k, v in result.values.items()))
    out = args.out or str(Path(tempfile.gettempdir()) / f"{args.object}_{args.hand}_calibrated.yaml")
    save_calibrated_hand(result, out, [str(file)])
    load_hand(out)  # the file reads back as a hand
    print(f"wrote {out}")


def print_baselines(train, held, horizons, starts: int, seed: int) -> None:
    """Baselines on the held-out windows the hands were scored on (same paths, starts and seed)."""
    from handplan.bench.evaluate import (action_mean_positions, constant_velocity_positions, rollout_errors,
                                         still_positions)

    for label, positions in (("standing still", still_positions), ("last velocity", constant_velocity_positions),
                             ("mean step per action (training paths)", action_mean_positions(train))):
        errs = rollout_errors(None, held, horizons, starts, seed, positions=positions)
        figures = ", ".join(f"H {h}: {np.median(errs.rmse[h]):.2f}" for h in horizons if h in errs.rmse)
        print(f"baseline {label}: {figures} mm")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_calibrate"))
