"""Within-hand manipulation tasks as YAML files: the schema and its loader.

A scenario names the object, the hand, where the task starts, the goal
region of the object in the hand frame, the obstacles the object's profile
must not touch, the model to plan with, an optional failure gate, the
planner and its budget, and the controller settings `track` uses. Lengths
are millimetres in the hand frame (x to the right, y out of the palm),
angles radians::

    name: cyl35_slot_left               # default: the file name
    description: align high, then close into a slot on the left
    object: cyl35                       # built-in name or an object YAML file
    hand: blue                          # preset (blue, red) or a hand YAML file
    start: grasp                        # or a mapping, see below
    goal:
      position: [5.0, 92.0]             # object centre, mm
      tolerance: 2.0                    # mm
      angle: 0.0                        # optional: orientation, rad (not for circles)
      angle_tolerance: 0.3              # required with angle
    workspace:                          # planning bounds of the object centre
      x: [-40, 100]
      y: [60, 120]
    obstacles:                          # polygons (or rectangles) in the hand frame
      - {name: left wall, rect: [-40, 60, -15.5, 86]}      # [xmin, ymin, xmax, ymax]
      - {name: right wall, polygon: [[25.5, 60], [60, 60], [60, 86], [25.5, 86]]}
    walls: solid                        # `solid`: the sim's object bumps into the obstacles
                                        # (jams, is pushed); default `virtual`: it passes them
                                        # and touching them is only counted
    model: sim                          # `sim` (the default) or a model file
    gate: {file: models/gate.npz, threshold: 0.3}           # optional failure gate
    planner:
      name: rrt                         # rrt | kpiece | est | sst
      time: 10                          # budget, s
      seed: 0
      goal_bias: 0.05
      controls: discrete                # the 8 actions, or continuous [-1.5, 1.5]^2
      steps: [5, 30]                    # duration of one control, 0.1 s steps
      steer: 0.15                       # share of controls that steer toward the goal
      explore: 0.15                     # share that steer toward a random target
      clearance: 0.5                    # mm kept from the obstacles (room for tracking error)
    controller:                         # read by `handplan track`
      type: carrot                      # carrot | mpc | mppi | open-loop
      lookahead: 10                     # carrot: steps ahead on the plan
      horizon: 10                       # mpc: steps
      max_steps: 3000                   # give up after this many steps
      options: {}                       # controller-specific extras, passed through

`start` is `grasp` (the hand's grasp routine), or a mapping with either
`grasp: {seed: S}` (the grasp's random jitter) and optional `moves:
[[g1, g2, steps], ...]` (actions held after the grasp, e.g. to start away
from the centre), or `state: [13 numbers]` (an explicit RUM row).

Relative file paths (object, hand, model, gate) are relative to the
scenario file. Loading validates everything it can without running the
hand: every error names the file, the key path (e.g. `goal.tolerance`) and
what was expected, and unknown keys are errors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handplan.sim.hand_params import PRESETS, load_hand
from handplan.errors import InputError, shown
from handplan.files import read_text
from handplan.geometry import CollisionChecker
from handplan.layout import ACTION_LIMIT, T42_LAYOUT, StateLayout, hand_layout, wrap_angle
from handplan.objects import OBJECT_NAMES, convex_decomposition, get_object, is_simple, polygon_area
from handplan.yamlfile import load_yaml

__all__ = [
    "Scenario", "Goal", "Obstacle", "StartSpec", "Workspace", "GateSpec", "PlannerSpec", "ControllerSpec",
    "load_scenario", "scenario_from_dict", "shipped_scenarios", "drop_prone_scenarios", "DROP_PRONE_DIR",
    "resolve_scenario_path", "SCENARIO_DIR",
    "PLANNER_NAMES", "CONTROLLER_TYPES", "RobustSpec",
]

#: the folder of shipped scenarios: package data, so an installed wheel has them too
#: (a source checkout links `scenarios/` at the top to it)
SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
#: the drop-prone set (`benchmarks/bench_drop_prone.py`): tasks where a plan on the model's mean is risky;
#: kept apart from the ready peg-in-hole scenarios, which `shipped_scenarios` lists
DROP_PRONE_DIR = SCENARIO_DIR / "drop_prone"
PLANNER_NAMES = ("rrt", "kpiece", "est", "sst")
CONTROL_SETS = ("discrete", "continuous")
CONTROLLER_TYPES = ("carrot", "mpc", "mppi", "open-loop")
DEFAULT_WORKSPACE = ((-40.0, 100.0), (60.0, 120.0))
# Bounds that keep every run finite; far beyond any task the hand (about 200 mm across) can do.
#: mm: every coordinate (goal, workspace, obstacles) lies within +-COORDINATE_LIMIT of the hand's origin
COORDINATE_LIMIT = 1000.0
#: the largest seed (grasp jitter, planner): OMPL takes 32-bit seeds
MAX_SEED = 2**31 - 2
#: 0.1 s steps of all the start moves together
MAX_START_STEPS = 5000
#: 0.1 s steps one planner control may last
MAX_CONTROL_STEPS = 300
#: s of planning budget (a day)
MAX_PLAN_TIME = 86400.0
#: vertices of one obstacle polygon
MAX_POLYGON_VERTICES = 500
#: steps a controller may run (`controller.max_steps`), and its look-ahead / horizon
MAX_TRACK_STEPS = 100_000
MAX_LOOKAHEAD = 10_000
MAX_HORIZON = 1000


# ---------------------------------------------------------------------------- dataclasses

@dataclass(frozen=True)
class Goal:
    """The goal region of the object centre (and optionally its orientation)."""

    position: tuple[float, float]
    tolerance: float
    angle: float | None = None
    angle_tolerance: float | None = None

    def error(self, x: float, y: float, angle: float | None = None) -> tuple[float, float | None]:
        """(position error mm, angle error rad or None) of a pose."""
        pos = math.hypot(x - self.position[0], y - self.position[1])
        if self.angle is None or angle is None:
            return pos, None
        return pos, abs(wrap_angle(angle - self.angle))

    def satisfied(self, x: float, y: float, angle: float | None = None) -> bool:
        pos, ang = self.error(x, y, angle)
        if pos > self.tolerance:
            return False
        return ang is None or ang <= self.angle_tolerance

    def to_dict(self) -> dict:
        d = {"position": list(self.position), "tolerance": self.tolerance}
        if self.angle is not None:
            d.update(angle=self.angle, angle_tolerance=self.angle_tolerance)
        return d


@dataclass(frozen=True)
class Obstacle:
    """A polygon (CCW, mm, hand frame) the object's profile must not touch."""

    name: str
    polygon: np.ndarray  # (N, 2)
    parts: tuple[np.ndarray, ...]  # convex CCW pieces covering it

    def to_dict(self) -> dict:
        return {"name": self.name, "polygon": self.polygon.tolist()}


@dataclass(frozen=True)
class StartSpec:
    """Where the task starts: the grasp routine (+ moves) or an explicit RUM row."""

    kind: str = "grasp"  # "grasp" | "state"
    seed: int = 0
    moves: tuple[tuple[float, float, int], ...] = ()
    state: np.ndarray | None = None  # (13,) for kind == "state"

    def to_dict(self) -> dict:
        if self.kind == "state":
            return {"state": [float(v) for v in self.state]}
        d: dict = {"grasp": {"seed": self.seed}}
        if self.moves:
            d["moves"] = [[g1, g2, n] for g1, g2, n in self.moves]
        return d


@dataclass(frozen=True)
class Workspace:
    """Planning bounds of the object centre (mm)."""

    x: tuple[float, float] = DEFAULT_WORKSPACE[0]
    y: tuple[float, float] = DEFAULT_WORKSPACE[1]

    def contains(self, x: float, y: float) -> bool:
        return self.x[0] <= x <= self.x[1] and self.y[0] <= y <= self.y[1]

    def to_dict(self) -> dict:
        return {"x": list(self.x), "y": list(self.y)}


@dataclass(frozen=True)
class GateSpec:
    file: Path
    threshold: float | None = None

    def to_dict(self) -> dict:
        return {"file": str(self.file), "threshold": self.threshold}


@dataclass(frozen=True)
class RobustSpec:
    """Belief-space planning (`planner: {robust: ...}`; `handplan.planners.belief`): the bounds a plan
    keeps under the model's predictive distribution."""

    collision: float = 0.05  # at most this P(the object touches an obstacle) at any step
    goal: float = 0.9  # at least this P(the object is inside the goal region) at the end
    drop: float | None = None  # at most this P(a drop) over the whole plan (the failure gate's); None: reported only
    samples: int = 64  # Gaussian samples per state for the collision and goal probabilities
    feedback: int | None = None  # steps after which the tracker has corrected the belief (None: open loop)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class PlannerSpec:
    name: str = "rrt"
    time: float = 10.0  # s
    seed: int = 0
    goal_bias: float = 0.05
    controls: str = "discrete"
    steps: tuple[int, int] = (5, 30)  # control duration, in 0.1 s steps
    steer: float = 0.15  # share of controls steering toward the goal
    explore: float = 0.15  # share of controls steering toward a random target
    clearance: float = 0.5  # mm the planned object keeps from the obstacles (room for tracking error)
    robust: RobustSpec | None = None  # plan in belief space under these bounds (None: on the mean)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["steps"] = list(self.steps)
        if self.robust is None:
            del d["robust"]
        else:
            d["robust"] = self.robust.to_dict()
        return d


@dataclass(frozen=True)
class ControllerSpec:
    type: str = "carrot"
    lookahead: int = 10
    horizon: int = 10
    max_steps: int | None = None
    options: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"type": self.type, "lookahead": self.lookahead, "horizon": self.horizon,
                "max_steps": self.max_steps, "options": dict(self.options)}


@dataclass(frozen=True)
class Scenario:
    name: str
    source: str  # the file it came from (or a label)
    object: str  # built-in name or a resolved object YAML path
    hand: str  # preset name or a resolved hand YAML path
    start: StartSpec
    goal: Goal
    description: str = ""
    workspace: Workspace = Workspace()
    obstacles: tuple[Obstacle, ...] = ()
    solid_walls: bool = False  # the simulated object collides with the obstacles
    model: str = "sim"  # "sim" or a resolved model path
    gate: GateSpec | None = None
    planner: PlannerSpec = PlannerSpec()
    controller: ControllerSpec = ControllerSpec()

    def profile(self):
        return get_object(self.object, f"{self.source}: object")

    def collision_checker(self):
        return CollisionChecker(self.profile(), self.obstacles)

    def sim_walls(self) -> tuple[np.ndarray, ...]:
        """The convex pieces the simulated object collides with (none unless `walls: solid`)."""
        return tuple(part for o in self.obstacles for part in o.parts) if self.solid_walls else ()

    def to_dict(self) -> dict:
        """A plain mapping (as YAML would hold it) of the validated scenario."""
        d = {
            "name": self.name, "description": self.description, "object": self.object, "hand": self.hand,
            "start": self.start.to_dict(), "goal": self.goal.to_dict(), "workspace": self.workspace.to_dict(),
            "obstacles": [o.to_dict() for o in self.obstacles], "walls": "solid" if self.solid_walls else "virtual",
            "model": self.model, "planner": self.planner.to_dict(), "controller": self.controller.to_dict(),
        }
        if self.gate is not None:
            d["gate"] = self.gate.to_dict()
        return d


# ---------------------------------------------------------------------------- validation helpers

class _Ctx:
    """The file being read and where relative paths start."""

    def __init__(self, source: str, base: Path):
        self.source = source
        self.base = base

    def fail(self, path: str | None, problem: str):
        raise InputError(self.source, path, problem)

    def mapping(self, value, path: str, allowed: tuple[str, ...], required: tuple[str, ...] = ()) -> dict:
        if not isinstance(value, dict):
            self.fail(path, f"expected a mapping with keys {', '.join(allowed)}, got {_show(value)}")
        for k in value:
            if not isinstance(k, str) or k not in allowed:
                self.fail(_join(path, str(k)), f"unknown key; expected one of {', '.join(allowed)}")
        for k in required:
            if k not in value:
                self.fail(_join(path, k), "missing (required)")
        return value

    def number(self, value, path: str, *, positive=False, nonneg=False, lo=None, hi=None, unit="") -> float:
        u = f" ({unit})" if unit else ""
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
            self.fail(path, f"expected a number{u}, got {_show(value)}")
        v = float(value)
        if positive and not v > 0:
            self.fail(path, f"expected a positive number{u}, got {_show(value)}")
        if nonneg and v < 0:
            self.fail(path, f"expected a non-negative number{u}, got {_show(value)}")
        if lo is not None and hi is not None and not lo <= v <= hi:
            self.fail(path, f"expected a number in [{lo:g}, {hi:g}]{u}, got {_show(value)}")
        return v

    def integer(self, value, path: str, *, minimum: int | None = None, maximum: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(path, f"expected an integer, got {_show(value)}")
        if minimum is not None and maximum is not None and not minimum <= value <= maximum:
            self.fail(path, f"expected an integer in [{minimum}, {maximum}], got {_show(value)}")
        if minimum is not None and value < minimum:
            self.fail(path, f"expected an integer >= {minimum}, got {_show(value)}")
        return int(value)

    def string(self, value, path: str) -> str:
        if not isinstance(value, str) or not value.strip():
            self.fail(path, f"expected a non-empty string, got {_show(value)}")
        return value.strip()

    def choice(self, value, path: str, choices: tuple[str, ...]) -> str:
        if not isinstance(value, str) or value not in choices:
            self.fail(path, f"expected one of {', '.join(choices)}, got {_show(value)}")
        return value

    def numbers(self, value, path: str, n: int | None = None, what: str = "numbers", limit: float | None = None,
                unit: str = "") -> list[float]:
        """A list of (`n`) finite numbers, each within +-`limit` when given."""
        if not isinstance(value, (list, tuple)) or (n is not None and len(value) != n):
            count = f"{n} " if n is not None else ""
            self.fail(path, f"expected a list of {count}{what}, got {_show(value)}")
        bounds = {} if limit is None else {"lo": -limit, "hi": limit, "unit": unit}
        return [self.number(v, f"{path}[{i}]", **bounds) for i, v in enumerate(value)]

    def point(self, value, path: str, what: str = "numbers [x, y] (mm)") -> list[float]:
        """An [x, y] position in the hand frame (mm)."""
        return self.numbers(value, path, 2, what, limit=COORDINATE_LIMIT, unit="mm")

    def interval(self, value, path: str, unit: str = "") -> tuple[float, float]:
        lo, hi = self.numbers(value, path, 2, f"numbers [low, high]{' (' + unit + ')' if unit else ''}",
                              limit=COORDINATE_LIMIT, unit=unit)
        if not lo < hi:
            self.fail(path, f"expected [low, high] with low < high, got {_show(value)}")
        return lo, hi

    def file(self, value, path: str, what: str) -> Path:
        s = self.string(value, path)
        p = Path(s).expanduser()
        if not p.is_absolute():
            p = (self.base / p)
        if not p.is_file():
            self.fail(path, f"{what} file not found: {s} (looked for {p})")
        return p.resolve()


def _join(path: str | None, key: str) -> str:
    return key if not path else f"{path}.{key}"


def _show(value) -> str:
    return shown(value)


# ---------------------------------------------------------------------------- sections

_TOP_KEYS = ("name", "description", "object", "hand", "start", "goal", "workspace", "obstacles", "walls", "model",
             "gate", "planner", "controller")


def _object(ctx: _Ctx, value) -> tuple[str, object]:
    s = ctx.string(value, "object")
    if s in OBJECT_NAMES:
        return s, get_object(s)
    p = Path(s).expanduser()
    if s.lower().endswith((".yaml", ".yml")) or "/" in s:
        if not p.is_absolute():
            p = ctx.base / p
        if not p.is_file():
            ctx.fail("object", f"object file not found: {s} (looked for {p})")
        try:
            return str(p.resolve()), get_object(p.resolve())
        except InputError as exc:
            ctx.fail("object", f"bad object file: {exc}")
    ctx.fail("object", f"unknown object {s!r}; expected one of {', '.join(OBJECT_NAMES)} or an object YAML file")


def _hand(ctx: _Ctx, value) -> str:
    if value is None:
        return "blue"
    s = ctx.string(value, "hand")
    if s in PRESETS:
        return s
    if not s.lower().endswith((".yaml", ".yml")) and "/" not in s:
        ctx.fail("hand", f"unknown hand {s!r}; expected a preset ({', '.join(PRESETS)}) or a hand YAML file")
    p = ctx.file(s, "hand", "hand")
    try:
        hand = load_hand(str(p))
    except InputError as exc:
        ctx.fail("hand", f"bad hand file: {exc}")
    return str(p)


def _start(ctx: _Ctx, value, layout: StateLayout = T42_LAYOUT) -> StartSpec:
    if value is None or value == "grasp":
        return StartSpec()
    if isinstance(value, str):
        ctx.fail("start", f"expected 'grasp' or a mapping with 'grasp' (and 'moves') or 'state', got {_show(value)}")
    d = ctx.mapping(value, "start", ("grasp", "moves", "state"))
    if "state" in d:
        if "grasp" in d or "moves" in d:
            ctx.fail("start", "expected either 'state' or 'grasp' (with 'moves'), not both")
        what = ("13 numbers (a RUM row: x y angle, 8 finger markers in m, load1 load2)" if layout == T42_LAYOUT
                else f"{layout.state_dim} numbers (a row of the {layout.fingers}-finger layout: "
                     f"{' '.join(layout.columns)})")
        row = ctx.numbers(d["state"], "start.state", layout.state_dim, what)
        return StartSpec(kind="state", state=np.array(row))
    seed = 0
    g = d.get("grasp", True)
    if g is True or g is None:
        pass
    elif isinstance(g, dict):
        gd = ctx.mapping(g, "start.grasp", ("seed",))
        if "seed" in gd:
            seed = ctx.integer(gd["seed"], "start.grasp.seed", minimum=0, maximum=MAX_SEED)
    else:
        ctx.fail("start.grasp", f"expected true or a mapping with 'seed', got {_show(g)}")
    moves = []
    raw = d.get("moves", [])
    if not isinstance(raw, list):
        ctx.fail("start.moves", f"expected a list of [g1, g2, steps], got {_show(raw)}")
    for i, m in enumerate(raw):
        path = f"start.moves[{i}]"
        if not isinstance(m, (list, tuple)) or len(m) != 3:
            ctx.fail(path, f"expected [g1, g2, steps], got {_show(m)}")
        g1 = ctx.number(m[0], f"{path}[0]", lo=-ACTION_LIMIT, hi=ACTION_LIMIT)
        g2 = ctx.number(m[1], f"{path}[1]", lo=-ACTION_LIMIT, hi=ACTION_LIMIT)
        n = ctx.integer(m[2], f"{path}[2]", minimum=1, maximum=MAX_START_STEPS)
        moves.append((g1, g2, n))
    total = sum(n for _, _, n in moves)
    if total > MAX_START_STEPS:
        ctx.fail("start.moves", f"{total} steps in all; expected at most {MAX_START_STEPS} (0.1 s steps)")
    return StartSpec(kind="grasp", seed=seed, moves=tuple(moves))


def _goal(ctx: _Ctx, value, circular: bool) -> Goal:
    d = ctx.mapping(value, "goal", ("position", "tolerance", "angle", "angle_tolerance"), ("position", "tolerance"))
    x, y = ctx.point(d["position"], "goal.position")
    tol = ctx.number(d["tolerance"], "goal.tolerance", positive=True, unit="mm")
    angle = atol = None
    if "angle" in d:
        if circular:
            ctx.fail("goal.angle", "the object is circular: its orientation is not observable; remove goal.angle")
        angle = ctx.number(d["angle"], "goal.angle", lo=-math.pi, hi=math.pi, unit="rad")
        if "angle_tolerance" not in d:
            ctx.fail("goal.angle_tolerance", "missing: required with goal.angle (rad)")
        atol = ctx.number(d["angle_tolerance"], "goal.angle_tolerance", positive=True, unit="rad")
    elif "angle_tolerance" in d:
        ctx.fail("goal.angle_tolerance", "given without goal.angle")
    return Goal((x, y), tol, angle, atol)


def _workspace(ctx: _Ctx, value) -> Workspace:
    if value is None:
        return Workspace()
    d = ctx.mapping(value, "workspace", ("x", "y"))
    x = ctx.interval(d["x"], "workspace.x", "mm") if "x" in d else DEFAULT_WORKSPACE[0]
    y = ctx.interval(d["y"], "workspace.y", "mm") if "y" in d else DEFAULT_WORKSPACE[1]
    return Workspace(x, y)


def _obstacles(ctx: _Ctx, value) -> tuple[Obstacle, ...]:
    if value is None:
        return ()
    if not isinstance(value, list):
        ctx.fail("obstacles", f"expected a list of obstacles (each with 'polygon' or 'rect'), got {_show(value)}")
    out = []
    for i, item in enumerate(value):
        path = f"obstacles[{i}]"
        d = ctx.mapping(item, path, ("name", "polygon", "rect"))
        name = ctx.string(d["name"], f"{path}.name") if "name" in d else f"obstacle {i}"
        if ("polygon" in d) == ("rect" in d):
            ctx.fail(path, "expected exactly one of 'polygon' ([[x, y], ...], mm) or 'rect' ([xmin, ymin, xmax, ymax])")
        if "rect" in d:
            x0, y0, x1, y1 = ctx.numbers(d["rect"], f"{path}.rect", 4, "numbers [xmin, ymin, xmax, ymax] (mm)",
                                         limit=COORDINATE_LIMIT, unit="mm")
            if not (x0 < x1 and y0 < y1):
                ctx.fail(f"{path}.rect", "expected xmin < xmax and ymin < ymax")
            poly = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)
        else:
            raw = d["polygon"]
            if not isinstance(raw, list) or not 3 <= len(raw) <= MAX_POLYGON_VERTICES:
                ctx.fail(f"{path}.polygon", f"expected a list of 3 to {MAX_POLYGON_VERTICES} [x, y] vertices (mm), "
                                            f"got {_show(raw) if not isinstance(raw, list) else len(raw)}")
            poly = np.array([ctx.point(v, f"{path}.polygon[{j}]", "numbers [x, y]") for j, v in enumerate(raw)])
            if not is_simple(poly):
                ctx.fail(f"{path}.polygon", "the polygon crosses itself or has zero area (expected a simple polygon)")
            area = polygon_area(poly)
            if abs(area) < 1e-9:
                ctx.fail(f"{path}.polygon", "the polygon has zero area")
            if area < 0:
                poly = poly[::-1].copy()
        try:
            parts = convex_decomposition(poly)
        except ValueError as exc:
            ctx.fail(f"{path}.polygon", f"cannot split the polygon into convex pieces: {exc}")
        poly.setflags(write=False)
        out.append(Obstacle(name, poly, tuple(parts)))
    return tuple(out)


def _model(ctx: _Ctx, value) -> str:
    if value is None:
        return "sim"
    s = ctx.string(value, "model")
    if s == "sim":
        return s
    return str(ctx.file(s, "model", "model"))


def _gate(ctx: _Ctx, value) -> GateSpec | None:
    if value is None:
        return None
    d = ctx.mapping(value, "gate", ("file", "threshold"), ("file",))
    p = ctx.file(d["file"], "gate.file", "failure gate")
    thr = None
    if d.get("threshold") is not None:
        thr = ctx.number(d["threshold"], "gate.threshold", lo=0.0, hi=1.0, unit="probability")
    return GateSpec(p, thr)


def _planner(ctx: _Ctx, value) -> PlannerSpec:
    if value is None:
        return PlannerSpec()
    keys = ("name", "time", "seed", "goal_bias", "controls", "steps", "steer", "explore", "clearance", "robust")
    d = ctx.mapping(value, "planner", keys)
    base = PlannerSpec()
    kw: dict = {}
    if "name" in d:
        kw["name"] = ctx.choice(d["name"], "planner.name", PLANNER_NAMES)
    if "time" in d:
        kw["time"] = ctx.number(d["time"], "planner.time", positive=True, unit="s")
        if kw["time"] > MAX_PLAN_TIME:
            ctx.fail("planner.time", f"expected at most {MAX_PLAN_TIME:g} s, got {_show(d['time'])}")
    if "seed" in d:
        kw["seed"] = ctx.integer(d["seed"], "planner.seed", minimum=0, maximum=MAX_SEED)
    if "goal_bias" in d:
        kw["goal_bias"] = ctx.number(d["goal_bias"], "planner.goal_bias", lo=0.0, hi=1.0)
    if "controls" in d:
        kw["controls"] = ctx.choice(d["controls"], "planner.controls", CONTROL_SETS)
    if "steps" in d:
        raw = d["steps"]
        if not isinstance(raw, list) or len(raw) != 2:
            ctx.fail("planner.steps", f"expected [min, max] control duration in 0.1 s steps, got {_show(raw)}")
        lo = ctx.integer(raw[0], "planner.steps[0]", minimum=1, maximum=MAX_CONTROL_STEPS)
        hi = ctx.integer(raw[1], "planner.steps[1]", minimum=1, maximum=MAX_CONTROL_STEPS)
        if lo > hi:
            ctx.fail("planner.steps", f"expected min <= max, got {raw}")
        kw["steps"] = (lo, hi)
    for k in ("steer", "explore"):
        if k in d:
            kw[k] = ctx.number(d[k], f"planner.{k}", lo=0.0, hi=1.0)
    if "clearance" in d:
        kw["clearance"] = ctx.number(d["clearance"], "planner.clearance", lo=0.0, hi=COORDINATE_LIMIT, unit="mm")
    if d.get("robust") is not None:
        kw["robust"] = _robust(ctx, d["robust"])
    steer = kw.get("steer", base.steer) + kw.get("explore", base.explore)
    if steer > 1.0:
        ctx.fail("planner.steer", f"planner.steer + planner.explore must not exceed 1, got {steer:g}")
    return PlannerSpec(**{**base.__dict__, **kw})


#: Gaussian samples per planner state at most (each costs a collision test)
MAX_ROBUST_SAMPLES = 4096


def _robust(ctx: _Ctx, value) -> RobustSpec:
    """`planner.robust`: true (the default bounds) or a mapping of them."""
    if value is True:
        return RobustSpec()
    d = ctx.mapping(value, "planner.robust", ("collision", "goal", "drop", "samples", "feedback"))
    kw: dict = {}
    for k in ("collision", "goal", "drop"):
        if d.get(k) is not None:
            kw[k] = ctx.number(d[k], f"planner.robust.{k}", lo=0.0, hi=1.0)
    if "samples" in d:
        kw["samples"] = ctx.integer(d["samples"], "planner.robust.samples", minimum=8, maximum=MAX_ROBUST_SAMPLES)
    if d.get("feedback") is not None:
        kw["feedback"] = ctx.integer(d["feedback"], "planner.robust.feedback", minimum=1, maximum=MAX_CONTROL_STEPS)
    return RobustSpec(**kw)


def _controller(ctx: _Ctx, value) -> ControllerSpec:
    if value is None:
        return ControllerSpec()
    d = ctx.mapping(value, "controller", ("type", "lookahead", "horizon", "max_steps", "options"))
    base = ControllerSpec()
    kw: dict = {}
    if "type" in d:
        kw["type"] = ctx.choice(d["type"], "controller.type", CONTROLLER_TYPES)
    for k, most in (("lookahead", MAX_LOOKAHEAD), ("horizon", MAX_HORIZON)):
        if k in d:
            kw[k] = ctx.integer(d[k], f"controller.{k}", minimum=1, maximum=most)
    if d.get("max_steps") is not None:
        kw["max_steps"] = ctx.integer(d["max_steps"], "controller.max_steps", minimum=1, maximum=MAX_TRACK_STEPS)
    if "options" in d:
        if not isinstance(d["options"], dict):
            ctx.fail("controller.options", f"expected a mapping, got {_show(d['options'])}")
        kw["options"] = dict(d["options"])
    return ControllerSpec(**{**base.__dict__, **kw})


# ---------------------------------------------------------------------------- loading

def scenario_from_dict(data, source: str = "<scenario>", base: Path | str | None = None) -> Scenario:
    """Validate a scenario mapping; `base` is where relative file paths start."""
    ctx = _Ctx(str(source), Path(base) if base is not None else Path.cwd())
    d = ctx.mapping(data, None, _TOP_KEYS, ("object", "goal"))
    name = ctx.string(d["name"], "name") if "name" in d else (Path(source).stem or "scenario")
    description = d.get("description") or ""
    if not isinstance(description, str):
        ctx.fail("description", f"expected a string, got {_show(description)}")
    obj_spec, profile = _object(ctx, d["object"])
    hand = _hand(ctx, d.get("hand"))
    start = _start(ctx, d.get("start"), hand_layout(load_hand(hand).n_fingers))
    goal = _goal(ctx, d["goal"], profile.circular)
    workspace = _workspace(ctx, d.get("workspace"))
    obstacles = _obstacles(ctx, d.get("obstacles"))
    walls = d.get("walls", "virtual")
    if walls not in ("solid", "virtual"):
        ctx.fail("walls", f"expected solid or virtual, got {_show(walls)}")
    model = _model(ctx, d.get("model"))
    gate = _gate(ctx, d.get("gate"))
    planner = _planner(ctx, d.get("planner"))
    controller = _controller(ctx, d.get("controller"))
    scenario = Scenario(name=name, source=str(source), object=obj_spec, hand=hand, start=start, goal=goal,
                        description=description.strip(), workspace=workspace, obstacles=obstacles,
                        solid_walls=walls == "solid", model=model, gate=gate, planner=planner, controller=controller)
    _check_consistency(ctx, scenario, profile)
    return scenario


def _check_consistency(ctx: _Ctx, sc: Scenario, profile) -> None:
    """Contradictions the loader can see without running the hand."""
    gx, gy = sc.goal.position
    if not sc.workspace.contains(gx, gy):
        ctx.fail("goal.position", f"({gx:g}, {gy:g}) lies outside the workspace x {list(sc.workspace.x)}, "
                                  f"y {list(sc.workspace.y)} mm")
    if sc.goal.tolerance >= 0.5 * min(np.ptp(sc.workspace.x), np.ptp(sc.workspace.y)):
        ctx.fail("goal.tolerance", f"{sc.goal.tolerance:g} mm covers most of the workspace; expected a small region")
    checker = CollisionChecker(profile, sc.obstacles)
    angle = sc.goal.angle or 0.0
    hit = checker.first_hit(gx, gy, angle)
    if hit is not None:
        ctx.fail("goal.position", f"the object's profile at the goal ({gx:g}, {gy:g}) overlaps obstacle "
                                  f"{sc.obstacles[hit].name!r}: the goal is unreachable")
    if sc.start.kind == "state":
        x, y, a = (float(v) for v in sc.start.state[:3])
        if not sc.workspace.contains(x, y):
            ctx.fail("start.state", f"the start ({x:g}, {y:g}) lies outside the workspace")
        hit = checker.first_hit(x, y, a if math.isfinite(a) else 0.0)
        if hit is not None:
            ctx.fail("start.state", f"the object's profile at the start ({x:g}, {y:g}) overlaps obstacle "
                                    f"{sc.obstacles[hit].name!r}")
        if sc.goal.satisfied(x, y, a):
            ctx.fail("goal.position", "the start already satisfies the goal")


def load_scenario(path) -> Scenario:
    """Read and validate a scenario YAML file (a clear one-line InputError otherwise)."""
    import yaml

    p = resolve_scenario_path(path)
    src = str(path)
    try:
        text = read_text(p, what="scenario file")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(src, None, f"cannot read the scenario: {exc}") from None
    try:
        data = load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        what = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise InputError(src, None, f"not valid YAML{where}: {what}") from None
    if data is None:
        raise InputError(src, None, "the scenario file is empty")
    return scenario_from_dict(data, src, p.parent)


def resolve_scenario_path(path) -> Path:
    """A scenario file path; a bare name (`cyl35_slot_left`) is looked up among the shipped scenarios,
    then the drop-prone benchmark's (`cyl35_over_post`)."""
    p = Path(path).expanduser()
    if p.exists() and not p.is_dir():  # a device or FIFO is refused by the reader, not "not found"
        return p
    if p.suffix == "" and len(p.parts) == 1:
        for folder in (SCENARIO_DIR, DROP_PRONE_DIR):
            q = folder / f"{p.name}.yaml"
            if q.is_file():
                return q
    if p.is_dir():
        raise InputError(str(path), None, "is a folder; expected a scenario .yaml file")
    names = ", ".join(s.stem for s in shipped_scenarios())
    hint = f" (bare names: the drop-prone ones in scenarios/drop_prone/ and the shipped {names})" if names else ""
    raise InputError(str(path), None, f"scenario file not found{hint}")


def shipped_scenarios() -> list[Path]:
    """The ready peg-in-hole scenarios, sorted by name."""
    if not SCENARIO_DIR.is_dir():
        return []
    return sorted(SCENARIO_DIR.glob("*.yaml"))


def drop_prone_scenarios() -> list[Path]:
    """The drop-prone benchmark's scenarios (`scenarios/drop_prone/`), sorted by name."""
    if not DROP_PRONE_DIR.is_dir():
        return []
    return sorted(DROP_PRONE_DIR.glob("*.yaml"))
