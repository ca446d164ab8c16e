"""Closed-loop control on the simulated hand: carrot, MPC, MPPI, open loop, the runner, track and compare."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from handplan.control import make_controller, run_closed_loop, track_scenario
from handplan.control.base import Decision
from handplan.control.mppi import MPPIController
from handplan.control.metrics import distance_to_polyline, nearest_point_rmse, time_indexed_rmse
from handplan.control.reference import Progress, Reference
from handplan.control.session import controller_model
from handplan.errors import InputError
from handplan.hardware.sim_hand import SimHand
from handplan.layout import DISCRETE_ACTIONS
from handplan.planners import plan
from handplan.scenario import Goal, load_scenario, resolve_scenario_path, scenario_from_dict
from handplan.scenario_start import scenario_start

from cli_runs import run_cli  # noqa: E402  (tests/ is on sys.path)
from scenario_fixtures import SMALL  # noqa: E402


def scenario(**changes):
    return scenario_from_dict({**SMALL, **changes}, "<small>")


@pytest.fixture(scope="module")
def sim_plan():
    sc = scenario()
    p = plan(sc, model="sim", seed=0)
    assert p.exact
    return sc, p


def start_hand(sc):
    planar, first, _ = scenario_start(sc)
    return SimHand.holding(planar), first


def test_carrot_reaches_the_goal_in_the_sim(sim_plan):
    sc, p = sim_plan
    result, fig = track_scenario(sc, p, "carrot", model="sim")
    assert result.stop == "goal" and fig["success"]
    assert sc.goal.satisfied(*result.rows[-1, :2])
    assert fig["rmse_nearest_mm"] < 1.5
    assert all(any(np.array_equal(a, d) for d in DISCRETE_ACTIONS) for a in result.actions)
    assert len(result.rows) == result.steps + 1 == len(result.compute_s) + 1


def test_open_loop_replays_the_plan(sim_plan):
    sc, p = sim_plan
    result, fig = track_scenario(sc, p, "open-loop", model="sim")
    n = result.steps
    assert np.array_equal(result.actions, p.actions[:n])
    assert result.stop in ("goal", "plan_done")
    if result.stop == "plan_done":
        assert n == p.steps


def test_mpc_and_mppi_reach_the_goal_with_a_small_nn(sim_plan, small_nn):
    sc, p = sim_plan
    for kind in ("mpc", "mppi"):
        result, fig = track_scenario(sc, p, kind, model=str(small_nn))
        assert result.stop == "goal", (kind, fig)
        assert np.all(np.abs(result.actions) <= 1.5 + 1e-9)
    # the MPC's actions are continuous, not the discrete set
    assert not all(any(np.allclose(a, d) for d in DISCRETE_ACTIONS) for a in result.actions)


def test_mpc_casadi_step_equals_numpy_and_torch(small_nn):
    import torch

    from handplan.dynamics import load_model

    m = load_model(small_nn)
    rng = np.random.default_rng(0)
    f = np.array([[30.0, 100.0, 120.0, -110.0]])[:, :len(m.features)] + rng.normal(0, 1, (1, len(m.features)))
    u = np.array([[0.7, -1.2]])
    ctx = f.copy() if m.context else None
    args = [f[0], u[0]] + ([ctx[0]] if ctx is not None else [])
    for kind in ("SX", "MX"):
        step = m.to_casadi(kind)
        ca_next = np.asarray(step(*args)).ravel()
        assert np.allclose(ca_next, m.predict_features(f, u, ctx)[0], atol=1e-9), kind
    n = m.norm
    x = np.concatenate([f, u] + ([ctx] if ctx is not None else []), axis=1)
    xn = (x - n["x_mean"]) / n["x_std"]
    with torch.no_grad():
        y = np.asarray(m.regressor.torch_forward(xn))
    assert np.allclose(ca_next, f[0] + y[0] * n["y_std"] + n["y_mean"], atol=1e-9)


def test_mpc_refuses_a_model_without_casadi(sim_plan):
    sc, p = sim_plan
    from handplan.dynamics import SimModel

    with pytest.raises(InputError, match="differentiable"):
        make_controller("mpc", SimModel("cyl35"), Reference.from_plan(p), sc)


class OpenBoth:
    """Opens both fingers every step: the object falls out."""

    name = "open"

    def reset(self, row, episode_start=None):
        pass

    def act(self, row, step):
        return Decision(np.array([-1.5, -1.5]) if step % 2 else np.array([-1.0, -1.0]))


def test_runner_stops_on_a_drop_and_reports_it():
    sc = scenario()
    hand, first = start_hand(sc)
    result = run_closed_loop(hand, OpenBoth(), sc.goal, max_steps=2000, episode_start=first)
    assert hand.stop_reason.kind in ("dropped", "actuator_limit", "overload") and not result.reached
    assert result.stop == ("dropped" if hand.stop_reason.is_drop else "hand_stopped")
    if not hand.stop_reason.is_drop:  # which actuator, and how far past its limit
        assert re.match(r"(overload: actuator [12] load \d+ > |actuator_limit: actuator [12] at )", result.reason)
    assert hand.dropped()
    assert result.steps < 2000 and len(result.rows) == result.steps + 1


class CloseBoth(OpenBoth):
    """Closes both fingers every step: the tendons tighten until a servo overloads."""

    def act(self, row, step):
        return Decision(np.array([1.5, 1.5]))


def test_an_overload_says_which_actuator_and_by_how_much():
    sc = scenario()
    hand, first = start_hand(sc)
    result = run_closed_loop(hand, CloseBoth(), sc.goal, max_steps=2000, episode_start=first)
    assert result.stop == "hand_stopped" and hand.stop_reason.kind == "overload"
    k = int(np.argmax(np.abs(result.rows[-1, 11:13])))
    load = re.match(r"overload: actuator ([12]) load (\d+) > 280$", result.reason)
    assert load and int(load[1]) == k + 1 and abs(int(load[2]) - abs(result.rows[-1, 11 + k])) <= 1


class Interrupting(OpenBoth):
    def act(self, row, step):
        if step == 5:
            raise KeyboardInterrupt
        return Decision(np.zeros(2))


def test_ctrl_c_returns_the_run_so_far_and_releases_the_hand():
    sc = scenario()
    hand, first = start_hand(sc)
    result = run_closed_loop(hand, Interrupting(), sc.goal, max_steps=100, episode_start=first)
    assert result.stop == "interrupted" and result.steps == 5
    assert np.allclose(hand.sim.phi, hand.params.open_angle)  # released: the sim's actuators open


class SideGate:
    """A stand-in gate: any action pulling actuator 1 hard fails with probability 0.9."""

    threshold = 0.5

    def p_fail(self, states, actions):
        return np.where(np.asarray(actions)[:, 0] > 0.5, 0.9, 0.01)


def test_carrot_gate_removes_refused_actions(sim_plan):
    sc, p = sim_plan
    result, fig = track_scenario(sc, p, "carrot", model="sim", gate=SideGate(), max_steps=80)
    assert np.all(result.actions[:, 0] <= 0.5)
    assert fig["refused"] >= 3 * result.steps  # (1,1), (1,-1), (1.5,0) refused every step
    assert np.all(result.p_fail < 0.5)


def test_plan_for_another_object_is_refused(sim_plan):
    sc, p = sim_plan
    other = scenario(object="cyl30")
    with pytest.raises(InputError, match="the plan is for cyl35"):
        track_scenario(other, p, "carrot", model="sim")


def test_plan_for_another_scenario_is_refused_unless_forced(sim_plan):
    sc, p = sim_plan
    renamed = scenario(name="small_elsewhere")
    with pytest.raises(InputError, match="made for scenario small, not small_elsewhere"):
        track_scenario(renamed, p, "open-loop", model="sim")
    moved = scenario(goal={**SMALL["goal"], "position": [SMALL["goal"]["position"][0] + 5.0,
                                                         SMALL["goal"]["position"][1]]})
    with pytest.raises(InputError, match="made for the goal"):
        track_scenario(moved, p, "open-loop", model="sim")
    result, _ = track_scenario(renamed, p, "open-loop", model="sim", force=True)
    assert 0 < result.steps <= p.steps


def test_reference_progress_moves_forward_only():
    ref = Reference(np.column_stack([np.arange(100.0), np.zeros(100)]))
    prog = Progress(ref, window=10)
    assert prog.update((5.2, 0.0)) == 5
    assert prog.update((2.0, 0.0)) == 5  # never back
    assert prog.update((40.0, 0.0)) == 15  # at most a window ahead per step


def test_metrics():
    ref = np.column_stack([np.arange(11.0), np.zeros(11)])
    tracked = ref + np.array([0.0, 1.0])
    assert time_indexed_rmse(tracked, ref) == pytest.approx(1.0)
    assert nearest_point_rmse(tracked, ref) == pytest.approx(1.0)
    lagging = np.vstack([ref[:1], ref[:-1]])  # one step behind, on the path
    assert nearest_point_rmse(lagging, ref) == pytest.approx(0.0)
    assert time_indexed_rmse(lagging, ref) == pytest.approx(np.sqrt(10 / 11))
    assert distance_to_polyline(np.array([[5.5, 3.0]]), ref)[0] == pytest.approx(3.0)


def test_compare_writes_markdown_csv_json_and_plot(tmp_path):
    from handplan.bench.compare import run_compare, write_outputs

    sc = scenario(planner={"time": 10, "steps": [3, 15]})
    res = run_compare([sc], ["carrot", "open-loop"], trials=2, paths=1, model="sim", seed=1)
    assert len(res.runs) == 4 and [r["controller"] for r in res.table] == ["carrot", "open-loop"]
    assert all(r["runs"] == 2 for r in res.table)
    out = write_outputs(res, tmp_path)
    md = open(out["md"]).read().splitlines()
    assert md[0].startswith("| scenario | controller |") and len(md) == 4
    csv_rows = open(out["csv"]).read().strip().splitlines()
    assert len(csv_rows) == 3 and csv_rows[1].startswith("small,carrot,2,")
    assert "nan" not in open(out["csv"]).read()  # figures a row lacks are empty cells
    doc = json.load(open(out["json"]))
    assert doc["format"] == "handplan-compare" and len(doc["runs"]) == 4
    assert open(out["png"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_track_cli_json_and_exit_status(tmp_path, sim_plan):
    sc, p = sim_plan
    import yaml

    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    p.save(tmp_path / "plan.json")
    # the exit status of the process itself: a subprocess
    run = subprocess.run([sys.executable, "-m", "handplan.cli", "track", str(scen), "--plan",
                          str(tmp_path / "plan.json"), "--json", "--out", str(tmp_path / "run.json")],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    fig = json.loads(run.stdout)
    assert fig["controller"] == "carrot" and fig["stop"] == "goal"
    doc = json.load(open(tmp_path / "run.json"))
    assert len(doc["rows"]) == fig["steps"] + 1 and doc["object"] == sc.profile().name
    # a run is data: one episode of its steps, which `data info` (and train, classify, view) read
    from handplan.data.dataset import load_any

    data = load_any(tmp_path / "run.json")
    assert len(data) == fig["steps"] and data.n_episodes == 1 and not data.failed.any()
    np.testing.assert_allclose(data.states[0, :2], doc["rows"][0][:2])
    np.testing.assert_allclose(data.next_states[-1, :2], doc["rows"][-1][:2])
    np.testing.assert_allclose(data.actions, doc["actions"])
    info = subprocess.run([sys.executable, "-m", "handplan.cli", "data", "info", str(tmp_path / "run.json"), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert info.returncode == 0 and json.loads(info.stdout)["transitions"] == fig["steps"], info.stderr
    doc["p_fail"] = doc["p_fail"][:-1]  # one step short
    (tmp_path / "cut.json").write_text(json.dumps(doc))
    cut = subprocess.run([sys.executable, "-m", "handplan.cli", "data", "info", str(tmp_path / "cut.json")],
                         capture_output=True, text=True, timeout=120)
    assert cut.returncode == 2 and "cut.json" in cut.stderr and "p_fail" in cut.stderr
    assert f"expected {fig['steps']} entries" in cut.stderr and "Traceback" not in cut.stderr
    bad = subprocess.run([sys.executable, "-m", "handplan.cli", "track", str(scen), "--plan",
                          str(tmp_path / "missing.json")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "plan file not found" in bad.stderr and "Traceback" not in bad.stderr


def test_track_and_compare_recordings_hold_every_step(tmp_path, sim_plan):
    from handplan.bench.compare import run_compare
    from handplan.viz import open_track_recording
    from handplan.viz.reading import read_summary

    sc, p = sim_plan
    rec, on_step = open_track_recording(str(tmp_path / "track.rrd"), sc, p)
    result, _ = track_scenario(sc, p, "carrot", model="sim", on_step=on_step)
    rec.log_tracked_path(result.rows)
    rec.close()
    summary = read_summary(tmp_path / "track.rrd")
    assert summary.steps("hand_frame/object/centre") == result.steps
    assert summary.steps("timing/compute_ms") == result.steps

    res = run_compare([sc], ["carrot", "open-loop"], trials=1, paths=1, model="sim", rerun=str(tmp_path / "cmp.rrd"))
    files = sorted(f.name for f in tmp_path.glob("cmp_*.rrd"))
    assert files == ["cmp_small_carrot_p0_t0.rrd", "cmp_small_open-loop_p0_t0.rrd"]
    for r in res.runs:
        s = read_summary(tmp_path / f"cmp_small_{r['controller']}_p0_t0.rrd")
        assert s.steps("hand_frame/object/centre") == r["steps"]


class Still(OpenBoth):
    """Never moves: a controller stuck where its model is wrong."""

    name = "still"

    def act(self, row, step):
        return Decision(np.zeros(2))


def test_stall_recovery_replays_the_plan_from_where_the_object_is(sim_plan):
    from handplan.control.recovery import StallRecovery

    sc, p = sim_plan
    hand, first = start_hand(sc)
    ctrl = StallRecovery(Still(), Reference.from_plan(p), stall_steps=10, replay_steps=5)
    result = run_closed_loop(hand, ctrl, sc.goal, max_steps=40, episode_start=first)
    assert ctrl.recoveries >= 1
    # ten still steps, then five of the plan's actions from the start (the object had not advanced)
    assert np.all(result.actions[:10] == 0)
    assert np.array_equal(result.actions[10:15], p.actions[:5])
    result, fig = track_scenario(sc, p, "carrot", model="sim", options={"recover": True})
    assert fig["recoveries"] == 0 and result.stop == "goal"  # a working carrot never stalls here


def test_a_run_at_the_step_cap_says_where_it_stalled(sim_plan):
    sc, p = sim_plan
    hand, first = start_hand(sc)
    result = run_closed_loop(hand, Still(), sc.goal, max_steps=30, episode_start=first,
                             reference=Reference.from_plan(p))
    assert result.stop == "step_cap"
    stalled = re.match(r"stalled at \d+ % of the path, [\d.]+ mm from the goal: no progress along the path "
                       r"for (\d+) steps \(the object moved ([\d.]+) mm over the last \d+\)$", result.reason)
    assert stalled and int(stalled[1]) >= 25 and float(stalled[2]) < 0.5, result.reason
    # at the goal's position but turned: the orientation is what is missing
    row = hand.observe()
    turned = Goal(tuple(row[:2]), 2.0, angle=row[2] + 1.0, angle_tolerance=0.3)
    result = run_closed_loop(hand, Still(), turned, max_steps=3, episode_start=first, reference=Reference.from_plan(p))
    assert result.reason.startswith("at the goal's position (0.0 mm) but 1.00 rad off its orientation")


def test_carrot_does_not_stall_where_no_single_step_brings_the_object_closer():
    # on the shipped elp40 plan the carrot used to stop at the path's 60th point: from there every
    # action of the set takes the object away from the carrot in its first step (the fingers' response
    # lags), so the one-step choice swapped between closing and opening both fingers for ever
    sc = load_scenario(resolve_scenario_path("elp40_hole_left"))
    p = plan(sc, model="sim")
    n = 110
    ref = Reference(p.positions[:n + 1], p.actions[:n])
    goal = Goal(tuple(p.positions[n]), 1.0)
    ctrl = make_controller("carrot", controller_model("sim", sc), ref, sc)
    hand, first = start_hand(sc)
    result = run_closed_loop(hand, ctrl, goal, max_steps=150, episode_start=first, reference=ref)
    assert result.stop == "goal", result.reason


def test_carrot_judges_held_actions_where_no_single_step_comes_closer(sim_plan):
    sc, p = sim_plan
    ctrl = make_controller("carrot", controller_model("sim", sc), Reference.from_plan(p), sc)
    _, first, row = scenario_start(sc)
    ctrl.reset(row, first)
    target = row[:2] + np.array([0.05, 0.0])  # nearer than any one step of the set moves the object
    assert not (np.hypot(*(ctrl.predictor.next_positions(row, DISCRETE_ACTIONS) - target).T) <
                np.hypot(*(row[:2] - target))).any()
    decision = ctrl.choose(row, target)
    assert ctrl.lookaheads == 1
    held = np.repeat(DISCRETE_ACTIONS[:, None, :], ctrl.lookahead, axis=1)
    passes = np.hypot(*(ctrl.predictor.rollout_positions(row, held) - target).transpose(2, 0, 1)).min(axis=1)
    assert np.array_equal(decision.action, DISCRETE_ACTIONS[np.argmin(passes)])


def test_carrot_sets_aside_an_action_the_object_does_not_follow(sim_plan):
    # a model wrong about this state (the str40 pocket: the rebuilt grasp moves the star, the hand
    # does not) kept promising one action while the object stood still; after MISS_LIMIT such steps
    # the carrot tries the next best, and advancing along the path forgives it
    from handplan.control.carrot import MISS_LIMIT

    sc, p = sim_plan
    ctrl = make_controller("carrot", controller_model("sim", sc), Reference.from_plan(p), sc)
    _, first, row = scenario_start(sc)
    ctrl.reset(row, first)
    chosen = [tuple(ctrl.act(row, t).action) for t in range(MISS_LIMIT + 1)]  # the object never moves
    assert len(set(chosen[:MISS_LIMIT])) == 1 and chosen[MISS_LIMIT] != chosen[0]
    assert ctrl.misses.max() == MISS_LIMIT
    ahead = np.concatenate([p.positions[30], row[2:]])
    ctrl.act(ahead, MISS_LIMIT + 1)
    assert ctrl.misses.max() == 0


def test_a_paced_reference_moves_on_for_a_stuck_object_not_a_slow_one():
    from handplan.control.reference import STALL_STEPS, Pace

    ref = Reference(np.column_stack([np.arange(101.0), np.zeros(101)]))
    stuck, slow = Pace(ref), Pace(ref)
    for step in range(STALL_STEPS + 6):
        i_stuck = stuck.update((5.0, 1.0), step + 5)  # still, 1 mm off the path, behind the schedule
        i_slow = slow.update((5.0, 1.0 + 0.1 * step), step + 5)  # moving, but not along the path
    assert i_stuck == 5 + 5 and stuck.moved_on == 5  # a point a step after the stall
    assert i_slow == 5 and slow.moved_on == 0
    # an object that slid off the path without progress and then stopped there is stuck too (a perturbed
    # hand in tri50_hole_right: the triangle still at the step cap, 8.5 mm from the goal)
    slid = Pace(ref)
    for step in range(3 * STALL_STEPS):
        slid.update((5.0, min(0.1 * step, 1.5)), step + 5)
    assert slid.moved_on > 0
    # never past the schedule, and the object advancing ends it
    assert stuck.update((5.0, 1.0), 9) == 9
    assert stuck.update((30.0, 0.0), 40) == 30 and stuck.stuck == 0


def test_the_carrot_moves_on_along_the_schedule_when_the_object_stalls(sim_plan):
    # a perturbed hand (poly10_hole_right, 5 % noise) held the object 0.9 mm above a stretch of the plan
    # where the path stands still while the grasp changes: no action came nearer the carrot there, the
    # carrot never left it, and the run stalled at the step cap 29 mm short
    from handplan.control.reference import STALL_STEPS

    sc, p = sim_plan
    ref = Reference.from_plan(p)
    ctrl = make_controller("carrot", controller_model("sim", sc), ref, sc)
    _, first, row = scenario_start(sc)
    ctrl.reset(row, first)
    i0 = ctrl.progress.update(row[:2])
    targets = [ctrl.carrot(row, step) for step in range(i0 + 1, i0 + 1 + STALL_STEPS + 8)]  # it never moves
    assert all(np.array_equal(t, ref.point(i0 + ctrl.lookahead)) for t in targets[:STALL_STEPS])
    for k, t in enumerate(targets[STALL_STEPS:], start=1):  # then a point a step along the plan
        assert np.array_equal(t, ref.point(i0 + k + ctrl.lookahead)), k
    assert ctrl.moved_on == 8
    # the object advancing hands the carrot back to its progress
    ahead = np.concatenate([p.positions[i0 + 20], row[2:]])
    assert np.array_equal(ctrl.carrot(ahead, i0 + 40), ref.point(ctrl.progress.index + ctrl.lookahead))


def test_mppi_references_move_on_along_the_schedule_when_the_object_stalls(sim_plan):
    # a perturbed hand in tri50_hole_right could not raise the triangle to a stretch of the plan 1.2 mm
    # above it: MPPI's references stayed there, and the run ended in an overload (actuator 2 at 280)
    from handplan.control.reference import STALL_STEPS

    sc, p = sim_plan
    ref = Reference.from_plan(p)
    ctrl = make_controller("mppi", controller_model("sim", sc), ref, sc, options={"samples": 2})
    _, first, row = scenario_start(sc)
    ctrl.reset(row, first)
    i0 = ctrl.progress.update(row[:2])
    targets = [ctrl.act(row, step).target for step in range(i0 + 1, i0 + 1 + STALL_STEPS + 4)]  # it never moves
    assert all(np.array_equal(t, ref.point(i0 + 1)) for t in targets[:STALL_STEPS])
    assert [np.array_equal(t, ref.point(i0 + 1 + k)) for k, t in enumerate(targets[STALL_STEPS:], 1)] == [True] * 4
    assert ctrl.moved_on == 4


def test_a_goal_reached_through_a_wall_says_which_wall_and_when(sim_plan):
    from handplan.control.metrics import contact_reason

    sc, p = sim_plan
    checker = sc.collision_checker()
    rows = np.zeros((6, 13))
    rows[:, :2] = p.positions[0]
    assert contact_reason(rows, checker) is None
    rows[3:5, :2] = [74.0, 80.0]  # inside the wall
    rows[5, :2] = np.nan  # a lost frame is no contact
    assert contact_reason(rows, checker) == "touched wall for 2 steps (from step 3)"


def test_compare_gives_the_same_runs_on_a_process_pool(sim_plan):
    from handplan.bench.compare import run_compare
    from handplan.executor import get_executor

    sc, p = sim_plan
    timing = {"compute_mean_ms", "compute_max_ms", "wall_time_s"}
    kw = dict(trials=2, paths=1, model="sim", seed=3, plans={sc.name: [p]})  # OMPL seeds once per process
    here = run_compare([sc], ["carrot", "open-loop"], **kw)
    with get_executor("local", workers=2) as ex:
        pool = run_compare([sc], ["carrot", "open-loop"], executor=ex, **kw)
    assert [{k: v for k, v in r.items() if k not in timing} for r in here.runs] == \
           [{k: v for k, v in r.items() if k not in timing} for r in pool.runs]
    for key, track in here.tracks.items():
        assert np.array_equal(track, pool.tracks[key])


def test_compare_checks_the_controllers_against_the_model_first(small_nn):
    from handplan.bench.compare import resolve_controllers

    sc = scenario()
    assert resolve_controllers(None, sc, "sim") == ["carrot", "mppi", "open-loop"]
    assert resolve_controllers(None, sc, str(small_nn)) == ["carrot", "mpc", "mppi", "open-loop"]
    with pytest.raises(InputError, match=r"controllers: mpc\+gate: mpc needs a differentiable model"):
        resolve_controllers(["carrot", "mpc+gate"], sc, "sim")
    # no plan is made: the check comes first, however long the planning budget
    slow = scenario(planner={"time": 3600})
    with pytest.raises(InputError, match="--controllers carrot,mppi,open-loop"):
        from handplan.bench.compare import run_compare

        run_compare([slow], ["carrot", "mpc"], trials=1, paths=1, model="sim")


def test_track_says_when_a_controller_cannot_keep_the_control_period(tmp_path, sim_plan, capsys):
    import yaml

    from handplan.cli import main

    sc, p = sim_plan
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    p.save(tmp_path / "plan.json")
    cmd = ["track", str(scen), "--plan", str(tmp_path / "plan.json"), "--controller", "mppi", "--option", "samples=300"]
    # 300 samples of sim rollouts: a few times the period even on a fast machine
    assert main(cmd + ["--max-steps", "2"]) in (0, 1)
    err = capsys.readouterr().err
    assert "warning: mppi takes" in err and "100 ms control period" in err, err
    # on the real hand it is refused before the port is opened (this one does not exist)
    assert main(cmd + ["--real", "--port", str(tmp_path / "no-such-port")]) == 2
    err = capsys.readouterr().err
    assert "watchdog would stop it" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    main(cmd[:-4] + ["--max-steps", "2"])
    assert "warning" not in capsys.readouterr().err  # the carrot keeps it


def test_track_and_compare_show_progress_on_stderr(tmp_path, sim_plan, capsys, monkeypatch):
    import yaml

    sc, p = sim_plan
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    p.save(tmp_path / "plan.json")
    monkeypatch.setenv("HANDPLAN_PROGRESS", "1")
    track = run_cli(capsys, "track", scen, "--plan", tmp_path / "plan.json", "--json")
    assert track.returncode == 0, track.stderr
    steps = json.loads(track.stdout)["steps"]
    last = track.stderr.strip().splitlines()[-1]  # the bar ends where the run did, saying why
    assert last.startswith("track carrot: 100%") and "goal" in last
    assert re.search(rf"\b{steps}(\.0)?/{steps}(\.0)?\b", last), last  # at the step the run ended
    compare = run_cli(capsys, "compare", scen, "--controllers", "open-loop", "--trials", "2", "--paths", "1",
                      "--out", tmp_path / "cmp", "--json")
    assert compare.returncode == 0, compare.stderr
    assert "compare" in compare.stderr and "2.00/2.00" in compare.stderr


def test_mppi_on_the_sim_spreads_its_rollouts_over_a_pool_with_the_same_result(sim_plan):
    from handplan.control.mppi import SIM_SAMPLES, MPPIController
    from handplan.dynamics import SimModel

    sc, p = sim_plan
    planar, first, row = scenario_start(sc)
    ref = Reference.from_plan(p)
    alone = MPPIController(SimModel("cyl35"), ref, horizon=5, goal=sc.goal)
    assert alone.opts["samples"] == SIM_SAMPLES  # a simulator costs a rollout per sample
    pooled = MPPIController(SimModel("cyl35"), ref, horizon=5, goal=sc.goal, workers=2)
    try:
        for ctrl in (alone, pooled):
            ctrl.reset(row, first)
        for step in range(2):
            a, b = alone.act(row, step), pooled.act(row, step)
            assert np.allclose(a.action, b.action, atol=1e-9) and np.allclose(a.predicted, b.predicted, atol=1e-9)
    finally:
        pooled.close()
    assert pooled.predictor.executor is None
    with pytest.raises(InputError, match="workers"):
        MPPIController(SimModel("cyl35"), ref, workers=0)


def test_track_cli_refuses_a_plan_of_another_scenario_unless_forced(tmp_path, sim_plan, capsys):
    import yaml

    sc, p = sim_plan
    scen = tmp_path / "other.yaml"
    scen.write_text(yaml.safe_dump({**SMALL, "name": "other"}))
    p.save(tmp_path / "plan.json")
    cmd = ["track", scen, "--plan", tmp_path / "plan.json"]
    refused = run_cli(capsys, *cmd)
    assert refused.returncode == 2 and "made for scenario small, not other" in refused.stderr
    assert "--force" in refused.stderr and "Traceback" not in refused.stderr
    forced = run_cli(capsys, *cmd, "--force", "--max-steps", "2", "--json")
    assert forced.returncode in (0, 1), forced.stderr
    assert json.loads(forced.stdout)["steps"] == 2


def test_hand_noise_that_could_make_a_parameter_negative_is_refused_before_any_run():
    from handplan.bench.compare import run_compare
    from handplan.control.session import MAX_HAND_NOISE, perturbed_hand
    from handplan.sim.hand_params import load_hand

    sc = scenario_from_dict(SMALL, "small.yaml")
    with pytest.raises(InputError, match=r"\[0, 0.3\]") as err:
        run_compare([sc], ["carrot"], trials=1, paths=1, hand_noise=0.5)
    assert err.value.source == "hand_noise"
    rng = np.random.default_rng(0)
    for _ in range(200):  # the largest noise allowed keeps every scaled parameter positive
        hand = perturbed_hand(load_hand("blue"), MAX_HAND_NOISE, rng)
        assert hand.object_friction > 0 and all(min(f.link_mass) > 0 and f.pad_friction > 0 for f in hand.fingers)


@pytest.mark.parametrize("options, key", [
    ({"samples": 10**9}, "samples"), ({"samples": "many"}, "samples"), ({"seed": -1}, "seed"),
    ({"sigma": float("inf")}, "sigma"), ({"lam": 0}, "lam"), ({"paced": 3}, "paced"), ({"colour": 1}, "colour"),
])
def test_absurd_mppi_options_are_one_line_errors(sim_plan, options, key):
    from handplan.dynamics import SimModel

    sc, p = sim_plan
    with pytest.raises(InputError) as err:
        make_controller("mppi", SimModel("cyl35"), Reference.from_plan(p), sc, options=options)
    assert err.value.source == "controller.options" and err.value.field == key


def test_a_spread_weight_makes_the_carrot_prefer_actions_the_members_agree_on(small_ensemble):
    """`controller.options.spread`: distance to the carrot plus the weight times the predicted position
    spread; 0 (the default) is the plain carrot, a large weight the most certain action."""
    from handplan.dynamics import load_model

    model = load_model(small_ensemble)
    sc = scenario_from_dict(SMALL, "<small>")
    _, first, row = scenario_start(sc)
    reference = Reference(np.vstack([row[:2], row[:2] + [3.0, 0.0]]))
    target = row[:2] + np.array([2.0, 1.0])
    picks = {}
    for weight in (0.0, 1e3):
        ctrl = make_controller("carrot", model, reference, sc, options={"spread": weight})
        ctrl.reset(row, first)
        pos, std = ctrl.predictor.next_positions(row, DISCRETE_ACTIONS, with_std=True)
        picks[weight] = (ctrl.choose(row, target).action, pos, std)
    action, pos, std = picks[0.0]
    assert np.array_equal(action, DISCRETE_ACTIONS[np.argmin(np.hypot(*(pos - target).T))])
    action, pos, std = picks[1e3]
    assert np.array_equal(action, DISCRETE_ACTIONS[np.argmin(np.hypot(*std.T))])
    with pytest.raises(InputError, match="spread"):
        make_controller("carrot", model, reference, sc, options={"spread": -1})


def test_a_clearance_keeps_the_carrot_from_steering_the_object_near_an_obstacle():
    """`controller.options.clearance`: an action whose predicted next pose brings the profile within
    the clearance of an obstacle is set aside; without it the carrot takes the action closest to the
    carrot even into the margin; once the object is inside the margin only touching is refused."""
    from handplan.dynamics import SimModel
    from handplan.geometry import CollisionChecker

    base = scenario_from_dict(SMALL, "<small>")
    _, first, row = scenario_start(base)
    radius = base.profile().bounding_radius
    wall_x = row[0] - radius - 0.6  # 0.6 mm left of the object's edge (a step moves it 0.1-0.2 mm)
    sc = scenario_from_dict({**SMALL, "obstacles": [{"name": "wall", "rect": [wall_x - 20, 0, wall_x, 200]}]},
                            "<small>")
    model = SimModel("cyl35")
    target = row[:2] - np.array([20.0, 0.0])  # the carrot behind the wall
    reference = Reference(np.vstack([row[:2], target]))
    picks = {}
    for clearance in (0.0, 0.5, 1.0):
        ctrl = make_controller("carrot", model, reference, sc, options={"clearance": clearance})
        ctrl.reset(row, first)
        pos, _ = ctrl.predictor.next_positions(row, DISCRETE_ACTIONS, with_std=True)
        picks[clearance] = (ctrl.choose(row, target), pos, ctrl.kept_clear)
    margin = CollisionChecker(sc.profile(), sc.obstacles, clearance=0.5)
    plain, pos, kept = picks[0.0]
    assert kept == 0 and np.array_equal(plain.action, DISCRETE_ACTIONS[np.argmin(np.hypot(*(pos - target).T))])
    assert margin.collides(*plain.predicted, row[2]), "the plain carrot's choice should enter the margin here"
    clear, pos, kept = picks[0.5]
    assert kept == 1 and not margin.collides(*clear.predicted, row[2])
    assert not margin.collides_at(pos[:, 0], pos[:, 1], row[2]).all()
    inside, _, kept = picks[1.0]  # already within 1 mm: no action touches, so none is set aside
    assert kept == 0 and np.array_equal(inside.action, plain.action)
    with pytest.raises(InputError, match="clearance"):
        make_controller("carrot", model, reference, sc, options={"clearance": -1})


def test_a_clearance_keeps_mppi_samples_from_taking_the_object_near_an_obstacle():
    """MPPI's `clearance`: a sample whose rollout brings the profile within it of an obstacle is set
    aside, so the sequence chosen keeps out of the margin where the plain MPPI's enters it; both
    trackers keep `base.CLEARANCE` by default."""
    from handplan.control.base import CLEARANCE, ClearanceRule
    from handplan.dynamics import SimModel
    from handplan.geometry import CollisionChecker

    base = scenario_from_dict(SMALL, "<small>")
    _, first, row = scenario_start(base)
    wall_x = row[0] - base.profile().bounding_radius - 0.6
    sc = scenario_from_dict({**SMALL, "obstacles": [{"name": "wall", "rect": [wall_x - 20, 0, wall_x, 200]}]},
                            "<small>")
    # into the wall, 0.5 mm a step (past the horizon: the goal lies the other way)
    reference = Reference(row[:2] - np.outer(np.arange(40) * 0.5, [1.0, 0.0]))
    margin = CollisionChecker(sc.profile(), sc.obstacles, clearance=0.5)
    chosen = {}
    for clearance in (0.0, 0.5):
        ctrl = make_controller("mppi", SimModel("cyl35"), reference, sc,
                               options={"clearance": clearance, "actions": "discrete", "samples": 12})
        ctrl.reset(row, first)
        ctrl.act(row, 0)
        path = ctrl.predictor.rollout_positions(row, ctrl.plan[None])[0]
        chosen[clearance] = (margin.collides_at(path[:, 0], path[:, 1], row[2]).any(), ctrl.kept_clear)
    assert chosen[0.0] == (True, 0), "the plain MPPI's sequence should enter the margin here"
    assert chosen[0.5] == (False, 1)
    # the rule gives way where it would leave no candidate open (the far one is already set aside)
    rule = ClearanceRule(sc.profile(), sc.obstacles, 0.5)
    candidates = np.array([row[:2] - [0.3, 0.0], row[:2] - [0.4, 0.0], row[:2] + [1.0, 0.0]])
    np.testing.assert_array_equal(rule.apply(row, candidates, np.array([2.0, 1.0, 0.5])), [np.inf, np.inf, 0.5])
    np.testing.assert_array_equal(rule.apply(row, candidates, np.array([2.0, 1.0, np.inf])), [2.0, 1.0, np.inf])
    for kind in ("carrot", "mppi"):
        assert make_controller(kind, SimModel("cyl35"), reference, sc).clearance_rule.checkers is not None
    assert CLEARANCE == make_controller("mppi", SimModel("cyl35"), reference, sc).opts["clearance"]
    with pytest.raises(InputError, match="clearance"):
        make_controller("mppi", SimModel("cyl35"), reference, sc, options={"clearance": -1})


def _mpc_states(sim_plan, model, n=6):
    """A few rows along the sim plan with the model's episode start, and a plan's reference."""
    sc, p = sim_plan
    rows = np.array(p.states)
    return sc, Reference.from_plan(p), rows[np.linspace(0, len(rows) - 2, n).astype(int)], rows[0]


def test_the_mpc_horizon_from_the_numpy_jacobian_is_the_casadi_one(sim_plan, small_nn):
    """`jacobian: numpy` rolls the horizon out and differentiates it as the CasADi graph does (an online
    residual included), and so gives the CasADi MPC's actions along a run."""
    from handplan.control.adaptation import OnlineResidual
    from handplan.dynamics import load_model

    model = load_model(small_nn)
    sc, ref, rows, first = _mpc_states(sim_plan, model)
    ctrl = {j: make_controller("mpc", model, ref, sc, options={"jacobian": j}) for j in ("numpy", "casadi")}
    assert ctrl["numpy"].numpy and not ctrl["casadi"].numpy and ctrl["casadi"].rollout_fn is not None
    assert make_controller("mpc", model, ref, sc).numpy  # auto: numpy, which an NN declares
    rng = np.random.default_rng(2)
    for c in ctrl.values():
        c.reset(rows[0], first)
    U = rng.uniform(-1.5, 1.5, (ctrl["numpy"].N, 2))
    for theta in (None, rng.normal(0, 0.01, (len(model.features) + 3, len(model.features)))):
        for c in ctrl.values():
            if theta is not None:
                k = len(model.features)
                residual = OnlineResidual(np.ones(k + 2), np.ones(k))
                residual.theta = theta
                c.predictor.adapter = residual
        for row in rows:
            f0 = row[ctrl["numpy"].fidx]
            (Ta, Ja), (Tb, Jb) = ctrl["numpy"].horizon(f0, U), ctrl["casadi"].horizon(f0, U)
            np.testing.assert_allclose(Ta, Tb, rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(Ja, Jb, rtol=1e-9, atol=1e-9)
    for c in ctrl.values():
        c.predictor.adapter = None
        c.reset(rows[0], first)
    for step, row in enumerate(rows):
        a, b = ctrl["numpy"].act(row, step), ctrl["casadi"].act(row, step)
        np.testing.assert_allclose(a.action, b.action, atol=1e-8)
    with pytest.raises(InputError, match="jacobian"):
        make_controller("mpc", model, ref, sc, options={"jacobian": "symbolic"})
    # a model without the numpy form (a transferred one: its map is not the net's) is differentiated by CasADi
    from handplan.dynamics.transfer import TransferredModel

    moved = TransferredModel(model.regressor, model.features, model.context, model.norm)
    assert not make_controller("mpc", moved, ref, sc).numpy
    with pytest.raises(InputError, match="no numpy Jacobian"):
        make_controller("mpc", moved, ref, sc, options={"jacobian": "numpy"})


def test_the_mpc_spread_term_is_the_members_variance_and_steers_toward_agreement(sim_plan, small_ensemble, small_nn):
    """`spread: W` adds W * sum_k w_k trace Cov_m[p_k] of the members' own rollouts (rollout_dist's
    member spread); W = 0 is the MPC without it, and the solution with a large W has less spread."""
    from handplan.dynamics import load_model

    model = load_model(small_ensemble)
    sc, ref, rows, first = _mpc_states(sim_plan, model)
    ctrl = make_controller("mpc", model, ref, sc, options={"spread": 2.5})
    ctrl.reset(rows[0], first)
    assert ctrl.members == 3
    N = ctrl.N
    U = np.random.default_rng(5).uniform(-1.5, 1.5, (N, 2))
    w = np.ones(N)
    w[-1] = ctrl.opts["terminal"]
    row = rows[2]
    r, J = ctrl._spread_residuals(row[ctrl.fidx], U, w)
    dist = model.rollout_dist(row[None, :13], U[None], first[None], raw=True)
    trace = np.trace(dist.position_cov()[0, 1:], axis1=1, axis2=2)
    assert np.isclose(np.sum(r ** 2), 2.5 * (w @ trace), rtol=1e-9)
    assert J.shape == (3 * N * 2, 2 * N)

    def spread_of(plan_actions, start):
        d = model.rollout_dist(start[None, :13], plan_actions[None], first[None], raw=True)
        return float(np.trace(d.position_cov()[0, 1:], axis1=1, axis2=2).sum())

    runs = {}
    for weight in (0.0, 1e4):
        c = make_controller("mpc", model, ref, sc, options={"spread": weight})
        c.reset(rows[0], first)
        acts = [c.act(rw, k).action for k, rw in enumerate(rows)]
        runs[weight] = (np.array(acts), spread_of(c.u_guess, rows[-1]), c.members)
    plain = make_controller("mpc", model, ref, sc)
    plain.reset(rows[0], first)
    np.testing.assert_array_equal(runs[0.0][0], [plain.act(rw, k).action for k, rw in enumerate(rows)])
    assert runs[0.0][2] == 0 and runs[1e4][2] == 3
    assert runs[1e4][1] < runs[0.0][1]
    # a single net is sure of everything: no term; members need the numpy Jacobian
    single = make_controller("mpc", load_model(small_nn), ref, sc, options={"spread": 5.0})
    assert single.members == 0
    with pytest.raises(InputError, match="spread") as err:
        make_controller("mpc", model, ref, sc, options={"spread": 1.0, "jacobian": "casadi"})
    assert err.value.field == "spread"


def test_mppi_member_draws_and_spread_leave_the_sim_mppi_unchanged(sim_plan):
    """With the deterministic sim the risk options are today's MPPI, action for action."""
    from handplan.dynamics import SimModel

    sc, p = sim_plan
    _, first, row = scenario_start(sc)
    ref = Reference.from_plan(p)
    runs = []
    for opts in ({}, {"members": "sample", "spread": 50.0}, {"members": "step"}):
        ctrl = MPPIController(SimModel("cyl35"), ref, horizon=4, goal=sc.goal, samples=4, **opts)
        ctrl.reset(row, first)
        assert not ctrl.uncertain
        runs.append([ctrl.act(row, step).action for step in range(2)])
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])


def test_mppi_samples_roll_through_their_drawn_members(sim_plan, small_ensemble, small_nn, shoot_data):
    """`members: sample`: each sample's path is its member's own rollout; `step`: every step one
    member's prediction from where the sample is; the spread is the members' one-step variance there."""
    from handplan.dynamics import load_model

    model = load_model(small_ensemble)
    sc, p = sim_plan
    _, first, row = scenario_start(sc)
    ref = Reference.from_plan(p)
    ctrl = MPPIController(model, ref, horizon=6, goal=sc.goal, members="sample", samples=9)
    ctrl.reset(row, first)
    pred = ctrl.predictor
    seq = np.random.default_rng(1).uniform(-1.5, 1.5, (9, 6, 2))
    draws = ctrl._draws(9)
    assert np.array_equal(np.bincount(draws[:, 0], minlength=3), [3, 3, 3]) and (draws == draws[:, :1]).all()
    pos, var = pred.rollout_spread(row, seq, draws)
    dist = model.rollout_dist(np.repeat(row[None, :13], 9, axis=0), seq, np.repeat(first[None], 9, axis=0), raw=True)
    xy = [dist.features.index("x"), dist.features.index("y")]
    np.testing.assert_allclose(pos, dist.samples[np.arange(9), draws[:, 0]][:, 1:, xy], rtol=1e-9, atol=1e-9)
    # the variance of step t is that of the members' one step from the state sample k is in
    states = np.concatenate([row[pred.fidx][None].repeat(9, 0)[:, None],
                             dist.samples[np.arange(9), draws[:, 0]][:, 1:-1]], axis=1)
    for t in range(6):
        each = model.predict_member_features(states[:, t], seq[:, t], pred.ctx)
        np.testing.assert_allclose(var[:, t], np.var(each[:, :, xy], axis=0).sum(axis=1), rtol=1e-9, atol=1e-12)
    # per step: every position one of the members' predictions from the previous one
    step_draws = MPPIController(model, ref, horizon=6, goal=sc.goal, members="step", samples=9)._draws(9)
    pos, _ = pred.rollout_spread(row, seq, step_draws)
    assert not (step_draws == step_draws[:, :1]).all()
    f = row[pred.fidx][None].repeat(9, 0)
    for t in range(6):
        each = model.predict_member_features(f, seq[:, t], pred.ctx)
        f = each[step_draws[:, t], np.arange(9)]
        np.testing.assert_allclose(pos[:, t], f[:, xy], rtol=1e-12)
    # a single net is its own only member; a bad choice is a one-line error
    single = MPPIController(load_model(small_nn), ref, horizon=6, goal=sc.goal, members="sample")
    assert single.draw == "mean" and not single.uncertain
    with pytest.raises(InputError) as err:
        MPPIController(model, ref, members="all")
    assert err.value.field == "members"
    # a model with a spread but no members (k-NN): the spread term, not draws
    from handplan.dynamics.training import train_model

    knn = train_model("knn", shoot_data, seed=0)
    assert MPPIController(knn, ref, horizon=6, goal=sc.goal, spread=1.0).uncertain
    with pytest.raises(InputError, match="member draws need an NN ensemble") as err:
        MPPIController(knn, ref, members="step")
    assert err.value.field == "members"


def test_an_mppi_spread_weight_picks_plans_the_members_agree_on(sim_plan, small_ensemble):
    from handplan.dynamics import load_model

    model = load_model(small_ensemble)
    sc, p = sim_plan
    _, first, row = scenario_start(sc)
    ref = Reference.from_plan(p)
    spread = {}
    for weight in (0.0, 1e4):
        ctrl = MPPIController(model, ref, horizon=8, goal=sc.goal, spread=weight)
        ctrl.reset(row, first)
        assert ctrl.uncertain == (weight > 0)
        ctrl.act(row, 0)
        _, var = ctrl.predictor.rollout_spread(row, ctrl.plan[None])
        spread[weight] = float(var.sum())
    assert spread[1e4] < 0.8 * spread[0.0]


def test_the_load_guard_stops_the_carrot_and_mppi_closing_an_actuator_at_its_limit(small_ensemble):
    """`controller.options.load`: once an actuator's observed load reaches that share of the hand's
    max_load (0.95 by default), neither the carrot nor MPPI closes it further (the learned models do
    not see the hand's overload stop coming); off (0), both take what the model says is best."""
    from handplan.control.base import LOAD_GUARD, LoadGuard
    from handplan.dynamics import load_model
    from handplan.sim.hand_params import load_hand

    model = load_model(small_ensemble)
    sc = scenario_from_dict(SMALL, "<small>")
    _, first, row = scenario_start(sc)
    limit = LOAD_GUARD * load_hand(sc.hand).max_load
    cols = model.layout.loads
    at_limit = row.copy()
    at_limit[cols.start + 1] = -(limit + 1.0)  # actuator 2 at its limit (the loads are signed)
    guard = LoadGuard(model.layout, load_hand(sc.hand).max_load)
    assert guard.over(row) is None and guard.over(at_limit).tolist() == [False, True]
    assert LoadGuard(model.layout, load_hand(sc.hand).max_load, 0.0).over(at_limit) is None
    assert LoadGuard.closes(DISCRETE_ACTIONS, np.array([False, True])).tolist() == (DISCRETE_ACTIONS[:, 1] > 0).tolist()
    reference = Reference(np.vstack([row[:2], row[:2] + [3.0, 0.0]]))
    pos = model.predict(np.repeat(at_limit[None], len(DISCRETE_ACTIONS), axis=0), DISCRETE_ACTIONS)[:, :2]
    closing = np.flatnonzero(DISCRETE_ACTIONS[:, 1] > 0)
    target = pos[closing[0]]  # the carrot exactly where an action closing actuator 2 takes the object
    picks = {}
    for share in (0.0, LOAD_GUARD):
        ctrl = make_controller("carrot", model, reference, sc, options={"load": share})
        ctrl.reset(row, first)
        picks[share] = (ctrl.choose(at_limit, target).action, ctrl.guarded)
    assert picks[0.0][1] == 0 and picks[0.0][0][1] > 0  # off: the closing action, as the model says
    assert picks[LOAD_GUARD][1] == 1 and picks[LOAD_GUARD][0][1] <= 0
    # MPPI along a reference the way that closing action goes: off, it closes actuator 2; guarded, never
    toward = Reference(np.vstack([at_limit[:2] + k * (target - at_limit[:2]) for k in range(0, 40)]))
    for actions in ("continuous", "discrete"):
        closes = {}
        for share in (0.0, LOAD_GUARD):
            mppi = make_controller("mppi", model, toward, sc, options={"actions": actions, "samples": 64,
                                                                       "load": share})
            mppi.reset(at_limit, first)
            closes[share] = [mppi.act(at_limit, step).action[1] > 0 for step in range(3)]
        assert any(closes[0.0]) and not any(closes[LOAD_GUARD]), (actions, closes)
    with pytest.raises(InputError, match="load"):
        make_controller("carrot", model, reference, sc, options={"load": 1.5})
    with pytest.raises(InputError, match="load"):
        make_controller("mppi", model, reference, sc, options={"load": -0.1})


def test_compare_robust_plans_in_belief_space_and_says_which_missed_their_bounds(tmp_path, small_ensemble, capsys):
    """`compare --robust` plans as `plan --robust` does; every run records whether its plan was robust
    and exact, and a plan that missed its bounds is named on stderr."""
    import yaml

    scenario_file = tmp_path / "small.yaml"
    scenario_file.write_text(yaml.safe_dump(SMALL))
    kinds = {}
    for robust in (False, True):
        out = tmp_path / ("robust" if robust else "mean")
        r = run_cli(capsys, "compare", scenario_file, "--model", small_ensemble, "--controllers", "carrot",
                    "--trials", 1, "--paths", 2, "--plan-time", 2, "--out", out, *(["--robust"] if robust else []))
        assert r.returncode == 0, r.stderr
        runs = json.load(open(out / "compare.json"))["runs"]
        assert len(runs) == 2
        kinds[robust] = runs
        missed = sum(not run["plan_exact"] for run in runs)
        said = "robust plans missed their bounds" in r.stderr
        assert said == (robust and missed > 0)
    assert not any(run["plan_robust"] for run in kinds[False])
    assert all(run["plan_robust"] for run in kinds[True])
