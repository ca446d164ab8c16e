"""The "knn" regressor (`KNNRegressor`): a distance-weighted k-NN mean on the normalised arrays a
`LearnedModel` hands it, the neighbours' weighted std as its one-step uncertainty.
"""

from __future__ import annotations

import numpy as np

from handplan.dynamics.neighbours import TreeRegressor, report_progress, training_arrays
from handplan.dynamics.regressor import ProgressFn, register_regressor
from handplan.dynamics.uncertainty import Capability

__all__ = ["KNNRegressor"]


@register_regressor("knn")
class KNNRegressor(TreeRegressor):
    """Distance-weighted k-NN regression (weights 1/distance).

    predict_dist std: the neighbours' weighted standard deviation about the
    weighted mean (the spread of the data near the query, not a posterior):
    a one-step uncertainty, with no rule to carry it through a rollout.
    """

    capabilities = frozenset({Capability.STEP_UNCERTAINTY})
    propagation = None

    def __init__(self, k: int = 10):
        self.k = int(k)
        if self.k < 1:
            raise ValueError("k must be >= 1")
        self.tree_ = None

    def fit(self, X, Y, *, seed: int = 0, progress: ProgressFn | None = None) -> "KNNRegressor":
        X, Y = training_arrays(X, Y)
        self._set_data(X, Y)
        report_progress(progress, 1, 1)
        return self

    def _predict_dist(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = min(self.k, len(self.X_))
        dist, idx = self.tree_.query(Q, k=k)
        dist, idx = dist.reshape(len(Q), k), idx.reshape(len(Q), k)
        w = 1.0 / np.maximum(dist, 1e-12)
        w /= w.sum(axis=1, keepdims=True)
        Yn = self.Y_[idx]                                  # (B, k, m)
        mean = np.einsum("bk,bkm->bm", w, Yn)
        var = np.einsum("bk,bkm->bm", w, (Yn - mean[:, None, :]) ** 2)
        return mean, np.sqrt(var)

    def config(self) -> dict:
        cfg = {"k": self.k}
        if self.tree_ is not None:
            cfg.update(d_in=self.d_in, d_out=self.d_out)
        return cfg

    def arrays(self) -> dict[str, np.ndarray]:
        self._check_fitted()
        return {"X": self.X_, "Y": self.Y_}

    @classmethod
    def from_saved(cls, config: dict, arrays: dict[str, np.ndarray]) -> "KNNRegressor":
        reg = cls(k=config["k"])
        reg._set_data(*training_arrays(arrays["X"], arrays["Y"]))
        return reg
