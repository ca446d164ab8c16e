"""NNRegressor: fitting, the numpy fast path against torch and casadi,
determinism, save/load, ensemble uncertainty and early stopping."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from handplan.dynamics.nn import NNRegressor
from handplan.dynamics.regressor import Regressor, get_regressor_class
from handplan.dynamics.uncertainty import Capability, CapabilityError


def smooth_data(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2.0, 2.0, size=(n, 4))
    Y = np.c_[np.sin(X[:, 0]) + 0.5 * X[:, 1] ** 2, X[:, 2] * X[:, 3]]
    return X, Y


@pytest.fixture(scope="module")
def smooth_fit() -> NNRegressor:
    X, Y = smooth_data(4000)
    # float32 from 32 rows: these nets test both paths (a single sample and small batches in float64)
    return NNRegressor(epochs=30, batch_size=256, lr=3e-3, float32_min_rows=32).fit(X, Y, seed=0)


@pytest.fixture(scope="module")
def ensemble_fit() -> NNRegressor:
    # one informative input on [-1, 1]; the rest is what the members disagree on
    rng = np.random.default_rng(3)
    X = rng.uniform(-1.0, 1.0, size=(1500, 3))
    Y = np.c_[np.sin(2 * X[:, 0]), X[:, 1] * X[:, 2]]
    return NNRegressor(hidden=(64, 64), ensemble=4, epochs=25, batch_size=128,
                       lr=3e-3, float32_min_rows=32).fit(X, Y, seed=1)


def test_registered_and_protocol():
    assert get_regressor_class("nn") is NNRegressor
    assert isinstance(NNRegressor(), Regressor)


def test_learns_smooth_function(smooth_fit):
    hist = smooth_fit.history
    assert hist["best_val_loss"] < 1e-2
    X, Y = smooth_data(2000, seed=99)  # fresh points from the same range
    assert np.mean((smooth_fit.predict(X) - Y) ** 2) < 1e-2
    assert 1 <= hist["epochs_run"] <= 30
    assert len(hist["val_loss"]) == hist["epochs_run"]


def test_predict_shapes(smooth_fit):
    rng = np.random.default_rng(5)
    X = rng.standard_normal((7, 4))
    assert smooth_fit.predict(X).shape == (7, 2)
    assert smooth_fit.predict(X[0]).shape == (2,)
    np.testing.assert_array_equal(smooth_fit.predict(X[0]), smooth_fit.predict(X[:1])[0])
    with pytest.raises(ValueError):
        smooth_fit.predict(rng.standard_normal((3, 5)))
    with pytest.raises(RuntimeError):
        NNRegressor().predict(X)


# float32 evaluation of large batches: a few float32 ulps of (1 + |y|) per
# output (measured about 1e-6 on these nets for inputs of std 2 to 5)
F32_RTOL = F32_ATOL = 1e-5


def float64_copy(reg: NNRegressor) -> NNRegressor:
    """The same fitted network with float32 evaluation switched off."""
    return NNRegressor.from_saved({**reg.config(), "float32_min_rows": None}, reg.arrays())


@pytest.mark.parametrize("B", [1, 2, 31, 32, 1000, 9000])  # 9000 spans several evaluation chunks
def test_numpy_path_equals_torch(smooth_fit, B):
    X = np.random.default_rng(B).standard_normal((B, 4)) * 2
    ref = smooth_fit.torch_forward(X)
    # float64 evaluation, the default below float32_min_rows, equals torch float64
    np.testing.assert_allclose(float64_copy(smooth_fit).predict(X), ref, rtol=1e-6, atol=1e-12)
    if smooth_fit.inference_dtype(B) == np.float64:
        np.testing.assert_allclose(smooth_fit.predict(X), ref, rtol=1e-6, atol=1e-12)
    else:
        np.testing.assert_allclose(smooth_fit.predict(X), ref, rtol=F32_RTOL, atol=F32_ATOL)


def test_a_new_net_computes_every_batch_in_float32_single_samples_included():
    """The default: a single sample in float32 too (half the bytes read, the speed target of one step)."""
    reg = NNRegressor(hidden=(32, 32), ensemble=3)
    assert reg.float32_min_rows == 1 and reg.inference_dtype(1) == np.float32
    weights, biases = reg._init_weights(6, 3, seed=0)
    reg._set_weights(weights, biases)
    x = np.random.default_rng(0).standard_normal(6)
    exact = float64_copy(reg).predict(x)
    assert not np.array_equal(reg.predict(x), exact)
    np.testing.assert_allclose(reg.predict(x), exact, rtol=F32_RTOL, atol=F32_ATOL)
    assert NNRegressor.from_saved(reg.config(), reg.arrays()).float32_min_rows == 1


def test_large_batches_use_float32(smooth_fit, ensemble_fit):
    assert smooth_fit.float32_min_rows == 32
    assert smooth_fit.inference_dtype(1) == np.float64
    assert smooth_fit.inference_dtype(31) == np.float64
    assert smooth_fit.inference_dtype(32) == np.float32
    assert smooth_fit.inference_dtype(1000) == np.float32
    assert float64_copy(smooth_fit).inference_dtype(10**6) == np.float64
    X = np.random.default_rng(8).standard_normal((1000, 4)) * 2
    got = smooth_fit.predict(X)
    assert got.dtype == np.float64
    exact = float64_copy(smooth_fit).predict(X)
    # really computed in float32: off the float64 result, but only by float32 rounding
    assert 1e-9 < np.abs(got - exact).max() < 1e-4
    # the threshold is a setting: a copy with float32 from 8 rows evaluates 8 rows in float32
    low = NNRegressor.from_saved({**smooth_fit.config(), "float32_min_rows": 8}, smooth_fit.arrays())
    assert not np.array_equal(low.predict(X[:8]), exact[:8])
    np.testing.assert_allclose(low.predict(X[:8]), exact[:8], rtol=F32_RTOL, atol=F32_ATOL)
    np.testing.assert_array_equal(low.predict(X[:7]), exact[:7])
    with pytest.raises(ValueError, match="float32_min_rows"):
        NNRegressor(float32_min_rows=0)

    # ensembles: mean, members and spread in float32 against the float64 members
    Xe = np.random.default_rng(9).standard_normal((500, 3))
    ref = ensemble_fit.torch_forward(Xe)
    np.testing.assert_allclose(ensemble_fit.predict(Xe), ref, rtol=F32_RTOL, atol=F32_ATOL)
    members = ensemble_fit.predict_members(Xe)
    exact_members = float64_copy(ensemble_fit).predict_members(Xe)
    assert not np.array_equal(members, exact_members)
    np.testing.assert_allclose(members, exact_members, rtol=F32_RTOL, atol=F32_ATOL)
    mean, std = ensemble_fit.predict_dist(Xe)
    np.testing.assert_allclose(mean, ensemble_fit.predict(Xe), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(std, exact_members.std(axis=0), rtol=1e-3, atol=F32_ATOL)


@pytest.mark.parametrize("hidden, ensemble", [((64, 64), 3), ((200, 200), 1), ((16, 8, 12), 2), ((5,), 4)])
def test_one_sample_with_the_members_stacked_is_the_plain_forward(hidden, ensemble):
    reg = NNRegressor(hidden=hidden, ensemble=ensemble, float32_min_rows=32)
    weights, biases = reg._init_weights(6, 3, seed=ensemble)
    reg._set_weights(weights, biases)
    xs = np.random.default_rng(0).standard_normal((5, 6)) * 2
    for x in xs:
        np.testing.assert_allclose(reg.predict(x), reg.plain_forward(x), rtol=1e-12, atol=1e-14)
    # the batch path in float64 agrees too, and a row alone gives what it gives in a batch
    exact = float64_copy(reg)
    np.testing.assert_allclose(np.array([reg.predict(x) for x in xs]), exact.predict(xs), rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(reg.predict(xs[:1])[0], reg.predict(xs[0]))


@pytest.mark.parametrize("hidden, ensemble", [((200, 200), 3), ((64, 64), 1), ((16, 8, 12), 2)])
def test_float32_from_one_row_puts_single_samples_in_float32(hidden, ensemble):
    reg = NNRegressor(hidden=hidden, ensemble=ensemble, float32_min_rows=32)
    weights, biases = reg._init_weights(6, 3, seed=ensemble)
    reg._set_weights(weights, biases)
    f32 = NNRegressor.from_saved({**reg.config(), "float32_min_rows": 1}, reg.arrays())
    assert f32.inference_dtype(1) == np.float32 and reg.inference_dtype(1) == np.float64
    xs = np.random.default_rng(0).standard_normal((5, 6)) * 2
    for x in xs:
        got, exact = f32.predict(x), reg.predict(x)
        assert got.dtype == np.float64 and got.shape == (3,)
        # computed in float32 (off the float64 result), within float32 rounding of it
        assert not np.array_equal(got, exact)
        np.testing.assert_allclose(got, exact, rtol=F32_RTOL, atol=F32_ATOL)
        np.testing.assert_array_equal(f32.predict(x[None])[0], got)
        members = f32.predict_members(x)
        assert members.shape == (ensemble, 3)
        np.testing.assert_allclose(members, reg.predict_members(x), rtol=F32_RTOL, atol=F32_ATOL)
    # the float32 copies follow new weights
    f32._set_weights([w * 0.5 for w in weights], biases)
    half = NNRegressor.from_saved({**f32.config(), "float32_min_rows": None}, f32.arrays())
    np.testing.assert_allclose(f32.predict(xs[0]), half.predict(xs[0]), rtol=F32_RTOL, atol=F32_ATOL)


def test_one_sample_predictions_from_threads_are_each_their_own(ensemble_fit):
    xs = np.random.default_rng(4).standard_normal((64, 3))
    alone = np.array([ensemble_fit.predict(x) for x in xs])
    with ThreadPoolExecutor(4) as pool:
        threaded = np.array(list(pool.map(ensemble_fit.predict, xs)))
    np.testing.assert_array_equal(threaded, alone)


def test_numpy_path_equals_torch_ensemble_and_depths(ensemble_fit):
    X = np.random.default_rng(0).standard_normal((300, 3))
    exact = float64_copy(ensemble_fit)
    np.testing.assert_allclose(exact.predict(X), ensemble_fit.torch_forward(X),
                               rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(ensemble_fit.predict(X), ensemble_fit.torch_forward(X),
                               rtol=F32_RTOL, atol=F32_ATOL)
    for rows in (X[:1], X[:20]):  # float64 below float32_min_rows
        np.testing.assert_allclose(ensemble_fit.predict(rows), ensemble_fit.torch_forward(rows),
                                   rtol=1e-6, atol=1e-12)
    Xs, Ys = X[:200], np.c_[X[:200, 0], X[:200, 1] ** 2]
    for hidden in [(16,), (16, 8, 12)]:
        reg = NNRegressor(hidden=hidden, ensemble=2, epochs=2).fit(Xs, Ys)
        np.testing.assert_allclose(float64_copy(reg).predict(X), reg.torch_forward(X),
                                   rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(reg.predict(X), reg.torch_forward(X),
                                   rtol=F32_RTOL, atol=F32_ATOL)


@pytest.mark.parametrize("kind", ["SX", "MX"])
def test_casadi_equals_predict(smooth_fit, ensemble_fit, kind):
    import casadi as ca

    for reg in (smooth_fit, ensemble_fit):
        f = reg.to_casadi(kind)
        assert f.name() == "nn"
        assert f.size_in(0) == (reg.d_in, 1) and f.size_out(0) == (reg.d_out, 1)
        X = np.random.default_rng(1).standard_normal((25, reg.d_in)) * 2
        got = np.array([np.asarray(f(x)).ravel() for x in X])
        np.testing.assert_allclose(got, reg.predict(X), rtol=0, atol=1e-9)
        # symbolic use: a Jacobian through the ReLUs exists and is finite
        x = ca.SX.sym("x", reg.d_in)
        jac = ca.Function("j", [x], [ca.jacobian(f(x), x)])
        assert np.isfinite(np.asarray(jac(X[0]))).all()


def test_same_seed_identical_different_seed_differs():
    X, Y = smooth_data(800, seed=4)
    kw = dict(hidden=(32, 32), epochs=3, batch_size=64)
    a = NNRegressor(**kw).fit(X, Y, seed=7)
    b = NNRegressor(**kw).fit(X, Y, seed=7)
    c = NNRegressor(**kw).fit(X, Y, seed=8)
    d = NNRegressor(seed=7, **kw).fit(X, Y)  # the constructor seed is the default
    for name, arr in a.arrays().items():
        np.testing.assert_array_equal(arr, b.arrays()[name])
        np.testing.assert_array_equal(arr, d.arrays()[name])
    np.testing.assert_array_equal(a.predict(X), b.predict(X))
    assert not np.array_equal(a.arrays()["W1"], c.arrays()["W1"])
    assert not np.allclose(a.predict(X), c.predict(X))


def test_result_does_not_depend_on_threads():
    X, Y = smooth_data(1500, seed=8)
    kw = dict(hidden=(32, 32), ensemble=2, epochs=3, batch_size=256)  # batches of 2 shards
    one = NNRegressor(threads=1, **kw).fit(X, Y, seed=3)
    two = NNRegressor(threads=2, **kw).fit(X, Y, seed=3)
    for name, arr in one.arrays().items():
        np.testing.assert_array_equal(arr, two.arrays()[name])
    assert one.history["val_loss"] == two.history["val_loss"]


def test_fit_restores_torch_settings_and_reports_progress():
    import torch

    threads = torch.get_num_threads()
    det = torch.are_deterministic_algorithms_enabled()
    calls = []
    X, Y = smooth_data(300)

    def progress(done, total):
        # inside fit: one intra-op thread, deterministic algorithms on
        calls.append((done, total, torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()))

    NNRegressor(hidden=(8,), epochs=4, val_fraction=0.0).fit(X, Y, progress=progress)
    assert calls == [(1, 4, 1, True), (2, 4, 1, True), (3, 4, 1, True), (4, 4, 1, True)]
    assert torch.get_num_threads() == threads
    assert torch.are_deterministic_algorithms_enabled() == det


def test_arrays_from_saved_round_trip(tmp_path, ensemble_fit):
    cfg = json.loads(json.dumps(ensemble_fit.config()))  # JSON-able
    assert cfg["hidden"] == [64, 64] and cfg["ensemble"] == 4
    assert cfg["d_in"] == 3 and cfg["d_out"] == 2
    assert cfg["history"]["best_val_loss"] > 0 and cfg["history"]["epochs_run"] >= 1
    arrs = ensemble_fit.arrays()
    assert arrs["W1"].shape == (4, 3, 64) and arrs["b3"].shape == (4, 2)
    assert all(a.dtype == np.float64 for a in arrs.values())
    back = NNRegressor.from_saved(cfg, arrs)
    X = np.random.default_rng(2).standard_normal((50, 3))
    np.testing.assert_array_equal(back.predict(X), ensemble_fit.predict(X))
    np.testing.assert_array_equal(back.predict_dist(X)[1], ensemble_fit.predict_dist(X)[1])
    assert back.history == cfg["history"]
    assert back.float32_min_rows == cfg["float32_min_rows"] == 32
    # files saved before the setting existed keep what they had then: float64 below 32 rows
    older = {k: v for k, v in cfg.items() if k != "float32_min_rows"}
    assert NNRegressor.from_saved(older, arrs).float32_min_rows == 32

    # a fresh interpreter predicts from the saved arrays without importing torch
    np.savez(tmp_path / "nn.npz", **arrs)
    (tmp_path / "nn.json").write_text(json.dumps(cfg))
    np.save(tmp_path / "x.npy", X)
    code = textwrap.dedent(f"""
        import json, sys
        import numpy as np
        from handplan.dynamics.nn import NNRegressor
        d = {str(tmp_path)!r}
        reg = NNRegressor.from_saved(json.load(open(d + "/nn.json")), dict(np.load(d + "/nn.npz")))
        np.save(d + "/y.npy", reg.predict(np.load(d + "/x.npy")))
        assert "torch" not in sys.modules, "predict imported torch"
    """)
    subprocess.run([sys.executable, "-c", code], check=True)
    np.testing.assert_array_equal(np.load(tmp_path / "y.npy"), ensemble_fit.predict(X))


def test_from_saved_rejects_mismatched_arrays(ensemble_fit):
    cfg = ensemble_fit.config()
    arrs = ensemble_fit.arrays()
    arrs["W2"] = arrs["W2"][:, :10]
    with pytest.raises(ValueError):
        NNRegressor.from_saved(cfg, arrs)


def test_ensemble_uncertainty(ensemble_fit, smooth_fit):
    assert ensemble_fit.has_uncertainty
    rng = np.random.default_rng(4)
    inside = rng.uniform(-1.0, 1.0, size=(200, 3))
    outside = rng.uniform(-1.0, 1.0, size=(200, 3))
    outside[:, 0] = rng.choice([-8.0, 8.0], size=200)  # far outside the training range
    mean_in, std_in = ensemble_fit.predict_dist(inside)
    mean_out, std_out = ensemble_fit.predict_dist(outside)
    np.testing.assert_allclose(mean_in, ensemble_fit.predict(inside), rtol=1e-12, atol=1e-12)
    assert std_in.shape == (200, 2) and (std_in > 0).all() and (std_out > 0).all()
    assert std_out.mean() > 3 * std_in.mean()
    members = ensemble_fit.predict_members(inside)
    assert members.shape == (4, 200, 2)
    np.testing.assert_allclose(members.std(axis=0), std_in)

    assert Capability.ROLLOUT_UNCERTAINTY in ensemble_fit.capabilities and not ensemble_fit.aleatoric

    # a single network claims no uncertainty, and says so when asked
    assert not smooth_fit.has_uncertainty
    assert smooth_fit.capabilities == {Capability.CASADI, Capability.JACOBIAN}
    with pytest.raises(CapabilityError, match="single network"):
        smooth_fit.predict_dist(inside[:, :1].repeat(4, axis=1))


def test_each_member_steps_its_own_inputs(ensemble_fit):
    rng = np.random.default_rng(5)
    X = rng.uniform(-1.0, 1.0, size=(4, 6, 3))  # a different batch per member
    each = ensemble_fit.predict_each(X)
    assert each.shape == (4, 6, 2)
    for m in range(4):  # member m's rows are member m's predictions of its own inputs
        np.testing.assert_allclose(each[m], ensemble_fit.predict_members(X[m])[m], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match=r"\(4, B, 3\)"):
        ensemble_fit.predict_each(X[:2])


def test_bootstrap_members_differ():
    X, Y = smooth_data(600, seed=6)
    reg = NNRegressor(hidden=(16,), ensemble=3, epochs=3, bootstrap=True).fit(X, Y)
    W1 = reg.arrays()["W1"]
    assert not np.allclose(W1[0], W1[1])
    assert reg.config()["bootstrap"] is True


def test_early_stopping_on_tiny_noisy_data():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((120, 5))
    Y = rng.standard_normal((120, 2))  # pure noise: validation loss only gets worse
    reg = NNRegressor(hidden=(64, 64), epochs=300, batch_size=16, lr=3e-3,
                      val_fraction=0.25, patience=8)
    reg.fit(X, Y, seed=0)
    hist = reg.history
    assert hist["stopped_early"] and hist["epochs_run"] < 300
    assert hist["epochs_run"] - hist["best_epoch"][0] == 8
    # the restored weights are the best-validation ones, not the last epoch's
    _, val = reg.split(len(X), seed=0)
    val_mse = np.mean((reg.predict(X[val]) - Y[val]) ** 2)
    assert val_mse == pytest.approx(hist["best_val_loss"], rel=1e-4)
    assert val_mse < hist["val_loss"][-1]
