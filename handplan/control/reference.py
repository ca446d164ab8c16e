"""The reference path a controller follows, and how far along it the object is.

A reference is the (N + 1, 2) object positions of a plan, one per 0.1 s step.
`Progress` keeps the index of the path point the object has reached: it only
moves forward, searching a window ahead of where it was, so a path that
doubles back near itself is not skipped.
"""

from __future__ import annotations

import numpy as np


class Reference:
    def __init__(self, positions: np.ndarray, actions: np.ndarray | None = None):
        p = np.asarray(positions, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 1 or not np.all(np.isfinite(p)):
            raise ValueError(f"a reference path is (N + 1, 2) finite positions, got shape {p.shape}")
        self.positions = p
        self.actions = None if actions is None else np.asarray(actions, dtype=float)

    @classmethod
    def from_plan(cls, plan) -> "Reference":
        return cls(plan.positions, plan.actions)

    @property
    def last(self) -> int:
        return len(self.positions) - 1

    def point(self, i: int) -> np.ndarray:
        return self.positions[min(max(i, 0), self.last)]

    def window(self, start: int, steps: int, beyond=None) -> np.ndarray:
        """(steps, 2) the path points start+1 .. start+steps; past the end, `beyond` (e.g. the goal's
        centre) or else the end point repeated."""
        ahead = np.arange(start + 1, start + 1 + steps)
        pts = self.positions[np.minimum(ahead, self.last)]
        if beyond is not None:
            pts = np.where((ahead > self.last)[:, None], np.asarray(beyond, dtype=float)[None, :], pts)
        return pts


class Progress:
    """Where along the reference the object is: the nearest point in a forward window."""

    def __init__(self, reference: Reference, window: int = 40):
        self.ref = reference
        self.window = int(window)
        self.index = 0

    def update(self, position) -> int:
        p = self.ref.positions
        hi = min(self.ref.last, self.index + self.window) + 1
        d = np.hypot(p[self.index:hi, 0] - position[0], p[self.index:hi, 1] - position[1])
        self.index += int(np.argmin(d))
        return self.index


#: steps without progress along the path (behind the plan's schedule) after which a paced reference moves on
STALL_STEPS = 10
#: ... provided the object has moved less than this (mm) over those steps: it is stuck, not slow
STILL_MM = 0.2


class Pace:
    """The path index a controller's reference starts from: the object's progress, held to the
    plan's schedule when `paced` (never ahead of the step count), and moving on along the schedule,
    a point a step, once the object has made no progress for `stall_steps` steps while behind it and
    moved less than STILL_MM over the last `stall_steps` (the plan changed the grasp where its path
    stands still, and a perturbed hand holds the object off that stretch, where nothing comes nearer
    the reference): until the object advances again. `moved_on` counts the steps it moved on
    without the object."""

    def __init__(self, reference: Reference, paced: bool = True, stall_steps: int = STALL_STEPS):
        self.progress = Progress(reference)
        self.paced = bool(paced)
        self.stall_steps = int(stall_steps)
        self.best, self.stuck, self.moved_on = 0, 0, 0
        self._recent: list[np.ndarray] = []  # the object's last stall_steps + 1 positions
        self._moving_on = False

    def update(self, position, step: int) -> int:
        i = self.progress.update(position)
        here = np.asarray(position[:2], dtype=float)
        self._recent = [*self._recent[-self.stall_steps:], here]
        if i > self.best:
            self.best, self.stuck, self._moving_on = i, 0, False
        elif i < step:
            self.stuck += 1  # behind the schedule and not advancing (ahead of it, a paced controller waits)
        if (not self._moving_on and self.stuck > self.stall_steps
                and np.hypot(*(here - self._recent[0])) < STILL_MM):
            self._moving_on, self.stuck = True, self.stall_steps + 1  # from the next point on
        if self._moving_on:
            i = min(i + self.stuck - self.stall_steps, max(step, i))
            self.moved_on += 1
        return min(i, step) if self.paced else i


class PacedController:
    """What a controller whose references follow a `Pace` (its `pace`) reports of it: the carrot and
    MPPI alike."""

    pace: Pace

    @property
    def progress(self) -> Progress:
        return self.pace.progress

    @property
    def moved_on(self) -> int:
        """Steps the reference moved on along the schedule without the object (it had stalled)."""
        return self.pace.moved_on
