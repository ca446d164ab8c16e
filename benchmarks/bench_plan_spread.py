"""How sure the model is where a mean plan passes an obstacle: along a mean plan of a drop-prone
scenario, every `--window` steps, the object's position, the calibrated position spread the model
predicts over those steps (what the robust planner's belief holds after `feedback` steps) and how
near the plan passes the obstacles.

A robust plan needs, at P(collision) <= 0.05 per state, roughly 1.6 spreads between the belief's mean
and an obstacle; where the mean plan passes nearer than that the robust planner looks elsewhere, and
finds nothing when there is nowhere else (`cyl35_over_post`).

    python benchmarks/bench_plan_spread.py cyl35_over_post
    python benchmarks/bench_plan_spread.py cyl35_narrow_gap --window 10

The object's model and gate are the drop-prone benchmark's (`bench_drop_prone.py`), cached in its cache
folder (built on first use: a few minutes).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from handplan.bench.drop_prone import (DEFAULT_CACHE, DEFAULT_ROBUST, DropProneConfig, benchmark_scenario, ensemble_for,
                                       gate_for, make_plans)
from handplan.dynamics.loading import load_model
from handplan.errors import InputError
from handplan.geometry import CollisionChecker
from handplan.scenario import DROP_PRONE_DIR, load_scenario
from handplan.stopping import check, run_script

CLEARANCES = (0.5, 1.0, 2.0, 3.0, 4.0)  # mm: the distances the plan's nearness to obstacles is told in


def nearness(checkers, x: float, y: float, angle: float) -> str:
    """The smallest of CLEARANCES within which the profile at (x, y, angle) comes to an obstacle."""
    for c, checker in zip(CLEARANCES, checkers):
        if checker.collides(x, y, angle):
            return f"< {c:g}"
    return f">= {CLEARANCES[-1]:g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("scenario", help="a drop-prone scenario's name, e.g. cyl35_over_post")
    ap.add_argument("--window", type=int, default=DEFAULT_ROBUST.feedback,
                    help=f"steps per spread (default {DEFAULT_ROBUST.feedback}, the robust rows' "
                         "feedback)")
    ap.add_argument("--seed", type=int, default=0, help="the mean plan's seed (default 0)")
    ap.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help=f"models and gates (default {DEFAULT_CACHE})")
    args = ap.parse_args(argv)
    path = DROP_PRONE_DIR / f"{args.scenario}.yaml"
    if not path.exists() or args.window < 1:
        raise InputError("scenario/--window", None, f"expected a drop-prone scenario name and a positive window, "
                                                     f"got {args.scenario!r} and {args.window}")
    sc = load_scenario(path)
    if not sc.obstacles:
        raise InputError(str(path), "obstacles", "the scenario has no obstacle to pass")
    config = DropProneConfig()
    obj = sc.profile().name
    model_file = ensemble_for(obj, args.cache, config)
    sc = benchmark_scenario(sc, model_file, gate_for(obj, args.cache, config))
    p = make_plans(sc, "mean", 1, seed=args.seed)[0]
    model = load_model(model_file)
    checkers = [CollisionChecker(sc.profile(), sc.obstacles, clearance=c) for c in CLEARANCES]
    print(f"{sc.name}: mean plan of {len(p.actions)} steps ({'exact' if p.exact else 'approximate'}), model "
          f"{model_file.name} (variance scale {model.variance_scale:.3g}); spread over {args.window} steps")
    print(f"{'steps':>11}  {'x (mm)':>7} {'y (mm)':>7}  {'spread (mm)':>11}  plan to the obstacles (mm)")
    states, actions = p.states, p.actions
    for i in range(0, len(actions) - args.window + 1, args.window):
        check()
        j = i + args.window
        dist = model.rollout_dist(states[i:i + 1], actions[None, i:j], states[:1])
        sigma = float(np.sqrt(np.trace(dist.position_cov()[0, -1]) / 2))  # per axis
        x, y, angle = (float(v) for v in states[j, :3])
        near = nearness(checkers, x, y, angle if np.isfinite(angle) else 0.0)
        print(f"{i:>5d}-{j:<5d}  {x:7.1f} {y:7.1f}  {sigma:11.2f}  {near}")
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_plan_spread"))
