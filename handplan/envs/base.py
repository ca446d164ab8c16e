"""What the simulated and the model-backed environments share: options, spaces, reset and step.

A subclass says how a step moves the state (`_advance`) and, for a model,
what a start becomes (`_begin`); everything the agent sees (observation,
reward, `terminated`, `info`) is decided here, the same for both.

`info` of every step: `distance_mm` (object centre to goal), `reason` (None,
"goal", or why it failed: "dropped", "overload", "actuator_limit",
"collision", "workspace", "diverged", "gate"), `is_success` and `steps`;
`env.unwrapped.state` is the full RUM row.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from handplan.sim.hand_params import load_hand
from handplan.envs.observation import ObservationLayout, parse_columns
from handplan.envs.render import FrameRenderer
from handplan.envs.task import EnvOptionError, GoalTask, build_task
from handplan.layout import ACTION_LIMIT, discrete_actions, hand_layout

ACTION_SETS = ("discrete", "continuous")
#: options every handplan environment takes (see `handplan.envs`)
COMMON_OPTIONS = ("scenario", "object", "hand", "goal", "goal_tolerance", "actions", "observation",
                  "goal_in_observation", "reward", "random_start", "render_mode")


class HandEnv(gym.Env):
    """Within-hand manipulation toward a goal on a Model T42 (a subclass steps the state)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    env_id = "handplan/HandEnv"
    extra_options: tuple[str, ...] = ()

    def __init__(self, **options: Any):
        known = COMMON_OPTIONS + self.extra_options
        for name in options:
            if name not in known:
                raise EnvOptionError(self.env_id, name, f"unknown option; expected one of {', '.join(known)}")
        opt = dict.fromkeys(known)
        opt.update(actions="discrete", reward="dense", goal_in_observation=False, random_start=True)
        opt.update(options)
        self.options = opt
        if opt["render_mode"] not in (None, *self.metadata["render_modes"]):
            raise EnvOptionError(self.env_id, "render_mode", f"expected rgb_array or none (or log episodes to rerun), "
                                                             f"got {opt['render_mode']!r}")
        self.render_mode = opt["render_mode"]
        self._renderer = None
        if opt["actions"] not in ACTION_SETS:
            raise EnvOptionError(self.env_id, "actions", f"expected one of {', '.join(ACTION_SETS)}, "
                                                         f"got {opt['actions']!r}")
        self.task: GoalTask = build_task(self.env_id, opt["scenario"], opt["object"], opt["hand"], opt["goal"],
                                         opt["goal_tolerance"], opt["reward"])
        self.action_mode = opt["actions"]
        #: the hand's state columns and actions (a hand of d fingers: d actuators)
        self.hand_layout = hand_layout(load_hand(self.task.scenario.hand).n_fingers)
        self._actions = discrete_actions(self.hand_layout.fingers)
        if self.action_mode == "discrete":
            self.action_space = spaces.Discrete(len(self._actions))
        else:
            self.action_space = spaces.Box(-ACTION_LIMIT, ACTION_LIMIT, shape=(self.hand_layout.action_dim,),
                                           dtype=np.float32)
        try:
            columns = parse_columns(opt["observation"] if opt["observation"] is not None else self._default_columns(),
                                    self._observable_columns(), self.hand_layout.columns)
        except ValueError as exc:
            raise EnvOptionError(self.env_id, "observation", str(exc)) from None
        self.layout = ObservationLayout(columns, bool(opt["goal_in_observation"]), self.hand_layout.columns)
        self.observation_space = self.layout.space
        self.random_start = bool(opt["random_start"])
        self._fixed_start = None
        self._row: np.ndarray | None = None
        self._episode_start: np.ndarray | None = None
        self._distance = float("nan")
        self._steps = 0
        self._ended: str | None = None

    # ---- what subclasses provide

    def _default_columns(self):
        return "rum"

    def _observable_columns(self) -> list[str] | None:
        return None

    def _begin(self, start) -> np.ndarray:
        """Set up an episode from a `task.Start`; returns the first RUM row."""
        raise NotImplementedError

    def _advance(self, action: np.ndarray) -> tuple[np.ndarray, str | None]:
        """One 10 Hz step: the next RUM row and the failure that ended it (None if none)."""
        raise NotImplementedError

    # ---- the Gymnasium API

    def action_vector(self, action) -> np.ndarray:
        """The (γ1, γ2) (a hand of d fingers: (γ1 .. γd)) an action of this environment's action space
        stands for."""
        if self.action_mode == "discrete":
            k = int(np.asarray(action).reshape(()))
            if not 0 <= k < len(self._actions):
                raise gym.error.InvalidAction(f"{self.env_id}: expected a discrete action in 0..{len(self._actions) - 1}, "
                                              f"got {action!r}")
            return self._actions[k]
        a = np.asarray(action, dtype=float).reshape(-1)
        d = self.hand_layout.action_dim
        if a.shape != (d,) or not np.all(np.isfinite(a)):
            names = "(g1, g2)" if d == 2 else f"(g1 .. g{d})"
            raise gym.error.InvalidAction(f"{self.env_id}: expected a continuous action {names}, got {action!r}")
        return np.clip(a, -ACTION_LIMIT, ACTION_LIMIT)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options:
            raise EnvOptionError(self.env_id, "reset(options=)", f"takes no options, got {sorted(options)}")
        if self.random_start and self.task.scenario.start.kind == "grasp":
            start = self.task.start(int(self.np_random.integers(0, 2**31 - 1)))
        else:
            if self._fixed_start is None:
                self._fixed_start = self.task.start(None)
            start = self._fixed_start
        self._episode_start = start.episode_start
        self._row = self._begin(start)
        self._distance = self.task.distance(self._row)
        self._steps = 0
        self._ended = None
        return self._observe(), self._info(None)

    def step(self, action):
        if self._row is None:
            raise gym.error.ResetNeeded(f"{self.env_id}: call reset() before step()")
        if self._ended is not None:
            raise gym.error.ResetNeeded(f"{self.env_id}: the episode ended ({self._ended}); call reset()")
        row, failure = self._advance(self.action_vector(action))
        self._row = row
        self._steps += 1
        reason = self.task.end_reason(row, failure)
        distance = self.task.distance(row)
        reward = self.task.reward(self._distance, distance, reason)
        self._distance = distance
        self._ended = reason
        return self._observe(), reward, reason is not None, False, self._info(reason)

    def render(self):
        """The current state as an RGB frame (`render_mode="rgb_array"`), None without a render mode."""
        if self.render_mode is None:
            return None
        if self._row is None:
            raise gym.error.ResetNeeded(f"{self.env_id}: call reset() before render()")
        if self._renderer is None:
            sc = self.task.scenario
            self._renderer = FrameRenderer(load_hand(sc.hand), sc.profile(), self.task.goal, sc.obstacles,
                                           self.task.workspace)
        return self._renderer.frame(self._row)

    def _observe(self) -> np.ndarray:
        return self.layout(self._row, self.task.goal.position)

    def _info(self, reason: str | None) -> dict:
        return {"distance_mm": float(self._distance), "reason": reason, "is_success": reason == "goal",
                "steps": self._steps}

    @property
    def state(self) -> np.ndarray:
        """The current RUM row (13 columns, a hand of d fingers: its layout's; NaN where a model does not
        predict)."""
        return np.array(self._row, dtype=float)

    @property
    def goal(self) -> tuple[float, float]:
        return self.task.goal.position
