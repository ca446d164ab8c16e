"""The three-finger Model-O in the planar sim, and data that names its hand."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from handplan.cli import main as cli_main
from handplan.collection.sim import CollectionConfig, collect, lateral_actions, run_episode
from handplan.data.dataset import Dataset
from handplan.sim.hand_params import hand_from_dict, load_hand
from handplan.sim.planar_hand import PlanarHand
from handplan.errors import InputError
from handplan.layout import DISCRETE_ACTIONS, STATE_COLUMNS, discrete_actions, hand_layout

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def test_the_model_o_preset_is_three_fingers_two_opposing_the_thumb():
    hand = load_hand("model_o")
    assert hand.n_fingers == 3
    assert sorted(hand.finger_sides) == [-1.0, -1.0, 1.0]
    assert sorted(hand.actuator_fingers) == [0, 1, 2]
    thumb = hand.finger_sides.index(1.0)
    assert hand.actuator_fingers[0] == thumb  # actuator 1 pulls the thumb, as on the T42 the +x finger
    # the same tendon model on every finger: moment arms R, gain Q, springs K
    for f in hand.fingers:
        assert f.tendon_radii == (10.0, 5.0) and f.tendon_gain > 0 and min(f.stiffness) > 0


@pytest.mark.parametrize("data, field", [
    ({"fingers": [{}, {}, {}]}, "finger_sides"),
    ({"fingers": [{}, {}, {}], "finger_sides": [-1, -1, -1], "actuator_fingers": [0, 1, 2]}, "finger_sides"),
    ({"fingers": [{}, {}, {}], "finger_sides": [-1, 1, 0], "actuator_fingers": [0, 1, 2]}, "finger_sides"),
    ({"fingers": [{}, {}, {}], "finger_sides": [-1, 1, -1], "actuator_fingers": [0, 1, 1]}, "actuator_fingers"),
    ({"fingers": [{}, {}, {}], "finger_sides": [-1, 1, -1]}, "actuator_fingers"),
    ({"fingers": [{}]}, "fingers"),
])
def test_a_hand_of_d_fingers_names_each_fingers_side_and_actuator(data, field):
    with pytest.raises(InputError) as err:
        hand_from_dict(data, "my_hand.yaml")
    text = str(err.value)
    assert "my_hand.yaml" in text and field in text and "\n" not in text


def test_a_common_finger_serves_every_finger_of_a_hand_of_three():
    hand = hand_from_dict({"finger": {"pad_friction": 1.5}, "finger_sides": [-1, 1, 1],
                           "actuator_fingers": [2, 1, 0]})
    assert hand.n_fingers == 3 and all(f.pad_friction == 1.5 for f in hand.fingers)


def test_the_model_o_grasps_holds_and_observes_its_three_fingers():
    layout = hand_layout(3)
    for name in ("cyl35", "sqr30", "tri50", "cre55"):
        hand = PlanarHand(name, "model_o", seed=1)
        assert hand.layout == layout
        assert hand.grasp(), f"{name}: grasp failed ({hand.failure})"
        for step in range(100):
            assert hand.step((0.0, 0.0, 0.0)).ok, f"{name}: dropped after {step} still steps"
        row = hand.observe()
        assert row.shape == (layout.state_dim,) == (21,)
        assert hand.contacts().all()
        loads = row[layout.loads]
        assert loads[0] > 0 > max(loads[1:])  # the thumb's servo signed like the T42's +x one, the pair's mirrored
        np.testing.assert_array_equal(row[layout.actuator_angles], hand.phi)
        assert np.all(np.abs(row[layout.markers]) < 0.3)  # markers in metres


def test_model_o_lateral_pushes_move_the_object_both_ways_and_one_finger_of_the_pair_may_let_go():
    hand = PlanarHand("cyl35", "model_o", seed=0)
    assert hand.grasp()
    start = hand.get_state()
    x0 = hand.observe()[0]
    moved = []
    for push in lateral_actions(hand.params):  # towards +x: the thumb opens, the pair closes
        hand.set_state(start)
        for _ in range(100):
            assert hand.step(push).ok
        moved.append(hand.observe()[0] - x0)
    assert moved[0] > 5.0 and moved[1] < -5.0
    # one finger of the pair opening: the object stays held by the other one and the thumb
    pair = [k for k, f in enumerate(hand.params.actuator_fingers) if hand.params.finger_sides[f] < 0]
    hand.set_state(start)
    opening = np.zeros(3)
    opening[pair[0]] = -1.0
    for _ in range(200):
        assert hand.step(opening).ok
    touching = hand.contacts()
    assert not touching[hand.params.actuator_fingers[pair[0]]] and touching.sum() == 2
    # every actuator opening: dropped
    hand.set_state(start)
    for _ in range(400):
        if not hand.step((-1.0, -1.0, -1.0)).ok:
            break
    assert hand.failure == "dropped"


def test_model_o_state_restore_is_exact_and_a_row_is_rebuilt():
    hand = PlanarHand("sqr30", "model_o", seed=2)
    assert hand.grasp()
    for _ in range(20):
        hand.step((0.5, 1.0, -1.0))
    snapshot = hand.get_state()
    assert snapshot.shape == (hand.state_size,)
    runs = []
    for _ in range(2):
        hand.set_state(snapshot)
        runs.append(np.array([(hand.step((-1.0, 1.0, 1.0)), hand.observe())[1] for _ in range(15)]))
    np.testing.assert_array_equal(runs[0], runs[1])
    for _ in range(10):  # at rest
        hand.step((0.0, 0.0, 0.0))
    row = hand.observe()
    rebuilt = PlanarHand("sqr30", "model_o", seed=9).set_from_observation(row)
    assert np.hypot(*(rebuilt[:2] - row[:2])) < 0.5
    layout = hand.layout
    np.testing.assert_allclose(rebuilt[layout.loads], row[layout.loads], atol=1.0)


def test_discrete_actions_of_d_fingers_are_every_actuator_in_minus_one_zero_one_but_all_zero():
    np.testing.assert_array_equal(discrete_actions(2), DISCRETE_ACTIONS)  # the T42 keeps the RUM's eight
    three = discrete_actions(3)
    assert three.shape == (26, 3)
    assert len({tuple(a) for a in three}) == 26 and np.abs(three).sum(axis=1).min() > 0
    assert set(np.unique(three)) == {-1.0, 0.0, 1.0}
    assert hand_layout(2).columns == STATE_COLUMNS


@pytest.mark.parametrize("strategy, actions", [("naive", "discrete"), ("shoot", "discrete"),
                                               ("naive", "continuous"), ("shoot", "continuous")])
def test_model_o_collection_acts_in_r3(strategy, actions):
    config = CollectionConfig(object="cyl35", hand="model_o", strategy=strategy, actions=actions, seed=4,
                              max_episode_steps=300, shoot_probability=1.0 if strategy == "shoot" else 0.5,
                              shoot_steps=(100, 100))
    episode = run_episode(config, 0)
    assert episode.actions.shape[1] == 3 and episode.states.shape[1] == 21
    if actions == "discrete":
        allowed = {tuple(a) for a in discrete_actions(3)}
        assert {tuple(a) for a in episode.actions} <= allowed
    else:
        explored = episode.actions[100:] if strategy == "shoot" else episode.actions
        assert np.abs(explored).max() <= 1.5 and len(np.unique(explored[:, 2])) > 1
    if strategy == "shoot":  # the episode opens with a push to one side, held
        assert tuple(episode.actions[0]) in {tuple(a) for a in lateral_actions(load_hand("model_o"))}
        assert (episode.actions[:100] == episode.actions[0]).all()
    # the actuator angle columns are where the actions moved the actuators
    layout = hand_layout(3)
    step = load_hand("model_o").unit_angle * episode.actions[:-1]
    angles = layout.actuator_angles
    np.testing.assert_allclose(episode.next_states[:-1, angles] - episode.states[:-1, angles], step, atol=1e-12)


def test_model_o_data_names_its_hand_and_mixing_hands_is_refused(tmp_path, capsys):
    model_o = collect(CollectionConfig(object="cyl35", hand="model_o", transitions=400, seed=1),
                      tmp_path / "model_o.npz")
    blue = collect(CollectionConfig(object="cyl35", hand="blue", transitions=200, seed=1), tmp_path / "blue.npz")
    loaded = Dataset.load(tmp_path / "model_o.npz")
    assert loaded.layout == hand_layout(3) and loaded.metadata["hand"]["name"] == "model_o"
    assert loaded.metadata["layout"] == hand_layout(3).to_dict()
    np.testing.assert_array_equal(loaded.states, model_o.states)
    assert loaded.actions.shape == (400, 3) and blue.actions.shape == (200, 2) and blue.states.shape == (200, 13)

    assert cli_main(["data", "info", str(tmp_path / "model_o.npz"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["hand"] == "model_o" and summary["fingers"] == 3 and summary["load3_max"] <= 0
    assert cli_main(["data", "info", str(tmp_path / "model_o.npz")]) == 0
    assert "model_o (3 fingers)" in capsys.readouterr().out

    with pytest.raises(InputError) as err:
        Dataset.concatenate([blue, model_o])
    assert "model_o (3 fingers)" in str(err.value) and "blue (2 fingers)" in str(err.value)
    code = cli_main(["train", "nn", "--data", str(tmp_path / "blue.npz"), str(tmp_path / "model_o.npz"),
                     "--out", str(tmp_path / "m.npz")])
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code != 0 and len(lines) == 1 and "model_o.npz" in lines[0] and "one hand's data" in lines[0]
    assert not (tmp_path / "m.npz").exists()


def test_a_dataset_whose_rows_do_not_fit_its_named_hand_is_refused(tmp_path):
    data = collect(CollectionConfig(object="cyl35", hand="blue", transitions=50, seed=1), tmp_path / "blue.npz")
    meta = dict(data.metadata, layout=hand_layout(3).to_dict())
    with pytest.raises(InputError, match=r"expected shape \(N, 21\) \(a hand of 3 fingers\)"):
        Dataset(data.states, data.actions, data.next_states, data.failed, data.episode, meta)
    meta["layout"] = {"fingers": 3, "columns": list(STATE_COLUMNS)}
    with pytest.raises(InputError, match="metadata.layout.columns"):
        Dataset(data.states, data.actions, data.next_states, data.failed, data.episode, meta)


@pytest.fixture(scope="module")
def model_o_data(tmp_path_factory):
    """A short Model-O collection and two validation paths of the same hand, a T42 collection beside."""
    root = tmp_path_factory.mktemp("model_o_data")
    collect(CollectionConfig(object="cyl35", hand="model_o", transitions=1500, seed=2), root / "train.npz")
    assert cli_main(["collect", "--object", "cyl35", "--hand", "model_o", "--validation-paths", "2",
                     "--out", str(root / "val.npz")]) == 0
    collect(CollectionConfig(object="cyl35", hand="blue", transitions=300, seed=2), root / "t42.npz")
    return root


@pytest.mark.parametrize("kind, extra", [("nn", ["--epochs", "3", "--ensemble", "2", "--hidden", "32,32"]),
                                         ("knn", []), ("local-gp", ["--k2", "30"])])
def test_model_o_models_train_save_load_and_evaluate_on_its_own_paths(model_o_data, tmp_path, capsys, kind, extra):
    from handplan.dynamics import load_model

    out = tmp_path / f"{kind}.npz"
    assert cli_main(["train", kind, "--data", str(model_o_data / "train.npz"), "--out", str(out), "--json",
                     *extra]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["features"] == ["x", "y", "load1", "load2", "load3"]
    model = load_model(out)
    assert model.layout == hand_layout(3)
    data = Dataset.load(model_o_data / "train.npz")
    nxt = model.predict(data.states[:4], data.actions[:4])
    assert nxt.shape == (4, 21) and np.isfinite(nxt[:, [0, 1, 15, 16, 17]]).all()
    assert np.isnan(nxt[:, 2]).all()  # the angle of a round object is not modelled
    path = model.rollout(data.states[0], data.actions[:25])
    assert path.shape == (26, 21) and np.abs(path[-1, :2] - data.states[0, :2]).max() < 30
    with pytest.raises(InputError, match=r"expected shape \(4, 3\)"):
        model.predict(data.states[:4], data.actions[:4, :2])

    assert cli_main(["evaluate", "--model", str(out), "--paths", str(model_o_data / "val.npz"),
                     "--horizons", "10,50", "--starts", "20", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    by_h = report["files"][str(model_o_data / "val.npz")]["by_horizon"]
    assert by_h["10"]["samples"] > 0 and 0 < by_h["10"]["median"] < by_h["50"]["median"] + 1e-9 < 20


def test_model_o_models_refuse_another_hands_paths_features_and_options(model_o_data, tmp_path, capsys):
    out = tmp_path / "knn.npz"
    assert cli_main(["train", "knn", "--data", str(model_o_data / "train.npz"), "--out", str(out)]) == 0
    capsys.readouterr()
    cases = [
        (["evaluate", "--model", str(out), "--paths", str(model_o_data / "t42.npz"), "--horizons", "10"],
         "paths of a hand of 2 fingers"),
        (["train", "nn", "--data", str(model_o_data / "train.npz"), "--features", "x,y,load4",
          "--out", str(tmp_path / "x.npz")], "up to load3"),
        (["train", "nn", "--data", str(model_o_data / "train.npz"), "--mirror", "--out", str(tmp_path / "x.npz")],
         "no mirror image"),
        (["train", "nn", "--data", str(model_o_data / "train.npz"), "--prior", "sim",
          "--out", str(tmp_path / "x.npz")], "--prior works with the two-finger T42"),
        (["calibrate", "--paths", str(model_o_data / "val.npz"), "--out", str(tmp_path / "x.yaml")],
         "calibration works with the two-finger T42 so far"),
        # the real hand takes the Model-O's three servos (tests/test_model_o_real.py); what stays with the T42:
        (["track", str(SCENARIOS / "model_o_cyl35_pocket.yaml"), "--real", "--port", "/dev/null", "--camera",
          "synthetic", "--model", "sim", "--adapt"], "online adaptation corrects the two-finger T42 so far"),
        (["collect", "--real", "--hand", "model_o", "--port", "/dev/null", "--camera", "synthetic", "--object",
          "cyl35", "--validation-paths", "2", "--out", str(tmp_path / "x.pkl")],
         "a .pkl is the T42's RUM validation format"),
    ]
    for argv, expected in cases:
        assert cli_main(argv) == 2, argv
        lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(lines) == 1 and expected in lines[0], lines
    assert not any((tmp_path / name).exists() for name in ("x.npz", "x.yaml", "x.pkl"))


def test_model_o_leave_one_path_out_trains_on_its_own_hands_paths(model_o_data, capsys):
    assert cli_main(["evaluate", "--cv", "leave-one-path-out", "--kind", "knn", "--paths",
                     str(model_o_data / "val.npz"), "--horizons", "10", "--starts", "10", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    per_path = report["files"][str(model_o_data / "val.npz")]["per_path"]
    assert len(per_path) == 2


MODEL_O_SCENARIOS = ("model_o_cyl35_pocket", "model_o_cyl35_slot_right", "model_o_sqr30_tilt",
                     "model_o_cyl35_post_left")


def test_the_shipped_model_o_scenarios_load_as_three_finger_problems():
    from handplan.scenario import load_scenario

    for name in MODEL_O_SCENARIOS:
        sc = load_scenario(SCENARIOS / f"{name}.yaml")
        assert load_hand(sc.hand).n_fingers == 3 and sc.name == name
    tilt = load_scenario(SCENARIOS / "model_o_sqr30_tilt.yaml")
    post = load_scenario(SCENARIOS / "model_o_cyl35_post_left.yaml")
    assert tilt.goal.angle is not None and post.obstacles


@pytest.fixture(scope="module")
def pocket_plan(tmp_path_factory) -> tuple[Path, dict]:
    """One sim plan of the Model-O pocket scenario for the module's tracking tests: (plan file, summary).
    The budget is generous for a loaded machine: the planner stops at its first exact solution."""
    plan_file = tmp_path_factory.mktemp("pocket") / "plan.json"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli_main(["plan", str(SCENARIOS / "model_o_cyl35_pocket.yaml"), "--time", "60", "--out",
                         str(plan_file), "--json"])
    assert code == 0
    return plan_file, json.loads(out.getvalue())


def test_a_model_o_scenario_plans_with_three_actuators_and_carrot_and_mppi_track_it(tmp_path, capsys, pocket_plan):
    scenario = str(SCENARIOS / "model_o_cyl35_pocket.yaml")
    plan_file, summary = pocket_plan
    assert summary["exact"] is True
    saved = json.loads(plan_file.read_text())
    assert saved["fingers"] == 3 and len(saved["states"][0]) == 21
    actions = np.array(saved["actions"])
    assert actions.shape[1] == 3 and {tuple(a) for a in actions} <= {tuple(a) for a in discrete_actions(3)}
    for controller, extra in (("carrot", []), ("mppi", ["--option", "samples=6"])):
        run = tmp_path / f"{controller}.json"
        assert cli_main(["track", scenario, "--plan", str(plan_file), "--controller", controller, "--json",
                         "--out", str(run), *extra]) == 0
        figures = json.loads(capsys.readouterr().out)
        assert figures["success"] is True and figures["goal_error_mm"] <= 2.0, (controller, figures)
        recorded = json.loads(run.read_text())
        assert np.array(recorded["actions"]).shape[1] == 3 and len(recorded["rows"][0]) == 21


def test_a_model_o_plan_on_a_learned_model_and_another_hands_model_refused(model_o_data, tmp_path, capsys):
    scenario = str(SCENARIOS / "model_o_cyl35_pocket.yaml")
    model = tmp_path / "knn.npz"
    assert cli_main(["train", "knn", "--data", str(model_o_data / "train.npz"), "--out", str(model)]) == 0
    t42 = tmp_path / "t42.npz"
    assert cli_main(["train", "knn", "--data", str(model_o_data / "t42.npz"), "--out", str(t42)]) == 0
    capsys.readouterr()
    assert cli_main(["plan", scenario, "--model", str(model), "--time", "3", "--out", str(tmp_path / "p.json"),
                     "--approximate", "--json"]) in (0, 1)
    capsys.readouterr()
    saved = json.loads((tmp_path / "p.json").read_text())
    assert np.array(saved["actions"]).shape[1] == 3
    assert cli_main(["plan", scenario, "--model", str(t42), "--time", "3", "--out", str(tmp_path / "q.json")]) == 2
    errors = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(errors) == 1 and "a hand of 2 fingers" in errors[0] and "model_o has 3" in errors[0], errors


def _model_o_failure_data(path):
    """A Model-O dataset with failing episodes: wandering episodes, and episodes that push the object
    to one side and then open every finger (the Model-O rarely drops under random exploration)."""
    from handplan.collection.sim import _sim_episode
    from handplan.hardware.sim_hand import SimHand

    config = CollectionConfig(object="cyl35", hand="model_o", seed=7, max_episode_steps=250)
    episodes = [run_episode(config, i) for i in range(6)]
    rng = np.random.default_rng(0)
    for i in range(6):
        hand = SimHand("cyl35", "model_o", seed=100 + i)
        assert hand.grasp()
        side = np.array([1.0, -1.0, -1.0]) if i % 2 else np.array([-1.0, 1.0, 1.0])
        push = int(rng.integers(40, 120))
        episodes.append(_sim_episode(hand, lambda s, t, side=side, push=push: side if t < push else -np.ones(3),
                                     400, 6 + i))
    data = Dataset.from_episodes(episodes, config.metadata(load_hand("model_o").to_dict()))
    data.save(path)
    return data


def test_model_o_failure_classifiers_and_the_gate_take_three_actions(tmp_path, capsys, pocket_plan):
    from handplan.failure.classifier import FailureClassifier

    data = _model_o_failure_data(tmp_path / "fail.npz")
    assert data.failed.any() and data.actions.shape[1] == 3
    out = tmp_path / "gate.npz"
    assert cli_main(["classify", "--data", str(tmp_path / "fail.npz"), "--classifiers", "knn,decision-tree",
                     "--out", str(out), "--json"]) == 0
    capsys.readouterr()
    gate = FailureClassifier.load(out)
    assert gate.inputs == ["x", "y", "load1", "load2", "load3", "a1", "a2", "a3"]
    p = gate.p_fail(data.states[:5], data.actions[:5])
    assert p.shape == (5,) and ((0 <= p) & (p <= 1)).all()
    # opening every finger is riskier than closing them, from the same held states
    held = data.states[data.episode == data.episode[0]][:50]
    assert gate.p_fail(held, -np.ones(3)).mean() >= gate.p_fail(held, np.ones(3)).mean()
    with pytest.raises(InputError, match=r"expected shape \(B, 3\)"):
        gate.p_fail(data.states[:2], data.actions[:2, :2])
    # the gate on a Model-O run: every applied action's P(fail) recorded
    scenario = str(SCENARIOS / "model_o_cyl35_pocket.yaml")
    assert cli_main(["track", scenario, "--plan", str(pocket_plan[0]), "--gate", str(out), "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["p_fail_max"] is not None and 0 <= figures["p_fail_max"] <= 1 and figures["success"], figures


def test_the_gymnasium_envs_take_a_model_o_scenario_with_actions_in_r3(model_o_data, tmp_path):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import handplan.envs  # noqa: F401  (registers the environments)

    env = gym.make("handplan/PlanarT42-v0", scenario="model_o_cyl35_pocket")
    assert env.action_space == gym.spaces.Discrete(26) and env.observation_space.shape == (21,)
    check_env(env.unwrapped)
    runs = []
    for _ in range(2):  # seeded: the same episode twice
        obs, _ = env.reset(seed=3)
        seen = [obs]
        for k in (0, 5, 25):
            obs, *_ = env.step(k)
            seen.append(obs)
        runs.append(np.array(seen))
    np.testing.assert_array_equal(runs[0], runs[1])
    cont = gym.make("handplan/PlanarT42-v0", scenario="model_o_cyl35_pocket", actions="continuous",
                    observation="x,y,load3,act3", render_mode="rgb_array")
    assert cont.action_space.shape == (3,)
    obs, _ = cont.reset(seed=0)
    before = obs.copy()
    for _ in range(10):
        obs, *_ = cont.step(np.array([0.0, 0.0, 1.5], dtype=np.float32))  # the third actuator alone
    assert obs[3] > before[3] and cont.render().ndim == 3
    with pytest.raises(gym.error.InvalidAction, match=r"\(g1 \.\. g3\)"):
        cont.step(np.zeros(2, dtype=np.float32))
    model = tmp_path / "knn.npz"
    assert cli_main(["train", "knn", "--data", str(model_o_data / "train.npz"), "--out", str(model)]) == 0
    learned = gym.make("handplan/ModelT42-v0", scenario="model_o_cyl35_pocket", model=str(model))
    obs, _ = learned.reset(seed=0)
    obs, reward, *_ = learned.step(0)
    assert obs.shape == (5,) and np.isfinite(obs).all() and np.isfinite(reward)


def _strips_per_row(rrd, entity: str) -> set[int]:
    """How many line strips (or points) each logged row of `entity` holds in a recording."""
    from rerun.chunk import RrdReader

    reader = RrdReader(Path(rrd))
    counts = set()
    for chunk in reader.stream(store=reader.recordings()[0]):
        if chunk.entity_path.lstrip("/") != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        column = next(n for n in batch.schema.names if n.endswith((":strips", ":positions")))
        counts |= {len(v) for v in batch.column(column).to_pylist() if v is not None}
    return counts


def test_rerun_recordings_of_the_model_o_draw_its_three_fingers_and_log_its_third_actuator(tmp_path, capsys,
                                                                                          pocket_plan):
    from handplan.viz import entities as E
    from handplan.viz.reading import read_summary

    rrd = tmp_path / "collect.rrd"
    assert cli_main(["collect", "--object", "cyl35", "--hand", "model_o", "--transitions", "200",
                     "--max-episode-steps", "100", "--out", str(tmp_path / "c.npz"), "--rerun", str(rrd)]) == 0
    data = Dataset.load(tmp_path / "c.npz")
    s = read_summary(rrd)
    rows = len(data) + data.n_episodes
    for entity in (E.FINGERS, E.MARKERS, E.load_series(2), *E.LOAD):
        assert s.steps(entity) == rows, entity
    assert s.steps(E.command_series(2)) == len(data)
    assert _strips_per_row(rrd, E.FINGERS) == {3} and _strips_per_row(rrd, E.MARKERS) == {6}

    plan_file = pocket_plan[0]
    scenario = str(SCENARIOS / "model_o_cyl35_pocket.yaml")
    run = tmp_path / "track.rrd"
    assert cli_main(["track", scenario, "--plan", str(plan_file), "--rerun", str(run), "--json"]) == 0
    steps = json.loads(capsys.readouterr().out.splitlines()[-1])["steps"]
    t = read_summary(run)
    assert t.steps(E.load_series(2)) >= steps and t.steps(E.command_series(2)) == steps
    assert _strips_per_row(run, E.FINGERS) == {3}


@pytest.mark.parametrize("planner, controls", [("kpiece", "discrete"), ("est", "discrete"), ("sst", "discrete"),
                                               ("rrt", "continuous")])
def test_every_planner_and_continuous_controls_plan_a_model_o_scenario(tmp_path, capsys, planner, controls):
    out = tmp_path / "plan.json"
    assert cli_main(["plan", str(SCENARIOS / "model_o_cyl35_pocket.yaml"), "--planner", planner, "--controls",
                     controls, "--time", "60", "--out", str(out), "--json"]) == 0  # stops at the first exact plan
    assert json.loads(capsys.readouterr().out)["exact"] is True
    actions = np.array(json.loads(out.read_text())["actions"])
    assert actions.shape[1] == 3 and np.abs(actions).max() <= 1.5
    if controls == "continuous":  # not only the discrete set's values
        assert not {tuple(a) for a in actions} <= {tuple(a) for a in discrete_actions(3)}


def test_compare_runs_a_model_o_scenario_and_transfer_refuses_it_in_one_line(model_o_data, tmp_path, capsys):
    out = tmp_path / "compare"
    assert cli_main(["compare", str(SCENARIOS / "model_o_cyl35_pocket.yaml"), "--controllers", "carrot",
                     "--trials", "1", "--paths", "1", "--out", str(out), "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    text = json.dumps(table)
    assert "model_o_cyl35_pocket" in text and (out / "compare.md").is_file()
    model = tmp_path / "knn.npz"
    assert cli_main(["train", "knn", "--data", str(model_o_data / "train.npz"), "--out", str(model)]) == 0
    capsys.readouterr()
    assert cli_main(["transfer", "--base", str(model), "--data", str(model_o_data / "train.npz"),
                     "--out", str(tmp_path / "t.npz")]) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "transfer works with the two-finger T42 so far" in lines[0]


def test_the_casadi_mpc_steers_the_model_o_with_three_actions_from_a_model_o_net(model_o_data, tmp_path, capsys,
                                                                                   pocket_plan):
    net = tmp_path / "nn.npz"
    assert cli_main(["train", "nn", "--data", str(model_o_data / "train.npz"), "--epochs", "20", "--hidden", "32,32",
                     "--out", str(net)]) == 0
    scenario = str(SCENARIOS / "model_o_cyl35_pocket.yaml")
    capsys.readouterr()
    run = tmp_path / "run.json"
    code = cli_main(["track", scenario, "--plan", str(pocket_plan[0]), "--controller", "mpc", "--model",
                     str(net), "--max-steps", "20", "--out", str(run), "--json"])
    assert code in (0, 1)
    figures = json.loads(capsys.readouterr().out.splitlines()[-1])
    actions = np.array(json.loads(run.read_text())["actions"])
    assert actions.shape == (figures["steps"], 3) and figures["steps"] > 0
    assert figures["fallbacks"] < figures["steps"]  # the QP solved: not every step fell back to the carrot
    assert len({tuple(np.round(a, 6)) for a in actions}) > 1 and np.abs(actions).max() <= 1.5
