"""The drop-prone benchmark: mean and robust plans, with and without the failure gate, side by side.

On the drop-prone scenarios (`scenarios/drop_prone/`), with a learned NN ensemble per object
trained on a fixed modest sim dataset (--transitions shoot transitions, seed 0; its variance scale
fitted on sim validation paths) and a failure classifier (the gate) trained on sim long-hold data,
both cached under --cache: --paths plans per scenario and plan kind (mean, robust), each tracked on
the simulated hand with perturbed parameters (--hand-noise, as `handplan compare --hand-noise`) in
--trials runs per cell split over the plans, the same hands for every row. Rows:

  R1 mean plan + carrot
  R2 mean plan + carrot + gate
  R3 robust plan + carrot
  R4 robust plan + MPPI (each sample through one ensemble member) + gate

and with --ablation R5, R6: R1 and R3 with the trackers' clearance (1 mm by default) off.

Prints, per row over every scenario: success % (goal reached, no drop, no obstacle touched), drops,
runs touching an obstacle, hand stops (actuator or load limit), exact plans and the mean planning
time; then per scenario. See `handplan/bench/drop_prone.py` for the details.

    python benchmarks/bench_drop_prone.py                                   # 20 trials per cell
    python benchmarks/bench_drop_prone.py --trials 4 --json drop_prone.json
    python benchmarks/bench_drop_prone.py --scenarios cyl35_open_high,elp40_tilt_right --trials 2 --paths 1
    python benchmarks/bench_drop_prone.py --trials 20 --paths 4 --ablation  # with R5, R6
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from handplan.bench.drop_prone import (ABLATION_ROWS, DEFAULT_CACHE, DEFAULT_ROBUST, ROWS, DropProneConfig, benchmark_scenario,
                                       ensemble_for, format_cells, format_table, gate_for, make_plans, run_cell,
                                       summarize)
from handplan.errors import InputError
from handplan.executor import get_executor
from handplan.scenario import DROP_PRONE_DIR, RobustSpec, drop_prone_scenarios, load_scenario
from handplan.stopping import StopRequested, run_script



def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--scenarios", help="comma-separated drop-prone scenario names (default: all)")
    ap.add_argument("--trials", type=int, default=20, help="runs per cell (scenario x row), split over the plans "
                                                           "(default 20)")
    ap.add_argument("--paths", type=int, default=2, help="plans per scenario and plan kind (default 2)")
    ap.add_argument("--hand-noise", type=float, default=0.1, help="relative hand perturbation (default 0.1)")
    ap.add_argument("--plan-time", type=float, help="planning budget per plan, s (default: the scenario's)")
    ap.add_argument("--transitions", type=int, default=DropProneConfig.transitions,
                    help=f"shoot transitions per object for the ensemble (default {DropProneConfig.transitions})")
    ap.add_argument("--collision", type=float, default=DEFAULT_ROBUST.collision, help="robust: P(collision) bound")
    ap.add_argument("--goal", type=float, default=DEFAULT_ROBUST.goal, help="robust: P(goal) required")
    ap.add_argument("--drop", type=float, default=DEFAULT_ROBUST.drop,
                    help="robust: P(drop over the plan) bound, from the gate's per-step P(drop) (needs --plan-gate; "
                         "default none)")
    ap.add_argument("--feedback", type=int, default=DEFAULT_ROBUST.feedback,
                    help=f"robust: the belief restarts from its mean every this many steps (default "
                         f"{DEFAULT_ROBUST.feedback})")
    ap.add_argument("--plan-gate", action="store_true", help="the planners refuse what the gate refuses too")
    ap.add_argument("--seed", type=int, default=0, help="seed of the hands' noise (default 0)")
    ap.add_argument("--cache", type=Path, default=DEFAULT_CACHE,
                    help=f"models, gates and data (default {DEFAULT_CACHE})")
    ap.add_argument("--workers", type=int, default=2, help="processes for the plans and the runs (default 2)")
    ap.add_argument("--json", metavar="FILE", help="write the table and every cell here")
    ap.add_argument("--ablation", action="store_true",
                    help="also the carrot rows with the trackers' clearance off (what the clearance adds)")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.paths < 1 or args.trials % args.paths:
        raise InputError("--trials/--paths", None, f"expected positive counts with --trials a multiple of --paths, "
                                                   f"got {args.trials} and {args.paths}")
    files = ([DROP_PRONE_DIR / f"{n.strip()}.yaml" for n in args.scenarios.split(",") if n.strip()]
             if args.scenarios else drop_prone_scenarios())
    scenarios = [load_scenario(f) for f in files]
    config = DropProneConfig(transitions=args.transitions, workers=args.workers)
    if args.drop is not None and not (0.0 < args.drop < 1.0 and args.plan_gate):
        raise InputError("--drop", None, f"expected a probability in (0, 1) with --plan-gate (the planner must see "
                                         f"the gate to add up its P(drop)), got {args.drop}")
    rows = ROWS + (ABLATION_ROWS if args.ablation else ())
    robust = RobustSpec(collision=args.collision, goal=args.goal, drop=args.drop, feedback=args.feedback)
    t_all = time.perf_counter()
    cells, plan_seconds, stop = [], 0.0, None
    try:
        with get_executor("local", args.workers) as ex:
            for sc in scenarios:
                obj = sc.profile().name
                sc = benchmark_scenario(sc, ensemble_for(obj, args.cache, config), gate_for(obj, args.cache, config))
                t0 = time.perf_counter()
                plans = {kind: make_plans(sc, kind, args.paths, robust, args.plan_time, plan_gate=args.plan_gate,
                                          executor=ex) for kind in ("mean", "robust")}
                plan_seconds += time.perf_counter() - t0
                for row in rows:
                    cell = run_cell(sc, row, plans[row.plan], args.trials // args.paths, args.hand_noise, args.seed,
                                    ex)
                    cells.append(cell)
                    print(f"  {sc.name:<18} {row.label:<42} success {cell['success']}/{cell['runs']}, drops "
                          f"{cell['drops']}, contacts {cell['contacts']}, plans {cell['plans_exact']}/{cell['plans']} "
                          f"exact, {cell['plan_time_s']:.1f} s", file=sys.stderr, flush=True)
    except StopRequested as exc:  # the table of the cells that finished, then the stop's exit status
        stop = exc
        stop.kept = f"the table holds the {len(cells)} cells that finished"
    summary = summarize(cells, rows)
    print(f"drop-prone benchmark: {len(scenarios)} scenarios, {args.trials} runs per cell ({args.paths} plans x "
          f"{args.trials // args.paths} perturbed hands, hand noise {args.hand_noise:g}); ensembles of "
          f"{config.ensemble} x {config.hidden} on {config.transitions} sim transitions; robust: P(collision) <= "
          f"{robust.collision:g}, P(goal) >= {robust.goal:g}, P(drop) <= {robust.drop}, feedback {robust.feedback}; "
          f"gate in the planners: "
          f"{'yes' if args.plan_gate else 'no'}")
    print(format_table(summary), end="")
    print(format_cells(cells, rows), end="")
    print(f"({time.perf_counter() - t_all:.0f} s in all, {plan_seconds:.0f} s of it planning)")
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "cells": cells, "stopped": stop is not None,
                                               "args": {k: str(v) if isinstance(v, Path) else v
                                                        for k, v in vars(args).items()}}, indent=1))
    if stop is not None:
        raise stop
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_drop_prone"))
