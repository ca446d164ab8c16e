"""Transition models behind one protocol: shapes, NaN columns, persistence, accuracy."""

import numpy as np
import pytest

from handplan.bench import evaluate as ev
from handplan.data.collection import CollectionConfig, collect, run_episode
from handplan.dynamics import LearnedModel, SimModel, TransitionModel, load_model
from handplan.dynamics.training import dataset_from_paths, train_model
from handplan.errors import InputError
from handplan.layout import COLUMN_INDEX

FAST = {"nn": {"epochs": 30}, "gp": {}, "local-gp": {}, "knn": {}}


@pytest.fixture(scope="session")
def sim_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "cyl35.npz"
    return collect(CollectionConfig(object="cyl35", transitions=6000, seed=11, max_episode_steps=600), out)


@pytest.fixture(scope="session")
def sim_paths():
    """Held-out sim episodes whose actions change every few steps (where a model earns its keep)."""
    config = CollectionConfig(object="cyl35", seed=99, max_episode_steps=300, hold_steps=(5, 40))
    episodes = [run_episode(config, i) for i in range(3)]
    return [ev.EvalPath(np.vstack([e.states, e.next_states[-1:]]), e.actions, f"p{i}")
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


def test_leave_one_path_out_on_a_real_file_grows_with_horizon(rum_dir):
    paths = ev.paths_from_file(rum_dir / "testpaths_cyl35_d_v0.pkl")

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
    with pytest.raises(InputError, match="not a handplan model .a handplan dataset"):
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
