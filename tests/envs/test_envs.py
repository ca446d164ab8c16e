"""Gymnasium environments: the checker, seeded determinism, goal/failure/step-limit endings, rewards,
observations, the model-backed environment, bad options, and a short PPO run against random."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import handplan.envs  # noqa: F401  (registers the environments)
from handplan.envs import EnvOptionError
from handplan.envs.task import FAILURE_PENALTY, GOAL_BONUS, PROGRESS_PER_MM
from handplan.errors import HandplanError
from handplan.layout import DISCRETE_ACTIONS

PLANAR = "handplan/PlanarT42-v0"
MODEL = "handplan/ModelT42-v0"
CLOSE, OPEN = 0, 1  # (1, 1) and (-1, -1) in the discrete action set


def checked(env_id, **options):
    """The environment through Gymnasium's checker; only its advice on Box ranges is tolerated
    (continuous actions are in the RUM units, [-1.5, 1.5])."""
    env = gym.make(env_id, **options)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    other = [str(w.message) for w in caught if "symmetric and normalized" not in str(w.message)]
    assert not other, other
    return env


def run(env, actions, seed=0):
    """Observations, rewards and the last step of an episode under a fixed action sequence."""
    obs, info = env.reset(seed=seed)
    observations, rewards = [obs], []
    for a in actions:
        obs, r, terminated, truncated, info = env.step(a)
        observations.append(obs)
        rewards.append(r)
        if terminated or truncated:
            break
    return np.array(observations), np.array(rewards), terminated, truncated, info


def test_planar_env_passes_the_checker_discrete_and_continuous():
    env = checked(PLANAR, scenario="cyl35_pocket")
    assert env.action_space == gym.spaces.Discrete(8) and env.observation_space.shape == (13,)
    env = checked(PLANAR, object="sqr30", hand="red", actions="continuous",
                  observation=["x", "y", "load1", "load2"], goal_in_observation=True)
    assert env.action_space.shape == (2,) and env.action_space.high[0] == pytest.approx(1.5)
    assert env.observation_space.shape == (6,)
    obs, _ = env.reset(seed=3)
    row = env.unwrapped.state
    np.testing.assert_allclose(obs, np.r_[row[[0, 1, 11, 12]], env.unwrapped.goal], rtol=1e-6)


def test_reset_seed_is_deterministic_and_seeds_differ():
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 8, size=40)
    a = run(gym.make(PLANAR, scenario="cyl35_slot_left"), actions, seed=11)
    b = run(gym.make(PLANAR, scenario="cyl35_slot_left"), actions, seed=11)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    c = run(gym.make(PLANAR, scenario="cyl35_slot_left"), actions, seed=12)
    assert not np.array_equal(a[0][0], c[0][0])  # another grasp jitter
    fixed = gym.make(PLANAR, scenario="cyl35_slot_left", random_start=False)
    np.testing.assert_array_equal(fixed.reset(seed=1)[0], fixed.reset(seed=2)[0])


def test_goal_ends_the_episode_with_the_bonus():
    env = gym.make(PLANAR, scenario="cyl35_pocket")
    obs, rewards, terminated, truncated, info = run(env, [CLOSE] * 300, seed=1)
    assert terminated and not truncated and info["reason"] == "goal" and info["is_success"]
    assert info["distance_mm"] <= 2.0
    assert rewards[-1] > GOAL_BONUS - 1
    # the dense reward is the progress made, plus the bonus
    d0 = np.hypot(obs[0, 0] - 30.5, obs[0, 1] - 97.0)
    assert rewards.sum() == pytest.approx(GOAL_BONUS + PROGRESS_PER_MM * (d0 - info["distance_mm"]), abs=1e-3)


def test_failures_end_the_episode_with_the_penalty():
    env = gym.make(PLANAR, scenario="cyl35_pocket")
    _, rewards, terminated, _, info = run(env, [OPEN] * 300)
    assert terminated and info["reason"] in ("workspace", "dropped") and not info["is_success"]
    assert rewards[-1] < -FAILURE_PENALTY + 3
    _, _, terminated, _, info = run(env, [3] * 300)  # (1, -1): sideways into the pocket's wall
    assert terminated and info["reason"] == "collision"
    with pytest.raises(gym.error.ResetNeeded):
        env.step(0)


def test_step_limit_truncates_and_sparse_reward():
    env = gym.make(PLANAR, scenario="cyl35_pocket", reward="sparse", max_episode_steps=5)
    _, rewards, terminated, truncated, info = run(env, [CLOSE] * 10)
    assert truncated and not terminated and len(rewards) == 5 and info["steps"] == 5
    assert np.all(rewards == 0.0)
    env = gym.make(PLANAR, scenario="cyl35_pocket", reward="sparse")
    _, rewards, terminated, _, info = run(env, [CLOSE] * 300, seed=1)
    assert info["reason"] == "goal" and rewards[-1] == 1.0 and rewards[:-1].sum() == 0.0


def test_free_space_task_and_continuous_actions_match_the_discrete_ones():
    env = gym.make(PLANAR)  # no scenario: a goal 15 mm to the right of the grasp
    obs, _ = env.reset(seed=0)
    gx, gy = env.unwrapped.goal
    assert gx - obs[0] == pytest.approx(15.0, abs=2.0)
    _, _, terminated, _, info = run(env, [2] * 300)  # (-1, 1) moves the object toward +x
    assert terminated and info["reason"] == "goal"
    cont = gym.make(PLANAR, actions="continuous")
    a = run(env, [2] * 30, seed=4)[0]
    b = run(cont, [DISCRETE_ACTIONS[2]] * 30, seed=4)[0]
    np.testing.assert_array_equal(a, b)


def test_model_env_starts_like_the_sim_and_steps_the_model(small_nn):
    from handplan.dynamics import load_model

    env = checked(MODEL, model=str(small_nn), scenario="cyl35_pocket")
    model = load_model(small_nn)
    assert env.observation_space.shape == (len(model.features),)
    obs, _ = env.reset(seed=5)
    sim_obs, _ = gym.make(PLANAR, scenario="cyl35_pocket", observation=model.features).reset(seed=5)
    np.testing.assert_array_equal(obs, sim_obs)
    row = env.unwrapped.state
    obs, reward, terminated, truncated, info = env.step(CLOSE)
    expected = model.predict(row[None], DISCRETE_ACTIONS[CLOSE][None], row[None])[0]
    idx = [0, 1, 11, 12] if model.features == ["x", "y", "load1", "load2"] else None
    if idx is not None:
        np.testing.assert_allclose(obs, expected[idx].astype(np.float32), rtol=1e-5)
    assert reward == pytest.approx(PROGRESS_PER_MM * (np.hypot(row[0] - 30.5, row[1] - 97.0) - info["distance_mm"]),
                                   abs=1e-6)
    # the same learned model object works too
    again = gym.make(MODEL, model=model, scenario="cyl35_pocket")
    np.testing.assert_array_equal(run(again, [CLOSE] * 20, seed=5)[0], run(env, [CLOSE] * 20, seed=5)[0])


def test_rgb_array_frames_show_the_object_where_it_is(small_nn):
    from handplan.envs.render import GOAL, OBJECT

    env = gym.make(PLANAR, scenario="cyl35_slot_left", render_mode="rgb_array")
    env.reset(seed=1)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    renderer = env.unwrapped._renderer

    def object_centre(img):
        ys, xs = np.nonzero(np.all(img == OBJECT, axis=2))
        return renderer.X[0, int(xs.mean())], renderer.Y[int(ys.mean()), 0]

    row = env.unwrapped.state
    assert np.hypot(*(np.subtract(object_centre(frame), row[:2]))) < 2 * renderer.mm_per_px
    assert np.any(np.all(frame == GOAL, axis=2)) and len(np.unique(frame.reshape(-1, 3), axis=0)) >= 5
    for _ in range(60):
        env.step(2)  # (-1, 1): the object moves +x
    moved = env.render()
    assert object_centre(moved)[0] > object_centre(frame)[0] + 3.0
    # the model-backed environment has no markers: the object and the goal, no fingers
    frames = gym.make(MODEL, model=str(small_nn), scenario="cyl35_pocket", render_mode="rgb_array")
    frames.reset(seed=0)
    assert np.any(np.all(frames.render() == OBJECT, axis=2))
    plain = gym.make(PLANAR, scenario="cyl35_pocket")
    plain.reset(seed=0)
    assert plain.render() is None


@pytest.mark.filterwarnings("ignore:.*render_mode")  # gym.make's own warning before the environment's error
@pytest.mark.parametrize("env_id, options, needle", [
    (PLANAR, {"colour": "red"}, "colour: unknown option"),
    (PLANAR, {"object": "cyl99"}, "object: unknown object 'cyl99'"),
    (PLANAR, {"hand": "green"}, "hand: unknown hand 'green'"),
    (PLANAR, {"actions": "joystick"}, "actions: expected one of discrete, continuous"),
    (PLANAR, {"observation": ["x", "speed"]}, "observation: unknown column 'speed'"),
    (PLANAR, {"reward": "shaped"}, "reward: expected one of dense, sparse"),
    (PLANAR, {"scenario": "no_such_scenario"}, "scenario file not found"),
    (PLANAR, {"goal": (500.0, 90.0)}, "goal: [500.0, 90.0] lies outside the workspace"),
    (PLANAR, {"goal_tolerance": -1}, "goal_tolerance: expected a positive number"),
    (PLANAR, {"render_mode": "ansi"}, "render_mode"),
    (MODEL, {}, "model: required"),
    (MODEL, {"model": "missing.npz"}, "model file not found"),
])
def test_bad_options_raise_one_line_errors(env_id, options, needle):
    with pytest.raises(EnvOptionError) as info:
        gym.make(env_id, **options)
    message = str(info.value)
    assert needle in message and env_id in message and len(message.splitlines()) == 1
    assert isinstance(info.value, HandplanError) and isinstance(info.value, gym.error.Error)


def test_model_env_cannot_observe_what_the_model_does_not_predict(small_nn):
    with pytest.raises(EnvOptionError, match="not predicted by the model"):
        gym.make(MODEL, model=str(small_nn), observation="rum")


def test_unknown_environment_id_is_gymnasiums_clear_error():
    with pytest.raises(gym.error.NameNotFound, match="PlanarT42"):
        gym.make("handplan/PlanarT43-v0")
    with pytest.raises(gym.error.Error):
        gym.make("handplan/PlanarT42-v9")


@pytest.mark.slow
def test_ppo_improves_the_return_over_random():
    """A short PPO run (5,120 steps, about 10 s) reaches the pocket's goal; random actions hardly move the object."""
    sb3 = pytest.importorskip("stable_baselines3", reason="stable-baselines3 is not installed (pip install "
                                                          "'handplan[rl]')")
    import torch
    from stable_baselines3.common.logger import Logger

    torch.set_num_threads(1)

    def make():
        return gym.make(PLANAR, scenario="cyl35_pocket", observation=["x", "y", "load1", "load2"],
                        max_episode_steps=200)

    def mean_return(policy, episodes=6):
        env, total = make(), 0.0
        for k in range(episodes):
            obs, _ = env.reset(seed=1000 + k)
            done = False
            while not done:
                obs, r, terminated, truncated, _ = env.step(policy(obs))
                total += r
                done = terminated or truncated
        return total / episodes

    agent = sb3.PPO("MlpPolicy", make(), seed=0, n_steps=512, batch_size=128, device="cpu", verbose=0,
                    policy_kwargs={"net_arch": [64, 64]})
    # SB3's default logger makes a /tmp/SB3-<time> folder per run: log nowhere instead
    agent.set_logger(Logger(folder=None, output_formats=[]))
    agent.learn(5_120)
    rng = np.random.default_rng(0)
    random_return = mean_return(lambda obs: int(rng.integers(8)))
    ppo_return = mean_return(lambda obs: int(agent.predict(obs, deterministic=True)[0]))
    assert ppo_return > random_return + 5.0, (ppo_return, random_return)
