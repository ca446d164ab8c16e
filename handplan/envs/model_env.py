"""`handplan/ModelT42-v0`: a learned `TransitionModel` stepped in place of the simulator (model-based RL).

Episodes start where the task starts on the simulated hand (the same
scenario start and grasp jitter as `PlanarT42-v0`); from there each step is
one `model.predict` of the RUM row, with the episode's first state as the
model's context. The observation defaults to the model's features (e.g.
x, y, load1, load2); columns the model does not predict cannot be observed.

A learned model does not predict drops: an episode ends on the goal, an
obstacle, leaving the workspace, a prediction that is no longer finite, or,
with a failure gate (`gate=FILE`, or the scenario's), when the gate refuses
the action (P(fail) at or above its threshold; reason "gate").
"""

from __future__ import annotations

import numpy as np

from handplan.dynamics import TransitionModel, load_model
from handplan.envs.base import HandEnv
from handplan.envs.task import EnvOptionError
from handplan.errors import InputError
from handplan.failure import FailureGate


class ModelT42Env(HandEnv):
    """A transition model as the environment (options: those of `handplan.envs`, plus `model`,
    `gate`, `gate_threshold`)."""

    env_id = "handplan/ModelT42-v0"
    extra_options = ("model", "gate", "gate_threshold")

    def __init__(self, **options):
        self.model = _model(self.env_id, options.get("model"))
        super().__init__(**options)
        self.gate = _gate(self.env_id, self.options["gate"], self.options["gate_threshold"], self.task.scenario)
        features = set(self.model.features)
        if not {"x", "y"} <= features:
            raise EnvOptionError(self.env_id, "model", f"the goal is a position: the model must predict x and y "
                                                       f"(it predicts {', '.join(sorted(features))})")
        if self.gate is not None and not set(self.gate.features) <= features:
            missing = sorted(set(self.gate.features) - features)
            raise EnvOptionError(self.env_id, "gate", f"the gate reads {', '.join(missing)}, which the model does "
                                                      "not predict")

    def _default_columns(self):
        return list(self.model.features)

    def _observable_columns(self) -> list[str]:
        return list(self.model.features)

    def _begin(self, start) -> np.ndarray:
        self._context = start.episode_start[None]
        return np.array(start.row, dtype=float)

    def _advance(self, action: np.ndarray) -> tuple[np.ndarray, str | None]:
        a = np.asarray(action, dtype=float)[None]
        if self.gate is not None and not self.gate.allows(self._row, action):
            return self._row, "gate"
        nxt = self.model.predict(self._row[None], a, self._context)[0]
        return nxt, None


def _model(env_id: str, value):
    if value is None:
        raise EnvOptionError(env_id, "model", "required: a model file (handplan train) or a TransitionModel")
    if isinstance(value, TransitionModel):
        return value
    try:
        return load_model(value)
    except InputError as exc:
        raise EnvOptionError(env_id, "model", str(exc)) from None


def _gate(env_id: str, value, threshold, scenario):
    try:
        return FailureGate.resolve(value, scenario, threshold)
    except InputError as exc:
        raise EnvOptionError(env_id, "gate", str(exc)) from None
