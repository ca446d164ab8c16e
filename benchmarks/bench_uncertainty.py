"""Calibration of the models' predictive distributions on the real blue-hand paths, zero-shot.

Leave-one-object-out over the eight blue objects (`testpaths_<obj>_d_v0.pkl`; the red hand's
cyl35 file is another hand and is left out): each fold trains a model of `--kind` on the other
seven objects' paths and rolls it out on every path of the held-out one, horizons drawn across the
reference's buckets (100-199, 200-399; `--starts` rollouts per path and bucket). Each window scores
the share of real positions inside the predicted 50 % and 90 % position regions and the negative
log-likelihood per step (`handplan.bench.evaluate`, `uncertainty=True`).

Raw: the model's own covariance. Calibrated: one variance scale, fitted (the 90 % region holds,
`fit_variance_scale`) on the other seven objects' folds only, applied to the held-out object's,
so the calibrated figure is zero-shot too. The scale fitted on all eight folds is what a model
trained on all eight objects stores (`info.variance_scale`).

    python benchmarks/bench_uncertainty.py --kind nn --starts 10
    python benchmarks/bench_uncertainty.py --kind local-gp --starts 3
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from handplan.bench import evaluate as ev
from handplan.bench.anchors import REFERENCE_BUCKETS, bucket_label
from handplan.data.paths import paths_from_file
from handplan.dynamics.uncertainty import fit_variance_scale, window_coverage, window_nll
from handplan.executor import get_executor

BLUE = ("cyl30", "cyl35", "cyl45", "sqr30", "poly6", "poly10", "str40", "tri50")


def window_scores(errors: ev.RolloutErrors, bucket, scale: float) -> np.ndarray:
    """(W, 3) coverage 50 %, coverage 90 %, NLL of every window of `bucket`, covariances scaled."""
    return np.array([[window_coverage(d, 0.5, scale), window_coverage(d, 0.9, scale), window_nll(d, ld, scale)]
                     for d, ld in zip(errors.bucket_d2.get(bucket, []), errors.bucket_logdet.get(bucket, []))])


def table(title: str, rows_by_bucket: dict) -> None:
    print(f"  {title}")
    for b, rows in rows_by_bucket.items():
        rows = np.vstack(rows)
        print(f"    {bucket_label(b):>8}: coverage 50 % {np.nanmean(rows[:, 0]):.2f}, 90 % {np.nanmean(rows[:, 1]):.2f}, "
              f"NLL median {np.nanmedian(rows[:, 2]):.2f} nats/step ({len(rows)} windows)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", default="nn", choices=("nn", "gp", "local-gp"))
    ap.add_argument("--rum-dir", default="/work/shared/data/rum/validation")
    ap.add_argument("--objects", default=",".join(BLUE))
    ap.add_argument("--starts", type=int, default=10, help="rollouts per path and bucket")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", metavar="FILE", help="also write the scales and every window's d2 and log det here")
    args = ap.parse_args()

    objects = args.objects.split(",")
    data = [(o, paths_from_file(Path(args.rum_dir) / f"testpaths_{o}_d_v0.pkl")) for o in objects]
    setup = ev.ObjectFoldSetup(data, args.kind, {"object": None}, {}, (), args.starts, args.seed,
                               tuple(REFERENCE_BUCKETS), uncertainty=True)
    tasks = ev.object_fold_tasks(setup, [0])
    t0 = time.perf_counter()
    with get_executor("local", args.workers) as ex:
        results = ev.leave_one_object_out_on(ex, setup, tasks, progress=lambda d, n: print(
            f"  fold {d}/{n} done, {time.perf_counter() - t0:.0f} s", flush=True))
    errs = {objects[i]: r.errors for (i, _), r in results.items()}
    print(f"\n{args.kind}, zero-shot leave-one-object-out over {', '.join(objects)}; {args.starts} starts per path "
          f"and bucket; wall {time.perf_counter() - t0:.0f} s; training {results[tasks[0]].choices}")
    print("  RMSE median (mm): " + "; ".join(
        f"{o} " + "/".join(f"{v:.2f}" for v in e.bucket_median().values()) for o, e in errs.items()))
    windows = {o: [d for b in REFERENCE_BUCKETS for d in e.bucket_d2.get(tuple(b), [])] for o, e in errs.items()}
    scales = {o: fit_variance_scale([d for other, ws in windows.items() if other != o for d in ws]) for o in objects}
    everything = fit_variance_scale([d for ws in windows.values() for d in ws])
    raw = {tuple(b): [window_scores(errs[o], tuple(b), 1.0) for o in objects] for b in REFERENCE_BUCKETS}
    cal = {tuple(b): [window_scores(errs[o], tuple(b), scales[o]) for o in objects] for b in REFERENCE_BUCKETS}
    table("raw (the model's own covariance)", raw)
    table("calibrated (one variance scale per fold, fitted on the other seven objects)", cal)
    print("  scales fitted leave-one-object-out: " + ", ".join(f"{o} {s:.3g}" for o, s in scales.items()))
    print(f"  scale fitted on all eight objects' folds: {everything:.4g}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "kind": args.kind, "starts": args.starts, "scales": scales, "scale_all": everything,
            "d2": {o: [d.tolist() for d in ws] for o, ws in windows.items()},
            "logdet": {o: [ld.tolist() for b in REFERENCE_BUCKETS for ld in e.bucket_logdet.get(tuple(b), [])]
                       for o, e in errs.items()}}))


if __name__ == "__main__":
    main()
