"""The drop-prone scenarios and the benchmark's pieces (handplan.bench.drop_prone) on a tiny config."""

import dataclasses

import numpy as np
import pytest

from handplan.bench.drop_prone import (DEFAULT_ROBUST, ROWS, DropProneConfig, benchmark_scenario, ensemble_for,
                                       fit_feedback, format_cells, format_table, gate_for, make_plans, plan_spread,
                                       run_cell, summarize, tracking_deviation)
from handplan.errors import InputError
from handplan.dynamics import load_model
from handplan.failure import FailureGate
from handplan.planners import load_plan, plan
from handplan.scenario import DROP_PRONE_DIR, SCENARIO_DIR, drop_prone_scenarios, load_scenario, shipped_scenarios

TINY = DropProneConfig(transitions=2000, epochs=3, hidden=(16, 16), calibration_paths=2, gate_transitions=6000,
                       gate_classifiers=("decision-tree",), workers=1)


def test_drop_prone_scenarios_load_and_stay_apart_from_the_shipped_ones():
    files = drop_prone_scenarios()
    assert len(files) >= 8
    assert all(f.parent == DROP_PRONE_DIR for f in files)
    assert not set(files) & set(shipped_scenarios())  # scenarios/*.yaml does not see them
    assert all(f.parent == SCENARIO_DIR for f in shipped_scenarios())
    scenarios = [load_scenario(f) for f in files]
    assert len({s.name for s in scenarios}) == len(files)
    assert len({s.profile().name for s in scenarios}) >= 3  # round, elongated and concave objects
    assert any(s.goal.angle is not None for s in scenarios)  # orientation goals


def test_a_drop_prone_scenario_plans_with_the_sim():
    sc = load_scenario(DROP_PRONE_DIR / "cyl35_deep_pocket.yaml")
    p = plan(sc, model="sim", time=20, handle_interrupt=False)
    assert p.exact and p.steps > 0
    assert sc.goal.satisfied(*p.positions[-1][:2])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    cache = tmp_path_factory.mktemp("drop_prone")
    model, gate = ensemble_for("cyl35", cache, TINY), gate_for("cyl35", cache, TINY)
    return cache, model, gate


def test_models_and_gate_are_cached(tiny):
    cache, model, gate = tiny
    m = load_model(model)
    assert m.variance_scale > 0 and m.info["variance_scale"] == m.variance_scale  # fitted, stored in the file
    assert FailureGate.load(gate).classifier.name == "decision-tree"
    stamps = model.stat().st_mtime_ns, gate.stat().st_mtime_ns
    assert (ensemble_for("cyl35", cache, TINY), gate_for("cyl35", cache, TINY)) == (model, gate)
    assert (model.stat().st_mtime_ns, gate.stat().st_mtime_ns) == stamps  # a rerun trains nothing
    other = dataclasses.replace(TINY, epochs=4)
    assert ensemble_for("cyl35", cache, other) != model  # another setting, another file


def test_the_cell_runner_on_one_trial(tiny):
    _, model, gate = tiny
    sc = benchmark_scenario(load_scenario(DROP_PRONE_DIR / "cyl35_deep_pocket.yaml"), model, gate)
    assert sc.model == str(model) and sc.gate.file == gate
    cells = []
    for row in (ROWS[1], ROWS[3]):  # the carrot with the gate on a mean plan; MPPI through members on a robust one
        plans = make_plans(sc, row.plan, 1, plan_time=2.0)
        assert len(plans) == 1 and plans[0].steps > 0
        if row.plan == "robust":
            assert plans[0].stats["belief"]["bounds"]["feedback"] == DEFAULT_ROBUST.feedback
        cell = run_cell(sc, row, plans, trials=1, hand_noise=0.05)
        assert cell["runs"] == 1 and cell["row"] == row.label and cell["scenario"] == sc.name
        assert 0 <= cell["success"] <= cell["reached"] <= 1
        assert cell["drops"] + cell["hand_stops"] <= 1 and len(cell["stops"]) == 1
        if cell["success"]:
            assert cell["contacts"] == 0 and cell["drops"] == 0
        cells.append(cell)
    summary = summarize(cells)
    assert [s["row"] for s in summary] == [ROWS[1].label, ROWS[3].label]
    assert all(s["runs"] == 1 for s in summary)
    assert ROWS[1].label in format_table(summary) and sc.name in format_cells(cells)


def test_a_plan_through_the_gate_multiplies_its_per_step_drop_probability(tiny, tmp_path):
    _, model, gate = tiny
    sc = benchmark_scenario(load_scenario(DROP_PRONE_DIR / "cyl35_deep_pocket.yaml"), model, gate)
    g = FailureGate.load(gate)
    assert g.per_step  # the benchmark's gate was trained knowing the fail fraction before balancing
    (p,) = make_plans(sc, "robust", 1, plan_time=2.0, plan_gate=True)
    assert p.steps > 0 and p.p_fail is not None and p.p_drop is not None
    np.testing.assert_allclose(p.p_drop, g.step_drop(p.p_fail))
    assert p.p_drop_total < p.p_fail_total  # the balanced P(fail) multiplied along a plan overstates it
    assert p.stats["belief"]["p_no_drop"] == pytest.approx(1 - p.p_drop_total)
    p.save(tmp_path / "plan.json")
    back = load_plan(tmp_path / "plan.json")
    np.testing.assert_allclose(back.p_drop, p.p_drop)
    assert back.summary()["p_drop_total"] == pytest.approx(p.p_drop_total, abs=1e-6)


def test_the_feedback_fit_matches_spread_to_tracking_deviation(tiny):
    _, model, gate = tiny
    sc = benchmark_scenario(load_scenario(DROP_PRONE_DIR / "cyl35_deep_pocket.yaml"), model, gate)
    (p,) = make_plans(sc, "mean", 1, plan_time=2.0)
    # the tracking deviation: a straight plan and runs 0.3 and 0.6 mm beside it
    line = p.states[:11].copy()
    line[:, 0], line[:, 1] = np.linspace(0.0, 10.0, 11), 90.0
    straight = dataclasses.replace(p, states=line, actions=p.actions[:10], durations=p.durations[:10])
    x = np.linspace(1.0, 9.0, 50)
    beside = [np.column_stack([x, np.full(50, 90.3)]), np.column_stack([x, np.full(50, 89.4)])]
    assert tracking_deviation(beside, straight) == pytest.approx(0.6)
    assert tracking_deviation(beside[:1], straight) == pytest.approx(0.3)
    # the spread along the plan: none at L = 0, and the square root of the variance scale
    if p.steps <= 10:
        pytest.skip(f"the tiny model's plan is {p.steps} steps, too short for a 10-step spread")
    m = load_model(model)
    spread = plan_spread(m, p, horizon=10, every=3)
    assert spread.shape == (11,) and spread[0] == 0 and np.isfinite(spread).all() and spread[10] > 0
    m.info["variance_scale"] = 4.0 * m.variance_scale
    np.testing.assert_allclose(plan_spread(m, p, horizon=10, every=3), 2.0 * spread, rtol=1e-9)
    with pytest.raises(InputError, match="more than"):
        plan_spread(m, straight, horizon=10)
    # the fit: the L whose spread meets the deviations' geometric mean
    linear = 0.1 * np.arange(31)
    assert fit_feedback([(0.7, linear)]) == 7
    assert fit_feedback([(0.4, linear), (1.6, linear)]) == 8
    with pytest.raises(InputError):
        fit_feedback([])


def test_a_robust_plan_that_missed_its_bounds_is_not_run(tiny):
    _, model, gate = tiny
    sc = benchmark_scenario(load_scenario(DROP_PRONE_DIR / "cyl35_deep_pocket.yaml"), model, gate)
    p = plan(sc, model="sim", time=20, handle_interrupt=False)  # exact (the sim test above)
    assert p.exact
    approximate = dataclasses.replace(p, exact=False, status="approximate")
    robust = run_cell(sc, ROWS[2], [approximate, p], trials=1, hand_noise=0.05)
    assert robust["runs"] == 2 and robust["not_run"] == 1 and robust["plans_exact"] == 1
    assert robust["stops"][0] == "not_run" and robust["stops"][1] != "not_run"
    mean = run_cell(sc, ROWS[0], [approximate], trials=1, hand_noise=0.05)  # a mean row runs what it has
    assert mean["not_run"] == 0 and mean["stops"] != ["not_run"]
    summary = summarize([robust, mean])
    assert [s["not_run"] for s in summary] == [0, 1]  # rows in ROWS order: the mean row first
    assert "not run" in format_table(summary)
