"""`--rerun` on collect, plan and evaluate, and `handplan view`, end to end through the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from handplan.cli import main
from handplan.viz import entities as E
from handplan.viz.reading import read_summary
from handplan.viz.viewer import NO_DISPLAY_EXIT

DRAWN = (E.FINGERS, E.MARKERS, E.OUTLINE, E.CENTRE, *E.LOAD, *E.POSITION)


@pytest.fixture(autouse=True)
def no_display(monkeypatch):
    monkeypatch.setattr("sys.platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


def _json(capsys) -> dict:
    return json.loads(capsys.readouterr().out)


def test_collect_rerun_logs_every_episode_and_the_coverage(tmp_path, capsys):
    from handplan.data.dataset import Dataset

    rrd = tmp_path / "collect.rrd"
    assert main(["collect", "--object", "cyl35", "--transitions", "300", "--max-episode-steps", "120",
                 "--out", str(tmp_path / "c.npz"), "--rerun", str(rrd), "--json"]) == 0
    summary = _json(capsys)
    data = Dataset.load(tmp_path / "c.npz")
    episodes = data.n_episodes
    assert summary["rerun"]["file"] == str(rrd) and summary["rerun"]["episodes"] == episodes
    s = read_summary(rrd)
    rows = len(data) + episodes  # each episode's states and its final next state
    for entity in DRAWN:
        assert s.steps(entity) == rows, entity
    assert s.steps(E.COMMAND[0]) == len(data)
    assert s.entities[E.COVERAGE].static and s.entities[E.DATA_PATHS].static
    assert {E.STEP, E.EPISODE} <= s.timelines
    assert s.steps(E.EVENTS) == episodes


def test_plan_rerun_holds_scenario_tree_and_plan(tmp_path, capsys):
    rrd = tmp_path / "plan.rrd"
    code = main(["plan", "cyl35_pocket", "--time", "1", "--approximate", "--out", str(tmp_path / "p.json"),
                 "--rerun", str(rrd), "--json"])
    assert code in (0, 1)
    summary = _json(capsys)
    assert summary["rerun"]["tree_nodes"] > summary["steps"]
    s = read_summary(rrd)
    for entity in (E.PLAN_PATH, E.PLAN_TREE, E.GOAL, E.OBSTACLES, E.WORKSPACE, E.PALM):
        assert s.entities[entity].static, entity
    assert s.steps(E.OUTLINE) == summary["steps"] + 1
    assert s.steps(E.FINGERS) == summary["steps"] + 1  # the sim predicts the markers too


def test_bad_rerun_targets_fail_before_any_work(tmp_path, capsys):
    assert main(["collect", "--object", "cyl35", "--transitions", "100", "--out", str(tmp_path / "c.npz"),
                 "--rerun", "out.txt"]) == 2
    assert "expected FILE.rrd" in capsys.readouterr().err
    assert not (tmp_path / "c.npz").exists()
    assert main(["plan", "cyl35_pocket", "--rerun", "spawn"]) == 2
    err = capsys.readouterr().err
    assert "no display" in err and len(err.strip().splitlines()) == 1
    assert main(["evaluate", "--cv", "leave-one-path-out", "--kind", "knn", "--paths", "x.pkl",
                 "--rerun", str(tmp_path / "e.rrd")]) == 2
    assert "--model" in capsys.readouterr().err


def test_evaluate_rerun_shows_predictions_and_rollouts(tmp_path, rum_dir, capsys):
    from handplan.data.paths import paths_from_file
    from handplan.dynamics.training import dataset_from_paths, train_model

    f = str(rum_dir / "testpaths_cyl35_d_v0.pkl")
    paths = paths_from_file(f)
    model = train_model("knn", dataset_from_paths(paths[1:], {"object": "cyl35"}))
    model.save(tmp_path / "knn.npz")
    rrd = tmp_path / "eval.rrd"
    assert main(["evaluate", "--model", str(tmp_path / "knn.npz"), "--paths", f, "--horizons", "10,40",
                 "--starts", "3", "--rerun", str(rrd), "--json"]) == 0
    report = _json(capsys)
    assert report["rerun"]["rollout_period"] == 40 and report["rerun"]["paths"] == len(paths)
    s = read_summary(rrd)
    total = sum(min(len(p.states), len(p.actions) + 1) for p in paths)
    assert s.steps(E.CENTRE) == total and s.steps(E.ROLLOUT_ERROR) == total
    assert s.steps(E.PREDICTED) == total - len(paths)  # no prediction after a path's last state
    assert s.entities[E.ROLLOUTS].static


def test_view_paths_replays_a_real_file(tmp_path, rum_dir, capsys):
    from handplan.data.rum import read_validation_paths

    f = rum_dir / "testpaths_sqr30_d_v0.pkl"
    vp = read_validation_paths(f)
    rrd = tmp_path / "real.rrd"
    assert main(["view", "--paths", str(f), "--out", str(rrd), "--json"]) == 0
    assert _json(capsys)["paths"] == len(vp)
    s = read_summary(rrd)
    total = sum(len(p) for p in vp.state_paths)
    finite = sum(int(np.all(np.isfinite(p[:, 3:11]), axis=1).sum()) for p in vp.state_paths)
    assert s.steps(E.CENTRE) == total and s.steps(E.LOAD[0]) == total and s.steps(E.FINGERS) == finite
    assert s.has_blueprint and s.name == f"paths {f.name}"


def test_view_without_a_display_says_how_and_exits_3(tmp_path, rum_dir, capsys):
    rrd = tmp_path / "real.rrd"
    assert main(["view", "--paths", str(rum_dir / "testpaths_cyl30_d_v0.pkl"), "--out", str(rrd)]) == 0
    capsys.readouterr()
    assert main(["view", str(rrd)]) == NO_DISPLAY_EXIT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("handplan view: no display here") and f"rerun {rrd}" in err
    assert main(["view", "--paths", str(rum_dir / "testpaths_cyl30_d_v0.pkl")]) == NO_DISPLAY_EXIT
    assert "--out FILE.rrd" in capsys.readouterr().err
    assert main(["view", str(rrd), "--summary", "--json"]) == 0
    listed = {e["path"] for e in _json(capsys)["entities"]}
    assert {E.CENTRE, E.FINGERS, E.PALM, E.DATA_PATHS} <= listed


def test_view_bad_input_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hi")
    (tmp_path / "broken.rrd").write_bytes(b"not a recording")
    for argv in (["view"], ["view", str(tmp_path / "missing.rrd")], ["view", str(tmp_path / "notes.txt")],
                 ["view", str(tmp_path / "broken.rrd"), "--summary"], ["view", "a.rrd", "--paths", "b.pkl"],
                 ["view", "--paths", str(tmp_path / "missing.pkl"), "--out", str(tmp_path / "x.rrd")]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err, argv
