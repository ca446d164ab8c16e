"""Look at a run: open a saved rerun recording, or turn real data into one.

A recording opens with its layout: the hand frame (palm, fingers, object,
obstacles, goal, plan, tracked path) on the left, loads and errors on the
right. `--paths` replays a RUM validation file (object path, fingers, loads,
actions of every path) and `--data` a handplan dataset: without `--out` the
viewer opens on it, with `--out FILE.rrd` it is saved. `--summary` lists the
entities of a recording and their step counts, with no display needed.

examples:
  handplan view track.rrd
  handplan view track.rrd --summary
  handplan view --paths ../shared/data/rum/validation/testpaths_cyl35_d_v0.pkl
  handplan view --paths testpaths_sqr30_d_v0.pkl --out sqr30_real.rrd
  handplan view --data data/cyl35.npz --out cyl35_collection.rrd --json

Exit status: 0 when the viewer ran (or the file was written), 1 when the viewer failed, 2 on bad
input, 3 when there is no display to open the viewer on (Linux without
DISPLAY or WAYLAND_DISPLAY): a one-line message then says how to open the
recording on a machine with one (`rerun FILE.rrd` or `handplan view FILE.rrd`).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from handplan.data.dataset import load_any
from handplan.data.rum import parse_rum_name
from handplan.errors import InputError

# handplan.viz (rerun's SDK, and scipy through the evaluation recordings: ~0.6 s) is imported by the functions
# that use it: `handplan --help` builds every command's parser, and pays for what command modules import at the top

NAME = "view"
HELP = "open a rerun recording, or replay real validation paths / a dataset in rerun"


def add_arguments(p) -> None:
    p.add_argument("recording", nargs="?", metavar="FILE.rrd", help="a saved recording to open")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--paths", metavar="FILE", help="replay a RUM validation file (testpaths_*.pkl)")
    src.add_argument("--data", metavar="FILE", help="replay a dataset (handplan .npz or RUM raw episodes)")
    p.add_argument("--out", metavar="FILE.rrd", help="with --paths/--data: save the recording instead of opening it")
    p.add_argument("--summary", action="store_true", help="list the recording's entities and step counts")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def run(args) -> int:
    if (args.paths or args.data) and args.recording:
        raise InputError("view", None, "give a recording to open, or --paths/--data to replay, not both")
    if not (args.paths or args.data or args.recording):
        raise InputError("view", None, "expected a FILE.rrd to open, or --paths FILE / --data FILE to replay")
    if args.out and not (args.paths or args.data):
        raise InputError("--out", None, "only applies with --paths or --data")
    if args.recording:
        p = Path(args.recording)
        if not p.is_file():
            raise InputError(args.recording, None, "recording not found")
        if p.suffix.lower() != ".rrd":
            raise InputError(args.recording, None, "expected a rerun recording (.rrd)")
        if args.summary:
            return _summary(args.recording, args.json)
        return _open(args.recording, args.json)
    if args.summary and not args.out:
        raise InputError("--summary", None, "with --paths/--data, also give --out FILE.rrd to summarise")
    return _replay(args)


def _summary(path: str, as_json: bool) -> int:
    from handplan.viz.reading import format_summary, read_summary

    s = read_summary(path)
    if as_json:
        json.dump(s.to_dict(), sys.stdout)
        print()
    else:
        print(format_summary(s))
    return 0


def _open(path: str, as_json: bool) -> int:
    from handplan.viz.target import display_available, no_display_message
    from handplan.viz.viewer import NO_DISPLAY_EXIT, open_viewer

    if not display_available():
        msg = no_display_message(path)
        if as_json:
            json.dump({"opened": False, "file": path, "reason": "no display", "message": msg}, sys.stdout)
            print()
        print(f"handplan view: {msg}", file=sys.stderr)
        return NO_DISPLAY_EXIT
    status = open_viewer(path)
    if as_json:
        json.dump({"opened": True, "file": path, "viewer_status": status}, sys.stdout)
        print()
    return 0 if status == 0 else 1


def _replay(args) -> int:
    from handplan.progress import progress_bar
    from handplan.viz.runs import record_collection, record_validation_paths
    from handplan.viz.target import display_available, no_display_message, parse_target
    from handplan.viz.viewer import NO_DISPLAY_EXIT

    source = args.paths or args.data
    if args.out:
        target = parse_target(args.out, "--out")
    else:
        if not display_available():
            print(f"handplan view: {no_display_message()}; or save with --out FILE.rrd", file=sys.stderr)
            return NO_DISPLAY_EXIT
        target = parse_target("spawn")
    with progress_bar(desc=f"record {source}", unit="step") as bar:
        if args.paths:
            _check_paths_file(args.paths)
            summary = record_validation_paths(args.paths, target, bar.update_to)
        else:
            summary = record_collection(load_any(args.data), target, name=f"data {args.data}",
                                        progress=bar.update_to)
    if args.summary:
        return _summary(args.out, args.json)
    if args.json:
        json.dump(summary, sys.stdout)
        print()
    else:
        what = f"{summary['paths']} paths" if "paths" in summary else f"{summary['episodes']} episodes"
        print(f"{target.describe()}: {what}, {summary['steps']} steps of {source}")
    return 0


def _check_paths_file(path: str) -> None:
    parsed = parse_rum_name(path)
    if parsed is not None and parsed.kind != "testpaths":
        raise InputError(path, None, "not a RUM validation file (testpaths_*.pkl); replay it with --data")
