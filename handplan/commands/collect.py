"""Collect transitions autonomously on the simulated hand, or on the real one (--real).

Episodes grasp the object, act until it drops (or a step cap), regrasp and
repeat. The dataset is written atomically to --out; an interrupted run keeps
its finished chunks beside it and `--resume` continues it.

examples:
  handplan collect --object cyl35 --transitions 20000 --out data/cyl35.npz
  handplan collect --object sqr30 --hand red --strategy shoot --workers 2 \\
      --transitions 300000 --out data/sqr30_red.npz
  handplan collect --object cyl35 --transitions 300000 --out data/cyl35.npz --resume
  handplan collect --object my_peg.yaml --actions continuous --transitions 5000 --out data/peg.npz --json
  handplan collect --object cyl35 --validation-paths 10 --out data/cyl35_val.npz
  handplan collect --object cyl35 --replay ../shared/data/rum/validation/testpaths_cyl35_d_v0.pkl \\
      --out data/cyl35_replayed.npz
  handplan collect --object cyl35 --transitions 20000 --out data/cyl35.npz --rerun cyl35_collect.rrd
  handplan collect --object cyl35,sqr30,tri50 --hand blue,red --transitions 300000 --workers 2 \\
      --out 'data/{object}_{hand}.npz'
  handplan collect --object cyl35 --transitions 300000 --executor ray=auto --out data/cyl35.npz
  handplan collect --object cyl35 --hand model_o --strategy shoot --transitions 20000 --out data/cyl35_model_o.npz

Several objects and hands (comma-separated, or repeated after the flag)
collect one dataset per pair in one call, their episodes spread over the
same workers; --out then names them with {object} and {hand}. A pair's
dataset is the one a call for that pair alone would write.

A hand of d fingers (--hand model_o: d = 3) acts in R^d: discrete actions
are every actuator in {-1, 0, +1} but all at rest (the T42 keeps the RUM's
eight), continuous ones uniform in [-1.5, 1.5]^d; its states carry d loads
and d actuator angles (`handplan.layout.hand_layout`), and the dataset's
metadata names the hand and its layout.

--executor picks where episodes run: a local process pool of --workers
processes (the default), a new local Ray instance (`ray`), or a Ray cluster
(`ray=auto` on a node of it, `ray=HOST:PORT`); the same --seed gives the
same data on any of them. Ray is an extra: pip install "handplan[ray]".

Validation paths (`--validation-paths K` fixed action sequences, or `--replay`
the action sequences of a RUM validation file) are replayed from fresh grasps,
one episode per sequence, as the reference made its test paths. An --out
ending in .pkl writes them as a RUM validation file (testpaths_*.pkl).

On the real hand (--real, the servos on --port, the markers through --camera):
the same strategies at the hand's 10 Hz, unattended. Each episode grasps,
acts until the end is seen (object marker lost or out of the grasp region,
loads collapsed, an actuator limit, an overload, the servos too hot, a fault),
releases, waits for the object to be put back (--reset) and grasps again.
The hand's limits of `track --real` hold throughout and torque is off on every
exit. Steps whose observation was late, missing or lost a marker are flagged
in the dataset (step_flags), never filled in; every step keeps its time stamp.
Hot servos: the hand lets go, cools, and the run goes on by itself. A reset
that fails, or a hand that stops answering, pauses the run: exit 3, finished
episodes on disk, --resume continues. With --real, --hand names the hand on
--port: model_o drives three servos with the Model-O's packaged calibration
(unless --calibration, whose actuators must be one per finger) and records
rows of its layout; .pkl outputs and --replay stay with the T42.

  --reset operator        (default) ask on the terminal; Enter, or the camera seeing the
                          object still in the grasp region, goes on
  --reset command:CMD     run CMD (e.g. a robot putting the object back); it must exit 0
                          within --reset-timeout s, then the camera must see the object
  --reset emulator        ask `handplan hand emulate` on --port to offer the object again

real-hand examples:
  handplan collect --real --port /dev/ttyUSB0 --camera 0 --intrinsics cam.yaml --object cyl35 \\
      --transitions 20000 --out data/cyl35_real.npz
  handplan collect --real --port /dev/ttyUSB0 --camera 0 --intrinsics cam.yaml --object cyl35 \\
      --reset command:'./put_back.sh' --reset-timeout 30 --transitions 20000 --out data/cyl35_real.npz --resume
  handplan hand emulate --reoffer request --baud 1000000 &      # prints the pty, e.g. /dev/pts/4
  handplan collect --real --port /dev/pts/4 --baud 1000000 --camera synthetic --reset emulator \\
      --object cyl35 --transitions 2000 --chunk 500 --out data/emulated.npz
  handplan collect --real --port /dev/pts/4 --baud 1000000 --camera synthetic --reset emulator \\
      --object cyl35 --validation-paths 5 --out data/testpaths_cyl35_emulated.pkl
  handplan hand emulate --hand model_o --reoffer request --baud 1000000 &    # three servos
  handplan collect --real --hand model_o --port /dev/pts/4 --baud 1000000 --camera synthetic \\
      --reset emulator --object cyl35 --transitions 2000 --out data/cyl35_model_o_emulated.npz
"""

from __future__ import annotations

import json
import sys
import time

from handplan.argtypes import MAX_BAUD, MAX_TRANSITIONS, MAX_VALIDATION_PATHS, add_rate_argument, count, number, seed
from handplan.commands._collect_common import flag_values, rerun_collection, save_paths
from handplan.data.dataset import Dataset
from handplan.data.rum import read_validation_paths
from handplan.errors import InputError
from handplan.commands._flags import add_executor_arguments, executor_from_args
from handplan.executor import ExecutorSpec
from handplan.layout import hand_layout
from handplan.objects import get_object
from handplan.outputs import check_output, save_or_keep
from handplan.rate import DEFAULT_RATE_HZ
from handplan.sim.hand_params import PRESETS, cannot_hold, load_hand

# handplan.viz (rerun logging: scipy, about 0.3 s) is imported by the functions that use it, with --rerun:
# `handplan --help` builds every command's parser and pays for what command modules import at the top

NAME = "collect"
HELP = "collect transitions on the simulated or the real hand (naive or shooting exploration)"


def add_arguments(p) -> None:
    p.add_argument("--object", required=True, nargs="+", metavar="OBJECT",
                   help="object name (cyl35, sqr30, ...) or a YAML profile file; several: one dataset each")
    p.add_argument("--hand", default=["blue"], nargs="+", metavar="HAND",
                   help="hand preset (blue, red: Model T42s; model_o: the three-finger Model-O) or a hand YAML "
                        "file (default: blue); several: one dataset each")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--transitions", type=count(1, MAX_TRANSITIONS), metavar="N",
                      help=f"number of transitions to collect (at most {MAX_TRANSITIONS:,})")
    what.add_argument("--validation-paths", type=count(1, MAX_VALIDATION_PATHS), metavar="K",
                      help=f"instead: replay K fixed action sequences (validation paths; at most {MAX_VALIDATION_PATHS:,})")
    what.add_argument("--replay", metavar="FILE", help="instead: replay the action sequences of a RUM validation file")
    p.add_argument("--strategy", default="naive", choices=("naive", "shoot"), help="exploration strategy")
    p.add_argument("--actions", default="discrete", choices=("discrete", "continuous"), help="action set")
    p.add_argument("--seed", type=seed, default=0, metavar="N", help="run seed: same seed, same data (default 0)")
    # bounded with the rest of the collection's settings (CollectionConfig.validate)
    p.add_argument("--max-episode-steps", type=count(1), default=1500, metavar="N",
                   help="step cap per episode (default 1500)")
    p.add_argument("--out", required=True,
                   help="output dataset (.npz); with several objects or hands a pattern with {object} and {hand}")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run writing to --out")
    p.add_argument("--chunk", type=count(1, MAX_TRANSITIONS), default=20_000, metavar="N",
                   help="transitions per chunk written while collecting (default 20000); "
                        "an interrupted run loses at most one chunk")
    p.add_argument("--rerun", metavar="TARGET", help="when done, log the episodes and the workspace coverage to rerun: "
                                                     "FILE.rrd, spawn or connect[=ADDR]")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    add_executor_arguments(p)
    real = p.add_argument_group("real hand")
    real.add_argument("--real", action="store_true", help="collect on the real hand (Dynamixel servos + camera)")
    real.add_argument("--port", help="serial port of the servos, e.g. /dev/ttyUSB0 (or the emulator's pty)")
    real.add_argument("--baud", type=count(1, MAX_BAUD), default=57600, metavar="N", help="baud rate (default 57600)")
    real.add_argument("--camera", help="camera index, video file, image folder, or synthetic (with the emulator)")
    real.add_argument("--intrinsics", metavar="FILE", help="camera intrinsics file")
    real.add_argument("--calibration", metavar="FILE", help="hand calibration file (`handplan hand calibrate`; "
                                                            "default: the packaged one of --hand's finger count)")
    real.add_argument("--latency-ms", type=number(0, 1000), default=16.0, metavar="MS",
                      help="the serial adapter's latency allowed for in each reply wait (default 16, the USB "
                           "adapters' default timer; 1 with the timer set to 1 ms)")
    real.add_argument("--reset", metavar="HOW", default="operator",
                      help="how the object is put back between episodes: operator (default), command:CMD, emulator")
    real.add_argument("--reset-timeout", type=number(above=0), default=60.0, metavar="S",
                      help="seconds a reset command (and the camera seeing the object after it) may take (default 60)")
    real.add_argument("--grasp-region", metavar="XMIN,XMAX,YMIN,YMAX",
                      help="where a held object's centre may be (mm, hand frame); outside it the episode ends "
                           "(default: around the palm of the calibration's hand preset)")
    add_rate_argument(real)


def _label(pair: dict, pairs: list[dict]) -> str | None:
    """The rerun label of one of several datasets (None for a single one)."""
    return None if len(pairs) == 1 else f"{pair['object']}_{pair['hand']}"


def _pairs(args) -> list[dict]:
    """(object, hand) pairs with their specs for workers and their output paths."""
    from pathlib import Path

    objects, hands = flag_values(args.object), flag_values(args.hand)
    if not objects:
        raise InputError("--object", None, "expected an object name or file")
    if not hands:
        raise InputError("--hand", None, "expected a hand preset or file")
    pairs = []
    for o in objects:
        obj = get_object(o, "--object")  # fail fast on a bad object or hand, before any worker starts
        for h in hands:
            load_hand(h)
            pairs.append({
                "object": obj.name, "hand": h if h in PRESETS else Path(h).stem,
                "object_spec": obj.name if Path(o).suffix == "" else str(Path(o).resolve()),
                "hand_spec": h if h in PRESETS else str(Path(h).resolve()),
            })
    for pair in pairs:
        try:
            pair["out"] = args.out.format(object=pair["object"], hand=pair["hand"])
        except (KeyError, IndexError, ValueError):
            raise InputError("--out", None,
                             f"{args.out!r}: the only placeholders are {{object}} and {{hand}}") from None
    for pair in pairs:
        check_output(pair["out"])  # before collecting, not after
    if len({p["out"] for p in pairs}) != len(pairs):
        raise InputError("--out", None, f"collecting {len(pairs)} datasets ({len(objects)} objects x {len(hands)} "
                                        "hands): --out needs {object} and {hand} in it, e.g. data/{object}_{hand}.npz")
    return pairs


def run(args) -> int:
    from handplan.progress import progress_bar

    from handplan.commands._collect_real import run_real
    from handplan.collection.sim import CollectionConfig, collect_many

    validation = args.transitions is None
    if not (args.out.endswith(".npz") or (validation and args.out.endswith(".pkl"))):
        raise InputError("--out", None, f"expected a .npz path (or .pkl for validation paths), got {args.out!r}")
    if args.real:
        return run_real(args)
    if args.port or args.camera or args.intrinsics or args.calibration or args.grasp_region or \
            args.reset != "operator" or args.rate != DEFAULT_RATE_HZ:
        raise InputError("--port/--camera/--reset/--rate", None, "only apply with --real")
    ExecutorSpec.parse(args.executor)  # a bad --executor fails before anything runs
    if args.rerun:
        from handplan.viz.target import parse_target

        parse_target(args.rerun)  # a bad target fails before collecting, not after
    if args.workers is not None and args.workers < 1:
        raise InputError("--workers", None, f"expected a positive count, got {args.workers}")
    pairs = _pairs(args)
    if args.transitions is None:
        return _report_validation(args, [_validation_paths(args, p, _label(p, pairs)) for p in pairs])
    configs = [CollectionConfig(
        object=p["object_spec"], hand=p["hand_spec"], transitions=args.transitions, strategy=args.strategy,
        actions=args.actions, seed=args.seed, max_episode_steps=args.max_episode_steps,
    ) for p in pairs]
    for config in configs:
        config.validate()
    t0 = time.perf_counter()
    what = pairs[0]["object"] if len(pairs) == 1 else f"{len(pairs)} datasets"
    with executor_from_args(args) as ex, \
            progress_bar(total=args.transitions * len(pairs), unit="tr", desc=f"collect {what}") as bar:
        datasets = collect_many(configs, [p["out"] for p in pairs], resume=args.resume,
                                chunk_transitions=args.chunk, progress=bar.update_to, executor=ex)
        executor = {"executor": str(ex.spec), "workers": ex.workers}
    seconds = time.perf_counter() - t0
    summaries = []
    for pair, dataset in zip(pairs, datasets):
        summary = dataset.summary()
        summary["out"] = pair["out"]
        rerun = rerun_collection(args, dataset, pair["out"], _label(pair, pairs))
        if rerun:
            summary["rerun"] = rerun
        summaries.append(summary)
    transitions = sum(s["transitions"] for s in summaries)
    rate = round(transitions / max(seconds, 1e-9), 1)
    if args.json:
        if len(summaries) == 1:
            doc = dict(summaries[0], seconds=round(seconds, 2), transitions_per_second=rate, **executor)
        else:
            doc = {"datasets": summaries, "transitions": transitions, "seconds": round(seconds, 2),
                   "transitions_per_second": rate, **executor}
        json.dump(doc, sys.stdout, default=float)
        print()
        return 0
    for s in summaries:
        print(f"wrote {s['out']}: {s['transitions']} transitions, {s['episodes']} episodes, "
              f"failure rate {s['failure_rate']:.4f}")
        if s.get("rerun"):
            print(f"rerun: {_where(s['rerun'])}: {s['rerun']['episodes']} episodes, workspace coverage")
    print(f"{transitions} transitions in {seconds:.1f} s on {executor['executor']} x{executor['workers']}: "
          f"{rate:.0f} transitions/s ({rate / 10:.0f}x real time)")
    return 0


def _where(rerun: dict) -> str:
    return f"wrote {rerun['file']}" if "file" in rerun else f"sent to the viewer ({rerun['target']})"


def _validation_paths(args, pair: dict, label: str | None) -> dict:
    """Replay the validation action sequences for one (object, hand) pair; its summary."""
    from handplan.collection.sim import replay_paths, validation_action_sequences

    object_spec, hand_spec, out = pair["object_spec"], pair["hand_spec"], pair["out"]
    hand = load_hand(hand_spec)
    if hand.n_fingers != 2 and out.endswith(".pkl"):
        raise InputError("--out", None, f"a .pkl is the T42's RUM validation format; {pair['hand']}'s paths "
                                        f"({hand.n_fingers} fingers) go to a .npz")
    if args.replay:
        seqs = read_validation_paths(args.replay).action_seqs
        source = args.replay
        if hand.n_fingers != 2:
            raise InputError(args.replay, None, f"holds T42 actions (2 per step); {pair['hand']} has "
                                                f"{hand.n_fingers} actuators")
    else:
        if args.validation_paths < 1:
            raise InputError("--validation-paths", None, f"expected a positive count, got {args.validation_paths}")
        seqs = validation_action_sequences(args.validation_paths, args.seed, hand=hand)
        source = f"{args.validation_paths} fixed sequences, seed {args.seed}"
    episodes = replay_paths(object_spec, hand_spec, seqs, args.seed)
    if not episodes:
        raise cannot_hold(hand_spec, pair["object"], None, len(seqs))
    meta = {"object": object_spec, "hand": hand.to_dict(), "strategy": "validation", "seed": args.seed,
            "action_mode": "discrete", "replayed": source, "layout": hand_layout(hand.n_fingers).to_dict()}
    data = Dataset.from_episodes(episodes, meta)
    save_or_keep(out, lambda path: save_paths(data, path))
    summary = data.summary()
    summary.update(out=out, paths=len(episodes))
    rerun = rerun_collection(args, data, out, label)
    if rerun:
        summary["rerun"] = rerun
    return summary


def _report_validation(args, summaries: list[dict]) -> int:
    if args.json:
        doc = summaries[0] if len(summaries) == 1 else {"datasets": summaries}
        json.dump(doc, sys.stdout, default=float)
        print()
        return 0
    for s in summaries:
        print(f"wrote {s['out']}: {s['paths']} validation paths, {s['transitions']} transitions, "
              f"{int(s['failures'])} dropped")
        if s.get("rerun"):
            print(f"rerun: {_where(s['rerun'])}: {s['rerun']['episodes']} paths")
    return 0
