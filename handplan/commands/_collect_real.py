"""`handplan collect --real`: the real-hand branch of the collect command (see its help)."""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import time
from pathlib import Path

from handplan.commands._collect_common import flag_values, rerun_collection, save_paths
from handplan.collection.sim import CollectionConfig, validation_action_sequences
from handplan.data.dataset import Dataset
from handplan.collection.real import CollectionPaused, RealRun, collect_real, record_paths_real
from handplan.data.rum import read_validation_paths
from handplan.errors import InputError
from handplan.hardware.episodes import GraspRegion
from handplan.rate import control_period
from handplan.commands._flags import real_camera, real_reset
from handplan.hardware.real import open_for_tracking
from handplan.hardware.resets import checked_timeout
from handplan.objects import get_object
from handplan.outputs import check_output, save_or_keep
from handplan.progress import progress_bar

# handplan.viz (rerun logging: scipy, about 0.3 s) is imported where it is used, with --rerun: `handplan --help`
# imports this module (through handplan.commands.collect) to build the parser

PAUSED_EXIT = 3  # the run stopped waiting for something; --resume continues it


def _checked(args) -> tuple[str, object]:
    """The object name and the hand's calibration; one-line errors for what --real does not take."""
    if not args.port:
        raise InputError("--port", None, "--real needs the servos' serial port (e.g. /dev/ttyUSB0)")
    if not args.camera:
        raise InputError("--camera", None, "--real needs a camera: a device index, a video file, an image folder, "
                                           "or synthetic (with `handplan hand emulate`)")
    objects = flag_values(args.object)
    if len(objects) != 1:
        raise InputError("--object", None, f"the real hand holds one object at a time, got {', '.join(objects)}")
    hands = flag_values(args.hand)
    if len(hands) != 1:
        raise InputError("--hand", None, f"the real hand is the one on --port: name one, got {', '.join(hands)}")
    if args.workers is not None or (args.executor or "local") != "local":
        raise InputError("--workers/--executor", None, "there is one real hand: --real runs in this process")
    if "{" in args.out:
        raise InputError("--out", None, "one dataset with --real: no {object}/{hand} placeholders")
    if not 0.0 < args.latency_ms <= 1000.0:
        raise InputError("--latency-ms", None, f"expected 0 < MS <= 1000, got {args.latency_ms}")
    control_period(args.rate)
    checked_timeout(args.reset_timeout)
    check_output(args.out)  # before the hand moves, not after a night of collection
    return get_object(objects[0], "--object").name, _calibration(args.calibration, hands[0])


def _calibration(path, hand: str):
    """The calibration of the hand on --port: --calibration's (whose `hand` names the sim preset it
    resembles), else the packaged one of --hand's finger count (a Model-O's three servos), naming --hand.
    --hand other than the default must agree with a --calibration's."""
    from handplan.hardware.servos.ticks import calibration_for
    from handplan.sim.hand_params import load_hand

    given = None if hand == "blue" else hand  # blue: the default, the calibration's own hand
    cal = calibration_for(path, given)
    if given is None or path is not None and load_hand(given).name == load_hand(cal.hand).name:
        return cal
    if path is not None:
        raise InputError("--hand", None, f"{given}, but the calibration {cal.source} is of the hand {cal.hand}: "
                                         "give one of them")
    return dataclasses.replace(cal, hand=given)


def run_real(args) -> int:
    obj, cal = _checked(args)
    reset = real_reset(args.reset, args.port, args.reset_timeout)
    region = GraspRegion.parse(args.grasp_region) if args.grasp_region else None
    if args.rerun:
        from handplan.viz.target import parse_target

        parse_target(args.rerun)

    def open_hand():
        return open_for_tracking(port=args.port, baud=args.baud,
                                 camera=real_camera(args.camera, args.port, cal.fingers),
                                 intrinsics=args.intrinsics, calibration=cal, object_name=obj,
                                 background_camera=True, require_object=False, latency_ms=args.latency_ms)

    run = RealRun(hand=open_hand, reset=reset, region=region, period=control_period(args.rate))
    if args.transitions is None:
        return _paths(args, obj, run, cal)
    config = CollectionConfig(object=obj, hand=cal.hand, transitions=args.transitions, strategy=args.strategy,
                              actions=args.actions, seed=args.seed, max_episode_steps=args.max_episode_steps)
    config.validate()
    t0 = time.perf_counter()
    with progress_bar(total=args.transitions, unit="tr", desc=f"collect {obj} (real)") as bar:
        say = _sayer(bar)
        stopped, (dataset, stats) = _until_stopped(
            lambda: collect_real(config, run, args.out, resume=args.resume, chunk_transitions=args.chunk,
                                 say=say, on_step=lambda s, done: _progress(bar, s, done)),
            args.out, "the recorded episodes")
    if stopped is not None:
        return stopped
    seconds = time.perf_counter() - t0
    summary = _summary(args, dataset, seconds=round(seconds, 2), run=stats.to_dict())
    if args.json:
        return 0
    r = summary["run"]
    print(f"wrote {args.out}: {summary['transitions']} transitions, {summary['episodes']} episodes, "
          f"failure rate {summary['failure_rate']:.4f}")
    _print_run(r)
    return 0


def _until_stopped(work, out: str, kept: str):
    """(None, work()) when it finishes; (exit code, (None, None)) after a pause or Ctrl-C, with one
    line saying where `kept` are and how to go on."""
    try:
        return None, work()
    except CollectionPaused as exc:
        where = (f"{kept.capitalize()} are in {out}.partial; fix it and run the same command with --resume"
                 if Path(f"{out}.partial").is_dir() else "Nothing was recorded; fix it and run the command again")
        print(f"handplan collect: paused: {exc}. {where}", file=sys.stderr)
        return PAUSED_EXIT, (None, None)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM/SIGHUP as handplan.stopping raises them
        print(f"handplan collect: interrupted (torque released); {kept} are in {out}.partial: "
              "--resume continues", file=sys.stderr)
        return 128 + getattr(exc, "signum", signal.SIGINT), (None, None)


def _summary(args, data, **figures) -> dict:
    """`data`'s summary with `figures`, its rerun recording when asked for; printed as JSON with --json."""
    summary = data.summary()
    summary.update(out=args.out, **figures)
    rerun = rerun_collection(args, data, args.out)
    if rerun:
        summary["rerun"] = rerun
    if args.json:
        json.dump(summary, sys.stdout, default=float)
        print()
    return summary


def _paths(args, obj: str, run, cal) -> int:
    """--validation-paths / --replay on the real hand (of `cal`'s servos)."""
    if cal.fingers != 2 and args.out.endswith(".pkl"):
        raise InputError("--out", None, f"a .pkl is the T42's RUM validation format; the paths of {cal.hand} "
                                        f"({cal.fingers} fingers) go to a .npz")
    if args.replay:
        if cal.fingers != 2:
            raise InputError(args.replay, None, f"holds T42 actions (2 per step); {cal.hand} has {cal.fingers} "
                                                "actuators")
        seqs, source = read_validation_paths(args.replay).action_seqs, args.replay
    else:
        if args.validation_paths < 1:
            raise InputError("--validation-paths", None, f"expected a positive count, got {args.validation_paths}")
        seqs = validation_action_sequences(args.validation_paths, args.seed, hand=cal.hand)
        source = f"{args.validation_paths} fixed sequences, seed {args.seed}"
    written = {}

    def write(episodes, meta):
        if not episodes:
            raise CollectionPaused("no test path was recorded")
        data = Dataset.from_episodes(episodes, dict(meta, action_mode="discrete"))
        save_or_keep(args.out, lambda path: save_paths(data, path))
        written["data"] = data

    with progress_bar(total=len(seqs), unit="path", desc=f"test paths {obj} (real)") as bar:
        stopped, (episodes, stats) = _until_stopped(
            lambda: record_paths_real(seqs, run, args.out, write, resume=args.resume,
                                      metadata={"object": obj, "replayed": source}, say=_sayer(bar),
                                      on_step=lambda s, index: bar.update_to(index)),
            args.out, "the recorded paths")
    if stopped is not None:
        return stopped
    summary = _summary(args, written["data"], paths=len(episodes), run=stats.to_dict())
    if args.json:
        return 0
    print(f"wrote {args.out}: {len(episodes)} test paths, {summary['transitions']} transitions, "
          f"{int(summary['failures'])} dropped")
    _print_run(summary["run"])
    return 0


def _sayer(bar):
    def say(text: str) -> None:
        bar.write(f"handplan collect: {text}", file=sys.stderr)
    return say


def _progress(bar, stats, done: int) -> None:
    bar.update_to(done)
    t = stats.temperatures
    bar.set_postfix_str(f"{stats.episodes} ep, {stats.drops} drops, "
                        + (f"{stats.rate_hz:.2f} Hz, " if stats.rate_hz else "")
                        + (f"{max(t):.0f} °C, " if all(v == v for v in t) else "") + stats.status, refresh=False)


def _print_run(r: dict) -> None:
    ends = ", ".join(f"{k} {v}" for k, v in sorted(r["end_reasons"].items(), key=lambda kv: -kv[1]))
    flagged = ", ".join(f"{k} {v}" for k, v in r["flagged_steps"].items()) or "none"
    rate = "n/a" if r["control_rate_hz"] is None else f"{r['control_rate_hz']:.2f} Hz"
    print(f"  this session: {r['transitions_recorded']} transitions in {r['episodes_recorded']} episodes at {rate} "
          f"(period median {r['period_median_ms']} ms, p95 {r['period_p95_ms']} ms)")
    print(f"  episode ends: {ends or 'none'}; grasp failures {r['grasp_failures']}; cool-downs {r['cooldowns']}")
    print(f"  flagged steps: {flagged}")
