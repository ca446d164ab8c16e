"""Train failure classifiers, compare them, save one for the gate.

The comparison is the reference work's Table 3 (Sintov et al., "Tools for
Data-driven Modeling of Within-Hand Manipulation with Underactuated Adaptive
Hands"): the accuracy of eight classifiers at predicting that a transition
drops the object, on a simulated cylinder and over the real RUM objects;
those figures are printed beside ours as `ref`.

Data: handplan datasets (.npz), RUM raw episodes or validation paths, RUM
failure-classifier files (classifier_data_t42_*.obj); several at once. Files
of one object are pooled (their features must match); with several objects
each gets its own column in the table and its own saved classifier.

Labels: the transition on which an episode dropped the object and the
--k-before transitions before it (default 5: the sim declares a drop 3 steps
after contact was lost, so the move that caused it comes earlier). Training
and scoring use balanced data (every fail row and as many random others),
split by episode (no episode on both sides). Reported on the held-out
split: balanced accuracy, precision and recall of "fail", accuracy, Brier
score of the calibrated P(fail), and the gate's query time per state-action
(batches of 8); the selected one's balanced accuracy with a 95 % interval
(Wilson intervals of both recalls). A test split with fewer than 30
failures is flagged: its scores mean little.

classifiers: gp, decision-tree, linear-svm, rbf-svm, adaboost, random-forest,
knn, nn (or all). `--select best` keeps the highest balanced accuracy (ties
within 0.5 points: the fastest-enough, then best-calibrated one).

The classifier file is an .npz of plain arrays plus a JSON header (no
pickles: loading one cannot run code); `FailureGate.load(FILE)` reads it.

examples:
  handplan classify --data data/cyl35.npz
  handplan classify --data data/cyl35.npz --classifiers gp,rbf-svm,knn --out models/cyl35_gate.npz
  handplan classify --data data/cyl35.npz data/sqr30.npz data/tri50.npz --out models/gate.npz --json
  handplan classify --data classifier_data_t42_cyl35_d.obj --select rbf-svm --threshold 0.3 --out gate.npz
  handplan classify --data data/sqr30.npz --features x,y,angle,load1,load2 --k-before 8
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from handplan.argtypes import count, number, seed
from handplan.errors import InputError
from handplan.outputs import check_output, save_or_keep

# handplan.failure (the classifiers: scipy, about 0.3 s, and scikit-learn when training) is imported by the
# functions that use it: `handplan --help` builds every command's parser and pays for what command modules
# import at the top

NAME = "classify"
HELP = "train and compare failure classifiers (the reference's drop-prediction table), save one for the action gate"


def add_arguments(p) -> None:
    p.add_argument("--data", nargs="+", required=True, metavar="FILE", help="labelled data file(s)")
    p.add_argument("--classifiers", default="all", metavar="LIST",
                   help="all, or comma-separated: gp,decision-tree,linear-svm,rbf-svm,adaboost,random-forest,knn,nn")
    p.add_argument("--features", metavar="COLS", help="state columns (default x,y,load1,load2 [+angle if not circular])")
    p.add_argument("--k-before", type=count(0, 10_000), metavar="K", help="also label the K steps before a drop as fail (default 5)")
    p.add_argument("--out", metavar="MODEL", help="classifier file to write (several objects: MODEL_<object>.npz, "
                                                  "or put {object} in the name)")
    p.add_argument("--select", default="best", metavar="best|NAME", help="which classifier --out keeps (default best)")
    p.add_argument("--threshold", type=number(0, 1), metavar="P",
                   help="P(fail) at or above which an action is refused (stored as the gate default; default 0.5)")
    p.add_argument("--test-fraction", type=number(), default=0.25, metavar="F",
                   help="share of episodes held out for scoring (default 0.25)")
    p.add_argument("--gp-points", type=count(1, 100_000), metavar="N",
                   help="gp: fit on a random subset of at most N training rows (default 1000; cost grows as N^3)")
    p.add_argument("--seed", type=seed, default=0, metavar="N", help="seed of the split and the fits (default 0)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def _out_path(out: str, obj: str, several: bool) -> Path:
    if "{object}" in out:
        return Path(out.replace("{object}", obj))
    path = Path(out)
    if not several:
        return path
    return path.with_name(f"{path.stem}_{obj}{path.suffix or '.npz'}")


def run(args) -> int:
    from handplan.failure.classifier import (
        DEFAULT_THRESHOLD,
        GP_MAX_POINTS,
        parse_classifier_names,
    )
    from handplan.failure.compare import (
        compare_classifiers,
        format_table,
        prepare_splits,
        select,
        split_warning,
    )
    from handplan.failure.labels import DEFAULT_K_BEFORE, load_labelled
    from handplan.progress import progress_bar

    names = parse_classifier_names(args.classifiers)
    features = [f.strip() for f in args.features.split(",") if f.strip()] if args.features else None
    if args.features is not None and not features:
        raise InputError("--features", None, "expected comma-separated state columns, e.g. x,y,load1,load2")
    k_before = DEFAULT_K_BEFORE if args.k_before is None else args.k_before
    if k_before < 0:
        raise InputError("--k-before", None, f"expected a count >= 0, got {k_before}")
    threshold = DEFAULT_THRESHOLD if args.threshold is None else args.threshold
    if not 0.0 <= threshold <= 1.0:
        raise InputError("--threshold", None, f"expected a probability in [0, 1], got {threshold}")
    if args.select != "best" and args.select not in names:
        raise InputError("--select", None, f"expected best or one of the trained classifiers "
                                           f"({', '.join(names)}), got {args.select!r}")
    gp_points = GP_MAX_POINTS if args.gp_points is None else args.gp_points
    if gp_points < 2:
        raise InputError("--gp-points", None, f"expected a count >= 2, got {gp_points}")
    if not 0.0 < args.test_fraction < 1.0:
        raise InputError("--test-fraction", None, f"expected a fraction in (0, 1), got {args.test_fraction}")

    files = [load_labelled(f, features, k_before) for f in args.data]
    splits = prepare_splits(files, seed=args.seed, test_fraction=args.test_fraction)
    several = len(splits) > 1
    warnings = {s.object: w for s in splits if (w := split_warning(s)) is not None}
    for w in warnings.values():
        print(f"handplan classify: warning: {w}", file=sys.stderr)
    for split in splits if args.out else ():
        check_output(_out_path(args.out, split.object, several))  # before the training, not after
    results, chosen, written = {}, {}, {}
    with progress_bar(total=len(splits) * len(names), desc="classify", unit="model") as bar:
        for split in splits:
            def tick(name, _bar=bar, _obj=split.object):
                _bar.set_postfix_str(f"{_obj}: {name}")
                _bar.update(1)

            res = compare_classifiers(split, names, seed=args.seed, threshold=threshold, progress=tick,
                                      gp_max_points=gp_points)
            results[split.object] = res
            best = select(res, args.select)
            chosen[split.object] = best
            if args.out:
                path = _out_path(args.out, split.object, several)
                best.info["selected_by"] = args.select
                save_or_keep(path, best.save)
                written[split.object] = str(path)

    if args.json:
        summary = {
            "k_before": k_before, "threshold": threshold, "seed": args.seed, "classifiers": names,
            "gp_points": gp_points,
            "objects": {
                obj: {
                    "sources": next(s.sources for s in splits if s.object == obj),
                    "features": res[0].features,
                    "inputs": res[0].inputs,
                    "train_rows": len(next(s.train for s in splits if s.object == obj)),
                    "test_rows": len(next(s.test for s in splits if s.object == obj)),
                    "results": {r.name: _rounded(r.metrics) | {"calibration": r.info.get("calibration")} for r in res},
                    "selected": chosen[obj].name,
                    "out": written.get(obj),
                    "warning": warnings.get(obj),
                }
                for obj, res in results.items()
            },
        }
        json.dump(summary, sys.stdout)
        print()
        return 0
    for split in splits:
        res = results[split.object]
        print(f"{split.object}: inputs {','.join(res[0].inputs)}; balanced train {len(split.train)} rows "
              f"({split.train.n_fail} fail), test {len(split.test)} rows ({split.test.n_fail} fail), k_before {k_before}")
        if not several:
            print(_detail_table(res))
    if several:
        print("balanced accuracy (%), held-out balanced split; ref = the reference's Table 3, drop-prediction accuracy (sim cyl19, real range)")
        print(format_table(results))
    for obj, best in chosen.items():
        m = best.metrics
        where = f" -> {written[obj]}" if obj in written else ""
        ci = m.get("balanced_accuracy_ci95")
        ci = f", 95 % interval {100 * ci[0]:.1f}-{100 * ci[1]:.1f} %" if ci else ""
        print(f"{obj}: selected {best.name} (balanced accuracy {100 * m['balanced_accuracy']:.1f} %{ci}, "
              f"{m['query_us']:.1f} µs per query){where}")
        if obj in warnings:
            print(f"  warning: {warnings[obj]}")
    return 0


def _rounded(m: dict) -> dict:
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in m.items()}


def _detail_table(res) -> str:
    from handplan.failure.classifier import CLASSIFIERS

    head = (f"{'classifier':<15}{'bal.acc':>8}{'prec':>7}{'recall':>7}{'acc':>7}{'brier':>7}"
            f"{'µs/query':>10}{'train s':>9}{'ref sim':>9}")
    lines = [head, "-" * len(head)]
    for r in res:
        m = r.metrics
        lines.append(f"{r.name:<15}{100 * m['balanced_accuracy']:>8.1f}{100 * m['precision']:>7.1f}"
                     f"{100 * m['recall']:>7.1f}{100 * m['accuracy']:>7.1f}{m['brier']:>7.3f}"
                     f"{m['query_us']:>10.1f}{m['train_seconds']:>9.2f}{CLASSIFIERS[r.name].reference_sim:>9.1f}")
    return "\n".join(lines)
