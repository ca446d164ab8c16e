"""Every shipped scenario planned with its own settings (planner, budget, seed) on the simulated hand.

Each runs as `handplan plan SCENARIO --verify --json` in a fresh process (OMPL
takes its seed once per process), so the figures are what a user gets from
the scenario as shipped. Prints, per scenario: the status, the solve time
against the scenario's budget (the margin left on this machine, measured
with whatever else it is running), the predicted goal error against the
tolerance, the open-loop replay's error restored as planned (0 for a sim
plan) and stepping straight on, and whether the sim reached the goal.

    python benchmarks/bench_scenarios.py
    python benchmarks/bench_scenarios.py --scenarios cyl35_pocket,tri50_hole_right --json out.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from handplan.stopping import run_script

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", help="comma-separated shipped scenario names (default: all)")
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = ap.parse_args()
    names = args.scenarios.split(",") if args.scenarios else sorted(p.stem for p in SCENARIOS.glob("*.yaml"))
    rows = []
    print(f"{'scenario':<20}{'status':>12}{'solve s':>9}{'budget':>8}{'goal mm':>9}{'replay':>8}"
          f"{'straight on':>12}{'sim':>6}")
    for name in names:
        run = subprocess.run([sys.executable, "-m", "handplan.cli", "plan", str(SCENARIOS / f"{name}.yaml"),
                              "--verify", "--json"], capture_output=True, text=True)
        if run.returncode not in (0, 1):
            print(f"{name:<20} failed: {run.stderr.strip().splitlines()[-1] if run.stderr.strip() else run.returncode}")
            continue
        d = json.loads(run.stdout)
        v = d["verify"]
        budget = d["time_budget"]
        row = {"scenario": name, "status": d["status"], "solve_time": d["solve_time"], "time_budget": budget,
               "predicted_goal_error_mm": d["predicted_goal_error_mm"], "replay_max_error_mm": v["max_error_mm"],
               "straight_on_max_error_mm": v["continuous_max_error_mm"], "sim_reached_goal": v["sim_reached_goal"]}
        rows.append(row)
        print(f"{name:<20}{d['status']:>12}{d['solve_time']:>9.1f}{budget:>8g}"
              f"{d['predicted_goal_error_mm']:>9.2f}{v['max_error_mm']:>8.3f}{v['continuous_max_error_mm']:>12.2f}"
              f"{'goal' if v['sim_reached_goal'] else 'miss':>6}", flush=True)
    solved = sum(r["status"] == "exact" for r in rows)
    print(f"{solved}/{len(names)} scenarios solved with their own settings")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0 if solved == len(names) else 1


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_scenarios"))
