"""The ARD squared-exponential Gaussian process on one neighbourhood: its hyperparameters, the
predictive mean and std (`gp_predict`), the exact moments under a Gaussian input (`gp_moments`)
and the hyperparameters' marginal-likelihood fit (`learn_ard`). The local GP regressors of
`handplan.dynamics.gp` solve it on each query's neighbourhood.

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

Hyperparameters (`learn_ard`, called once by the regressors' `fit`)
maximise the summed exact log marginal likelihood (analytic gradients,
L-BFGS-B on log parameters) over M neighbourhoods of training points.

The predictive std is the square root of the predictive variance of a new
observation, i.e. *including* the learned noise variance (the spread a
real next-state delta has about the mean); `include_noise=False` gives the
latent-function std instead.

Uncertainty through a rollout: `gp_moments` takes a Gaussian input N(m, S)
and returns the exact moments of the GP's output under it, moment matching
for an SE-ARD GP (Girard et al. 2003; Quinonero-Candela et al. 2003;
Deisenroth 2010, PILCO): the mean, the output covariance across outputs and
the input-output cross-covariance. The GP is the query's local
one, on the neighbourhood of the input mean. The noise variance
(aleatoric) is included in the output variance with `include_noise`, the rest
is the GP's own (epistemic) variance and the spread the input's carries.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotri, dpotrs
from scipy.optimize import minimize

from handplan.dynamics.neighbours import QUERY_CHUNK, one_blas_thread

_LOG_2PI = float(np.log(2.0 * np.pi))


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


@one_blas_thread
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
    for s in range(0, B, QUERY_CHUNK):
        e = min(B, s + QUERY_CHUNK)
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
    for s0 in range(0, B, QUERY_CHUNK):
        e0 = min(B, s0 + QUERY_CHUNK)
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


@one_blas_thread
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
