"""Train a transition model on any data handplan reads.

Data: handplan datasets (.npz), RUM raw episodes (raw_t42_*.obj), RUM
validation paths (testpaths_*.pkl; `--holdout-paths` keeps some out), several
files at once. The model predicts state deltas of the chosen features from
[features, action, the episode's first state]; the file records its kind,
features and normalisation, so `load_model` needs nothing else. Real data
(anything `handplan collect` did not simulate) is trained on trajectories
smoothed over 21 steps, as the evaluation smooths its reference (`--smooth`),
plus their left-right mirror image when the data hold fewer than 20 episodes
(`--mirror`, `--no-mirror`), without the angle, and an nn is an ensemble of
three 2 x 64 nets (`--hidden`, `--ensemble`). For a new object, train on
every other object's real paths of the hand (`--data`) and give whatever
paths of the new object there are with `--own`: the model of the others is
then joined with members of the pooled one (a quarter of the members for one
or two own paths, the pooled model whole from five) when the own paths'
held-out tails say that helps, and kept as it is otherwise; the model file
records the choice and the tail errors behind it (README, "A new object's
few own paths").

kinds: nn (ReLU nets: one 2 x 200 net on simulated data, an ensemble of three
2 x 64 on real data; `--hidden`, `--ensemble M`), gp (local GP on a
diffusion-map manifold, as the reference), local-gp (no manifold), knn.

examples:
  handplan train nn --data data/cyl35.npz --out models/cyl35_nn.npz
  handplan train nn --data ../shared/data/rum/validation/testpaths_cyl35_d_v0.pkl \\
      --holdout-paths 2 --ensemble 5 --out models/cyl35_real_nn.npz
  handplan train gp --data data/cyl35.npz --out models/cyl35_gp.npz --json
  handplan train nn --data V/testpaths_*_d_v0.pkl --variance-scale 2.5 --out models/blue_nn.npz
  handplan train nn --data V/testpaths_*_d_v0.pkl --variance-scale 8529 --variance-exponent -0.5 \
      --out models/blue_nn.npz
  handplan train knn --data data/sqr30.npz --features x,y,angle,load1,load2 --out models/sqr30_knn.npz
  handplan train nn --object-features --object cyl45 --data V/testpaths_cyl30_d_v0.pkl \\
      V/testpaths_cyl35_d_v0.pkl V/testpaths_poly10_d_v0.pkl --out models/cyl45_zero_shot.npz
  handplan train nn --prior sim --object cyl45 --data real_cyl45_two_paths.npz --out models/cyl45_sim_prior.npz
  handplan train nn --data V/testpaths_cyl30_d_v0.pkl V/testpaths_poly6_d_v0.pkl --own my_cyl35_paths.npz \\
      --out models/cyl35_own.npz

--object-features: one model over several objects, each file's rows with their
object's profile descriptor (objects.profile_descriptor); it predicts for
--object (a built-in or YAML profile, default the data's object; stored in
the model file, so evaluation uses it without flags). --prior sim: an nn of
the object's simulated profile (--sim-transitions, collected in the process or
read from --sim-data) adapted to the real data (transfer's align+finetune).
"""

from __future__ import annotations

import json
import math
import sys
import time

from handplan import stopping
from handplan.argtypes import (MAX_ENSEMBLE, MAX_EPOCHS, MAX_HORIZON, MAX_LAYER, MAX_LAYERS, MAX_NEIGHBOURS,
                               MAX_NN_PARAMETERS, MAX_SIM_TRANSITIONS, MAX_SMOOTH, MAX_WORKERS, MIN_SIM_TRANSITIONS,
                               count, number, seed)
from handplan.data.dataset import Dataset, check_one_hand, hand_label, load_any
from handplan.data.paths import paths_from_file
from handplan.data.rum import parse_rum_name
from handplan.dynamics.training import REAL_NN_ENSEMBLE
from handplan.errors import InputError, short_repr
from handplan.outputs import check_output, save_or_keep

# training, the sim prior and the progress bar are imported by the functions that use them: `handplan --help`
# builds every command's parser (see handplan.commands)

NAME = "train"
HELP = "train a transition model (nn, gp, local-gp, knn)"


def add_arguments(p) -> None:
    p.add_argument("kind", choices=("nn", "gp", "local-gp", "knn"), help="model kind")
    p.add_argument("--data", nargs="+", required=True, metavar="FILE", help="training data file(s)")
    p.add_argument("--out", required=True, help="model file to write (any extension)")
    p.add_argument("--features", help="comma-separated state columns (default: x,y,load1,load2 [+angle])")
    add_on_off(p, "context", "append the episode's first state to the input (default: on simulated data "
                             "with >= 30 episodes)", "do not append the episode's first state")
    p.add_argument("--smooth", type=count(0, MAX_SMOOTH), metavar="STEPS",
                   help="moving median/mean window for the training trajectories (default: 21 on real data, "
                        "none on simulated data; 0 = none; at most 1000)")
    add_on_off(p, "mirror", "add the data's left-right mirror image (default: on real data of fewer than "
                            "20 episodes, without the angle)", "do not add the mirror image")
    p.add_argument("--multistep", type=count(0, MAX_HORIZON), metavar="H",
                   help="nn: fine-tune on H-step rollouts of the training paths after the one-step fit "
                        "(default 0: none; measured in the README)")
    p.add_argument("--holdout-paths", metavar="I,J", help="validation-path indices to keep out of training")
    p.add_argument("--own", nargs="+", metavar="FILE",
                   help="a new object's own recorded paths, with --data the other objects': nn: the model of --data "
                        "alone joined with members of the one pooled with --own (a quarter of the members for 1-2 "
                        "own paths, the pooled model whole from 5), kept only when, held out on the own paths' last "
                        "30 %%, it rolls out at least 3 %% better than the model of --data alone, which is kept "
                        "otherwise (so they do not make it worse; README)")
    p.add_argument("--seed", type=seed, default=0, metavar="N",
                   help="seed of the initialisation, the batches and the validation split (default 0)")
    p.add_argument("--epochs", type=count(1, MAX_EPOCHS), metavar="N", help=f"nn: maximum epochs (at most {MAX_EPOCHS:,})")
    p.add_argument("--ensemble", type=count(1, MAX_ENSEMBLE), metavar="M",
                   help=f"nn: ensemble members (uncertainty from their spread; at most {MAX_ENSEMBLE})")
    p.add_argument("--hidden", metavar="N,N", help=f"nn: hidden layer sizes, e.g. 200,200 (each at most {MAX_LAYER}; "
                                                 f"at most {MAX_NN_PARAMETERS:,} weights over the ensemble)")
    p.add_argument("--k1", type=count(1, MAX_NEIGHBOURS), metavar="K", help="gp: nearest neighbours for the manifold (default 1000)")
    p.add_argument("--k2", type=count(1, MAX_NEIGHBOURS), metavar="K", help="gp/local-gp: GP neighbourhood size (default 100)")
    p.add_argument("--object-features", nargs="?", const="default", metavar="NAMES",
                   help="also give the model each training file's object, described by its profile "
                        "(default its size, sqrt_area; NAMES: entries of objects.PROFILE_DESCRIPTOR), "
                        "so one model learns several objects and predicts for a new one (--object)")
    p.add_argument("--object", metavar="OBJ",
                   help="the object the model is for (a built-in name or an object YAML): with "
                        "--object-features the profile it predicts for (default the data's object); with "
                        "--prior sim the profile simulated")
    p.add_argument("--prior", choices=("sim",),
                   help="nn: pretrain on sim data of the object's profile, then adapt to --data (the real paths)")
    p.add_argument("--prior-method", choices=("align", "align+finetune", "finetune"),
                   help="--prior sim: how the sim model is adapted to the real data (default align+finetune)")
    p.add_argument("--sim-transitions", type=count(MIN_SIM_TRANSITIONS, MAX_SIM_TRANSITIONS), metavar="N",
                   help=f"--prior sim: sim transitions to collect (default 30000, ~11 s per worker; "
                        f"{MIN_SIM_TRANSITIONS} to {MAX_SIM_TRANSITIONS:,})")
    p.add_argument("--sim-data", metavar="FILE",
                   help="--prior sim: read the sim data from FILE if it exists, else collect it into FILE")
    p.add_argument("--workers", type=count(1, MAX_WORKERS), default=1, metavar="K",
                   help="--prior sim: collection worker processes")
    p.add_argument("--variance-scale", type=number(above=0.0, what="a variance scale"), metavar="S",
                   help="store S as the model's calibration: its rollout covariances are multiplied by S "
                        "(fit it with evaluate --cv leave-one-object-out --uncertainty)")
    p.add_argument("--variance-exponent", type=number(-4.0, 4.0, what="a variance exponent"), metavar="B",
                   help="with --variance-scale: the covariance of step t of a rollout is multiplied by S * t^B "
                        "instead (default 0: S at every step)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def add_on_off(p, name: str, on_help: str, off_help: str) -> None:
    """--NAME / --no-NAME, mutually exclusive; neither given leaves args.NAME None (the automatic choice)."""
    group = p.add_mutually_exclusive_group()
    group.add_argument(f"--{name}", dest=name, action="store_const", const=True, default=None, help=on_help)
    group.add_argument(f"--no-{name}", dest=name, action="store_const", const=False, help=off_help)


def parse_index_list(text: str | None, flag: str) -> list[int] | None:
    if not text:
        return None
    try:
        values = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise InputError(flag, None, f"expected comma-separated integers, got {text!r}") from None
    if any(v < 0 for v in values):
        raise InputError(flag, None, "indices must be non-negative")
    return values


def model_options(args) -> dict:
    opts = {}
    if args.kind == "nn":
        if args.hidden:
            try:
                opts["hidden"] = tuple(int(t) for t in args.hidden.split(","))
            except ValueError:
                raise InputError("--hidden", None, f"expected sizes like 200,200, got {short_repr(args.hidden)}") from None
            hidden = opts["hidden"]
            if min(hidden, default=0) < 1 or max(hidden) > MAX_LAYER or len(hidden) > MAX_LAYERS:
                raise InputError("--hidden", None, f"expected 1 to {MAX_LAYERS} layer sizes from 1 to {MAX_LAYER} "
                                                   f"like 200,200, got {short_repr(args.hidden)}")
            # the inputs and outputs are a few dozen columns: the weights between hidden layers dominate
            weights = (args.ensemble or REAL_NN_ENSEMBLE) * (sum(a * b for a, b in zip(hidden, hidden[1:]))
                                                            + 64 * (hidden[0] + hidden[-1]))
            if weights > MAX_NN_PARAMETERS:
                raise InputError("--hidden", None, f"{short_repr(args.hidden)} x {args.ensemble or REAL_NN_ENSEMBLE} "
                                                   f"members is about {weights:,} weights, more than the "
                                                   f"{MAX_NN_PARAMETERS:,} this machine trains")
        opts.update(epochs=args.epochs, ensemble=args.ensemble)
    elif args.kind == "gp":
        opts.update(k1=args.k1, k2=args.k2)
    elif args.kind == "local-gp":
        opts.update(k2=args.k2)
    return opts


def load_training_data(files, holdout=None):
    """One Dataset from several files; `holdout` indices are removed from validation files."""
    from handplan.dynamics.training import dataset_from_paths

    parts = []
    for f in files:
        parsed = parse_rum_name(f)
        if holdout and parsed is not None and parsed.kind == "testpaths":
            paths = paths_from_file(f)
            bad = [i for i in holdout if i >= len(paths)]
            if bad:
                raise InputError("--holdout-paths", None, f"{f} has {len(paths)} paths; no path {bad[0]}")
            keep = [p for i, p in enumerate(paths) if i not in holdout]
            parts.append(dataset_from_paths(keep, {"object": parsed.object if parsed.hand == "blue"
                                                   else f"{parsed.object}_{parsed.hand}"}))
        else:
            parts.append(load_any(f))
    check_one_hand(list(zip(map(str, files), parts)))
    return parts[0] if len(parts) == 1 else Dataset.concatenate(parts)


def object_feature_option(text):
    """The `--object-features` value as `train_model` takes it (True: the default entries)."""
    if text is None:
        return None
    if text == "default":
        return True
    return [t.strip() for t in text.split(",") if t.strip()]


def _check_prior_options(args) -> None:
    if args.prior is None:
        for flag, v in (("--prior-method", args.prior_method), ("--sim-transitions", args.sim_transitions),
                        ("--sim-data", args.sim_data)):
            if v is not None:
                raise InputError(flag, None, "applies with --prior sim")
        if args.object and not args.object_features:
            raise InputError("--object", None, "applies with --object-features or --prior sim")
        return
    if args.kind != "nn":
        raise InputError("--prior", None, f"a sim prior is for nn models, not {args.kind}")
    if args.object_features:
        raise InputError("--prior", None, "a sim prior is of one object: not with --object-features")


def _train_with_prior(args, data, bar):
    """--prior sim: the sim model of the object, adapted to the real data."""
    from handplan.dynamics.priors import DEFAULT_PRIOR_METHOD, SIM_PRIOR_TRANSITIONS, sim_prior_model

    obj = args.object or data.metadata.get("object")
    if not obj:
        raise InputError("--object", None, "the data names no single object: say which profile to simulate")
    opts = {k: v for k, v in model_options(args).items() if v is not None}
    return sim_prior_model(obj, data, transitions=args.sim_transitions or SIM_PRIOR_TRANSITIONS,
                           method=args.prior_method or DEFAULT_PRIOR_METHOD, sim_out=args.sim_data,
                           seed=args.seed, workers=args.workers, progress=bar.stage(f"train {args.kind}", "epoch"),
                           sim_progress=bar.stage("sim prior: collect", "transition"), **opts)


def _check_own_options(args) -> None:
    for flag, v in (("--prior", args.prior), ("--object-features", args.object_features),
                    ("--holdout-paths", args.holdout_paths)):
        if v:
            raise InputError("--own", None, f"does not combine with {flag}")


def _train_with_own(args, features, bar):
    """--own: the model of --data alone, or it combined with the one pooled with --own (`own_paths_model`)."""
    from handplan.bench.own_paths import own_paths_model
    from handplan.dynamics.training import dataset_from_paths

    others = [p for f in args.data for p in paths_from_file(f)]
    own = [p for f in args.own for p in paths_from_file(f)]
    model, choice = own_paths_model(args.kind, others, own, {"object": None}, seed=args.seed, features=features,
                                    context=args.context, smooth=args.smooth, mirror=args.mirror,
                                    progress=bar.update_to, source=", ".join(args.data), multistep=args.multistep,
                                    **model_options(args))
    model.info = dict(model.info, own_paths=choice.to_dict())
    candidate = (f"the pooled model's {choice.members[1]} members with the zero-shot model's {choice.members[0]}"
                 if choice.members and choice.members[0] else "the pooled model")
    print(f"handplan train: --own: {choice.chosen} kept (median RMSE on the own paths' held-out tails: zero-shot "
          f"{choice.zero_shot_mm:.2f} mm, {candidate} {choice.pooled_mm:.2f} mm; kept if at least "
          f"{100 * choice.margin:.0f} % lower)", file=sys.stderr)
    trained = others + own if choice.chosen != "zero-shot" else others
    return model, dataset_from_paths(trained, {"object": None})


def run(args) -> int:
    from handplan.progress import progress_bar

    from handplan.dynamics.training import record_training_data, train_model
    from handplan.dynamics.uncertainty import Capability, VarianceCalibration, require

    out = check_output(args.out)  # before the training, not after it
    _check_prior_options(args)
    model_options(args)  # bad sizes are refused before the data is read
    if args.variance_scale is not None and not (math.isfinite(args.variance_scale) and args.variance_scale > 0):
        raise InputError("--variance-scale", None, f"expected a positive number, got {args.variance_scale!r}")
    if args.variance_scale is not None and (args.kind == "knn" or args.ensemble == 1 or args.prior):
        raise InputError("--variance-scale", None, "scales a rollout uncertainty: an nn ensemble (--ensemble >= 2, "
                                                   "no --prior) or a GP kind has one")
    if args.variance_exponent is not None and args.variance_scale is None:
        raise InputError("--variance-exponent", None, "goes with --variance-scale S (the covariance of step t "
                                                      "times S * t^B)")
    holdout = parse_index_list(args.holdout_paths, "--holdout-paths")
    data = load_training_data(args.data, holdout)
    features = [f.strip() for f in args.features.split(",")] if args.features else None
    if features:
        unknown = [f for f in features if f not in data.layout.columns]
        if unknown:
            raise InputError("--features", None, f"unknown column {unknown[0]!r}; expected names like x,y,angle,load1,load2"
                                                 + ("" if data.layout.fingers == 2 else
                                                    f" (a hand of {data.layout.fingers} fingers: up to "
                                                    f"load{data.layout.fingers})"))
    if data.layout.fingers != 2:
        for flag, value in (("--prior", args.prior), ("--own", args.own)):
            if value:
                raise InputError(flag, None, f"{hand_label(data.metadata)}: {flag} works with the two-finger T42 "
                                             "so far")
    t0 = time.perf_counter()
    if args.own:
        _check_own_options(args)
    # a stop signal ends an nn's training after the epoch under way; the model so far is saved
    with progress_bar(desc=f"train {args.kind}", unit="epoch") as bar, stopping.polled():
        if args.own:
            model, data = _train_with_own(args, features, bar)
        elif args.prior == "sim":
            model = _train_with_prior(args, data, bar)
        else:
            model = train_model(args.kind, data, features, context=args.context, smooth=args.smooth,
                                mirror=args.mirror, seed=args.seed, progress=bar.update_to,
                                source=", ".join(args.data), multistep=args.multistep,
                                object_features=object_feature_option(args.object_features),
                                should_stop=stopping.stop_requested, **model_options(args))
            if args.object:
                model = model.with_object(args.object)
        if model.info.get("stopped"):
            bar.finish(f"stopped at epoch {model.info['epochs_run']}")
        elif model.info.get("stopped_early"):
            bar.finish(f"early stop at epoch {model.info['epochs_run']}: the validation loss stopped improving")
        elif bar.total:
            bar.finish()
    seconds = time.perf_counter() - t0
    own_used = model.info.get("own_paths", {}).get("chosen") in ("pooled", "combined")
    record_training_data(model, list(args.data) + (list(args.own) if own_used else []), data)
    if args.variance_scale is not None:
        require(model, Capability.ROLLOUT_UNCERTAINTY, "--variance-scale needs an nn ensemble (--ensemble 3) or a GP")
        model.info.update(VarianceCalibration(args.variance_scale, args.variance_exponent or 0.0).info())
    with stopping.protected():
        save_or_keep(out, model.save)
    if stopping.stop_requested():
        epochs = (f"after {model.info['epochs_run']} of its {model.regressor.epochs} epochs (the best validation "
                  "epoch's weights)" if model.info.get("stopped") else "its training had finished")
        raise stopping.StopRequested(stopping.last_signal(), kept=f"wrote {args.out}: {epochs}")
    summary = {"out": args.out, "kind": args.kind, "features": model.features, "context": model.context,
               "transitions": model.info["transitions"], "dropped_nan": model.info.get("dropped_nan"),
               "smooth_window": model.info["smooth_window"], "mirror_centre_mm": model.info["mirror_centre_mm"],
               "seconds": round(seconds, 2)}
    if getattr(model, "object_features", None):
        summary.update(object=model.info.get("object"), object_features=model.object_features,
                       objects=model.info.get("objects"))
    if "prior" in model.info:
        summary["prior"] = model.info["prior"]
    if "multistep" in model.info:
        summary["multistep"] = model.info["multistep"]
    if "own_paths" in model.info:
        summary["own_paths"] = model.info["own_paths"]
    if args.json:
        json.dump(summary, sys.stdout)
        print()
    else:
        dropped = "" if summary["dropped_nan"] is None else f" ({summary['dropped_nan']} with NaN dropped)"
        print(f"wrote {args.out}: {args.kind} on {summary['transitions']} transitions{dropped}, "
              f"features {','.join(model.features)}"
              f"{' + context' if model.context else ''}, {seconds:.1f} s")
    return 0
