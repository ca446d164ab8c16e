"""The evaluation's reports (`handplan evaluate`), assembled from the protocol's errors.

    report = model_report(model, files, horizons, buckets, starts=10, seed=0)
    report = path_cv_report(executor, files, kind, ..., bars=progress_bar)
    report = object_cv_report(executor, files, kind, ..., bars=progress_bar)
    report = datasize_report(kind, data, files, sizes, ...)

Each returns a `Report`: the JSON document (`doc`: per file, the summary of its
errors with the reference GP's figure and our ratio to it beside each bucket),
the error curves to plot (`curves`) and the per-fold CSV rows (`csv_rows`). A
cross-validation stopped by a signal keeps the report of its finished folds:
`StopRequested.partial` is then that `Report`.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from handplan import stopping
from handplan.bench import evaluate as ev
from handplan.bench.anchors import bucket_label, reference_gp, reference_gp_bucket, reference_key
from handplan.data.dataset import Dataset, load_any
from handplan.data.paths import paths_from_file, starts_trained_on
from handplan.data.rum import parse_rum_name, resolve_rum_path
from handplan.dynamics.training import applied_choices, train_model
from handplan.dynamics.uncertainty import fit_variance_calibration
from handplan.errors import InputError
from handplan.outputs import atomic_write

UNITS = "median position RMSE, mm; horizons in steps at 10 Hz"


@dataclass
class Report:
    doc: dict
    curves: dict = field(default_factory=dict)  # label -> RolloutErrors
    csv_rows: list = field(default_factory=list)
    warnings: list = field(default_factory=list)  # one line each, for stderr


def _bar(bars, total: int, desc: str, unit: str):
    """A progress bar from `bars` (`handplan.progress.progress_bar`), or none."""
    return bars(total=total, desc=desc, unit=unit) if bars else contextlib.nullcontext(None)


def new_report(horizons, buckets) -> Report:
    return Report({"units": UNITS, "horizons": list(horizons), "buckets": [list(b) for b in buckets], "files": {}})


def file_label(path) -> str:
    return Path(path).stem


def file_object(path: str) -> str | None:
    """The object a RUM file's name gives (another hand's object carries the hand: cyl35_red)."""
    parsed = parse_rum_name(path)
    if parsed is None:
        return None
    return parsed.object if parsed.hand == "blue" else f"{parsed.object}_{parsed.hand}"


def file_metadata(path: str) -> dict:
    meta = load_any(path).metadata
    return {k: meta[k] for k in ("object", "strategy") if meta.get(k) is not None}


def cv_metadata(path: str) -> dict:
    # a dataset file's own metadata says whether it is simulated (training defaults differ)
    obj = file_object(path)
    return {"object": obj} if obj else {"object": None, **file_metadata(path)}


def file_report(errs, key) -> dict:
    """The summary of one file's errors, the reference GP's figure (and our ratio to it) beside each
    bucket, and beside a horizon only at a bucket's mean horizon."""
    summary = errs.summary()
    for label, row in summary["by_bucket"].items():
        lo, hi = (int(v) for v in label.split("-"))
        ref = reference_gp_bucket(key, (lo, hi))
        row["reference_gp"] = ref
        row["ratio_to_reference"] = None if ref is None else row["median"] / ref
    for h, row in summary["by_horizon"].items():
        row["reference_gp"] = reference_gp(key, int(h))
    summary["object"] = key
    return summary


def by_success(errs, paths) -> dict:
    """The file's successful and failed paths (its success flags) scored apart, on the same windows,
    when it has both."""
    groups = {"successful": [i for i, p in enumerate(paths) if p.success is True],
              "failed": [i for i, p in enumerate(paths) if p.success is False]}
    if not all(groups.values()):
        return {}
    return {"by_success": {label: dict(errs.of_paths(group).summary()["by_bucket"], paths=len(group))
                           for label, group in groups.items()}}


def fold_summary(r) -> dict:
    return {"transitions": r.transitions, "fit_seconds": round(r.fit_seconds, 2), "training": r.choices}


def training_facts(rows: list[dict]) -> dict:
    """The training choices shared by every fold (those that differ listed as such), transitions, fit time."""
    if not rows:
        return {}
    choices = [{k: v for k, v in r["training"].items() if k != "transitions"} for r in rows]
    shared = {k: v for k, v in choices[0].items() if all(c.get(k) == v for c in choices)}
    varies = sorted({k for c in choices for k in c} - set(shared))
    return {"training": dict(shared, **({"varies_by_fold": varies} if varies else {})),
            "training_transitions": [r["transitions"] for r in rows],
            "fit_seconds": round(sum(r["fit_seconds"] for r in rows), 1)}


def csv_row(cv: str, f: str, key, scope: str, tested: str, k: int, rep: dict, buckets) -> dict:
    row = {"cv": cv, "file": f, "object": key or "", "scope": scope, "tested_on": tested, "target_paths": k,
           "transitions": rep.get("transitions", "") if scope == "fold" else
           sum(rep.get("training_transitions", [rep.get("transitions", 0)])),
           "fit_seconds": rep.get("fit_seconds", "")}
    for b in buckets:
        label = bucket_label(b)
        cell = rep.get("by_bucket", {}).get(label)
        med = cell["median"] if isinstance(cell, dict) else cell
        ref = reference_gp_bucket(key, b)
        row[f"median_{label}"] = "" if med is None else round(med, 3)
        row[f"reference_gp_{label}"] = "" if ref is None else ref
        row[f"ratio_{label}"] = "" if med is None or ref is None else round(med / ref, 3)
    return row


def write_csv(path, rows: list[dict]) -> None:
    from handplan.bench.compare import format_csv

    atomic_write(path, lambda f: f.write(format_csv(rows).encode()))


def pooled_paths(pool_files, cv_files) -> tuple:
    """The paths of the pool files; a file also cross-validated would train on its held-out paths."""
    cv = {resolve_rum_path(f).resolve() for f in cv_files}
    hands = {getattr(parse_rum_name(f), "hand", None) for f in cv_files}
    pooled = []
    for f in pool_files:
        if resolve_rum_path(f).resolve() in cv:
            raise InputError(f, "pool", "this file is also cross-validated: its held-out paths would be trained on")
        hand = getattr(parse_rum_name(f), "hand", None)
        if hand not in hands:
            raise InputError(f, "pool", f"recorded on hand {hand or 'unknown'}, the validation paths on "
                                        f"{', '.join(sorted(str(h) for h in hands))}: pool paths of the same hand")
        pooled += paths_from_file(f)
    return tuple(pooled)


def check_hand(model, model_name: str, paths, source: str) -> None:
    """Refuse, in one line, paths of a hand other than the model's (finger count)."""
    for p in paths:
        if p.layout != model.layout:
            raise InputError(source, "layout", f"paths of a hand of {p.layout.fingers} fingers; {model_name} "
                                               f"models a hand of {model.layout.fingers}")


# ---- the four reports

def model_report(model, model_name: str, files: Sequence[str], horizons, buckets, starts: int, seed: int,
                 uncertainty: bool = False) -> Report:
    """One trained model's rollouts on every file's paths; a warning where it was trained on some of them."""
    out = new_report(horizons, buckets)
    out.doc["training"] = applied_choices(model)
    for f in files:
        paths = paths_from_file(f)
        check_hand(model, model_name, paths, f)
        errs = ev.rollout_errors(model, paths, horizons, starts, seed, buckets=buckets, uncertainty=uncertainty)
        out.doc["files"][f] = dict(file_report(errs, reference_key(f)), **by_success(errs, paths))
        seen = starts_trained_on(getattr(model, "info", {}), (p.states[0] for p in paths))
        if seen:
            out.doc["files"][f]["trained_on_paths"] = seen
            out.warnings.append(f"{model_name} was trained on {len(seen)} of the {len(paths)} paths of {f} "
                                f"({', '.join(map(str, seen[:10]))}{', ...' if len(seen) > 10 else ''}): "
                                "not a held-out score")
        out.curves[file_label(f)] = errs
    return out


def path_cv_report(executor, files: Sequence[str], kind: str, train_options: dict, horizons, buckets,
                   starts: int, seed: int, pool: Sequence[str] = (), uncertainty: bool = False,
                   bars: Callable | None = None) -> Report:
    """Leave-one-path-out on each file in turn (with the pool's paths in every training set); `bars`
    makes a progress bar per file (`handplan.progress.progress_bar`)."""
    out = new_report(horizons, buckets)
    pooled = pooled_paths(pool, files)
    out.doc["pooling"] = {"files": list(pool), "paths": len(pooled)}
    for f in files:
        paths = paths_from_file(f)
        setup = ev.FoldSetup(paths, kind, cv_metadata(f), train_options, tuple(horizons), starts, seed, pooled,
                             tuple(buckets), uncertainty)
        stopped = None
        try:
            with _bar(bars, len(paths), f"cv {file_label(f)}", "path") as bar:
                errs, per_path = ev.leave_one_path_out_on(executor, setup, progress=None if bar is None else bar.update_to)
        except stopping.StopRequested as exc:
            if exc.partial is None:
                raise
            stopped, (errs, per_path) = exc, exc.partial
            exc.kept = f"the report of the {len(per_path)} finished folds of {len(paths)} of {f}"
            if not per_path:
                raise
        key = reference_key(f)
        out.doc["files"][f] = dict(file_report(errs, key), **training_facts(per_path), per_path=per_path)
        out.curves[f"{kind} {file_label(f)}"] = errs
        out.csv_rows += [csv_row("leave-one-path-out", f, key, "fold", row["path"], 0, row, buckets)
                         for row in per_path]
        out.csv_rows.append(csv_row("leave-one-path-out", f, key, "object", "", 0, out.doc["files"][f], buckets))
        if stopped is not None:
            stopped.partial = out
            raise stopped
    return out


def object_cv_report(executor, files: Sequence[str], kind: str, train_options: dict, horizons, buckets,
                     starts: int, seed: int, target_paths: Sequence[int] = (0,), pool: Sequence[str] = (),
                     uncertainty: bool = False, bars: Callable | None = None) -> Report:
    """Each file held out in turn: trained on the other files (+ K of its own paths for each K of
    `target_paths`), tested on the rest; `bars` makes the folds' progress bar."""
    if len(files) < 2:
        raise InputError("paths", None, "leave-one-object-out needs at least two files (objects)")
    if len({Path(f).resolve() for f in files}) != len(files):
        raise InputError("paths", None, "a file is given twice: it would be trained and tested on")
    objects = [(file_label(f), paths_from_file(f)) for f in files]  # each file's own error first
    # a dataset file names no hand: only RUM files of different hands are refused
    hands = {parse_rum_name(f).hand for f in files if parse_rum_name(f) is not None}
    if len(hands) > 1:
        raise InputError("paths", None, f"RUM files of several hands ({', '.join(sorted(hands))}): "
                                        "leave-one-object-out compares objects on one hand")
    for f, (_, paths) in zip(files, objects):
        if max(target_paths) >= len(paths):
            raise InputError("target_paths", None, f"{f} has {len(paths)} paths: training on "
                                                   f"{max(target_paths)} of them leaves none to test on")
    out = new_report(horizons, buckets)
    pooled = pooled_paths(pool, files)
    out.doc["pooling"] = {"files": list(pool), "paths": len(pooled), "other_objects": len(files) - 1}
    meta = {"object": None, **(file_metadata(files[0]) if reference_key(files[0]) is None else {})}
    setup = ev.ObjectFoldSetup(objects, kind, meta, train_options, tuple(horizons), starts, seed, tuple(buckets),
                               pooled, uncertainty)
    tasks = ev.object_fold_tasks(setup, target_paths)
    stopped = None
    try:
        with _bar(bars, len(tasks), "cv objects", "fold") as bar:
            results = ev.leave_one_object_out_on(executor, setup, tasks, progress=None if bar is None else bar.update_to)
    except stopping.StopRequested as exc:
        if not exc.partial:
            raise
        stopped, results = exc, exc.partial
        exc.kept = f"the report of the {len(results)} finished folds of {len(tasks)}"
    out.doc["target_paths"] = list(target_paths)
    all_facts = []
    for i, f in enumerate(files):
        key = reference_key(f)
        by_k = {}
        for k in target_paths:
            r = results.get((i, k))
            if r is None:
                continue
            facts = fold_summary(r)
            entry = dict(file_report(r.errors, key), **facts, trained_on_own=list(r.trained_on),
                         tested_on=list(r.tested_on))
            by_k[str(k)] = entry
            all_facts.append(facts)
            out.csv_rows.append(csv_row("leave-one-object-out", f, key, "object", ";".join(r.tested_on), k, entry,
                                        buckets))
            if k == target_paths[0]:
                out.curves[f"{kind} {file_label(f)} (K={k})"] = r.errors
        out.doc["files"][f] = {"object": key, "by_target_paths": by_k}
    out.doc.update(training_facts(all_facts))
    if uncertainty:
        # the calibration a model of all these objects would store (train --variance-scale --variance-exponent),
        # its form chosen leave-one-object-out over the held-out objects' folds
        choice = fit_variance_calibration({files[i]: r.errors.calibration_windows()
                                           for (i, k), r in results.items() if k == target_paths[0]})
        out.doc["variance_scale"] = {"target_paths": target_paths[0], "fitted": choice.calibration.scale,
                                     **choice.summary()}
    if stopped is not None:
        stopped.partial = out  # the caller reports what finished, then stops
        raise stopped
    return out


def datasize_report(kind: str, data: Dataset, files: Sequence[str], sizes: Sequence[int], horizons, buckets,
                    starts: int, seed: int, train_options: dict) -> Report:
    """The error against the training set's size: a model trained on the first n transitions (whole
    episodes in a fixed random order, so contexts stay meaningful) for each n of `sizes`."""
    out = new_report(horizons, buckets)
    paths = [p for f in files for p in paths_from_file(f)]
    curve = {}
    n_episodes = data.n_episodes
    order = np.random.default_rng(seed).permutation(n_episodes)
    lengths = np.bincount(data.episode, minlength=n_episodes)
    for n in sizes:
        take = order[: int(np.searchsorted(np.cumsum(lengths[order]), n) + 1)]
        rows = np.flatnonzero(np.isin(data.episode, take))[:n]
        model = train_model(kind, data.subset(rows), seed=seed, **train_options)
        errs = ev.rollout_errors(model, paths, horizons, starts, seed, buckets=buckets)
        curve[str(len(rows))] = {**{bucket_label(b): v for b, v in errs.bucket_median().items()},
                                 **{str(h): v for h, v in errs.median().items()}}
    out.doc["datasize"] = curve
    return out
