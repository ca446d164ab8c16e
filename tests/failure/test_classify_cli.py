"""`handplan classify`: the comparison table, the saved classifier, JSON, bad input."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from handplan.cli import build_parser, main
from handplan.data.dataset import Dataset
from handplan.failure import FailureGate
from handplan.layout import DISCRETE_ACTIONS


def _dataset(path, obj="cyl35", n_episodes=24, length=60, fail_every=2, seed=0, failures=True):
    """Episodes whose failing ones end with the object climbing out (y rising
    while opening): a learnable stand-in for sim data, made in milliseconds."""
    rng = np.random.default_rng(seed)
    parts = {k: [] for k in ("states", "actions", "failed", "episode")}
    for e in range(n_episodes):
        s = np.zeros((length, 13))
        s[:, 0] = 30 + rng.normal(size=length)
        s[:, 1] = 105 + rng.normal(size=length)
        s[:, 2] = rng.normal(size=length)
        s[:, 11], s[:, 12] = 80 + 10 * rng.normal(size=length), -80 + 10 * rng.normal(size=length)
        a = DISCRETE_ACTIONS[rng.integers(8, size=length)]
        f = np.zeros(length, bool)
        if failures and e % fail_every == 0:
            f[-1] = True
            s[-6:, 1] += np.linspace(15, 60, 6)
            s[-6:, 11] *= 0.3
            a[-6:] = (-1.0, -1.0)
        parts["states"].append(s)
        parts["actions"].append(a)
        parts["failed"].append(f)
        parts["episode"].append(np.full(length, e))
    states = np.concatenate(parts["states"])
    ds = Dataset(states=states, actions=np.concatenate(parts["actions"]), next_states=states + 0.01,
                 failed=np.concatenate(parts["failed"]), episode=np.concatenate(parts["episode"]),
                 metadata={"object": obj})
    ds.save(path)
    return path


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("classify")
    _dataset(d / "cyl35.npz", "cyl35")
    _dataset(d / "sqr30.npz", "sqr30", seed=1)
    _dataset(d / "calm.npz", "cyl35", failures=False)
    _dataset(d / "doomed.npz", "cyl35", n_episodes=6, fail_every=1)
    return d


FAST = "rbf-svm,decision-tree,nn"


def test_help_lists_examples_and_classifiers(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["classify", "--help"])
    out = capsys.readouterr().out
    assert "examples:" in out and "handplan classify --data" in out
    for name in ("gp", "rbf-svm", "random-forest", "knn", "nn", "--k-before", "--select", "--threshold"):
        assert name in out


def test_one_object_table_and_saved_gate(data_dir, tmp_path, capsys):
    out = tmp_path / "m" / "gate.npz"
    assert main(["classify", "--data", str(data_dir / "cyl35.npz"), "--classifiers", FAST, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "bal.acc" in text and "recall" in text and "µs/query" in text
    for name in FAST.split(","):
        assert name in text
    assert "selected" in text and str(out) in text
    gate = FailureGate.load(out)
    assert gate.classifier.name in FAST.split(",") and gate.threshold == 0.5
    assert gate.classifier.metrics["balanced_accuracy"] > 0.8
    assert gate.classifier.info["selected_by"] == "best"


def test_json_select_threshold_and_k_before(data_dir, tmp_path, capsys):
    out = tmp_path / "g.npz"
    code = main(["classify", "--data", str(data_dir / "cyl35.npz"), "--classifiers", FAST, "--select", "nn",
                 "--threshold", "0.3", "--k-before", "3", "--out", str(out), "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    entry = summary["objects"]["cyl35"]
    assert summary["k_before"] == 3 and summary["threshold"] == 0.3
    assert entry["selected"] == "nn" and entry["out"] == str(out)
    assert set(entry["results"]) == set(FAST.split(","))
    m = entry["results"]["rbf-svm"]
    for key in ("balanced_accuracy", "precision", "recall", "accuracy", "brier", "query_us"):
        assert key in m
    assert entry["features"] == ["x", "y", "load1", "load2"]
    assert entry["inputs"] == ["x", "y", "load1", "load2", "a1", "a2"]
    gate = FailureGate.load(out)
    assert gate.classifier.name == "nn" and gate.threshold == 0.3 and gate.classifier.info["k_before"] == 3


def test_several_objects_give_a_table_and_one_file_each(data_dir, tmp_path, capsys):
    out = tmp_path / "gate.npz"
    assert main(["classify", "--data", str(data_dir / "cyl35.npz"), str(data_dir / "sqr30.npz"),
                 "--classifiers", "rbf-svm,knn", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    header = next(line for line in text.splitlines() if line.startswith("classifier"))
    assert "cyl35" in header and "sqr30" in header and "ref sim" in header
    assert (tmp_path / "gate_cyl35.npz").exists() and (tmp_path / "gate_sqr30.npz").exists()
    assert FailureGate.load(tmp_path / "gate_sqr30.npz").features == ["x", "y", "angle", "load1", "load2"]


def _classifier_file(path, d):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(120, d))
    y = (X[:, 1] > 0.3).astype(int)
    with open(path, "wb") as f:
        pickle.dump({"train_data": X[:90], "train_labels": y[:90], "test_data": X[90:], "test_labels": y[90:],
                     "test_action_seq": np.zeros((5, 2))}, f, protocol=2)
    return path


def test_rum_classifier_file(tmp_path, capsys):
    f = _classifier_file(tmp_path / "classifier_data_t42_cyl35_d.obj", 6)
    assert main(["classify", "--data", str(f), "--classifiers", "rbf-svm", "--json"]) == 0
    entry = json.loads(capsys.readouterr().out)["objects"]["cyl35"]
    assert entry["results"]["rbf-svm"]["balanced_accuracy"] > 0.8


def _error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    return err


def test_bad_input_is_one_line_and_exit_2(data_dir, tmp_path, capsys):
    cyl = str(data_dir / "cyl35.npz")
    assert "no failures" in _error(capsys, ["classify", "--data", str(data_dir / "calm.npz")])
    doomed = str(data_dir / "doomed.npz")
    assert "every row is labelled a failure" in _error(capsys, ["classify", "--data", doomed, "--k-before", "100"])
    rum7 = _classifier_file(tmp_path / "classifier_data_t42_cyl35_d.obj", 7)
    assert "mismatched feature sets" in _error(capsys, ["classify", "--data", cyl, str(rum7)])
    assert "columns but the features" in _error(
        capsys, ["classify", "--data", str(rum7), "--features", "x,y,load1,load2"])
    assert "unknown state column" in _error(capsys, ["classify", "--data", cyl, "--features", "x,z"])
    assert "unknown classifier" in _error(capsys, ["classify", "--data", cyl, "--classifiers", "gp,svm"])
    assert "--threshold" in _error(capsys, ["classify", "--data", cyl, "--threshold", "2"])
    assert "--select" in _error(capsys, ["classify", "--data", cyl, "--classifiers", "knn", "--select", "gp"])
    assert "--k-before" in _error(capsys, ["classify", "--data", cyl, "--k-before", "-1"])
    assert "no such file" in _error(capsys, ["classify", "--data", str(tmp_path / "missing.npz")])


def test_a_test_split_with_few_failures_is_flagged(data_dir, tmp_path, capsys):
    # 12 failing episodes: about 3 held out, 18 fail rows (k_before 5)
    assert main(["classify", "--data", str(data_dir / "cyl35.npz"), "--classifiers", "decision-tree", "--json"]) == 0
    captured = capsys.readouterr()
    obj = json.loads(captured.out)["objects"]["cyl35"]
    assert "failures in the test split (fewer than 30)" in obj["warning"]
    assert "warning" in captured.err
    lo, hi = obj["results"]["decision-tree"]["balanced_accuracy_ci95"]
    assert 0.0 <= lo < obj["results"]["decision-tree"]["balanced_accuracy"] <= hi <= 1.0
    # 40 failing episodes: about 10 held out, 60 fail rows
    many = _dataset(tmp_path / "many.npz", n_episodes=80)
    assert main(["classify", "--data", str(many), "--classifiers", "decision-tree", "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["objects"]["cyl35"]["warning"] is None and "warning" not in captured.err


def test_wilson_interval_narrows_with_more_rows():
    from handplan.failure.compare import wilson_interval

    lo4, hi4 = wilson_interval(4, 4)
    lo400, hi400 = wilson_interval(400, 400)
    assert hi4 == pytest.approx(1.0) and hi400 == pytest.approx(1.0)
    assert lo4 < 0.55 < 0.98 < lo400
    lo, hi = wilson_interval(50, 100)
    assert lo < 0.5 < hi and hi - lo == pytest.approx(0.19, abs=0.01)
