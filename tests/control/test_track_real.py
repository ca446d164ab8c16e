"""`handplan track --real` end to end without hardware: bytes to the servo emulator over a pty,
marker images from the synthetic camera through the ArUco tracker.

The first run is the user's, whole: 10 Hz and the default calibration. The others grasp in fewer,
larger steps (`QUICK_GRASP`) and run at 20 Hz: the same pipeline, sooner."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from handplan.cli import main
from handplan.hardware.calibration import save_calibration
from handplan.emulator.server import ServoEmulator
from handplan.planners import plan
from handplan.scenario import scenario_from_dict
from hardware_fixtures import QUICK_GRASP, child_pids, wait_for  # noqa: E402  (tests/ is on sys.path)
from scenario_fixtures import SMALL  # noqa: E402

# Hz: the user's 10 Hz. track --real refuses a controller slower than its period (the pace check), and the
# carrot on the sim model takes up to ~50 ms a step on a loaded 2-core machine: 20 Hz made these runs flaky
QUICK_RATE = "10"


@pytest.fixture
def default_emulator():
    """The emulated default hand, as `handplan hand emulate` runs it."""
    with ServoEmulator(baud=1_000_000, sim="cyl35", publish_state=True) as e:
        yield e


@pytest.fixture
def emulator(tmp_path):
    """The emulated hand grasping quickly; `quick` are the track options that use its calibration file."""
    with ServoEmulator(baud=1_000_000, sim="cyl35", publish_state=True, calibration=QUICK_GRASP) as e:
        e.quick = ["--calibration", str(save_calibration(QUICK_GRASP, tmp_path / "quick_grasp.yaml")),
                   "--rate", QUICK_RATE]
        yield e


def test_track_real_on_the_emulator_with_the_synthetic_camera(tmp_path, default_emulator):
    sc = scenario_from_dict(SMALL, "<small>")
    p = plan(sc, model="sim", seed=0)
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    p.save(tmp_path / "plan.json")
    run = subprocess.run([sys.executable, "-m", "handplan.cli", "track", str(scen), "--plan", str(tmp_path / "plan.json"),
                          "--real", "--port", default_emulator.path, "--baud", "1000000", "--camera", "synthetic",
                          "--model", "sim", "--json", "--out", str(tmp_path / "run.json")],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode in (0, 1), run.stderr
    fig = json.loads(run.stdout)
    doc = json.load(open(tmp_path / "run.json"))
    rows = np.array([[np.nan if v is None else v for v in r] for r in doc["rows"]], dtype=float)
    assert len(rows) == fig["steps"] + 1 and fig["steps"] > 5
    # the camera saw the object (on a loaded machine a frame can miss its tick: the loop holds then, and
    # the row of that step has no position), and the servos' loads are in every row
    seen = np.isfinite(rows[:, :2]).all(axis=1)
    assert seen[0] and seen[-1] and seen.mean() >= 0.9, f"{(~seen).sum()} of {len(seen)} rows without the object"
    assert np.isfinite(rows[:, 11:13]).all()
    assert fig["stop"] == "goal", fig
    # torque is off once the command has exited
    assert not any(s.torque_enabled for s in default_emulator.servos.values())


def test_track_real_needs_a_port_and_a_camera(tmp_path):
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    r = subprocess.run([sys.executable, "-m", "handplan.cli", "track", str(scen), "--real"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--port" in r.stderr and "Traceback" not in r.stderr


def test_track_rate_is_checked_and_only_applies_with_real(tmp_path, capsys):
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    assert main(["track", str(scen), "--rate", "20"]) == 2
    assert "only apply with --real" in capsys.readouterr().err
    for bad in ("0", "51", "inf"):
        assert main(["track", str(scen), "--real", "--port", "/dev/null", "--camera", "synthetic", "--rate", bad]) == 2
        err = capsys.readouterr().err
        assert "--rate: expected a control rate in Hz >= 1 and <= 50" in err and len(err.strip().splitlines()) == 1, err
    # the controller is timed against the period of the rate asked for, before anything moves
    assert main(["track", str(scen), "--real", "--port", "/dev/null", "--camera", "synthetic", "--rate", "50",
                 "--controller", "mppi", "--model", "sim", "--option", "samples=32"]) == 2
    err = capsys.readouterr().err
    assert "more than the 20 ms control period" in err and "watchdog" in err, err


def test_track_real_without_a_plan_plans_from_its_own_grasp(tmp_path, emulator):
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    run = subprocess.run([sys.executable, "-m", "handplan.cli", "track", str(scen), "--real", "--port", emulator.path,
                          "--baud", "1000000", "--camera", "synthetic", "--model", "sim", "--json",
                          "--out", str(tmp_path / "run.json"), *emulator.quick],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode in (0, 1), run.stderr
    fig = json.loads(run.stdout)
    assert fig["plan"] == "planned from the real grasp" and fig["stop"] == "goal", fig
    rows = json.load(open(tmp_path / "run.json"))["rows"]
    assert len(rows) == fig["steps"] + 1
    assert not any(s.torque_enabled for s in emulator.servos.values())


def test_sigkill_of_track_real_leaves_the_hand_released(tmp_path, emulator):
    """kill -9 runs nothing in the tracker: its release guardian releases torque, and the servos' own
    bus watchdogs were armed to stop them had the guardian been killed too."""
    sc = scenario_from_dict(SMALL, "<small>")
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    plan(sc, model="sim", seed=0).save(tmp_path / "plan.json")
    proc = subprocess.Popen([sys.executable, "-m", "handplan.cli", "track", str(scen), "--plan",
                             str(tmp_path / "plan.json"), "--real", "--port", emulator.path, "--baud", "1000000",
                             "--camera", "synthetic", "--model", "sim", "--max-steps", "100000", *emulator.quick],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    servos = list(emulator.servos.values())
    try:
        # driving: torque on, the servos' watchdogs armed (1 s), the object grasped
        driving = wait_for(lambda: proc.poll() is not None or emulator.phase == "held" and all(
            s.torque_enabled and s.get("bus_watchdog") == 50 for s in servos), timeout=120.0)
        assert driving and proc.poll() is None, f"track exited {proc.poll()}: {proc.stderr.read() if proc.poll() else ''}"
        assert child_pids(proc.pid)  # the guardian
        proc.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        err = proc.communicate(timeout=60)[1]  # stderr closes once the guardian is done too
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert wait_for(lambda: not any(s.torque_enabled for s in servos), timeout=10.0)
    assert "died without releasing it: torque released on servo 1, 2" in err, err
    assert all(s.last_heard >= killed for s in servos)  # the guardian's torque-off reached them
    assert "Traceback" not in err


def test_a_servo_dying_mid_run_is_named_and_the_other_released(tmp_path, emulator):
    sc = scenario_from_dict(SMALL, "<small>")
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    plan(sc, model="sim", seed=0).save(tmp_path / "plan.json")
    proc = subprocess.Popen([sys.executable, "-m", "handplan.cli", "track", str(scen), "--plan",
                             str(tmp_path / "plan.json"), "--real", "--port", emulator.path, "--baud", "1000000",
                             "--camera", "synthetic", "--model", "sim", "--max-steps", "100000", *emulator.quick],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for(lambda: emulator.phase == "held" and all(
            s.torque_enabled for s in emulator.servos.values()), timeout=120.0), proc.poll()
        emulator.kill(2)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    # during the grasp the run ends with the grasp's error (exit 2), while tracking as a stopped hand (exit 1)
    said = {1: out, 2: err}.get(proc.returncode)
    assert said is not None, (proc.returncode, err)
    assert "bus: servo 2 stopped answering" in said and "torque released on servo 1" in said, said
    assert not emulator.servo(1).torque_enabled
    assert "release NOT confirmed on servo 2" in err and "handplan hand release --port" in err
    assert "Traceback" not in err


def test_emulator_killed_mid_run_ends_track_real_in_one_line(tmp_path):
    from handplan.emulator.state import emulator_state_provider

    sc = scenario_from_dict(SMALL, "<small>")
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    plan(sc, model="sim", seed=0).save(tmp_path / "plan.json")
    quick = ["--calibration", str(save_calibration(QUICK_GRASP, tmp_path / "quick_grasp.yaml"))]
    emu = subprocess.Popen([sys.executable, "-m", "handplan.cli", "hand", "emulate", "--baud", "1000000", *quick],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    track = None
    try:
        port = emu.stdout.readline().strip()
        state = emulator_state_provider(port)
        track = subprocess.Popen([sys.executable, "-m", "handplan.cli", "track", str(scen), "--plan",
                                  str(tmp_path / "plan.json"), "--real", "--port", port, "--baud", "1000000",
                                  "--camera", "synthetic", "--model", "sim", "--max-steps", "100000", *quick],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # driving: the fingers press the object
        assert wait_for(lambda: np.all(np.abs(state()[11:13]) > 5), timeout=120.0), track.poll()
        emu.send_signal(signal.SIGKILL)
        out, err = track.communicate(timeout=120)
    finally:
        emu.kill()
        if track is not None:
            track.kill()
    assert "Traceback" not in err and "termios" not in err, err
    said = {1: out, 2: err}.get(track.returncode)
    assert said is not None, (track.returncode, err)
    assert "port failed" in said or "no answer" in said or "object_lost" in said, said
