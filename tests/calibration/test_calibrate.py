"""Sim-to-real calibration, checked on a sim hand of known parameters."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from handplan.calibration.fit import (calibrate, calibrated_object, hand_yaml, read_paths, save_calibrated_hand,
                                      split_paths, to_sim_frame)
from handplan.calibration.parameters import PARAMETERS, ParameterSpace, parse_parameters
from handplan.calibration.search import cmaes, nelder_mead
from handplan.collection.sim import replay_paths
from handplan.data.dataset import Dataset
from handplan.sim.hand_params import load_hand
from handplan.dynamics.model import SimModel
from handplan.sim.planar_hand import PlanarHand
from handplan.dynamics.transfer import episode_paths
from handplan.errors import InputError

from cli_runs import run_cli  # noqa: E402  (tests/ is on sys.path)

#: the hidden hand: blue, its actuators 25 % faster, its loads 20 % smaller per force, its tendons 30 % softer
TRUTH = {"unit_angle": 1.25, "load_scale": 0.8, "tendon_gain": 0.7}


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
                                 load_scale=TRUTH["load_scale"] * blue.load_scale, name="hidden",
                                 fingers=tuple(dataclasses.replace(f, tendon_gain=TRUTH["tendon_gain"] * f.tendon_gain)
                                               for f in blue.fingers))
    episodes = replay_paths("cyl35", hidden, _sequences(), seed=1)
    data = Dataset.from_episodes(episodes, {"object": "cyl35", "hand": {"name": "hidden"}, "strategy": "validation"})
    data.save(d / "paths.npz")
    return {"dir": d, "data": data, "hidden": hidden}


def test_calibration_recovers_known_parameters_within_10_percent(recorded):
    paths = episode_paths(recorded["data"])
    # one window per path, from its grasp at rest: the sim restarts exactly where the hidden hand was
    result = calibrate(paths, "cyl35", "blue", list(TRUTH), budget=80, horizon=120, stride=1000, workers=2)
    assert result.method == "nelder-mead"  # "auto" for three parameters
    print("\nfound", result.values, result.train)
    for name, truth in TRUTH.items():
        assert abs(result.values[name] / truth - 1.0) < 0.10, f"{name}: {result.values[name]:.3f} vs {truth}"
    assert result.train["after"]["cost"] < 0.5 * result.train["before"]["cost"]
    assert result.evaluations <= 80
    assert result.history == sorted(result.history, reverse=True) and len(result.history) == result.evaluations


def test_calibration_recovers_a_known_difference_between_the_fingers():
    blue = load_hand("blue")
    ratio = PARAMETERS["spool_ratio"]
    hidden = ratio.apply(blue, 1.2)  # actuator 1's spool 20 % larger than actuator 2's, their mean kept
    assert hidden.fingers[1].spool / hidden.fingers[0].spool == pytest.approx(1.2)
    assert hidden.fingers[1].spool * hidden.fingers[0].spool == pytest.approx(1.0)
    episodes = replay_paths("cyl35", hidden, _sequences(), seed=1)
    data = Dataset.from_episodes(episodes, {"object": "cyl35", "hand": {"name": "hidden"}})
    result = calibrate(episode_paths(data), "cyl35", "blue", ["spool_ratio"], budget=16, horizon=120, stride=1000,
                       workers=1)
    assert abs(result.values["spool_ratio"] / 1.2 - 1.0) < 0.05, result.values
    assert result.readings["spool_ratio"] == (pytest.approx(1.0), pytest.approx(result.values["spool_ratio"]))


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
    shifted = ParameterSpace(red, tuple(parse_parameters("rest_proximal,gravity,friction_ratio")))
    hand = shifted.hand(np.array([1.0, 0.0, 1.0]))
    assert [f.rest_angles[0] for f in hand.fingers] == pytest.approx([f.rest_angles[0] + 0.5 for f in red.fingers])
    assert hand.gravity[1] == pytest.approx(0.05 * red.gravity[1])
    # a ratio moves the fingers apart, actuator 1's (+x) finger up, and keeps their geometric mean
    assert hand.fingers[1].pad_friction / hand.fingers[0].pad_friction == pytest.approx(
        2.0 * red.fingers[1].pad_friction / red.fingers[0].pad_friction)
    assert hand.fingers[1].pad_friction * hand.fingers[0].pad_friction == pytest.approx(
        red.fingers[1].pad_friction * red.fingers[0].pad_friction)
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


def test_cli_calibrates_and_refuses_bad_input(recorded, tmp_path, capsys):
    paths = recorded["dir"] / "paths.npz"
    out = tmp_path / "cal.yaml"
    r = run_cli(capsys, "calibrate", "--paths", paths, "--params", "unit_angle", "--budget", "3", "--windows", "20,40",
             "--stride", "40", "--horizons", "20", "--starts", "2", "--workers", "1", "--balance", "--out", out,
             "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["evaluations"] == 3 and summary["holdout_paths"] == 1
    assert set(summary["holdout_rmse"]["after"]) == {"20"}
    assert load_hand(str(out)).name == "blue-calibrated"
    # a hand calibrated on cyl35 is not refitted on another object's paths
    data = recorded["data"]
    dataclasses.replace(data, metadata=dict(data.metadata, object="cyl30")).save(tmp_path / "cyl30.npz")
    r = run_cli(capsys, "calibrate", "--paths", tmp_path / "cyl30.npz", "--hand", out, "--budget", "2",
             "--out", tmp_path / "b.yaml")
    assert r.returncode == 2 and "calibrated on cyl35" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = run_cli(capsys, "calibrate", "--paths", paths, "--budget", "0", "--out", tmp_path / "c.yaml")
    assert r.returncode == 2 and "--budget" in r.stderr
    r = run_cli(capsys, "calibrate", "--paths", paths, "--windows", "500", "--out", tmp_path / "d.yaml")
    assert r.returncode == 2 and "windows" in r.stderr


# ---------------------------------------------------------------------------- real rows in the sim

def _real_rows(rum_dir, every=60):
    data, _ = to_sim_frame(read_paths([str(rum_dir / "testpaths_cyl35_d_v0.pkl")]))
    return data.states[::every, :13], data


def test_a_real_row_is_rebuilt_into_a_state_the_sim_holds_still(rum_dir):
    rows, _ = _real_rows(rum_dir)
    hand = PlanarHand("cyl35", "blue", seed=0)
    raw, settled = [], []
    for row in rows:
        for settle, out in ((False, raw), (True, settled)):
            start = hand.set_from_observation(row, settle=settle)
            held = hand.failure is None
            hand.step((0.0, 0.0))  # no action: a consistent state stays where it is
            if held and hand.failure is None:
                out.append(np.linalg.norm(hand.observe()[:2] - start[:2]))
    # placed as observed, the object overlaps the sim's fingers and is shot out on the first step
    assert np.median(raw) > 3.0
    assert np.median(settled) < 0.3 and len(settled) >= 0.8 * len(rows)


def test_the_sim_model_anchors_its_rollouts_on_the_given_row(rum_dir):
    rows, data = _real_rows(rum_dir, every=200)
    model = SimModel("cyl35", "blue")
    acts = np.tile([[-1.0, 1.0]], (30, 1))
    for row in rows[:4]:
        roll = model.rollout(row, acts)
        np.testing.assert_allclose(roll[0], row, atol=1e-9)  # the rollout starts at the real row itself
        if model.last_failures[0] is None:
            assert roll[-1, 0] - roll[0, 0] > 1.0  # and moves as the sim moves (+x under (-1, 1))
    # the same row gives the same rollout, cached or not
    np.testing.assert_allclose(model.rollout(rows[0], acts), SimModel("cyl35", "blue").rollout(rows[0], acts))
    # a row the sim produced at rest: the anchor is (almost) nothing
    sim = PlanarHand("cyl35", "blue", seed=3)
    assert sim.grasp()
    rest = sim.observe()
    assert np.max(np.abs(model.hand.set_from_observation(rest)[:2] - rest[:2])) < 0.1
    with pytest.raises(InputError, match="finite object position"):
        model.rollout(np.full(13, np.nan), acts)


def test_a_sim_drop_is_flagged_and_held_where_the_sim_last_held_the_object():
    sim = PlanarHand("cyl35", "blue", seed=0)
    assert sim.grasp()
    row = sim.observe()
    row[11:13] = 0.0  # no tendon force: the sim cannot hold the object there
    model = SimModel("cyl35", "blue")
    roll = model.rollout(row, np.zeros((20, 2)))
    assert model.last_failures == ["dropped"]
    np.testing.assert_allclose(roll[:, :2], np.tile(row[:2], (21, 1)), atol=1e-9)
    # held, the same row with its loads moves by a fraction of a millimetre
    row = sim.observe()
    roll = model.rollout(row, np.zeros((20, 2)))
    assert model.last_failures == [None] and np.max(np.abs(roll[:, :2] - row[:2])) < 0.5


def test_calibration_reports_held_out_windows_where_the_sim_failed(recorded):
    train, held = split_paths(recorded["data"], [2])
    result = calibrate(train, "cyl35", "blue", ["unit_angle"], holdout=held, budget=2, horizon=40, stride=40,
                       eval_horizons=(20,), starts_per_path=3, workers=1)
    (failed, windows) = result.holdout_failures["after"][20]
    assert windows == 3 and 0 <= failed <= windows
    assert result.summary()["holdout_sim_failures"]["before"]["20"]["windows"] == 3
    # the same held-out windows for both hands: those neither failed in are compared on their own too
    held = result.holdout_held[20]
    assert held["windows"] <= windows - failed and np.isfinite(held["after"]) == (held["windows"] > 0)


def test_balanced_window_lengths_weigh_relative_gains_alike(recorded):
    from handplan.calibration.objective import RolloutObjective, make_window_sets

    paths = episode_paths(recorded["data"])
    with RolloutObjective("cyl35", make_window_sets(paths, (20, 80), 40), workers=1) as objective:
        plain = objective.errors(load_hand("blue"))
        assert objective.costs([load_hand("blue")])[0] == pytest.approx(plain["cost"])
        balanced = objective.errors(load_hand("blue"), balance=True)
        assert balanced["cost"] == pytest.approx(plain["cost"])  # the balancing hand's cost is unchanged
        # its cost on the short windows (smaller errors) now weighs as much as on the long ones
        short, long = objective.weights
        assert short > long
        faster = dataclasses.replace(load_hand("blue"), unit_angle=1.2 * load_hand("blue").unit_angle)
        assert objective.costs([faster])[0] != pytest.approx(plain["cost"])


# ---------------------------------------------------------------------------- the searches

def _bowl(target, scale):
    def cost_batch(xs):
        return [float(np.sum(scale * (np.asarray(x) - target) ** 2)) for x in xs]
    return cost_batch


@pytest.mark.parametrize("search", [cmaes, nelder_mead])
def test_searches_find_a_bowl_inside_the_box_within_budget(search):
    target = np.linspace(0.15, 0.85, 6)
    seen = []

    def cost_batch(xs):
        seen.extend(np.asarray(x) for x in xs)
        return _bowl(target, np.arange(1.0, 7.0))(xs)

    x0 = np.full(6, 0.5)
    start = cost_batch([x0])[0]
    x, c = search(cost_batch, x0, 300, first_cost=start)
    assert len(seen) <= 300  # the starting point counts in the budget
    assert np.all((np.array(seen) >= 0.0) & (np.array(seen) <= 1.0))
    assert c < 0.02 * start and np.max(np.abs(x - target)) < 0.1


def test_cmaes_keeps_samples_in_the_box_and_finds_a_corner():
    seen = []
    bowl = _bowl(np.array([1.0, 0.0, 1.0]), np.ones(3))

    def cost_batch(xs):
        seen.append(len(xs))
        assert all(np.all((x >= 0.0) & (x <= 1.0)) for x in xs)
        return bowl(xs)

    x, c = cmaes(cost_batch, np.full(3, 0.5), 150, popsize=7)
    assert c < 0.01 and np.all((x >= 0.0) & (x <= 1.0))
    # x0, then whole generations evaluated together, the last one cut to the budget
    assert seen[0] == 1 and set(seen[1:-1]) == {7} and sum(seen) == 150


def test_cmaes_is_deterministic_in_its_seed_and_leaves_numpys_generator_alone():
    bowl = _bowl(np.linspace(0.2, 0.8, 5), np.ones(5))

    def run(seed):
        seen = []

        def cost_batch(xs):
            seen.extend(np.array(x) for x in xs)
            return bowl(xs)

        return cmaes(cost_batch, np.full(5, 0.5), 40, seed=seed), np.array(seen)

    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    (x1, c1), seen1 = run(4)
    assert np.array_equal(np.random.get_state()[1], before)
    (x2, c2), seen2 = run(4)
    np.testing.assert_array_equal(seen1, seen2)
    assert c1 == c2 and np.array_equal(x1, x2)
    _, seen3 = run(5)
    assert not np.allclose(seen1[1:], seen3[1:])


def test_a_stop_signal_ends_the_search_with_the_best_hand_so_far(recorded):
    import os
    import signal

    from handplan import stopping

    paths = episode_paths(recorded["data"])

    def stop_after_three(done, total):
        if done == 3:
            os.kill(os.getpid(), signal.SIGTERM)  # recorded: the search ends before its next step

    with stopping.handle_signals("test"):
        result = calibrate(paths, "cyl35", "blue", ["unit_angle"], budget=40, horizon=60, stride=1000, workers=1,
                           progress=stop_after_three)
    assert result.stopped and 3 <= result.evaluations < 40
    assert result.train["after"]["cost"] <= result.train["before"]["cost"]  # the best so far, scored
