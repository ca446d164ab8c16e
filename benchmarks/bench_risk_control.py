"""Risk-aware controllers with a learned ensemble trained on modest data: MPPI through drawn members
and with a spread term, the MPC's spread term, against the same controllers without them.

An NN ensemble (3 x 2 x 200) is trained on a modest sim dataset of each scenario's object
(--transitions, "shoot" exploration, seed 0; cached under /tmp/handplan_bench), the scenario is
planned with it, and each plan is tracked on the simulated hand --trials times with perturbed hand
parameters (--hand-noise) and grasps, the same hands for every controller setting. Prints, per
setting: goals reached, drops, time-indexed and nearest-point RMSE, the members' mean one-step
position spread along the applied actions, and compute per step; the first row of each
controller is its plain form (the baseline, in the same run).

    python benchmarks/bench_risk_control.py
    python benchmarks/bench_risk_control.py --scenarios cyl35_pocket --trials 6 --mppi-spread 1000
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from handplan.stopping import run_script

CACHE = Path("/tmp/handplan_bench")


def ensemble_for(obj: str, transitions: int, epochs: int) -> Path:
    from handplan.collection.sim import CollectionConfig, collect
    from handplan.data.dataset import Dataset
    from handplan.dynamics.training import train_model

    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"risk_{obj}_nn3_shoot{transitions // 1000}k_e{epochs}.npz"
    if path.exists():
        return path
    data = CACHE / f"ctl_{obj}_shoot_{transitions}.npz"
    if not data.exists():
        collect(CollectionConfig(object=obj, transitions=transitions, seed=0, strategy="shoot"), data, workers=2)
    t0 = time.perf_counter()
    model = train_model("nn", Dataset.load(data), seed=0, epochs=epochs, hidden=(200, 200), ensemble=3)
    model.save(path)
    print(f"  trained the {obj} ensemble in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default="cyl35_slot_left,cyl35_pocket")
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--transitions", type=int, default=20_000)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--hand-noise", type=float, default=0.1)
    ap.add_argument("--mppi-spread", type=float, default=1000.0, help="MPPI's spread weight (mm^-2 of variance)")
    ap.add_argument("--mpc-spread", type=float, default=100.0, help="the MPC's spread weight")
    ap.add_argument("--plan-time", type=float, default=10.0)
    args = ap.parse_args()

    from handplan.control import perturbed_hand, track_scenario
    from handplan.dynamics import load_model
    from handplan.sim.hand_params import load_hand
    from handplan.planners import plan
    from handplan.scenario import load_scenario

    settings = [
        ("mppi", "mppi", {}),
        ("mppi members=sample", "mppi", {"members": "sample"}),
        (f"mppi spread={args.mppi_spread:g}", "mppi", {"spread": args.mppi_spread}),
        (f"mppi sample+spread={args.mppi_spread:g}", "mppi", {"members": "sample", "spread": args.mppi_spread}),
        ("mpc", "mpc", {}),
        (f"mpc spread={args.mpc_spread:g}", "mpc", {"spread": args.mpc_spread}),
    ]
    print(f"{'scenario':<18}{'controller':<30}{'reached':>8}{'drops':>6}{'RMSE t':>8}{'RMSE n':>8}"
          f"{'spread mm':>10}{'ms/step':>8}")
    t_all = time.perf_counter()
    for name in args.scenarios.split(","):
        sc = load_scenario(name)
        model_path = ensemble_for(sc.profile().name, args.transitions, args.epochs)
        model = load_model(model_path)
        p = plan(sc, model=str(model_path), seed=0, time=args.plan_time)
        hands = [perturbed_hand(load_hand(sc.hand), args.hand_noise, np.random.default_rng(200 + t))
                 for t in range(args.trials)]
        for label, kind, opts in settings:
            figs, spreads = [], []
            for t, hand in enumerate(hands):
                result, fig = track_scenario(sc, p, kind, model=model, hand_params=hand, seed=t, options=opts)
                figs.append(fig)
                rows, acts = result.rows[:-1], result.actions
                if len(acts):
                    _, std = model.predict_dist(rows[:, :13], acts, np.repeat(result.rows[:1, :13], len(acts), axis=0))
                    spreads.append(float(np.nanmean(np.hypot(std[:, 0], std[:, 1]))))
            reached = sum(f["reached"] for f in figs)
            drops = sum(f["dropped"] for f in figs)
            print(f"{name:<18}{label:<30}{f'{reached}/{len(figs)}':>8}{drops:>6}"
                  f"{np.mean([f['rmse_time_mm'] for f in figs]):>8.2f}{np.mean([f['rmse_nearest_mm'] for f in figs]):>8.2f}"
                  f"{np.mean(spreads):>10.3f}{np.mean([f['compute_mean_ms'] for f in figs]):>8.1f}", flush=True)
    print(f"({time.perf_counter() - t_all:.0f} s; hand noise {args.hand_noise:g}, {args.trials} hands per plan, "
          f"ensembles of {args.transitions} transitions)")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_risk_control"))
