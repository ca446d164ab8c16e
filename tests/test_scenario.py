"""Scenario files: the shipped ones load, bad ones give one-line errors naming file and key path."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import yaml

from handplan.errors import InputError
from handplan.objects import get_object
from handplan.geometry import CollisionChecker, circle_polygon_overlap, convex_overlap
from handplan.scenario import (
    SCENARIO_DIR, Obstacle, load_scenario, resolve_scenario_path, scenario_from_dict, shipped_scenarios,
)

from scenario_fixtures import number_paths, with_value  # noqa: E402  (tests/ is on sys.path)

BASE = """\
object: cyl35
goal: {position: [40, 100], tolerance: 2}
obstacles:
  - {name: wall, rect: [60, 60, 80, 85]}
"""


def write(tmp_path, text, name="sc.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


# ------------------------------------------------------------------ shipped scenarios

def test_every_shipped_scenario_loads():
    paths = shipped_scenarios()
    assert len(paths) >= 8
    objects = set()
    for p in paths:
        sc = load_scenario(p)
        assert sc.name == p.stem
        assert sc.obstacles, f"{p.name} has no obstacles"
        assert sc.workspace.contains(*sc.goal.position)
        assert sc.model == "sim" and sc.gate is None  # plannable on a fresh install
        objects.add(sc.profile().name)
    assert {"cyl35", "poly10", "sqr30", "tri50", "str40", "elp40", "poly6", "cyl30"} <= objects


def test_shipped_scenarios_block_the_straight_line_somewhere():
    """At least a few shipped scenarios are narrow passages: the straight line start->goal hits a wall."""
    blocked = 0
    for p in shipped_scenarios():
        sc = load_scenario(p)
        checker = sc.collision_checker()
        start = np.array([30.5, 103.6])  # where the grasp routine puts every object (within ~1 mm)
        line = start + np.linspace(0, 1, 200)[:, None] * (np.array(sc.goal.position) - start)
        blocked += bool(checker.collides_many(line).any())
    assert blocked >= 3


def test_bare_name_resolves_to_shipped_scenario():
    assert resolve_scenario_path("cyl35_pocket") == SCENARIO_DIR / "cyl35_pocket.yaml"
    assert resolve_scenario_path("cyl35_over_post") == SCENARIO_DIR / "drop_prone" / "cyl35_over_post.yaml"
    with pytest.raises(InputError, match="scenario file not found .*drop-prone"):
        resolve_scenario_path("cyl35_nowhere")


def test_defaults_and_round_trip(tmp_path):
    sc = load_scenario(write(tmp_path, BASE))
    assert sc.name == "sc" and sc.hand == "blue" and sc.model == "sim"
    assert sc.start.kind == "grasp" and sc.planner.name == "rrt" and sc.controller.type == "carrot"
    again = scenario_from_dict(sc.to_dict(), "again")
    assert again.goal == sc.goal and again.planner == sc.planner
    assert np.allclose(again.obstacles[0].polygon, sc.obstacles[0].polygon)
    assert not sc.solid_walls and sc.sim_walls() == ()
    solid = scenario_from_dict({**sc.to_dict(), "walls": "solid"}, "solid")
    assert solid.solid_walls and scenario_from_dict(solid.to_dict(), "again").solid_walls
    assert len(solid.sim_walls()) == sum(len(o.parts) for o in solid.obstacles) > 0


def test_full_schema(tmp_path):
    model = tmp_path / "m.npz"
    model.write_bytes(b"x")  # existence is checked on load, content when planning
    gate = tmp_path / "gate.npz"
    gate.write_bytes(b"x")
    text = f"""\
    name: full
    description: everything
    object: sqr30
    hand: red
    start: {{grasp: {{seed: 2}}, moves: [[-1, 1, 20], [1, 1, 5]]}}
    goal: {{position: [10, 99], tolerance: 1.5, angle: 0.1, angle_tolerance: 0.3}}
    workspace: {{x: [-30, 90], y: [70, 110]}}
    obstacles:
      - name: L
        polygon: [[60, 60], [90, 60], [90, 70], [70, 70], [70, 88], [60, 88]]
    model: m.npz
    gate: {{file: gate.npz, threshold: 0.2}}
    planner: {{name: sst, time: 5, seed: 3, goal_bias: 0.1, controls: continuous, steps: [2, 8], steer: 0.2, explore: 0.1}}
    controller: {{type: mpc, lookahead: 4, horizon: 12, max_steps: 900, options: {{weight: 2}}}}
    """
    sc = load_scenario(write(tmp_path, text))
    assert sc.start.seed == 2 and sc.start.moves == ((-1.0, 1.0, 20), (1.0, 1.0, 5))
    assert sc.goal.angle == 0.1 and sc.goal.angle_tolerance == 0.3
    assert sc.model == str(model.resolve()) and sc.gate.file == gate.resolve() and sc.gate.threshold == 0.2
    assert sc.planner.steps == (2, 8) and sc.planner.controls == "continuous"
    assert sc.controller.horizon == 12 and sc.controller.options == {"weight": 2}
    assert len(sc.obstacles[0].parts) >= 2  # the L is split into convex pieces


# ------------------------------------------------------------------ bad scenarios

BAD = [
    # (text, key path, words in the message)
    ("object: cyl35\ngoal: {position: [40, 100], tolerance: -1}\n", "goal.tolerance", "positive"),
    ("object: cyl35\ngoal: {position: [40, 100], tolerance: 2, radius: 3}\n", "goal.radius", "unknown key"),
    ("object: cyl35\ngoal: {position: [40, 100], tolerance: 2}\ncolour: red\n", "colour", "unknown key"),
    ("object: cyl99\ngoal: {position: [40, 100], tolerance: 2}\n", "object", "unknown object"),
    ("object: cyl35\n", "goal", "missing"),
    ("object: cyl35\ngoal: {position: [40], tolerance: 2}\n", "goal.position", "[x, y]"),
    ("object: cyl35\ngoal: {position: [400, 100], tolerance: 2}\n", "goal.position", "outside the workspace"),
    (BASE.replace("[60, 60, 80, 85]", "[30, 90, 50, 110]"), "goal.position", "overlaps obstacle 'wall'"),
    (BASE + "planner: {name: prm}\n", "planner.name", "expected one of rrt, kpiece, est, sst"),
    (BASE + "planner: {steps: [10, 5]}\n", "planner.steps", "min <= max"),
    (BASE + "planner: {time: 0}\n", "planner.time", "positive"),
    (BASE + "planner: {steer: 0.8, explore: 0.5}\n", "planner.steer", "must not exceed 1"),
    (BASE + "model: missing_model.npz\n", "model", "model file not found"),
    (BASE + "gate: {file: nope.npz}\n", "gate.file", "failure gate file not found"),
    (BASE + "gate: {threshold: 0.5}\n", "gate.file", "missing"),
    (BASE + "hand: green\n", "hand", "unknown hand"),
    (BASE.replace("goal: {position: [40, 100], tolerance: 2}",
                  "goal: {position: [40, 100], tolerance: 2, angle: 0.2, angle_tolerance: 0.1}"),
     "goal.angle", "circular"),
    (BASE.replace("object: cyl35", "object: sqr30").replace("tolerance: 2}", "tolerance: 2, angle: 0.2}"),
     "goal.angle_tolerance", "required"),
    ("object: cyl35\ngoal: {position: [40, 100], tolerance: 2}\n"
     "obstacles: [{polygon: [[0, 0], [10, 10], [10, 0], [0, 10]]}]\n", "obstacles[0].polygon", "crosses itself"),
    ("object: cyl35\ngoal: {position: [40, 100], tolerance: 2}\nobstacles: [{rect: [10, 0, 0, 5]}]\n",
     "obstacles[0].rect", "xmin < xmax"),
    ("object: cyl35\ngoal: {position: [40, 100], tolerance: 2}\nobstacles: [{rect: [0, 0, 1, 1], polygon: []}]\n",
     "obstacles[0]", "exactly one of"),
    (BASE + "start: {state: [1, 2, 3]}\n", "start.state", "13 numbers"),
    (BASE + "start: {grasp: {seed: 1}, state: [" + ", ".join(["0"] * 13) + "]}\n", "start", "not both"),
    (BASE + "start: {moves: [[-1, 1]]}\n", "start.moves[0]", "[g1, g2, steps]"),
    (BASE + "start: {moves: [[-3, 1, 10]]}\n", "start.moves[0][0]", "[-1.5, 1.5]"),
    (BASE + "controller: {type: pid}\n", "controller.type", "expected one of carrot"),
    (BASE + "workspace: {x: [50, 10]}\n", "workspace.x", "low < high"),
    (BASE + "walls: hard\n", "walls", "expected solid or virtual"),
    # absurd numbers: bounded so that every run ends
    (BASE + "start: {moves: [[0, 0, 1000000000]]}\n", "start.moves[0][2]", "[1, 5000]"),
    (BASE + "start: {moves: [[1, -1, 3000], [-1, 1, 3000]]}\n", "start.moves", "at most 5000"),
    (BASE + "start: {grasp: {seed: 100000000000000000000}}\n", "start.grasp.seed", "[0, 2147483646]"),
    (BASE + "planner: {seed: 100000000000000000000}\n", "planner.seed", "[0, 2147483646]"),
    (BASE + "planner: {time: .inf}\n", "planner.time", "a number"),
    (BASE + "planner: {time: 1.0e+12}\n", "planner.time", "at most 86400"),
    (BASE + "planner: {steps: [5, 1000000000]}\n", "planner.steps[1]", "[1, 300]"),
    (BASE + "planner: {clearance: 1.0e+9}\n", "planner.clearance", "[0, 1000]"),
    (BASE + "controller: {horizon: 1000000000}\n", "controller.horizon", "[1, 1000]"),
    (BASE + "controller: {max_steps: 1000000000}\n", "controller.max_steps", "[1, 100000]"),
    (BASE + "workspace: {x: [-1.0e+300, 1.0e+300]}\n", "workspace.x[0]", "[-1000, 1000]"),
    ("object: cyl35\ngoal: {position: [.nan, 100], tolerance: 2}\n", "goal.position[0]", "a number"),
    (BASE + "obstacles: [{rect: [0, 0, 1.0e+9, 5]}]\n", "obstacles[0].rect[2]", "[-1000, 1000]"),
]


@pytest.mark.parametrize("text,field,words", BAD, ids=[b[1] + ":" + b[2][:12] for b in BAD])
def test_invalid_scenarios_name_file_key_and_expectation(tmp_path, text, field, words):
    p = write(tmp_path, text)
    with pytest.raises(InputError) as info:
        load_scenario(p)
    err = info.value
    assert err.source == str(p)
    assert err.field == field
    assert words in err.problem
    msg = str(err)
    assert "\n" not in msg and msg.startswith(f"{p}: {field}: ")


def test_yaml_syntax_and_empty_files(tmp_path):
    with pytest.raises(InputError, match="not valid YAML at line 3"):
        load_scenario(write(tmp_path, "object: cyl35\ngoal: {position: [1, 2\n"))
    with pytest.raises(InputError, match="empty"):
        load_scenario(write(tmp_path, ""))
    with pytest.raises(InputError, match="expected a mapping"):
        load_scenario(write(tmp_path, "- 1\n- 2\n"))
    with pytest.raises(InputError, match="scenario file not found"):
        load_scenario(tmp_path / "nope.yaml")


def test_explicit_start_in_an_obstacle(tmp_path):
    row = [30.5, 103.8, 0.0] + [0.0] * 8 + [85.0, -87.0]
    text = (BASE.replace("[60, 60, 80, 85]", "[20, 60, 30, 90]").replace("[40, 100]", "[70, 100]")
            + f"start: {{state: {row}}}\n")
    with pytest.raises(InputError, match="start.state: the object's profile at the start"):
        load_scenario(write(tmp_path, text))


def test_cli_bad_scenario_is_one_line_exit_2(tmp_path):
    p = write(tmp_path, BASE + "planner: {name: prm}\n")
    r = subprocess.run([sys.executable, "-m", "handplan.cli", "plan", str(p)], capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "planner.name" in lines[0] and str(p) in lines[0]


# ------------------------------------------------------------------ collision geometry

def _rect(x0, y0, x1, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def test_circle_polygon_overlap_touching_counts():
    sq = _rect(0, 0, 10, 10)
    assert circle_polygon_overlap(5, 5, 1, sq)  # inside
    assert circle_polygon_overlap(12, 5, 2, sq)  # touches the edge
    assert not circle_polygon_overlap(12.01, 5, 2, sq)
    assert circle_polygon_overlap(11, 11, 1.5, sq)  # near the corner
    assert not circle_polygon_overlap(11.2, 11.2, 1.5, sq)  # corner distance 1.70


def test_convex_overlap_separating_axes():
    a = _rect(0, 0, 10, 10)
    assert convex_overlap(a, _rect(10, 0, 20, 10))  # shared edge touches
    assert not convex_overlap(a, _rect(10.1, 0, 20, 10))
    diamond = np.array([[15, 5], [20, 10], [15, 15], [10, 10]], dtype=float) + [0.5, 0.5]
    assert not convex_overlap(a, diamond)  # bounding boxes overlap, shapes do not
    assert convex_overlap(a, diamond - 1.0)


@pytest.mark.parametrize("obj", ["cyl35", "sqr30", "elp40", "tri50", "str40", "cre55"])
def test_batched_collision_answers_the_single_pose_test_at_every_draw(obj):
    # the belief planner's draws of a position Gaussian go through collides_at in one batch per piece
    walls = [Obstacle("w", _rect(16, -50, 40, 50), (_rect(16, -50, 40, 50),)),
             Obstacle("v", np.array([[-40, 20], [-10, 26], [-30, 50]], float),
                      (np.array([[-40, 20], [-10, 26], [-30, 50]], float),))]
    chk = CollisionChecker(get_object(obj), walls, clearance=0.5)
    rng = np.random.default_rng(3)
    hits = 0
    for angle in (0.0, 0.4, -1.1, 2.5):
        xs, ys = rng.uniform(-45, 30, 400), rng.uniform(-20, 55, 400)
        got = chk.collides_at(xs, ys, angle)
        assert got.tolist() == [chk.collides(x, y, angle) for x, y in zip(xs, ys)], angle
        hits += int(got.sum())
    assert 100 < hits < 1500  # near, touching and clear draws alike
    assert chk.collides_at([], [], 0.0).shape == (0,)


def test_checker_uses_profile_and_rotation():
    wall = Obstacle("w", _rect(16, -50, 40, 50), (_rect(16, -50, 40, 50),))
    sq = CollisionChecker(get_object("sqr30"), [wall])  # half-width 15
    assert not sq.collides(0, 0, 0.0)
    assert sq.collides(0, 0, np.pi / 4)  # the corner reaches 21.2 mm
    assert sq.collides(1.5, 0, 0.0)
    cyl = CollisionChecker(get_object("cyl35"), [wall])  # radius 17.5
    assert cyl.collides(0, 0) and not cyl.collides(-1.6, 0)
    assert CollisionChecker(get_object("cyl35"), []).empty


def test_absurd_numbers_in_every_field_of_a_scenario_are_one_line_errors(tmp_path):
    """Each number of a full scenario replaced in turn by inf, nan, a huge value or a huge integer."""
    full = yaml.safe_load(BASE)
    full.update(start={"grasp": {"seed": 0}, "moves": [[1, -1, 10]]}, workspace={"x": [-40, 100], "y": [60, 120]},
                planner={"time": 1, "seed": 0, "goal_bias": 0.05, "steps": [5, 30], "steer": 0.15,
                         "explore": 0.15, "clearance": 0.5},
                controller={"lookahead": 10, "horizon": 10, "max_steps": 300})
    full["obstacles"].append({"polygon": [[-40, 60], [-20, 60], [-20, 80]]})
    scenario_from_dict(full, "sc.yaml", tmp_path)

    paths = list(number_paths(full))
    assert len(paths) > 30
    for path in paths:
        for bad in (float("inf"), float("nan"), 1e300, -1e300, 10**20):
            with pytest.raises(InputError) as err:
                scenario_from_dict(with_value(full, path, bad), "sc.yaml", tmp_path)
            assert "\n" not in str(err.value), (path, bad)
