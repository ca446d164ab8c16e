"""RealHand against the emulator over a real pty: grasp, moves, every safety limit, exits.

Also the calibration file and the `handplan hand` bench commands.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from handplan.cli import main
from handplan.errors import HandplanError, InputError
from handplan.hardware.servos.ticks import (
    ActuatorCalibration, calibration_from_dict, load_calibration, save_calibration,
)
from handplan.emulator.server import ServoEmulator
from handplan.hardware.hand import Hand
from handplan.hardware.vision.pose import PoseReading
from handplan.hardware.real_hand import open_real_hand
from handplan.hardware.safety import ANGLE_LIMITS, PAUSE_TEMPERATURE
from hardware_fixtures import FAST, LATENCY, QUICK_GRASP, child_pids, wait_for  # noqa: E402  (tests/ is on sys.path)

#: the default hand, grasping in fewer, larger steps to keep tests short
CAL = QUICK_GRASP


def _torque(emu) -> list[bool]:
    return [emu.servo(i).torque_enabled for i in CAL.ids]


@pytest.fixture
def sim_emu():
    with ServoEmulator(baud=FAST, sim="cyl35", calibration=CAL, publish_state=False) as e:
        yield e


@pytest.fixture
def free_emu():
    with ServoEmulator(baud=FAST, sim=None, calibration=CAL, publish_state=False) as e:
        yield e


def _open(emu, cal=CAL, **kw):
    return open_real_hand(emu.path, FAST, cal, latency_ms=LATENCY, **kw)


# --- calibration ---------------------------------------------------------------------------


def test_calibration_maps_ticks_both_directions():
    a = ActuatorCalibration(id=1, direction=1, min_ticks=400, max_ticks=3700)
    b = ActuatorCalibration(id=2, direction=-1, min_ticks=400, max_ticks=3700)
    assert a.to_angle(400) == 0.0 and b.to_angle(3700) == 0.0 and b.to_angle(400) == 1.0
    for angle in (0.02, 0.3, 0.9):
        assert abs(a.to_angle(a.to_ticks(angle)) - angle) < 1 / 3300
        assert abs(b.to_angle(b.to_ticks(angle)) - angle) < 1 / 3300
    cal = load_calibration()
    assert cal.ids == (1, 2) and cal.unit_angle == 0.00035


@pytest.mark.parametrize("text, field", [
    ("actuators: [[1, 2]", None),  # not YAML
    ("unit_angle: 0.1\n", "actuators"),
    ("actuators:\n - {id: 1, direction: 1, min_ticks: 400, max_ticks: 3700}\n"
     " - {id: 2, direction: 1, min_ticks: 400}\n", "actuators[1].max_ticks"),
    ("actuators:\n - {id: 1, direction: 0, min_ticks: 400, max_ticks: 3700}\n"
     " - {id: 2, direction: 1, min_ticks: 400, max_ticks: 3700}\n", "actuators[0].direction"),
    ("actuators:\n - {id: 1, direction: 1, min_ticks: 400, max_ticks: 3700}\n"
     " - {id: 2, direction: 1, min_ticks: 400, max_ticks: 3700}\ngrasp_load: 900\n", "grasp_load"),
    ("actuators:\n - {id: 1, direction: 1, min_ticks: 400, max_ticks: 3700}\n"
     " - {id: 2, direction: 1, min_ticks: 400, max_ticks: 3700}\ngrasp_lod: 90\n", "grasp_lod"),
])
def test_corrupted_calibration_names_file_and_field(tmp_path, text, field):
    path = tmp_path / "hand.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as exc:
        load_calibration(path)
    assert exc.value.source == str(path) and exc.value.field == field


def test_calibration_round_trips_through_its_file(tmp_path):
    cal = dataclasses.replace(load_calibration(), unit_angle=0.0005, grasp_load=90.0)
    back = load_calibration(save_calibration(cal, tmp_path / "c.yaml"))
    assert back.to_dict() == cal.to_dict()


# --- opening: one-line errors before anything moves --------------------------------------------------


def test_open_errors_come_before_anything_moves(free_emu, tmp_path):
    wrong_id = calibration_from_dict({**CAL.to_dict(), "actuators": [
        dict(id=1, direction=1, min_ticks=400, max_ticks=3700),
        dict(id=7, direction=-1, min_ticks=400, max_ticks=3700)]}, "hand7.yaml")
    with pytest.raises(InputError) as exc:
        _open(free_emu, wrong_id)
    assert exc.value.field == "actuators[1].id" and "servo 7" in str(exc.value)
    with pytest.raises(InputError, match="use --baud 1000000"):
        open_real_hand(free_emu.path, 57600, CAL, latency_ms=LATENCY)
    with pytest.raises(InputError, match="no such device"):
        open_real_hand(str(tmp_path / "ttyUSB0"), FAST, CAL)
    bad = tmp_path / "bad.yaml"
    bad.write_text("actuators: 3\n")
    with pytest.raises(InputError, match="bad.yaml"):
        open_real_hand(free_emu.path, FAST, bad)
    assert _torque(free_emu) == [False, False]
    assert all(free_emu.servo(i).get("goal_position") == round(free_emu.servo(i).position) for i in CAL.ids)


# --- the Hand protocol ------------------------------------------------------------------------


def test_grasp_observe_and_apply_move_by_lambda_gamma(sim_emu):
    with _open(sim_emu) as hand:
        assert isinstance(hand, Hand)
        hand.reset()
        assert _torque(sim_emu) == [True, True]
        assert hand.grasp(), hand.stop_reason
        row = hand.observe()
        assert row.shape == (13,) and np.all(np.isnan(row[:11]))  # no camera: pose columns NaN
        assert row[11] > 0.6 * CAL.grasp_load and row[12] < -0.6 * CAL.grasp_load  # signed like the RUM data
        assert sim_emu.phase == "held"
        start = hand.command
        action = np.array([1.5, -1.0])
        for _ in range(10):
            assert hand.apply(action).ok
            hand.observe()
        expected = start + 10 * CAL.unit_angle * action
        np.testing.assert_allclose(hand.command, expected, atol=1e-12)
        goals = [sim_emu.servo(a.id).get("goal_position") for a in CAL.actuators]
        assert wait_for(lambda: [sim_emu.servo(a.id).get("goal_position") for a in CAL.actuators]
                         == [a.to_ticks(v) for a, v in zip(CAL.actuators, expected)]), goals
        assert not hand.dropped() and hand.stop_reason is None
    assert _torque(sim_emu) == [False, False]


def test_reset_and_grasp_again(sim_emu):
    with _open(sim_emu) as hand:
        assert hand.grasp()
        hand.reset()  # opens: the object falls, the emulator offers it again
        assert wait_for(lambda: sim_emu.phase == "offered", timeout=3.0)
        assert hand.grasp(), hand.stop_reason


def test_angles_stay_in_the_limits(free_emu):
    cal = dataclasses.replace(CAL, unit_angle=0.05)
    with _open(free_emu, cal) as hand:
        hand.reset()
        sent = [hand.apply((-1.5, -1.0)) for _ in range(6)]
        assert [s.ok for s in sent[:3]] == [True] * 3 and sent[-1].ok is False
        np.testing.assert_allclose(sent[0].action, (-1.5, -1.0))  # inside the limits: sent as asked
        # the move that hit the limit says what was sent: actuator 1 only to the limit, actuator 2 in full
        last = next(s for s in sent if not s.ok)
        assert -1.5 < last.action[0] <= 0 and last.action[1] == -1.0
        assert str(hand.stop_reason).startswith("actuator_limit: actuator 1") and hand.stop_reason.kind == "actuator_limit"
        assert hand.dropped()
        lowest = cal.actuators[0].to_ticks(ANGLE_LIMITS[0])
        assert wait_for(lambda: free_emu.servo(1).get("goal_position") == lowest)
        assert hand.command[0] == ANGLE_LIMITS[0]


def test_move_refused_above_the_load_limit(free_emu):
    with _open(free_emu) as hand:
        hand.reset()
        free_emu.set_load(1, 300)  # Present Current units = RUM load at load_per_unit 1
        row = hand.observe()
        assert row[11] == 300
        goal = free_emu.servo(1).get("goal_position")
        assert hand.apply((1, 1)).ok is False
        assert hand.stop_reason.kind == "overload" and "refused" in str(hand.stop_reason)
        assert hand.command[0] == CAL.open_angle
        time.sleep(0.05)
        assert free_emu.servo(1).get("goal_position") == goal
        assert _torque(free_emu) == [False, False]


def test_pause_above_52_degrees_with_hysteresis(free_emu):
    with _open(free_emu) as hand:
        hand.reset()
        start = hand.command
        free_emu.set_temperature(2, PAUSE_TEMPERATURE + 3)
        hand.observe()
        sent = hand.apply((1, 1))
        assert sent.ok and sent.held and hand.paused  # holding still, not stopped
        np.testing.assert_array_equal(sent.action, (0, 0))  # nothing was sent
        np.testing.assert_array_equal(hand.command, start)
        free_emu.set_temperature(2, PAUSE_TEMPERATURE - 2)  # cooler, but not below the hysteresis
        hand.observe()
        assert hand.apply((1, 1)).ok and hand.paused
        np.testing.assert_array_equal(hand.command, start)
        free_emu.set_temperature(2, 45)
        hand.observe()
        assert hand.apply((1, 1)).ok and not hand.paused
        assert hand.command[0] > start[0] and not hand.dropped()


def test_watchdog_releases_torque_when_the_loop_stalls(free_emu):
    with _open(free_emu, watchdog_s=2.0) as hand:  # long enough that a loaded machine's stalls do not trip it
        hand.reset()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:  # a loop that keeps calling in (every 50 ms) keeps torque
            hand.observe()
            hand.apply((0, 0))
            stalled = time.monotonic()  # (after the last call)
            time.sleep(0.05)
        assert _torque(free_emu) == [True, True] and hand.stop_reason is None, hand.stop_reason
        # ... and one that stalls loses it
        assert wait_for(lambda: _torque(free_emu) == [False, False], timeout=15.0)
        assert time.monotonic() - stalled > 2.0
        assert str(hand.stop_reason).startswith("watchdog"), hand.stop_reason
        assert hand.apply((1, 1)).ok is False


def test_bus_that_stops_answering_leaves_the_hand_safe(free_emu):
    with _open(free_emu) as hand:
        hand.reset()
        free_emu.kill(2)
        row = hand.observe()
        assert np.all(np.isnan(row[11:13]))
        assert hand.dropped() and hand.stop_reason.kind == "bus"
        assert "servo 2 stopped answering" in str(hand.stop_reason) and "no answer" in str(hand.stop_reason)
        # the other servo is released, and the one that died is named as not confirmed
        assert free_emu.servo(1).torque_enabled is False
        assert "torque released on servo 1" in str(hand.stop_reason)
        assert hand.unreleased == [2] and "NOT confirmed on servo 2" in str(hand.stop_reason)
        assert "handplan hand release" in str(hand.stop_reason)
        assert hand.apply((1, 1)).ok is False
    # cut off from the host, the dead servo still stops by itself: its bus watchdog expires
    dead = free_emu.servo(2)
    assert wait_for(lambda: dead.bus_watchdog_tripped, timeout=10.0)
    assert dead.bus_watchdog_tripped_at - dead.last_heard > 1.0


def test_emulator_killed_mid_run_is_a_bus_stop_in_one_line():
    emu = ServoEmulator(baud=FAST, sim=None, calibration=CAL, publish_state=False).start()
    with _open(emu) as hand:
        hand.reset()
        emu.close()  # the line's other end is gone: termios/serial errors on every call
        row = hand.observe()
        assert np.all(np.isnan(row[11:13])) and hand.stop_reason.kind == "bus"
        assert "port failed" in str(hand.stop_reason) and "\n" not in str(hand.stop_reason)
        assert hand.unreleased == [1, 2] and "NOT confirmed on servo 1, 2" in str(hand.stop_reason)
        assert hand.apply((1, 1)).ok is False


def test_servo_bus_watchdogs_are_armed_while_driving(free_emu):
    from handplan.hardware.servos.control_table import BUS_WATCHDOG_ERROR
    from handplan.hardware.real_hand import bus_watchdog_units

    assert bus_watchdog_units(1.0) == 50 and bus_watchdog_units(0.3) == 15 and bus_watchdog_units(5.0) == 127
    with _open(free_emu, watchdog_s=2.0) as hand:
        assert [free_emu.servo(i).get("bus_watchdog") for i in CAL.ids] == [0, 0]
        hand.reset()
        assert [free_emu.servo(i).get("bus_watchdog") for i in CAL.ids] == [100, 100]
        assert hand.apply((0.5, 0.5)).ok
        # a servo whose watchdog expired refuses goals: after a silence long enough for that (half the
        # period), the next tick reads the watchdog too and sees it
        assert hand.bus.longest_silence(reset=True) < 1.0
        assert wait_for(lambda: hand.bus.longest_silence() > 1.0, timeout=10.0)
        free_emu.servo(2).set("bus_watchdog", BUS_WATCHDOG_ERROR)
        hand.observe()
        assert hand.stop_reason.kind == "watchdog" and "servo 2 stopped by its bus watchdog" in str(hand.stop_reason)
        assert _torque(free_emu) == [False, False] and hand.unreleased == []
        # the next reset clears the expired watchdog before it writes goals, and arms it again
        hand.reset()
        assert [free_emu.servo(i).get("bus_watchdog") for i in CAL.ids] == [100, 100]
        assert hand.apply((0.5, 0.5)).ok and _torque(free_emu) == [True, True]


def test_lost_replies_are_absorbed_by_retries():
    with ServoEmulator(baud=FAST, sim=None, calibration=CAL, publish_state=False, faults="lost=0.1,seed=1") as emu:
        with _open(emu, retries=6) as hand:
            hand.reset()
            for _ in range(30):
                hand.observe()
                assert hand.apply((0.5, 0.5)).ok, hand.stop_reason
        assert emu.stats["lost"] > 0


def test_hardware_error_during_a_run_stops_and_releases(free_emu):
    with _open(free_emu) as hand:
        hand.reset()
        free_emu.set_temperature(1, 85)
        hand.observe()
        assert hand.stop_reason.kind == "servo_fault" and "overheating" in str(hand.stop_reason)
        assert _torque(free_emu) == [False, False]


def test_with_block_releases_on_exception(free_emu):
    with pytest.raises(RuntimeError):
        with _open(free_emu) as hand:
            hand.reset()
            assert _torque(free_emu) == [True, True]
            raise RuntimeError("controller crashed")
    assert _torque(free_emu) == [False, False]


class _FixedPose:
    """A pose source that sees the object until told otherwise."""

    def __init__(self):
        self.values = np.arange(11, dtype=float)
        self.valid = True
        self.broken = False
        self.closed = False

    def read(self) -> PoseReading:
        if self.broken:
            raise OSError("camera unplugged")
        if self.valid:
            return PoseReading(self.values.copy(), True, stamp=time.monotonic())
        return PoseReading(np.full(11, np.nan), False, "object marker lost", time.monotonic())

    def close(self) -> None:
        self.closed = True


def test_pose_source_fills_the_row_and_a_lost_object_ends_the_episode(sim_emu):
    pose = _FixedPose()
    with _open(sim_emu, camera=pose) as hand:
        assert hand.grasp()
        row = hand.observe()
        np.testing.assert_array_equal(row[:11], pose.values)
        assert np.isfinite(row[11:13]).all()
        pose.valid = False
        for _ in range(3):
            assert np.all(np.isnan(hand.observe()[:11]))
        assert hand.dropped() and hand.stop_reason.kind == "object_lost" and "the camera lost it" in str(hand.stop_reason)
    assert pose.closed


def test_camera_failure_stops_and_releases(free_emu):
    pose = _FixedPose()
    with _open(free_emu, camera=pose) as hand:
        hand.reset()
        pose.broken = True
        row = hand.observe()
        assert np.all(np.isnan(row[:11])) and hand.stop_reason.kind == "camera"
        assert _torque(free_emu) == [False, False]


# --- signals and interpreter exit, in a child process -------------------------------------------------------

_CHILD = textwrap.dedent("""
    import signal, sys, time
    # Ctrl-C as a terminal delivers it: a parent started in the background (CI) hands its
    # children SIGINT ignored, and Python then never raises KeyboardInterrupt
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from handplan.hardware.servos.ticks import load_calibration
    from handplan.hardware.real_hand import open_real_hand
    port, use_with = sys.argv[1], sys.argv[2] == "with"
    hand = open_real_hand(port, 1000000, None, latency_ms=50)
    def loop():
        hand.reset()
        print("ready", flush=True)
        while True:
            hand.observe()
            hand.apply((0, 0))
            time.sleep(0.05)
    if use_with:
        with hand:
            loop()
    else:
        loop()
""")


@pytest.mark.parametrize("sig, mode", [(signal.SIGTERM, "with"), (signal.SIGINT, "with"), (signal.SIGTERM, "bare")])
def test_signals_leave_the_hand_released(free_emu, sig, mode):
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, free_emu.path, mode], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        assert _torque(free_emu) == [True, True]
        proc.send_signal(sig)
        proc.wait(timeout=30)  # a loaded CI machine can take a while to unwind and exit
    finally:
        proc.kill()
    assert wait_for(lambda: _torque(free_emu) == [False, False], timeout=1.0)
    if sig == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM


_CLOSE_UNDER_CTRL_C = textwrap.dedent("""
    import os, signal, sys, threading, time
    import numpy as np
    signal.signal(signal.SIGINT, signal.default_int_handler)  # as a terminal delivers Ctrl-C (see _CHILD)
    from handplan.hardware.vision.pose import PoseReading
    from handplan.hardware.vision.pose_reader import BackgroundPoseSource
    from handplan.hardware.real_hand import open_real_hand

    class SlowCamera:  # a frame takes until `frame_done`: closing the hand waits for its reader thread
        frame_done, closed = threading.Event(), False
        def read(self):
            self.frame_done.wait(10.0)
            return PoseReading(np.full(11, np.nan), False, "no object", time.monotonic())
        def close(self):
            self.closed = True

    camera = SlowCamera()
    reader = BackgroundPoseSource(camera)
    hand = open_real_hand(sys.argv[1], 1000000, None, camera=reader, latency_ms=50, guard_exit=False)
    hand.reset()
    handler = signal.getsignal(signal.SIGINT)

    def ctrl_c():
        for _ in range(5):
            time.sleep(0.05)
            os.kill(os.getpid(), signal.SIGINT)
        camera.frame_done.set()

    threading.Thread(target=ctrl_c).start()
    try:
        hand.close()
    except KeyboardInterrupt:
        print("interrupted after close", flush=True)
    print(camera.closed, reader._thread.is_alive(), hand.unreleased, signal.getsignal(signal.SIGINT) is handler,
          flush=True)
""")


def test_closing_gives_back_the_sigterm_handler(free_emu):
    handler = signal.getsignal(signal.SIGTERM)
    hand = _open(free_emu)
    assert signal.getsignal(signal.SIGTERM) is not handler  # SIGTERM releases the hand while it is open
    hand.close()
    assert signal.getsignal(signal.SIGTERM) is handler


def test_ctrl_c_repeated_during_close_cannot_cut_it_short(free_emu):
    """Five SIGINTs 50 ms apart while the hand closes: the release, the reader thread's join and the camera's
    close all run to their end (a reader left running into interpreter exit can abort it: "FATAL: exception
    not rethrown"); the Ctrl-C comes after, once."""
    r = subprocess.run([sys.executable, "-c", _CLOSE_UNDER_CTRL_C, free_emu.path], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ["interrupted after close", "True False [] True"], r.stdout
    assert _torque(free_emu) == [False, False]


def test_sigkill_of_the_driver_and_its_guardian_leaves_the_servos_stopped_by_their_watchdogs(free_emu):
    """Nothing on the host can act: the servos' own Bus Watchdog stops them. An XM servo's watchdog
    halts the motion and keeps torque on (holding), and so does the emulated one."""
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, free_emu.path, "with"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        assert wait_for(lambda: child_pids(proc.pid), timeout=10.0)
        guardians = child_pids(proc.pid)
        for pid in guardians:
            os.kill(pid, signal.SIGKILL)
        os.kill(proc.pid, signal.SIGKILL)
        killed = time.monotonic()
        proc.wait(timeout=30)
    finally:
        proc.kill()
    servos = [free_emu.servo(i) for i in CAL.ids]
    assert wait_for(lambda: all(s.bus_watchdog_tripped for s in servos), timeout=15.0)
    for s in servos:
        # (a packet already on the line when the kill landed may still be heard just after it)
        assert s.bus_watchdog_tripped_at > killed and s.bus_watchdog_tripped_at - s.last_heard > 1.0
        assert s.torque_enabled and s.get("goal_position") == round(s.position)  # stopped, holding
    assert all(s.get("moving") == 0 for s in servos)


# --- bench commands -------------------------------------------------------------------------------


def test_bench_commands_against_the_emulator(free_emu, capsys, tmp_path):
    port = ["--port", free_emu.path, "--baud", str(FAST)]
    assert main(["hand", "ping", *port, "--json"]) == 0
    assert [s["id"] for s in json.loads(capsys.readouterr().out)["servos"]] == [1, 2]
    free_emu.servo(1).set("torque_enable", 1)
    free_emu.set_load(1, 42)
    assert main(["hand", "status", *port, "--json"]) == 0
    servos = json.loads(capsys.readouterr().out)["servos"]
    assert servos[0]["torque"] is True and servos[0]["load"] == 42 and servos[1]["angle"] == CAL.open_angle
    assert servos[0]["bus_watchdog"] == 0
    free_emu.servo(1).set("bus_watchdog", 0xFF)  # expired: the servo stopped itself
    assert main(["hand", "status", *port]) == 0
    assert "bus watchdog expired" in capsys.readouterr().out.splitlines()[1]
    assert main(["hand", "release", *port, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["released"] == [1, 2] and _torque(free_emu) == [False, False]
    assert main(["hand", "ping", "--port", free_emu.path]) == 2  # 57600: wrong baud
    assert "use --baud 1000000" in capsys.readouterr().err
    assert main(["hand", "status", "--port", str(tmp_path / "nothing")]) == 2
    assert "no such device" in capsys.readouterr().err


class _Bench(io.StringIO):
    """Stdin of a person at the bench: before each Enter, move the finger as the prompt asks."""

    def __init__(self, emu, moves):
        super().__init__()
        self.emu, self.moves = emu, list(moves)

    def readline(self, *a):
        servo, ticks = self.moves.pop(0)
        with self.emu.lock:
            self.emu.servo(servo).position = float(ticks)
            self.emu.servo(servo).update(0.0, 0.0, 0.0)
        return "\n"


def test_interactive_calibration_writes_the_file(free_emu, monkeypatch, capsys, tmp_path):
    out = tmp_path / "mine.yaml"
    monkeypatch.setattr(sys, "stdin", _Bench(free_emu, [(1, 500), (1, 3500), (2, 3600), (2, 600)]))
    assert main(["hand", "calibrate", "--port", free_emu.path, "--baud", str(FAST), "--out", str(out)]) == 0
    cal = load_calibration(out)
    assert cal.actuators[0] == ActuatorCalibration(1, 1, 500, 3500)
    assert cal.actuators[1] == ActuatorCalibration(2, -1, 600, 3600)
    assert "actuator 1 (servo 1" in capsys.readouterr().err
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))  # no answers: a one-line error, no file
    assert main(["hand", "calibrate", "--port", free_emu.path, "--baud", str(FAST), "--out",
                 str(tmp_path / "x.yaml")]) == 2
    assert not (tmp_path / "x.yaml").exists()
    assert main(["hand", "calibrate", "--open-ticks", "400,3700", "--closed-ticks", "420,400", "--out",
                 str(tmp_path / "y.yaml")]) == 2
    assert "did the finger move" in capsys.readouterr().err


def test_closed_hand_refuses_work(free_emu):
    hand = _open(free_emu)
    hand.close()
    hand.close()  # idempotent
    with pytest.raises(HandplanError):
        hand.reset()
    assert hand.apply((1, 1)).ok is False


def test_status_watch_into_a_pipe_that_closes_exits_quietly(free_emu):
    proc = subprocess.Popen([sys.executable, "-m", "handplan.cli", "hand", "status", "--port", free_emu.path, "--baud",
                             str(FAST), "--watch", "0.05"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.stdout.readline().split()[0] == b"servo"  # the table's header: it is watching
        proc.stdout.close()  # what `| head -1` does once it has its line
        err = proc.stderr.read().decode()
        proc.wait(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0 and err == "", err


_DRIVER = textwrap.dedent("""
    import os, sys
    from handplan.hardware.servos.release_guardian import ReleaseGuardian
    guardian = ReleaseGuardian(sys.argv[1], 1000000, (1, 2))
    if sys.argv[2] == "dismiss":
        guardian.dismiss()  # the driver released the hand itself
    print(guardian.pid, flush=True)
    os._exit(0)  # no finally, no atexit: as under SIGKILL
""")


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] == "Z"
    except FileNotFoundError:
        return True


@pytest.mark.parametrize("how", ["dismiss", "vanish"])
def test_release_guardian_releases_only_when_its_driver_vanishes(free_emu, how):
    from handplan.hardware.servos.bus import ServoBus

    with ServoBus(free_emu.path, FAST, latency_ms=LATENCY) as bus:
        for i in CAL.ids:
            bus.write(i, "torque_enable", 1)
    packets = free_emu.stats["packets"]
    run = subprocess.run([sys.executable, "-c", _DRIVER, free_emu.path, how], capture_output=True, text=True,
                         timeout=60)
    guardian = int(run.stdout.split()[0])
    assert wait_for(lambda: _gone(guardian), timeout=30.0)
    if how == "dismiss":  # it exits without a byte on the bus
        assert free_emu.stats["packets"] == packets and _torque(free_emu) == [True, True]
        assert run.stderr == ""
    else:
        assert _torque(free_emu) == [False, False]
        assert "died without releasing it: torque released on servo 1, 2" in run.stderr


# --- the release guardian runs the driver's own code; one process per port ------------------------------


def _driver(port: str, cwd=None) -> subprocess.Popen:
    # -P: the driver itself imports the installed handplan, not the working folder's
    return subprocess.Popen([sys.executable, "-P", "-c", _CHILD, port, "with"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=cwd)


def test_release_guardian_ignores_a_release_guardian_in_the_working_folder(free_emu, tmp_path):
    fake = tmp_path / "handplan" / "hardware"
    fake.mkdir(parents=True)
    (tmp_path / "handplan" / "__init__.py").write_text("")
    (fake / "__init__.py").write_text("")
    (fake / "release_guardian.py").write_text("import sys\nsys.stdin.read()  # waits for the driver, releases nothing\n")
    proc = _driver(free_emu.path, cwd=tmp_path)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        assert _torque(free_emu) == [True, True]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        assert wait_for(lambda: _torque(free_emu) == [False, False], timeout=10.0)
        assert "died without releasing it: torque released on servo 1, 2" in proc.stderr.read()
    finally:
        proc.kill()


def test_release_guardian_not_the_drivers_own_is_refused_before_anything_moves(free_emu, monkeypatch):
    from handplan.hardware.servos import release_guardian

    monkeypatch.setattr(release_guardian, "module_file", lambda: "/elsewhere/release_guardian.py")
    with pytest.raises(HandplanError, match="not the driver's own /elsewhere/release_guardian.py"):
        _open(free_emu)
    assert _torque(free_emu) == [False, False]
    monkeypatch.undo()
    _open(free_emu).close()  # the port was given back


def test_a_second_process_on_the_port_is_refused_and_the_first_drives_on(free_emu, tmp_path):
    link = tmp_path / "ttyT42"
    link.symlink_to(free_emu.path)
    proc = _driver(free_emu.path)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        for cmd in (("status", "--port", str(link)), ("release", "--port", free_emu.path)):
            r = subprocess.run([sys.executable, "-m", "handplan.cli", "hand", *cmd, "--baud", str(FAST)],
                               capture_output=True, text=True, timeout=60)
            assert r.returncode == 2 and r.stdout == ""
            assert r.stderr.count("\n") == 1 and f"is in use by pid {proc.pid} (" in r.stderr, r.stderr
            assert _torque(free_emu) == [True, True]  # the release was refused: the driver holds the hand
        packets = free_emu.stats["packets"]
        assert wait_for(lambda: free_emu.stats["packets"] > packets + 10)  # still driving
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM and wait_for(lambda: _torque(free_emu) == [False, False])
    assert proc.stderr.read() == ""  # no stop, no fault while the others were refused


_STALE = textwrap.dedent("""
    import fcntl, os, sys
    fd = os.open(sys.argv[1], os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    fcntl.flock(fd, fcntl.LOCK_EX)
    if os.fork() == 0:  # the child keeps the lock it inherited
        sys.stdin.read()
        os._exit(0)
    print(os.getpid(), flush=True)
    os._exit(0)  # the process that took the lock is gone
""")


def test_a_lock_whose_holder_died_does_not_block_the_release(free_emu):
    from handplan.hardware.servos.bus import ServoBus

    with ServoBus(free_emu.path, FAST, latency_ms=LATENCY) as bus:
        for i in CAL.ids:
            bus.write(i, "torque_enable", 1)
    keeper = subprocess.Popen([sys.executable, "-c", _STALE, free_emu.path], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        taker = int(keeper.stdout.readline())
        assert wait_for(lambda: _gone(taker))
        r = subprocess.run([sys.executable, "-m", "handplan.cli", "hand", "release", "--port", free_emu.path,
                            "--baud", str(FAST)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert _torque(free_emu) == [False, False]
    finally:
        keeper.stdin.close()
        keeper.kill()


_FORKS = textwrap.dedent("""
    import os, sys
    from handplan.hardware.servos.bus import ServoBus
    bus = ServoBus(sys.argv[1], 1000000).open()
    if os.fork() == 0:  # a forked helper: it must not keep the port locked
        sys.stdin.read()
        os._exit(0)
    print("forked", flush=True)
    os._exit(0)
""")


def test_a_forked_child_does_not_keep_the_port_locked(free_emu):
    from handplan.hardware.servos.port_lock import PortInUse, PortLock

    proc = subprocess.Popen([sys.executable, "-c", _FORKS, free_emu.path], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "forked"
        proc.wait(timeout=30)
        # the child closes its copy first thing after the fork, but it may not have run yet when its parent
        # exits: wait for it (a child that kept the lock would hold it for as long as it waits on stdin)

        def acquired() -> bool:
            try:
                lock = PortLock(free_emu.path).acquire()
            except PortInUse:
                return False
            held = lock.held and not lock.stale
            lock.release()
            return held

        assert wait_for(acquired, timeout=10.0)
    finally:
        proc.stdin.close()
        proc.kill()


_TOGGLES = textwrap.dedent("""
    import fcntl, os, sys, time
    fd = os.open(sys.argv[1], os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    print("toggling", flush=True)
    end = time.monotonic() + float(sys.argv[2])
    while time.monotonic() < end:  # the lock taken and dropped as fast as a dying holder's files close
        fcntl.flock(fd, fcntl.LOCK_EX)
        fcntl.flock(fd, fcntl.LOCK_UN)
""")


def test_a_lock_that_goes_while_its_holder_is_looked_up_is_taken_not_blamed_on_no_one():
    """The race a release guardian meets as the driver it watches dies: the lock fails, and by the time
    the lock table is read its holder is gone. That is a free port to take again, never "in use by
    another process" (which made the guardian leave the hand torqued)."""
    from handplan.hardware.servos.port_lock import PortInUse, PortLock

    master, slave = os.openpty()
    port = os.ttyname(slave)
    proc = subprocess.Popen([sys.executable, "-c", _TOGGLES, port, "20"], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "toggling"
        blamed, taken, deadline = [], 0, time.monotonic() + 15.0
        while len(blamed) + taken < 2000 and time.monotonic() < deadline:
            try:
                lock = PortLock(port).acquire()
            except PortInUse as exc:
                blamed.append(exc.pid)
                continue
            taken += lock.held
            lock.release()
        assert taken > 0 and set(blamed) <= {proc.pid}, (taken, blamed.count(None), len(blamed))
    finally:
        proc.kill()
        proc.wait()
        os.close(master)
        os.close(slave)
