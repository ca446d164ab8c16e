"""Online adaptation while tracking: a residual on the model's one-step predictions, learnt as the hand moves.

A hand drifts (tendons stretch, pads wear, another object) and a model
learnt before no longer predicts it. `OnlineResidual` keeps the last
`window` applied steps as (features f, action u, r = the observed next
features minus the model's prediction) and fits r by weighted ridge
regression, a step of age a weighing `forgetting`^a: with `terms: bias`
(the default) a constant per feature, with `terms: linear` an affine map
[f, u, 1] Θ. `OnlineCorrectedModel` is the model plus the fit, a model of
its own: the carrot, the CasADi MPC (its step takes Θ as a parameter),
MPPI and stall recovery are built on it and use the corrected model without
code of their own; the runner hands every applied step to
`AdaptiveController.observe`, which teaches the model.

Choices, as measured (benchmarks/bench_adapt.py, and the same fits replayed
on recorded closed-loop runs of NNs on drifting sim hands):

- memory: forgetting 0.9 (about ten steps) over a 40-step window; longer
  memories (0.95, or 0.98 over 80) predict worse, because the model's error
  changes along the path, not only when the hand does. The window is refit
  whole each step (a small weighted solve, well under a millisecond) rather
  than by recursive least squares: nothing winds up while the object rests.
- a constant by default: the affine fit predicts the applied actions best
  (one-step error about 0.70 of the model's against 0.72), but in closed
  loop the controller mostly repeats an action, so the action slopes are
  barely identified, and they are extrapolated to every candidate the
  controller scores: the carrot's tracking got worse (1.48 -> 1.79 mm
  without drift, 5.98 -> 7.13 mm with halved tendons) and MPPI lost runs.
  A constant moves every candidate alike and misleads no choice.
- inputs are scaled by the model's training spread (a learned model's
  normalisation), so the penalty means the same for every feature; the
  constant is shrunk like the slopes (one step is not yet a bias).

Re-identification: the a-priori error (observed minus the corrected
prediction, before the step is learnt) is compared with its level since
the last re-identification. When its median over the last `recent` steps
exceeds `threshold`² times that level (and a floor: a still object's noise
is no change), the hand has changed: the steps before the first of the
recent ones above the limit keep only `keep` of their weight and the fit
goes on from the new steps. Medians, so the one-step spike of an action
switch the model does not see coming is no change. On the drifting sim
hands it fires 4-7 steps after the change in 14 of 18 recorded runs (and
a few times per run elsewhere, where the model's error jumps along the
path); with the short default memory it changes little (tracking and
one-step error within a few per cent of no re-identification), but with a
long one it is what forgets the old hand (forgetting 1 over 80 steps,
keep 0, a jump of the error: 0.03 mm error twenty steps later against
0.30 mm without).

For a model with no feature space (the pymunk hand as a model) the
residual is fitted on the RUM columns x, y, load1, load2 and corrects the
predicted positions only (over a rollout the corrections add up; they do
not feed back into the simulator's state).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from handplan.control.predictor import StepPredictor
from handplan.dynamics.model import checked_actions, checked_rows
from handplan.dynamics.uncertainty import Capability, RolloutDistribution, require
from handplan.errors import InputError
from handplan.layout import ACTION_DIM, COLUMN_INDEX, STATE_DIM, wrap_angle

_X, _Y = COLUMN_INDEX["x"], COLUMN_INDEX["y"]

TERMS = ("bias", "linear")
#: features an online residual of a model without a feature space is fitted on (RUM columns)
ROW_FEATURES = ("x", "y", "load1", "load2")
#: typical spreads of the ROW_FEATURES: (inputs over the sim's data, one-step changes), for the fit's scaling
ROW_SCALES = {"x": (19.0, 0.08), "y": (5.0, 0.06), "load1": (36.0, 0.4), "load2": (42.0, 0.4)}


@dataclass(frozen=True)
class AdaptSettings:
    window: int = 40  # steps kept
    forgetting: float = 0.9  # weight of a step relative to the next one in the fit
    ridge: float = 1.0  # ridge penalty, in steps' worth of weight
    threshold: float = 5.0  # re-identify when the recent error grows past this factor of its usual level
    recent: int = 10  # steps the trigger averages over, and what a re-identification keeps
    floor: float = 0.1  # errors below this (in one-step spreads of the training data) never trigger
    keep: float = 0.3  # weight left to the steps before a re-identification (0: forgotten)
    terms: str = "bias"  # bias: a constant per feature; linear: affine in [features, action]

    @classmethod
    def from_options(cls, options, source: str = "controller.options.adapt") -> "AdaptSettings":
        """From `True` (the defaults) or a mapping of field -> value; a clear error for anything else."""
        if options is True or options is None:
            return cls()
        if isinstance(options, AdaptSettings):
            return options
        if not isinstance(options, dict):
            raise InputError(source, None, f"expected true or a mapping of adaptation settings, got {options!r}")
        names = {f.name: f for f in fields(cls)}
        unknown = set(options) - set(names)
        if unknown:
            raise InputError(source, ", ".join(sorted(unknown)), f"unknown setting; expected {', '.join(names)}")
        values = {}
        for key, value in options.items():
            kind = type(getattr(cls(), key))
            if kind is str:
                if value not in TERMS:
                    raise InputError(source, key, f"expected one of {', '.join(TERMS)}, got {value!r}")
                values[key] = value
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InputError(source, key, f"expected a number, got {value!r}")
            values[key] = kind(value)
        s = cls(**values)
        s.check(source)
        return s

    def check(self, source: str) -> None:
        if self.window < 2:
            raise InputError(source, "window", f"expected at least 2 steps, got {self.window}")
        if not 0.0 < self.forgetting <= 1.0:
            raise InputError(source, "forgetting", f"expected a factor in (0, 1], got {self.forgetting}")
        if not self.ridge > 0:
            raise InputError(source, "ridge", f"expected a positive penalty, got {self.ridge}")
        if not self.threshold > 1.0:
            raise InputError(source, "threshold", f"expected a factor above 1, got {self.threshold}")
        if not 1 <= self.recent < self.window:
            raise InputError(source, "recent", f"expected 1 <= recent < window ({self.window}), got {self.recent}")
        if self.floor < 0:
            raise InputError(source, "floor", f"expected a non-negative level, got {self.floor}")
        if not 0.0 <= self.keep <= 1.0:
            raise InputError(source, "keep", f"expected a weight in [0, 1], got {self.keep}")

    def to_dict(self) -> dict:
        return asdict(self)


class OnlineResidual:
    """The model's one-step error as an affine function of (features, action), fitted on the last steps.

    k features; `in_scale` (k + 2,) the spread of features and actions, `out_scale` (k,) that of
    one-step changes (the fit's units); `pos` the indices of x and y among the features (for the
    figures in mm).
    """

    def __init__(self, in_scale, out_scale, pos=(0, 1), settings: AdaptSettings | None = None):
        self.settings = settings or AdaptSettings()
        self.in_scale = np.asarray(in_scale, dtype=float)
        self.out_scale = np.asarray(out_scale, dtype=float)
        self.k = len(self.out_scale)
        if self.in_scale.shape != (self.k + ACTION_DIM,):
            raise ValueError(f"in_scale must have {self.k + ACTION_DIM} entries (features and action)")
        self.pos = tuple(pos)
        self.reset()

    def reset(self) -> None:
        """Forget everything: a new episode."""
        n = self.settings.window  # the buffers below stay aligned: one entry per step, newest last
        self._x: deque = deque(maxlen=n)  # (k + 2,) features and action
        self._r: deque = deque(maxlen=n)  # (k,) observed minus the model's prediction
        self._e2: deque = deque(maxlen=n)  # normalised mean square a-priori error of each step
        self._age0: deque = deque(maxlen=n)  # 1 for the steps since the last re-identification, else `keep`
        self.theta = np.zeros((self.k + ACTION_DIM + 1, self.k))  # [f, u, 1] -> correction
        self.updates = self.reidentifications = 0
        self.reid_steps: list[int] = []
        self._since_reid = 0
        self._base_err = self._corr_err = 0.0  # sums of position errors, mm

    # ---- prediction

    def correction(self, feats: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(B, k) correction to add to the model's predicted next features from (B, k) features, (B, 2) actions."""
        t = self.theta
        return feats @ t[:self.k] + actions @ t[self.k:self.k + ACTION_DIM] + t[-1]

    # ---- learning

    def update(self, feats, action, predicted, observed) -> None:
        """Learn from one applied step: features and action before it, the model's (uncorrected)
        predicted next features and the observed ones (all (k,) / (2,)); non-finite steps are skipped."""
        f, u = np.asarray(feats, dtype=float).ravel(), np.asarray(action, dtype=float).ravel()
        pred, obs = np.asarray(predicted, dtype=float).ravel(), np.asarray(observed, dtype=float).ravel()
        if not (np.isfinite(f).all() and np.isfinite(u).all() and np.isfinite(pred).all() and np.isfinite(obs).all()):
            return
        r = obs - pred
        e = r - self.correction(f[None], u[None])[0]  # what the corrected model got wrong
        ix, iy = self.pos
        self._base_err += math.hypot(r[ix], r[iy])
        self._corr_err += math.hypot(e[ix], e[iy])
        self.updates += 1
        self._since_reid += 1
        self._e2.append(float(np.mean((e / self.out_scale) ** 2)))
        self._x.append(np.concatenate([f, u]))
        self._r.append(r)
        self._age0.append(1.0)
        onset = self._change_onset()
        if onset is not None:
            # the steps before the change describe another hand
            for i in range(onset):
                self._age0[i] *= self.settings.keep
            self.reidentifications += 1
            self.reid_steps.append(self.updates - 1)
            self._since_reid = 0
        self._fit()

    def _change_onset(self) -> int | None:
        """Where in the window the hand changed, or None: has the a-priori error over the last
        `recent` steps grown past `threshold` times its usual level since the last change? The
        change began at the first of those steps above that level."""
        s = self.settings
        m = s.recent
        if self._since_reid < 3 * m or len(self._e2) < 3 * m:
            return None  # too little history since the last change to tell its usual level
        e2 = np.asarray(self._e2)[-self._since_reid:]
        # medians: the spike of one step (an action switch the model does not see coming) is no change
        limit = s.threshold ** 2 * max(float(np.median(e2[:-m])), s.floor ** 2)
        if not float(np.median(e2[-m:])) > limit:
            return None
        return len(self._e2) - m + int(np.flatnonzero(e2[-m:] > limit)[0])

    def _fit(self) -> None:
        s, k = self.settings, self.k
        X, R = np.asarray(self._x), np.asarray(self._r) / self.out_scale
        n = len(X)
        w = s.forgetting ** np.arange(n - 1, -1, -1.0) * np.asarray(self._age0)
        sw = w.sum()
        # the constant is shrunk towards none like the slopes: one step is not yet a bias
        mean_r = (w @ R) / (sw + s.ridge)
        if s.terms == "bias":
            A, centre = np.zeros((k + ACTION_DIM, k)), np.zeros(k + ACTION_DIM)
        else:
            centre = (w @ X) / sw
            Z = (X - centre) / self.in_scale
            G = (Z * w[:, None]).T @ Z + s.ridge * np.eye(k + ACTION_DIM)
            A = np.linalg.solve(G, (Z * w[:, None]).T @ (R - (w @ R) / sw))
        # back to raw units: correction = out_scale * (((x - centre) / in_scale) A + mean_r)
        slopes = A / self.in_scale[:, None] * self.out_scale[None, :]
        self.theta = np.vstack([slopes, (self.out_scale * mean_r - centre @ slopes)[None, :]])

    # ---- figures

    def stats(self) -> dict:
        n = max(self.updates, 1)
        return {"updates": self.updates, "reidentifications": self.reidentifications,
                "reidentified_at": list(self.reid_steps),
                "pred_error_base_mm": self._base_err / n if self.updates else None,
                "pred_error_corrected_mm": self._corr_err / n if self.updates else None,
                "settings": self.settings.to_dict()}


def residual_for(model, settings: AdaptSettings | None = None) -> OnlineResidual:
    """An `OnlineResidual` in `model`'s feature space (a learned model: its normalisation gives the
    scales), or on ROW_FEATURES for a model without one (the pymunk hand)."""
    fast = StepPredictor.is_fast(model)
    norm = getattr(model, "norm", None) or {}
    if fast and "x_std" in norm and "y_std" in norm:
        feats = list(model.features)
        k = len(feats)
        in_scale, out_scale = np.asarray(norm["x_std"])[:k + ACTION_DIM], np.asarray(norm["y_std"])
    elif fast:
        raise InputError("model", "adapt", f"a {getattr(model, 'kind', type(model).__name__)} model has no "
                                           "normalisation to scale an online residual by")
    else:
        feats = list(ROW_FEATURES)
        in_scale = np.array([ROW_SCALES[f][0] for f in feats] + [1.0] * ACTION_DIM)
        out_scale = np.array([ROW_SCALES[f][1] for f in feats])
    return OnlineResidual(in_scale, out_scale, pos=(feats.index("x"), feats.index("y")), settings=settings)


class OnlineCorrectedModel:
    """`base` with an `OnlineResidual` added to every step it predicts: a `TransitionModel` whose
    correction is learnt while it runs (`observe`), so that every controller built on it (the
    carrot, the CasADi MPC, MPPI, stall recovery) predicts with the corrected model.

    A base with a feature space (a learned model, `Capability.FEATURE_STEP`): the residual is
    fitted in its features, scaled by its normalisation, and added to `predict_features`,
    `predict_member_features` and `step_jacobian`, to the rows of `predict`, `predict_dist` and
    `rollout_batch` (one corrected step after another), to `to_casadi` (the coefficients as they
    are now; `Capability.STEP_CORRECTION` gives `base` and `theta` to a caller that builds the step
    once). `rollout_dist` is the base's spread about the corrected mean (the correction taken as
    known). A base without one (the pymunk hand as a model): the residual is fitted on the rows'
    ROW_FEATURES and corrects the predicted positions; over a rollout the corrections add up (they
    do not feed back into the simulator's state).

    `start_episode(row)` begins an episode (its first state: a model's context) with nothing
    learnt; `observe(prev_row, action, row)` learns from one applied step. It lives for one run:
    it is not saved. `kind`, `features`, `layout` and the learned model's `regressor`, `norm`
    and `context` are the base's.
    """

    def __init__(self, base, settings: AdaptSettings | None = None):
        layout = base.layout
        if layout.action_dim != ACTION_DIM:
            raise InputError("adapt", None, f"online adaptation corrects the two-finger T42 so far; this model is "
                                            f"of a hand of {layout.fingers} fingers")
        self.base = base
        self.residual = residual_for(base, settings)
        self.kind = base.kind
        self.layout = layout
        self.features = list(base.features)
        self.fast = StepPredictor.is_fast(base)
        self._width = layout.state_dim
        index = {c: i for i, c in enumerate(layout.columns)}
        if self.fast:
            self.context = list(getattr(base, "context", None) or [])
            self.regressor, self.norm = base.regressor, base.norm
            self._cidx = [index[c] for c in self.context]
            self.fidx = np.array([index[f] for f in self.features])
            self._angles = [j for j, f in enumerate(self.features) if f == "angle"]
        else:
            self.context = []
            self.aidx = np.array([COLUMN_INDEX[f] for f in ROW_FEATURES])
        caps = base.capabilities
        self.capabilities = caps | {Capability.STEP_CORRECTION} if Capability.FEATURE_STEP in caps else caps
        self.start_episode(None)

    @property
    def theta(self) -> np.ndarray:
        """The correction's coefficients now: (k + 3, k), next features += [f, u, 1] theta."""
        return self.residual.theta

    @property
    def last_failures(self) -> list:
        """The base's failures of its last call (the pymunk hand's)."""
        return self.base.last_failures

    # ---- learning

    def start_episode(self, row) -> None:
        """A new episode from `row`, its first state (the context of a model that uses one): the
        residual forgets everything."""
        self.residual.reset()
        self.episode_start = None if row is None else np.asarray(row, dtype=float).reshape(1, -1)
        self.ctx = None
        if self.fast and self.context and row is not None:
            self.ctx = self.episode_start[:, self._cidx]

    def observe(self, prev_row, action, row) -> None:
        """One applied step: `action` from `prev_row` led to `row`. Teaches the residual the base's
        error on it; steps with unseen features (a lost camera frame) are skipped."""
        prev = np.asarray(prev_row, dtype=float)
        new = np.asarray(row, dtype=float)
        a = np.asarray(action, dtype=float).reshape(1, ACTION_DIM)
        if self.fast:
            f = prev[self.fidx][None, :]
            if not np.isfinite(f).all():
                return
            base = self.base.predict_features(f, a, self.ctx)[0]
            self.residual.update(f[0], a[0], base, new[self.fidx])
            return
        if not np.isfinite(prev[self.aidx]).all():
            return
        base = self.base.predict(prev[None, :STATE_DIM], a, self.episode_start)[0]
        self.residual.update(prev[self.aidx], a[0], base[self.aidx], new[self.aidx])

    # ---- the feature-space step (a learned base)

    def predict_features(self, feats: np.ndarray, actions: np.ndarray, ctx: np.ndarray | None = None,
                         with_std: bool = False):
        """The base's step in feature space plus the correction: (B, k) -> (B, k) (and its std)."""
        if with_std:
            mu, sd = self.base.predict_features(feats, actions, ctx, with_std=True)
            return mu + self.residual.correction(feats, actions), sd
        return self.base.predict_features(feats, actions, ctx) + self.residual.correction(feats, actions)

    def predict_member_features(self, feats: np.ndarray, actions: np.ndarray,
                                ctx: np.ndarray | None = None) -> np.ndarray:
        """Every ensemble member's step (M, B, k), each corrected alike."""
        return self.base.predict_member_features(feats, actions, ctx) + self.residual.correction(feats, actions)

    def step_jacobian(self, feats: np.ndarray, action: np.ndarray, ctx: np.ndarray | None = None,
                      members: bool = False):
        """The base's `step_jacobian` with the correction: next features, d next / d features,
        d next / d action (per member with `members`)."""
        nxt, A, B = self.base.step_jacobian(feats, action, ctx, members=members)
        t, k = self.residual.theta, len(self.features)
        nxt = nxt + feats @ t[:k] + action @ t[k:k + ACTION_DIM] + t[-1]
        return nxt, A + t[:k].T, B + t[k:k + ACTION_DIM].T

    def to_casadi(self, kind: str = "SX"):
        """The corrected step as a CasADi Function (features, action[, context]) -> next features,
        with the coefficients as they are now."""
        import casadi as ca

        step = self.base.to_casadi(kind)
        k, c = len(self.features), len(self.context)
        sym = {"SX": ca.SX, "MX": ca.MX}[kind]
        f, u = sym.sym("features", k), sym.sym("action", ACTION_DIM)
        ctx = sym.sym("context", c) if c else None
        base = step(f, u, ctx) if c else step(f, u)
        nxt = base + ca.mtimes(ca.DM(self.residual.theta).T, ca.vertcat(f, u, 1))
        return ca.Function("corrected_step", [f, u] + ([ctx] if c else []), [nxt])

    # ---- rows

    def _corrected_rows(self, out: np.ndarray, rows: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """`out`, the base's next rows from `rows` under `actions`, with the correction added."""
        if self.fast:
            out[:, self.fidx] += self.residual.correction(rows[:, self.fidx], actions)
            for j in self._angles:
                out[:, self.fidx[j]] = wrap_angle(out[:, self.fidx[j]])
        else:
            c = self.residual.correction(rows[:, self.aidx], actions)
            ix, iy = self.residual.pos
            out[:, [_X, _Y]] += c[:, [ix, iy]]
        return out

    def predict(self, states, actions, episode_start=None) -> np.ndarray:
        s = checked_rows(states, width=self._width)
        a = checked_actions(actions, len(s))
        return self._corrected_rows(self.base.predict(s, a, episode_start), s, a)

    def predict_dist(self, states, actions, episode_start=None) -> tuple[np.ndarray, np.ndarray]:
        """The base's mean rows, corrected, and its std rows."""
        require(self, Capability.STEP_UNCERTAINTY)
        s = checked_rows(states, width=self._width)
        a = checked_actions(actions, len(s))
        mean, std = self.base.predict_dist(s, a, episode_start)
        return self._corrected_rows(mean, s, a), std

    def rollout_batch(self, starts, actions, episode_start=None) -> np.ndarray:
        """(B, 13) starts, (B, H, 2) actions -> (B, H + 1, 13)."""
        s = checked_rows(starts, width=self._width)
        a = np.asarray(actions, dtype=float)
        if a.ndim != 3 or a.shape[0] != len(s) or a.shape[2] != ACTION_DIM:
            raise InputError("actions", None, f"expected shape ({len(s)}, H, {ACTION_DIM}), got {a.shape}")
        if self.fast:  # one corrected step after another
            out = np.empty((len(s), a.shape[1] + 1, s.shape[1]))
            out[:, 0] = s
            for t in range(a.shape[1]):
                out[:, t + 1] = self.predict(out[:, t], a[:, t], episode_start)
            return out
        traj = self.base.rollout_batch(s, a, episode_start)
        c = [self.residual.correction(traj[:, t, :STATE_DIM][:, self.aidx], a[:, t]) for t in range(a.shape[1])]
        if c:
            ix, iy = self.residual.pos
            steps = np.stack(c, axis=1)[:, :, [ix, iy]]
            traj[:, 1:, _X] += np.cumsum(steps[:, :, 0], axis=1)
            traj[:, 1:, _Y] += np.cumsum(steps[:, :, 1], axis=1)
        return traj

    def rollout(self, start_state, actions, episode_start=None) -> np.ndarray:
        """(13,) start, (H, 2) actions -> (H + 1, 13) rows, the start first."""
        a = checked_actions(actions)
        return self.rollout_batch(checked_rows(start_state, width=self._width)[:1], a[None], episode_start)[0]

    def rollout_dist(self, starts, actions, episode_start=None, **options) -> RolloutDistribution:
        """The base's distribution along the rollouts (`options` its own), about the corrected mean:
        its mean rows are `rollout_batch`'s and its samples move with them; its covariance is the
        base's (the correction is taken as known)."""
        require(self, Capability.ROLLOUT_UNCERTAINTY)
        dist = self.base.rollout_dist(starts, actions, episode_start, **options)
        mean = self.rollout_batch(starts, actions, episode_start)
        samples = dist.samples
        if samples is not None:
            cols = [self.layout.columns.index(f) for f in dist.features]
            samples = samples + (mean[:, :, cols] - dist.mean[:, :, cols])[:, None]
        return replace(dist, mean=mean, samples=samples)

    def save(self, path) -> None:
        raise InputError("model", None, "an online correction lives for one run and is not saved; save its base")


class AdaptiveController:
    """A controller built on an `OnlineCorrectedModel`, told every applied step.

    The runner calls `observe(prev_row, action, row)` after every applied step; the corrected
    model learns from it, and the controller, which predicts with that model, uses the
    correction from its next step on. `adaptation` gives the figures (updates,
    re-identifications, mean one-step position error before and after the correction).
    """

    def __init__(self, controller, model: OnlineCorrectedModel):
        if getattr(controller, "predictor", None) is None:
            raise InputError("controller", "adapt", f"{controller.name} predicts nothing: there is no model to adapt")
        self.inner = controller
        self.name = controller.name
        self.model = model

    @classmethod
    def build(cls, make, model, settings: AdaptSettings | None = None) -> "AdaptiveController":
        """`make(model)` (a controller on the model it is given) on `model` corrected online."""
        corrected = OnlineCorrectedModel(model, settings)
        return cls(make(corrected), corrected)

    @property
    def residual(self) -> OnlineResidual:
        return self.model.residual

    def reset(self, row, episode_start=None) -> None:
        self.model.start_episode(episode_start if episode_start is not None else row)
        self.inner.reset(row, episode_start)

    def act(self, row, step: int):
        return self.inner.act(row, step)

    def observe(self, prev_row, action, row) -> None:
        self.model.observe(prev_row, action, row)

    @property
    def adaptation(self) -> dict:
        return self.residual.stats()

    def __getattr__(self, name):
        # solves, failures, recoveries... of the wrapped controller
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)
