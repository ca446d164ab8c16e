"""The `compare` and `evaluate --plot` figures show what they are for: the
scene, every controller and trial with its key figures; our RMSE beside the
reference GP's, the band named."""

from __future__ import annotations

import math

import numpy as np
import pytest

from handplan.bench.anchors import REFERENCE_GP_RMSE
from handplan.bench.compare import CompareResult, controller_label, plot_tracks, tracks_figure
from handplan.bench.evaluate import RolloutErrors, plot_rmse, rmse_figure
from handplan.scenario import scenario_from_dict
from scenario_fixtures import SMALL  # noqa: E402  (tests/ is on sys.path)

PNG = b"\x89PNG\r\n\x1a\n"


def _compare_result() -> CompareResult:
    sc = scenario_from_dict(SMALL, "small")
    t = np.linspace(0.0, 1.0, 30)[:, None]
    start, goal = np.array([20.0, 95.0]), np.array(sc.goal.position)
    plan = start + t * (goal - start)
    tracks, runs = {}, []
    for ctrl, offset in (("carrot", 0.5), ("open-loop", 3.0)):
        for j in range(3):
            tracks[("small", ctrl, 0, j)] = plan + offset * (j + 1) * np.array([0.0, 0.3]) * t
            runs.append({"scenario": "small", "controller": ctrl, "path": 0, "trial": j,
                         "success": ctrl == "carrot" or j == 0})
    table = [
        {"scenario": "small", "controller": "carrot", "runs": 3, "success_pct": 100.0, "rmse_time_mm": 0.41,
         "rmse_nearest_mm": 0.2, "drops": 0},
        {"scenario": "small", "controller": "open-loop", "runs": 3, "success_pct": 100.0 / 3,
         "rmse_time_mm": math.nan, "drops": 1},
    ]
    return CompareResult(runs=runs, table=table, tracks=tracks, references={("small", 0): plan},
                         scenarios={"small": sc})


def test_compare_figure_shows_scene_controllers_trials_and_figures(tmp_path):
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon

    res = _compare_result()
    fig = tracks_figure(res)
    try:
        axes = [ax for ax in fig.axes if ax.get_visible()]
        assert len(axes) == 2  # one panel per controller: neither hides the other
        colours = []
        for ax, row in zip(axes, res.table):
            labels = [t.get_text() for t in ax.get_legend().get_texts()]
            assert controller_label(row) in labels
            assert {"obstacle", "start", "plan", "goal (within 2 mm)", "object at the goal"} <= set(labels)
            hatched = [p for p in ax.patches if isinstance(p, Polygon) and p.get_hatch()]
            assert len(hatched) == len(res.scenarios["small"].obstacles)
            assert any(isinstance(p, Circle) for p in ax.patches)
            lines = [ln for ln in ax.lines if ln.get_linestyle() == "-"]
            assert len(lines) == 3  # every trial drawn
            colours.append(lines[0].get_color())
            ends = [ln.get_marker() for ln in ax.lines if ln.get_linestyle() == "None" and ln.get_marker() in "ox"]
            n_ok = sum(r["success"] for r in res.runs if r["controller"] == row["controller"])
            assert ends.count("o") == n_ok and ends.count("x") == 3 - n_ok
            # the obstacles the object meets are inside the view
            x0, x1 = ax.get_xlim()
            assert any(x0 < v[0] < x1 for ob in res.scenarios["small"].obstacles for v in ob.polygon)
        assert colours[0] != colours[1]
    finally:
        plt.close(fig)
    assert controller_label(res.table[0]) == "carrot: success 100% of 3, drops 0\nRMSE 0.41 mm (nearest 0.20 mm)"
    assert "RMSE n/a mm (nearest n/a mm)" in controller_label(res.table[1]) and "success 33%" in controller_label(res.table[1])
    plot_tracks(res, tmp_path / "compare.png")
    assert (tmp_path / "compare.png").read_bytes()[:8] == PNG


def _errors(scale: float) -> RolloutErrors:
    rng = np.random.default_rng(0)
    errs = RolloutErrors()
    for h in (10, 50, 150, 300):
        errs.rmse[h] = scale * h / 50 * (1 + rng.random(40))
        errs.length[h] = np.full(40, float(h))
    return errs


def test_rmse_figure_puts_the_reference_gp_beside_ours_and_names_the_band(tmp_path):
    import matplotlib.pyplot as plt

    curves = {"testpaths_cyl35_d_v0": _errors(0.5), "sim": _errors(1.0)}
    fig = rmse_figure(curves, objects={"testpaths_cyl35_d_v0": "cyl35", "sim": None})
    try:
        ax = fig.axes[0]
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert "testpaths_cyl35_d_v0: median" in labels and "sim: median" in labels
        assert "testpaths_cyl35_d_v0: 25-75 % of start points" in labels
        assert "reference GP, cyl35: median per horizon bucket" in labels
        assert sum("reference GP" in s for s in labels) == 1  # only the object with reference figures
        ref = [ln for ln in ax.lines if ln.get_linestyle() == "--"]
        # one step per bucket holding an evaluated horizon: 1-49, 50-99, 100-199, 200-399
        assert sorted(float(ln.get_ydata()[0]) for ln in ref) == sorted(REFERENCE_GP_RMSE["cyl35"][:4])
    finally:
        plt.close(fig)
    plot_rmse(curves, tmp_path / "rmse.png", objects={"testpaths_cyl35_d_v0": "cyl35"})
    assert (tmp_path / "rmse.png").read_bytes()[:8] == PNG


@pytest.mark.parametrize("objects", [None, {"x": "no_such_object"}])
def test_rmse_figure_without_reference_figures(objects):
    import matplotlib.pyplot as plt

    fig = rmse_figure({"x": _errors(1.0)}, objects=objects)
    try:
        labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
        assert labels == ["x: median", "x: 25-75 % of start points"]
    finally:
        plt.close(fig)


def test_compare_figure_of_one_scenario_holds_its_titles_and_legends_inside(tmp_path):
    import matplotlib.pyplot as plt

    res = _compare_result()
    long = "carrot-paced+gate+recover+adapt"  # one panel whose title and legend are wider than it
    res.runs = [dict(r, controller=long, scenario="small") for r in res.runs if r["controller"] == "carrot"]
    res.table = [dict(res.table[0], controller=long, runs=100)]
    res.tracks = {(k[0], long, k[2], k[3]): v for k, v in res.tracks.items() if k[1] == "carrot"}
    fig = tracks_figure(res)
    try:
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        for ax in fig.axes:
            for artist in (ax.title, ax.get_legend(), ax.xaxis.label, ax.yaxis.label):
                box = artist.get_window_extent(renderer)
                assert box.x0 >= 0 and box.y0 >= 0 and box.x1 <= fig.bbox.width and box.y1 <= fig.bbox.height, \
                    (artist, box.extents, fig.bbox.extents)
    finally:
        plt.close(fig)
