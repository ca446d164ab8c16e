"""Transition models: the one protocol every propagator meets.

`TransitionModel` is what planners, MPC and trackers use: batched one-step
`predict`, `rollout` and `rollout_batch` on RUM-layout rows (columns a model
does not model come back NaN), the state columns it models (`features`), and
what it can do beyond the mean as declared `capabilities`
(`handplan.dynamics.uncertainty.Capability`: a feature-space step, one-step
and rollout uncertainty, a CasADi form). The kinds that implement it:

- `LearnedModel` (`handplan.dynamics.learned`): a regressor (NN, GP, k-NN;
  `handplan.dynamics.regressor`) on normalised inputs [state features,
  action, episode-start features] predicting normalised state deltas.
- `SimModel` (`handplan.dynamics.sim_model`): the pymunk hand itself, a
  propagator that needs no training.
- `TransferredModel` (`handplan.dynamics.transfer`): a model carried to
  another hand.

`checked_rows` and `checked_actions` are the input checks they share. Model
files and their checks are `handplan.dynamics.model_files`;
`handplan.dynamics.load_model` reads any kind.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from handplan.errors import InputError
from handplan.layout import ACTION_DIM, STATE_DIM, StateLayout


@runtime_checkable
class TransitionModel(Protocol):
    kind: str
    features: list[str]
    #: the hand's state layout: its rows' columns and its action size (the T42's RUM one, d = 2)
    layout: StateLayout
    #: what the model can do beyond the mean (`Capability`); each comes with its method:
    #: FEATURE_STEP `predict_features`, STEP_UNCERTAINTY `predict_dist`, ROLLOUT_UNCERTAINTY
    #: `rollout_dist`, CASADI `to_casadi`
    capabilities: frozenset

    def predict(self, states: np.ndarray, actions: np.ndarray,
                episode_start: np.ndarray | None = None) -> np.ndarray:
        """(B, 13) states, (B, 2) actions [, (B, 13) episode starts] -> (B, 13) next states."""

    def rollout(self, start_state: np.ndarray, actions: np.ndarray,
                episode_start: np.ndarray | None = None) -> np.ndarray:
        """(13,) start, (H, 2) actions -> (H + 1, 13) states, the start first."""

    def rollout_batch(self, starts: np.ndarray, actions: np.ndarray,
                      episode_start: np.ndarray | None = None) -> np.ndarray:
        """(B, 13) starts, (B, H, 2) actions [, (B, 13) episode starts] -> (B, H + 1, 13)."""

    def save(self, path: str | Path) -> None: ...


def checked_rows(states, source="states", width: int = STATE_DIM) -> np.ndarray:
    s = np.asarray(states, dtype=float)
    if s.ndim == 1:
        s = s[None]
    if s.ndim != 2 or s.shape[1] < width:
        what = "RUM columns" if width == STATE_DIM else "state columns"
        raise InputError(source, None, f"expected rows of at least {width} {what}, got shape {s.shape}")
    return s


def checked_actions(actions, n: int | None = None, dim: int = ACTION_DIM) -> np.ndarray:
    a = np.asarray(actions, dtype=float)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != dim or (n is not None and len(a) != n):
        raise InputError("actions", None, f"expected shape ({n if n is not None else 'B'}, {dim}), got {a.shape}")
    return a

