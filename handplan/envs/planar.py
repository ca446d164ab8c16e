"""`handplan/PlanarT42-v0`: the pymunk Model T42 as a Gymnasium environment.

Each step is one 10 Hz step of the simulated hand (`PlanarHand.step`); the
episode ends (`terminated`) when the object drops, a servo overloads or hits
its limit, the object's profile touches an obstacle or leaves the workspace,
or the goal is reached; `truncated` comes from the step limit of
`gym.make` (`max_episode_steps`, 300 by default).
"""

from __future__ import annotations

import numpy as np

from handplan.envs.base import HandEnv


class PlanarT42Env(HandEnv):
    """The simulated hand (see `handplan.envs` for the options)."""

    env_id = "handplan/PlanarT42-v0"

    def _begin(self, start) -> np.ndarray:
        # every episode starts from the snapshot, so the first one steps like any later one
        self.hand = start.hand
        self.hand.set_state(start.sim_state)
        return self.hand.observe()

    def _advance(self, action: np.ndarray) -> tuple[np.ndarray, str | None]:
        result = self.hand.step(action)
        return self.hand.observe(), (None if result.ok else result.reason)
