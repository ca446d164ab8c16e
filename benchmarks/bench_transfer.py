"""Model transfer between hands: RMSE against the number of new transitions, by the reference's
horizon buckets (100-199 and 200-399 steps, every start drawing its horizon across the bucket).

real: a blue-hand NN (all six real cyl35 blue paths) adapted to the real red
hand; on each held-out red path, N red transitions from the other red paths
(the first N, from the next path on). Target: with 1,000 red transitions
(one path), within 1.2x of a red model trained leave-one-path-out on all
other red paths in both buckets, and never worse than with fewer.

sim: a blue-preset NN (30,000 collected transitions) adapted to the red
preset; N red transitions collected by naive exploration, tested on eight
red validation paths. Target: the same with <= 300 transitions (the sim
paths are shorter: H = 50 / 100 as well).

Each row is a method (or a model from scratch on the same N); N = 0 is the
base model unadapted.

    python benchmarks/bench_transfer.py --part real
    python benchmarks/bench_transfer.py --part sim --cache /tmp/handplan_bench
    python benchmarks/bench_transfer.py --part real --methods align,align+finetune --budgets 0,300,1000
    python benchmarks/bench_transfer.py --part real --methods align --frame mirror --no-scratch
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from handplan.stopping import run_script

TARGET_RATIO = 1.2
HORIZONS = (50, 100)
BUCKETS = ((100, 199), (200, 399))


def _report(curve, target_n: int, seconds: float) -> None:
    from handplan.bench.anchors import bucket_label

    columns = [bucket_label(b) for b in curve.buckets] + list(curve.horizons)
    for c in columns:
        print(f"\n{'horizons drawn in ' + c if isinstance(c, str) else f'H = {c}'} (median position RMSE, mm)")
        print(curve.table(c))
    for line in curve.notes():
        print(f"  {line}")
    meds, ref = curve.medians(), curve.reference_medians()
    for name, row in meds.items():
        if name.startswith("scratch") or target_n not in row:
            continue
        for c in [bucket_label(b) for b in curve.buckets] or list(curve.horizons):
            got = row[target_n][c]
            fewer = [row[n][c] for n in row if 0 < n < target_n]
            ratio = got / ref[c]
            verdict = "met" if ratio <= TARGET_RATIO and all(got <= f for f in fewer) else "not met"
            print(f"{name} at N={target_n}, {c}: {got:.2f} mm = {ratio:.2f}x the new-hand LOO model "
                  f"({ref[c]:.2f}); fewer transitions: {', '.join(f'{f:.2f}' for f in fewer) or '-'}; "
                  f"target <= {TARGET_RATIO}x and no worse than with fewer: {verdict}")
    print(f"({seconds:.0f} s)")


def real_part(args) -> None:
    from handplan.data.dataset import load_any
    from handplan.dynamics.training import train_model
    from handplan.bench.transfer import transfer_curve

    rum = Path(args.rum_dir)
    blue = load_any(rum / f"testpaths_{args.object}_d_v0.pkl")
    red = load_any(rum / f"testpaths_{args.object}_red_d_v0.pkl")
    t0 = time.perf_counter()
    base = train_model("nn", blue, seed=0, threads=1)
    print(f"real {args.object}: base NN on {blue.n_episodes} blue paths ({base.info['transitions']} transitions with "
          f"their mirror images), {red.n_episodes} red paths held out in turn")
    curve = transfer_curve(base, red, args.budgets, args.methods, horizons=HORIZONS, buckets=BUCKETS,
                           starts_per_path=args.starts, threads=1, scratch=not args.no_scratch,
                           frame=args.frame, progress=_progress(t0))
    _report(curve, 1000, time.perf_counter() - t0)


def sim_part(args) -> None:
    from handplan.collection.sim import CollectionConfig, collect, replay_paths, validation_action_sequences
    from handplan.data.dataset import Dataset
    from handplan.dynamics.training import train_model
    from handplan.bench.transfer import transfer_curve

    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    blue_file, adapt_file, val_file = cache / "blue_30000.npz", cache / "red_naive_3000.npz", cache / "red_val8.npz"
    if not blue_file.exists():
        collect(CollectionConfig(object=args.object, hand="blue", transitions=30_000, strategy="shoot", seed=1),
                blue_file, workers=args.workers)
    if not adapt_file.exists():
        collect(CollectionConfig(object=args.object, hand="red", transitions=3000, seed=11), adapt_file)
    if not val_file.exists():
        episodes = replay_paths(args.object, "red", validation_action_sequences(8, seed=5), seed=5)
        Dataset.from_episodes(episodes, {"object": args.object, "strategy": "validation"}).save(val_file)
    blue, adapt, val = Dataset.load(blue_file), Dataset.load(adapt_file), Dataset.load(val_file)
    base = train_model("nn", blue, seed=0, threads=1)
    print(f"sim {args.object}: base NN on {len(blue)} blue-preset transitions; red: {len(adapt)} naive transitions "
          f"to adapt on, {val.n_episodes} validation paths held out in turn ({time.perf_counter() - t0:.0f} s)")
    curve = transfer_curve(base, val, args.budgets, args.methods, adapt_data=adapt, horizons=HORIZONS,
                           buckets=BUCKETS, starts_per_path=args.starts, threads=1, scratch=not args.no_scratch,
                           frame=args.frame, progress=_progress(t0))
    _report(curve, 300, time.perf_counter() - t0)


def _progress(t0):
    def report(done, total):
        print(f"  {done}/{total} held-out path x budget, {time.perf_counter() - t0:.0f} s", flush=True)

    return report


def main() -> None:
    from handplan.dynamics.transfer import METHODS

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=("real", "sim"), default="real")
    default_rum = Path(__file__).resolve().parents[2] / "shared/data/rum/validation"
    ap.add_argument("--rum-dir", default=os.environ.get("HANDPLAN_RUM_DIR", default_rum))
    ap.add_argument("--object", default="cyl35")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--budgets", default="0,100,300,1000,3000")
    ap.add_argument("--starts", type=int, default=50)
    ap.add_argument("--cache", default="/tmp/handplan_bench_transfer")
    ap.add_argument("--frame", default="auto", choices=("auto", "mirror", "none"))
    ap.add_argument("--no-scratch", action="store_true", help="no model from scratch on the same N")
    ap.add_argument("--workers", type=int, default=1, help="collection processes (sim)")
    args = ap.parse_args()
    args.methods = args.methods.split(",")
    args.budgets = [int(b) for b in args.budgets.split(",")]
    real_part(args) if args.part == "real" else sim_part(args)


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_transfer"))
