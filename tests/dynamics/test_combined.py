"""Joined ensembles: the members of two NN models of different normalisations as one model."""

import numpy as np
import pytest

from handplan.dynamics import load_model
from handplan.dynamics.combined import joined_ensemble, member_subset
from handplan.dynamics.training import train_model
from handplan.errors import InputError


@pytest.fixture(scope="module")
def two_models(shoot_data):
    """Two small ensembles of cyl35 trained on disjoint halves of the episodes (so their
    normalisations differ), with different member counts."""
    episodes = np.unique(shoot_data.episode)
    half = np.isin(shoot_data.episode, episodes[: len(episodes) // 2])
    a = train_model("nn", shoot_data.subset(np.flatnonzero(half)), seed=0, epochs=5, hidden=(16, 16), ensemble=2)
    b = train_model("nn", shoot_data.subset(np.flatnonzero(~half)), seed=1, epochs=5, hidden=(16, 16), ensemble=3)
    return a, b


def _inside(models, shoot_data, n=200):
    """Rows whose features lie inside every model's box (so no clipping tells them apart)."""
    rows = shoot_data.states[:: max(1, len(shoot_data) // (4 * n))]
    acts = shoot_data.actions[:: max(1, len(shoot_data) // (4 * n))]
    ok = np.ones(len(rows), bool)
    for m in models:
        f = rows[:, m.feature_columns]
        ok &= ((f > m.norm["f_low"]) & (f < m.norm["f_high"])).all(axis=1)
    return rows[ok][:n], acts[ok][:n]


def test_the_joined_members_are_the_models_own_and_the_mean_weighs_each_member_alike(two_models, shoot_data, tmp_path):
    a, b = two_models
    assert not np.allclose(a.norm["x_mean"], b.norm["x_mean"])  # really two normalisations
    joined = joined_ensemble([a, b], info={"joined": "test"})
    assert joined.regressor.ensemble == 5 and joined.info["joined"] == "test"
    states, actions = _inside([a, b], shoot_data)
    assert len(states) > 50
    feats = states[:, b.feature_columns]
    members = joined.predict_member_features(feats, actions)
    own = np.concatenate([a.predict_member_features(feats, actions), b.predict_member_features(feats, actions)])
    # nets run in float32: the rewritten weights round differently, at ~1e-7 of the targets' scale
    np.testing.assert_allclose(members, own, atol=1e-5)
    mean = (2 * a.predict(states, actions) + 3 * b.predict(states, actions)) / 5
    np.testing.assert_allclose(joined.predict(states, actions)[:, b.feature_columns],
                               mean[:, b.feature_columns], atol=1e-5)
    # a file like any NN model's
    joined.save(tmp_path / "joined.npz")
    loaded = load_model(tmp_path / "joined.npz")
    np.testing.assert_allclose(loaded.predict(states, actions), joined.predict(states, actions), atol=1e-12)
    _, sd = loaded.predict_dist(states, actions)
    np.testing.assert_allclose(sd[:, b.feature_columns], own.std(axis=0), atol=1e-5)


def test_a_member_subset_weighs_less_and_bad_joins_are_refused(two_models, shoot_data):
    a, b = two_models
    states, actions = _inside([a, b], shoot_data)
    one = member_subset(b, [2])
    np.testing.assert_allclose(one.predict_member_features(states[:, b.feature_columns], actions)[0],
                               b.predict_member_features(states[:, b.feature_columns], actions)[2], atol=1e-12)
    assert joined_ensemble([a, one]).regressor.ensemble == 3
    with pytest.raises(InputError, match="member indices"):
        member_subset(b, [3])
    small = train_model("nn", shoot_data, seed=0, epochs=2, hidden=(8, 8), ensemble=2)
    with pytest.raises(InputError, match="hidden"):
        joined_ensemble([a, small])
    knn = train_model("knn", shoot_data)
    with pytest.raises(InputError, match="NN model"):
        joined_ensemble([a, knn])
