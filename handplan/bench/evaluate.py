"""Multi-step prediction error, measured the way the reference work measured it.

Start at a real state of a validation path, roll the model out under that
path's recorded actions for H steps, and take the RMSE (mm) of the predicted
object position against the real path, the real path smoothed by a moving
median then mean of about 2 s. Reported per horizon (median over start
points), per horizon bucket and per length of real path covered in the
window. A bucket (lo, hi) is measured the way the reference measured its
figures: every start point draws its own horizon uniformly in [lo, hi], and
the median is over those rollouts (`rollout_errors(..., buckets=...)`).
Leave-one-path-out trains on the other paths of a file and tests on the
held-out one; leave-one-object-out trains on the other files (other
objects), optionally plus a few of the object's own paths, and tests on the
rest. The figure that matters is the median over all start points of all
held-out paths.

Calibration (`uncertainty=True`, for a model that declares a rollout
uncertainty): every bucket rollout also comes with its predicted position
Gaussian per step (`rollout_dist`; its mean path is the rollout itself, so
the RMSE figures do not change), and each window scores, over the same
steps as its RMSE, the share of real positions inside the predicted 50 % and
90 % regions and the mean negative log-likelihood (nats per step, mm).
A bucket reports the mean coverage and the median NLL over its windows
(`RolloutErrors.calibration`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from handplan import stopping
from handplan.bench.anchors import (
    HORIZON_BUCKETS,
    REFERENCE_BUCKETS,
    REFERENCE_GP_RMSE,
    bucket_label,
)
from handplan.data.dataset import Dataset
from handplan.data.paths import SMOOTH_WINDOW, EvalPath, smooth_positions
from handplan.data.rum import parse_rum_name
from handplan.dynamics.on_paths import model_distribution, model_positions
from handplan.dynamics.priors import (
    DEFAULT_PRIOR_METHOD,
    SIM_PRIOR_TRANSITIONS,
    sim_prior_model,
)
from handplan.dynamics.training import applied_choices, dataset_from_paths, train_model
from handplan.dynamics.uncertainty import (
    fit_variance_scale,
    region_scores,
    window_coverage,
    window_nll,
)
from handplan.errors import InputError
from handplan.outputs import atomic_write

DEFAULT_HORIZONS = (10, 50, 100, 200, 400)
DEFAULT_BUCKETS = REFERENCE_BUCKETS
LENGTH_BINS = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0, np.inf)  # mm of real path covered in the window
COVERAGE_LEVELS = (0.5, 0.9)  # probabilities of the predicted position regions scored


@dataclass
class RolloutErrors:
    """Per-horizon arrays of RMSE (mm) and real path length (mm), one entry per start point; per
    bucket (lo, hi), the RMSE and the horizon drawn for each start point."""

    rmse: dict[int, np.ndarray] = field(default_factory=dict)
    length: dict[int, np.ndarray] = field(default_factory=dict)
    bucket_rmse: dict[tuple, np.ndarray] = field(default_factory=dict)
    bucket_horizon: dict[tuple, np.ndarray] = field(default_factory=dict)
    #: per bucket, per window: squared Mahalanobis distances and log det of the scored steps (calibration)
    bucket_d2: dict[tuple, list] = field(default_factory=dict)
    bucket_logdet: dict[tuple, list] = field(default_factory=dict)
    #: per bucket, per window: the index of its path among the paths `rollout_errors` was given
    bucket_path: dict[tuple, np.ndarray] = field(default_factory=dict)

    def of_paths(self, indices) -> "RolloutErrors":
        """The bucket windows of the paths `indices` only (the same draws, none rolled out again)."""
        out = RolloutErrors()
        for b, paths in self.bucket_path.items():
            keep = np.isin(paths, list(indices))
            out.bucket_rmse[b], out.bucket_horizon[b] = self.bucket_rmse[b][keep], self.bucket_horizon[b][keep]
            out.bucket_path[b] = paths[keep]
            if b in self.bucket_d2:
                out.bucket_d2[b] = [d for d, k in zip(self.bucket_d2[b], keep) if k]
                out.bucket_logdet[b] = [d for d, k in zip(self.bucket_logdet[b], keep) if k]
        return out

    def calibration(self, scale=1.0) -> dict[tuple, dict]:
        """Per bucket with calibration scores: the mean share of real positions inside the predicted
        50 % and 90 % regions, and the median and mean negative log-likelihood per step (nats),
        the covariances scaled by `scale` (a number or a `VarianceCalibration`)."""
        out = {}
        for b, d2s in sorted(self.bucket_d2.items()):
            if not d2s:
                continue
            nll = np.array([window_nll(d, ld, scale) for d, ld in zip(d2s, self.bucket_logdet[b])])
            row = {f"coverage_{round(100 * p)}": float(np.nanmean([window_coverage(d, p, scale) for d in d2s]))
                   for p in COVERAGE_LEVELS}
            row.update(nll_median=float(np.nanmedian(nll)), nll_mean=float(np.nanmean(nll)), windows=len(d2s))
            out[b] = row
        return out

    def fit_variance_scale(self) -> float:
        """The variance scale under which the 90 % position regions hold on these windows (all buckets)."""
        return fit_variance_scale([d for d2s in self.bucket_d2.values() for d in d2s])

    def calibration_windows(self) -> dict[tuple, list]:
        """Per bucket, its windows' (d2, log det) pairs: one group of `fit_variance_calibration`."""
        return {b: list(zip(d2s, self.bucket_logdet[b])) for b, d2s in sorted(self.bucket_d2.items()) if d2s}

    def extend(self, other: "RolloutErrors") -> None:
        for h in other.rmse:
            self.rmse[h] = np.concatenate([self.rmse.get(h, np.empty(0)), other.rmse[h]])
            self.length[h] = np.concatenate([self.length.get(h, np.empty(0)), other.length[h]])
        for b in other.bucket_rmse:
            self.bucket_rmse[b] = np.concatenate([self.bucket_rmse.get(b, np.empty(0)), other.bucket_rmse[b]])
            self.bucket_horizon[b] = np.concatenate([self.bucket_horizon.get(b, np.empty(0, int)),
                                                     other.bucket_horizon[b]])
            self.bucket_path[b] = np.concatenate([self.bucket_path.get(b, np.empty(0, int)),
                                                  other.bucket_path.get(b, np.empty(0, int))])
        for b in other.bucket_d2:
            self.bucket_d2[b] = self.bucket_d2.get(b, []) + list(other.bucket_d2[b])
            self.bucket_logdet[b] = self.bucket_logdet.get(b, []) + list(other.bucket_logdet[b])

    def median(self) -> dict[int, float]:
        return {h: float(np.median(v)) if len(v) else float("nan") for h, v in sorted(self.rmse.items())}

    def bucket_median(self) -> dict[tuple, float]:
        return {b: float(np.median(v)) if len(v) else float("nan") for b, v in sorted(self.bucket_rmse.items())}

    def summary(self) -> dict:
        rows = {}
        for h, v in sorted(self.rmse.items()):
            if not len(v):
                continue
            rows[str(h)] = {"median": float(np.median(v)), "mean": float(np.mean(v)),
                            "p90": float(np.percentile(v, 90)), "samples": int(len(v))}
        by_length = {}
        all_r = np.concatenate([v for v in self.rmse.values()]) if self.rmse else np.empty(0)
        all_l = np.concatenate([v for v in self.length.values()]) if self.length else np.empty(0)
        for lo, hi in zip(LENGTH_BINS[:-1], LENGTH_BINS[1:]):
            sel = (all_l >= lo) & (all_l < hi)
            if sel.any():
                label = f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">{lo:g}"
                by_length[label] = {"median": float(np.median(all_r[sel])), "samples": int(sel.sum())}
        by_bucket = {}
        calibration = self.calibration()
        for b, v in sorted(self.bucket_rmse.items()):
            if len(v):
                by_bucket[bucket_label(b)] = {
                    "median": float(np.median(v)), "mean": float(np.mean(v)), "p90": float(np.percentile(v, 90)),
                    "samples": int(len(v)), "mean_horizon": float(np.mean(self.bucket_horizon[b])),
                    **calibration.get(b, {})}
        return {"by_bucket": by_bucket, "by_horizon": rows, "by_length_mm": by_length}


def constant_velocity_positions(path: EvalPath, idx: np.ndarray, h: int) -> np.ndarray:
    """The baseline a model must beat: the last observed velocity, kept for H steps."""
    prev = np.maximum(idx - 1, 0)
    v = np.nan_to_num(path.states[idx, :2] - path.states[prev, :2])  # no previous position: no velocity
    return path.states[idx, None, :2] + v[:, None, :] * np.arange(1, h + 1)[None, :, None]


def still_positions(path: EvalPath, idx: np.ndarray, h: int) -> np.ndarray:
    """The object stays where it is."""
    return np.repeat(path.states[idx, None, :2], h, axis=1)


def action_mean_positions(train_paths: Sequence[EvalPath],
                          smooth_window: int = SMOOTH_WINDOW) -> Callable[[EvalPath, np.ndarray, int], np.ndarray]:
    """The simplest model learned from data: each action moves the object by its mean (smoothed)
    step on `train_paths`; an action they never took does not move it."""
    sums: dict[tuple, np.ndarray] = {}
    counts: dict[tuple, int] = {}
    for p in train_paths:
        step = np.diff(smooth_positions(p.states[:, :2], smooth_window), axis=0)
        for a, d in zip(map(tuple, p.actions[:len(step)]), step):
            if np.isfinite(d).all():
                sums[a] = sums.get(a, 0.0) + d
                counts[a] = counts.get(a, 0) + 1
    mean = {a: sums[a] / counts[a] for a in sums}

    def predict(path: EvalPath, idx: np.ndarray, h: int) -> np.ndarray:
        steps = np.array([mean.get(tuple(a), np.zeros(2)) for a in path.actions], dtype=float).reshape(-1, 2)
        return np.stack([path.states[i, :2] + np.cumsum(steps[i:i + h], axis=0) for i in idx])

    return predict


def rollout_errors(model, paths: Sequence[EvalPath], horizons=DEFAULT_HORIZONS, starts_per_path: int = 50,
                   seed: int = 0, smooth_window: int = SMOOTH_WINDOW,
                   positions: Callable[[EvalPath, np.ndarray, int], np.ndarray] | None = None,
                   buckets: Sequence[tuple[int, int]] = (), uncertainty: bool = False) -> RolloutErrors:
    """Errors of `model` rolled out from random start points of every path.

    `positions(path, idx, h)` replaces the model's rollouts (for baselines).
    Per bucket (lo, hi) of `buckets`, `starts_per_path` rollouts per path,
    each of a horizon drawn uniformly in [lo, hi] (at most the path's length)
    from a start drawn uniformly among those with that many steps after it.
    With `uncertainty`, the bucket rollouts also score the model's predicted position regions
    (calibration, see the module doc): the same rollouts, the same errors.
    """
    predict = positions or model_positions(model)
    distribution = model_distribution(model) if uncertainty else None
    rng = np.random.default_rng(seed)
    bucket_rng = np.random.default_rng([seed, 1])  # the per-horizon starts do not depend on the buckets
    out = RolloutErrors()
    for n, path in enumerate(paths):
        ref = smooth_positions(path.states[:, :2], smooth_window)
        m = len(path.states)
        startable = np.flatnonzero(np.isfinite(path.states).all(axis=1))  # a rollout starts from a whole state
        for b in buckets:
            err, hs, d2s, logdets = _bucket_errors(predict, path, ref, startable, b, starts_per_path, bucket_rng,
                                                   distribution)
            out.bucket_rmse[tuple(b)] = np.concatenate([out.bucket_rmse.get(tuple(b), np.empty(0)), err])
            out.bucket_horizon[tuple(b)] = np.concatenate([out.bucket_horizon.get(tuple(b), np.empty(0, int)), hs])
            out.bucket_path[tuple(b)] = np.concatenate([out.bucket_path.get(tuple(b), np.empty(0, int)),
                                                        np.full(len(err), n)])
            if distribution is not None:
                out.bucket_d2.setdefault(tuple(b), []).extend(d2s)
                out.bucket_logdet.setdefault(tuple(b), []).extend(logdets)
        for h in horizons:
            last = min(m - 1, len(path.actions)) - h  # the last start with H actions and H real states after it
            valid = startable[startable <= last]
            if len(valid) == 0:
                continue
            idx = valid if len(valid) <= starts_per_path else \
                np.sort(rng.choice(valid, size=starts_per_path, replace=False))
            pred = predict(path, idx, h)
            real = np.stack([ref[i + 1:i + h + 1] for i in idx])
            err = _window_rmse(pred, real)
            covered = np.array([np.nansum(np.linalg.norm(np.diff(ref[i:i + h + 1], axis=0), axis=1)) for i in idx])
            scored = ~np.isnan(err)  # windows with no real position are not scored
            err, covered = err[scored], covered[scored]
            out.rmse[h] = np.concatenate([out.rmse.get(h, np.empty(0)), err])
            out.length[h] = np.concatenate([out.length.get(h, np.empty(0)), covered])
    return out


def _bucket_errors(predict, path: EvalPath, ref: np.ndarray, startable: np.ndarray, bucket, n: int,
                   rng, distribution=None) -> tuple[np.ndarray, np.ndarray, list, list]:
    """RMSE of `n` rollouts from `path`, each of its own horizon drawn in `bucket` and started at one of
    the `startable` steps (ascending), and their horizons; with `distribution` (`model_distribution`)
    the rollouts are its own, and each scored window's squared Mahalanobis distances and log
    determinants per step (`region_scores`) come too."""
    lo, hi = int(bucket[0]), int(bucket[1])
    most = min(len(path.states) - 1, len(path.actions))  # the longest horizon the path has real states for
    nothing = np.empty(0), np.empty(0, int), [], []
    if most < lo:
        return nothing
    hs = rng.integers(lo, min(hi, most) + 1, size=n)
    hs = hs[startable[0] <= most - hs] if len(startable) else hs[:0]  # horizons with a start early enough
    if len(hs) == 0:
        return nothing
    idx = np.array([_draw_start(startable, most - h, rng) for h in hs])
    # one batch of the longest horizon: actions past the path's end are padded, and their steps not scored
    longest = int(hs.max())
    pad = np.repeat(path.actions[-1:], longest, axis=0)
    padded = EvalPath(path.states, np.vstack([path.actions, pad]), path.name)
    if distribution is None:
        pred, cov = predict(padded, idx, longest), None
    else:
        pred, cov = distribution(padded, idx, longest)
    err = np.array([_window_rmse(pred[j:j + 1, :h], ref[None, i + 1:i + h + 1])[0]
                    for j, (i, h) in enumerate(zip(idx, hs))])
    scored = ~np.isnan(err)  # windows with no real position are not scored
    d2s, logdets = [], []
    if cov is not None:
        for j in np.flatnonzero(scored):
            d2, logdet = region_scores(pred[j, :hs[j]], cov[j, :hs[j]], ref[idx[j] + 1:idx[j] + hs[j] + 1])
            d2s.append(d2)
            logdets.append(logdet)
    return err[scored], hs[scored], d2s, logdets


def _draw_start(startable: np.ndarray, last: int, rng) -> int:
    """A start drawn uniformly among the startable steps up to `last` (on a path with no step lost, the
    same draw as `rng.integers(0, last + 1)`)."""
    valid = startable[startable <= last]
    return int(valid[rng.integers(0, len(valid))])


def _window_rmse(pred: np.ndarray, real: np.ndarray) -> np.ndarray:
    """(B,) RMSE over the steps of each window that have a real position (NaN where none has); a
    rollout that predicts no position (non-finite) on a scored step has an infinite error."""
    have = np.isfinite(real).all(axis=2)
    sq = np.sum((np.where(np.isfinite(pred), pred, np.inf) - np.where(have[..., None], real, 0.0)) ** 2, axis=2)
    n = have.sum(axis=1)
    total = np.where(have, sq, 0.0).sum(axis=1)
    return np.sqrt(np.divide(total, n, out=np.full(len(sq), np.nan), where=n > 0))


def leave_one_path_out(train: Callable[[list[EvalPath]], object], paths: Sequence[EvalPath],
                       horizons=DEFAULT_HORIZONS, starts_per_path: int = 50, seed: int = 0,
                       progress: Callable[[int, int], None] | None = None,
                       buckets: Sequence[tuple[int, int]] = ()) -> tuple[RolloutErrors, list[dict]]:
    """Train on all paths but one (`train(paths) -> model`), test on that one; every path in turn."""
    folds = []
    for j, held in enumerate(paths):
        model = train([p for i, p in enumerate(paths) if i != j])
        folds.append(rollout_errors(model, [held], horizons, starts_per_path, seed + j, buckets=buckets))
        if progress:
            progress(j + 1, len(paths))
    return _pool_folds(paths, folds)


@dataclass
class FoldResult:
    """One fold's errors on its held-out paths, and what it trained on."""

    errors: RolloutErrors
    transitions: int  # training transitions the model was fitted on (after augmentation)
    fit_seconds: float
    choices: dict  # the training choices applied (`handplan.dynamics.training.applied_choices`)
    trained_on: tuple = ()  # names of the tested object's own paths the fold trained on
    tested_on: tuple = ()  # names of the paths it was tested on


@dataclass
class FoldSetup:
    """What every fold of a leave-one-path-out run shares (sent once to an executor's workers)."""

    paths: list
    kind: str
    metadata: dict
    train_options: dict
    horizons: tuple
    starts_per_path: int
    seed: int
    pooled: tuple = ()  # paths of other files (other objects, same hand) every fold also trains on
    buckets: tuple = ()  # horizon buckets (lo, hi) measured the reference's way
    uncertainty: bool = False  # score the predicted position regions too (calibration)


def train_for_paths(kind: str, paths, objects: Sequence[str | None], target: str | None, *, seed: int = 0,
                    object_features: bool | Sequence[str] | None = None, prior: str | None = None,
                    sim_transitions: int | None = None, prior_method: str | None = None, **options):
    """A model for object `target` from evaluation paths of several objects (`objects[i]` is
    `paths[i]`'s), the way `handplan train` builds one with `--object-features` (one model over all
    the paths, predicting for `target`) or `--prior sim` (the sim of `target` adapted to its own
    paths among `paths`; the other objects' are not used)."""
    if prior == "sim":
        if not target:
            raise InputError("prior", None, "the sim prior needs the tested object's profile")
        own = [p for p, o in zip(paths, objects) if o == target]
        real = dataset_from_paths(own, {"object": target}) if own else None
        nn_options = {k: v for k, v in options.items() if k in ("epochs", "ensemble", "hidden") and v is not None}
        return sim_prior_model(target, real, transitions=sim_transitions or SIM_PRIOR_TRANSITIONS,
                               method=prior_method or DEFAULT_PRIOR_METHOD, seed=seed, **nn_options)
    if prior is not None:
        raise InputError("prior", None, f"expected sim, got {prior!r}")
    if any(not o for o in objects):
        raise InputError("paths", "object", "object features need every path's object (RUM validation files)")
    groups: dict[str, list] = {}
    for p, o in zip(paths, objects):
        groups.setdefault(o, []).append(p)
    parts = [dataset_from_paths(ps, {"object": o}) for o, ps in groups.items()]
    data = parts[0] if len(parts) == 1 else Dataset.concatenate(parts)
    model = train_model(kind, data, seed=seed, object_features=object_features or True, **options)
    return model.with_object(target) if target else model


def fit_and_test(kind: str, train_paths: Sequence[EvalPath], test_paths: Sequence[EvalPath], metadata: dict,
                 train_options: dict, horizons, buckets, starts_per_path: int, seed: int,
                 eval_seed: int, uncertainty: bool = False) -> FoldResult:
    """Train a `kind` model on `train_paths`, roll it out on `test_paths` (scoring its predicted
    regions too with `uncertainty`)."""
    import time

    t0 = time.perf_counter()
    if train_options.get("object_features") or train_options.get("prior"):
        # one model across objects, or the sim of the tested object: each path's object matters
        model = train_for_paths(kind, list(train_paths), [path_object(p) for p in train_paths],
                                path_object(test_paths[0]), seed=seed, **train_options)
    else:
        model = train_model(kind, dataset_from_paths(list(train_paths), metadata), seed=seed, **train_options)
    fit = time.perf_counter() - t0
    errs = rollout_errors(model, list(test_paths), horizons, starts_per_path, eval_seed, buckets=buckets,
                          uncertainty=uncertainty)
    return FoldResult(errs, int(model.info.get("transitions", 0)), fit, applied_choices(model),
                      tested_on=tuple(p.name for p in test_paths))


def path_object(path: EvalPath) -> str | None:
    """The object of a path read by `paths_from_file` from a RUM file (name `FILE[i]`), with its hand
    when not the blue one; None for other files."""
    parsed = parse_rum_name(path.name.rsplit("[", 1)[0])
    if parsed is None:
        return None
    return parsed.object if parsed.hand == "blue" else f"{parsed.object}_{parsed.hand}"


def run_fold(setup: FoldSetup, j: int) -> FoldResult:
    """Fold j: train a `setup.kind` model on every path but j (and the pooled paths), roll it out on path j."""
    train = [p for i, p in enumerate(setup.paths) if i != j] + list(setup.pooled)
    return fit_and_test(setup.kind, train, [setup.paths[j]], setup.metadata, setup.train_options, setup.horizons,
                        setup.buckets, setup.starts_per_path, setup.seed, setup.seed + j, setup.uncertainty)


def leave_one_path_out_on(executor, setup: FoldSetup,
                          progress: Callable[[int, int], None] | None = None) -> tuple[RolloutErrors, list[dict]]:
    """`leave_one_path_out` with `train_model(setup.kind, ...)`, the folds run by `executor`
    (a `handplan.executor.Executor`): the same numbers whichever executor runs them. The per-path
    rows also say what each fold trained on (transitions, fit time, the training choices applied).

    A stop signal (`handplan.stopping`) ends it between folds: the StopRequested raised carries the
    same of the folds that finished as `partial`."""
    folds = []
    try:
        with stopping.polled():
            for j, result in enumerate(executor.map(run_fold, range(len(setup.paths)), shared=setup)):
                folds.append(result)
                if progress:
                    progress(j + 1, len(setup.paths))
                stopping.check()
    except stopping.StopRequested as exc:
        exc.partial = _path_folds(setup, folds)
        raise
    return _path_folds(setup, folds)


def _path_folds(setup: FoldSetup, folds: list) -> tuple[RolloutErrors, list[dict]]:
    total, per_path = _pool_folds(setup.paths, [r.errors for r in folds])
    for row, r in zip(per_path, folds):
        row.update(_fold_facts(r))
    return total, per_path


@dataclass
class ObjectFoldSetup:
    """Leave-one-object-out: the paths of each object (one file each); a fold trains on every other
    object's paths plus `k` of the held-out object's own (drawn once per object, nested: the 1 path of
    k = 1 is among the 2 of k = 2) and tests on the object's remaining paths."""

    objects: list  # [(label, [EvalPath, ...]), ...]
    kind: str
    metadata: dict
    train_options: dict
    horizons: tuple
    starts_per_path: int
    seed: int
    buckets: tuple = ()
    pooled: tuple = ()  # paths every fold also trains on (never an object of `objects`)
    uncertainty: bool = False  # score the predicted position regions too (calibration)

    def own_order(self, i: int) -> np.ndarray:
        return np.random.default_rng([self.seed, i]).permutation(len(self.objects[i][1]))


def run_object_fold(setup: ObjectFoldSetup, task: tuple[int, int]) -> FoldResult:
    """Fold (i, k): object i held out, trained on the others plus k of its own paths."""
    i, k = task
    own = setup.objects[i][1]
    order = setup.own_order(i)
    trained, tested = [own[j] for j in sorted(order[:k])], [own[j] for j in sorted(order[k:])]
    others = [p for n, (_, ps) in enumerate(setup.objects) if n != i for p in ps]
    result = fit_and_test(setup.kind, others + trained + list(setup.pooled), tested, setup.metadata,
                          setup.train_options, setup.horizons, setup.buckets, setup.starts_per_path, setup.seed,
                          setup.seed + i, setup.uncertainty)
    result.trained_on = tuple(p.name for p in trained)
    return result


def object_fold_tasks(setup: ObjectFoldSetup, target_paths: Sequence[int]) -> list[tuple[int, int]]:
    """Every (object, k) fold that leaves at least one of the object's paths to test on."""
    return [(i, k) for i, (_, ps) in enumerate(setup.objects) for k in target_paths if k < len(ps)]


def leave_one_object_out_on(executor, setup: ObjectFoldSetup, tasks: Sequence[tuple[int, int]],
                            progress: Callable[[int, int], None] | None = None) -> dict[tuple[int, int], FoldResult]:
    """The folds `tasks` of `run_object_fold`, run by `executor`. A stop signal ends it between
    folds: the StopRequested raised carries those that finished as `partial`."""
    out = {}
    try:
        with stopping.polled():
            for n, (task, result) in enumerate(zip(tasks, executor.map(run_object_fold, list(tasks),
                                                                       shared=setup))):
                out[task] = result
                if progress:
                    progress(n + 1, len(tasks))
                stopping.check()
    except stopping.StopRequested as exc:
        exc.partial = out
        raise
    return out


def _fold_facts(r: FoldResult) -> dict:
    return {"transitions": r.transitions, "fit_seconds": round(r.fit_seconds, 2), "training": r.choices,
            "by_bucket": {bucket_label(b): v for b, v in r.errors.bucket_median().items()}}


def _pool_folds(paths, folds) -> tuple[RolloutErrors, list[dict]]:
    total = RolloutErrors()
    per_path = []
    for held, errs in zip(paths, folds):
        total.extend(errs)
        per_path.append({"path": held.name, "median": {str(h): v for h, v in errs.median().items()}})
    return total, per_path


def plot_rmse(results: dict[str, RolloutErrors], out_png, title: str = "",
              objects: dict[str, str | None] | None = None) -> None:
    """Write `rmse_figure(results, title, objects)` as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = rmse_figure(results, title, objects)
    try:
        atomic_write(out_png, lambda f: fig.savefig(f, format="png", dpi=120))
    finally:
        plt.close(fig)


def rmse_figure(results: dict[str, RolloutErrors], title: str = "", objects: dict[str, str | None] | None = None):
    """A matplotlib Figure of RMSE vs horizon, one line per model (the reference's Figure 5): our median over start
    points with its interquartile band, and, for a curve whose object `objects` names, the
    reference GP's median per horizon bucket (`handplan.bench.anchors`) beside it as a dashed
    step over each bucket."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objects = objects or {}
    fig, ax = plt.subplots(figsize=(7, 4.6))
    drawn_reference = set()
    all_h = sorted({h for errs in results.values() for h in errs.median()})
    for n, (name, errs) in enumerate(results.items()):
        colour = plt.cm.tab10(n % 10)
        med = errs.median()
        hs = list(med)
        ax.plot(hs, [med[h] for h in hs], marker="o", color=colour, label=f"{name}: median")
        q1 = [np.percentile(errs.rmse[h], 25) for h in hs]
        q3 = [np.percentile(errs.rmse[h], 75) for h in hs]
        ax.fill_between(hs, q1, q3, color=colour, alpha=0.15,
                        label=f"{name}: 25-75 % of start points")
        obj = objects.get(name)
        if obj in REFERENCE_GP_RMSE and obj not in drawn_reference:
            drawn_reference.add(obj)
            first = True
            for (lo, hi), value in zip(HORIZON_BUCKETS, REFERENCE_GP_RMSE[obj]):
                if not any(lo <= h <= hi for h in hs):
                    continue
                ax.plot([lo, hi], [value, value], color=colour, ls="--", lw=2.0, alpha=0.8,
                        label=f"reference GP, {obj}: median per horizon bucket" if first else None)
                first = False
    if drawn_reference:
        for k, (lo, hi) in enumerate(HORIZON_BUCKETS):
            if k % 2 == 0 and any(lo <= h <= hi for h in all_h):
                ax.axvspan(lo, hi, color="0.5", alpha=0.07, lw=0)
    if all_h and all_h[0] > 0:
        ax.set_xscale("log")
        ax.set_xticks(all_h)
        ax.set_xticklabels([str(h) for h in all_h])
        ax.minorticks_off()
    ax.set_xlabel("horizon (steps at 10 Hz)" + (", shaded: the reference's buckets" if drawn_reference else ""))
    ax.set_ylabel("object position RMSE (mm)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7.5)
    fig.tight_layout()
    return fig
