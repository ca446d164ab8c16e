"""Plan a within-hand manipulation scenario with OMPL (kinodynamic planning).

The planning state is the object's pose in the hand; the propagator is the
scenario's model (the simulated hand when it names none, so this works on a
fresh install), or --model. Planners: rrt, kpiece, est (OMPL's control-based
RRT, KPIECE1, EST) and sst (Stable Sparse RRT, handplan's own OMPL planner:
OMPL 2.0.1's Python bindings cannot construct theirs). The plan file
(--out) is what `handplan track` replays.

examples:
  handplan plan scenarios/cyl35_slot_left.yaml
  handplan plan scenarios/cyl35_slot_left.yaml --out plan.json --verify
  handplan plan cyl30_slot_right --planner sst --time 20 --seed 3 --json
  handplan plan scenarios/tri50_hole_right.yaml --model models/cyl35_nn.npz --out plan.json
  handplan plan scenarios/poly6_slot_right.yaml --time 2 --approximate --out best.json
  handplan plan scenarios/cyl35_slot_left.yaml --model models/cyl35_nn.npz --robust --out robust.json
  handplan plan scenarios/cyl35_pocket.yaml --out plan.json --rerun plan.rrd   (then: handplan view plan.rrd)
  handplan plan scenarios/cyl35_pocket.yaml --benchmark --runs 10 --planners rrt,sst --log cyl35_pocket.log
  handplan plan scenarios/cyl35_pocket.yaml --benchmark --runs 20 --workers 2 --model models/cyl35_nn.npz
  handplan plan scenarios/cyl35_pocket.yaml --benchmark --runs 50 --executor ray=auto --time 30

--benchmark runs every planning run as one task of --executor (a local
process pool of --workers processes, default 1, or Ray), each in a fresh
process seeded with the scenario's seed (or --seed) plus the run index, and
writes one OMPL benchmark log of all runs (readable by
ompl_benchmark_statistics.py). Whichever executor, the same runs, planners
and seeds; a run that solves before its budget gives the same plan; times,
and runs that end at the budget, depend on the machine.

Exit status: 0 when the plan reaches the goal, 1 when no solution was found
within the budget (with --approximate the closest plan is still written),
2 on bad input, 130 when interrupted (Ctrl-C stops planning and writes the
best plan so far to --out). A bare scenario name (cyl35_pocket) is looked up
among the scenarios shipped inside the package (handplan/scenarios/), so it
works from any folder and from an installed wheel.
"""

from __future__ import annotations

import json
import sys

from handplan.argtypes import MAX_RUNS, count, number, seed
from handplan.dynamics import load_model
from handplan.dynamics.coverage import coverage_warnings
from handplan.errors import InputError
from handplan.commands._flags import add_executor_arguments, executor_from_args
from handplan.executor import checked_spec
from handplan.jsonable import summary_default
from handplan.outputs import check_output, save_or_keep
from handplan.scenario import load_scenario

# handplan.planners (OMPL, and scipy through the failure gate: about 0.4 s) and handplan.viz are imported by
# the functions that use them: `handplan --help` builds every command's parser and pays for what command
# modules import at the top

NAME = "plan"
HELP = "plan a scenario with OMPL (rrt, kpiece, est, sst) on the sim or a learned model"


def add_arguments(p) -> None:
    p.add_argument("scenario", metavar="SCENARIO.yaml", help="scenario file (or the name of a shipped scenario)")
    p.add_argument("--planner", choices=("rrt", "kpiece", "est", "sst"),
                   help="planner (default: the scenario's, else rrt)")
    p.add_argument("--model", metavar="sim|MODEL", help="propagator: sim (the simulated hand) or a model file "
                                                        "(default: the scenario's model, else sim)")
    p.add_argument("--time", type=number(above=0), metavar="S", help="time budget in seconds (default: the scenario's)")
    p.add_argument("--seed", type=seed, metavar="N", help="random seed (default: the scenario's)")
    p.add_argument("--controls", choices=("discrete", "continuous"),
                   help="control set: the 8 discrete actions or continuous [-1.5, 1.5]^2 (default: the scenario's)")
    p.add_argument("--robust", action="store_true",
                   help="plan in belief space under the model's predictive distribution (an NN ensemble): "
                        "every state's P(collision) at most planner.robust.collision (default 0.05), the goal "
                        "reached with P at least planner.robust.goal (0.9); the scenario's planner.robust sets "
                        "the bounds")
    p.add_argument("--out", metavar="plan.json", help="write the plan here")
    p.add_argument("--approximate", action="store_true",
                   help="when no plan reaches the goal, still write the closest one (exit status stays 1)")
    p.add_argument("--verify", action="store_true",
                   help="replay the plan open-loop in the sim and report predicted-vs-simulated error")
    p.add_argument("--rerun", metavar="TARGET", help="log the scenario, the planner's tree and the plan to rerun: "
                                                     "FILE.rrd, spawn or connect[=ADDR]")
    p.add_argument("--benchmark", action="store_true", help="benchmark planners instead of planning once")
    p.add_argument("--runs", type=count(1, MAX_RUNS), default=10, metavar="N",
                   help=f"--benchmark: runs per planner (default 10; at most {MAX_RUNS})")
    p.add_argument("--planners", metavar="LIST", help="--benchmark: comma-separated planners "
                                                      "(default rrt,kpiece,est,sst)")
    p.add_argument("--log", metavar="FILE.log", help="--benchmark: OMPL benchmark log to write "
                                                     "(default SCENARIO_benchmark.log)")
    add_executor_arguments(p)  # --benchmark: --executor local|ray[=ADDRESS] and --workers K
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def run(args) -> int:
    if args.time is not None and not args.time > 0:
        raise InputError("--time", None, f"expected a positive number of seconds, got {args.time:g}")
    if args.out is not None:
        check_output(args.out)  # before planning, not after
    scenario = load_scenario(args.scenario)
    if args.rerun and not args.benchmark:
        from handplan.viz.target import parse_target

        parse_target(args.rerun)  # a bad target fails now, not after planning
    if args.benchmark:
        if args.robust:
            raise InputError("--robust", None, "applies to one plan; for --benchmark set planner.robust in the "
                                               "scenario")
        return _benchmark(args, scenario)
    if args.runs != 10 or args.planners or args.log or args.executor != "local" or args.workers is not None:
        raise InputError("--runs/--planners/--log/--executor/--workers", None, "only apply with --benchmark")
    return _plan(args, scenario)


def _plan(args, scenario) -> int:
    from handplan.progress import progress_bar

    from handplan.planners import plan, verify_plan

    budget = args.time if args.time is not None else scenario.planner.time
    spec = args.model or scenario.model
    learned = None
    if str(spec) != "sim":
        learned = load_model(spec)
    warnings = coverage_warnings(learned, goal=scenario.goal.position) if learned is not None else []
    _warn(warnings)
    with progress_bar(total=round(budget, 1), unit="s", desc=f"plan {scenario.name}") as bar:
        result = plan(scenario, model=args.model, planner=args.planner, time=args.time, seed=args.seed,
                      controls=args.controls, progress=lambda t, b: bar.update_to(round(min(t, b), 1)),
                      robust=True if args.robust else None)
        bar.update_to(round(min(result.solve_time, budget), 1))  # where the search ended, however quickly
        bar.finish(f"{result.status} in {result.solve_time:.1f} s")
    if learned is not None:
        late = coverage_warnings(learned, path=result.positions)
        _warn(late)
        warnings += late
    summary = result.summary()
    summary["warnings"] = warnings
    summary["time_budget"] = result.time_budget
    summary["stats"] = result.stats
    wrote = None
    if args.out and (result.exact or args.approximate or result.status == "interrupted"):
        save_or_keep(args.out, result.save)
        wrote = args.out
    summary["out"] = wrote
    verification = None
    if args.verify:
        verification = verify_plan(result, scenario)
        summary["verify"] = verification
    rerun = None
    if args.rerun:
        rerun = _rerun(args.rerun, result, scenario)
        summary["rerun"] = rerun
    if args.json:
        json.dump(summary, sys.stdout, default=summary_default)
        print()
    else:
        _print_summary(result, scenario, wrote, verification, rerun, args)
    if result.exact:
        return 0
    return 130 if result.status == "interrupted" else 1


def _warn(lines) -> None:
    for line in lines:
        print(f"handplan plan: warning: {line}", file=sys.stderr)


def _print_summary(result, scenario, wrote, verification, rerun, args) -> None:
    s = result.summary()
    kind = {"exact": "exact solution", "approximate": "approximate (no solution within budget)",
            "interrupted": "interrupted (best plan so far)"}[result.status]
    if s["p_fail_total"] is None:
        pf = "n/a (no failure gate)"
    elif s["p_fail_max"] is None:
        pf = "0 (no steps)"
    else:
        pf = f"per step max {s['p_fail_max']:.3f}, mean {s['p_fail_mean']:.4f}; "
        pf += (f"P(drop) over the whole plan {s['p_drop_total']:.3f} (per-step, steps taken as independent)"
               if s["p_drop_total"] is not None else
               f"over the whole plan {s['p_fail_total']:.3f} (the gate's balanced P(fail), steps taken as "
               "independent: an overestimate; retrain it with this version for a per-step P(drop))")
    print(f"plan {scenario.name}: {kind}")
    print(f"  planner {result.planner}, model {result.model}, solve time {result.solve_time:.2f} s "
          f"(budget {result.time_budget:g} s)")
    print(f"  {result.steps} steps ({result.duration:.1f} s of motion), path length {result.path_length_mm:.1f} mm, "
          f"predicted goal error {result.predicted_goal_error_mm:.2f} mm (tolerance {scenario.goal.tolerance:g})")
    if s["predicted_goal_angle_error"] is not None:
        print(f"  predicted orientation error {s['predicted_goal_angle_error']:.3f} rad "
              f"(tolerance {scenario.goal.angle_tolerance:g})")
    print(f"  predicted failure probability: {pf}")
    belief = result.stats.get("belief")
    if belief is not None:
        drop = "" if belief["p_no_drop"] is None else f", P(no drop) {belief['p_no_drop']:.3f}"
        b = belief["bounds"]
        print(f"  belief ({belief['model']}): P(goal) {belief['p_goal']:.2f} (at least {b['goal']:g}), "
              f"P(collision) at most {belief['p_collision_max']:.3f} per state (bound {b['collision']:g}){drop}; "
              f"final position std {belief['final_position_std_mm']:.2f} mm")
    if verification is not None:
        v = verification
        end = "reached the goal" if v["sim_reached_goal"] else (
            f"failed ({v['sim_failure']})" if v["sim_failure"] else f"missed the goal by {v['sim_goal_error_mm']:.1f} mm")
        if v["sim_reached_goal"] and not result.exact:
            end += (f", though the planning model predicted it would end {result.predicted_goal_error_mm:.2f} mm "
                    "from the goal centre, outside the goal (so the plan is no solution)")
        print(f"  open-loop replay in the sim: {v['steps_replayed']}/{v['steps_planned']} steps, "
              f"predicted-vs-simulated error max {v['max_error_mm']:.2f} mm, final {v['final_error_mm']:.2f} mm"
              + (f" ({v['continuous_max_error_mm']:.2f} mm max stepping on without the planner's restores)"
                 if result.restored else "") + "; "
              f"the sim {end}" + (f", touching obstacles on {v['sim_collision_steps']} steps"
                                  if v["sim_collision_steps"] else ""))
    if wrote:
        note = "" if result.exact else " (the closest plan found, not a solution)"
        print(f"  wrote {wrote}{note}")
    elif args.out:
        replayed = verification is not None and verification["sim_reached_goal"]
        print(f"  no solution within budget: {args.out} not written (pass --approximate to keep the closest plan"
              + (", which the sim's replay takes into the goal)" if replayed else ")"))
    if rerun:
        where = f"wrote {rerun['file']}" if "file" in rerun else f"sent to the viewer ({rerun['target']})"
        print(f"  rerun: {where}: scenario, tree of {rerun['tree_nodes']} steps, plan of {result.steps} steps")


def _rerun(target: str, result, scenario) -> dict:
    """The scenario, the planner's tree and the plan (played on the step timeline) to rerun."""
    from handplan.viz import record_plan

    return record_plan(result, scenario, target)


def _benchmark(args, scenario) -> int:
    from handplan.progress import progress_bar

    from handplan.planners.benchmark import format_table, parse_planners, prepare_benchmark, run_prepared

    if args.runs < 1:
        raise InputError("--runs", None, f"expected a positive count, got {args.runs}")
    if args.out or args.verify or args.approximate or args.planner or args.rerun:
        raise InputError("--benchmark", None, "does not combine with --out, --verify, --approximate, --planner "
                                              "or --rerun (use --planners)")
    checked_spec(args.executor, args.workers)  # a bad --executor or --workers fails before anything runs
    planners = parse_planners(args.planners)
    log = check_output(args.log or f"{scenario.name}_benchmark.log", "--log")
    # a bad model or start fails here, before any worker starts
    job = prepare_benchmark(scenario, model=args.model, planners=planners, runs=args.runs, time=args.time,
                            seed=args.seed, controls=args.controls)
    with executor_from_args(args) as ex, \
            progress_bar(total=args.runs * len(planners), unit="run", desc=f"benchmark {scenario.name}") as bar:
        summary = run_prepared(job, executor=ex, log=log, progress=bar.update_to)
    if args.json:
        json.dump(summary, sys.stdout, default=summary_default)
        print()
    else:
        print(format_table(summary))
    return 0
