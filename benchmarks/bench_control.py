"""Closed-loop control benchmark: every shipped scenario, each controller, NN models trained on sim data.

For each scenario's object an NN is trained on simulator data ("shoot"
exploration, --transitions, seed 0; cached under /tmp/handplan_bench), the
scenario is planned with it (--paths plans) and tracked on the simulated hand
--trials times per plan with a perturbed grasp and hand parameters
(handplan.bench.compare). Prints the compare table and the targets:

- carrot tracking RMSE <= 1.0 mm, median over the scenarios (the reference
  reached 0.91-1.48 mm on the real hand);
- MPC RMSE at or below carrot's, with <= 30 ms per solve;
- gating (--gate: a random-forest failure classifier per object, trained on
  the same data) cuts drops by at least half against the ungated carrot on
  the narrow-passage scenarios, at no more than 10 % longer execution.

    python benchmarks/bench_control.py                                  # all scenarios, 3 paths x 3 trials
    python benchmarks/bench_control.py --scenarios cyl35_pocket --controllers carrot,mpc --trials 10 --paths 10
    python benchmarks/bench_control.py --gate --controllers carrot,carrot+gate --hand-noise 0.1
    python benchmarks/bench_control.py --carrot-sim     # carrot compute per step with the sim model only

`--carrot-sim` times the carrot step with the sim model (target <= 10 ms) beside
the planar hand of before it called Chipmunk straight, in alternation.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import subprocess
import sys
import time
from pathlib import Path

from handplan.stopping import run_script

CACHE = Path("/tmp/handplan_bench")
TARGET_CARROT_MM = 1.0
TARGET_MPC_MS = 30.0
TARGET_CARROT_SIM_MS = 10.0  # carrot compute per step with the sim model
NARROW = ("cyl30_slot_right", "cyl35_slot_left", "cyl35_press_fit", "poly6_slot_right", "str40_slot_left",
          "tri50_hole_right")


def nn_for(obj: str, transitions: int, epochs: int) -> Path:
    from handplan.dynamics.training import train_model

    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"ctl_{obj}_nn_shoot{transitions // 1000}k_e{epochs}.npz"
    if path.exists():
        return path
    data_path = data_for(obj, transitions)
    from handplan.data.dataset import Dataset

    t0 = time.perf_counter()
    model = train_model("nn", Dataset.load(data_path), seed=0, epochs=epochs, hidden=(200, 200))
    model.save(path)
    print(f"  trained the {obj} NN in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return path


def data_for(obj: str, transitions: int) -> Path:
    from handplan.collection.sim import CollectionConfig, collect

    data_path = CACHE / f"ctl_{obj}_shoot_{transitions}.npz"
    if not data_path.exists():
        t0 = time.perf_counter()
        collect(CollectionConfig(object=obj, transitions=transitions, seed=0, strategy="shoot"), data_path,
                workers=min(2, os.cpu_count() or 1))
        print(f"  collected {transitions} {obj} transitions in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return data_path


def gate_for(obj: str, transitions: int) -> Path:
    path = CACHE / f"ctl_{obj}_gate_rf_{transitions // 1000}k.npz"
    if not path.exists():
        subprocess.run([sys.executable, "-m", "handplan.cli", "classify", "--data", str(data_for(obj, transitions)),
                        "--classifiers", "random-forest", "--select", "random-forest", "--out", str(path)],
                       check=True, stdout=subprocess.DEVNULL)
    return path


def carrot_sim_steps(scenario_name: str, steps: int, rounds: int) -> None:
    """Carrot compute per step with the sim model (the pymunk hand predicting all 8 actions from a
    row rebuilt each step), in this process's CPU time and wall time, beside today's planar hand
    before it called Chipmunk straight (`bench_sim.WrapperHand`) as the model's hand, in alternation;
    the reference is the sim's own path under a push from the scenario's start."""
    import numpy as np

    from bench_sim import TodayHand, WrapperHand
    from handplan.control.carrot import CarrotController
    from handplan.control.predictor import StepPredictor
    from handplan.control.reference import Reference
    from handplan.dynamics import SimModel
    from handplan.hardware.sim_hand import SimHand
    from handplan.scenario import load_scenario
    from handplan.scenario_start import scenario_start

    sc = load_scenario(scenario_name)
    hand, episode_start, start = scenario_start(sc)
    snapshot = hand.get_state()
    path = [start[:2]]
    for action in [(-1, 1)] * 30 + [(1, 1)] * 10 + [(1, -1)] * 20:
        SimHand.holding(hand).apply(action)
        path.append(hand.observe()[:2])
    reference = Reference(np.array(path))

    def track(hand_class):
        model = SimModel(sc.profile(), sc.hand, walls=sc.sim_walls())
        if hand_class is not None:
            model.hand = hand_class(sc.profile(), sc.hand, seed=0, walls=sc.sim_walls())
        controller = CarrotController(StepPredictor(model), reference, lookahead=10)
        hand.set_state(snapshot)
        row = hand.observe()
        controller.reset(row, episode_start)
        cpu, wall, actions = [], [], []
        for k in range(steps):
            c0, w0 = time.process_time(), time.perf_counter()
            decision = controller.act(row, k)
            cpu.append(time.process_time() - c0)
            wall.append(time.perf_counter() - w0)
            actions.append(decision.action)
            SimHand.holding(hand).apply(decision.action)
            row = hand.observe()
        return cpu, wall, actions

    hands = (("handplan", None), ("before #26", TodayHand), ("baseline", WrapperHand))
    times = {name: ([], []) for name, _ in hands}
    decided = {}
    for _ in range(rounds):
        for name, cls in hands:
            cpu, wall, decided[name] = track(cls)
            times[name][0].extend(cpu)
            times[name][1].extend(wall)
    print(f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; carrot with the sim model on "
          f"{scenario_name}, {steps} steps x {rounds} alternating rounds")
    print(f"{'':36s} {'CPU median':>11s} {'CPU fastest':>12s} {'wall median':>12s}   target")
    for name, label in (("handplan", "carrot step, sim model (ms)"), ("before #26", "  baseline: before issue 26 (ms)"),
                        ("baseline", "  baseline: pymunk wrappers (ms)")):
        cpu, wall = (np.array(t) * 1e3 for t in times[name])
        print(f"{label:36s} {np.median(cpu):11.2f} {cpu.min():12.2f} {np.median(wall):12.2f}   "
              f"<= {TARGET_CARROT_SIM_MS:.0f} ms")
    calls = {}
    for name, cls in (("handplan", None), ("baseline", WrapperHand)):
        profile = cProfile.Profile()
        profile.runcall(track, cls)
        calls[name] = pstats.Stats(profile).total_calls / steps  # the tracking's own steps are few
    print(f"{'Python calls per carrot step':36s} {calls['handplan']:11.0f} {calls['baseline']:12.0f} (baseline)"
          f"   a count the load does not move")
    ratio = np.median(times["baseline"][0]) / np.median(times["handplan"][0])
    today = np.median(times["before #26"][0]) / np.median(times["handplan"][0])
    same = all(np.array_equal(np.array(decided["handplan"]), np.array(decided[n])) for n in ("baseline", "before #26"))
    print(f"{ratio:.2f}x the wrappers' speed, {today:.2f}x before issue 26's (CPU median); "
          f"the same actions chosen: {same}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", help="comma-separated shipped scenario names (default: all)")
    ap.add_argument("--controllers", default="carrot,carrot-paced,mpc,mppi,open-loop")
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--paths", type=int, default=3)
    ap.add_argument("--transitions", type=int, default=100_000)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--hand-noise", type=float, default=0.05)
    ap.add_argument("--gate", action="store_true", help="train a gate per object for +gate controllers")
    ap.add_argument("--plan-time", type=float, default=10.0)
    ap.add_argument("--out", default="/tmp/handplan_bench/control", help="folder for the compare outputs")
    ap.add_argument("--carrot-sim", action="store_true",
                    help="only time the carrot step with the sim model (the first --scenarios, default "
                         "cyl35_pocket), beside the baseline; no training")
    ap.add_argument("--steps", type=int, default=40, help="--carrot-sim: steps per round (3 rounds)")
    args = ap.parse_args()
    if args.carrot_sim:
        carrot_sim_steps((args.scenarios or "cyl35_pocket").split(",")[0], args.steps, 3)
        return

    import numpy as np

    from handplan.bench.compare import CompareResult, format_markdown, parse_controllers, run_compare, write_outputs
    from handplan.scenario import load_scenario, shipped_scenarios

    controllers = parse_controllers(args.controllers)
    paths = shipped_scenarios()
    if args.scenarios:
        names = args.scenarios.split(",")
        paths = [p for p in paths if p.stem in names]
    total = CompareResult(runs=[], table=[])
    t0 = time.perf_counter()
    for sp in paths:
        sc = load_scenario(sp)
        obj = sc.profile().name
        model = nn_for(obj, args.transitions, args.epochs)
        gate = gate_for(obj, args.transitions) if args.gate else None
        res = run_compare([sc], controllers, trials=args.trials, paths=args.paths, model=str(model),
                          gate_file=None if gate is None else str(gate), hand_noise=args.hand_noise,
                          plan_time=args.plan_time)
        total.runs += res.runs
        total.table += res.table
        total.tracks.update(res.tracks)
        total.references.update(res.references)
        total.scenarios.update(res.scenarios)
        print(format_markdown(res.table).splitlines()[-len(res.table):][0] if res.table else "", file=sys.stderr)
    wrote = write_outputs(total, args.out)
    print(format_markdown(total.table))
    print(f"({len(total.runs)} runs in {time.perf_counter() - t0:.0f} s; outputs: {', '.join(wrote.values())})")

    def per(ctrl, key):
        return {r["scenario"]: r[key] for r in total.table if r["controller"] == ctrl}

    for name in ("carrot", "carrot-paced"):
        if name not in controllers:
            continue
        med = statistics.median(per(name, "rmse_time_mm").values())
        near = statistics.median(per(name, "rmse_nearest_mm").values())
        print(f"{name} RMSE, median over scenarios: {med:.2f} mm time-indexed, {near:.2f} mm nearest-point "
              f"(target <= {TARGET_CARROT_MM} mm; reference 0.91-1.48 mm on the real hand): "
              f"{'ok' if med <= TARGET_CARROT_MM else 'MISSES TARGET'} time-indexed, "
              f"{'ok' if near <= TARGET_CARROT_MM else 'MISSES TARGET'} nearest-point")
    if "mpc" in controllers and "carrot" in controllers:
        c, m = per("carrot", "rmse_time_mm"), per("mpc", "rmse_time_mm")
        better = sum(m[s] <= c[s] for s in m)
        mean_ms = max(per("mpc", "compute_mean_ms").values())
        max_ms = max(per("mpc", "compute_max_ms").values())
        print(f"MPC RMSE at or below carrot's on {better}/{len(m)} scenarios (median {statistics.median(m.values()):.2f} "
              f"vs {statistics.median(c.values()):.2f} mm); solve time mean {mean_ms:.1f} ms (worst scenario), "
              f"max {max_ms:.1f} ms (target <= {TARGET_MPC_MS} ms)")
    if "carrot+gate" in controllers and "carrot" in controllers:
        narrow = [s for s in per("carrot", "drops") if s in NARROW] or list(per("carrot", "drops"))

        def failures(ctrl):
            # what the gate's classifier predicts: every episode-ending failure (drops, load and actuator limits)
            return sum(per(ctrl, "drops")[s] + per(ctrl, "hand_stops")[s] for s in narrow)

        d0, d1 = failures("carrot"), failures("carrot+gate")
        s0 = np.mean([per("carrot", "steps_mean")[s] for s in narrow])
        s1 = np.mean([per("carrot+gate", "steps_mean")[s] for s in narrow])
        print(f"gating on {', '.join(narrow)}: failures {d0} ungated -> {d1} gated; execution {s0:.0f} -> {s1:.0f} "
              f"steps ({100 * (s1 / s0 - 1):+.0f} %) (target: failures halved, <= +10 %)")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_control"))
