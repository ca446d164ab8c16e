"""A new object's own K paths: pooled as they are, guarded, or combined (`train --own`), against zero-shot.

Leave-one-object-out over the eight blue-hand validation files: for each
object and K, the same K of its paths (the draw of `evaluate --cv
leave-one-object-out`) join the other seven objects' paths, and four models
are scored on the object's remaining paths with the same start draws: the
zero-shot model (the other objects only), the pooled one (plus the K paths),
the guarded one (`handplan.bench.own_paths.guarded_model`: the pooled
model only when, held out on the K paths' tails, it beats the zero-shot
one) and the combined one (`own_paths_model`, what `handplan train nn
--own` does: the zero-shot members joined with a share of the pooled ones
when, on the tails, that beats the zero-shot model by the margin). Both
choices score the same model trained with the paths' heads. Figures: median
position RMSE as a ratio to the reference GP, buckets 100-199 / 200-399,
horizons drawn across each bucket.

--shares and --margins also score other settings of the combined model
(`POOLED_SHARE` at every K, `MARGIN`) on the same fits, for choosing them
leave-one-object-out: a share of 0 is the zero-shot model.

    python benchmarks/bench_own_paths.py
    python benchmarks/bench_own_paths.py --k 1,2,5 --starts 30 --workers 2 --json own_paths.json
    python benchmarks/bench_own_paths.py --objects cyl45,str40 --k 1
    python benchmarks/bench_own_paths.py --k 1,2,5 --starts 30 --workers 2 --shares 0,0.25,0.4,0.5,0.6,0.75,1

Measured (the last command, 26 min on the shared 2-core machine; README): the combined model is never
worse than zero-shot on the 24 (object, K) cells, mean ratio 0.665 / 0.646 / 0.776 at K = 1 / 2 / 5
against zero-shot's 0.668 / 0.657 / 0.879 (guarded 0.658 / 0.649 / 0.769, worse on 6 cells).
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
from handplan.bench.own_paths import (combined, guarded_model, member_counts, own_paths_model, split_path, tail_error,
                                      trial_model)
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
    """Every K of one held-out object: zero-shot, pooled, guarded and combined on the same tested paths
    (and, with `shares`, the combination of each share, its tail and test figures)."""
    i, objects, ks, starts, seed, shares = task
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
        trial = trial_model("nn", others, trained, meta, seed=seed)
        guarded, choice = guarded_model("nn", others, trained, meta, seed=seed, zero_shot=zero, pooled=pooled,
                                        trial=trial)
        model, own_choice = own_paths_model("nn", others, trained, meta, seed=seed, zero_shot=zero, pooled=pooled,
                                            trial=trial)
        row = {"object": obj, "k": k, "tested": len(tested),
               "zero_shot": ratios(zero, tested, obj, starts, seed + i),
               "pooled": ratios(pooled, tested, obj, starts, seed + i),
               "guarded": ratios(guarded, tested, obj, starts, seed + i), "choice": choice.to_dict(),
               "combined": ratios(model, tested, obj, starts, seed + i), "own_choice": own_choice.to_dict()}
        if shares:
            tails = [split_path(p)[1] for p in trained]
            row["shares"] = {}
            for share in shares:
                counts = (3, 0) if share == 0 else member_counts(share, zero.regressor.ensemble)
                cand = zero if share == 0 else combined(zero, trial, counts)
                row["shares"][str(share)] = {
                    "counts": list(counts), "tail_mm": tail_error(cand, tails, seed),
                    "test": ratios(zero if share == 0 else combined(zero, pooled, counts), tested, obj, starts, seed + i)}
        row["seconds"] = round(time.perf_counter() - t0, 1)
        rows.append(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--objects", default=",".join(OBJECTS), help="objects held out in turn (default: all eight)")
    ap.add_argument("--k", default="1,2,5", help="own paths added (default 1,2,5)")
    ap.add_argument("--starts", type=int, default=30, help="rollouts per path and bucket (default 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--shares", metavar="S,S,...", help="also score the combination of each pooled share (e.g. "
                                                         "0,0.25,0.4,0.5,0.6,0.75,1) on the same fits")
    ap.add_argument("--margins", default="0,0.01,0.02,0.03,0.05,0.1", metavar="M,M,...",
                    help="with --shares: the margins the leave-one-object-out choice of the settings tries")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    held = [o.strip() for o in args.objects.split(",") if o.strip()]
    ks = [int(k) for k in args.k.split(",")]
    shares = [float(s) for s in args.shares.split(",")] if args.shares else []
    tasks = [(OBJECTS.index(o), OBJECTS, ks, args.starts, args.seed, shares) for o in held]
    rows = []
    with ProcessPoolExecutor(args.workers) as pool:
        for n, part in enumerate(pool.map(run_object, tasks)):
            rows += part
            print(f"[{n + 1}/{len(tasks)}] {part[0]['object']} done ({part[-1]['seconds']:.0f} s): "
                  + "; ".join(f"K={r['k']} zero-shot {r['zero_shot'][0]:.2f}/{r['zero_shot'][1]:.2f}, pooled "
                              f"{r['pooled'][0]:.2f}/{r['pooled'][1]:.2f}, guarded {r['choice']['chosen']}, "
                              f"combined {r['own_choice']['chosen']}" for r in part), file=sys.stderr, flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    print_table(rows)
    if shares:
        print_settings(rows, shares, [float(m) for m in args.margins.split(",")], ks)
    return 0


NAMES = ("zero_shot", "pooled", "guarded", "combined")


def worst_cell(row, name) -> float:
    """The larger of the two buckets' ratios of `name` to zero-shot in one (object, K) row."""
    return max(row[name][0] / row["zero_shot"][0], row[name][1] / row["zero_shot"][1])


def print_table(rows) -> None:
    print("ratio to the reference GP, 100-199 / 200-399 (tested on the object's paths not trained on)")
    print(f"{'object':<7} {'K':>2} " + " ".join(f"{n.replace('_', '-'):>12}" for n in NAMES)
          + "  guarded, combined: chosen (tail RMSE zero-shot / candidate mm)")
    for r in rows:
        cells = " ".join(f"{r[n][0]:.2f} / {r[n][1]:.2f}".rjust(12) for n in NAMES)
        g, c = r["choice"], r["own_choice"]
        print(f"{r['object']:<7} {r['k']:>2} {cells}  {g['chosen']} ({g['zero_shot_mm']:.2f} / {g['pooled_mm']:.2f}), "
              f"{c['chosen']} ({c['zero_shot_mm']:.2f} / {c['pooled_mm']:.2f})")
    print("per K: mean over the cells; worst (object, K) cell / zero-shot; cells worse than zero-shot in a bucket")
    for k in sorted({r["k"] for r in rows}):
        part = [r for r in rows if r["k"] == k]
        print(f"K={k}: " + "; ".join(
            f"{n} {np.mean([v for r in part for v in r[n]]):.3f}"
            + ("" if n == "zero_shot" else f" (worst {max(worst_cell(r, n) for r in part):.2f}, "
                                           f"{sum(worst_cell(r, n) > 1 + 1e-9 for r in part)} worse)") for n in NAMES))
    for n in NAMES:
        m = np.mean([v for r in rows for v in r[n]])
        extra = "" if n == "zero_shot" else (f"; worse than zero-shot in a bucket: "
                                             f"{sum(worst_cell(r, n) > 1 + 1e-9 for r in rows)} of {len(rows)} (object, K)")
        print(f"mean {n}: {m:.3f}{extra}")


def settings_cell(row, share: float, margin: float) -> tuple[list[float], float]:
    """The test ratios and worst cell / zero-shot of the combination of `share` under `margin`."""
    s = row["shares"][str(share)]
    if share and s["tail_mm"] < (1.0 - margin) * row["own_choice"]["zero_shot_mm"]:
        return s["test"], max(s["test"][0] / row["zero_shot"][0], s["test"][1] / row["zero_shot"][1])
    return row["zero_shot"], 1.0


def print_settings(rows, shares, margins, ks) -> None:
    """Every (share per K, margin) scored over the objects; then the choice made with each object left out."""
    import itertools

    objects = sorted({r["object"] for r in rows})
    by = {(r["object"], r["k"]): r for r in rows}

    def score(objs, per_k, margin):
        cells = [settings_cell(by[(o, k)], per_k[k], margin) for o in objs for k in ks]
        return sum(w > 1 + 1e-9 for _, w in cells), float(np.mean([v for c, _ in cells for v in c]))

    options = [(dict(zip(ks, combo)), m) for combo in itertools.product(shares, repeat=len(ks)) for m in margins]
    ranked = sorted(options, key=lambda o: score(objects, *o))
    print("settings over all objects (shares by K, margin): cells worse than zero-shot, mean ratio; best 10")
    for per_k, m in ranked[:10]:
        w, mean = score(objects, per_k, m)
        print(f"  shares {per_k} margin {m}: {w} worse, mean {mean:.3f}")
    print("chosen with each object left out (fewest worse cells, then the lowest mean), applied to it:")
    for o in objects:
        per_k, m = min(options, key=lambda opt: score([p for p in objects if p != o], *opt))
        cells = [settings_cell(by[(o, k)], per_k[k], m)[1] for k in ks]
        print(f"  {o}: shares {per_k} margin {m}: worst cell / zero-shot " + ", ".join(f"{c:.3f}" for c in cells))


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_own_paths"))
