"""Belief-space planning (handplan.planners.belief): the chance constraints, the belief's particles,
and plans that keep their bounds."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import norm

from handplan.errors import InputError
from handplan.geometry import CollisionChecker
from handplan.objects import get_object
from handplan.planners import plan
from handplan.planners.belief import BeliefAdapter, BeliefRisk, MomentBeliefAdapter, belief_adapter
from handplan.planners.models import LearnedAdapter, resolve_model
from handplan.scenario import Goal, RobustSpec, scenario_from_dict

from scenario_fixtures import SMALL  # noqa: E402  (tests/ is on sys.path)


def _wall_checker(x_wall: float):
    """A 35 mm cylinder and a wall filling x >= x_wall."""
    wall = scenario_from_dict({"name": "w", "object": "cyl35", "goal": {"position": [0, 90], "tolerance": 2},
                               "obstacles": [{"name": "wall", "rect": [x_wall, 0, x_wall + 200, 300]}]}, "<w>")
    return CollisionChecker(get_object("cyl35"), wall.obstacles)


def test_collision_probability_of_a_gaussian_beside_a_wall_matches_the_normal_tail():
    """A circle of radius r at x ~ N(mu, s^2) touches the wall at w when x >= w - r: P = 1 - Phi((w - r - mu) / s)."""
    r = get_object("cyl35").bounding_radius
    risk = BeliefRisk(RobustSpec(samples=4096), _wall_checker(50.0), None)
    for mu, s in ((30.0, 2.0), (31.0, 1.0), (25.0, 3.0)):
        exact = 1.0 - norm.cdf((50.0 - r - mu) / s)
        got = risk.collision(mu, 90.0, 0.0, np.diag([s * s, 4.0]))
        assert got == pytest.approx(exact, abs=0.03), (mu, s)
    # far from the wall (more than 4 std beyond the broad phase) and with no spread: exact answers
    assert risk.collision(-60.0, 90.0, 0.0, np.diag([1.0, 1.0])) == 0.0
    assert risk.collision(50.0 - r + 0.1, 90.0, 0.0, np.zeros((2, 2))) == 1.0
    assert risk.collision(50.0 - r - 0.1, 90.0, 0.0, None) == 0.0


def test_goal_probability_of_an_isotropic_gaussian_is_the_rayleigh_cdf():
    """Centred on a goal disc of radius R, N(g, s^2 I) is inside it with P = 1 - exp(-R^2 / (2 s^2))."""
    goal = Goal(position=(10.0, 90.0), tolerance=2.0)
    risk = BeliefRisk(RobustSpec(samples=4096), _wall_checker(80.0), goal)
    for s in (0.5, 1.0, 2.0):
        exact = 1.0 - math.exp(-4.0 / (2 * s * s))
        assert risk.goal_probability(10.0, 90.0, None, np.eye(2) * s * s) == pytest.approx(exact, abs=0.03)
    assert risk.goal_probability(10.0, 91.9, None, None) == 1.0 and risk.goal_probability(10.0, 92.1, None, None) == 0.0


def test_a_step_whose_predicted_load_passes_the_hands_limit_is_invalid(small_ensemble):
    """A learned model knows no overload: the planner refuses a step whose predicted load is above the
    hand's max_load (the mean's for a mean plan, any member's for a belief), as the sim fails there."""
    from handplan.dynamics import load_model
    from handplan.scenario_start import scenario_start

    model = load_model(small_ensemble)
    sc = scenario_from_dict(SMALL, "<small>")
    adapter, _ = resolve_model(str(small_ensemble), sc)
    assert adapter.max_load == 280.0  # the blue hand's
    hand, first, start_row = scenario_start(sc)
    action = np.array([1.0, 1.0])  # closing: the loads rise
    mean = LearnedAdapter(model)
    ms = mean.initial(hand, first, start_row)
    nxt, ok = mean.step(ms, action)
    assert ok  # no limit, no test
    top = float(np.abs(nxt[mean.il]).max())
    for limit, valid in ((top + 1.0, True), (top - 1.0, False)):
        limited = LearnedAdapter(model, max_load=limit)
        assert limited.step(limited.initial(hand, first, start_row), action)[1] is valid
    belief = BeliefAdapter(model)
    parts = belief.particles(belief.step(belief.initial(hand, first, start_row), action)[0])
    loads = np.abs(parts[:, belief.il]).max(axis=1)  # each member's largest
    between = float(loads.min() + loads.max()) / 2
    assert loads.min() < between < loads.max()
    limited = BeliefAdapter(model, max_load=between)  # one member over it is enough
    assert limited.step(limited.initial(hand, first, start_row), action)[1] is False
    assert BeliefAdapter(model, max_load=float(loads.max()) + 1.0).step(
        limited.initial(hand, first, start_row), action)[1] is True


def test_the_belief_particles_are_the_members_rolled_out(small_ensemble):
    """Each particle steps under its own member: after H steps they are the members' own rollouts."""
    from handplan.dynamics import load_model

    model = load_model(small_ensemble)
    model.regressor.float32_min_rows = None  # float64 throughout: the particles checked to 1e-9
    adapter = BeliefAdapter(model)
    assert adapter.members == 3 and adapter.size == 3 * len(model.features) + 1  # the particles, their age
    sc = scenario_from_dict(SMALL, "<small>")
    from handplan.scenario_start import scenario_start

    hand, first, start_row = scenario_start(sc)
    ms = adapter.initial(hand, first, start_row)
    actions = np.array([[1.0, -1.0]] * 6 + [[1.5, 0.0]] * 6)
    for a in actions:
        ms, ok = adapter.step(ms, a)
        assert ok
    parts = adapter.particles(ms)
    f0 = start_row[[0, 1, 11, 12]]
    reg, n = model.regressor, model.norm
    for m in range(3):  # member m alone, from the start
        f = f0.copy()
        for a in actions:
            x = (np.concatenate([f, a]) - n["x_mean"]) / n["x_std"]
            f = np.clip(f + reg.predict_members(x[None])[m, 0] * n["y_std"] + n["y_mean"], n["f_low"], n["f_high"])
        np.testing.assert_allclose(parts[m], f, rtol=1e-9, atol=1e-9)
    cov = adapter.position_cov(ms)
    dev = parts[:, :2] - parts[:, :2].mean(axis=0)
    np.testing.assert_allclose(cov, dev.T @ dev / 3)
    assert np.all(np.linalg.eigvalsh(cov) >= -1e-12) and np.trace(cov) > 0


def test_the_belief_is_calibrated_as_the_models_rollout_distribution(small_ensemble):
    """A calibration a * t^b in the model file: the belief's position covariance after t steps is
    the model's `rollout_dist` one of step t, the calibration applied at that step; a collapse to the
    mean (feedback) restarts the count."""
    from handplan.dynamics import load_model
    from handplan.dynamics.uncertainty import VarianceCalibration
    from handplan.scenario_start import scenario_start

    model = load_model(small_ensemble)
    model.info.update(VarianceCalibration(30.0, -0.5).info())
    sc = scenario_from_dict(SMALL, "<small>")
    hand, first, start_row = scenario_start(sc)
    actions = np.array([[1.0, -1.0]] * 6 + [[1.5, 0.0]] * 6)
    dist = model.rollout_dist(start_row[None], actions[None], first[None])
    adapter = BeliefAdapter(model)
    ms = adapter.initial(hand, first, start_row)
    for t, a in enumerate(actions, start=1):
        ms, _ = adapter.step(ms, a)
        np.testing.assert_allclose(adapter.position_cov(ms), dist.position_cov()[0, t], rtol=1e-7, atol=1e-12)
    raw = model.rollout_dist(start_row[None], actions[None], first[None], raw=True).position_cov()[0, -1]
    np.testing.assert_allclose(adapter.position_cov(ms), 30.0 * 12 ** -0.5 * raw, rtol=1e-7, atol=1e-12)
    # collapsed after 4 steps: 2 steps later the spread is that of 2 steps from the mean, scaled as step 2
    adapter = BeliefAdapter(model, feedback=4)
    ms = adapter.initial(hand, first, start_row)
    for a in actions[:6]:
        ms, _ = adapter.step(ms, a)
    assert ms[-1] == 2.0
    p = adapter.particles(ms)[:, [adapter.ix, adapter.iy]]
    dev = p - p.mean(axis=0)
    np.testing.assert_allclose(adapter.position_cov(ms), 30.0 * 2 ** -0.5 * dev.T @ dev / 3)


def test_a_robust_plan_keeps_its_bounds_and_is_the_belief_of_its_actions(small_ensemble):
    sc = scenario_from_dict({**SMALL, "planner": {**SMALL["planner"], "robust": {"collision": 0.05, "goal": 0.4}}},
                            "<small robust>")
    p = plan(sc, model=str(small_ensemble), time=20)
    belief = p.stats["belief"]
    assert p.exact and belief["p_goal"] >= 0.4 and belief["p_collision_max"] <= 0.05
    assert belief["bounds"]["collision"] == 0.05 and belief["model"] == "belief"
    # the plan's states are the particles' mean under the plan's actions, replayed from the start
    from handplan.dynamics import load_model
    from handplan.scenario_start import scenario_start

    adapter = BeliefAdapter(load_model(small_ensemble))
    hand, first, start_row = scenario_start(sc)
    ms = adapter.initial(hand, first, start_row)
    risk = BeliefRisk(sc.planner.robust, CollisionChecker(sc.profile(), sc.obstacles, clearance=sc.planner.clearance),
                      sc.goal)
    worst = 0.0
    for i, a in enumerate(p.actions):
        ms, _ = adapter.step(ms, a)
        x, y, _ = adapter.pose(ms)
        np.testing.assert_allclose((x, y), p.states[i + 1, :2], atol=1e-9)
        worst = max(worst, risk.collision(x, y, 0.0, adapter.position_cov(ms)))
    assert worst == pytest.approx(belief["p_collision_max"])
    assert risk.goal_probability(x, y, None, adapter.position_cov(ms)) == pytest.approx(belief["p_goal"])


def test_an_unreachable_goal_probability_gives_no_exact_plan(small_ensemble):
    sc = scenario_from_dict({**SMALL, "planner": {**SMALL["planner"], "robust": {"goal": 1.0, "samples": 8}}},
                            "<small certain>")
    p = plan(sc, model=str(small_ensemble), time=1.5)
    assert not p.exact and p.stats["belief"]["p_goal"] < 1.0


def test_a_gp_belief_is_its_rollouts_moments(small_local_gp):
    """A GP kind's belief steps its mean as the model does and its covariance by moment matching:
    along any actions, the belief is the model's own `rollout_dist` (mean path and covariances)."""
    from handplan.dynamics import load_model
    from handplan.scenario_start import scenario_start

    model = load_model(small_local_gp)
    adapter = belief_adapter(model)
    assert isinstance(adapter, MomentBeliefAdapter) and adapter.size == 4 + 16 + 1  # mean, covariance, age
    hand, first, start_row = scenario_start(scenario_from_dict(SMALL, "<small>"))
    ms = adapter.initial(hand, first, start_row)
    actions = np.array([[1.0, -1.0]] * 5 + [[1.5, 0.0]] * 5)
    dist = model.rollout_dist(start_row[None], actions[None], first[None])
    xy = [dist.features.index("x"), dist.features.index("y")]
    for t, a in enumerate(actions, start=1):
        ms, ok = adapter.step(ms, a)
        assert ok
        np.testing.assert_allclose(adapter.pose(ms)[:2], dist.mean[0, t, :2], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(adapter.position_cov(ms), dist.cov[0, t][np.ix_(xy, xy)], rtol=1e-7, atol=1e-12)
    cov = adapter.position_cov(ms)
    assert np.all(np.linalg.eigvalsh(cov) > 0) and np.trace(cov) > np.trace(dist.cov[0, 1][np.ix_(xy, xy)])
    # with feedback the covariance restarts from zero every 3 steps: the 4th step's is one step's
    tracked = belief_adapter(model, feedback=3)
    ms = tracked.initial(hand, first, start_row)
    for a in actions[:3]:
        ms, _ = tracked.step(ms, a)
    mean3 = tracked.mean(ms).copy()
    ms, _ = tracked.step(ms, actions[3])
    one = model.step_covariance(mean3[None], actions[3][None], np.zeros((1, 4, 4)))[0]
    np.testing.assert_allclose(tracked.position_cov(ms), one[np.ix_(xy, xy)], rtol=1e-12)
    assert np.trace(tracked.position_cov(ms)) < np.trace(dist.cov[0, 4][np.ix_(xy, xy)])


def test_a_robust_plan_with_a_gp_keeps_its_bounds(small_local_gp):
    sc = scenario_from_dict({**SMALL, "planner": {**SMALL["planner"], "robust": {"collision": 0.05, "goal": 0.4}}},
                            "<small robust gp>")
    p = plan(sc, model=str(small_local_gp), time=20)
    belief = p.stats["belief"]
    assert p.exact and belief["p_goal"] >= 0.4 and belief["p_collision_max"] <= 0.05
    assert belief["model"] == "belief"


def test_a_model_without_a_distribution_is_refused_for_belief_planning(small_nn):
    sc = scenario_from_dict({**SMALL, "planner": {**SMALL["planner"], "robust": True}}, "<small robust>")
    with pytest.raises(InputError, match="predictive distribution"):
        plan(sc, model=str(small_nn), time=1)


def test_robust_bounds_in_the_scenario_are_checked():
    ok = scenario_from_dict({**SMALL, "planner": {"robust": True}}, "<s>")
    assert ok.planner.robust == RobustSpec() and ok.planner.to_dict()["robust"]["goal"] == 0.9
    assert "robust" not in scenario_from_dict(SMALL, "<s>").planner.to_dict()
    for bad, field in (({"collision": 2}, "planner.robust.collision"), ({"samples": 3}, "planner.robust.samples"),
                       ({"risk": 0.1}, "planner.robust.risk"), ("yes", "planner.robust")):
        with pytest.raises(InputError, match=field.replace(".", r"\.")):
            scenario_from_dict({**SMALL, "planner": {"robust": bad}}, "<s>")


def test_with_the_deterministic_sim_a_robust_plan_is_todays_plan(tmp_path):
    """The sim declares no uncertainty: every probability is 0 or 1 and the plan is the same plan."""
    out = []
    for extra in ([], ["--robust"]):
        f = tmp_path / f"plan{len(extra)}.json"
        r = subprocess.run([sys.executable, "-m", "handplan.cli", "plan", "cyl35_slot_left", "--time", "10",
                            "--out", str(f), "--json", *extra], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        out.append((json.loads(f.read_text()), json.loads(r.stdout)))
    (a, _), (b, summary) = out
    assert a["actions"] == b["actions"] and a["states"] == b["states"]
    assert summary["stats"]["belief"]["p_goal"] == 1.0 and summary["stats"]["belief"]["p_collision_max"] == 0.0


def test_with_feedback_the_belief_restarts_from_its_mean_every_few_steps(small_ensemble):
    """`feedback: L`: the tracker sees the object again, so the spread is what L steps can get wrong."""
    from handplan.dynamics import load_model
    from handplan.scenario_start import scenario_start

    model = load_model(small_ensemble)
    sc = scenario_from_dict(SMALL, "<small>")
    hand, first, start_row = scenario_start(sc)
    open_loop, tracked = BeliefAdapter(model), BeliefAdapter(model, feedback=5)
    a_ms = open_loop.initial(hand, first, start_row)
    b_ms = tracked.initial(hand, first, start_row)
    action = np.array([1.0, -1.0])
    for t in range(12):
        a_ms, _ = open_loop.step(a_ms, action)
        b_ms, _ = tracked.step(b_ms, action)
        if t == 9:  # the belief after ten steps collapses before the eleventh
            mean_then = tracked.mean(b_ms)
    assert b_ms[-1] == 2 and a_ms[-1] == 12
    again = model.step_members(np.repeat(mean_then[None, None], 3, axis=0), action[None], None)[:, 0]
    again = model.step_members(again[:, None], action[None], None)[:, 0]
    np.testing.assert_allclose(tracked.particles(b_ms), again)
    assert np.trace(tracked.position_cov(b_ms)) < np.trace(open_loop.position_cov(a_ms))
    spec = scenario_from_dict({**SMALL, "planner": {"robust": {"feedback": 20}}}, "<s>").planner.robust
    assert spec.feedback == 20
