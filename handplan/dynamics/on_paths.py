"""A model's predictions along recorded paths: the view the evaluation, calibration and plots share.

    predict = model_positions(model)
    xy = predict(path, idx, h)      # (B, H, 2) positions rolled out from path states idx under its actions
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from handplan.data.paths import EvalPath
from handplan.dynamics.uncertainty import Capability, require


def model_distribution(model) -> Callable[[EvalPath, np.ndarray, int], tuple[np.ndarray, np.ndarray]]:
    """Predicted positions (B, H, 2) and their covariances (B, H, 2, 2) of `model`'s `rollout_dist`
    from path states `idx` for H steps (the positions are `model_positions`' own)."""
    require(model, Capability.ROLLOUT_UNCERTAINTY, "calibration needs a predictive distribution")

    def predict(path: EvalPath, idx: np.ndarray, h: int):
        acts = np.stack([path.actions[i:i + h] for i in idx])
        ep_start = np.repeat(path.start[None], len(idx), axis=0)
        dist = model.rollout_dist(path.states[idx], acts, ep_start)
        return dist.mean[:, 1:, :2], dist.position_cov()[:, 1:]

    return predict


def model_positions(model) -> Callable[[EvalPath, np.ndarray, int], np.ndarray]:
    """Predicted positions (B, H, 2) of `model` rolled out from path states `idx` for H steps."""

    def predict(path: EvalPath, idx: np.ndarray, h: int) -> np.ndarray:
        acts = np.stack([path.actions[i:i + h] for i in idx])
        ep_start = np.repeat(path.start[None], len(idx), axis=0)
        return model.rollout_batch(path.states[idx], acts, ep_start)[:, 1:, :2]

    return predict
