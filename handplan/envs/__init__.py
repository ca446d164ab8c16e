"""Gymnasium environments of within-hand manipulation; `import handplan.envs` registers them.

    import gymnasium as gym
    import handplan.envs

    env = gym.make("handplan/PlanarT42-v0", scenario="cyl35_pocket")       # the pymunk hand
    env = gym.make("handplan/PlanarT42-v0", object="sqr30", hand="red", actions="continuous")
    env = gym.make("handplan/ModelT42-v0", model="models/cyl35_nn.npz", scenario="cyl35_slot_left")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

(`gym.make("handplan.envs:handplan/PlanarT42-v0")` imports this module itself.)

Environments:

- `handplan/PlanarT42-v0` steps the simulated hand (`handplan.envs.planar`);
- `handplan/ModelT42-v0` steps a learned transition model from the same
  starts (`handplan.envs.model_env`), for model-based RL.

Options (keyword arguments of `gym.make`; an unknown or bad one raises
`EnvOptionError` naming it):

| option | default | meaning |
|---|---|---|
| `scenario` | none | a shipped scenario name, a YAML file or a `Scenario` (start, goal, obstacles) |
| `object`, `hand` | the scenario's, else cyl35, blue | object name or YAML profile; hand preset or YAML file |
| `goal` | the scenario's, else 15 mm right of the grasp | (x, y) goal of the object centre, mm |
| `goal_tolerance` | the scenario's, else 2 | mm |
| `actions` | `discrete` | `discrete`: Discrete(8), the RUM action set; `continuous`: Box [-1.5, 1.5]^2 |
| `observation` | `rum` (ModelT42: the model's features) | `rum` (13 columns) or names, e.g. `["x", "y", "load1"]` |
| `goal_in_observation` | False | append the goal (x, y) to the observation |
| `reward` | `dense` | `dense` (progress, goal bonus, failure penalty) or `sparse` (1 at the goal) |
| `random_start` | True | a grasp jitter drawn from the reset's seed; False: the scenario's start exactly |
| `max_episode_steps` | 300 | the `truncated` step limit (a `gym.make` argument) |
| `model` | (required, ModelT42) | a model file or a `TransitionModel` |
| `gate`, `gate_threshold` | the scenario's gate | (ModelT42) a failure gate that ends episodes on refused actions |
| `render_mode` | none | `rgb_array`: `env.render()` gives an RGB frame of the hand, object, goal and obstacles (`handplan.envs.render`; `gym.make(..., render_mode="human")` shows them through Gymnasium's HumanRendering wrapper, which needs pygame) |

`terminated` is True on the goal and on a failure (drop, overload, actuator
limit, obstacle contact, leaving the workspace, and for models a refused or
non-finite step); `info["reason"]` says which, `info["is_success"]` whether
it was the goal. `reset(seed=S)` makes the episode, and the actions' effects,
the same every time.
"""

from __future__ import annotations

import gymnasium as gym

from handplan.envs.base import HandEnv
from handplan.envs.model_env import ModelT42Env
from handplan.envs.planar import PlanarT42Env
from handplan.envs.task import EnvOptionError, GoalTask

__all__ = ["ENV_IDS", "DEFAULT_MAX_EPISODE_STEPS", "EnvOptionError", "GoalTask", "HandEnv", "ModelT42Env",
           "PlanarT42Env", "register_envs"]

DEFAULT_MAX_EPISODE_STEPS = 300
ENV_IDS = {
    "handplan/PlanarT42-v0": "handplan.envs.planar:PlanarT42Env",
    "handplan/ModelT42-v0": "handplan.envs.model_env:ModelT42Env",
}


def register_envs() -> None:
    """Register the environments with Gymnasium (once; importing this module does it)."""
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=DEFAULT_MAX_EPISODE_STEPS)


register_envs()
