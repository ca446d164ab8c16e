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

A calibration (`VarianceCalibration`) multiplies the covariance of step t of
a rollout (t = 1..H steps after its start) by a * t^b: the model's
covariance and the real errors need not grow alike with the horizon (b = 0
is one scale for every step). `fit_variance_calibration` picks b and how a
is fitted leave-one-object-out (never from the object scored) and fits a.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace
from typing import Mapping, Sequence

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

    def scaled(self, scale) -> "RolloutDistribution":
        """The same distribution with its covariance multiplied by `scale`, one number or one per step
        ((H + 1,), as `VarianceCalibration.factors` gives), samples spread about the mean path by
        its square root."""
        f = np.asarray(scale, dtype=float)
        if f.ndim not in (0, 1) or (f.ndim == 1 and len(f) != self.cov.shape[1]):
            raise InputError("calibration", None, f"expected one scale or {self.cov.shape[1]} (one per step), "
                                                  f"got shape {f.shape}")
        per_step = f.reshape(-1, 1, 1) if f.ndim else f
        samples = None if self.samples is None else (
            self._feature_means()[:, None]
            + np.sqrt(f).reshape(-1, 1) * (self.samples - self._feature_means()[:, None]))
        return replace(self, cov=self.cov * per_step, samples=samples)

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


def _window_scale(d2: np.ndarray, scale) -> np.ndarray:
    """`scale` as one factor per step of a window's d2: a number, a `VarianceCalibration` (step t of
    the window is d2[t - 1]) or an array like d2."""
    if isinstance(scale, VarianceCalibration):
        return scale.factors(len(d2))[1:]
    return np.broadcast_to(np.asarray(scale, dtype=float), d2.shape)


def window_coverage(d2: np.ndarray, p: float, scale=1.0) -> float:
    """The share of a window's scored steps (d2 (n,) of steps 1..n, NaN not scored) inside the
    p-region of the covariance scaled by `scale` (a number, a `VarianceCalibration` or one factor
    per step); NaN when no step is scored."""
    keep = ~np.isnan(d2)
    return float(np.mean(d2[keep] / _window_scale(d2, scale)[keep] <= chi2_2(p))) if keep.any() else float("nan")


def window_nll(d2: np.ndarray, logdet: np.ndarray, scale=1.0) -> float:
    """A window's mean negative log-likelihood (nats per step) of the real positions under the
    position Gaussians (units mm), the covariance scaled by `scale` (as `window_coverage`); NaN
    when no step is scored."""
    keep = ~np.isnan(d2)
    if not keep.any():
        return float("nan")
    s = _window_scale(d2, scale)[keep]
    return float(np.mean(_LOG_2PI + 0.5 * (logdet[keep] + 2.0 * np.log(s)) + 0.5 * d2[keep] / s))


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


#: the exponents b of a * t^b a calibration chooses among, and how it may fit a
CALIBRATION_EXPONENTS = (-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0)
CALIBRATION_ESTIMATORS = ("pooled", "median")
#: the coverage of the 90 % region a calibration aims to keep on every object
COVERAGE_BAND = (0.85, 0.95)


@dataclass(frozen=True)
class VarianceCalibration:
    """The covariance of step t of a rollout (t = 1..H after its start) multiplied by
    `scale` * t^`exponent`; the start (t = 0) has no covariance to scale. Stored in a model file's
    info as `variance_scale` and `variance_exponent` (absent: 1 and 0, no calibration)."""

    scale: float = 1.0
    exponent: float = 0.0

    def __post_init__(self):
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise InputError("calibration", "variance_scale", f"expected a positive number, got {self.scale!r}")
        if not np.isfinite(self.exponent):
            raise InputError("calibration", "variance_exponent", f"expected a finite number, got {self.exponent!r}")

    @property
    def identity(self) -> bool:
        return self.scale == 1.0 and self.exponent == 0.0

    def at(self, t) -> np.ndarray:
        """The factors of steps `t` (an array; t < 1 counts as 1)."""
        return self.scale * np.maximum(np.asarray(t, dtype=float), 1.0) ** self.exponent

    def factor(self, t: float) -> float:
        """The factor of step t (t < 1 counts as 1)."""
        return float(self.at(t))

    def factors(self, steps: int) -> np.ndarray:
        """(steps + 1,) the factors of steps 0..steps (step 0 as step 1)."""
        return self.at(np.arange(steps + 1))

    def info(self) -> dict:
        """The model-file info entries that store it."""
        return {"variance_scale": float(self.scale), "variance_exponent": float(self.exponent)}

    def __str__(self) -> str:
        return f"{self.scale:.4g}" + (f" x t^{self.exponent:g}" if self.exponent else "")


@dataclass(frozen=True)
class CalibrationChoice:
    """What `fit_variance_calibration` chose: the calibration, how its scale was fitted, and how
    each candidate (exponent, estimator) scored leave-one-group-out: (object, bucket) cells whose
    90 % region held within `COVERAGE_BAND`, of `cells`, and the mean over groups of the median
    window NLL (nats per step)."""

    calibration: VarianceCalibration
    estimator: str
    in_band: int
    cells: int
    nll: float
    candidates: tuple = ()  # ((exponent, estimator, in_band, nll), ...)

    def summary(self) -> dict:
        return {**self.calibration.info(), "estimator": self.estimator, "in_band": self.in_band,
                "cells": self.cells, "nll": self.nll}


@dataclass
class _Group:
    """One object's scored steps, flattened over its windows."""

    d2: np.ndarray
    logdet: np.ndarray
    t: np.ndarray
    window: np.ndarray  # the step's window (0..W-1)
    cell: np.ndarray  # per window, its bucket's index among the group's buckets
    cells: int

    @classmethod
    def of(cls, buckets: Mapping) -> "_Group":
        d2, ld, t, win, cell = [], [], [], [], []
        for c, windows in enumerate(buckets.values()):
            for w_d2, w_ld in windows:
                w_d2, w_ld = np.asarray(w_d2, dtype=float), np.asarray(w_ld, dtype=float)
                keep = ~np.isnan(w_d2)
                if not keep.any():
                    continue
                d2.append(w_d2[keep])
                ld.append(w_ld[keep])
                t.append(np.arange(1, len(w_d2) + 1, dtype=float)[keep])
                win.append(np.full(keep.sum(), len(cell)))
                cell.append(c)
        if not d2:
            return cls(*(np.empty(0) for _ in range(4)), np.empty(0, int), 0)
        return cls(np.concatenate(d2), np.concatenate(ld), np.concatenate(t), np.concatenate(win),
                   np.array(cell), len(buckets))

    def normalised(self, exponent: float) -> np.ndarray:
        """d2 / t^exponent: what a scale of the form a * t^exponent divides."""
        return self.d2 / self.t ** exponent

    def scores(self, cal: VarianceCalibration, level: float, band) -> tuple[int, float]:
        """(bucket cells whose mean window coverage of the `level` region lies in `band`, the median
        window NLL)."""
        f = cal.at(self.t)
        n = np.bincount(self.window, minlength=len(self.cell))
        inside = np.bincount(self.window, weights=self.d2 / f <= chi2_2(level), minlength=len(self.cell)) / n
        nll = np.bincount(self.window, weights=_LOG_2PI + 0.5 * (self.logdet + 2.0 * np.log(f)) + 0.5 * self.d2 / f,
                          minlength=len(self.cell)) / n
        held = sum(band[0] <= np.mean(inside[self.cell == c]) <= band[1]
                   for c in range(self.cells) if (self.cell == c).any())
        return int(held), float(np.median(nll))


def _fit_scale(groups: Sequence[_Group], exponent: float, estimator: str, level: float) -> float:
    """a of a * t^exponent under which the `level` region holds: on the pooled steps of `groups`, or
    the median over the groups of each one's own (their geometric median)."""
    q = chi2_2(level)
    if estimator == "pooled":
        s = float(np.quantile(np.concatenate([g.normalised(exponent) for g in groups]), level,
                              method="inverted_cdf")) / q
    elif estimator == "median":
        own = [float(np.quantile(g.normalised(exponent), level, method="inverted_cdf")) / q for g in groups]
        s = float(np.exp(np.median(np.log(own)))) if all(np.isfinite(own)) and min(own) > 0 else float("nan")
    else:
        raise InputError("calibration", "estimator", f"expected one of {', '.join(CALIBRATION_ESTIMATORS)}, "
                                                     f"got {estimator!r}")
    if not (np.isfinite(s) and s > 0):
        raise InputError("calibration", None, f"no finite variance scale: over {100 * (1 - level):.0f} % of the "
                                              "scored positions were predicted with no spread or were lost")
    return s


def fit_variance_calibration(groups: Mapping[str, Mapping], level: float = 0.9,
                             exponents: Sequence[float] = CALIBRATION_EXPONENTS,
                             estimators: Sequence[str] = CALIBRATION_ESTIMATORS,
                             band: tuple = COVERAGE_BAND, tolerance: int = 1) -> CalibrationChoice:
    """The calibration a * t^b of the windows of `groups` ({object: {bucket: [(d2, logdet), ...]}},
    each window's arrays over its steps 1..n, NaN not scored), chosen leave-one-group-out.

    Every candidate (b of `exponents`, and a fitted by an estimator of `estimators`: "pooled", the
    `level` share of all the groups' steps inside the region, or "median", the median over the
    groups of each group's own scale, which one group unlike the rest does not pull) is fitted on
    all groups but one and scored on that one, each group in turn. Among the candidates keeping
    within `tolerance` of the most (group, bucket) cells' `level` coverage within `band`, the one
    of the lowest NLL wins (one cell more or less is within the noise of a few objects; the NLL
    then tells apart forms the coverage cannot). Its a is then fitted on every group. The scored group never picks its own calibration: to calibrate object X
    zero-shot, call this without X. With a single group there is nothing to leave out: one scale,
    pooled (b = 0)."""
    gs = {name: _Group.of(buckets) for name, buckets in groups.items()}
    gs = {name: g for name, g in gs.items() if len(g.d2)}
    if not gs:
        raise InputError("calibration", None, "no scored rollout to fit a variance calibration on")
    if len(gs) == 1:
        g = next(iter(gs.values()))
        cal = VarianceCalibration(_fit_scale([g], 0.0, "pooled", level))
        held, nll = g.scores(cal, level, band)
        return CalibrationChoice(cal, "pooled", held, g.cells, nll)
    rows = []
    for b in exponents:
        for est in estimators:
            held, nlls = 0, []
            for name, g in gs.items():
                rest = [o for n, o in gs.items() if n != name]
                h, nll = g.scores(VarianceCalibration(_fit_scale(rest, b, est, level), b), level, band)
                held += h
                nlls.append(nll)
            rows.append((float(b), est, held, float(np.mean(nlls))))
    most = max(r[2] for r in rows)
    b, est, held, nll = min((r for r in rows if r[2] >= most - tolerance), key=lambda r: (r[3], -r[2]))
    cal = VarianceCalibration(_fit_scale(list(gs.values()), b, est, level), b)
    return CalibrationChoice(cal, est, held, sum(g.cells for g in gs.values()), nll, tuple(rows))
