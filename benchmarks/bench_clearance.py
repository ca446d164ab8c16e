"""The trackers' clearance, side by side: the carrot with the sim as its model on every shipped and
drop-prone scenario, the same plan and the same perturbed hands at each clearance.

A plan keeps `planner.clearance` (0.5 mm) from the obstacles on the model it was made with; a hand
perturbed from that model strays off the path by about as much, and where the path skims a post the
tracked object touches it (a run that touches fails). The carrot's `clearance` (`control.base.CLEARANCE`
by default) sets aside actions predicted to bring the object nearer an obstacle than that. Per
scenario: one plan with the sim (the scenario's planner), then `--trials` carrot runs of it on hands
perturbed by `--hand-noise` at each of `--clearances` (the same hands for each); success (goal reached,
no drop, no obstacle touched), runs touching an obstacle and runs that dropped the object.

    python benchmarks/bench_clearance.py                                  # 0 and 1 mm, 4 runs each
    python benchmarks/bench_clearance.py --clearances 0,1,2 --trials 8 \\
        --scenarios cyl35_over_post,cyl35_over_high_post,cyl35_narrow_gap,cyl35_under_post

`--scenarios` takes drop-prone names or scenario files (shipped names too).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from handplan.bench.drop_prone import Row, make_plans, run_cell
from handplan.errors import InputError
from handplan.executor import get_executor
from handplan.scenario import drop_prone_scenarios, load_scenario, resolve_scenario_path, shipped_scenarios
from handplan.stopping import StopRequested, run_script


#: the cell `run_cell` makes at each clearance: the sim's plan tracked by the scenario's carrot
TRACKED = Row("carrot", "mean", "carrot")


def with_clearance(sc, clearance: float):
    """`sc` with the sim as its model and its carrot keeping `clearance` mm (its other controller
    options kept)."""
    options = {**sc.controller.options, "clearance": float(clearance)}
    return dataclasses.replace(sc, model="sim",
                               controller=dataclasses.replace(sc.controller, type="carrot", options=options))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--scenarios", help="comma-separated names or files (default: shipped and drop-prone)")
    ap.add_argument("--clearances", default="0,1", help="comma-separated clearances, mm (default 0,1)")
    ap.add_argument("--trials", type=int, default=4, help="carrot runs per clearance (default 4)")
    ap.add_argument("--hand-noise", type=float, default=0.05, help="relative hand perturbation (default 0.05)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the hands' noise (default 0)")
    ap.add_argument("--workers", type=int, default=2, help="processes for the runs (default 2)")
    args = ap.parse_args(argv)
    try:
        clearances = [float(c) for c in args.clearances.split(",") if c.strip()]
    except ValueError:
        raise InputError("--clearances", None, f"expected comma-separated distances (mm), got {args.clearances!r}")
    if not clearances or min(clearances) < 0 or args.trials < 1:
        raise InputError("--clearances/--trials", None, f"expected distances >= 0 and a positive count, got "
                                                        f"{args.clearances!r} and {args.trials}")
    files = ([resolve_scenario_path(n.strip()) for n in args.scenarios.split(",") if n.strip()] if args.scenarios
             else list(shipped_scenarios()) + list(drop_prone_scenarios()))
    totals = {c: [0, 0, 0, 0] for c in clearances}  # success, contacts, drops, runs
    print("| scenario | " + " | ".join(f"clearance {c:g} mm: ok / touched / dropped" for c in clearances) + " |")
    print("|---|" + "---|" * len(clearances))
    t0 = time.perf_counter()
    try:
        with get_executor("local", args.workers) as ex:
            for f in files:
                sc = load_scenario(f)
                plans = make_plans(with_clearance(sc, 0.0), "mean", 1, executor=ex)  # every clearance tracks it
                cells, figures = [], {}
                for c in clearances:
                    # a stop ends it between cells: a scenario measured at fewer clearances is not measured
                    cell = run_cell(with_clearance(sc, c), TRACKED, plans, args.trials, args.hand_noise, args.seed, ex)
                    figures[c] = tuple(cell[k] for k in ("success", "contacts", "drops", "runs"))
                    cells.append("{} / {} / {} of {}".format(*figures[c]))
                for c, values in figures.items():  # a scenario counts once measured at every clearance
                    totals[c] = [t + v for t, v in zip(totals[c], values)]
                print(f"| {sc.name} | " + " | ".join(cells) + " |", flush=True)
    except StopRequested as stop:
        stop.kept = "the table holds the scenarios measured at every clearance"
        raise
    finally:
        if any(t[3] for t in totals.values()):
            print("| all | " + " | ".join(f"{t[0]} / {t[1]} / {t[2]} of {t[3]}" for t in totals.values()) + " |")
    print(f"({time.perf_counter() - t0:.0f} s; hand noise {args.hand_noise:g}, the sim as the carrot's model)")
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_clearance"))
