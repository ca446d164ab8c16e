"""Which route for a new object: one model across objects (object features) and the simulator as prior.

Real blue-hand validation paths of the eight objects (cyl30 cyl35 cyl45 poly10
poly6 sqr30 str40 tri50). Every figure is the median position RMSE (mm) of
rollouts from random start points of the object's real paths at H = 150 and
H = 300, printed as a ratio to the reference GP's 100-199 and 200-399 bucket
medians (`handplan.bench.anchors`), with wall time and data volume per route.

Budgets (the object's own real paths used for training):
  zero-shot      no own path; test on all of them (leave-one-object-out)
  K own paths    K of its paths, test on each of the others in turn
                 (K = all others: leave-one-path-out)

Routes:
  action-mean    each action moves the object by its mean smoothed step on the training paths
  pooled         one nn on the other objects' real paths (+ own), no object input
  objfeat        the same with the object's profile descriptor as input
  sim            nn trained on sim data of the object's profile only
  sim+align      that sim model aligned to the real data (`transfer`, align)
  sim+ft         aligned and fine-tuned on the own paths (`transfer`, align+finetune)

examples:
    OMP_NUM_THREADS=1 python benchmarks/bench_priors.py --routes pooled,objfeat --budgets 0
    OMP_NUM_THREADS=1 python benchmarks/bench_priors.py --routes objfeat --budgets 5 --objects cyl35,tri50
    OMP_NUM_THREADS=1 python benchmarks/bench_priors.py --routes sim,sim+align,sim+ft --budgets 0,1,2,5 \\
        --sim-transitions 30000
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from handplan.bench.anchors import reference_gp
from handplan.bench.evaluate import action_mean_positions, rollout_errors
from handplan.data.dataset import Dataset
from handplan.data.paths import paths_from_file
from handplan.dynamics.training import dataset_from_paths, train_model
from handplan.stopping import run_script

OBJECTS = ("cyl30", "cyl35", "cyl45", "poly10", "poly6", "sqr30", "str40", "tri50")
HORIZONS = (150, 300)
RUM = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "rum" / "validation"


def load_paths(rum: Path) -> dict[str, list]:
    return {o: paths_from_file(rum / f"testpaths_{o}_d_v0.pkl") for o in OBJECTS}


def real_dataset(paths_by_object: dict[str, list]) -> Dataset:
    parts = [dataset_from_paths(ps, {"object": o}) for o, ps in paths_by_object.items() if ps]
    return parts[0] if len(parts) == 1 else Dataset.concatenate(parts)


def sim_dataset(obj: str, transitions: int, cache: Path, workers: int, seed: int = 0) -> tuple[Dataset, float]:
    """Sim data of the object's profile (naive strategy, blue preset), cached; (data, seconds to collect)."""
    from handplan.collection.sim import CollectionConfig, collect

    out = cache / f"sim_{obj}_{transitions}_{seed}.npz"
    if out.is_file():
        data = Dataset.load(out)
        return data, float(data.metadata.get("collect_seconds") or 0.0)
    t0 = time.perf_counter()
    data = collect(CollectionConfig(object=obj, transitions=transitions, seed=seed), out, workers=workers)
    seconds = time.perf_counter() - t0
    data.metadata["collect_seconds"] = seconds
    data.save(out)
    return data, seconds


def evaluate(model, paths, seed: int) -> dict[int, float]:
    if callable(model) and not hasattr(model, "rollout"):  # a baseline's positions
        return rollout_errors(None, paths, HORIZONS, starts_per_path=50, seed=seed, positions=model).rmse
    return rollout_errors(model, paths, HORIZONS, starts_per_path=50, seed=seed).rmse


_SIM_MODELS: dict[str, tuple] = {}  # object -> (sim-trained nn, its training seconds), shared by the budgets


def run_budget(route: str, obj: str, budget: int, paths: dict[str, list], args, log) -> dict:
    """Errors (per horizon, pooled over folds), training seconds, transitions, sim seconds."""
    from handplan.dynamics.transfer import transfer

    own = paths[obj]
    others = {o: ps for o, ps in paths.items() if o != obj}
    if budget == 0:
        folds = [([], list(range(len(own))))]
    else:
        k = min(budget, len(own) - 1)
        # test path j; train on the k paths after it (cyclic): every path is tested once
        folds = [([(j + 1 + i) % len(own) for i in range(k)], [j]) for j in range(len(own))][:args.folds]
    rmse = {h: [] for h in HORIZONS}
    train_s, n_real, sim_s, n_sim = 0.0, 0, 0.0, 0
    sim_model, sim_train_s = _SIM_MODELS.get(obj, (None, 0.0))
    for fold, (train_idx, test_idx) in enumerate(folds):
        own_train = {obj: [own[i] for i in train_idx]} if train_idx else {}
        t0 = time.perf_counter()
        if route == "action-mean":
            pool = dict(others, **own_train) if args.with_others else own_train
            model = action_mean_positions([p for ps in pool.values() for p in ps])
            n_real = sum(len(p.states) - 1 for ps in pool.values() for p in ps)
        elif route in ("pooled", "objfeat"):
            pool = dict(others, **own_train) if args.with_others else own_train
            data = real_dataset(pool)
            names = args.object_features.split(",") if args.object_features else True
            model = train_model(args.kind, data, args.features.split(",") if args.features else None, seed=args.seed,
                                object_features=names if route == "objfeat" else None)
            if route == "objfeat":
                model = model.with_object(obj)
            n_real = max(n_real, len(data))
        else:
            sim, sim_s = sim_dataset(obj, args.sim_transitions, args.cache, args.workers)
            n_sim = len(sim)
            if sim_model is None:
                t1 = time.perf_counter()
                sim_model = train_model("nn", sim, features=["x", "y", "load1", "load2"], seed=args.seed)
                sim_train_s = time.perf_counter() - t1
                _SIM_MODELS[obj] = (sim_model, sim_train_s)
                t0 = time.perf_counter()
            model = sim_model
            if route != "sim" and own_train:
                data = real_dataset(own_train)
                n_real = max(n_real, len(data))
                model = transfer(sim_model, data, "align+finetune" if route == "sim+ft" else "align",
                                 seed=args.seed)
            elif route != "sim":
                model = None  # nothing to adapt to
        train_s += time.perf_counter() - t0
        if model is None:
            return {}
        errs = evaluate(model, [own[i] for i in test_idx], args.seed + fold)
        for h in HORIZONS:
            rmse[h].append(errs.get(h, np.empty(0)))
    med = {h: float(np.median(np.concatenate(rmse[h]))) for h in HORIZONS}
    out = {"route": route, "object": obj, "budget": budget, "others": bool(args.with_others),
           "median": med, "ratio": {h: med[h] / reference_gp(obj, h) for h in HORIZONS},
           "train_seconds_per_fold": train_s / len(folds), "real_transitions": n_real,
           "sim_transitions": n_sim, "sim_seconds": sim_s, "sim_train_seconds": sim_train_s}
    log(out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--routes", default="pooled,objfeat")
    ap.add_argument("--budgets", default="0", help="own paths per fold; 'all' = leave-one-path-out")
    ap.add_argument("--objects", default=",".join(OBJECTS))
    ap.add_argument("--no-others", dest="with_others", action="store_false",
                    help="leave the other objects' real paths out of pooled/objfeat training")
    ap.add_argument("--sim-transitions", type=int, default=30_000)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/handplan_bench_priors"))
    ap.add_argument("--rum", type=Path, default=RUM)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--folds", type=int, help="with own paths: test on the first N paths only (each its own fold)")
    ap.add_argument("--kind", default="nn", help="model kind of the real-data routes (nn, knn, ...)")
    ap.add_argument("--features", help="state columns of the real-data routes (default the training default)")
    ap.add_argument("--object-features", help="descriptor entries of objfeat (default training's)")
    ap.add_argument("--json", type=Path, help="append every row to this JSON-lines file")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    paths = load_paths(args.rum)

    def log(row):
        print(f"{args.kind:4s} {row['route']:10s} {args.features or '':16s} {row['object']:7s} "
              f"K={row['budget']:<3d} others={int(row['others'])} "
              f"H150 {row['median'][150]:5.2f} ({row['ratio'][150]:4.2f}x)  H300 {row['median'][300]:5.2f} "
              f"({row['ratio'][300]:4.2f}x)  train {row['train_seconds_per_fold']:6.1f} s/fold  "
              f"real {row['real_transitions']}  sim {row['sim_transitions']} ({row['sim_seconds']:.0f} s collect, "
              f"{row.get('sim_train_seconds', 0):.0f} s train)",
              flush=True)
        if args.json:
            with open(args.json, "a") as f:
                f.write(json.dumps(row) + "\n")

    rows = []
    for budget in args.budgets.split(","):
        for route in args.routes.split(","):
            for obj in args.objects.split(","):
                k = 10**6 if budget == "all" else int(budget)
                r = run_budget(route, obj, k, paths, args, log)
                if r:
                    rows.append(r)
    objects = args.objects.split(",")
    print("\ndecision table: ratio to the reference GP, H = 150 / H = 300 (<= 1 beats it; target with own "
          "paths: <= 0.8)")
    print(f"{'route':>12} {'K':>3} " + " ".join(f"{o:>11}" for o in objects) + "  wall s/fold")
    for budget in sorted({r["budget"] for r in rows}):
        for route in args.routes.split(","):
            sel = [r for r in rows if r["route"] == route and r["budget"] == budget]
            if sel:
                by = {r["object"]: r for r in sel}
                cells = [f"{by[o]['ratio'][150]:5.2f}/{by[o]['ratio'][300]:5.2f}" if o in by else f"{'-':>11}"
                         for o in objects]
                wall = np.mean([r["train_seconds_per_fold"] for r in sel])
                print(f"{route:>12} {budget:>3} " + " ".join(cells) + f"  {wall:8.1f}")
    for budget in sorted({r["budget"] for r in rows}):
        for route in args.routes.split(","):
            sel = [r for r in rows if r["route"] == route and r["budget"] == budget]
            if sel:
                worst = {h: max(r["ratio"][h] for r in sel) for h in HORIZONS}
                hits = sum(all(r["ratio"][h] <= 1.0 for h in HORIZONS) for r in sel)
                print(f"{route:10s} K={budget}: worst ratio H150 {worst[150]:.2f}x H300 {worst[300]:.2f}x; "
                      f"{hits}/{len(sel)} objects at or below the reference GP in both buckets")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_priors"))
