"""`LearnedModel`: a regressor over [state features, action, episode-start features] predicting
state deltas, as a `TransitionModel`; and the pieces of its training data (usable rows, object
descriptors per row).

The regressor (NN, GP, k-NN; `handplan.dynamics.regressor`) works on normalised arrays; the model
owns the features, the context, the normalisation and the delta targets, and saves them with the
regressor, so a loaded model needs no flags.
"""

from __future__ import annotations

import copy
import math
from typing import Sequence

import numpy as np

from handplan.data.rum import split_hand
from handplan.data.transitions import fail_labels, initial_state_context
from handplan.dynamics.model import checked_actions, checked_rows
from handplan.dynamics.model_files import saved_learned_parts, write_model
from handplan.dynamics.uncertainty import (
    Capability,
    CapabilityError,
    RolloutDistribution,
    VarianceCalibration,
    model_kind,
    require,
)
from handplan.errors import InputError, short_repr
from handplan.layout import COLUMN_INDEX, T42_LAYOUT, StateLayout, layout_from_dict, wrap_angle
from handplan.objects import PROFILE_DESCRIPTOR, get_object, profile_descriptor

#: transitions before a drop left out of model training (the object is already leaving)
DROP_MARGIN_STEPS = 5
BOX_MARGIN = 0.1
_ANGLE = COLUMN_INDEX["angle"]


class LearnedModel:
    """A regressor over [features, action, context] predicting feature deltas.

    features: state columns modelled (inputs and outputs), e.g. x, y, load1, load2
    context:  state columns of the episode's first state appended to the input
              (the initial grasp state), or () for none
    object_features: entries of the object's profile descriptor
              (`handplan.objects.PROFILE_DESCRIPTOR`) appended last to the
              input, or () for a model of one object. Such a model is trained
              on several objects (each row with its own object's descriptor)
              and predicts for the object whose descriptor `object_profile`
              holds: its training object by default, any other profile
              through `with_object`.
    layout:   the hand's state layout (`handplan.layout.hand_layout`): rows
              and actions of a hand of d fingers; the T42's by default
    """

    kind = "learned"

    def __init__(self, regressor, features: Sequence[str], context: Sequence[str] = (),
                 norm: dict[str, np.ndarray] | None = None, info: dict | None = None,
                 object_features: Sequence[str] = (), object_profile: np.ndarray | None = None,
                 layout: StateLayout = T42_LAYOUT):
        self.regressor = regressor
        self.layout = layout
        self._width, self._action_dim = layout.state_dim, layout.action_dim
        index = COLUMN_INDEX if layout == T42_LAYOUT else {c: i for i, c in enumerate(layout.columns)}
        self.features = list(features)
        self.context = list(context)
        self.object_features = list(object_features)
        self.object_profile = (None if object_profile is None
                               else np.asarray(object_profile, dtype=float).reshape(1, -1))
        self._fidx = np.array([index[f] for f in self.features])
        self._cidx = np.array([index[f] for f in self.context], dtype=int)
        self._angle_out = [i for i, f in enumerate(self.features) if f == "angle"]
        self.norm = norm or {}
        self.info = dict(info or {})
        self._jac_constants = None  # step_jacobian's, made once per normalisation

    # ---- inputs and targets

    def _inputs(self, states, actions, starts, objects=None) -> np.ndarray:
        """Training inputs: (N, 13) states, (N, 2) actions, (N, 13) episode starts, (N, p) object descriptors."""
        parts = [states[:, self._fidx], actions]
        if len(self._cidx):
            parts.append(starts[:, self._cidx])
        if self.object_features:
            parts.append(objects)
        return np.concatenate(parts, axis=1)

    @property
    def capabilities(self) -> frozenset:
        """The feature-space step, and what the regressor offers (uncertainty, a CasADi form)."""
        return frozenset({Capability.FEATURE_STEP}) | self.regressor.capabilities

    @property
    def feature_columns(self) -> np.ndarray:
        """The features' column indices in the rows of the model's layout."""
        return self._fidx

    @property
    def variance_scale(self) -> float:
        """The scale a of the calibration `rollout_dist` applies (`variance_calibration`)."""
        return float(self.info.get("variance_scale", 1.0))

    @property
    def variance_calibration(self) -> VarianceCalibration:
        """What `rollout_dist` multiplies the covariance of step t by: a * t^b, fitted on real data
        and stored in the model file's info (`variance_scale` a, `variance_exponent` b; a file
        with neither: 1, no calibration; with a scale only: the same scale at every step)."""
        return VarianceCalibration(self.variance_scale, float(self.info.get("variance_exponent", 0.0)))

    def with_object(self, obj) -> "LearnedModel":
        """This model predicting for another object profile (a name, a YAML path or an ObjectProfile).

        Only for a model trained with object features; the weights are shared, not copied."""
        if not self.object_features:
            raise InputError("object", None, "this model was trained on one object (no object features): "
                                               "train with --object-features to predict for another profile")

        profile = get_object(obj)
        out = copy.copy(self)
        out.object_profile = object_descriptor(profile, self.object_features)[None]
        out.info = dict(self.info, object=profile.name)
        return out

    def training_arrays(self, dataset, row_objects: Sequence[str] | None = None,
                        source: str = "data") -> tuple[np.ndarray, np.ndarray]:
        """The unnormalised inputs (N, d_in) and target deltas (N, k) of `dataset`'s rows for this model
        (context from each episode's first state, `row_objects` naming each row's object when the model
        has object features, descriptors last); rows with NaN are kept (`usable_rows` says which to use)."""
        starts = initial_state_context(dataset) if len(self.context) else None
        objects = object_rows(row_objects, self.object_features, source) if self.object_features else None
        return (self._inputs(dataset.states, dataset.actions, starts, objects),
                self._deltas(dataset.states, dataset.next_states))

    def _deltas(self, states, next_states) -> np.ndarray:
        d = next_states[:, self._fidx] - states[:, self._fidx]
        for j in self._angle_out:
            d[:, j] = wrap_angle(d[:, j])
        return d

    @classmethod
    def fit(cls, regressor, dataset, features: Sequence[str], context: Sequence[str] = (), *,
            seed: int = 0, progress=None, source: str = "dataset", object_features: Sequence[str] = (),
            row_objects: Sequence[str] | None = None, should_stop=None) -> "LearnedModel":
        """Train `regressor` on a `handplan.data.dataset.Dataset`.

        With `object_features`, `row_objects` names each row's object (N,); the model keeps the
        descriptor of the dataset's object (or of the first row's when the rows mix objects).
        `should_stop`: for a regressor trained in epochs, ends its training early when true."""
        model = cls(regressor, features, context, object_features=object_features, layout=dataset.layout)
        if model.object_features and (row_objects is None or len(row_objects) != len(dataset)):
            raise InputError(source, "object", "object features need each training row's object")
        X, Y = model.training_arrays(dataset, row_objects, source)
        if model.object_features:
            own = dataset.metadata.get("object") or row_objects[0]
            p = len(model.object_features)
            model.object_profile = X[list(row_objects).index(own), -p:][None] if own in row_objects \
                else object_descriptor(own, model.object_features)[None]
        finite, keep = usable_rows(dataset, X, Y)
        dropped = int((~finite).sum())
        X, Y = X[keep], Y[keep]
        if len(X) < 10:
            raise InputError(source, None, f"too few usable transitions to train on ({len(X)} after dropping "
                                           f"{dropped} with NaN)")
        std_x, std_y = X.std(axis=0), Y.std(axis=0)
        if np.any(std_y == 0):
            const = [model.features[i] for i in np.flatnonzero(std_y == 0)]
            raise InputError(source, None, f"the change of {', '.join(const)} is constant in the data: nothing to learn")
        k = len(model.features)
        span = X[:, :k].max(axis=0) - X[:, :k].min(axis=0)
        model.norm = {
            "x_mean": X.mean(axis=0), "x_std": np.where(std_x > 0, std_x, 1.0),
            "y_mean": Y.mean(axis=0), "y_std": std_y,
            # rollouts are kept inside the training data's feature box (plus a margin)
            "f_low": X[:, :k].min(axis=0) - BOX_MARGIN * span, "f_high": X[:, :k].max(axis=0) + BOX_MARGIN * span,
        }
        regressor.fit((X - model.norm["x_mean"]) / model.norm["x_std"],
                      (Y - model.norm["y_mean"]) / model.norm["y_std"], seed=seed, progress=progress,
                      **({} if should_stop is None else {"should_stop": should_stop}))
        model.info = {"transitions": int(len(X)), "dropped_nan": dropped,
                      "dropped_failures": int(np.sum(finite & ~keep)), "seed": seed,
                      "object": dataset.metadata.get("object"),
                      # where the training states lie: planning or tracking beyond it is extrapolation
                      "feature_range": {f: [float(lo), float(hi)] for f, lo, hi in
                                        zip(model.features, X[:, :k].min(axis=0), X[:, :k].max(axis=0))}}
        if model.object_features:
            names, counts = np.unique(np.asarray(row_objects, dtype=str)[keep], return_counts=True)
            model.info["objects"] = {str(n): int(c) for n, c in zip(names, counts)}
            model.info["object"] = dataset.metadata.get("object") or str(row_objects[0])
        return model

    def training_range(self) -> dict[str, tuple[float, float]] | None:
        """{feature: (min, max)} of the training states; for files saved before it was stored, the
        feature box rollouts are kept in, less its margin. None when neither is known."""
        stored = self.info.get("feature_range")
        if isinstance(stored, dict) and stored:
            return {f: (float(lo), float(hi)) for f, (lo, hi) in stored.items()}
        if "f_low" not in self.norm or "f_high" not in self.norm:
            return None
        low, high = np.asarray(self.norm["f_low"], float), np.asarray(self.norm["f_high"], float)
        span = (high - low) / (1.0 + 2.0 * BOX_MARGIN)
        return {f: (float(lo + BOX_MARGIN * s), float(hi - BOX_MARGIN * s))
                for f, lo, hi, s in zip(self.features, low, high, span)}

    # ---- prediction

    def predict_features(self, feats: np.ndarray, actions: np.ndarray, ctx: np.ndarray | None = None,
                         with_std: bool = False):
        """The inner-loop step in feature space: (B, k) features -> (B, k) next features.

        `ctx` is the (B, c) or (1, c) episode-start context features. No
        validation: callers (planners, MPC) hand well-formed arrays.
        """
        n = self.norm
        parts = [feats, actions] if ctx is None else [feats, actions, np.broadcast_to(ctx, (len(feats), ctx.shape[-1]))]
        x = (np.concatenate(parts, axis=1) - n["x_mean"]) / n["x_std"]
        if with_std:
            mu, sd = self.regressor.predict_dist(x)
            return np.clip(feats + mu * n["y_std"] + n["y_mean"], n["f_low"], n["f_high"]), sd * n["y_std"]
        return np.clip(feats + self.regressor.predict(x) * n["y_std"] + n["y_mean"], n["f_low"], n["f_high"])

    def predict_member_features(self, feats: np.ndarray, actions: np.ndarray,
                                ctx: np.ndarray | None = None) -> np.ndarray:
        """Every ensemble member's step from the same (B, k) features: (M, B, k), each clipped to the
        box as `predict_features` is (whose mean it is not: the mean of clipped steps), computed in
        the regressor's `inference_dtype(B)` as `predict` is."""
        n = self.norm
        parts = [feats, actions] if ctx is None else [feats, actions, np.broadcast_to(ctx, (len(feats), ctx.shape[-1]))]
        x = (np.concatenate(parts, axis=1) - n["x_mean"]) / n["x_std"]
        return np.clip(feats + self.regressor.predict_members(x) * n["y_std"] + n["y_mean"], n["f_low"], n["f_high"])

    def step_members(self, particles: np.ndarray, actions: np.ndarray, ctx: np.ndarray | None = None) -> np.ndarray:
        """An ensemble's particles one step on, each under its own member (one step of `rollout_dist`'s
        member rollouts): (M, B, k) features, (B, 2) actions [, (B or 1, c) context] -> (M, B, k)."""
        n = self.norm
        M, B = particles.shape[:2]
        ctx_rows = None if ctx is None else np.broadcast_to(ctx, (B, ctx.shape[-1]))
        x = self._step_inputs(particles, np.broadcast_to(np.asarray(actions, dtype=float), (M, B, self._action_dim)),
                              ctx_rows)
        return np.clip(particles + self.regressor.predict_each(x) * n["y_std"] + n["y_mean"], n["f_low"], n["f_high"])

    def _context_features(self, episode_start, batch: int) -> np.ndarray | None:
        """The inputs after the action: episode-start context, then the object descriptor."""
        if self.object_features:
            if not len(self._cidx):
                return self.object_profile
            ctx = self._episode_context(episode_start)
            return np.concatenate([ctx, np.repeat(self.object_profile, len(ctx), axis=0)], axis=1)
        if not len(self._cidx):
            return None
        return self._episode_context(episode_start)

    def _episode_context(self, episode_start) -> np.ndarray:
        if episode_start is None:
            raise InputError("episode_start", None,
                             f"this model uses the episode's first state as context ({', '.join(self.context)}); "
                             "pass episode_start")
        es = checked_rows(episode_start, "episode_start", self._width)
        return es[:, self._cidx]

    def _to_rows(self, feats, like_rows: np.ndarray) -> np.ndarray:
        out = np.full((len(feats), max(self._width, like_rows.shape[1])), np.nan)
        out[:, self._fidx] = feats
        for j in self._angle_out:
            out[:, self._fidx[j]] = wrap_angle(out[:, self._fidx[j]])
        return out

    def predict(self, states, actions, episode_start=None) -> np.ndarray:
        s = checked_rows(states, width=self._width)
        a = checked_actions(actions, len(s), self._action_dim)
        nxt = self.predict_features(s[:, self._fidx], a, self._context_features(episode_start, len(s)))
        return self._to_rows(nxt, s)

    def predict_dist(self, states, actions, episode_start=None) -> tuple[np.ndarray, np.ndarray]:
        """Mean rows and std rows (NaN where unmodelled); needs a regressor with uncertainty."""
        require(self, Capability.STEP_UNCERTAINTY)
        s = checked_rows(states, width=self._width)
        a = checked_actions(actions, len(s), self._action_dim)
        mu, sd = self.predict_features(s[:, self._fidx], a, self._context_features(episode_start, len(s)),
                                       with_std=True)
        std_rows = np.full_like(self._to_rows(mu, s), np.nan)
        std_rows[:, self._fidx] = sd
        return self._to_rows(mu, s), std_rows

    def _batch_inputs(self, starts, actions, episode_start):
        """Checked rollout inputs: rows (B, 13+), actions (B, H, 2), context (B or 1, c) or None."""
        s = checked_rows(starts, width=self._width)
        a = np.asarray(actions, dtype=float)
        if a.ndim != 3 or a.shape[0] != len(s) or a.shape[2] != self._action_dim:
            raise InputError("actions", None, f"expected shape ({len(s)}, H, {self._action_dim}), got {a.shape}")
        return s, a, self._context_features(episode_start, len(s))

    def _feature_rollout(self, s, a, ctx) -> np.ndarray:
        """(B, H + 1, k) feature path (angles unwrapped, as each step takes them)."""
        feats = s[:, self._fidx]
        path = np.empty((len(s), a.shape[1] + 1, len(self._fidx)))
        path[:, 0] = feats
        for t in range(a.shape[1]):
            feats = self.predict_features(feats, a[:, t], ctx)
            path[:, t + 1] = feats
        return path

    def _path_rows(self, s, path) -> np.ndarray:
        width = self._width
        out = np.full((len(s), path.shape[1], width), np.nan)
        out[:, 0, :width] = s[:, :width]
        out[:, 1:, self._fidx] = path[:, 1:]
        for j in self._angle_out:
            out[:, 1:, self._fidx[j]] = wrap_angle(out[:, 1:, self._fidx[j]])
        return out

    def rollout_batch(self, starts, actions, episode_start=None) -> np.ndarray:
        """(B, 13) starts, (B, H, 2) actions -> (B, H + 1, 13) rolled-out states."""
        s, a, ctx = self._batch_inputs(starts, actions, episode_start)
        return self._path_rows(s, self._feature_rollout(s, a, ctx))

    def rollout_dist(self, starts, actions, episode_start=None, *, particles: int | None = None,
                     seed: int = 0, raw: bool = False) -> RolloutDistribution:
        """The predictive distribution along rollouts: (B, 13) starts, (B, H, 2) actions.

        Its `mean` is `rollout_batch`'s rows, bit for bit. Its covariance (of the modelled columns,
        per step) comes from the regressor's `propagation`:
        - "members" (an NN ensemble of M): every member rolled out under its own dynamics from the
          start, the covariance their spread (population, ddof 0) and `samples` (B, M, H + 1, k)
          their paths; with `particles` = P, P particles that each take a member drawn at random
          (`seed`) at every step instead, `samples` (B, P, H + 1, k). Epistemic only.
        - "moments" (the GP kinds): exact moment matching through the local GP of each step, for
          the Gaussian input N(mean path, covariance so far); the next covariance is
          S + Cov[delta] + Cov[f, delta] + Cov[f, delta]^T. With the GP's noise variance
          (aleatoric) when it includes noise.
        The covariance of step t is multiplied by the stored calibration (`variance_calibration`,
        a * t^b) unless `raw`."""
        require(self, Capability.ROLLOUT_UNCERTAINTY, "train an NN ensemble (--ensemble 3) or a GP kind")
        s, a, ctx = self._batch_inputs(starts, actions, episode_start)
        path = self._feature_rollout(s, a, ctx)
        if self.regressor.propagation == "members":
            samples = self._member_paths(path[:, 0], a, ctx, particles, seed)
            dev = samples - samples.mean(axis=1, keepdims=True)
            cov = np.einsum("bphi,bphj->bhij", dev, dev) / samples.shape[1]
            cov[:, 0] = 0.0  # the start is known (not the rounding of its mean)
        else:
            samples, cov = None, self._moment_covariances(path, a, ctx)
        dist = RolloutDistribution(self._path_rows(s, path), tuple(self.features), cov, samples,
                                   aleatoric=bool(self.regressor.aleatoric))
        cal = self.variance_calibration
        return dist if raw or cal.identity else dist.scaled(cal.factors(a.shape[1]))

    def _step_inputs(self, feats, actions, ctx) -> np.ndarray:
        """Normalised regressor inputs (..., d_in) of features (..., k) and actions (..., 2)."""
        parts = [feats, actions]
        if ctx is not None:
            parts.append(np.broadcast_to(ctx, feats.shape[:-1] + (ctx.shape[-1],)))
        return (np.concatenate(parts, axis=-1) - self.norm["x_mean"]) / self.norm["x_std"]

    def _member_paths(self, start, a, ctx, particles, seed) -> np.ndarray:
        """(B, P, H + 1, k) feature paths of the members (P = M), or of P particles drawing a member
        at every step."""
        n, reg = self.norm, self.regressor
        M, (B, H) = reg.ensemble, a.shape[:2]
        P = M if particles is None else int(particles)
        if P < 1:
            raise InputError("particles", None, f"expected a positive count, got {particles!r}")
        rng = np.random.default_rng(seed)
        f = np.repeat(start[None], P, axis=0)  # (P, B, k)
        ctx_rows = None if ctx is None else np.broadcast_to(ctx, (B, ctx.shape[-1]))
        out = np.empty((B, P, H + 1, start.shape[1]))
        out[:, :, 0] = start[:, None]
        for t in range(H):
            if particles is None:  # member m steps path m
                f = self.step_members(f, a[:, t], ctx_rows)
            else:  # every particle through every member, then each keeps the one it drew
                x = self._step_inputs(f, np.broadcast_to(a[:, t], (P, B, self._action_dim)), ctx_rows)
                every = reg.predict_each(np.broadcast_to(x.reshape(1, P * B, -1), (M, P * B, x.shape[-1])))
                pick = rng.integers(0, M, size=P * B)
                dy = every[pick, np.arange(P * B)].reshape(P, B, -1)
                f = np.clip(f + dy * n["y_std"] + n["y_mean"], n["f_low"], n["f_high"])
            out[:, :, t + 1] = f.transpose(1, 0, 2)
        return out

    def _moment_covariances(self, path, a, ctx) -> np.ndarray:
        """(B, H + 1, k, k) covariances along the mean feature path (B, H + 1, k) by moment matching."""
        (B, H), k = a.shape[:2], len(self.features)
        cov = np.zeros((B, H + 1, k, k))
        for t in range(H):
            cov[:, t + 1] = self.step_covariance(path[:, t], a[:, t], cov[:, t], ctx)
        return cov

    def step_covariance(self, feats, actions, cov, ctx=None) -> np.ndarray:
        """One step of moment matching (a GP kind, `propagation == "moments"`): the covariance
        (B, k, k) of the next features given features ~ N(feats (B, k), cov (B, k, k)) and actions
        (B, 2), the step's own variance and its cross-covariance with the input included."""
        n, reg = self.norm, self.regressor
        if reg.propagation != "moments":
            raise CapabilityError("model", None, f"a {model_kind(self)} model does not propagate its uncertainty "
                                                 "by moments")
        k = len(self.features)
        xs, ys = n["x_std"], n["y_std"]
        S_in = np.zeros((len(feats), reg.d_in, reg.d_in))
        S_in[:, :k, :k] = cov / np.outer(xs[:k], xs[:k])
        _, cov_y, cross_y = reg.predict_moments(self._step_inputs(feats, actions, ctx), S_in)
        cov_delta = cov_y * np.outer(ys, ys)
        cross = cross_y[:, :k, :] * xs[:k][None, :, None] * ys[None, None, :]  # Cov[f, delta]
        return cov + cov_delta + cross + cross.transpose(0, 2, 1)

    def rollout(self, start_state, actions, episode_start=None) -> np.ndarray:
        a = checked_actions(actions, dim=self._action_dim)
        es = None if episode_start is None else checked_rows(episode_start, "episode_start", self._width)
        return self.rollout_batch(checked_rows(start_state, width=self._width)[:1], a[None], es)[0]

    def to_casadi(self, kind: str = "SX"):
        """A CasADi Function of one step in feature space: (features, action[, context]) -> next features.

        `kind` "SX" builds a scalar graph (what code generation wants), "MX" a matrix graph, much
        faster to evaluate and differentiate for wide layers (what the MPC uses)."""
        require(self, Capability.CASADI, "it is not differentiable in CasADi; use an NN model (or the sampling MPC)")
        import casadi as ca

        k, c = len(self.features), len(self.context)
        net = self.regressor.to_casadi(kind)
        sym = {"SX": ca.SX, "MX": ca.MX}[kind]
        f = sym.sym("features", k)
        u = sym.sym("action", self._action_dim)
        ctx = sym.sym("context", c)
        n = self.norm
        x = ca.vertcat(f, u, ctx) if c else ca.vertcat(f, u)
        if self.object_features:  # the object is a constant of the step
            x = ca.vertcat(x, ca.DM(self.object_profile[0]))
        xn = (x - ca.DM(n["x_mean"])) / ca.DM(n["x_std"])
        nxt = f + net(xn) * ca.DM(n["y_std"]) + ca.DM(n["y_mean"])
        inputs, names = ([f, u, ctx], ["features", "action", "context"]) if c else ([f, u], ["features", "action"])
        return ca.Function("step", inputs, [nxt], names, ["next_features"])

    def step_jacobian(self, feats: np.ndarray, action: np.ndarray, ctx: np.ndarray | None = None,
                      members: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The step of `to_casadi` (no box clip) and its Jacobian, in numpy.

        Mean: (k,) features, (2,) action [, (c,) context] -> next features (k,), d next / d features
        (k, k), d next / d action (k, 2). With `members`, each ensemble member on its own state:
        (M, k) features -> (M, k), (M, k, k), (M, k, 2)."""
        require(self, Capability.JACOBIAN, "use the CasADi form (to_casadi)")  # a subclass's map is not in it
        n, k, reg, a = self.norm, len(self.features), self.regressor, self._action_dim
        f = np.asarray(feats, dtype=float).reshape(-1, k)
        x = np.empty((len(f), len(n["x_mean"])))  # [features, action, context, object] as the net's inputs
        x[:, :k] = f
        x[:, k:k + a] = np.asarray(action, dtype=float).ravel()
        j = k + a
        if len(self.context):
            x[:, j:j + len(self.context)] = np.asarray(ctx, dtype=float).ravel()
            j += len(self.context)
        if self.object_features:  # the object is a constant of the step
            x[:, j:] = self.object_profile
        x -= n["x_mean"]
        x /= n["x_std"]
        M = reg.ensemble
        y, J = reg.each_jacobian(x if members or M == 1 else np.repeat(x, M, axis=0))
        if not members and M > 1:
            y, J = y.mean(axis=0, keepdims=True), J.mean(axis=0, keepdims=True)
        nxt = f + y * n["y_std"] + n["y_mean"]
        scale, eye = self._jacobian_constants()
        d = J * scale  # d (next - features) / d raw inputs
        A = d[:, :, :k] + eye
        B = d[:, :, k:k + a]
        return (nxt, A, B) if members else (nxt[0], A[0], B[0])

    def _jacobian_constants(self) -> tuple[np.ndarray, np.ndarray]:
        """y_std / x_std (k, d_in), the chain rule through the normalisation, and the (k, k)
        identity of `step_jacobian`: made once per normalisation (the arrays themselves, which are
        replaced, never written in place)."""
        y_std, x_std = self.norm["y_std"], self.norm["x_std"]
        cached = self._jac_constants
        if cached is None or cached[0] is not y_std or cached[1] is not x_std:
            cached = self._jac_constants = (y_std, x_std, y_std[:, None] / x_std[None, :], np.eye(len(self.features)))
        return cached[2], cached[3]

    # ---- persistence

    def header(self) -> dict:
        return {
            "kind": self.kind, "regressor": self.regressor.name, "features": self.features,
            "context": self.context, "regressor_config": self.regressor.config(), "info": self.info,
            **({"object_features": self.object_features, "object_profile": self.object_profile[0].tolist()}
               if self.object_features else {}),
            **({"layout": self.layout.to_dict()} if self.layout != T42_LAYOUT else {}),  # a T42 file as before
        }

    def save(self, path) -> None:
        arrays = {f"norm/{k}": v for k, v in self.norm.items()}
        arrays.update({f"reg/{k}": v for k, v in self.regressor.arrays().items()})
        write_model(path, self.header(), arrays)

    @classmethod
    def from_saved(cls, header: dict, arrays: dict, source: str) -> "LearnedModel":
        names, profile = _saved_object_inputs(header, source)
        layout = layout_from_dict(header.get("layout"), source)
        reg, features, context, norm = saved_learned_parts(header, arrays, source, object_inputs=len(names),
                                                           layout=layout)
        return cls(reg, features, context, norm, saved_info(header, source), object_features=names,
                   object_profile=profile, layout=layout)


def saved_info(header: dict, source: str) -> dict:
    """A learned model header's `info`, its stored `variance_scale` (if any) checked."""
    info = header.get("info") or {}
    if not isinstance(info, dict):
        raise InputError(source, "info", f"expected a mapping, got {short_repr(info)}")
    if "variance_scale" in info:
        v = info["variance_scale"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise InputError(source, "info.variance_scale", f"expected a positive number, got {short_repr(v)}")
    if "variance_exponent" in info:
        v = info["variance_exponent"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(source, "info.variance_exponent", f"expected a finite number, got {short_repr(v)}")
    return info


def object_descriptor(obj, names: Sequence[str]) -> np.ndarray:
    """The entries `names` of `handplan.objects.profile_descriptor(obj)`."""
    full = profile_descriptor(obj)
    return np.array([full[PROFILE_DESCRIPTOR.index(n)] for n in names])


def usable_rows(dataset, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(finite, usable) row masks of training arrays from `LearnedModel.training_arrays`: finite rows,
    and of those the ones to learn from. The drop, and the steps just before it while the object was
    already slipping out, say nothing about in-hand motion (and their huge deltas would swamp the rest)."""
    finite = np.isfinite(X).all(axis=1) & np.isfinite(Y).all(axis=1)
    return finite, finite & ~fail_labels(dataset, k_before=DROP_MARGIN_STEPS)


def object_rows(row_objects: Sequence[str], names: Sequence[str], source: str = "data") -> np.ndarray:
    """(N, p) descriptors of the objects named per row (each object's computed once)."""
    objects = np.asarray(row_objects, dtype=object)
    uniq, inverse = np.unique(objects.astype(str), return_inverse=True)
    table = []
    for name in uniq:
        if name in ("", "None"):
            raise InputError(source, "object", "object features need every training file's object; "
                                               "one file names none")
        table.append(object_descriptor(split_hand(name)[0], names))
    return np.asarray(table)[inverse.reshape(-1)]


def _saved_object_inputs(header: dict, source: str) -> tuple[list[str], np.ndarray | None]:
    """The object descriptor names and values of a model header (validated), ([], None) if none."""
    names = header.get("object_features") or []
    if not names:
        return [], None
    if not isinstance(names, list) or any(n not in PROFILE_DESCRIPTOR for n in names):
        raise InputError(source, "object_features", f"expected names from {', '.join(PROFILE_DESCRIPTOR)}, "
                                                    f"got {names!r}")
    profile = header.get("object_profile")
    try:
        values = np.asarray(profile, dtype=float)
    except (TypeError, ValueError):
        values = np.empty(0)
    if values.shape != (len(names),) or not np.isfinite(values).all():
        raise InputError(source, "object_profile", f"expected {len(names)} finite numbers, got {profile!r}")
    return list(names), values
