"""Calibration of the models' predictive distributions on the real blue-hand paths, zero-shot.

Leave-one-object-out over the eight blue objects (`testpaths_<obj>_d_v0.pkl`; the red hand's
cyl35 file is another hand and is left out): each fold trains a model of `--kind` on the other
seven objects' paths and rolls it out on every path of the held-out one, horizons drawn across the
reference's buckets (100-199, 200-399; `--starts` rollouts per path and bucket). Each window scores
the share of real positions inside the predicted 50 % and 90 % position regions and the negative
log-likelihood per step (`handplan.bench.evaluate`, `uncertainty=True`).

Per held-out object and bucket, three ways (the 50 % and 90 % coverage and the NLL median):
- raw: the model's own covariance;
- one scale: one variance scale fitted on the other seven objects' folds (the 90 % region holds on
  their pooled steps, `fit_variance_scale`), as calibration was first done;
- calibrated: `fit_variance_calibration` on the other seven objects' folds only: the covariance of
  step t times a * t^b, b and the way a is fitted (pooled steps, or the median of the objects'
  own scales) chosen by leaving one of those seven out in turn, so the held-out object never picks
  anything and the figure stays zero-shot.
Then every object's windows pooled, and the calibration fitted on all eight folds: what a model
trained on all eight objects stores (`train --variance-scale A --variance-exponent B`).

    python benchmarks/bench_uncertainty.py --kind nn --starts 10
    python benchmarks/bench_uncertainty.py --kind local-gp --starts 5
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
from handplan.dynamics.uncertainty import (
    CALIBRATION_EXPONENTS,
    COVERAGE_BAND,
    chi2_2,
    fit_variance_calibration,
    fit_variance_scale,
    window_coverage,
    window_nll,
)
from handplan.executor import get_executor

BLUE = ("cyl30", "cyl35", "cyl45", "sqr30", "poly6", "poly10", "str40", "tri50")


def window_scores(errors: ev.RolloutErrors, bucket, scale) -> np.ndarray:
    """(W, 3) coverage 50 %, coverage 90 %, NLL of every window of `bucket`, covariances scaled (a
    number or a `VarianceCalibration`)."""
    return np.array([[window_coverage(d, 0.5, scale), window_coverage(d, 0.9, scale), window_nll(d, ld, scale)]
                     for d, ld in zip(errors.bucket_d2.get(bucket, []), errors.bucket_logdet.get(bucket, []))]
                    ).reshape(-1, 3)


def cell(rows: np.ndarray) -> str:
    """'c50 c90 NLL' of a bucket's windows, the 90 % figure starred outside the band."""
    if not len(rows):
        return f"{'-':>4} {'-':>5} {'-':>8}"
    c90 = np.nanmean(rows[:, 1])
    flag = " " if COVERAGE_BAND[0] <= c90 <= COVERAGE_BAND[1] else "*"
    return f"{np.nanmean(rows[:, 0]):.2f} {c90:.3f}{flag}{np.nanmedian(rows[:, 2]):8.2f}"


def in_band(rows: np.ndarray) -> bool:
    return bool(len(rows)) and COVERAGE_BAND[0] <= np.nanmean(rows[:, 1]) <= COVERAGE_BAND[1]


def feasible_scales(errs: dict, exponent: float, buckets, grid: np.ndarray) -> dict:
    """Per object, the scales a of `grid` under which a * t^`exponent` puts its 90 % coverage within
    the band in every bucket: what the object's own data would allow (an oracle, not a calibration)."""
    out = {}
    for o, e in errs.items():
        ok = np.ones(len(grid), bool)
        for b in buckets:
            d2s = [np.asarray(d, float) for d in e.bucket_d2.get(b, [])]
            if not d2s:
                continue
            norm = [d[~np.isnan(d)] / np.arange(1, len(d) + 1)[~np.isnan(d)] ** exponent for d in d2s]
            norm = [x for x in norm if len(x)]
            cover = np.array([np.mean([np.mean(x / a <= chi2_2(0.9)) for x in norm]) for a in grid])
            ok &= (COVERAGE_BAND[0] <= cover) & (cover <= COVERAGE_BAND[1])
        out[o] = grid[ok]
    return out


def print_feasibility(errs: dict, buckets, exponents=CALIBRATION_EXPONENTS) -> None:
    """Whether any a * t^b (b of `exponents`, a on a fine log grid) could hold every object's 90 %
    region within the band, even chosen with the objects' own data."""
    print(f"  oracle check: the scales a under which a * t^b holds the 90 % region within "
          f"{COVERAGE_BAND[0]:.0%}-{COVERAGE_BAND[1]:.0%} in both buckets, per object (its own data choosing)")
    for b in exponents:
        lo, hi = np.inf, 0.0
        for e in errs.values():
            for d2s in e.bucket_d2.values():
                for d in d2s:
                    x = np.asarray(d, float)
                    x = x[np.isfinite(x)] / np.arange(1, len(d) + 1)[np.isfinite(x)] ** b
                    if len(x):
                        lo, hi = min(lo, np.quantile(x, 0.5)), max(hi, np.quantile(x, 0.99))
        grid = np.geomspace(lo / chi2_2(0.9), hi / chi2_2(0.9), 120)
        per = feasible_scales(errs, b, buckets, grid)
        ranges = {o: (f"{a.min():.3g}-{a.max():.3g}" if len(a) else "none") for o, a in per.items()}
        some = [a for a in per.values() if len(a)]
        common = bool(some) and bool(set.intersection(*(set(a.tolist()) for a in some)))
        print(f"    b = {b:g}: " + ", ".join(f"{o} {r}" for o, r in ranges.items())
              + f"; one a for every object: {'yes' if common and len(some) == len(per) else 'no'}"
              + ("" if len(some) == len(per) else f", for the {len(some)} with a range: {'yes' if common else 'no'}"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", default="nn", choices=("nn", "gp", "local-gp"))
    ap.add_argument("--rum-dir", default="/work/shared/data/rum/validation")
    ap.add_argument("--objects", default=",".join(BLUE))
    ap.add_argument("--starts", type=int, default=10, help="rollouts per path and bucket")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", metavar="FILE", help="also write the calibrations and the per-object scores here")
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
    buckets = [tuple(b) for b in REFERENCE_BUCKETS]
    windows = {o: e.calibration_windows() for o, e in errs.items()}
    one = {o: fit_variance_scale([d for other, e in errs.items() if other != o for b in buckets
                                  for d in e.bucket_d2.get(b, [])]) for o in objects}
    chosen = {o: fit_variance_calibration({other: w for other, w in windows.items() if other != o}) for o in objects}
    ways = {"raw": {o: 1.0 for o in objects}, "one scale": one,
            "calibrated": {o: c.calibration for o, c in chosen.items()}}
    scores = {way: {o: {b: window_scores(errs[o], b, sc[o]) for b in buckets} for o in objects}
              for way, sc in ways.items()}
    labels = [bucket_label(b) for b in buckets]
    print(f"\n  per held-out object: coverage of the 50 % and 90 % regions, NLL median (nats/step); "
          f"* 90 % outside {COVERAGE_BAND[0]:.0%}-{COVERAGE_BAND[1]:.0%}")
    print(f"  {'object':7} {'bucket':>8} | {'raw':^20} | {'one scale':^20} | {'calibrated':^20} | "
          "calibration (a x t^b; how a was fitted)")
    for o in objects:
        for n, b in enumerate(buckets):
            form = f"{chosen[o].calibration} ({chosen[o].estimator})" if n == 0 else ""
            print(f"  {o if n == 0 else '':7} {labels[n]:>8} | " + " | ".join(cell(scores[w][o][b]) for w in ways)
                  + f" | {form}")
    for n, b in enumerate(buckets):
        print(f"  {'pooled' if n == 0 else '':7} {labels[n]:>8} | "
              + " | ".join(cell(np.vstack([scores[w][o][b] for o in objects])) for w in ways))
    for w in ways:
        held = [o for o in objects if all(in_band(scores[w][o][b]) for b in buckets)]
        print(f"  {w}: the 90 % region within {COVERAGE_BAND[0]:.0%}-{COVERAGE_BAND[1]:.0%} in both buckets on "
              f"{len(held)} of {len(objects)} objects ({', '.join(held) or 'none'})")
    print("  one scale fitted leave-one-object-out: " + ", ".join(f"{o} {s:.4g}" for o, s in one.items()))
    everything = fit_variance_calibration(windows)
    one_all = fit_variance_scale([d for e in errs.values() for b in buckets for d in e.bucket_d2.get(b, [])])
    print(f"  fitted on all {len(objects)} objects' folds: one scale {one_all:.4g}; calibration "
          f"{everything.calibration} ({everything.estimator}; leave-one-object-out within 85-95 % "
          f"on {everything.in_band} of {everything.cells} object buckets, NLL {everything.nll:.2f})")
    print("  candidates (b, estimator: object buckets within the band left out in turn, mean NLL): "
          + "; ".join(f"{b:g} {est} {held} {nll:.2f}" for b, est, held, nll in everything.candidates))
    print_feasibility(errs, buckets)
    if args.json:
        Path(args.json).write_text(json.dumps({
            "kind": args.kind, "starts": args.starts,
            "one_scale": one, "calibrated": {o: c.summary() for o, c in chosen.items()},
            "all_objects": everything.summary(),
            "scores": {w: {o: {bucket_label(b): np.nanmean(v, axis=0).tolist() if len(v) else None
                               for b, v in per.items()} for o, per in ws.items()} for w, ws in scores.items()}},
            indent=1))

if __name__ == "__main__":
    main()
