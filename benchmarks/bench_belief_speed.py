"""How long a robust plan takes beside a mean one, with the belief's collision test per draw and batched.

On the drop-prone scenarios (`scenarios/drop_prone/`), with the drop-prone
benchmark's NN ensemble per object (`benchmarks/bench_drop_prone.py`, cached
under --cache; made there when absent), three plans per scenario, each in a
fresh process (OMPL takes its seed once per process), one after the other:

  mean     the planner on the ensemble's mean (today's planner)
  before   the robust planner (the benchmark's `planner.robust`), every draw
           of a position Gaussian tested against the obstacles one at a time
           (`CollisionChecker.collides` per draw, as it was)
  after    the same, the draws tested in one batch per obstacle piece
           (`CollisionChecker.collides_at`, as the planner does now)

Prints per scenario the three planning times, robust / mean for before and
after, propagations per second, and whether before and after made the same
plan (they must, where both found it before their budget: the test
answers the same; a budget cut short makes the faster one search further).

    python benchmarks/bench_belief_speed.py
    python benchmarks/bench_belief_speed.py --scenarios cre55_edge_left,str40_slot_right --json speed.json
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

from handplan.bench.drop_prone import (DEFAULT_CACHE, DEFAULT_ROBUST, DropProneConfig, benchmark_scenario, ensemble_for,
                                       gate_for)
from handplan.geometry import CollisionChecker
from handplan.planners import plan
from handplan.scenario import DROP_PRONE_DIR, drop_prone_scenarios, load_scenario
from handplan.stopping import run_script

KINDS = ("mean", "before", "after")


def _per_draw(self, xs, ys, angle=0.0):
    """The belief's collision test as it was: each draw through the single-pose test."""
    return np.array([self.collides(float(x), float(y), angle) for x, y in zip(xs, ys)], dtype=bool)


def _plan(task) -> dict:
    """One plan in this (fresh) process: (scenario, kind, plan time)."""
    sc, kind, plan_time = task
    if kind == "before":
        CollisionChecker.collides_at = _per_draw
    if kind != "mean":
        sc = dataclasses.replace(sc, planner=dataclasses.replace(sc.planner, robust=DEFAULT_ROBUST))
    t0 = time.perf_counter()
    p = plan(sc, time=plan_time, handle_interrupt=False)
    seconds = time.perf_counter() - t0
    digest = hashlib.sha1(np.asarray(p.actions).tobytes() + np.asarray(p.positions).tobytes()).hexdigest()
    return {"seconds": seconds, "exact": bool(p.exact), "steps": p.steps, "digest": digest,
            "propagations": int(p.stats.get("propagations", 0))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--scenarios", help="comma-separated drop-prone scenario names (default: all)")
    ap.add_argument("--plan-time", type=float, help="planning budget per plan, s (default: the scenario's)")
    ap.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help=f"models and gates (default {DEFAULT_CACHE})")
    ap.add_argument("--json", metavar="FILE", help="write every plan's figures here")
    args = ap.parse_args(argv)
    files = ([DROP_PRONE_DIR / f"{n.strip()}.yaml" for n in args.scenarios.split(",") if n.strip()]
             if args.scenarios else drop_prone_scenarios())
    config = DropProneConfig()
    rows = []
    ctx = multiprocessing.get_context("spawn")
    print(f"{'scenario':<20} {'mean s':>7} {'before s':>9} {'after s':>8} {'before/mean':>11} {'after/mean':>10} "
          f"{'prop/s before':>13} {'prop/s after':>12}  same plan")
    for f in files:
        sc = load_scenario(f)
        obj = sc.profile().name
        sc = benchmark_scenario(sc, ensemble_for(obj, args.cache, config), gate_for(obj, args.cache, config))
        got = {}
        for kind in KINDS:
            with ctx.Pool(1, maxtasksperchild=1) as pool:
                got[kind] = pool.apply(_plan, ((sc, kind, args.plan_time),))
        m, b, a = (got[k] for k in KINDS)
        same = ("yes" if b["digest"] == a["digest"] else "no") if b["exact"] and a["exact"] else "budget"
        rows.append({"scenario": sc.name, **{k: got[k] for k in KINDS}, "same_plan": same})
        print(f"{sc.name:<20} {m['seconds']:7.2f} {b['seconds']:9.2f} {a['seconds']:8.2f} "
              f"{b['seconds'] / m['seconds']:11.2f} {a['seconds'] / m['seconds']:10.2f} "
              f"{b['propagations'] / b['seconds']:13.0f} {a['propagations'] / a['seconds']:12.0f}  {same}", flush=True)
    ratio = {k: float(np.mean([r[k]["seconds"] / r["mean"]["seconds"] for r in rows])) for k in ("before", "after")}
    print(f"robust / mean, averaged over {len(rows)} scenarios: before {ratio['before']:.2f}x, "
          f"after {ratio['after']:.2f}x")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "ratio": ratio}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_belief_speed"))
