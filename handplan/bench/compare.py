"""Controllers compared on scenarios, the way the reference evaluated its tracking.

For each scenario, K plans (test paths: the scenario's planner with seeds
seed, seed + 1, ...), and for each plan T trials; a trial perturbs the start
(the grasp's jitter seed) and, in the sim, the hand's parameters (springs,
dampers, tendon gains, masses, frictions scaled by 1 + N(0, hand_noise)), and
every controller runs on the same perturbed hand and start, so they are
compared on equal terms. A controller name may end in `+gate` to run it with
the failure gate (the scenario's, or the one given), `+recover` to add
stall recovery (`handplan.control.recovery`) and `+adapt` to correct its
model online (`handplan.control.adaptation`); `carrot-unpaced` is the
reference's carrot (`paced: false`; `carrot-paced` the default, named). With a `drift`
(`handplan.control.drift.Drift`) every simulated hand's parameters change
mid-run, the same way for every controller.

Besides tracking, the table reports the controllers' one-step prediction
error (the model's predicted position of each applied action against the
observed one; after the drift too when there is one) and, for `+adapt`, the
re-identifications.

`run_compare` returns the per-run figures and the table per scenario x
controller; `write_outputs` writes it as markdown, CSV and JSON, and a plot of
tracked against reference paths.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handplan import stopping
from handplan.control import (CONTROLLERS, available_controllers, controller_model, controller_unavailable,
                              perturbed_hand, track_scenario)
from handplan.control.adaptation import AdaptSettings
from handplan.control.drift import parse_drift
from handplan.control.session import MAX_HAND_NOISE
from handplan.outputs import atomic_write
from handplan.sim.hand_params import load_hand
from handplan.errors import InputError
from handplan.executor import get_executor
from handplan.failure import FailureGate
from handplan.files import read_text
from handplan.jsonable import finite, summary_default
from handplan.planners import plan
from handplan.planners.plan_file import Plan
from handplan.viz import open_track_recording, trial_target

TABLE_COLUMNS = (
    ("scenario", "scenario", "{}"), ("controller", "controller", "{}"), ("runs", "runs", "{}"),
    ("rmse_time_mm", "RMSE time (mm)", "{:.2f}"), ("rmse_nearest_mm", "RMSE nearest (mm)", "{:.2f}"),
    ("goal_error_mm", "goal error (mm)", "{:.2f}"), ("success_pct", "success %", "{:.0f}"),
    ("drops", "drops", "{}"), ("hand_stops", "hand stops", "{}"), ("steps_mean", "steps", "{:.0f}"),
    ("pred_error_mm", "1-step error (mm)", "{:.3f}"),
    ("compute_mean_ms", "compute mean (ms)", "{:.2f}"), ("compute_max_ms", "compute max (ms)", "{:.2f}"),
)
#: shown when some row has them: runs with a drift, adapting controllers
OPTIONAL_COLUMNS = (
    ("pred_error_after_drift_mm", "1-step error after drift (mm)", "{:.3f}"),
    ("reidentifications", "re-ids", "{:.0f}"),
)


@dataclass
class CompareResult:
    runs: list[dict]  # per run: scenario, controller, path, trial + the figures of metrics.summarize
    table: list[dict]  # per scenario x controller (TABLE_COLUMNS)
    tracks: dict = field(default_factory=dict)  # (scenario, controller, path, trial) -> tracked (T + 1, 2)
    references: dict = field(default_factory=dict)  # (scenario, path) -> plan positions (N + 1, 2)
    scenarios: dict = field(default_factory=dict)  # name -> Scenario
    plans: dict = field(default_factory=dict)  # scenario name -> [Plan] * paths, once all are made
    stopped: bool = False  # a stop signal ended it before every run was done (handplan.stopping)


# named controller settings: the carrot is paced by default; unpaced it is the reference's
VARIANTS = {"carrot-paced": ("carrot", {"paced": True}), "carrot-unpaced": ("carrot", {"paced": False})}
#: with the failure gate; with stall recovery (control/recovery.py); with online adaptation (control/adaptation.py)
SUFFIXES = ("+gate", "+recover", "+adapt")


def _split(name: str) -> tuple[str, set[str]]:
    base, flags = name, set()
    while base.endswith(SUFFIXES):
        for suffix in SUFFIXES:
            if base.endswith(suffix):
                base, flags = base[:-len(suffix)], flags | {suffix[1:]}
    return base, flags


def parse_controllers(text: str) -> list[str]:
    names = [c.strip() for c in str(text).split(",") if c.strip()]
    if not names:
        raise InputError("controllers", None, "expected a comma-separated list")
    for n in names:
        base, flags = _split(n)
        if base not in CONTROLLERS and base not in VARIANTS:
            raise InputError("controllers", None, f"unknown controller {n!r}; expected "
                                                    f"{', '.join(CONTROLLERS + tuple(VARIANTS))}, optionally "
                                                    f"with {' and '.join(SUFFIXES)}")
        if base == "open-loop" and "recover" in flags:
            raise InputError("controllers", None, "open-loop has nothing to recover: drop +recover")
        if base == "open-loop" and "adapt" in flags:
            raise InputError("controllers", None, "open-loop predicts nothing to adapt: drop +adapt")
    return names


def resolve_controllers(names, scenario, model=None) -> list[str]:
    """The controllers to compare on `scenario` with the controllers' `model` (None: the scenario's):
    `names` (parsed), each checked against the model before any work, or, for None, every controller
    that can run with it (with the simulated hand: all but mpc)."""
    m = controller_model(None if model is None else str(model), scenario)
    label = str(model) if model is not None else scenario.model
    if names is None:
        return list(available_controllers(m))
    for n in names:
        kind = controller_settings(n, scenario)[0]
        why = controller_unavailable(kind, m)
        if why is not None:
            runnable = ",".join(available_controllers(m))
            raise InputError("controllers", n, f"{why} (the controllers' model for {scenario.name} is {label}); "
                                                 f"drop it (e.g. --controllers {runnable}) or pass --model NN")
    return list(names)


def controller_settings(name: str, scenario, adapt=True) -> tuple[str, dict, bool]:
    """(controller kind, its options, gated) of a compare name like `carrot-paced+gate+recover`
    (`adapt`: the settings of `+adapt`, true for the defaults)."""
    base, flags = _split(name)
    if base in VARIANTS:
        kind, opts = VARIANTS[base]
        opts = dict(opts)
    else:
        kind, opts = base, dict(scenario.controller.options) if base == scenario.controller.type else {}
    if "recover" in flags:
        opts["recover"] = True
    if "adapt" in flags:
        opts["adapt"] = adapt
    return kind, opts, "gate" in flags


def run_compare(scenarios, controllers, trials: int = 10, paths: int = 10, model=None, plan_model=None,
                gate_file=None, hand_noise: float = 0.05, seed: int = 0, plan_time: float | None = None,
                progress=None, rerun: str | None = None, executor=None, plans: dict | None = None,
                drift=None, adapt=None, plan_progress=None, finished: dict | None = None) -> CompareResult:
    """Every controller on every (scenario, plan, trial); see the module docstring.

    `drift`: a `Drift` (or its `STEP:FRACTION[:PARAM,...]` text) every simulated hand undergoes;
    `adapt`: the `+adapt` controllers' settings (a mapping of `AdaptSettings` fields; None: defaults).
    `progress(done, total)` is called after every run, `plan_progress(scenario, k, paths, elapsed,
    budget)` while plan k is made, and with k = paths and None times once the plans are made.
    `finished`: runs already done, {(scenario, controller, path, trial): (figures, tracked positions)},
    taken as they are (a resumed comparison; give their plans in `plans`).

    A stop signal (`handplan.stopping`) ends it between runs: the result holds the runs that
    finished, its table theirs, and `stopped` is set.

    `controllers`: names (`parse_controllers`), or None for every controller that can run with the
    model (`resolve_controllers`); each is checked against the model before anything is planned.
    `model`: "sim", a model file or None (the scenario's); the plans are made here, then every run is a
    task of `executor` (a `handplan.executor.Executor`; None runs them here, one after the other), with
    the same results whichever executor ran them (OMPL takes a seed once per process, so plans repeat only
    in a fresh process: `plans`, {scenario name: [Plan] * paths}, gives them instead). `rerun` (FILE.rrd, spawn, connect[=ADDR]) records every
    run: FILE_<scenario>_<controller>_p<k>_t<j>.rrd, or one named recording per run in a viewer.
    """
    if trials < 1 or paths < 1:
        raise InputError("trials", None, "expected positive counts of trials and paths")
    if not 0 <= hand_noise <= MAX_HAND_NOISE:
        raise InputError("hand_noise", None, f"expected a fraction in [0, {MAX_HAND_NOISE:g}] (every scaled "
                                               f"parameter stays positive), got {hand_noise:g}")
    drift = None if drift is None else parse_drift(drift)
    adapt = True if adapt is None else AdaptSettings.from_options(adapt, "adapt").to_dict()
    if model is not None and not isinstance(model, (str, Path)):
        raise InputError("model", None, "compare takes a model file or sim (workers load it themselves)")
    per_scenario = [resolve_controllers(controllers, sc, model) for sc in scenarios]  # before any work
    total = paths * trials * sum(len(c) for c in per_scenario)
    finished = finished or {}
    done = 0
    out = CompareResult(runs=[], table=[])
    own = executor is None
    executor = get_executor("local", 1) if own else executor
    try:
        with stopping.polled():  # a stop signal ends the comparison between runs
            for sc, controllers in zip(scenarios, per_scenario):
                out.scenarios[sc.name] = sc
                if any("gate" in _split(c)[1] for c in controllers) and not gate_file and sc.gate is None:
                    raise InputError(sc.source, "gate", "a +gate controller needs a gate: the scenario names none "
                                                        "(pass --gate FILE)")
                given = (plans or {}).get(sc.name)
                if given is not None and len(given) != paths:
                    raise InputError("plans", sc.name, f"expected {paths} plans, got {len(given)}")
                made = list(given) if given is not None else [
                    plan(sc, model=plan_model if plan_model is not None else model, seed=sc.planner.seed + k,
                         time=plan_time, gate=None, handle_interrupt=False,
                         progress=None if plan_progress is None else (
                             lambda t, b, k=k, name=sc.name: plan_progress(name, k, paths, t, b)))
                    for k in range(paths)]
                stopping.check()  # a plan cut short by the stop is not run
                out.plans[sc.name] = made
                if plan_progress is not None:
                    plan_progress(sc.name, paths, paths, None, None)  # planned: the runs follow
                for k, p in enumerate(made):
                    out.references[(sc.name, k)] = p.positions
                shared = _TrialSetup(sc, made, None if model is None else str(model),
                                     None if gate_file is None else str(gate_file), hand_noise, seed, rerun, drift,
                                     adapt)
                every = [(name, k, j) for k in range(paths) for j in range(trials) for name in controllers]
                fresh = executor.map(run_trial, [t for t in every if (sc.name, *t) not in finished], shared=shared)
                try:
                    for name, k, j in every:
                        stopping.check()
                        key = (sc.name, name, k, j)
                        fig, positions = finished[key] if key in finished else next(fresh)
                        out.runs.append(fig)
                        out.tracks[key] = positions
                        done += 1
                        if progress is not None:
                            progress(done, total)
                finally:
                    fresh.close()
    except stopping.StopRequested:
        out.stopped = True
    finally:
        if own:
            executor.close()
    out.table = aggregate(out.runs)
    return out


@dataclass
class _TrialSetup:
    """What every run of one scenario shares (sent once per scenario to the executor's workers)."""

    scenario: object
    plans: list
    model: str | None
    gate_file: str | None
    hand_noise: float
    seed: int
    rerun: str | None
    drift: object = None  # a drift.Drift, or None
    adapt: object = True  # the +adapt settings (true: the defaults)


def run_trial(setup: _TrialSetup, task) -> tuple[dict, np.ndarray]:
    """One run: controller `name` on plan k, trial j (its perturbed hand and grasp drawn from
    (seed, k, j), so every controller of a trial meets the same hand). Returns (figures, tracked
    positions)."""
    name, k, j = task
    sc, p = setup.scenario, setup.plans[k]
    rng = np.random.default_rng([setup.seed, k, j])
    base = load_hand(sc.hand)
    params = perturbed_hand(base, setup.hand_noise, rng) if setup.hand_noise > 0 else base
    grasp_seed = int(rng.integers(0, 2**31 - 1))
    kind, opts, gated = controller_settings(name, sc, setup.adapt)
    gate = None
    if gated:
        gate = FailureGate.resolve(setup.gate_file, sc)
    rec = on_step = None
    if setup.rerun:
        label = f"{sc.name}_{name}_p{k}_t{j}"
        rec, on_step = open_track_recording(trial_target(setup.rerun, label), sc, p, label)
    try:
        result, fig = track_scenario(sc, p, kind, model=controller_model(setup.model, sc), gate=gate,
                                     hand_params=params, seed=grasp_seed, options=opts, on_step=on_step,
                                     drift=setup.drift)
        if result.stop == "interrupted":  # a second signal dropped it under way: not a finished run
            stopping.check()
            raise KeyboardInterrupt
        if rec is not None:
            rec.log_tracked_path(result.rows)
    finally:
        if rec is not None:
            rec.close()
    fig.update(controller=name, path=k, trial=j, plan_exact=bool(p.exact), plan_steps=p.steps,
               plan_robust="belief" in (p.stats or {}))
    return fig, result.positions


def aggregate(runs: list[dict]) -> list[dict]:
    rows = []
    keys = []
    for r in runs:
        key = (r["scenario"], r["controller"])
        if key not in keys:
            keys.append(key)
    for sc, ctrl in keys:
        rs = [r for r in runs if r["scenario"] == sc and r["controller"] == ctrl]

        def med(name):
            v = np.array([r.get(name, math.nan) for r in rs], dtype=float)
            v = v[np.isfinite(v)]
            return float(np.median(v)) if len(v) else math.nan

        rows.append({
            "scenario": sc, "controller": ctrl, "runs": len(rs),
            "rmse_time_mm": med("rmse_time_mm"), "rmse_nearest_mm": med("rmse_nearest_mm"),
            "goal_error_mm": med("goal_error_mm"),
            "success_pct": 100.0 * np.mean([r["success"] for r in rs]),
            "reached_pct": 100.0 * np.mean([r["reached"] for r in rs]),
            "drops": int(sum(r["dropped"] for r in rs)),
            "hand_stops": int(sum(r["stop"] == "hand_stopped" for r in rs)),  # actuator or load limit, faults
            "steps_mean": float(np.mean([r["steps"] for r in rs])),
            "compute_mean_ms": float(np.nanmean([r["compute_mean_ms"] for r in rs])),
            "compute_max_ms": float(np.nanmax([r["compute_max_ms"] for r in rs])),
            "fallbacks": int(sum(r["fallbacks"] for r in rs)),
            "pred_error_mm": med("pred_error_mm"), "pred_error_after_drift_mm": med("pred_error_after_drift_mm"),
            # NaN for a controller that does not adapt
            "reidentifications": float(sum(r["reidentifications"] for r in rs)) if all(
                "reidentifications" in r for r in rs) else math.nan,
        })
    return rows


def format_markdown(table: list[dict]) -> str:
    columns = TABLE_COLUMNS[:-2] + tuple(c for c in OPTIONAL_COLUMNS if any(
        isinstance(r.get(c[0]), (int, float)) and math.isfinite(r[c[0]]) for r in table)) + TABLE_COLUMNS[-2:]
    head = "| " + " | ".join(t for _, t, _ in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    lines = [head, sep]
    for row in table:
        cells = []
        for key, _, fmt in columns:
            v = row.get(key, math.nan)
            cells.append("n/a" if isinstance(v, float) and not math.isfinite(v) else fmt.format(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def format_csv(table: list[dict]) -> str:
    """One row per (scenario, controller); a figure a row does not have (re-ids of a controller
    without adaptation, ...) is an empty cell."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(table[0]) if table else [k for k, _, _ in TABLE_COLUMNS])
    w.writeheader()
    for row in table:
        w.writerow({k: "" if isinstance(v, float) and not math.isfinite(v) else v for k, v in row.items()})
    return buf.getvalue()


def write_outputs(result: CompareResult, out_dir, stem: str = "compare") -> dict[str, str]:
    """compare.md, compare.csv, compare.json and compare.png under out_dir; returns the paths."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(str(out), None, f"cannot create the output folder: {exc.strerror}") from None
    paths = {k: out / f"{stem}.{k}" for k in ("md", "csv", "json", "png")}
    atomic_write(paths["md"], lambda f: f.write(format_markdown(result.table).encode()))
    atomic_write(paths["csv"], lambda f: f.write(format_csv(result.table).encode()))
    doc = {"format": "handplan-compare", "version": 1, "table": result.table, "runs": result.runs}
    atomic_write(paths["json"], lambda f: f.write(json.dumps(finite(doc), default=summary_default).encode()))
    plot_tracks(result, paths["png"])
    return {k: str(v) for k, v in paths.items()}


#: about how long one run of each controller takes with one worker (s): plans of about 250 steps
#: (cyl35_pocket) on this project's shared 2-core machine, where 300 runs of carrot, mppi and open-loop
#: took about 20 min on 2 workers; `mpc` taken as slow as mppi. What `cost_line` foretells
SECONDS_PER_RUN = {"open-loop": 0.5, "carrot": 9.0, "mppi": 14.0, "mpc": 14.0}


def cost_line(scenarios, chosen, paths: int, trials: int, workers: int, plan_time: float | None,
              finished: int = 0, plans: dict | None = None) -> str:
    """What a comparison will cost, said before it starts: its runs, its plans, about how long."""
    runs = sum(len(c) for c in chosen) * paths * trials
    sizes = {len(c) for c in chosen}
    shape = (f"{_count(len(scenarios), 'scenario')} x {_count(len(chosen[0]), 'controller')}" if len(sizes) == 1
             else f"{_count(sum(sizes), 'scenario x controller pair')}")
    shape += f" x {_count(paths, 'path')} x {_count(trials, 'trial')}"
    one_each = sum(SECONDS_PER_RUN.get(_kind(n), max(SECONDS_PER_RUN.values())) for c in chosen for n in c)
    run_s = one_each * paths * trials * (runs - finished) / max(runs, 1) / max(workers, 1)
    to_plan = [sc for sc in scenarios if sc.name not in (plans or {})]
    budgets = sorted({float(plan_time if plan_time is not None else sc.planner.time) for sc in to_plan})
    resumed = f", {finished} already finished" if finished else ""
    planning = (f", after planning {_count(paths * len(to_plan), 'path')} (up to "
                f"{'/'.join(f'{b:g}' for b in budgets)} s each)" if to_plan else "")
    more = "" if workers > 1 else "; --workers 2 shares them over 2 processes"
    return (f"compare: {_count(runs, 'run')} ({shape}{resumed}): about {_duration(run_s)} with "
            f"{_count(workers, 'worker')}{planning}{more}")


def _kind(name: str) -> str:
    base = _split(name)[0]
    return VARIANTS.get(base, (base,))[0]


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'s' if n != 1 else ''}"


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{max(seconds, 1):.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


#: what a stopped comparison keeps beside its tables, so the same command resumes it
RESUME_FILE = "compare_resume.json"
RESUME_FORMAT = "handplan-compare-resume"
RESUME_MAX_BYTES = 256 << 20  # every run's tracked path: a few MB per hundred runs


def _plain(v):
    """`v` as JSON reads it back (tuples as lists, NaN as None)."""
    return json.loads(json.dumps(finite(v), default=summary_default))


def save_resume(result: CompareResult, path, key: dict) -> None:
    """The plans and finished runs of a stopped comparison, with the `key` (the arguments that
    decide its runs) a resuming call must match."""
    runs = [[r["scenario"], r["controller"], r["path"], r["trial"], r,
             result.tracks[(r["scenario"], r["controller"], r["path"], r["trial"])]]
            for r in result.runs if r["scenario"] in result.plans]
    doc = {"format": RESUME_FORMAT, "version": 1, "key": _plain(key),
           "plans": {name: [p.to_dict() for p in ps] for name, ps in result.plans.items()}, "runs": runs}
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(str(path), None, f"cannot create the output folder: {exc.strerror}") from None
    atomic_write(path, lambda f: f.write(json.dumps(finite(doc), default=summary_default).encode()))


def load_resume(path, key: dict) -> tuple[dict, dict]:
    """(plans, finished runs) of a stopped comparison for `run_compare`; InputError when it was
    made with other arguments or is not such a file."""
    src = str(path)
    try:
        doc = json.loads(read_text(path, max_bytes=RESUME_MAX_BYTES, what="compare resume file"))
    except ValueError as exc:
        raise InputError(src, None, f"not valid JSON ({exc}); delete it to start over") from None
    if not isinstance(doc, dict) or doc.get("format") != RESUME_FORMAT or doc.get("version") != 1:
        raise InputError(src, "format", f"expected a {RESUME_FORMAT} version 1 file; delete it to start over")
    if doc.get("key") != _plain(key):
        differ = sorted(k for k in set(doc.get("key") or {}) | set(_plain(key))
                        if (doc.get("key") or {}).get(k) != _plain(key).get(k))
        raise InputError(src, None, f"a stopped comparison with other arguments ({', '.join(differ)}) is here: "
                                    "rerun it with the same ones to resume it, or delete this file to start over")
    plans = {name: [Plan.from_dict(d, src) for d in ps] for name, ps in doc["plans"].items()}
    finished = {}
    for sc, ctrl, k, j, fig, positions in doc["runs"]:
        fig = {f: math.nan if v is None else v for f, v in fig.items()}  # NaN travels as null
        finished[(sc, ctrl, k, j)] = fig, np.array(positions, dtype=float).reshape(-1, 2)
    return plans, finished


#: room (mm) around the paths in the plot, beyond the object's own size, so the walls it meets show
PLOT_MARGIN = 6.0


def controller_label(row: dict) -> str:
    """A controller's key figures from its table row, as its legend entry names them: success rate,
    tracking RMSE against the plan in time and to the nearest point of the path, drops."""
    def mm(key):
        v = row.get(key, math.nan)
        return f"{v:.2f}" if isinstance(v, (int, float)) and math.isfinite(v) else "n/a"

    return (f"{row['controller']}: success {row['success_pct']:.0f}% of {row['runs']}, drops {row['drops']}\n"
            f"RMSE {mm('rmse_time_mm')} mm (nearest {mm('rmse_nearest_mm')} mm)")


def plot_tracks(result: CompareResult, out_png) -> None:
    """Write `tracks_figure(result)` as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = tracks_figure(result)
    try:
        atomic_write(out_png, lambda f: fig.savefig(f, format="png", dpi=110))
    finally:
        plt.close(fig)


def tracks_figure(result: CompareResult):
    """A matplotlib Figure: one row of panels per scenario, one panel per controller (the same axes along a row, so
    the panels compare at a glance and no controller hides another): the obstacles, the start,
    the goal region with the object's outline at the goal, the plans (dashed) and every trial
    as a thin line in the controller's colour ending in a dot (success) or a cross (failed).
    Each panel's legend gives the controller's success rate, RMSE and drops from the table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Polygon

    names = list(result.scenarios)
    controllers = list(dict.fromkeys(k[1] for k in result.tracks)) or ["-"]
    colours = {c: plt.cm.tab10(i % 10) for i, c in enumerate(controllers)}
    rows_of = {(r["scenario"], r["controller"]): r for r in result.table}
    success = {(r["scenario"], r["controller"], r["path"], r["trial"]): bool(r["success"]) for r in result.runs}
    n_rows, n_cols = max(len(names), 1), len(controllers)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(4.8 * n_cols, 5.6 * n_rows), squeeze=False)
    for r, name in enumerate(names):
        sc = result.scenarios[name]
        refs = [ref for (sn, _), ref in sorted(result.references.items(), key=lambda kv: kv[0][1]) if sn == name]
        try:
            profile = sc.profile()
        except InputError:
            profile = None
        lo, hi = _plot_bounds(sc, refs, [t for (sn, *_), t in result.tracks.items() if sn == name],
                              profile.bounding_radius if profile is not None else 0.0)
        for c, ctrl in enumerate(controllers):
            ax = axes[r, c]
            for n_ob, ob in enumerate(sc.obstacles):
                ax.add_patch(Polygon(ob.polygon, closed=True, facecolor="0.75", edgecolor="0.35", hatch="//",
                                     lw=0.8, label="obstacle" if n_ob == 0 else None, zorder=1))
            g = sc.goal
            ax.add_patch(Circle(g.position, g.tolerance, facecolor="tab:green", alpha=0.35, edgecolor="darkgreen",
                                label=f"goal (within {g.tolerance:g} mm)", zorder=2))
            if profile is not None:
                outline = profile.transformed(g.position[0], g.position[1], g.angle or 0.0)
                ax.add_patch(Polygon(outline, closed=True, fill=False, ls=":", edgecolor="darkgreen", lw=1.0,
                                     label="object at the goal", zorder=2))
            for k, ref in enumerate(refs):
                ax.plot(ref[:, 0], ref[:, 1], color="k", ls="--", lw=1.0, alpha=0.7,
                        label="plan" if k == 0 else None, zorder=3)
            if refs:
                ax.plot(*refs[0][0, :2], marker="*", ms=13, color="gold", mec="k", ls="none", label="start",
                        zorder=6)
            tracks = sorted((key, t) for key, t in result.tracks.items() if key[0] == name and key[1] == ctrl)
            row = rows_of.get((name, ctrl))
            for n_tr, (key, tr) in enumerate(tracks):
                label = (controller_label(row) if row else ctrl) if n_tr == 0 else None
                ax.plot(tr[:, 0], tr[:, 1], color=colours[ctrl], lw=0.8, alpha=0.75, label=label, zorder=4)
                end = tr[np.isfinite(tr).all(axis=1)]
                if len(end):
                    ok = success.get(key, False)
                    ax.plot(*end[-1], marker="o" if ok else "x", ms=5 if ok else 6, mew=1.5, ls="none",
                            color=colours[ctrl], mec="k" if ok else colours[ctrl], zorder=5)
            handles, _ = ax.get_legend_handles_labels()
            handles.sort(key=lambda h: h.get_label() != (controller_label(row) if row else ctrl))  # its figures first
            handles += [Line2D([], [], marker="o", color="0.4", mec="k", ls="none", label="trial end: success"),
                        Line2D([], [], marker="x", color="0.4", mew=1.5, ls="none", label="trial end: failed")]
            # below the panel: over it, the legend would hide the paths it explains
            ax.legend(handles=handles, fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2,
                      frameon=False)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_aspect("equal", adjustable="box")
            ax.set_title(f"{name}: {ctrl} ({len(tracks)} trials)", fontsize=9)
            ax.set_xlabel("x (mm, hand frame)")
            ax.set_ylabel("y (mm)")
            ax.grid(alpha=0.25)
    fig.tight_layout()
    _fit_contents(fig)
    return fig


def _fit_contents(fig, pad_in: float = 0.1) -> None:
    """Grow the figure until every title and legend is inside it: a long scenario or controller name,
    or one panel whose legend is wider than the panel, would otherwise be cut at the edges."""
    for _ in range(3):
        fig.canvas.draw()
        box = fig.get_tightbbox(fig.canvas.get_renderer())  # inches
        w, h = fig.get_size_inches()
        over_x = max(0.0, -box.x0) + max(0.0, box.x1 - w)
        over_y = max(0.0, -box.y0) + max(0.0, box.y1 - h)
        if over_x <= 0 and over_y <= 0:
            return
        fig.set_size_inches(w + over_x + 2 * pad_in * (over_x > 0), h + over_y + 2 * pad_in * (over_y > 0))
        fig.tight_layout()


def _plot_bounds(sc, refs, tracks, object_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis limits holding the paths, the start and the goal with the object around them, plus the
    part of every obstacle within reach of the object."""
    pts = [np.atleast_2d(sc.goal.position)] + [r[:, :2] for r in refs] + [t[:, :2] for t in tracks]
    pts = np.vstack(pts)
    pts = pts[np.isfinite(pts).all(axis=1)]
    reach = object_radius + PLOT_MARGIN
    lo, hi = pts.min(axis=0) - reach, pts.max(axis=0) + reach
    ws_lo = np.array([sc.workspace.x[0], sc.workspace.y[0]])
    ws_hi = np.array([sc.workspace.x[1], sc.workspace.y[1]])
    return np.maximum(lo, ws_lo - reach), np.minimum(hi, ws_hi + reach)
