"""`handplan collect --real` end to end without hardware: the servo emulator on a pty (in this process),
the synthetic camera through the ArUco tracker and the emulated reset (in the collector's process),
faults included. Every run is short: a few episodes of a few seconds.

One run is the user's, whole: 10 Hz and the default calibration. Where neither the rate nor the grasp
is under test, runs go at 40 Hz and grasp in fewer, larger steps (`quick`): the same pipeline, sooner."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from handplan.cli import main
from handplan.collection.sim import CollectionConfig
from handplan.data.dataset import Dataset
from handplan.collection.real import RealCollector, RealRun, collect_real
from handplan.sim.hand_params import load_hand
from handplan.data.rum import read_raw_episodes, read_validation_paths, write_validation_paths
from handplan.data.transitions import STEP_FLAGS, Episode
from handplan.errors import InputError
from handplan.emulator.state import read_reset_request, reset_request_path
from handplan.hardware.episodes import EndDetector, GraspRegion, observation_flags
from handplan.hardware.hand import StopReason
from handplan.hardware.real import open_for_tracking
from handplan.commands._flags import real_camera, real_reset
from handplan.emulator.reset import EmulatorReset
from handplan.hardware.resets import CommandReset, OperatorReset, ResetFailed, parse_reset
from hardware_fixtures import LATENCY, QUICK_GRASP, QUICK_REOFFER_S, wait_for  # noqa: E402  (tests/ is on sys.path)
from collect_real_fixtures import ENV, QUICK_RATE, _emulator, collect, torque_off, wait_mid_episode  # noqa: E402

RUN_TIMEOUT = 240  # s: a loaded 2-core machine
FAST_PERIOD = 0.025  # s: the library-level runs' control period (the user's CLI run is at 0.1)


@pytest.fixture
def default_emulator():
    """The emulated default hand, as `handplan hand emulate` runs it."""
    with _emulator() as e:
        yield e


def run(cmd) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT, env=ENV)


def chunk_rows(partial) -> Dataset | None:
    chunks = sorted(partial.glob("chunk_*.npz"))
    return Dataset.concatenate([Dataset.load(c) for c in chunks]) if chunks else None


def _interruptible() -> None:
    # Ctrl-C's default action, as in a terminal: a suite started in the background (`pytest &` in a script)
    # passes SIGINT on ignored, and the collector would never see the signal it is tested with
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def started(cmd, err_file):
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=open(err_file, "w"), text=True, env=ENV,
                            preexec_fn=_interruptible)


def assert_resumed_whole(final: Dataset, kept: Dataset, total: int) -> None:
    assert len(final) == total
    assert len(np.unique(final.time_stamps)) == total  # nothing recorded twice
    k = len(kept)
    # (a step whose marker was not seen keeps its NaN: equal_nan)
    assert np.array_equal(final.states[:k], kept.states, equal_nan=True)
    assert np.array_equal(final.time_stamps[:k], kept.time_stamps)
    assert len(np.unique(final.episode)) == final.n_episodes


# --- the whole loop ----------------------------------------------------------------------


def test_collect_real_unattended_with_emulated_resets_and_lost_replies(tmp_path, default_emulator):
    out = tmp_path / "real.npz"
    r = run(collect(default_emulator, out, "--transitions", "60", "--max-episode-steps", "20", "--chunk", "25",
                    "--json", rate="10"))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    data = Dataset.load(out)
    assert len(data) == 60 and data.n_episodes >= 3
    assert data.metadata["collected_on"] == "real hand" and data.metadata["strategy"] == "naive"
    # every step keeps its time stamp and its flags; an episode's steps are one control period apart
    assert data.time_stamps is not None and data.step_flags is not None
    for ep in data.episodes():
        gaps = np.diff(ep.time_stamps)
        assert np.all(gaps > 0) and 0.08 < np.median(gaps) < 0.3
    assert set(data.metadata["episode_ends"]) == {str(e) for e in np.unique(data.episode)}
    assert summary["run"]["control_rate_hz"] > 3.0
    assert sum(summary["run"]["end_reasons"].values()) >= data.n_episodes
    # the emulator only offered the object again when asked: the collector's resets did it
    assert read_reset_request(reset_request_path(default_emulator.path)) >= data.n_episodes - 1
    assert default_emulator.stats["lost"] > 0  # replies were lost on the way and the bus retried
    assert torque_off(default_emulator)
    assert not out.with_name(out.name + ".partial").exists()
    raw = tmp_path / "raw_t42_cyl35_d.obj"
    assert main(["data", "export", str(out), "--out", str(raw)]) == 0
    episodes = read_raw_episodes(raw)
    assert sum(len(ep) for ep in episodes) == 60
    assert np.allclose(episodes[0].time_stamps, data.time_stamps[:len(episodes[0])])


def test_drop_seen_within_two_steps_on_recorded_test_paths(tmp_path, emulator):
    paths = tmp_path / "testpaths_in.pkl"
    opening = Episode(np.zeros((150, 13)), np.tile([-1.5, -1.5], (150, 1)), np.zeros((150, 13)))
    lateral = Episode(np.zeros((12, 13)), np.tile([1.0, -1.0], (12, 1)), np.zeros((12, 13)))
    write_validation_paths(paths, [opening, lateral], "cyl35")
    out = tmp_path / "paths.npz"
    offset = time.time() - time.monotonic()  # the emulator's clock (monotonic) to the recorded one (Unix)
    r = run(collect(emulator, out, "--replay", str(paths), "--json"))
    assert r.returncode == 0, r.stderr
    data = Dataset.load(out)
    eps = list(data.episodes())
    assert [e.episode_number for e in eps] == [0, 1]
    assert eps[0].failed and not eps[1].failed  # opening the hand drops the object; the short move does not
    assert len(eps[1]) == 12 and np.all(eps[1].actions == [1.0, -1.0]) and len(eps[0]) < 150
    ends = {k: StopReason.parse(v) for k, v in data.metadata["episode_ends"].items()}
    assert ends["0"].is_drop and ends["1"].kind == "actions_done"
    # the end was seen at most two control steps after the emulated sim dropped the object
    assert len(emulator.drops) >= 1
    period = 1.0 / float(QUICK_RATE)
    truth = emulator.drops[0] + offset
    seen = eps[0].time_stamps[-1] + period  # the observation after the last step
    assert seen - truth <= 2 * period + 0.05, (seen - truth, data.metadata["episode_ends"]["0"])
    assert torque_off(emulator)
    # the same paths as a RUM validation file, as `evaluate --paths` reads them
    pkl = tmp_path / "testpaths_cyl35_emulated.pkl"
    from handplan.commands.collect import save_paths

    save_paths(data, str(pkl))
    rec = read_validation_paths(pkl)
    assert rec.object_name == "cyl35" and rec.success == [False, True]
    assert np.array_equal(rec.state_paths[1][:-1], eps[1].states) and np.array_equal(rec.action_seqs[1], eps[1].actions)


# --- faults ---------------------------------------------------------------------------------


def test_sigint_and_sigterm_mid_episode_lose_nothing_and_resume_repeats_nothing(tmp_path, emulator):
    out = tmp_path / "real.npz"
    partial = out.with_name(out.name + ".partial")
    args = ("--transitions", "45", "--max-episode-steps", "12", "--chunk", "10")
    kept = None
    for sig, code in ((signal.SIGINT, 130), (signal.SIGTERM, 128 + signal.SIGTERM)):
        err_file = tmp_path / f"err_{sig}.txt"
        proc = started(collect(emulator, out, *args, *(("--resume",) if kept is not None else ())), err_file)
        wait_mid_episode(proc, err_file, emulator)
        proc.send_signal(sig)
        proc.communicate(timeout=60)
        err = err_file.read_text()
        assert proc.returncode == code, err
        assert torque_off(emulator)
        now = chunk_rows(partial)
        before = 0 if kept is None else len(kept)
        if kept is not None:  # what the earlier run kept is still there, first
            assert np.array_equal(now.time_stamps[:before], kept.time_stamps)
        # every transition this run recorded is on disk, the episode under way (ended "interrupted") too
        recorded = int(re.search(r"stopped: (\d+) transitions recorded", err).group(1))
        assert recorded > 0 and len(now) == before + recorded, err
        assert "the episode under way" in err
        last = Dataset.load(sorted(partial.glob("chunk_*.npz"))[-1])
        assert last.metadata["episode_ends"][str(int(last.episode[-1]))].startswith("interrupted")
        assert not last.failed[-1]
        kept = now
    r = run(collect(emulator, out, *args, "--resume"))
    assert r.returncode == 0, r.stderr
    assert_resumed_whole(Dataset.load(out), kept, 45)
    assert torque_off(emulator)


def test_sigkill_loses_at_most_the_chunk_being_filled(tmp_path, emulator):
    out = tmp_path / "real.npz"
    partial = out.with_name(out.name + ".partial")
    args = ("--transitions", "40", "--max-episode-steps", "12", "--chunk", "10")
    err_file = tmp_path / "err.txt"
    proc = started(collect(emulator, out, *args), err_file)
    wait_mid_episode(proc, err_file, emulator)
    proc.kill()
    proc.communicate(timeout=60)
    kept = chunk_rows(partial)
    assert kept is not None and len(kept) >= 10
    r = run(collect(emulator, out, *args, "--resume"))
    assert r.returncode == 0, r.stderr
    assert "resuming" in r.stderr
    assert_resumed_whole(Dataset.load(out), kept, 40)
    assert torque_off(emulator)


def test_a_servo_that_dies_pauses_the_run_and_resume_finishes_it(tmp_path, emulator):
    out = tmp_path / "real.npz"
    partial = out.with_name(out.name + ".partial")
    args = ("--transitions", "30", "--max-episode-steps", "10", "--chunk", "10")
    err_file = tmp_path / "err.txt"
    proc = started(collect(emulator, out, *args), err_file)
    wait_mid_episode(proc, err_file, emulator)
    emulator.kill(2)
    proc.communicate(timeout=120)
    err = err_file.read_text()
    assert proc.returncode == 3, err
    assert "paused" in err and "--resume" in err and "does not answer" in err
    assert not emulator.servo(1).torque_enabled  # the servo still alive was released
    kept = chunk_rows(partial)
    assert kept is not None and len(kept) >= 10
    emulator.revive(2)
    r = run(collect(emulator, out, *args, "--resume"))
    assert r.returncode == 0, r.stderr
    assert_resumed_whole(Dataset.load(out), kept, 30)
    assert torque_off(emulator)


def test_a_failing_reset_command_pauses_with_the_reason_and_keeps_the_episodes(tmp_path, emulator):
    out = tmp_path / "real.npz"
    cmd = collect(emulator, out, "--transitions", "30", "--max-episode-steps", "10", "--chunk", "100")
    cmd[cmd.index("emulator", cmd.index("--reset"))] = "command:echo the arm is stuck >&2; exit 4"
    r = run(cmd)
    assert r.returncode == 3, r.stderr
    assert "exited with status 4: the arm is stuck" in r.stderr and "--resume" in r.stderr
    kept = chunk_rows(out.with_name(out.name + ".partial"))
    assert kept is not None and len(kept) == 10  # the finished episode is on disk, though its chunk was not full
    assert not out.exists()
    assert torque_off(emulator)


def test_the_camera_losing_the_object_and_hot_servos_end_episodes_and_the_run_goes_on(tmp_path, emulator):
    out = tmp_path / "real.npz"
    err_file = tmp_path / "err.txt"
    proc = started(collect(emulator, out, "--transitions", "50", "--max-episode-steps", "40", "--chunk", "100",
                           "--json"), err_file)
    wait_mid_episode(proc, err_file, emulator, episode=1)
    emulator.hide_object(1.0)
    # the episode ends, the hand lets go, the object is put back and grasped again: then it gets hot
    assert wait_for(lambda: read_reset_request(reset_request_path(emulator.path)) >= 1 or proc.poll() is not None, 60.0)
    assert wait_for(lambda: emulator.phase == "held" and all(s.torque_enabled for s in emulator.servos.values())
                    or proc.poll() is not None, 60.0)
    assert proc.poll() is None, proc.communicate()[1]
    emulator.set_temperature(1, 57.0)
    # the hand is released while the servos cool; cooled, the run goes on by itself
    assert wait_for(lambda: "cooling" in err_file.read_text() or proc.poll() is not None, 60.0)
    assert not any(s.torque_enabled for s in emulator.servos.values())
    emulator.set_temperature(1, 35.0)
    stdout, _ = proc.communicate(timeout=RUN_TIMEOUT)
    err = err_file.read_text()
    assert proc.returncode == 0, err
    summary = json.loads(stdout)
    ends = summary["run"]["end_reasons"]
    assert ends.get("object_lost", 0) >= 1 and ends.get("temperature", 0) >= 1, ends
    assert summary["run"]["cooldowns"] >= 1 and "resuming" in err
    data = Dataset.load(out)
    assert len(data) == 50
    lost = data.step_flags & STEP_FLAGS["marker_lost"] != 0
    assert lost.any() and np.isnan(data.next_states[lost, 0]).any()  # flagged, and NaN: never filled in
    # --rate 40: steps closer together than 10 Hz allows (a loaded machine stretches some, never shortens them)
    gaps = np.concatenate([np.diff(ep.time_stamps) for ep in data.episodes()])
    assert gaps.min() < 0.09, np.median(gaps)


@pytest.fixture
def fast_emulator():
    """The emulator of `emulator`, with the quickly grasping hand (library-level runs)."""
    with _emulator(QUICK_GRASP, reoffer_open_s=QUICK_REOFFER_S) as e:
        yield e


def _library_run(emu) -> RealRun:
    """`collect --real --camera synthetic --reset emulator` on `fast_emulator`, at a faster control rate."""
    return RealRun(hand=lambda: open_for_tracking(port=emu.path, baud=1_000_000, camera=real_camera("synthetic", emu.path),
                                                  calibration=QUICK_GRASP, background_camera=True, require_object=False,
                                                  latency_ms=LATENCY),
                   reset=EmulatorReset(emu.path), period=FAST_PERIOD)


def test_any_exception_keeps_the_recorded_steps_on_disk(tmp_path, fast_emulator):
    emulator = fast_emulator
    out = tmp_path / "real.npz"
    config = CollectionConfig(object="cyl35", transitions=100, max_episode_steps=5)

    def broken_display(stats, done):  # a caller's progress display that fails mid-run
        if done >= 8:
            raise RuntimeError("the display broke")

    with pytest.raises(RuntimeError, match="the display broke"):
        collect_real(config, _library_run(emulator), out, chunk_transitions=100, say=lambda s: None,
                     on_step=broken_display)
    kept = chunk_rows(out.with_name(out.name + ".partial"))
    assert kept is not None and len(kept) == 8  # episode 0 and the steps of episode 1 up to the failure
    assert kept.metadata["episode_ends"]["1"] == "interrupted: RuntimeError"
    assert torque_off(emulator)


def test_a_finished_run_puts_the_object_back_so_the_next_one_starts_with_a_grasp(tmp_path, fast_emulator):
    emulator = fast_emulator
    config = CollectionConfig(object="cyl35", transitions=4, max_episode_steps=4)
    collect_real(config, _library_run(emulator), tmp_path / "first.npz", say=lambda s: None)
    assert wait_for(lambda: emulator.phase == "offered", 10.0)  # released, then put back for whoever comes next
    said = []
    collect_real(config, _library_run(emulator), tmp_path / "next.npz", say=said.append)
    assert said[0].startswith("episode 0: grasped"), said  # no reset first: the object was there
    assert torque_off(emulator)


def test_the_look_before_a_grasp_counts_frames_so_a_slow_camera_still_sees_the_object(fast_emulator):
    region = GraspRegion.around(load_hand("blue").palm_center)
    with open_for_tracking(port=fast_emulator.path, baud=1_000_000, camera=real_camera("synthetic", fast_emulator.path), calibration=QUICK_GRASP,
                           background_camera=True, require_object=False, latency_ms=LATENCY) as hand:
        observe = hand.observe

        def slow_observe():  # a camera on a loaded machine: a second per observation
            time.sleep(1.0)
            return observe()

        hand.observe = slow_observe
        said = []
        collector = RealCollector(hand, EmulatorReset(fast_emulator.path), region, FAST_PERIOD, said.append)
        collector.prepare()
        assert said == [] and fast_emulator.phase == "held"  # grasped where it was offered, no reset first
        hand.release()
    assert torque_off(fast_emulator)


# --- pieces -----------------------------------------------------------------------------------


def test_end_detector_names_each_end():
    region = GraspRegion((-60.0, 120.0), (65.0, 185.0))
    d = EndDetector(region, grasp_load=100.0)
    held = np.r_[30.0, 100.0, np.zeros(9), 90.0, -90.0]
    assert d.check(held) is None
    lost = held.copy()
    lost[:3] = np.nan
    assert d.check(lost) is None  # one frame without the marker is not yet an end
    assert d.check(lost).kind == "object_lost"
    d.start()
    out_of_reach = held.copy()
    out_of_reach[1] = 300.0
    assert d.check(out_of_reach).kind == "outside_region"
    slack = held.copy()
    slack[11:13] = (3.0, -4.0)
    assert d.check(slack).kind == "loads_collapsed"
    limit = StopReason("actuator_limit", "actuator 1 at 0.900")
    assert d.check(held, hand_reason=limit) == limit
    assert d.check(held, paused="servo of actuator 1 at 55 °C > 52 °C").kind == "temperature"

    def kind(k):
        return StopReason.parse(f"{k}: x")

    assert kind("loads_collapsed").is_failure and kind("overload").is_failure and not kind("temperature").is_failure
    assert not kind("bus").is_failure and not kind("step_cap").is_failure
    assert kind("object_lost").is_drop and not kind("actuator_limit").is_drop
    with pytest.raises(ValueError, match="unknown stop kind 'object lost'"):
        StopReason.parse("object lost: the runner's old spelling")  # one set of kinds: a typo cannot pass


def test_observation_flags():
    row = np.r_[30.0, 100.0, np.zeros(9), 90.0, -90.0]
    assert observation_flags(row, late=False) == 0
    row[3] = np.nan
    row[12] = np.nan
    assert observation_flags(row, late=True) == STEP_FLAGS["late"] | STEP_FLAGS["marker_lost"] | STEP_FLAGS["missing"]


def test_grasp_region_and_reset_specs_are_checked():
    assert GraspRegion.parse("-60,120,65,185").contains(0.0, 100.0)
    for bad in ("1,2,3", "5,1,0,10", "a,b,c,d"):
        with pytest.raises(InputError, match="grasp_region"):
            GraspRegion.parse(bad)
    with pytest.raises(InputError, match="reset"):
        parse_reset("robot")
    with pytest.raises(InputError, match="reset"):
        parse_reset("command:  ")
    assert parse_reset(None).name == "operator"
    with pytest.raises(InputError, match="reset"):
        parse_reset("emulator")  # the hardware package knows no emulator: the command names it
    assert real_reset("emulator", "/dev/null", 5.0).name == "emulator"


def test_a_reset_command_must_exit_zero_in_time():
    with pytest.raises(ResetFailed, match="status 2: nope"):
        CommandReset("echo nope >&2; exit 2", 10.0)(lambda t, stop: True, lambda s: None)
    with pytest.raises(ResetFailed, match="did not exit within"):
        CommandReset("sleep 5", 0.2)(lambda t, stop: True, lambda s: None)
    with pytest.raises(ResetFailed, match="does not see the object"):
        CommandReset("true", 10.0)(lambda t, stop: False, lambda s: None)
    CommandReset("true", 10.0)(lambda t, stop: True, lambda s: None)


def _running(pid: int) -> bool:
    """The process exists and is not a zombie waiting to be reaped."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def _pid_in(path) -> int:
    assert wait_for(lambda: path.exists() and path.read_text().strip().isdigit(), 10.0)
    return int(path.read_text())


def test_a_reset_command_and_whatever_it_leaves_running_end_with_it(tmp_path):
    child = tmp_path / "child.pid"
    # exits 0 at once, a background child still running (and holding its output open): a success
    t0 = time.monotonic()
    CommandReset(f"sleep 30 & echo $! > {child}; echo started", 10.0)(lambda t, stop: True, lambda s: None)
    assert time.monotonic() - t0 < 5.0
    assert wait_for(lambda: not _running(_pid_in(child)), 5.0)
    # hangs past the timeout: it and its child are ended
    child.unlink()
    with pytest.raises(ResetFailed, match="did not exit within"):
        CommandReset(f"sleep 31 & echo $! > {child}; sleep 32", 0.5)(lambda t, stop: True, lambda s: None)
    assert wait_for(lambda: not _running(_pid_in(child)), 5.0)


def test_a_reset_command_does_not_outlive_a_collector_killed_by_sigkill(tmp_path):
    child = tmp_path / "child.pid"
    collector = subprocess.Popen([sys.executable, "-c", "import sys\n"
                                  "from handplan.hardware.resets import CommandReset\n"
                                  "CommandReset(sys.argv[1], 60.0)(lambda t, stop: True, print)",
                                  f"sleep 33 & echo $! > {child}; wait"], env=ENV)
    pid = _pid_in(child)
    assert _running(pid)
    collector.kill()
    collector.wait(timeout=10)
    # the guardian (a fresh interpreter, slow to start on a loaded machine) ends the command's group
    assert wait_for(lambda: not _running(pid), 30.0)


def test_a_reset_commands_output_is_quoted_on_one_printable_bounded_line():
    with pytest.raises(ResetFailed) as failed:
        CommandReset("printf 'arm \\033[31mstuck\\033[0m\\nsee log\\n\\377\\n'; exit 3", 10.0)(
            lambda t, stop: True, lambda s: None)
    message = str(failed.value)
    assert message.endswith("exited with status 3: arm stuck see log \ufffd"), message
    with pytest.raises(ResetFailed) as failed:
        CommandReset("head -c 100000 /dev/zero | tr '\\0' x; echo; echo last words; exit 1", 10.0)(
            lambda t, stop: True, lambda s: None)
    message = str(failed.value)
    assert len(message) < 450 and message.endswith("last words") and "\n" not in message
    # invalid UTF-8 from a command that succeeds is no reason to stop
    CommandReset("printf '\\377'; exit 0", 10.0)(lambda t, stop: True, lambda s: None)


def test_reset_timeouts_must_be_finite_positive_seconds():
    for bad in (float("nan"), float("inf"), 0.0, -1.0, 1e9):
        with pytest.raises(InputError, match="reset_timeout"):
            parse_reset("command:true", bad)
        with pytest.raises(InputError, match="reset_timeout"):
            real_reset("emulator", "/dev/null", bad)


def test_the_operator_reset_stops_at_once_when_standard_input_is_closed():
    read_end, write_end = os.pipe()
    os.close(write_end)

    def never_seen(timeout, stop):
        assert wait_for(stop, 10.0)
        return False

    with os.fdopen(read_end) as stdin:
        t0 = time.monotonic()
        with pytest.raises(ResetFailed, match="standard input is closed"):
            OperatorReset(stdin)(never_seen, lambda s: None)
        assert time.monotonic() - t0 < 5.0


def test_the_operator_reset_goes_on_at_enter_or_when_the_camera_sees_the_object():
    read_end, write_end = os.pipe()
    os.write(write_end, b"\n")
    said = []

    def never_seen(timeout, stop):  # the camera never sees the object: only Enter ends the wait
        assert wait_for(stop, 10.0)
        return False

    with os.fdopen(read_end) as stdin:
        OperatorReset(stdin)(never_seen, said.append)
        assert "press Enter" in said[0]
        OperatorReset(stdin)(lambda timeout, stop: True, said.append)  # no Enter: the camera saw it
    os.close(write_end)


def test_recorded_arrays_survive_save_subset_and_concatenate(tmp_path):
    eps = [Episode(np.ones((n, 13)) * n, np.zeros((n, 2)), np.ones((n, 13)), 100.0 + np.arange(n) * 0.1,
                   episode_number=k, step_flags=np.arange(n) % 3) for k, n in enumerate((3, 4))]
    data = Dataset.from_episodes(eps)
    data.save(tmp_path / "d.npz")
    back = Dataset.load(tmp_path / "d.npz")
    assert np.array_equal(back.step_flags, [0, 1, 2, 0, 1, 2, 0]) and back.step_flags.dtype == np.uint8
    assert np.allclose(list(back.episodes())[1].time_stamps, 100.0 + np.arange(4) * 0.1)
    assert np.array_equal(back.subset(back.episode == 1).step_flags, [0, 1, 2, 0])
    both = Dataset.concatenate([back, back])
    assert len(both.time_stamps) == 14
    sim = Dataset.from_episodes([Episode(np.ones((2, 13)), np.zeros((2, 2)), np.ones((2, 13)))])
    assert sim.step_flags is None and Dataset.concatenate([back, sim]).step_flags is None
    np.savez(tmp_path / "bad.npz", **{k: getattr(back, k) for k in ("states", "actions", "next_states", "failed",
                                                                     "episode")},
             metadata=np.array(json.dumps({"version": 1})), step_flags=np.full(7, -1))
    with pytest.raises(InputError, match="step_flags"):
        Dataset.load(tmp_path / "bad.npz")


@pytest.mark.parametrize("extra, field", [
    ((), "--port"),
    (("--port", "/dev/null"), "--camera"),
    (("--port", "/dev/null", "--camera", "synthetic", "--object", "cyl35", "sqr30"), "--object"),
    (("--port", "/dev/null", "--camera", "synthetic", "--workers", "2"), "--workers"),
    (("--port", "/dev/null", "--camera", "synthetic", "--reset", "robot"), "--reset"),
    (("--port", "/dev/null", "--camera", "synthetic", "--grasp-region", "1,2"), "--grasp-region"),
    (("--port", "/dev/null", "--camera", "synthetic", "--reset-timeout", "nan"), "--reset-timeout"),
    (("--port", "/dev/null", "--camera", "synthetic", "--reset-timeout", "inf"), "--reset-timeout"),
    (("--port", "/dev/null", "--camera", "synthetic", "--rate", "0"), "--rate"),
    (("--port", "/dev/null", "--camera", "synthetic", "--rate", "nan"), "--rate"),
])
def test_collect_real_bad_arguments_are_one_line(tmp_path, capsys, extra, field):
    argv = ["collect", "--real", "--transitions", "10", "--out", str(tmp_path / "x.npz")]
    if "--object" not in extra:
        argv += ["--object", "cyl35"]
    assert main(argv + list(extra)) == 2
    err = capsys.readouterr().err
    assert field in err and len(err.strip().splitlines()) == 1, err


def test_real_hand_options_need_real(tmp_path, capsys):
    assert main(["collect", "--object", "cyl35", "--transitions", "10", "--port", "/dev/null",
                 "--out", str(tmp_path / "x.npz")]) == 2
    assert "only apply with --real" in capsys.readouterr().err
    assert main(["collect", "--object", "cyl35", "--transitions", "10", "--rate", "20",
                 "--out", str(tmp_path / "x.npz")]) == 2
    assert "only apply with --real" in capsys.readouterr().err


def test_a_reset_hand_grasps_from_the_open_angle_not_from_the_last_episode(emulator):
    from handplan.hardware.real_hand import open_real_hand

    with open_real_hand(emulator.path, 1_000_000, guard_exit=False, latency_ms=50.0) as hand:
        hand.reset()
        hand.apply((1.5, -1.5))
        assert not np.allclose(hand.command, hand.calibration.open_angle)
        hand.release()
        hand.reset()
        assert np.allclose(hand.command, hand.calibration.open_angle)
