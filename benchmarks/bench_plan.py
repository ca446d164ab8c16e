"""Planning benchmark: every shipped scenario, the NN of cyl35 and the simulated hand as propagators.

For each scenario and each propagator, OMPL's Benchmark runs each planner N
times (OMPL benchmark logs are written to --log-dir, one per scenario and
propagator), then this prints the success rate, the median solve time
(failed runs count as the budget) and the median path length, against the
targets (NN: median <= 2 s, success >= 95 % within 10 s). It also measures
the propagator's cost per OMPL call beyond the model's own prediction:
`SpaceInformation.propagate` of one step through handplan's Python
propagator, minus a bare `predict_features` (NN) or `PlanarHand.step` (sim)
of the same state, and splits the simulator runs' time into physics steps,
exact restores, steering look-ahead and the rest.

Without --model the NN is trained here from simulator data (100,000 "shoot"
transitions of cyl35, seed 0; a 200x200 NN, at most 60 epochs) and cached
under /tmp/handplan_bench, so later runs start at once.

    python benchmarks/bench_plan.py                          # NN and sim, 10 runs, rrt
    python benchmarks/bench_plan.py --planners rrt,kpiece,est,sst --runs 10
    python benchmarks/bench_plan.py --model models/cyl35_nn.npz --no-sim
    python benchmarks/bench_plan.py --scenarios cyl35_pocket,tri50_hole_right --sim-time 30 --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from handplan.stopping import run_script

CACHE = Path("/tmp/handplan_bench")
TARGET_MEDIAN_S = 2.0
TARGET_SUCCESS = 0.95
TARGET_OVERHEAD_US = 20.0


def nn_model(args) -> str:
    """The NN of cyl35: --model, else the cached one, else trained now."""
    if args.model:
        return args.model
    from handplan.collection.sim import CollectionConfig, collect
    from handplan.data.dataset import Dataset
    from handplan.dynamics.training import train_model

    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / "cyl35_nn_shoot100k_e60_s0.npz"
    if path.exists():
        return str(path)
    data_path = CACHE / "cyl35_shoot_100k.npz"
    t0 = time.perf_counter()
    if data_path.exists():
        data = Dataset.load(data_path)
    else:
        print("collecting 100,000 cyl35 transitions on the simulated hand ...", file=sys.stderr)
        data = collect(CollectionConfig(object="cyl35", transitions=100_000, seed=0, strategy="shoot"), data_path,
                       workers=2)
    print(f"training the cyl35 NN ({time.perf_counter() - t0:.0f} s so far) ...", file=sys.stderr)
    model = train_model("nn", data, seed=0, epochs=60)
    model.save(path)
    print(f"cached {path} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return str(path)


def propagation_overhead(scenario_path: str, model, calls: int = 3000) -> dict:
    """µs per OMPL propagate call (one step, plain action) and per bare model step; their difference."""
    from ompl import base as ob  # noqa: F401

    from handplan.layout import DISCRETE_ACTIONS
    from handplan.planners.core import build_problem
    from handplan.planners.problem import OmplSetup

    problem, _ = build_problem(scenario_path, model)
    setup = OmplSetup(problem)
    si = setup.si
    try:
        si.setup()
        start, result = si.allocState(), si.allocState()
        for i, v in enumerate(problem.state_values(0)):
            start[i] = v
        ctrl = si.allocControl()
        plain = problem.steer_all + 0.5 * (1 - problem.steer_all) / 8  # mode value of the first discrete action
        ctrl[0] = plain
        for i in range(1, problem.control_dim()):
            ctrl[i] = 0.0
        ad = problem.adapter
        ms = problem.table.mstate[0].copy()
        action = np.array(DISCRETE_ACTIONS[0])

        def ompl_call():  # every call starts from the start state: a fresh control segment
            si.propagate(start, ctrl, 1, result)

        def bare():
            if ad.kind == "sim":
                ad.hand.set_state(ms)
                ad.hand.step(action)
            else:
                ad._predict(ms[None, :], action[None, :], ad.ctx)

        def steer_call():
            si.propagate(start, steer_ctrl, 1, result)

        steer_ctrl = si.allocControl()
        steer_ctrl[0] = 0.0  # steer toward the goal
        for i in range(1, problem.control_dim()):
            steer_ctrl[i] = 0.0

        def timeit(fn, n):
            for _ in range(min(n, 50)):
                fn()
            ts = np.empty(n)
            for i in range(n):
                t0 = time.perf_counter()
                fn()
                ts[i] = time.perf_counter() - t0
            return float(np.median(ts)) * 1e6

        n = calls if ad.kind != "sim" else max(200, calls // 10)
        t_ompl = timeit(ompl_call, n)
        t_bare = timeit(bare, n)
        t_steer = timeit(steer_call, max(50, n // 5))
        del start, result, ctrl, steer_ctrl
    finally:
        setup.close()
    return {"ompl_call_us": t_ompl, "model_us": t_bare, "overhead_us": t_ompl - t_bare, "steer_call_us": t_steer}


def sim_costs() -> dict:
    """Median cost (µs) of one PlanarHand step and one exact restore (cyl35)."""
    from handplan.sim.planar_hand import PlanarHand

    h = PlanarHand("cyl35", "blue", seed=0)
    h.grasp()
    s = h.get_state()
    ts, tr = [], []
    for _ in range(300):
        t0 = time.perf_counter()
        h.set_state(s)
        t1 = time.perf_counter()
        h.step((-1, 1))
        t2 = time.perf_counter()
        tr.append(t1 - t0)
        ts.append(t2 - t1)
    return {"step_us": 1e6 * statistics.median(ts), "restore_us": 1e6 * statistics.median(tr)}


def main(argv=None) -> int:
    from handplan.planners.benchmark import parse_planners, run_benchmark
    from handplan.scenario import load_scenario, shipped_scenarios

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help="NN model file (default: train one of cyl35, cached in /tmp/handplan_bench)")
    ap.add_argument("--runs", type=int, default=10, help="runs per planner and scenario (default 10)")
    ap.add_argument("--time", type=float, default=10.0, help="NN time budget per run, s (default 10)")
    ap.add_argument("--planners", default="rrt", help="comma-separated planners (default rrt)")
    ap.add_argument("--scenarios", help="comma-separated scenario names (default: all shipped)")
    ap.add_argument("--no-sim", action="store_true", help="skip the simulator runs")
    ap.add_argument("--no-nn", action="store_true", help="skip the NN runs")
    ap.add_argument("--sim-runs", type=int, help="runs with the sim (default: --runs)")
    ap.add_argument("--sim-time", type=float, help="sim time budget per run, s (default: the scenario's)")
    ap.add_argument("--log-dir", default=str(CACHE / "logs"), help="where the OMPL benchmark logs go")
    ap.add_argument("--json", metavar="FILE", help="also write all results as JSON")
    args = ap.parse_args(argv)

    planners = parse_planners(args.planners)
    paths = shipped_scenarios()
    if args.scenarios:
        wanted = args.scenarios.split(",")
        paths = [p for p in paths if p.stem in wanted]
    log_dir = Path(args.log_dir)
    out = {"nn": {}, "sim": {}, "overhead": {}}

    propagators = []
    if not args.no_nn:
        propagators.append(("nn", nn_model(args), args.time, args.runs))
    if not args.no_sim:
        propagators.append(("sim", "sim", args.sim_time, args.sim_runs or args.runs))

    for label, model, budget, runs in propagators:
        ov = propagation_overhead(str(paths[0]), model)
        out["overhead"][label] = ov
        print(f"[{label}] OMPL propagate call {ov['ompl_call_us']:.1f} us, bare model step {ov['model_us']:.1f} us: "
              f"overhead {ov['overhead_us']:.1f} us per call (target <= {TARGET_OVERHEAD_US:g} us for the NN); "
              f"a steering call (8-action look-ahead) {ov['steer_call_us']:.1f} us", flush=True)
        for p in paths:
            sc = load_scenario(p)
            t0 = time.perf_counter()
            summary = run_benchmark(sc, model=model, planners=planners, runs=runs, time=budget,
                                    log=log_dir / f"{sc.name}_{label}.log")
            summary["wall_s"] = time.perf_counter() - t0
            out[label][sc.name] = summary
            for name, s in summary["planners"].items():
                med = s["median_time"]
                ok = (label != "nn") or (s["success_rate"] >= TARGET_SUCCESS and med <= TARGET_MEDIAN_S)
                flag = "" if label != "nn" else ("  ok" if ok else "  MISSES TARGET")
                upp = s["us_per_propagation"]
                print(f"[{label}] {sc.name:18s} {name:6s} success {100 * s['success_rate']:5.1f}%  "
                      f"median {med:6.2f} s  (solved runs {s['median_time_solved'] or float('nan'):6.2f} s)  "
                      f"length {s['median_length'] or float('nan'):6.1f} mm  "
                      f"{upp or float('nan'):7.0f} us/propagation{flag}", flush=True)

    # where the simulator's time goes
    if out["sim"]:
        costs = sim_costs()
        out["sim_costs"] = costs
        tot = {k: 0.0 for k in ("propagations", "propagate_seconds", "model_calls", "lookahead_steps", "restores")}
        for summary in out["sim"].values():
            for s in summary["planners"].values():
                for k in tot:
                    tot[k] += s["work"][k]
        steps = tot["model_calls"] - tot["lookahead_steps"]
        phys = steps * costs["step_us"] * 1e-6
        look = tot["lookahead_steps"] * costs["step_us"] * 1e-6
        rest = tot["restores"] * costs["restore_us"] * 1e-6
        other = max(tot["propagate_seconds"] - phys - look - rest, 0.0)
        whole = max(tot["propagate_seconds"], 1e-9)
        print(f"[sim] where the propagation time goes ({tot['propagate_seconds']:.0f} s over "
              f"{int(tot['propagations'])} propagations): physics steps {100 * phys / whole:.0f}%, "
              f"steering look-ahead {100 * look / whole:.0f}%, exact restores {100 * rest / whole:.0f}%, "
              f"the rest (state copies, collision checks, bookkeeping) {100 * other / whole:.0f}%  "
              f"[one step {costs['step_us']:.0f} us, one restore {costs['restore_us']:.0f} us]")
        out["sim_time_split"] = {"physics": phys, "lookahead": look, "restores": rest, "other": other}
    if out["nn"] and out["sim"]:
        ratios = []
        for name in out["nn"]:
            if name in out["sim"]:
                for pl in out["nn"][name]["planners"]:
                    a = out["nn"][name]["planners"][pl]["median_time"]
                    b = out["sim"][name]["planners"][pl]["median_time"]
                    if a and b:
                        ratios.append(b / a)
        if ratios:
            print(f"sim / NN median solve time: median ratio {statistics.median(ratios):.1f}x "
                  f"(range {min(ratios):.1f}x .. {max(ratios):.1f}x)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_plan"))
