"""A new object's own K paths: pooled as they are, or guarded (kept only when they help), against zero-shot.

Leave-one-object-out over the eight blue-hand validation files: for each
object and K, the same K of its paths (the draw of `evaluate --cv
leave-one-object-out`) join the other seven objects' paths, and three models
are scored on the object's remaining paths with the same start draws: the
zero-shot model (the other objects only), the pooled one (plus the K paths)
and the guarded one (`handplan.bench.own_paths.guarded_model`: the pooled
model only when, held out on the K paths' tails, it beats the zero-shot
one). Figures: median position RMSE as a ratio to the reference GP, buckets
100-199 / 200-399, horizons drawn across each bucket.

    python benchmarks/bench_own_paths.py
    python benchmarks/bench_own_paths.py --k 1,2,5 --starts 30 --workers 2 --json own_paths.json
    python benchmarks/bench_own_paths.py --objects cyl45,str40 --k 1
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from handplan.bench.anchors import REFERENCE_BUCKETS, reference_gp_bucket
from handplan.bench.evaluate import rollout_errors
from handplan.bench.own_paths import guarded_model
from handplan.data.paths import paths_from_file
from handplan.dynamics.training import dataset_from_paths, train_model
from handplan.stopping import run_script

OBJECTS = ("cyl30", "cyl35", "cyl45", "sqr30", "poly6", "poly10", "str40", "tri50")


def rum_dir() -> Path:
    env = os.environ.get("HANDPLAN_RUM_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared/data/rum/validation"


def ratios(model, tested, obj, starts, seed) -> list[float]:
    errs = rollout_errors(model, tested, (), starts, seed, buckets=REFERENCE_BUCKETS)
    return [float(np.median(errs.bucket_rmse[b])) / reference_gp_bucket(obj, b) for b in REFERENCE_BUCKETS]


def run_object(task) -> list[dict]:
    """Every K of one held-out object: zero-shot, pooled and guarded on the same tested paths."""
    i, objects, ks, starts, seed = task
    files = {o: paths_from_file(rum_dir() / f"testpaths_{o}_d_v0.pkl") for o in objects}
    obj = objects[i]
    own = files[obj]
    others = [p for o in objects if o != obj for p in files[o]]
    order = np.random.default_rng([seed, i]).permutation(len(own))  # as evaluate's ObjectFoldSetup draws them
    meta = {"object": None}
    t0 = time.perf_counter()
    zero = train_model("nn", dataset_from_paths(others, meta), seed=seed)
    rows = []
    for k in ks:
        trained, tested = [own[j] for j in sorted(order[:k])], [own[j] for j in sorted(order[k:])]
        pooled = train_model("nn", dataset_from_paths(others + trained, meta), seed=seed)
        guarded, choice = guarded_model("nn", others, trained, meta, seed=seed, zero_shot=zero, pooled=pooled)
        rows.append({"object": obj, "k": k, "tested": len(tested),
                     "zero_shot": ratios(zero, tested, obj, starts, seed + i),
                     "pooled": ratios(pooled, tested, obj, starts, seed + i),
                     "guarded": ratios(guarded, tested, obj, starts, seed + i), "choice": choice.to_dict(),
                     "seconds": round(time.perf_counter() - t0, 1)})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--objects", default=",".join(OBJECTS), help="objects held out in turn (default: all eight)")
    ap.add_argument("--k", default="1,2,5", help="own paths added (default 1,2,5)")
    ap.add_argument("--starts", type=int, default=30, help="rollouts per path and bucket (default 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    held = [o.strip() for o in args.objects.split(",") if o.strip()]
    ks = [int(k) for k in args.k.split(",")]
    tasks = [(OBJECTS.index(o), OBJECTS, ks, args.starts, args.seed) for o in held]
    rows = []
    with ProcessPoolExecutor(args.workers) as pool:
        for n, part in enumerate(pool.map(run_object, tasks)):
            rows += part
            print(f"[{n + 1}/{len(tasks)}] {part[0]['object']} done ({part[-1]['seconds']:.0f} s): "
                  + "; ".join(f"K={r['k']} zero-shot {r['zero_shot'][0]:.2f}/{r['zero_shot'][1]:.2f}, pooled "
                              f"{r['pooled'][0]:.2f}/{r['pooled'][1]:.2f}, guarded {r['choice']['chosen']}"
                              for r in part), file=sys.stderr, flush=True)
    print("ratio to the reference GP, 100-199 / 200-399 (tested on the object's paths not trained on)")
    print(f"{'object':<7} {'K':>2} {'zero-shot':>12} {'pooled':>12} {'guarded':>12}  choice (tail RMSE zero/pooled mm)")
    worse = {"pooled": 0, "guarded": 0}
    for r in rows:
        cells = []
        for name in ("zero_shot", "pooled", "guarded"):
            a, b = r[name]
            cells.append(f"{a:.2f} / {b:.2f}")
            if name != "zero_shot" and (a > r["zero_shot"][0] + 1e-9 or b > r["zero_shot"][1] + 1e-9):
                worse[name] += 1
        c = r["choice"]
        print(f"{r['object']:<7} {r['k']:>2} {cells[0]:>12} {cells[1]:>12} {cells[2]:>12}  {c['chosen']} "
              f"({c['zero_shot_mm']:.2f} / {c['pooled_mm']:.2f})")
    for name in ("zero_shot", "pooled", "guarded"):
        m = np.mean([v for r in rows for v in r[name]])
        print(f"mean {name}: {m:.3f}" + (f"; worse than zero-shot in a bucket: {worse[name]} of {len(rows)} "
                                          "(object, K)" if name in worse else ""))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_own_paths"))
