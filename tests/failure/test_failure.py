"""Failure classifiers and the action gate: labels, the eight classifiers,
their numpy form and files, the gate against what actually drops the object."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from handplan.collection.sim import CollectionConfig, collect
from handplan.data.dataset import Dataset
from handplan.data.rum import ClassifierData
from handplan.errors import InputError
from handplan.failure import (CLASSIFIER_NAMES, FailureClassifier, FailureGate, balanced_split, from_classifier_data,
                              from_dataset, load_labelled, prepare_splits, select, train_classifier)
from handplan.failure.classifier import evaluate, parse_classifier_names, query_time
from handplan.failure.compare import compare_classifiers
from handplan.failure.labels import check_contrast
from handplan.failure.probe import probe_actions
from handplan.layout import DISCRETE_ACTIONS

# long action holds: drops (opening) and overloads (closing) about once per
# 1,000 transitions, so a quick dataset has enough failure episodes
SIM = dict(object="cyl35", transitions=15_000, seed=3, hold_steps=(40, 200))


@pytest.fixture(scope="session")
def sim_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("failure") / "cyl35_holds.npz"
    collect(CollectionConfig(**SIM), path, workers=1)
    return path


@pytest.fixture(scope="session")
def split(sim_file):
    return prepare_splits([load_labelled(sim_file)], seed=0)[0]


@pytest.fixture(scope="session")
def trained(split):
    return {c.name: c for c in compare_classifiers(split, CLASSIFIER_NAMES, seed=0)}


def _inputs_around(split, n=300, seed=1):
    """Inputs inside and somewhat beyond the training range (not only training rows)."""
    rng = np.random.default_rng(seed)
    X = split.train.X
    lo, hi = X.min(axis=0), X.max(axis=0)
    span = hi - lo
    return rng.uniform(lo - 0.2 * span, hi + 0.2 * span, size=(n, X.shape[1]))


# ----------------------------------------------------------------------------- labels and splits

def _toy_dataset(n_episodes=12, length=40, fail_every=3, obj="cyl35", seed=0):
    rng = np.random.default_rng(seed)
    states, actions, failed, episode = [], [], [], []
    for e in range(n_episodes):
        s = rng.normal(size=(length, 13))
        s[:, 1] = 100 + rng.normal(size=length)
        f = np.zeros(length, bool)
        if e % fail_every == 0:
            f[-1] = True
            m = min(6, length)
            s[-m:, 1] += np.linspace(10, 40, m)  # the object climbs out before it drops
        states.append(s)
        actions.append(DISCRETE_ACTIONS[rng.integers(8, size=length)])
        failed.append(f)
        episode.append(np.full(length, e))
    states = np.concatenate(states)
    return Dataset(states=states, actions=np.concatenate(actions), next_states=states + 0.1,
                   failed=np.concatenate(failed), episode=np.concatenate(episode), metadata={"object": obj})


def test_labels_from_a_dataset_mark_the_failure_and_k_before():
    ds = _toy_dataset()
    d0 = from_dataset(ds, k_before=0)
    d5 = from_dataset(ds, k_before=5)
    assert d0.n_fail == 4 and d5.n_fail == 24
    assert d5.features == ["x", "y", "load1", "load2"] and d5.inputs[-2:] == ["a1", "a2"]
    assert d5.X.shape == (len(ds), 6)
    np.testing.assert_array_equal(d5.X[:, 4:], ds.actions)
    # the labelled rows are the last 6 of the failing episodes
    ends = np.flatnonzero(ds.failed)
    for i in ends:
        assert d5.y[i - 5:i + 1].all() and not d5.y[i - 6]
    # objects that are not circular get the angle
    assert from_dataset(_toy_dataset(obj="sqr30")).features == ["x", "y", "angle", "load1", "load2"]
    assert from_dataset(ds, features=["x", "y"]).X.shape[1] == 4


def test_nan_rows_are_dropped():
    ds = _toy_dataset()
    ds.states[3, 0] = np.nan
    d = from_dataset(ds)
    assert len(d) == len(ds) - 1 and d.info["dropped_nan"] == 1


def test_balanced_split_is_balanced_and_by_episode():
    d = from_dataset(_toy_dataset(n_episodes=30), k_before=5)
    train, test = balanced_split(d, 0.25, seed=0)
    assert train.n_fail == train.n_ok and test.n_fail == test.n_ok
    assert not set(train.groups) & set(test.groups)
    again = balanced_split(d, 0.25, seed=0)[0]
    np.testing.assert_array_equal(again.X, train.X)


def test_datasets_without_failures_or_with_only_failures_are_refused():
    ds = _toy_dataset(fail_every=1000)
    ds.failed[:] = False
    with pytest.raises(InputError, match="no failures"):
        prepare_splits([load_labelled_from(ds)])
    every = from_dataset(_toy_dataset(fail_every=1, length=5), k_before=10)
    with pytest.raises(InputError, match="every row is labelled a failure"):
        check_contrast(every)
    few = from_dataset(_toy_dataset(n_episodes=4, fail_every=3))
    with pytest.raises(InputError, match="need at least 3"):
        balanced_split(few)


def load_labelled_from(ds):
    from handplan.failure.labels import LabelledFile

    data = from_dataset(ds)
    return LabelledFile("toy.npz", data.object, data=data)


def _classifier_file(path, d=6, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(200, d))
    y = (X[:, 1] > 0.5).astype(int)
    obj = {"train_data": X[:150], "train_labels": y[:150], "test_data": X[150:], "test_labels": y[150:],
           "test_action_seq": rng.normal(size=(10, 2))}
    with open(path, "wb") as f:
        pickle.dump(obj, f, protocol=2)
    return path


def test_rum_classifier_files(tmp_path):
    f6 = load_labelled(_classifier_file(tmp_path / "classifier_data_t42_cyl35_d.obj", 6))
    assert f6.object == "cyl35" and f6.features == ["x", "y", "load1", "load2"]
    assert len(f6.train) == 150 and len(f6.test) == 50
    f7 = load_labelled(_classifier_file(tmp_path / "classifier_data_t42_sqr30_d.obj", 7))
    assert f7.features == ["x", "y", "angle", "load1", "load2"]
    with pytest.raises(InputError, match="cannot tell which state features"):
        load_labelled(_classifier_file(tmp_path / "classifier_data_t42_tri50_d.obj", 4))
    with pytest.raises(InputError, match="has 6 columns but the features"):
        load_labelled(tmp_path / "classifier_data_t42_cyl35_d.obj", features=["x", "y", "angle", "load1", "load2"])
    # a RUM file and a dataset of the same object with different feature sets
    mixed = [load_labelled(tmp_path / "classifier_data_t42_cyl35_d.obj", features=["x", "y", "angle", "load1"]),
             load_labelled_from(_toy_dataset(n_episodes=30))]
    with pytest.raises(InputError, match="mismatched feature sets"):
        prepare_splits(mixed)
    # a RUM file's own split is kept, each side balanced, and a classifier learns it
    split = prepare_splits([f6])[0]
    assert split.train.n_fail == split.train.n_ok and split.test.n_fail == split.test.n_ok
    clf = train_classifier("rbf-svm", split.train)
    assert evaluate(clf, split.test)["balanced_accuracy"] > 0.8
    assert from_classifier_data(ClassifierData(np.zeros((3, 6)), np.ones(3), np.zeros((0, 6)), np.zeros(0), None))[0].n_fail == 3


# ----------------------------------------------------------------------------- the eight classifiers

def test_the_sim_dataset_has_failures(split):
    assert split.train.n_fail >= 30 and split.test.n_fail >= 6
    assert not set(split.train.groups) & set(split.test.groups)


@pytest.mark.parametrize("name", CLASSIFIER_NAMES)
def test_each_classifier_beats_chance(trained, name):
    m = trained[name].metrics
    assert m["balanced_accuracy"] >= 0.7, m
    assert 0.0 <= m["precision"] <= 1.0 and 0.0 <= m["recall"] <= 1.0
    assert m["brier"] < 0.25  # better than always answering 0.5


@pytest.mark.parametrize("name", CLASSIFIER_NAMES)
def test_numpy_form_equals_sklearn_predict_proba(trained, split, name):
    clf = trained[name]
    for X in (split.test.X, _inputs_around(split)):
        expected = clf.estimator.predict_proba(X)[:, 1]
        np.testing.assert_allclose(clf.p_fail_inputs(X), expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", CLASSIFIER_NAMES)
def test_probabilities_are_in_unit_interval_and_thresholds_are_monotone(trained, split, name):
    clf = trained[name]
    X = np.vstack([split.test.X, _inputs_around(split, 500)])
    p = clf.p_fail_inputs(X)
    assert np.all((p >= 0) & (p <= 1))
    counts = [int(FailureGate(clf, t).allowed(np.zeros((1, 13)), np.zeros(2)).sum()) for t in (0, 1)]
    assert counts == [0, 1]
    previous = -1
    for t in np.linspace(0, 1, 41):
        n = int((p < t).sum())  # what the gate allows at threshold t
        assert n >= previous
        previous = n


@pytest.mark.parametrize("name", CLASSIFIER_NAMES)
def test_save_load_round_trip(trained, split, tmp_path, name):
    clf = trained[name]
    path = clf.save(tmp_path / f"{name}.npz")
    back = FailureClassifier.load(path)
    assert back.name == name and back.features == clf.features and back.threshold == clf.threshold
    assert back.metrics["balanced_accuracy"] == pytest.approx(clf.metrics["balanced_accuracy"])
    assert back.info["k_before"] == 5 and back.info["object"] == "cyl35" and back.estimator is None
    X = _inputs_around(split)
    np.testing.assert_allclose(back.p_fail_inputs(X), clf.p_fail_inputs(X), atol=1e-12)
    # plain arrays only: numpy reads the file with pickles disallowed
    with np.load(path, allow_pickle=False) as npz:
        assert all(npz[k].dtype != object for k in npz.files)


def test_classifier_files_are_checked(trained, tmp_path, sim_file):
    good = trained["rbf-svm"].save(tmp_path / "g.npz")
    with pytest.raises(InputError, match="no such file"):
        FailureClassifier.load(tmp_path / "missing.npz")
    with pytest.raises(InputError, match="a handplan dataset"):
        FailureClassifier.load(sim_file)
    with np.load(good) as npz:
        arrays = {k: npz[k] for k in npz.files}
    evil = dict(arrays, **{"model.support_vectors": np.array([object()], dtype=object)})
    np.savez(tmp_path / "evil.npz", **evil)
    with pytest.raises(InputError, match="pickled objects"):
        FailureClassifier.load(tmp_path / "evil.npz")
    broken = dict(arrays, **{"model.dual_coef": arrays["model.dual_coef"][:-1]})
    np.savez(tmp_path / "broken.npz", **broken)
    with pytest.raises(InputError, match="model"):
        FailureClassifier.load(tmp_path / "broken.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(InputError, match="not a failure-classifier file"):
        FailureClassifier.load(tmp_path / "text.npz")


@pytest.mark.parametrize("name", ["decision-tree", "rbf-svm", "nn"])
def test_damaged_classifier_files_are_one_line_errors(trained, tmp_path, name):
    good = trained[name].save(tmp_path / "g.npz")
    with np.load(good) as npz:
        arrays = {k: npz[k] for k in npz.files}
    assert FailureClassifier.load(good).p_fail_inputs(trained[name].mean[None]).shape == (1,)
    weights = next(k for k in sorted(arrays) if k.startswith("model.") and arrays[k].dtype.kind == "f"
                   and k != "model.threshold")
    for change, field in (({weights: np.full_like(arrays[weights], np.nan)}, weights),
                          ({"scale_std": np.full_like(arrays["scale_std"], np.inf)}, "scale_std"),
                          ({"scale_mean": arrays["scale_mean"][:-1]}, "model")):
        path = tmp_path / "damaged.npz"
        np.savez(path, **dict(arrays, **change))
        with pytest.raises(InputError) as exc:
            FailureClassifier.load(path)
        assert exc.value.field == field and "\n" not in str(exc.value), str(exc.value)
    if name == "decision-tree":  # a child index past the end of the tree
        right = arrays["model.right"].copy()
        right[right >= 0] = len(right) + 5
        np.savez(tmp_path / "tree.npz", **dict(arrays, **{"model.right": right}))
        with pytest.raises(InputError, match="model"):
            FailureClassifier.load(tmp_path / "tree.npz")


def test_unknown_classifier_names():
    assert parse_classifier_names("all") == list(CLASSIFIER_NAMES)
    assert parse_classifier_names("gp,knn,gp") == ["gp", "knn"]
    with pytest.raises(InputError, match="unknown classifier 'svm'"):
        parse_classifier_names("gp,svm")


def test_select_prefers_accuracy_then_calibration(trained):
    best = select(list(trained.values()))
    top = max(c.metrics["balanced_accuracy"] for c in trained.values())
    assert best.metrics["balanced_accuracy"] >= top - 0.005
    assert select(list(trained.values()), "knn").name == "knn"
    with pytest.raises(InputError):
        select(list(trained.values()), "nope")


# ----------------------------------------------------------------------------- the gate

def test_gate_api(trained, split):
    gate = FailureGate(trained["rbf-svm"], threshold=0.4)
    X = split.test.X
    states = np.zeros((len(X), 13))
    states[:, [0, 1, 11, 12]] = X[:, :4]
    actions = X[:, 4:]
    p = gate.p_fail(states, actions)
    assert p.shape == (len(X),)
    np.testing.assert_allclose(p, gate.classifier.p_fail_inputs(X))
    ok = gate.allowed(states, actions)
    np.testing.assert_array_equal(ok, p < 0.4)
    assert gate.allows(states[0], actions[0]) == ok[0] == gate(states[0], actions[0])
    assert gate.valid_transition(states[1], actions[1]) == ok[1]
    # one state, all eight candidate actions
    kept = gate.filter(states[0], DISCRETE_ACTIONS)
    mask = gate.allowed(np.repeat(states[:1], 8, axis=0), DISCRETE_ACTIONS)
    np.testing.assert_array_equal(kept, DISCRETE_ACTIONS[mask])
    pen = gate.penalty(states[:5], actions[:5], weight=10.0, hard=True)
    assert np.all(np.isinf(pen[~ok[:5]])) and np.allclose(pen[ok[:5]], 10 * p[:5][ok[:5]])
    rng = np.random.default_rng(0)
    a = gate.sample(states[0], lambda r: DISCRETE_ACTIONS[r.integers(8)], rng)
    assert a is None or gate.allows(states[0], a)
    assert FailureGate(trained["rbf-svm"], 0.0).sample(states[0], lambda r: np.zeros(2), rng) is None
    # a lost state (NaN) is never allowed
    lost = states[0].copy()
    lost[0] = np.nan
    assert not FailureGate(trained["rbf-svm"], 1.0).allows(lost, actions[0])
    with pytest.raises(InputError, match="threshold"):
        FailureGate(trained["rbf-svm"], 1.5)
    with pytest.raises(InputError, match="actions"):
        gate.p_fail(states[:3], np.zeros((2, 2)))


def test_gate_query_is_fast(trained):
    chosen = select(list(trained.values()))
    for clf in {chosen.name: chosen, "rbf-svm": trained["rbf-svm"], "random-forest": trained["random-forest"]}.values():
        assert query_time(clf, batch=8) <= 1e-4, clf.name


def test_gate_from_file_and_scenario(trained, tmp_path):
    from types import SimpleNamespace

    path = trained["nn"].save(tmp_path / "models" / "gate.npz")
    assert FailureGate.load(path).threshold == 0.5
    assert FailureGate.load(path, threshold=0.2).threshold == 0.2
    g = FailureGate.from_scenario({"gate": {"file": "models/gate.npz", "threshold": 0.3}}, base_dir=tmp_path)
    assert g.threshold == 0.3 and g.classifier.name == "nn"
    assert FailureGate.from_scenario({"gate": str(path)}).threshold == 0.5
    # a validated scenario's gate spec: a resolved file and an optional threshold
    spec = SimpleNamespace(gate=SimpleNamespace(file=path, threshold=0.25), source="s.yaml")
    assert FailureGate.from_scenario(spec).threshold == 0.25
    assert FailureGate.from_scenario({"name": "no gate"}) is None
    assert FailureGate.from_scenario(SimpleNamespace(gate=None)) is None
    with pytest.raises(InputError, match="unknown key"):
        FailureGate.from_scenario({"gate": {"file": str(path), "thresold": 0.3}})
    with pytest.raises(InputError, match="not found"):
        FailureGate.from_scenario({"gate": "nope.npz"}, base_dir=tmp_path)


def test_gate_from_a_scenario_file(trained, tmp_path):
    scenario = pytest.importorskip("handplan.scenario")
    import yaml

    shipped = scenario.shipped_scenarios()
    if not shipped:
        pytest.skip("no shipped scenarios")
    trained["rbf-svm"].save(tmp_path / "gate.npz")
    data = yaml.safe_load(shipped[0].read_text())
    data["gate"] = {"file": "gate.npz", "threshold": 0.35}
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(data))
    gate = FailureGate.from_scenario(tmp_path / "scene.yaml")
    assert gate.threshold == 0.35 and gate.classifier.name == "rbf-svm"
    del data["gate"]
    (tmp_path / "plain.yaml").write_text(yaml.safe_dump(data))
    assert FailureGate.from_scenario(tmp_path / "plain.yaml") is None


def test_gate_refuses_the_actions_that_drop_the_object(trained):
    """From states along fresh sim episodes, apply each of the eight actions
    for 5 steps: the gate must refuse the ones that actually fail more often
    than the others."""
    probes = probe_actions("cyl35", episodes=5, seed=101, hold_steps=(40, 200), horizon=5, stride=60, near_failure=12)
    grasped = probes.subset(probes.in_grasp)
    assert grasped.failed.sum() >= 10 and (~grasped.failed).sum() >= 100
    gate = FailureGate(select(list(trained.values())))
    refused = ~gate.allowed(grasped.states, grasped.actions)
    rate_fail = refused[grasped.failed].mean()
    rate_ok = refused[~grasped.failed].mean()
    assert rate_fail > rate_ok + 0.2, (rate_fail, rate_ok)
    # and the probability ranks failing actions above the others
    p = gate.p_fail(grasped.states, grasped.actions)
    from sklearn.metrics import roc_auc_score

    assert roc_auc_score(grasped.failed, p) > 0.75


def test_one_resolver_gives_every_caller_its_gate(trained, tmp_path):
    """`FailureGate.resolve`: a gate object, a file, a scenario's GateSpec or the scenario's own entry,
    the threshold replacing the stored one when given; nothing asked, no gate."""
    from handplan.failure import FailureGate
    from handplan.scenario import GateSpec

    gate_file_for_resolve = trained["decision-tree"].save(tmp_path / "gate.npz")
    gate = FailureGate.load(gate_file_for_resolve)
    assert FailureGate.resolve(gate) is gate
    assert FailureGate.resolve(gate, threshold=0.2).threshold == 0.2
    assert FailureGate.resolve(str(gate_file_for_resolve)).threshold == gate.threshold
    spec = GateSpec(file=gate_file_for_resolve, threshold=0.3)
    assert FailureGate.resolve(spec).threshold == 0.3
    assert FailureGate.resolve(spec, threshold=0.7).threshold == 0.7
    assert FailureGate.resolve(None, {"gate": {"file": str(gate_file_for_resolve), "threshold": 0.4}}).threshold == 0.4
    assert FailureGate.resolve(None, {"name": "no gate"}) is None and FailureGate.resolve() is None
    with pytest.raises(InputError, match="not found"):
        FailureGate.resolve(GateSpec(file=tmp_path / "missing.npz", threshold=None))
