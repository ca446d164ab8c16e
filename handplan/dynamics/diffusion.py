"""Diffusion maps of a point set, as the manifold GP embeds each K1 neighbourhood: a Gaussian
kernel with the median pairwise squared distance as bandwidth, the symmetric normalisation, the
leading non-trivial eigenpairs (`diffusion_map`), and the Nystrom extension that embeds new
points (`DiffusionMap.nystrom`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigh
from scipy.spatial.distance import pdist

from handplan.dynamics.neighbours import one_blas_thread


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


@one_blas_thread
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
