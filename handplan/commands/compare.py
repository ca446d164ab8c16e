"""Compare controllers on scenarios: the reference's evaluation of tracking.

For each scenario: --paths plans (test paths, the scenario's planner with
successive seeds), --trials runs of each with a perturbed start (the grasp's
jitter) and, in the sim, perturbed hand parameters (--hand-noise, relative),
every controller on the same perturbed hand. `+gate` after a controller's
name runs it with the failure gate (the scenario's, or --gate), `+recover`
with stall recovery, `+adapt` with its model corrected online from what it
observes (--adapt-window, --adapt-forgetting, --adapt-threshold,
--adapt-terms tune it).
--drift STEP:FRACTION[:PARAM,...] changes every simulated hand mid-run (at
applied step STEP, the named parameters scaled by 1 + FRACTION: tendon,
stiffness, damping, friction, each optionally ending in 1 or 2 for that
actuator's finger only; default tendon). The table per scenario x
controller: tracking RMSE (time-indexed against the plan, and to the nearest
point of the path; medians over runs), goal error, success %, drops, steps,
one-step prediction error of the applied actions (after the drift too, and
re-identifications of +adapt controllers), compute per step; written to
--out as compare.md, compare.csv, compare.json (with every run) and
compare.png (a panel per scenario x controller: obstacles, start, goal, the
plans and every trial, the success rate, RMSE and drops in its legend).
--robust plans in belief space, as `plan --robust` does (the scenario's
planner.robust bounds, else P(collision) <= 0.05 per state and P(goal) >=
0.9); a robust plan that misses its bounds within the budget is run as the
closest plan found, and compare says how many did (every run records
plan_exact and plan_robust in compare.json).
Before it starts it says what it will cost (runs, plans, about how long).
Ctrl-C (or SIGTERM, SIGHUP) stops it after the run under way (again: at
once) and writes the table of the finished runs, with compare_resume.json
beside it: the same command then resumes from the next run.

examples:
  handplan compare scenarios/cyl35_pocket.yaml --controllers carrot,open-loop --trials 3 --paths 2
  handplan compare scenarios/*.yaml --model models/nn_{object}.npz --controllers carrot,mpc,mppi,open-loop
  handplan compare scenarios/poly10_hole_right.yaml --controllers carrot,carrot+gate --gate models/gate.npz
  handplan compare cyl35_slot_left --controllers carrot,mppi --trials 10 --paths 10 --out results/ --json
  handplan compare cyl35_pocket --controllers carrot,carrot-paced --trials 2 --paths 1 --rerun runs.rrd
  handplan compare cyl35_slot_left --model models/cyl35_ensemble.npz --controllers carrot,mppi --robust
  handplan compare scenarios/*.yaml --model models/nn_{object}.npz --executor ray --workers 8
  handplan compare cyl35_slot_left --model models/cyl35_nn.npz --controllers carrot,carrot+adapt,mppi,mppi+adapt \\
      --drift 60:-0.5:tendon

--model may contain {object}, replaced by each scenario's object name (one
model per object). Without --model the controllers predict with the
scenario's model (the simulated hand when it names none) and the plans are
made with it too (--plan-model to plan with another).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from pathlib import Path

from handplan import stopping

from handplan.argtypes import MAX_TRIALS, count, number, seed
from handplan.commands._flags import (adapt_options, add_adapt_arguments, add_drift_argument, add_executor_arguments,
                                      executor_from_args)
from handplan.control.drift import parse_drift
from handplan.errors import InputError
from handplan.jsonable import finite
from handplan.outputs import check_output, check_output_folder, save_or_keep
from handplan.scenario import RobustSpec, load_scenario

# handplan.bench.compare (planning and the failure gate: OMPL, scipy, about 0.45 s) and handplan.viz are
# imported by `run`: `handplan --help` builds every command's parser and pays for what command modules import
# at the top

#: a comparison a user can wait for: 18 runs with the sim's three controllers, a few minutes on one
#: worker (the reference's protocol, 10 paths x 10 trials, is 300 runs: about 20 min on 2 workers)
DEFAULT_PATHS, DEFAULT_TRIALS = 2, 3

NAME = "compare"
HELP = "compare controllers on scenarios (tracking RMSE, success, drops, compute)"


def add_arguments(p) -> None:
    p.add_argument("scenarios", nargs="+", metavar="SCENARIO.yaml", help="scenario files or shipped names")
    p.add_argument("--controllers",
                   help="comma-separated controllers, optionally with +gate, +recover, +adapt "
                        "(default: every one the model can run: carrot,mpc,mppi,open-loop with an NN, "
                        "carrot,mppi,open-loop with the sim)")
    p.add_argument("--trials", type=count(1, MAX_TRIALS), default=DEFAULT_TRIALS, metavar="N",
                   help=f"trials per path (default {DEFAULT_TRIALS}; the reference's protocol: 10; at most {MAX_TRIALS})")
    p.add_argument("--paths", type=count(1, MAX_TRIALS), default=DEFAULT_PATHS, metavar="N",
                   help=f"plans (test paths) per scenario (default {DEFAULT_PATHS}; the reference's protocol: 10; at "
                        f"most {MAX_TRIALS})")
    p.add_argument("--model", metavar="sim|MODEL", help="the controllers' model; {object} is replaced by the "
                                                        "scenario's object (default: the scenario's model)")
    p.add_argument("--plan-model", metavar="sim|MODEL", help="model to plan with (default: --model)")
    p.add_argument("--plan-time", type=number(above=0), metavar="S", help="planning budget per path (default: the scenario's)")
    p.add_argument("--gate", metavar="FILE", help="failure classifier for +gate controllers (default: the scenario's)")
    p.add_argument("--robust", action="store_true",
                   help="plan in belief space (the scenario's planner.robust bounds, else P(collision) <= 0.05, "
                        "P(goal) >= 0.9; needs a model with a predictive distribution), as plan --robust")
    p.add_argument("--hand-noise", type=number(0, 1), default=0.05, metavar="F", help="relative noise on the sim's hand parameters "
                                                                  "(default 0.05; 0 for none)")
    p.add_argument("--seed", type=seed, default=0, metavar="N", help="seed of the trials' noise (default 0)")

    add_drift_argument(p, "every simulated hand's")
    add_adapt_arguments(p, flag=False)
    p.add_argument("--rerun", metavar="TARGET", help="record every run: FILE.rrd (one file per run, "
                                                     "FILE_<scenario>_<controller>_p<k>_t<j>.rrd), spawn or connect[=ADDR]")
    p.add_argument("--out", default="compare_out", metavar="DIR", help="output folder (default compare_out)")
    add_executor_arguments(p)
    p.add_argument("--json", action="store_true", help="print the table as JSON on stdout")


def run(args) -> int:
    from handplan.progress import progress_bar

    from handplan.bench.compare import (RESUME_FILE, cost_line, format_markdown, load_resume, parse_controllers,
                                        resolve_controllers, run_compare, write_outputs)

    controllers = None if args.controllers is None else parse_controllers(args.controllers)
    drift = None if args.drift is None else parse_drift(args.drift)
    adapt = adapt_options(args, any("adapt" in c.split("+")[1:] for c in controllers or ()), "a +adapt controller")
    if args.trials < 1 or args.paths < 1:
        raise InputError("--trials/--paths", None, f"expected positive counts, got {args.trials} and {args.paths}")
    if args.hand_noise < 0:
        raise InputError("--hand-noise", None, f"expected a non-negative fraction, got {args.hand_noise}")
    if args.plan_time is not None and not args.plan_time > 0:
        raise InputError("--plan-time", None, f"expected a positive number of seconds, got {args.plan_time}")
    out = check_output_folder(args.out)  # before the runs, not after them
    for ext in ("md", "csv", "json", "png"):
        check_output(out / f"compare.{ext}")
    scenarios = [load_scenario(s) for s in args.scenarios]
    if args.robust:  # every plan in belief space: the scenario's bounds, else the defaults
        scenarios = [dataclasses.replace(sc, planner=dataclasses.replace(sc.planner, robust=sc.planner.robust
                                                                         or RobustSpec())) for sc in scenarios]
    if args.rerun:
        from handplan.viz.target import parse_target

        parse_target(args.rerun)  # a bad target fails now, not after the first run

    # every controller checked against its model before anything is planned
    chosen = [resolve_controllers(controllers, sc, _per_object(args.model, sc)) for sc in scenarios]
    total = args.trials * args.paths * sum(len(c) for c in chosen)
    key = _resume_key(args, scenarios, chosen, drift, adapt)
    resume_file = out / RESUME_FILE
    plans, finished = load_resume(resume_file, key) if resume_file.exists() else ({}, {})
    results = None
    with executor_from_args(args) as ex:
        print(cost_line(scenarios, chosen, args.paths, args.trials, ex.workers, args.plan_time, len(finished),
                        plans), file=sys.stderr)
        with progress_bar(total=total, unit="run", desc="compare") as bar:
            done = 0
            for sc, names in zip(scenarios, chosen):
                model = _per_object(args.model, sc)
                res = run_compare([sc], names, trials=args.trials, paths=args.paths, model=model,
                                  plan_model=_per_object(args.plan_model, sc), gate_file=args.gate,
                                  hand_noise=args.hand_noise, seed=args.seed, plan_time=args.plan_time,
                                  rerun=args.rerun, executor=ex, drift=drift, adapt=adapt,
                                  plans={sc.name: plans[sc.name]} if sc.name in plans else None,
                                  finished=finished, progress=lambda d, t, base=done: _ran(bar, base + d),
                                  plan_progress=lambda name, k, n, t, b: _planning(bar, name, k, n, t, b))
                done += len(res.runs)
                missed = sum(not p.exact for p in res.plans.get(sc.name, ()))
                if args.robust and missed:
                    print(f"compare: {sc.name}: {missed} of {args.paths} robust plans missed their bounds within "
                          f"the budget; their runs track the closest plan found", file=sys.stderr)
                results = res if results is None else _merge(results, res)
                if res.stopped:
                    bar.finish(f"stopped after {done} of {total} runs")
                    break
    if results.stopped:
        _keep_stopped(results, out, resume_file, key, done, total)
    wrote: dict = {}
    save_or_keep(out, lambda folder: wrote.update(write_outputs(results, folder)))
    resume_file.unlink(missing_ok=True)  # done: nothing left to resume
    if args.json:
        json.dump({"table": finite(results.table), "outputs": wrote}, sys.stdout)
        print()
    else:
        print(format_markdown(results.table), end="")
        print(f"wrote {', '.join(wrote.values())}")
    return 0


def _keep_stopped(results, out, resume_file, key, done: int, total: int):
    """A stopped comparison: the table of its finished runs, and what the same command resumes from."""
    from handplan.bench.compare import save_resume, write_outputs

    with stopping.protected():  # a later signal does not cut these writes short
        if results.runs:
            save_or_keep(out, lambda folder: write_outputs(results, folder))
        if results.plans:
            save_resume(results, resume_file, key)
    what = (f"the table of the {done} finished runs of {total} in {out}/compare.md (.csv, .json, .png)"
            if results.runs else f"no run had finished, nothing written to {out}")
    resumes = "; the same command resumes from the next run" if results.plans else ""
    raise stopping.StopRequested(stopping.last_signal(), kept=what + resumes)


def _resume_key(args, scenarios, chosen, drift, adapt) -> dict:
    """The arguments that decide a comparison's runs (its executor and outputs do not)."""
    return {"scenarios": [[sc.name, _file_digest(sc.source)] for sc in scenarios], "controllers": chosen,
            "trials": args.trials, "paths": args.paths, "model": args.model, "plan_model": args.plan_model,
            "plan_time": args.plan_time, "gate": args.gate, "hand_noise": args.hand_noise, "seed": args.seed,
            "drift": args.drift, "adapt": adapt, "rerun": args.rerun, "robust": args.robust}


def _file_digest(path: str) -> str | None:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def _planning(bar, name, k, n, elapsed, budget) -> None:
    if elapsed is None:
        bar.set_postfix_str(f"{name}: {n} plan{'s' if n > 1 else ''} made, running the trials")
    else:
        bar.set_postfix_str(f"{name}: planning path {k + 1}/{n}, {min(elapsed, budget):.0f}/{budget:.0f} s")


def _ran(bar, done: int) -> None:
    bar.set_postfix_str("")
    bar.update_to(done)


def _per_object(spec, scenario):
    if spec is None or "{object}" not in spec:
        return spec
    return spec.replace("{object}", scenario.profile().name)


def _merge(a, b):
    a.runs += b.runs
    a.table += b.table
    a.tracks.update(b.tracks)
    a.references.update(b.references)
    a.scenarios.update(b.scenarios)
    a.plans.update(b.plans)
    a.stopped = a.stopped or b.stopped
    return a
