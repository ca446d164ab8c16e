"""What controllers ask of a transition model: where candidate actions take the object.

Controllers see the hand only through observed RUM rows, so every kind of
model is wrapped the same way:

- a learned model (NN, GP, ...): its features are read from the observed
  row and stepped with `predict_features` (the fast path), with the
  episode's first state as context where the model uses one;
- any other `TransitionModel` (the pymunk hand as `SimModel`): `predict` and
  `rollout_batch` on RUM rows.

`next_positions` answers the carrot's question (one step, C candidates),
`rollout_positions` the sampling MPC's (K sequences of H steps),
`casadi_step` the CasADi MPC's (the step as a CasADi function; `step_jacobian` the same
step and its Jacobian in numpy).

A simulator steps every sequence in turn; given an executor
(`handplan.executor`) with several workers, `rollout_positions` splits the
sequences over them, each worker rebuilding the model once from its header.

A model corrected online (`handplan.control.adaptation.OnlineCorrectedModel`)
is a model like any other: its predictions carry its correction. The CasADi
step takes the correction's coefficients as a parameter (`casadi_theta()`,
zeros for a model without one), so that the MPC builds it once.
"""

from __future__ import annotations

import json

import numpy as np

from handplan.dynamics import SimModel
from handplan.dynamics.uncertainty import Capability
from handplan.errors import InputError
from handplan.layout import COLUMN_INDEX

_X, _Y = COLUMN_INDEX["x"], COLUMN_INDEX["y"]


#: models rebuilt in a pool worker, by header (a worker serves one run's model over and over)
_WORKER_MODELS: dict[str, object] = {}


def rollout_chunk(header: dict, task) -> np.ndarray:
    """(k, H + 1, 13) rollouts of a simulator model rebuilt from `header`: the executor's task of
    (start row (13,), episode start (1, 13) or None, sequences (k, H, 2))."""
    key = json.dumps(header, sort_keys=True)
    model = _WORKER_MODELS.get(key)
    if model is None:
        model = _WORKER_MODELS[key] = SimModel.from_saved(header, {}, "<worker>")
    row, episode_start, seq = task
    es = None if episode_start is None else np.repeat(episode_start, len(seq), axis=0)
    return model.rollout_batch(np.repeat(row[None, :], len(seq), axis=0), seq, es)


class StepPredictor:
    def __init__(self, model, episode_start: np.ndarray | None = None, executor=None):
        self.model = model
        # a pool for a simulator's rollouts (a learned model steps all sequences at once anyway)
        self.executor = executor if executor is not None and executor.workers > 1 and self.pools(model) else None
        self.fast = self.is_fast(model)
        self.has_std = self.fast and Capability.STEP_UNCERTAINTY in model.capabilities
        self.kind = getattr(model, "kind", type(model).__name__)
        #: the hand's rows and actions (`TransitionModel.layout`): the RUM 13 columns and 2 actions on the T42
        self.layout = model.layout
        self._width, self.action_dim = self.layout.state_dim, self.layout.action_dim
        self._index = {c: i for i, c in enumerate(self.layout.columns)}
        if self.fast:
            feats = list(model.features)
            self.fidx = np.array([self._index[f] for f in feats])
            self.ix, self.iy = feats.index("x"), feats.index("y")
        self.set_episode_start(episode_start)

    @staticmethod
    def is_fast(model) -> bool:
        """Does `model` step in its own feature space (a learned model)?"""
        return Capability.FEATURE_STEP in model.capabilities

    @staticmethod
    def pools(model) -> bool:
        """Are `model`'s rollouts worth a pool of workers (a simulator, which workers rebuild from its
        header; a learned model steps all sequences at once anyway)?"""
        return isinstance(model, SimModel)

    def set_episode_start(self, row: np.ndarray | None) -> None:
        """The first state of the episode (the grasp): the context some models need."""
        self.episode_start = None if row is None else np.asarray(row, dtype=float).reshape(1, -1)
        self.ctx = None
        if self.fast and getattr(self.model, "context", None):
            if row is None:
                return
            cidx = [self._index[c] for c in self.model.context]
            self.ctx = self.episode_start[:, cidx]

    def features_of(self, row: np.ndarray) -> np.ndarray:
        """(1, k) model features of an observed row (learned models)."""
        return np.asarray(row, dtype=float)[self.fidx][None, :]

    def _step(self, f: np.ndarray, actions: np.ndarray, with_std: bool = False):
        """One step in feature space."""
        if with_std:
            return self.model.predict_features(f, actions, self.ctx, with_std=True)
        return self.model.predict_features(f, actions, self.ctx), None

    def next_positions(self, row: np.ndarray, actions: np.ndarray, with_std: bool = False):
        """(C, 2) predicted object positions after one step of each action from `row`
        (and (C, 2) std where the model has uncertainty and `with_std`)."""
        actions = np.asarray(actions, dtype=float).reshape(-1, self.action_dim)
        if self.fast:
            f = np.repeat(self.features_of(row), len(actions), axis=0)
            nxt, sd = self._step(f, actions, with_std and self.has_std)
            pos = nxt[:, [self.ix, self.iy]]
            if sd is not None:
                return pos, sd[:, [self.ix, self.iy]]
        else:
            rows = np.repeat(np.asarray(row, dtype=float)[None, :self._width], len(actions), axis=0)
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
                f, _ = self._step(f, seq[:, t])
                out[:, t, 0], out[:, t, 1] = f[:, self.ix], f[:, self.iy]
            return out
        if self.executor is not None:
            start = np.asarray(row, dtype=float)[:self._width]
            chunks = [c for c in np.array_split(seq, self.executor.workers) if len(c)]
            traj = np.concatenate(list(self.executor.map(
                rollout_chunk, [(start, self.episode_start, c) for c in chunks], shared=self.model.header())))
        else:
            rows = np.repeat(np.asarray(row, dtype=float)[None, :self._width], K, axis=0)
            es = None if self.episode_start is None else np.repeat(self.episode_start, K, axis=0)
            traj = self.model.rollout_batch(rows, seq, es)  # (K, H + 1, 13)
        return traj[:, 1:, :][:, :, [_X, _Y]]

    def rollout_spread(self, row: np.ndarray, sequences: np.ndarray,
                       draws: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Positions (K, H, 2) along K action sequences (K, H, 2) from `row`, every step taken by the
        model's mean or, with `draws` (K, H) member indices, sample k's step t by member
        draws[k, t] (an ensemble's own dynamics); and the members' disagreement at each step,
        (K, H): the variance (mm^2, the trace of the position covariance) of the model's one-step
        prediction from the state the sample is in. Zero for a model without uncertainty; draws
        need an ensemble (`members`)."""
        seq = np.asarray(sequences, dtype=float)
        K, H = seq.shape[:2]
        if not self.has_std:
            return self.rollout_positions(row, seq), np.zeros((K, H))
        if draws is not None and self.members() < 2:
            raise InputError("model", None, f"member draws need an NN ensemble; this is a {self.kind} model")
        pos, var = np.empty((K, H, 2)), np.empty((K, H))
        f = np.repeat(self.features_of(row), K, axis=0)
        xy, picked = [self.ix, self.iy], np.arange(K)
        for t in range(H):
            if draws is None:
                nxt, sd = self._step(f, seq[:, t], with_std=True)
                var[:, t] = np.sum(sd[:, xy] ** 2, axis=1)
            else:
                each = self.model.predict_member_features(f, seq[:, t], self.ctx)
                var[:, t] = np.sum(np.var(each[:, :, xy], axis=0), axis=1)
                nxt = each[draws[:, t], picked]
            f = nxt
            pos[:, t] = f[:, xy]
        return pos, var

    def members(self) -> int:
        """The ensemble members a rollout can draw from (1: a model without members)."""
        caps = self.model.capabilities
        if self.fast and Capability.ROLLOUT_UNCERTAINTY in caps and self.model.regressor.propagation == "members":
            return int(self.model.regressor.ensemble)
        return 1

    # ---- the CasADi MPC's step

    def casadi_step(self, kind: str = "MX"):
        """The model's step as a CasADi Function (features, action[, context], theta) -> next
        features, plus the online correction [f, u, 1] theta (theta the (k + 3) x k coefficients
        flattened column-major; `casadi_theta()` gives the current ones: a model corrected online
        (`Capability.STEP_CORRECTION`) has its own, any other zeros)."""
        import casadi as ca

        corrected = Capability.STEP_CORRECTION in self.model.capabilities
        step = (self.model.base if corrected else self.model).to_casadi(kind)
        k, c = len(self.fidx), len(getattr(self.model, "context", []) or [])
        sym = {"SX": ca.SX, "MX": ca.MX}[kind]
        f, u = sym.sym("features", k), sym.sym("action", self.action_dim)
        ctx = sym.sym("context", c) if c else None
        theta = sym.sym("theta", (k + self.action_dim + 1) * k)
        T = ca.reshape(theta, k + self.action_dim + 1, k)
        base = step(f, u, ctx) if c else step(f, u)
        nxt = base + ca.mtimes(T.T, ca.vertcat(f, u, 1))
        ins = [f, u] + ([ctx] if c else []) + [theta]
        return ca.Function("adapted_step", ins, [nxt])

    def step_jacobian(self, feats: np.ndarray, action: np.ndarray, members: bool = False):
        """`casadi_step` in numpy, with its Jacobian (models declaring `Capability.JACOBIAN`): (k,)
        features, (2,) action -> next features (k,), d next / d features (k, k), d next / d action
        (k, 2), a model's online correction included; with `members`, every ensemble member on its
        own (M, k) features -> (M, k), (M, k, k), (M, k, 2)."""
        ctx = None if self.ctx is None else self.ctx[0]
        return self.model.step_jacobian(feats, action, ctx, members=members)

    def casadi_theta(self) -> np.ndarray:
        if Capability.STEP_CORRECTION in self.model.capabilities:
            return self.model.theta.ravel(order="F")
        k = len(self.fidx)
        return np.zeros((k + self.action_dim + 1) * k)
