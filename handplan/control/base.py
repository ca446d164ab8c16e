"""What every controller is: the `Controller` protocol and its `Decision`.

A controller is built for one reference path and one model; the runner calls
`reset` once with the first observed row (and the episode's first state, the
context of some models), then `act` once per 0.1 s step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from handplan.errors import InputError, shown
from handplan.geometry import CollisionChecker


@dataclass
class Decision:
    action: np.ndarray  # (2,) the action to apply
    target: np.ndarray | None = None  # (2,) the intermediate goal it aims at, mm
    predicted: np.ndarray | None = None  # (2,) the model's predicted next position, mm
    predicted_std: np.ndarray | None = None  # (2,) its std where the model has uncertainty
    p_fail: float | None = None  # the gate's P(fail) of the chosen action
    refused: int = 0  # candidate actions the gate refused this step
    fallback: bool = False  # the controller fell back to its simpler step (MPC solve failure)
    done: bool = False  # the controller has nothing more to do (open loop: the plan ran out)


#: the share of the hand's max_load at which a controller stops closing an actuator: the hand stops
#: at max_load, and a learned model, with little data that near it, does not see it coming
LOAD_GUARD = 0.95


class LoadGuard:
    """Keeps a controller from closing an actuator whose observed load has reached `share` of the
    hand's `max_load` (closing, a positive action, winds the tendon and raises the load; opening or
    holding it is always allowed). `share` 0 or no `max_load`: no guard. `guarded` counts the steps
    it changed a controller's choice."""

    def __init__(self, layout, max_load: float | None, share: float = LOAD_GUARD):
        self.columns = layout.loads
        self.limit = None if max_load is None or not share else float(share) * float(max_load)
        self.guarded = 0

    def over(self, row) -> np.ndarray | None:
        """(d,) the actuators at the limit in the observed `row`, or None when none is."""
        if self.limit is None:
            return None
        over = np.abs(np.asarray(row, dtype=float)[self.columns]) >= self.limit  # a NaN load is not over
        return over if over.any() else None

    @staticmethod
    def closes(actions: np.ndarray, over: np.ndarray) -> np.ndarray:
        """(C,) which of the (C, d) `actions` close an actuator of `over`."""
        return np.any((np.asarray(actions, dtype=float) > 0) & over, axis=-1)


#: mm a controller keeps the object's profile from the scenario's obstacles by default: the plans keep
#: `planner.clearance` (0.5 mm) on the model they were made with, and a perturbed hand tracking one
#: that skims a post strays onto it (the carrot with the sim as model on the 15 drop-prone tasks, 20
#: perturbed hands each: 271 of 300 runs reached the goal untouched with it, 263 without, 17 runs
#: touching against 26; 2 mm did no better than 1 where both were tried; the shipped scenarios held
#: 100 % either way; benchmarks/bench_clearance.py)
CLEARANCE = 1.0


class ClearanceRule:
    """Sets aside a controller's candidates (actions, or sampled sequences) whose predicted positions
    bring the object's profile, at the observed angle, within `clearance` mm of an obstacle; once the
    object is that near already, only those predicted to touch. So a tracker thrown off the path
    toward a wall does not follow its target into it; and it gives way when it would set aside every
    candidate, so one squeezed through a gap is not stopped. `clearance` 0, or no obstacles: no rule.
    `kept_clear` counts the steps it changed the controller's choice."""

    def __init__(self, profile, obstacles, clearance: float = CLEARANCE):
        self.checkers = None
        if clearance > 0 and profile is not None and obstacles:
            self.checkers = (CollisionChecker(profile, obstacles, clearance=float(clearance)),
                             CollisionChecker(profile, obstacles))
        self.kept_clear = 0

    def apply(self, row, positions, cost: np.ndarray) -> np.ndarray:
        """`cost` (C,) with the candidates whose `positions` ((C, 2), or (C, N, 2) along a rollout, any
        step counting) come that near set to infinity; unchanged where the rule gives way."""
        if self.checkers is None or not np.all(np.isfinite(row[:2])):
            return cost
        grown, bare = self.checkers
        angle = float(row[2]) if np.isfinite(row[2]) else 0.0
        checker = bare if grown.collides(float(row[0]), float(row[1]), angle) else grown
        pos = np.asarray(positions, dtype=float).reshape(len(cost), -1, 2)
        near = checker.collides_at(pos[..., 0], pos[..., 1], angle).reshape(pos.shape[:2]).any(axis=1)
        if not near.any():
            return cost
        kept = np.where(near, np.inf, cost)
        if not np.isfinite(kept).any():  # it would set aside every candidate still open: it gives way
            return cost
        if int(np.argmin(kept)) != int(np.argmin(cost)):
            self.kept_clear += 1
        return kept


class KeepsRules:
    """What a tracker with a `load_guard` (LoadGuard) and a `clearance_rule` (ClearanceRule) shows of
    them: the steps each changed its choice, counted from the last `reset_rules`."""

    load_guard: LoadGuard
    clearance_rule: ClearanceRule

    @property
    def guarded(self) -> int:
        return self.load_guard.guarded

    @property
    def kept_clear(self) -> int:
        return self.clearance_rule.kept_clear

    def reset_rules(self) -> None:
        self.load_guard.guarded = 0
        self.clearance_rule.kept_clear = 0


@runtime_checkable
class Controller(Protocol):
    name: str

    def reset(self, row: np.ndarray, episode_start: np.ndarray | None = None) -> None: ...

    def act(self, row: np.ndarray, step: int) -> Decision: ...


def checked_options(kind: str, options: dict, defaults: dict, ranges: dict[str, tuple[float, float]]) -> dict:
    """A controller's `options` over its `defaults`: unknown names, wrong types and numbers outside
    `ranges` (inclusive) are InputErrors naming `controller.options` and the option."""
    unknown = set(options) - set(defaults)
    if unknown:
        raise InputError("controller.options", ", ".join(sorted(map(str, unknown))),
                         f"unknown {kind} option; expected {', '.join(defaults)}")
    for key, value in options.items():
        default = defaults[key]
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise InputError("controller.options", key, f"expected true or false, got {shown(value)}")
        elif key in ranges:
            lo, hi = ranges[key]
            integer = isinstance(default, int)
            what = "an integer" if integer else "a number"
            ok = (not isinstance(value, bool) and isinstance(value, int if integer else (int, float))
                  and math.isfinite(value) and lo <= value <= hi)
            if not ok:
                bounds = f"[{lo}, {hi}]" if integer else f"[{lo:g}, {hi:g}]"
                raise InputError("controller.options", key, f"expected {what} in {bounds}, got {shown(value)}")
    return {**defaults, **options}
