"""Executors: task order, lazy pulling, errors sent back as themselves, workers that die, bad specs
and addresses; the local pool and Ray give the same collection and the same compare trials."""

from __future__ import annotations

import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from handplan.collection.sim import CollectionConfig, collect, collect_many
from handplan.errors import InputError
from handplan.executor import ExecutorSpec, TaskError, WorkerLost, get_executor

from processes import session_members  # noqa: E402  (tests/ is on sys.path)
from scenario_fixtures import SMALL  # noqa: E402


# ---------------------------------------------------------------- task functions (workers import them by name)

def square_slowly(x):
    time.sleep(0.02 * (x % 3))  # later tasks often finish first
    return x * x


def scaled(factor, x):
    return factor * x


def fail_on_three(x):
    if x == 3:
        raise InputError("task.yaml", "speed", f"expected a number, got {x}")
    return x


def buggy(x):
    return {}[x]


class _Unsendable(Exception):
    def __init__(self):
        super().__init__("cannot travel")
        self.handle = threading.Lock()


def raise_unsendable(x):
    raise _Unsendable()


def die_once(task):
    """Kill this worker process the first time task `crash_at` runs (a marker file remembers)."""
    x, crash_at, marker = task
    if x == crash_at and not os.path.exists(marker):
        Path(marker).write_text("died")
        os._exit(3)
    return x + 100


def always_die(x):
    os._exit(4)


def small_config(**kw):
    base = dict(object="cyl35", transitions=600, seed=7, max_episode_steps=150)
    base.update(kw)
    return CollectionConfig(**base)


def compare_trial(shared, task):
    """One trial of a small compare: a controller on a perturbed hand and grasp, tracking a shared plan."""
    from handplan.control import perturbed_hand, track_scenario
    from handplan.sim.hand_params import load_hand

    scenario, plan = shared
    controller, trial = task
    rng = np.random.default_rng([1, 0, trial])
    params = perturbed_hand(load_hand(scenario.hand), 0.05, rng)
    result, fig = track_scenario(scenario, plan, controller, hand_params=params, seed=int(rng.integers(0, 2**31 - 1)))
    timing = {"compute_mean_ms", "compute_max_ms", "wall_time_s"}
    return {k: v for k, v in fig.items() if k not in timing}, result.positions


# ---------------------------------------------------------------- the spec

@pytest.mark.parametrize("text, kind, address", [
    ("local", "local", None), ("ray", "ray", None), ("ray=auto", "ray", "auto"),
    ("RAY=10.0.0.5:6379", "ray", "10.0.0.5:6379"), ("ray=ray://head:10001", "ray", "ray://head:10001"),
])
def test_executor_specs(text, kind, address):
    spec = ExecutorSpec.parse(text)
    assert (spec.kind, spec.address) == (kind, address)


@pytest.mark.parametrize("text, needle", [
    ("dask", "expected local, ray or ray=ADDRESS"), ("local=4", "takes no address"), ("ray=", "ray=ADDRESS"),
])
def test_bad_executor_specs(text, needle):
    with pytest.raises(InputError, match=needle):
        ExecutorSpec.parse(text)


# ---------------------------------------------------------------- the local executor

@pytest.mark.parametrize("workers", [1, 2])
def test_results_come_in_task_order_and_tasks_are_pulled_lazily(workers):
    pulled = []

    def tasks():
        for x in range(12):
            pulled.append(x)
            yield x

    with get_executor("local", workers) as ex:
        out = []
        for result in ex.map(square_slowly, tasks(), window=3):
            out.append(result)
            assert len(pulled) <= len(out) + 3  # never more than the window ahead
        assert out == [x * x for x in range(12)]
        assert list(ex.map(scaled, [1, 2, 3], shared=10)) == [10, 20, 30]
        endless = ex.map(square_slowly, iter(int, 1))  # an endless stream, closed after a few results
        assert [next(endless) for _ in range(3)] == [0, 0, 0]
        endless.close()


@pytest.mark.parametrize("workers", [1, 2])
def test_a_task_error_comes_back_as_itself(workers):
    with get_executor("local", workers) as ex:
        with pytest.raises(InputError) as info:
            list(ex.map(fail_on_three, range(6)))
        assert (info.value.source, info.value.field) == ("task.yaml", "speed")
        assert str(info.value) == "task.yaml: speed: expected a number, got 3"
        with pytest.raises(KeyError):
            list(ex.map(buggy, [5]))
        if workers > 1:
            with pytest.raises(TaskError, match="cannot travel"):
                list(ex.map(raise_unsendable, [0]))
            with pytest.raises(InputError) as info:
                list(ex.map(fail_on_three, [3]))
            assert "fail_on_three" in str(info.value.__cause__)  # the worker's traceback


def test_lambdas_are_refused_on_every_executor():
    with get_executor("local", 1) as ex, pytest.raises(TypeError, match="module-level function"):
        list(ex.map(lambda x: x, [1]))


def test_a_worker_that_dies_has_its_task_retried_none_lost_or_duplicated(tmp_path, caplog):
    tasks = [(x, 5, str(tmp_path / "died")) for x in range(12)]
    with get_executor("local", 2) as ex:
        assert list(ex.map(die_once, tasks)) == [x + 100 for x in range(12)]
    assert (tmp_path / "died").exists() and "task 5 runs again" in caplog.text
    with get_executor("local", 2, retries=1) as ex, pytest.raises(WorkerLost, match="died 2 times"):
        list(ex.map(always_die, [0, 1]))


def test_collection_survives_a_killed_worker(tmp_path, caplog):
    expected = collect(small_config(transitions=900), tmp_path / "serial.npz")
    killed = []

    def kill_one_worker(done, total):
        if done > 0 and not killed:
            child = next(c for c in multiprocessing.active_children() if c.is_alive())
            os.kill(child.pid, signal.SIGKILL)
            killed.append(child.pid)

    got = collect(small_config(transitions=900), tmp_path / "pool.npz", workers=2, progress=kill_one_worker)
    assert killed and "a worker died" in caplog.text
    np.testing.assert_array_equal(got.states, expected.states)
    np.testing.assert_array_equal(got.episode, expected.episode)


def test_many_objects_and_hands_in_one_call_match_single_runs(tmp_path):
    configs = [small_config(object=o, hand=h, transitions=300) for o in ("cyl35", "sqr30") for h in ("blue", "red")]
    outs = [tmp_path / f"{c.object}_{c.hand}.npz" for c in configs]
    together = collect_many(configs, outs, workers=2)
    alone = collect(configs[3], tmp_path / "alone.npz")
    np.testing.assert_array_equal(together[3].states, alone.states)
    assert together[0].metadata["object"] == "cyl35" and together[3].metadata["hand"]["name"] == "red"
    assert not np.array_equal(together[0].states[:50], together[1].states[:50])


def test_collect_cli_names_one_file_per_object_and_hand(tmp_path, capsys):
    import json

    from handplan.cli import main

    pattern = str(tmp_path / "{object}_{hand}.npz")
    assert main(["collect", "--object", "cyl35,tri50", "--hand", "blue", "red", "--transitions", "200",
                 "--json", "--out", pattern]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["executor"] == "local" and doc["workers"] == 1 and len(doc["datasets"]) == 4
    assert doc["transitions"] == 800 and {d["out"] for d in doc["datasets"]} == {str(p) for p in tmp_path.glob("*")}
    assert sorted(p.name for p in tmp_path.glob("*.npz")) == ["cyl35_blue.npz", "cyl35_red.npz", "tri50_blue.npz",
                                                               "tri50_red.npz"]
    assert main(["collect", "--object", "cyl35,tri50", "--transitions", "200", "--out", str(tmp_path / "x.npz")]) == 2
    assert "{object}" in capsys.readouterr().err


# ---------------------------------------------------------------- bad Ray input (no Ray instance needed)

def _cli(args, **env):
    return subprocess.run([sys.executable, "-m", "handplan.cli", *args], capture_output=True, text=True,
                          timeout=120, env={**os.environ, **env})


def test_executor_ray_without_ray_names_the_install_command(tmp_path):
    code = ("import sys; sys.modules['ray'] = None; from handplan.cli import main; "
            f"sys.exit(main(['collect', '--object', 'cyl35', '--transitions', '10', '--executor', 'ray', "
            f"'--out', {str(tmp_path / 'x.npz')!r}]))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1
    assert "pip install" in run.stderr and "handplan[ray]" in run.stderr


def test_an_unreachable_ray_address_is_one_line(tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'handplan[ray]')")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    run = _cli(["collect", "--object", "cyl35", "--transitions", "10", "--executor", f"ray=127.0.0.1:{port}",
                "--out", str(tmp_path / "x.npz")])
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert "cannot reach a Ray cluster" in run.stderr and time.perf_counter() - t0 < 30


def test_a_port_that_answers_without_a_ray_cluster_is_one_line(tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'handplan[ray]')")
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(16)
    threading.Thread(target=lambda: [server.accept() for _ in range(16)], daemon=True).start()
    address = f"127.0.0.1:{server.getsockname()[1]}"
    runs = {}
    try:
        # a probe that cannot finish in time (50 ms: not even Ray's import) is the timeout's message;
        # given time, Ray's own refusal (newer Ray refuses at once, older ones hang to the timeout)
        for timeout in ("0.05", "5"):
            runs[timeout] = _cli(["collect", "--object", "cyl35", "--transitions", "10", "--executor",
                                  f"ray={address}", "--out", str(tmp_path / "x.npz")],
                                 HANDPLAN_RAY_CONNECT_TIMEOUT=timeout)
    finally:
        server.close()
    for run in runs.values():
        assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1, run.stderr
        assert address in run.stderr and not (tmp_path / "x.npz").exists()
    assert "no Ray cluster answered" in runs["0.05"].stderr


# ---------------------------------------------------------------- Ray (a local instance with 2 CPUs)

def test_ray_collection_equals_the_local_one(tmp_path, ray_executor):
    assert ray_executor.kind == "ray" and ray_executor.workers == 2
    local = collect(small_config(), tmp_path / "local.npz", workers=2)
    on_ray = collect(small_config(), tmp_path / "ray.npz", executor=ray_executor)
    np.testing.assert_array_equal(local.states, on_ray.states)
    np.testing.assert_array_equal(local.actions, on_ray.actions)
    np.testing.assert_array_equal(local.episode, on_ray.episode)


def test_ray_compare_trials_equal_the_local_ones(ray_executor):
    from handplan.planners import plan
    from handplan.scenario import scenario_from_dict

    sc = scenario_from_dict({**SMALL, "planner": {"time": 10, "steps": [3, 15]}}, "<small>")
    p = plan(sc, model="sim", seed=0)
    trials = [(c, j) for j in range(2) for c in ("carrot", "open-loop")]
    with get_executor("local", 2) as local:
        expected = list(local.map(compare_trial, trials, shared=(sc, p)))
    got = list(ray_executor.map(compare_trial, trials, shared=(sc, p)))
    assert [f for f, _ in got] == [f for f, _ in expected]
    for (_, a), (_, b) in zip(got, expected):
        np.testing.assert_array_equal(a, b)
    assert [f["controller"] for f, _ in got] == ["carrot", "open-loop"] * 2


def test_ray_retries_a_dead_worker_and_sends_errors_back(tmp_path, ray_executor, caplog):
    tasks = [(x, 2, str(tmp_path / "died")) for x in range(6)]
    assert list(ray_executor.map(die_once, tasks)) == [x + 100 for x in range(6)]
    assert (tmp_path / "died").exists() and "task 2 runs again" in caplog.text
    with pytest.raises(InputError, match="speed: expected a number, got 3"):
        list(ray_executor.map(fail_on_three, range(5)))


def test_collect_cli_joins_a_running_ray_cluster_by_address(tmp_path, ray_executor):
    import ray

    from handplan.data.dataset import Dataset

    address = ray.get_runtime_context().gcs_address
    run = _cli(["collect", "--object", "cyl35", "--transitions", "600", "--seed", "7", "--max-episode-steps", "150",
                "--executor", f"ray={address}", "--json", "--out", str(tmp_path / "joined.npz")])
    assert run.returncode == 0, run.stderr
    expected = collect(small_config(), tmp_path / "local.npz")
    np.testing.assert_array_equal(Dataset.load(tmp_path / "joined.npz").states, expected.states)


# ---------------------------------------------------------------- no process outlives the command

@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_a_stopped_collect_with_workers_leaves_no_process_and_the_run_resumes(tmp_path, sig):
    """Its workers and the resource tracker end with it (SIGKILL included: the workers watch their parent)."""
    out = tmp_path / "x.npz"
    args = [sys.executable, "-m", "handplan.cli", "collect", "--object", "cyl35", "--transitions", "400",
            "--max-episode-steps", "100", "--chunk", "100", "--out", str(out)]
    # far more transitions than a test waits for: the run is cut while its workers are busy
    proc = subprocess.Popen(args[:7] + ["10000000"] + args[8:] + ["--workers", "2"], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    partial = tmp_path / "x.npz.partial"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and not (len(session_members(proc.pid)) >= 3
                                                   and any(partial.glob("chunk_*.npz"))):
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.05)
        assert len(session_members(proc.pid)) >= 3, "the workers never started"
        proc.send_signal(sig)
        proc.wait(timeout=60)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and session_members(proc.pid):
            time.sleep(0.05)
        left = session_members(proc.pid)
        assert not left, f"processes outlived the command: {left}"
    finally:
        if proc.poll() is None or session_members(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode != 0 and not out.exists()
    assert "Traceback" not in proc.stderr.read().decode()
    resumed = subprocess.run(args + ["--resume"], capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    assert len(np.load(out)["states"]) == 400 and not partial.exists()


_HALF_A_RESULT = """
import os, signal, struct, threading, time
from handplan import stopping
from handplan.executor import get_executor

def half_a_result_then_two_ctrl_c(pool):
    # what a worker ended while it sends its result leaves in the result pipe: a length, part of the bytes
    os.write(pool._result_queue._writer.fileno(), struct.pack("!i", 1 << 20) + bytes(10))
    time.sleep(0.5)  # the pool's manager thread is now reading the rest, which never comes
    for _ in range(2):  # the second one hurries: the map gives up waiting for the first task
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.5)  # each is handled on its own (two at once are one to Python)

with stopping.handle_signals("t"), stopping.polled():
    with get_executor("local", 2) as ex:
        results = ex.map(time.sleep, [600, 600])
        threading.Thread(target=lambda: (time.sleep(1.0), half_a_result_then_two_ctrl_c(ex._backend._pool))).start()
        try:
            next(results)
        except stopping.StopRequested:
            pass
print("closed")
"""


def test_a_stopped_pool_closes_though_a_worker_was_ended_half_way_through_sending_its_result():
    """The pool's manager thread waits for the rest of a half-sent result: closing after a stop must
    not wait with it (one stop in thirty hung `collect --workers 2` this way on a busy machine)."""
    run = subprocess.run([sys.executable, "-c", _HALF_A_RESULT], capture_output=True, text=True, timeout=60,
                         start_new_session=True)
    assert run.returncode == 0 and run.stdout.strip() == "closed", run.stderr


def test_a_local_pool_of_absurd_size_is_refused_before_any_process_starts():
    from handplan.executor import max_local_workers

    with pytest.raises(InputError, match="at most") as err:
        get_executor("local", 10**6)
    assert err.value.source == "workers"  # the parameter; the CLI names its flag
    with get_executor("local", max_local_workers()) as ex:  # the largest pool is allowed (nothing starts yet)
        assert ex.workers == max_local_workers()
