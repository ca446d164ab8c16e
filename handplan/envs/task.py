"""The goal-reaching task behind the environments: start, goal, obstacles, reward, termination.

A task is a scenario (`handplan.scenario`): the object, the hand, where the
episode starts, the goal region of the object centre, the obstacles its
profile must not touch and the workspace it must stay in. Without a scenario
the task is free space: the goal lies `DEFAULT_GOAL_OFFSET` mm from where
the grasp holds the object.

Rewards (`reward=`):

- `dense` (default): progress toward the goal, `PROGRESS_PER_MM` per mm of
  distance gained (so a path's sum is its net progress), `GOAL_BONUS` on
  reaching the goal, `-FAILURE_PENALTY` on a failure (drop, overload,
  actuator limit, obstacle contact, leaving the workspace). The progress
  term is a potential difference, so it never pays to end an episode early.
- `sparse`: 1 on reaching the goal, else 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium
import numpy as np

from handplan.sim.hand_params import load_hand
from handplan.errors import HandplanError, InputError
from handplan.objects import get_object
from handplan.scenario import Goal, Scenario, StartSpec, Workspace, load_scenario
from handplan.scenario_start import scenario_start

REWARDS = ("dense", "sparse")
PROGRESS_PER_MM = 0.1
GOAL_BONUS = 10.0
FAILURE_PENALTY = 10.0
DEFAULT_OBJECT = "cyl35"
DEFAULT_HAND = "blue"
DEFAULT_GOAL_OFFSET = (15.0, 0.0)  # mm from the grasp: a lateral move the hand makes in ~150 steps
DEFAULT_GOAL_TOLERANCE = 2.0  # mm
#: why an episode ends early besides the hand's own failures (dropped, overload, actuator_limit)
TASK_FAILURES = ("collision", "workspace", "diverged", "gate")
_GRASP_TRIES = 5


class EnvOptionError(InputError, gymnasium.error.Error):
    """A bad environment option: names the environment id, the option and what was expected
    (a `HandplanError` and a Gymnasium error both)."""


@dataclass(frozen=True)
class Start:
    """Where an episode starts: the simulator holding it and its RUM rows."""

    hand: object  # a PlanarHand (episodes step it: restore `sim_state` first)
    sim_state: np.ndarray  # the full simulator state at the start (`PlanarHand.get_state`)
    episode_start: np.ndarray  # (13,) the grasp, before any start moves (learned models' context)
    row: np.ndarray  # (13,) the start


class GoalTask:
    """A scenario seen as an episode: starts, the goal distance, the reward and why an episode ends."""

    def __init__(self, env_id: str, scenario: Scenario, reward: str = "dense"):
        self.env_id = env_id
        self.scenario = scenario
        self.reward_kind = reward
        self.goal: Goal = scenario.goal
        self.workspace: Workspace = scenario.workspace
        self._checker = scenario.collision_checker() if scenario.obstacles else None

    # ---- starts

    def start(self, grasp_seed: int | None) -> Start:
        """The scenario's start; `grasp_seed` replaces its grasp jitter seed (None: the scenario's own)."""
        seed = grasp_seed
        for attempt in range(_GRASP_TRIES):
            try:
                hand, first, row = scenario_start(self.scenario, seed=seed)
                break
            except InputError as exc:
                if grasp_seed is None or self.scenario.start.kind == "state":
                    raise EnvOptionError(self.env_id, "scenario", f"bad start: {exc.problem}") from None
                seed = (int(seed) + 7919 * (attempt + 1)) % (2**31 - 1)  # another jitter, still seeded
        else:
            raise HandplanError(f"{self.env_id}: the hand did not hold {self.scenario.object} in "
                                f"{_GRASP_TRIES} grasps")
        return Start(hand, hand.get_state(), first, row)

    # ---- goal and termination

    def distance(self, row: np.ndarray) -> float:
        """Distance (mm) of the object centre from the goal position."""
        return math.hypot(float(row[0]) - self.goal.position[0], float(row[1]) - self.goal.position[1])

    def end_reason(self, row: np.ndarray, failure: str | None) -> str | None:
        """Why the episode ends at `row`: a failure, "goal", or None to go on."""
        if failure is not None:
            return failure
        x, y, a = float(row[0]), float(row[1]), float(row[2])
        if not (math.isfinite(x) and math.isfinite(y)):
            return "diverged"
        angle = a if math.isfinite(a) else None
        if not self.workspace.contains(x, y):
            return "workspace"
        if self._checker is not None and self._checker.first_hit(x, y, angle or 0.0) is not None:
            return "collision"
        if self.goal.satisfied(x, y, angle):
            return "goal"
        return None

    def reward(self, before: float, after: float, reason: str | None) -> float:
        """Reward of a step from goal distance `before` to `after` (mm) that ended for `reason`."""
        if self.reward_kind == "sparse":
            return 1.0 if reason == "goal" else 0.0
        gained = before - after if math.isfinite(after) else 0.0
        r = PROGRESS_PER_MM * gained
        if reason == "goal":
            r += GOAL_BONUS
        elif reason is not None:
            r -= FAILURE_PENALTY
        return float(r)


def build_task(env_id: str, scenario=None, object=None, hand=None, goal=None, goal_tolerance=None,
               reward: str = "dense") -> GoalTask:
    """The task the options describe (every problem an `EnvOptionError`)."""
    if reward not in REWARDS:
        raise EnvOptionError(env_id, "reward", f"expected one of {', '.join(REWARDS)}, got {reward!r}")
    sc = _scenario(env_id, scenario)
    obj = _object(env_id, object if object is not None else (sc.object if sc else DEFAULT_OBJECT))
    hand_spec = _hand(env_id, hand if hand is not None else (sc.hand if sc else DEFAULT_HAND))
    if sc is None:
        sc = Scenario(name="free", source=env_id, object=obj, hand=hand_spec, start=StartSpec(),
                      goal=Goal((0.0, 0.0), DEFAULT_GOAL_TOLERANCE))
    else:
        sc = replace(sc, object=obj, hand=hand_spec)
    tolerance = sc.goal.tolerance if goal_tolerance is None else _positive(env_id, "goal_tolerance", goal_tolerance)
    if goal is not None:
        sc = replace(sc, goal=Goal(_position(env_id, goal), tolerance))
    elif scenario is None:
        # free space: the goal is a fixed offset from where the scenario's grasp holds the object
        start = GoalTask(env_id, sc).start(None)
        x, y = float(start.row[0]), float(start.row[1])
        sc = replace(sc, goal=Goal((x + DEFAULT_GOAL_OFFSET[0], y + DEFAULT_GOAL_OFFSET[1]), tolerance))
    else:
        sc = replace(sc, goal=replace(sc.goal, tolerance=tolerance))
    if not sc.workspace.contains(*sc.goal.position):
        raise EnvOptionError(env_id, "goal", f"{list(sc.goal.position)} lies outside the workspace "
                                             f"x {list(sc.workspace.x)}, y {list(sc.workspace.y)} mm")
    return GoalTask(env_id, sc, reward)


def _scenario(env_id: str, value) -> Scenario | None:
    if value is None or isinstance(value, Scenario):
        return value
    if not isinstance(value, (str, Path)):
        raise EnvOptionError(env_id, "scenario", f"expected a scenario name, a YAML file or a Scenario, "
                                                 f"got {type(value).__name__}")
    try:
        return load_scenario(value)
    except InputError as exc:
        raise EnvOptionError(env_id, "scenario", str(exc)) from None


def _object(env_id: str, value) -> str:
    if hasattr(value, "convex_parts"):
        return value  # an ObjectProfile
    try:
        get_object(str(value), "object")
    except InputError as exc:
        raise EnvOptionError(env_id, "object", exc.problem) from None
    return str(value)


def _hand(env_id: str, value):
    try:
        load_hand(value)
    except InputError as exc:
        raise EnvOptionError(env_id, "hand", exc.problem if exc.source == "hand" else str(exc)) from None
    return value


def _position(env_id: str, value) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise EnvOptionError(env_id, "goal", f"expected an (x, y) position in mm, got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise EnvOptionError(env_id, "goal", f"expected finite numbers, got {value!r}")
    return x, y


def _positive(env_id: str, name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if not v > 0 or not math.isfinite(v):
        raise EnvOptionError(env_id, name, f"expected a positive number (mm), got {value!r}")
    return v
