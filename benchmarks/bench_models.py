"""Prediction accuracy of the learned models, with the reference protocol.

1. Sim: a model trained on N sim transitions of cyl35 (default 100,000),
   tested on sim validation paths (fixed action sequences replayed from fresh
   grasps): median position RMSE by horizon; target < 1 mm at H = 100.
2. Real: leave-one-path-out on the shared blue-hand validation files, per
   object, next to the reference GP (trained on ~300,000 real transitions) and
   a constant-velocity baseline; the target is a median at or below the
   reference's at H = 100 and H = 200. `--real-loo` runs this part only and
   ends with the H = 100 / 200 table of every kind against the reference.
   `--pool-cylinders` also trains every cylinder's folds on the other
   cylinders' paths (same hand; more data than the reference protocol).
   `--smooth 0` trains on the raw (unsmoothed) paths, `--features` overrides
   the default features (the figures before smoothing: `--smooth 0
   --features auto-angle`, i.e. with the angle for non-circular objects).
   `--pool-all` trains every object's folds on the other seven objects' paths.
3. `--looo`: leave-one-object-out over the blue-hand files, one table per
   configuration (`--configs`): per object, our bucket medians over the
   reference GP's, with K (`--target-paths`) of the object's own paths
   trained on and not tested on; the decision table for the real-data
   training defaults.
4. `--lopo-pooled`: the object's own paths and everything else: per object,
   leave-one-path-out with every other object's paths in each fold's
   training data (one table row per configuration).

    python benchmarks/bench_models.py                  # both parts
    python benchmarks/bench_models.py --skip-real --kinds nn,knn
    python benchmarks/bench_models.py --real-loo --kinds nn,knn
    python benchmarks/bench_models.py --real-loo --kinds nn --baseline
    python benchmarks/bench_models.py --real-loo --kinds nn --objects cyl30,cyl35,cyl45 --pool-cylinders
    python benchmarks/bench_models.py --looo --configs default,context --target-paths 0,5
    python benchmarks/bench_models.py --lopo-pooled --configs default,objsize
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from handplan.bench import evaluate as ev
from handplan.collection.sim import CollectionConfig, collect, replay_paths, validation_action_sequences
from handplan.data.dataset import Dataset
from handplan.data.paths import EvalPath, paths_from_file
from handplan.dynamics.training import dataset_from_paths, train_model
from handplan.stopping import run_script

HORIZONS = (10, 50, 100, 200, 400)
REAL_HORIZONS = (10, 50)  # the real tables: these, then the reference's buckets
CYLINDERS = ("cyl30", "cyl35", "cyl45")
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
    paths = [EvalPath(np.vstack([e.states, e.next_states[-1:]]), e.actions, f"val{i}")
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


def _features(spec: str | None, obj: str):
    if spec is None:
        return None
    if spec == "auto-angle":  # the simulated-data default: with the angle for non-circular objects
        from handplan.dynamics.training import default_features

        return default_features(obj, real=False)
    return spec.split(",")


def real_part(kinds, objects, rum_dir: Path, starts: int, smooth: int | None = None,
              features: str | None = None, threads: int | None = None, mirror: bool | None = None,
              hidden: tuple[int, ...] | None = None, seed: int = 0, ensemble: int | None = None,
              pool_cylinders: bool = False, pool_all: bool = False, context: bool | None = None) -> None:
    from handplan.bench.anchors import REFERENCE_BUCKETS, bucket_label, reference_gp_bucket

    print(f"\nreal blue hand, leave-one-path-out (median position RMSE, mm; {starts} starts per path and horizon "
          f"or bucket; buckets {', '.join(bucket_label(b) for b in REFERENCE_BUCKETS)} with horizons drawn across "
          f"each; smoothing {'default' if smooth is None else smooth}, features {features or 'default'}, "
          f"mirror {'default' if mirror is None else mirror}, context {'default' if context is None else context}, "
          f"nn hidden {hidden or 'default'}, training seed {seed}"
          f"{', cylinders pooled' if pool_cylinders else ''}{', all other objects pooled' if pool_all else ''})")
    cols = [f"H={h}" for h in REAL_HORIZONS] + [bucket_label(b) for b in REFERENCE_BUCKETS]
    print(f"{'object':>8} {'model':>10} " + " ".join(f"{c:>7}" for c in cols) + "   fit s/model")
    table = {}
    for obj in objects:
        f = rum_dir / f"testpaths_{obj}_d_v0.pkl"
        if not f.exists():
            print(f"{obj:>8} (no file)")
            continue
        paths = paths_from_file(f)
        pooled = []
        group = BLUE if pool_all else CYLINDERS if pool_cylinders and obj in CYLINDERS else ()
        for other in group:
            g = rum_dir / f"testpaths_{other}_d_v0.pkl"
            if other != obj and g.exists():
                pooled += paths_from_file(g)
        ref = [reference_gp_bucket(obj, b) for b in REFERENCE_BUCKETS]
        print(f"{obj:>8} {'ref GP':>10} " + " ".join(f"{'-':>7}" for _ in REAL_HORIZONS) + " "
              + " ".join(f"{r:7.2f}" for r in ref))
        base = ev.rollout_errors(None, paths, REAL_HORIZONS, starts, positions=ev.constant_velocity_positions,
                                 buckets=REFERENCE_BUCKETS)
        print(f"{'':>8} {'const-vel':>10} " + " ".join(f"{v:7.2f}" for v in
                                                       [*base.median().values(), *base.bucket_median().values()]))
        for kind in kinds:
            fit_times = []

            def train(subset, kind=kind):
                opts = {"threads": threads, "hidden": hidden, "ensemble": ensemble} if kind == "nn" else {}
                t0 = time.perf_counter()
                model = train_model(kind, dataset_from_paths(subset + pooled, {"object": obj}), _features(features, obj),
                                    context, smooth=smooth, mirror=mirror, seed=seed, **opts)
                fit_times.append(time.perf_counter() - t0)
                return model

            errs, _ = ev.leave_one_path_out(train, paths, REAL_HORIZONS, starts, buckets=REFERENCE_BUCKETS)
            med = errs.bucket_median()
            table[obj, kind] = med
            print(f"{'':>8} {kind:>10} " + " ".join(f"{v:7.2f}" for v in [*errs.median().values(), *med.values()])
                  + f"   {np.mean(fit_times):5.1f}", flush=True)
    if not table:
        return
    labels = " / ".join(bucket_label(b) for b in REFERENCE_BUCKETS)
    print(f"\n{labels} median RMSE (mm) against the reference GP (* = at or below it; ratio = ours / its)")
    print(f"{'object':>8} {'ref GP':>12} " + " ".join(f"{k:>14} {'ratio':>11}" for k in kinds))
    for obj in objects:
        if (obj, kinds[0]) not in table:
            continue
        r = [reference_gp_bucket(obj, b) for b in REFERENCE_BUCKETS]
        cells = []
        for kind in kinds:
            m = table[obj, kind]
            cells.append(" ".join(f"{m[b]:5.2f}{'*' if m[b] <= rr else ' '}" for b, rr in zip(REFERENCE_BUCKETS, r))
                         + " " + "/".join(f"{m[b] / rr:5.2f}" for b, rr in zip(REFERENCE_BUCKETS, r)))
        print(f"{obj:>8} {r[0]:5.2f} {r[1]:5.2f}  " + " ".join(f"{c:>26}" for c in cells))
    for kind in kinds:
        ratios = [table[o, kind][b] / reference_gp_bucket(o, b) for o in objects if (o, kind) in table
                  for b in REFERENCE_BUCKETS]
        print(f"{kind}: at or below the reference in {sum(x <= 1.0 for x in ratios)} of {len(ratios)} cells, "
              f"at or below 0.8x in {sum(x <= 0.8 for x in ratios)}; mean ratio {np.mean(ratios):.2f}, "
              f"max {max(ratios):.2f}")


#: leave-one-object-out and pooled leave-one-path-out configurations: train_model options on top of the
#: defaults. The README's variants of the former default (the mirror image on) keep it on explicitly.
LOOO_CONFIGS = {
    "default": {},
    "mirror": {"mirror": True},  # the mirror image added (the default before, whatever the number of paths)
    "no-mirror": {"mirror": False},
    "context": {"context": True, "mirror": True},  # the episode-start context (an earlier default)
    "no-context": {"context": False},
    "raw": {"smooth": 0, "mirror": True},
    "smooth31": {"smooth": 31, "mirror": True},
    "2x200": {"hidden": (200, 200)},
    "2x128": {"hidden": (128, 128), "mirror": True},
    "single": {"ensemble": 1},
    "ensemble5": {"ensemble": 5},
    "angle": {"features": ["x", "y", "load1", "load2", "angle"], "mirror": False},
    "ms30": {"multistep": 30, "mirror": True},  # fine-tuned on 30-step rollouts (`train --multistep 30`)
    "objsize": {"object_features": True},  # the object's size as an input (`train --object-features`)
    "objshape": {"object_features": ["width", "height", "sqrt_area", "gyration_radius", "min_radius",
                                     "mean_radius", "max_radius"]},
}


def looo_part(configs, objects, rum_dir: Path, starts: int, target_paths, workers: int, seed: int = 0) -> None:
    """Leave-one-object-out over the blue-hand files: per configuration and object, our bucket medians as
    a ratio to the reference GP's (the decision table for the real-data training defaults)."""
    from handplan.bench.anchors import REFERENCE_BUCKETS, reference_gp_bucket
    from handplan.executor import get_executor

    files = [rum_dir / f"testpaths_{o}_d_v0.pkl" for o in objects]
    data = [(o, paths_from_file(f)) for o, f in zip(objects, files)]
    print(f"\nreal blue hand, leave-one-object-out over {', '.join(objects)} (median position RMSE, mm, over "
          f"the buckets {', '.join(f'{lo}-{hi}' for lo, hi in REFERENCE_BUCKETS)}, horizons drawn across each; "
          f"{starts} starts per path and bucket; ratio = ours / reference GP; K = the object's own paths "
          f"trained on, not tested on)")
    cv = ev.rollout_errors(None, [p for _, ps in data for p in ps], (), starts, seed,
                           positions=ev.constant_velocity_positions, buckets=REFERENCE_BUCKETS)
    print("constant-velocity baseline, all objects: " + " / ".join(
        f"{v:.2f}" for v in cv.bucket_median().values()) + " mm")
    head = f"{'config':>18} {'K':>2} " + " ".join(f"{o:>11}" for o in objects) + "   max   mean  <=1   fit s"
    for name in configs:
        opts = LOOO_CONFIGS[name]
        setup = ev.ObjectFoldSetup(data, "nn", {"object": None}, dict(opts), (), starts, seed, REFERENCE_BUCKETS)
        tasks = ev.object_fold_tasks(setup, target_paths)
        t0 = time.perf_counter()
        with get_executor("local", workers) as ex:
            results = ev.leave_one_object_out_on(ex, setup, tasks)
        wall = time.perf_counter() - t0
        print(f"\n{name}: {opts or 'the defaults'}; {results[tasks[0]].choices}; wall {wall:.0f} s")
        print(head)
        for k in target_paths:
            cells, ratios, fit = [], [], 0.0
            for i, o in enumerate(objects):
                r = results.get((i, k))
                if r is None:
                    cells.append(f"{'-':>11}")
                    continue
                med = r.errors.bucket_median()
                rr = [med[b] / reference_gp_bucket(o, b) for b in REFERENCE_BUCKETS]
                ratios += rr
                fit += r.fit_seconds
                cells.append(f"{rr[0]:5.2f}/{rr[1]:5.2f}")
            print(f"{name:>18} {k:>2} " + " ".join(cells) + f" {max(ratios):5.2f} {np.mean(ratios):6.2f} "
                  f"{sum(x <= 1.0 for x in ratios):2d}/{len(ratios)} {fit:6.0f}", flush=True)
        print(f"{'':>18} {'mm':>2} " + " ".join(
            "/".join(f"{results[(i, target_paths[0])].errors.bucket_median()[b]:.2f}" for b in REFERENCE_BUCKETS)
            .rjust(11) for i in range(len(objects))))


def lopo_pooled_part(configs, objects, rum_dir: Path, starts: int, workers: int, seed: int = 0) -> None:
    """The object's own paths and everything else: per object, leave-one-path-out on its file with every
    other object's paths added to each fold's training data; bucket medians as a ratio to the reference GP."""
    from handplan.bench.anchors import REFERENCE_BUCKETS, reference_gp_bucket
    from handplan.executor import get_executor

    data = {o: paths_from_file(rum_dir / f"testpaths_{o}_d_v0.pkl") for o in objects}
    print(f"\nreal blue hand, leave-one-path-out with the other objects pooled ({', '.join(objects)}; median "
          f"position RMSE, mm, buckets {', '.join(f'{lo}-{hi}' for lo, hi in REFERENCE_BUCKETS)}, horizons drawn "
          f"across each; {starts} starts per path and bucket; ratio = ours / reference GP; every path of every "
          f"object held out in turn)")
    print(f"{'config':>18} " + " ".join(f"{o:>11}" for o in objects) + "   max   mean  <=1 <=0.8  fit s  wall s")
    with get_executor("local", workers) as ex:  # one pool for every configuration and object
        for name in configs:
            opts = LOOO_CONFIGS[name]
            cells, mm, ratios, fit = [], [], [], 0.0
            t0 = time.perf_counter()
            for o in objects:
                pooled = tuple(p for q in objects if q != o for p in data[q])
                setup = ev.FoldSetup(data[o], "nn", {"object": o}, dict(opts), (), starts, seed, pooled,
                                     REFERENCE_BUCKETS)
                total, rows = ev.leave_one_path_out_on(ex, setup)
                med = total.bucket_median()
                rr = [med[b] / reference_gp_bucket(o, b) for b in REFERENCE_BUCKETS]
                ratios += rr
                fit += sum(r["fit_seconds"] for r in rows)
                cells.append(f"{rr[0]:5.2f}/{rr[1]:5.2f}")
                mm.append("/".join(f"{med[b]:.2f}" for b in REFERENCE_BUCKETS))
            print(f"{name:>18} " + " ".join(cells) + f" {max(ratios):5.2f} {np.mean(ratios):6.2f} "
                  f"{sum(x <= 1.0 for x in ratios):2d}/{len(ratios)} {sum(x <= 0.8 for x in ratios):2d}/"
                  f"{len(ratios)} {fit:6.0f} {time.perf_counter() - t0:7.0f}")
            print(f"{'mm':>18} " + " ".join(c.rjust(11) for c in mm), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kinds", default="nn,knn")
    ap.add_argument("--objects", default=",".join(BLUE))
    ap.add_argument("--transitions", type=int, default=100_000)
    ap.add_argument("--starts", type=int, default=30)
    ap.add_argument("--cache", default="/tmp/handplan_bench")
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--real-loo", action="store_true", help="the real leave-one-path-out part only")
    ap.add_argument("--smooth", type=int, help="training-trajectory smoothing window (default: the training default)")
    ap.add_argument("--features", help="comma-separated features, or auto-angle (default: the training default)")
    ap.add_argument("--seed", type=int, default=0, help="training seed of the real part (NN results vary with it)")
    ap.add_argument("--ensemble", type=int, help="nn ensemble members of the real part")
    ap.add_argument("--no-mirror", action="store_true", help="no mirror-image augmentation")
    ap.add_argument("--baseline", action="store_true",
                    help="the recipe before the real-data defaults: raw paths, angle, no mirror, nn 2 x 200")
    ap.add_argument("--threads", type=int, help="nn training threads (1 for a one-core measurement)")
    ap.add_argument("--looo", action="store_true",
                    help="leave-one-object-out over the blue-hand files, per configuration (--configs)")
    ap.add_argument("--lopo-pooled", action="store_true",
                    help="leave-one-path-out per object with every other object's paths pooled, per configuration")
    ap.add_argument("--configs", default="default",
                    help=f"--looo, --lopo-pooled: comma-separated configurations of {', '.join(LOOO_CONFIGS)}")
    ap.add_argument("--target-paths", default="0", help="--looo: own paths trained on, e.g. 0,1,2,5")
    ap.add_argument("--workers", type=int, default=2, help="--looo: folds in parallel")
    ap.add_argument("--pool-all", action="store_true",
                    help="train each object's folds on the other blue-hand objects' paths too")
    ap.add_argument("--no-context", action="store_true", help="no episode-start context")
    ap.add_argument("--pool-cylinders", action="store_true",
                    help="train each cylinder's folds on the other cylinders' paths too (same hand)")
    args = ap.parse_args()
    mirror, hidden = (False if args.no_mirror else None), None
    if args.baseline:
        args.smooth, args.features, mirror, hidden = 0, args.features or "auto-angle", False, (200, 200)
    rum = Path(os.environ.get("HANDPLAN_RUM_DIR", Path(__file__).resolve().parents[2] / "shared/data/rum/validation"))
    if args.lopo_pooled:
        lopo_pooled_part(args.configs.split(","), args.objects.split(","), rum, args.starts, args.workers, args.seed)
        return
    if args.looo:
        looo_part(args.configs.split(","), args.objects.split(","), rum, args.starts,
                  [int(k) for k in args.target_paths.split(",")], args.workers, args.seed)
        return
    if args.real_loo:
        args.skip_sim, args.skip_real = True, False
    kinds = args.kinds.split(",")
    if not args.skip_sim:
        sim_part(kinds, args.transitions, Path(args.cache))
    if not args.skip_real:
        real_part(kinds, args.objects.split(","), rum, args.starts, args.smooth, args.features, args.threads,
                  mirror, hidden, args.seed, args.ensemble, args.pool_cylinders, args.pool_all,
                  False if args.no_context else None)


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_models"))
