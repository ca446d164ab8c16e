"""plan --benchmark on the executor: every run a task planned in a fresh process with its own seed, one OMPL
benchmark log of all runs; the same runs, seeds and deterministic results on one worker, two local workers
and Ray; bad executor input in one line."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import socket
import sqlite3
import subprocess
import sys

import pytest

from handplan.planners.benchmark import run_benchmark
from handplan.scenario import scenario_from_dict

from scenario_fixtures import SMALL  # noqa: E402  (tests/ is on sys.path)

PLANNERS = ("rrt", "sst")
RUNS = 2
BUDGET = 5.0  # s; the small scenario solves in well under a second on the sim
# run properties that a run ending on a solution repeats exactly for the same seed (not time, memory)
DETERMINISTIC = ("seed", "solved", "approximate_solution", "solution_length", "solution_segments",
                 "graph_states", "graph_motions")


def small():
    return scenario_from_dict(dict(SMALL), "<small>")


def small_yaml(tmp_path):
    import yaml

    p = tmp_path / "small.yaml"
    p.write_text(yaml.safe_dump(SMALL))
    return p


def read_log(log, tmp_path):
    """(the experiment row, {planner name: [run rows in log order]}) as ompl_benchmark_statistics reads them."""
    from ompl.tools import readBenchmarkLog

    db = tmp_path / f"{log.stem}.db"
    readBenchmarkLog(str(db), [str(log)], False)
    con = sqlite3.connect(db)
    con.row_factory = sqlite3.Row
    try:
        (exp,) = [dict(r) for r in con.execute("SELECT * FROM experiments")]
        runs: dict[str, list[dict]] = {}
        for r in con.execute("SELECT plannerConfigs.name AS planner, runs.* FROM runs "
                             "JOIN plannerConfigs ON runs.plannerid = plannerConfigs.id ORDER BY runs.id"):
            runs.setdefault(r["planner"], []).append(dict(r))
    finally:
        con.close()
    return exp, runs


def deterministic(runs):
    """The deterministic columns of the runs that solved exactly before the budget."""
    return {(name, r["seed"]): tuple(r[c] for c in DETERMINISTIC)
            for name, rows in runs.items() for r in rows
            if r["solved"] == 1 and r["approximate_solution"] == 0 and r["time"] < BUDGET}


def assert_same_where_deterministic(runs, expected_runs):
    got, expected = deterministic(runs), deterministic(expected_runs)
    both = got.keys() & expected.keys()
    assert len(both) >= 3  # nearly every run solves: there is something to compare
    assert {k: got[k] for k in both} == {k: expected[k] for k in both}


@pytest.fixture(scope="module")
def inline(tmp_path_factory):
    """The benchmark run one run after another from this process (each still in a fresh process)."""
    tmp = tmp_path_factory.mktemp("inline")
    summary = run_benchmark(small(), model="sim", planners=PLANNERS, runs=RUNS, time=BUDGET, log=tmp / "inline.log")
    return summary, read_log(tmp / "inline.log", tmp)


def test_the_inline_log_has_every_run_with_its_seed(inline):
    summary, (exp, runs) = inline
    assert summary["executor"] == "local" and summary["workers"] == 1
    assert exp["runcount"] == RUNS and exp["timelimit"] == BUDGET and exp["executor"] == "local"
    assert exp["scenario"] == "small" and exp["model"] == "sim" and exp["object"] == "cyl35"
    assert set(runs) == {"control_RRT", "control_SST"}
    for name, rows in runs.items():
        assert [r["seed"] for r in rows] == [0, 1]
    for s in summary["planners"].values():
        assert s["runs"] == RUNS and s["seeds"] == [0, 1]
    assert summary["planners"]["rrt"]["success_rate"] == 1.0
    # every run planned with its own seed: the two runs of a planner differ
    for name, rows in runs.items():
        assert (rows[0]["solution_length"], rows[0]["graph_motions"]) != \
            (rows[1]["solution_length"], rows[1]["graph_motions"]), name


def test_cli_benchmark_on_two_local_workers_matches_the_inline_runs(tmp_path, inline):
    _, (_, inline_runs) = inline
    log = tmp_path / "two.log"
    run = subprocess.run([sys.executable, "-m", "handplan.cli", "plan", str(small_yaml(tmp_path)), "--benchmark",
                          "--runs", str(RUNS), "--planners", ",".join(PLANNERS), "--time", str(BUDGET),
                          "--executor", "local", "--workers", "2", "--log", str(log), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    assert summary["executor"] == "local" and summary["workers"] == 2 and summary["log"] == str(log)
    assert set(summary["planners"]) == set(PLANNERS)
    exp, runs = read_log(log, tmp_path)
    assert exp["workers"] == 2 and exp["runcount"] == RUNS and exp["seed"] == "1"  # OMPL's seed of run 0
    assert {n: [r["seed"] for r in rows] for n, rows in runs.items()} == \
        {"control_RRT": [0, 1], "control_SST": [0, 1]}
    assert_same_where_deterministic(runs, inline_runs)


def test_a_killed_worker_loses_and_duplicates_no_run(tmp_path, inline, caplog):
    from handplan.executor import get_executor

    _, (_, inline_runs) = inline
    killed = []

    def kill_one_worker(done, total):
        if not killed:
            child = next(c for c in multiprocessing.active_children() if c.is_alive())
            os.kill(child.pid, signal.SIGKILL)
            killed.append(child.pid)

    log = tmp_path / "killed.log"
    with get_executor("local", 2) as ex:
        summary = run_benchmark(small(), model="sim", planners=PLANNERS, runs=RUNS, time=BUDGET, log=log,
                                executor=ex, progress=kill_one_worker)
    assert killed and "a worker died" in caplog.text
    _, runs = read_log(log, tmp_path)
    assert {n: [r["seed"] for r in rows] for n, rows in runs.items()} == \
        {"control_RRT": [0, 1], "control_SST": [0, 1]}
    assert all(s["seeds"] == [0, 1] for s in summary["planners"].values())
    assert_same_where_deterministic(runs, inline_runs)


def test_ray_benchmark_matches_the_inline_runs(tmp_path, inline, ray_executor):
    _, (_, inline_runs) = inline
    summary = run_benchmark(small(), model="sim", planners=PLANNERS, runs=RUNS, time=BUDGET,
                            log=tmp_path / "ray.log", executor=ray_executor)
    assert summary["executor"] == "ray" and summary["workers"] == 2
    exp, runs = read_log(tmp_path / "ray.log", tmp_path)
    assert exp["executor"] == "ray" and {n: [r["seed"] for r in rows] for n, rows in runs.items()} == \
        {"control_RRT": [0, 1], "control_SST": [0, 1]}
    assert_same_where_deterministic(runs, inline_runs)


# ---------------------------------------------------------------- bad input, in one line and before any run

def test_executor_flags_need_benchmark_and_valid_values(tmp_path, capsys):
    from handplan.cli import main

    sc = str(small_yaml(tmp_path))
    log = tmp_path / "never.log"
    bench = ["--benchmark", "--runs", "1", "--log", str(log)]
    cases = [
        (["--workers", "2"], "only apply with --benchmark"),
        (["--executor", "ray"], "only apply with --benchmark"),
        ([*bench, "--executor", "dask"], "expected local, ray or ray=ADDRESS, got 'dask'"),
        ([*bench, "--workers", "0"], "--workers: expected a whole number of at least 1, got '0'"),
        # the model is checked before any executor starts
        ([*bench, "--executor", "ray", "--model", str(tmp_path / "missing.npz")], "model file not found"),
    ]
    for extra, needle in cases:
        assert main(["plan", sc, *extra]) == 2, extra
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, (extra, err)
    assert not log.exists()


def test_executor_ray_without_ray_names_the_install_command(tmp_path):
    log = tmp_path / "x.log"
    code = ("import sys; sys.modules['ray'] = None; from handplan.cli import main; "
            f"sys.exit(main(['plan', {str(small_yaml(tmp_path))!r}, '--benchmark', '--runs', '1', '--planners', "
            f"'rrt', '--time', '1', '--executor', 'ray', '--log', {str(log)!r}]))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert "pip install" in run.stderr and "handplan[ray]" in run.stderr
    assert not log.exists()


def test_an_unreachable_ray_address_is_one_line(tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'handplan[ray]')")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    run = subprocess.run([sys.executable, "-m", "handplan.cli", "plan", str(small_yaml(tmp_path)), "--benchmark",
                          "--runs", "1", "--executor", f"ray=127.0.0.1:{port}", "--log", str(tmp_path / "x.log")],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert "cannot reach a Ray cluster" in run.stderr
