"""Object profiles as model inputs (one model across objects) and the simulator as a prior."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from handplan.cli import main
from handplan.data.dataset import Dataset
from handplan.data.paths import paths_from_file
from handplan.dynamics.loading import load_model
from handplan.dynamics.training import dataset_from_paths, row_objects, train_model
from handplan.errors import InputError
from handplan.objects import PROFILE_DESCRIPTOR, polygon_from_points, profile_descriptor


def _entry(d, name):
    return d[PROFILE_DESCRIPTOR.index(name)]


def test_descriptor_of_a_circle_and_a_square_and_mirror_invariance(tmp_path):
    c = profile_descriptor("cyl30")
    assert _entry(c, "width") == 30 and _entry(c, "min_radius") == _entry(c, "max_radius") == 15
    assert _entry(c, "gyration_radius") == pytest.approx(15 / math.sqrt(2))
    s = profile_descriptor("sqr30")
    assert _entry(s, "sqrt_area") == pytest.approx(30)
    assert _entry(s, "gyration_radius") == pytest.approx(30 / math.sqrt(6))  # sqrt((a^2 + a^2) / 12)
    assert _entry(s, "min_radius") == pytest.approx(15)  # the edges' midpoints
    assert _entry(s, "max_radius") == pytest.approx(15 * 2**0.5)
    # an L-shape and its mirror image (x -> -x) are described alike; twice its size, twice every entry
    ell = [(0, 0), (30, 0), (30, 10), (10, 10), (10, 40), (0, 40)]
    a = profile_descriptor(polygon_from_points("ell", ell))
    b = profile_descriptor(polygon_from_points("lle", [(-x, y) for x, y in ell]))
    np.testing.assert_allclose(a, b, atol=1e-9)
    big = profile_descriptor(polygon_from_points("big", [(2 * x, 2 * y) for x, y in ell]))
    np.testing.assert_allclose(big, 2 * a, rtol=1e-9)  # every entry is a length
    y = tmp_path / "disc.yaml"
    y.write_text("name: disc\ncircle: {diameter: 30}\n")
    np.testing.assert_allclose(profile_descriptor(str(y)), c)


def _two_objects(rum_dir):
    parts = [dataset_from_paths(paths_from_file(rum_dir / f"testpaths_{o}_d_v0.pkl")[:1], {"object": o})
             for o in ("cyl30", "tri50")]
    return parts, Dataset.concatenate(parts)


def test_one_model_across_objects_predicts_per_profile_and_round_trips(rum_dir, tmp_path):
    parts, both = _two_objects(rum_dir)
    rows = row_objects(both)
    assert (rows[:len(parts[0])] == "cyl30").all() and (rows[len(parts[0]):] == "tri50").all()
    model = train_model("knn", both, object_features=True)
    assert model.info["objects"].keys() == {"cyl30", "tri50"} and model.regressor.d_in == 4 + 2 + 1
    s, a = parts[1].states[:20], parts[1].actions[:20]
    tri, cyl = model.with_object("tri50"), model.with_object("cyl30")
    assert tri.info["object"] == "tri50"
    # a k-NN on a profile it was trained on finds that object's own rows: the predictions differ
    assert np.abs(tri.predict(s, a)[:, :2] - cyl.predict(s, a)[:, :2]).max() > 1e-3
    path = tmp_path / "m.npz"
    tri.save(path)
    loaded = load_model(path)
    assert loaded.object_features == list(tri.object_features) and loaded.info["object"] == "tri50"
    np.testing.assert_allclose(loaded.predict(s, a), tri.predict(s, a), equal_nan=True)
    np.testing.assert_allclose(loaded.rollout(s[0], a[:10]), tri.rollout(s[0], a[:10]), equal_nan=True)
    with pytest.raises(InputError, match="one object"):
        train_model("knn", parts[0]).with_object("cyl35")
    with pytest.raises(InputError, match="descriptor entry"):
        train_model("knn", both, object_features=["weight"])


def test_a_model_file_with_a_bad_object_profile_is_refused(rum_dir, tmp_path):
    from handplan.data.header_npz import read_header_npz
    from handplan.dynamics.model import _write_model

    _, both = _two_objects(rum_dir)
    path = tmp_path / "m.npz"
    train_model("knn", both, object_features=["width", "sqrt_area"]).save(path)
    header, arrays = read_header_npz(path, "handplan model")
    for field, value in (("object_profile", [30.0]), ("object_profile", [30.0, None]),
                         ("object_features", ["width", "colour"])):
        bad = dict(header, **{field: value})
        for k in ("format", "version"):
            bad.pop(k)
        _write_model(tmp_path / "bad.npz", bad, arrays)
        with pytest.raises(InputError, match=field):
            load_model(tmp_path / "bad.npz")


def test_cli_trains_one_model_for_a_new_profile_and_evaluates_it(rum_dir, tmp_path, capsys):
    files = [str(rum_dir / f"testpaths_{o}_d_v0.pkl") for o in ("cyl30", "cyl35")]
    out = tmp_path / "cyl45.npz"
    assert main(["train", "knn", "--object-features", "--object", "cyl45", "--data", *files,
                 "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["object"] == "cyl45" and set(summary["objects"]) == {"cyl30", "cyl35"}
    m = load_model(out)
    size = PROFILE_DESCRIPTOR.index("sqrt_area")
    np.testing.assert_allclose(m.object_profile[0], profile_descriptor("cyl45")[[size]])
    assert main(["evaluate", "--model", str(out), "--paths", str(rum_dir / "testpaths_cyl45_d_v0.pkl"),
                 "--horizons", "10", "--buckets", "none", "--starts", "3", "--json"]) == 0
    at_cyl45 = json.loads(capsys.readouterr().out)
    assert main(["evaluate", "--model", str(out), "--object", "cyl30", "--paths",
                 str(rum_dir / "testpaths_cyl45_d_v0.pkl"), "--horizons", "10", "--buckets", "none", "--starts", "3", "--json"]) == 0
    at_cyl30 = json.loads(capsys.readouterr().out)
    assert at_cyl30["files"] != at_cyl45["files"]  # the profile given is the one predicted for
    assert main(["train", "knn", "--object", "cyl45", "--data", files[0], "--out", str(out)]) == 2
    assert "--object" in capsys.readouterr().err
    assert main(["train", "knn", "--prior", "sim", "--data", files[0], "--out", str(out)]) == 2
    assert "nn" in capsys.readouterr().err


def test_sim_prior_collects_the_profile_and_adapts_to_the_real_paths(rum_dir, tmp_path, capsys):
    f = str(rum_dir / "testpaths_cyl45_d_v0.pkl")
    sim = tmp_path / "sim.npz"
    out = tmp_path / "prior.npz"
    assert main(["train", "nn", "--prior", "sim", "--prior-method", "align", "--sim-transitions", "600",
                 "--sim-data", str(sim), "--epochs", "3", "--hidden", "16,16", "--data", f, "--holdout-paths",
                 "1,2,3,4,5", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["prior"]["sim_transitions"] >= 600 and summary["prior"]["method"] == "align"
    assert Dataset.load(sim).metadata["object"] == "cyl45"
    m = load_model(out)
    assert m.kind == "transfer" and m.info["prior"]["sim_transitions"] == summary["prior"]["sim_transitions"]
    path = paths_from_file(f)[1]
    roll = m.rollout(path.states[0], path.actions[:20])
    assert roll.shape == (21, 13) and np.isfinite(roll[:, :2]).all()
    # the sim data is reused, and must be of the object asked for
    assert main(["train", "nn", "--prior", "sim", "--object", "cyl30", "--sim-data", str(sim), "--data", f,
                 "--out", str(out)]) == 2
    assert "cyl45" in capsys.readouterr().err


def test_leave_one_object_out_trains_one_model_with_object_features_and_the_sim_prior(rum_dir, capsys):
    files = [str(rum_dir / f"testpaths_{o}_d_v0.pkl") for o in ("cyl30", "cyl35", "tri50")]
    common = ["evaluate", "--cv", "leave-one-object-out", "--paths", *files, "--horizons", "10", "--buckets", "none",
              "--starts", "3", "--json"]
    assert main([*common, "--kind", "knn", "--object-features"]) == 0
    report = json.loads(capsys.readouterr().out)
    for f in files:
        entry = report["files"][f]["by_target_paths"]["0"]
        assert entry["training"]["object_features"] and entry["by_horizon"]["10"]["samples"] > 0
    assert main(["evaluate", "--cv", "leave-one-object-out", "--paths", *files[:2], "--target-paths", "1",
                 "--horizons", "10", "--buckets", "none", "--starts", "3", "--json", "--kind", "nn", "--prior", "sim",
                 "--prior-method", "align", "--sim-transitions", "400", "--epochs", "2"]) == 0
    report = json.loads(capsys.readouterr().out)
    entry = report["files"][files[1]]["by_target_paths"]["1"]
    assert entry["training"]["prior"]["adapted"] == "align" and len(entry["trained_on_own"]) == 1
    assert entry["training"]["prior"]["sim"]["sim_transitions"] >= 400
    assert main([*common, "--kind", "knn", "--prior", "sim"]) == 2
    assert "--prior" in capsys.readouterr().err


def test_the_sim_collection_of_a_prior_reports_its_progress():
    """Collecting the sim data (up to a million transitions) is long work: it reports as it goes."""
    from handplan.dynamics.priors import sim_data

    calls = []
    data = sim_data("cyl35", 150, seed=11, progress=lambda done, total=None: calls.append((done, total)))
    assert calls and calls[-1][0] == len(data) == 150 and calls[-1][1] == 150
