"""OMPL planning on the simulated hand and on a small NN: valid paths, plan files, gate, CLI, benchmark."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from handplan.errors import InputError
from handplan.layout import ACTION_LIMIT, DISCRETE_ACTIONS
from handplan.planners import PLAN_VERSION, Plan, check_plan_states, load_plan, plan, verify_plan
from handplan.scenario import scenario_from_dict

from cli_runs import run_cli  # noqa: E402  (tests/ is on sys.path)
from scenario_fixtures import SMALL  # noqa: E402

# the goal sits in a closed room: no plan can reach it
ROOM = {
    "name": "room",
    "object": "cyl35",
    "goal": {"position": [75.0, 85.0], "tolerance": 2.0},
    "obstacles": [{"name": "left", "rect": [50, 60, 56, 110]}, {"name": "right", "rect": [94, 60, 100, 110]},
                  {"name": "bottom", "rect": [50, 60, 100, 66]}, {"name": "top", "rect": [50, 104, 100, 110]}],
}


def scenario(d=SMALL, **changes):
    return scenario_from_dict({**d, **changes}, f"<{d['name']}>")


def write_yaml(tmp_path, d, name):
    import yaml

    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


def assert_valid_plan(p: Plan, sc, discrete=True):
    assert p.exact and p.status == "exact"
    assert len(p.states) == len(p.actions) + 1 and len(p.durations) == len(p.actions)
    assert np.allclose(p.durations, 0.1)
    check = check_plan_states(p, sc)
    assert check["all_valid"], check
    assert sc.goal.satisfied(*p.states[-1, :2])
    assert p.predicted_goal_error_mm <= sc.goal.tolerance
    assert np.all(np.abs(p.actions) <= ACTION_LIMIT + 1e-12)
    if discrete:
        assert all(any(np.allclose(a, d) for d in DISCRETE_ACTIONS) for a in p.actions)
    assert sum(s["steps"] for s in p.segments) == p.steps
    assert p.path_length_mm > 0


# ------------------------------------------------------------------ planning

def test_sim_plan_small_scenario_is_valid_and_replays():
    sc = scenario()
    t0 = time.perf_counter()
    p = plan(sc, model="sim", planner="rrt", seed=0)
    assert time.perf_counter() - t0 < 20
    assert_valid_plan(p, sc)
    assert p.model == "sim" and p.model_kind == "sim" and p.object == "cyl35"
    assert np.all(np.isfinite(p.states))  # the sim predicts every RUM column
    v = verify_plan(p, sc)
    # the sim replaying its own plan, restored where the planner restored: exactly the plan
    assert v["steps_replayed"] == p.steps and v["sim_failure"] is None
    assert v["max_error_mm"] < 1e-6
    assert v["sim_collision_steps"] == 0
    assert 0 < len(p.restored) < p.steps and p.restored[0] == 0  # the first step starts from the start state


def test_sim_plan_through_solid_walls_replays_exactly(tmp_path):
    # the planner's simulator meets the walls as the replay's does; the plan file keeps its restores
    sc = scenario(walls="solid")
    p = plan(sc, model="sim", planner="rrt", seed=1)
    p.save(tmp_path / "plan.json")
    again = load_plan(tmp_path / "plan.json")
    assert again.restored == p.restored
    v = verify_plan(again, sc)
    assert v["steps_replayed"] == p.steps and v["max_error_mm"] < 1e-6


def test_sim_plan_with_handplans_sst():
    sc = scenario()
    p = plan(sc, model="sim", planner="sst", seed=0)
    assert_valid_plan(p, sc)
    assert p.stats["tree_nodes"] >= 1


def test_nn_plan_states_are_the_models_predictions(small_nn):
    from handplan.dynamics import load_model

    sc = scenario()
    p = plan(sc, model=str(small_nn), seed=4)
    m = load_model(small_nn)
    cols = [{"x": 0, "y": 1, "angle": 2, "load1": 11, "load2": 12}[f] for f in m.features]
    ctx = p.states[:1, cols] if m.context else None  # the grasp is the episode's first state
    f = p.states[:1, cols]
    for i, a in enumerate(p.actions):
        f = m.predict_features(f, a[None, :], ctx)
        assert np.allclose(f[0], p.states[i + 1, cols]), i


@pytest.mark.parametrize("planner", ["rrt", "kpiece", "est", "sst"])
def test_nn_plan_every_planner(small_nn, planner):
    sc = scenario()
    p = plan(sc, model=str(small_nn), planner=planner, time=15, seed=1)
    assert_valid_plan(p, sc)
    assert p.model_kind == "learned" and p.planner == planner
    # unmodelled columns (finger markers) are NaN, the modelled ones finite
    assert np.all(np.isfinite(p.states[:, [0, 1, 11, 12]])) and np.all(np.isnan(p.states[:, 3:11]))


def test_nn_continuous_controls(small_nn):
    sc = scenario()
    p = plan(sc, model=str(small_nn), time=15, seed=2, controls="continuous")
    assert_valid_plan(p, sc, discrete=False)
    assert p.controls == "continuous"


class SideGate:
    """A stand-in failure gate: any action that pulls actuator 1 hard fails with probability 0.9."""

    threshold = 0.5

    def __init__(self):
        self.calls = 0

    def p_fail(self, states, actions):
        assert states.shape[1] == 13 and actions.shape[1] == 2 and len(states) == len(actions)
        self.calls += len(states)
        return np.where(actions[:, 0] > 0.5, 0.9, 0.01)


def test_gate_rejects_risky_actions(small_nn):
    sc = scenario()
    gate = SideGate()
    p = plan(sc, model=str(small_nn), time=15, seed=0, gate=gate)
    assert_valid_plan(p, sc)
    assert gate.calls > 0
    assert np.all(p.actions[:, 0] <= 0.5)
    assert p.p_fail is not None and len(p.p_fail) == p.steps and np.all(p.p_fail < 0.5)
    assert p.p_fail_total == pytest.approx(1 - np.prod(1 - p.p_fail))


def test_gate_forbidding_everything_gives_no_solution(small_nn):
    class Never:
        def p_fail(self, states, actions):
            return np.ones(len(states))

    p = plan(scenario(), model=str(small_nn), time=1, gate=Never(), threshold=0.5)
    assert not p.exact and p.steps == 0


def test_unsolvable_returns_best_approximate(small_nn):
    sc = scenario(ROOM)
    p = plan(sc, model=str(small_nn), time=1.0)
    assert not p.exact and p.status == "approximate"
    assert p.steps > 0 and p.predicted_goal_error_mm > sc.goal.tolerance
    assert check_plan_states(p, sc)["all_valid"]


def test_ctrl_c_returns_best_plan_so_far(small_nn):
    sc = scenario(ROOM)
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGINT))
    t0 = time.perf_counter()
    timer.start()
    try:
        p = plan(sc, model=str(small_nn), time=60)
    finally:
        timer.cancel()
    assert time.perf_counter() - t0 < 10
    assert p.status == "interrupted" and not p.exact and p.steps > 0


def test_bad_inputs_to_plan(small_nn, tmp_path):
    with pytest.raises(InputError, match="unknown planner"):
        plan(scenario(), planner="prm")
    with pytest.raises(InputError, match="model file not found"):
        plan(scenario(), model=str(tmp_path / "none.npz"))
    blocked = dict(SMALL, obstacles=[{"name": "on the grasp", "rect": [40, 95, 60, 112]}],
                   goal={"position": [0, 100], "tolerance": 2})
    with pytest.raises(InputError, match="start: the object's profile at the start"):
        plan(scenario(blocked), model=str(small_nn))


# ------------------------------------------------------------------ plan files

def test_plan_file_round_trip(small_nn, tmp_path):
    sc = scenario()
    p = plan(sc, model=str(small_nn), time=15, seed=0)
    path = tmp_path / "plan.json"
    p.save(path)
    d = json.loads(path.read_text())
    assert d["format"] == "handplan-plan" and d["version"] == PLAN_VERSION
    assert d["states"][0][3] is None  # NaN (unmodelled) becomes null
    q = load_plan(path)
    assert np.array_equal(q.actions, p.actions) and np.allclose(q.durations, p.durations)
    assert np.array_equal(np.isnan(q.states), np.isnan(p.states))
    assert np.allclose(q.states[np.isfinite(q.states)], p.states[np.isfinite(p.states)])
    for k in ("scenario", "object", "hand", "model", "planner", "exact", "status", "segments", "goal", "seed"):
        assert getattr(q, k) == getattr(p, k), k
    assert q.predicted_goal_error_mm == pytest.approx(p.predicted_goal_error_mm)
    assert q.summary() == p.summary()


def test_load_plan_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "handplan-plan", "version": 99}')
    with pytest.raises(InputError, match="version: this handplan reads plan version 1"):
        load_plan(bad)
    bad.write_text('{"format": "something-else", "version": 1}')
    with pytest.raises(InputError, match="format: not a handplan plan"):
        load_plan(bad)
    bad.write_text("not json")
    with pytest.raises(InputError, match="not a JSON file"):
        load_plan(bad)
    with pytest.raises(InputError, match="plan file not found"):
        load_plan(tmp_path / "missing.json")
    bad.write_text(json.dumps({"format": "handplan-plan", "version": 1, "scenario": "s", "object": "cyl35",
                               "model": "sim", "planner": "rrt", "exact": True,
                               "states": [[0.0] * 13], "actions": [[1, 1]]}))
    with pytest.raises(InputError, match="states: expected one more state than actions"):
        load_plan(bad)


# ------------------------------------------------------------------ command line and benchmark

def test_cli_plan_json_and_out(small_nn, tmp_path, capsys):
    sc_path = write_yaml(tmp_path, SMALL, "small")
    out = tmp_path / "p.json"
    r = run_cli(capsys, "plan", sc_path, "--model", small_nn, "--time", 15, "--out", out, "--json", "--verify")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["exact"] and summary["out"] == str(out) and "verify" in summary
    assert load_plan(out).exact


def cli(*args, timeout=120):
    """`handplan plan ARGS` in a process of its own: for the tests of its exit status."""
    return subprocess.run([sys.executable, "-m", "handplan.cli", "plan", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


def test_cli_no_solution_exit_1_and_approximate(small_nn, tmp_path):
    sc_path = write_yaml(tmp_path, ROOM, "room")
    out = tmp_path / "best.json"
    r = cli(sc_path, "--model", small_nn, "--time", 0.5, "--out", out)
    assert r.returncode == 1 and "no solution within budget" in r.stdout and not out.exists()
    r = cli(sc_path, "--model", small_nn, "--time", 0.5, "--out", out, "--approximate")
    assert r.returncode == 1 and out.exists() and "not a solution" in r.stdout
    assert not load_plan(out).exact
    r = cli(sc_path, "--model", tmp_path / "missing.npz")
    assert r.returncode == 2 and "model file not found" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_benchmark_log_reads_with_ompl_tools(small_nn, tmp_path):
    from ompl.tools import readBenchmarkLog

    from handplan.planners.benchmark import format_table, run_benchmark

    log = tmp_path / "small.log"
    summary = run_benchmark(scenario(), model=str(small_nn), planners=("rrt", "sst"), runs=2, time=5, log=log)
    assert set(summary["planners"]) == {"rrt", "sst"}
    for s in summary["planners"].values():
        assert s["runs"] == 2 and 0.0 <= s["success_rate"] <= 1.0
    assert summary["planners"]["rrt"]["success_rate"] == 1.0
    assert "success" in format_table(summary)
    db = tmp_path / "small.db"
    readBenchmarkLog(str(db), [str(log)], False)
    con = sqlite3.connect(db)
    names = {n for (n,) in con.execute("SELECT name FROM plannerConfigs")}
    assert names == {"control_RRT", "control_SST"}
    assert con.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 4
    assert con.execute("SELECT COUNT(*) FROM runs WHERE solved = 1").fetchone()[0] >= 2
    con.close()


def test_clearance_keeps_the_object_off_the_obstacles():
    from handplan.geometry import CollisionChecker, grow_convex

    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    assert np.allclose(grow_convex(sq, 1.0), [[-1, -1], [11, -1], [11, 11], [-1, 11]])
    sc = scenario()
    r = sc.profile().radius  # cyl35: 17.5 mm
    wall_x = 58.0  # the wall's left edge
    plain, kept = CollisionChecker(sc.profile(), sc.obstacles), CollisionChecker(sc.profile(), sc.obstacles, 0.5)
    assert not plain.collides(wall_x - r - 0.3, 90.0) and kept.collides(wall_x - r - 0.3, 90.0)
    assert not kept.collides(wall_x - r - 0.7, 90.0)


def test_an_approximate_plan_the_sim_replays_into_the_goal_is_reported_without_contradiction(capsys):
    from argparse import Namespace

    from handplan.commands.plan import _print_summary

    sc = scenario()
    p = plan(sc, model="sim", planner="rrt", seed=0, time=0.05)
    approx = Plan.from_dict({**p.to_dict(), "exact": False, "status": "approximate",
                             "predicted_goal_error_mm": 2.3}, "<plan>")
    replay = {"sim_reached_goal": True, "sim_failure": None, "steps_replayed": approx.steps,
              "steps_planned": approx.steps, "max_error_mm": 0.4, "final_error_mm": 0.4,
              "continuous_max_error_mm": 0.4, "sim_collision_steps": 0, "sim_goal_error_mm": 1.9}
    _print_summary(approx, sc, None, replay, None, Namespace(out="plan.json"))
    out = capsys.readouterr().out
    assert "approximate (no solution within budget)" in out and "plan.json not written" in out
    # the replay's success is qualified, never a bare "reached the goal" beside "no solution"
    assert "the sim reached the goal, though the planning model predicted it would end 2.30 mm" in out
    assert "which the sim's replay takes into the goal" in out


def test_a_scenario_whose_hand_cannot_hold_names_the_hand_not_the_seed(tmp_path):
    from handplan.scenario import scenario_from_dict
    from handplan.scenario_start import scenario_start

    (tmp_path / "wide.yaml").write_text("name: wide\nbase_separation: 300\n")
    sc = scenario_from_dict({"object": "cyl35", "hand": "wide.yaml", "goal": {"position": [10, 90], "tolerance": 2}},
                            str(tmp_path / "s.yaml"), tmp_path)
    with pytest.raises(InputError) as err:
        scenario_start(sc)
    assert str(tmp_path / "wide.yaml") in str(err.value) and "cannot hold cyl35" in str(err.value)
    assert "base_separation" in str(err.value) and "seed" not in str(err.value)
