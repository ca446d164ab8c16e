"""The bucket protocol, the reference's figures by file, and leave-one-object-out."""

import csv
import json

import numpy as np
import pytest

from handplan.bench import evaluate as ev
from handplan.bench.anchors import reference_gp, reference_gp_bucket, reference_key
from handplan.cli import main
from handplan.data.paths import EvalPath, paths_from_file, smooth_positions, smooth_series
from handplan.dynamics import load_model
from handplan.errors import InputError
from handplan.dynamics.uncertainty import (
    VarianceCalibration,
    fit_variance_calibration,
    fit_variance_scale,
    region_scores,
    window_coverage,
    window_nll,
)


def _line_path(n: int = 400) -> EvalPath:
    """The object moves +0.1 mm a step under every action."""
    states = np.zeros((n, 13))
    states[:, 0] = 0.1 * np.arange(n)
    return EvalPath(states, np.ones((n - 1, 2)), "line")


def test_bucket_horizons_are_drawn_across_the_bucket_and_scored_on_their_own_length():
    path = _line_path()
    # a model that moves 0.2 mm a step: its error grows with the horizon, so the bucket median
    # sits between the errors at the bucket's ends
    def double(p, idx, h):
        return p.states[idx, None, :2] + 0.2 * np.arange(1, h + 1)[None, :, None] * np.array([1.0, 0.0])

    errs = ev.rollout_errors(None, [path], horizons=(100, 199), starts_per_path=40, smooth_window=1,
                             positions=double, buckets=[(100, 199)])
    hs = errs.bucket_horizon[(100, 199)]
    assert len(hs) == 40 and hs.min() >= 100 and hs.max() <= 199 and len(set(hs)) > 10
    med = errs.median()
    assert med[100] < errs.bucket_median()[(100, 199)] < med[199]
    # each rollout is scored over its own horizon: the error of a 0.1 mm/step drift over h steps
    expected = [np.sqrt(np.mean((0.1 * np.arange(1, h + 1)) ** 2)) for h in hs]
    assert np.allclose(np.sort(errs.bucket_rmse[(100, 199)]), np.sort(expected))
    # a path too short for the bucket gives no samples, not an error
    short = ev.rollout_errors(None, [_line_path(50)], horizons=(), positions=double, buckets=[(100, 199)])
    assert len(short.bucket_rmse[(100, 199)]) == 0


def test_steps_with_a_lost_marker_are_neither_starts_nor_scored_and_do_not_spread():
    path = _line_path()
    lost = np.arange(150, 160)
    path.states[lost, :2] = np.nan  # the tracker lost the object for 1 s
    ref = smooth_positions(path.states[:, :2])
    assert np.isnan(ref[lost]).all() and np.isfinite(np.delete(ref, lost, axis=0)).all()
    # a straight line stays itself through the smoothing, the gap bridged
    assert np.allclose(np.delete(ref, lost, axis=0)[30:-30, 0], np.delete(path.states[:, 0], lost)[30:-30])
    starts = []

    def exact(p, idx, h):
        starts.extend(idx)
        return 0.1 * (idx[:, None, None] + np.arange(1, h + 1)[None, :, None]) * np.array([1.0, 0.0])

    errs = ev.rollout_errors(None, [path], horizons=(10, 100), starts_per_path=400, positions=exact,
                             buckets=[(100, 199)])
    assert not set(starts) & set(lost)
    for e in [errs.rmse[10], errs.rmse[100], errs.bucket_rmse[(100, 199)]]:
        assert len(e) > 0 and np.isfinite(e).all() and np.max(e) < 0.2  # the smoothing's ends only
    # the 10-step windows wholly inside the gap have nothing to score
    assert len(errs.rmse[10]) < 400 - 10 - len(lost)

    def lost_model(p, idx, h):  # a rollout that loses the object is the worst, not skipped
        out = exact(p, idx, h)
        out[:, h // 2:] = np.nan
        return out

    bad = ev.rollout_errors(None, [path], horizons=(10,), starts_per_path=50, positions=lost_model)
    assert np.isinf(bad.rmse[10]).all()


def test_reference_figures_follow_the_files_version_and_hand():
    assert reference_key("testpaths_str40_d_v1.pkl") == "str40_v1"
    assert reference_key("testpaths_cyl35_red_d_v0.pkl") == "cyl35_red"
    assert reference_gp_bucket(reference_key("testpaths_str40_d_v1.pkl"), (100, 199)) == 2.05
    assert reference_gp_bucket(reference_key("testpaths_str40_d_v1.pkl"), (200, 399)) == 3.77
    assert reference_gp_bucket(reference_key("testpaths_str40_d_v0.pkl"), (200, 399)) == 3.24
    # beside one horizon only at the bucket's mean horizon
    assert reference_gp("cyl35", 150) == 1.38 and reference_gp("cyl35", 300) == 2.32
    assert reference_gp("cyl35", 100) is None and reference_gp("cyl35", 200) is None


def test_leave_one_object_out_never_tests_on_what_it_trained_on(rum_dir, tmp_path, capsys):
    files = [str(rum_dir / f"testpaths_{o}_d_v0.pkl") for o in ("cyl30", "cyl35", "str40")]
    out = tmp_path / "looo.csv"
    assert main(["evaluate", "--cv", "leave-one-object-out", "--kind", "knn", "--paths", *files,
                 "--target-paths", "0,2", "--horizons", "10", "--starts", "4", "--csv", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["training"]["kind"] == "knn" and "mirror" in report["training"]
    assert report["wall_seconds"] > 0 and len(report["training_transitions"]) == 6
    for f in files:
        zero, two = report["files"][f]["by_target_paths"]["0"], report["files"][f]["by_target_paths"]["2"]
        assert len(zero["tested_on"]) == 6 and not zero["trained_on_own"]
        assert len(two["trained_on_own"]) == 2 and not set(two["trained_on_own"]) & set(two["tested_on"])
        assert two["transitions"] > zero["transitions"]  # its own two paths were added
        cell = zero["by_bucket"]["100-199"]
        assert cell["ratio_to_reference"] == pytest.approx(cell["median"] / cell["reference_gp"])
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 6 and {r["target_paths"] for r in rows} == {"0", "2"}
    assert all(float(r["ratio_200-399"]) > 0 for r in rows)


def test_leave_one_object_out_with_uncertainty_prints_the_calibration_it_fits(rum_dir, capsys):
    """The calibration a model of these objects would store, chosen object-out over their folds: the
    text names the form and the train flags, the JSON holds what `fit_variance_calibration` chose."""
    files = [str(rum_dir / f"testpaths_{o}_d_v0.pkl") for o in ("cyl30", "cyl35", "poly10")]
    args = ["evaluate", "--cv", "leave-one-object-out", "--kind", "nn", "--ensemble", "2", "--epochs", "2",
            "--paths", *files, "--horizons", "10", "--buckets", "100-150", "--starts", "3",
            "--uncertainty"]
    assert main([*args, "--json"]) == 0
    fitted = json.loads(capsys.readouterr().out)["variance_scale"]
    assert fitted["estimator"] in ("pooled", "median") and fitted["cells"] == 3 and 0 <= fitted["in_band"] <= 3
    assert fitted["fitted"] == fitted["variance_scale"] > 0 and np.isfinite(fitted["variance_exponent"])
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "variance calibration fitted on every held-out object" in text
    assert f"train --variance-scale {fitted['fitted']:.4g}" in text


def test_bad_protocol_arguments_are_one_line(rum_dir, tmp_path, capsys):
    f = str(rum_dir / "testpaths_cyl35_d_v0.pkl")
    red = str(rum_dir / "testpaths_cyl35_red_d_v0.pkl")
    cases = ((["--cv", "leave-one-path-out", "--kind", "knn", "--paths", f, "--buckets", "100-"], "--buckets"),
             (["--cv", "leave-one-object-out", "--kind", "knn", "--paths", f], "at least two files"),
             (["--cv", "leave-one-object-out", "--kind", "knn", "--paths", f, red], "several hands"),
             (["--cv", "leave-one-path-out", "--kind", "knn", "--paths", f, "--target-paths", "1"],
              "--target-paths"),
             (["--cv", "leave-one-path-out", "--kind", "nn", "--paths", f, "--epochs", "0"], "--epochs"),
             (["--cv", "leave-one-path-out", "--kind", "knn", "--paths", f, "--uncertainty"],
              "--uncertainty: needs models with a rollout uncertainty"),
             (["--cv", "leave-one-path-out", "--kind", "nn", "--ensemble", "1", "--paths", f, "--uncertainty"],
              "--uncertainty: needs models with a rollout uncertainty"))
    for extra, words in cases:
        assert main(["evaluate", *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1
    out = str(tmp_path / "m.npz")
    for extra, words in ((["--epochs", "0"], "--epochs"), (["--ensemble", "-1"], "--ensemble"),
                         (["--hidden", "64,0"], "--hidden"), (["--variance-scale", "0"], "--variance-scale"),
                         (["--variance-scale", "nan"], "--variance-scale"),
                         (["--ensemble", "1", "--variance-scale", "2"], "--variance-scale: scales a rollout"),
                         (["--variance-exponent", "0.5"], "--variance-exponent: goes with --variance-scale"),
                         (["--variance-scale", "2", "--variance-exponent", "inf"], "--variance-exponent")):
        assert main(["train", "nn", "--data", f, *extra, "--out", out]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1


def test_real_data_gets_no_episode_context_by_default_however_many_episodes(rum_dir):
    from handplan.dynamics.training import CONTEXT_MIN_EPISODES, dataset_from_paths, train_model

    paths = [p for o in ("cyl30", "cyl35", "cyl45", "poly10", "poly6", "sqr30")
             for p in paths_from_file(rum_dir / f"testpaths_{o}_d_v0.pkl")]
    data = dataset_from_paths(paths, {"object": None})
    assert data.n_episodes >= CONTEXT_MIN_EPISODES
    assert not train_model("knn", data).context
    assert train_model("knn", data, context=True).context


def test_region_coverage_and_nll_on_a_synthetic_gaussian():
    rng = np.random.default_rng(0)
    n = 20_000
    L = np.array([[2.0, 0.0], [1.2, 0.5]])
    cov = np.broadcast_to(L @ L.T, (1, n, 2, 2))
    pred = rng.normal(size=(1, n, 2))
    real = pred + rng.standard_normal((1, n, 2)) @ L.T  # drawn from the predicted Gaussian
    d2, logdet = region_scores(pred, cov, real)
    assert window_coverage(d2[0], 0.5) == pytest.approx(0.5, abs=0.015)
    assert window_coverage(d2[0], 0.9) == pytest.approx(0.9, abs=0.01)
    # the expected NLL of a 2-D Gaussian is its entropy: log 2 pi + log det / 2 + 1
    entropy = np.log(2 * np.pi) + 0.5 * np.log(np.linalg.det(L @ L.T)) + 1.0
    assert window_nll(d2[0], logdet[0]) == pytest.approx(entropy, abs=0.03)
    # a covariance 4x too small: regions too tight, and the fitted variance scale puts it right
    d2_tight, logdet_tight = region_scores(pred, cov / 4, real)
    assert window_coverage(d2_tight[0], 0.9) < 0.5
    assert fit_variance_scale([d2_tight[0]]) == pytest.approx(4.0, rel=0.03)
    assert window_nll(d2_tight[0], logdet_tight[0], 4.0) == pytest.approx(window_nll(d2[0], logdet[0]), abs=1e-6)
    # a real position missing is not scored; a prediction lost is outside every region
    real[0, :10] = np.nan
    pred[0, 10:20] = np.nan
    d2, logdet = region_scores(pred, cov, real)
    assert np.isnan(d2[0, :10]).all() and np.isinf(d2[0, 10:20]).all()
    assert window_coverage(d2[0, :20], 0.9) == 0.0 and window_nll(d2[0, :20], logdet[0, :20]) == np.inf


def _horizon_law_windows(rng, scale: float, exponent: float, windows: int = 12) -> dict:
    """Windows of one object whose real errors at step t are drawn from N(0, scale * t^exponent * C_t),
    C_t = t^2 S the model's covariance: {bucket: [(d2, logdet), ...]}."""
    S = np.array([[1.0, 0.3], [0.3, 0.5]])
    out = {}
    for lo, hi in ((100, 199), (200, 399)):
        out[(lo, hi)] = []
        for _ in range(windows):
            h = int(rng.integers(lo, hi + 1))
            t = np.arange(1, h + 1, dtype=float)
            cov = t[:, None, None] ** 2 * S
            real = np.einsum("tij,tj->ti", np.linalg.cholesky(scale * t[:, None, None] ** exponent * cov),
                             rng.standard_normal((h, 2)))
            real[:3] = np.nan  # a few steps with no real position
            d2, logdet = region_scores(np.zeros((1, h, 2)), cov[None], real[None])
            out[(lo, hi)].append((d2[0], logdet[0]))
    return out


def test_the_variance_calibration_recovers_a_known_horizon_law():
    """Covariance growing as t^2 and real errors as 40 t^1.5: the calibration chosen object-out is
    40 x t^-0.5, each object's 90 % region then holds, and the coverage and NLL apply it per step."""
    rng = np.random.default_rng(3)
    groups = {f"obj{i}": _horizon_law_windows(rng, 40.0, -0.5) for i in range(4)}
    choice = fit_variance_calibration(groups)
    assert choice.calibration.exponent == -0.5 and choice.calibration.scale == pytest.approx(40.0, rel=0.05)
    assert choice.in_band == choice.cells == 8
    # the same figures whether the calibration is given or its factors per step are
    d2, logdet = groups["obj0"][(200, 399)][0]
    factors = choice.calibration.factors(len(d2))[1:]
    assert window_coverage(d2, 0.9, choice.calibration) == window_coverage(d2, 0.9, factors)
    assert window_nll(d2, logdet, choice.calibration) == pytest.approx(window_nll(d2, logdet, factors))
    # calibrated, the 90 % region holds; one scale for every step leaves the early steps far too wide
    cal = np.mean([window_coverage(d, 0.9, choice.calibration) for b in groups["obj1"].values() for d, _ in b])
    assert cal == pytest.approx(0.9, abs=0.02)
    one = fit_variance_scale([d for g in groups.values() for b in g.values() for d, _ in b])
    nll = {name: np.median([window_nll(d, ld, c) for b in groups["obj1"].values() for d, ld in b])
           for name, c in (("calibrated", choice.calibration), ("one scale", one))}
    assert nll["calibrated"] < nll["one scale"] - 0.1
    # one object alone leaves nothing out: one scale, the pooled 90 % region
    alone = fit_variance_calibration({"obj0": groups["obj0"]})
    assert alone.calibration == VarianceCalibration(fit_variance_scale([d for b in groups["obj0"].values()
                                                                         for d, _ in b]), 0.0)


def test_the_median_scale_is_not_pulled_by_one_object_unlike_the_rest():
    """Four objects whose errors need a scale of 10 and one needing 400: fitted on all five, the
    median of the objects' own scales stays near 10 where the pooled steps' would not."""
    rng = np.random.default_rng(4)
    groups = {f"obj{i}": _horizon_law_windows(rng, 10.0, 0.0, windows=6) for i in range(4)}
    groups["odd"] = _horizon_law_windows(rng, 400.0, 0.0, windows=6)
    choice = fit_variance_calibration(groups, exponents=(0.0,))
    assert choice.estimator == "median" and choice.calibration.scale == pytest.approx(10.0, rel=0.15)
    pooled = [c for c in choice.candidates if c[1] == "pooled"][0]
    assert pooled[2] < choice.in_band  # the pooled scale keeps fewer objects' regions within the band
    with pytest.raises(InputError, match="no scored rollout"):
        fit_variance_calibration({"none": {(100, 199): [(np.full(5, np.nan), np.full(5, np.nan))]}})


def test_train_stores_a_variance_scale_the_model_applies(rum_dir, tmp_path):
    f = str(rum_dir / "testpaths_cyl35_d_v0.pkl")
    out = tmp_path / "m.npz"
    assert main(["train", "nn", "--data", f, "--holdout-paths", "1,2,3,4,5", "--epochs", "1", "--ensemble", "2",
                 "--hidden", "8", "--variance-scale", "2.5", "--out", str(out)]) == 0
    model = load_model(out)
    assert model.variance_scale == 2.5
    path = paths_from_file(f)[0]
    starts, acts = path.states[[0, 40]], np.stack([path.actions[:20], path.actions[40:60]])
    raw = model.rollout_dist(starts, acts, raw=True).cov
    assert raw[:, -1].any()
    np.testing.assert_allclose(model.rollout_dist(starts, acts).cov, 2.5 * raw)
    # with an exponent the covariance of step t is 2.5 * t^-0.5 times the raw one
    assert main(["train", "nn", "--data", f, "--holdout-paths", "1,2,3,4,5", "--epochs", "1", "--ensemble", "2",
                 "--hidden", "8", "--variance-scale", "2.5", "--variance-exponent", "-0.5", "--out", str(out)]) == 0
    model = load_model(out)
    assert model.variance_calibration == VarianceCalibration(2.5, -0.5)
    raw = model.rollout_dist(starts, acts, raw=True).cov
    t = np.maximum(np.arange(21), 1.0)
    np.testing.assert_allclose(model.rollout_dist(starts, acts).cov, 2.5 * t[None, :, None, None] ** -0.5 * raw)


def test_one_smoother_bridges_gaps_or_leaves_them_out():
    rng = np.random.default_rng(0)
    v = np.cumsum(rng.normal(0, 0.3, 80))
    full = smooth_series(v, 21)
    assert np.array_equal(full, smooth_series(v, 21, bridge=False))  # no gap: the same either way
    assert np.array_equal(smooth_positions(np.column_stack([v, -v]), 21)[:, 1], smooth_series(-v, 21))
    gap = v.copy()
    gap[30:40] = np.nan
    bridged, dropped = smooth_series(gap, 21), smooth_series(gap, 21, bridge=False)
    assert np.isnan(bridged[30:40]).all() and np.isnan(dropped[30:40]).all()  # unseen steps stay unseen
    # bridged, the steps after the gap keep their place in time; left out, they close up on the ones before
    filled = gap.copy()
    filled[30:40] = np.interp(np.arange(30, 40), [29, 40], [gap[29], gap[40]])
    assert np.allclose(bridged[41:], smooth_series(filled, 21)[41:])
    kept = np.r_[gap[:30], gap[40:]]
    assert np.allclose(dropped[40:], smooth_series(kept, 21)[30:])
    # an angle is smoothed unwrapped: a path turning through pi is not pulled back to zero
    turn = np.linspace(2.8, 3.6, 50)
    wrapped = (turn + np.pi) % (2 * np.pi) - np.pi
    got = smooth_series(wrapped, 9, angle=True)
    assert np.allclose(np.unwrap(got), np.unwrap(smooth_series(turn, 9)), atol=1e-12)
    assert np.abs(got).max() <= np.pi
