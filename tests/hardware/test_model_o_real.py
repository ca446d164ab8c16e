"""The real three-servo hand (a Model-O) without hardware: its calibration, its marker layout through the
ArUco tracker, the driver and safety layer against the servo emulator over a pty, the bench commands, and
`collect --real` and `track --real` with SIGINT and SIGKILL mid-run leaving all three servos released.

Runs are short: quick grasps, collection at 40 Hz, a tracked plan of a few steps."""

from __future__ import annotations

import dataclasses
import json
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from cli_runs import run_cli  # noqa: E402  (tests/ is on sys.path)
from handplan.commands._flags import real_camera
from handplan.control import start_from_grasp
from handplan.data.dataset import Dataset
from handplan.emulator.camera import SyntheticCamera, synthetic_pose_source
from handplan.emulator.server import ServoEmulator
from handplan.emulator.state import emulator_state_provider
from handplan.errors import InputError
from handplan.hardware.servos.ticks import (
    calibration_for, calibration_from_dict, load_calibration, save_calibration,
)
from handplan.hardware.vision.marker_layout import MarkerLayout, layout_from_dict
from handplan.hardware.vision.markers import MarkerTracker, checked_layout
from handplan.hardware.real import open_for_tracking
from handplan.hardware.sim_hand import SimHand
from handplan.layout import discrete_actions, hand_layout
from handplan.planners import plan
from handplan.scenario import scenario_from_dict
from hardware_fixtures import FAST, LATENCY, QUICK_REOFFER_S, child_pids, wait_for  # noqa: E402

LAYOUT = hand_layout(3)
#: the Model-O's packaged calibration, grasping in fewer, larger steps (as the T42 tests' QUICK_GRASP)
QUICK = dataclasses.replace(calibration_for(None, "model_o"), grasp_step=0.01, grasp_period=0.02)
#: a short move of the grasped cylinder towards the pair, planned on the sim from its grasp (35.9, 103.3); the
#: emulated grasp leaves it there within a few millimetres (33..38 mm while it settles)
SHORT = {"name": "model_o_short", "object": "cyl35", "hand": "model_o",
         "goal": {"position": [32.0, 103.3], "tolerance": 2.0}, "workspace": {"x": [-40, 110], "y": [65, 125]},
         "planner": {"time": 5, "steps": [3, 15]}}
ENV_TIMEOUT = 240  # s: a loaded 2-core machine


def _released(emu) -> bool:
    return wait_for(lambda: not any(s.torque_enabled for s in emu.servos.values()), 10.0)


@pytest.fixture
def emu(tmp_path):
    """An emulated Model-O (three servos) holding cyl35, its quick-grasp calibration file beside it."""
    with ServoEmulator(baud=FAST, sim="cyl35", calibration=QUICK, reoffer="request",
                       reoffer_open_s=QUICK_REOFFER_S) as e:
        e.calibration_file = save_calibration(QUICK, tmp_path / "quick_model_o.yaml")
        yield e


# --- calibration and markers ---------------------------------------------------------------


def test_a_model_o_calibration_has_three_actuators_and_mismatches_are_one_line(tmp_path, capsys):
    cal = calibration_for(None, "model_o")
    assert cal.ids == (1, 2, 3) and cal.hand == "model_o" and cal.load_signs == (1.0, -1.0, -1.0)
    assert calibration_for(None, "blue").ids == (1, 2) and calibration_for(None, None).load_signs == (1.0, -1.0)
    assert load_calibration(save_calibration(cal, tmp_path / "mo.yaml")) == dataclasses.replace(
        cal, source=str(tmp_path / "mo.yaml"))
    three = cal.to_dict()
    with pytest.raises(InputError, match=r"actuators: 3 actuators, but the hand blue has 2 fingers"):
        calibration_from_dict(dict(three, hand="blue"), "x.yaml")
    with pytest.raises(InputError, match=r"actuators\[2\].id: actuators 1 and 3 use servo id 1"):
        calibration_from_dict(dict(three, actuators=[*three["actuators"][:2], dict(three["actuators"][2], id=1)]))
    with pytest.raises(InputError, match="has 2 actuators but the hand model_o has 3 fingers"):
        calibration_for(load_calibration(), "model_o")
    # track --real of a Model-O scenario with the T42's calibration: refused before anything is planned or moved
    scen = tmp_path / "short.yaml"
    scen.write_text(yaml.safe_dump(SHORT))
    r = run_cli(capsys, "track", scen, "--real", "--port", "/dev/null", "--camera", "synthetic",
                "--calibration", save_calibration(load_calibration(), tmp_path / "t42.yaml"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "has 2 actuators but the hand model_o has 3 fingers" in r.stderr
    r = run_cli(capsys, "hand", "emulate", "--hand", "model_o", "--calibration", tmp_path / "t42.yaml")
    assert r.returncode == 2 and "has 2 actuators but the hand model_o has 3 fingers" in r.stderr
    # a synthetic camera for three fingers on an emulator of two: one line, before anything moves
    with ServoEmulator(baud=FAST, sim=None) as t42:
        with pytest.raises(InputError, match="simulates a hand of 2 fingers; this run drives one of 3"):
            real_camera("synthetic", t42.path, 3)


def test_the_model_o_marker_layout_tracks_all_six_finger_points_through_the_tabs():
    layout = MarkerLayout.for_fingers(3)
    assert layout.finger_names == ("f1", "f2", "f3", "f4", "f5", "f6") and layout.width == 15
    assert [s.offset != (0.0, 0.0) for s in layout.fingers] == [False, False, True, False, False, True]
    assert layout_from_dict({"fingers": {"ids": [10, 11, 12, 13, 14, 15]}}, "m.yaml", fingers=3).fingers[2].offset \
        == layout.fingers[2].offset  # a file naming ids keeps the tabs
    with pytest.raises(InputError, match="fingers: expected 6 markers"):
        layout_from_dict({"fingers": [{"id": 2}] * 4}, "m.yaml", fingers=3)
    with pytest.raises(InputError, match="4 finger markers, for a hand of 2 fingers; this hand has 3"):
        checked_layout(MarkerLayout(), 3)

    hand = SimHand("cyl35", hand="model_o", seed=0)
    assert hand.grasp()
    with pytest.raises(InputError, match=r"a row of a hand of 3 fingers \(21 columns\); the marker layout is of 2"):
        SyntheticCamera(hand.observe).read()  # the T42's markers on a Model-O's rows
    camera = SyntheticCamera(hand.observe, layout=layout, obj="cyl35")
    tracker = MarkerTracker(camera, camera.intrinsics, layout)
    seen, errors = [], []
    for step in range(12):  # the pair flexed apart: the back finger's actuator (3) closes, the front's opens
        row = hand.observe()
        poses = camera.marker_poses(row)
        # the back finger's markers stand off its links, clear of the front finger's markers on theirs
        assert np.hypot(*np.subtract(poses["f3"][:2], poses["f1"][:2])) > 25.0
        assert np.hypot(*np.subtract(poses["f6"][:2], poses["f4"][:2])) > 16.0
        reading = tracker.measure(camera.render(row))
        assert reading.valid, reading.reason
        seen.append(reading.fingers_seen)
        errors.append(np.abs(reading.values[3:15] - row[3:15]) * 1000.0)
        hand.apply((0.0, -1.5, 1.5))
    assert np.all(seen)  # every marker, every frame
    # each finger marker reports its link's point, the tabs' offsets taken off (mm)
    assert np.max(errors) < 0.3, np.max(errors)


# --- the driver and the safety layer ------------------------------------------------------------


def test_the_driver_moves_and_releases_three_servos(emu):
    camera = synthetic_pose_source(emulator_state_provider(emu.path), fingers=3)
    servos = list(emu.servos.values())
    with open_for_tracking(emu.path, FAST, camera, calibration=QUICK, hand="model_o", latency_ms=LATENCY) as hand:
        assert hand.layout == LAYOUT
        # reset, grasp and the scenario started where the object is (as `track --real` without a plan)
        started, row = start_from_grasp(hand, scenario_from_dict(SHORT, "<short>"))
        assert started.start.kind == "state" and len(started.start.state) == 21
        assert np.allclose(started.start.state, row) and np.isfinite(row[:15]).all(), row
        assert all(s.torque_enabled and s.get("bus_watchdog") == 50 for s in servos)  # 1 s, armed on all three
        row = hand.observe()
        assert row.shape == (21,) and np.isfinite(row[:15]).all(), row
        loads = row[LAYOUT.loads]
        assert loads[0] > 0 and loads[1] < 0 and loads[2] < 0  # signed as the sim's: the thumb +, the pair -
        assert np.allclose(row[LAYOUT.actuator_angles], hand.last_status.angles)
        before = hand.command
        sent = hand.apply((0.0, 0.0, 1.5))
        assert sent.ok and sent.sent
        assert np.allclose(hand.command - before, [0.0, 0.0, 1.5 * QUICK.unit_angle])
        assert not hand.apply((1.0, -1.0)).ok  # two numbers for three actuators
        assert hand.stop_reason.kind == "invalid_action" and "expected 3 finite numbers" in hand.stop_reason.detail
        hand.reset()
        assert hand.grasp()
        emu.kill(3)  # the back finger's servo stops answering mid-run
        assert wait_for(lambda: not hand.apply((0.0, 1.0, 0.0)).ok, 5.0)
        assert hand.stop_reason.kind == "bus" and "servo 3 stopped answering" in hand.stop_reason.detail
        assert "torque released on servo 1, 2" in hand.stop_reason.detail
        assert not servos[0].torque_enabled and not servos[1].torque_enabled
        emu.revive(3)
    assert _released(emu)


def test_bench_commands_on_an_emulated_model_o(tmp_path, capsys):
    proc = subprocess.Popen([sys.executable, "-m", "handplan.cli", "hand", "emulate", "--hand", "model_o", "--sim",
                             "none", "--baud", str(FAST), "--duration", "120"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/"), proc.stderr.read() if proc.poll() is not None else port
        bus = ["--port", port, "--baud", str(FAST), "--hand", "model_o"]
        r = run_cli(capsys, "hand", "ping", *bus, "--json")
        assert r.returncode == 0 and [s["id"] for s in json.loads(r.stdout)["servos"]] == [1, 2, 3], r.stderr
        r = run_cli(capsys, "hand", "status", *bus, "--json")
        rows = json.loads(r.stdout)["servos"]
        assert [s["actuator"] for s in rows] == [1, 2, 3] and all(s["angle"] == QUICK.open_angle for s in rows)
        r = run_cli(capsys, "hand", "release", *bus, "--json")
        assert r.returncode == 0 and json.loads(r.stdout)["released"] == [1, 2, 3]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    assert proc.returncode == 0
    out = tmp_path / "mine.yaml"
    r = run_cli(capsys, "hand", "calibrate", "--hand", "model_o", "--open-ticks", "500,3600,3500",
                "--closed-ticks", "3500,600,700", "--out", out)
    assert r.returncode == 0, r.stderr
    cal = load_calibration(out)
    assert cal.hand == "model_o" and [a.direction for a in cal.actuators] == [1, -1, -1]
    r = run_cli(capsys, "hand", "calibrate", "--hand", "model_o", "--open-ticks", "500,3600", "--closed-ticks",
                "3500,600", "--out", tmp_path / "x.yaml")
    assert r.returncode == 2 and "expected 3 encoder positions" in r.stderr and len(r.stderr.splitlines()) == 1


# --- collect --real and track --real --------------------------------------------------------------


def _collect(emu, out, *extra) -> list[str]:
    return [sys.executable, "-m", "handplan.cli", "collect", "--real", "--hand", "model_o", "--port", emu.path,
            "--baud", str(FAST), "--camera", "synthetic", "--reset", "emulator", "--object", "cyl35",
            "--out", str(out), "--latency-ms", str(LATENCY), "--rate", "40",
            "--calibration", str(emu.calibration_file), *extra]


def _interruptible() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # Ctrl-C's default, as in a terminal (see test_collect_real)


def test_collect_real_on_a_model_o_sigint_mid_episode_releases_all_three_and_resume_finishes(tmp_path, emu):
    out = tmp_path / "mo.npz"
    args = ("--transitions", "16", "--max-episode-steps", "8", "--chunk", "4")
    err_file = tmp_path / "err.txt"
    proc = subprocess.Popen(_collect(emu, out, *args), stdout=subprocess.DEVNULL, stderr=open(err_file, "w"),
                            text=True, preexec_fn=_interruptible)
    try:
        # mid-episode: the first episode grasped and a few control steps in
        assert wait_for(lambda: "grasped, collecting" in err_file.read_text() or proc.poll() is not None, 150.0)
        assert proc.poll() is None, err_file.read_text()
        packets = emu.stats["packets"]
        assert wait_for(lambda: emu.stats["packets"] >= packets + 6, 30.0)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    finally:
        proc.kill()
    err = err_file.read_text()
    assert proc.returncode == 130, err
    assert _released(emu)
    recorded = int(re.search(r"stopped: (\d+) transitions recorded", err).group(1))
    r = subprocess.run(_collect(emu, out, *args, "--resume", "--json"), capture_output=True, text=True,
                       timeout=ENV_TIMEOUT)
    assert r.returncode == 0, r.stderr
    assert _released(emu)
    data = Dataset.load(out)
    assert len(data) == 16 and recorded > 0 and "resuming" in r.stderr
    assert data.layout == LAYOUT and data.states.shape == (16, 21) and data.actions.shape == (16, 3)
    assert data.metadata["hand"]["name"] == "model_o" and data.metadata["collected_on"] == "real hand"
    assert {tuple(a) for a in data.actions} <= {tuple(a) for a in discrete_actions(3)}
    assert np.isfinite(data.states[:, LAYOUT.loads]).all() and np.isfinite(data.states[:, LAYOUT.actuator_angles]).all()
    assert np.isfinite(data.states[:, :2]).all(axis=1).mean() > 0.9  # the camera saw the object
    assert len(np.unique(data.time_stamps)) == 16  # nothing recorded twice


def test_track_real_on_a_model_o_reaches_the_goal_and_sigkill_releases_all_three(tmp_path):
    # the object offered again by itself once the hand stands open, for the second run's grasp
    with ServoEmulator(baud=FAST, sim="cyl35", calibration=QUICK, reoffer_open_s=QUICK_REOFFER_S) as emu:
        _track_then_kill(tmp_path, emu, save_calibration(QUICK, tmp_path / "quick_model_o.yaml"))


def _track_then_kill(tmp_path, emu, calibration) -> None:
    scen = tmp_path / "short.yaml"
    scen.write_text(yaml.safe_dump(SHORT))
    plan(scenario_from_dict(SHORT, "<short>"), model="sim", seed=0).save(tmp_path / "plan.json")
    track = [sys.executable, "-m", "handplan.cli", "track", str(scen), "--real", "--port", emu.path, "--baud", str(FAST), "--camera", "synthetic", "--model", "sim",
             "--calibration", str(calibration)]
    # 5 Hz: the carrot on the sim model of three fingers takes about 60 ms a step, over 100 ms on a loaded
    # machine, where the pace check would refuse it at the 10 Hz of the T42's runs
    run = subprocess.run([*track, "--plan", str(tmp_path / "plan.json"), "--rate", "5", "--json", "--out",
                          str(tmp_path / "run.json")],
                         capture_output=True, text=True, timeout=ENV_TIMEOUT)
    assert run.returncode in (0, 1), f"{run.stderr} (the emulated object now at {emu.state_row()[:3]})"
    fig = json.loads(run.stdout)
    rows = np.array([[np.nan if v is None else v for v in r] for r in json.load(open(tmp_path / "run.json"))["rows"]])
    assert rows.shape == (fig["steps"] + 1, 21) and np.isfinite(rows[:, LAYOUT.loads]).all()
    assert np.isfinite(rows[:, :2]).all(axis=1).mean() >= 0.9  # the camera saw the object
    assert fig["stop"] == "goal", fig
    assert _released(emu)

    # open-loop: no model to time; killed while it drives
    proc = subprocess.Popen([*track, "--plan", str(tmp_path / "plan.json"), "--controller", "open-loop",
                             "--max-steps", "100000"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    servos = list(emu.servos.values())
    try:
        driving = wait_for(lambda: proc.poll() is not None or emu.phase == "held" and all(
            s.torque_enabled and s.get("bus_watchdog") == 50 for s in servos), timeout=120.0)
        assert driving and proc.poll() is None, f"track exited {proc.poll()}: {proc.stderr.read() if proc.poll() else ''}"
        assert child_pids(proc.pid)  # the release guardian
        proc.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        err = proc.communicate(timeout=60)[1]  # stderr closes once the guardian is done too
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert _released(emu), err
    assert "torque released on servo 1, 2, 3" in err, err
    assert all(s.last_heard >= killed for s in servos)
