"""Stop signals: the first Ctrl-C/SIGTERM/SIGHUP stops a long command between units of work and keeps
what finished, later ones hurry it and never crash it; progress lines off a terminal."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from handplan import stopping
from handplan.data.dataset import Dataset
from handplan.progress import LogProgress, progress_bar

from processes import session_members  # noqa: E402  (tests/ is on sys.path)
from scenario_fixtures import SMALL  # noqa: E402
from collect_real_fixtures import collect as collect_real_cmd, torque_off, wait_mid_episode  # noqa: E402

CLI = [sys.executable, "-m", "handplan.cli"]


def _with_ctrl_c():
    # Ctrl-C as a terminal delivers it: a parent started in the background (CI) hands its children
    # SIGINT ignored, and a command then rightly never sees it
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.fixture
def hang_ups_reach():
    """SIGHUP at its default here and in the commands started, for the test: under nohup (a CI run
    started so) it is ignored, inherited by every child, and a command then rightly never sees it."""
    previous = signal.signal(signal.SIGHUP, signal.SIG_DFL)
    try:
        yield
    finally:
        signal.signal(signal.SIGHUP, previous)


# ---------------------------------------------------------------- the mechanism, in this process

def test_a_first_signal_in_a_polled_loop_is_recorded_and_a_second_raises():
    with stopping.handle_signals("test"):
        with stopping.polled():
            os.kill(os.getpid(), signal.SIGTERM)
            assert stopping.stop_requested()  # recorded, not raised: the loop decides
            stopping.check_hurry()  # nothing to hurry yet
            with pytest.raises(stopping.StopRequested) as first:
                stopping.check()
            assert first.value.signum == signal.SIGTERM
            with pytest.raises(stopping.StopRequested):
                os.kill(os.getpid(), signal.SIGINT)  # the second hurries
            os.kill(os.getpid(), signal.SIGINT)  # a third never raises: the clean-up runs to its end
            with pytest.raises(stopping.StopRequested):
                stopping.check_hurry()


def test_outside_a_polled_loop_the_first_signal_raises_and_protected_work_is_never_cut(hang_ups_reach):
    with stopping.handle_signals("test"):
        with pytest.raises(stopping.StopRequested) as raised:
            os.kill(os.getpid(), signal.SIGHUP)
        assert raised.value.signum == signal.SIGHUP
    assert signal.getsignal(signal.SIGHUP) == signal.SIG_DFL  # restored for in-process callers
    with stopping.handle_signals("test"):
        assert not stopping.stop_requested()  # each command starts with no stop asked
        with stopping.polled(), stopping.protected():
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
        with pytest.raises(stopping.StopRequested):
            stopping.check_hurry()  # what protected work postponed shows at the next safe point


def sleep_then(x):
    time.sleep(x)
    return x


def test_signals_during_a_pool_shutdown_are_recorded_and_never_break_it():
    import threading

    from handplan.executor import get_executor

    ex = get_executor("local", 2)
    results = ex.map(sleep_then, [0.0, 3.0, 3.0])
    assert next(results) == 0.0
    results.close()  # the two long tasks still run: the shutdown waits for them
    main = threading.main_thread().ident
    closing = threading.Event()

    def pester():
        # once the main thread is inside the pool's shutdown, Ctrl-C after Ctrl-C
        while not any(f.f_code.co_name == "shutdown" for f in _stack(sys._current_frames().get(main))):
            time.sleep(0.005)
        closing.set()
        for _ in range(5):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.02)

    with stopping.handle_signals("test"):
        thread = threading.Thread(target=pester, daemon=True)
        thread.start()
        ex.close()  # returns, and raises nothing
        thread.join(timeout=10)
        assert closing.is_set() and stopping.stop_requested()


def _stack(frame):
    while frame is not None:
        yield frame
        frame = frame.f_back


# ---------------------------------------------------------------- progress off a terminal

def test_off_a_terminal_progress_is_log_lines_each_tenth_and_at_the_end(monkeypatch):
    monkeypatch.delenv("HANDPLAN_PROGRESS", raising=False)
    assert isinstance(progress_bar(total=3), LogProgress)  # pytest's stderr is no terminal
    out = io.StringIO()
    with LogProgress(total=20, desc="compare", unit="run", file=out) as bar:
        for k in range(1, 21):
            bar.update_to(k)
            if k == 5:
                bar.set_postfix_str("planning path 2/2")
    lines = out.getvalue().splitlines()
    assert len(lines) == 10 and lines[0].startswith("compare: 2/20 runs (10%), 0s elapsed, about")
    assert lines[-1] == "compare: 20/20 runs (100%), 0s elapsed [planning path 2/2]"
    quiet = io.StringIO()
    with LogProgress(desc="train nn", unit="epoch", file=quiet, every_s=0.01) as bar:
        time.sleep(0.02)
        bar.update_to(3)
    assert quiet.getvalue().splitlines() == ["train nn: 3 epochs, 0s elapsed"]


# ---------------------------------------------------------------- compare

def _compare(tmp_path, *extra):
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    return CLI + ["compare", str(scen), "--controllers", "open-loop", "--paths", "1", "--trials", "6",
                  "--out", str(tmp_path / "out"), "--json", *extra]


def _signal_after_first_run(cmd, signals, gap_s=0.05, **popen):
    """Start `cmd`, send `signals` once its progress says a run finished; (returncode, stderr, pid)."""
    env = dict(os.environ)
    env.pop("HANDPLAN_PROGRESS", None)  # the log lines of a command off a terminal
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=_with_ctrl_c, **popen)
    seen = []
    try:
        for line in proc.stderr:
            seen.append(line)
            if line.startswith("compare: 1/"):
                for sig in signals:
                    proc.send_signal(sig)
                    time.sleep(gap_s)
                break
        seen.append(proc.stderr.read())
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, "".join(seen), proc.pid


def test_compare_stopped_by_ctrl_c_writes_the_table_of_its_finished_runs_and_the_same_command_resumes(tmp_path):
    cmd = _compare(tmp_path)
    code, err, _ = _signal_after_first_run(cmd, [signal.SIGINT])
    assert code == 130, err
    assert err.splitlines()[0].startswith("compare: 6 runs (1 scenario x 1 controller x 1 path x 6 trials): about")
    stopped = [ln for ln in err.splitlines() if "stopped by SIGINT" in ln]
    assert len(stopped) == 1 and "the same command resumes" in stopped[0] and "Traceback" not in err
    out = tmp_path / "out"
    kept = json.loads((out / "compare.json").read_text())
    assert 1 <= len(kept["runs"]) < 6 and kept["table"][0]["runs"] == len(kept["runs"])
    assert f"the {len(kept['runs'])} finished runs of 6" in stopped[0]
    assert (out / "compare.md").exists() and (out / "compare.png").exists() and (out / "compare_resume.json").exists()

    refused = subprocess.run(cmd + ["--seed", "1"], capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "other arguments (seed)" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1 and (out / "compare_resume.json").exists()

    again = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert f"{len(kept['runs'])} already finished" in again.stderr.splitlines()[0]
    assert "planning" not in again.stderr.splitlines()[0]  # its plan comes from the stopped run
    whole = json.loads((out / "compare.json").read_text())
    assert len(whole["runs"]) == 6 and not (out / "compare_resume.json").exists()
    for before, after in zip(kept["runs"], whole["runs"]):
        assert before == after  # the finished runs are taken as they were, not run again


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_repeated_signals_to_compare_on_a_pool_end_it_cleanly_with_no_process_left(tmp_path):
    cmd = _compare(tmp_path, "--workers", "2")
    code, err, pid = _signal_after_first_run(cmd, [signal.SIGINT] * 5, start_new_session=True)
    try:
        assert code == 130, err  # an exit status, never a signal death (negative)
        assert "Traceback" not in err and "Exception ignored" not in err and "stopped by SIGINT" in err
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and session_members(pid):
            time.sleep(0.05)
        assert not session_members(pid), "worker processes outlived the command"
    finally:
        if session_members(pid):
            os.killpg(pid, signal.SIGKILL)
    assert json.loads((tmp_path / "out" / "compare.json").read_text())["runs"]


# ---------------------------------------------------------------- collect

@pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="POSIX hang-up")
def test_a_hang_up_stops_a_sim_collection_keeping_every_finished_episode(tmp_path, hang_ups_reach):
    out = tmp_path / "x.npz"
    partial = tmp_path / "x.npz.partial"
    cmd = CLI + ["collect", "--object", "cyl35", "--transitions", "10000000", "--max-episode-steps", "100",
                 "--chunk", "300", "--workers", "2", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, HANDPLAN_PROGRESS="0"), start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any(partial.glob("chunk_*.npz")):  # episodes are finishing
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.05)
        proc.send_signal(signal.SIGHUP)
        proc.wait(timeout=180)  # a loaded 2-core machine: the pool ends its tasks first
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 129, err
    line = [ln for ln in err.splitlines() if "stopped by SIGHUP" in ln]
    assert len(line) == 1 and "--resume continues" in line[0] and "Traceback" not in err
    chunks = sorted(partial.glob("chunk_*.npz"))
    kept = sum(len(Dataset.load(c)) for c in chunks)  # the episodes not yet in a full chunk too
    assert kept > 0 and f"{kept} transitions kept" in line[0]
    assert not out.exists() and np.isfinite(Dataset.load(chunks[0]).states[:, :2]).all()


# ---------------------------------------------------------------- train, evaluate --cv

def test_a_stop_signal_ends_an_nn_training_after_the_epoch_under_way(tmp_path):
    from handplan.collection.sim import CollectionConfig, collect
    from handplan.dynamics.training import train_model

    data = collect(CollectionConfig(object="cyl35", transitions=600, seed=3, max_episode_steps=200), tmp_path / "d.npz")

    def stop_at_two(epoch, total):
        if epoch == 2:
            os.kill(os.getpid(), signal.SIGINT)

    with stopping.handle_signals("test"), stopping.polled():
        model = train_model("nn", data, seed=0, epochs=50, hidden=(8,), progress=stop_at_two,
                            should_stop=stopping.stop_requested)
    assert model.info["stopped"] and model.info["epochs_run"] == 2
    assert np.isfinite(model.predict(data.states[:5], data.actions[:5])[:, :2]).all()


def test_evaluate_cv_stopped_by_ctrl_c_reports_the_folds_that_finished(rum_dir):
    cmd = CLI + ["evaluate", "--cv", "leave-one-path-out", "--kind", "knn", "--starts", "2", "--horizons", "10",
                 "--paths", str(rum_dir / "testpaths_cyl35_d_v0.pkl"), "--json"]
    env = dict(os.environ)
    env.pop("HANDPLAN_PROGRESS", None)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=_with_ctrl_c)
    err = []
    try:
        for line in proc.stderr:
            err.append(line)
            if line.startswith("cv testpaths_cyl35_d_v0: 1/"):
                proc.send_signal(signal.SIGINT)
                break
        out, rest = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = "".join(err) + rest
    assert proc.returncode == 130, err
    report = json.loads(out)
    (rep,) = report["files"].values()
    folds = len(rep["per_path"])
    total = int(err.split(" paths (")[0].rsplit("/", 1)[1])
    assert 1 <= folds < total and f"the report of the {folds} finished folds of {total}" in report["stopped"]
    assert [ln for ln in err.splitlines() if "stopped by SIGINT" in ln] and "Traceback" not in err


# ---------------------------------------------------------------- the real hand (the servo emulator)

@pytest.mark.parametrize("sig, count", [(signal.SIGINT, 5), (signal.SIGTERM, 2)], ids=["5 SIGINT", "2 SIGTERM"])
def test_repeated_signals_during_a_real_collection_stop_it_cleanly_with_torque_off(tmp_path, emulator, sig, count):  # noqa: F811 (the fixture)
    out = tmp_path / "real.npz"
    err_file = tmp_path / "err.txt"
    cmd = collect_real_cmd(emulator, out, "--transitions", "45", "--max-episode-steps", "12", "--chunk", "10")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(err_file, "w"), text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"), preexec_fn=_with_ctrl_c)
    try:
        wait_mid_episode(proc, err_file, emulator)
        for _ in range(count):
            proc.send_signal(sig)
            time.sleep(0.05)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = err_file.read_text()
    assert proc.returncode == 128 + sig, err  # never a signal death (SIGABRT: -6)
    assert "Traceback" not in err and "FATAL" not in err
    assert torque_off(emulator)
    assert any((tmp_path / "real.npz.partial").glob("chunk_*.npz"))


def test_a_benchmark_script_refuses_bad_input_in_one_line(tmp_path):
    """run_script turns a HandplanError into one line and exit status 2, as the CLI does."""
    script = tmp_path / "bench_x.py"
    script.write_text("import sys\nfrom handplan.errors import InputError\nfrom handplan.stopping import run_script\n"
                      "def main():\n    raise InputError('--trials', None, 'expected a positive count, got 0')\n"
                      "sys.exit(run_script(main, 'bench_x'))\n")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip() == "bench_x: error: --trials: expected a positive count, got 0"
