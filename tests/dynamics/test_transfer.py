"""Model transfer between hands: a sim base model adapted to a second sim hand."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from handplan.bench.evaluate import rollout_errors
from handplan.bench.transfer import transfer_curve
from handplan.collection.sim import CollectionConfig, collect, replay_paths, validation_action_sequences
from handplan.data.dataset import Dataset
from handplan.dynamics.loading import load_model
from handplan.dynamics.training import train_model
from handplan.dynamics.transfer import (HandFrame, TransferredModel, episode_paths, hand_centre,
                                        lateral_direction, transfer)
from handplan.errors import InputError

from cli_runs import run_cli  # noqa: E402  (tests/ is on sys.path)

H = (50,)
SMALL_NN = {"epochs": 30, "hidden": (64, 64), "threads": 1}


def _mirrored(data: Dataset) -> Dataset:
    """The same recording seen through a camera mirrored in x (as the real red hand's)."""
    c = hand_centre(data)
    f = HandFrame(True, c, c)
    return Dataset(states=f.to_base_rows(data.states), actions=data.actions,
                   next_states=f.to_base_rows(data.next_states), failed=data.failed, episode=data.episode,
                   metadata=dict(data.metadata))


@pytest.fixture(scope="module")
def pair(tmp_path_factory, shoot_data):
    """A blue-hand base model (on the shared `shoot_data`), 300 transitions of another hand, and that
    hand's validation paths.

    The other hand is the red preset seated 6 mm off in x and y, with 30 % more load per force:
    a second copy of the hand, mounted and wired a little differently."""
    from handplan.calibration.fit import hand_yaml
    from handplan.sim.hand_params import load_hand

    d = tmp_path_factory.mktemp("transfer")
    red = load_hand("red")
    other = dataclasses.replace(red, palm_center=(36.0, 31.0), load_scale=1.3 * red.load_scale, name="other")
    (d / "other.yaml").write_text(hand_yaml(other))
    base = train_model("nn", shoot_data, seed=0, **SMALL_NN)
    base.save(d / "base.npz")
    new = collect(CollectionConfig(object="cyl35", hand=str(d / "other.yaml"), transitions=300, seed=4,
                                   max_episode_steps=800), d / "new.npz")
    episodes = replay_paths("cyl35", str(d / "other.yaml"), validation_action_sequences(3, seed=9), seed=9)
    val = Dataset.from_episodes(episodes, {"object": "cyl35", "strategy": "validation"})
    val.save(d / "val.npz")
    return {"dir": d, "base": base, "new": new, "val": val, "paths": episode_paths(val)}


def _rmse(model, paths) -> float:
    return rollout_errors(model, paths, H, 30).median()[H[0]]


def test_transfer_beats_the_base_and_a_scratch_model(pair):
    base, new, paths = pair["base"], pair["new"], pair["paths"]
    adapted = transfer(base, new, seed=0, threads=1)
    scratch = train_model("nn", new, base.features, context=False, seed=0, **SMALL_NN)
    e_base, e_adapted, e_scratch = _rmse(base, paths), _rmse(adapted, paths), _rmse(scratch, paths)
    print(f"\nH=50 RMSE: base {e_base:.2f}, scratch {e_scratch:.2f}, transferred {e_adapted:.2f} mm")
    assert e_adapted < 0.5 * e_base
    assert e_adapted < 0.5 * e_scratch
    assert adapted.info["transitions"] == 300 and not adapted.info["frame"]["mirror"]


def test_alignment_alone_finds_the_offset_and_beats_the_base(pair):
    base, new, paths = pair["base"], pair["new"], pair["paths"]
    aligned = transfer(base, new, "align")
    assert _rmse(aligned, paths) < 0.5 * _rmse(base, paths)
    # the other hand sits about 6 mm higher in y: its positions map down onto the base's
    y = base.features.index("y")
    shift = aligned.offset[y] + (aligned.scale[y] - 1.0) * np.nanmean(new.states[:, 1])
    assert -9.0 < shift < -3.0


def test_a_saved_transfer_loads_back_and_predicts_the_same(pair, tmp_path):
    adapted = transfer(pair["base"], pair["new"], "align+residual", seed=0, threads=1)
    adapted.save(tmp_path / "x.npz")
    back = load_model(tmp_path / "x.npz")
    assert isinstance(back, TransferredModel) and back.kind == "transfer"
    p = pair["paths"][0]
    a = p.actions[:40]
    np.testing.assert_allclose(back.rollout(p.states[0], a), adapted.rollout(p.states[0], a), rtol=1e-9, atol=1e-9)
    s = pair["new"].states[:7]
    np.testing.assert_allclose(back.predict(s, pair["new"].actions[:7]), adapted.predict(s, pair["new"].actions[:7]))


def test_a_damaged_transfer_file_is_a_one_line_error(pair, tmp_path):
    adapted = transfer(pair["base"], pair["new"], "align+residual", seed=0, threads=1)
    adapted.save(tmp_path / "x.npz")
    with np.load(tmp_path / "x.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    k = len(adapted.features)
    for change, field in (({"map/scale": np.ones(k + 1)}, "map/scale"),
                          ({"res/norm/x_std": np.zeros(k + 2)}, "res/norm/x_std"),
                          ({"map/gain": np.full(k, np.nan)}, "map/gain")):
        np.savez(tmp_path / "bad.npz", **dict(arrays, **change))
        with pytest.raises(InputError) as exc:
            load_model(tmp_path / "bad.npz")
        assert exc.value.field == field, str(exc.value)
    del arrays["map/offset"]
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(InputError, match="map/offset: missing array"):
        load_model(tmp_path / "bad.npz")


def test_a_mirrored_camera_frame_is_found_and_undone(pair):
    base, new, paths = pair["base"], pair["new"], pair["paths"]
    mirrored = _mirrored(new)
    assert lateral_direction(new) > 0 > lateral_direction(mirrored)
    adapted = transfer(base, mirrored, "align")
    assert adapted.info["frame"]["mirror"] and adapted.info["frame_by"] == "one-step error"
    scores = adapted.info["frame_scores"]
    assert scores["mirror"] < scores["none"] and adapted.info["frame_rows"] > 100
    mirrored_paths = episode_paths(_mirrored(pair["val"]))
    e_base, e_adapted = _rmse(base, mirrored_paths), _rmse(adapted, mirrored_paths)
    assert e_adapted < 0.3 * e_base
    # the unmirrored transfer on the unmirrored paths does about as well
    assert e_adapted < 2.0 * _rmse(transfer(base, new, "align"), paths)


def test_transfer_curve_reports_every_budget_next_to_scratch_and_the_reference(pair):
    curve = transfer_curve(pair["base"], pair["val"], budgets=(0, 20, 300), methods=("align",),
                           adapt_data=pair["new"], horizons=(20,), buckets=((10, 30),), starts_per_path=10,
                           train_options=SMALL_NN)
    med = curve.medians()
    assert set(med) == {"align", "scratch nn"}
    assert set(med["align"]) == {0, 300} and 300 in med["scratch nn"]
    assert med["align"][300][20] < med["align"][0][20]
    assert med["align"][300]["10-30"] < med["align"][0]["10-30"]
    assert np.isfinite(curve.reference.median()[20])
    text = curve.table(20)
    assert "N=300" in text and "new-hand LOO" in text
    # every fold says which frame it used; the folds too small to adapt on are counted
    assert curve.frames["align"][300] == {"none": 3}
    assert curve.skipped["align"][20]["folds"] == 3 and "needs at least" in curve.skipped["align"][20]["why"]
    assert any("skipped 3 of 3 folds" in line for line in curve.notes())
    assert json.loads(json.dumps(curve.summary()))["median_rmse"]["align"]["0"]["20"] > 0


def test_the_curve_refuses_data_holding_its_held_out_paths(pair):
    with pytest.raises(InputError, match="held-out path 0"):
        transfer_curve(pair["base"], pair["val"], budgets=(0, 300), adapt_data=pair["val"], horizons=(20,),
                       starts_per_path=5, scratch=False, reference=False)


def test_too_few_transitions_another_object_or_feature_set_are_refused(pair):
    base, new = pair["base"], pair["new"]
    with pytest.raises(InputError, match="needs at least"):
        transfer(base, new, "finetune", budget=20)
    other = dataclasses.replace(new, metadata=dict(new.metadata, object="sqr30"))
    with pytest.raises(InputError, match="same object"):
        transfer(base, other, "align")
    no_angle = dataclasses.replace(new, states=new.states.copy(), next_states=new.next_states.copy())
    no_angle.states[:, 2] = np.nan
    no_angle.next_states[:, 2] = np.nan
    angle_base = train_model("knn", pair["new"], ["x", "y", "angle", "load1", "load2"], context=False)
    with pytest.raises(InputError, match="angle"):
        transfer(angle_base, no_angle, "align")
    with pytest.raises(InputError, match="nn base"):
        transfer(angle_base, new, "finetune")
    with pytest.raises(InputError, match="cannot adapt"):
        transfer(transfer(base, new, "align"), new, "align")


def test_cli_transfers_and_the_model_evaluates(pair, tmp_path, capsys):
    d = pair["dir"]
    r = run_cli(capsys, "transfer", "--base", d / "base.npz", "--data", d / "new.npz", "--method", "align",
             "--out", tmp_path / "x.npz", "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["transitions"] == 300 and summary["mirrored"] is False
    r = run_cli(capsys, "evaluate", "--model", tmp_path / "x.npz", "--paths", d / "val.npz", "--horizons", "10", "--json")
    assert r.returncode == 0, r.stderr
    r = run_cli(capsys, "transfer", "--base", d / "base.npz", "--data", d / "new.npz", "--budget", "10",
             "--out", tmp_path / "y.npz")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "needs at least" in r.stderr
    r = run_cli(capsys, "transfer", "--base", d / "new.npz", "--data", d / "new.npz", "--out", tmp_path / "z.npz")
    assert r.returncode == 2 and "not a handplan model" in r.stderr


def test_evaluate_reports_the_transfer_curve(pair, capsys):
    d = pair["dir"]
    r = run_cli(capsys, "evaluate", "--transfer-from", d / "base.npz", "--paths", d / "val.npz", "--data", d / "new.npz",
             "--budgets", "0,300", "--horizons", "20", "--starts", "5", "--json")
    assert r.returncode == 0, r.stderr
    med = json.loads(r.stdout)["median_rmse"]
    assert set(med["align"]) == {"0", "300"} and med["align"]["300"]["20"] > 0
    bad = run_cli(capsys, "evaluate", "--transfer-from", d / "base.npz", "--model", d / "base.npz", "--paths", d / "val.npz")
    assert bad.returncode == 2 and "exactly one of" in bad.stderr
