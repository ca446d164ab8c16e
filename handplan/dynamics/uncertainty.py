"""What a transition model declares it can do, and its predictive distribution through a rollout.

Every model steps (`predict`), rolls out (`rollout`, `rollout_batch`) and
names its `features`. What it can do beyond the mean it declares in
`capabilities`, a frozenset of `Capability`; callers ask the declaration
(`model.capabilities`, `require`), never probe with `hasattr`:

- `FEATURE_STEP`: `predict_features`, the one step in the model's own
  feature space (learned models; the planners' and controllers' fast path);
- `STEP_UNCERTAINTY`: `predict_dist`, one step's mean and std rows;
- `ROLLOUT_UNCERTAINTY`: `rollout_dist`, a `RolloutDistribution` through a
  rollout (an NN ensemble: its members' rollouts; the GP kinds: moment
  matching through the GP);
- `CASADI`: `to_casadi`, a CasADi Function of the same step (the CasADi MPC);
- `JACOBIAN`: `step_jacobian`, the same step (no box clip, as `to_casadi`) and its Jacobian in
  numpy, for the mean and for each ensemble member (a ReLU net is piecewise linear: its Jacobian
  is the product of its weight matrices masked by the active units; the MPC's fast path).
- `STEP_CORRECTION`: a model that is its `base` plus a correction affine in
  [features, action, 1] whose coefficients `theta` ((k + 3) x k) change while
  it runs (the online residual, `handplan.control.adaptation`); a caller that
  builds the step once (the CasADi MPC) takes `base` and passes `theta` anew.

The simulator is deterministic and declares none of them; a planner that
wants a distribution from any model takes `RolloutDistribution.point` of its
rollout (zero covariance: today's behaviour).

Calibration on real data: a position region of probability p of a 2-D
Gaussian N(mu, C) holds the points whose squared Mahalanobis distance
d2 = (z - mu)^T C^-1 (z - mu) is at most `chi2_2(p) = -2 ln(1 - p)`;
`region_scores` gives d2 and log det C of each scored step, from which
coverage and the negative log-likelihood follow for any variance scale s
(C -> s C: d2 / s, log det + 2 ln s).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace

import numpy as np

from handplan.errors import InputError
from handplan.layout import COLUMN_INDEX

#: added to a position covariance (mm^2) before it is inverted: a start known exactly has none
POSITION_JITTER = 1e-6
_LOG_2PI = float(np.log(2.0 * np.pi))


class Capability(enum.Enum):
    FEATURE_STEP = "one-step prediction in its own feature space (predict_features)"
    STEP_UNCERTAINTY = "one-step predictive uncertainty (predict_dist)"
    ROLLOUT_UNCERTAINTY = "predictive distribution through a rollout (rollout_dist)"
    CASADI = "differentiable CasADi form of its step (to_casadi)"
    JACOBIAN = "numpy Jacobian of its step, of the mean and of each member (step_jacobian)"
    STEP_CORRECTION = "a correction [features, action, 1] theta of its base's step, learnt as it runs (base, theta)"


NONE: frozenset = frozenset()


class CapabilityError(InputError):
    """A model was asked for something it does not declare."""


def model_kind(model) -> str:
    """How a message names a model: its kind, with its regressor's name for a learned one."""
    kind = getattr(model, "kind", type(model).__name__)
    reg = getattr(getattr(model, "regressor", None), "name", None)
    return f"{kind} ({reg})" if reg else str(kind)


def require(model, capability: Capability, hint: str = "") -> None:
    """Raise a `CapabilityError` naming the model and what it lacks unless it declares `capability`."""
    if capability not in model.capabilities:
        raise CapabilityError("model", None, f"a {model_kind(model)} model has no {capability.value}"
                                             + (f": {hint}" if hint else ""))


def chi2_2(p: float) -> float:
    """The p-quantile of a chi-square with 2 degrees of freedom: a 2-D Gaussian's p-region boundary."""
    return float(-2.0 * np.log1p(-p))


@dataclass(frozen=True)
class RolloutDistribution:
    """A predictive distribution along B rollouts of H steps.

    mean:     (B, H + 1, 13) rows: exactly the model's `rollout_batch` (NaN where unmodelled)
    features: the k modelled state columns `cov` and `samples` are over
    cov:      (B, H + 1, k, k) covariance of the modelled columns per step (zero at the start), in
              the columns' units (mm, mm^2 for positions), the model's variance scale applied
    samples:  (B, P, H + 1, k) the particles the spread came from (an ensemble's member rollouts),
              or None (moment matching, or a deterministic model)
    aleatoric: whether `cov` includes the noise of the data (the GP's noise variance); an ensemble's
              spread is epistemic only (its nets predict no variance)
    """

    mean: np.ndarray
    features: tuple
    cov: np.ndarray
    samples: np.ndarray | None = None
    aleatoric: bool = False

    @classmethod
    def point(cls, rows: np.ndarray, features) -> "RolloutDistribution":
        """A deterministic model's rollout rows (B, H + 1, 13) as a distribution of zero covariance."""
        rows = np.asarray(rows, dtype=float)
        k = len(features)
        return cls(rows, tuple(features), np.zeros(rows.shape[:2] + (k, k)))

    def scaled(self, scale: float) -> "RolloutDistribution":
        """The same distribution with its covariance multiplied by `scale` (samples spread about the
        mean path by sqrt(scale))."""
        samples = None if self.samples is None else (
            self._feature_means()[:, None] + np.sqrt(scale) * (self.samples - self._feature_means()[:, None]))
        return replace(self, cov=self.cov * scale, samples=samples)

    def _feature_means(self) -> np.ndarray:
        return self.mean[..., [COLUMN_INDEX[f] for f in self.features]]

    def position_cov(self) -> np.ndarray:
        """(B, H + 1, 2, 2) covariance of the object position (x, y)."""
        if "x" not in self.features or "y" not in self.features:
            raise InputError("model", "features", "the model does not predict the object position (x, y)")
        ix, iy = self.features.index("x"), self.features.index("y")
        return self.cov[..., [ix, iy], :][..., :, [ix, iy]]


def region_scores(pred: np.ndarray, cov: np.ndarray, real: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared Mahalanobis distances (B, H) of the real positions (B, H, 2) from the predicted
    Gaussians (pred (B, H, 2), cov (B, H, 2, 2)) and the log determinants (B, H) of those
    covariances (after `POSITION_JITTER`); NaN where the real position is missing, +inf where the
    prediction is not finite."""
    c = cov + POSITION_JITTER * np.eye(2)
    a, b, d = c[..., 0, 0], c[..., 0, 1], c[..., 1, 1]
    det = a * d - b * b
    r = real - pred
    with np.errstate(invalid="ignore", divide="ignore"):
        d2 = (d * r[..., 0] ** 2 - 2 * b * r[..., 0] * r[..., 1] + a * r[..., 1] ** 2) / det
        logdet = np.log(det)
    lost = ~(np.isfinite(pred).all(axis=-1) & np.isfinite(c).all(axis=(-2, -1)) & (det > 0))
    d2 = np.where(lost, np.inf, d2)
    logdet = np.where(lost, np.inf, logdet)
    missing = ~np.isfinite(real).all(axis=-1)
    return np.where(missing, np.nan, d2), np.where(missing, np.nan, logdet)


def window_coverage(d2: np.ndarray, p: float, scale: float = 1.0) -> float:
    """The share of a window's scored steps (d2 (n,), NaN not scored) inside the p-region of the
    covariance scaled by `scale`; NaN when no step is scored."""
    d2 = d2[~np.isnan(d2)]
    return float(np.mean(d2 / scale <= chi2_2(p))) if len(d2) else float("nan")


def window_nll(d2: np.ndarray, logdet: np.ndarray, scale: float = 1.0) -> float:
    """A window's mean negative log-likelihood (nats per step) of the real positions under the
    position Gaussians (units mm), the covariance scaled by `scale`; NaN when no step is scored."""
    keep = ~np.isnan(d2)
    if not keep.any():
        return float("nan")
    return float(np.mean(_LOG_2PI + 0.5 * (logdet[keep] + 2.0 * np.log(scale)) + 0.5 * d2[keep] / scale))


def fit_variance_scale(windows_d2, level: float = 0.9) -> float:
    """The variance scale s under which a `level` share of the scored steps of `windows_d2` (arrays
    of d2, NaN not scored; infinite for a lost prediction) lies inside the `level` position
    region: s = quantile(d2, level) / chi2_2(level).

    A region rather than the likelihood: on the real paths the errors are heavy-tailed, and the
    maximum-likelihood scale (mean d2 / 2) is set by the worst rollouts (zero-shot over the blue
    objects it put 94 % of the positions inside the 50 % region); a planner's chance constraint
    asks for the tail region to hold."""
    d2 = np.concatenate([np.asarray(d, dtype=float)[~np.isnan(d)] for d in windows_d2]) if len(windows_d2) \
        else np.empty(0)
    if not len(d2):
        raise InputError("calibration", None, "no scored rollout to fit a variance scale on")
    s = float(np.quantile(d2, level, method="inverted_cdf")) / chi2_2(level)
    if not (np.isfinite(s) and s > 0):
        raise InputError("calibration", None, f"no finite variance scale: over {100 * (1 - level):.0f} % of the "
                                              "scored positions were predicted with no spread or were lost")
    return s
