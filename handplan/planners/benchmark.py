"""Benchmark planners on one scenario: OMPL's benchmark runs, one task each on an executor.

Every run (planner, run index, seed) is one task of a `handplan.executor`
executor (in this process, a local process pool or Ray: `plan --benchmark
--executor local|ray[=ADDRESS] --workers K`). A task plans in a fresh Python
process that runs OMPL's `ompl.tools.Benchmark` for that single run, because
OMPL takes a seed only once per process, before it draws any number: only a
fresh process makes run k's seed (the scenario's seed, or --seed, plus k)
the seed it planned with (OMPL's generators and the problem's own). The parent merges the per-run logs into one log in
OMPL's benchmark log format (one experiment, every planner with its runs in
run order), so `ompl_benchmark_statistics.py` (shipped with the ompl wheel
as `ompl.tools.readBenchmarkLog`) turns it into the SQLite database Planner
Arena reads. Besides OMPL's own, the log has the experiment properties
executor, workers and hosts, and a `seed` column per run. The summary table
(success rate, median solve time, median path length) comes from the same
runs.

The same results whichever executor, as far as planning is deterministic:
the same runs, planners and seeds and the same log structure always; for a
run that ends on a solution before its time budget, the same plan (solution
length, segments, graph size), since its process was seeded alike. What
depends on the machine stays so: times, memory, and where the budget ends a
run (timeouts, approximate solutions), how far it got. The fresh process
costs about 0.4 s per run. The model travels as its file name: on a Ray
cluster every node needs the file at that path.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time as _time
from pathlib import Path

from handplan.errors import HandplanError, InputError
from handplan.executor import call_captured, get_executor, reraise_captured
from handplan.outputs import atomic_write, save_or_keep
from handplan.planners.core import PLANNERS, _resolve, build_problem
from handplan.planners.problem import OmplSetup, seed_ompl

DEFAULT_PLANNERS = ("rrt", "kpiece", "est", "sst")
MEMORY_MB = 4096.0  # OMPL's memory limit per run, as before


def parse_planners(text: str | None) -> tuple[str, ...]:
    if not text:
        return DEFAULT_PLANNERS
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [n for n in names if n not in PLANNERS]
    if bad or not names:
        raise InputError("planners", None, f"unknown planner {bad[0] if bad else text!r}; expected a comma-separated "
                                             f"list of {', '.join(PLANNERS)}")
    return names


@dataclasses.dataclass(frozen=True)
class BenchmarkTask:
    """One run: `planner` (short name), its run index and the seed its process plans with."""

    planner: str
    run: int
    seed: int


@dataclasses.dataclass
class BenchmarkJob:
    """What every run of a benchmark shares (sent once per map to the executor's workers)."""

    scenario: object  # a resolved Scenario
    model: str | None  # None (the scenario's), "sim" or a model file
    spec: object  # the PlannerSpec, time budget and base seed applied
    planners: tuple[str, ...]
    runs: int
    options: dict | None
    label: str  # the model's label
    object_name: str

    def tasks(self) -> list[BenchmarkTask]:
        """Run-major order (run 0 of every planner, then run 1...), so that every planner meets the
        machine's load alike; the log groups them by planner."""
        return [BenchmarkTask(name, k, int(self.spec.seed) + k) for k in range(self.runs) for name in self.planners]


def prepare_benchmark(scenario, model=None, planners=DEFAULT_PLANNERS, runs: int = 10, time: float | None = None,
                      seed: int | None = None, options: dict | None = None,
                      controls: str | None = None) -> BenchmarkJob:
    """Check the input and build the problem once here, so that a bad model or start fails before any
    worker starts."""
    sc = _resolve(scenario)
    if runs < 1:
        raise InputError("runs", None, f"expected a positive count, got {runs}")
    spec = sc.planner
    if time is not None:
        if not time > 0:
            raise InputError("time", None, f"expected a positive number of seconds, got {time}")
        spec = dataclasses.replace(spec, time=float(time))
    if seed is not None:
        spec = dataclasses.replace(spec, seed=int(seed))
    if controls is not None:
        if controls not in ("discrete", "continuous"):
            raise InputError("controls", None, f"expected discrete or continuous, got {controls!r}")
        spec = dataclasses.replace(spec, controls=controls)
    planners = tuple(planners)
    if not planners:
        raise InputError("planners", None, "expected at least one planner")
    for name in planners:
        if name not in PLANNERS:
            raise InputError("planners", None, f"unknown planner {name!r}; expected one of {', '.join(PLANNERS)}")
    if model is not None and not isinstance(model, (str, Path)):
        raise InputError("model", None, "the benchmark plans every run in a fresh process: pass a model file or sim, "
                                        "not a model object")
    model = None if model is None else str(model)
    problem, label = build_problem(sc, model, planner_spec=spec, options=options)
    job = BenchmarkJob(sc, model, spec, planners, int(runs), dict(options) if options else None, str(label),
                       problem.profile.name)
    del problem
    gc.collect()
    return job


def run_benchmark(scenario, model=None, planners=DEFAULT_PLANNERS, runs: int = 10, time: float | None = None,
                  log: str | Path | None = None, seed: int | None = None, options: dict | None = None,
                  progress=None, executor=None, controls: str | None = None) -> dict:
    """Run each planner `runs` times; write OMPL's benchmark log to `log`; return the summary.

    `executor`: a `handplan.executor.Executor` (None: the runs one after another from this process,
    each still in its own fresh process). See `run_prepared` for the summary.
    """
    job = prepare_benchmark(scenario, model, planners, runs, time, seed, options, controls)
    return run_prepared(job, executor=executor, log=log, progress=progress)


def run_prepared(job: BenchmarkJob, executor=None, log: str | Path | None = None, progress=None) -> dict:
    """The runs of `job` on `executor`; writes the merged OMPL log to `log` and returns the summary.

    Summary: {"scenario", "model", "time_budget", "runs", "seed", "executor", "workers", "log", "planners":
    {name: {"runs", "success_rate", "median_time", "median_time_solved", "median_length", "median_miss_mm",
    "times": [...], "seeds": [...], "work", "us_per_propagation"}}}.
    progress(done, total) is called after every run.
    """
    tasks = job.tasks()
    own = executor is None
    ex = get_executor("local", 1) if own else executor
    results: dict[tuple[str, int], dict] = {}
    started = _time.strftime("%Y-%m-%d %H:%M:%S")
    t0 = _time.perf_counter()
    try:
        for done, (task, res) in enumerate(zip(tasks, ex.map(run_task, tasks, shared=job)), start=1):
            results[(task.planner, task.run)] = res
            if progress is not None:
                progress(done, len(tasks))
        executor_name, workers = str(ex.spec), ex.workers
    finally:
        if own:
            ex.close()
    seconds = _time.perf_counter() - t0
    if log is not None:
        text = merge_logs(job, results, executor_name, workers, started, seconds).encode()
        save_or_keep(log, lambda path: atomic_write(path, lambda f: f.write(text)), "log")
    budget = float(job.spec.time)
    planners = {}
    for name in job.planners:
        rows = [results[(name, k)]["props"] for k in range(job.runs)]
        planners[name] = dict(summarize(rows, budget), seeds=[int(r["seed"]) for r in rows])
    return {
        "scenario": job.scenario.name, "model": job.label, "time_budget": budget, "runs": job.runs,
        "seed": int(job.spec.seed), "executor": executor_name, "workers": workers,
        "log": None if log is None else str(log), "planners": planners,
    }


# ---------------------------------------------------------------------------- one run (a task)

_CHILD = ("import sys; from handplan.planners.benchmark import _child_main; "
          "_child_main(int(sys.argv[1]))")


def run_task(job: BenchmarkJob, task: BenchmarkTask) -> dict:
    """One benchmark run, planned in a fresh Python process seeded with `task.seed` (see the module
    docstring). Returns {"log": that run's OMPL log text, "props": its run properties by name (OMPL's
    and handplan's counters, and the seed), "seeded": whether the seed took effect}."""
    # the child imports what this process imports (a spawned pool worker's path is not in the environment)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    # planning stops at the budget; the margin covers start-up and OMPL's setup checks
    limit = 2.0 * float(job.spec.time) + 120.0
    # unnamed files: nothing is left behind, even when this worker is killed while its child plans
    with tempfile.TemporaryFile() as inp, tempfile.TemporaryFile() as out, tempfile.TemporaryFile("w+") as err:
        pickle.dump((job, task), inp)
        inp.seek(0)
        try:
            proc = subprocess.run([sys.executable, "-c", _CHILD, str(out.fileno())], stdin=inp,
                                  stdout=subprocess.DEVNULL, stderr=err, pass_fds=(out.fileno(),), env=env,
                                  timeout=limit)
        except subprocess.TimeoutExpired:
            raise HandplanError(f"benchmark run {task.run} of {task.planner} (seed {task.seed}) did not finish "
                                f"within {limit:g} s") from None
        out.seek(0)
        data = out.read()
        if not data:
            err.seek(0)
            lines = [ln for ln in err.read().splitlines() if ln.strip()]
            raise RuntimeError(f"benchmark run {task.run} of {task.planner} (seed {task.seed}): its planning process "
                               f"exited with status {proc.returncode}: {lines[-1] if lines else 'no message'}")
    outcome = pickle.loads(data)
    if outcome.error is not None:
        reraise_captured(outcome.error, task.run)
    return outcome.value


def _child_main(out_fd: int) -> None:
    """Entry point of the fresh process: the pickled (job, task) on stdin, its outcome (value or error,
    as the executor's workers send them) to the file descriptor `out_fd`."""
    job, task = pickle.load(sys.stdin.buffer)
    outcome = call_captured(_one_run, job, task, True)
    with os.fdopen(out_fd, "wb") as f:
        pickle.dump(outcome, f)


def _one_run(job: BenchmarkJob, task: BenchmarkTask) -> dict:
    """OMPL's Benchmark for a single run of one planner, in this (fresh) process."""
    from ompl._ompl import tools as ot

    # the run's seed drives OMPL's generators and the problem's own (steering, goal samples, SST)
    spec = dataclasses.replace(job.spec, seed=task.seed)
    problem, _ = build_problem(job.scenario, job.model, planner_spec=spec, options=job.options)
    seeded = seed_ompl(task.seed)
    setup = OmplSetup(problem)
    props: dict = {}
    try:
        bench = ot.Benchmark(setup.ss, job.scenario.name)
        planner = setup.make_planner(task.planner)
        bench.addPlanner(planner)
        counters = {}

        def snapshot() -> dict:
            ad = problem.adapter
            return {"propagations": problem.propagations, "propagate_seconds": problem.propagate_seconds,
                    "model_calls": ad.calls, "lookahead_steps": ad.lookahead_steps, "restores": ad.restores}

        def pre_run(pl):
            problem.reset()
            setup.configure_for(task.planner)
            counters.update(snapshot())

        def post_run(pl, run):
            # OMPL's keys carry their type ("time REAL"): keep the name only
            props.update({_strip_type(k): v for k, v in run.to_dict().items()})
            now = snapshot()
            props.update({f"handplan {k}": now[k] - counters.get(k, 0) for k in now})

        bench.setPreRunEvent(pre_run)
        bench.setPostRunEvent(post_run)
        request = ot.Request(float(spec.time), MEMORY_MB, 1, 0.05, False, False, False)
        bench.benchmark(request)
        with tempfile.TemporaryDirectory(prefix="handplan-benchmark-") as tmp:
            path = Path(tmp) / "run.log"
            bench.saveResultsToFile(str(path))
            text = path.read_text()
        del bench, planner, request
    finally:
        setup.close()
        gc.collect()
    props["seed"] = task.seed
    return {"log": text, "props": props, "seeded": seeded}


# ---------------------------------------------------------------------------- OMPL's log format

def parse_log(text: str) -> dict:
    """The parts of an OMPL benchmark log (as `Benchmark.saveResultsToFile` writes it, without progress
    data): header values, the setup and host blocks, enums and the planners with their runs."""
    lines = text.splitlines()
    pos = [0]

    def take() -> str:
        if pos[0] >= len(lines):
            raise ValueError("OMPL benchmark log: unexpected end")
        pos[0] += 1
        return lines[pos[0] - 1]

    def count(line: str, ending: str) -> int:
        head, _, tail = line.partition(" ")
        if not head.isdigit() or tail != ending:
            raise ValueError(f"OMPL benchmark log: expected 'N {ending}', got {line!r}")
        return int(head)

    def block() -> str | None:
        if pos[0] >= len(lines) or lines[pos[0]] != "<<<|":
            return None
        take()
        body = []
        while (line := take()) != "|>>>":
            body.append(line)
        return "".join(f"{ln}\n" for ln in body)

    def prefixed(prefix: str) -> str:
        line = take()
        if not line.startswith(prefix):
            raise ValueError(f"OMPL benchmark log: expected {prefix!r}, got {line!r}")
        return line[len(prefix):]

    def suffixed(suffix: str) -> str:
        line = take()
        if not line.endswith(suffix):
            raise ValueError(f"OMPL benchmark log: expected '... {suffix}', got {line!r}")
        return line[:-len(suffix)]

    out: dict = {"version": take(), "experiment": prefixed("Experiment ")}
    n = count(take(), "experiment properties")
    out["properties"] = [take() for _ in range(n)]
    out["host"] = prefixed("Running on ")
    out["started"] = prefixed("Starting at ")
    out["setup"] = block()
    out["cpuinfo"] = block()
    out["seed"] = suffixed(" is the random seed")
    out["time_limit"] = suffixed(" seconds per run")
    out["memory_limit"] = suffixed(" MB per run")
    runs_line = take()
    if runs_line.endswith(" runs per planner"):
        out["runs"] = int(runs_line.split()[0])
        runs_line = take()
    out["total_time"] = runs_line.removesuffix(" seconds spent to collect the data")
    line = take()
    out["enums"] = []
    if line.endswith((" enum type", " enum types")):
        out["enums"] = [take() for _ in range(int(line.split()[0]))]
        line = take()
    planners = []
    for _ in range(count(line, "planners")):
        name = take()
        common = [take() for _ in range(count(take(), "common properties"))]
        props = [take() for _ in range(count(take(), "properties for each run"))]
        rows = [take().split("; ")[:-1] for _ in range(count(take(), "runs"))]
        if take() != ".":
            raise ValueError(f"OMPL benchmark log: planner {name}: expected '.' (progress data is not supported)")
        planners.append({"name": name, "common": common, "properties": props, "rows": rows})
    out["planners"] = planners
    return out


def merge_logs(job: BenchmarkJob, results: dict, executor: str, workers: int, started: str, seconds: float) -> str:
    """One OMPL benchmark log of every run in `results` ({(planner, run): run_task's result}): the header
    of run 0 of the first planner, each planner's runs in run order with a `seed` column added."""
    logs = {key: parse_log(res["log"]) for key, res in results.items()}
    first = logs[(job.planners[0], 0)]
    hosts = sorted({lg["host"] for lg in logs.values()})
    spec = job.spec
    exp_props = {
        "scenario STRING": job.scenario.name, "object STRING": job.object_name,
        "model STRING": job.label.replace(" ", "_"), "controls STRING": spec.controls,
        "executor STRING": executor, "workers INTEGER": str(workers), "hosts STRING": ",".join(hosts),
    }
    out = [first["version"], f"Experiment {first['experiment']}", f"{len(exp_props)} experiment properties"]
    out += [f"{k} = {v}" for k, v in sorted(exp_props.items())]  # OMPL writes them sorted by name
    out += [f"Running on {first['host']}", f"Starting at {started}"]
    for text in (first["setup"], first["cpuinfo"]):
        if text is not None:
            out += ["<<<|", *text.splitlines(), "|>>>"]
    out += [f"{first['seed']} is the random seed", f"{first['time_limit']} seconds per run",
            f"{first['memory_limit']} MB per run", f"{job.runs} runs per planner",
            f"{seconds:g} seconds spent to collect the data"]
    if first["enums"]:
        out += [f"{len(first['enums'])} enum type{'s' if len(first['enums']) > 1 else ''}", *first["enums"]]
    out.append(f"{len(job.planners)} planners")
    for name in job.planners:
        runs = [logs[(name, k)]["planners"][0] for k in range(job.runs)]
        if any(r["name"] != runs[0]["name"] for r in runs) or PLANNERS[name] not in runs[0]["name"]:
            raise ValueError(f"benchmark runs of {name} name different planners: {sorted({r['name'] for r in runs})}")
        # the union of the runs' properties, sorted, blank where a run has none (as OMPL merges runs)
        columns = sorted({p for r in runs for p in r["properties"]} | {"seed INTEGER"})
        out += [runs[0]["name"], f"{len(runs[0]['common'])} common properties", *runs[0]["common"],
                f"{len(columns)} properties for each run", *columns, f"{len(runs)} runs"]
        for k, r in enumerate(runs):
            values = dict(zip(r["properties"], r["rows"][0]))
            values["seed INTEGER"] = str(results[(name, k)]["props"]["seed"])
            out.append("".join(f"{values.get(c, '')}; " for c in columns))
        out.append(".")
    return "\n".join(out) + "\n"


_TYPES = {"BOOLEAN", "INTEGER", "REAL", "ENUM", "STRING", "VARCHAR(128)", "TEXT"}


def _strip_type(key: str) -> str:
    head, _, last = key.rpartition(" ")
    return head if head and last in _TYPES else key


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
    where = f", on {summary['executor']} x{summary['workers']}" if summary.get("executor") else ""
    lines = [f"benchmark {summary['scenario']} (model {summary['model']}, {summary['runs']} runs per planner, "
             f"{summary['time_budget']:g} s budget{where})",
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
