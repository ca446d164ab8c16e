"""End-to-end tracking through the real-hand pipeline, against the pure sim (issue target: within 2x).

Tracks a shipped scenario on the simulated hand (planning from the sim's grasp), then again through
the whole real pipeline, which grasps first and plans from where its grasp left the object (what
`track --real` does without --plan; `--same-plan` follows the sim's plan instead): `handplan hand emulate` (Protocol 2.0 servos on a pty driving the pymunk hand)
and `track --real --camera synthetic` (marker images rendered from the emulator's state through the
ArUco tracker), for each controller setting; prints both RMSEs and their ratios.

    python benchmarks/bench_e2e.py
    python benchmarks/bench_e2e.py --scenario cyl35_slot_left --options "" "paced=true"
    python benchmarks/bench_e2e.py --same-plan
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from handplan.stopping import run_script

TARGET_RATIO = 2.0


def track(scenario: str, plan: Path | None, option: str, real_port: str | None) -> dict:
    cmd = [sys.executable, "-m", "handplan.cli", "track", scenario, "--json"]
    if plan is not None:
        cmd += ["--plan", str(plan)]
    if option:
        cmd += ["--option", option]
    if real_port:
        cmd += ["--real", "--port", real_port, "--camera", "synthetic"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    if out.returncode not in (0, 1):
        raise SystemExit(f"track failed: {out.stderr.strip().splitlines()[-1] if out.stderr else out.returncode}")
    return json.loads(out.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="cyl35_pocket")
    ap.add_argument("--options", nargs="*", default=["", "paced=true"], help="carrot options, one run each")
    ap.add_argument("--same-plan", action="store_true", help="the emulated run follows the sim's plan")
    args = ap.parse_args()

    plan = None
    if args.same_plan:
        plan = Path(tempfile.mkdtemp(prefix="handplan_e2e_")) / "plan.json"
        subprocess.run([sys.executable, "-m", "handplan.cli", "plan", args.scenario, "--out", str(plan)], check=True,
                       stdout=subprocess.DEVNULL)
    print(f"{'controller':<22}{'sim time/nearest':>20}{'emulated time/nearest':>24}{'ratio time/nearest':>22}")
    for option in args.options:
        sim = track(args.scenario, plan, option, None)
        emu = subprocess.Popen([sys.executable, "-m", "handplan.cli", "hand", "emulate", "--sim",
                                _object(args.scenario)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            port = emu.stdout.readline().strip()
            time.sleep(1.0)
            real = track(args.scenario, plan, option, port)
        finally:
            emu.terminate()
            emu.wait(timeout=10)
        rt = real["rmse_time_mm"] / sim["rmse_time_mm"]
        rn = real["rmse_nearest_mm"] / sim["rmse_nearest_mm"]
        verdict = "ok" if max(rt, rn) <= TARGET_RATIO else ("ok nearest-point only" if rn <= TARGET_RATIO else "MISSES")
        print(f"{'carrot ' + option:<22}{sim['rmse_time_mm']:>10.2f}/{sim['rmse_nearest_mm']:<9.2f}"
              f"{real['rmse_time_mm']:>12.2f}/{real['rmse_nearest_mm']:<11.2f}{rt:>10.2f}x/{rn:.2f}x   "
              f"{real['stop']}, {real['steps']} steps; target <= {TARGET_RATIO:g}x: {verdict}")


def _object(scenario: str) -> str:
    from handplan.scenario import load_scenario

    return load_scenario(scenario).profile().name


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_e2e"))
