"""Collect transitions autonomously on the simulated hand.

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

Validation paths (`--validation-paths K` fixed action sequences, or `--replay`
the action sequences of a RUM validation file) are replayed from fresh grasps,
one episode per sequence, as the reference made its test paths.
"""

from __future__ import annotations

import json
import sys
import time

NAME = "collect"
HELP = "collect transitions on the simulated hand (naive or shooting exploration)"


def add_arguments(p) -> None:
    p.add_argument("--object", required=True, help="object name (cyl35, sqr30, ...) or a YAML profile file")
    p.add_argument("--hand", default="blue", help="hand preset (blue, red) or a hand YAML file (default: blue)")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--transitions", type=int, metavar="N", help="number of transitions to collect")
    what.add_argument("--validation-paths", type=int, metavar="K",
                      help="instead: replay K fixed action sequences (validation paths)")
    what.add_argument("--replay", metavar="FILE", help="instead: replay the action sequences of a RUM validation file")
    p.add_argument("--strategy", default="naive", choices=("naive", "shoot"), help="exploration strategy")
    p.add_argument("--actions", default="discrete", choices=("discrete", "continuous"), help="action set")
    p.add_argument("--workers", type=int, default=1, metavar="K", help="worker processes (default 1)")
    p.add_argument("--seed", type=int, default=0, help="run seed: same seed, same data (default 0)")
    p.add_argument("--max-episode-steps", type=int, default=1500, metavar="N", help="step cap per episode")
    p.add_argument("--out", required=True, help="output dataset (.npz)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run writing to --out")
    p.add_argument("--chunk", type=int, default=20_000, metavar="N",
                   help="transitions per chunk written while collecting (default 20000); "
                        "an interrupted run loses at most one chunk")
    p.add_argument("--rerun", metavar="TARGET", help="when done, log the episodes and the workspace coverage to rerun: "
                                                     "FILE.rrd, spawn or connect[=ADDR]")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def _rerun(args, dataset) -> dict | None:
    """The collected episodes and the coverage of the workspace, to rerun (after collecting)."""
    if not args.rerun:
        return None
    from handplan.progress import progress_bar
    from handplan.viz import record_collection

    with progress_bar(total=len(dataset), unit="step", desc="rerun") as bar:
        return record_collection(dataset, args.rerun, name=f"collect {args.out}", progress=bar.update_to)


def run(args) -> int:
    from pathlib import Path

    from handplan.data.collection import CollectionConfig, collect
    from handplan.dynamics.hand_params import load_hand
    from handplan.errors import InputError
    from handplan.objects import get_object
    from handplan.progress import progress_bar

    if not args.out.endswith(".npz"):
        raise InputError("--out", None, f"expected a .npz path, got {args.out!r}")
    if args.rerun:
        from handplan.viz.target import parse_target

        parse_target(args.rerun)  # a bad target fails before collecting, not after
    obj = get_object(args.object)  # fail fast on a bad object or hand, before any worker starts
    load_hand(args.hand)
    hand_spec = args.hand if args.hand in ("blue", "red") else str(Path(args.hand).resolve())
    object_spec = obj.name if Path(args.object).suffix == "" else str(Path(args.object).resolve())
    if args.transitions is None:
        return _validation_paths(args, object_spec, hand_spec)
    config = CollectionConfig(
        object=object_spec, hand=hand_spec, transitions=args.transitions, strategy=args.strategy,
        actions=args.actions, seed=args.seed, max_episode_steps=args.max_episode_steps,
    )
    config.validate()
    t0 = time.perf_counter()
    with progress_bar(total=args.transitions, unit="tr", desc=f"collect {obj.name}") as bar:
        dataset = collect(config, args.out, workers=args.workers, resume=args.resume,
                          chunk_transitions=args.chunk, progress=bar.update_to)
    seconds = time.perf_counter() - t0
    summary = dataset.summary()
    summary.update(out=args.out, seconds=round(seconds, 2),
                   transitions_per_second=round(summary["transitions"] / max(seconds, 1e-9), 1))
    rerun = _rerun(args, dataset)
    if rerun:
        summary["rerun"] = rerun
    if args.json:
        json.dump(summary, sys.stdout, default=float)
        print()
    else:
        print(f"wrote {args.out}: {summary['transitions']} transitions, {summary['episodes']} episodes, "
              f"failure rate {summary['failure_rate']:.4f}, {summary['transitions_per_second']:.0f} transitions/s "
              f"({summary['transitions_per_second'] / 10:.0f}x real time)")
        if rerun:
            print(f"rerun: {_where(rerun)}: {rerun['episodes']} episodes, workspace coverage")
    return 0


def _where(rerun: dict) -> str:
    return f"wrote {rerun['file']}" if "file" in rerun else f"sent to the viewer ({rerun['target']})"


def _validation_paths(args, object_spec, hand_spec) -> int:
    from handplan.data.collection import replay_paths, validation_action_sequences
    from handplan.data.dataset import Dataset
    from handplan.data.rum import read_validation_paths
    from handplan.errors import InputError

    if args.replay:
        seqs = read_validation_paths(args.replay).action_seqs
        source = args.replay
    else:
        if args.validation_paths < 1:
            raise InputError("--validation-paths", None, f"expected a positive count, got {args.validation_paths}")
        seqs = validation_action_sequences(args.validation_paths, args.seed)
        source = f"{args.validation_paths} fixed sequences, seed {args.seed}"
    episodes = replay_paths(object_spec, hand_spec, seqs, args.seed)
    if not episodes:
        raise InputError("--object", None, f"the hand could not grasp {object_spec}")
    from handplan.dynamics.hand_params import load_hand

    meta = {"object": object_spec, "hand": load_hand(hand_spec).to_dict(), "strategy": "validation", "seed": args.seed,
            "action_mode": "discrete", "replayed": source}
    data = Dataset.from_episodes(episodes, meta)
    data.save(args.out)
    summary = data.summary()
    summary["out"] = args.out
    rerun = _rerun(args, data)
    if rerun:
        summary["rerun"] = rerun
    if args.json:
        json.dump(summary, sys.stdout, default=float)
        print()
    else:
        print(f"wrote {args.out}: {len(episodes)} validation paths, {summary['transitions']} transitions, "
              f"{int(summary['failures'])} dropped")
        if rerun:
            print(f"rerun: {_where(rerun)}: {rerun['episodes']} paths")
    return 0
