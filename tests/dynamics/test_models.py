"""Transition models behind one protocol: shapes, NaN columns, persistence, accuracy."""

import json

import numpy as np
import pytest

from handplan.bench import evaluate as ev
from handplan.cli import main
from handplan.collection.sim import CollectionConfig, collect, run_episode
from handplan.data.paths import EvalPath, paths_from_file, smooth_positions
from handplan.dynamics import LearnedModel, SimModel, TransitionModel, load_model
from handplan.dynamics.nn import NNRegressor
from handplan.dynamics.training import dataset_from_paths, train_model
from handplan.dynamics.uncertainty import Capability, CapabilityError, RolloutDistribution, VarianceCalibration, require
from handplan.errors import InputError
from handplan.layout import COLUMN_INDEX
from model_files import damaged_copies, damaged_copy  # noqa: E402  (tests/ is on sys.path)

# small models (the NN 2 x 64, not the reference's 2 x 200; the GPs with fewer neighbours and hyperparameter
# neighbourhoods): the same code, fitted in a second instead of 30. `models`' tests check shapes, files and NaN
# columns; the accuracy one (the NN and the k-NN against constant velocity) passes by ten times with them
FAST = {"nn": {"epochs": 30, "hidden": (64, 64)}, "gp": {"k1": 300, "k2": 30, "n_hyper_neighbourhoods": 4},
        "local-gp": {"k2": 30, "n_hyper_neighbourhoods": 4}, "knn": {}}


@pytest.fixture(scope="session")
def sim_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "cyl35.npz"
    return collect(CollectionConfig(object="cyl35", transitions=6000, seed=11, max_episode_steps=600), out)


@pytest.fixture(scope="session")
def sim_paths():
    """Held-out sim episodes whose actions change every few steps (where a model earns its keep)."""
    config = CollectionConfig(object="cyl35", seed=99, max_episode_steps=300, hold_steps=(5, 40))
    episodes = [run_episode(config, i) for i in range(3)]
    return [EvalPath(np.vstack([e.states, e.next_states[-1:]]), e.actions, f"p{i}")
            for i, e in enumerate(episodes) if e is not None]


@pytest.fixture(scope="session")
def models(sim_data):
    return {kind: train_model(kind, sim_data, seed=0, **opts) for kind, opts in FAST.items()}


@pytest.mark.parametrize("kind", list(FAST))
def test_predict_and_rollout_shapes_with_nan_for_unmodelled_columns(models, sim_data, kind):
    model = models[kind]
    assert isinstance(model, TransitionModel)
    assert model.features == ["x", "y", "load1", "load2"]
    s, a = sim_data.states[:8], sim_data.actions[:8]
    nxt = model.predict(s, a, episode_start=sim_data.states[:1])
    assert nxt.shape == (8, 13)
    modelled = [COLUMN_INDEX[f] for f in model.features]
    assert np.all(np.isfinite(nxt[:, modelled]))
    other = [i for i in range(13) if i not in modelled]
    assert np.all(np.isnan(nxt[:, other]))
    roll = model.rollout(s[0], sim_data.actions[:25], episode_start=s[0])
    assert roll.shape == (26, 13)
    np.testing.assert_array_equal(roll[0], s[0])
    np.testing.assert_allclose(roll[1, modelled], nxt[0, modelled], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kind", list(FAST))
def test_save_load_round_trip(models, sim_data, tmp_path, kind):
    model = models[kind]
    path = tmp_path / f"m_{kind}.pt"
    model.save(path)
    loaded = load_model(path)
    assert isinstance(loaded, LearnedModel) and loaded.features == model.features
    s, a = sim_data.states[100:140], sim_data.actions[100:140]
    np.testing.assert_allclose(loaded.predict(s, a, s[:1]), model.predict(s, a, s[:1]), rtol=1e-10, equal_nan=True)


def test_sim_model_is_a_transition_model_and_round_trips(tmp_path, sim_paths):
    sim = SimModel("cyl35", "blue")
    assert isinstance(sim, TransitionModel)
    path = sim_paths[0]
    roll = sim.rollout(path.states[0], path.actions[:50])
    assert sim.rollout(path.states[0], np.zeros((0, 2))).shape == (1, 13)  # no actions: the start alone
    assert roll.shape == (51, 13) and np.all(np.isfinite(roll))
    # the sim replaying its own path from the recorded start reproduces it closely
    assert np.max(np.abs(roll[:, :2] - path.states[:51, :2])) < 1.0
    sim.save(tmp_path / "sim.npz")
    again = load_model(tmp_path / "sim.npz")
    assert again.kind == "sim" and again.object_name == "cyl35"


def test_trained_model_beats_constant_velocity(models, sim_paths):
    horizons = (10, 50, 100)
    base = ev.rollout_errors(None, sim_paths, horizons, 30, positions=ev.constant_velocity_positions).median()
    for kind in ("nn", "knn"):
        errs = ev.rollout_errors(models[kind], sim_paths, horizons, 30).median()
        assert errs[100] < base[100], (kind, errs, base)
        assert errs[50] < base[50], (kind, errs, base)


def test_the_mean_step_per_action_baseline_replays_a_path_of_steady_steps():
    # two actions, each with a steady step: the baseline learns both and replays a mix of them exactly
    actions = np.array([[1.0, -1.0]] * 60 + [[-1.0, 1.0]] * 60)
    steps = np.where(actions[:, :1] > 0, [0.1, 0.02], [-0.05, 0.0])
    states = np.zeros((121, 13))
    states[1:, :2] = np.cumsum(steps, axis=0)
    train = EvalPath(states, actions)
    predict = ev.action_mean_positions([train], smooth_window=1)
    mixed = np.array([[-1.0, 1.0]] * 5 + [[1.0, -1.0]] * 5 + [[0.0, 1.5]] * 5)
    test = EvalPath(np.zeros((16, 13)), mixed)
    out = predict(test, np.array([0, 5]), 5)
    assert out[0, -1] == pytest.approx([-0.25, 0.0])
    assert out[1, -1] == pytest.approx([0.5, 0.1])
    assert np.all(np.diff(predict(test, np.array([10]), 5)[0], axis=0) == 0.0)  # an action never seen: still
    still = ev.still_positions(test, np.array([3]), 4)
    assert still.shape == (1, 4, 2) and np.all(still == 0.0)


def test_leave_one_path_out_on_a_real_file_grows_with_horizon(rum_dir):
    paths = paths_from_file(rum_dir / "testpaths_cyl35_d_v0.pkl")

    def train(subset):
        return train_model("nn", dataset_from_paths(subset, {"object": "cyl35"}), seed=0, epochs=15)

    errs, per_path = ev.leave_one_path_out(train, paths[:3], horizons=(10, 100), starts_per_path=10)
    med = errs.median()
    assert np.isfinite(med[10]) and np.isfinite(med[100])
    assert med[100] > med[10]
    assert len(per_path) == 3


def test_bad_model_files_and_inputs(tmp_path, sim_data, models):
    with pytest.raises(InputError, match="not found"):
        load_model(tmp_path / "none.npz")
    data_file = tmp_path / "d.npz"
    sim_data.save(data_file)
    with pytest.raises(InputError, match=r"not a handplan model file \(a handplan dataset"):
        load_model(data_file)
    (tmp_path / "junk.pt").write_bytes(b"\x00junk")
    with pytest.raises(InputError, match="junk.pt"):
        load_model(tmp_path / "junk.pt")
    m = train_model("knn", sim_data, context=True)
    assert m.context == m.features
    with pytest.raises(InputError, match="episode_start"):
        m.predict(sim_data.states[:2], sim_data.actions[:2])
    constant = sim_data.subset(np.arange(50))
    constant.next_states[:] = constant.states
    with pytest.raises(InputError, match="constant"):
        train_model("knn", constant)


def test_model_file_of_another_version_is_refused(tmp_path, models):
    import json

    path = tmp_path / "m.npz"
    models["knn"].save(path)
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = json.loads(str(arrays["__header__"]))
    header["version"] = 99
    arrays["__header__"] = np.array(json.dumps(header))
    np.savez(tmp_path / "v99.npz", **arrays)
    with pytest.raises(InputError, match="version"):
        load_model(tmp_path / "v99.npz")


def _real_dataset(rum_dir, obj="sqr30", n=2):
    return dataset_from_paths(paths_from_file(rum_dir / f"testpaths_{obj}_d_v0.pkl")[:n], {"object": obj})


def test_smoothing_matches_the_evaluation_reference_and_spares_the_drop(rum_dir):
    from handplan.dynamics.training import smooth_trajectories

    path = paths_from_file(rum_dir / "testpaths_cyl35_d_v0.pkl")[0]
    data = dataset_from_paths([path], {"object": "cyl35"})
    data.failed[-1] = True
    smooth = smooth_trajectories(data)
    m = len(data) - 1  # transitions before the drop
    ref = smooth_positions(path.states[:m + 1, :2])
    np.testing.assert_allclose(smooth.next_states[:m, :2], ref[1:], atol=1e-12)
    assert np.abs(smooth.states[:, :2] - data.states[:, :2]).max() > 0.1  # it did smooth
    np.testing.assert_array_equal(smooth.next_states[-1], data.next_states[-1])  # the drop kept raw
    np.testing.assert_array_equal(smooth.states[:, 11:], data.states[:, 11:])  # loads untouched
    np.testing.assert_array_equal(smooth.actions, data.actions)


def test_mirror_image_swaps_actions_fingers_and_loads_and_is_an_involution(rum_dir):
    from handplan.dynamics.training import _mirror_rows, mirror_augment, mirror_centre

    data = _real_dataset(rum_dir, "cyl35")
    c = mirror_centre(data)
    assert 20.0 < c < 35.0  # mm: between the fingers
    both = mirror_augment(data, c)
    n = len(data)
    assert len(both) == 2 * n and both.n_episodes == 2 * data.n_episodes
    np.testing.assert_array_equal(both.actions[n:], data.actions[:, ::-1])
    mirrored = both.states[n:]
    np.testing.assert_allclose(mirrored[:, 0], 2 * c - data.states[:, 0])
    np.testing.assert_array_equal(mirrored[:, 11], -data.states[:, 12])
    np.testing.assert_array_equal(mirrored[:, 4], data.states[:, 6])  # f1y <- f2y
    assert np.isnan(mirrored[:, 2]).all()
    back = _mirror_rows(mirrored, c)
    keep = [i for i in range(13) if i != 2]
    np.testing.assert_allclose(back[:, keep], data.states[:, keep], atol=1e-9)


def test_the_mirror_image_is_added_to_a_few_real_paths_but_not_to_many_pooled_ones(rum_dir):
    from handplan.data.dataset import Dataset
    from handplan.dynamics.training import MIRROR_MAX_EPISODES

    few = _real_dataset(rum_dir, "sqr30", 6)
    pooled = Dataset.concatenate([_real_dataset(rum_dir, o, 6) for o in ("sqr30", "cyl30", "cyl35", "poly10")])
    assert few.n_episodes < MIRROR_MAX_EPISODES <= pooled.n_episodes
    assert train_model("knn", few).info["mirror_centre_mm"] is not None
    assert train_model("knn", pooled).info["mirror_centre_mm"] is None
    assert train_model("knn", pooled, mirror=True).info["mirror_centre_mm"] is not None


def test_real_data_defaults_are_recorded_and_sim_data_keeps_its_own(rum_dir, sim_data, tmp_path):
    real = train_model("knn", _real_dataset(rum_dir, "sqr30"))
    assert real.features == ["x", "y", "load1", "load2"]  # no angle on real data
    assert real.info["smooth_window"] == 21 and real.info["mirror_centre_mm"] is not None
    path = tmp_path / "real.npz"
    real.save(path)
    loaded = load_model(path)
    assert loaded.info["smooth_window"] == 21 and loaded.info["mirror_centre_mm"] == real.info["mirror_centre_mm"]
    s = _real_dataset(rum_dir, "sqr30", 1).states[:5]
    np.testing.assert_allclose(loaded.predict(s, np.ones((5, 2))), real.predict(s, np.ones((5, 2))), equal_nan=True)
    sim = train_model("knn", sim_data)
    assert sim.info["smooth_window"] == 0 and sim.info["mirror_centre_mm"] is None
    from handplan.dynamics.training import REAL_NN_HIDDEN

    nn = train_model("nn", _real_dataset(rum_dir, "sqr30"), epochs=2, threads=1)
    assert nn.regressor.hidden == REAL_NN_HIDDEN
    assert load_model(nn.save(tmp_path / "nn.npz") or tmp_path / "nn.npz").regressor.hidden == REAL_NN_HIDDEN
    assert train_model("nn", _real_dataset(rum_dir, "sqr30"), epochs=2, hidden=(8,), threads=1).regressor.hidden == (8,)
    raw = train_model("knn", _real_dataset(rum_dir, "sqr30"), smooth=0, mirror=False)
    assert raw.info["smooth_window"] == 0 and raw.info["transitions"] == real.info["transitions"] // 2
    with pytest.raises(InputError, match="angle"):
        train_model("knn", _real_dataset(rum_dir, "sqr30"), ["x", "y", "angle"], mirror=True)
    with pytest.raises(InputError, match="window"):
        train_model("knn", sim_data, smooth=-1)


def test_train_holdout_paths_keeps_those_paths_out(rum_dir, tmp_path, capsys):
    """`--holdout-paths` on a RUM validation file trains on the other paths only."""

    f = rum_dir / "testpaths_cyl35_d_v0.pkl"
    paths = paths_from_file(f)
    out = []
    for extra in ([], ["--holdout-paths", "0"]):
        assert main(["train", "knn", "--data", str(f), "--out", str(tmp_path / "m.npz"), "--json", *extra]) == 0
        out.append(json.loads(capsys.readouterr().out)["transitions"])
    held = len(paths[0].states) - 1
    assert out[1] < out[0] and out[0] - out[1] >= 0.5 * held


def test_leave_one_path_out_folds_are_the_same_on_a_process_pool(rum_dir):
    from handplan.bench import evaluate as ev
    from handplan.executor import get_executor

    paths = paths_from_file(rum_dir / "testpaths_cyl35_d_v0.pkl")[:3]
    setup = ev.FoldSetup(paths, "knn", {"object": "cyl35"}, {}, (10, 50), 5, 0)
    with get_executor("local", 1) as here, get_executor("local", 2) as pool:
        a, per_a = ev.leave_one_path_out_on(here, setup)
        b, per_b = ev.leave_one_path_out_on(pool, setup)
    same = [{k: v for k, v in row.items() if k != "fit_seconds"} for row in per_a]
    assert same == [{k: v for k, v in row.items() if k != "fit_seconds"} for row in per_b] and len(per_a) == 3
    for h in (10, 50):
        assert np.array_equal(a.rmse[h], b.rmse[h]) and len(a.rmse[h]) > 0


def test_pooled_paths_join_every_fold_and_pool_files_are_checked(rum_dir, capsys):
    from handplan.bench import evaluate as ev
    from handplan.cli import main

    paths = paths_from_file(rum_dir / "testpaths_cyl45_d_v0.pkl")[:2]
    pooled = tuple(paths_from_file(rum_dir / "testpaths_cyl35_d_v0.pkl")[:2])
    alone = ev.run_fold(ev.FoldSetup(paths, "knn", {"object": "cyl45"}, {}, (10, 50), 5, 0), 0).errors
    joined = ev.run_fold(ev.FoldSetup(paths, "knn", {"object": "cyl45"}, {}, (10, 50), 5, 0, pooled), 0).errors
    # the same starts, other training data: other (finite) errors
    assert all(np.isfinite(joined.rmse[h]).all() and len(joined.rmse[h]) == len(alone.rmse[h]) for h in (10, 50))
    assert not np.array_equal(alone.rmse[50], joined.rmse[50])
    f, red = rum_dir / "testpaths_cyl35_d_v0.pkl", rum_dir / "testpaths_cyl35_red_d_v0.pkl"
    for pool, words in ((f, "also cross-validated"), (red, "recorded on hand red")):
        assert main(["evaluate", "--cv", "leave-one-path-out", "--kind", "knn", "--paths", str(f),
                     "--pool", str(pool)]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1


# ---------------------------------------------------------------------- damaged model files

def _damaged(model, tmp_path, mutate):
    """`model` saved, then its header and arrays changed by `mutate(header, arrays)`."""
    good = tmp_path / "good.npz"
    model.save(good)
    return damaged_copy(good, tmp_path / "damaged.npz", mutate)


def _set(mapping, key, value):
    mapping[key] = value


_DAMAGE = {
    "no features": ("nn", lambda h, a: h.pop("features"), "features", "expected a list of distinct state columns"),
    "unknown column": ("nn", lambda h, a: _set(h, "features", ["x", "speed"]), "features", "expected a list"),
    "no regressor config": ("nn", lambda h, a: h.pop("regressor_config"), "regressor_config", "expected a mapping"),
    "missing weight": ("nn", lambda h, a: a.pop("reg/W2"), "reg", "missing W2"),
    "wrong weight shape": ("nn", lambda h, a: _set(a, "reg/W1", a["reg/W1"][:, :-1]), "reg", "does not match"),
    "2-d weights": ("nn", lambda h, a: _set(a, "reg/W1", a["reg/W1"][0]), "reg", "expected weights"),
    "NaN weight": ("nn", lambda h, a: a["reg/W1"].flat.__setitem__(3, np.nan), "reg/W1", "NaN or infinite"),
    "inf bias": ("nn", lambda h, a: a["reg/b2"].flat.__setitem__(0, np.inf), "reg/b2", "NaN or infinite"),
    "norm shape": ("nn", lambda h, a: _set(a, "norm/x_mean", a["norm/x_mean"][:-1]), "norm/x_mean", "expected shape (6,)"),
    "norm missing": ("knn", lambda h, a: a.pop("norm/y_std"), "norm/y_std", "missing array"),
    "zero std": ("knn", lambda h, a: a["norm/x_std"].__setitem__(0, 0.0), "norm/x_std", "positive"),
    "context without inputs": ("knn", lambda h, a: _set(h, "context", ["x"]), "norm/x_mean", "expected shape (7,)"),
    "knn rows": ("knn", lambda h, a: _set(a, "reg/Y", a["reg/Y"][:-1]), "reg", "expected X (N, d_in)"),
    "knn width": ("knn", lambda h, a: _set(a, "reg/X", a["reg/X"][:, :-1]), "reg", "maps 5 inputs"),
    "gp hyper": ("local-gp", lambda h, a: _set(a, "reg/log_lengthscales", a["reg/log_lengthscales"][:, :-1]),
                 "reg", "log_lengthscales"),
    "unknown regressor": ("gp", lambda h, a: _set(h, "regressor", "svm"), "regressor", "unknown regressor"),
}


@pytest.mark.parametrize("damage", sorted(_DAMAGE))
def test_damaged_model_files_are_one_line_errors(models, tmp_path, damage):
    kind, mutate, field, text = _DAMAGE[damage]
    path = _damaged(models[kind], tmp_path, mutate)
    with pytest.raises(InputError) as exc:
        load_model(path)
    assert exc.value.source == str(path) and exc.value.field == field, str(exc.value)
    assert text in str(exc.value)


def test_open_box_bounds_may_be_infinite(models, tmp_path):
    path = _damaged(models["knn"], tmp_path, lambda h, a: a["norm/f_high"].__setitem__(0, np.inf))
    assert np.isinf(load_model(path).norm["f_high"][0])


def test_damaged_sim_model_and_a_directory(tmp_path):
    path = _damaged(SimModel(), tmp_path, lambda h, a: h.pop("object"))
    with pytest.raises(InputError, match="object: expected one of"):
        load_model(path)
    with pytest.raises(InputError, match="is a directory, expected a handplan model file"):
        load_model(tmp_path)


def test_model_files_truncated_or_bit_flipped(models, tmp_path):
    good = tmp_path / "good.npz"
    models["nn"].save(good)
    data = good.read_bytes()
    rng = np.random.default_rng(5)
    path = tmp_path / "fuzzed.npz"
    loaded = 0
    for damaged in damaged_copies(data, rng, 80, truncated=lambda trial: trial % 4 == 0, flips=2):
        path.write_bytes(damaged)
        try:
            model = load_model(path)
        except InputError as exc:
            assert "\n" not in str(exc) and len(str(exc)) < 500
            continue
        loaded += 1  # a flip inside weight data: still a well-formed model
        out = model.predict(np.zeros((1, 13)), np.zeros((1, 2)))
        assert out.shape == (1, 13)
    assert loaded < 80


def test_models_keep_their_training_range_and_warn_beyond_it(models, sim_data, tmp_path):
    from handplan.data.transitions import fail_labels
    from handplan.dynamics.coverage import coverage_warnings

    model = models["knn"]
    kept = sim_data.states[~fail_labels(sim_data, k_before=5)]
    lo, hi = model.training_range()["y"]
    assert lo == pytest.approx(kept[:, 1].min()) and hi == pytest.approx(kept[:, 1].max())
    path = tmp_path / "m.npz"
    model.save(path)
    loaded = load_model(path)
    assert loaded.training_range() == model.training_range()
    x0 = float(np.median(kept[:, 0]))
    inside = (x0, float(np.median(kept[:, 1])))
    assert coverage_warnings(loaded, goal=inside, path=np.array([inside, inside])) == []
    below = (x0, lo - 4.0)
    warnings = coverage_warnings(loaded, goal=below, path=np.array([inside, below, below]))
    assert len(warnings) == 2 and "outside the model's training data" in warnings[0]
    assert warnings[1].startswith("2 of 3 points of the plan")
    assert coverage_warnings(SimModel("cyl35"), goal=below) == []  # the simulator covers everything
    # a file saved before the range was stored: the feature box less its margin
    loaded.info.pop("feature_range")
    assert loaded.training_range()["y"] == pytest.approx((lo, hi))


def test_a_model_scored_on_its_own_training_paths_is_told_so(rum_dir, tmp_path, capsys):
    """The model file fingerprints the episodes it was trained on: `evaluate` warns about the paths it
    saw (and only those), and the transfer curve, which scores held-out paths, refuses such a base."""
    import json

    from handplan import cli

    f = str(rum_dir / "testpaths_cyl35_d_v0.pkl")
    model = str(tmp_path / "m.npz")
    assert cli.main(["train", "knn", "--data", f, "--holdout-paths", "0", "--out", model]) == 0
    capsys.readouterr()
    assert cli.main(["evaluate", "--model", model, "--paths", f, "--horizons", "10", "--buckets", "none",
                     "--starts", "2", "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["files"][f]["trained_on_paths"] == [1, 2, 3, 4, 5]
    assert "trained on 5 of the 6 paths" in err and "not a held-out score" in err
    assert cli.main(["evaluate", "--transfer-from", model, "--paths", f, "--budgets", "0"]) == 2
    assert "was trained on 5 of these paths" in capsys.readouterr().err
    other = str(rum_dir / "testpaths_cyl30_d_v0.pkl")  # never trained on: no warning
    assert cli.main(["evaluate", "--model", model, "--paths", other, "--horizons", "10", "--buckets", "none",
                     "--starts", "2"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_evaluate_scores_a_files_failed_paths_apart_from_its_successful_ones(rum_dir, tmp_path, capsys):
    import json

    from handplan import cli

    model = str(tmp_path / "m.npz")
    assert cli.main(["train", "knn", "--data", str(rum_dir / "testpaths_cyl30_d_v0.pkl"), "--out", model]) == 0
    f = str(rum_dir / "testpaths_cyl35_d_v0.pkl")  # path 4 dropped the object: success flag False
    capsys.readouterr()
    assert cli.main(["evaluate", "--model", model, "--paths", f, "--horizons", "10", "--buckets", "10-30",
                     "--starts", "5", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)["files"][f]
    ok, failed = rep["by_success"]["successful"], rep["by_success"]["failed"]
    assert (ok["paths"], failed["paths"]) == (5, 1)
    assert ok["10-30"]["samples"] == 25 and failed["10-30"]["samples"] == 5
    assert rep["by_bucket"]["10-30"]["samples"] == 30
    assert failed["10-30"]["median"] != ok["10-30"]["median"]


def test_own_paths_are_pooled_only_when_their_held_out_tails_say_so(rum_dir, tmp_path, capsys):
    """`train --own`: the pooled model is kept only if it rolls out better on the own paths' tails;
    the model file says which, and what it was trained on."""
    import json

    from handplan import cli
    from handplan.bench.own_paths import guarded_model, own_paths_model, split_path

    own = paths_from_file(rum_dir / "testpaths_cyl35_d_v0.pkl")[:1]
    head, tail = split_path(own[0])
    assert len(head.states) + len(tail.states) == len(own[0].states) + 1
    assert np.array_equal(head.states[-1], tail.states[0]) and len(head.actions) == len(head.states) - 1
    assert np.array_equal(np.vstack([head.actions, tail.actions]), own[0].actions)
    others = paths_from_file(rum_dir / "testpaths_poly10_d_v0.pkl")[:2]
    zero = train_model("knn", dataset_from_paths(others, {"object": None}))
    model, choice = guarded_model("knn", others, own, {"object": None}, zero_shot=zero)
    assert (choice.chosen == "pooled") == (choice.pooled_mm < choice.zero_shot_mm) and choice.tails == 1
    assert (model is zero) == (choice.chosen == "zero-shot")

    files = {}
    for name, paths in (("others", others), ("own", own)):
        files[name] = str(tmp_path / f"{name}.npz")
        dataset_from_paths(paths, {"object": None}).save(files[name])
    out = str(tmp_path / "m.npz")
    # `train --own` (own_paths_model): a kind without ensemble members is taken whole, past the margin
    kept, own_choice = own_paths_model("knn", others, own, {"object": None}, zero_shot=zero)
    assert own_choice.chosen in ("pooled", "zero-shot") and own_choice.members == ()
    assert (own_choice.chosen == "pooled") == (own_choice.pooled_mm < (1 - own_choice.margin) * own_choice.zero_shot_mm)
    assert cli.main(["train", "knn", "--data", files["others"], "--own", files["own"], "--out", out, "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["own_paths"] == own_choice.to_dict() and "--own:" in captured.err
    assert cli.main(["train", "knn", "--data", files["others"], "--own", files["own"], "--prior", "sim",
                     "--out", out]) == 2


def test_data_recorded_on_a_hand_trains_as_real_data_whatever_its_strategy(tmp_path):
    """`collect --real` (on the hand or its emulator) names the sim's strategies; its metadata says where it was
    recorded, and that decides: smoothed, no angle, as RUM files are."""
    from handplan.data.dataset import Dataset
    from handplan.dynamics.training import REAL_SMOOTH_WINDOW, is_simulated

    sim = collect(CollectionConfig(object="sqr30", transitions=400, seed=3, max_episode_steps=200),
                  tmp_path / "sim.npz")
    for strategy in ("naive", "validation"):
        recorded = Dataset(states=sim.states, actions=sim.actions, next_states=sim.next_states, failed=sim.failed,
                           episode=sim.episode, metadata=dict(sim.metadata, strategy=strategy,
                                                              collected_on="real hand"))
        assert not is_simulated(recorded)
        model = train_model("knn", recorded)
        assert model.info["smooth_window"] == REAL_SMOOTH_WINDOW and "angle" not in model.features
    assert is_simulated(sim)
    model = train_model("knn", sim)
    assert model.info["smooth_window"] == 0 and "angle" in model.features


# --------------------------------------------------------------------------- capabilities and uncertainty

@pytest.fixture(scope="module")
def small_models(tmp_path_factory):
    """Tiny models of each uncertainty kind on a short sim dataset (fast to fit)."""
    out = tmp_path_factory.mktemp("small") / "cyl35.npz"
    data = collect(CollectionConfig(object="cyl35", transitions=800, seed=5, max_episode_steps=300), out)
    return {"nn": train_model("nn", data, seed=0, ensemble=3, hidden=[16, 16], epochs=4),
            "local-gp": train_model("local-gp", data, seed=0, k2=30, n_hyper_neighbourhoods=4),
            "knn": train_model("knn", data, seed=0)}


def _member_model(model, m):
    """Member m of an NN ensemble model as a model of its own (a single net, same normalisation)."""
    arrays = {k: v[m:m + 1] for k, v in model.regressor.arrays().items()}
    single = NNRegressor.from_saved(dict(model.regressor.config(), ensemble=1), arrays)
    return LearnedModel(single, model.features, model.context, model.norm, model.info)


def _starts(sim_paths, n=5):
    path = sim_paths[0]
    idx = np.arange(n) * 20
    acts = np.stack([path.actions[i:i + 30] for i in idx])
    return path.states[idx], acts, np.repeat(path.start[None], n, axis=0)


def test_ensemble_rollout_distribution_is_its_members_spread_about_the_rollout(small_models, sim_paths, tmp_path):
    model = small_models["nn"]
    assert model.regressor.ensemble == 3
    assert {Capability.FEATURE_STEP, Capability.ROLLOUT_UNCERTAINTY, Capability.CASADI} <= model.capabilities
    # float64 throughout (a copy: the fixture is shared), so the members are checked to 1e-9
    model = LearnedModel(NNRegressor.from_saved({**model.regressor.config(), "float32_min_rows": None},
                                                model.regressor.arrays()),
                         model.features, model.context, model.norm, model.info)
    starts, acts, es = _starts(sim_paths)
    dist = model.rollout_dist(starts, acts, es)
    # the mean path is the model's rollout, bit for bit
    np.testing.assert_array_equal(dist.mean, model.rollout_batch(starts, acts, es))
    members = np.stack([_member_model(model, m).rollout_batch(starts, acts, es) for m in range(3)], axis=1)
    k = [COLUMN_INDEX[f] for f in model.features]
    np.testing.assert_allclose(dist.samples, members[..., k], rtol=1e-9, atol=1e-9)
    dev = members[..., k] - members[..., k].mean(axis=1, keepdims=True)
    np.testing.assert_allclose(dist.cov, np.einsum("bmhi,bmhj->bhij", dev, dev) / 3, rtol=1e-9, atol=1e-12)
    assert dist.cov.shape == (5, 31, 4, 4) and not dist.cov[:, 0].any() and not dist.aleatoric
    assert np.trace(dist.position_cov()[:, -1], axis1=1, axis2=2).min() > 0
    # particles drawing a member at every step: seeded, each step one member's
    p1 = model.rollout_dist(starts, acts, es, particles=8, seed=1)
    assert p1.samples.shape == (5, 8, 31, 4)
    np.testing.assert_array_equal(p1.samples, model.rollout_dist(starts, acts, es, particles=8, seed=1).samples)
    np.testing.assert_array_equal(p1.mean, dist.mean)
    # a stored variance scale multiplies the covariance, survives the file, and `raw` skips it
    model.info["variance_scale"] = 4.0
    try:
        model.save(tmp_path / "scaled.npz")
    finally:
        del model.info["variance_scale"]
    loaded = load_model(tmp_path / "scaled.npz")
    assert loaded.variance_scale == 4.0
    np.testing.assert_allclose(loaded.rollout_dist(starts, acts, es).cov, 4.0 * dist.cov, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(loaded.rollout_dist(starts, acts, es, raw=True).cov, dist.cov, rtol=1e-9, atol=1e-12)
    assert loaded.variance_calibration == VarianceCalibration(4.0, 0.0)  # a file with a scale only: every step alike
    # a calibration a * t^b: the covariance of step t grows by t^b more than the raw one, the samples' spread by
    # its square root about the same mean path, and the file keeps both
    model.info.update(VarianceCalibration(4.0, 0.5).info())
    try:
        model.save(tmp_path / "horizon.npz")
    finally:
        del model.info["variance_scale"], model.info["variance_exponent"]
    loaded = load_model(tmp_path / "horizon.npz")
    assert loaded.variance_calibration == VarianceCalibration(4.0, 0.5)
    cal = loaded.rollout_dist(starts, acts, es)
    t = np.maximum(np.arange(31), 1.0)[None, :, None, None]
    np.testing.assert_allclose(cal.cov, 4.0 * np.sqrt(t) * dist.cov, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(cal.mean, dist.mean)
    means = dist.mean[..., k][:, None]
    np.testing.assert_allclose(cal.samples - means, 2.0 * t[..., 0] ** 0.25 * (dist.samples - means),
                               rtol=1e-9, atol=1e-9)
    ratio = np.trace(cal.position_cov()[:, 1:], axis1=2, axis2=3) / np.trace(dist.position_cov()[:, 1:],
                                                                            axis1=2, axis2=3)
    np.testing.assert_allclose(ratio, np.broadcast_to(4.0 * np.sqrt(np.arange(1, 31)), ratio.shape), rtol=1e-9)


def test_gp_rollout_distribution_moment_matches_from_the_one_step_variance(small_models, sim_paths):
    model = small_models["local-gp"]
    assert Capability.ROLLOUT_UNCERTAINTY in model.capabilities and Capability.CASADI not in model.capabilities
    starts, acts, es = _starts(sim_paths, 3)
    acts = acts[:, :8]
    dist = model.rollout_dist(starts, acts, es)
    np.testing.assert_array_equal(dist.mean, model.rollout_batch(starts, acts, es))
    assert dist.samples is None and dist.aleatoric
    # from a known start the first step's covariance is the GP's own one-step variance
    _, std = model.predict_dist(starts, acts[:, 0], es)
    k = [COLUMN_INDEX[f] for f in model.features]
    np.testing.assert_allclose(np.diagonal(dist.cov[:, 1], axis1=1, axis2=2), std[:, k] ** 2, rtol=1e-3)  # up to the rounding of sf2 - k K^-1 k
    # symmetric, positive semi-definite and growing along the rollout
    np.testing.assert_allclose(dist.cov, dist.cov.transpose(0, 1, 3, 2))
    assert np.linalg.eigvalsh(dist.cov[:, 1:]).min() > -1e-9
    var = np.trace(dist.position_cov(), axis1=2, axis2=3)
    assert (np.diff(var, axis=1) > 0).all()


def test_models_declare_their_capabilities_and_refuse_what_they_lack(small_models, sim_paths):
    sim = SimModel("cyl35")
    assert sim.capabilities == frozenset()
    with pytest.raises(CapabilityError, match=r"a sim model has no predictive distribution through a rollout"):
        require(sim, Capability.ROLLOUT_UNCERTAINTY)
    starts, acts, es = _starts(sim_paths, 2)
    rows = sim.rollout_batch(starts, acts[:, :5], es)
    point = RolloutDistribution.point(rows, sim.features)
    assert point.cov.shape == (2, 6, 13, 13) and not point.cov.any() and point.mean is rows
    single = _member_model(small_models["nn"], 0)
    assert single.capabilities == {Capability.FEATURE_STEP, Capability.CASADI, Capability.JACOBIAN}
    with pytest.raises(CapabilityError, match=r"learned \(nn\) model has no predictive distribution.*ensemble"):
        single.rollout_dist(starts, acts, es)
    knn = small_models["knn"]
    assert Capability.STEP_UNCERTAINTY in knn.capabilities and Capability.ROLLOUT_UNCERTAINTY not in knn.capabilities
    with pytest.raises(CapabilityError, match="differentiable"):
        knn.to_casadi()


def test_the_numpy_step_jacobian_is_the_casadi_graph_and_each_members_own(small_models, sim_paths):
    """`step_jacobian`: the step of `to_casadi` and its Jacobian, the members' mean and each member on
    its own state (as `step_members` steps them), against CasADi's and central differences."""
    import casadi as ca

    model = small_models["nn"]
    assert Capability.JACOBIAN in model.capabilities and Capability.JACOBIAN not in small_models["knn"].capabilities
    k = len(model.features)
    ctx_idx = [COLUMN_INDEX[c] for c in model.context]
    step = model.to_casadi("SX")
    f, u, c = ca.SX.sym("f", k), ca.SX.sym("u", 2), ca.SX.sym("c", len(ctx_idx))
    out = step(f, u, c) if ctx_idx else step(f, u)
    graph = ca.Function("g", [f, u, c], [out, ca.jacobian(out, f), ca.jacobian(out, u)])
    path = sim_paths[0]
    ctx = path.start[ctx_idx]
    rng = np.random.default_rng(4)
    for i in range(0, 120, 20):
        feats = path.states[i][[COLUMN_INDEX[n] for n in model.features]]
        action = rng.uniform(-1.5, 1.5, 2)
        nxt, A, B = model.step_jacobian(feats, action, ctx)
        want = [np.asarray(v) for v in graph(feats, action, ctx)]
        np.testing.assert_allclose(nxt, want[0].ravel(), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(A, want[1], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(B, want[2], rtol=1e-9, atol=1e-9)
        # the members, each from its own state: the values step_members gives, the Jacobians by differences
        parts = feats + rng.normal(0, 0.3, (3, k))
        each, Am, Bm = model.step_jacobian(parts, action, ctx, members=True)
        np.testing.assert_allclose(each, model.step_members(parts[:, None], action[None], ctx[None])[:, 0],
                                   rtol=1e-12, atol=1e-9)
        eps = 1e-6
        for j in range(k + 2):
            dp, dm = parts.copy(), parts.copy()
            up, um = action.copy(), action.copy()
            if j < k:
                dp[:, j] += eps
                dm[:, j] -= eps
            else:
                up[j - k] += eps
                um[j - k] -= eps
            diff = (model.step_jacobian(dp, up, ctx, members=True)[0]
                    - model.step_jacobian(dm, um, ctx, members=True)[0]) / (2 * eps)
            np.testing.assert_allclose(diff, (Am[:, :, j] if j < k else Bm[:, :, j - k]), rtol=1e-5, atol=1e-6)
    # a model whose step is more than its net (a transferred model's map) does not claim the net's
    from handplan.dynamics.transfer import TransferredModel

    moved = TransferredModel(model.regressor, model.features, model.context, model.norm, scale=np.full(k, 1.1))
    assert Capability.CASADI in moved.capabilities and Capability.JACOBIAN not in moved.capabilities
    with pytest.raises(CapabilityError, match="numpy Jacobian"):
        moved.step_jacobian(feats, action, ctx)


def test_calibration_scores_ride_on_the_same_rollouts(small_models, sim_paths):
    model = small_models["nn"]
    plain = ev.rollout_errors(model, sim_paths, (), 6, buckets=[(20, 40)])
    scored = ev.rollout_errors(model, sim_paths, (), 6, buckets=[(20, 40)], uncertainty=True)
    np.testing.assert_array_equal(plain.bucket_rmse[(20, 40)], scored.bucket_rmse[(20, 40)])
    cal = scored.calibration()[(20, 40)]
    assert cal["windows"] == len(scored.bucket_rmse[(20, 40)])
    assert 0 <= cal["coverage_50"] <= cal["coverage_90"] <= 1 and np.isfinite(cal["nll_median"])
    row = scored.summary()["by_bucket"]["20-40"]
    assert row["coverage_90"] == cal["coverage_90"] and "coverage_50" not in plain.summary()["by_bucket"]["20-40"]
    # a wider covariance holds more of the real positions
    assert scored.calibration(scale=100.0)[(20, 40)]["coverage_90"] >= cal["coverage_90"]
    with pytest.raises(CapabilityError):
        ev.rollout_errors(small_models["knn"], sim_paths, (), 2, buckets=[(20, 40)], uncertainty=True)


def test_a_bad_stored_variance_scale_is_a_one_line_error(small_models, tmp_path):
    for bad in (0, -1.0, "wide", True):
        broken = _damaged(small_models["nn"], tmp_path, lambda h, a, v=bad: _set(h["info"], "variance_scale", v))
        with pytest.raises(InputError, match="info.variance_scale: expected a positive number"):
            load_model(broken)
    for bad in ("steep", True, None):
        broken = _damaged(small_models["nn"], tmp_path, lambda h, a, v=bad: _set(h["info"], "variance_exponent", v))
        with pytest.raises(InputError, match="info.variance_exponent: expected a finite number"):
            load_model(broken)


def test_evaluate_reports_the_regions_of_a_model_file_and_refuses_one_without(small_models, rum_dir, tmp_path,
                                                                             capsys):
    f = str(rum_dir / "testpaths_cyl35_d_v0.pkl")
    for kind in ("nn", "knn"):
        small_models[kind].save(tmp_path / f"{kind}.npz")
    args = ["--paths", f, "--horizons", "10", "--buckets", "100-120", "--starts", "2", "--uncertainty"]
    assert main(["evaluate", "--model", str(tmp_path / "nn.npz"), *args, "--json"]) == 0
    cell = json.loads(capsys.readouterr().out)["files"][f]["by_bucket"]["100-120"]
    assert 0 <= cell["coverage_50"] <= cell["coverage_90"] <= 1 and cell["windows"] == cell["samples"]
    assert main(["evaluate", "--model", str(tmp_path / "nn.npz"), *args]) == 0
    assert "in 90 %" in capsys.readouterr().out
    assert main(["evaluate", "--model", str(tmp_path / "knn.npz"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert "no predictive distribution through a rollout" in err and len(err.splitlines()) == 1


def test_a_stop_signal_between_the_guarded_fits_keeps_no_model(rum_dir):
    """A choice made from fits cut short would say nothing true: a stop between them keeps none."""
    import signal

    from handplan import stopping
    from handplan.bench.own_paths import guarded_model

    own = paths_from_file(rum_dir / "testpaths_cyl35_d_v0.pkl")[:1]
    others = paths_from_file(rum_dir / "testpaths_poly10_d_v0.pkl")[:2]
    zero = train_model("knn", dataset_from_paths(others, {"object": None}))
    with stopping.handle_signals("test"), stopping.polled():
        signal.raise_signal(signal.SIGINT)  # recorded: the polled work checks between its units
        with pytest.raises(stopping.StopRequested) as stop:
            guarded_model("knn", others, own, {"object": None}, zero_shot=zero)
    assert "nothing" in stop.value.kept and not stopping.stop_requested()
