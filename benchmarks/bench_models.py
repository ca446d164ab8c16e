"""Prediction accuracy of the learned models, with the reference protocol.

1. Sim: a model trained on N sim transitions of cyl35 (default 100,000),
   tested on sim validation paths (fixed action sequences replayed from fresh
   grasps): median position RMSE by horizon; target < 1 mm at H = 100.
2. Real: leave-one-path-out on the shared blue-hand validation files, per
   object, next to the reference GP (trained on ~300,000 real transitions) and
   a constant-velocity baseline.

    python benchmarks/bench_models.py                  # both parts
    python benchmarks/bench_models.py --skip-real --kinds nn,knn
    python benchmarks/bench_models.py --skip-sim --objects cyl35,sqr30 --kinds nn
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from handplan.bench import evaluate as ev
from handplan.bench.anchors import reference_gp
from handplan.data.collection import CollectionConfig, collect, replay_paths, validation_action_sequences
from handplan.data.dataset import Dataset
from handplan.dynamics.training import dataset_from_paths, train_model

HORIZONS = (10, 50, 100, 200, 400)
BLUE = ("cyl30", "cyl35", "cyl45", "sqr30", "poly6", "poly10", "str40", "tri50")


def sim_part(kinds, transitions: int, cache: Path) -> None:
    cache.mkdir(parents=True, exist_ok=True)
    data_file = cache / f"cyl35_{transitions}.npz"
    if not data_file.exists():
        t0 = time.perf_counter()
        collect(CollectionConfig(object="cyl35", transitions=transitions, seed=0), data_file, workers=2)
        print(f"collected {transitions} sim transitions in {time.perf_counter() - t0:.0f} s")
    data = Dataset.load(data_file)
    episodes = replay_paths("cyl35", "blue", validation_action_sequences(10, seed=123), seed=123)
    paths = [ev.EvalPath(np.vstack([e.states, e.next_states[-1:]]), e.actions, f"val{i}")
             for i, e in enumerate(episodes)]
    print(f"\nsim cyl35: {len(data.states)} training transitions, {len(paths)} validation paths")
    print(f"{'model':>10} " + " ".join(f"{'H=' + str(h):>7}" for h in HORIZONS) + "   fit s")
    base = ev.rollout_errors(None, paths, HORIZONS, 50, positions=ev.constant_velocity_positions).median()
    print(f"{'const-vel':>10} " + " ".join(f"{base[h]:7.2f}" for h in HORIZONS))
    for kind in kinds:
        t0 = time.perf_counter()
        model = train_model(kind, data, seed=0)
        fit = time.perf_counter() - t0
        med = ev.rollout_errors(model, paths, HORIZONS, 50).median()
        print(f"{kind:>10} " + " ".join(f"{med[h]:7.2f}" for h in HORIZONS) + f"   {fit:5.0f}"
              f"   (context: {'yes' if model.context else 'no'}; target H=100 < 1.00)")


def real_part(kinds, objects, rum_dir: Path, starts: int) -> None:
    print(f"\nreal blue hand, leave-one-path-out (median RMSE mm; {starts} starts per path and horizon)")
    print(f"{'object':>8} {'model':>10} " + " ".join(f"{'H=' + str(h):>7}" for h in HORIZONS))
    for obj in objects:
        f = rum_dir / f"testpaths_{obj}_d_v0.pkl"
        if not f.exists():
            print(f"{obj:>8} (no file)")
            continue
        paths = ev.paths_from_file(f)
        ref = [reference_gp(obj, h) for h in HORIZONS]
        print(f"{obj:>8} {'ref GP':>10} " + " ".join(f"{r:7.2f}" if r else f"{'-':>7}" for r in ref))
        base = ev.rollout_errors(None, paths, HORIZONS, starts, positions=ev.constant_velocity_positions).median()
        print(f"{'':>8} {'const-vel':>10} " + " ".join(f"{base[h]:7.2f}" for h in HORIZONS))
        for kind in kinds:
            def train(subset, kind=kind):
                return train_model(kind, dataset_from_paths(subset, {"object": obj}), seed=0)

            errs, _ = ev.leave_one_path_out(train, paths, HORIZONS, starts)
            med = errs.median()
            print(f"{'':>8} {kind:>10} " + " ".join(f"{med[h]:7.2f}" for h in HORIZONS))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kinds", default="nn,knn")
    ap.add_argument("--objects", default=",".join(BLUE))
    ap.add_argument("--transitions", type=int, default=100_000)
    ap.add_argument("--starts", type=int, default=30)
    ap.add_argument("--cache", default="/tmp/handplan_bench")
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--skip-real", action="store_true")
    args = ap.parse_args()
    kinds = args.kinds.split(",")
    if not args.skip_sim:
        sim_part(kinds, args.transitions, Path(args.cache))
    if not args.skip_real:
        rum = Path(os.environ.get("HANDPLAN_RUM_DIR", Path(__file__).resolve().parents[2] / "shared/data/rum/validation"))
        real_part(kinds, args.objects.split(","), rum, args.starts)


if __name__ == "__main__":
    main()
