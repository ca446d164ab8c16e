"""GP and k-NN regressors: accuracy on a known function, uncertainty, batching, persistence."""

import json

import numpy as np
import pytest
from scipy.optimize import check_grad
from threadpoolctl import threadpool_limits

from handplan.dynamics import gp as G
from handplan.dynamics.gp import KNNRegressor, LocalGPRegressor, ManifoldGPRegressor
from handplan.dynamics.regressor import Regressor, get_regressor_class
from handplan.layout import DISCRETE_ACTIONS

KINDS = {"gp": ManifoldGPRegressor, "local_gp": LocalGPRegressor, "knn": KNNRegressor}


def target(X):
    return np.stack([np.sin(X[:, 0]) + X[:, 1] * X[:, 2], np.cos(X[:, 3]) - 0.3 * X[:, 4] ** 2], axis=1)


@pytest.fixture(scope="module")
def smooth():
    """3,000 noisy samples of a smooth 6-D -> 2-D function, normalised, plus a clean test set."""
    rng = np.random.default_rng(7)
    X = rng.uniform(-2, 2, size=(3000, 6))
    Y = target(X) + 0.01 * rng.normal(size=(3000, 2))
    Xt = rng.uniform(-1.8, 1.8, size=(400, 6))
    mx, sx, my, sy = X.mean(0), X.std(0), Y.mean(0), Y.std(0)
    return {"X": (X - mx) / sx, "Y": (Y - my) / sy, "Xt": (Xt - mx) / sx, "Yt": (target(Xt) - my) / sy}


@pytest.fixture(scope="module")
def fitted(smooth):
    return {name: cls().fit(smooth["X"], smooth["Y"], seed=0) for name, cls in KINDS.items()}


@pytest.fixture(scope="module")
def actions_data():
    """Transition-like data: 4 state features and the 2 discrete action columns (8 actions)."""
    rng = np.random.default_rng(3)
    n = 12_000
    S = np.tanh(rng.uniform(-1, 1, size=(n, 2)) @ rng.normal(size=(2, 4))) + 0.02 * rng.normal(size=(n, 4))
    A = DISCRETE_ACTIONS[rng.integers(0, 8, n)]
    X = np.hstack([S, A])
    Y = np.stack([0.3 * A[:, 0] * (1 + S[:, 0]), 0.3 * A[:, 1] - 0.2 * S[:, 1] ** 2,
                  0.1 * (A[:, 0] - A[:, 1]) * np.cos(S[:, 2])], axis=1) + 0.01 * rng.normal(size=(n, 3))
    mx, sx, my, sy = X.mean(0), X.std(0), Y.mean(0), Y.std(0)
    St = S[:5] + 0.01
    batches = [(np.hstack([np.repeat(St[i:i + 1], 8, axis=0), DISCRETE_ACTIONS]) - mx) / sx for i in range(5)]
    gp = ManifoldGPRegressor(n_hyper_neighbourhoods=10).fit((X - mx) / sx, (Y - my) / sy, seed=0)
    return {"gp": gp, "X": (X - mx) / sx, "Y": (Y - my) / sy, "batches": batches}


def rel_rmse(reg, data):
    mu = reg.predict(data["Xt"])
    return np.sqrt(np.mean((mu - data["Yt"]) ** 2, axis=0)) / data["Yt"].std(axis=0)


# --------------------------------------------------------------------------- accuracy and uncertainty

@pytest.mark.parametrize("name, limit", [("gp", 0.1), ("local_gp", 0.1), ("knn", 0.5)])
def test_recovers_a_smooth_function(fitted, smooth, name, limit):
    err = rel_rmse(fitted[name], smooth)
    assert np.all(err < limit), (name, err)


def test_gp_learns_which_inputs_matter(fitted):
    # output 0 depends on x0..x2, output 1 on x3, x4; x5 is irrelevant to both
    ls = np.exp(fitted["local_gp"].hyper_.log_ls)
    assert ls[0, :3].max() < ls[0, 3:].min() and ls[1, 3:5].max() < ls[1, [0, 1, 2, 5]].min()


@pytest.mark.parametrize("name", ["gp", "local_gp"])
def test_predictive_std_grows_away_from_the_data(fitted, smooth, name):
    reg = fitted[name]
    _, near = reg.predict_dist(smooth["Xt"][:50])
    far_x = smooth["Xt"][:50].copy()
    far_x += 4.0  # outside the training box (|x| < 1.8 normalised) on every axis
    _, far = reg.predict_dist(far_x)
    assert np.all(far.mean(axis=0) > 5 * near.mean(axis=0))
    # with noise included the std never drops below the noise level
    assert np.all(near >= np.sqrt(np.exp(reg.hyper_.log_sn2)) * (1 - 1e-9))


def test_knn_std_is_the_neighbours_spread(fitted, smooth):
    reg = fitted["knn"]
    q = smooth["Xt"][:3]
    dist, idx = reg.tree_.query(q, k=10)
    w = 1 / dist
    w /= w.sum(axis=1, keepdims=True)
    mu, sd = reg.predict_dist(q)
    ys = smooth["Y"][idx]
    np.testing.assert_allclose(mu, np.einsum("bk,bkm->bm", w, ys), rtol=1e-12)
    np.testing.assert_allclose(sd ** 2, np.einsum("bk,bkm->bm", w, (ys - mu[:, None]) ** 2), rtol=1e-10)


# --------------------------------------------------------------------------- GP and diffusion-map pieces

def test_gp_predict_matches_the_dense_formula(smooth):
    rng = np.random.default_rng(0)
    X, Y = smooth["X"][:60], smooth["Y"][:60]
    hyp = G.ARDHyper(rng.normal(0, 0.3, size=(2, 6)), np.log([0.5, 2.0]), np.log([1e-3, 1e-2]))
    q = smooth["Xt"][:2]
    J = np.tile(np.arange(60), (2, 1))
    mean, std = G.gp_predict(X, Y, J, q, hyp)
    for o in range(2):
        ls2, sf2, sn2 = np.exp(2 * hyp.log_ls[o]), np.exp(hyp.log_sf2[o]), np.exp(hyp.log_sn2[o])

        def k(a, b):
            return sf2 * np.exp(-0.5 * (((a[:, None] - b[None]) ** 2) / ls2).sum(-1))

        K = k(X, X) + (sn2 + G._jitter(sf2)) * np.eye(60)
        ks = k(q, X)
        m0 = Y[:, o].mean()
        np.testing.assert_allclose(mean[:, o], m0 + ks @ np.linalg.solve(K, Y[:, o] - m0), rtol=1e-9)
        var = sf2 + sn2 - np.einsum("ij,ji->i", ks, np.linalg.solve(K, ks.T))
        np.testing.assert_allclose(std[:, o], np.sqrt(var), rtol=1e-8)


def test_marginal_likelihood_gradient(smooth):
    Xs = smooth["X"][:120].reshape(3, 40, 6)
    r = smooth["Y"][:120, 0].reshape(3, 40)
    r = r - r.mean(axis=1, keepdims=True)
    d2 = ((Xs[:, :, None] - Xs[:, None]) ** 2).reshape(-1, 6)
    theta = np.concatenate([np.log([1.0, 1.5, 0.7, 2.0, 3.0, 1.2]), [np.log(0.5), np.log(0.05)]])
    args = (d2, (3, 40, 6), r)
    with threadpool_limits(limits=1, user_api="blas"):  # as `learn_ard` runs it
        err = check_grad(lambda t: G._neg_log_marginal(t, *args)[0], lambda t: G._neg_log_marginal(t, *args)[1],
                         theta, epsilon=1e-6)
    assert err < 1e-5 * np.linalg.norm(G._neg_log_marginal(theta, *args)[1]) + 1e-7


def test_subspace_diffusion_map_matches_dense_eigh(actions_data):
    gp = actions_data["gp"]
    batch = actions_data["batches"][0]
    P = actions_data["X"][gp.neighbourhoods(batch).k1_sets[0]]
    fast = G.diffusion_map(P, 3, solver="subspace")
    dense = G.diffusion_map(P, 3, solver="eigh")
    assert fast.iterations <= 10
    np.testing.assert_allclose(fast.lam, dense.lam, rtol=1e-3)
    assert 0 < fast.lam[-1] <= fast.lam[0] < 1
    # the same 3-D eigenvector subspace (principal angles), whatever the signs
    qa, qb = np.linalg.qr(fast.psi)[0], np.linalg.qr(dense.psi)[0]
    assert np.linalg.svd(qa.T @ qb, compute_uv=False).min() > 0.999
    # the same K2 sets on the manifold, or nearly
    for q in batch:
        picks = []
        for dm in (fast, dense):
            d = ((dm.nystrom(q[None]) - dm.coords) ** 2).sum(axis=1)
            picks.append(set(np.argsort(d)[:100]))
        assert len(picks[0] & picks[1]) >= 95
    # the Nystrom extension reproduces the coordinates of the map's own points
    np.testing.assert_allclose(fast.nystrom(P[:20]), fast.coords[:20], atol=2e-3 * np.abs(fast.coords).max())


def test_the_reference_neighbourhood_without_shared_columns(fitted, smooth):
    reg = fitted["gp"]
    assert reg.config()["shared_columns"] == []  # continuous inputs: nothing discrete to share across
    q = smooth["Xt"][:4]
    nb = reg.neighbourhoods(q)
    assert nb.n_maps == 4 and not nb.anchored.any()
    for i in range(4):
        _, own = reg.tree_.query(q[i], k=1000)
        np.testing.assert_array_equal(nb.k1_sets[nb.group[i]], np.sort(own))
        assert np.isin(nb.k2_index[i], nb.k1_sets[nb.group[i]]).all()
        assert len(np.unique(nb.k2_index[i])) == 100


# --------------------------------------------------------------------------- batches

def test_eight_action_batch_shares_one_neighbourhood_and_matches_one_by_one(actions_data):
    gp = actions_data["gp"]
    assert gp.config()["shared_columns"] == [4, 5]  # the action columns, found by their 8 levels
    for batch in actions_data["batches"]:
        nb = gp.neighbourhoods(batch)
        assert nb.n_maps == 1 and nb.anchored.all()
        S = nb.k1_sets[0]
        # stratified: ceil(1000 / 8) = 125 points at each of the 8 actions
        levels, counts = np.unique(actions_data["X"][S][:, 4:], axis=0, return_counts=True)
        assert len(levels) == 8 and np.all(counts == 125)
        # every query's own 100 nearest training points are (at least 90 %) in the shared set
        _, nn = gp.tree_.query(batch, k=100)
        assert np.isin(nn, S).mean(axis=1).min() >= 0.9
        mean, std = gp.predict_dist(batch)
        for i, q in enumerate(batch):
            one = gp.neighbourhoods(q[None])
            np.testing.assert_array_equal(one.k2_index[0], nb.k2_index[i])
            m1, s1 = gp.predict_dist(q[None])
            np.testing.assert_allclose(m1[0], mean[i], rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(s1[0], std[i], rtol=1e-12, atol=1e-14)


def test_mixed_batches_never_depend_on_their_company(actions_data, fitted, smooth):
    gp = actions_data["gp"]
    far_apart = actions_data["X"][::997][:12] + 0.01
    batch = np.vstack([actions_data["batches"][0], far_apart, actions_data["batches"][1][:3]])
    nb = gp.neighbourhoods(batch)
    assert nb.n_maps < len(batch)
    mean, std = gp.predict_dist(batch)
    rev_mean, rev_std = gp.predict_dist(batch[::-1])
    np.testing.assert_allclose(rev_mean[::-1], mean, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(rev_std[::-1], std, rtol=1e-12, atol=1e-14)
    one = np.vstack([gp.predict(q[None]) for q in batch])
    np.testing.assert_allclose(one, mean, rtol=1e-12, atol=1e-14)
    for name in ("local_gp", "knn"):
        reg = fitted[name]
        q = smooth["Xt"][:20]
        np.testing.assert_allclose(np.vstack([reg.predict(x[None]) for x in q]), reg.predict(q),
                                   rtol=1e-12, atol=1e-14)


def test_dense_eigensolver_gives_nearly_the_same_prediction(actions_data):
    gp = actions_data["gp"]
    batch = actions_data["batches"][2]
    fast = gp.predict(batch)
    gp.eig_solver = "eigh"
    try:
        dense = gp.predict(batch)
    finally:
        gp.eig_solver = "subspace"
    assert np.abs(fast - dense).max() < 0.02


# --------------------------------------------------------------------------- persistence and determinism

@pytest.mark.parametrize("name", list(KINDS))
def test_config_arrays_round_trip(fitted, smooth, tmp_path, name):
    reg = fitted[name]
    assert isinstance(reg, Regressor) and get_regressor_class(name) is KINDS[name]
    cfg = json.loads(json.dumps(reg.config()))
    arrays = reg.arrays()
    assert all(isinstance(v, np.ndarray) for v in arrays.values())
    np.savez(tmp_path / "r.npz", **arrays)
    with np.load(tmp_path / "r.npz", allow_pickle=False) as npz:
        loaded = KINDS[name].from_saved(cfg, {k: npz[k] for k in npz.files})
    q = smooth["Xt"][:16]
    for a, b in zip(loaded.predict_dist(q), reg.predict_dist(q)):
        np.testing.assert_array_equal(a, b)


def test_round_trip_keeps_shared_columns(actions_data):
    gp = actions_data["gp"]
    loaded = ManifoldGPRegressor.from_saved(json.loads(json.dumps(gp.config())), gp.arrays())
    batch = actions_data["batches"][3]
    np.testing.assert_array_equal(loaded.predict(batch), gp.predict(batch))
    assert loaded.neighbourhoods(batch).n_maps == 1


@pytest.mark.parametrize("name", ["gp", "local_gp"])
def test_fit_is_deterministic_for_a_seed_and_reports_progress(smooth, name):
    X, Y = smooth["X"][:1500], smooth["Y"][:1500]
    calls = []
    a = KINDS[name](k2=50, n_hyper_neighbourhoods=6).fit(X, Y, seed=3, progress=lambda d, t: calls.append((d, t)))
    b = KINDS[name](k2=50, n_hyper_neighbourhoods=6).fit(X, Y, seed=3)
    c = KINDS[name](k2=50, n_hyper_neighbourhoods=6).fit(X, Y, seed=4)
    for key, v in a.arrays().items():
        np.testing.assert_array_equal(v, b.arrays()[key])
    assert not np.array_equal(a.arrays()["log_lengthscales"], c.arrays()["log_lengthscales"])
    total = 6 + Y.shape[1]
    assert calls[-1] == (total, total) and [d for d, _ in calls] == list(range(1, total + 1))
    np.testing.assert_array_equal(a.predict(smooth["Xt"][:5]), b.predict(smooth["Xt"][:5]))


def test_bad_inputs():
    with pytest.raises(ValueError, match="k1 >= k2"):
        ManifoldGPRegressor(k1=50, k2=100)
    with pytest.raises(ValueError, match="eig_solver"):
        ManifoldGPRegressor(eig_solver="qr")
    with pytest.raises(RuntimeError, match="not fitted"):
        LocalGPRegressor().predict(np.zeros((1, 3)))
    reg = KNNRegressor().fit(np.random.default_rng(0).normal(size=(30, 3)), np.zeros((30, 2)))
    with pytest.raises(ValueError, match=r"\(B, 3\)"):
        reg.predict(np.zeros((2, 4)))


@pytest.fixture(scope="module")
def small_gp():
    """A local GP of 600 samples of the smooth function: small enough for Monte Carlo checks."""
    rng = np.random.default_rng(3)
    X = rng.uniform(-2, 2, size=(600, 6))
    Y = target(X) + 0.01 * rng.normal(size=(600, 2))
    return LocalGPRegressor(k2=40, n_hyper_neighbourhoods=5).fit((X - X.mean(0)) / X.std(0),
                                                                 (Y - Y.mean(0)) / Y.std(0), seed=0)


def test_moment_matching_matches_monte_carlo_through_the_gp(small_gp):
    reg = small_gp
    m = reg.X_[[5]] * 0.8
    J = reg._neighbour_sets(m)  # the query's neighbourhood, held fixed for both
    S = np.zeros((1, 6, 6))
    L = np.array([[0.30, 0.0, 0.0], [0.10, 0.25, 0.0], [0.0, -0.05, 0.20]])
    S[0, :3, :3] = L @ L.T  # uncertain state columns; the rest (as an action) known
    mean, cov, cross = G.gp_moments(reg.X_, reg.Y_, J, m, S, reg.hyper_)

    rng = np.random.default_rng(0)
    n = 5_000
    x = m + rng.standard_normal((n, 3)) @ L.T @ np.eye(3, 6)
    mu, sd = G.gp_predict(reg.X_, reg.Y_, np.repeat(J, n, axis=0), x, reg.hyper_)
    mc_mean = mu.mean(axis=0)
    mc_cov = np.cov(mu.T, ddof=0) + np.diag((sd ** 2).mean(axis=0))  # the outputs' GPs are independent given x
    mc_cross = ((x - x.mean(0)).T @ (mu - mc_mean)) / n
    spread = np.sqrt(np.diag(mc_cov))
    np.testing.assert_allclose(mean[0], mc_mean, atol=0.02 * spread.max())
    np.testing.assert_allclose(cov[0], mc_cov, rtol=0.05, atol=0.02 * mc_cov.max())
    np.testing.assert_allclose(cross[0], mc_cross, atol=0.08 * np.abs(mc_cross).max())  # MC error ~ 5 %
    assert np.abs(cross[0, 3:]).max() == 0.0  # known inputs do not covary with the output
    # the input's spread is carried: wider than the GP's own variance at the mean
    assert (np.diag(cov[0]) > G.gp_predict(reg.X_, reg.Y_, J, m, reg.hyper_)[1][0] ** 2).all()


def test_moment_matching_of_a_known_input_is_the_gp_prediction(small_gp):
    reg = small_gp
    q = reg.X_[:7] * 0.9
    mean, cov, cross = reg.predict_moments(q, np.zeros((7, 6, 6)))
    mu, sd = reg.predict_dist(q)
    np.testing.assert_allclose(mean, mu, atol=1e-8)
    # sf2 - k K^-1 k cancels down to about the noise: equal to rounding of the signal variance
    tol = 1e-6 * np.exp(reg.hyper_.log_sf2).max()
    np.testing.assert_allclose(np.diagonal(cov, axis1=1, axis2=2), sd ** 2, atol=tol)
    np.testing.assert_allclose(cov[:, 0, 1], 0.0, atol=tol)
    assert np.abs(cross).max() == 0.0
    nan = q.copy()
    nan[2, 0] = np.nan
    m2, c2, _ = reg.predict_moments(nan, np.zeros((7, 6, 6)))
    assert np.isnan(m2[2]).all() and np.isnan(c2[2]).all() and np.allclose(m2[3], mean[3])
