"""Train several classifiers on the same balanced split and compare them, as the
reference work's Table 3 does (accuracy at predicting that a transition drops the object)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from handplan.errors import InputError
from handplan.failure.classifier import (CLASSIFIERS, GP_MAX_POINTS, FailureClassifier, evaluate, query_time,
                                         train_classifier)
from handplan.failure.labels import FailureData, LabelledFile, balance, balanced_split, check_contrast, merge

__all__ = ["Split", "prepare_splits", "compare_classifiers", "select", "format_table", "split_warning",
           "balanced_accuracy_interval", "GATE_BUDGET", "MIN_TEST_FAILURES"]

#: the gate's budget per state-action (seconds) at batches of 8
GATE_BUDGET = 1e-4
#: fewer held-out failures than this and a score says little (one miss moves recall by > 3 points)
MIN_TEST_FAILURES = 30
_Z95 = 1.959964


def wilson_interval(successes: float, n: int, z: float = _Z95) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion (0, 1 for n = 0)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def balanced_accuracy_interval(metrics: dict) -> tuple[float, float]:
    """A 95 % interval of the balanced accuracy from `evaluate`'s figures: the mean of the Wilson
    intervals of the recall of "fail" (over the test failures) and of "ok" (over the others)."""
    n_fail = int(metrics["test_failures"])
    n_ok = int(metrics["test_rows"]) - n_fail
    recall = metrics["recall"]
    specificity = 2.0 * metrics["balanced_accuracy"] - recall
    lo_f, hi_f = wilson_interval(recall * n_fail, n_fail)
    lo_o, hi_o = wilson_interval(specificity * n_ok, n_ok)
    return 0.5 * (lo_f + lo_o), 0.5 * (hi_f + hi_o)


def split_warning(split: "Split", minimum: int = MIN_TEST_FAILURES) -> str | None:
    """What to say when the held-out split has too few failures for its scores to mean much."""
    n = split.test.n_fail
    if n >= minimum:
        return None
    lo, hi = wilson_interval(n, n)
    return (f"{split.object}: only {n} failures in the test split (fewer than {minimum}): the scores mean little "
            f"(a perfect recall on {n} failures has a 95 % interval of {100 * lo:.0f}-{100 * hi:.0f} %); "
            "collect more episodes that drop the object")


@dataclass
class Split:
    """One object's balanced train and test data (and where they came from)."""

    object: str
    train: FailureData
    test: FailureData
    sources: list[str] = field(default_factory=list)


def prepare_splits(files: Sequence[LabelledFile], seed: int = 0, test_fraction: float = 0.25) -> list[Split]:
    """Group files by object (files of one object are pooled and must have the
    same features), check each has failures and non-failures, and split it:
    datasets by episode (`balanced_split`), RUM classifier files along their
    own train/test split (each balanced)."""
    by_object: dict[str, list[LabelledFile]] = {}
    for f in files:
        by_object.setdefault(f.object or "unknown", []).append(f)
    splits = []
    for obj, group in by_object.items():
        first = group[0]
        for f in group[1:]:
            if f.features != first.features:
                raise InputError(f.path, "features", f"mismatched feature sets for {obj}: {','.join(f.features)} "
                                                     f"here, {','.join(first.features)} in {first.path}")
        rng = np.random.default_rng(seed)
        trains, tests = [], []
        datasets = [f.data for f in group if f.data is not None]
        for d in datasets:
            check_contrast(d)
        if datasets:
            pooled = merge(datasets, obj) if len(datasets) > 1 else datasets[0]
            tr, te = balanced_split(pooled, test_fraction, seed)
            trains.append(tr)
            tests.append(te)
        for f in group:
            if f.train is None:
                continue
            check_contrast(f.train)
            if len(f.test) == 0:
                tr, te = balanced_split(f.train, test_fraction, seed)
            else:
                check_contrast(f.test)
                tr, te = balance(f.train, rng), balance(f.test, rng)
            trains.append(tr)
            tests.append(te)
        train = merge(trains, obj) if len(trains) > 1 else trains[0]
        test = merge(tests, obj) if len(tests) > 1 else tests[0]
        unbalanced = ([pooled] if datasets else []) + [f.train for f in group if f.train is not None]
        rows = sum(len(d) for d in unbalanced)
        train.info["base_rate"] = sum(d.n_fail for d in unbalanced) / rows if rows else None
        train.object = test.object = None if obj == "unknown" else obj
        splits.append(Split(obj, train, test, [f.path for f in group]))
    return splits


def compare_classifiers(split: Split, names: Sequence[str], seed: int = 0, threshold: float = 0.5,
                        progress: Callable[[str], None] | None = None, timing: bool = True,
                        gp_max_points: int = GP_MAX_POINTS) -> list[FailureClassifier]:
    """Train each named classifier on `split.train`, score it on `split.test`;
    the scores go into each classifier's `.metrics` (with `query_us`, the
    gate query time per state-action at batches of 8, when `timing`)."""
    out = []
    for name in names:
        clf = train_classifier(name, split.train, seed=seed, threshold=threshold, gp_max_points=gp_max_points)
        m = evaluate(clf, split.test)
        if timing:
            m["query_us"] = query_time(clf) * 1e6
        if len(np.unique(split.test.y)) == 2:
            m["balanced_accuracy_ci95"] = list(balanced_accuracy_interval(m))
        m["train_seconds"] = clf.info["train_seconds"]
        m["train_rows"] = clf.info["train_rows"]
        if "gp_subset" in clf.info:
            m["gp_subset"] = clf.info["gp_subset"]
        clf.metrics = m
        clf.info["sources"] = list(split.sources)
        clf.info["calibration_note"] = CLASSIFIERS[name].calibration_note
        out.append(clf)
        if progress:
            progress(name)
    return out


def select(results: Sequence[FailureClassifier], how: str = "best", tolerance: float = 0.005) -> FailureClassifier:
    """The classifier to keep: `how` a classifier name, or "best": the highest
    balanced accuracy; among those within `tolerance` of it (well inside the
    noise of a few hundred held-out rows) the ones meeting the gate's time
    budget are preferred, then the lowest Brier score (best probabilities)."""
    if not results:
        raise InputError("select", None, "no classifiers were trained")
    if how != "best":
        for r in results:
            if r.name == how:
                return r
        raise InputError("select", None, f"{how!r} was not trained; trained: {', '.join(r.name for r in results)}")
    top = max(r.metrics["balanced_accuracy"] for r in results)
    near = [r for r in results if r.metrics["balanced_accuracy"] >= top - tolerance]
    fast = [r for r in near if r.metrics.get("query_us", 0.0) <= GATE_BUDGET * 1e6]
    pool = fast or near
    return min(pool, key=lambda r: (r.metrics.get("brier", math.inf), -r.metrics["balanced_accuracy"]))


def format_table(results_by_object: dict[str, Sequence[FailureClassifier]], metric: str = "balanced_accuracy",
                 reference: bool = True, percent: bool = True) -> str:
    """Rows classifiers, columns objects (like the reference's Table 3 of drop-prediction accuracy), plus the
    reference's simulated-cylinder figure."""
    objects = list(results_by_object)
    names = []
    for rs in results_by_object.values():
        for r in rs:
            if r.name not in names:
                names.append(r.name)
    width = max(9, *(len(o) for o in objects)) if objects else 9
    head = f"{'classifier':<17}" + "".join(f"{o:>{width + 1}}" for o in objects)
    if reference:
        head += f"{'ref sim':>9}{'ref real':>13}"
    lines = [head, "-" * len(head)]
    for name in names:
        cells = []
        for o in objects:
            r = next((r for r in results_by_object[o] if r.name == name), None)
            v = None if r is None else r.metrics.get(metric)
            if v is None or (isinstance(v, float) and math.isnan(v)):
                cells.append(f"{'-':>{width + 1}}")
            else:
                cells.append(f"{100 * v if percent else v:>{width + 1}.1f}")
        line = f"{name:<17}" + "".join(cells)
        if reference:
            spec = CLASSIFIERS[name]
            lo, hi = spec.reference_real
            line += f"{spec.reference_sim:>9.1f}{f'{lo:.1f}-{hi:.1f}':>13}"
        lines.append(line)
    return "\n".join(lines)
