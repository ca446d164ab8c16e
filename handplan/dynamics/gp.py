"""Local Gaussian-process regressors: "gp" (the reference method) and "local_gp".

Both work on the normalised arrays a `LearnedModel` hands them (see
`handplan.dynamics.regressor`) and keep the whole training set: prediction
is local, around each query, through a KD-tree that is rebuilt on load
(`handplan.dynamics.neighbours`; saved state is X, Y and the learned
hyperparameters). The GP itself (one ARD squared-exponential GP per output
on the query's K2 neighbours, its moments under a Gaussian input, the
hyperparameters' fit) is `handplan.dynamics.ard_gp`; the diffusion map is
`handplan.dynamics.diffusion`; the k-NN regressor is `handplan.dynamics.knn`.

"gp" (`ManifoldGPRegressor`), the reference method (Sintov et al.)
--------------------------------------------------------------------
For a query x:

1. a K1 = 1000 point neighbourhood from the KD-tree (below);
2. a diffusion map of those points to `embed_dim` = 3 coordinates
   (Gaussian kernel, bandwidth eps = median pairwise squared distance of the
   neighbourhood, symmetric normalisation, diffusion time t = 1);
3. the query embedded by the Nystrom extension of that map, and the K2 = 100
   neighbourhood points closest to it on the manifold;
4. GP regression (mean and variance) on those K2 points with an ARD
   squared-exponential kernel on the normalised input space, hyperparameters
   learned once in `fit`.

Shared neighbourhoods. Steps 1-2 are the expensive part (a 1000 x 1000
kernel and its top eigenvectors, ~4 ms); steps 3-4 cost ~0.4 ms a query.
Queries share steps 1-2 when they share an *anchor*: one K1 set, one
diffusion map, then per query its own Nystrom embedding, own K2 and own GP
solve. The *shared columns* are discrete input columns (by default found in
`fit`: at most `max_levels` distinct training values, i.e. the action
columns of discrete-action data); a query's anchor is its other columns
(the state), and the anchor's K1 set is stratified over the L level
combinations of the shared columns: the ceil(K1 / L) training points nearest
to the anchor at each level (one KD-tree per level). So the 8 discrete
actions asked at one state share one K1 set that holds the state's nearest
points under every action, and one diffusion map. Because the K1 set is a
function of the query alone, a prediction never depends on the rest of the
batch: batch and one-by-one results are identical, not merely close, and
queries far apart simply have different anchors.
Coverage guard: a query whose own K2 nearest training points are not (at
least `min_coverage` of them) in its anchor's K1 set uses the reference
K1 set instead, its own K1 nearest points; so does every query when there
are no shared columns (continuous inputs, or `shared_columns=[]`).

"local_gp" (`LocalGPRegressor`): the K2 nearest training points in input
space and the same offline-learned ARD GP.

Hyperparameters are learned once in `fit` (`learn_ard` over
`n_hyper_neighbourhoods` = 20 neighbourhoods of random training points,
each built exactly as prediction builds them). `predict_dist` std includes
the learned noise variance unless `include_noise=False`; `predict_moments`
carries a Gaussian input through the query's local GP (`gp_moments`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handplan.dynamics.ard_gp import ARDHyper, gp_moments, gp_predict, learn_ard
from handplan.dynamics.diffusion import diffusion_map
from handplan.dynamics.neighbours import (QUERY_CHUNK, TreeRegressor, kdtree, one_blas_thread, query_array,
                                          report_progress, training_arrays)
from handplan.dynamics.regressor import ProgressFn, register_regressor
from handplan.dynamics.uncertainty import Capability

__all__ = ["ManifoldGPRegressor", "LocalGPRegressor", "Neighbourhoods"]


class _GPBase(TreeRegressor):
    """Offline-learned ARD GP on per-query neighbourhoods (`_neighbour_sets`)."""

    capabilities = frozenset({Capability.STEP_UNCERTAINTY, Capability.ROLLOUT_UNCERTAINTY})
    #: how a rollout carries the uncertainty: moment matching (`predict_moments`)
    propagation = "moments"
    #: the predictive variance includes the data's noise (aleatoric) unless include_noise=False
    aleatoric = property(lambda self: self.include_noise)

    @one_blas_thread
    def predict_moments(self, X, S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(B, d_in) input means, (B, d_in, d_in) input covariances (normalised units) -> output mean
        (B, d_out), output covariance (B, d_out, d_out), input-output cross-covariance
        (B, d_in, d_out) (`gp_moments` on each query's neighbourhood); NaN for a non-finite mean."""
        self._check_fitted()
        Q = query_array(X, self.d_in)
        S = np.asarray(S, dtype=np.float64).reshape(len(Q), self.d_in, self.d_in)
        ok = np.isfinite(Q).all(axis=1) & np.isfinite(S).all(axis=(1, 2))
        mean = np.full((len(Q), self.d_out), np.nan)
        cov = np.full((len(Q), self.d_out, self.d_out), np.nan)
        cross = np.full((len(Q), self.d_in, self.d_out), np.nan)
        if ok.any():
            J = self._neighbour_sets(Q[ok])
            mean[ok], cov[ok], cross[ok] = gp_moments(self.X_, self.Y_, J, Q[ok], S[ok], self.hyper_,
                                                      self.include_noise)
        return mean, cov, cross

    def _init_gp(self, k2: int, n_hyper_neighbourhoods: int, include_noise: bool) -> None:
        self.k2 = int(k2)
        self.n_hyper_neighbourhoods = int(n_hyper_neighbourhoods)
        self.include_noise = bool(include_noise)
        if self.k2 < 2 or self.n_hyper_neighbourhoods < 1:
            raise ValueError("need k2 >= 2 and n_hyper_neighbourhoods >= 1")
        self.tree_ = None
        self.hyper_ = None

    def _neighbour_sets(self, Q: np.ndarray) -> np.ndarray:
        """(B, d_in) queries -> (B, K2) training indices, each row sorted ascending."""
        raise NotImplementedError

    def _prepare(self, X: np.ndarray, seed: int) -> None:
        """Hook for settings derived from the training data, before hyperparameter learning."""

    @one_blas_thread
    def fit(self, X, Y, *, seed: int = 0, progress: ProgressFn | None = None):
        X, Y = training_arrays(X, Y)
        self._set_data(X, Y)
        self._prepare(X, seed)
        rng = np.random.default_rng(seed)
        M = min(self.n_hyper_neighbourhoods, len(X))
        picks = np.sort(rng.choice(len(X), size=M, replace=False))
        total = M + Y.shape[1]
        sets = []
        for i, j in enumerate(picks):
            sets.append(self._neighbour_sets(X[j:j + 1])[0])
            report_progress(progress, i + 1, total)
        J = np.stack(sets)
        self.hyper_ = learn_ard(X[J], Y[J], progress=lambda o: report_progress(progress, M + o + 1, total))
        return self

    def _predict_dist(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # std includes the noise variance unless include_noise=False
        J = self._neighbour_sets(Q)
        return gp_predict(self.X_, self.Y_, J, Q, self.hyper_, self.include_noise)

    def _gp_config(self) -> dict:
        cfg = {"k2": self.k2, "n_hyper_neighbourhoods": self.n_hyper_neighbourhoods,
               "include_noise": self.include_noise}
        if self.tree_ is not None:
            cfg.update(d_in=self.d_in, d_out=self.d_out)
        return cfg

    def arrays(self) -> dict[str, np.ndarray]:
        self._check_fitted()
        return {"X": self.X_, "Y": self.Y_, **self.hyper_.arrays()}

    def _restore(self, arrays: dict[str, np.ndarray]) -> None:
        self._set_data(*training_arrays(arrays["X"], arrays["Y"]))
        hyper = ARDHyper.from_arrays(arrays)
        expected = {"log_lengthscales": (self.d_out, self.d_in), "log_signal_var": (self.d_out,),
                    "log_noise_var": (self.d_out,)}
        for (name, shape), got in zip(expected.items(), (hyper.log_ls, hyper.log_sf2, hyper.log_sn2)):
            if got.shape != shape:
                raise ValueError(f"{name} has shape {got.shape}, expected {shape} for {self.d_in} inputs "
                                 f"and {self.d_out} outputs")
        self.hyper_ = hyper


@register_regressor("local_gp")
class LocalGPRegressor(_GPBase):
    """Plain local GP: the K2 nearest training points in input space, offline-learned ARD GP."""

    def __init__(self, k2: int = 100, n_hyper_neighbourhoods: int = 20, include_noise: bool = True):
        self._init_gp(k2, n_hyper_neighbourhoods, include_noise)

    def _neighbour_sets(self, Q: np.ndarray) -> np.ndarray:
        k = min(self.k2, len(self.X_))
        _, idx = self.tree_.query(Q, k=k)
        return np.sort(idx.reshape(len(Q), k), axis=1)

    def config(self) -> dict:
        return self._gp_config()

    @classmethod
    def from_saved(cls, config: dict, arrays: dict[str, np.ndarray]) -> "LocalGPRegressor":
        reg = cls(k2=config["k2"], n_hyper_neighbourhoods=config["n_hyper_neighbourhoods"],
                  include_noise=config["include_noise"])
        reg._restore(arrays)
        return reg


@dataclass
class Neighbourhoods:
    """How `ManifoldGPRegressor` serves a batch of queries (diagnostics, tests).

    k2_index: (B, K2) training indices of each query's GP neighbourhood, sorted
    group:    (B,) which K1 set / diffusion map each query used
    anchored: (B,) True if the query used its anchor's shared (stratified)
              K1 set, False if its own K1 nearest points
    k1_sets:  per group, the sorted training indices of its K1 set
    maps:     per group, its DiffusionMap
    """

    k2_index: np.ndarray
    group: np.ndarray
    anchored: np.ndarray
    k1_sets: list
    maps: list

    @property
    def n_maps(self) -> int:
        return len(self.maps)


@register_regressor("gp")
class ManifoldGPRegressor(_GPBase):
    """K1 neighbours -> diffusion map -> K2 manifold neighbours -> ARD GP (see the module doc).

    k1, k2, embed_dim, diffusion_time: the method's sizes (1000, 100, 3, 1)
    bandwidth_scale: eps = bandwidth_scale * median pairwise squared distance
                     of each K1 set
    eig_solver:      "subspace" (default) or "eigh" (dense LAPACK reference)
    shared_columns:  discrete input columns across whose levels queries share
                     a K1 set: "auto" (columns with at most `max_levels`
                     distinct values, fewest first, while their combinations
                     stay at most `max_levels`), a list of indices, or [] for
                     the reference K1 set of every query itself
    min_coverage:    fraction of a query's own K2 nearest training points the
                     shared K1 set must hold, else the query uses its own
    """

    def __init__(self, k1: int = 1000, k2: int = 100, embed_dim: int = 3, diffusion_time: int = 1,
                 bandwidth_scale: float = 1.0, eig_solver: str = "subspace",
                 n_hyper_neighbourhoods: int = 20, include_noise: bool = True,
                 shared_columns="auto", max_levels: int = 16, min_coverage: float = 0.9):
        self._init_gp(k2, n_hyper_neighbourhoods, include_noise)
        self.k1 = int(k1)
        self.embed_dim = int(embed_dim)
        self.diffusion_time = int(diffusion_time)
        self.bandwidth_scale = float(bandwidth_scale)
        self.eig_solver = str(eig_solver)
        self.shared_columns = shared_columns if shared_columns == "auto" else [int(c) for c in shared_columns]
        self.max_levels = int(max_levels)
        self.min_coverage = float(min_coverage)
        if self.k1 < self.k2:
            raise ValueError("need k1 >= k2")
        if self.eig_solver not in ("subspace", "eigh"):
            raise ValueError(f"unknown eig_solver {eig_solver!r}; expected 'subspace' or 'eigh'")
        if self.embed_dim < 1 or self.diffusion_time < 0 or self.bandwidth_scale <= 0:
            raise ValueError("need embed_dim >= 1, diffusion_time >= 0 and bandwidth_scale > 0")
        self.shared_ = None
        self.strata_ = None

    # ---- shared columns and their strata

    def _prepare(self, X: np.ndarray, seed: int) -> None:
        d = X.shape[1]
        if self.shared_columns == "auto":
            counts = {}
            for c in range(d):
                if len(np.unique(X[:10_000, c])) <= self.max_levels:
                    n_levels = len(np.unique(X[:, c]))
                    if 1 < n_levels <= self.max_levels:
                        counts[c] = n_levels
            cols = []
            for c in sorted(counts, key=lambda c: (counts[c], c)):
                trial = sorted(cols + [c])
                if len(np.unique(X[:, trial], axis=0)) <= self.max_levels:
                    cols = trial
        else:
            cols = sorted(set(self.shared_columns))
            if any(c < 0 or c >= d for c in cols):
                raise ValueError(f"shared_columns {cols} out of range for d_in = {d}")
            n_levels = len(np.unique(X[:, cols], axis=0)) if cols else 0
            if n_levels > self.max_levels:
                raise ValueError(f"shared_columns {cols} take {n_levels} distinct values in the training data; "
                                 f"sharing needs discrete columns (at most max_levels = {self.max_levels})")
        if len(cols) >= d:
            cols = []  # nothing left to measure closeness with
        self.shared_ = np.array(cols, dtype=int)
        self._build_strata()

    def _build_strata(self) -> None:
        """One KD-tree per level combination of the shared columns, on the other columns."""
        self.strata_ = None
        if not len(self.shared_):
            return
        free = np.setdiff1d(np.arange(self.d_in), self.shared_)
        _, level = np.unique(self.X_[:, self.shared_], axis=0, return_inverse=True)
        level = level.reshape(-1)
        strata = []
        for lv in range(level.max() + 1):
            rows = np.flatnonzero(level == lv)
            strata.append((rows, kdtree(self.X_[np.ix_(rows, free)])))
        self.free_ = free
        self.strata_ = strata

    def _shared_k1_set(self, anchor: np.ndarray) -> np.ndarray:
        """Stratified K1 set of an anchor (the free columns of a query): the
        ceil(K1 / L) points nearest to it at each of the L levels of the shared
        columns. A function of the anchor alone."""
        quota = -(-self.k1 // len(self.strata_))
        parts = []
        for rows, tree in self.strata_:
            k = min(quota, len(rows))
            _, idx = tree.query(anchor, k=k)
            parts.append(rows[np.atleast_1d(idx)])
        return np.sort(np.concatenate(parts))

    def _own_k1_set(self, q: np.ndarray) -> np.ndarray:
        """The reference K1 set: the K1 training points nearest to the query."""
        k1 = min(self.k1, len(self.X_))
        _, idx = self.tree_.query(q, k=k1)
        return np.sort(np.atleast_1d(idx))

    # ---- neighbourhoods

    @one_blas_thread
    def neighbourhoods(self, X) -> Neighbourhoods:
        """The K1 sets, diffusion maps and K2 sets `predict` uses for these (finite) queries."""
        self._check_fitted()
        Q = query_array(X, self.d_in)
        if not np.isfinite(Q).all():
            raise ValueError("queries must be finite")
        return self._neighbourhoods(Q)

    def _neighbour_sets(self, Q: np.ndarray) -> np.ndarray:
        return self._neighbourhoods(Q).k2_index

    def _neighbourhoods(self, Q: np.ndarray) -> Neighbourhoods:
        B = len(Q)
        k2 = min(self.k2, len(self.X_))
        group = np.full(B, -1)
        anchored = np.zeros(B, dtype=bool)
        k1_sets, maps = [], []
        if self.strata_ is not None:
            # one shared K1 set per distinct anchor, kept for the members it covers
            anchors, inverse = np.unique(Q[:, self.free_], axis=0, return_inverse=True)
            inverse = inverse.reshape(-1)
            _, nn = self.tree_.query(Q, k=k2)
            nn = nn.reshape(B, k2)
            for u in range(len(anchors)):
                members = np.flatnonzero(inverse == u)
                S = self._shared_k1_set(anchors[u])
                covered = np.isin(nn[members], S).mean(axis=1) >= self.min_coverage
                if covered.any():
                    group[members[covered]] = len(k1_sets)
                    anchored[members[covered]] = True
                    k1_sets.append(S)
        rest = np.flatnonzero(group < 0)
        if len(rest):  # the reference K1 set of the query itself (identical queries share it)
            uniq, inverse = np.unique(Q[rest], axis=0, return_inverse=True)
            inverse = inverse.reshape(-1)
            for u in range(len(uniq)):
                group[rest[inverse == u]] = len(k1_sets)
                k1_sets.append(self._own_k1_set(uniq[u]))
        # one diffusion map per K1 set; each query: Nystrom embedding and its own K2 on the manifold
        k2_index = np.empty((B, k2), dtype=np.intp)
        for g, S in enumerate(k1_sets):
            members = np.flatnonzero(group == g)
            k2g = min(k2, len(S))
            if len(S) <= self.embed_dim + 2 or k2g == len(S):
                maps.append(None)
                k2_index[members] = S[:k2g]
                continue
            dm = diffusion_map(self.X_[S], self.embed_dim, self.diffusion_time, self.bandwidth_scale,
                               self.eig_solver)
            maps.append(dm)
            coords = dm.coords
            for c in range(0, len(members), QUERY_CHUNK):
                part = members[c:c + QUERY_CHUNK]
                cq = dm.nystrom(Q[part])
                dist = ((cq[:, None, :] - coords[None, :, :]) ** 2).sum(axis=-1)
                pick = np.argpartition(dist, k2g - 1, axis=1)[:, :k2g]
                k2_index[part] = np.sort(S[pick], axis=1)
        return Neighbourhoods(k2_index, group, anchored, k1_sets, maps)

    # ---- persistence

    def config(self) -> dict:
        cfg = {"k1": self.k1, "embed_dim": self.embed_dim, "diffusion_time": self.diffusion_time,
               "bandwidth_scale": self.bandwidth_scale, "eig_solver": self.eig_solver,
               "shared_columns": (self.shared_.tolist() if self.shared_ is not None else self.shared_columns),
               "max_levels": self.max_levels, "min_coverage": self.min_coverage}
        cfg.update(self._gp_config())
        return cfg

    @classmethod
    def from_saved(cls, config: dict, arrays: dict[str, np.ndarray]) -> "ManifoldGPRegressor":
        keys = ("k1", "k2", "embed_dim", "diffusion_time", "bandwidth_scale", "eig_solver",
                "n_hyper_neighbourhoods", "include_noise", "shared_columns", "max_levels", "min_coverage")
        reg = cls(**{k: config[k] for k in keys if k in config})
        reg._restore(arrays)
        reg._prepare(reg.X_, 0)  # shared_columns is the resolved list: only the strata are rebuilt
        return reg
