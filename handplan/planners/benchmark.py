"""Benchmark planners on one scenario with OMPL's own `Benchmark`.

`run_benchmark` builds the problem once (the scenario's start, the model,
the propagator), hands OMPL's `ompl.tools.Benchmark` the planners (OMPL's
RRT, KPIECE1, EST and handplan's SST) and lets it run each N times. The log
it writes is OMPL's benchmark log format, so `ompl_benchmark_statistics.py`
(shipped with the ompl wheel as `ompl.tools.readBenchmarkLog`) turns it
into the SQLite database Planner Arena reads. The summary table (success
rate, median solve time, median path length) comes from the same runs.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import statistics
from pathlib import Path

from handplan.errors import InputError

DEFAULT_PLANNERS = ("rrt", "kpiece", "est", "sst")


def parse_planners(text: str | None) -> tuple[str, ...]:
    from handplan.planners.core import PLANNERS

    if not text:
        return DEFAULT_PLANNERS
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [n for n in names if n not in PLANNERS]
    if bad or not names:
        raise InputError("--planners", None, f"unknown planner {bad[0] if bad else text!r}; expected a comma-separated "
                                             f"list of {', '.join(PLANNERS)}")
    return names


def run_benchmark(scenario, model=None, planners=DEFAULT_PLANNERS, runs: int = 10, time: float | None = None,
                  log: str | Path | None = None, seed: int | None = None, options: dict | None = None,
                  progress=None) -> dict:
    """Run each planner `runs` times; write OMPL's benchmark log to `log`; return the summary.

    Summary: {"scenario", "model", "time_budget", "runs", "log", "planners": {name: {"runs", "success_rate",
    "median_time", "median_time_solved", "median_length", "median_goal_error", "times": [...]}}}.
    progress(done, total) is called after every run.
    """
    from ompl._ompl import tools as ot

    from handplan.planners.core import PLANNERS, _resolve, build_problem
    from handplan.planners.problem import OmplSetup, seed_ompl

    sc = _resolve(scenario)
    if runs < 1:
        raise InputError("--runs", None, f"expected a positive count, got {runs}")
    spec = sc.planner
    if time is not None:
        if not time > 0:
            raise InputError("--time", None, f"expected a positive number of seconds, got {time}")
        spec = dataclasses.replace(spec, time=float(time))
    if seed is not None:
        spec = dataclasses.replace(spec, seed=int(seed))
    for name in planners:
        if name not in PLANNERS:
            raise InputError("--planners", None, f"unknown planner {name!r}")
    problem, label = build_problem(sc, model, planner_spec=spec, options=options)
    seed_ompl(spec.seed)
    setup = OmplSetup(problem)
    records: dict[str, list[dict]] = {PLANNERS[n]: [] for n in planners}
    total = runs * len(planners)
    done = [0]
    try:
        bench = ot.Benchmark(setup.ss, sc.name)
        bench.addExperimentParameter("scenario", "STRING", sc.name)
        bench.addExperimentParameter("object", "STRING", problem.profile.name)
        bench.addExperimentParameter("model", "STRING", str(label).replace(" ", "_"))
        bench.addExperimentParameter("controls", "STRING", spec.controls)
        planner_objs = []
        for name in planners:
            pl = setup.make_planner(name)
            planner_objs.append(pl)
            bench.addPlanner(pl)

        counters = {}

        def snapshot() -> dict:
            ad = problem.adapter
            return {"propagations": problem.propagations, "propagate_seconds": problem.propagate_seconds,
                    "model_calls": ad.calls, "lookahead_steps": ad.lookahead_steps, "restores": ad.restores}

        def pre_run(planner):
            problem.reset()
            setup.configure_for(_short(planner.getName()))
            counters.update(snapshot())

        def post_run(planner, run):
            # OMPL's keys carry their type ("time REAL"): keep the name only
            props = {_strip_type(k): v for k, v in run.to_dict().items()}
            now = snapshot()
            props.update({f"handplan {k}": now[k] - counters.get(k, 0) for k in now})
            records.setdefault(planner.getName(), []).append(props)
            done[0] += 1
            if progress is not None:
                progress(done[0], total)

        bench.setPreRunEvent(pre_run)
        bench.setPostRunEvent(post_run)
        request = ot.Request(float(spec.time), 4096.0, int(runs), 0.05, False, False, False)
        bench.benchmark(request)
        if log is not None:
            log = Path(log)
            log.parent.mkdir(parents=True, exist_ok=True)
            bench.saveResultsToFile(str(log))
        del bench, planner_objs, request
    finally:
        setup.close()
        del setup
        gc.collect()
    return {
        "scenario": sc.name, "model": label, "time_budget": float(spec.time), "runs": runs,
        "log": None if log is None else str(log),
        "planners": {_short(name): summarize(rows, float(spec.time)) for name, rows in records.items()},
    }


_TYPES = {"BOOLEAN", "INTEGER", "REAL", "ENUM", "STRING", "VARCHAR(128)", "TEXT"}


def _strip_type(key: str) -> str:
    head, _, last = key.rpartition(" ")
    return head if head and last in _TYPES else key


def _short(ompl_name: str) -> str:
    from handplan.planners.core import PLANNERS

    for k, v in PLANNERS.items():
        if v == ompl_name:
            return k
    return ompl_name.lower()


def _num(row: dict, key: str) -> float:
    v = row.get(key)
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f


def summarize(rows: list[dict], budget: float) -> dict:
    """Success rate, median times and path length of one planner's benchmark runs."""
    times, solved_times, lengths, errors = [], [], [], []
    ok = 0
    for r in rows:
        t = _num(r, "time")
        solved = str(r.get("solved", "0")).strip() in ("1", "true", "True")
        approx = str(r.get("approximate solution", "0")).strip() in ("1", "true", "True")
        exact = solved and not approx
        ok += exact
        times.append(t if exact else max(t, budget))
        if exact:
            solved_times.append(t)
            lengths.append(_num(r, "solution length"))
        else:
            errors.append(_num(r, "solution difference"))
    med = (lambda xs: float(statistics.median(xs)) if xs else None)
    work = {k: sum(_num(r, f"handplan {k}") for r in rows)
            for k in ("propagations", "propagate_seconds", "model_calls", "lookahead_steps", "restores")}
    return {
        "runs": len(rows), "success_rate": ok / len(rows) if rows else 0.0,
        "median_time": med(times), "median_time_solved": med(solved_times),
        "median_length": med([x for x in lengths if math.isfinite(x)]),
        "median_miss_mm": med([x for x in errors if math.isfinite(x)]),
        "times": [round(t, 4) for t in times],
        "work": work,
        "us_per_propagation": (1e6 * work["propagate_seconds"] / work["propagations"]) if work["propagations"] else None,
    }


def format_table(summary: dict) -> str:
    lines = [f"benchmark {summary['scenario']} (model {summary['model']}, {summary['runs']} runs per planner, "
             f"{summary['time_budget']:g} s budget)",
             f"  {'planner':8s} {'success':>8s} {'median time':>12s} {'median time (solved)':>21s} "
             f"{'median length':>14s}"]
    for name, s in summary["planners"].items():
        mt = "-" if s["median_time"] is None else f"{s['median_time']:.2f} s"
        ms = "-" if s["median_time_solved"] is None else f"{s['median_time_solved']:.2f} s"
        ml = "-" if s["median_length"] is None else f"{s['median_length']:.1f} mm"
        lines.append(f"  {name:8s} {100 * s['success_rate']:7.0f}% {mt:>12s} {ms:>21s} {ml:>14s}")
    if summary.get("log"):
        lines.append(f"OMPL benchmark log: {summary['log']} (`ompl_benchmark_statistics {summary['log']} -d "
                     f"results.db` makes the database Planner Arena reads)")
    return "\n".join(lines)
