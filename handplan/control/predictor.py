"""What controllers ask of a transition model: where candidate actions take the object.

Controllers see the hand only through observed RUM rows, so every kind of
model is wrapped the same way:

- a learned model (NN, GP, ...): its features are read from the observed
  row and stepped with `predict_features` (the fast path), with the
  episode's first state as context where the model uses one;
- any other `TransitionModel` (the pymunk hand as `SimModel`): `predict` and
  `rollout_batch` on RUM rows.

`next_positions` answers the carrot's question (one step, C candidates),
`rollout_positions` the sampling MPC's (K sequences of H steps).
"""

from __future__ import annotations

import numpy as np

from handplan.layout import COLUMN_INDEX, STATE_DIM

_X, _Y = COLUMN_INDEX["x"], COLUMN_INDEX["y"]


class StepPredictor:
    def __init__(self, model, episode_start: np.ndarray | None = None):
        self.model = model
        self.fast = hasattr(model, "predict_features") and hasattr(model, "features")
        self.has_std = self.fast and hasattr(getattr(model, "regressor", None), "predict_dist")
        self.kind = getattr(model, "kind", type(model).__name__)
        if self.fast:
            feats = list(model.features)
            self.fidx = np.array([COLUMN_INDEX[f] for f in feats])
            self.ix, self.iy = feats.index("x"), feats.index("y")
        self.set_episode_start(episode_start)

    def set_episode_start(self, row: np.ndarray | None) -> None:
        """The first state of the episode (the grasp): the context some models need."""
        self.episode_start = None if row is None else np.asarray(row, dtype=float).reshape(1, -1)
        self.ctx = None
        if self.fast and getattr(self.model, "context", None):
            if row is None:
                return
            cidx = [COLUMN_INDEX[c] for c in self.model.context]
            self.ctx = self.episode_start[:, cidx]

    def features_of(self, row: np.ndarray) -> np.ndarray:
        """(1, k) model features of an observed row (learned models)."""
        return np.asarray(row, dtype=float)[self.fidx][None, :]

    def next_positions(self, row: np.ndarray, actions: np.ndarray, with_std: bool = False):
        """(C, 2) predicted object positions after one step of each action from `row`
        (and (C, 2) std where the model has uncertainty and `with_std`)."""
        actions = np.asarray(actions, dtype=float).reshape(-1, 2)
        if self.fast:
            f = np.repeat(self.features_of(row), len(actions), axis=0)
            if with_std and self.has_std:
                mu, sd = self.model.predict_features(f, actions, self.ctx, with_std=True)
                return mu[:, [self.ix, self.iy]], sd[:, [self.ix, self.iy]]
            nxt = self.model.predict_features(f, actions, self.ctx)
            pos = nxt[:, [self.ix, self.iy]]
        else:
            rows = np.repeat(np.asarray(row, dtype=float)[None, :STATE_DIM], len(actions), axis=0)
            es = None if self.episode_start is None else np.repeat(self.episode_start, len(actions), axis=0)
            pos = self.model.predict(rows, actions, es)[:, [_X, _Y]]
        return (pos, None) if with_std else pos

    def rollout_positions(self, row: np.ndarray, sequences: np.ndarray) -> np.ndarray:
        """(K, H, 2) object positions along K action sequences (K, H, 2) from `row`."""
        seq = np.asarray(sequences, dtype=float)
        K, H = seq.shape[:2]
        out = np.empty((K, H, 2))
        if self.fast:
            f = np.repeat(self.features_of(row), K, axis=0)
            for t in range(H):
                f = self.model.predict_features(f, seq[:, t], self.ctx)
                out[:, t, 0], out[:, t, 1] = f[:, self.ix], f[:, self.iy]
            return out
        rows = np.repeat(np.asarray(row, dtype=float)[None, :STATE_DIM], K, axis=0)
        es = None if self.episode_start is None else np.repeat(self.episode_start, K, axis=0)
        return self.model.rollout_batch(rows, seq, es)[:, 1:, :][:, :, [_X, _Y]]
