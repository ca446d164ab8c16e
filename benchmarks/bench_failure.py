"""Failure classification on sim data (the reference's Table 3: eight classifiers'
accuracy at predicting a drop) and the action gate.

For each object (default cyl35, poly10, sqr30, tri50, str40):

1. sim data, cached in --data-dir: a naive collection (default 150,000
   transitions; drops happen about once per 4,000 transitions, all by
   opening too far) and a long-hold collection (50,000 transitions, actions
   held 40-200 steps: drops and also overloads, about once per 1,000);
2. the eight classifiers trained on balanced, episode-split data with
   --k-before labels; tables of balanced accuracy (rows classifiers, columns
   objects) next to the reference's figures, for naive data and for naive +
   long-hold data, and precision / recall of "fail";
3. the gate against the simulator: from states along fresh exploration
   episodes every one of the 8 actions is applied for 5 steps from the
   saved simulator state; reported: how often the gate (best classifier,
   threshold 0.5) refuses the actions that really fail vs the others (all,
   and "calm": probe points more than 50 steps from a drop), and the ROC
   AUC of its P(fail);
4. the choice of k_before (cyl35): balanced accuracy and gate quality per k;
5. gate query time per state-action in batches of 8 (and one at a time).

    python benchmarks/bench_failure.py                        # everything, about 10 minutes
    python benchmarks/bench_failure.py --objects cyl35 --transitions 50000 --no-k-sweep
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from handplan.collection.sim import CollectionConfig, collect
from handplan.failure import (CLASSIFIER_NAMES, CLASSIFIERS, FailureGate, compare_classifiers, format_table,
                              load_labelled, prepare_splits, select)
from handplan.failure.compare import GATE_BUDGET
from handplan.failure.probe import probe_actions
from handplan.stopping import run_script

OBJECTS = ("cyl35", "poly10", "sqr30", "tri50", "str40")
TARGET_BALANCED_ACCURACY = 0.97
LONG_HOLDS = (40, 200)


def dataset(data_dir: Path, obj: str, transitions: int, seed: int, workers: int, holds=None) -> Path:
    tag = "naive" if holds is None else f"hold{holds[0]}-{holds[1]}"
    path = data_dir / f"{obj}_{tag}_{transitions}_s{seed}.npz"
    if not path.exists():
        t0 = time.perf_counter()
        kw = {} if holds is None else {"hold_steps": tuple(holds)}
        data = collect(CollectionConfig(object=obj, transitions=transitions, seed=seed, **kw), path, workers=workers)
        print(f"  collected {path.name}: {len(data)} transitions, {int(data.failed.sum())} failures, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    return path


def gate_vs_sim(gate: FailureGate, probes) -> dict:
    from sklearn.metrics import roc_auc_score

    g = probes.subset(probes.in_grasp)
    refused = ~gate.allowed(g.states, g.actions)
    p = gate.p_fail(g.states, g.actions)
    out = {"probes": int(len(g)), "failing": int(g.failed.sum()),
           "refused_failing": float(refused[g.failed].mean()) if g.failed.any() else float("nan"),
           "refused_ok": float(refused[~g.failed].mean()),
           # ordinary operation: probe points more than 50 steps from the exploration episode's own drop
           "refused_ok_calm": float(refused[~g.failed & ((g.steps_before_drop < 0) | (g.steps_before_drop > 50))].mean()),
           "auc": float(roc_auc_score(g.failed, p)) if 0 < g.failed.sum() < len(g) else float("nan")}
    for reason in np.unique(g.reason[g.failed]):
        rows = g.failed & (g.reason == reason)
        out[f"refused_{reason}"] = float(refused[rows].mean())
    return out


def train_all(files, names, seed):
    split = prepare_splits(files, seed=seed)[0]
    t0 = time.perf_counter()
    res = compare_classifiers(split, names, seed=seed)
    return split, res, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-dir", default="/tmp/handplan_bench")
    ap.add_argument("--objects", default=",".join(OBJECTS))
    ap.add_argument("--transitions", type=int, default=150_000, help="naive transitions per object (>= 50,000)")
    ap.add_argument("--hold-transitions", type=int, default=50_000, help="long-hold transitions per object (0: none)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--k-before", type=int, default=5)
    ap.add_argument("--k-sweep", default="0,2,3,5,8,12,20")
    ap.add_argument("--no-k-sweep", action="store_true")
    ap.add_argument("--probe-episodes", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write all figures to this JSON file")
    args = ap.parse_args()
    data_dir = Path(args.data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    objects = [o.strip() for o in args.objects.split(",") if o.strip()]
    report: dict = {"k_before": args.k_before, "objects": {}}

    print(f"data in {data_dir} (cached between runs)", flush=True)
    naive, holds = {}, {}
    for obj in objects:
        naive[obj] = dataset(data_dir, obj, args.transitions, args.seed, args.workers)
        if args.hold_transitions:
            holds[obj] = dataset(data_dir, obj, args.hold_transitions, args.seed + 1, args.workers, LONG_HOLDS)

    tables = {"naive": {}, "naive+holds": {}}
    splits = {"naive": {}, "naive+holds": {}}
    for obj in objects:
        variants = [("naive", [naive[obj]])]
        if obj in holds:
            variants.append(("naive+holds", [naive[obj], holds[obj]]))
        for tag, paths in variants:
            files = [load_labelled(p, k_before=args.k_before) for p in paths]
            split, res, seconds = train_all(files, CLASSIFIER_NAMES, args.seed)
            tables[tag][obj] = res
            splits[tag][obj] = split
            print(f"  {obj} {tag}: balanced train {len(split.train)} rows, test {len(split.test)} "
                  f"({split.test.n_fail} fail); 8 classifiers in {seconds:.0f} s", flush=True)

    for tag, table in tables.items():
        if not table:
            continue
        print()
        print(f"== balanced accuracy (%), {tag} sim data, k_before={args.k_before}, held-out episodes ==")
        print(format_table(table))
        best = {obj: max(r.metrics["balanced_accuracy"] for r in res) for obj, res in table.items()}
        print("best per object: " + ", ".join(f"{o} {100 * b:.1f}" for o, b in best.items())
              + f"   (target >= {100 * TARGET_BALANCED_ACCURACY:.0f}; reference GP 98.7 on its sim cylinder)")
        for metric in ("precision", "recall"):
            print(f"{metric} of fail (%), {tag}:")
            print(format_table(table, metric, reference=False))
        for obj, res in table.items():
            report["objects"].setdefault(obj, {})[tag] = {
                "train_rows": len(splits[tag][obj].train), "test_rows": len(splits[tag][obj].test),
                "results": {r.name: r.metrics for r in res}}

    # ---------------------------------------------------------------- the gate against the simulator
    print()
    print("== the gate against the simulator (in-grasp states, 8 actions x 5 steps each; threshold 0.5) ==")
    print(f"{'object':8s} {'data':12s} {'classifier':14s} {'probes':>7s} {'failing':>8s} {'refused fail':>13s} "
          f"{'refused ok':>11s} {'(calm)':>7s} {'drop':>6s} {'overload':>9s} {'AUC':>6s}")
    for obj in objects:
        probes = probe_actions(obj, episodes=args.probe_episodes, seed=1000 + args.seed, hold_steps=LONG_HOLDS,
                               horizon=5, stride=50, near_failure=12)
        for tag, table in tables.items():
            if obj not in table:
                continue
            best = select(table[obj])
            g = gate_vs_sim(FailureGate(best), probes)
            report["objects"][obj].setdefault("gate_vs_sim", {})[tag] = dict(g, classifier=best.name)
            print(f"{obj:8s} {tag:12s} {best.name:14s} {g['probes']:7d} {g['failing']:8d} "
                  f"{100 * g['refused_failing']:12.0f}% {100 * g['refused_ok']:10.0f}% {100 * g['refused_ok_calm']:6.0f}% "
                  f"{100 * g.get('refused_dropped', np.nan):5.0f}% {100 * g.get('refused_overload', np.nan):8.0f}% "
                  f"{g['auc']:6.3f}", flush=True)

    # ---------------------------------------------------------------- k_before
    if not args.no_k_sweep and objects:
        obj = objects[0]
        paths = [naive[obj]] + ([holds[obj]] if obj in holds else [])
        probes = probe_actions(obj, episodes=args.probe_episodes, seed=2000 + args.seed, hold_steps=LONG_HOLDS,
                               horizon=5, stride=50, near_failure=12)
        names = ["decision-tree", "rbf-svm", "random-forest", "knn", "nn"]
        print()
        print(f"== k_before ({obj}, {'+'.join(p.name for p in paths)}; {', '.join(names)}; best by balanced accuracy) ==")
        print(f"{'k':>3s} {'fail rows':>10s} {'best':>14s} {'bal.acc':>8s} {'refused fail':>13s} {'refused ok':>11s} {'AUC':>6s}")
        sweep = {}
        for k in [int(t) for t in args.k_sweep.split(",")]:
            files = [load_labelled(p, k_before=k) for p in paths]
            split, res, _ = train_all(files, names, args.seed)
            best = select(res)
            g = gate_vs_sim(FailureGate(best), probes)
            sweep[k] = dict(g, classifier=best.name, balanced_accuracy=best.metrics["balanced_accuracy"],
                            fail_rows=split.train.n_fail + split.test.n_fail)
            print(f"{k:3d} {sweep[k]['fail_rows']:10d} {best.name:>14s} {100 * best.metrics['balanced_accuracy']:8.1f} "
                  f"{100 * g['refused_failing']:12.0f}% {100 * g['refused_ok']:10.0f}% {g['auc']:6.3f}", flush=True)
        report["k_sweep"] = {"object": obj, "results": sweep}

    # ---------------------------------------------------------------- query time
    print()
    print(f"== gate query time per state-action, batches of 8 (budget {GATE_BUDGET * 1e6:.0f} µs) ==")
    ref = tables["naive+holds"] or tables["naive"]
    obj0 = next(iter(ref))
    line = "  ".join(f"{r.name} {r.metrics['query_us']:.1f}" for r in ref[obj0])
    print(f"{obj0}: {line} (µs)")
    chosen = select(ref[obj0])
    gate = FailureGate(chosen)
    rng = np.random.default_rng(0)
    states = splits["naive+holds" if tables["naive+holds"] else "naive"][obj0].test
    s13 = np.zeros((8, 13))
    idx = [["x", "y", "angle", "f1x", "f1y", "f2x", "f2y", "f3x", "f3y", "f4x", "f4y", "load1", "load2"].index(f)
           for f in gate.features]
    rows = rng.choice(len(states), 8)
    s13[:, idx] = states.X[rows, :len(idx)]
    a8 = states.X[rows, len(idx):]
    for _ in range(50):
        gate.allowed(s13, a8)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        gate.allowed(s13, a8)
    batch_us = (time.perf_counter() - t0) / n / 8 * 1e6
    t0 = time.perf_counter()
    for _ in range(n):
        gate.allows(s13[0], a8[0])
    single_us = (time.perf_counter() - t0) / n * 1e6
    print(f"FailureGate({chosen.name}).allowed, batch of 8: {batch_us:.1f} µs per state-action "
          f"({'meets' if batch_us <= GATE_BUDGET * 1e6 else 'misses'} the {GATE_BUDGET * 1e6:.0f} µs target); "
          f"one allows() call: {single_us:.1f} µs")
    report["gate_timing"] = {"classifier": chosen.name, "batch8_us_per_query": batch_us, "single_us": single_us,
                             "per_classifier_us": {r.name: r.metrics["query_us"] for r in ref[obj0]}}
    report["reference_sim"] = {n: CLASSIFIERS[n].reference_sim for n in CLASSIFIER_NAMES}
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=float))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_failure"))
