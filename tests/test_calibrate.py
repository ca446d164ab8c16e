"""Sim-to-real calibration, checked on a sim hand of known parameters."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from handplan.calibration.fit import (calibrate, calibrated_object, hand_yaml, read_paths, save_calibrated_hand,
                                      split_paths, to_sim_frame)
from handplan.calibration.parameters import PARAMETERS, ParameterSpace, parse_parameters
from handplan.data.collection import replay_paths
from handplan.data.dataset import Dataset
from handplan.dynamics.hand_params import load_hand
from handplan.dynamics.planar_hand import PlanarHand
from handplan.dynamics.transfer import episode_paths
from handplan.errors import InputError

#: the hidden hand: blue, its actuators 25 % faster and its loads 20 % smaller per force
TRUTH = {"unit_angle": 1.25, "load_scale": 0.8}


def _sequences():
    """Three short paths: lateral pushes both ways, with a squeeze between."""
    def seg(a, n):
        return np.repeat(np.array([a], float), n, axis=0)

    return [np.vstack([seg((-1, 1), 70), seg((1, 1), 20), seg((1, -1), 40)]),
            np.vstack([seg((1, -1), 70), seg((-1, -1), 20), seg((-1, 1), 40)]),
            np.vstack([seg((0, 1.5), 30), seg((-1, 1), 60), seg((1.5, 0), 40)])]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("calibrate")
    blue = load_hand("blue")
    hidden = dataclasses.replace(blue, unit_angle=TRUTH["unit_angle"] * blue.unit_angle,
                                 load_scale=TRUTH["load_scale"] * blue.load_scale, name="hidden")
    episodes = replay_paths("cyl35", hidden, _sequences(), seed=1)
    data = Dataset.from_episodes(episodes, {"object": "cyl35", "hand": {"name": "hidden"}, "strategy": "validation"})
    data.save(d / "paths.npz")
    return {"dir": d, "data": data, "hidden": hidden}


def test_calibration_recovers_known_parameters_within_10_percent(recorded):
    paths = episode_paths(recorded["data"])
    # one window per path, from its grasp at rest: the sim restarts exactly where the hidden hand was
    result = calibrate(paths, "cyl35", "blue", ["unit_angle", "load_scale"], budget=40, horizon=120, stride=1000,
                       workers=2)
    print("\nfound", result.values, result.train)
    for name, truth in TRUTH.items():
        assert abs(result.values[name] / truth - 1.0) < 0.10, f"{name}: {result.values[name]:.3f} vs {truth}"
    assert result.train["after"]["cost"] < 0.5 * result.train["before"]["cost"]
    assert result.evaluations <= 40


def test_parameter_space_maps_unit_coordinates_to_hands():
    space = ParameterSpace(load_hand("red"), tuple(parse_parameters("stiffness_distal,palm_y,unit_angle")))
    start = space.start_unit()
    assert space.hand(start) == load_hand("red")
    unit = {"stiffness_distal": 1.0, "palm_y": 1.0, "unit_angle": 0.0}
    hand = space.hand(np.array([unit[p.name] for p in space.parameters]))
    red = load_hand("red")
    assert hand.fingers[0].stiffness[1] == pytest.approx(3.0 * red.fingers[0].stiffness[1])
    # both fingers move by the same factor: they keep their difference
    assert hand.fingers[1].stiffness[1] == pytest.approx(3.0 * red.fingers[1].stiffness[1])
    assert hand.fingers[0].stiffness[0] == red.fingers[0].stiffness[0]
    assert hand.palm_center[1] == pytest.approx(red.palm_center[1] + 15.0)
    assert hand.unit_angle == pytest.approx(red.unit_angle / 3.0)
    assert set(parse_parameters("all")) == set(PARAMETERS.values())
    with pytest.raises(InputError, match="unknown parameter"):
        parse_parameters("stiffness,damping")


def test_a_calibrated_hand_file_works_as_a_preset(recorded, tmp_path):
    train, held = split_paths(recorded["data"], [2])
    result = calibrate(train, "cyl35", "blue", ["unit_angle"], holdout=held, budget=4, horizon=40, stride=40,
                       eval_horizons=(20,), starts_per_path=3, workers=1)
    assert set(result.holdout) == {"before", "after"} and 20 in result.holdout["after"]
    out = tmp_path / "hand.yaml"
    save_calibrated_hand(result, out, ["paths.npz"])
    hand = load_hand(str(out))
    assert hand == result.hand
    assert calibrated_object(out) == "cyl35"
    sim = PlanarHand("cyl35", str(out), seed=0)
    assert sim.grasp()
    assert hand_yaml(load_hand("blue")).count("stiffness") == 2


def test_a_mirrored_recording_is_mirrored_into_the_sim_frame(recorded):
    from handplan.dynamics.transfer import HandFrame, hand_centre

    data = recorded["data"]
    c = hand_centre(data)
    f = HandFrame(True, c, c)
    mirrored = Dataset(states=f.to_base_rows(data.states), actions=data.actions,
                       next_states=f.to_base_rows(data.next_states), failed=data.failed, episode=data.episode,
                       metadata=dict(data.metadata))
    back, was_mirrored = to_sim_frame(mirrored)
    assert was_mirrored
    np.testing.assert_allclose(back.states[:, :2], data.states[:, :2], atol=1e-9)
    np.testing.assert_allclose(back.states[:, 3:13], data.states[:, 3:13], atol=1e-9)
    assert to_sim_frame(data) == (data, False)


def test_paths_of_several_objects_or_hands_are_refused(recorded, tmp_path):
    data = recorded["data"]
    other = dataclasses.replace(data, metadata=dict(data.metadata, object="sqr30"))
    other.save(tmp_path / "sqr30.npz")
    with pytest.raises(InputError, match="one known object"):
        read_paths([str(recorded["dir"] / "paths.npz"), str(tmp_path / "sqr30.npz")])
    red = dataclasses.replace(data, metadata=dict(data.metadata, hand={"name": "red"}))
    red.save(tmp_path / "red.npz")
    with pytest.raises(InputError, match="several hands"):
        read_paths([str(recorded["dir"] / "paths.npz"), str(tmp_path / "red.npz")])


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "handplan.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def test_cli_calibrates_and_refuses_bad_input(recorded, tmp_path):
    paths = recorded["dir"] / "paths.npz"
    out = tmp_path / "cal.yaml"
    r = _cli("calibrate", "--paths", paths, "--params", "unit_angle", "--budget", "3", "--windows", "40",
             "--stride", "40", "--horizons", "20", "--starts", "2", "--workers", "1", "--out", out, "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["evaluations"] == 3 and summary["holdout_paths"] == 1
    assert set(summary["holdout_rmse"]["after"]) == {"20"}
    assert load_hand(str(out)).name == "blue-calibrated"
    # a hand calibrated on cyl35 is not refitted on another object's paths
    data = recorded["data"]
    dataclasses.replace(data, metadata=dict(data.metadata, object="cyl30")).save(tmp_path / "cyl30.npz")
    r = _cli("calibrate", "--paths", tmp_path / "cyl30.npz", "--hand", out, "--budget", "2",
             "--out", tmp_path / "b.yaml")
    assert r.returncode == 2 and "calibrated on cyl35" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = _cli("calibrate", "--paths", paths, "--budget", "0", "--out", tmp_path / "c.yaml")
    assert r.returncode == 2 and "--budget" in r.stderr
    r = _cli("calibrate", "--paths", paths, "--windows", "500", "--out", tmp_path / "d.yaml")
    assert r.returncode == 2 and "windows" in r.stderr
