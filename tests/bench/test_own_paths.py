"""`train nn --own`: the zero-shot model joined with a share of the pooled one, kept when the own paths'
tails say so, and never worse than zero-shot on the new object's held-out paths in a small real case."""

import json

import numpy as np
import pytest

from handplan import cli
from handplan.bench.evaluate import rollout_errors
from handplan.bench.own_paths import MARGIN, member_counts, own_paths_model, pooled_share
from handplan.data.paths import paths_from_file
from handplan.dynamics import load_model
from handplan.dynamics.training import dataset_from_paths, train_model

FAST = {"epochs": 40}


def test_the_pooled_share_grows_with_the_own_paths_and_maps_to_member_counts():
    assert [pooled_share(k) for k in (1, 2, 5, 12)] == [0.25, 0.25, 1.0, 1.0]
    assert member_counts(0.25, 3) == (3, 1) and member_counts(0.5, 3) == (3, 3) and member_counts(1.0, 3) == (0, 3)
    assert member_counts(0.4, 3) == (3, 2) and member_counts(0.25, 1) == (1, 1)


@pytest.fixture(scope="module")
def small_case(rum_dir):
    """Other objects: two tri50 paths; the new object: cyl35, one path recorded, three held out."""
    others = paths_from_file(rum_dir / "testpaths_tri50_d_v0.pkl")[:2]
    cyl35 = paths_from_file(rum_dir / "testpaths_cyl35_d_v0.pkl")
    return others, cyl35[:1], cyl35[1:4]


def _held_out_mm(model, paths) -> float:
    errs = rollout_errors(model, paths, (), 20, 7, buckets=((100, 199),))
    return float(np.median(errs.bucket_rmse[(100, 199)]))


def test_the_combined_model_is_not_worse_than_zero_shot_on_the_new_objects_held_out_paths(small_case, tmp_path,
                                                                                          capsys):
    others, own, held_out = small_case
    zero = train_model("nn", dataset_from_paths(others, {"object": None}), seed=0, **FAST)
    model, choice = own_paths_model("nn", others, own, {"object": None}, zero_shot=zero, **FAST)
    # one own path: a quarter of the members pooled, kept only past the margin on the tail
    assert choice.members == (3, 1) and choice.pooled_share == 0.25 and choice.margin == MARGIN
    assert (choice.chosen == "combined") == (choice.pooled_mm < (1 - MARGIN) * choice.zero_shot_mm)
    assert choice.chosen == "combined"  # a zero-shot model of tri50 alone has much to learn from cyl35's path
    assert model.regressor.ensemble == 4 and model.info["combined_from"]["pooled"]["members"] == 1
    zero_mm, combined_mm = _held_out_mm(zero, held_out), _held_out_mm(model, held_out)
    assert combined_mm <= zero_mm, (combined_mm, zero_mm)

    # the command: the same model, in the usual file format, recording what was chosen and why
    files = {}
    for name, paths in (("others", others), ("own", own)):
        files[name] = str(tmp_path / f"{name}.npz")
        dataset_from_paths(paths, {"object": None}).save(files[name])
    out = tmp_path / "new.npz"
    capsys.readouterr()
    assert cli.main(["train", "nn", "--data", files["others"], "--own", files["own"], "--epochs", "40",
                     "--out", str(out), "--json"]) == 0
    captured = capsys.readouterr()
    recorded = json.loads(captured.out)["own_paths"]
    assert recorded["chosen"] == "combined" and recorded["members"] == [3, 1] and "below 0.97" in recorded["rule"]
    assert "--own: combined kept" in captured.err
    loaded = load_model(out)
    assert loaded.info["own_paths"] == recorded and files["own"] in loaded.info["data"]
    rows = np.vstack([p.states[:50] for p in held_out])
    acts = np.vstack([p.actions[:50] for p in held_out])
    np.testing.assert_allclose(loaded.predict(rows, acts), model.predict(rows, acts), atol=1e-9, equal_nan=True)
