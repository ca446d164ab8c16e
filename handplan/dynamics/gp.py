"""Local Gaussian-process and k-NN regressors: "gp", "local_gp" and "knn".

All three work on the normalised arrays a `LearnedModel` hands them (see
`handplan.dynamics.regressor`) and keep the whole training set: prediction
is local, around each query, through a `scipy.spatial.cKDTree` that is
rebuilt on load (saved state is X, Y and the learned hyperparameters).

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
space and the same offline-learned ARD GP. "knn" (`KNNRegressor`):
distance-weighted k-NN mean, neighbours' weighted std.

GP model (both GPs)
-------------------
One independent GP per output dimension, each with its own ARD lengthscales,
signal variance and noise variance. The outputs are deltas of different
state features (position vs. actuator load) that depend on different inputs
with different noise levels; a shared kernel would force one set of
lengthscales on all of them. The cost is d_out Cholesky solves of K2 x K2
per query (~0.1 ms each, LAPACK potrf/potrs).

The prior mean is the neighbourhood's mean target, not zero: targets are
normalised globally, and a neighbourhood of 100 points sits far from the
global mean, so a zero mean would spend the signal variance on the local
offset and pull predictions towards the global mean between points.

Hyperparameters are learned offline in `fit` by maximising the summed
exact log marginal likelihood (analytic gradients, L-BFGS-B on log
parameters) over `n_hyper_neighbourhoods` = 20 neighbourhoods of random
training points, each built exactly as prediction builds them.

`predict_dist` std is the square root of the predictive variance of a new
observation, i.e. *including* the learned noise variance (the spread a
real next-state delta has about the mean); `include_noise=False` gives the
latent-function std instead.

Uncertainty through a rollout (both GPs): `predict_moments` takes a Gaussian
input N(m, S) and returns the exact moments of the GP's output under it,
moment matching for an SE-ARD GP (Girard et al. 2003; Quinonero-Candela et
al. 2003; Deisenroth 2010, PILCO): the mean, the output covariance across
outputs and the input-output cross-covariance (`gp_moments`). The GP is the
query's local one, on the neighbourhood of the input mean. The noise variance
(aleatoric) is included in the output variance with `include_noise`, the rest
is the GP's own (epistemic) variance and the spread the input's carries.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigh
from scipy.linalg.lapack import dpotrf, dpotri, dpotrs
from scipy.optimize import minimize
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from handplan.dynamics.regressor import ProgressFn, register_regressor
from handplan.dynamics.uncertainty import Capability

__all__ = ["ManifoldGPRegressor", "LocalGPRegressor", "KNNRegressor", "Neighbourhoods"]

_LOG_2PI = float(np.log(2.0 * np.pi))
_GP_CHUNK = 64  # queries per stacked GP solve (bounds memory for large batches)


# --------------------------------------------------------------------------- shared helpers

def _kdtree(X: np.ndarray) -> cKDTree:
    # fixed build parameters: a rebuilt tree answers queries exactly as the original
    return cKDTree(X, leafsize=16, balanced_tree=False, compact_nodes=True)


def _training_arrays(X, Y) -> tuple[np.ndarray, np.ndarray]:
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


def _query_array(X, d_in: int) -> np.ndarray:
    Q = np.asarray(X, dtype=np.float64)
    if Q.ndim == 1:
        Q = Q[None]
    if Q.ndim != 2 or Q.shape[1] != d_in:
        raise ValueError(f"expected queries of shape (B, {d_in}), got {Q.shape}")
    return np.ascontiguousarray(Q)


_BLAS = None


def _one_blas_thread(method):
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


def _report(progress: ProgressFn | None, done: int, total: int) -> None:
    if progress is not None:
        progress(done, total)


# --------------------------------------------------------------------------- ARD GP

@dataclass
class ARDHyper:
    """Per-output ARD squared-exponential kernel + noise, as log parameters.

    k_o(x, x') = exp(log_sf2[o]) * exp(-0.5 * sum_k (x_k - x'_k)^2 / exp(2 log_ls[o, k]))
    plus exp(log_sn2[o]) on the diagonal.
    """

    log_ls: np.ndarray   # (d_out, d_in) log lengthscales
    log_sf2: np.ndarray  # (d_out,) log signal variances
    log_sn2: np.ndarray  # (d_out,) log noise variances

    def arrays(self) -> dict[str, np.ndarray]:
        return {"log_lengthscales": self.log_ls.copy(), "log_signal_var": self.log_sf2.copy(),
                "log_noise_var": self.log_sn2.copy()}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "ARDHyper":
        return cls(np.asarray(arrays["log_lengthscales"], float).reshape(len(arrays["log_signal_var"]), -1),
                   np.asarray(arrays["log_signal_var"], float).reshape(-1),
                   np.asarray(arrays["log_noise_var"], float).reshape(-1))


def _jitter(sf2):
    return 1e-10 + 1e-8 * sf2


@_one_blas_thread
def gp_predict(X: np.ndarray, Y: np.ndarray, J: np.ndarray, Q: np.ndarray, hyp: ARDHyper,
               include_noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Local GP mean and std for each query Q[b] from its neighbours X[J[b]], Y[J[b]].

    Every query is solved on its own (stacked, never mixed), and every
    reduction runs along the last axis, so a query's result does not depend
    on the other queries of the batch.
    """
    B, d_out = len(Q), Y.shape[1]
    mean = np.empty((B, d_out))
    std = np.empty((B, d_out))
    inv_ls = np.exp(-hyp.log_ls)  # (m, d)
    sf2 = np.exp(hyp.log_sf2)
    sn2 = np.exp(hyp.log_sn2)
    n = J.shape[1]
    diag = (sn2 + _jitter(sf2))[None, :, None]
    half_log_sf2 = 0.5 * hyp.log_sf2[None, :, None]
    for s in range(0, B, _GP_CHUNK):
        e = min(B, s + _GP_CHUNK)
        Jc, Qc = J[s:e], Q[s:e]
        Xr = X[Jc] - Qc[:, None, :]                                     # (b, n, d), centred on the query
        Yt = np.ascontiguousarray(Y[Jc].transpose(0, 2, 1))            # (b, m, n)
        mu0 = Yt.mean(axis=-1)                                          # (b, m) local prior mean
        R = Yt - mu0[..., None]
        Z = Xr[:, None, :, :] * inv_ls[None, :, None, :]                # (b, m, n, d)
        h = 0.5 * np.einsum("bmnd,bmnd->bmn", Z, Z)                     # half scaled sq. distance to the query
        # sf2 exp(-|z_i - z_j|^2 / 2) = exp(<z_i, z_j> - h'_i - h'_j), h' = h - log(sf2) / 2:
        # the Gram product, two subtractions and one exp over the n x n blocks
        hs = h - half_log_sf2
        K = np.matmul(Z, Z.swapaxes(-1, -2))
        K -= hs[..., :, None]
        K -= hs[..., None, :]
        np.exp(K, out=K)
        K.reshape(*K.shape[:2], n * n)[..., ::n + 1] += diag            # noise + jitter on the diagonal
        kq = sf2[None, :, None] * np.exp(-h)                            # (b, m, n)
        sol = _spd_solve(K, np.stack([R, kq], axis=-1))                 # (b, m, n, 2)
        mean[s:e] = mu0 + np.einsum("bmn,bmn->bm", kq, sol[..., 0])
        var = sf2[None, :] - np.einsum("bmn,bmn->bm", kq, sol[..., 1])
        np.maximum(var, 0.0, out=var)
        if include_noise:
            var += sn2[None, :]
        std[s:e] = np.sqrt(var)
    return mean, std


def gp_moments(X: np.ndarray, Y: np.ndarray, J: np.ndarray, M: np.ndarray, S: np.ndarray, hyp: ARDHyper,
               include_noise: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact moments of the local GP's outputs for Gaussian inputs N(M[b], S[b]).

    X (N, d), Y (N, m) training arrays; J (B, n) each query's neighbours; M (B, d) input means;
    S (B, d, d) input covariances (symmetric PSD, zero is allowed). Returns the output mean (B, m),
    the output covariance (B, m, m) (with the noise variance on its diagonal under
    `include_noise`) and the input-output cross-covariance Cov[x, y] (B, d, m). With S = 0 the
    mean and the variances are `gp_predict`'s. Queries are solved on their own (stacked).
    """
    B, m = len(M), Y.shape[1]
    d = X.shape[1]
    ls2 = np.exp(2.0 * hyp.log_ls)  # (m, d) squared lengthscales
    sf2, sn2 = np.exp(hyp.log_sf2), np.exp(hyp.log_sn2)
    mean = np.empty((B, m))
    cov = np.empty((B, m, m))
    cross = np.empty((B, d, m))
    eye = np.eye(d)
    for s0 in range(0, B, _GP_CHUNK):
        e0 = min(B, s0 + _GP_CHUNK)
        nu = X[J[s0:e0]] - M[s0:e0, None, :]                            # (b, n, d) neighbours about the mean
        Yn = Y[J[s0:e0]]                                                # (b, n, m)
        Sb = S[s0:e0]                                                   # (b, d, d)
        b, n = nu.shape[:2]
        R0 = Yn - Yn.mean(axis=1, keepdims=True)                        # local prior mean, as gp_predict
        logk = np.empty((m, b, n))
        beta = np.empty((m, b, n))
        kinv = np.empty((m, b, n, n))
        qbeta = np.empty((m, b))
        for a in range(m):
            z = nu / np.sqrt(ls2[a])
            sq = np.einsum("bnd,bnd->bn", z, z)
            K = sf2[a] * np.exp(-0.5 * (sq[:, :, None] + sq[:, None, :] - 2.0 * np.matmul(z, z.swapaxes(1, 2))))
            K[:, np.arange(n), np.arange(n)] += sn2[a] + _jitter(sf2[a])
            kinv[a] = np.linalg.inv(K)
            beta[a] = np.einsum("bij,bj->bi", kinv[a], R0[:, :, a])
            logk[a] = hyp.log_sf2[a] - 0.5 * sq
            # q_i = sf2 |S / L + I|^-1/2 exp(-nu_i^T (S + L)^-1 nu_i / 2)
            sol = np.linalg.solve(Sb + np.diag(ls2[a]), nu.swapaxes(1, 2))          # (b, d, n)
            _, logdet = np.linalg.slogdet(Sb / ls2[a][None, None, :] + eye)
            q = sf2[a] * np.exp(-0.5 * logdet[:, None] - 0.5 * np.einsum("bdn,bnd->bn", sol, nu))
            qbeta[a] = np.einsum("bn,bn->b", q, beta[a])
            mean[s0:e0, a] = Yn.mean(axis=1)[:, a] + qbeta[a]
            cross[s0:e0, :, a] = np.einsum("bde,ben->bd", Sb, sol * (beta[a] * q)[:, None, :])
        for a in range(m):
            for c in range(a, m):
                R = Sb * (1.0 / ls2[a] + 1.0 / ls2[c])[None, None, :] + eye
                T = np.linalg.solve(R, Sb)
                T = 0.5 * (T + T.swapaxes(1, 2))
                U, W = nu / ls2[a], nu / ls2[c]
                _, logdet_r = np.linalg.slogdet(R)
                UT, WT = np.matmul(U, T), np.matmul(W, T)
                row = logk[a] + 0.5 * np.einsum("bnd,bnd->bn", UT, U) - 0.5 * logdet_r[:, None]
                col = logk[c] + 0.5 * np.einsum("bnd,bnd->bn", WT, W)
                Q = np.matmul(UT, W.swapaxes(1, 2))                     # in place: few n x n passes
                Q += row[:, :, None]
                Q += col[:, None, :]
                np.exp(Q, out=Q)
                v = np.matmul(np.matmul(beta[a][:, None, :], Q), beta[c][:, :, None])[:, 0, 0] - qbeta[a] * qbeta[c]
                if a == c:
                    v = v + np.maximum(sf2[a] - np.einsum("bij,bij->b", kinv[a], Q), 0.0) \
                        + (sn2[a] if include_noise else 0.0)
                cov[s0:e0, a, c] = cov[s0:e0, c, a] = v
    return mean, cov, cross


def _spd_solve(K: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve each SPD K[..., :, :] x = rhs[..., :, :] by LAPACK Cholesky (potrf/potrs).

    Half the flops of the LU in `np.linalg.solve` and faster than NumPy's
    stacked Cholesky at n = 100; a factor that fails gets more jitter.
    """
    lead = K.shape[:-2]
    Kf = K.reshape(-1, *K.shape[-2:])
    rf = rhs.reshape(-1, *rhs.shape[-2:])
    out = np.empty_like(rf)
    for i in range(len(Kf)):
        A = Kf[i].T  # symmetric: the F-ordered view is the same matrix, no transpose copy
        c, info = dpotrf(A, lower=1, clean=0)
        bump = 1e-8 * max(float(np.trace(A)) / len(A), 1e-12)
        for _ in range(6):
            if info == 0:
                break
            c, info = dpotrf(A + bump * np.eye(len(A)), lower=1, clean=0)
            bump *= 100.0
        if info != 0:  # not a finite SPD matrix even with jitter
            out[i] = np.nan
            continue
        out[i], _ = dpotrs(c, rf[i], lower=1)
    return out.reshape(*lead, *rhs.shape[-2:])


def _neg_log_marginal(theta, diff2_flat, shape, r):
    """Summed negative log marginal likelihood over M neighbourhoods and its gradient.

    theta = [log l_1..l_d, log sf2, log sn2]; diff2_flat (M*n*n, d) squared
    coordinate differences; r (M, n) centred targets of one output.
    """
    M, n, d = shape
    log_ls, log_sf2, log_sn2 = theta[:d], theta[d], theta[d + 1]
    ils2 = np.exp(-2.0 * log_ls)
    sf2, sn2 = np.exp(log_sf2), np.exp(log_sn2)
    Kf = np.exp(-0.5 * (diff2_flat @ ils2)).reshape(M, n, n)
    Kf *= sf2
    K = Kf + (sn2 + _jitter(sf2)) * np.eye(n)
    Kinv = np.empty_like(K)
    logdet = 0.0
    for i in range(M):  # LAPACK Cholesky and inverse from it: ~4x faster than NumPy's stacked inv
        c, info = dpotrf(K[i], lower=0, clean=0)
        if info != 0:
            return 1e10, np.zeros_like(theta)
        logdet += 2.0 * np.log(np.diagonal(c)).sum()
        inv, info = dpotri(c, lower=0)
        if info != 0:
            return 1e10, np.zeros_like(theta)
        upper = np.triu(inv)
        Kinv[i] = upper + np.triu(inv, 1).T
    alpha = np.einsum("mij,mj->mi", Kinv, r)
    ll = -0.5 * np.einsum("mi,mi->", r, alpha) - 0.5 * logdet - 0.5 * M * n * _LOG_2PI
    W = alpha[:, :, None] * alpha[:, None, :] - Kinv
    WK = W * Kf
    grad = np.empty_like(theta)
    grad[:d] = 0.5 * (WK.reshape(-1) @ diff2_flat) * ils2
    grad[d] = 0.5 * WK.sum()
    grad[d + 1] = 0.5 * sn2 * np.trace(W, axis1=1, axis2=2).sum()
    scale = 1.0 / (M * n)
    return -ll * scale, -grad * scale


@_one_blas_thread
def learn_ard(Xs: np.ndarray, Ys: np.ndarray, progress=None) -> ARDHyper:
    """Maximum marginal likelihood ARD hyperparameters from M local neighbourhoods.

    Xs (M, n, d), Ys (M, n, d_out). Each output is fitted on its own, with the
    neighbourhood's mean target as the prior mean (as at prediction), from
    two deterministic starting points; the better optimum is kept.
    `progress(o)` is called after output o.
    """
    M, n, d = Xs.shape
    d_out = Ys.shape[2]
    diff2_flat = ((Xs[:, :, None, :] - Xs[:, None, :, :]) ** 2).reshape(M * n * n, d)
    R = Ys - Ys.mean(axis=1, keepdims=True)
    spread = np.median(Xs.std(axis=1), axis=0)  # typical per-dimension extent of a neighbourhood
    ls0 = np.log(np.where(spread > 1e-6, spread, 1.0))
    out_ls = np.empty((d_out, d))
    out_sf2 = np.empty(d_out)
    out_sn2 = np.empty(d_out)
    for o in range(d_out):
        r = R[:, :, o]
        v = max(float(np.mean(r.var(axis=1))), 1e-8)
        floor = np.log(v) - np.log(1e8)  # noise >= 1e-8 of the local variance
        bounds = ([(np.log(1e-3), np.log(1e3))] * d
                  + [(np.log(v) - np.log(1e4), np.log(v) + np.log(1e3)), (floor, np.log(v) + np.log(10.0))])
        best = None
        for ls_mult, noise_frac in ((1.0, 0.1), (3.0, 0.01)):
            x0 = np.concatenate([ls0 + np.log(ls_mult), [np.log(v), np.log(noise_frac * v)]])
            res = minimize(_neg_log_marginal, x0, args=(diff2_flat, (M, n, d), r), jac=True,
                           method="L-BFGS-B", bounds=bounds, options={"maxiter": 200})
            if best is None or res.fun < best.fun:
                best = res
        out_ls[o] = best.x[:d]
        out_sf2[o] = best.x[d]
        out_sn2[o] = max(best.x[d + 1], floor)
        if progress is not None:
            progress(o)
    return ARDHyper(out_ls, out_sf2, out_sn2)


# --------------------------------------------------------------------------- diffusion map

@dataclass
class DiffusionMap:
    """A diffusion map of n points and what the Nystrom extension needs."""

    center: np.ndarray  # (d,) the points' mean (points are kept centred)
    points: np.ndarray  # (n, d) centred points, float64
    eps: float          # kernel bandwidth: k(x, y) = exp(-|x - y|^2 / eps)
    lam: np.ndarray     # (k,) non-trivial eigenvalues of the Markov matrix, descending
    psi: np.ndarray     # (n, k) right eigenvectors of the Markov matrix (D^-1 K)
    t: int              # diffusion time
    iterations: int     # subspace iterations used (0 for the dense solver)

    @property
    def coords(self) -> np.ndarray:
        """(n, k) diffusion coordinates lam^t psi of the points themselves."""
        return self.psi * self.lam ** self.t

    def nystrom(self, Q: np.ndarray) -> np.ndarray:
        """(m, d) queries -> (m, k) diffusion coordinates by the Nystrom extension.

        psi_i(q) = (1/lam_i) sum_j p(q, x_j) psi_i(x_j) with p the row-normalised
        kernel, so the coordinate lam_i^t psi_i(q) = lam_i^(t-1) (p psi_i)(q);
        for a point of the map it reproduces that point's coordinate.
        Row by row (elementwise distances), so one query's coordinates do
        not depend on the others'.
        """
        Qc = Q - self.center
        d2 = ((Qc[:, None, :] - self.points[None, :, :]) ** 2).sum(axis=-1)
        a = d2 * (-1.0 / self.eps)
        a -= a.max(axis=1, keepdims=True)  # shift: the row normalisation cancels it, no underflow far away
        p = np.exp(a)
        p /= p.sum(axis=1, keepdims=True)
        proj = (p[:, None, :] * self.psi.T[None, :, :]).sum(axis=-1)
        return proj * self.lam ** (self.t - 1)


def _orthonormal(V: np.ndarray) -> np.ndarray:
    """An orthonormal basis of the columns of V (n x b, float32).

    Cholesky-QR in float64 (a b x b factorisation, ~4x faster than a
    Householder QR of the n x b block) while the block is well conditioned
    (condition number below ~1e4, orthogonality error below ~1e-8); a
    Householder QR otherwise, e.g. when a coordinate is constant in the
    neighbourhood and its start column vanishes.
    """
    V64 = V.astype(np.float64)
    try:
        L = np.linalg.cholesky(V64.T @ V64)
    except np.linalg.LinAlgError:
        return np.linalg.qr(V)[0]
    diag = np.abs(np.diagonal(L))
    if diag.min() < 1e-4 * diag.max():
        return np.linalg.qr(V)[0]
    return (V64 @ np.linalg.inv(L).T).astype(np.float32)


def _bandwidth(Pc: np.ndarray, scale: float) -> float:
    """Median pairwise squared distance, on a fixed strided subsample of ~128 points."""
    stride = max(1, len(Pc) // 128)
    d2 = pdist(Pc[::stride], "sqeuclidean")
    eps = float(np.median(d2)) if len(d2) else 0.0
    if eps <= 0.0:
        positive = d2[d2 > 0] if len(d2) else d2
        eps = float(positive.mean()) if len(positive) else 1.0
    return eps * scale


@_one_blas_thread
def diffusion_map(P: np.ndarray, embed_dim: int = 3, t: int = 1, bandwidth_scale: float = 1.0,
                  solver: str = "subspace", tol: float = 1e-3, max_iter: int = 50,
                  block: int | None = None) -> DiffusionMap:
    """Diffusion map of the rows of P (n, d) to `embed_dim` coordinates.

    Kernel K = exp(-|x_i - x_j|^2 / eps), degrees d = K 1, and the symmetric
    matrix A = D^-1/2 K D^-1/2 (same spectrum as the Markov matrix D^-1 K; its
    eigenvectors v give the Markov right eigenvectors psi = D^-1/2 v). The
    trivial pair (1, sqrt(d)) is known in closed form and deflated.

    The n x n kernel is built in float32 from one Gram matrix: with centred
    points, K_ij = u_i u_j exp(2 <x_i, x_j> / eps), u = exp(-|x|^2 / eps), so
    the only n^2 passes are the Gram product, one scale and one exp.

    solver "subspace": block subspace iteration on A started from the
    points' centred coordinates and their squares (the leading diffusion
    eigenvectors of a neighbourhood are close to its linear and quadratic
    coordinate functions), deflated against the trivial vector, with
    Rayleigh-Ritz; stops when the embed_dim Ritz residuals are below
    `tol` relative. Typically 2-4 products with the n x n matrix.
    solver "eigh": dense LAPACK `eigh(subset_by_index=...)` of the top
    embed_dim + 1 eigenpairs in float64 (reference; ~20x slower at n = 1000).
    """
    n, d = P.shape
    k = int(embed_dim)
    center = P.mean(axis=0)
    Pc = P - center
    eps = _bandwidth(Pc, bandwidth_scale)
    P32 = Pc.astype(np.float32)
    s = np.einsum("ij,ij->i", P32, P32)
    E = P32 @ P32.T
    inv_eps = np.float32(1.0 / eps)
    if float(s.max()) * float(inv_eps) <= 40.0:
        E *= np.float32(2.0) * inv_eps
        np.exp(E, out=E)
        u = np.exp(-s * inv_eps)
    else:  # spread-out points: the factorised form could overflow, build the distances explicitly
        E *= np.float32(2.0) * inv_eps
        E -= (s * inv_eps)[:, None]
        E -= (s * inv_eps)[None, :]
        np.exp(E, out=E)
        u = np.ones(n, dtype=np.float32)
    deg = u * (E @ u)
    sqrt_deg = np.sqrt(deg)
    w = u / sqrt_deg  # A = D^-1/2 K D^-1/2 = diag(w) E diag(w), applied without forming it
    iterations = 0
    if solver == "eigh":
        A = (w[:, None] * E * w[None, :]).astype(np.float64)
        A = 0.5 * (A + A.T)
        vals, vecs = eigh(A, subset_by_index=[n - k - 1, n - 1], check_finite=False)
        order = np.argsort(vals)[::-1][1:]  # drop the trivial eigenvalue 1
        lam, U = vals[order], vecs[:, order]
    elif solver == "subspace":
        v0 = sqrt_deg / np.linalg.norm(sqrt_deg)
        b = min(n - 1, block or max(k + 3, 2 * d))
        start = np.hstack([Pc, Pc * Pc - (Pc * Pc).mean(axis=0)])
        if start.shape[1] < b:
            extra = np.random.default_rng(0).standard_normal((n, b - start.shape[1]))
            start = np.hstack([start, extra])
        V = (start[:, :b] * sqrt_deg[:, None]).astype(np.float32)
        V -= np.outer(v0, v0 @ V)
        V = _orthonormal(V)
        for iterations in range(1, max_iter + 1):
            Z = w[:, None] * (E @ (w[:, None] * V))
            Z -= np.outer(v0, v0 @ Z)
            T = (V.T @ Z).astype(np.float64)
            vals, Yr = np.linalg.eigh(0.5 * (T + T.T))
            top = np.argsort(vals)[::-1][:k]
            lam, Yk = vals[top], Yr[:, top].astype(np.float32)
            U = V @ Yk
            resid = np.linalg.norm(Z @ Yk - U * lam.astype(np.float32), axis=0)
            if np.all(resid <= tol * np.maximum(np.abs(lam), 1e-12)) or iterations == max_iter:
                break
            V = _orthonormal(Z)
        U = U.astype(np.float64)
    else:
        raise ValueError(f"unknown eig_solver {solver!r}; expected 'subspace' or 'eigh'")
    lam = np.maximum(np.asarray(lam, dtype=np.float64), 1e-12)
    psi = U / sqrt_deg.astype(np.float64)[:, None]
    return DiffusionMap(center, Pc, eps, lam, psi, int(t), iterations)


# --------------------------------------------------------------------------- regressors

class _TreeRegressor:
    """Common state: the training arrays and their KD-tree."""

    name = "?"

    def _set_data(self, X: np.ndarray, Y: np.ndarray) -> None:
        self.X_, self.Y_ = X, Y
        self.tree_ = _kdtree(X)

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

    @_one_blas_thread
    def predict_dist(self, X) -> tuple[np.ndarray, np.ndarray]:
        """(B, d_in) -> mean (B, d_out), std (B, d_out); rows with a non-finite input come back NaN."""
        self._check_fitted()
        Q = _query_array(X, self.d_in)
        ok = np.isfinite(Q).all(axis=1)
        if ok.all():
            return self._predict_dist(Q)
        mean = np.full((len(Q), self.d_out), np.nan)
        std = np.full((len(Q), self.d_out), np.nan)
        if ok.any():
            mean[ok], std[ok] = self._predict_dist(Q[ok])
        return mean, std


@register_regressor("knn")
class KNNRegressor(_TreeRegressor):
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
        X, Y = _training_arrays(X, Y)
        self._set_data(X, Y)
        _report(progress, 1, 1)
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
        reg._set_data(*_training_arrays(arrays["X"], arrays["Y"]))
        return reg


class _GPBase(_TreeRegressor):
    """Offline-learned ARD GP on per-query neighbourhoods (`_neighbour_sets`)."""

    capabilities = frozenset({Capability.STEP_UNCERTAINTY, Capability.ROLLOUT_UNCERTAINTY})
    #: how a rollout carries the uncertainty: moment matching (`predict_moments`)
    propagation = "moments"
    #: the predictive variance includes the data's noise (aleatoric) unless include_noise=False
    aleatoric = property(lambda self: self.include_noise)

    @_one_blas_thread
    def predict_moments(self, X, S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(B, d_in) input means, (B, d_in, d_in) input covariances (normalised units) -> output mean
        (B, d_out), output covariance (B, d_out, d_out), input-output cross-covariance
        (B, d_in, d_out) (`gp_moments` on each query's neighbourhood); NaN for a non-finite mean."""
        self._check_fitted()
        Q = _query_array(X, self.d_in)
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

    @_one_blas_thread
    def fit(self, X, Y, *, seed: int = 0, progress: ProgressFn | None = None):
        X, Y = _training_arrays(X, Y)
        self._set_data(X, Y)
        self._prepare(X, seed)
        rng = np.random.default_rng(seed)
        M = min(self.n_hyper_neighbourhoods, len(X))
        picks = np.sort(rng.choice(len(X), size=M, replace=False))
        total = M + Y.shape[1]
        sets = []
        for i, j in enumerate(picks):
            sets.append(self._neighbour_sets(X[j:j + 1])[0])
            _report(progress, i + 1, total)
        J = np.stack(sets)
        self.hyper_ = learn_ard(X[J], Y[J], progress=lambda o: _report(progress, M + o + 1, total))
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
        self._set_data(*_training_arrays(arrays["X"], arrays["Y"]))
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
            strata.append((rows, _kdtree(self.X_[np.ix_(rows, free)])))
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

    @_one_blas_thread
    def neighbourhoods(self, X) -> Neighbourhoods:
        """The K1 sets, diffusion maps and K2 sets `predict` uses for these (finite) queries."""
        self._check_fitted()
        Q = _query_array(X, self.d_in)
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
            for c in range(0, len(members), _GP_CHUNK):
                part = members[c:c + _GP_CHUNK]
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
