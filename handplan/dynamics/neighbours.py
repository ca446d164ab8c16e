"""What the local regressors share: they keep the whole training set and answer each query from
its neighbours in it.

`TreeRegressor` holds the checked training arrays (normalised, as a
`LearnedModel` hands them: see `handplan.dynamics.regressor`) and their
`scipy.spatial.cKDTree`, rebuilt on load with fixed parameters so that a
loaded regressor answers exactly as the fitted one; `predict_dist` returns
NaN rows for non-finite queries. `one_blas_thread` runs a call with BLAS
on one thread (all the products here are small).
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.spatial import cKDTree

from handplan.dynamics.regressor import ProgressFn

QUERY_CHUNK = 64  # queries per stacked GP solve (bounds memory for large batches)


def kdtree(X: np.ndarray) -> cKDTree:
    # fixed build parameters: a rebuilt tree answers queries exactly as the original
    return cKDTree(X, leafsize=16, balanced_tree=False, compact_nodes=True)


def training_arrays(X, Y) -> tuple[np.ndarray, np.ndarray]:
    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    if Y.ndim == 1:
        Y = Y[:, None]
    if X.ndim != 2 or Y.ndim != 2 or len(X) != len(Y):
        raise ValueError(f"expected X (N, d_in) and Y (N, d_out), got {X.shape} and {Y.shape}")
    if len(X) < 2:
        raise ValueError("need at least 2 training points")
    if not (np.isfinite(X).all() and np.isfinite(Y).all()):
        raise ValueError("X and Y must be finite")
    return X, Y


def query_array(X, d_in: int) -> np.ndarray:
    Q = np.asarray(X, dtype=np.float64)
    if Q.ndim == 1:
        Q = Q[None]
    if Q.ndim != 2 or Q.shape[1] != d_in:
        raise ValueError(f"expected queries of shape (B, {d_in}), got {Q.shape}")
    return np.ascontiguousarray(Q)


_BLAS = None


def one_blas_thread(method):
    """Run `method` with BLAS limited to one thread.

    Every product here is small (100 x 100 GP blocks, a 1000 x 1000 kernel
    times a thin block): threads gain nothing, and on a busy machine their
    synchronisation made fits and predictions 5-40x slower than one thread.
    The limit is process-wide for the duration of the call.
    """
    @functools.wraps(method)
    def wrapper(*args, **kwargs):
        global _BLAS
        if _BLAS is None:
            try:
                from threadpoolctl import ThreadpoolController
                _BLAS = ThreadpoolController()
            except ImportError:  # threadpoolctl comes with scikit-learn; without it, leave BLAS alone
                _BLAS = False
        if _BLAS is False:
            return method(*args, **kwargs)
        with _BLAS.limit(limits=1, user_api="blas"):
            return method(*args, **kwargs)

    return wrapper


def report_progress(progress: ProgressFn | None, done: int, total: int) -> None:
    if progress is not None:
        progress(done, total)



class TreeRegressor:
    """Common state: the training arrays and their KD-tree."""

    name = "?"

    def _set_data(self, X: np.ndarray, Y: np.ndarray) -> None:
        self.X_, self.Y_ = X, Y
        self.tree_ = kdtree(X)

    def _check_fitted(self) -> None:
        if getattr(self, "tree_", None) is None:
            raise RuntimeError(f"{type(self).__name__} is not fitted")

    @property
    def d_in(self) -> int:
        return self.X_.shape[1]

    @property
    def d_out(self) -> int:
        return self.Y_.shape[1]

    def predict(self, X: np.ndarray) -> np.ndarray:
        """(B, d_in) -> (B, d_out) mean prediction."""
        return self.predict_dist(X)[0]

    @one_blas_thread
    def predict_dist(self, X) -> tuple[np.ndarray, np.ndarray]:
        """(B, d_in) -> mean (B, d_out), std (B, d_out); rows with a non-finite input come back NaN."""
        self._check_fitted()
        Q = query_array(X, self.d_in)
        ok = np.isfinite(Q).all(axis=1)
        if ok.all():
            return self._predict_dist(Q)
        mean = np.full((len(Q), self.d_out), np.nan)
        std = np.full((len(Q), self.d_out), np.nan)
        if ok.any():
            mean[ok], std[ok] = self._predict_dist(Q[ok])
        return mean, std
