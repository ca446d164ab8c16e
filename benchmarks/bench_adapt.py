"""Online adaptation under drift: controllers with and without `+adapt` on sim hands whose parameters change mid-run.

For each scenario the object's NN (trained on simulator data and cached under
/tmp/handplan_bench by bench_control.py) plans --paths paths; every path is
tracked --trials times per drift setting (a perturbed grasp and hand, the
same for every controller, handplan.bench.compare) by each controller with
and without online adaptation. A drift changes the simulated hand at a step
(`STEP:FRACTION[:PARAM,...]`, handplan.control.drift.Drift); "none" keeps it.
Prints, per scenario x drift x controller, the tracking RMSE (time-indexed,
nearest point), success, the one-step prediction error of the applied actions
(overall and after the drift) and re-identifications, then the medians over
scenarios of each controller with against without adaptation.

Measured (the defaults below: cyl35_slot_left, cyl30_slot_right,
sqr30_hole_left; 2 paths x 3 trials per drift; drifts at step 60: both
tendon gains -50 %, actuator 1's tendon -50 %, springs and dampers +100 %;
adaptation at its defaults), pooled over the 9 scenario x drift cells:
success without -> with adaptation carrot 91 -> 94 %, MPPI 80 -> 100 %,
MPC 59 -> 96 %; median time-indexed RMSE carrot 4.77 -> 4.69 mm, MPPI
6.22 -> 5.41, MPC 6.47 -> 5.72 (nearest-point RMSE 1.11 -> 1.24, 0.59 ->
0.63, 0.57 -> 0.67 mm: the adapted MPPI and MPC runs finish in 20-30 %
fewer steps, a little further off the path); without drift MPC 78 -> 100 %
success, MPPI 94 -> 100 % (its time-indexed RMSE 1.65 -> 1.90 mm), the
carrot unchanged but for its one-step error, 0.048 -> 0.026 mm.
Adaptation costs 0.4-1.4 ms per step.

    OMP_NUM_THREADS=1 python benchmarks/bench_adapt.py
    OMP_NUM_THREADS=1 python benchmarks/bench_adapt.py --scenarios cyl35_slot_left --controllers carrot \\
        --drifts "none;60:-0.5:tendon1" --trials 5 --paths 2 --adapt-window 60
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from handplan.stopping import run_script

sys.path.insert(0, str(Path(__file__).resolve().parent))

DEFAULT_SCENARIOS = "cyl35_slot_left,cyl30_slot_right,sqr30_hole_left"
DEFAULT_DRIFTS = "none;60:-0.5:tendon;60:-0.5:tendon1;60:1:stiffness,damping"
KEYS = ("rmse_time_mm", "rmse_nearest_mm", "success_pct", "pred_error_mm", "pred_error_after_drift_mm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default=DEFAULT_SCENARIOS, help="comma-separated shipped scenario names")
    ap.add_argument("--controllers", default="carrot,mppi,mpc", help="each runs with and without +adapt")
    ap.add_argument("--drifts", default=DEFAULT_DRIFTS, help="semicolon-separated drifts, none for no drift")
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--paths", type=int, default=2)
    ap.add_argument("--hand-noise", type=float, default=0.05)
    ap.add_argument("--plan-time", type=float, default=10.0)
    ap.add_argument("--transitions", type=int, default=100_000, help="of the cached NN (bench_control.py)")
    ap.add_argument("--epochs", type=int, default=60, help="of the cached NN (bench_control.py)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--adapt-window", type=int)
    ap.add_argument("--adapt-forgetting", type=float)
    ap.add_argument("--adapt-threshold", type=float)
    ap.add_argument("--adapt-terms", choices=("linear", "bias"))
    ap.add_argument("--adapt-ridge", type=float)
    ap.add_argument("--out", default="/tmp/handplan_bench/adapt", help="folder for the outputs")
    args = ap.parse_args()

    from bench_control import nn_for

    from handplan.bench.compare import format_markdown, run_compare, write_outputs
    from handplan.control.drift import parse_drift
    from handplan.executor import get_executor
    from handplan.jsonable import finite
    from handplan.planners import plan
    from handplan.scenario import load_scenario

    adapt = {k: v for k, v in (("window", args.adapt_window), ("forgetting", args.adapt_forgetting),
                               ("threshold", args.adapt_threshold), ("terms", args.adapt_terms), ("ridge", args.adapt_ridge)) if v is not None}
    bases = [c.strip() for c in args.controllers.split(",") if c.strip()]
    controllers = [c for b in bases for c in (b, f"{b}+adapt")]
    drifts = [None if d.strip() == "none" else parse_drift(d.strip()) for d in args.drifts.split(";")]
    out = Path(args.out)
    table = []
    t0 = time.perf_counter()
    with get_executor("local", args.workers) as ex:
        for name in args.scenarios.split(","):
            sc = load_scenario(name)
            model = str(nn_for(sc.profile().name, args.transitions, args.epochs))
            # the same plans for every drift (OMPL seeds once per process: plan here, once)
            plans = [plan(sc, model=model, seed=sc.planner.seed + k, time=args.plan_time) for k in range(args.paths)]
            for drift in drifts:
                label = "none" if drift is None else drift.label()
                res = run_compare([sc], controllers, trials=args.trials, paths=args.paths, model=model,
                                  hand_noise=args.hand_noise, plans={sc.name: plans}, drift=drift, adapt=adapt,
                                  executor=ex)
                tag = f"{name}_{label.replace(':', '_').replace(',', '+')}"
                write_outputs(res, out, stem=tag)
                for row in res.table:
                    row["drift"] = label
                    table.append(row)
                print(f"-- {name}, drift {label} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
                print(format_markdown(res.table), file=sys.stderr)

    def fmt(v, f="{:.2f}"):
        return "n/a" if v is None or v != v else f.format(v)

    print("| scenario | drift | controller | RMSE time (mm) | RMSE nearest (mm) | success % | 1-step error (mm) "
          "| after drift (mm) | re-ids | steps |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in table:
        print(f"| {r['scenario']} | {r['drift']} | {r['controller']} | {fmt(r['rmse_time_mm'])} | "
              f"{fmt(r['rmse_nearest_mm'])} | {fmt(r['success_pct'], '{:.0f}')} | {fmt(r['pred_error_mm'], '{:.3f}')} | "
              f"{fmt(r['pred_error_after_drift_mm'], '{:.3f}')} | {fmt(r['reidentifications'], '{:.0f}')} | "
              f"{r['steps_mean']:.0f} |")
    print()
    print("medians over scenarios, without -> with adaptation:")
    summary = {}
    for drift in dict.fromkeys(r["drift"] for r in table):
        for b in bases:
            def med(ctrl, key):
                v = [r[key] for r in table if r["drift"] == drift and r["controller"] == ctrl and r[key] == r[key]]
                return statistics.median(v) if v else float("nan")

            line = {k: (med(b, k), med(f"{b}+adapt", k)) for k in KEYS}
            summary[f"{drift} {b}"] = line
            print(f"  {drift:28s} {b:7s} " + "; ".join(
                f"{k.replace('_mm', '')} {fmt(v[0], '{:.3f}')} -> {fmt(v[1], '{:.3f}')}" for k, v in line.items()))
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_adapt.json").write_text(json.dumps(finite({"table": table, "summary": summary,
                                                            "args": vars(args)}), default=str))
    print(f"({len(table)} rows in {time.perf_counter() - t0:.0f} s; outputs under {out})")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_adapt"))
