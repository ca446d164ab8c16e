"""Fit the sim hand's parameters to real paths (sim-to-real calibration).

The sim is set to real states along the paths and replays the recorded
actions; a gradient-free search (CMA-ES, or bounded Nelder-Mead for up to
4 parameters; --method) moves joint stiffness and damping, the tendon
distribution R and gain Q, the unit angle, pad friction, link lengths and
width, the palm's place, the load scale, the tendons' friction in their
guides (the lag after each reversal), the springs' rest angle, the gravity
in the hand's plane (its tilt), and the differences between the two fingers
(spools, tendons, springs, pads) until the sim follows the real object and
loads. Each rollout starts with the actuators moving as the action before
its start moved them (that decides which edge of its friction band a tendon
sits at). Rollouts run in a process pool or Ray cluster (--executor,
--workers). One path is held out (the last, or --holdout-paths) and the
sim-vs-real rollout RMSE there is reported before and after, with the number
of held-out windows in which the sim failed (dropped the object where the
real hand held it, ...): those count with the positions the sim reached. A
mirrored recording (the red hand's: action (-1, 1) moves the object towards
-x) is mirrored into the sim's frame first (--frame).

A real state does not fit the sim's geometry exactly: each rollout starts
from the sim state rebuilt from the real row and settled (the fingers closed
on the object at its observed pose under the observed loads, then released),
and the sim's motion from there is added to the real start (`SimModel`).

The hand file works wherever a preset does (--hand FILE.yaml of collect,
plan, track, compare). This is not `handplan hand calibrate`, which
calibrates the servos of a real hand.

parameters (--params, default all): stiffness_proximal, stiffness_distal,
damping, distribution, tendon_gain, unit_angle, friction, proximal_length,
distal_length, link_width, base_separation, palm_x, palm_y, load_scale,
tendon_friction, rest_proximal, gravity, spool_ratio, tendon_gain_ratio, stiffness_ratio,
friction_ratio (the ratios: actuator 1's finger over actuator 2's).

A bare RUM file name (testpaths_cyl35_d_v0.pkl) is looked up in
$HANDPLAN_RUM_DIR, then ../shared/data/rum/validation.

examples:
  handplan calibrate --paths ../shared/data/rum/validation/testpaths_cyl35_d_v0.pkl --out hands/blue_cal.yaml
  handplan calibrate --paths testpaths_cyl35_red_d_v0.pkl --hand red --budget 300 --out hands/red_cal.yaml --json
  handplan calibrate --paths testpaths_cyl35_d_v0.pkl --params unit_angle,tendon_gain,load_scale \\
      --holdout-paths 4,5 --budget 60 --windows 100 --out hands/quick.yaml
  handplan collect --object cyl35 --hand hands/red_cal.yaml --transitions 20000 --out data/cyl35_redcal.npz
"""

from __future__ import annotations

import json
import sys

from handplan import stopping
from handplan.argtypes import MAX_BUDGET, MAX_POPSIZE, MAX_STARTS, count, number, seed
from handplan.commands.train import parse_index_list
from handplan.sim.hand_params import two_finger_hand
from handplan.errors import InputError
from handplan.commands._flags import add_executor_arguments
from handplan.jsonable import finite
from handplan.outputs import check_output, save_or_keep

# handplan.calibration (the sim-vs-real objective: scipy, about 0.4 s) is imported by `run`, not at the top:
# `handplan --help` builds every command's parser and pays for what command modules import at the top

NAME = "calibrate"
HELP = "fit the sim hand's parameters to real paths (sim-to-real)"


def add_arguments(p) -> None:
    p.add_argument("--paths", nargs="+", required=True, metavar="FILE",
                   help="real paths: RUM testpaths_*.pkl (or any dataset file; episodes as paths), one object")
    p.add_argument("--hand", default="blue", help="starting hand: preset (blue, red) or YAML file (default blue)")
    p.add_argument("--out", required=True, metavar="HAND.yaml", help="calibrated hand file to write")
    p.add_argument("--params", default="all", help="comma-separated parameters to fit (default all)")
    p.add_argument("--budget", type=count(1, MAX_BUDGET), default=200, metavar="N",
                   help=f"cost evaluations (default 200; at most {MAX_BUDGET:,})")
    p.add_argument("--method", default="auto", choices=("auto", "cmaes", "nelder-mead"),
                   help="search: cmaes (a generation's candidates share the pool), nelder-mead, or auto "
                        "(default: nelder-mead for up to 4 parameters, cmaes above)")
    p.add_argument("--sigma", type=number(above=0), default=0.15, metavar="S",
                   help="initial search step, as a fraction of each parameter's range (default 0.15)")
    p.add_argument("--popsize", type=count(2, MAX_POPSIZE), metavar="N",
                   help=f"CMA-ES candidates per generation (default 4 + 3 ln d; 2 to {MAX_POPSIZE})")
    p.add_argument("--balance", action="store_true",
                   help="weigh each window length by the starting hand's cost on it, so that a relative gain on "
                        "the short windows counts as much as on the long ones")
    p.add_argument("--windows", default="100,400", metavar="H,H",
                   help="rollout window lengths fitted on (default 100,400: the response, and the drift)")
    p.add_argument("--stride", type=count(1, 100_000), default=100, metavar="S",
                   help="steps between window starts, at least the window's length (default 100)")
    p.add_argument("--load-weight", type=number(lo=0), default=0.02, metavar="W",
                   help="mm of position error one load unit weighs (default 0.02)")
    p.add_argument("--holdout-paths", metavar="I,J",
                   help="paths kept out of the fit for validation (default: the last)")
    p.add_argument("--horizons", default="100,400", help="horizons of the held-out RMSE (default 100,400)")
    p.add_argument("--starts", type=count(1, MAX_STARTS), default=20, metavar="N",
                   help=f"held-out start points per path and horizon (default 20; at most {MAX_STARTS:,})")
    p.add_argument("--frame", default="auto", choices=("auto", "mirror", "none"),
                   help="mirror the paths into the sim's frame: auto (when action (-1,1) moves -x), mirror, none")
    add_executor_arguments(p, default_workers=2)  # rollouts: --executor local|ray[=ADDRESS], --workers K
    p.add_argument("--name", help="name of the calibrated hand (default: START-calibrated)")
    p.add_argument("--seed", type=seed, default=0, metavar="N", help="seed of the search (default 0)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def run(args) -> int:
    from handplan.progress import progress_bar

    from handplan.calibration.fit import (calibrate, calibrated_object, read_paths, save_calibrated_hand, split_paths,
                                          to_sim_frame)

    if args.workers < 1:
        raise InputError("--workers", None, f"expected a positive count, got {args.workers}")
    check_output(args.out)  # before the search, not after
    if args.starts < 1:
        raise InputError("--starts", None, "expected a positive count")
    if args.load_weight < 0:
        raise InputError("--load-weight", None, "expected a non-negative weight")
    windows = parse_index_list(args.windows, "--windows") or []
    if not windows or min(windows) < 1:
        raise InputError("--windows", None, "expected positive step counts, e.g. 100,400")
    horizons = parse_index_list(args.horizons, "--horizons") or []
    if not horizons or min(horizons) < 1:
        raise InputError("--horizons", None, "expected positive step counts, e.g. 100,400")
    two_finger_hand(args.hand, "--hand", "calibration")
    data = read_paths(args.paths)
    if data.layout.fingers != 2:
        raise InputError(str(args.paths[0]) if isinstance(args.paths, list) else str(args.paths), "layout",
                         f"paths of a hand of {data.layout.fingers} fingers: calibration works with the two-finger "
                         "T42 so far")
    obj = data.metadata["object"]
    fitted_on = calibrated_object(args.hand)
    if fitted_on and fitted_on != obj:
        raise InputError("--hand", "object", f"{args.hand} was calibrated on {fitted_on} paths, these are {obj}: "
                                             "start from a preset, or give paths of the same object")
    data, mirrored = to_sim_frame(data, args.frame)
    train, held = split_paths(data, parse_index_list(args.holdout_paths, "--holdout-paths"))
    with progress_bar(total=args.budget, desc="calibrate", unit="eval") as bar:
        result = calibrate(train, obj, args.hand, args.params, holdout=held, budget=args.budget,
                           horizon=windows, stride=args.stride, load_weight=args.load_weight,
                           eval_horizons=horizons, starts_per_path=args.starts, workers=args.workers,
                           executor=args.executor, method=args.method, sigma=args.sigma, popsize=args.popsize,
                           balance=args.balance,
                           name=args.name, seed=args.seed, progress=bar.update_to)
    result.mirrored = mirrored
    save_or_keep(args.out, lambda path: save_calibrated_hand(result, path, args.paths))
    if result.stopped:
        raise stopping.StopRequested(stopping.last_signal(), kept=f"wrote {args.out}: the best hand of the "
                                                                 f"{result.evaluations} evaluations of {args.budget} "
                                                                 "made before the stop")
    summary = dict(result.summary(), out=args.out, training_paths=len(train), holdout_paths=len(held))
    if args.json:
        json.dump(finite(summary), sys.stdout)
        print()
        return 0
    print(f"wrote {args.out}: {result.hand.name}, {result.evaluations} evaluations on {len(train)} paths"
          f"{' (mirrored into the sim frame)' if mirrored else ''}")
    tb, ta = result.train["before"], result.train["after"]
    print(f"  training windows: position RMSE {tb['position_rmse_mm']:.2f} -> {ta['position_rmse_mm']:.2f} mm, "
          f"load RMSE {tb['load_rmse']:.1f} -> {ta['load_rmse']:.1f}")
    fails, held = result.holdout_failures, result.holdout_held
    for h, after in result.holdout.get("after", {}).items():
        before = result.holdout["before"][h]
        (fb, n), (fa, _) = fails["before"][h], fails["after"][h]
        print(f"  held-out H={h}: {before:.2f} -> {after:.2f} mm  ({before / max(after, 1e-9):.2f}x); "
              f"the sim failed (dropped the object...) in {fb} -> {fa} of {n} windows; in the "
              f"{held[h]['windows']} neither failed in: {held[h]['before']:.2f} -> {held[h]['after']:.2f} mm")
    if not result.holdout.get("after"):
        print("  no held-out path long enough for the horizons: nothing validated")
    print("  " + ", ".join(f"{k} {a:.4g} -> {b:.4g}" for k, (a, b) in result.readings.items()))
    return 0
