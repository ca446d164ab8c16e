"""Multi-step prediction error, with the reference work's protocol.

The reference is Sintov et al., "Tools for Data-driven Modeling of
Within-Hand Manipulation with Underactuated Adaptive Hands" (L4DC 2020),
whose RUM dataset holds the real validation paths (see the README).

From random start points of validation paths, the model is rolled out under
the recorded actions for H steps; the RMSE (mm) of the object position
against the real path (smoothed by a 2 s moving median and mean) is
reported by horizon bucket (`--buckets`, default the reference's 100-199
and 200-399: every start draws its own horizon in the bucket, as the
reference's figures did), by horizon and by length of real path covered,
with the reference GP's figure for the file (its object, hand and batch of
paths) beside each bucket and beside H = 150 / 300, the buckets' mean
horizons. `--cv leave-one-path-out` trains a model per held-out path of the
file (`--pool`: also on the paths of other files, e.g. the other objects on
the same hand; more data than the reference protocol, never the held-out
path). `--cv leave-one-object-out` trains, for each file, on the other
files' paths (plus `--target-paths K` of the file's own, then not tested
on) and tests on the file's paths: how a model does on an object it has not
seen. `--datasize` trains on growing subsets. The report (and `--json`)
states the training choices applied, training transitions and time;
`--csv` writes the per-fold and per-object figures. `--uncertainty` also
scores, per bucket, the model's predicted position regions on the same
rollouts: the share of real positions inside the 50 % and 90 % regions and
the negative log-likelihood per step (for models that declare a rollout
uncertainty: NN ensembles, the GP kinds; the variance scale a model file
stores is applied).

A bare RUM file name (testpaths_cyl35_d_v0.pkl) is looked up in
$HANDPLAN_RUM_DIR, then ../shared/data/rum/validation. testpaths_*[0-9]_d_v0.pkl
are the blue hand's files (the red hand's end in _red_d_v0.pkl).

examples:
  handplan evaluate --model models/cyl35_nn.npz --paths ../shared/data/rum/validation/testpaths_cyl35_d_v0.pkl
  handplan evaluate --cv leave-one-path-out --kind nn --paths testpaths_cyl35_d_v0.pkl --json
  handplan evaluate --cv leave-one-object-out --kind nn --paths ../shared/data/rum/validation/testpaths_*[0-9]_d_v0.pkl \\
      --target-paths 0,1,2,5 --csv looo.csv --workers 2
  handplan evaluate --cv leave-one-object-out --kind nn --object-features --paths V/testpaths_*[0-9]_d_v0.pkl
  handplan evaluate --cv leave-one-object-out --kind nn --prior sim --target-paths 1,2,5 --paths V/testpaths_*[0-9]_d_v0.pkl
  handplan evaluate --cv leave-one-object-out --kind nn --uncertainty --starts 10 --paths V/testpaths_*[0-9]_d_v0.pkl
  handplan evaluate --cv leave-one-path-out --kind nn --paths testpaths_cyl45_d_v0.pkl \\
      --pool testpaths_cyl30_d_v0.pkl testpaths_cyl35_d_v0.pkl
  handplan evaluate --model models/sim_nn.npz --paths data/cyl35_val.npz --horizons 10,50,100 --plot rmse.png
  handplan evaluate --datasize 1000,3000,10000 --kind nn --data data/cyl35.npz --paths data/cyl35_val.npz
  handplan evaluate --model models/cyl35_nn.npz --paths testpaths_cyl35_d_v0.pkl --rerun cyl35_eval.rrd
  handplan evaluate --transfer-from models/cyl35_blue.npz --paths testpaths_cyl35_red_d_v0.pkl --budgets 0,300,1000
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from handplan import stopping
from handplan.argtypes import (MAX_ENSEMBLE, MAX_EPOCHS, MAX_HORIZON, MAX_SIM_TRANSITIONS, MAX_STARTS,
                               MIN_SIM_TRANSITIONS, count, seed)
from handplan.bench.anchors import parse_buckets
from handplan.commands.train import add_on_off, load_training_data, object_feature_option, parse_index_list
from handplan.commands.transfer import run_curve
from handplan.dynamics.loading import load_model
from handplan.dynamics import LearnedModel
from handplan.dynamics.uncertainty import Capability, VarianceCalibration, require
from handplan.errors import InputError
from handplan.commands._flags import add_executor_arguments, executor_from_args
from handplan.outputs import check_output, save_or_keep

# handplan.bench.evaluate (scipy, about 0.25 s), handplan.bench.compare and handplan.viz are imported by the
# functions that use them: `handplan --help` builds every command's parser and pays for what command modules
# import at the top

NAME = "evaluate"
HELP = "prediction RMSE vs horizon on validation paths (reference protocol)"


def add_arguments(p) -> None:
    p.add_argument("--model", help="a saved model (any kind)")
    p.add_argument("--paths", nargs="+", required=True, metavar="FILE",
                   help="validation paths: RUM testpaths_*.pkl or any dataset file (episodes as paths)")
    p.add_argument("--cv", choices=("leave-one-path-out", "leave-one-object-out"),
                   help="cross-validate over the paths of each file, or over the files (objects)")
    p.add_argument("--kind", choices=("nn", "gp", "local-gp", "knn"), help="model kind for --cv / --datasize")
    p.add_argument("--pool", nargs="+", metavar="FILE", default=[],
                   help="--cv: validation paths of other files (other objects on the same hand) added to every "
                        "fold's training data")
    p.add_argument("--target-paths", default="0", metavar="K,K,...",
                   help="--cv leave-one-object-out: also train on K of the held-out object's own paths (not "
                        "tested on), one fold per K (default 0: the object unseen)")
    p.add_argument("--csv", metavar="FILE.csv", help="--cv: write the per-fold and per-object figures")
    p.add_argument("--object-features", nargs="?", const="default", metavar="NAMES",
                   help="--cv: one model over the training objects, given each object's profile descriptor, "
                        "predicting for the tested object (as `train --object-features`)")
    p.add_argument("--object", metavar="OBJ",
                   help="--model trained with object features: predict for this profile (a built-in or an object "
                        "YAML) instead of the one stored in the model")
    p.add_argument("--prior", choices=("sim",),
                   help="--cv, nn: the sim of the tested object's profile, adapted to its own training paths "
                        "(as `train --prior sim`; with --target-paths 0 the sim model alone)")
    p.add_argument("--sim-transitions", type=count(MIN_SIM_TRANSITIONS, MAX_SIM_TRANSITIONS), metavar="N",
                   help=f"--prior sim: sim transitions per fold ({MIN_SIM_TRANSITIONS} to {MAX_SIM_TRANSITIONS:,})")
    p.add_argument("--prior-method", choices=("align", "align+finetune", "finetune"),
                   help="--prior sim: how the sim model is adapted (default align+finetune)")
    p.add_argument("--data", nargs="+", metavar="FILE", help="training data for --datasize; --transfer-from: the "
                                                            "new hand's transitions (default: its other paths)")
    p.add_argument("--datasize", metavar="N,N,...", help="RMSE vs number of training transitions")
    p.add_argument("--horizons", default="10,50,100,200,400", help="horizons in steps (default 10,50,100,200,400)")
    p.add_argument("--buckets", default="100-199,200-399",
                   help="horizon buckets LO-HI,... each start drawing its horizon in the bucket (default "
                        "100-199,200-399, the reference's); 'none' for none")
    p.add_argument("--starts", type=count(1, MAX_STARTS), default=50, metavar="N",
                   help=f"random start points per path and horizon or bucket (default 50; at most {MAX_STARTS:,})")
    p.add_argument("--seed", type=seed, default=0, metavar="N", help="seed of the start draw and the training (default 0)")
    p.add_argument("--epochs", type=count(1, MAX_EPOCHS), metavar="N",
                   help="nn: maximum epochs when training (--cv, --datasize; --transfer-from: its scratch and "
                        "reference nets)")
    p.add_argument("--ensemble", type=count(1, MAX_ENSEMBLE), metavar="M", help="nn: ensemble members when training")
    p.add_argument("--multistep", type=count(0, MAX_HORIZON), metavar="H",
                   help="nn, when training: fine-tune on H-step rollouts (default 0: none, as handplan train)")
    add_on_off(p, "context", "when training: append the episode's first state (default: on simulated data "
                             "with >= 30 episodes)", "when training: no episode-start context")
    p.add_argument("--plot", metavar="F.png",
                   help="draw RMSE vs horizon (median, 25-75 %% band) beside the reference GP per horizon bucket")
    p.add_argument("--rerun", metavar="TARGET", help="with --model: log predicted vs real rollouts on the paths "
                                                     "to rerun (FILE.rrd, spawn or connect[=ADDR])")
    p.add_argument("--transfer-from", metavar="BASE_MODEL",
                   help="the transfer curve: RMSE on each held-out path of --paths (the new hand) against the "
                        "number of new transitions (--budgets), adapting BASE_MODEL (see handplan transfer)")
    p.add_argument("--budgets", default="0,100,300,1000,3000", help="--transfer-from: numbers of new transitions")
    p.add_argument("--methods", help="--transfer-from: comma-separated transfer methods (default: align)")
    add_executor_arguments(p)  # --cv folds: --executor local|ray[=ADDRESS], --workers K
    p.add_argument("--uncertainty", action="store_true",
                   help="also score the predicted 50 %% / 90 %% position regions and the NLL per bucket")
    p.add_argument("--json", action="store_true", help="print the numbers as JSON on stdout")


def _horizons(text: str) -> list[int]:
    hs = parse_index_list(text, "--horizons")
    if not hs or min(hs) < 1:
        raise InputError("--horizons", None, "expected positive step counts, e.g. 10,50,100")
    return hs


def _train_options(args) -> dict:
    opts = {"context": args.context}
    if args.kind == "nn":
        opts.update(epochs=args.epochs, ensemble=args.ensemble, multistep=args.multistep)
    if args.object_features:
        opts["object_features"] = object_feature_option(args.object_features)
    if args.prior:
        if args.kind != "nn" or args.object_features:
            raise InputError("--prior", None, "the sim prior trains an nn of one object: --kind nn, "
                                              "no --object-features")
        opts.update(prior=args.prior, sim_transitions=args.sim_transitions, prior_method=args.prior_method)
    elif args.sim_transitions or args.prior_method:
        raise InputError("--sim-transitions" if args.sim_transitions else "--prior-method", None,
                         "applies with --prior sim")
    return opts


def run(args) -> int:
    import time

    from handplan.progress import progress_bar

    from handplan.bench import report as rp

    for flag, path in (("--plot", args.plot), ("--csv", args.csv)):
        if path:
            check_output(path, flag)  # before the evaluation, not after
    modes = [bool(args.model), bool(args.cv), bool(args.datasize), bool(args.transfer_from)]
    if sum(modes) != 1:
        raise InputError("evaluate", None, "give exactly one of --model, --cv, --datasize or --transfer-from")
    if args.transfer_from:
        if len(args.paths) != 1:
            raise InputError("--paths", None, "--transfer-from takes the new hand's validation paths: one file")
        nets = {k: v for k, v in (("epochs", args.epochs), ("ensemble", args.ensemble)) if v is not None}
        return run_curve(args.transfer_from, args.paths[0], args.budgets, args.horizons, args.methods, args.data,
                         starts=args.starts, seed=args.seed, as_json=args.json, buckets=args.buckets,
                         train_options=nets)
    horizons = _horizons(args.horizons)
    buckets = parse_buckets(args.buckets)
    if (args.cv or args.datasize) and not args.kind:
        raise InputError("--kind", None, "--cv and --datasize train models: say which kind (nn, gp, local-gp, knn)")
    if args.pool and not args.cv:
        raise InputError("--pool", None, "pooled training paths go with --cv")
    if args.csv and not args.cv:
        raise InputError("--csv", None, "the per-fold figures come from --cv")
    if args.uncertainty and not (args.model or args.cv):
        raise InputError("--uncertainty", None, "scores the rollouts of --model or of --cv")
    if args.uncertainty and args.cv and (args.kind == "knn" or args.ensemble == 1 or args.prior):
        raise InputError("--uncertainty", None, "needs models with a rollout uncertainty: an nn ensemble "
                                                "(--ensemble >= 2, no --prior) or a GP kind")
    target_paths = _target_paths(args)
    _check_rerun(args)
    stopped = None  # the StopRequested that ended a cross-validation: what finished is reported
    t_start = time.perf_counter()
    common = dict(horizons=horizons, buckets=buckets, starts=args.starts, seed=args.seed)
    try:
        if args.model:
            model = _model(args)
            out = rp.model_report(model, args.model, args.paths, uncertainty=args.uncertainty, **common)
            if args.rerun:
                out.doc["rerun"] = _rerun(args, model, horizons)
        elif args.cv:
            fold_args = dict(kind=args.kind, train_options=_train_options(args), pool=args.pool,
                             uncertainty=args.uncertainty, bars=progress_bar, **common)
            with executor_from_args(args) as ex:
                if args.cv == "leave-one-path-out":
                    out = rp.path_cv_report(ex, args.paths, **fold_args)
                else:
                    out = rp.object_cv_report(ex, args.paths, target_paths=target_paths, **fold_args)
        else:
            if not args.data:
                raise InputError("--data", None, "--datasize needs training data (--data FILE...)")
            out = rp.datasize_report(args.kind, load_training_data(args.data), args.paths,
                                     parse_index_list(args.datasize, "--datasize"),
                                     train_options=_train_options(args), **common)
    except stopping.StopRequested as exc:
        if exc.partial is None or not isinstance(exc.partial, rp.Report):
            raise
        stopped, out = exc, exc.partial
    for line in out.warnings:
        print(f"handplan evaluate: warning: {line}", file=sys.stderr)
    report = out.doc
    report["wall_seconds"] = round(time.perf_counter() - t_start, 1)
    if stopped is not None:
        report["stopped"] = f"by {stopping.signal_name(stopped.signum)}: {stopped.kept}"
    if args.json:
        json.dump(report, sys.stdout, indent=1)
        print()
    else:
        _print_report(report)
    # the files after the report: a write that still fails keeps its copy (named in the error) and loses
    # neither the report nor the other file
    writes = []
    if args.csv:
        writes.append(lambda: save_or_keep(args.csv, lambda path: rp.write_csv(path, out.csv_rows), "--csv"))
    if args.plot and out.curves:
        from handplan.bench.evaluate import plot_rmse

        objects = {key: rp.file_object(f) for f in args.paths
                   for key in (rp.file_label(f), f"{args.kind} {rp.file_label(f)}")}
        writes.append(lambda: save_or_keep(args.plot, lambda path: plot_rmse(
            out.curves, path, title="position RMSE vs horizon", objects=objects), "--plot"))
    failed = []
    for write in writes:
        try:
            write()
        except InputError as exc:
            failed.append(exc)
    if failed:
        raise failed[0] if len(failed) == 1 else InputError("--csv, --plot", None, "; ".join(map(str, failed)))
    if stopped is not None:
        raise stopped
    return 0


def _model(args):
    """--model, for --object's profile when given; it must say what its rollouts' spread is with
    --uncertainty."""
    model = load_model(args.model)
    if args.object:
        if not isinstance(model, LearnedModel):
            raise InputError("--object", None, f"{args.model} is not a model with object features")
        model = model.with_object(args.object)
    if args.uncertainty:
        require(model, Capability.ROLLOUT_UNCERTAINTY, "--uncertainty needs an NN ensemble or a GP kind")
    return model


def _target_paths(args) -> list[int]:
    ks = parse_index_list(args.target_paths, "--target-paths")
    if not ks or min(ks) < 0:
        raise InputError("--target-paths", None, "expected path counts of 0 or more, e.g. 0,1,2,5")
    if ks != [0] and args.cv != "leave-one-object-out":
        raise InputError("--target-paths", None, "goes with --cv leave-one-object-out")
    return sorted(set(ks))


def _print_report(report: dict) -> None:
    print(f"({report['units']})")
    if "datasize" in report:
        cols = [f"{lo}-{hi}" for lo, hi in report["buckets"]] + [str(h) for h in report["horizons"]]
        print("training transitions | " + " | ".join(c if "-" in c else f"H={c}" for c in cols))
        for n, row in report["datasize"].items():
            print(f"{n:>20} | " + " | ".join(f"{row.get(c, float('nan')):.2f}" for c in cols))
        return
    if "training" in report:
        print("training: " + ", ".join(f"{k} {v}" for k, v in report["training"].items()))
    if report.get("pooling", {}).get("paths"):
        print(f"pooled: {report['pooling']['paths']} paths of {', '.join(report['pooling']['files'])}")
    if "variance_scale" in report:
        v = report["variance_scale"]
        exponent = v.get("variance_exponent", 0.0)
        form = str(VarianceCalibration(v["fitted"], exponent))
        print(f"variance calibration fitted on every held-out object (K = {v['target_paths']}): covariance of step t "
              f"times {form} ({v.get('estimator', 'pooled')} scale; chosen leave-one-object-out: the 90 % region "
              f"within 85-95 % on {v.get('in_band', '?')} of {v.get('cells', '?')} object buckets; "
              f"train --variance-scale {v['fitted']:.4g}" + (f" --variance-exponent {exponent:g})" if exponent else ")"))
    for f, rep in report["files"].items():
        if "by_target_paths" in rep:
            for k, sub in rep["by_target_paths"].items():
                _print_file(f"{f}  (object {rep['object'] or '?'}; left out; trained on {k} of its own paths, "
                            f"{sub['transitions']} transitions, {sub['fit_seconds']:.0f} s; "
                            f"tested on {len(sub['tested_on'])} paths)", sub)
        else:
            _print_file(f"{f}  (object {rep['object'] or '?'})", rep)
    if "fit_seconds" in report:
        print(f"training: {report['fit_seconds']:.0f} s over every fold; wall time {report['wall_seconds']:.0f} s")


def _print_file(title: str, rep: dict) -> None:
    def ref_cell(v):
        return "-" if v is None else f"{v:.2f}"

    print(title)
    if "training" in rep:
        print("  training: " + ", ".join(f"{k} {v}" for k, v in rep["training"].items())
              + (f"; {sum(rep['training_transitions'])} transitions over the folds, {rep['fit_seconds']:.0f} s"
                 if "training_transitions" in rep else ""))
    if rep.get("by_bucket"):
        print(f"  {'bucket':>9} {'median':>8} {'ref GP':>8} {'ratio':>6} {'mean H':>7} {'p90':>8} {'samples':>8}")
        for label, row in rep["by_bucket"].items():
            ratio = "-" if row["ratio_to_reference"] is None else f"{row['ratio_to_reference']:.2f}"
            print(f"  {label:>9} {row['median']:8.2f} {ref_cell(row['reference_gp']):>8} {ratio:>6} "
                  f"{row['mean_horizon']:7.0f} {row['p90']:8.2f} {row['samples']:8d}")
        if any("coverage_50" in row for row in rep["by_bucket"].values()):
            print(f"  {'bucket':>9} {'in 50 %':>8} {'in 90 %':>8} {'NLL med':>8} {'NLL mean':>9}  (predicted "
                  "position regions; NLL nats per step)")
            for label, row in rep["by_bucket"].items():
                if "coverage_50" in row:
                    print(f"  {label:>9} {row['coverage_50']:8.2f} {row['coverage_90']:8.2f} "
                          f"{row['nll_median']:8.2f} {row['nll_mean']:9.2f}")
    if rep.get("by_horizon"):
        print(f"  {'H':>9} {'median':>8} {'ref GP':>8} {'mean':>15} {'p90':>8} {'samples':>8}")
        for h, row in rep["by_horizon"].items():
            print(f"  {h:>9} {row['median']:8.2f} {ref_cell(row['reference_gp']):>8} {row['mean']:15.2f} "
                  f"{row['p90']:8.2f} {row['samples']:8d}")
    for label, row in (rep.get("by_success") or {}).items():
        cells = ", ".join(f"{b} {v['median']:.2f}" for b, v in row.items() if isinstance(v, dict))
        print(f"  {label} paths only ({row['paths']}): median by bucket {cells or '-'}")
    if rep.get("by_length_mm"):
        print("  by real path length in the window (mm): " + ", ".join(
            f"{k}: {v['median']:.2f} (n={v['samples']})" for k, v in rep["by_length_mm"].items()))


def _check_rerun(args) -> None:
    if args.rerun:
        if not args.model:
            raise InputError("--rerun", None, "applies with --model (the rollouts of one model)")
        from handplan.viz.target import parse_target

        parse_target(args.rerun)  # fails before the evaluation, not after


def _rerun(args, model, horizons) -> dict:
    """The model's predictions and rollouts against the real paths, to rerun."""
    from handplan.viz import record_evaluation

    summary = record_evaluation(model, args.paths, horizons, args.rerun, name=f"evaluate {Path(args.model).stem}")
    where = f"wrote {summary['file']}" if "file" in summary else f"sent to the viewer ({summary['target']})"
    print(f"handplan evaluate: rerun: {where}: {summary['paths']} paths, {summary['rollouts']} rollouts of "
          f"{summary['rollout_period']} steps", file=sys.stderr)
    return summary
