"""The open-loop baseline: replay the plan's actions, whatever happens."""

from __future__ import annotations

import numpy as np

from handplan.control.base import Decision
from handplan.control.reference import Reference


class OpenLoopController:
    name = "open-loop"

    def __init__(self, reference: Reference):
        if reference.actions is None:
            raise ValueError("open-loop control needs the plan's actions")
        self.reference = reference

    def reset(self, row, episode_start=None) -> None:
        pass

    def act(self, row, step: int) -> Decision:
        acts = self.reference.actions
        if step >= len(acts):
            return Decision(np.zeros(2), done=True)
        return Decision(acts[step].copy(), target=self.reference.point(step + 1))
