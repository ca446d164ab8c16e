"""`handplan track --real` end to end without hardware: bytes to the servo emulator over a pty,
marker images from the synthetic camera through the ArUco tracker."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from handplan.hardware.emulator import ServoEmulator
from handplan.planners import plan
from handplan.scenario import scenario_from_dict
from scenario_fixtures import SMALL  # noqa: E402  (tests/ is on sys.path)


@pytest.fixture
def emulator():
    with ServoEmulator(baud=1_000_000, sim="cyl35", publish_state=True) as e:
        yield e


def test_track_real_on_the_emulator_with_the_synthetic_camera(tmp_path, emulator):
    sc = scenario_from_dict(SMALL, "<small>")
    p = plan(sc, model="sim", seed=0)
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    p.save(tmp_path / "plan.json")
    run = subprocess.run([sys.executable, "-m", "handplan.cli", "track", str(scen), "--plan", str(tmp_path / "plan.json"),
                          "--real", "--port", emulator.path, "--baud", "1000000", "--camera", "synthetic",
                          "--model", "sim", "--json", "--out", str(tmp_path / "run.json")],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode in (0, 1), run.stderr
    fig = json.loads(run.stdout)
    doc = json.load(open(tmp_path / "run.json"))
    rows = np.array([[np.nan if v is None else v for v in r] for r in doc["rows"]], dtype=float)
    assert len(rows) == fig["steps"] + 1 and fig["steps"] > 5
    # the camera saw the object every step, and the servos' loads are in the rows
    assert np.isfinite(rows[:, :2]).all() and np.isfinite(rows[:, 11:13]).all()
    assert fig["stop"] == "goal", fig
    # torque is off once the command has exited
    assert not any(s.torque_enabled for s in emulator.servos.values())


def test_track_real_needs_a_port_and_a_camera(tmp_path):
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    r = subprocess.run([sys.executable, "-m", "handplan.cli", "track", str(scen), "--real"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--port" in r.stderr and "Traceback" not in r.stderr


def test_track_real_without_a_plan_plans_from_its_own_grasp(tmp_path, emulator):
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    run = subprocess.run([sys.executable, "-m", "handplan.cli", "track", str(scen), "--real", "--port", emulator.path,
                          "--baud", "1000000", "--camera", "synthetic", "--model", "sim", "--json",
                          "--out", str(tmp_path / "run.json")], capture_output=True, text=True, timeout=300)
    assert run.returncode in (0, 1), run.stderr
    fig = json.loads(run.stdout)
    assert fig["plan"] == "planned from the real grasp" and fig["stop"] == "goal", fig
    rows = json.load(open(tmp_path / "run.json"))["rows"]
    assert len(rows) == fig["steps"] + 1
    assert not any(s.torque_enabled for s in emulator.servos.values())
