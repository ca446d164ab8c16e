"""Inspect, plot and convert transition data (handplan .npz or RUM files).

examples:
  handplan data info data/cyl35.npz
  handplan data info ../shared/data/rum/validation/testpaths_cyl35_d_v0.pkl --json
  handplan data plot data/cyl35_naive.npz data/cyl35_shoot.npz --out cyl35.png
  handplan data export data/cyl35.npz --out raw_t42_cyl35_d.obj
  handplan data export ../shared/data/rum/validation/testpaths_cyl35_d_v0.pkl --out cyl35_real.npz

Every FILE may be a handplan dataset (.npz), a RUM raw-episodes file
(raw_t42_<obj>_<d|c>.obj) or a RUM validation-paths file
(testpaths_<obj>_<d|c>_v<k>.pkl). `export` writes RUM raw format, or a
handplan dataset when --out ends in .npz.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from handplan.data import Dataset, load_any, write_raw_episodes
from handplan.data.dataset import hand_label
from handplan.errors import DependencyNotInstalled, InputError
from handplan.outputs import atomic_write, check_output

NAME = "data"
HELP = "inspect, plot and convert datasets (handplan .npz, RUM files)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="data_command", metavar="ACTION", required=True)

    p = sub.add_parser("info", help="summary of one data file",
                       description="Print sizes, failures, workspace and load ranges of a data file.")
    p.add_argument("file", metavar="FILE", help="handplan .npz or RUM raw/validation file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.set_defaults(_data_run=_info)

    p = sub.add_parser("plot", help="object positions and loads of one or more files",
                       description="Draw object x-y positions and load1 vs load2, one colour per file.")
    p.add_argument("files", metavar="FILE", nargs="+", help="data files to compare")
    p.add_argument("--out", required=True, metavar="F.png", help="image to write (format from the extension)")
    p.add_argument("--title", default=None, help="figure title")
    p.add_argument("--json", action="store_true", help="print what was drawn as JSON on stdout")
    p.set_defaults(_data_run=_plot)

    p = sub.add_parser("export", help="convert to RUM raw episodes (or a handplan .npz)",
                       description="Write FILE's episodes as a RUM raw-episodes pickle, or as a handplan "
                                   "dataset when --out ends in .npz.")
    p.add_argument("file", metavar="FILE", help="handplan .npz or RUM raw/validation file")
    p.add_argument("--out", required=True, metavar="OUT", help="raw_t42_<obj>_<d|c>.obj or a .npz")
    p.add_argument("--json", action="store_true", help="print what was written as JSON on stdout")
    p.set_defaults(_data_run=_export)


def run(args: argparse.Namespace) -> int:
    return args._data_run(args)


# ---------------------------------------------------------------------- info

def _info(args) -> int:
    summary = load_any(args.file).summary()
    if args.json:
        print(json.dumps({"file": str(args.file), **summary}, indent=2))
        return 0
    print(format_summary(summary, title=str(args.file)))
    return 0


def _num(value, digits: int = 4) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def _range(s: dict, name: str, unit: str = "") -> str:
    lo, hi = s.get(f"{name}_min"), s.get(f"{name}_max")
    if lo is None:
        return "-"
    return f"{lo:.6g} .. {hi:.6g}{' ' + unit if unit else ''}"


def format_summary(s: dict, title: str | None = None) -> str:
    """`Dataset.summary()` as an aligned two-column table."""
    rate = "-" if s["failure_rate"] is None else f"{100 * s['failure_rate']:.3g} % of transitions"
    length = "-" if s["mean_episode_length"] is None else f"{s['mean_episode_length']:.1f} steps"
    fingers = s.get("fingers", 2)
    hand = f"{s['hand'] or 'unnamed'} ({fingers} fingers)" if s["hand"] or fingers != 2 else s["hand"]
    rows = [
        ("file", title),
        ("object", s["object"]),
        ("hand", hand),
        ("action mode", s["action_mode"]),
        ("strategy", s["strategy"]),
        ("transitions", s["transitions"]),
        ("episodes", s["episodes"]),
        ("failures", s["failures"]),
        ("failure rate", rate),
        ("mean episode length", length),
        ("x range", _range(s, "x", "mm")),
        ("y range", _range(s, "y", "mm")),
        *((f"load{k} range", _range(s, f"load{k}")) for k in range(1, fingers + 1)),
        ("rows with NaN", s["nan_rows"]),
    ]
    if s.get("flagged_steps") is not None:  # recorded on the real hand
        rows.append(("flagged steps", ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in s["flagged_steps"].items())))
    rows = [(k, v) for k, v in rows if not (k == "file" and v is None)]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {_num(v)}" for k, v in rows)


# ---------------------------------------------------------------------- plot

def _plot(args) -> int:
    out = check_output(args.out)
    datasets = [(Path(f).name, load_any(f)) for f in args.files]
    plot_datasets(datasets, out, title=args.title)
    if args.json:
        print(json.dumps({"out": str(out), "files": [
            {"file": str(f), "transitions": len(ds)} for f, (_, ds) in zip(args.files, datasets)]}, indent=2))
    else:
        print(f"wrote {out}")
    return 0


def plot_datasets(datasets: list[tuple[str, Dataset]], out: Path, title: str | None = None) -> None:
    """Two panels, one colour per dataset: object x-y positions (failures
    marked x), and load1 vs load2. Written atomically to `out`."""
    try:
        # Agg through the object API: no pyplot, no global backend switch
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise DependencyNotInstalled("`handplan data plot` needs matplotlib: pip install matplotlib") from None

    fmt = out.suffix.lstrip(".").lower()
    fig = Figure(figsize=(12, 5.5), layout="constrained")
    canvas = FigureCanvasAgg(fig)
    if fmt not in canvas.get_supported_filetypes():
        raise InputError(str(out), None, f"unsupported image format {fmt or '(none)'!r}; "
                                          f"use one of {', '.join(sorted(canvas.get_supported_filetypes()))}")
    ax_xy, ax_load = fig.subplots(1, 2)
    colours = [f"C{i % 10}" for i in range(len(datasets))]
    for (label, ds), colour in zip(datasets, colours):
        s = ds.states
        tag = f"{label} ({len(ds)} transitions)"
        # small translucent dots: datasets run to 10^5-10^6 points
        ax_xy.scatter(s[:, 0], s[:, 1], s=2, alpha=0.4, color=colour, label=tag, rasterized=True, linewidths=0)
        drops = ds.states[ds.failed]
        if len(drops):
            ax_xy.scatter(drops[:, 0], drops[:, 1], marker="x", s=60, color=colour, linewidths=2, zorder=3)
        first = ds.layout.loads.start  # load1 and load2 (a hand of more fingers has more)
        ax_load.scatter(s[:, first], s[:, first + 1], s=2, alpha=0.4, color=colour, rasterized=True, linewidths=0)
    ax_xy.set(xlabel="x [mm]", ylabel="y [mm]", title="object position (x = drop)")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_load.set(xlabel="load1 [servo units]", ylabel="load2 [servo units]", title="actuator loads")
    for ax in (ax_xy, ax_load):
        ax.grid(True, alpha=0.3)
    legend = fig.legend(loc="outside lower center", ncols=min(len(datasets), 3), fontsize="small", markerscale=4)
    for handle in legend.legend_handles:
        handle.set_alpha(1)
    if title:
        fig.suptitle(title)
    atomic_write(out, lambda f: fig.savefig(f, format=fmt, dpi=120))


# ---------------------------------------------------------------------- export

def _export(args) -> int:
    out = check_output(args.out)
    ds = load_any(args.file)
    if out.suffix != ".npz" and ds.layout.fingers != 2:
        raise InputError(str(out), None, f"RUM raw episodes are the T42's format; {hand_label(ds.metadata)}'s "
                                         "data exports to a .npz")
    if out.suffix == ".npz":
        ds.save(out)
        kind = "handplan dataset"
    else:
        write_raw_episodes(out, list(ds.episodes()))
        kind = "RUM raw episodes"
    if args.json:
        print(json.dumps({"out": str(out), "format": kind, "transitions": len(ds), "episodes": ds.n_episodes}, indent=2))
    else:
        print(f"wrote {out}: {kind}, {len(ds)} transitions in {ds.n_episodes} episodes")
    return 0
