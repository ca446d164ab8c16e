"""Naive and robust plans side by side: do plans that know where the model is unsure keep their word?

A sim-trained NN ensemble plans each scenario with successive seeds, once on
its mean (naive: today's planner) and once in belief space (robust:
`planner.robust`, the chance constraints of `handplan.planners.belief`).
Every plan is then replayed open loop on the simulated hand, nominal and
--trials perturbed ones (--hand-noise, as `compare` perturbs them): how
often it ends in the goal, touches an obstacle or drops the object, beside
the probabilities the robust planner claimed (P(goal), the largest per-state
P(collision)). Open loop is what a plan's own promise is about; `handplan
compare` measures the controllers that close the loop on either.

Without --model an ensemble of three 2 x 64 nets is trained here on
--transitions shoot transitions of cyl35 (cached under /tmp/handplan_bench).
Each plan runs in its own process (OMPL seeds once per process).

    python benchmarks/bench_belief.py
    python benchmarks/bench_belief.py --scenarios cyl35_slot_left,cyl35_pocket --plans 10 --trials 20
    python benchmarks/bench_belief.py --model models/cyl35_ens.npz --collision 0.02 --goal 0.8 --json out.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from handplan.control.session import perturbed_hand, track_scenario
from handplan.sim.hand_params import load_hand
from handplan.geometry import CollisionChecker
from handplan.planners import plan
from handplan.scenario import RobustSpec, load_scenario
from handplan.scenario_start import scenario_start
from handplan.stopping import run_script

CACHE = Path("/tmp/handplan_bench")


def trained_ensemble(transitions: int, seed: int = 0) -> Path:
    from handplan.collection.sim import CollectionConfig, collect
    from handplan.dynamics.training import train_model

    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"cyl35_ensemble_{transitions}_{seed}.npz"
    if not path.exists():
        data = collect(CollectionConfig(object="cyl35", transitions=transitions, seed=seed, strategy="shoot"),
                       CACHE / f"cyl35_shoot_{transitions}_{seed}.npz")
        train_model("nn", data, seed=seed, hidden=(64, 64), ensemble=3).save(path)
    return path


def replay(sc, actions, hand_params, grasp_seed: int | None) -> dict:
    """The plan's actions open loop on a simulated hand: reached the goal, touched, dropped."""
    checker = CollisionChecker(sc.profile(), sc.obstacles)
    hand, _, row = scenario_start(sc, hand_params, seed=grasp_seed)
    touched = False
    for a in actions:
        r = hand.step(a)
        if not r.ok:
            return {"goal": False, "touched": touched, "dropped": r.reason == "dropped", "failed": True}
        x, y, ang = hand.observe()[:3]
        touched = touched or (not checker.empty and checker.collides(x, y, ang))
    x, y, ang = hand.observe()[:3]
    return {"goal": bool(sc.goal.satisfied(x, y, ang)), "touched": touched, "dropped": False, "failed": False}


def tracked(sc, p, hand_params, grasp_seed: int | None) -> dict:
    """The plan tracked in closed loop by the carrot with the sim as its model."""
    result, fig = track_scenario(sc, p, "carrot", model="sim", hand_params=hand_params, seed=grasp_seed)
    return {"goal": bool(fig["success"]), "touched": bool(fig.get("collision_steps", 0)),
            "dropped": result.stop == "dropped", "failed": result.stop in ("dropped", "hand_stopped")}


def run_plan(task) -> dict:
    """One plan (its own process) and its replays."""
    name, model, mode, seed, budget, robust, trials, noise, closed = task
    sc = load_scenario(name)
    if mode == "robust":
        sc = dataclasses.replace(sc, planner=dataclasses.replace(sc.planner, robust=robust))
    p = plan(sc, model=model, seed=seed, time=budget, handle_interrupt=False)
    row = {"scenario": sc.name, "mode": mode, "seed": seed, "exact": bool(p.exact), "steps": p.steps,
           "solve_time": p.solve_time, "belief": p.stats.get("belief")}
    if not p.exact:
        return row
    base = load_hand(sc.hand)
    run = (lambda params, grasp: tracked(sc, p, params, grasp)) if closed else \
        (lambda params, grasp: replay(sc, p.actions, params, grasp))
    runs = [run(None, None)]
    for t in range(trials):
        rng = np.random.default_rng([seed, t, 7])
        runs.append(run(perturbed_hand(base, noise, rng), int(rng.integers(0, 2**31 - 1))))
    row["nominal"] = runs[0]
    row["noisy"] = runs[1:]
    return row


def summarise(rows, mode, scenario=None) -> dict:
    rows = [r for r in rows if r["mode"] == mode and (scenario is None or r["scenario"] == scenario)]
    done = [r for r in rows if r["exact"]]
    noisy = [t for r in done for t in r["noisy"]]
    out = {"plans": len(rows), "exact": len(done),
           "median_steps": float(np.median([r["steps"] for r in done])) if done else math.nan,
           "median_solve_s": float(np.median([r["solve_time"] for r in rows])) if rows else math.nan,
           "nominal_goal": np.mean([r["nominal"]["goal"] for r in done]) if done else math.nan,
           "noisy_goal": np.mean([t["goal"] for t in noisy]) if noisy else math.nan,
           "noisy_touched": np.mean([t["touched"] for t in noisy]) if noisy else math.nan,
           "noisy_failed": np.mean([t["failed"] for t in noisy]) if noisy else math.nan}
    beliefs = [r["belief"] for r in done if r.get("belief")]
    out["claimed_p_goal"] = float(np.mean([b["p_goal"] for b in beliefs])) if beliefs else None
    out["claimed_p_collision_max"] = float(np.max([b["p_collision_max"] for b in beliefs])) if beliefs else None
    return {k: (float(v) if isinstance(v, np.floating) else v) for k, v in out.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--scenarios", default="cyl35_slot_left,cyl35_pocket,cyl35_press_fit")
    ap.add_argument("--model", help="an NN ensemble (default: trained here on sim data of cyl35)")
    ap.add_argument("--transitions", type=int, default=20000, help="sim transitions to train on (default 20000)")
    ap.add_argument("--plans", type=int, default=5, help="plans (seeds) per scenario and mode (default 5)")
    ap.add_argument("--trials", type=int, default=10, help="perturbed hands per plan (default 10)")
    ap.add_argument("--hand-noise", type=float, default=0.05, help="relative hand perturbation (default 0.05)")
    ap.add_argument("--time", type=float, default=20.0, help="planning budget per plan, s (default 20)")
    ap.add_argument("--collision", type=float, default=RobustSpec.collision, help="robust: P(collision) bound")
    ap.add_argument("--goal", type=float, default=RobustSpec.goal, help="robust: P(goal) required")
    ap.add_argument("--feedback", type=int, help="robust: the belief restarts from its mean every this many steps "
                                                 "(default: open loop)")
    ap.add_argument("--track", action="store_true",
                    help="replay by closed-loop carrot tracking (the sim as its model) instead of open loop")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", metavar="FILE", help="write every plan's row here")
    args = ap.parse_args(argv)
    model = args.model or str(trained_ensemble(args.transitions))
    robust = RobustSpec(collision=args.collision, goal=args.goal, feedback=args.feedback)
    names = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    tasks = [(n, model, mode, seed, args.time, robust, args.trials, args.hand_noise, args.track)
             for n in names for seed in range(args.plans) for mode in ("naive", "robust")]
    with ProcessPoolExecutor(args.workers, max_tasks_per_child=1) as pool:
        rows = []
        for i, row in enumerate(pool.map(run_plan, tasks)):
            rows.append(row)
            print(f"[{i + 1}/{len(tasks)}] {row['scenario']} {row['mode']} seed {row['seed']}: "
                  f"{'exact' if row['exact'] else 'no plan'}", file=sys.stderr, flush=True)
    print(f"model {model}; robust: P(collision) <= {robust.collision:g} per state, P(goal) >= {robust.goal:g}; "
          f"{args.trials} perturbed hands per plan (hand noise {args.hand_noise:g}), "
          + ("closed-loop carrot tracking" if args.track else "open-loop replays"))
    head = (f"{'scenario':<18} {'mode':<7} {'exact':>7} {'steps':>6} {'solve s':>8} {'goal nom':>9} "
            f"{'goal noisy':>11} {'touched':>8} {'failed':>7} {'claimed P(goal)':>16} {'max P(coll)':>12}")
    print(head)
    summary = {}
    for n in names + [None]:
        for mode in ("naive", "robust"):
            s = summarise(rows, mode, None if n is None else load_scenario(n).name)
            summary[f"{n or 'all'}/{mode}"] = s
            claimed = "-" if s["claimed_p_goal"] is None else f"{s['claimed_p_goal']:.2f}"
            coll = "-" if s["claimed_p_collision_max"] is None else f"{s['claimed_p_collision_max']:.3f}"
            print(f"{(n or 'all'):<18} {mode:<7} {s['exact']:>3}/{s['plans']:<3} {s['median_steps']:6.0f} "
                  f"{s['median_solve_s']:8.2f} {s['nominal_goal']:9.2f} {s['noisy_goal']:11.2f} "
                  f"{s['noisy_touched']:8.2f} {s['noisy_failed']:7.2f} {claimed:>16} {coll:>12}")
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "plans": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_belief"))
