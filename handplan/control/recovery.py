"""Stall recovery: when the object stops advancing along the plan, replay the plan for a while.

A learned model can be wrong in a state the object reaches but the data
rarely visited; a controller trusting it then repeats actions that move
nothing, until the step cap, while the plan's own actions (what open loop
does) would have carried on. `StallRecovery` wraps any controller: when the
object's progress along the reference has not advanced for `stall_steps`
steps (steps with the object ahead of the plan's schedule do not count: a
paced controller holds it there on purpose), it applies the plan's actions from where the object has got to, open
loop, for `replay_steps` steps, then hands control back. Each recovery is
counted. Not part of the reference's carrot: enable it per run
(`controller.options: {recover: true}`, or `+recover` in `compare`).
"""

from __future__ import annotations

import numpy as np

from handplan.control.base import Decision
from handplan.control.reference import Progress, Reference

STALL_STEPS = 15
REPLAY_STEPS = 20


class StallRecovery:
    def __init__(self, controller, reference: Reference, stall_steps: int = STALL_STEPS,
                 replay_steps: int = REPLAY_STEPS):
        if reference.actions is None or not len(reference.actions):
            raise ValueError("stall recovery replays the plan: the reference needs its actions")
        self.inner = controller
        self.name = controller.name
        self.reference = reference
        self.stall_steps, self.replay_steps = int(stall_steps), int(replay_steps)
        self.recoveries = 0

    def reset(self, row, episode_start=None) -> None:
        self.inner.reset(row, episode_start)
        self.progress = Progress(self.reference)
        self._best, self._since = 0, -1  # steps applied since the last progress (none yet)
        self._replay: list[int] = []

    def act(self, row, step: int) -> Decision:
        i = self.progress.update(np.asarray(row)[:2])
        if i > self._best:
            self._best, self._since = i, 0
        elif i <= step:
            self._since += 1  # an object ahead of the plan's schedule may be waiting for it (a paced carrot)
        if not self._replay and self._since >= self.stall_steps and i < self.reference.last:
            last = len(self.reference.actions) - 1
            self._replay = [min(i + k, last) for k in range(self.replay_steps)]
            self._since = 0
            self.recoveries += 1
        if self._replay:
            k = self._replay.pop(0)
            return Decision(self.reference.actions[k].copy(), target=self.reference.point(k + 1))
        return self.inner.act(row, step)

    def __getattr__(self, name):
        # solves, failures, ... of the wrapped controller
        return getattr(self.inner, name)
