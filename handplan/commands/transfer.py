"""Adapt a learned model of one hand to another from a few new transitions.

The new hand's data is first put into the base model's frame (a mirrored
camera frame, as the red hand's, is found and undone: --frame; auto keeps
the frame in which the base model predicts the new transitions better, one
step at a time over all of them, and the output says which), then the
model is adapted by one of these methods:

  align           per-feature affine map of the state and gain on its change, fitted on short rollouts
                  (the default)
  finetune        the base network trained further on the new data
  residual        a small network (--residual nn) or local GP (--residual local-gp) on the base's errors
  align+finetune  the alignment, then fine-tuning in the aligned frame (best with ~1,000 real transitions)
  align+residual  the alignment, then a residual

The adapted model saves and loads like any model (evaluate, plan, track).
`--curve` measures instead: on each held-out path of --paths, RMSE against
N new transitions (--budgets; from --data, which must not hold the held-out
paths, or the other paths), next to a model trained from scratch on the
same N and to a new-hand model trained leave-one-path-out on all the other
paths; by the reference's horizon buckets (--buckets, horizons drawn across
each) and horizons, with the frame each fold used and the folds skipped.

examples:
  handplan transfer --base models/cyl35_blue.npz --data testpaths_cyl35_red_d_v0.pkl --budget 1000 \\
      --method align+finetune --out models/cyl35_red_xfer.npz
  handplan transfer --base models/sim_blue.npz --data data/red_300.npz --method align --out models/sim_red.npz --json
  handplan transfer --base models/cyl35_blue.npz --curve --paths testpaths_cyl35_red_d_v0.pkl \\
      --methods align,finetune,residual,align+finetune
  handplan transfer --base models/sim_blue.npz --curve --paths data/red_val.npz --data data/red_3000.npz \\
      --budgets 0,100,300,1000 --horizons 50,100 --json
"""

from __future__ import annotations

import json
import sys

from handplan.argtypes import MAX_SMOOTH, MAX_STARTS, MAX_TRANSITIONS, count, seed
from handplan.bench.anchors import bucket_label, parse_buckets
from handplan.commands.train import load_training_data, parse_index_list
from handplan.data.dataset import load_any
from handplan.data.paths import starts_trained_on
from handplan.dynamics.loading import load_model
from handplan.dynamics.transfer import DEFAULT_METHOD, METHODS, transfer
from handplan.errors import InputError
from handplan.jsonable import finite
from handplan.outputs import check_output, save_or_keep

# handplan.bench.transfer (the transfer curve: scipy, about 0.25 s) is imported by `run_curve`: `handplan --help`
# builds every command's parser and pays for what command modules import at the top

NAME = "transfer"
HELP = "adapt a model to another hand from a few new transitions (or measure the transfer curve)"


def add_arguments(p) -> None:
    p.add_argument("--base", required=True, metavar="MODEL", help="the model of the first hand (nn, gp, ...)")
    p.add_argument("--data", nargs="+", metavar="FILE", help="the new hand's transitions (any data file)")
    p.add_argument("--out", metavar="MODEL", help="the adapted model to write")
    p.add_argument("--method", default=DEFAULT_METHOD, choices=METHODS, help=f"default {DEFAULT_METHOD}")
    p.add_argument("--budget", type=count(1, MAX_TRANSITIONS), metavar="N", help="use the first N new transitions (default all)")
    p.add_argument("--frame", default="auto", choices=("auto", "mirror", "none"),
                   help="new hand's frame vs the base's: auto (the one the base predicts better), mirror, none")
    p.add_argument("--residual", default="nn", choices=("nn", "local-gp"), help="residual model kind (default nn)")
    p.add_argument("--smooth", type=count(0, MAX_SMOOTH), metavar="STEPS",
                   help="moving median/mean window for the new trajectories (default: 21 on real data, none on sim)")
    p.add_argument("--curve", action="store_true", help="measure the transfer curve on --paths instead")
    p.add_argument("--paths", metavar="FILE",
                   help="--curve: the new hand's validation paths (episodes of any data file)")
    p.add_argument("--methods", help="--curve: comma-separated methods (default: the default method)")
    p.add_argument("--budgets", default="0,100,300,1000,3000", help="--curve: numbers of new transitions")
    p.add_argument("--horizons", default="100", help="--curve: horizons in steps (default 100)")
    p.add_argument("--buckets", default="100-199,200-399",
                   help="--curve: horizon buckets LO-HI,... (default the reference's 100-199,200-399; 'none')")
    p.add_argument("--starts", type=count(1, MAX_STARTS), default=50, metavar="N",
                   help=f"--curve: start points per path and horizon (default 50; at most {MAX_STARTS:,})")
    p.add_argument("--no-scratch", action="store_true", help="--curve: no model from scratch on the same data")
    p.add_argument("--seed", type=seed, default=0, metavar="N", help="seed of the fit and the start draw (default 0)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def run(args) -> int:
    if args.curve:
        if not args.paths:
            raise InputError("--paths", None, "--curve needs the new hand's validation paths (--paths FILE)")
        return _curve(args)
    if not args.data or not args.out:
        raise InputError("transfer", None, "give --data (the new hand's transitions) and --out, or --curve")
    if args.budget is not None and args.budget < 1:
        raise InputError("--budget", None, f"expected a positive count, got {args.budget}")
    check_output(args.out)  # before the work, not after
    return _transfer(args)


def _transfer(args) -> int:
    from handplan.progress import progress_bar

    from handplan.dynamics.training import record_training_data

    import time

    base = load_model(args.base)
    data = load_training_data(args.data)
    two_fingers_only(((args.base, base.layout), (args.data[0], data.layout)))
    t0 = time.perf_counter()
    with progress_bar(desc=f"transfer {args.method}", unit="epoch") as bar:
        model = transfer(base, data, args.method, budget=args.budget, frame=args.frame, residual_kind=args.residual,
                         smooth=args.smooth, seed=args.seed, progress=bar.update_to, source=", ".join(args.data))
    seconds = time.perf_counter() - t0
    record_training_data(model, args.data, data, base=base)
    save_or_keep(args.out, model.save)
    frame = model.info["frame"]
    summary = {"out": args.out, "method": args.method, "base": args.base, "features": model.features,
               "transitions": model.info["transitions"], "mirrored": frame["mirror"],
               "frame": "mirror" if frame["mirror"] else "none", "frame_by": model.info.get("frame_by"),
               "frame_scores": model.info.get("frame_scores"),
               "scale": model.info["scale"], "offset": model.info["offset"], "gain": model.info["gain"],
               "seconds": round(seconds, 2)}
    if args.json:
        json.dump(finite(summary), sys.stdout)
        print()
    else:
        print(f"wrote {args.out}: {args.method} of {args.base} on {summary['transitions']} new transitions, "
              f"frame {'mirrored' if frame['mirror'] else 'as is'} (by {model.info.get('frame_by')}"
              + (", one-step error " + ", ".join(f"{k} {v:.3f}" for k, v in model.info["frame_scores"].items())
                 if model.info.get("frame_scores") else "") + f"), {seconds:.1f} s")
    return 0


def _curve(args) -> int:
    return run_curve(args.base, args.paths, args.budgets, args.horizons, args.methods, args.data,
                     scratch=not args.no_scratch, starts=args.starts, seed=args.seed, frame=args.frame,
                     residual=args.residual, as_json=args.json, buckets=args.buckets)


def two_fingers_only(sources) -> None:
    """Refuse, in one line, a model or data (source, layout) of a hand of other than two fingers."""
    for source, layout in sources:
        if layout.fingers != 2:
            raise InputError(str(source), "layout", f"a hand of {layout.fingers} fingers: transfer works with the "
                                                    "two-finger T42 so far")


def run_curve(base_file, paths_file, budgets: str, horizons: str, methods: str | None, data=None, *,
              scratch: bool = True, starts: int = 50, seed: int = 0, frame: str = "auto", residual: str = "nn",
              as_json: bool = False, buckets: str = "100-199,200-399", train_options: dict | None = None) -> int:
    """Measure and print the transfer curve (`handplan transfer --curve`, `handplan evaluate --transfer-from`);
    `train_options` go to the scratch and reference models (`transfer_curve`)."""
    from handplan.progress import progress_bar

    from handplan.bench.transfer import transfer_curve

    base = load_model(base_file)
    budget_list = parse_index_list(budgets, "--budgets") or []
    horizon_list = parse_index_list(horizons, "--horizons") or []
    if not budget_list:
        raise InputError("--budgets", None, "expected numbers of new transitions, e.g. 0,100,300")
    if not horizon_list or min(horizon_list) < 1:
        raise InputError("--horizons", None, "expected positive step counts, e.g. 50,100")
    bucket_list = parse_buckets(buckets)
    method_list = [m.strip() for m in methods.split(",") if m.strip()] if methods else [DEFAULT_METHOD]
    paths = load_any(paths_file)
    two_fingers_only(((base_file, base.layout), (paths_file, paths.layout)))
    seen = starts_trained_on(getattr(base, "info", {}), (ep.states[0] for ep in paths.episodes()))
    if seen:
        raise InputError(paths_file, None, f"{base_file} was trained on {len(seen)} of these paths "
                                           f"({', '.join(map(str, seen[:10]))}): the curve scores held-out paths")
    adapt = load_training_data(data) if data else None
    with progress_bar(desc="transfer curve", unit="fit") as bar:
        curve = transfer_curve(base, paths, budget_list, method_list, adapt_data=adapt, horizons=horizon_list,
                               buckets=bucket_list, data_source=", ".join(data or []), scratch=scratch, starts_per_path=starts, seed=seed, frame=frame,
                               residual_kind=residual, train_options=train_options, progress=bar.update_to)
    summary = dict(curve.summary(), base=str(base_file), paths=str(paths_file), data=data)
    if as_json:
        json.dump(finite(summary), sys.stdout)
        print()
        return 0
    source = "the first N of " + ", ".join(data) if data else "the first N of the other paths"
    print(f"transfer curve of {base_file} on {paths_file}: median position RMSE (mm) on each held-out path, "
          f"new transitions from {source}")
    for b in bucket_list:
        print(f"\nhorizons drawn in {bucket_label(b)} steps")
        print(curve.table(bucket_label(b)))
    for h in horizon_list:
        print(f"\nH = {h}")
        print(curve.table(h))
    for line in curve.notes():
        print(f"  {line}")
    return 0
