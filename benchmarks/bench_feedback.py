"""The robust planner's `feedback`, fitted: how far off a plan the carrot lets the object go on a
perturbed hand, against the spread the calibrated model predicts after L steps.

A robust plan tracked in closed loop needs a belief as wide as the tracking error, not as wide as the
model's open-loop error over the whole plan: `feedback: L` restarts the belief from its mean every L
steps. For each scenario: a mean plan on the drop-prone benchmark's ensemble of its object, tracked by
the carrot on `--trials` hands perturbed by `--hand-noise`; the 90 % quantile of the tracked positions'
distance to the plan's path (`tracking_deviation`) against the model's calibrated 90 % spread after L
steps along the plan (`plan_spread`). `fit_feedback` takes the L whose spread matches the deviations
(mean log ratio nearest 0), pooled over every scenario, and again with each object's scenarios left
out (does the L hold on an object it was not fitted on?).

    python benchmarks/bench_feedback.py
    python benchmarks/bench_feedback.py --scenarios cyl35_over_post,cyl35_narrow_gap --trials 10

Scenarios: every drop-prone one, and the shipped ones of the same objects (`--scenarios` takes
drop-prone names or scenario files). Models and gates are the drop-prone benchmark's, cached in its
folder (built on first use: a few minutes per object).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from handplan.bench.compare import run_compare
from handplan.bench.drop_prone import (
    DEFAULT_CACHE,
    DropProneConfig,
    benchmark_scenario,
    ensemble_for,
    fit_feedback,
    gate_for,
    make_plans,
    plan_spread,
    tracking_deviation,
)
from handplan.dynamics.loading import load_model
from handplan.errors import InputError
from handplan.executor import get_executor
from handplan.scenario import SCENARIO_DIR, drop_prone_scenarios, load_scenario, resolve_scenario_path
from handplan.stopping import StopRequested, check, run_script

#: shipped scenarios whose objects the drop-prone benchmark has models of (press fit is meant to touch)
SHIPPED = ("cyl35_pocket", "cyl35_slot_left", "str40_slot_left")
SHOWN = (3, 5, 10, 20)  # the L whose spreads the table shows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--scenarios", help="comma-separated names or files (default: drop-prone and shipped)")
    ap.add_argument("--trials", type=int, default=6, help="carrot runs per plan (default 6)")
    ap.add_argument("--hand-noise", type=float, default=0.1, help="relative hand perturbation (default 0.1)")
    ap.add_argument("--horizon", type=int, default=30, help="longest L considered (default 30)")
    ap.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help=f"models and gates (default {DEFAULT_CACHE})")
    ap.add_argument("--workers", type=int, default=2, help="processes for the runs (default 2)")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.horizon < 1:
        raise InputError("--trials/--horizon", None, f"expected positive counts, got {args.trials} and "
                                                     f"{args.horizon}")
    files = ([resolve_scenario_path(n.strip()) for n in args.scenarios.split(",") if n.strip()] if args.scenarios
             else list(drop_prone_scenarios()) + [SCENARIO_DIR / f"{n}.yaml" for n in SHIPPED])
    config = DropProneConfig(workers=args.workers)
    measured = []  # (object, scenario, deviation, spread)
    print("| scenario | object | plan steps | tracking deviation p90 (mm) | "
          + " | ".join(f"spread L={L} (mm)" for L in SHOWN) + " | L matching |")
    print("|---|---|---|---|" + "---|" * len(SHOWN) + "---|")
    try:
        with get_executor("local", args.workers) as ex:
            for f in files:
                sc = load_scenario(f)
                obj = sc.profile().name
                model_file = ensemble_for(obj, args.cache, config)
                sc = benchmark_scenario(sc, model_file, gate_for(obj, args.cache, config))
                plans = make_plans(sc, "mean", 1)
                res = run_compare([sc], ["carrot"], trials=args.trials, paths=1, model=sc.model,
                                  hand_noise=args.hand_noise, executor=ex, plans={sc.name: plans})
                if res.stopped:  # a plan tracked on fewer hands than asked is not measured
                    check()
                deviation = tracking_deviation(res.tracks.values(), plans[0])
                spread = plan_spread(load_model(model_file), plans[0], horizon=args.horizon)
                measured.append((obj, sc.name, deviation, spread))
                print(f"| {sc.name} | {obj} | {len(plans[0].actions)} | {deviation:.2f} | "
                      + " | ".join(f"{spread[L]:.2f}" for L in SHOWN if L <= args.horizon)
                      + f" | {fit_feedback([(deviation, spread)])} |", flush=True)
    except StopRequested as stop:  # the fit over the plans that finished, then the stop's exit status
        if measured:
            print_fit(measured)
        stop.kept = f"the table and the fit hold the {len(measured)} plans measured"
        raise
    print_fit(measured)
    return 0


def print_fit(measured) -> None:
    """The pooled fit of (object, scenario, deviation, spread) rows, and each object's left out."""
    pooled = fit_feedback([(d, s) for _, _, d, s in measured])
    print(f"\npooled over {len(measured)} plans: feedback {pooled}")
    for obj in sorted({m[0] for m in measured}):
        rest = [(d, s) for o, _, d, s in measured if o != obj]
        if not rest:
            continue
        held = [(d, s) for o, _, d, s in measured if o == obj]
        L = fit_feedback(rest)
        ratio = np.exp(np.mean([np.log(s[L] / d) for d, s in held]))
        print(f"  {obj} left out: feedback {L} from the others; on {obj}'s {len(held)} plans its spread is "
              f"{ratio:.2f} x the deviation (geometric mean)")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_feedback"))
